"""Image sampling and reduction helpers over arrays, shared by every floor above (pure math, no I/O).

Pixel coordinates follow docs/conventions.md: continuous ``(x, y)`` with x = column, y = row, pixel
``(i, j)`` covering ``[j, j+1) x [i, i+1)`` so its centre is at ``(j + 0.5, i + 0.5)``.
"""

from __future__ import annotations

import numpy as np

BORDERS = ("clamp", "wrap")


def bilinear(image: np.ndarray, x: np.ndarray, y: np.ndarray, *, border_x: str = "clamp",
             border_y: str = "clamp") -> np.ndarray:
    """Bilinear lookup of ``image`` ``(H, W[, C])`` at continuous pixel coordinates ``x``, ``y`` (same shape S).

    Returns ``S[+ (C,)]``, float64 (weights are float64; cast as needed). Each axis has its own border rule:
    ``"clamp"`` repeats the edge pixel (coordinates are clipped to the outermost pixel centres: a texture's
    clamp mode, an equirect map's poles), ``"wrap"`` repeats the image (a texture's repeat mode, an equirect
    map's longitude).
    """
    img = np.asarray(image)
    return apply_taps(img, bilinear_taps(img.shape[0], img.shape[1], x, y, border_x=border_x, border_y=border_y))


def bilinear_taps(height: int, width: int, x: np.ndarray, y: np.ndarray, *, border_x: str = "clamp",
                  border_y: str = "clamp") -> tuple[np.ndarray, ...]:
    """The corner indices and weights of :func:`bilinear` for an ``height`` x ``width`` image, to apply to several
    images of that size with :func:`apply_taps` (the same values as :func:`bilinear` for each)."""
    if border_x not in BORDERS or border_y not in BORDERS:
        raise ValueError(f"border must be one of {BORDERS}, got {border_x!r}, {border_y!r}")
    xa, xb, fx = _axis(np.asarray(x, dtype=np.float64) - 0.5, int(width), border_x)
    ya, yb, fy = _axis(np.asarray(y, dtype=np.float64) - 0.5, int(height), border_y)
    return xa, xb, fx, ya, yb, fy


def apply_taps(image: np.ndarray, taps: tuple[np.ndarray, ...]) -> np.ndarray:
    """Bilinear samples of ``image`` (H, W[, C]) at the taps of :func:`bilinear_taps`, float64."""
    img = np.asarray(image)
    xa, xb, fx, ya, yb, fy = taps
    if img.ndim == 3:
        fx, fy = fx[..., None], fy[..., None]
    top = img[ya, xa] * (1 - fx) + img[ya, xb] * fx
    bottom = img[yb, xa] * (1 - fx) + img[yb, xb] * fx
    return top * (1 - fy) + bottom * fy


def _axis(c: np.ndarray, n: int, rule: str) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Pixel-centre coordinates ``c`` (centres at integers) → (lower index, upper index, weight of the upper)."""
    if rule == "clamp":
        c = np.clip(c, 0.0, n - 1.0)
    i0 = np.floor(c).astype(np.int64)
    frac = c - i0
    if rule == "wrap":
        return i0 % n, (i0 + 1) % n, frac
    return i0, np.minimum(i0 + 1, n - 1), frac
