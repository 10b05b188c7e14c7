"""Mouth corners of datagen.landmark_refine on drawn mouths of several end shapes and blurs: how far beyond (+) or
inside (-) the true commissures the refined corners 48 / 54 land, in px.

The drawn face of tests/test_landmark_refine.py (lips between two outlines meeting at the corners, the dark line
between them, 4×4 samples per pixel, then a Gaussian blur), its lips' half height ∝ (1 − dx²) ** power: 0.35
very blunt (the procedural heads' lips), 0.5 elliptic, 0.75 in between, 1 pointed (the outlines meeting at an
angle); three sub-pixel placements each, the detection the truth moved by a feature-wise offset. With ``--old``
the half-level crossing alone (no ``_end_from_contours``), the method before pointed ends were handled.
Prints figures; no assertion. Run: .venv/bin/python bench/bench_commissures.py [--old]
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--old", action="store_true", help="the half-level crossing alone")
    args = ap.parse_args()
    sys.path.insert(0, str(ROOT / "tests"))
    import test_landmark_refine as drawn

    import datagen.landmark_refine as lr

    if args.old:
        lr._end_from_contours = lambda *a, **k: None
    img, truth = drawn._face()
    for power in (0.35, 0.5, 0.75, 1.0):
        for sigma in (0.7, 1.0, 1.5):
            out = []
            for k, off in enumerate(((0.3, 0.2), (-0.35, 0.45), (0.1, -0.3))):
                centre = drawn.MOUTH_C + off
                face = drawn._blurred_mouth(img, centre, power, sigma)
                corners = np.array([centre - [drawn.MOUTH_HW, 0.0], centre + [drawn.MOUTH_HW, 0.0]])
                t = truth.copy()
                t[[48, 54]] = corners
                ref, _ = lr.refine_landmarks(face, drawn._biased(t, k))
                out += [corners[0, 0] - ref[48, 0], ref[54, 0] - corners[1, 0]]
            out = np.array(out)
            print(
                f"power {power:4.2f} blur {sigma:3.1f} px: beyond the commissures mean {out.mean():+.2f} px, "
                f"range {out.min():+.2f} to {out.max():+.2f} px"
            )


if __name__ == "__main__":
    main()
