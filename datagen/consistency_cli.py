"""`datagen consistency`: the Cycles-vs-Mitsuba agreement check (an application of both backends)."""

from __future__ import annotations

import argparse
import logging
from pathlib import Path

from manifests.cli_types import int_range, out_dir

log = logging.getLogger(__name__)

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


def cmd_consistency(args: argparse.Namespace) -> int:
    from datagen.consistency import BUILTIN_SIZE_PX, BUILTIN_SPP, BuiltinConfig, run_consistency, write_builtin_scenes
    from renderers.scene import check_scene_inputs, load_scene

    scenes = [Path(p) for p in args.scenes]
    for p in scenes:  # every scene is checked before anything is rendered or written
        check_scene_inputs(load_scene(p), p)
    out = Path(args.out)
    if args.builtin:
        cfg = BuiltinConfig(size_px=args.size or BUILTIN_SIZE_PX, spp=args.spp or BUILTIN_SPP)
        scenes += write_builtin_scenes(out / "builtin", cfg)
    elif args.spp or args.size:
        raise ValueError("--spp and --size apply to --builtin scenes only; set them in your scene JSON instead")
    if not scenes:
        raise ValueError("no scenes: pass SCENE.json files and/or --builtin")
    report, ok = run_consistency(scenes, out)  # -q turns the bar off (manifests.progress)
    for s in report["scenes"]:
        lm = s.get("landmarks", {}).get("max_px")
        print(f"{s['name']}: image {s['image']['psnr_db']:.2f} dB (bias {100 * s['image']['mean_rel_diff']:.2f}%), "
              f"albedo {s['albedo']['psnr_db']:.2f} dB, mask IoU {s['mask']['iou']:.4f}, alpha IoU "
              f"{s['alpha']['iou']:.4f}, landmarks {'-' if lm is None else f'{lm:.3f} px'}"
              f"{'' if s['passed'] else '  FAILED: ' + '; '.join(s['failures'])}")
    print(f"report: {out / 'report.json'}; picture: {out / 'compare.png'}; {'PASS' if ok else 'FAIL'}")
    return 0 if ok else 1


def register(subparsers: argparse._SubParsersAction) -> None:
    c = subparsers.add_parser("consistency", help="render scenes in both backends and compare them",
                              description="Check that Blender Cycles and Mitsuba 3 give the same pixels.",
                              epilog=CONSISTENCY_EPILOG, formatter_class=argparse.RawDescriptionHelpFormatter)
    c.add_argument("scenes", nargs="*", metavar="SCENE.json", help="scene descriptions to compare")
    c.add_argument("--builtin", action="store_true",
                   help="add the built-in scenes: a synthetic head under one low- and one high-frequency bundled HDRI")
    c.add_argument("--spp", type=int_range(1, 1 << 24), default=None,
                   help="samples per pixel of the built-in scenes, >= 1 (default 256; use 16, 64, 256 or 1024)")
    c.add_argument("--size", type=int_range(16, 4096), default=None,
                   help="image size of the built-in scenes, 16-4096 px (default 256)")
    c.add_argument("--out", required=True, type=out_dir, metavar="DIR",
                   help="output folder for renders, report.json, compare.png")
    c.set_defaults(func=cmd_consistency)
