"""Pictures for people: preview tone mapping, labelled tiles and contact sheets.

Previews are not data: they may be exposure-normalised and clipped, and are always
sRGB-encoded without any display curve beyond that (docs/conventions.md, "Colour").
"""

from __future__ import annotations

import os
from typing import Sequence

import numpy as np

from manifests.imageio import srgb_encode, write_png


def preview_exposure(linear: np.ndarray, percentile: float = 90.0, level: float = 0.8) -> np.ndarray:
    """Scale linear RGB so that its ``percentile`` luminance maps to ``level``; returns linear."""
    img = np.asarray(linear, dtype=np.float32)
    lum = img.mean(axis=-1) if img.ndim == 3 else img
    ref = float(np.percentile(lum, percentile))
    return img * (level / ref) if ref > 0 else img


def label_tile(tile_srgb: np.ndarray, lines: Sequence[str], scale: float = 0.4) -> np.ndarray:
    """Draw text lines (white on a dark band) at the bottom of an sRGB float tile."""
    import cv2

    tile = np.ascontiguousarray(np.clip(tile_srgb, 0, 1) * 255).astype(np.uint8)
    if tile.ndim == 2:
        tile = np.repeat(tile[..., None], 3, axis=2)
    line_h = max(10, int(round(28 * scale)))
    band = line_h * len(lines) + 4
    tile[-band:] = (tile[-band:] * 0.35).astype(np.uint8)
    for k, text in enumerate(lines):
        y = tile.shape[0] - band + line_h * (k + 1)
        cv2.putText(tile, text, (3, y), cv2.FONT_HERSHEY_SIMPLEX, scale, (255, 255, 255), 1, cv2.LINE_AA)
    return tile.astype(np.float32) / 255.0


def grid(tiles: Sequence[np.ndarray], columns: int, pad: int = 2, background: float = 0.1) -> np.ndarray:
    """Arrange equally sized ``(h, w, 3)`` tiles row-major into one image."""
    if not tiles:
        return np.full((8, 8, 3), background, np.float32)
    h, w = tiles[0].shape[:2]
    cols = max(1, min(columns, len(tiles)))
    rows = (len(tiles) + cols - 1) // cols
    sheet = np.full((rows * (h + pad) + pad, cols * (w + pad) + pad, 3), background, np.float32)
    for k, t in enumerate(tiles):
        r, c = divmod(k, cols)
        t3 = t if t.ndim == 3 else np.repeat(t[..., None], 3, axis=2)
        sheet[pad + r * (h + pad) : pad + r * (h + pad) + h, pad + c * (w + pad) : pad + c * (w + pad) + w] = t3[..., :3]
    return sheet


def write_contact_sheet(
    path: str | os.PathLike[str],
    linear_tiles: Sequence[np.ndarray],
    labels: Sequence[Sequence[str]],
    columns: int = 4,
    normalise: bool = True,
) -> str:
    """Tone-map (exposure only), sRGB-encode, label and grid linear tiles into a PNG; returns sha256."""
    encoded = []
    for tile, lines in zip(linear_tiles, labels, strict=True):
        lin = preview_exposure(tile) if normalise else np.asarray(tile, np.float32)
        encoded.append(label_tile(srgb_encode(lin), lines))
    return write_png(path, grid(encoded, columns), srgb=False)
