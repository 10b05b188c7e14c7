"""`datagen pairs scans`: render scans under sampled HDRIs into aligned pairs."""

from __future__ import annotations

import argparse
from pathlib import Path

import numpy as np

from manifests.cli_types import int_range
from renderers.registry import RENDERERS
from renderers.scene import DENOISERS

# The defaults of the image (issue 21, item 4; docs/rendering.md "Denoising"): denoised by "oidn-demodulated" at
# DENOISED_SPP, the smallest swept spp that reached a raw 256-spp render's PSNR at both sizes and maps measured
# (256 px studio and sunrise: 16, 512 px studio: 9), which also costs fewer CPU-seconds than a raw render at
# RAW_SPP. A raw run (--denoise none) keeps RAW_SPP, the default before, so the command it was made with
# (plus --denoise none) resumes it.
DEFAULT_DENOISE = "oidn-demodulated"
DENOISED_SPP = 16
RAW_SPP = 64


# --dry-run's estimate, seconds a pair on one worker: a raw 512² pair at 64 spp takes SECONDS_512_64SPP (linear
# in spp and pixels), a denoised one DENOISE_FIXED_512 more (its 16-spp targets, the shading model, OIDN; in
# proportion to the pixels). The fixed part is the measured CPU-s of render_passes at 512² (docs/rendering.md,
# "Denoising" (d) and "Cycles at 512²") put on the estimate's scale: Mitsuba raw 64 spp 8.84, denoised 16 spp
# 5.04 CPU-s: 5.04 x 2.0 / 8.84 - 2.0 x 16 / 64 = 0.64; Cycles raw 256 spp 128.2, denoised 16 spp 15.7 CPU-s:
# 15.7 x 40 / 128.2 - 10 x 16 / 64 = 2.40. (It was 2.0 for both, which put Mitsuba's denoised 16 spp at 2.5 s a
# pair against raw 64 spp's 2.0, dearer, where it measured 1.75x cheaper.)
SECONDS_512_64SPP = {"mitsuba": 2.0, "blender": 10.0}
DENOISE_FIXED_512 = {"mitsuba": 0.65, "blender": 2.4}


def seconds_per_pair(resolution: int, spp: int, renderer: str, denoise: str) -> float:
    """--dry-run's estimate of the seconds a pair takes one worker (:data:`SECONDS_512_64SPP`,
    :data:`DENOISE_FIXED_512`)."""
    pixels = (resolution / 512) ** 2
    seconds = pixels * spp / 64 * SECONDS_512_64SPP.get(renderer, SECONDS_512_64SPP["blender"])
    if denoise != "none":
        seconds += pixels * DENOISE_FIXED_512.get(renderer, DENOISE_FIXED_512["blender"])
    return seconds


def default_spp(denoise: str) -> int:
    """--spp when the command does not give it: :data:`RAW_SPP` raw, :data:`DENOISED_SPP` denoised."""
    return RAW_SPP if denoise == "none" else DENOISED_SPP

EPILOG = """\
examples:
  datagen scan synth --out scans --count 4 --seed 0
  datagen hdri index --builtin --out lib
  datagen pairs scans --scans scans --hdri lib --out pairs --per-scan 12 --renderer mitsuba   # denoised, 16 spp
  datagen pairs scans --scans scans --hdri lib --out pairs --per-scan 12 --dry-run   # plan statistics only
  datagen pairs scans --scans scans --hdri lib --out pairs --denoise none            # raw Monte Carlo, 64 spp

The image is denoised by default (--denoise oidn-demodulated at 16 spp: at least the quality of a raw
256-spp image at 256 and 512 px, for fewer CPU-seconds than a raw 64-spp one; docs/rendering.md
"Denoising"); the albedo, mask, normal and shadow targets never are. --denoise none renders it raw (at
64 spp unless --spp says otherwise), as runs made before the default changed.

Views come from the paper's grid (7 pitches in [-35, 35] deg x 12 yaws in [-60, 60] deg), in a seeded
order; each (view, HDRI sample) is one sample. Eval scans only meet eval HDRIs.
"""


def register(psub: argparse._SubParsersAction) -> None:
    from datagen.pairs.options import add_run_arguments

    p = psub.add_parser(
        "scans", help="render scans (Mitsuba or Cycles) into aligned pairs", epilog=EPILOG,
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    p.add_argument("--scans", required=True, type=Path, help="folder of scan folders (datagen scan synth, or bought scans)")
    add_run_arguments(p)
    p.add_argument("--per-scan", type=int_range(1, 84), default=12, help="views per scan, 1-84 (default 12)")
    p.add_argument("--per-view", type=int_range(1, 1000), default=1, help="HDRI samples per view, 1-1000 (default 1)")
    p.add_argument("--renderer", choices=RENDERERS, default="mitsuba")
    p.add_argument("--spp", type=int_range(1, 1 << 24), default=None,
                   help=f"samples per pixel of the image, >= 1 (default {DENOISED_SPP} denoised, {RAW_SPP} with "
                        "--denoise none)")
    p.add_argument("--denoise", choices=list(DENOISERS), default=DEFAULT_DENOISE,
                   help="how the image is denoised (never the albedo, mask, normal or shadow targets): "
                        "oidn-demodulated: Intel Open Image Denoise on the image divided by a noise-free shading "
                        "model; oidn: on the image; none: raw Monte Carlo; see docs/rendering.md 'Denoising' "
                        f"(default {DEFAULT_DENOISE})")
    p.add_argument("--raw-resolution", type=int_range(16, 8192), default=None,
                   help="raw render size before alignment, 16-8192 px (default --resolution)")
    p.add_argument("--keep-raw", action="store_true", help="also keep the unaligned raw passes")
    p.set_defaults(func=_cmd_scans)


def find_scans(folder: Path) -> dict[str, str]:
    """scan_id → absolute folder, for every sub-folder holding a scan (either layout)."""
    from renderers.scan import detect_layout

    if not folder.is_dir():
        raise FileNotFoundError(f"{folder}: no such folder of scans")
    found = {}
    for sub in sorted(p for p in folder.iterdir() if p.is_dir() and not p.name.startswith(".")):
        try:
            detect_layout(sub)
        except ValueError:  # a folder that is not a scan is not silently left out of the plan
            raise ValueError(f"{sub}: not a scan folder (no mesh.obj or final_hack_aligned.obj); "
                             "add its mesh or move the folder out of --scans") from None
        found[sub.name] = str(sub.resolve())
    if not found:
        raise FileNotFoundError(f"{folder}: no scan folders inside (each needs mesh.obj or final_hack_aligned.obj)")
    return found


def scan_subjects(scan_ids, per_scan: int, seed: int):
    from datagen.pairs.plan import Subject, scan_view_name, stable_seed
    from renderers.camera import view_grid

    grid = view_grid()
    if not 1 <= per_scan <= len(grid):
        raise ValueError(f"--per-scan must be in 1..{len(grid)} (use --per-view for more samples)")
    subjects = []
    for sid in scan_ids:
        rng = np.random.default_rng(np.random.SeedSequence([stable_seed("views", seed, sid)]))
        order = rng.permutation(len(grid))[:per_scan]
        views = tuple((scan_view_name(*grid[k]), *grid[k]) for k in sorted(order))
        subjects.append(Subject(sid, views))
    return subjects


def _cmd_scans(args: argparse.Namespace) -> int:
    from datagen.pairs.options import execute, library_licences, plan_config_from
    from datagen.pairs.sources.scan import check_scans_at_start

    scans = find_scans(args.scans)
    metas = check_scans_at_start(scans)  # before any work: what load_scan refuses, and no landmarks68 (no maps)
    subjects = scan_subjects(sorted(scans), args.per_scan, args.seed)
    if args.spp is None:
        args.spp = default_spp(args.denoise)
    cfg = plan_config_from(args, "scan", renderer=args.renderer, spp=args.spp)
    context = {
        "hdri_library": str(args.hdri),
        "scans": scans,
        "raw_resolution": args.raw_resolution,
        "linear": bool(args.linear),
        "keep_raw": bool(args.keep_raw),
    }
    if args.denoise != "none":  # absent = none: runs without it keep their digest (resume) unchanged
        context["denoise"] = args.denoise
    licences = library_licences(args.hdri) + sorted({f"scan {k}: {m['licence']}" for k, m in metas.items()})
    per_item = seconds_per_pair(args.resolution, args.spp, args.renderer, args.denoise)
    return execute(args, subjects, cfg, context, licences=licences, seconds_per_item=per_item)
