"""Face-region masks in the paper's convention: a painted head with a known hairline and ears, and the
paper's own four ``align_mask_face`` files (IoU >= 0.85 each, our mask from the paper's aligned image)."""

from __future__ import annotations

import cv2
import numpy as np
import pytest

from datagen.face_masks import iou
from datagen.paper_masks import paper_face_mask

SIZE = 256
PAPER_EXAMPLES = (("train", "049", "Cam06"), ("train", "071", "Cam07"), ("val", "073", "Cam28"), ("val", "081", "Cam06"))


def _landmarks() -> np.ndarray:
    """A frontal iBUG-68 layout in units of ~half a face width (jaw, brows, nose, eyes, lips)."""
    lm = np.zeros((68, 2))
    t = np.linspace(-2.0, 2.0, 17)  # ends at the temples (iBUG 0 / 16), 8 at the chin
    lm[0:17] = np.c_[0.9 * np.sin(t), 0.2 + 0.9 * np.cos(t)]
    lm[17:27] = np.c_[np.r_[np.linspace(-0.75, -0.2, 5), np.linspace(0.2, 0.75, 5)], np.full(10, -0.42)]
    lm[27:36] = np.c_[np.r_[np.zeros(4), np.linspace(-0.17, 0.17, 5)], np.r_[np.linspace(-0.25, 0.3, 4), np.full(5, 0.4)]]
    ang = np.linspace(0, 2 * np.pi, 7)[:-1]
    eye = np.c_[-0.17 * np.cos(ang), -0.06 * np.sin(ang)]
    lm[36:42], lm[42:48] = eye + [-0.42, -0.25], eye * [-1, 1] + [0.42, -0.25]
    a12 = np.linspace(0, 2 * np.pi, 13)[:-1]
    lm[48:60] = np.c_[-0.33 * np.cos(a12), -0.09 * np.sin(a12)] + [0, 0.68]
    lm[60:68] = lm[48:60:3].repeat(2, 0)[:8] * [0.6, 1.0] + [0, 0.27]
    return lm


def _painted_head(rotate_deg: float = 0.0):
    """An sRGB image of a head painted from the landmarks, its 68 landmarks and the true face region.

    Face: the ellipse through the jaw's sides and chin up to the head top; hair: the head ellipse above a
    hairline 0.5 units above the brows (dark brown, textured); ears: ellipses beside the jaw's top; neck and
    shoulders skin-coloured below the chin (outside the face); eyes, brows, lips painted. Truth: face ellipse
    below the hairline, plus the ears."""
    rng = np.random.default_rng(np.random.SeedSequence([19, 3]))
    s, c = 78.0, np.array([SIZE / 2, SIZE / 2 + 6])
    lm = _landmarks() * s + c
    px = lambda v: tuple(int(round(x)) for x in v)  # noqa: E731
    img = np.zeros((SIZE, SIZE, 3), np.float32) + [0.10, 0.12, 0.25]  # blue-grey backdrop
    skin = np.array([0.85, 0.62, 0.50], np.float32)
    hair = np.array([0.22, 0.14, 0.08], np.float32)
    face = np.zeros((SIZE, SIZE), np.uint8)
    cv2.ellipse(face, px(c + [0, -0.05 * s]), px([0.9 * s, 1.15 * s]), 0, 0, 360, 1, -1)
    ears = np.zeros_like(face)
    for sx in (-1, 1):
        cv2.ellipse(ears, px(c + [sx * 0.95 * s, -0.02 * s]), px([0.16 * s, 0.3 * s]), 0, 0, 360, 1, -1)
    neck = np.zeros_like(face)
    cv2.rectangle(neck, px(c + [-0.45 * s, 0.3 * s]), px(c + [0.45 * s, 1.6 * s]), 1, -1)
    cv2.ellipse(neck, px(c + [0, 1.75 * s]), px([1.6 * s, 0.5 * s]), 0, 0, 360, 1, -1)
    yy = np.arange(SIZE)[:, None] + 0.5
    hairline = lm[17:27, 1].mean() - 0.5 * s
    head = np.zeros_like(face)
    cv2.ellipse(head, px(c + [0, -0.15 * s]), px([1.02 * s, 1.25 * s]), 0, 180, 360, 1, -1)
    hair_m = ((head > 0) | (face > 0)) & (yy < hairline) | (head > 0) & (face == 0) & (ears == 0) & (yy < c[1] - 0.35 * s)
    truth = ((face > 0) | (ears > 0)) & ~hair_m & (yy < lm[8, 1] + 1)
    shade = np.broadcast_to(1.0 - 0.25 * np.clip((np.arange(SIZE)[None, :] - c[0]) / s, -1, 1) ** 2, (SIZE, SIZE))
    for m, gain in ((neck > 0, 0.8), (face > 0, 1.0), (ears > 0, 0.85)):
        img[m] = skin * gain * shade[..., None][m]
    img[hair_m] = hair * (0.7 + 0.6 * rng.random((int(hair_m.sum()), 1)))
    for sl, col in ((slice(36, 42), (0.95, 0.95, 0.92)), (slice(42, 48), (0.95, 0.95, 0.92)), (slice(48, 60), (0.7, 0.3, 0.3))):
        cv2.fillPoly(img, [np.round(lm[sl] - 0.5).astype(np.int32)], col)
    for sl in (slice(17, 22), slice(22, 27)):
        cv2.polylines(img, [np.round(lm[sl] - 0.5).astype(np.int32)], False, tuple(float(v) for v in hair), 4)
    for e in (lm[36:42].mean(0), lm[42:48].mean(0)):
        cv2.circle(img, px(e - 0.5), 4, (0.15, 0.1, 0.05), -1)
    img = np.clip(img + 0.01 * rng.standard_normal(img.shape).astype(np.float32), 0, 1)
    matte = ((face > 0) | (ears > 0) | (neck > 0) | (head > 0)).astype(np.float32)
    if rotate_deg:
        rot = cv2.getRotationMatrix2D((SIZE / 2 - 0.5, SIZE / 2 - 0.5), rotate_deg, 1.0)
        img = cv2.warpAffine(img, rot, (SIZE, SIZE), flags=cv2.INTER_LINEAR, borderMode=cv2.BORDER_REPLICATE)
        matte = cv2.warpAffine(matte, rot, (SIZE, SIZE), flags=cv2.INTER_LINEAR)
        truth = cv2.warpAffine(truth.astype(np.float32), rot, (SIZE, SIZE), flags=cv2.INTER_LINEAR) > 0.5
        lm = (np.c_[lm - 0.5, np.ones(68)] @ rot.T) + 0.5
    return img, lm, matte, truth, {"hairline": hairline, "ears": ears > 0, "neck": (neck > 0) & (face == 0)}


def test_painted_head_follows_hairline_keeps_ears_eyes_lips():
    img, lm, matte, truth, parts = _painted_head()
    m = paper_face_mask(img, lm, matte)
    assert m.dtype == np.float32 and m.shape == (SIZE, SIZE) and 0.0 <= m.min() and m.max() <= 1.0
    assert iou(m, truth) > 0.88, iou(m, truth)
    on = m > 0.5
    for pt in (lm[36:42].mean(0), lm[42:48].mean(0), lm[19], lm[24], lm[48:60].mean(0), lm[33]):  # kept inside
        assert on[int(pt[1]), int(pt[0])]
    brow_y = lm[17:27, 1].mean()
    band_above = on[int(parts["hairline"]) - 12 : int(parts["hairline"]) - 4, int(lm[19, 0]) : int(lm[24, 0])]
    band_below = on[int(parts["hairline"]) + 4 : int(brow_y) - 4, int(lm[19, 0]) : int(lm[24, 0])]
    assert band_above.mean() < 0.05 and band_below.mean() > 0.95  # follows the hairline, not the brows
    visible_ears = parts["ears"] & truth & (parts["ears"] & ~(cv2.dilate(truth.astype(np.uint8), None) == 0))
    assert (on & visible_ears).sum() > 0.7 * visible_ears.sum()
    assert (on & parts["neck"]).sum() < 0.1 * parts["neck"].sum()  # the jaw line (grown 0.05 d) bounds it below
    np.testing.assert_array_equal(m, paper_face_mask(img, lm, matte))  # deterministic


def test_painted_head_rotated():
    """In-plane rotation: all sizes follow the face's own axes."""
    img, lm, matte, truth, _ = _painted_head(rotate_deg=25.0)
    assert iou(paper_face_mask(img, lm, matte), truth) > 0.85


def test_matte_and_shape_checks():
    img, lm, matte, _, _ = _painted_head()
    left = matte.copy()
    left[:, SIZE // 2 :] = 0
    m = paper_face_mask(img, lm, left, feather_px=0)
    assert m[:, SIZE // 2 :].max() == 0.0 and m[:, : SIZE // 2].max() == 1.0
    with pytest.raises(ValueError, match="matte"):
        paper_face_mask(img, lm, np.ones((10, 10)))


def test_paper_align_mask_face_iou(shared_fixtures):
    """Our mask from the paper's aligned frames against the paper's align_mask_face (one per subject-camera,
    shared by its 12 relit frames): IoU >= 0.85 for each of the four examples on frames 000, 005 and 009 (a few
    of the 12 that bench/bench_face_masks.py measures, to stay fast; 005 and 009 light the forehead until it
    clips on 073_Cam28 and 081_Cam06, which the clipped-highlight rule keeps in the region)."""
    pytest.importorskip("mediapipe.python.solutions.selfie_segmentation", reason="needs mediapipe 0.10.21")
    from datagen.landmarks import get_detector
    from datagen.paper_masks import photo_face_mask
    from manifests.imageio import read_png

    root = shared_fixtures / "faceolat_example"
    found = {}
    with get_detector("mediapipe") as det:
        for split, sub, cam in PAPER_EXAMPLES:
            ref = read_png(root / split / "align_mask_face" / f"{sub}_{cam}.png")
            ref = ref[..., 0] if ref.ndim == 3 else ref
            for frame in ("000", "005", "009"):
                image = read_png(root / split / "align_image" / sub / cam / f"{frame}.png")
                faces = det.detect(image)
                assert faces, f"no face in {sub}/{cam}/{frame}"
                found[f"{sub}_{cam}/{frame}"] = iou(photo_face_mask(image, faces[0]), ref)
    print("IoU with the paper's align_mask_face:", {k: round(v, 3) for k, v in found.items()})
    assert min(found.values()) >= 0.85, found
