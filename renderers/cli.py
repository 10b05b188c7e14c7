"""`datagen render`."""

from __future__ import annotations

import argparse
import logging
from pathlib import Path

from manifests.cli_types import out_dir
from manifests.writers import staged_output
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
render (render.json). The new outputs are written beside it first, so a crash leaves the old folder intact;
a second render into the same DIR while one runs is refused (lock .DIR.lock beside it).

Examples:
  datagen render scene.json --renderer mitsuba --out out/mitsuba
  datagen render scene.json --renderer blender --out out/blender
"""

def check_render_dir(out: Path) -> None:
    """``out`` may be replaced: it is new, empty or an earlier render (it holds render.json)."""
    if out.is_dir() and any(out.iterdir()) and not (out / "render.json").is_file():
        raise ValueError(f"{out}: --out holds files that are not a render (no render.json); "
                         "give a new or empty folder")


def cmd_render(args: argparse.Namespace) -> int:
    from renderers.outputs import render_passes, write_outputs
    from renderers.scan import load_scan
    from renderers.scene import check_scene_inputs, load_scene

    scene = load_scene(args.scene)
    check_scene_inputs(scene, args.scene)
    out = Path(args.out).absolute()
    check_render_dir(out)
    # staged beside DIR, swapped in whole; one render into DIR at a time (a second one is refused at once)
    with staged_output(out, "render.json") as stage:
        scan = load_scan(scene.scan)
        passes = render_passes(scene, args.renderer, scan=scan)
        write_outputs(stage, passes, scene, scan)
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
