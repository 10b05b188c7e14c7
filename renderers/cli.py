"""`datagen render`."""

from __future__ import annotations

import argparse
import logging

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

Examples:
  datagen render scene.json --renderer mitsuba --out out/mitsuba
  datagen render scene.json --renderer blender --out out/blender
"""

def cmd_render(args: argparse.Namespace) -> int:
    from renderers.outputs import render_to_folder
    from renderers.scene import load_scene

    scene = load_scene(args.scene)
    passes = render_to_folder(scene, args.renderer, args.out)
    print(f"{args.renderer}: {scene.camera.width}x{scene.camera.height} at {scene.render.spp} spp -> {args.out}"
          f" (coverage {float(passes.alpha.mean()):.3f})")
    return 0


def register(subparsers: argparse._SubParsersAction) -> None:
    p = subparsers.add_parser("render", help="render a scene JSON with Blender Cycles or Mitsuba 3",
                              description="Render one scene description (scan + camera + HDRI) to an output folder.",
                              epilog=RENDER_EPILOG, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("scene", metavar="SCENE.json", help="scene description (schema in the epilog)")
    p.add_argument("--renderer", choices=RENDERERS, required=True, help="which backend renders")
    p.add_argument("--out", required=True, metavar="DIR", help="output folder (created)")
    p.set_defaults(func=cmd_render)
