"""`datagen render`."""

from __future__ import annotations

import argparse
import logging
import os
import shutil
from pathlib import Path

from manifests.cli_types import out_dir
from renderers.registry import RENDERERS

log = logging.getLogger(__name__)

RENDER_EPILOG = """\
Scene JSON (docs/rendering.md, "Scene JSON"; relative paths resolve against the JSON's folder):
  {"scan": "scans/head0",
   "camera": {"width": 256, "height": 256, "K": [[600,0,128],[0,600,128],[0,0,1]], "world_to_camera": [[...4x4...]]},
   "environment": {"hdri": "maps/sunset.exr", "env_to_world": [[1,0,0],[0,1,0],[0,0,1]], "exposure": 1.0},
   "render": {"spp": 64, "seed": 0, "max_bounces": 4}}

Outputs in DIR: image.exr (linear radiance x exposure), albedo.exr, mask.png, alpha.png, normal.exr,
landmarks.json (when the scan has landmarks), image.png / albedo.png (sRGB previews), render.json.

An existing DIR is replaced wholesale (nothing of an earlier render survives); it must be empty or hold a
render (render.json). The new outputs are written beside it first, so a crash leaves the old folder intact.

Examples:
  datagen render scene.json --renderer mitsuba --out out/mitsuba
  datagen render scene.json --renderer blender --out out/blender
"""

def check_render_dir(out: Path) -> None:
    """``out`` may be replaced: it is new, empty or an earlier render (it holds render.json)."""
    if out.is_dir() and any(out.iterdir()) and not (out / "render.json").is_file():
        raise ValueError(f"{out}: --out holds files that are not a render (no render.json); "
                         "give a new or empty folder")


def publish_dir(stage: Path, out: Path) -> None:
    """Put the complete folder ``stage`` at ``out``, replacing an earlier ``out`` wholesale."""
    if not out.exists():
        os.rename(stage, out)
        return
    old = out.with_name(f".{out.name}.old-{os.getpid()}")
    os.rename(out, old)
    os.rename(stage, out)
    shutil.rmtree(old, ignore_errors=True)


def cmd_render(args: argparse.Namespace) -> int:
    from renderers.outputs import render_passes, write_outputs
    from renderers.scan import load_scan
    from renderers.scene import check_scene_inputs, load_scene

    scene = load_scene(args.scene)
    check_scene_inputs(scene, args.scene)
    out = Path(args.out).absolute()
    check_render_dir(out)
    scan = load_scan(scene.scan)
    passes = render_passes(scene, args.renderer, scan=scan)
    out.parent.mkdir(parents=True, exist_ok=True)
    for pattern in (f".{out.name}.staging-*", f".{out.name}.old-*"):  # left by a killed render
        for stale in out.parent.glob(pattern):
            shutil.rmtree(stale, ignore_errors=True)
    stage = out.with_name(f".{out.name}.staging-{os.getpid()}")
    try:
        write_outputs(stage, passes, scene, scan)
        publish_dir(stage, out)
    finally:
        shutil.rmtree(stage, ignore_errors=True)
    print(f"{args.renderer}: {scene.camera.width}x{scene.camera.height} at {scene.render.spp} spp -> {args.out}"
          f" (coverage {float(passes.alpha.mean()):.3f})")
    return 0


def register(subparsers: argparse._SubParsersAction) -> None:
    p = subparsers.add_parser("render", help="render a scene JSON with Blender Cycles or Mitsuba 3",
                              description="Render one scene description (scan + camera + HDRI) to an output folder.",
                              epilog=RENDER_EPILOG, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("scene", metavar="SCENE.json", help="scene description (schema in the epilog)")
    p.add_argument("--renderer", choices=RENDERERS, required=True, help="which backend renders")
    p.add_argument("--out", required=True, type=out_dir, metavar="DIR",
                   help="output folder (created; an earlier render there is replaced)")
    p.set_defaults(func=cmd_render)
