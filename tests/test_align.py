"""FFHQ-style alignment: quad vs an independent computation, pixel conventions, real portraits."""

from __future__ import annotations

import json
import math
from pathlib import Path

import numpy as np
import pytest

from datagen import align

FIXTURES = Path(__file__).resolve().parents[1].parent / "shared" / "fixtures"


def _rng(*k: int) -> np.random.Generator:
    return np.random.default_rng(np.random.SeedSequence([5150, *k]))


def _template_landmarks() -> np.ndarray:
    """A plausible frontal 68-point layout (unit: eye distance ~ 1), eyes horizontal, mouth below."""
    lm = np.zeros((68, 2))
    t = np.linspace(-1.0, 1.0, 17)
    lm[0:17] = np.c_[1.1 * np.sin(t * 1.3), 0.2 + 1.1 * np.cos(t * 1.3) * 0.9]  # jaw
    lm[17:22] = np.c_[np.linspace(-0.9, -0.2, 5), -0.45 + 0.0 * t[:5]]
    lm[22:27] = np.c_[np.linspace(0.2, 0.9, 5), -0.45 + 0.0 * t[:5]]
    lm[27:31] = np.c_[np.zeros(4), np.linspace(-0.2, 0.35, 4)]
    lm[31:36] = np.c_[np.linspace(-0.2, 0.2, 5), np.full(5, 0.45)]
    ang = np.linspace(0, 2 * np.pi, 7)[:-1]
    eye = np.c_[-0.2 * np.cos(ang), -0.08 * np.sin(ang)]  # 36 outer corner first
    lm[36:42] = eye + [-0.5, -0.2]
    lm[42:48] = eye * [-1, 1] + [0.5, -0.2]
    lip = np.c_[-0.4 * np.cos(np.linspace(0, 2 * np.pi, 13)[:-1]), -0.12 * np.sin(np.linspace(0, 2 * np.pi, 13)[:-1])]
    lm[48:60] = lip + [0.0, 0.8]
    lm[60:68] = lip[::3].repeat(2, axis=0)[:8] * 0.6 + [0.0, 0.8]
    return lm


def _similarity(lm: np.ndarray, scale: float, angle_deg: float, t: tuple[float, float]) -> np.ndarray:
    a = math.radians(angle_deg)
    r = np.array([[math.cos(a), -math.sin(a)], [math.sin(a), math.cos(a)]])
    return lm @ r.T * scale + np.asarray(t)


def _independent_quad(lm: np.ndarray, border: float) -> np.ndarray:
    """Straight transcription of FFHQ's recreate_aligned_images (+ border scale), no shared helpers."""
    eye_left = np.mean(lm[36:42], axis=0)
    eye_right = np.mean(lm[42:48], axis=0)
    eye_avg = (eye_left + eye_right) * 0.5
    eye_to_eye = eye_right - eye_left
    mouth_avg = (lm[48] + lm[54]) * 0.5
    eye_to_mouth = mouth_avg - eye_avg
    x = eye_to_eye - np.flipud(eye_to_mouth) * [-1, 1]
    x /= np.hypot(*x)
    x *= max(np.hypot(*eye_to_eye) * 2.0, np.hypot(*eye_to_mouth) * 1.8)
    y = np.flipud(x) * [-1, 1]
    c = eye_avg + eye_to_mouth * 0.1
    x, y = x * border, y * border
    return np.stack([c - x - y, c - x + y, c + x + y, c + x - y])


@pytest.mark.parametrize("k", range(6))
def test_quad_and_matrix_match_independent_computation(k):
    rng = _rng(k)
    lm = _similarity(_template_landmarks() + 0.03 * rng.standard_normal((68, 2)),
                     rng.uniform(40, 300), rng.uniform(-40, 40), rng.uniform(100, 600, 2))
    border = [0.85, 1.0, 0.7][k % 3]
    size = [512, 256, 1024][k % 3]
    a = align.compute_alignment(lm, (800, 700), size_px=size, border_scale=border)
    ref = _independent_quad(lm, border)
    np.testing.assert_allclose(a.quad_px, ref, atol=1e-9)
    mapped = align.transform_points(a.raw_to_aligned, ref)
    expected = np.array([[0, 0], [0, size], [size, size], [size, 0]], float)  # TL, BL, BR, TR
    assert np.abs(mapped - expected).max() < 1e-6
    back = align.transform_points(a.aligned_to_raw, expected)
    assert np.abs(back - ref).max() < 1e-6


def test_similarity_landmarks_put_eyes_at_canonical_positions():
    lm0 = _template_landmarks()
    for angle in (-30.0, 0.0, 17.0, 60.0):
        lm = _similarity(lm0, 120.0, angle, (400.0, 350.0))
        a = align.compute_alignment(lm, (900, 900))
        eyes = align.transform_points(a.raw_to_aligned, align.eye_centres(lm))
        e = align.eye_centres(lm0)
        d = np.hypot(*(e[1] - e[0]))
        m = np.hypot(*(0.5 * (lm0[48] + lm0[54]) - e.mean(0)))
        np.testing.assert_allclose(eyes, align.canonical_eye_positions(512, 0.85, d, m), atol=1e-6)
        # The homography of a similarity-transformed face is itself a similarity (no perspective part).
        h = a.raw_to_aligned / a.raw_to_aligned[2, 2]
        assert abs(h[2, 0]) < 1e-12 and abs(h[2, 1]) < 1e-12


@pytest.mark.parametrize("size", [64, 256, 1024])
def test_warp_follows_pixel_centre_convention(size):
    """Blobs drawn at the eye centres (continuous coords) must land on the predicted aligned positions.

    Sizes cover minification (through the area pre-shrink), ~1:1 and magnification; a half-pixel convention
    slip would move the blobs by ~0.5 |1 - k| px (k = output px per raw px), i.e. 0.4 / 0.1 / 1.2 px here.
    """
    lm = _similarity(_template_landmarks(), 90.0, 23.0, (310.0, 280.0))
    h_raw, w_raw = 600, 640
    yy, xx = np.mgrid[0:h_raw, 0:w_raw] + 0.5  # continuous coordinates of pixel centres
    img = np.zeros((h_raw, w_raw), np.float32)
    sigma = 6.0
    for ex, ey in align.eye_centres(lm):
        img += np.exp(-((xx - ex) ** 2 + (yy - ey) ** 2) / (2 * sigma**2)).astype(np.float32)
    a = align.compute_alignment(lm, (h_raw, w_raw), size_px=size)
    k = abs(np.linalg.det(a.raw_to_aligned[:2, :2] / a.raw_to_aligned[2, 2])) ** 0.5
    out = align.align_image(img, a).astype(np.float64)
    target = align.transform_points(a.raw_to_aligned, align.eye_centres(lm))
    oy, ox = np.mgrid[0:size, 0:size] + 0.5
    half = 4 * sigma * k
    # OpenCV quantises sampling positions to 1/32 raw px: allow ~0.1 output px per unit of magnification.
    tol = 0.1 * max(1.0, k) if size != 256 else 0.06
    for tx, ty in target:
        win = (np.abs(ox - tx) < half) & (np.abs(oy - ty) < half)
        w = out * win
        cx, cy = (w * ox).sum() / w.sum(), (w * oy).sum() / w.sum()
        assert abs(cx - tx) < tol and abs(cy - ty) < tol, (cx, cy, tx, ty, k)


def test_unalign_inverts_align_inside_the_crop():
    rng = _rng(9)
    from scipy.ndimage import gaussian_filter

    raw = gaussian_filter(rng.random((300, 320, 3)), sigma=(6, 6, 0)).astype(np.float32)
    lm = _similarity(_template_landmarks(), 40.0, 10.0, (160.0, 150.0))
    a = align.compute_alignment(lm, raw.shape[:2], size_px=256)
    back = align.unalign_image(align.align_image(raw, a), a)
    inside = align.warp_image(np.ones((256, 256), np.uint8), a.aligned_to_raw, raw.shape[:2], is_mask=True) > 0
    from scipy.ndimage import binary_erosion

    inside = binary_erosion(inside, iterations=4)
    assert inside.sum() > 10000
    assert np.abs(back[inside] - raw[inside]).max() < 0.01 * np.ptp(raw)


def test_prefilter_shrink_keeps_geometry():
    """A 6x larger copy of an image (landmarks x6) must align to the same crop: checks the shrink step's matrix."""
    import cv2
    from scipy.ndimage import gaussian_filter

    rng = _rng(11)
    small = gaussian_filter(rng.random((200, 220, 3)), sigma=(3, 3, 0)).astype(np.float32)
    big = cv2.resize(small, (220 * 6, 200 * 6), interpolation=cv2.INTER_CUBIC)
    lm = _similarity(_template_landmarks(), 30.0, 12.0, (110.0, 95.0))
    a_small = align.compute_alignment(lm, small.shape[:2], size_px=128)
    a_big = align.compute_alignment(lm * 6.0, big.shape[:2], size_px=128)
    out_small = align.align_image(small, a_small)
    out_big = align.align_image(big, a_big)
    inner = (slice(8, -8), slice(8, -8))
    err = np.abs(out_big[inner] - out_small[inner]).mean()
    assert err < 0.02 * np.ptp(small), err
    # Per-pixel noise in the big image: with the shrink step it is averaged away, without it it aliases through.
    noise = rng.random(big.shape[:2]).astype(np.float32)
    filtered = align.warp_image(noise, a_big.raw_to_aligned, (128, 128))
    aliased = align.warp_image(noise, a_big.raw_to_aligned, (128, 128), prefilter=False)
    assert filtered[inner].std() < 0.5 * aliased[inner].std()


def test_mask_warp_is_nearest_and_json_roundtrip():
    lm = _similarity(_template_landmarks(), 60.0, 5.0, (200.0, 200.0))
    a = align.compute_alignment(lm, (400, 400), size_px=128)
    mask = np.zeros((400, 400), np.uint8)
    mask[150:260, 140:270] = 1
    out = align.align_image(mask, a, is_mask=True)
    assert set(np.unique(out)) <= {0, 1} and out.sum() > 0
    rec = json.loads(json.dumps(a.to_json()))
    b = align.Alignment.from_json(rec)
    np.testing.assert_array_equal(b.raw_to_aligned, a.raw_to_aligned)
    with pytest.raises(ValueError, match="unknown keys"):
        align.Alignment.from_json({**rec, "extra": 1})
    with pytest.raises(ValueError, match="68"):
        align.compute_alignment(np.zeros((5, 2)), (10, 10))


def _ffhq_paths() -> list[Path]:
    paths = sorted((FIXTURES / "ffhq").glob("*.png"))
    if not paths:
        pytest.skip(f"FFHQ fixtures absent ({FIXTURES / 'ffhq'})")
    return paths


def _detector():
    pytest.importorskip("mediapipe.python.solutions.face_mesh", reason="needs mediapipe 0.10.21 (legacy face mesh)")
    from datagen.landmarks import get_detector

    return get_detector("mediapipe")


def test_astronaut_alignment():
    from skimage import data

    img = data.astronaut()
    with _detector() as det:
        faces = det.detect(img)
    assert len(faces) == 1
    lm = faces[0]
    a = align.compute_alignment(lm, img.shape[:2])
    eyes = align.transform_points(a.raw_to_aligned, align.eye_centres(lm))
    tilt = math.degrees(math.atan2(eyes[1, 1] - eyes[0, 1], eyes[1, 0] - eyes[0, 0]))
    assert abs(tilt) < 1.5
    # Canonical FFHQ eye placement for a face with eye distance d and eye-mouth distance m (1.8 m < 2 d here).
    e = align.eye_centres(lm)
    d = np.hypot(*(e[1] - e[0]))
    m = np.hypot(*(0.5 * (lm[48] + lm[54]) - e.mean(0)))
    assert np.abs(eyes - align.canonical_eye_positions(512, 0.85, d, m)).max() < 3.0
    # Eye centres in the raw image are where the eyes are (inside the detected eye contours, plausible spacing).
    assert 30 < d < 60 and 90 < e[:, 1].mean() < 115
    out = align.align_image(img, a)
    assert out.shape == (512, 512, 3) and out.dtype == np.uint8
    with _detector() as det:
        a2, lm2 = align.detect_and_align(img, det)
        assert align.detect_and_align(np.zeros((128, 128, 3), np.uint8), det) is None
    np.testing.assert_allclose(a2.raw_to_aligned, a.raw_to_aligned)


def test_ffhq_fixtures_realign_close_to_identity():
    """FFHQ images are already FFHQ-aligned (dlib landmarks, border 1): our pipeline must nearly agree."""
    from manifests.imageio import read_png

    worst_corner, worst_scale, worst_rot = 0.0, 0.0, 0.0
    with _detector() as det:
        for p in _ffhq_paths():
            img = read_png(p)
            faces = det.detect(img)
            assert faces, f"no face found in {p.name}"
            s = img.shape[0]
            a = align.compute_alignment(faces[0], img.shape[:2], size_px=s, border_scale=1.0)
            h = a.raw_to_aligned / a.raw_to_aligned[2, 2]
            pts = np.array([[0, 0], [s, 0], [s, s], [0, s]], float)
            worst_corner = max(worst_corner, np.abs(align.transform_points(h, pts) - pts).max() / s)
            worst_scale = max(worst_scale, abs(math.sqrt(abs(np.linalg.det(h[:2, :2]))) - 1.0))
            worst_rot = max(worst_rot, abs(math.degrees(math.atan2(h[1, 0], h[0, 0]))))
    print(f"FFHQ re-alignment: worst corner shift {worst_corner:.3f} S, scale {worst_scale:.3f}, rot {worst_rot:.2f} deg")
    assert worst_corner < 0.06
    assert worst_scale < 0.10
    assert worst_rot < 3.0


def test_cli_aligns_astronaut_and_skips_blank(tmp_path, capsys):
    pytest.importorskip("mediapipe.python.solutions.face_mesh", reason="needs mediapipe 0.10.21 (legacy face mesh)")
    from skimage import data

    from datagen.cli import main
    from manifests import sha256_file
    from manifests.imageio import read_png, write_png

    src = tmp_path / "in"
    src.mkdir()
    write_png(src / "astro.png", data.astronaut() / 255.0, srgb=False)
    write_png(src / "blank.png", np.full((200, 240, 3), 0.5), srgb=False)
    (src / "broken.png").write_bytes(b"not a png")
    out = tmp_path / "out"
    rc = main(["align", str(src / "astro.png"), str(src / "blank.png"), str(src / "broken.png"),
               "--out", str(out), "--size", "256", "--masks"])
    assert rc == 0
    text = capsys.readouterr().out
    assert "skipped" in text and "blank.png" in text and "aligned 1 of 3" in text
    doc = json.loads((out / "alignment.json").read_text())
    assert all(s["source"].endswith(n) for s, n in zip(doc["skipped"], ("blank.png", "broken.png"), strict=True))
    assert doc["detector"]["name"] == "mediapipe" and doc["size_px"] == 256
    (rec,) = doc["images"]
    aligned = read_png(out / rec["image"])
    assert aligned.shape == (256, 256, 3) and sha256_file(out / rec["image"]) == rec["image_sha256"]
    a = align.Alignment.from_json(rec["alignment"])
    lm = np.array(rec["landmarks_px"])
    # Stored matrix agrees with an independent quad computation from the stored landmarks.
    mapped = align.transform_points(a.raw_to_aligned, _independent_quad(lm, 0.85))
    np.testing.assert_allclose(mapped, [[0, 0], [0, 256], [256, 256], [256, 0]], atol=1e-3)
    np.testing.assert_allclose(np.array(rec["landmarks_aligned_px"]), align.transform_points(a.raw_to_aligned, lm),
                               atol=1e-3)
    # The aligned PNG is the astronaut warped by that matrix (not e.g. a resize): compare with our own warp.
    ref = align.align_image(data.astronaut().astype(np.float32) / 255.0, a)
    assert np.abs(aligned - np.clip(ref, 0, 1)).mean() < 2.0 / 255
    mask = read_png(out / rec["mask"])
    assert 0.05 < mask.mean() < 0.6
    # The paper-convention face region beside it: eyes and lips inside (holes of the skin mask), most of the skin in.
    face = read_png(out / rec["face_mask"])
    assert rec["face_mask"] == "astro_face_mask.png" and sha256_file(out / rec["face_mask"]) == rec["face_mask_sha256"]
    lm_a = np.array(rec["landmarks_aligned_px"])
    for pt in (lm_a[36:42].mean(0), lm_a[42:48].mean(0), lm_a[48:60].mean(0)):
        x, y = int(pt[0]), int(pt[1])
        assert face[y, x] > 0.5 and mask[y, x] < 0.5
    assert ((face > 0.5) & (mask > 0.5)).sum() > 0.6 * (mask > 0.5).sum()  # its forehead may reach into hair
    # Nothing aligned at all -> exit status 1, still a report, no crash.
    assert main(["align", str(src / "blank.png"), "--out", str(tmp_path / "none")]) == 1
    assert json.loads((tmp_path / "none" / "alignment.json").read_text())["images"] == []


def test_output_names_never_collide():
    from pathlib import Path

    from datagen.align_cli import _output_names

    names = _output_names([Path("a.png"), Path("x/a.png"), Path("a_2.png"), Path("y/a.jpg")])
    assert len(set(names)) == 4 and names[0] == "a"


@pytest.mark.parametrize("scale", [0.8, 0.3])  # 0.3: shrunk by the area prefilter first
def test_planar_alignment_equals_the_interleaved_one(scale):
    """OLAT stacks are warped plane by plane into the aligned frame: the same values, bit for bit, as
    warping the interleaved image."""
    rng = _rng(21)
    image = rng.random((90, 110, 3), dtype=np.float32)
    c, s = scale * math.cos(0.1), scale * math.sin(0.1)
    a = align.Alignment(np.zeros((4, 2)), np.array([[c, -s, -20.0], [s, c, -5.0], [0, 0, 1]]), 32, 0.85, (90, 110))
    assert (align._prefilter_size((90, 110), a.raw_to_aligned)[0] is None) == (scale > 1 / 1.5)
    out = np.full((3, 32, 32), np.nan, np.float32)
    align.align_planes(np.ascontiguousarray(image.transpose(2, 0, 1)), a, out)
    np.testing.assert_array_equal(out, np.moveaxis(align.align_image(image, a), -1, 0))
    with pytest.raises(ValueError, match="alignment was computed for"):
        align.align_planes(np.zeros((3, 10, 10), np.float32), a, out)


@pytest.mark.parametrize("seed", range(6))
def test_prepared_plane_warp_equals_warp_perspective(seed):
    """The OLAT stack's warp prepares OpenCV's fixed-point sampling map once (``plane_warp``) and remaps 4 planes
    per call: every plane equals ``align_image`` (``cv2.warpPerspective``, which computes its map per call) bit for
    bit, for homographies with perspective terms, shrinking (area prefilter) or not, with a plane count that
    is not a multiple of 4, into strided outputs, and with parts of the crop outside the raw frame."""
    rng = _rng(100 + seed)
    h, w = int(rng.integers(60, 140)), int(rng.integers(60, 140))
    size = int(rng.integers(16, 72))
    scale = 0.15 + 0.2 * seed + float(rng.uniform(0.0, 0.05))  # aligned px per raw px: seeds 0-2 shrink > 1.5x
    angle = float(rng.uniform(-0.6, 0.6))
    c, s = scale * math.cos(angle), scale * math.sin(angle)
    p6, p7 = rng.normal(0.0, 2e-4, 2) if seed % 2 else (0.0, 0.0)
    matrix = np.array([[c, -s, float(rng.uniform(-0.3, 0.1)) * size], [s, c, float(rng.uniform(-0.3, 0.1)) * size],
                       [p6, p7, 1.0]])  # fmt: skip
    a = align.Alignment(np.zeros((4, 2)), matrix, size, 0.85, (h, w))
    assert (align._prefilter_size((h, w), matrix)[0] is not None) == (seed < 3)
    n = 5 + seed  # 5 .. 10 planes: short last groups of 1, 2 or 3
    planes = rng.random((n, h, w), dtype=np.float32) * rng.uniform(0.1, 100.0)
    out = np.full((size, n, size), np.nan, np.float32)  # out[:, k]: strided (not C-contiguous) outputs
    align.plane_warp(a).warp(list(planes), [out[:, k] for k in range(n)])
    for k in range(n):
        np.testing.assert_array_equal(out[:, k], align.align_image(planes[k], a))
    with pytest.raises(ValueError, match="alignment was computed for"):
        align.plane_warp(a).warp([np.zeros((h + 1, w), np.float32)], [out[:, 0]])
