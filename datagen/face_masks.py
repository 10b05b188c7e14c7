"""Skin masks from 68 iBUG landmarks: face region minus eyes, brows, lips and nostrils (pure numpy + cv2).

Used for OLAT frames and real photos (scans use their rendered UV skin mask).  All sizes scale with the
face: ``d`` = distance between the eye centres (means of iBUG 36-41 / 42-47), ``up`` = unit vector from the
mouth centre (48, 54) towards the eye centre (the face's up direction in the image, so rotated faces work).

Polygons (landmark indices are iBUG 68, coordinates continuous pixels, docs/conventions.md):
- face region: jaw contour 0..16 (ear to ear via the chin), then the brows 26..17 lifted by
  ``forehead_scale * |eye-mouth|`` along ``up`` (forehead extension; outer brow points 17 / 26 are also
  pushed 0.1 d outwards so the temples are covered);
- eyes (holes): each eye contour 36-41 / 42-47 scaled about its centroid by 1.4 across and 2.2 along
  ``up`` (lids and lashes), then grown by ``margin * d``;
- brows (holes): a band around each brow polyline 17-21 / 22-26, from 0.12 d above to 0.10 d below it;
- lips (hole): the outer lip polygon 48-59 grown by ``margin * d``;
- nostrils (hole): a band on the lower nose 31-35 from 0.16 d above to 0.04 d below it (alar wings and
  nostril openings).
The result is optionally intersected (pixel-wise minimum) with a provided matte (H, W) in [0, 1]. As in the
paper's FaceOLAT files, the face mask is hard where it borders hair or the holes and soft where it meets the
silhouette, where the matte is soft: ``feather`` gives mattes the paper's edge (a Gaussian of 1.5 px at
512 px, :data:`PAPER_FEATHER_PX_AT_512`; their edges read 0, 63, 124, 192, 236, 252, 255). See docs/alignment.md.
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np

from datagen.align import check_landmarks

_SHIFT = 4  # cv2.fillPoly sub-pixel bits
PAPER_FEATHER_PX_AT_512 = 1.5  # silhouette edge of the paper's align_mask(_face) files


@dataclass(frozen=True)
class MaskParams:
    """Tunable sizes, relative to the eye distance d / eye-mouth distance (dimensionless)."""

    forehead_scale: float = 0.9
    margin: float = 0.04
    eye_scale_across: float = 1.4
    eye_scale_up: float = 2.2
    brow_above: float = 0.12
    brow_below: float = 0.10
    nostril_above: float = 0.16
    nostril_below: float = 0.04


def _frame(lm: np.ndarray) -> tuple[float, np.ndarray, float]:
    eyes = np.stack([lm[36:42].mean(0), lm[42:48].mean(0)])
    d = float(np.hypot(*(eyes[1] - eyes[0])))
    mouth = 0.5 * (lm[48] + lm[54])
    v = eyes.mean(0) - mouth
    m = float(np.hypot(*v))
    if d < 1e-6 or m < 1e-6:
        raise ValueError("degenerate landmarks (eyes or mouth coincide)")
    return d, v / m, m


def _fill(mask: np.ndarray, poly: np.ndarray, value: int) -> None:
    """Fill a polygon given in continuous coordinates (cv2 samples pixel centres at integers)."""
    pts = np.round((np.asarray(poly, np.float64) - 0.5) * (1 << _SHIFT)).astype(np.int32)
    cv2.fillPoly(mask, [pts.reshape(-1, 1, 2)], int(value), lineType=cv2.LINE_8, shift=_SHIFT)


def _grow(poly: np.ndarray, amount_px: float) -> np.ndarray:
    """Push each vertex away from the centroid by ``amount_px`` (a cheap offset for convex-ish polygons)."""
    c = poly.mean(0)
    r = poly - c
    n = np.linalg.norm(r, axis=1, keepdims=True)
    return c + r * (1.0 + amount_px / np.maximum(n, 1e-9))


def _band(polyline: np.ndarray, up: np.ndarray, above_px: float, below_px: float) -> np.ndarray:
    return np.concatenate([polyline + up * above_px, (polyline - up * below_px)[::-1]])


def face_polygons(landmarks: np.ndarray, params: MaskParams | None = None) -> dict[str, list[np.ndarray]]:
    """The polygons (continuous pixel coordinates) that make up the mask: {'face': [...], 'holes': [...]}."""
    p = params or MaskParams()
    lm = check_landmarks(landmarks)
    d, up, m = _frame(lm)
    across = np.array([-up[1], up[0]])  # perpendicular to up
    if np.dot(lm[16] - lm[0], across) < 0:
        across = -across  # points from image-left jaw end to image-right one
    brows = lm[17:27][::-1] + up * (p.forehead_scale * m)
    brows[0] += across * 0.1 * d  # point 26 (image-right outer brow)
    brows[-1] -= across * 0.1 * d  # point 17
    face = np.concatenate([lm[0:17], brows])
    holes = []
    for sl in (slice(36, 42), slice(42, 48)):
        e = lm[sl]
        c = e.mean(0)
        r = e - c
        ru, ra = r @ up, r @ across
        scaled = c + np.outer(ru * p.eye_scale_up, up) + np.outer(ra * p.eye_scale_across, across)
        holes.append(_grow(scaled, p.margin * d))
    for sl in (slice(17, 22), slice(22, 27)):
        holes.append(_band(lm[sl], up, p.brow_above * d, p.brow_below * d))
    holes.append(_grow(lm[48:60], p.margin * d))
    holes.append(_band(lm[31:36], up, p.nostril_above * d, p.nostril_below * d))
    return {"face": [face], "holes": holes}


def face_region_mask(landmarks: np.ndarray, shape_px: tuple[int, int], params: MaskParams | None = None) -> np.ndarray:
    """(H, W) float32 {0, 1}: the face polygon only (no holes)."""
    polys = face_polygons(landmarks, params)
    mask = np.zeros(tuple(int(v) for v in shape_px), np.uint8)
    for poly in polys["face"]:
        _fill(mask, poly, 1)
    return mask.astype(np.float32)


def feather(mask: np.ndarray, sigma_px: float) -> np.ndarray:
    """A soft edge: ``mask`` (H, W) blurred by a Gaussian of standard deviation ``sigma_px`` (0: unchanged)."""
    m = np.asarray(mask, np.float32)
    if sigma_px <= 0:
        return m
    return np.clip(cv2.GaussianBlur(m, (0, 0), sigmaX=float(sigma_px), borderType=cv2.BORDER_REPLICATE), 0.0, 1.0)


def enclosed_holes(mask: np.ndarray, threshold: float = 0.5) -> np.ndarray:
    """(H, W) bool: the pixels of ``mask`` below ``threshold`` that are fully enclosed by the mask, i.e. in a
    4-connected component of ``mask < threshold`` that does not reach the image border (the holes that
    morphological hole filling closes; the foreground is 8-connected)."""
    background = (np.asarray(mask) < threshold).astype(np.uint8)
    _, labels = cv2.connectedComponents(background, connectivity=4)
    border = np.unique(np.concatenate([labels[0], labels[-1], labels[:, 0], labels[:, -1]]))
    return (background == 1) & ~np.isin(labels, border)


def fill_holes(mask: np.ndarray, threshold: float = 0.5) -> np.ndarray:
    """``mask`` (H, W) float32 with its :func:`enclosed_holes` set to 1."""
    out = np.array(mask, np.float32)
    out[enclosed_holes(out, threshold)] = 1.0
    return out


def paper_feather_px(size_px: int) -> float:
    """The feather of the paper's face masks at an output size of ``size_px``."""
    return PAPER_FEATHER_PX_AT_512 * size_px / 512.0


def matte_2d(matte: np.ndarray, shape_px: tuple[int, int]) -> np.ndarray:
    """A foreground matte as (H, W) float32 (the first channel of an (H, W, C) one); its shape must be
    ``shape_px``."""
    mt = np.asarray(matte, np.float32)
    if mt.ndim == 3:
        mt = mt[..., 0]
    if mt.shape != tuple(shape_px):
        raise ValueError(f"matte is {mt.shape}, image is {tuple(shape_px)}")
    return mt


def skin_mask(
    landmarks: np.ndarray,
    shape_px: tuple[int, int],
    matte: np.ndarray | None = None,
    params: MaskParams | None = None,
) -> np.ndarray:
    """(H, W) float32 skin mask in [0, 1]: face region minus eyes, brows, lips, nostrils; optionally
    intersected (minimum) with ``matte`` (H, W) in [0, 1]."""
    h, w = int(shape_px[0]), int(shape_px[1])
    polys = face_polygons(landmarks, params)
    mask = np.zeros((h, w), np.uint8)
    for poly in polys["face"]:
        _fill(mask, poly, 1)
    for poly in polys["holes"]:
        _fill(mask, poly, 0)
    out = mask.astype(np.float32)
    if matte is not None:
        out = np.minimum(out, np.clip(matte_2d(matte, (h, w)), 0.0, 1.0))
    return out


def iou(a: np.ndarray, b: np.ndarray) -> float:
    """Intersection over union of two masks thresholded at 0.5."""
    aa, bb = np.asarray(a) > 0.5, np.asarray(b) > 0.5
    union = np.logical_or(aa, bb).sum()
    return float(np.logical_and(aa, bb).sum() / union) if union else 1.0
