"""FFHQ-style face alignment from 68 iBUG landmarks (pure math + OpenCV warps).

The crop is the one of FFHQ's ``recreate_aligned_images`` (and of the paper's public code, which adds
``border_scale``): eye centres are the means of iBUG points 36-41 and 42-47, the mouth corners are points
48 and 54, and

    x = e2e - rot90(e2m);  x /= |x|;  x *= max(2.0 |e2e|, 1.8 |e2m|);  y = rot90(x)
    c = eye_avg + 0.1 e2m;  x, y *= border_scale
    quad = [c - x - y, c - x + y, c + x + y, c + x - y]

with ``rot90(v) = (-v_y, v_x)`` (``np.flipud(v) * [-1, 1]``).  The quad corners are, in that order, the
output's top-left, bottom-left, bottom-right and top-right corners (PIL's ``Image.QUAD`` order).

Pixel convention (docs/conventions.md): *continuous* image coordinates, pixel (0, 0) is the top-left pixel
and its centre is at (0.5, 0.5).  Landmarks, quads and the stored 3x3 matrix ``raw_to_aligned`` all use these
coordinates: a raw point p (continuous) lands at ``H @ [p, 1]`` (continuous) in the aligned S x S image, whose
corners are (0, 0) and (S, S).  OpenCV's warps index pixel centres at integers; the conversion is done here
and nowhere else (``_to_cv``).  See docs/alignment.md.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import cv2
import numpy as np

DEFAULT_SIZE_PX = 512
DEFAULT_BORDER_SCALE = 0.85

# iBUG 68 index groups used by the crop.
LEFT_EYE = tuple(range(36, 42))  # image-left eye (the subject's right eye)
RIGHT_EYE = tuple(range(42, 48))
MOUTH_LEFT = 48
MOUTH_RIGHT = 54


@dataclass(frozen=True)
class Alignment:
    """One alignment: the crop quad and the homography raw -> aligned (continuous pixel coordinates).

    ``quad_px``: (4, 2) float64, corners in the raw image (TL, BL, BR, TR of the output).
    ``raw_to_aligned``: (3, 3) float64 homography; ``aligned_to_raw`` is its inverse.
    ``size_px``: output side S; ``raw_shape_px``: (H, W) of the raw image (for warping back).
    """

    quad_px: np.ndarray
    raw_to_aligned: np.ndarray
    size_px: int
    border_scale: float
    raw_shape_px: tuple[int, int]

    @property
    def aligned_to_raw(self) -> np.ndarray:
        return np.linalg.inv(self.raw_to_aligned)

    def to_json(self) -> dict:
        return {
            "quad_px": np.asarray(self.quad_px, float).tolist(),
            "raw_to_aligned": np.asarray(self.raw_to_aligned, float).tolist(),
            "size_px": int(self.size_px),
            "border_scale": float(self.border_scale),
            "raw_shape_px": [int(v) for v in self.raw_shape_px],
        }

    @classmethod
    def from_json(cls, d: dict) -> Alignment:
        keys = {"quad_px", "raw_to_aligned", "size_px", "border_scale", "raw_shape_px"}
        unknown = set(d) - keys
        if unknown or keys - set(d):
            raise ValueError(f"alignment record: unknown keys {sorted(unknown)}, missing {sorted(keys - set(d))}")
        return cls(
            quad_px=np.asarray(d["quad_px"], float).reshape(4, 2),
            raw_to_aligned=np.asarray(d["raw_to_aligned"], float).reshape(3, 3),
            size_px=int(d["size_px"]),
            border_scale=float(d["border_scale"]),
            raw_shape_px=(int(d["raw_shape_px"][0]), int(d["raw_shape_px"][1])),
        )


def _rot90(v: np.ndarray) -> np.ndarray:
    return np.array([-v[1], v[0]], dtype=np.float64)


def check_landmarks(landmarks: np.ndarray) -> np.ndarray:
    """Validate a (68, 2) landmark array (continuous pixel coordinates); returns float64."""
    lm = np.asarray(landmarks, dtype=np.float64)
    if lm.shape != (68, 2):
        raise ValueError(f"expected (68, 2) iBUG landmarks, got shape {lm.shape}")
    if not np.all(np.isfinite(lm)):
        raise ValueError("landmarks contain NaN or inf")
    return lm


def ffhq_quad(landmarks: np.ndarray, border_scale: float = DEFAULT_BORDER_SCALE) -> np.ndarray:
    """The FFHQ crop quad (4, 2) float64 from 68 iBUG landmarks (continuous pixel coordinates)."""
    lm = check_landmarks(landmarks)
    if not border_scale > 0:
        raise ValueError(f"border_scale must be > 0, got {border_scale}")
    eye_left = lm[list(LEFT_EYE)].mean(axis=0)
    eye_right = lm[list(RIGHT_EYE)].mean(axis=0)
    eye_avg = 0.5 * (eye_left + eye_right)
    e2e = eye_right - eye_left
    mouth_avg = 0.5 * (lm[MOUTH_LEFT] + lm[MOUTH_RIGHT])
    e2m = mouth_avg - eye_avg
    x = e2e - _rot90(e2m)
    norm = np.hypot(*x)
    if norm < 1e-9:
        raise ValueError("degenerate landmarks: eye-to-eye and eye-to-mouth vectors cancel")
    x = x / norm * max(np.hypot(*e2e) * 2.0, np.hypot(*e2m) * 1.8)
    y = _rot90(x)
    c = eye_avg + 0.1 * e2m
    x = x * border_scale
    y = y * border_scale
    return np.stack([c - x - y, c - x + y, c + x + y, c + x - y])


def output_corners(size_px: int) -> np.ndarray:
    """The aligned image's corners matching the quad order (TL, BL, BR, TR), continuous coordinates."""
    s = float(size_px)
    return np.array([[0.0, 0.0], [0.0, s], [s, s], [s, 0.0]])


def quad_homography(quad_px: np.ndarray, size_px: int) -> np.ndarray:
    """3x3 homography mapping the quad's corners onto the S x S output corners (continuous coords)."""
    src = np.asarray(quad_px, np.float64).reshape(4, 2)
    dst = output_corners(size_px)
    # Direct linear solve (8 unknowns, h33 = 1): exact for 4 points, float64 (cv2 works in float32 inputs).
    a = np.zeros((8, 8))
    b = np.zeros(8)
    for i, ((x, y), (u, v)) in enumerate(zip(src, dst, strict=True)):
        a[2 * i] = [x, y, 1, 0, 0, 0, -u * x, -u * y]
        a[2 * i + 1] = [0, 0, 0, x, y, 1, -v * x, -v * y]
        b[2 * i], b[2 * i + 1] = u, v
    h = np.linalg.solve(a, b)
    return np.append(h, 1.0).reshape(3, 3)


def transform_points(matrix: np.ndarray, points: np.ndarray) -> np.ndarray:
    """Apply a 3x3 homography to (N, 2) points (continuous coordinates); returns (N, 2) float64."""
    p = np.asarray(points, np.float64).reshape(-1, 2)
    ph = np.c_[p, np.ones(len(p))] @ np.asarray(matrix, np.float64).T
    return ph[:, :2] / ph[:, 2:3]


def compute_alignment(
    landmarks: np.ndarray,
    raw_shape_px: tuple[int, int],
    size_px: int = DEFAULT_SIZE_PX,
    border_scale: float = DEFAULT_BORDER_SCALE,
) -> Alignment:
    """Alignment for one face: quad and homography. ``raw_shape_px`` is the raw image's (H, W)."""
    if int(size_px) < 8:
        raise ValueError(f"size_px must be >= 8, got {size_px}")
    quad = ffhq_quad(landmarks, border_scale)
    h = quad_homography(quad, size_px)
    return Alignment(quad, h, int(size_px), float(border_scale), (int(raw_shape_px[0]), int(raw_shape_px[1])))


def corner_displacement_px(reference: Alignment, other: Alignment) -> float:
    """How far ``other``'s aligned crop is from ``reference``'s, in aligned pixels: the largest distance of
    ``other``'s crop corners (its quad in the raw image), mapped into ``reference``'s aligned frame, from that
    frame's corners. 0 for the same crop; both alignments must be of the same raw image."""
    corners = transform_points(reference.raw_to_aligned, other.quad_px)
    return float(np.max(np.linalg.norm(corners - output_corners(reference.size_px), axis=1)))


def _to_cv(matrix: np.ndarray) -> np.ndarray:
    """Continuous-coordinate homography -> OpenCV's integer-centre convention (index = continuous - 0.5)."""
    t_in = np.array([[1, 0, 0.5], [0, 1, 0.5], [0, 0, 1]], np.float64)
    t_out = np.array([[1, 0, -0.5], [0, 1, -0.5], [0, 0, 1]], np.float64)
    return t_out @ np.asarray(matrix, np.float64) @ t_in


def _scale(sx: float, sy: float) -> np.ndarray:
    return np.diag([sx, sy, 1.0])


def _prefilter_size(shape_px: tuple[int, int], m: np.ndarray) -> tuple[tuple[int, int] | None, np.ndarray]:
    """When the warp ``m`` shrinks an image of ``shape_px`` (H, W) by more than 1.5x: the (W, H) to reduce it to by
    area averaging first and the matrix from that reduced image; else ``(None, m)``."""
    # Local scale of the warp at the image centre (Jacobian of the homography): raw px per output px.
    h_in, w_in = shape_px
    cx, cy = w_in / 2.0, h_in / 2.0
    pts = transform_points(m, np.array([[cx, cy], [cx + 1, cy], [cx, cy + 1]]))
    out_per_in = max(np.hypot(*(pts[1] - pts[0])), np.hypot(*(pts[2] - pts[0])))
    shrink = 1.0 / max(out_per_in, 1e-12)
    if shrink <= 1.5:
        return None, m
    new_w, new_h = max(1, int(round(w_in / shrink))), max(1, int(round(h_in / shrink)))
    return (new_w, new_h), m @ _scale(w_in / new_w, h_in / new_h)  # small continuous -> raw continuous -> aligned


def warp_image(
    image: np.ndarray,
    matrix: np.ndarray,
    out_shape_px: tuple[int, int],
    *,
    is_mask: bool = False,
    border_value: float = 0.0,
    prefilter: bool = True,
) -> np.ndarray:
    """Warp ``image`` (H, W[, C]) with the homography ``matrix`` (continuous coords) to ``out_shape_px`` (H, W).

    Images use cubic interpolation, masks nearest.  When ``prefilter`` and the warp shrinks the image by more
    than 1.5x (the role of FFHQ's "shrink" step), the image is first reduced by area averaging to about the
    output's scale so that cubic sampling does not alias; the matrix is adjusted exactly for the rounded size.  dtype is preserved
    (float images may overshoot [0, 1] slightly with cubic: that is left to the caller).
    """
    img = np.asarray(image)
    if img.ndim not in (2, 3):
        raise ValueError(f"expected (H, W) or (H, W, C) image, got shape {img.shape}")
    if img.dtype == np.bool_:
        img = img.astype(np.uint8)
    m = np.asarray(matrix, np.float64)
    if not is_mask and prefilter:
        reduced, m = _prefilter_size(img.shape[:2], m)
        if reduced is not None:
            img = cv2.resize(img, reduced, interpolation=cv2.INTER_AREA)
    flags = cv2.INTER_NEAREST if is_mask else cv2.INTER_CUBIC
    h_out, w_out = int(out_shape_px[0]), int(out_shape_px[1])
    src = img
    squeeze = False
    if src.ndim == 3 and src.shape[2] > 4:
        raise ValueError(f"at most 4 channels supported, got {src.shape[2]}")
    if src.ndim == 3 and src.shape[2] == 1:
        src, squeeze = src[..., 0], True
    out = cv2.warpPerspective(
        np.ascontiguousarray(src),
        _to_cv(m),
        (w_out, h_out),
        flags=flags,
        borderMode=cv2.BORDER_CONSTANT,
        borderValue=(border_value,) * 4,
    )
    return out[..., None] if squeeze else out


def align_image(image: np.ndarray, alignment: Alignment, *, is_mask: bool = False) -> np.ndarray:
    """Warp a raw image (or mask, nearest) into the S x S aligned frame."""
    h, w = np.asarray(image).shape[:2]
    if (h, w) != tuple(alignment.raw_shape_px):
        raise ValueError(f"image is {h}x{w} but the alignment was computed for {alignment.raw_shape_px}")
    s = alignment.size_px
    return warp_image(image, alignment.raw_to_aligned, (s, s), is_mask=is_mask)


_TAB_BITS = 5  # OpenCV's INTER_BITS: remap positions are kept in 1/32 pixel
_TAB_SIZE = 1 << _TAB_BITS
_REMAP_CHANNELS = 4  # planes remapped together: OpenCV computes a position's cubic weights once for 4 channels


@dataclass(frozen=True, eq=False)  # array fields: compared by identity
class PlaneWarp:
    """:func:`align_image`'s warp of one alignment, prepared once for many planes (an OLAT stack's 3 N): the
    area prefilter's size and the fixed-point sampling map that ``cv2.warpPerspective`` would compute for
    every call, so that 4 planes at a time are interleaved once, area-averaged by one ``cv2.resize`` and
    sampled by one ``cv2.remap`` (OpenCV's position and weight work is then shared by 4 channels).

    ``reduced_px``: (W, H) the raw plane is area-averaged to first, or None (no prefilter); ``map_xy_px``:
    (S, S, 2) int16, the integer source pixel (x, y) of each output pixel in the (reduced) plane;
    ``map_fraction``: (S, S) uint16, its 1/32-pixel fraction as OpenCV's table index (y_frac * 32 + x_frac).
    """

    raw_shape_px: tuple[int, int]
    size_px: int
    reduced_px: tuple[int, int] | None
    map_xy_px: np.ndarray
    map_fraction: np.ndarray

    def warp(self, planes: Sequence[np.ndarray], out: Sequence[np.ndarray]) -> None:
        """Warp 2-D float32 ``planes`` (H, W) into the S x S float32 arrays ``out`` (views are fine, e.g.
        ``out[k]`` of an aligned stack), 4 at a time; the same values bit for bit as :func:`align_image` of each
        plane (OpenCV filters every channel of a pixel with the same weights, in the prefilter and the remap)."""
        if len(planes) != len(out):
            raise ValueError(f"{len(planes)} planes but {len(out)} outputs")
        s = self.size_px
        for plane, dst in zip(planes, out, strict=True):
            if plane.shape != tuple(self.raw_shape_px):
                raise ValueError(f"image is {plane.shape[0]}x{plane.shape[1]} but the alignment was computed for "
                                 f"{self.raw_shape_px}")  # fmt: skip
            if dst.shape != (s, s) or dst.dtype != np.float32 or plane.dtype != np.float32:
                raise ValueError(f"planes and outputs must be float32, outputs {(s, s)}; got {plane.dtype} "
                                 f"{dst.shape} {dst.dtype}")  # fmt: skip
        group = np.empty((s, s, _REMAP_CHANNELS), np.float32)
        for start in range(0, len(planes), _REMAP_CHANNELS):
            srcs = list(planes[start : start + _REMAP_CHANNELS])
            k = len(srcs)
            srcs += srcs[-1:] * (_REMAP_CHANNELS - k)  # a short last group: its last plane again, result dropped
            src = cv2.merge(srcs)  # interleaved once: the prefilter and the remap each run once for 4 planes
            if self.reduced_px is not None:
                src = cv2.resize(src, self.reduced_px, interpolation=cv2.INTER_AREA)
            cv2.remap(src, self.map_xy_px, self.map_fraction, cv2.INTER_CUBIC, dst=group,
                      borderMode=cv2.BORDER_CONSTANT, borderValue=(0.0,) * 4)  # fmt: skip
            dsts = list(out[start : start + k])
            contiguous = [d if d.flags.c_contiguous else np.empty((s, s), np.float32) for d in dsts]
            cv2.mixChannels([group], contiguous, [v for j in range(k) for v in (j, j)])
            for d, c in zip(dsts, contiguous, strict=True):
                if c is not d:
                    d[...] = c


def _warp_map(cv_matrix: np.ndarray, size_px: int) -> tuple[np.ndarray, np.ndarray]:
    """The fixed-point map of ``cv2.warpPerspective(src, cv_matrix, (S, S))`` (forward matrix, OpenCV pixel
    centres): its inverse by the same LU solve, then per output pixel (x, y) ``W = 32 / (m6 x + m7 y + m8)``,
    ``X = round((m1 y + m2 + m0 x) W)`` (and Y alike) in float64, as OpenCV evaluates them; the integer part
    ``X >> 5`` and the fraction ``X & 31``. Positions beyond int16 are clamped, as OpenCV does."""
    ok, inv = cv2.invert(np.asarray(cv_matrix, np.float64), flags=cv2.DECOMP_LU)
    if not ok:
        raise ValueError("the alignment's homography is singular")
    m = inv.reshape(-1)
    s = int(size_px)
    x = np.arange(s, dtype=np.float64)[None, :]
    y = np.arange(s, dtype=np.float64)[:, None]
    w = (m[7] * y + m[8]) + m[6] * x
    nonzero = w != 0
    w = np.where(nonzero, _TAB_SIZE / np.where(nonzero, w, 1.0), 0.0)
    big = float(np.iinfo(np.int32).max)
    fx = np.rint(np.clip(((m[1] * y + m[2]) + m[0] * x) * w, -big - 1, big)).astype(np.int64)
    fy = np.rint(np.clip(((m[4] * y + m[5]) + m[3] * x) * w, -big - 1, big)).astype(np.int64)
    xy = np.stack([fx >> _TAB_BITS, fy >> _TAB_BITS], axis=-1).clip(-32768, 32767).astype(np.int16)
    fraction = ((fy & (_TAB_SIZE - 1)) * _TAB_SIZE + (fx & (_TAB_SIZE - 1))).astype(np.uint16)
    return xy, fraction


def plane_warp(alignment: Alignment) -> PlaneWarp:
    """Prepare :func:`align_image`'s warp (images: area prefilter when shrinking, then cubic) for many planes."""
    h, w = alignment.raw_shape_px
    reduced, m = _prefilter_size((h, w), np.asarray(alignment.raw_to_aligned, np.float64))
    xy, fraction = _warp_map(_to_cv(m), alignment.size_px)
    return PlaneWarp((int(h), int(w)), int(alignment.size_px), reduced, xy, fraction)


def align_planes(planes: np.ndarray, alignment: Alignment, out: np.ndarray) -> np.ndarray:
    """:func:`align_image` of channel-major images: ``planes`` ``(C, H, W)`` float32 into ``out`` ``(C, S, S)``,
    the same values bit for bit as warping the interleaved image, without interleaving the input or
    de-interleaving the result. For many planes of one alignment, prepare :func:`plane_warp` once instead."""
    c, h, w = planes.shape
    if (h, w) != tuple(alignment.raw_shape_px):
        raise ValueError(f"image is {h}x{w} but the alignment was computed for {alignment.raw_shape_px}")
    s = alignment.size_px
    if out.shape != (c, s, s) or out.dtype != planes.dtype:
        raise ValueError(f"out must be {(c, s, s)} {planes.dtype}, got {out.shape} {out.dtype}")
    plane_warp(alignment).warp(list(planes), list(out))
    return out


def unalign_image(aligned: np.ndarray, alignment: Alignment, *, is_mask: bool = False) -> np.ndarray:
    """Warp an aligned S x S prediction back into the raw frame (inverse homography); outside -> 0."""
    a = np.asarray(aligned)
    if a.shape[:2] != (alignment.size_px, alignment.size_px):
        raise ValueError(f"aligned image must be {alignment.size_px}x{alignment.size_px}, got {a.shape[:2]}")
    return warp_image(a, alignment.aligned_to_raw, alignment.raw_shape_px, is_mask=is_mask, prefilter=True)


def canonical_eye_positions(size_px: int = DEFAULT_SIZE_PX, border_scale: float = DEFAULT_BORDER_SCALE,
                            eye_dist_px: float = 1.0, eye_mouth_px: float = 1.0) -> np.ndarray:
    """Where an upright face with perpendicular e2e (length d) and e2m (length m) puts its eye centres.

    Closed form: half side s = max(2d, 1.8m) * border_scale; eyes at S * (0.5 -/+ d/(4s), 0.5 - 0.1m/(2s)).
    Returns (2, 2): image-left eye, image-right eye (continuous coordinates).  Only ratios d:m matter.
    """
    d, m = float(eye_dist_px), float(eye_mouth_px)
    s = max(2.0 * d, 1.8 * m) * border_scale
    v = size_px * (0.5 - 0.1 * m / (2 * s))
    return np.array([[size_px * (0.5 - d / (4 * s)), v], [size_px * (0.5 + d / (4 * s)), v]])


def eye_centres(landmarks: np.ndarray) -> np.ndarray:
    """(2, 2) eye centres (means of iBUG 36-41 and 42-47)."""
    lm = check_landmarks(landmarks)
    return np.stack([lm[list(LEFT_EYE)].mean(0), lm[list(RIGHT_EYE)].mean(0)])


def detect_and_align(
    image: np.ndarray,
    detector,
    size_px: int = DEFAULT_SIZE_PX,
    border_scale: float = DEFAULT_BORDER_SCALE,
) -> tuple[Alignment, np.ndarray] | None:
    """Landmarks of the largest face from ``detector`` (a ``datagen.landmarks.LandmarkDetector``) and its
    alignment; None when no face is found. For OLAT, call once on the uniform-lit frame of a subject-camera
    and reuse the Alignment for all relit frames and the albedo."""
    faces = detector.detect(image)
    if not faces:
        return None
    lm = check_landmarks(faces[0])
    return compute_alignment(lm, np.asarray(image).shape[:2], size_px, border_scale), lm
