"""`datagen scan ...`: make procedural head scans and check scan folders (format: docs/scan_format.md)."""

from __future__ import annotations

import argparse
from pathlib import Path
from typing import TYPE_CHECKING

from manifests.cli_types import int_range, out_dir, positive_int

if TYPE_CHECKING:
    import numpy as np

    from renderers.scan import Scan

SYNTH_EPILOG = """\
examples:
  datagen scan synth --out scans                          # scans/synth_head_0000/ (seed 0)
  datagen scan synth --out scans --seed 10 --count 5      # synth_head_0010 … synth_head_0014
  datagen scan synth --out scans --seed 0 --texture-size 2048 --format exr
  datagen scan synth --out open --open-neck --open-mouth  # open like real scans: scans/synth_head_0000_open/

Each head depends only on its own seed (seed, seed+1, …), so runs with overlapping ranges agree.
The folder is a scan in the toolkit's format (mesh.obj, diffuse_albedo, specular_albedo, normal,
skin_mask.png, scan.json with 68 iBUG landmarks) that `datagen render` reads directly.
"""

CHECK_EPILOG = """\
examples:
  datagen scan check scans/synth_head_0000
  datagen scan check /data/paper_scans/*      # the paper's layout (final_hack_aligned.obj …) is detected

Loads each folder exactly as the renderers do and prints one summary line per scan (mask_coverage: the
fraction of the UV layout's texels in the skin mask), the found landmarks' confidence and cross-view spread,
face_mask.png's coverage (a `warning:` line when the stored spread fails the landmark search's reliability
rule, the outer lip's bound included on a geometry-only scan: landmarks written by an earlier checkout), then where it came from: for an imported scan (`datagen scan import`) the units and
transform applied and each map's colour handling. Exits 2 on the first
malformed folder with a message naming the file and the fix; an unreadable face_mask.png (optional, not read
by the loader) is a warning line, not a failure.
"""


def _synth(args: argparse.Namespace) -> int:
    from renderers.synth_scan import write_synth_heads

    folders = write_synth_heads(args.out, seed=args.seed, count=args.count, texture_size_px=args.texture_size,
                                resolution=args.resolution, texture_format=args.format,
                                open_neck=args.open_neck, open_mouth=args.open_mouth)
    for folder in folders:
        print(folder)
    return 0


def _landmark_kind(scan: Scan) -> str:
    """``surface`` (landmarks68_surface), ``vertices`` (landmarks68 only) or ``no``."""
    if scan.landmarks68_surface is not None:
        return "surface"
    return "no" if scan.landmarks68_vertex_ids is None else "vertices"


def spread_summary(spread_mm: np.ndarray) -> str:
    """One line on the landmark search's cross-view spread (``Scan.landmarks68_spread_mm``, NaN = no view)."""
    import numpy as np

    s = np.asarray(spread_mm, np.float64)
    ok = np.isfinite(s)
    if not ok.any():
        return "landmark cross-view spread: no landmark seen in a view"
    worst = int(np.nanargmax(s))
    return (f"landmark cross-view spread median {np.median(s[ok]):.2f} mm, max {s[worst]:.2f} mm (landmark {worst}; "
            f"inner 17-67 median {np.nanmedian(s[17:]) if ok[17:].any() else float('nan'):.2f} mm; "
            f"{int((~ok).sum())} seen in no view)")


def face_mask_summary(scan: Scan, path: Path) -> str | None:
    """One line on ``face_mask.png`` when the folder has one: the fraction of the UV layout it covers and the
    fraction of that region the skin mask calls skin; a warning line when it cannot be read (the file is optional
    and the loader does not read it, so the folder still loads: ``scan check`` warns and does not fail)."""
    import cv2
    import numpy as np

    from manifests.imageio import ImageReadError, read_png
    from renderers.scan_import import mask_coverage

    if not path.is_file():
        return None
    try:
        face = read_png(path)
    except ImageReadError as exc:
        return (f"warning: {exc}; the loader does not read it (the folder renders as is): delete {path} (optional); "
                f"only for a scan without hand-made landmarks or skin mask, `datagen scan landmarks {path.parent} "
                "--masks --force` writes it again (and rewrites landmarks68 and skin_mask.png)")
    face = face.max(axis=2) if face.ndim == 3 else face
    skin = cv2.resize(np.asarray(scan.skin_mask, np.float32), face.shape[::-1], interpolation=cv2.INTER_AREA)
    region = mask_coverage(scan, mask=face)
    both = mask_coverage(scan, mask=np.where(face >= 0.5, skin, 0.0))
    return (f"{path.name}: coverage {region:.3f} of the UV layout; skin mask {both / region if region else 0.0:.3f} "
            "of that region")


def _check(args: argparse.Namespace) -> int:
    import numpy as np

    from renderers.scan import (
        FACE_MASK_NAME,
        MASK_NAME,
        detect_layout,
        geometry_only,
        inner_spread_problem,
        load_scan,
    )
    from renderers.scan_import import mask_coverage, source_summary

    for folder in args.folders:
        scan = load_scan(folder)
        size = np.ptp(scan.vertices_m, axis=0)
        print(f"{folder}: id={scan.scan_id} layout={detect_layout(folder)} vertices={scan.vertices_m.shape[0]} "
              f"faces={scan.faces.shape[0]} size_m={size[0]:.3f}x{size[1]:.3f}x{size[2]:.3f} "
              f"texture={scan.diffuse_albedo.shape[0]}px landmarks={_landmark_kind(scan)} "
              f"licence={scan.licence} mask_coverage={mask_coverage(scan):.3f}"
              f"{'' if (Path(folder) / MASK_NAME).is_file() else ' (no mask file)'}")
        if scan.landmarks68_confidence is not None:
            conf = np.asarray(scan.landmarks68_confidence, np.float64)
            print(f"  landmark confidence median {np.median(conf):.2f} min {conf.min():.2f} "
                  f"(inner 17-67 median {np.median(conf[17:]):.2f}; {int(np.sum(conf < 0.5))} of 68 below 0.5)")
        if scan.landmarks68_spread_mm is not None:
            print(f"  {spread_summary(scan.landmarks68_spread_mm)}")
            # the search's rule as `scan landmarks` applies it: the lip bound too on a geometry-only scan
            problem = inner_spread_problem(scan.landmarks68_spread_mm, geometry_only_scan=geometry_only(scan))
            if problem is not None:  # an earlier checkout wrote them, or the search ran with a looser bound
                print(f"  warning: {problem}; the stored spread exceeds the default bound (an earlier checkout, or "
                      "--max-landmark-spread-mm): write landmarks68 by hand and delete landmarks68_spread_mm "
                      "(and landmarks68_confidence, landmarks68_surface) from scan.json, or re-import a textured "
                      "export; pairs aligned with these may be off")
        face_line = face_mask_summary(scan, Path(folder) / FACE_MASK_NAME)
        if face_line:
            print(f"  {face_line}")
        for line in source_summary(scan.source):
            print(f"  {line}")
    return 0


def scan_subcommands(subparsers: argparse._SubParsersAction) -> argparse._SubParsersAction:
    """The ``datagen scan`` group's own sub-command action, for modules on higher floors that add commands to it
    (``scan import``, ``scan landmarks`` live in ``datagen``); ``register`` must have run first."""
    group = subparsers.choices["scan"]
    return next(a for a in group._actions if isinstance(a, argparse._SubParsersAction))


def register(subparsers: argparse._SubParsersAction) -> None:
    """Add ``scan synth`` and ``scan check`` to the ``datagen`` CLI."""
    scan = subparsers.add_parser("scan", help="procedural head scans and scan-folder checks",
                                 description="Scan folders: make procedural heads, check existing folders.")
    sub = scan.add_subparsers(dest="scan_command", metavar="SUBCOMMAND")
    scan.set_defaults(func=lambda _args: (scan.print_help(), 2)[1])

    synth = sub.add_parser("synth", help="write procedural head scans (mesh, maps, landmarks)",
                           description="Write procedural head scans in the toolkit's scan format.",
                           epilog=SYNTH_EPILOG, formatter_class=argparse.RawDescriptionHelpFormatter)
    synth.add_argument("--out", type=out_dir, required=True, help="output folder; one sub-folder per head")
    synth.add_argument("--seed", type=int_range(0, 2**31 - 1), default=0, help="seed of the first head, >= 0 (default 0)")
    synth.add_argument("--count", type=positive_int, default=1, help="number of heads, >= 1 (seeds seed … seed+count−1)")
    synth.add_argument("--texture-size", type=int_range(16, 16384), default=512, metavar="PX",
                       help="square texture size in pixels, 16-16384 (default 512)")
    synth.add_argument("--resolution", type=int_range(24, 2048), default=96,
                       help="mesh rows, 24-2048 (columns = 1.5×; default 96 ≈ 27k triangles)")
    synth.add_argument("--format", choices=("png", "exr"), default="png",
                       help="texture files: png (sRGB diffuse, 8/16-bit data maps) or exr (linear float)")
    synth.add_argument("--open-neck", action="store_true", help="cut the mesh open below the neck, like real scans")
    synth.add_argument("--open-mouth", action="store_true", help="open a slit between the lips, like real scans")
    synth.set_defaults(func=_synth)

    check = sub.add_parser("check", help="load scan folders and print a summary (validates the format)",
                           description="Validate scan folders by loading them like the renderers do.",
                           epilog=CHECK_EPILOG, formatter_class=argparse.RawDescriptionHelpFormatter)
    check.add_argument("folders", nargs="+", type=Path, help="scan folders")
    check.set_defaults(func=_check)
