"""Refine detected iBUG-68 landmarks on the image's own evidence: lips, eyes and brows as colour regions.

A detector's face-mesh points sit a few pixels off the features they name (MediaPipe on our renders: 2.5–3.6
mm in 2D). Where a feature is a region of its own colour on the skin — the lips (redder), the eye opening
(sclera and iris), a brow (darker hair) — its contour is found in the image and the iBUG points are put on it,
following the 300-W definitions:

- the feature's region: pixels whose CIELAB colour is far from the skin's (the median of a ring around the
  feature), split from the skin by Otsu's threshold inside a window around the detected points; the
  connected component that holds most of the detected outline;
- *ends* (mouth corners 48/54, eye corners 36/39 and 42/45, brow ends 17/21 and 22/26): the region's extreme
  along the feature's axis (the mean of its pixels within ``END_BAND_PX`` of the extreme);
- *contour* points (outer lip 49–53 / 55–59, eyelids 37/38/40/41 and 43/44/46/47, brows 18–20 / 23–25 on the
  upper contour as iBUG annotates them): at the detected point's own position along the axis, moved across
  it onto the region's boundary on the point's side;
- inner lip points 61–63 / 65–67 of a closed mouth: onto the darkest row of the lip region (the line where
  the lips meet) at their position along the axis; 60 / 64 stay where detected along the axis, on that line.

Guards (otherwise the detection is kept, per feature): the two classes must be separated by at least
``MIN_SEPARATION`` pooled standard deviations, the region's extent along the axis must be within
``EXTENT_RANGE`` of the detected one, and no point may move more than ``MAX_MOVE_EYES`` inter-ocular
distances. Pure numpy + OpenCV; works on any RGB image (renders and photos alike).
"""

from __future__ import annotations

import logging
from dataclasses import dataclass

import numpy as np

log = logging.getLogger(__name__)

MIN_SEPARATION = 2.0  # Otsu classes: (mean difference) / pooled std at least this
EXTENT_RANGE = (0.7, 1.4)  # region extent along the axis / detected extent
MAX_MOVE_EYES = 0.2  # largest move of a point, in inter-ocular distances
LINE_BAND_EYES = 0.04  # the lip line is searched this close (inter-ocular distances) to the corners' line
END_BAND_PX = 1.0
END_BAND_UPPER_PX = 2.0  # ends on the upper contour (brows): its highest pixel this close to the extreme  # the ends: mean of the region's pixels this close to its extreme along the axis
NEAR_EYES = 0.12  # the region is searched within this many inter-ocular distances of the detected points
RING_EYES = (0.18, 0.28)  # skin colour: median over pixels this far (inter-ocular distances) from the points


@dataclass(frozen=True)
class Feature:
    """One facial feature: its iBUG ids, the two ends (along its axis), contour points and their side."""

    name: str
    ids: tuple[int, ...]
    ends: tuple[int, int]
    upper: tuple[int, ...]  # moved onto the region's boundary on the face-up side
    lower: tuple[int, ...] = ()  # ... on the face-down side
    line: tuple[int, ...] = ()  # onto the region's darkest row (a closed mouth's lip line)
    outline: tuple[int, ...] = ()  # the detected points that outline the region (default: ids)
    lab_weights: tuple[float, float, float] = (1.0, 1.0, 1.0)  # CIELAB L, a, b weights of the colour distance
    even: tuple[tuple[int, ...], ...] = ()  # chains end .. end whose inner points are evenly spaced along the axis
    ends_upper: bool = False  # the ends on the region's upper contour (brows), else at its middle


FEATURES: tuple[Feature, ...] = (
    Feature("mouth", tuple(range(48, 68)), (48, 54), upper=(49, 50, 51, 52, 53), lower=(55, 56, 57, 58, 59),
            line=(60, 61, 62, 63, 64, 65, 66, 67), outline=tuple(range(48, 60)), lab_weights=(0.0, 1.0, 1.0),
            even=((54, 55, 56, 57, 58, 59, 48),)),
    Feature("eye_right", tuple(range(36, 42)), (36, 39), upper=(37, 38), lower=(40, 41),
            even=((36, 37, 38, 39), (36, 41, 40, 39))),
    Feature("eye_left", tuple(range(42, 48)), (42, 45), upper=(43, 44), lower=(46, 47),
            even=((42, 43, 44, 45), (42, 47, 46, 45))),
    Feature("brow_right", tuple(range(17, 22)), (17, 21), upper=(18, 19, 20), lab_weights=(1.0, 0.0, 0.0),
            even=((17, 18, 19, 20, 21),), ends_upper=True),
    Feature("brow_left", tuple(range(22, 27)), (22, 26), upper=(23, 24, 25), lab_weights=(1.0, 0.0, 0.0),
            even=((22, 23, 24, 25, 26),), ends_upper=True),
)


def _lab(image: np.ndarray) -> np.ndarray:
    import cv2

    rgb = np.clip(np.asarray(image, np.float32), 0.0, 1.0)
    if rgb.ndim == 2:
        rgb = np.repeat(rgb[..., None], 3, axis=2)
    return cv2.cvtColor(np.ascontiguousarray(rgb[..., :3]), cv2.COLOR_RGB2LAB)


def _otsu(values: np.ndarray) -> tuple[float, float]:
    """(threshold, separation = mean difference / pooled std) of 1D values."""
    v = np.sort(np.asarray(values, np.float64))
    n = v.size
    if n < 8:
        return float("nan"), 0.0
    c = np.cumsum(v)
    c2 = np.cumsum(v * v)
    k = np.arange(1, n)
    m0 = c[:-1] / k
    m1 = (c[-1] - c[:-1]) / (n - k)
    between = k * (n - k) * (m1 - m0) ** 2
    i = int(np.argmax(between))
    n0, n1 = i + 1, n - i - 1
    var0 = c2[i] / n0 - m0[i] ** 2
    var1 = (c2[-1] - c2[i]) / n1 - m1[i] ** 2
    pooled = np.sqrt(max((n0 * var0 + n1 * var1) / n, 1e-12))
    return float(0.5 * (v[i] + v[i + 1])), float((m1[i] - m0[i]) / pooled)


def _region(lab: np.ndarray, valid: np.ndarray, pts: np.ndarray, outline: np.ndarray, eyes: float,
            weights: tuple[float, float, float] = (1.0, 1.0, 1.0)) -> tuple[np.ndarray, np.ndarray, float] | None:
    """(pixel centres (N, 2) of the feature's region, its distance-from-skin image, separation) or None."""
    import cv2

    h, w = lab.shape[:2]
    reach = RING_EYES[1] * eyes
    lo, hi = pts.min(0) - reach - 1, pts.max(0) + reach + 2
    x0, x1 = int(max(lo[0], 0)), int(min(hi[0], w))
    y0, y1 = int(max(lo[1], 0)), int(min(hi[1], h))
    if x1 - x0 < 5 or y1 - y0 < 5:
        return None
    yy, xx = np.mgrid[y0:y1, x0:x1]
    px = np.stack([xx + 0.5, yy + 0.5], axis=-1)
    # distance of each pixel to the nearest detected point, in inter-ocular distances: the ring is skin
    r = np.min(np.linalg.norm(px[..., None, :] - pts[None, None], axis=-1), axis=-1) / eyes
    win = lab[y0:y1, x0:x1]
    ok = valid[y0:y1, x0:x1]
    ring = ok & (r >= RING_EYES[0]) & (r <= RING_EYES[1])
    if ring.sum() < 8:
        return None
    skin = np.median(win[ring], axis=0)
    dist = np.linalg.norm((win - skin) * np.asarray(weights, np.float32), axis=-1)
    dist = cv2.GaussianBlur(np.ascontiguousarray(dist, np.float32), (0, 0), 0.7)  # texture grain (hair, pores)
    near = ok & (r <= NEAR_EYES)
    thr, sep = _otsu(dist[near])
    if not np.isfinite(thr):
        return None
    mask = (near & (dist > thr)).astype(np.uint8)
    mask = cv2.morphologyEx(mask, cv2.MORPH_CLOSE, np.ones((3, 3), np.uint8)) & near.astype(np.uint8)
    n, lab_img = cv2.connectedComponents(mask, connectivity=8)
    if n <= 1:
        return None
    poly = np.zeros_like(mask)
    ol = np.round(outline - [x0 + 0.5, y0 + 0.5]).astype(np.int32)
    if len(ol) >= 3:
        cv2.fillPoly(poly, [cv2.convexHull(ol)], 1)
    cv2.polylines(poly, [ol], False, 1, thickness=max(1, int(round(0.08 * eyes))))
    counts = np.bincount(lab_img[poly > 0].ravel(), minlength=n)
    counts[0] = 0
    k = int(np.argmax(counts))
    if counts[k] == 0:
        return None
    sel = lab_img == k
    return px[sel], np.where(ok, dist, 0.0), sep


def refine_landmarks(image: np.ndarray, landmarks_px: np.ndarray, alpha: np.ndarray | None = None,
                     features: tuple[Feature, ...] = FEATURES) -> tuple[np.ndarray, np.ndarray]:
    """(refined (68, 2), moved (68,) bool): ``landmarks_px`` with the lips', eyes' and brows' points put on
    their regions' contours in ``image`` ((H, W, 3) RGB in [0, 1], sRGB-encoded; ``alpha`` (H, W) > 0.5 where
    the subject is). A feature whose evidence is unclear, or whose points would move more than the bound,
    keeps its detection."""
    lm = np.asarray(landmarks_px, np.float64)
    out = lm.copy()
    moved = np.zeros(len(lm), bool)
    lab = _lab(image)
    h, w = lab.shape[:2]
    valid = np.ones((h, w), bool) if alpha is None else np.asarray(alpha) > 0.5
    eyes = float(np.linalg.norm(lm[36:42].mean(0) - lm[42:48].mean(0)))
    if eyes <= 1.0:
        return out, moved
    up = lm[36:48].mean(0) - 0.5 * (lm[48] + lm[54])
    up /= max(float(np.linalg.norm(up)), 1e-9)
    max_move = MAX_MOVE_EYES * eyes
    for feat in features:
        ids = np.array(feat.ids)
        pts = lm[ids]
        outline = lm[np.array(feat.outline or feat.ids)]
        found = _region(lab, valid, pts, outline, eyes, feat.lab_weights)
        if found is None:
            continue
        region, _, sep = found
        a, b = lm[feat.ends[0]], lm[feat.ends[1]]
        axis = b - a
        length = float(np.linalg.norm(axis))
        if length < 2.0 or sep < MIN_SEPARATION:
            log.debug("refine %s: unclear (separation %.2f)", feat.name, sep)
            continue
        u = axis / length
        # the region's own principal axis (a tilted or bent detection does not tilt it), oriented like the ends
        evals, evecs = np.linalg.eigh(np.cov((region - region.mean(0)).T))
        pa = evecs[:, int(np.argmax(evals))]
        u = pa if pa @ u >= 0 else -pa
        v = up - (up @ u) * u  # across the axis, toward the face's up
        v /= max(float(np.linalg.norm(v)), 1e-9)
        c = 0.5 * (a + b)
        t = (region - c) @ u
        s = (region - c) @ v
        extent = float(t.max() - t.min())
        if not EXTENT_RANGE[0] <= extent / length <= EXTENT_RANGE[1]:
            log.debug("refine %s: region extent %.1f px vs %.1f detected", feat.name, extent, length)
            continue
        new = {}
        band = END_BAND_UPPER_PX if feat.ends_upper else END_BAND_PX
        lo_band, hi_band = t <= t.min() + band, t >= t.max() - band
        for end, band in ((feat.ends[0], lo_band), (feat.ends[1], hi_band)):
            across = float(s[band].max()) + 0.5 if feat.ends_upper else float(s[band].mean())
            new[end] = c + u * t[band].mean() + v * across
        along = {i: float((lm[i] - c) @ u) for i in feat.ids}
        for chain in feat.even:  # evenly spaced between the (refined) ends, as iBUG spaces them
            t0, t1 = float((new[chain[0]] - c) @ u), float((new[chain[-1]] - c) @ u)
            for k, i in enumerate(chain[1:-1], start=1):
                along[i] = t0 + (t1 - t0) * k / (len(chain) - 1)
        line_s = None
        if feat.line:
            corner_s = 0.5 * float((new[feat.ends[0]] - c) @ v + (new[feat.ends[1]] - c) @ v)
            line_s = _dark_line(image, region, t, s, corner_s, LINE_BAND_EYES * eyes)
        for side, group in ((1.0, feat.upper), (-1.0, feat.lower)):
            for i in group:
                ti = along[i]
                col = np.abs(t - ti) <= 0.75
                if not col.any():
                    continue
                edge = float(np.max(side * s[col])) + 0.5  # the outer edge of the boundary pixel
                new[i] = c + u * ti + v * side * edge
        if line_s is not None:
            for i in feat.line:
                ti = along[i]
                if i in (60, 64):  # inner corners: on the line, where detected along it
                    ti = float(np.clip(ti, t.min(), t.max()))
                new[i] = c + u * ti + v * float(np.interp(ti, line_s[0], line_s[1]))
        cand = out.copy()
        for i, p in new.items():
            cand[i] = p
        if np.max(np.linalg.norm(cand[ids] - lm[ids], axis=1)) > max_move:
            log.debug("refine %s: a point would move more than %.1f px; kept", feat.name, max_move)
            continue
        out = cand
        moved[list(new)] = True
    return out, moved


def _dark_line(image: np.ndarray, region: np.ndarray, t: np.ndarray, s: np.ndarray, corner_s: float,
               band: float) -> tuple[np.ndarray, np.ndarray] | None:
    """The lip line: per 1-px step along the axis, the across-axis position of the darkest region pixel
    (luminance) within ``band`` of the corners' line (``corner_s``), smoothed; (t samples, s) or None."""
    rgb = np.asarray(image, np.float32)
    lum = rgb[..., :3] @ np.array([0.2126, 0.7152, 0.0722], np.float32)
    ij = np.floor(region).astype(np.int64)
    val = lum[ij[:, 1], ij[:, 0]]
    ts, ss = [], []
    for tc in np.arange(np.floor(t.min()), np.ceil(t.max()) + 1.0):
        col = (np.abs(t - tc) <= 0.75) & (np.abs(s - corner_s) <= band)
        if col.sum() < 3:
            continue
        k = np.argmin(val[col])
        ts.append(tc)
        ss.append(float(s[col][k]))
    if len(ts) < 3:
        return None
    ss_arr = np.convolve(np.pad(np.array(ss), 1, mode="edge"), np.ones(3) / 3.0, mode="valid")
    return np.array(ts), ss_arr
