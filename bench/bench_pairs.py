"""Pairs per minute for each source and renderer at 512x512, 2 workers vs 1.

Prints figures only. Each configuration runs a fresh output folder (so nothing is skipped);
the 1-worker run is the baseline of the same configuration in the same process.
Run: .venv/bin/python bench/bench_pairs.py [--pairs 4] [--resolution 512] [--spp 64]
"""

from __future__ import annotations

import argparse
import tempfile
import time
from pathlib import Path

from datagen.cli import main as datagen


def _timed(argv: list[str]) -> float:
    start = time.perf_counter()
    status = datagen(["-q", *argv, "--no-progress"])
    if status != 0:
        raise SystemExit(f"datagen {' '.join(argv)} failed with status {status}")
    return time.perf_counter() - start


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--pairs", type=int, default=4, help="pairs per configuration (default 4)")
    ap.add_argument("--resolution", type=int, default=512)
    ap.add_argument("--spp", type=int, default=64)
    ap.add_argument("--skip-blender", action="store_true")
    args = ap.parse_args()
    with tempfile.TemporaryDirectory() as tmp:
        root = Path(tmp)
        datagen(["-q", "hdri", "index", "--builtin", "--out", str(root / "lib")])
        datagen(["-q", "scan", "synth", "--out", str(root / "scans"), "--count", "2", "--seed", "0"])
        scan = root / "scans" / "synth_head_0000"
        datagen(["-q", "olat", "synth", "--out", str(root / "olat"), "--cameras", "1", "--resolution", str(args.resolution),
                 "--spp", "4", "--scan", str(scan)])  # fmt: skip
        per_scan = max(1, args.pairs // 2)
        configs = {"scan/mitsuba": ["pairs", "scans", "--scans", str(root / "scans"), "--per-scan", str(per_scan),
                                    "--renderer", "mitsuba", "--spp", str(args.spp)]}  # fmt: skip
        if not args.skip_blender:
            configs["scan/blender"] = ["pairs", "scans", "--scans", str(root / "scans"), "--per-scan", str(per_scan),
                                       "--renderer", "blender", "--spp", str(args.spp)]  # fmt: skip
        configs["olat/linear"] = ["pairs", "olat", "--olat", str(root / "olat"), "--per-view", str(args.pairs)]
        print(f"{'config':<14} {'pairs':>5} {'1 worker':>12} {'2 workers':>12} {'speed-up':>9}")
        for name, argv in configs.items():
            common = [*argv, "--hdri", str(root / "lib"), "--resolution", str(args.resolution), "--eval-subject-fraction", "0"]
            n = per_scan * 2 if name.startswith("scan") else args.pairs
            t1 = _timed([*common, "--out", str(root / f"{name.replace('/', '_')}_w1"), "--workers", "1"])
            t2 = _timed([*common, "--out", str(root / f"{name.replace('/', '_')}_w2"), "--workers", "2"])
            print(f"{name:<14} {n:>5} {60 * n / t1:8.1f}/min {60 * n / t2:8.1f}/min {t1 / t2:8.2f}x")


if __name__ == "__main__":
    main()
