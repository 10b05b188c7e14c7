"""Refine detected iBUG-68 landmarks on the image's own evidence: lips, eyes and brows as colour regions.

A detector's face-mesh points sit a few pixels off the features they name (MediaPipe on our renders: 2.5–3.6
mm in 2D). Where a feature is a region of its own colour on the skin — the lips (redder), the eye opening
(sclera and iris), a brow (darker hair) — its contour is found in the image and the iBUG points are put on it,
following the 300-W definitions:

- the feature's region: pixels whose CIELAB colour is far from the skin's (the median of a ring around the
  feature), split from the skin by Otsu's threshold inside a window around the detected points; the
  connected component that holds most of the detected outline; for an eye the convex hull of every component
  the outline holds (the sclera on both sides of an iris whose colour can be the skin's: a dark iris on dark
  skin split the sclera in two, the region was half an eye, the refinement refused it and the detector's
  eye points, 2-5 px off, made procedural head seed 4's crop shift 4.2 px);
- *ends* (mouth corners 48/54, eye corners 36/39 and 42/45, brow ends 17/21 and 22/26): the region's extreme
  along the feature's axis (the mean of its pixels within ``END_BAND_PX`` of the extreme), then on along the
  axis to where the score falls to halfway between the skin's and the region's own just inside the extreme
  (``END_INSIDE_PX``; the brows: to Otsu's threshold). A render's pixel filter and the texture blur the
  edge, and Otsu's threshold lies nearer the feature's score than the skin's, so its crossing is inside the
  edge (0.7 px at the commissures of the procedural heads on the 256² detection renders, 0.5 mm); a blurred
  edge is where the score is halfway. The mouth corners lie on the lips' dark line, extrapolated straight to
  the end from the stretch before it (:func:`_line_at_end`) and taken at the end found (not at the extreme
  pixels' column: on views from above the line rises toward the corners, which came out 0.2-0.6 px low), the
  line's rows found to a fraction of a pixel (:func:`_valley`) in a band that follows the line's bend; a
  pointed mouth end (the lip outlines meeting at an angle) is where the outlines meet, extrapolated from the
  columns where the lips are wide (:func:`_end_from_contours`). An eye corner lies on
  the region's midline extrapolated to the end (:func:`_midline_at_end`), and the eye's axis is the line
  through its corners (iterated from the region's principal axis): the mean of a blunt end's extreme pixels
  follows a tilted axis and tilts it further (0.9 px off across on seed 4). A brow's region is first cut where
  its upper contour leaves the brow's arch (:func:`_brow_span`: the shaded rim of the eye socket below a brow
  end scores as dark too);
- *contour* points (outer lip 49–53 / 55–59, eyelids 37/38/40/41 and 43/44/46/47, brows 18–20 / 23–25 on the
  upper contour as iBUG annotates them): at the detected point's own position along the axis, moved across
  it onto the region's boundary on the point's side;
- inner lip points 61–63 / 65–67 of a closed mouth: onto the darkest row of the lip region (the line where
  the lips meet) at their position along the axis; 60 / 64 stay where detected along the axis, on that line.

Mouth corners on a drawn mouth blurred by 1 px (tests/test_landmark_refine.py): blunt, elliptic ends 0.15-0.24
px inside, pointed ends -0.06 to +0.11 px (1.5-1.6 px inside with the half-level crossing alone). Ends between
the two (width ∝ distance ** 0.75), or pointed ends blurred by 1.5 px, are not told apart from blunt ones and
keep the crossing: 0.6-1.0 px and (five of six) 1.7-1.9 px inside (``bench/bench_commissures.py``).

Guards (otherwise the detection is kept, per feature): the two classes must be separated by at least
``MIN_SEPARATION`` pooled standard deviations, the region's extent along the axis must be within
``EXTENT_RANGE`` of the detected one, and no point may move more than ``MAX_MOVE_EYES`` inter-ocular
distances. Pure numpy + OpenCV, on any RGB image, but made for what ``datagen.scan_landmarks`` feeds it: a
scan's albedo rendered under uniform light, neutral expression, closed mouth. On a photo it is not used (on
``skimage.data.astronaut()``, an open smile with teeth and lashes, the lip line and the eye corners it finds are
no better than the detector's), and ``datagen.align`` keeps the detector's points.
"""

from __future__ import annotations

import logging
import math
from dataclasses import dataclass

import numpy as np

log = logging.getLogger(__name__)

MIN_SEPARATION = 2.0  # Otsu classes: (mean difference) / pooled std at least this
EXTENT_RANGE = (0.7, 1.4)  # region extent along the axis / detected extent
MAX_MOVE_EYES = 0.2  # largest move of a point, in inter-ocular distances
LINE_BAND_EYES = 0.06  # the lip line is searched this close (inter-ocular distances) to the region's middle
END_BAND_PX = 1.0  # the ends: mean of the region's pixels this close to its extreme along the axis
END_INSIDE_PX = 2.0  # the ends: the region's own score is the median over this far inside the extreme
LINE_FIT_EYES = 0.08  # the lip line at a corner: extrapolated from a straight fit over this long a stretch
EDGE_SEARCH_PX = 2.5  # subpixel edges: the score's threshold crossing is searched this far beyond a region pixel
END_BAND_UPPER_PX = 2.0  # ends on the upper contour (brows): its highest pixel this close to the extreme
CUT_CHECK_PX = 2.0  # an end whose pixel this far beyond it is off the (eroded) subject was cut by the silhouette
HOOK_DROP = 0.5  # brows: the region ends where its upper contour falls this many brow heights below the arch
SILHOUETTE_EYES = 0.05  # pixels this close (inter-ocular distances) to the silhouette are not searched
TOPHAT_EYES = 0.3  # dark features: the top-hat's disc, in inter-ocular distances (wider than a brow is tall)
RING_EYES = (0.18, 0.28)  # skin colour: median over pixels this far (inter-ocular distances) from the points
AXIS_ITERATIONS = 4  # axis_from_ends: at most this many passes (principal axis first, then the ends' line)
AXIS_TOLERANCE_DEG = 0.2  # ... until the ends' line turns by less than this
MIDLINE_FIT_SHARE = 0.2  # blunt ends: the midline is fitted over this share of the region's length back from an end
CONTOUR_MIN_WIDTH_PX = 6.0  # the mouth's ends: columns at least this wide are measured (_end_from_contours)
CONTOUR_MIN_COLUMNS = 5  # ... at least this many
CONTOUR_FIT_COLUMNS = 12  # ... at most this many, the nearest the end
CONTOUR_REACH_SHARE = 0.35  # ... within this share of the region's length back from an end
CONTOUR_BLUNT_POWERS = (0.35, 0.5)  # ... blunt end shapes w ∝ d ** power (1: pointed)
CONTOUR_POINTED_RATIO = 1.75  # ... the pointed shape must fit this many times better than the blunt ones
CONTOUR_MAX_EXTRAPOLATION_PX = 6.0  # ... and its root lie at most this far beyond the first wide column
CONVEX_SHARE = 0.1  # convex features: components holding this share of the main one's outline pixels join it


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
    dark: bool = False  # score = darkness against the local surround (black top-hat of L), not colour distance
    near_eyes: float = 0.12  # the region is searched this close (inter-ocular distances) to the detected points
    even: tuple[tuple[int, ...], ...] = ()  # chains end .. end whose inner points are evenly spaced along the axis
    ends_upper: bool = False  # the ends on the region's upper contour (brows), else at its middle
    convex: bool = False  # the region is the convex hull of every component the outline holds (an eye's opening)
    axis_from_ends: bool = False  # the axis is the line through the found ends (iterated), not the principal axis


def _eye(name: str, first: int) -> Feature:
    """An eye: iBUG ``first`` .. ``first`` + 5 (corner, upper lid ×2, corner, lower lid ×2)."""
    k = first
    return Feature(
        name,
        tuple(range(k, k + 6)),
        (k, k + 3),
        upper=(k + 1, k + 2),
        lower=(k + 4, k + 5),
        even=((k, k + 1, k + 2, k + 3), (k, k + 5, k + 4, k + 3)),
        convex=True,
        axis_from_ends=True,
    )


def _brow(name: str, first: int) -> Feature:
    """A brow: iBUG ``first`` .. ``first`` + 4 on its upper contour, a dark region (hair on skin)."""
    ids = tuple(range(first, first + 5))
    return Feature(
        name,
        ids,
        (ids[0], ids[-1]),
        upper=ids[1:-1],
        lab_weights=(1.0, 0.0, 0.0),
        even=(ids,),
        ends_upper=True,
        dark=True,
        near_eyes=0.2,
    )


FEATURES: tuple[Feature, ...] = (
    Feature(
        "mouth",
        tuple(range(48, 68)),
        (48, 54),
        upper=(49, 50, 51, 52, 53),
        lower=(55, 56, 57, 58, 59),
        line=(60, 61, 62, 63, 64, 65, 66, 67),
        outline=tuple(range(48, 60)),
        lab_weights=(0.0, 1.0, 1.0),
        even=((54, 55, 56, 57, 58, 59, 48),),
    ),
    *(_eye(name, first) for name, first in (("eye_right", 36), ("eye_left", 42))),
    *(_brow(name, first) for name, first in (("brow_right", 17), ("brow_left", 22))),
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


@dataclass(frozen=True)
class _Score:
    """A feature's score window (blurred colour distance or darkness), its Otsu threshold and its origin."""

    values: np.ndarray
    threshold: float
    x0: int
    y0: int
    skin: float = 0.0  # the score's median on the skin ring
    inside: float = float("nan")  # the score's median over the region

    @property
    def half(self) -> float:
        """Halfway between the skin's and the region's median score: where a blurred edge between the two is."""
        return 0.5 * (self.skin + self.inside)

    def _sample(self, start: np.ndarray, direction: np.ndarray, steps: np.ndarray) -> np.ndarray:
        """The bilinearly interpolated score at ``start`` + ``steps`` × the unit ``direction``."""
        h, w = self.values.shape
        q = start[None] + steps[:, None] * direction[None] - [self.x0 + 0.5, self.y0 + 0.5]
        x, y = np.clip(q[:, 0], 0, w - 1.001), np.clip(q[:, 1], 0, h - 1.001)
        ix, iy = np.floor(x).astype(int), np.floor(y).astype(int)
        fx, fy = x - ix, y - iy
        v = self.values
        return (
            v[iy, ix] * (1 - fx) * (1 - fy)
            + v[iy, ix + 1] * fx * (1 - fy)
            + v[iy + 1, ix] * (1 - fx) * fy
            + v[iy + 1, ix + 1] * fx * fy
        )

    def crossing(
        self, start: np.ndarray, direction: np.ndarray, max_px: float, level: float | None = None
    ) -> float | None:
        """Distance (px) from ``start`` (inside the region) along the unit ``direction`` to where the
        bilinearly interpolated score falls below ``level`` (default the threshold; linear between 0.1-px
        samples); None if it does not within ``max_px``."""
        steps = np.arange(0.0, max_px + 1e-9, 0.1)
        val = self._sample(start, direction, steps)
        level = self.threshold if level is None else level
        below = np.flatnonzero(val < level)
        if below.size == 0 or below[0] == 0:
            return None
        k = int(below[0])
        a, b = float(val[k - 1]), float(val[k])
        return float(steps[k - 1] + 0.1 * (a - level) / max(a - b, 1e-12))

    def half_level(self, start: np.ndarray, direction: np.ndarray) -> float:
        """The level halfway between the skin's score and the region's own just inside ``start`` (the median
        over ``END_INSIDE_PX`` back from it against ``direction``): where a blurred edge between the two is."""
        inside = float(np.median(self._sample(start, -direction, np.arange(0.0, END_INSIDE_PX + 1e-9, 0.1))))
        return 0.5 * (inside + self.skin)


@dataclass(frozen=True)
class _Axes:
    """A feature's region in its axis frame: its pixels lie ``t`` along the unit axis ``u`` and ``s`` across it
    (unit ``v``, toward the face's up) from the centre ``c`` (image px)."""

    t: np.ndarray
    s: np.ndarray
    c: np.ndarray
    u: np.ndarray
    v: np.ndarray


def _region(
    lab: np.ndarray,
    valid: np.ndarray,
    pts: np.ndarray,
    outline: np.ndarray,
    eyes: float,
    weights: tuple[float, float, float] = (1.0, 1.0, 1.0),
    dark: bool = False,
    near_eyes: float = 0.12,
    convex: bool = False,
) -> tuple[np.ndarray, _Score, float] | None:
    """(pixel centres (N, 2) of the feature's region, its score and threshold, separation) or None.

    The region is the connected component that holds most of the detected outline; with ``convex``, the
    convex hull of every component that holds at least ``CONVEX_SHARE`` of that one's outline pixels (an eye's
    opening: the sclera on both sides of an iris whose colour can be the skin's, which splits it in two)."""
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
    if dark:  # dark hair on skin: L below its local closing (a black top-hat) ignores smooth shading
        k = max(3, int(round(TOPHAT_EYES * eyes)) | 1)
        kernel = cv2.getStructuringElement(cv2.MORPH_ELLIPSE, (k, k))
        light = np.where(ok, win[..., 0], np.median(win[..., 0][ok]) if ok.any() else 0.0)  # no dark background
        light = np.ascontiguousarray(light, np.float32)
        dist = cv2.morphologyEx(light, cv2.MORPH_BLACKHAT, kernel)
    else:
        skin = np.median(win[ring], axis=0)
        dist = np.linalg.norm((win - skin) * np.asarray(weights, np.float32), axis=-1)
    dist = cv2.GaussianBlur(np.ascontiguousarray(dist, np.float32), (0, 0), 0.7)  # texture grain (hair, pores)
    near = ok & (r <= near_eyes)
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
    if convex:
        parts = np.isin(lab_img, np.flatnonzero(counts >= CONVEX_SHARE * counts[k]))
        yx = np.argwhere(parts)
        hull = np.zeros_like(mask)
        cv2.fillPoly(hull, [cv2.convexHull(np.ascontiguousarray(yx[:, ::-1], np.int32))], 1)
        sel = (hull > 0) & near
    values = np.where(ok, dist, 0.0)
    return px[sel], _Score(values, float(thr), x0, y0, float(np.median(dist[ring])), float(np.median(dist[sel]))), sep


def refine_landmarks(
    image: np.ndarray,
    landmarks_px: np.ndarray,
    alpha: np.ndarray | None = None,
    features: tuple[Feature, ...] = FEATURES,
) -> tuple[np.ndarray, np.ndarray]:
    """(refined (68, 2), moved (68,) bool): ``landmarks_px`` with the lips', eyes' and brows' points put on
    their regions' contours in ``image`` ((H, W, 3) RGB in [0, 1], sRGB-encoded; ``alpha`` (H, W) > 0.5 where
    the subject is). A feature whose evidence is unclear, or whose points would move more than the bound,
    keeps its detection."""
    import cv2

    lm = np.asarray(landmarks_px, np.float64)
    out = lm.copy()
    moved = np.zeros(len(lm), bool)
    lab = _lab(image)
    h, w = lab.shape[:2]
    valid = np.ones((h, w), np.uint8) if alpha is None else (np.asarray(alpha) > 0.5).astype(np.uint8)
    eyes_px = float(np.linalg.norm(lm[36:42].mean(0) - lm[42:48].mean(0)))
    rim = max(1, int(round(SILHOUETTE_EYES * eyes_px)))  # the shaded, anti-aliased rim is no feature
    valid = cv2.erode(valid, np.ones((2 * rim + 1, 2 * rim + 1), np.uint8), borderValue=1) > 0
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
        found = _region(lab, valid, pts, outline, eyes, feat.lab_weights, feat.dark, feat.near_eyes, feat.convex)
        if found is None:
            continue
        region, score, sep = found
        a, b = lm[feat.ends[0]], lm[feat.ends[1]]
        axis = b - a
        length = float(np.linalg.norm(axis))
        if length < 2.0 or sep < MIN_SEPARATION:
            log.debug("refine %s: unclear (separation %.2f)", feat.name, sep)
            continue
        u = axis / length
        if feat.ends_upper:  # brows: along = across the face's up, so "upper" is the face's up (an arch's
            pa = np.array([-up[1], up[0]])  # ends are cut across it, not across the arch's slope)
        else:  # the region's own principal axis (a tilted or bent detection does not tilt it)
            evals, evecs = np.linalg.eigh(np.cov((region - region.mean(0)).T))
            pa = evecs[:, int(np.argmax(evals))]
        u = pa if pa @ u >= 0 else -pa  # oriented like the detected ends
        c = 0.5 * (a + b)
        if feat.ends_upper:  # a brow's region can run on down the eye socket's shaded rim: cut such hooks off
            v = _across(up, u)
            keep = _brow_span((region - c) @ u, (region - c) @ v)
            region = region[keep]
            if len(region) < 8:
                continue
        extent = float(np.ptp((region - c) @ u))
        if not EXTENT_RANGE[0] <= extent / length <= EXTENT_RANGE[1]:
            log.debug("refine %s: region extent %.1f px vs %.1f detected", feat.name, extent, length)
            continue
        line_s = None
        passes = AXIS_ITERATIONS if feat.axis_from_ends else 1
        for k in range(passes):
            v = _across(up, u)
            t = (region - c) @ u
            s = (region - c) @ v
            if feat.line:  # the lips' line, searched about the region's middle
                line_s = _dark_line(image, region, t, s, float(s.mean()), LINE_BAND_EYES * eyes)
            new, cut = _ends(feat, score, _Axes(t, s, c, u, v), line_s, eyes, valid)
            if k == passes - 1:
                break
            axis = new[feat.ends[1]] - new[feat.ends[0]]  # the corners' line is the feature's axis (iBUG)
            turned = axis / max(float(np.linalg.norm(axis)), 1e-9)
            if float(turned @ u) > math.cos(math.radians(AXIS_TOLERANCE_DEG)):
                break
            u = turned
        along = {i: float((lm[i] - c) @ u) for i in feat.ids}
        for chain in feat.even:  # evenly spaced between the (refined) ends, as iBUG spaces them
            t0, t1 = float((new[chain[0]] - c) @ u), float((new[chain[-1]] - c) @ u)
            for k, i in enumerate(chain[1:-1], start=1):
                along[i] = t0 + (t1 - t0) * k / (len(chain) - 1)
        for side, group in ((1.0, feat.upper), (-1.0, feat.lower)):
            for i in group:
                ti = along[i]
                col = np.abs(t - ti) <= 0.75
                if not col.any():
                    continue
                inner = float(np.max(side * s[col]))  # the boundary pixel's centre, then the subpixel crossing
                step = score.crossing(c + u * ti + v * side * inner, side * v, EDGE_SEARCH_PX)
                new[i] = c + u * ti + v * side * (inner + (0.5 if step is None else step))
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
        for i in cut:  # an end cut by the silhouette keeps its detection and counts as not refined
            cand[i] = lm[i]
        out = cand
        moved[[i for i in new if i not in cut]] = True
    return out, moved


def _across(up: np.ndarray, u: np.ndarray) -> np.ndarray:
    """The unit direction across the axis ``u``, toward the face's ``up``."""
    v = up - (up @ u) * u
    return v / max(float(np.linalg.norm(v)), 1e-9)


def _ends(
    feat: Feature,
    score: _Score,
    ax: _Axes,
    line_s: tuple[np.ndarray, np.ndarray] | None,
    eyes: float,
    valid: np.ndarray,
) -> tuple[dict[int, np.ndarray], set[int]]:
    """The feature's two ends on its region (pixels at ``t`` along ``u`` and ``s`` along ``v`` from ``c``): ({end
    id: point}, the ends cut by the silhouette or the image edge)."""
    t, s, c, u, v = ax.t, ax.s, ax.c, ax.u, ax.v
    h, w = valid.shape
    new: dict[int, np.ndarray] = {}
    cut: set[int] = set()
    band_px = END_BAND_UPPER_PX if feat.ends_upper else END_BAND_PX
    lo_band, hi_band = t <= t.min() + band_px, t >= t.max() - band_px
    for end, band, sign in ((feat.ends[0], lo_band, -1.0), (feat.ends[1], hi_band, 1.0)):
        te = float(t[band].mean())
        if line_s is not None:  # the commissures: where the lips' line meets the region's end
            across = _line_at_end(line_s, te, sign, LINE_FIT_EYES * eyes)
        elif feat.ends_upper:
            across = float(s[band].max())
        elif feat.axis_from_ends:  # a blunt end: on the region's midline (a band's mean follows the axis' tilt)
            across = _midline_at_end(score, ax, te, sign, MIDLINE_FIT_SHARE * float(np.ptp(t)))
        else:
            across = float(s[band].mean())
        # where the score crosses the threshold beyond the extreme pixels (subpixel), then for the brows
        # the upper contour's edge there
        start = c + u * te + v * across
        level = None if feat.ends_upper else score.half_level(start, sign * u)
        step = score.crossing(start, sign * u, EDGE_SEARCH_PX, level)
        extreme, te = te, te + sign * (0.5 if step is None else step)
        if line_s is not None:  # the mouth: where its outlines meet (a pointed commissure's tip fades, above)
            met = _end_from_contours(score, ax, extreme, sign, CONTOUR_REACH_SHARE * float(np.ptp(t)))
            if met is not None:
                te = met
            across = _line_at_end(line_s, te, sign, LINE_FIT_EYES * eyes)  # the line at the end itself
        if feat.ends_upper:
            up_step = score.crossing(c + u * (te - sign * 0.5) + v * across, v, EDGE_SEARCH_PX)
            across += 0.5 if up_step is None else up_step
        new[end] = c + u * te + v * across
        beyond = np.floor(new[end] + sign * u * CUT_CHECK_PX).astype(int)
        inside = 0 <= beyond[0] < w and 0 <= beyond[1] < h and bool(valid[beyond[1], beyond[0]])
        if not inside:  # the region ends at the silhouette (or the image edge), not at the feature's end
            cut.add(end)
    return new, cut


def _column_edges(
    score: _Score,
    ax: _Axes,
    te: float,
    sign: float,
    reach: float,
    level: float | None = None,
) -> np.ndarray:
    """(K, 3) rows (t, upper edge, lower edge) of the region's 1-px columns from ``END_BAND_PX`` to ``reach`` px
    back from its end ``te`` (``sign`` -1 the low end, +1 the high end): the score's crossings of ``level``
    (default the threshold) up and down from the column's outermost pixels, to a fraction of a pixel. Columns
    without both crossings are left out."""
    t, s, c, u, v = ax.t, ax.s, ax.c, ax.u, ax.v
    rows = []
    for back in np.arange(END_BAND_PX, max(reach, END_BAND_PX) + 1e-9, 1.0):
        tc = te - sign * back
        col = np.abs(t - tc) <= 0.5
        if col.sum() < 2:
            continue
        hi, lo = float(s[col].max()), float(s[col].min())
        up = score.crossing(c + u * tc + v * hi, v, EDGE_SEARCH_PX, level)
        down = score.crossing(c + u * tc + v * lo, -v, EDGE_SEARCH_PX, level)
        if up is not None and down is not None:
            rows.append((tc, hi + up, lo - down))
    return np.array(rows).reshape(-1, 3)


def _midline_at_end(
    score: _Score,
    ax: _Axes,
    te: float,
    sign: float,
    reach: float,
) -> float:
    """The region's midline at its end ``te``: the middle of each column's edges (:func:`_column_edges`, at the
    score's half level, where the blurred edge is), a straight line fitted to them and extrapolated to the end.
    Where an end is blunt (an eye's corner seen at pixel scale) its extreme pixels along a slightly tilted axis
    lie to one side of the midline, and a new axis through them tilts further; the midline does not follow the
    axis. The band's mean where fewer than 3 columns have both edges. (At Otsu's threshold, nearer the sclera's
    score, an eye's outer pixels near its corner were already below it: one column of five had both edges, the
    band's mean was taken and the corners' line turned 0.5-0.7° less than a drawn eye tilted 6° / -8°.)"""
    t, s = ax.t, ax.s
    edges = _column_edges(score, ax, te, sign, reach, score.half)
    if len(edges) < 3:
        return float(s[np.abs(t - te) <= END_BAND_PX].mean())
    slope, icept = np.polyfit(edges[:, 0], 0.5 * (edges[:, 1] + edges[:, 2]), 1)
    return float(slope * te + icept)


def _end_from_contours(
    score: _Score,
    ax: _Axes,
    te: float,
    sign: float,
    reach: float,
) -> float | None:
    """Where a pointed end's outlines meet, or None for a blunt end (its half-level crossing stands).

    The region's width w is measured in its 1-px columns back from the extreme ``te`` (``sign`` -1 the low
    end, +1 the high end; edges at the score's half level, :func:`_column_edges`) where it is at least
    ``CONTOUR_MIN_WIDTH_PX`` wide (there a blurred band keeps its full contrast, so its half-level edges are the
    drawn ones). Near an end ``w ** (1 / power)`` is a parabola in t for the end's shape: power 1 for outlines
    meeting at an angle, 0.5 for an elliptic end, 0.35 blunter still (the procedural heads' lips). A parabola
    is fitted for each; when the pointed one fits ``CONTOUR_POINTED_RATIO`` times better than both blunt ones,
    its root (w = 0) is the end: a pointed tip's blurred score never reaches the half level, and its crossing
    lies 1.5 px inside (a drawn mouth blurred by 1 px). Shapes in between are not told apart by a dozen
    columns' widths (their misfits differ by less than the widths' noise) and keep the crossing. None also
    without ``CONTOUR_MIN_COLUMNS`` wide columns or a root within ``CONTOUR_MAX_EXTRAPOLATION_PX`` beyond the
    first of them."""
    edges = _column_edges(score, ax, te, sign, reach, score.half)
    if len(edges) == 0:
        return None
    width = edges[:, 1] - edges[:, 2]
    wide = np.flatnonzero(width >= CONTOUR_MIN_WIDTH_PX)[:CONTOUR_FIT_COLUMNS]  # the wide columns nearest the end
    if wide.size < CONTOUR_MIN_COLUMNS:
        return None
    d = sign * (edges[wide, 0] - te)  # along the axis toward the end, relative to te
    fits = {}
    for power in (*CONTOUR_BLUNT_POWERS, 1.0):
        y = width[wide] ** (1.0 / power)
        coef = np.polyfit(d, y, 2)
        fits[power] = (float(np.sqrt(np.mean((np.polyval(coef, d) - y) ** 2))) / max(float(np.ptp(y)), 1e-9), coef)
    if fits[1.0][0] * CONTOUR_POINTED_RATIO > min(fits[p][0] for p in CONTOUR_BLUNT_POWERS):
        return None
    roots = np.roots(fits[1.0][1])
    roots = roots[np.isreal(roots)].real
    first = float(d.max())
    roots = roots[(roots >= first) & (roots <= first + CONTOUR_MAX_EXTRAPOLATION_PX)]
    return te + sign * float(roots.min()) if roots.size else None


def _brow_span(t: np.ndarray, s: np.ndarray) -> np.ndarray:
    """Which pixels (along-axis ``t``, across-axis ``s`` toward the face's up) of a brow's region belong to the
    brow itself: a brow is a band whose upper contour follows an arch, so a quadratic is fitted to the upper
    contour (highest ``s`` per 1-px column) over the middle half of the region, and the brow ends, walking
    outward from the middle, at the first column whose upper contour lies more than ``HOOK_DROP`` brow heights
    (the median height of the middle columns) below the fit; the region beyond (the shading of the eye
    socket's rim below an end, which the darkness score also picks up) is dropped. (N,) bool."""
    cols = np.arange(np.floor(t.min()), np.ceil(t.max()) + 1.0)
    near = np.abs(t[None] - cols[:, None]) <= 0.5  # (columns, pixels)
    filled = near.any(axis=1)
    top = np.where(near, s[None], -np.inf).max(axis=1)
    bottom = np.where(near, s[None], np.inf).min(axis=1)
    middle = filled & (np.abs(cols - 0.5 * (t.min() + t.max())) <= 0.25 * (t.max() - t.min()))
    if middle.sum() < 5:
        return np.ones(t.shape, bool)
    height = float(np.median(top[middle] - bottom[middle]))
    arch = np.polyval(np.polyfit(cols[middle], top[middle], 2), cols)
    brow = filled & (top >= arch - HOOK_DROP * max(height, 1.0))
    centre = int(np.flatnonzero(middle)[len(np.flatnonzero(middle)) // 2])
    lo = hi = centre
    while lo > 0 and brow[lo - 1]:
        lo -= 1
    while hi < len(cols) - 1 and brow[hi + 1]:
        hi += 1
    return (t >= cols[lo] - 0.5) & (t <= cols[hi] + 0.5)


def _dark_line(
    image: np.ndarray, region: np.ndarray, t: np.ndarray, s: np.ndarray, corner_s: float, band: float
) -> tuple[np.ndarray, np.ndarray] | None:
    """The lip line: per 1-px step along the axis, the across-axis position of the darkest region pixel
    (luminance) within ``band`` of the line, to a fraction of a pixel by :func:`_valley`, smoothed; (t samples,
    s) or None. The band is centred first on the corners' line (``corner_s``), then on a parabola fitted to
    that first line: on a turned or pitched view the line bends by more than the band toward an end (4-5 px
    at the near corner of the yawed fine views), and a band about a straight line cut it off there, so the
    darkest pixels of the last columns were the band's edge and the corner came out low. Where fewer than 3
    columns have 3 pixels in the parabola's band the first line stands (None only if the first pass fails)."""
    rgb = np.asarray(image, np.float32)
    lum = rgb[..., :3] @ np.array([0.2126, 0.7152, 0.0722], np.float32)
    ij = np.floor(region).astype(np.int64)
    val = lum[ij[:, 1], ij[:, 0]]
    cols = np.arange(np.floor(t.min()), np.ceil(t.max()) + 1.0)
    centre = np.full(cols.shape, float(corner_s))
    line: tuple[list[float], list[float]] | None = None
    for _ in range(2):
        ts, ss = [], []
        for tc, sc0 in zip(cols, centre, strict=True):
            col = (np.abs(t - tc) <= 0.75) & (np.abs(s - sc0) <= band)
            if col.sum() < 3:
                continue
            vc, sc = val[col], s[col]
            k = int(np.argmin(vc))
            ts.append(tc)
            ss.append(_valley(sc, vc, float(sc[k])))
        if len(ts) < 3:  # the first pass: no line; the second: the first pass's line stands
            break
        line = (ts, ss)
        centre = np.polyval(np.polyfit(ts, ss, 2), cols)
    if line is None:
        return None
    ss_arr = np.convolve(np.pad(np.array(line[1]), 1, mode="edge"), np.ones(3) / 3.0, mode="valid")
    return np.array(line[0]), ss_arr


def _line_at_end(line: tuple[np.ndarray, np.ndarray], te: float, sign: float, reach: float) -> float:
    """The lips' line (t samples, s) at the region's end ``te`` (``sign`` -1 the low end, +1 the high end): a
    straight line fitted over ``reach`` px of the line that ends ``END_INSIDE_PX`` short of the end,
    extrapolated to it. Over the last pixels the lips blend into the skin, so the darkest pixel of a column
    there is any pixel (on a yawed view it dropped 1-2 px below the line); plain interpolation if the
    stretch has fewer than 3 samples."""
    ts, ss = line
    back = sign * (te - ts)  # px back from the end
    near = (back >= END_INSIDE_PX) & (back <= END_INSIDE_PX + reach)
    if near.sum() < 3:
        return float(np.interp(te, ts, ss))
    slope, icept = np.polyfit(ts[near], ss[near], 1)
    return float(slope * te + icept)


def _valley(s: np.ndarray, val: np.ndarray, s_min: float) -> float:
    """The bottom of a dark line across a column: the vertex of a parabola fitted (least squares) to the
    column's pixels (across-axis ``s``, luminance ``val``) within 1.6 px of its darkest one at ``s_min``; that
    pixel's ``s`` if the fit has no minimum within 1 px of it (a pixel centre alone is off by up to half a
    pixel, which at the commissures is 0.35 mm on the detection renders)."""
    near = np.abs(s - s_min) <= 1.6
    if np.unique(np.round(s[near], 1)).size < 3:
        return s_min
    a, b, _ = np.polyfit(s[near] - s_min, val[near], 2)
    if a <= 0:
        return s_min
    vertex = -b / (2.0 * a)
    return s_min + float(vertex) if abs(vertex) <= 1.0 else s_min
