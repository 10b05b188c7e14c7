"""Landmark skin masks: holes where they belong, skin where it belongs, inside the face contour."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
from matplotlib.path import Path as MplPath

from datagen import face_masks

FIXTURES = Path(__file__).resolve().parents[1].parent / "shared" / "fixtures"


@pytest.fixture(scope="module")
def astronaut():
    pytest.importorskip("mediapipe.python.solutions.face_mesh", reason="needs mediapipe 0.10.21 (legacy face mesh)")
    from skimage import data

    from datagen.landmarks import get_detector

    img = data.astronaut()
    with get_detector("mediapipe") as det:
        lm = det.detect(img)[0]
    return img, lm


def _at(mask: np.ndarray, pt: np.ndarray) -> float:
    x, y = pt
    return float(mask[int(np.floor(y)), int(np.floor(x))])  # continuous coords -> pixel index


def test_holes_and_skin(astronaut):
    img, lm = astronaut
    m = face_masks.skin_mask(lm, img.shape[:2])
    assert m.dtype == np.float32 and set(np.unique(m)) <= {0.0, 1.0}
    for pt in (lm[36:42].mean(0), lm[42:48].mean(0), lm[[37, 38, 40, 41]].mean(0)):  # eyes
        assert _at(m, pt) == 0.0
    for pt in (lm[19], lm[24]):  # brows
        assert _at(m, pt) == 0.0
    for pt in (lm[48:60].mean(0), lm[51], lm[57], lm[62], lm[66]):  # lips
        assert _at(m, pt) == 0.0
    # Cheeks: halfway between the jaw (3 / 13) and the nose alar points (31 / 35); forehead centre; chin.
    for pt in (0.5 * (lm[3] + lm[31]), 0.5 * (lm[13] + lm[35]), 0.5 * (lm[2] + lm[30]), 0.5 * (lm[8] + lm[57])):
        assert _at(m, pt) == 1.0
    forehead = 0.5 * (lm[21] + lm[22]) + (0.5 * (lm[21] + lm[22]) - 0.5 * (lm[48] + lm[54])) * 0.3
    assert _at(m, forehead) == 1.0
    assert 0.3 < m.sum() / face_masks.face_region_mask(lm, img.shape[:2]).sum() < 0.95


def test_mask_inside_jaw_and_forehead_polygon(astronaut):
    img, lm = astronaut
    h, w = img.shape[:2]
    m = face_masks.skin_mask(lm, (h, w))
    ys, xs = np.nonzero(m)
    centres = np.c_[xs + 0.5, ys + 0.5]
    # Independent upper bound: the convex hull of the jaw and of the brows lifted by the eye-mouth vector and
    # widened by 0.2 eye distances (the mask's forehead extension is 0.9x / 0.1 d), grown by 1 px.
    from scipy.spatial import ConvexHull

    up = lm[36:48].mean(0) - 0.5 * (lm[48] + lm[54])
    across = (lm[16] - lm[0]) / np.hypot(*(lm[16] - lm[0]))
    d = np.hypot(*(lm[42:48].mean(0) - lm[36:42].mean(0)))
    pts = np.concatenate([lm[0:17], lm[17:27] + up, [lm[17] + up - 0.2 * d * across, lm[26] + up + 0.2 * d * across]])
    hull = pts[ConvexHull(pts).vertices]
    c = hull.mean(0)
    hull = c + (hull - c) * (1 + 1.0 / np.linalg.norm(hull - c, axis=1, keepdims=True))
    assert MplPath(hull).contains_points(centres).all()
    # Below the brows and the jaw's ends, mask pixels are within the jaw contour (closed by the segment 16 -> 0), grown by 1 px.
    jaw = lm[0:17]
    cj = jaw.mean(0)
    jaw = cj + (jaw - cj) * (1 + 1.0 / np.linalg.norm(jaw - cj, axis=1, keepdims=True))
    below = centres[:, 1] > max(lm[17:27, 1].max(), lm[0, 1], lm[16, 1]) + 2
    assert below.sum() > 1000
    assert MplPath(jaw).contains_points(centres[below]).all()


def test_matte_intersection(astronaut):
    img, lm = astronaut
    h, w = img.shape[:2]
    matte = np.ones((h, w), np.float32)
    cx = int(lm[27, 0])
    matte[:, cx:] = 0.0
    matte[:, : cx // 2] = 0.5
    m = face_masks.skin_mask(lm, (h, w), matte=matte)
    base = face_masks.skin_mask(lm, (h, w))
    assert m[:, cx:].sum() == 0 and base[:, cx:].sum() > 0
    np.testing.assert_array_equal(m[:, cx // 2 : cx], base[:, cx // 2 : cx])
    with pytest.raises(ValueError, match="matte"):
        face_masks.skin_mask(lm, (h, w), matte=np.ones((10, 10)))


def test_rotated_face_mask_rotates():
    """The mask of rotated landmarks equals the rotated mask (polygons follow the face's own up vector)."""
    from datagen import align

    rng = np.random.default_rng(np.random.SeedSequence([77]))
    lm = np.zeros((68, 2))
    t = np.linspace(-1.3, 1.3, 17)
    lm[0:17] = np.c_[np.sin(t), 0.2 + np.cos(t)]
    lm[17:27] = np.c_[np.r_[np.linspace(-0.9, -0.2, 5), np.linspace(0.2, 0.9, 5)], np.full(10, -0.5)]
    lm[27:36] = np.c_[np.r_[np.zeros(4), np.linspace(-0.2, 0.2, 5)], np.r_[np.linspace(-0.2, 0.35, 4), np.full(5, 0.45)]]
    ang = np.linspace(0, 2 * np.pi, 7)[:-1]
    eye = np.c_[-0.2 * np.cos(ang), -0.08 * np.sin(ang)]
    lm[36:42], lm[42:48] = eye + [-0.5, -0.2], eye * [-1, 1] + [0.5, -0.2]
    a12 = np.linspace(0, 2 * np.pi, 13)[:-1]
    lm[48:60] = np.c_[-0.4 * np.cos(a12), -0.12 * np.sin(a12)] + [0, 0.8]
    lm[60:68] = lm[48:60:3].repeat(2, 0)[:8] * [0.6, 1.0] + [0, 0.32]
    lm += 0.01 * rng.standard_normal(lm.shape)
    base = lm * 60 + 128
    a = np.radians(90.0)
    r = np.array([[np.cos(a), -np.sin(a)], [np.sin(a), np.cos(a)]])
    rot = (base - 128) @ r.T + 128  # exact 90 degree rotation about the image centre
    m0 = face_masks.skin_mask(base, (256, 256))
    m1 = face_masks.skin_mask(rot, (256, 256))
    expected = np.rot90(m0, k=-1)  # rotating content by +90 deg in image coords (y down) is rot90 k=-1
    assert face_masks.iou(m1, expected) > 0.97
    assert align.check_landmarks(rot).shape == (68, 2)


def test_faceolat_reference_mask_iou():
    """Compare with FaceOLAT's own align_mask_face (face region incl. eyes/lips): report IoU."""
    pytest.importorskip("mediapipe.python.solutions.face_mesh", reason="needs mediapipe 0.10.21 (legacy face mesh)")
    from datagen.landmarks import get_detector
    from manifests.imageio import read_png

    paths = sorted((FIXTURES / "faceolat_example").glob("*/align_diffuse/*.png"))
    if not paths:
        pytest.skip("FaceOLAT example fixtures absent")
    region_iou, inside_frac = [], []
    with get_detector("mediapipe") as det:
        for p in paths:
            albedo = read_png(p)
            ref = read_png(p.parent.parent / "align_mask_face" / p.name)
            ref = ref[..., 0] if ref.ndim == 3 else ref
            faces = det.detect(albedo)
            assert faces, f"no face in {p}"
            region = face_masks.face_region_mask(faces[0], albedo.shape[:2])
            skin = face_masks.skin_mask(faces[0], albedo.shape[:2])
            region_iou.append(face_masks.iou(region, ref))
            inside_frac.append(((skin > 0.5) & (ref > 0.5)).sum() / (skin > 0.5).sum())
    print("FaceOLAT face-region IoU:", np.round(region_iou, 3), "skin inside their mask:", np.round(inside_frac, 3))
    assert np.mean(region_iou) > 0.65 and min(region_iou) > 0.5
    assert np.mean(inside_frac) > 0.7


def test_head_matte_has_no_holes_on_the_faceolat_examples():
    """The whole-head matte (``foreground_matte``, the paper's ``align_mask``) of the paper's own aligned albedo:
    no region below 0.5 enclosed by the matte (hole count by scipy's hole filling, an independent computation),
    and its IoU with the paper's ``align_mask`` not worse than the unfilled matte's (mean over the examples; per
    file within 0.005: filling also closes the background pockets that the rig, lit behind the head in these
    albedos, encloses beside the silhouette)."""
    from scipy import ndimage

    from datagen.pairs.sources.olat import foreground_matte
    from manifests.imageio import read_png, srgb_decode

    paths = sorted((FIXTURES / "faceolat_example").glob("*/align_diffuse/*.png"))
    if not paths:
        pytest.skip("FaceOLAT example fixtures absent")

    def holes(m: np.ndarray) -> int:
        fg = m > 0.5
        return int(ndimage.label(ndimage.binary_fill_holes(fg) & ~fg)[1])

    before, after = [], []
    for p in paths:
        albedo = srgb_decode(read_png(p))
        ref = read_png(p.parent.parent / "align_mask" / p.name)
        ref = ref[..., 0] if ref.ndim == 3 else ref
        feather_px = face_masks.paper_feather_px(albedo.shape[0])
        unfilled = foreground_matte(albedo, feather_px=feather_px, fill=False)
        filled = foreground_matte(albedo, feather_px=feather_px)
        assert holes(unfilled) > 0, p  # the dark pupils, nostrils and hair strands the fill must close
        assert holes(filled) == 0, (p, holes(filled))
        assert np.all(filled >= unfilled - 1e-6)  # only holes are filled: nothing is taken away
        before.append(face_masks.iou(unfilled, ref))
        after.append(face_masks.iou(filled, ref))
    print("align_mask IoU unfilled", np.round(before, 4), "filled", np.round(after, 4))
    assert np.mean(after) >= np.mean(before)
    assert min(a - b for a, b in zip(after, before, strict=True)) > -0.005
