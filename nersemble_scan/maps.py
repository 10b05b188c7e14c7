"""Specular and normal maps that can honestly be given, and the upsampling plug-in.

- Normal map: **flat** tangent-space (0, 0, 1): the shading normals are the mesh's own (geometry) normals; no
  finer detail is estimated here (the normal-detail stage, ``--normals estimate`` or ``auto`` where it resolves,
  is release.py's). Labelled ``normal: geometry`` in the metadata.
- Specular albedo: the **documented default**, 1.0 everywhere (the renderer's lobe F0 = ``material.specular_f0``
  = 0.028, skin; roughness ``material.specular_roughness`` 0.35), labelled ``specular: default``: the map of a scan
  without the specular stage (``--specular none``, or no env light fit); ``--specular estimate`` (the default)
  fits it from the views (specular.py).
- Band combination (:func:`combine_bands`): a map fused at a large size takes its low band from a map of the
  same quantity at a smaller size (less noisy) and keeps its own high band (the detail only it resolves), through
  a ratio field bounded to [1/2, 2].
- Upsampling: ``resize`` (OpenCV bicubic for colour, bilinear for masks) is the default and is marked as a plain
  resampler in the metadata; a super-resolution model can be plugged in by passing any callable with the
  :class:`Upsampler` signature.
"""

from __future__ import annotations

from typing import Protocol

import cv2
import numpy as np

DEFAULT_SPECULAR_SCALE = 1.0
DEFAULT_MAX_BAND_RATIO = 2.0  # combine_bands: the most the small map may scale the fine one by (or 1 / it)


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
        return np.clip(out, 0.0, 1.0 if is_mask else None, out=out)  # in place: float32 already


def resample_signed(img: np.ndarray, size_px: int) -> np.ndarray:
    """A square map at ``size_px``² (area average down, bilinear up), float32; signed values kept, unlike
    :class:`ResizeUpsampler` (normal maps, scores)."""
    a = np.asarray(img, np.float32)
    if a.shape[0] == size_px:
        return a
    return cv2.resize(a, (size_px, size_px), interpolation=cv2.INTER_AREA if size_px < a.shape[0] else cv2.INTER_LINEAR)


def combine_bands(
    low: np.ndarray,
    fine: np.ndarray,
    detail_gain: np.ndarray | float = 1.0,
    max_ratio: float = DEFAULT_MAX_BAND_RATIO,
    floor: float = 1e-4,
) -> np.ndarray:
    """(N, N[, C]) float32: the low band of ``low`` ((n, n[, C]), n ≤ N) with the high band of ``fine`` ((N, N[, C])),
    as a bounded ratio field: ``fine × clip(up(clip((low + ε) / (down(fine) + ε), 1/r, r)), 1/r, r)``, down = area
    average to n², up = bicubic to N² (both :class:`ResizeUpsampler`), r = ``max_ratio``, ε = ``floor`` (dark or
    empty texels: both zero give 1). The correction is taken where both maps are at n² and only that smooth field is
    upsampled, so with g = 1 (below) the result is never more than r times or less than 1/r times ``fine``
    (with g < 1 it blends towards up(``low``), which that bound does not cover); with n = N it is ``low`` wherever
    ``low`` is within r of ``fine``, clipped to the bound elsewhere. Dividing ``fine`` by its
    own low band upsampled (the formulation before) blew up next to a bright-to-dark edge, where the bicubic
    undershoots to ≤ 0 (albedo 11–51 where the truth was 0.01–0.05). With ``low`` = down(``fine``) the ratio is 1
    and the result is ``fine``; a detail ``fine`` holds above n's Nyquist frequency is kept whole (times a smooth
    factor). ``detail_gain`` g (scalar or (N, N) in [0, 1]: how much of the fine map's detail is kept per texel,
    e.g. less where it was seen by few views) blends towards up(``low``): ``up(low) + g (that − up(low))``, so g = 0
    gives up(``low``). The cost of the bound: where ``low`` is blurrier than down(``fine``) (a bright-to-dark edge
    the small map smeared), the ratio reaches r on the dark side, so a rim of up to r x on the edge's dark texels."""
    lo, fi = np.asarray(low, np.float32), np.asarray(fine, np.float32)
    n, size = lo.shape[0], fi.shape[0]
    if lo.shape[1:] != (n,) + fi.shape[2:] or fi.shape[1] != size or n > size:
        raise ValueError(f"low {lo.shape} and fine {fi.shape}: square maps, low no larger, same channels")
    if max_ratio < 1.0:
        raise ValueError(f"max_ratio {max_ratio} < 1")
    resize, eps, lo_r, hi_r = ResizeUpsampler(), np.float32(floor), np.float32(1.0 / max_ratio), np.float32(max_ratio)
    ratio = resize(fi, n) + eps  # fine's low band at n² (area average); a new array even when n = N
    np.divide(lo + eps, ratio, out=ratio)
    np.clip(ratio, lo_r, hi_r, out=ratio)
    out = resize(ratio, size)  # a smooth positive field: the bicubic's overshoot is clipped back to [1/r, r]
    del ratio
    np.clip(out, lo_r, hi_r, out=out)
    out *= fi  # in place: one (N, N, C) temporary
    g = np.asarray(detail_gain, np.float32)
    if g.ndim or g != 1.0:
        up_low = resize(lo, size)
        out -= up_low
        out *= g[..., None] if g.ndim == 2 and fi.ndim == 3 else g
        out += up_low
    return out


def default_specular(size_px: int) -> np.ndarray:
    return np.full((size_px, size_px, 3), DEFAULT_SPECULAR_SCALE, np.float32)


def geometry_normal_map(size_px: int) -> np.ndarray:
    out = np.zeros((size_px, size_px, 3), np.float32)
    out[..., 2] = 1.0
    return out
