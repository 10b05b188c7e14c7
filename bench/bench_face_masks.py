"""Face-region masks in the paper's convention against the paper's own ``align_mask_face`` files.

For each of the four FaceOLAT examples in ``../shared/fixtures/faceolat_example`` (one mask per
subject-camera, shared by its 12 relit frames), landmarks are detected on each aligned frame and
``datagen.paper_masks.photo_face_mask`` (selfie-segmentation matte) is compared with the paper's file in its
frame: IoU on frame 000 (what tests/test_paper_masks.py asserts, >= 0.85 each), mean and minimum over the
``--frames``; beside it, our landmark skin mask and its face polygon without holes (the convention before).
Also the seconds per mask (after the first, which builds OpenCV's Lab tables). Prints; asserts nothing.

Run: .venv/bin/python bench/bench_face_masks.py [--frames 12]
"""

from __future__ import annotations

import argparse
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1].parent / "shared" / "fixtures" / "faceolat_example"
EXAMPLES = (("train", "049", "Cam06"), ("train", "071", "Cam07"), ("val", "073", "Cam28"), ("val", "081", "Cam06"))


def main() -> None:
    from datagen.face_masks import face_region_mask, iou, skin_mask
    from datagen.landmarks import get_detector
    from datagen.paper_masks import paper_face_mask, person_segmenter
    from manifests.imageio import read_png

    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--frames", type=int, default=12, help="frames per example, 1-12 (default 12)")
    args = ap.parse_args()
    seg, seconds = person_segmenter(), []
    print(f"{'example':10s} {'frame000':>8s} {'mean':>6s} {'min':>6s}   {'skin000':>7s} {'polygon000':>10s}")
    with get_detector("mediapipe") as det:
        for split, sub, cam in EXAMPLES:
            ref = read_png(ROOT / split / "align_mask_face" / f"{sub}_{cam}.png")[..., 0]
            ious = []
            for k in range(max(1, min(12, args.frames))):
                img = read_png(ROOT / split / "align_image" / sub / cam / f"{k:03d}.png")
                lm = det.detect(img)[0]
                t = time.perf_counter()
                ious.append(iou(paper_face_mask(img, lm, seg.matte(img)), ref))
                seconds.append(time.perf_counter() - t)
                if k == 0:
                    old = iou(skin_mask(lm, ref.shape), ref), iou(face_region_mask(lm, ref.shape), ref)
            print(f"{sub}_{cam:6s} {ious[0]:8.3f} {np.mean(ious):6.3f} {np.min(ious):6.3f}   {old[0]:7.3f} {old[1]:10.3f}")
    print(f"seconds per 512 px mask (segmentation included): median {np.median(seconds[1:] or seconds):.2f}")


if __name__ == "__main__":
    main()
