"""`datagen pairs olat`: relight OLAT subjects under sampled HDRIs into aligned pairs."""

from __future__ import annotations

import argparse
from pathlib import Path

from manifests.cli_types import int_list, int_range, positive_float

EPILOG = """\
examples:
  datagen olat synth --out olat --cameras 2 --resolution 256 --scan scans/synth_head_0000
  datagen pairs olat --olat olat --hdri lib --out pairs_olat --per-view 12 --layout opendelight
  datagen pairs olat --olat /data/FaceOLAT --hdri lib --out fo --cameras Cam06 Cam07 --downsample 2 --workers 2

Each subject-camera gets --per-view relit images (the paper: 12) sharing one alignment, one albedo
(the uniform-light proxy), one landmark skin mask and one face mask in the paper's align_mask_face convention
(hairline, ears, eyes/brows/lips inside; docs/alignment.md). Eval subjects only meet eval HDRIs.
"""


def register(psub: argparse._SubParsersAction) -> None:
    from datagen.olat.cli import READ_HELP, add_read_arguments
    from datagen.pairs.options import add_run_arguments

    p = psub.add_parser(
        "olat", help="relight OLAT captures into aligned pairs", epilog=EPILOG + READ_HELP,
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    add_read_arguments(p)
    p.add_argument("--olat", required=True, type=Path, help="FaceOLAT-layout root (ROOT/CamXX/<capture id>/...)")
    add_run_arguments(p)
    p.add_argument("--per-view", type=int_range(1, 1000), default=12, help="relit images per subject-camera, 1-1000 (default 12)")
    p.add_argument("--cameras", nargs="*", default=None, help="camera folders to use (default: all CamXX)")
    p.add_argument("--subjects", nargs="*", default=None, help="capture ids to use (default: all)")
    p.add_argument("--lights", type=Path, default=None, help="folder of the two light JSON files (default: ROOT)")
    p.add_argument("--bad-frames", type=int_list, default=(), help="comma-separated pattern frames (0-based) to skip")
    p.add_argument("--downsample", type=int_range(1, 64), default=1, help="box-downsample frames on read by this factor, 1-64")
    p.add_argument("--basis", choices=["nearest", "smooth"], default="nearest", help="HDRI-to-light weights")
    p.add_argument("--detector", default="mediapipe", choices=_detectors(), help="landmark detector (datagen.landmarks registry)")
    p.add_argument("--keep-raw", action="store_true", help="also keep the unaligned relit EXR")
    p.add_argument("--max-memory-gb", type=positive_float, default=None,
                   help="raw-stack memory per worker in GB (default 8): a stack over it (full 2160x4096 release frames: "
                        "35 GB as float32) is spilled as float16 to a file in the run folder and read back per tile, "
                        "~2.5 GB (see docs/olat.md, storage modes)")
    p.set_defaults(func=_cmd_olat)


def _detectors() -> list[str]:
    from datagen.landmarks import available_detectors

    return list(available_detectors())


def find_subject_cameras(root: Path, cameras, subjects) -> dict[str, list[str]]:
    """capture id → sorted camera names that hold it."""
    if not root.is_dir():
        raise FileNotFoundError(f"{root}: no such OLAT root")
    cams = sorted(p.name for p in root.iterdir() if p.is_dir() and p.name.startswith("Cam"))
    if cameras:
        missing = sorted(set(cameras) - set(cams))
        if missing:
            raise FileNotFoundError(f"{root}: camera folder(s) {missing} not found; have {cams}")
        cams = sorted(cameras)
    found: dict[str, list[str]] = {}
    for cam in cams:
        for sub in sorted(p.name for p in (root / cam).iterdir() if p.is_dir()):
            if subjects is None or sub in subjects:
                found.setdefault(sub, []).append(cam)
    if not found:
        raise FileNotFoundError(f"{root}: no capture folders under {cams} (expected ROOT/CamXX/<capture id>/)")
    missing = sorted(set(subjects or ()) - set(found))
    if missing:
        raise ValueError(f"--subjects: {missing} have no capture folder under {root}/CamXX/; have {sorted(found)[:10]}")
    return found


def _cmd_olat(args: argparse.Namespace) -> int:
    from datagen.olat.cli import read_options_from
    from datagen.olat.reader import METADATA_NAME, PER_FRAME_NAME, load_light_files
    from datagen.pairs.options import execute, library_licences, plan_config_from
    from datagen.pairs.plan import Subject
    from manifests import sha256_file

    found = find_subject_cameras(args.olat, args.cameras, args.subjects)
    light_files = load_light_files(args.olat, args.lights)
    n_frames = light_files.n_frames
    unknown = [b for b in args.bad_frames if b >= n_frames]
    if unknown:
        raise ValueError(f"--bad-frames: frame(s) {unknown} do not exist; the light pattern has frames 0-{n_frames - 1}")
    subjects = [Subject(sub, tuple((cam, 0.0, 0.0) for cam in cams)) for sub, cams in sorted(found.items())]
    cfg = plan_config_from(args, "olat", renderer="olat-linear-combination", spp=0)
    context = {
        "hdri_library": str(args.hdri),
        "olat_root": str(args.olat.resolve()),
        "lights": None if args.lights is None else str(args.lights.resolve()),
        # what the light files say (not where they are) is part of the plan: other files, other images
        "light_files_sha256": {p.name: sha256_file(p) for p in (light_files.source_dir / PER_FRAME_NAME,
                                                                light_files.source_dir / METADATA_NAME)},
        "bad_frames": list(args.bad_frames),
        "downsample": args.downsample,
        "basis": args.basis,
        "detector": args.detector,
        "linear": bool(args.linear),
        "keep_raw": bool(args.keep_raw),
        "read": read_options_from(args).to_json(),  # transfer, colour matrix, re-exposure, forced file offset
    }
    if args.max_memory_gb is not None:  # only when given, so that plans without it keep their bytes and digest
        context["max_memory_gb"] = float(args.max_memory_gb)
    licences = library_licences(args.hdri) + [f"OLAT captures in {args.olat.name}: see their licence"]
    try:
        return execute(args, subjects, cfg, context, licences=licences, seconds_per_item=0.5)
    finally:  # an in-process run (one worker) keeps no stack after it
        from datagen.pairs.sources.olat import release_stacks

        release_stacks()
