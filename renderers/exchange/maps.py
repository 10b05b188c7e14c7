"""UV-space texture maps of a scan: finding, reading and decoding them (diffuse sRGB/linear, specular, tangent-
space normal, skin mask), with the defaults used when a map is missing (docs/scan_format.md)."""

from __future__ import annotations

import logging
from pathlib import Path

import numpy as np

from manifests.imageio import STRIP_ROWS, ImageReadError, read_exr, read_png, srgb_decode
from renderers.exchange import ScanFormatError

log = logging.getLogger(__name__)

DEFAULT_DIFFUSE_LINEAR = 0.5  # constant linear grey when no diffuse map exists
DEFAULT_SPECULAR = 1.0  # specular scale 1.0 everywhere: the lobe's F0 is material.specular_f0


def find_map(folder: Path, stem: str) -> Path | None:
    found = [folder / f"{stem}{ext}" for ext in (".png", ".exr") if (folder / f"{stem}{ext}").is_file()]
    if len(found) > 1:
        raise ScanFormatError(f"{found[0]} and {found[1]}: both exist; keep exactly one of them")
    return found[0] if found else None


def read_map(path: Path) -> np.ndarray:
    try:
        img = read_exr(path) if path.suffix.lower() == ".exr" else read_png(path)
    except ImageReadError as exc:
        raise ScanFormatError(f"{exc}; re-export it as 8/16-bit PNG or float OpenEXR") from exc
    if img.ndim not in (2, 3) or img.shape[0] == 0:
        raise ScanFormatError(f"{path}: unexpected image shape {img.shape}")
    if img.shape[0] != img.shape[1]:
        raise ScanFormatError(
            f"{path}: texture is {img.shape[1]}x{img.shape[0]} px; UV maps must be square (resample it to NxN)"
        )
    if not np.all(np.isfinite(img)):
        raise ScanFormatError(f"{path}: texture holds NaN or infinite values; re-export it")
    return img


def as_rgb(img: np.ndarray) -> np.ndarray:
    return np.repeat(img[..., None], 3, axis=2) if img.ndim == 2 else img[..., :3]


def load_diffuse(path: Path | None, size: int) -> np.ndarray:
    if path is None:
        log.warning("no diffuse albedo map: using constant linear grey %.2f", DEFAULT_DIFFUSE_LINEAR)
        return np.full((size, size, 3), DEFAULT_DIFFUSE_LINEAR, np.float32)
    img = as_rgb(read_map(path))
    if path.suffix.lower() == ".png":
        img = srgb_decode(img)
    elif np.any(img < 0):
        raise ScanFormatError(f"{path}: diffuse albedo has negative values (min {img.min():.3g}); clamp to [0, 1]")
    if img.max() > 1.0 + 1e-6:
        log.warning("%s: diffuse albedo above 1 (max %.3g) is not physical", path, float(img.max()))
    return np.ascontiguousarray(img, dtype=np.float32)


def load_specular(path: Path | None, size: int) -> np.ndarray:
    if path is None:
        log.info("no specular albedo map: using %.1f everywhere (F0 = material.specular_f0)", DEFAULT_SPECULAR)
        return np.full((size, size, 3), DEFAULT_SPECULAR, np.float32)
    img = as_rgb(read_map(path))  # non-colour: plain values for PNG and EXR
    if np.any(img < 0):
        raise ScanFormatError(f"{path}: specular albedo has negative values; clamp to >= 0")
    return np.ascontiguousarray(img, dtype=np.float32)


def decode_normal_map(encoded: np.ndarray, *, from_png: bool) -> np.ndarray:
    """PNG values (0.5·n + 0.5) or EXR vectors → unit tangent-space normals (H, W, 3) float32.

    Texels of (near) zero length become the flat normal (0, 0, 1).
    """
    enc = np.asarray(encoded, np.float32)
    out = np.empty(enc.shape, np.float32)
    for r in range(0, enc.shape[0], STRIP_ROWS):  # by strips: the temporaries stay small for 8K maps
        n = enc[r : r + STRIP_ROWS] * 2.0 - 1.0 if from_png else enc[r : r + STRIP_ROWS]
        length = np.linalg.norm(n, axis=2, keepdims=True)
        flat = np.zeros_like(n)
        flat[..., 2] = 1.0
        out[r : r + STRIP_ROWS] = np.where(length > 1e-6, n / np.maximum(length, 1e-6), flat)
    return out


def load_normal(path: Path | None, size: int) -> np.ndarray:
    if path is None:
        log.info("no normal map: using the flat tangent-space normal (0, 0, 1)")
        out = np.zeros((size, size, 3), np.float32)
        out[..., 2] = 1.0
        return out
    raw = read_map(path)
    if raw.ndim != 3 or raw.shape[2] < 3:
        raise ScanFormatError(f"{path}: a normal map needs 3 channels (RGB = 0.5·n + 0.5)")
    n = decode_normal_map(raw[..., :3], from_png=path.suffix.lower() == ".png")
    mean_z = float(n[..., 2].mean())
    if mean_z < 0.5:
        log.warning(
            "%s: mean normal z = %.2f; a tangent-space map is mostly blue (z ≈ 1). Is it an object-space map?",
            path, mean_z,
        )
    return n


def load_mask(path: Path | None, size: int) -> np.ndarray:
    if path is None:
        log.info("no skin mask: treating every texel as skin")
        return np.ones((size, size), np.float32)
    img = read_map(path)
    mask = img if img.ndim == 2 else img[..., :3].max(axis=2)
    return np.ascontiguousarray(np.clip(mask, 0.0, 1.0), dtype=np.float32)


def encode_normal_map(normals: np.ndarray) -> np.ndarray:
    """Unit normals in [-1, 1] → PNG values 0.5·n + 0.5 in [0, 1]."""
    return (np.asarray(normals, np.float32) * 0.5 + 0.5).astype(np.float32)


def height_to_normal_map(height: np.ndarray, metres_per_texel: float) -> np.ndarray:
    """A height field in metres (H, W), row 0 at the top (v = 1), texels ``metres_per_texel`` apart on the
    surface → unit tangent-space normals (H, W, 3) float32, OpenGL convention (x along +u, y along +v = up the
    image): n ∝ (−∂h/∂x, −∂h/∂y, 1), central differences (one-sided at the map's border).

    Runs by row strips with a one-row halo (the same numbers as the whole map), so 8K maps need no whole-map
    float64 temporaries."""
    h = np.asarray(height)
    if h.ndim != 2:
        raise ValueError(f"height_to_normal_map: expected (H, W), got {h.shape}")
    if not metres_per_texel > 0:
        raise ValueError("height_to_normal_map: metres_per_texel must be positive")
    rows = h.shape[0]
    out = np.empty(h.shape + (3,), np.float32)
    for r in range(0, rows, STRIP_ROWS):
        lo, hi = max(r - 1, 0), min(r + STRIP_ROWS + 1, rows)
        block = np.asarray(h[lo:hi], np.float64)
        d_row = np.gradient(block, axis=0) if block.shape[0] > 1 else np.zeros_like(block)
        d_col = np.gradient(block, axis=1) if block.shape[1] > 1 else np.zeros_like(block)
        keep = slice(r - lo, r - lo + min(STRIP_ROWS, rows - r))
        gx = d_col[keep] / metres_per_texel  # ∂h/∂x (x along +u: columns)
        gy = -d_row[keep] / metres_per_texel  # ∂h/∂y (y along +v: rows run toward −v)
        inv = 1.0 / np.sqrt(gx * gx + gy * gy + 1.0)
        out[r : r + STRIP_ROWS, :, 0] = -gx * inv
        out[r : r + STRIP_ROWS, :, 1] = -gy * inv
        out[r : r + STRIP_ROWS, :, 2] = inv
    return out
