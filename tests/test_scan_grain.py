"""The scan's grain and the noise floors of the geometry-only landmark refinement (datagen.scan_landmarks, issue 19).

Ground truth: white noise of a known sigma (its box residual keeps sqrt(1 - 1/n) of it) and features of a known
height put into synthetic fields, which stand in for ``front_field`` (monkeypatched), so the searches
``_eye_features`` / ``_mouth_features`` run unchanged on fields whose every value the test knows. The floors are
pinned by the calibration's own figures (docs/scan_format.md "Noisy scans"): a ratio the smooth heads' noise
peaks reached must be refused, one the relief heads' real features reached must be refined.
"""

from __future__ import annotations

import math

import cv2
import numpy as np
import pytest

from datagen import scan_landmarks as sl

EYES_M = 0.064
STEP_M = sl.FEATURE_FIELD_STEP_EYES * EYES_M
KEEP = math.sqrt(1.0 - 1.0 / sl.GRAIN_BOX_PX**2)  # the share of white noise's sigma a box residual keeps


def _smoothed_noise(shape: tuple[int, int], seed: int) -> np.ndarray:
    """White noise smoothed as the searches' fields are (0.7 mm = 2.8 px), scaled to unit standard deviation."""
    n = cv2.GaussianBlur(np.random.default_rng([seed, 19]).standard_normal(shape).astype(np.float32), (0, 0), 2.8)
    return n / n.std()


def test_grain_leaves_off_mesh_pixels_out():
    """Review finding 1: holes (NaN, off the mesh) were zero-filled and diluted the grain: a field 60 % off the mesh
    read 0 (the median residual of the zeros), so only the absolute floors judged its features. The grain of the
    on-mesh part is that of the whole field, within the MAD's own scatter."""
    field = _smoothed_noise((240, 320), 0)
    whole = sl.grain_level(field)
    block = field.copy()
    block[:, : int(0.6 * field.shape[1])] = np.nan  # a window 60 % off the mesh (beyond the jaw, an open mouth)
    scattered = np.where(np.random.default_rng(5).random(field.shape) < 0.3, np.nan, field)  # small holes
    for holed in (block, scattered):
        assert abs(sl.grain_level(holed) / whole - 1.0) < 0.1, (sl.grain_level(holed), whole)
    # too little of the field on the mesh to measure a grain: unmeasurable, and a feature is refused however high
    few = np.full_like(field, np.nan)
    few[:30, :30] = field[:30, :30]
    assert sl.grain_level(few) == math.inf
    assert not sl._clear_of_grain("test", 1e6, sl.grain_level(few), sl.LID_MIN_SNR, sl.MIN_DETAIL_SLOPE)


def test_the_pixels_a_grain_needs_scale_with_the_box():
    """A box widened on a coarse mesh (``grain_box_px``) needs ``GRAIN_MIN_BOXES`` of its own boxes: a 48 px square on
    the mesh (2304 px) is 28 boxes of 9 px, measured, but 10 of 15 px, unmeasurable (the count was 16 boxes of 9 px
    whatever the box); a 70 px square (4900 px, 21 boxes of 15 px) is measured at 15 px."""
    field = _smoothed_noise((160, 160), 1)

    def patch(side: int) -> np.ndarray:
        out = np.full_like(field, np.nan)
        out[20 : 20 + side, 20 : 20 + side] = field[20 : 20 + side, 20 : 20 + side]
        return out

    assert math.isfinite(sl.grain_level(patch(48), 9))
    assert sl.grain_level(patch(48), 15) == math.inf
    assert math.isfinite(sl.grain_level(patch(70), 15))


def test_grain_of_a_field_without_holes_is_the_box_residual():
    noise = np.random.default_rng(3).standard_normal((200, 200)).astype(np.float32) * 0.01
    assert sl.grain_level(noise) == sl.noise_level(noise - cv2.blur(noise, (9, 9)))


def _grid(x_range_m, y_range_m, step_m):
    w = max(int(math.ceil((x_range_m[1] - x_range_m[0]) / step_m)), 3)
    h = max(int(math.ceil((y_range_m[1] - y_range_m[0]) / step_m)), 3)
    return x_range_m[0] + (np.arange(w) + 0.5) * step_m, y_range_m[1] - (np.arange(h) + 0.5) * step_m


def _face_points() -> np.ndarray:
    """68 points in the face's frame (m): the eyes 64 mm apart at y = 0, the mouth 70 mm below, the nose tip above."""
    q = np.zeros((68, 3))
    for ids, cx in ((np.arange(36, 42), -0.032), (np.arange(42, 48), 0.032)):
        # corners 0 / 3 at -+15 mm, upper lid 1 / 2 at -5 / +5 mm and 4 mm up, lower lid 4 / 5 at +5 / -5 mm, 4 mm down
        q[ids, :2] = np.array([[-15, 0], [-5, 4], [5, 4], [15, 0], [5, -4], [-5, -4]]) / 1000.0 + [cx, 0.0]
    q[30, :2] = [0.0, -0.035]
    q[48, :2], q[54, :2] = [-0.025, -0.070], [0.025, -0.070]
    for i, x in zip(range(49, 54), np.linspace(-0.02, 0.02, 5), strict=True):
        q[i, :2] = [x, -0.064]
    for i, x in zip(range(55, 60), np.linspace(0.025, -0.025, 7)[1:-1], strict=True):  # evenly, corner to corner
        q[i, :2] = [x, -0.076]
    for i, x in zip(range(60, 68), np.linspace(-0.02, 0.02, 8), strict=True):
        q[i, :2] = [x, -0.070]
    return q


LID_OFFSET_M = 0.003  # the synthetic lid margins: 3 mm above / below each eye's centre
LIDS = (37, 38, 40, 41, 43, 44, 46, 47)


def _eye_fields(noise_slope: float, lid_slope: float, off_mesh: bool = False, seed: int = 0):
    """A ``front_field`` for ``_eye_features``: the detail slope ∂z/∂y white noise of ``noise_slope``, and each lid
    point's column (7 pixels across) carrying a lid margin of exactly ``lid_slope`` (+ above the centre, - below);
    ∂z/∂x is 0 (no eye corners), the broad field flat. ``off_mesh``: 60 % of the window's columns, its outer parts,
    NaN."""
    rng = np.random.default_rng([seed, 23])
    q = _face_points()

    def field(scan, x_range_m, y_range_m, step_m, sigma_m):
        xs, ys = _grid(x_range_m, y_range_m, step_m)
        shape = (ys.size, xs.size)
        if sigma_m > 2 * sl.FEATURE_FIELD_SIGMA_EYES * EYES_M:  # the broad field: a flat background
            zero = np.zeros(shape)
            return sl.FrontField(xs, ys, zero, zero, zero, zero, zero, 0.0)
        sy = rng.standard_normal(shape) * noise_slope
        cx, cy = 0.5 * (x_range_m[0] + x_range_m[1]), 0.5 * (y_range_m[0] + y_range_m[1])
        for i in LIDS:
            if abs(q[i, 0] - cx) < 0.02:  # this eye's
                col = int(np.argmin(np.abs(xs - q[i, 0])))
                row = int(np.argmin(np.abs(ys - (cy + np.sign(q[i, 1]) * LID_OFFSET_M))))
                sy[row, col - 3 : col + 4] = np.sign(q[i, 1]) * lid_slope
        height = np.zeros(shape)
        if off_mesh:
            outer = np.abs(np.arange(xs.size) - xs.size / 2.0) > 0.2 * xs.size
            for a in (sy, height):
                a[:, outer] = np.nan
        return sl.FrontField(xs, ys, height, np.zeros(shape), np.zeros(shape), sy, np.zeros(shape), 0.0)

    return field, q


def _lids_refined(monkeypatch, noise_slope: float, lid_slope: float, off_mesh: bool = False) -> set[int]:
    field, q = _eye_fields(noise_slope, lid_slope, off_mesh)
    monkeypatch.setattr(sl, "front_field", field)
    new = sl._eye_features(None, q, EYES_M)
    for i in set(new) & set(LIDS):  # where refined, on the synthetic margin
        assert abs(abs(new[i][1]) - LID_OFFSET_M) <= STEP_M, (i, new[i])
    return set(new) & set(LIDS)


NOISE_SLOPE = 0.05  # the lids' noise: 6.3 grains clear the absolute floor MIN_DETAIL_SLOPE by over 2 grains


def test_lid_floor_lies_between_the_smooth_heads_noise_and_the_relief_heads_lids(monkeypatch):
    """LID_MIN_SNR (8): calibrated where the smooth heads' noise peaks stop (lids <= 6.3 grains) and below the relief
    heads' lids at 0.2 mm of noise (>= 11.2). A lid margin of 6.3 grains is refused, one of 11.2 refined."""
    grain = NOISE_SLOPE * KEEP
    assert 6.3 * grain - sl.GRAIN_DISCOUNT_K * grain > sl.MIN_DETAIL_SLOPE  # the ratio alone decides here
    assert _lids_refined(monkeypatch, NOISE_SLOPE, 6.3 * grain) == set()
    assert _lids_refined(monkeypatch, NOISE_SLOPE, 11.2 * grain) == set(LIDS)


def test_lid_on_a_window_partly_off_the_mesh_is_judged_by_the_on_mesh_grain(monkeypatch):
    """Finding 1 through the search: with 60 % of the eye window off the mesh, a lid margin of 6.3 grains is still
    refused (zero-filled, the grain read 0 and the lid was refined on the absolute floor alone), and one of 11.2
    grains still refined."""
    grain = NOISE_SLOPE * KEEP
    assert _lids_refined(monkeypatch, NOISE_SLOPE, 6.3 * grain, off_mesh=True) == set()
    assert _lids_refined(monkeypatch, NOISE_SLOPE, 11.2 * grain, off_mesh=True) == set(LIDS)


LIP_OFFSET_M = 0.004  # the vermilion borders 4 mm above / below the slit
VERMILION = (*range(49, 54), *range(55, 60))


def _mouth_fields(
    noise_slope: float, lip_slope: float, slit_hyy: float = 3000.0, noise_hyy: float = 0.0, seed: int = 0
):
    """A ``front_field`` for ``_mouth_features``: a slit (∂²z/∂y² exactly ``slit_hyy`` /m on the mouth's row between
    the corners) on white noise of ``noise_hyy`` (0: a grain of 0, the slit passes MOUTH_MIN_SNR), ∂z/∂y white noise
    of ``noise_slope``
    with a vermilion border of exactly ``lip_slope`` 4 mm above (-, 49-53) and below (+, 55-59) the slit in each
    point's column (7 pixels across); a coarse mesh (edge 8 px: no slit-depth check), the broad field flat."""
    q = _face_points()
    y_slit = q[48, 1]

    def field(scan, x_range_m, y_range_m, step_m, sigma_m):
        rng = np.random.default_rng([seed, 29])  # the same draw on every call
        xs, ys = _grid(x_range_m, y_range_m, step_m)
        shape = (ys.size, xs.size)
        if sigma_m > 2 * sl.FEATURE_FIELD_SIGMA_EYES * EYES_M:
            zero = np.zeros(shape)
            return sl.FrontField(xs, ys, zero, zero, zero, zero, zero, 8.0)
        inside = np.abs(xs) <= abs(q[48, 0]) + 0.5 * step_m
        hyy = rng.standard_normal(shape) * noise_hyy
        hyy[int(np.argmin(np.abs(ys - y_slit))), inside] = slit_hyy
        sy = rng.standard_normal(shape) * noise_slope
        for i in VERMILION:
            sign = 1.0 if i in range(55, 60) else -1.0
            col = int(np.argmin(np.abs(xs - q[i, 0])))
            sy[int(np.argmin(np.abs(ys - (y_slit - sign * LIP_OFFSET_M)))), col - 3 : col + 4] = sign * lip_slope
        return sl.FrontField(xs, ys, np.zeros(shape), hyy.copy(), hyy, sy, np.zeros(shape), 8.0)

    return field, q


def _lips_refined(monkeypatch, noise_slope: float, lip_slope: float) -> set[int]:
    field, q = _mouth_fields(noise_slope, lip_slope)
    monkeypatch.setattr(sl, "front_field", field)
    new = sl._mouth_features(None, q, EYES_M)
    assert {48, 54} <= set(new)  # the slit itself is found: the vermilion alone is judged below
    for i in set(new) & set(VERMILION):
        assert abs(abs(new[i][1] - q[48, 1]) - LIP_OFFSET_M) <= STEP_M, (i, new[i])
    return set(new) & set(VERMILION)


def _lip_grain(noise_slope: float) -> float:
    """The vermilion's grain as the search measures it (box of 2 mesh edges on this coarse field: 17 px)."""
    return noise_slope * math.sqrt(1.0 - 1.0 / (2 * 8 + 1) ** 2)


def test_vermilion_floor_refines_the_relief_heads_lips_at_0_3_mm_and_not_six_grains(monkeypatch):
    """LIP_MIN_SNR (8): the relief heads' vermilion reached 9.6 grains at 0.3 mm of noise, the least of the
    calibration, and is refined; a border of 6 grains (where the lids' noise peaks reached, <= 6.3) is refused."""
    noise = 0.05
    grain = _lip_grain(noise)
    assert 6.0 * grain - sl.GRAIN_DISCOUNT_K * grain > sl.MIN_DETAIL_SLOPE  # the ratio alone decides here
    assert _lips_refined(monkeypatch, noise, 6.0 * grain) == set()
    assert _lips_refined(monkeypatch, noise, 9.6 * grain) == set(VERMILION)


def test_grain_discount_keeps_a_border_within_two_grains_of_its_floor(monkeypatch):
    """GRAIN_DISCOUNT_K (2): a searched peak picks up about two grains from the grain alone, so a vermilion border
    1.5 grains above MIN_DETAIL_SLOPE is refused and one 2.5 grains above refined (both far above LIP_MIN_SNR)."""
    noise = 0.005
    grain = _lip_grain(noise)
    assert (sl.MIN_DETAIL_SLOPE + 1.5 * grain) / grain > 3 * sl.LIP_MIN_SNR
    assert _lips_refined(monkeypatch, noise, sl.MIN_DETAIL_SLOPE + 1.5 * grain) == set()
    assert _lips_refined(monkeypatch, noise, sl.MIN_DETAIL_SLOPE + 2.5 * grain) == set(VERMILION)


def test_slit_floor_lies_between_the_smooth_heads_lips_and_the_relief_heads_slit(monkeypatch):
    """MOUTH_MIN_SNR (50, grain19): the smooth heads' lip junction reached 41.3 grains (0.1-0.3 mm of noise, grains
    measured on the mesh only) and the relief heads' slit at 0.1 mm 63.8 or more: a slit of 41.3 grains is refused
    (nothing of the mouth refined), one of 63.8 refined. The slit's own row adds to the field's grain (4 %): its
    height is set to the ratio of the grain measured with it."""
    noise = 20.0  # /m: 41.3 grains clear SLIT_MIN_CURVATURE by over 2 grains, so the ratio alone decides
    for ratio, refined in ((41.3, False), (63.8, True)):
        grain = noise
        for _ in range(3):  # the grain of the field the search reads, slit included
            field, q = _mouth_fields(0.005, 0.5, slit_hyy=ratio * grain, noise_hyy=noise)
            seen = []
            monkeypatch.setattr(sl, "front_field", lambda *a, f=field, seen=seen: seen.append(f(*a)) or seen[-1])
            new = sl._mouth_features(None, q, EYES_M)
            grain = sl.grain_level(seen[0].hyy, seen[0].grain_box_px)
        assert abs(seen[0].hyy.max() / grain / ratio - 1.0) < 0.005
        assert ratio * grain - sl.GRAIN_DISCOUNT_K * grain > sl.SLIT_MIN_CURVATURE
        assert ({48, 54} <= set(new)) == refined and (bool(new) == refined), (ratio, sorted(new))


@pytest.mark.parametrize("holes", [False, True])
def test_lids_are_found_where_the_field_says(monkeypatch, holes):
    """The synthetic fields' sanity: with no noise to speak of every lid is refined onto its margin."""
    assert _lids_refined(monkeypatch, 1e-4, 0.5, off_mesh=holes) == set(LIDS)


def test_grain_min_cover_measures_a_scan_with_dropouts_and_refuses_a_mesh_in_shreds():
    """GRAIN_MIN_COVER (0.5) decides which on-mesh pixels measure the grain. A scan with dropouts (55 % of the
    pixels gone at random: each box about 0.45 on the mesh, scattered 0.06 about it) keeps enough pixels whose box
    is half on the mesh: its grain is the noise's (within 5 %), a lid of 11.2 grains refined and one of 6.3
    refused. A mesh in shreds (islands of 4 px, 7 px apart: no box over 0.61 on the mesh, most about 0.25) has too
    few: unmeasurable, and a lid of 6.3 true grains refused; measured from its pixels the grain reads 0.72-0.83 of
    the noise's (covers from 0.1-0.2), where that lid reads 7.6-8.8 grains. The cover pins the constant to (0.3,
    0.6): at 0.3 the shreds are measured, at 0.6 the dropouts are not."""
    field = _smoothed_noise((240, 320), 2)
    whole = sl.grain_level(field)
    dropouts = np.where(np.random.default_rng(6).random(field.shape) < 0.55, np.nan, field)
    grain = sl.grain_level(dropouts)
    assert abs(grain / whole - 1.0) < 0.05, (grain, whole)
    assert sl._clear_of_grain("lid", 11.2 * whole, grain, sl.LID_MIN_SNR)
    assert not sl._clear_of_grain("lid", 6.3 * whole, grain, sl.LID_MIN_SNR)
    rows, cols = np.mgrid[: field.shape[0], : field.shape[1]]
    shreds = np.where((rows % 7 < 4) & (cols % 7 < 4), field, np.nan)
    assert sl.grain_level(shreds) == math.inf
    assert not sl._clear_of_grain("lid", 6.3 * whole, sl.grain_level(shreds), sl.LID_MIN_SNR)
