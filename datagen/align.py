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


def align_planes(planes: np.ndarray, alignment: Alignment, out: np.ndarray) -> np.ndarray:
    """:func:`align_image` of channel-major images: ``planes`` ``(C, H, W)`` float32 (each plane C-contiguous,
    e.g. one light's channels of a planar OLAT stack) into ``out`` ``(C, S, S)``, plane by plane. The same values
    bit for bit as warping the interleaved image (OpenCV filters every channel alike), without interleaving
    the input or de-interleaving the result; the prefilter size is decided once for all planes."""
    c, h, w = planes.shape
    if (h, w) != tuple(alignment.raw_shape_px):
        raise ValueError(f"image is {h}x{w} but the alignment was computed for {alignment.raw_shape_px}")
    s = alignment.size_px
    if out.shape != (c, s, s) or out.dtype != planes.dtype:
        raise ValueError(f"out must be {(c, s, s)} {planes.dtype}, got {out.shape} {out.dtype}")
    reduced, m = _prefilter_size((h, w), np.asarray(alignment.raw_to_aligned, np.float64))
    cv_m = _to_cv(m)
    for k in range(c):
        src = planes[k] if reduced is None else cv2.resize(planes[k], reduced, interpolation=cv2.INTER_AREA)
        cv2.warpPerspective(src, cv_m, (s, s), dst=out[k], flags=cv2.INTER_CUBIC, borderMode=cv2.BORDER_CONSTANT,
                            borderValue=(0.0,) * 4)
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
