"""Cost of finding a scan's landmarks from its renders (datagen.scan_landmarks), and how it grows with the mesh.

Procedural heads at two mesh resolutions (rows 96 ≈ 27k triangles, rows 256 ≈ 196k), landmarks withheld:
wall time and peak RSS of ``find_landmarks``, ``uv_masks`` (512² texels) and ``find_orientation`` (a head
stored Z up, facing −Y), plus the landmark error against the designed landmarks. Prints figures and ratios;
no assertion. Run: .venv/bin/python bench/bench_scan_landmarks.py [--rows 96 256]
"""

from __future__ import annotations

import argparse
import dataclasses
import resource
import time

import numpy as np

from datagen import scan_landmarks as sl
from datagen.landmarks import get_detector
from renderers.synth_scan import synth_head


def _peak_mb() -> float:
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--rows", type=int, nargs="+", default=[96, 256], help="mesh rows of the heads")
    ap.add_argument("--seed", type=int, default=0)
    args = ap.parse_args()
    det = get_detector("mediapipe")
    times: dict[int, dict[str, float]] = {}
    for rows in args.rows:
        head = synth_head(args.seed, resolution=rows)
        scan = dataclasses.replace(head, landmarks68_m=None, landmarks68_vertex_ids=None)
        t = {}
        t0 = time.perf_counter()
        found = sl.find_landmarks(scan, detector=det)
        t["find_landmarks"] = time.perf_counter() - t0
        t0 = time.perf_counter()
        sl.uv_masks(scan, found, size_px=512)
        t["uv_masks"] = time.perf_counter() - t0
        to_ours = np.array([[1.0, 0, 0], [0, 0, 1], [0, -1, 0]])
        t0 = time.perf_counter()
        rot = sl.find_orientation(sl.rotate_scan(scan, to_ours.T), detector=det)
        t["find_orientation"] = time.perf_counter() - t0
        e = np.linalg.norm(found.positions_m - head.landmarks68_m, axis=1) * 1000.0
        times[rows] = t
        print(f"rows {rows}: {len(head.faces)} triangles, " + ", ".join(f"{k} {v:.1f} s" for k, v in t.items())
              + f"; orientation {'recovered' if np.array_equal(rot, to_ours) else 'WRONG'}; inner mean "
              f"{e[sl.INNER].mean():.2f} mm max {e[sl.INNER].max():.2f} mm, jaw mean {e[sl.JAW].mean():.2f} mm; "
              f"peak RSS so far {_peak_mb():.0f} MB")
    if len(args.rows) > 1:
        a, b = args.rows[0], args.rows[-1]
        for k in times[a]:
            print(f"{k}: rows {b} / rows {a} = {times[b][k] / times[a][k]:.2f}x")
    det.close()


if __name__ == "__main__":
    main()
