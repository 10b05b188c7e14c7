"""Time to index the bundled HDRI library, and the per-map cost of each analysis step.

Prints figures only; no assertion. Run: .venv/bin/python bench/bench_hdri_index.py
"""

from __future__ import annotations

import tempfile
import time

import numpy as np

from hdri import frequency, sphere
from hdri.library import builtin_hdri_dir, index_library, load_map


def main() -> None:
    with tempfile.TemporaryDirectory() as tmp:
        t0 = time.perf_counter()
        result = index_library([], tmp, builtin=True, progress=False)
        total = time.perf_counter() - t0
    print(f"indexed {len(result.rows)} bundled maps in {total:.2f} s ({total / len(result.rows):.2f} s/map)")
    for r in sorted(result.rows, key=lambda r: -r["frequency_score"]):
        print(f"  {r['hdri_id']:<10} {r['frequency_class']:<4} score {r['frequency_score']:.3f} split {r['split']}")
    img = load_map(builtin_hdri_dir() / "sunset.exr")
    steps = {
        "load+validate": lambda: load_map(builtin_hdri_dir() / "sunset.exr"),
        "analysis map": lambda: frequency.analysis_map(img),
        "frequency score": lambda: frequency.frequency_score(img),
        "sh9": lambda: sphere.project_sh9(frequency.analysis_map(img)),
    }
    for name, fn in steps.items():
        times = []
        for _ in range(3):
            t = time.perf_counter()
            fn()
            times.append(time.perf_counter() - t)
        print(f"  {name:<16} {np.median(times) * 1000:7.1f} ms (median of 3, 1024x512)")


if __name__ == "__main__":
    main()
