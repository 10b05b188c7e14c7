"""Specular and normal maps that can honestly be given, and the upsampling plug-in.

- Normal map: **flat** tangent-space (0, 0, 1): the shading normals are the mesh's own (geometry) normals; no
  finer detail is estimated from the images. Labelled ``normal: geometry`` in the metadata.
- Specular albedo: a **documented default**, 1.0 everywhere (the renderer's lobe F0 = ``material.specular_f0``
  = 0.028, skin); labelled ``specular: default``.
- Band combination (:func:`combine_bands`): a map fused at a large size takes its low band from a map of the
  same quantity at a smaller size (less noisy) and keeps its own high band (the detail only it resolves).
- Upsampling: ``resize`` (OpenCV bicubic for colour, bilinear for masks) is the default and is marked as a plain
  resampler in the metadata; a super-resolution model can be plugged in by passing any callable with the
  :class:`Upsampler` signature.
"""

from __future__ import annotations

from typing import Protocol

import cv2
import numpy as np

DEFAULT_SPECULAR_SCALE = 1.0


class Upsampler(Protocol):
    name: str

    def __call__(self, image: np.ndarray, size_px: int, *, is_mask: bool = False) -> np.ndarray: ...


class ResizeUpsampler:
    """Plain resampler: bicubic (colour, clipped at 0) or bilinear (masks)."""

    name = "resize"

    def __call__(self, image: np.ndarray, size_px: int, *, is_mask: bool = False) -> np.ndarray:
        img = np.asarray(image, np.float32)
        if img.shape[0] == size_px:
            return img
        interp = cv2.INTER_LINEAR if is_mask else (cv2.INTER_CUBIC if size_px > img.shape[0] else cv2.INTER_AREA)
        out = cv2.resize(img, (size_px, size_px), interpolation=interp)
        return np.clip(out, 0.0, 1.0 if is_mask else None).astype(np.float32)


def resample_signed(img: np.ndarray, size_px: int) -> np.ndarray:
    """A square map at ``size_px``² (area average down, bilinear up), float32; signed values kept, unlike
    :class:`ResizeUpsampler` (normal maps, scores)."""
    a = np.asarray(img, np.float32)
    if a.shape[0] == size_px:
        return a
    return cv2.resize(a, (size_px, size_px), interpolation=cv2.INTER_AREA if size_px < a.shape[0] else cv2.INTER_LINEAR)


def combine_bands(
    low: np.ndarray, fine: np.ndarray, detail_gain: np.ndarray | float = 1.0, floor: float = 1e-4
) -> np.ndarray:
    """(N, N[, C]) float32: the low band of ``low`` ((n, n[, C]), n ≤ N) with the high band of ``fine`` ((N, N[, C])),
    multiplicatively: ``up(low) × (1 + g (fine / up(down(fine)) − 1))``, down = area average to n², up = bicubic to
    N², g = ``detail_gain`` (scalar or (N, N) in [0, 1]: how much of the fine map's detail is kept per texel, e.g.
    less where it was seen by few views). The fine map's own low band goes through the same down and up as ``low``,
    so the split is consistent: with ``low`` = down(``fine``) and g = 1 the result is ``fine``, with g = 0 it is
    up(``low``), and with g = 1 a detail ``fine`` holds above n's Nyquist frequency is kept whole. ``floor`` bounds the divisor (dark or empty texels)."""
    lo, fi = np.asarray(low, np.float32), np.asarray(fine, np.float32)
    n, size = lo.shape[0], fi.shape[0]
    if lo.shape[1:] != (n,) + fi.shape[2:] or fi.shape[1] != size or n > size:
        raise ValueError(f"low {lo.shape} and fine {fi.shape}: square maps, low no larger, same channels")

    def up(img: np.ndarray) -> np.ndarray:
        return img if n == size else cv2.resize(img, (size, size), interpolation=cv2.INTER_CUBIC)

    detail = up(fi if n == size else cv2.resize(fi, (n, n), interpolation=cv2.INTER_AREA))  # fine's low band
    np.divide(fi, np.maximum(detail, np.float32(floor), out=detail), out=detail)  # in place: one (N, N, C) temporary
    g = np.asarray(detail_gain, np.float32)
    if g.ndim or g != 1.0:
        detail -= 1.0
        detail *= g[..., None] if g.ndim == 2 and fi.ndim == 3 else g
        detail += 1.0
    detail *= up(lo)
    return detail


def default_specular(size_px: int) -> np.ndarray:
    return np.full((size_px, size_px, 3), DEFAULT_SPECULAR_SCALE, np.float32)


def geometry_normal_map(size_px: int) -> np.ndarray:
    out = np.zeros((size_px, size_px, 3), np.float32)
    out[..., 2] = 1.0
    return out
