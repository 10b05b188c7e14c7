"""Texture files as users hold them: JPEG, PNG (8/16-bit), TIFF (8/16/32-bit integer or float) and OpenEXR, kept
as read (integer samples or float) with what they held, so the importer can decide the colour handling per map
(docs/scan_format.md, "Importing scans") and decode integer data through lookup tables (exact, and without
float temporaries of the whole map). Non-square textures are resampled to square (UVs are normalised)."""

from __future__ import annotations

import logging
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from manifests.imageio import STRIP_ROWS, ImageReadError, read_exr, srgb_decode
from renderers.exchange import ScanFormatError

log = logging.getLogger(__name__)

TEXTURE_SUFFIXES = (".png", ".jpg", ".jpeg", ".tif", ".tiff", ".exr")
INTEGER_ENCODINGS = {np.dtype(np.uint8): "8-bit", np.dtype(np.uint16): "16-bit", np.dtype(np.uint32): "32-bit"}


@dataclass(frozen=True)
class Texture:
    """``data`` (H, W, C) as stored (C = 1 to 4): uint8 / uint16 / uint32 samples or float32 values;
    ``encoding`` ``"8-bit"``, ``"16-bit"``, ``"32-bit"`` (integer) or ``"float"``; ``note`` (resampling)."""

    path: Path
    data: np.ndarray
    encoding: str
    note: str = ""

    @property
    def is_float(self) -> bool:
        return self.encoding == "float"

    @property
    def channels(self) -> int:
        return int(self.data.shape[2])

    @property
    def pixels(self) -> np.ndarray:
        """float32 (H, W, C): integer samples scaled to [0, 1], float data as stored."""
        if self.is_float:
            return self.data
        out = np.asarray(self.data, np.float32)
        out /= np.float32(np.iinfo(self.data.dtype).max)
        return out

    def srgb_decoded_rgb(self) -> np.ndarray:
        """(H, W, 3) float32 linear from sRGB-encoded integer data (grey repeated), by a lookup table for 8/16-bit."""
        rgb = self.data[..., :3] if self.channels >= 3 else self.data[..., :1]
        if self.data.dtype in (np.uint8, np.uint16):
            levels = np.iinfo(self.data.dtype).max
            lut = srgb_decode(np.arange(levels + 1, dtype=np.float64) / levels).astype(np.float32)
            out = lut[rgb]
        else:
            out = srgb_decode(self.pixels[..., : rgb.shape[2]])
        return np.repeat(out, 3, axis=2) if out.shape[2] == 1 else np.ascontiguousarray(out)

    def unit_vectors(self) -> np.ndarray:
        """(H, W, 3) float32 unit vectors of a normal map: integer data and non-negative float data are
        0.5·n + 0.5, float data with negative values holds n itself; zero-length texels become (0, 0, 1)."""
        rgb = self.data[..., :3]
        signed = self.is_float and float(rgb.min()) < 0.0
        if self.data.dtype in (np.uint8, np.uint16):
            levels = np.iinfo(self.data.dtype).max
            lut = (np.arange(levels + 1, dtype=np.float64) / levels * 2.0 - 1.0).astype(np.float32)
            out = lut[rgb]
        else:
            out = np.array(self.pixels[..., :3], np.float32)
            if not signed:
                out *= 2.0
                out -= 1.0
        for r in range(0, out.shape[0], STRIP_ROWS):  # normalised in place, by strips
            n = out[r : r + STRIP_ROWS]
            length = np.linalg.norm(n, axis=2, keepdims=True)
            zero = length[..., 0] <= 1e-6
            n /= np.maximum(length, 1e-6)
            n[zero] = (0.0, 0.0, 1.0)
        return out


def read_texture(path: str | Path) -> Texture:
    """Read one texture file; raises ScanFormatError naming the file and the fix."""
    import cv2

    p = Path(path)
    suffix = p.suffix.lower()
    if suffix not in TEXTURE_SUFFIXES:
        raise ScanFormatError(f"{p}: texture format {suffix or '(none)'} is not read; re-export it as PNG, JPEG, "
                              "TIFF or EXR")
    if suffix == ".exr":
        try:
            arr = read_exr(p)
        except ImageReadError as exc:
            raise ScanFormatError(f"{exc}; re-export it as float OpenEXR") from exc
    elif suffix in (".tif", ".tiff"):
        import tifffile

        try:
            arr = tifffile.imread(str(p))
        except Exception as exc:  # tifffile raises many types for corrupt files
            raise ScanFormatError(f"{p}: not a readable TIFF ({exc}); re-export it") from exc
        if arr.ndim == 3 and arr.shape[0] in (1, 3, 4) and arr.shape[2] not in (1, 3, 4):
            arr = np.moveaxis(arr, 0, -1)  # planar storage
    else:
        arr = cv2.imread(str(p), cv2.IMREAD_UNCHANGED)
        if arr is None:
            raise ScanFormatError(f"{p}: not a readable {suffix[1:].upper()} image; re-export it")
        if arr.ndim == 3:
            arr = np.concatenate([arr[..., 2::-1], arr[..., 3:]], axis=2) if arr.shape[2] >= 3 else arr[..., :1]
    return make_texture(p, arr)


def make_texture(path: Path, arr: np.ndarray) -> Texture:
    """A :class:`Texture` from an array as decoded (integer samples or floats), checked and made square."""
    import cv2

    a = np.asarray(arr)
    if a.dtype == bool:
        a = a.astype(np.uint8) * np.uint8(255)
    if np.issubdtype(a.dtype, np.floating):
        a, enc = np.asarray(a, np.float32), "float"
    elif a.dtype in INTEGER_ENCODINGS:
        enc = INTEGER_ENCODINGS[a.dtype]
    else:
        raise ScanFormatError(f"{path}: texture sample type {a.dtype} is not supported; re-export it as 8/16-bit "
                              "PNG, TIFF or float EXR")
    if a.ndim == 2:
        a = a[..., None]
    if a.ndim != 3 or a.shape[0] == 0 or a.shape[1] == 0 or a.shape[2] not in (1, 2, 3, 4):
        raise ScanFormatError(f"{path}: unexpected image shape {a.shape}; re-export it as RGB or grey")
    if enc == "float" and not np.all(np.isfinite(a)):
        raise ScanFormatError(f"{path}: texture holds NaN or infinite values; re-export it")
    note = ""
    h, w = a.shape[:2]
    if h != w:
        n = max(h, w)
        if a.dtype == np.uint32:
            a, enc = a.astype(np.float32) / np.float32(np.iinfo(np.uint32).max), "float"
        a = cv2.resize(a, (n, n), interpolation=cv2.INTER_LINEAR)
        a = a[..., None] if a.ndim == 2 else a
        note = f"resampled {w}x{h} to {n}x{n} (the format's maps are square; UVs are normalised)"
        log.info("%s: %s", path, note)
    return Texture(path=path, data=np.ascontiguousarray(a), encoding=enc, note=note)
