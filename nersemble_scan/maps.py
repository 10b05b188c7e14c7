"""Specular and normal maps that can honestly be given, and the upsampling plug-in.

- Normal map: **flat** tangent-space (0, 0, 1): the shading normals are the mesh's own (geometry) normals; no
  finer detail is estimated from the images. Labelled ``normal: geometry`` in the metadata.
- Specular albedo: a **documented default**, 1.0 everywhere (the renderer's lobe F0 = ``material.specular_f0``
  = 0.028, skin); labelled ``specular: default``.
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


def default_specular(size_px: int) -> np.ndarray:
    return np.full((size_px, size_px, 3), DEFAULT_SPECULAR_SCALE, np.float32)


def geometry_normal_map(size_px: int) -> np.ndarray:
    out = np.zeros((size_px, size_px, 3), np.float32)
    out[..., 2] = 1.0
    return out
