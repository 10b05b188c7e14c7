"""`datagen demo`: the main job on embedded defaults, end to end, in a few minutes on 2 cores.

Bundled CC0 HDRI library → synthetic head scans → a synthetic OLAT subject (rendered from one
of the heads) → pairs from both sources at 512x512 (Mitsuba for scans, linear combination for
OLAT), both in the paper's layout → a Cycles/Mitsuba consistency report → a one-screen summary.
Every step is the CLI command a user would run, so the demo doubles as a smoke test.
"""

from __future__ import annotations

import argparse
import json
import time
from pathlib import Path

EPILOG = """\
example:
  datagen demo --out demo_out          # about 3 minutes on 2 cores
  datagen demo --out quick --resolution 128 --spp 16 --per-scan 2 --olat-per-view 3

Rerunning resumes: finished samples are kept.
"""


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("demo", help="run the whole data engine on embedded data", epilog=EPILOG,
                       formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--out", type=Path, default=Path("demo_out"), help="output folder (default demo_out)")
    p.add_argument("--resolution", type=int, default=512, help="pair size in px (default 512)")
    p.add_argument("--scans", type=int, default=3, help="synthetic head scans (default 3)")
    p.add_argument("--per-scan", type=int, default=4, help="views per scan (default 4)")
    p.add_argument("--spp", type=int, default=None,
                   help="Mitsuba samples per pixel for scan pairs (default: that of datagen pairs scans, 16 denoised)")
    p.add_argument("--olat-cameras", type=int, default=2, help="cameras of the synthetic OLAT subject (default 2)")
    p.add_argument("--olat-per-view", type=int, default=6, help="relit images per OLAT camera (default 6)")
    p.add_argument("--consistency-spp", type=int, default=64, help="spp of the Cycles/Mitsuba check (default 64)")
    p.add_argument("--workers", type=int, default=2, help="worker processes (default 2)")
    p.add_argument("--skip-consistency", action="store_true", help="skip the Blender/Mitsuba consistency check")
    p.set_defaults(func=_cmd_demo)


def _cmd_demo(args: argparse.Namespace) -> int:
    from datagen.cli import main
    from manifests import atomic_write, read_table

    out: Path = args.out
    out.mkdir(parents=True, exist_ok=True)
    lib, scans, olat = out / "hdri", out / "scans", out / "olat"
    steps: list[tuple[str, list[str]]] = [
        ("HDRI library", ["hdri", "index", "--builtin", "--out", str(lib)]),
        ("synthetic scans", ["scan", "synth", "--out", str(scans), "--count", str(args.scans), "--seed", "0"]),
    ]
    scan_ids = [f"synth_head_{k:04d}" for k in range(args.scans)]
    steps += [
        ("synthetic OLAT subject", ["olat", "synth", "--out", str(olat), "--cameras", str(args.olat_cameras),
                                    "--resolution", str(args.resolution), "--spp", "4", "--scan", str(scans / scan_ids[0])]),
        ("scan pairs", ["pairs", "scans", "--scans", str(scans), "--hdri", str(lib), "--out", str(out / "pairs_scans"),
                        "--per-scan", str(args.per_scan), "--resolution", str(args.resolution),
                        *(["--spp", str(args.spp)] if args.spp is not None else []), "--workers", str(args.workers),
                        "--layout", "opendelight", "--eval-subjects", scan_ids[-1]]),
        ("OLAT pairs", ["pairs", "olat", "--olat", str(olat), "--hdri", str(lib), "--out", str(out / "pairs_olat"),
                        "--per-view", str(args.olat_per_view), "--resolution", str(args.resolution),
                        "--workers", "1", "--layout", "opendelight", "--eval-subject-fraction", "0"]),
    ]  # fmt: skip
    if not args.skip_consistency:
        steps.append(("Cycles/Mitsuba consistency", ["consistency", "--builtin", "--out", str(out / "consistency"),
                                                     "--spp", str(args.consistency_spp)]))
    timings: dict[str, float] = {}
    status: dict[str, int] = {}
    for name, argv in steps:
        print(f"== {name}: datagen {' '.join(argv)}", flush=True)
        start = time.perf_counter()
        status[name] = main(["-q", *argv])
        timings[name] = time.perf_counter() - start
        if status[name] not in (0, 1) or (status[name] == 1 and name != "Cycles/Mitsuba consistency"):
            print(f"demo stopped: step {name!r} exited with status {status[name]}")
            return status[name]

    lines = ["", "opendelight-datagen demo: what was made and where", ""]
    hdri_rows = read_table(lib / "hdri.parquet").to_pylist()
    lines.append(f"  HDRI library   {lib}/  {len(hdri_rows)} maps; card README.md, contact sheet library.png")
    lines.append(f"  scans          {scans}/  {args.scans} synthetic heads (mesh.obj + albedo/specular/normal/skin maps)")
    lines.append(f"  OLAT subject   {olat}/  FaceOLAT layout, {args.olat_cameras} cameras x 331 lights")
    for name, folder in (("scan pairs", out / "pairs_scans"), ("OLAT pairs", out / "pairs_olat")):
        rows = read_table(folder / "manifest.parquet").to_pylist()
        n_eval = sum(r["split"] == "eval" for r in rows)
        lines.append(f"  {name:<14} {folder}/  {len(rows)} pairs ({len(rows) - n_eval} train, {n_eval} eval) "
                     f"{args.resolution}x{args.resolution}; manifest.parquet, contact_sheet.png, opendelight/")
    if not args.skip_consistency:
        report = json.loads((out / "consistency" / "report.json").read_text())
        for s in report["scenes"]:
            lines.append(f"  consistency    {s['name']}: image {s['image']['psnr_db']:.1f} dB, albedo "
                         f"{s['albedo']['psnr_db']:.1f} dB, mask IoU {s['mask']['iou']:.4f} "
                         f"({'pass' if s['passed'] else 'FAIL'}); compare.png")
    lines.append("")
    lines.append("  time: " + ", ".join(f"{k} {v:.0f} s" for k, v in timings.items()) + f"; total {sum(timings.values()):.0f} s")
    lines.append("  next: datagen manifest verify DIR; datagen eval PRED_DIR --manifest DIR/manifest.parquet")
    text = "\n".join(lines)
    print(text)
    # the file keeps what was made, not how long it took (outputs carry no run-dependent timings)
    atomic_write(out / "SUMMARY.txt", "\n".join(line for line in lines if not line.startswith("  time:")) + "\n")
    return max(status.values())
