"""`datagen render` and `datagen consistency`."""

from __future__ import annotations

import argparse
import logging
from pathlib import Path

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

CONSISTENCY_EPILOG = """\
Renders each scene with Blender Cycles and Mitsuba 3 and compares them: PSNR and mean relative
difference inside the skin mask (image, albedo), IoU (mask, alpha), landmark disagreement (px).
Writes DIR/report.json and DIR/compare.png (Blender | Mitsuba | difference x8); exit status 1 when a
threshold is missed (albedo >= 40 dB, image >= 32 dB, IoU >= 0.99, landmarks <= 0.5 px).

Examples:
  datagen consistency --builtin --out out/consistency          # synthetic head under sunset and studio
  datagen consistency a.json b.json --out out/consistency
  datagen consistency --builtin --spp 64 --size 128 --out quick  # faster, looser (thresholds are for 256 px)
"""


def cmd_render(args: argparse.Namespace) -> int:
    from renderers.outputs import render_to_folder
    from renderers.scene import load_scene

    scene = load_scene(args.scene)
    passes = render_to_folder(scene, args.renderer, args.out)
    print(f"{args.renderer}: {scene.camera.width}x{scene.camera.height} at {scene.render.spp} spp -> {args.out}"
          f" (coverage {float(passes.alpha.mean()):.3f})")
    return 0


def cmd_consistency(args: argparse.Namespace) -> int:
    from renderers.consistency import BUILTIN_SIZE_PX, BUILTIN_SPP, BuiltinConfig, run_consistency, write_builtin_scenes

    scenes = [Path(p) for p in args.scenes]
    out = Path(args.out)
    if args.builtin:
        cfg = BuiltinConfig(size_px=args.size or BUILTIN_SIZE_PX, spp=args.spp or BUILTIN_SPP)
        scenes += write_builtin_scenes(out / "builtin", cfg)
    elif args.spp or args.size:
        raise ValueError("--spp and --size apply to --builtin scenes only; set them in your scene JSON instead")
    if not scenes:
        raise ValueError("no scenes: pass SCENE.json files and/or --builtin")
    report, ok = run_consistency(scenes, out, progress=not args.quiet)
    for s in report["scenes"]:
        lm = s.get("landmarks", {}).get("max_px")
        print(f"{s['name']}: image {s['image']['psnr_db']:.2f} dB (bias {100 * s['image']['mean_rel_diff']:.2f}%), "
              f"albedo {s['albedo']['psnr_db']:.2f} dB, mask IoU {s['mask']['iou']:.4f}, alpha IoU "
              f"{s['alpha']['iou']:.4f}, landmarks {'-' if lm is None else f'{lm:.3f} px'}"
              f"{'' if s['passed'] else '  FAILED: ' + '; '.join(s['failures'])}")
    print(f"report: {out / 'report.json'}; picture: {out / 'compare.png'}; {'PASS' if ok else 'FAIL'}")
    return 0 if ok else 1


def register(subparsers: argparse._SubParsersAction) -> None:
    p = subparsers.add_parser("render", help="render a scene JSON with Blender Cycles or Mitsuba 3",
                              description="Render one scene description (scan + camera + HDRI) to an output folder.",
                              epilog=RENDER_EPILOG, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("scene", metavar="SCENE.json", help="scene description (schema in the epilog)")
    p.add_argument("--renderer", choices=("blender", "mitsuba"), required=True, help="which backend renders")
    p.add_argument("--out", required=True, metavar="DIR", help="output folder (created)")
    p.set_defaults(func=cmd_render)

    c = subparsers.add_parser("consistency", help="render scenes in both backends and compare them",
                              description="Check that Blender Cycles and Mitsuba 3 give the same pixels.",
                              epilog=CONSISTENCY_EPILOG, formatter_class=argparse.RawDescriptionHelpFormatter)
    c.add_argument("scenes", nargs="*", metavar="SCENE.json", help="scene descriptions to compare")
    c.add_argument("--builtin", action="store_true",
                   help="add the built-in scenes: a synthetic head under one low- and one high-frequency bundled HDRI")
    c.add_argument("--spp", type=int, default=None, help="samples per pixel of the built-in scenes (default 256; use 16, 64, 256 or 1024)")
    c.add_argument("--size", type=int, default=None, help="image size in px of the built-in scenes (default 256)")
    c.add_argument("--out", required=True, metavar="DIR", help="output folder for renders, report.json, compare.png")
    c.set_defaults(func=cmd_consistency)
