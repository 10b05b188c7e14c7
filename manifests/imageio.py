"""Image I/O in the toolkit's colour convention (docs/conventions.md, "Colour").

- Float data is linear Rec.709 RGB, ``float32``, shape ``(H, W, 3)`` (or ``(H, W)``
  for single-channel data), row 0 at the top.
- EXR holds linear data. 8/16-bit PNG holds sRGB-encoded colour (IEC 61966-2-1
  through colour-science) or, for masks and other non-colour data, plain values.
- Every write is atomic (``manifests.atomic_path``) and returns the file's sha256.
"""

from __future__ import annotations

import os
import threading
from pathlib import Path
from typing import Callable

import numpy as np

from manifests.files import atomic_path, sha256_file


class ImageReadError(ValueError):
    """An image file that cannot be read; the message names the file and the reason."""


STRIP_ROWS = 256  # rows per strip of the colour transfer functions: bounds their float64 temporaries


def _by_strips(func, image: np.ndarray) -> np.ndarray:
    """``func`` (elementwise) applied to row strips of ``image`` into one float32 array: colour-science works in
    float64 with several temporaries, so a whole 8192² RGB map would need ~1.5 GB per temporary; by strips the
    extra memory is a few strips' worth, whatever the size."""
    arr = np.asarray(image)
    if arr.ndim < 2 or arr.shape[0] <= STRIP_ROWS:
        return np.asarray(func(np.clip(arr, 0.0, 1.0)), dtype=np.float32)
    out = np.empty(arr.shape, np.float32)
    for r in range(0, arr.shape[0], STRIP_ROWS):
        out[r : r + STRIP_ROWS] = func(np.clip(arr[r : r + STRIP_ROWS], 0.0, 1.0))
    return out


def srgb_encode(linear: np.ndarray) -> np.ndarray:
    """Linear [0, 1] → sRGB-encoded [0, 1] (colour-science's sRGB inverse EOTF); clips first."""
    from colour.models import eotf_inverse_sRGB

    return _by_strips(eotf_inverse_sRGB, linear)


def srgb_decode(encoded: np.ndarray) -> np.ndarray:
    """sRGB-encoded [0, 1] → linear [0, 1]."""
    from colour.models import eotf_sRGB

    return _by_strips(eotf_sRGB, encoded)


# --------------------------------------------------------------------------- EXR


def _exr_channels(p: Path) -> dict[str, np.ndarray]:
    """Every channel of an EXR file, each a 2-D array as stored (no interleaving copy)."""
    import OpenEXR

    if not p.is_file():
        raise ImageReadError(f"{p}: no such file")
    try:
        with OpenEXR.File(str(p), separate_channels=True) as f:
            return {name: np.asarray(ch.pixels) for name, ch in f.channels().items()}
    except Exception as exc:  # OpenEXR raises plain exceptions for corrupt data
        raise ImageReadError(f"{p}: not a readable EXR file ({exc}); re-export it as OpenEXR") from exc


def read_exr_planes(path: str | os.PathLike[str], out: np.ndarray | None = None) -> np.ndarray:
    """Read an RGB EXR channel-major, float32 ``(3, H, W)``: the values of :func:`read_exr` without
    interleaving them (a stack that is stored planar needs no transposing copy per frame). ``out``: a float32
    ``(3, H, W)`` array (e.g. a view into a stack) that receives them when the file has its size; the result
    is ``out`` then, else a new array."""
    p = Path(path)
    chans = _exr_channels(p)
    if not all(c in chans for c in "RGB"):
        raise ImageReadError(f"{p}: expected R, G, B channels, found {sorted(chans)}")
    rgb = [chans["R"], chans["G"], chans["B"]]
    if out is None or out.shape != (3, *rgb[0].shape) or out.dtype != np.float32:
        return np.stack(rgb).astype(np.float32, copy=False)
    for c in range(3):
        np.copyto(out[c], rgb[c])
    return out


def exr_size(path: str | os.PathLike[str]) -> tuple[int, int]:
    """``(H, W)`` of an EXR file's data window, from its header alone (no pixel is decoded)."""
    import OpenEXR

    p = Path(path)
    if not p.is_file():
        raise ImageReadError(f"{p}: no such file")
    try:
        with OpenEXR.File(str(p), header_only=True) as f:
            lo, hi = f.header()["dataWindow"]
    except Exception as exc:  # OpenEXR raises plain exceptions for corrupt data
        raise ImageReadError(f"{p}: not a readable EXR file ({exc}); re-export it as OpenEXR") from exc
    return int(hi[1] - lo[1] + 1), int(hi[0] - lo[0] + 1)


def read_exr(path: str | os.PathLike[str], channels: str | None = None) -> np.ndarray:
    """Read an EXR as float32 ``(H, W, 3)`` RGB, or ``(H, W)`` for one channel.

    ``channels`` picks named channels (e.g. ``"Y"``); by default RGB, falling back
    to the only channel of a single-channel file.
    """
    p = Path(path)
    chans = _exr_channels(p)
    if channels is not None:
        missing = [c for c in channels if c not in chans]
        if missing:
            raise ImageReadError(f"{p}: missing channel(s) {missing}; has {sorted(chans)}")
        arr = np.stack([chans[c] for c in channels], axis=-1)
        return arr[..., 0].astype(np.float32) if len(channels) == 1 else arr.astype(np.float32)
    if all(c in chans for c in "RGB"):
        return np.stack([chans["R"], chans["G"], chans["B"]], axis=-1).astype(np.float32, copy=False)
    if len(chans) == 1:
        return next(iter(chans.values())).astype(np.float32, copy=False)
    raise ImageReadError(f"{p}: expected R, G, B channels or a single channel, found {sorted(chans)}")


def write_exr(path: str | os.PathLike[str], image: np.ndarray, *, half: bool = False) -> str:
    """Write float data as EXR (RGB for ``(H,W,3)``, ``Y`` for ``(H,W)``); return sha256."""
    import OpenEXR

    arr = np.asarray(image, dtype=np.float16 if half else np.float32)
    if arr.ndim == 2:
        channels = {"Y": np.ascontiguousarray(arr)}
    elif arr.ndim == 3 and arr.shape[2] in (3, 4):
        names = "RGBA"[: arr.shape[2]]
        channels = {n: np.ascontiguousarray(arr[..., i]) for i, n in enumerate(names)}
    else:
        raise ValueError(f"write_exr: expected (H,W), (H,W,3) or (H,W,4), got {arr.shape}")
    header = {"compression": OpenEXR.ZIP_COMPRESSION, "type": OpenEXR.scanlineimage}
    with atomic_path(path) as tmp:
        with OpenEXR.File(header, channels) as f:
            f.write(str(tmp))
    return sha256_file(path)


# --------------------------------------------------------------------------- HDR / PNG via OpenCV


_CV_QUIET_LOCK = threading.Lock()
_cv_quiet: dict[str, int] = {"readers": 0, "level_before": 0}  # guarded by _CV_QUIET_LOCK


def _imread(cv2, path: Path):
    """``cv2.imread`` without OpenCV's own log lines: a damaged file is reported once, by the caller's error
    (OpenCV printed ``[ERROR:0@…] global loadsave.cpp … imread_ …`` or ``[ WARN:0@…] … read_chunk …`` on stderr
    beside it, even under ``-q``). OpenCV's level is process-wide: the first of concurrent readers silences it
    and the last restores the level from before the first (each restoring its own would leave a later reader
    unsilenced, or the level silent for good); the reads themselves still run at once."""
    with _CV_QUIET_LOCK:
        if _cv_quiet["readers"] == 0:
            _cv_quiet["level_before"] = cv2.setLogLevel(0)  # 0: silent
        _cv_quiet["readers"] += 1
    try:
        return cv2.imread(str(path), cv2.IMREAD_UNCHANGED)
    finally:
        with _CV_QUIET_LOCK:
            _cv_quiet["readers"] -= 1
            if _cv_quiet["readers"] == 0:
                cv2.setLogLevel(_cv_quiet["level_before"])


def read_hdr(path: str | os.PathLike[str]) -> np.ndarray:
    """Read a Radiance ``.hdr`` (RGBE) file as float32 linear RGB ``(H, W, 3)``."""
    import cv2

    p = Path(path)
    if not p.is_file():
        raise ImageReadError(f"{p}: no such file")
    with open(p, "rb") as fh:
        magic = fh.read(10)
    if not (magic.startswith(b"#?RADIANCE") or magic.startswith(b"#?RGBE")):
        raise ImageReadError(f"{p}: not a Radiance HDR file (missing '#?RADIANCE' header)")
    arr = _imread(cv2, p)
    if arr is None or arr.ndim != 3:
        raise ImageReadError(f"{p}: truncated or corrupt Radiance HDR data")
    return np.ascontiguousarray(arr[..., ::-1], dtype=np.float32)


def write_hdr(path: str | os.PathLike[str], image: np.ndarray) -> str:
    import cv2

    arr = np.ascontiguousarray(np.asarray(image, dtype=np.float32)[..., ::-1])
    with atomic_path(path) as tmp:
        if not cv2.imwrite(str(tmp), arr):
            raise OSError(f"could not write {path}")
    return sha256_file(path)


def read_image(path: str | os.PathLike[str]) -> np.ndarray:
    """Read linear float RGB from ``.exr``/``.hdr``, or decode an sRGB ``.png``/``.jpg`` to linear."""
    suffix = Path(path).suffix.lower()
    if suffix == ".exr":
        return read_exr(path)
    if suffix == ".hdr":
        return read_hdr(path)
    return srgb_decode(read_png(path))


def read_png(path: str | os.PathLike[str]) -> np.ndarray:
    """Read an 8/16-bit PNG/JPEG as float32 in [0, 1] (no colour decoding), RGB or single channel."""
    import cv2

    p = Path(path)
    if not p.is_file():
        raise ImageReadError(f"{p}: no such file")
    arr = _imread(cv2, p)
    if arr is None:
        raise ImageReadError(f"{p}: not a readable PNG/JPEG image")
    scale = 65535.0 if arr.dtype == np.uint16 else 255.0
    if arr.ndim == 3:
        arr = arr[..., 2::-1] if arr.shape[2] >= 3 else arr[..., 0]
    out = np.ascontiguousarray(arr, dtype=np.float32)  # one float32 copy (BGR → RGB in the same pass)
    out /= np.float32(scale)
    return out


def write_png(
    path: str | os.PathLike[str],
    image: np.ndarray,
    *,
    srgb: bool,
    bits: int = 8,
    encode: Callable[[np.ndarray], np.ndarray] | None = None,
) -> str:
    """Write ``image`` in [0, 1] as PNG; ``srgb=True`` encodes linear colour to sRGB first.

    Masks and other non-colour data pass ``srgb=False``. ``encode`` (elementwise, e.g. a normal map's
    0.5·n + 0.5) is applied first. The work runs by row strips of :data:`STRIP_ROWS` straight into the
    integer image, so the only whole-map temporary is the 8/16-bit array cv2 encodes (no float copies of the
    map; the bytes are those of the whole-map computation: every step is elementwise). Returns the sha256.
    """
    import cv2

    if bits not in (8, 16):
        raise ValueError("bits must be 8 or 16")
    src = np.asarray(image)
    top, dtype = (255.0, np.uint8) if bits == 8 else (65535.0, np.uint16)
    q = np.empty(src.shape, dtype)
    for r in range(0, max(src.shape[0], 1), STRIP_ROWS):
        arr = np.asarray(src[r : r + STRIP_ROWS], dtype=np.float32)
        if encode is not None:
            arr = np.asarray(encode(arr), dtype=np.float32)
        if srgb:
            arr = srgb_encode(arr)
        arr = np.clip(arr, 0.0, 1.0)
        strip = np.round(arr * top).astype(dtype)
        q[r : r + STRIP_ROWS] = strip[..., ::-1] if strip.ndim == 3 else strip
    with atomic_path(path) as tmp:
        if not cv2.imwrite(str(tmp), q):
            raise OSError(f"could not write {path}")
    return sha256_file(path)
