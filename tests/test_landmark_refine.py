"""Landmark refinement on colour regions (datagen.landmark_refine): drawn faces whose feature contours are known
analytically; the "detection" is the truth moved by a known, feature-wise offset, as a detector's bias is."""

from __future__ import annotations

import numpy as np

from datagen.landmark_refine import refine_landmarks

SKIN = np.array([0.80, 0.62, 0.52])
LIP = np.array([0.75, 0.40, 0.40])
BROW = np.array([0.25, 0.18, 0.14])
SCLERA = np.array([0.93, 0.92, 0.90])
H = W = 256
MOUTH_C, MOUTH_HW, MOUTH_HH = np.array([128.0, 190.0]), 30.0, 11.0  # mouth centre, half width, lip half height
EYES = ((88.0, 110.0), (168.0, 110.0))  # image-left eye (iBUG 36-41) first
EYE_HW, EYE_HH = 15.0, 6.0
BROW_Y, BROW_HH, BROW_X = 84.0, 5.0, ((56.0, 112.0), (144.0, 200.0))  # band centre, half height, x ends


def _face() -> tuple[np.ndarray, np.ndarray]:
    """(image, truth (68, 2)) of a drawn face: lips between two parabolas meeting at the corners, eye ellipses,
    brow bands; points on their contours by the iBUG rules the refinement follows."""
    yy, xx = np.mgrid[0:H, 0:W] + 0.5
    img = np.ones((H, W, 3)) * SKIN
    dx = (xx - MOUTH_C[0]) / MOUTH_HW
    q = np.sqrt(np.clip(1 - dx**2, 0, None))  # elliptic lips: blunt commissures like real ones
    lips = (np.abs(dx) < 1) & (yy > MOUTH_C[1] - MOUTH_HH * q) & (yy < MOUTH_C[1] + MOUTH_HH * q)
    img[lips] = LIP
    img[lips & (np.abs(yy - MOUTH_C[1]) < 0.8)] = LIP * 0.4  # the line where the lips meet
    for cx, cy in EYES:
        img[((xx - cx) / EYE_HW) ** 2 + ((yy - cy) / EYE_HH) ** 2 < 1] = SCLERA
    for x0, x1 in BROW_X:
        img[(xx > x0) & (xx < x1) & (np.abs(yy - BROW_Y) < BROW_HH)] = BROW
    t = np.zeros((68, 2))
    for k, (x0, x1) in enumerate(BROW_X):  # 17-21 and 22-26 left to right on the upper edge
        t[17 + 5 * k : 22 + 5 * k] = np.stack([np.linspace(x0, x1, 5), np.full(5, BROW_Y - BROW_HH)], 1)
    for k, (cx, cy) in enumerate(EYES):
        lid = EYE_HH * np.sqrt(1 - 1 / 9)
        ring = [
            (-EYE_HW, 0),
            (-EYE_HW / 3, -lid),
            (EYE_HW / 3, -lid),
            (EYE_HW, 0),
            (EYE_HW / 3, lid),
            (-EYE_HW / 3, lid),
        ]
        t[36 + 6 * k : 42 + 6 * k] = np.array(ring) + [cx, cy]
    cx, cy = MOUTH_C
    up_x = np.array([-1, -2 / 3, -1 / 3, 0, 1 / 3, 2 / 3, 1]) * MOUTH_HW
    t[48:55] = np.stack([cx + up_x, cy - MOUTH_HH * np.sqrt(1 - (up_x / MOUTH_HW) ** 2)], 1)
    lo_x = np.array([2 / 3, 1 / 3, 0, -1 / 3, -2 / 3]) * MOUTH_HW
    t[55:60] = np.stack([cx + lo_x, cy + MOUTH_HH * np.sqrt(1 - (lo_x / MOUTH_HW) ** 2)], 1)
    in_x = np.array([-0.8, -1 / 3, 0, 1 / 3, 0.8, 1 / 3, 0, -1 / 3]) * MOUTH_HW
    t[60:68] = np.stack([cx + in_x, np.full(8, cy)], 1)
    t[0:17] = np.stack([np.linspace(40, 216, 17), 150 + 80 * np.sin(np.linspace(0, np.pi, 17))], 1)
    t[27:36] = np.stack([np.full(9, 128.0), np.linspace(110, 160, 9)], 1)
    return np.clip(img, 0, 1).astype(np.float32), t


def _biased(truth: np.ndarray, seed: int) -> np.ndarray:
    """The truth with a per-feature shift (up to 3.5 px) and per-point noise (0.8 px): a detector's error."""
    rng = np.random.default_rng(seed)
    det = truth.copy()
    for ids in (range(17, 22), range(22, 27), range(36, 42), range(42, 48), range(48, 68)):
        det[list(ids)] += rng.uniform(-3.5, 3.5, 2) + rng.normal(0, 0.8, (len(ids), 2))
    return det


def _upper_lip_y(x: np.ndarray) -> np.ndarray:
    return MOUTH_C[1] - MOUTH_HH * np.sqrt(np.clip(1 - ((x - MOUTH_C[0]) / MOUTH_HW) ** 2, 0, None))


def test_points_move_onto_the_known_contours():
    img, truth = _face()
    for seed in range(3):
        det = _biased(truth, seed)
        ref, moved = refine_landmarks(img, det)
        assert moved[17:27].all() and moved[36:68].all() and not moved[:17].any() and not moved[27:36].any()
        err_det = np.linalg.norm(det - truth, axis=1)
        err = np.linalg.norm(ref - truth, axis=1)
        # ends (the regions' extremes) and the evenly spaced points between them (brows, eyelids, lower lip)
        placed = [*range(17, 27), *range(36, 48), 48, *range(54, 60)]
        assert err[placed].max() <= 1.5, (seed, np.round(err[placed], 2))
        assert err[placed].mean() < 0.5 * err_det[placed].mean()
        # the upper lip and the lip line keep the detected position along the mouth and move onto the contour
        across = np.abs(ref[49:54, 1] - _upper_lip_y(ref[49:54, 0]))
        assert across.max() <= 1.0, (seed, across)
        assert np.abs(ref[60:68, 1] - MOUTH_C[1]).max() <= 1.0
        assert np.allclose(
            ref[[49, 50, 51, 52, 53, 61, 62, 63, 65, 66, 67], 0],
            det[[49, 50, 51, 52, 53, 61, 62, 63, 65, 66, 67], 0],
            atol=0.5,
        )


def test_unclear_evidence_keeps_the_detection():
    img, truth = _face()
    flat = np.ones_like(img) * SKIN.astype(np.float32)  # no features in the image: nothing to refine on
    det = _biased(truth, 0)
    ref, moved = refine_landmarks(flat, det)
    assert not moved.any() and np.array_equal(ref, det)
    # a detection far from the features (a wrong face): a region is found but the move bound refuses it
    far = det + [0.0, 40.0]
    ref, moved = refine_landmarks(img, far)
    assert (
        np.max(np.linalg.norm(ref - far, axis=1))
        <= 0.2 * np.linalg.norm(far[36:42].mean(0) - far[42:48].mean(0)) + 1e-9
    )


def _socket_rims(img: np.ndarray) -> np.ndarray:
    """``img`` with a shaded arc (the rim of an eye socket: darker than skin, lighter than a brow) from each brow
    end's lower corner down around its eye: a dark score the brow's region runs on into, as on a render."""
    yy, xx = np.mgrid[0:H, 0:W] + 0.5
    out = img.copy()
    for (cx, cy), ends in zip(EYES, BROW_X, strict=True):
        r = np.hypot(xx - cx, yy - cy)
        angle = np.degrees(np.arctan2(cy - yy, np.abs(xx - cx)))  # 90 straight up, 0 level with the eye
        for xe in ends:
            r0, a0 = (
                np.hypot(xe - cx, BROW_Y + BROW_HH - cy),
                np.degrees(np.arctan2(cy - BROW_Y - BROW_HH, abs(xe - cx))),
            )
            rim = (np.abs(r - r0) < 1.6) & ((xx - cx) * (xe - cx) > 0) & (angle > -15.0) & (angle < a0 + 3.0)
            out[rim] = SKIN * 0.5
    return out.astype(np.float32)


def test_brow_ends_do_not_follow_the_eye_sockets_rim(monkeypatch):
    import datagen.landmark_refine as lr

    img, truth = _face()
    img = _socket_rims(img)
    brows = list(range(17, 27))
    for seed in range(3):
        det = _biased(truth, seed)
        ref, moved = refine_landmarks(img, det)
        err = np.linalg.norm(ref - truth, axis=1)
        assert moved[brows].all() and err[brows].max() <= 1.5, (seed, np.round(err[brows], 2))
    # the rims are there: without the cut the brows' ends run down them (or the brows are refused)
    monkeypatch.setattr(lr, "HOOK_DROP", np.inf)
    ref, moved = refine_landmarks(img, _biased(truth, 0))
    err = np.linalg.norm(ref - truth, axis=1)
    assert err[[17, 21, 22, 26]].max() > 3.0 or not moved[brows].any()


def _blurred_mouth(img: np.ndarray, centre: np.ndarray, power: float, sigma_px: float) -> np.ndarray:
    """``img`` with its lips redrawn about ``centre`` (sub-pixel), half height ``MOUTH_HH`` × (1 − dx²)^power
    (0.5: blunt elliptic ends, 1: pointed, the outlines meeting at an angle), the dark line between them;
    4×4 samples per pixel (anti-aliased, as a render's pixel filter), then a Gaussian blur of ``sigma_px``
    (the texture's and the optics' blur). The commissures are at ``centre`` ± (``MOUTH_HW``, 0)."""
    import cv2

    sub = (np.arange(4) + 0.5) / 4
    yy = (np.arange(H)[:, None] + sub[None]).reshape(-1)
    xx = (np.arange(W)[:, None] + sub[None]).reshape(-1)
    dx = (xx[None] - centre[0]) / MOUTH_HW
    half = MOUTH_HH * np.clip(1 - dx**2, 0, None) ** power
    dy = yy[:, None] - centre[1]
    lips = (np.abs(dx) < 1) & (np.abs(dy) < half)
    line = lips & (np.abs(dy) < 0.8)
    colour = np.where(line[..., None], LIP * 0.4, np.where(lips[..., None], LIP, 0.0))
    cover = lips.reshape(H, 4, W, 4).mean(axis=(1, 3))
    colour = colour.reshape(H, 4, W, 4, 3).mean(axis=(1, 3))
    out = img.astype(np.float64).copy()
    near = (np.abs(np.arange(W)[None] + 0.5 - centre[0]) < MOUTH_HW + 6) & (
        np.abs(np.arange(H)[:, None] + 0.5 - centre[1]) < MOUTH_HH + 6
    )
    out[near] = (colour + (1 - cover)[..., None] * SKIN)[near]
    return cv2.GaussianBlur(out.astype(np.float32), (0, 0), sigma_px)


def test_mouth_corners_at_the_commissures_of_a_blurred_mouth(monkeypatch):
    """The lip outlines meet at the commissures; blurred, the lips' colour fades into the skin's over a few
    pixels, and Otsu's threshold (nearer the lips' colour than the skin's) put the corners inside; the corners
    of blunt lips are where the colour is halfway between the lips' just inside and the skin's, those of pointed
    lips (the outlines meeting at an angle) where the outlines, measured where the lips are wide, meet; both on
    the lips' dark line to a fraction of a pixel."""
    import datagen.landmark_refine as lr

    img, truth = _face()
    results = {}
    for power in (0.5, 1.0):
        for k, off in enumerate(((0.3, 0.2), (-0.35, 0.45), (0.1, -0.3))):
            centre = MOUTH_C + off
            face = _blurred_mouth(img, centre, power, 1.0)
            corners = np.array([centre - [MOUTH_HW, 0.0], centre + [MOUTH_HW, 0.0]])
            t = truth.copy()
            t[[48, 54]] = corners
            det = _biased(t, k)
            ref, moved = refine_landmarks(face, det)
            assert moved[[48, 54]].all()
            out_px = np.array([corners[0, 0] - ref[48, 0], ref[54, 0] - corners[1, 0]])  # + beyond the corner
            results[(power, k)] = (out_px, ref[[48, 54], 1] - centre[1])
    for (power, k), (out_px, across) in results.items():
        print(f"power {power} case {k}: beyond the commissures {np.round(out_px, 2)} px, across {np.round(across, 2)}")
        # blunt ends (measured -0.15 to -0.24 px): the half-level crossing, at the commissure; pointed ends
        # (measured -0.06 to +0.11 px): where the outlines meet (_end_from_contours), 1.5-1.6 px inside before
        # with the crossing, whose level the thin tip's blurred colour never reaches
        assert np.abs(out_px).max() <= (0.35 if power == 0.5 else 0.5), (power, k, out_px)
        assert np.abs(across).max() <= 0.3, (power, k, across)
    # the cue matters: with the threshold's crossing instead the blunt corners are well inside
    monkeypatch.setattr(lr._Score, "half_level", lambda self, start, direction: self.threshold)
    face = _blurred_mouth(img, MOUTH_C + (0.3, 0.2), 0.5, 1.0)
    t = truth.copy()
    t[[48, 54]] = [MOUTH_C + (0.3 - MOUTH_HW, 0.2), MOUTH_C + (0.3 + MOUTH_HW, 0.2)]
    ref, _ = refine_landmarks(face, _biased(t, 0))
    assert min(t[48, 0] - ref[48, 0], ref[54, 0] - t[54, 0]) < -0.4


def _eyes_with_irises(
    img: np.ndarray, centre_off: tuple[float, float], tilt_deg: float
) -> tuple[np.ndarray, np.ndarray]:
    """(``img`` with its eyes redrawn about their centres + ``centre_off``, tilted by ``tilt_deg``, each split by
    an iris of the skin's own colour wider than the opening (a dark iris on dark skin), 4×4 samples per pixel,
    blurred by 0.7 px; the drawn corners (4, 2): 36, 39, 42, 45)."""
    import cv2

    sub = (np.arange(4) + 0.5) / 4
    yy = (np.arange(H)[:, None] + sub[None]).reshape(-1)[:, None]
    xx = (np.arange(W)[:, None] + sub[None]).reshape(-1)[None]
    a = np.radians(tilt_deg)
    colour = img.astype(np.float64).repeat(4, 0).repeat(4, 1)
    py, px = np.mgrid[0:H, 0:W] + 0.5
    for cx, cy in EYES:  # the level eyes _face drew are skin again (else the opening is their union with it)
        level = ((px - cx) / EYE_HW) ** 2 + ((py - cy) / EYE_HH) ** 2 < 1
        colour[level.repeat(4, 0).repeat(4, 1)] = SKIN
    corners = []
    for cx, cy in EYES:
        cx, cy = cx + centre_off[0], cy + centre_off[1]
        du = (xx - cx) * np.cos(a) + (yy - cy) * np.sin(a)
        dv = -(xx - cx) * np.sin(a) + (yy - cy) * np.cos(a)
        opening = (du / EYE_HW) ** 2 + (dv / EYE_HH) ** 2 < 1
        colour[opening] = SCLERA
        colour[opening & (np.hypot(xx - cx, yy - cy) < EYE_HH + 1.5)] = SKIN
        end = EYE_HW * np.array([np.cos(a), np.sin(a)])
        corners += [np.array([cx, cy]) - end, np.array([cx, cy]) + end]
    out = colour.reshape(H, 4, W, 4, 3).mean(axis=(1, 3))
    return cv2.GaussianBlur(out.astype(np.float32), (0, 0), 0.7), np.array(corners)


def test_eye_corners_of_an_opening_split_by_a_skin_coloured_iris():
    """The sclera on both sides of an iris of the skin's colour are two regions; the opening is their convex hull,
    its corners on its midline with the eye's axis through them (axis_from_ends). Without the hull the region is
    half an eye, its extent is refused and the detection (1-4 px off) stays."""
    import dataclasses

    import datagen.landmark_refine as lr

    img, truth = _face()
    corner_ids = [36, 39, 42, 45]
    no_hull = tuple(dataclasses.replace(f, convex=False) if f.convex else f for f in lr.FEATURES)
    for k, (off, tilt, bound_px) in enumerate(
        (((0.3, 0.2), 0.0, 0.25), ((-0.35, 0.45), 6.0, 0.25), ((0.1, -0.3), -8.0, 0.25))
    ):
        face, corners = _eyes_with_irises(img, off, tilt)
        t = truth.copy()
        t[corner_ids] = corners
        det = _biased(t, k)
        ref, moved = refine_landmarks(face, det)
        err = np.linalg.norm(ref[corner_ids] - corners, axis=1)
        err_det = np.linalg.norm(det[corner_ids] - corners, axis=1)
        # measured 0.00-0.17 px level and tilted 6° / -8°; 0.02-0.40 px with the midline's edges at Otsu's
        # threshold (the band's mean at the corner, see _midline_at_end); the plain principal axis 0.9 / 0.55-0.7
        # / 0.04-0.39. Before the drawing erased _face's level eyes the opening was their union with the
        # tilted one, whose axis turns about half as far: 1.0-1.33 px off across the drawn eye's axis
        assert moved[36:48].all() and err.max() <= bound_px, (tilt, np.round(err, 2))
        assert err.mean() < 0.6 * err_det.mean(), (tilt, np.round(err, 2), np.round(err_det, 2))
        if k == 0:
            ref_nh, moved_nh = refine_landmarks(face, det, features=no_hull)
            err_nh = np.linalg.norm(ref_nh[corner_ids] - corners, axis=1)
            assert not moved_nh[36:48].any() or err_nh.max() > bound_px, np.round(err_nh, 2)


def _lip_line_image(bend_px: float) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """(image, region pixel centres (N, 2), t, s) of lips whose dark line rises ``bend_px`` from the middle to
    the ends as a parabola (s = bend_px (t / MOUTH_HW)², s up), the lips darkening toward the line."""
    cx, cy = MOUTH_C
    img = np.ones((H, W, 3), np.float32) * SKIN.astype(np.float32)
    x = np.arange(int(cx - MOUTH_HW), int(cx + MOUTH_HW))
    y = np.arange(int(cy - MOUTH_HH - 4), int(cy + MOUTH_HH))
    xx, yy = np.meshgrid(x + 0.5, y + 0.5)
    t, s = (xx - cx).ravel(), (cy - yy).ravel()
    line_s = bend_px * (t / MOUTH_HW) ** 2
    shade = 0.3 + 0.7 * np.clip(np.abs(s - line_s) / 6.0, 0.0, 1.0)  # darkest on the line, a 1-px valley
    img[yy.astype(int).ravel(), xx.astype(int).ravel()] = LIP * shade[:, None]
    return img, np.stack([xx.ravel(), yy.ravel()], 1), t, s


def test_lip_line_found_where_it_bends_out_of_a_fixed_band():
    from datagen.landmark_refine import _dark_line

    bend, band = 7.0, 3.5
    img, region, t, s = _lip_line_image(bend)
    line = _dark_line(img, region, t, s, 0.0, band)
    assert line is not None
    ts, ss = line
    truth = bend * (ts / MOUTH_HW) ** 2
    ends = np.abs(ts) >= MOUTH_HW - 2
    # out of reach of a band about the corners' line there: its pixels lie within ``band``, a valley's vertex
    # within 1 px of its darkest pixel
    assert truth[ends].min() > band + 1.0 + 1.0
    assert np.abs(ss - truth).max() <= 0.5, np.round(ss - truth, 2)  # measured 0.37 px


def test_lip_line_of_the_first_pass_stands_when_the_second_finds_too_few_columns():
    """Two rows of region pixels, at s = -1.5 and +1.5, the darker at +1.5: the first pass (band 2 about 0) finds
    the line at +1.5 in every column; the band about that holds one row (2 pixels a column), too few: the first
    pass's line is kept, not lost."""
    from datagen.landmark_refine import _dark_line

    img, region, t, s = _lip_line_image(0.0)
    rows = np.isin(np.round(s, 1), [-1.5, 1.5])
    region, t, s = region[rows], t[rows], s[rows]
    img = img.copy()
    ij = np.floor(region).astype(int)
    img[ij[:, 1], ij[:, 0]] = (LIP * np.where(s > 0, 0.3, 0.8)[:, None]).astype(np.float32)
    line = _dark_line(img, region, t, s, 0.0, 2.0)
    assert line is not None
    assert np.allclose(line[1], s.max()), np.unique(np.round(line[1], 2))


def _lid_points(offsets_m: dict[int, float]) -> np.ndarray:
    """(68, 3) points whose eyes lie level in the face's frame (+Y up, +Z front), the lids parabolas in x for y
    and z through the corners; lid points at a third and two thirds from corner to corner, each moved along its
    lid by ``offsets_m`` in x."""
    p = np.zeros((68, 3))
    p[:, 1] = np.linspace(0.05, -0.08, 68)  # the rest of the face: below and above, not on the eyes' line
    for lids, cx in ((((36, 37, 38, 39), (36, 41, 40, 39)), -0.032), (((42, 43, 44, 45), (42, 47, 46, 45)), 0.032)):
        for lid, sign in zip(lids, (1.0, -1.0), strict=True):
            for k, i in enumerate(lid):
                x = cx - 0.015 + 0.01 * k + offsets_m.get(i, 0.0)
                d = ((x - cx) / 0.015) ** 2
                p[i] = [x, sign * 0.006 * (1 - d), 0.003 * (1 - d)]
    return p


def test_refine_eyelids_spaces_lid_points_and_keeps_missing_or_far_ones():
    from datagen.scan_landmarks import EYELID_MAX_MOVE_EYES, refine_eyelids

    eyes_m = 0.064
    cap = EYELID_MAX_MOVE_EYES * eyes_m
    truth = _lid_points({})
    # both eyes alike (their centres stay level: the face's frame is the points'); 38 and 44 beyond the cap
    off = {37: 0.4 * cap, 40: -0.6 * cap, 38: 1.5 * cap, 43: 0.4 * cap, 46: -0.6 * cap, 44: 1.5 * cap}
    p = _lid_points(off)
    out = refine_eyelids(p)
    near = [37, 40, 43, 46]
    assert np.allclose(out[near], truth[near], atol=1e-9)  # onto the lid at the thirds
    assert np.array_equal(out[[38, 44]], p[[38, 44]])  # a move beyond the cap is not made
    untouched = [i for i in range(68) if i not in near]
    assert np.allclose(out[untouched], p[untouched], atol=1e-12)
    missing = p.copy()
    missing[41] = np.nan
    assert np.array_equal(refine_eyelids(missing), missing, equal_nan=True)
