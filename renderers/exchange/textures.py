"""Texture files as users hold them: JPEG, PNG (8/16-bit), TIFF (8/16/32-bit integer or float) and OpenEXR, read
into float32 with what they held (integer bits or float), so the importer can decide the colour handling per map
(docs/scan_format.md, "Importing scans"). Non-square textures are resampled to square (UVs are normalised)."""

from __future__ import annotations

import logging
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from manifests.imageio import ImageReadError, read_exr
from renderers.exchange import ScanFormatError

log = logging.getLogger(__name__)

TEXTURE_SUFFIXES = (".png", ".jpg", ".jpeg", ".tif", ".tiff", ".exr")


@dataclass(frozen=True)
class Texture:
    """``pixels`` (H, W, C) float32 (C = 1, 3 or 4; integer data scaled to [0, 1], float data as stored),
    ``encoding`` ``"8-bit"``, ``"16-bit"``, ``"32-bit"`` (integer) or ``"float"``, ``note`` (resampling)."""

    path: Path
    pixels: np.ndarray
    encoding: str
    note: str = ""

    @property
    def is_float(self) -> bool:
        return self.encoding == "float"


def _from_integer(arr: np.ndarray, path: Path) -> tuple[np.ndarray, str]:
    if arr.dtype == np.uint8:
        scale, enc = 255.0, "8-bit"
    elif arr.dtype == np.uint16:
        scale, enc = 65535.0, "16-bit"
    elif arr.dtype == np.uint32:
        scale, enc = 4294967295.0, "32-bit"
    else:
        raise ScanFormatError(f"{path}: texture sample type {arr.dtype} is not supported; re-export it as 8/16-bit "
                              "PNG, TIFF or float EXR")
    out = np.asarray(arr, np.float32)
    out /= np.float32(scale)
    return out, enc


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
            pix = read_exr(p)
        except ImageReadError as exc:
            raise ScanFormatError(f"{exc}; re-export it as float OpenEXR") from exc
        enc = "float"
    elif suffix in (".tif", ".tiff"):
        import tifffile

        try:
            arr = tifffile.imread(str(p))
        except Exception as exc:  # tifffile raises many types for corrupt files
            raise ScanFormatError(f"{p}: not a readable TIFF ({exc}); re-export it") from exc
        if arr.ndim == 3 and arr.shape[0] in (1, 3, 4) and arr.shape[2] not in (1, 3, 4):
            arr = np.moveaxis(arr, 0, -1)  # planar storage
        if np.issubdtype(arr.dtype, np.floating):
            pix, enc = np.asarray(arr, np.float32), "float"
        else:
            pix, enc = _from_integer(arr, p)
    else:
        arr = cv2.imread(str(p), cv2.IMREAD_UNCHANGED)
        if arr is None:
            raise ScanFormatError(f"{p}: not a readable {suffix[1:].upper()} image; re-export it")
        if arr.ndim == 3:
            arr = np.concatenate([arr[..., 2::-1], arr[..., 3:]], axis=2) if arr.shape[2] >= 3 else arr[..., :1]
        pix, enc = _from_integer(arr, p)
    if pix.ndim == 2:
        pix = pix[..., None]
    if pix.ndim != 3 or pix.shape[0] == 0 or pix.shape[1] == 0 or pix.shape[2] not in (1, 2, 3, 4):
        raise ScanFormatError(f"{p}: unexpected image shape {pix.shape}; re-export it as RGB or grey")
    if not np.all(np.isfinite(pix)):
        raise ScanFormatError(f"{p}: texture holds NaN or infinite values; re-export it")
    note = ""
    h, w = pix.shape[:2]
    if h != w:
        n = max(h, w)
        pix = cv2.resize(pix, (n, n), interpolation=cv2.INTER_LINEAR)
        pix = pix[..., None] if pix.ndim == 2 else pix
        note = f"resampled {w}x{h} to {n}x{n} (the format's maps are square; UVs are normalised)"
        log.info("%s: %s", p, note)
    return Texture(path=p, pixels=np.ascontiguousarray(pix, np.float32), encoding=enc, note=note)
