"""Frame codecs of a FaceOLAT release: AVIF (8, 10, 12-bit) and EXR decoding, transfer curves, AVIF encoding.

The official colour-calibration step writes ``clip(255 · max(M (rgb - b), 0) ** (1/2.2))`` as 8-bit AVIF
(quality 95): a pure power curve of 2.2, not the sRGB curve. Decoding therefore needs an explicit transfer:

- ``gamma2.2``: ``linear = code ** 2.2`` (the official release; our default for AVIF),
- ``srgb``: IEC 61966-2-1 (what the official relighting script's ``--srgb-input`` assumes),
- ``linear``: values used as they are (EXR; the official relighting script's default).

Decoders (measured, see docs/olat.md): Pillow (>= 11.3 ships libavif) decodes AVIF to 8 bits per channel only, so a
10 or 12-bit file read through Pillow silently loses its extra bits. ``imagecodecs`` (libavif) decodes them to
``uint16`` at their own depth. 8-bit files go through Pillow, deeper ones through imagecodecs; the bit depth is
read from the file's ``av1C`` box first, so nothing is truncated without notice.
"""

from __future__ import annotations

import io
import os
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from manifests.imageio import ImageReadError, read_exr

TRANSFERS = ("linear", "srgb", "gamma2.2")
AVIF_QUALITY = 95  # the official exr2avif.py default
_AV1C = b"av1C"


def default_transfer(suffix: str) -> str:
    """``gamma2.2`` for AVIF (the official release), ``linear`` for EXR."""
    return "gamma2.2" if suffix.lower() == ".avif" else "linear"


def check_transfer(name: str) -> str:
    if name not in TRANSFERS:
        raise ValueError(f"unknown transfer {name!r}; choose one of {', '.join(TRANSFERS)} (--transfer)")
    return name


def decode_transfer(encoded: np.ndarray, transfer: str) -> np.ndarray:
    """Encoded values in [0, 1] → linear, float32 (pure math)."""
    x = np.asarray(encoded, dtype=np.float64)
    if transfer == "linear":
        out = x
    elif transfer == "gamma2.2":
        out = np.power(np.clip(x, 0.0, None), 2.2)
    elif transfer == "srgb":
        x = np.clip(x, 0.0, 1.0)
        out = np.where(x <= 0.04045, x / 12.92, ((x + 0.055) / 1.055) ** 2.4)
    else:
        check_transfer(transfer)
    return out.astype(np.float32)


def encode_transfer(linear: np.ndarray, transfer: str) -> np.ndarray:
    """Linear → encoded in [0, 1] (clipped), float64; the inverse of :func:`decode_transfer`."""
    x = np.clip(np.asarray(linear, dtype=np.float64), 0.0, 1.0)
    if transfer == "linear":
        return x
    if transfer == "gamma2.2":
        return np.power(x, 1.0 / 2.2)
    if transfer == "srgb":
        return np.where(x <= 0.0031308, 12.92 * x, 1.055 * np.power(x, 1.0 / 2.4) - 0.055)
    check_transfer(transfer)
    raise AssertionError  # unreachable


def code_lut(bit_depth: int, transfer: str) -> np.ndarray:
    """Linear value of every code of a ``bit_depth``-bit file, float32 ``(2**bit_depth,)``."""
    maxv = (1 << bit_depth) - 1
    return decode_transfer(np.arange(maxv + 1, dtype=np.float64) / maxv, transfer)


def avif_bit_depth(path: str | os.PathLike[str]) -> int:
    """Bits per channel of an AVIF file from its ``av1C`` box (AV1 codec configuration: high_bitdepth, twelve_bit)."""
    p = Path(path)
    with open(p, "rb") as f:
        head = f.read(1 << 16)
    i = head.find(_AV1C)
    if i < 0 or i + 7 > len(head):
        raise ImageReadError(f"{p}: no AV1 configuration (av1C) box; not an AVIF image?")
    flags = head[i + 6]  # av1C payload: marker/version, profile/level, then tier|high_bitdepth|twelve_bit|...
    high, twelve = (flags >> 6) & 1, (flags >> 5) & 1
    return 12 if (high and twelve) else (10 if high else 8)


@dataclass(frozen=True)
class DecodedFrame:
    """``codes``: integer codes ``(H, W, 3)`` (uint8 or uint16) for AVIF, else None; ``values``: float32 for EXR."""

    codes: np.ndarray | None
    values: np.ndarray | None
    bit_depth: int
    decoder: str

    @property
    def shape(self) -> tuple[int, int]:
        a = self.codes if self.codes is not None else self.values
        return int(a.shape[0]), int(a.shape[1])


def decode_avif(path: str | os.PathLike[str]) -> DecodedFrame:
    p = Path(path)
    depth = avif_bit_depth(p)
    if depth == 8:
        from PIL import Image, features

        if not features.check("avif"):
            raise ImageReadError(f"{p}: this Pillow has no AVIF support; install Pillow >= 11.3 (its wheels ship libavif)")
        try:
            with Image.open(p) as im:
                arr = np.asarray(im.convert("RGB"))
        except Exception as exc:  # Pillow raises several types for corrupt data
            raise ImageReadError(f"{p}: cannot decode AVIF ({exc})") from exc
        return DecodedFrame(np.ascontiguousarray(arr), None, 8, "pillow")
    try:
        import imagecodecs
    except ImportError as exc:
        raise ImageReadError(
            f"{p}: {depth}-bit AVIF needs imagecodecs (Pillow decodes AVIF to 8 bits only); pip install imagecodecs"
        ) from exc
    try:
        arr = imagecodecs.avif_decode(p.read_bytes())
    except Exception as exc:
        raise ImageReadError(f"{p}: cannot decode AVIF ({exc})") from exc
    if arr.ndim != 3 or arr.shape[2] < 3:
        raise ImageReadError(f"{p}: expected an RGB AVIF, got shape {arr.shape}")
    return DecodedFrame(np.ascontiguousarray(arr[..., :3]), None, depth, "imagecodecs")


def decode_frame(path: str | os.PathLike[str]) -> DecodedFrame:
    """Decode one frame file (``.avif`` or ``.exr``) without any curve."""
    p = Path(path)
    if not p.is_file():
        raise ImageReadError(f"{p}: no such file")
    if p.suffix.lower() == ".avif":
        return decode_avif(p)
    img = read_exr(p)
    if img.ndim != 3 or img.shape[2] != 3:
        raise ImageReadError(f"{p}: expected an RGB image, got shape {img.shape}")
    return DecodedFrame(None, img, 32, "openexr")


def encode_avif(codes: np.ndarray, bit_depth: int = 8, quality: int = AVIF_QUALITY) -> bytes:
    """Integer codes ``(H, W, 3)`` → AVIF bytes. 8-bit: Pillow (as the official exr2avif.py); 10/12-bit: imagecodecs."""
    c = np.ascontiguousarray(codes)
    if bit_depth == 8:
        from PIL import Image

        if c.dtype != np.uint8:
            raise ValueError("8-bit AVIF needs uint8 codes")
        buf = io.BytesIO()
        Image.fromarray(c, "RGB").save(buf, "AVIF", quality=quality)
        return buf.getvalue()
    if bit_depth not in (10, 12):
        raise ValueError(f"AVIF bit depth must be 8, 10 or 12, got {bit_depth}")
    import imagecodecs

    if c.dtype != np.uint16 or int(c.max(initial=0)) >= (1 << bit_depth):
        raise ValueError(f"{bit_depth}-bit AVIF needs uint16 codes below {1 << bit_depth}")
    return imagecodecs.avif_encode(c, level=quality, bitspersample=bit_depth, numthreads=2)


def quantize(encoded: np.ndarray, bit_depth: int, rounding: str = "truncate") -> np.ndarray:
    """Encoded [0, 1] → integer codes. ``truncate`` is what the official exr2avif.py does (``astype(uint8)``)."""
    maxv = (1 << bit_depth) - 1
    x = np.clip(np.asarray(encoded, dtype=np.float64) * maxv, 0, maxv)
    x = np.floor(x) if rounding == "truncate" else np.rint(x)
    return x.astype(np.uint8 if bit_depth == 8 else np.uint16)
