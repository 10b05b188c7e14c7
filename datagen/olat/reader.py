"""FaceOLAT reader: light pattern files, capture layout, lazy (downsampled) OLAT stack loading.

Layout (the released extracted data)::

    ROOT/CamXX/<capture id>/<capture id>.<file:06d>.exr   (float, linear; or .avif, 8-bit)
    ROOT/light_pattern_per_frame.json                       (or ROOT/lights/, or --lights DIR)
    ROOT/light_pattern_metadata.json

Pattern frame ``f`` is stored in file number ``f + offset``. The offset depends on the capture (the official
alignment README lists captures whose full-lit frames sit at file numbers 0, 20, ..., 348 and captures one
later, 1, 21, ..., 349; a release has 350 files from ``.000001``): :func:`detect_frame_offset` finds it from the
full-lit frames, which are far brighter than any single-light frame; ``frame_offset`` forces it.
``light_pattern_per_frame.json`` is a list of ``[frame, light_id]`` (frames 0..F-1); ``light_id`` 0 is a
fully lit tracking frame, otherwise a 1-based index into ``light_positions`` of
``light_pattern_metadata.json`` (331 xyz in mm, rig frame).
"""

from __future__ import annotations

import functools
import json
import logging
import math
import mmap
import os
import re
import threading
from collections.abc import Iterator, Sequence
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from datagen.jobs import usable_cores
from datagen.olat.calibration import ColourCalibration
from datagen.olat.codec import check_transfer, code_lut, decode_frame, decode_transfer, default_transfer
from manifests import atomic_write
from manifests.imageio import exr_size, read_exr_planes

log = logging.getLogger(__name__)

PER_FRAME_NAME = "light_pattern_per_frame.json"
METADATA_NAME = "light_pattern_metadata.json"
METADATA_KEYS = {"light_positions", "light_patterns"}
FRAME_SUFFIXES = (".exr", ".avif")
FULL_PATTERN_DURATION = 16.55  # the duration value the released metadata stores for each light of "full"
MAX_EXTRA_FILES = 2  # files outside the pattern a capture may hold (350 files, 349 frames, offset 0 or 1)
OFFSET_MIN_RATIO = 2.0  # full-lit files must be this much brighter (linear mean) than the other files sampled
OFFSET_SAMPLES = 6  # full-lit frames decoded per candidate offset
# The official relighting script re-exposes captures ID20088..ID20116 by 2 (sub.startswith("ID2") and
# 88 <= int(sub[3:]) <= 116): (prefix, first number, last number, factor).
DEFAULT_EXPOSURE_TABLE: tuple[tuple[str, int, int, float], ...] = (("ID2", 88, 116, 2.0),)


class OlatLayoutError(ValueError):
    """Inconsistent OLAT data; the message names the file and the fix."""


@dataclass(frozen=True)
class LightFiles:
    """Both light pattern files, validated.

    ``positions_mm`` ``(N, 3)`` float64; ``frame_light`` ``(F,)`` int64: per pattern frame, 0 = full-lit,
    else the 1-based light id.
    """

    positions_mm: np.ndarray
    frame_light: np.ndarray
    source_dir: Path | None = None

    @property
    def n_lights(self) -> int:
        return int(self.positions_mm.shape[0])

    @property
    def n_frames(self) -> int:
        return int(self.frame_light.shape[0])

    def frame_of_light(self) -> np.ndarray:
        """``(N,)`` pattern frame that holds each light (0-based light index)."""
        out = np.full(self.n_lights, -1, dtype=np.int64)
        for frame, lid in enumerate(self.frame_light):
            if lid > 0:
                out[lid - 1] = frame
        return out

    def full_lit_frames(self) -> np.ndarray:
        return np.flatnonzero(self.frame_light == 0)


def find_light_dir(root: str | os.PathLike[str] | None, lights_dir: str | os.PathLike[str] | None = None) -> Path:
    """Where both light files are: ``lights_dir`` if given, else ``ROOT`` or ``ROOT/lights``."""
    candidates = [Path(lights_dir)] if lights_dir is not None else []
    if root is not None and lights_dir is None:
        candidates += [Path(root), Path(root) / "lights"]
    for c in candidates:
        if (c / PER_FRAME_NAME).is_file() and (c / METADATA_NAME).is_file():
            return c
    where = ", ".join(str(c) for c in candidates) or "(nowhere)"
    raise FileNotFoundError(
        f"{PER_FRAME_NAME} and {METADATA_NAME} not found in {where}; put them in ROOT or ROOT/lights, or pass --lights DIR"
    )


def parse_light_files(per_frame: object, metadata: object, source: str = "light files") -> LightFiles:
    """Validate the decoded JSON of both files (pure; no I/O)."""
    if not isinstance(metadata, dict):
        raise OlatLayoutError(f"{source}: {METADATA_NAME} must be a JSON object")
    unknown = set(metadata) - METADATA_KEYS
    if unknown:
        raise OlatLayoutError(f"{source}: {METADATA_NAME} has unknown keys {sorted(unknown)}; expected {sorted(METADATA_KEYS)}")
    if "light_positions" not in metadata:
        raise OlatLayoutError(f"{source}: {METADATA_NAME} lacks 'light_positions'")
    try:
        pos = np.asarray(metadata["light_positions"], dtype=np.float64)
    except (TypeError, ValueError) as exc:
        raise OlatLayoutError(f"{source}: light_positions must be a list of [x, y, z] numbers ({exc})") from exc
    if pos.size == 0:
        raise OlatLayoutError(f"{Path(source) / METADATA_NAME}: light_positions is empty; the file must list the "
                              "rig's lights as [x, y, z] mm (check the file, or pass --lights DIR)")
    if pos.ndim != 2 or pos.shape[1] != 3 or not np.all(np.isfinite(pos)):
        raise OlatLayoutError(f"{source}: light_positions must be N finite [x, y, z] triples, got shape {pos.shape}")
    n = pos.shape[0]
    if not isinstance(per_frame, list) or not all(isinstance(x, list) and len(x) == 2 for x in per_frame):
        raise OlatLayoutError(f"{source}: {PER_FRAME_NAME} must be a list of [frame, light_id] pairs")
    if not per_frame:
        raise OlatLayoutError(f"{Path(source) / PER_FRAME_NAME}: the frame list is empty; it must map every frame "
                              "to its light ([frame, light_id] pairs; check the file, or pass --lights DIR)")
    try:
        pairs = np.asarray(per_frame, dtype=np.int64)
    except (TypeError, ValueError) as exc:
        raise OlatLayoutError(f"{source}: {PER_FRAME_NAME} entries must be integers ({exc})") from exc
    frames, lids = pairs[:, 0], pairs[:, 1]
    if not np.array_equal(np.sort(frames), np.arange(len(frames))):
        raise OlatLayoutError(f"{source}: {PER_FRAME_NAME} frames must be 0..{len(frames) - 1}, each once")
    frame_light = np.empty(len(frames), dtype=np.int64)
    frame_light[frames] = lids
    if lids.min() < 0 or lids.max() > n:
        raise OlatLayoutError(f"{source}: light ids must be in 0..{n} (0 = full-lit), found {lids.min()}..{lids.max()}")
    counts = np.bincount(lids, minlength=n + 1)[1:]
    missing = np.flatnonzero(counts == 0) + 1
    if missing.size:
        raise OlatLayoutError(
            f"{source}: light id(s) {missing[:10].tolist()} have no frame in {PER_FRAME_NAME} "
            f"({missing.size} missing of {n}); every light needs exactly one OLAT frame"
        )
    dup = np.flatnonzero(counts > 1) + 1
    if dup.size:
        raise OlatLayoutError(f"{source}: light id(s) {dup[:10].tolist()} appear in more than one frame")
    return LightFiles(pos, frame_light)


def load_light_files(root: str | os.PathLike[str] | None = None, lights_dir: str | os.PathLike[str] | None = None) -> LightFiles:
    d = find_light_dir(root, lights_dir)
    docs = {}
    for name in (PER_FRAME_NAME, METADATA_NAME):  # the message names the file that is malformed
        try:
            docs[name] = json.loads((d / name).read_text(encoding="utf-8"))
        except (json.JSONDecodeError, UnicodeDecodeError) as exc:
            raise OlatLayoutError(f"{d / name}: light file is not valid JSON ({exc})") from exc
    per_frame, metadata = docs[PER_FRAME_NAME], docs[METADATA_NAME]
    lf = parse_light_files(per_frame, metadata, source=str(d))
    return LightFiles(lf.positions_mm, lf.frame_light, d)


def light_files_json(positions_mm: np.ndarray, frame_light: Sequence[int]) -> tuple[list, dict]:
    """The two JSON documents, in the released files' structure (pattern 0 = full, pattern k = OLAT_{k-1})."""
    n = int(np.asarray(positions_mm).shape[0])
    per_frame = [[int(f), int(lid)] for f, lid in enumerate(frame_light)]
    patterns = [{"name": "full", "light_index_durations": [[i, FULL_PATTERN_DURATION] for i in range(n)]}]
    patterns += [{"name": f"OLAT_{i:03d}", "light_index_durations": [[i, n]]} for i in range(n)]
    metadata = {"light_positions": np.asarray(positions_mm, dtype=np.float64).tolist(), "light_patterns": patterns}
    return per_frame, metadata


def write_light_files(out_dir: str | os.PathLike[str], positions_mm: np.ndarray, frame_light: Sequence[int]) -> dict[str, str]:
    """Write both light files atomically; returns ``{name: sha256}``."""
    per_frame, metadata = light_files_json(positions_mm, frame_light)
    parse_light_files(per_frame, metadata)  # never write what we could not read back
    out = Path(out_dir)
    return {
        PER_FRAME_NAME: atomic_write(out / PER_FRAME_NAME, json.dumps(per_frame)),
        METADATA_NAME: atomic_write(out / METADATA_NAME, json.dumps(metadata)),
    }


def default_frame_schedule(n_lights: int, full_every: int = 20, seed: int = 0) -> np.ndarray:
    """A FaceOLAT-like frame order: a full-lit frame first, then after every ``full_every`` OLAT frames and last.

    Light order is a seeded permutation (as in the release, lights are not in index order).
    """
    rng = np.random.default_rng(np.random.SeedSequence([seed, 4, 1]))
    order = rng.permutation(n_lights) + 1
    frames: list[int] = [0]
    for k, lid in enumerate(order):
        frames.append(int(lid))
        if (k + 1) % full_every == 0 and k + 1 < n_lights:
            frames.append(0)
    frames.append(0)
    return np.asarray(frames, dtype=np.int64)


def frame_file_name(capture_id: str, frame: int, suffix: str = ".exr", offset: int = 1) -> str:
    """File name of pattern ``frame`` (file number = frame + offset; our own writers use offset 1)."""
    return f"{capture_id}.{frame + offset:06d}{suffix}"


def capture_exposure(capture_id: str, table: Sequence[Sequence] = DEFAULT_EXPOSURE_TABLE) -> float:
    """Re-exposure factor of a capture from ``table`` rows ``(prefix, first, last, factor)``: a capture id
    ``prefix + digits`` with ``first <= int(digits) <= last`` gets ``factor``; others 1."""
    for prefix, first, last, factor in table:
        rest = capture_id[len(prefix):]
        if capture_id.startswith(prefix) and rest.isdigit() and int(first) <= int(rest) <= int(last):
            return float(factor)
    return 1.0


def parse_exposure_table(doc: object, source: str = "exposure table") -> tuple[tuple[str, int, int, float], ...]:
    """JSON ``[{"prefix": "ID2", "first": 88, "last": 116, "factor": 2.0}, ...]`` → table rows (pure)."""
    if not isinstance(doc, list):
        raise OlatLayoutError(f"{source}: must be a JSON list of {{prefix, first, last, factor}} objects")
    rows = []
    for row in doc:
        if not isinstance(row, dict) or set(row) != {"prefix", "first", "last", "factor"}:
            raise OlatLayoutError(f"{source}: each row needs exactly the keys prefix, first, last, factor; got {row!r}")
        if float(row["factor"]) <= 0:
            raise OlatLayoutError(f"{source}: factor must be positive, got {row['factor']}")
        rows.append((str(row["prefix"]), int(row["first"]), int(row["last"]), float(row["factor"])))
    return tuple(rows)


@dataclass(frozen=True)
class ReadOptions:
    """How frame files become linear values: ``linear = clip0(M (exposure · curve(code) - black))``.

    ``transfer`` None: the file type's default (gamma 2.2 for AVIF, linear for EXR). ``colour``: optional
    colour matrix with black level (the official ``colorcalib.mat``), applied after the re-exposure as the
    official relighting script does, then clipped at 0. ``exposure`` None: from ``exposure_table``.
    ``frame_offset`` None: detected per capture.
    """

    transfer: str | None = None
    colour: ColourCalibration | None = None
    exposure: float | None = None
    exposure_table: tuple[tuple[str, int, int, float], ...] = DEFAULT_EXPOSURE_TABLE
    frame_offset: int | None = None

    def __post_init__(self) -> None:
        if self.transfer is not None:
            check_transfer(self.transfer)
        if self.exposure is not None and not self.exposure > 0:
            raise ValueError(f"capture exposure must be positive, got {self.exposure}")

    def to_json(self) -> dict:
        """A JSON form (for job contexts); :meth:`from_json` reads it back."""
        return {"transfer": self.transfer, "colour": None if self.colour is None else self.colour.to_json(),
                "exposure": self.exposure, "exposure_table": [list(r) for r in self.exposure_table],
                "frame_offset": self.frame_offset}

    @classmethod
    def from_json(cls, doc: dict | None) -> ReadOptions:
        if not doc:
            return cls()
        unknown = set(doc) - {"transfer", "colour", "exposure", "exposure_table", "frame_offset"}
        if unknown:
            raise ValueError(f"read options: unknown keys {sorted(unknown)}")
        c = doc.get("colour")
        colour = None if c is None else ColourCalibration(np.asarray(c["matrix"], np.float64),
                                                          np.asarray(c["black_level"], np.float64), c.get("source"))
        table = DEFAULT_EXPOSURE_TABLE if doc.get("exposure_table") is None else tuple(
            (str(a), int(b), int(c_), float(d)) for a, b, c_, d in doc["exposure_table"])
        return cls(doc.get("transfer"), colour, doc.get("exposure"), table, doc.get("frame_offset"))


@dataclass(frozen=True)
class FrameReading:
    """The resolved reading of one capture (recorded in weights and manifests)."""

    transfer: str
    exposure: float
    colour: ColourCalibration | None = None

    def linearize(self, decoded) -> np.ndarray:
        """A :class:`~datagen.olat.codec.DecodedFrame` → linear float32 ``(H, W, 3)``."""
        if decoded.codes is not None:
            img = _lut(decoded.bit_depth, self.transfer)[decoded.codes]
        else:
            img = decoded.values if self.transfer == "linear" else decode_transfer(decoded.values, self.transfer)
        if self.exposure != 1.0:
            img = img * np.float32(self.exposure)
        if self.colour is not None:
            img = np.maximum(self.colour.apply(img), 0.0)
        return np.asarray(img, dtype=np.float32)

    def to_json(self) -> dict:
        return {"transfer": self.transfer, "capture_exposure": self.exposure,
                "colour": None if self.colour is None else self.colour.to_json()}


@functools.lru_cache(maxsize=8)
def _lut(bit_depth: int, transfer: str) -> np.ndarray:
    return code_lut(bit_depth, transfer)


def decode_threads() -> int:
    """Frames :func:`load_stack` decodes at once: this process's share of the cores, as the job runner gives it
    (``OMP_NUM_THREADS``, which ``datagen.jobs`` sets in each pool worker to the cores over the workers), else
    the cores this process may run on."""
    given = os.environ.get("OMP_NUM_THREADS", "")
    if given.isdigit() and int(given) > 0:
        return int(given)
    return len(usable_cores())


POPULATE_MIN_BYTES = 64 << 20  # arrays from this size are mapped with their pages at once (Linux)


def zeroed(shape: tuple[int, ...], dtype: type = np.float32) -> np.ndarray:
    """``np.zeros(shape, dtype)``; from ``POPULATE_MIN_BYTES`` on Linux an anonymous mapping with ``MAP_POPULATE``
    (the same zeros, every page mapped inside the one ``mmap`` call instead of as the decode first writes it).
    The kernel still faults in every 4 KB page (the page-fault count is the same: 147,456 either way for 576 MiB,
    ``ru_minflt``; a 331-light 1024^2 stack is 1M), it saves only the trap into the kernel and back per page (a
    331-light 1024^2 stack 3.0 → 2.0-2.5 CPU-s allocated and written). Every page is backed at once, so the
    planes of bad-frame lights, never written, now hold memory too (3 planes of float32: 12.6 MB per light at
    1024^2), where ``np.zeros``'s untouched pages cost none. Unmapped when its last view is gone. Falls back to
    ``np.zeros`` where the flag or the mapping is not available."""
    nbytes = int(np.prod(shape)) * np.dtype(dtype).itemsize
    populate = getattr(mmap, "MAP_POPULATE", None)
    if populate is None or nbytes < POPULATE_MIN_BYTES:
        return np.zeros(shape, dtype)
    try:
        mapping = mmap.mmap(-1, nbytes, flags=mmap.MAP_PRIVATE | mmap.MAP_ANONYMOUS | populate)
    except (OSError, ValueError):
        return np.zeros(shape, dtype)
    return np.frombuffer(mapping, dtype).reshape(shape)  # unmapped when the last view is gone


def _lookup_planes(lut: np.ndarray, codes: np.ndarray, planes: np.ndarray) -> None:
    """``planes[c] = lut[codes[..., c]]`` for interleaved codes ``(H, W, 3)`` into float32 ``(3, H, W)``. 8-bit
    codes: split into contiguous planes, then OpenCV's table look-up (the same float32 entries, so the same
    values bit for bit; a 1024^2 frame in about 3 ms of CPU against 8-13 for ``np.take`` on the strided
    channels); deeper codes: ``np.take``."""
    if codes.dtype == np.uint8 and lut.shape == (256,) and lut.dtype == np.float32:
        import cv2

        for c, plane in enumerate(cv2.split(np.ascontiguousarray(codes))):
            target = planes[c]
            got = cv2.LUT(plane, lut, dst=target) if target.flags.c_contiguous else cv2.LUT(plane, lut)
            if not np.shares_memory(got, target):  # a strided target, or OpenCV made its own array: copied in
                target[...] = got
        return
    for c in range(3):
        np.take(lut, codes[..., c], out=planes[c])


def _downsample(img: np.ndarray, factor: int) -> np.ndarray:
    if factor == 1:
        return img
    h, w = img.shape[:2]
    h2, w2 = h // factor, w // factor
    crop = img[: h2 * factor, : w2 * factor]
    return crop.reshape(h2, factor, w2, factor, -1).mean(axis=(1, 3), dtype=np.float64).astype(np.float32)


def read_frame_image(path: Path, reading: FrameReading | None = None) -> np.ndarray:
    """One frame as float32 ``(H, W, 3)`` linear RGB (default reading: the file type's transfer, no matrix)."""
    r = reading or FrameReading(default_transfer(path.suffix), 1.0)
    return r.linearize(decode_frame(path))


def read_frame_planes(path: Path, reading: FrameReading | None = None, out: np.ndarray | None = None) -> np.ndarray:
    """:func:`read_frame_image` channel-major, float32 ``(3, H, W)``, the same values bit for bit. Without a
    colour matrix no interleaved image is made: an EXR's channels are read as stored, an AVIF's codes
    looked up per channel; the re-exposure is the same float32 product. With a matrix, the interleaved
    image transposed. ``out`` (float32 ``(3, H, W)``, e.g. a view into a stack) receives the values when the
    frame has its size, and is returned; else the result is a new array (the caller compares sizes)."""
    r = reading or FrameReading(default_transfer(path.suffix), 1.0)
    if r.colour is not None:
        planes = np.ascontiguousarray(np.moveaxis(read_frame_image(path, r), -1, 0))
    elif path.suffix.lower() == ".exr":
        planes = read_exr_planes(path, out if r.transfer == "linear" else None)
        if r.transfer != "linear":
            planes = decode_transfer(planes, r.transfer)
    else:
        decoded = decode_frame(path)
        lut = _lut(decoded.bit_depth, r.transfer)
        fits = out is not None and out.shape == (3, *decoded.shape) and out.dtype == np.float32
        planes = out if fits else np.empty((3, *decoded.shape), np.float32)
        _lookup_planes(lut, decoded.codes, planes)
    if r.exposure != 1.0 and r.colour is None:
        planes *= np.float32(r.exposure)
    if out is not None and planes is not out and planes.shape == out.shape:
        np.copyto(out, planes)
        return out
    return planes


@dataclass(frozen=True)
class OlatCapture:
    """One subject-camera capture folder ``ROOT/<camera>/<capture_id>``; file number = frame + ``frame_offset``."""

    root: Path
    camera: str
    capture_id: str
    lights: LightFiles
    suffix: str = ".exr"
    frame_offset: int = 1
    reading: FrameReading | None = None
    offset_evidence: dict | None = None

    @property
    def folder(self) -> Path:
        return self.root / self.camera / self.capture_id

    @property
    def frame_reading(self) -> FrameReading:
        return self.reading or FrameReading(default_transfer(self.suffix), 1.0)

    def frame_path(self, frame: int) -> Path:
        return self.folder / frame_file_name(self.capture_id, frame, self.suffix, self.frame_offset)

    def file_numbers(self) -> set[int]:
        return present_file_numbers(self.folder, self.capture_id, self.suffix)

    def present_frames(self) -> set[int]:
        return {n - self.frame_offset for n in self.file_numbers()}

    def extra_files(self) -> list[int]:
        """File numbers outside the pattern (e.g. the 350th file of a release)."""
        n = self.lights.n_frames
        return sorted(f + self.frame_offset for f in self.present_frames() if f >= n or f < 0)

    def check(self, bad_frames: Sequence[int] = ()) -> None:
        """Frame count and light coverage; raises :class:`OlatLayoutError` naming what is wrong."""
        present = self.present_frames()
        n = self.lights.n_frames
        extra = self.extra_files()
        if len(extra) > MAX_EXTRA_FILES:
            raise OlatLayoutError(
                f"{self.folder}: {len(present)} frame files but the light pattern has {n} frames (files "
                f"{extra[:5]} are beyond it with file = frame + {self.frame_offset}); wrong light files? pass --lights DIR"
            )
        bad = set(int(b) for b in bad_frames)
        olat = set(int(f) for f in self.lights.frame_of_light())
        missing = sorted(olat - present - bad)
        if missing:
            lids = [int(self.lights.frame_light[f]) for f in missing[:5]]
            raise OlatLayoutError(
                f"{self.folder}: wrong frame count: {len(present)} of {n} frame files; missing file numbers "
                f"{[f + self.frame_offset for f in missing[:5]]} (light ids {lids}) with file = frame + "
                f"{self.frame_offset}; list them as bad frames to skip them, or check --frame-offset"
            )

    def read(self, frame: int, downsample: int = 1) -> np.ndarray:
        return _downsample(read_frame_image(self.frame_path(int(frame)), self.frame_reading), downsample)

    def read_planes(self, frame: int, downsample: int = 1, out: np.ndarray | None = None) -> np.ndarray:
        """:meth:`read` channel-major, ``(3, H', W')`` float32, into ``out`` when it has the frame's size
        (:func:`read_frame_planes`; downsampled as ``read``)."""
        if downsample == 1:
            return read_frame_planes(self.frame_path(int(frame)), self.frame_reading, out)
        planes = np.moveaxis(self.read(frame, downsample), -1, 0)
        if out is not None and out.shape == planes.shape:
            np.copyto(out, planes)
            return out
        return np.ascontiguousarray(planes)

    def image_size(self, bad_frames: Sequence[int] = ()) -> tuple[int, int]:
        """``(H, W)`` of the first readable OLAT frame (an EXR's from its header)."""
        bad = set(bad_frames)
        for frame in self.lights.frame_of_light():
            if frame not in bad:
                path = self.frame_path(int(frame))
                return exr_size(path) if path.suffix.lower() == ".exr" else decode_frame(path).shape
        raise OlatLayoutError(f"{self.folder}: every OLAT frame is listed as bad")

    def iter_olat(self, bad_frames: Sequence[int] = (), downsample: int = 1) -> Iterator[tuple[int, np.ndarray]]:
        """Yield ``(light index (0-based), image (H', W', 3) float32)`` lazily, skipping bad frames."""
        bad = set(int(b) for b in bad_frames)
        for li, frame in enumerate(self.lights.frame_of_light()):
            if int(frame) in bad:
                continue
            yield li, self.read(int(frame), downsample)

    def full_lit(self, downsample: int = 1) -> list[np.ndarray]:
        present = self.present_frames()
        return [self.read(int(f), downsample) for f in self.lights.full_lit_frames() if int(f) in present]

    def record(self) -> dict:
        """What was read and how (for weights.json and manifests)."""
        return {"camera": self.camera, "capture_id": self.capture_id, "suffix": self.suffix,
                "frame_offset": self.frame_offset, "file_numbers": "file = pattern frame + frame_offset",
                "extra_files": self.extra_files(), "offset_evidence": self.offset_evidence,
                **self.frame_reading.to_json()}


def stray_files(folder: Path, capture_id: str, suffix: str) -> list[str]:
    """Names in a capture folder that are not its frame files ``<capture_id>.NNNNNN<suffix>`` (hidden files
    aside): never read, so worth a word."""
    pat = re.compile(re.escape(capture_id) + r"\.(\d{6})" + re.escape(suffix) + "$")
    return sorted(f.name for f in folder.iterdir() if not f.name.startswith(".") and not pat.match(f.name))


def present_file_numbers(folder: Path, capture_id: str, suffix: str) -> set[int]:
    pat = re.compile(re.escape(capture_id) + r"\.(\d{6})" + re.escape(suffix) + "$")
    return {int(m.group(1)) for f in folder.iterdir() if (m := pat.match(f.name))}


def feasible_offsets(file_numbers: set[int], lights: LightFiles, bad_frames: Sequence[int] = ()) -> list[int]:
    """Offsets (file = frame + offset) under which every OLAT frame that is not bad has its file."""
    if not file_numbers:
        return []
    bad = set(int(b) for b in bad_frames)
    olat = [int(f) for f in lights.frame_of_light() if int(f) not in bad]
    lo, hi = min(file_numbers) - lights.n_frames, max(file_numbers)
    return [o for o in range(lo, hi + 1) if all(f + o in file_numbers for f in olat)]


def detect_frame_offset(
    folder: Path, capture_id: str, suffix: str, lights: LightFiles, reading: FrameReading,
    bad_frames: Sequence[int] = (),
) -> tuple[int, dict]:
    """The file ↔ pattern offset of one capture, from the full-lit frames (far brighter than any OLAT frame).

    For every feasible offset, up to ``OFFSET_SAMPLES`` of its full-lit files (interior ones first) are decoded;
    the offset whose full-lit files are all brighter than ``OFFSET_MIN_RATIO`` times the median of every other
    sampled file wins. Returns ``(offset, evidence)``; raises :class:`OlatLayoutError` when none fits.
    """
    numbers = present_file_numbers(folder, capture_id, suffix)
    cands = feasible_offsets(numbers, lights, bad_frames)
    if not cands:
        bad = set(int(b) for b in bad_frames)
        olat = [int(f) for f in lights.frame_of_light() if int(f) not in bad]
        near = sorted(range(-1, 4), key=lambda o: sum(f + o not in numbers for f in olat))[0] if numbers else 1
        gaps = [f + near for f in olat if f + near not in numbers]
        raise OlatLayoutError(
            f"{folder}: no file <-> pattern offset fits: {len(numbers)} files cannot hold the {lights.n_lights} "
            f"OLAT frames of the {lights.n_frames}-frame pattern at any offset (with file = frame + {near}: "
            f"{len(gaps)} files missing, e.g. {gaps[:5]}); wrong light files (--lights), or force --frame-offset N and "
            f"list the missing frames with --bad-frames"
        )
    full = [int(f) for f in lights.full_lit_frames()]
    interior = full[1:-1] or full
    picks = [interior[i] for i in np.linspace(0, len(interior) - 1, min(OFFSET_SAMPLES, len(interior))).round().astype(int)]
    cache: dict[int, float] = {}

    def brightness(n: int) -> float:
        if n not in cache:
            img = reading.linearize(decode_frame(folder / f"{capture_id}.{n:06d}{suffix}"))
            cache[n] = float(img.mean(dtype=np.float64))
        return cache[n]

    sets = {o: [f + o for f in picks if f + o in numbers] for o in cands}
    for o in cands:
        for n in sets[o]:
            brightness(n)
    best, best_ratio = None, 0.0
    for o in cands:
        own = [cache[n] for n in sets[o]]
        others = [v for n, v in cache.items() if n not in sets[o]]
        if not own or not others:
            continue
        ref = float(np.median(others))
        ratio = min(own) / ref if ref > 0 else (math.inf if min(own) > 0 else 0.0)
        if ratio > best_ratio:
            best, best_ratio = o, ratio
    evidence = {"candidates": cands, "sampled_frames": picks, "ratio": best_ratio if math.isfinite(best_ratio) else None,
                "min_ratio": OFFSET_MIN_RATIO}
    if len(cands) == 1 and best is None:
        return cands[0], {**evidence, "note": "only one offset is feasible"}
    if best is None or best_ratio < OFFSET_MIN_RATIO:
        raise OlatLayoutError(
            f"{folder}: no file <-> pattern offset fits: at the best offset ({best}) the full-lit files are only "
            f"{best_ratio:.2f}x as bright as the others (need {OFFSET_MIN_RATIO}x); check the light files (--lights) "
            f"or force it with --frame-offset N (file = frame + N)"
        )
    log.info("%s: file = frame + %d (full-lit files %.1fx brighter than the others)", folder, best, best_ratio)
    return best, {**evidence, "offset": best}


@dataclass(frozen=True)
class OlatStack:
    """A decoded stack, planar: ``planes`` ``(3, N, H*W)`` float32 (channel, light, pixel).

    ``valid`` ``(N,)`` bool: False for lights whose frame was skipped as bad (their plane is zero).
    The planar layout makes relighting one matrix product per channel.
    """

    planes: np.ndarray
    valid: np.ndarray
    height: int
    width: int

    @property
    def n_lights(self) -> int:
        return int(self.planes.shape[1])

    def image(self, light: int) -> np.ndarray:
        """OLAT image of one light, ``(H, W, 3)`` float32."""
        return np.ascontiguousarray(self.planes[:, light].reshape(3, self.height, self.width).transpose(1, 2, 0))

    @classmethod
    def from_images(cls, images: np.ndarray, valid: np.ndarray | None = None) -> OlatStack:
        """From ``(N, H, W, 3)`` images (e.g. a synthetic stack)."""
        imgs = np.asarray(images, dtype=np.float32)
        n, h, w, _ = imgs.shape
        planes = np.ascontiguousarray(imgs.reshape(n, h * w, 3).transpose(2, 0, 1))
        v = np.ones(n, dtype=bool) if valid is None else np.asarray(valid, dtype=bool)
        return cls(planes, v, h, w)


def open_capture(
    root: str | os.PathLike[str],
    camera: str,
    subject: str,
    lights_dir: str | os.PathLike[str] | None = None,
    read: ReadOptions | None = None,
    bad_frames: Sequence[int] = (),
) -> OlatCapture:
    """Locate ``ROOT/<camera>/<subject>``; ``subject`` may be a unique prefix of the capture id.

    Resolves how its files are read (``read``: transfer, colour matrix, re-exposure) and the file ↔ pattern
    offset (forced by ``read.frame_offset``, else detected from the full-lit frames).
    """
    r = Path(root)
    cam_dir = r / camera
    if not cam_dir.is_dir():
        cams = sorted(p.name for p in r.iterdir() if p.is_dir() and p.name.startswith("Cam")) if r.is_dir() else []
        raise FileNotFoundError(f"{cam_dir}: no such camera folder; cameras here: {cams[:10]}")
    exact = cam_dir / subject
    if exact.is_dir():
        capture_id = subject
    else:
        hits = sorted(p.name for p in cam_dir.iterdir() if p.is_dir() and p.name.startswith(subject))
        if len(hits) != 1:
            raise FileNotFoundError(f"{exact}: no unique capture folder for subject {subject!r} (matches: {hits[:5]})")
        capture_id = hits[0]
    lights = load_light_files(r, lights_dir)
    folder = cam_dir / capture_id
    suffix = next((s for s in FRAME_SUFFIXES if any(folder.glob(f"{capture_id}.*{s}"))), None)
    if suffix is None:
        raise OlatLayoutError(f"{folder}: no frame files {capture_id}.NNNNNN.exr or .avif")
    opts = read or ReadOptions()
    exposure = opts.exposure if opts.exposure is not None else capture_exposure(capture_id, opts.exposure_table)
    reading = FrameReading(opts.transfer or default_transfer(suffix), exposure, opts.colour)
    if opts.frame_offset is not None:
        offset, evidence = int(opts.frame_offset), {"offset": int(opts.frame_offset), "forced": True}
    else:
        offset, evidence = detect_frame_offset(folder, capture_id, suffix, lights, reading, bad_frames)
    capture = OlatCapture(r, camera, capture_id, lights, suffix, offset, reading, evidence)
    _warn_unread(capture)
    return capture


_WARNED: set[tuple[Path, tuple[str, ...]]] = set()  # (folder, unread names) already named in this process


def unread_frame_files(capture: OlatCapture) -> list[int]:
    """File numbers of frame files outside the light pattern that are not the release's extra files next to it
    (up to ``MAX_EXTRA_FILES`` files right before or right after the pattern's files, as ``capture.extra_files``
    allows: an offset-0 capture's files 349, 350 hold the next cycle's frames 0, 1): a ``<id>.000999.exr`` in a
    349-frame capture, never read."""
    n, o = capture.lights.n_frames, capture.frame_offset
    near = range(o - MAX_EXTRA_FILES, o), range(o + n, o + n + MAX_EXTRA_FILES)
    return [f for f in capture.extra_files() if not any(f in r for r in near)]


def _warn_unread(capture: OlatCapture) -> None:
    """One WARNING per capture folder (and process) naming the files in it that are never read: frame-numbered
    files outside the light pattern (:func:`unread_frame_files`) and names that are not frame files at all
    (:func:`stray_files`), with their counts. A warning, not an error: frames are read by their exact names, so
    such a file changes no output, and a misnamed frame of the pattern is an error (a missing frame) in
    :meth:`OlatCapture.check`."""
    outside = [f"{capture.capture_id}.{f:06d}{capture.suffix}" for f in unread_frame_files(capture)]
    other = stray_files(capture.folder, capture.capture_id, capture.suffix)
    key = (capture.folder, (*outside, *other))
    if not key[1] or key in _WARNED:
        return
    _WARNED.add(key)
    parts = []
    if outside:
        parts.append(
            f"{len(outside)} frame file(s) outside the {capture.lights.n_frames}-frame light pattern (file = "
            f"frame + {capture.frame_offset}): {_names(outside)}"
        )
    if other:
        parts.append(f"{len(other)} file(s) that are not frames of {capture.capture_id}: {_names(other)}")
    log.warning("%s: %d file(s) not read: %s", capture.folder, len(key[1]), "; ".join(parts))


def _names(names: list[str], shown: int = 5) -> str:
    return ", ".join(names[:shown]) + (f" ... ({len(names) - shown} more)" if len(names) > shown else "")


def load_stack(
    capture: OlatCapture,
    bad_frames: Sequence[int] = (),
    downsample: int = 1,
    progress: bool = True,
    dtype: type = np.float32,
    out: np.ndarray | None = None,
    threads: int | None = None,
) -> OlatStack:
    """Decode one subject-camera stack into a preallocated planar array (one stack in memory at a time).

    Bad frames are skipped: their lights are marked invalid and get no weight (their cells go to the
    nearest valid light in :mod:`datagen.olat.weights`). ``dtype`` float16 halves the memory (half precision:
    relative rounding 2^-11, below an 8-bit AVIF code step and the 10/12-bit ones at mid range). ``out``: the
    ``(3, N, H*W)`` array of ``dtype`` to decode into (e.g. the memory of a released stack, whatever it holds:
    every valid light's planes are overwritten and the bad-frame lights' set to zero); else a new one
    (:func:`zeroed`). ``threads``: frames decoded at once (default :func:`decode_threads`, this process's share
    of the cores); each frame goes into its own planes, so the values do not depend on it (the codecs and
    OpenCV's look-up release the GIL: the decode at a camera switch runs on the worker's cores, not one).
    """
    from manifests.progress import tqdm

    capture.check(bad_frames)
    h, w = capture.image_size(bad_frames)
    h2, w2 = h // downsample, w // downsample
    n = capture.lights.n_lights
    if out is None:
        planes = zeroed((3, n, h2 * w2), dtype)
    elif out.shape != (3, n, h2 * w2) or out.dtype != np.dtype(dtype):
        raise ValueError(f"out must be {(3, n, h2 * w2)} {np.dtype(dtype)}, got {out.shape} {out.dtype}")
    else:
        planes = out
    valid = np.zeros(n, dtype=bool)
    frames = capture.lights.frame_of_light()
    bad = set(int(b) for b in bad_frames)
    todo = [(li, int(f)) for li, f in enumerate(frames) if int(f) not in bad]
    # float32: each frame read straight into its place (planar as stored: no interleaved or transposing copy)
    direct = planes.dtype == np.float32

    def decode(job: tuple[int, int]) -> int:
        li, frame = job
        dst = planes[:, li].reshape(3, h2, w2)
        img = capture.read_planes(frame, downsample, dst if direct else None)
        if img.shape[1:] != (h2, w2):
            raise OlatLayoutError(
                f"{capture.frame_path(frame)}: mismatched image size {img.shape[2]}x{img.shape[1]} "
                f"(after downsampling), the stack is {w2}x{h2}; all frames of a capture must have one size"
            )
        if img is not dst:
            dst[...] = img
        return li

    bar = tqdm(total=len(todo), desc=f"decode {capture.camera}", disable=not progress, unit="img")
    workers = max(1, min(len(todo), decode_threads() if threads is None else int(threads)))
    try:
        if workers == 1 and threading.current_thread() is not threading.main_thread():
            for job in todo:
                valid[decode(job)] = True
                bar.update(1)
        else:  # one frame at a time too goes to a pool thread when called from the main thread (see below)
            from concurrent.futures import ThreadPoolExecutor

            # On the main thread glibc's main heap hands each frame's codec buffers (OpenEXR's 3 channel arrays)
            # back to the kernel and faults them in again: 1,600 page faults and ~7 ms of kernel time per 1024²
            # EXR frame (2.5 CPU-s per 331-frame stack), none on a thread's own arena. A pool worker
            # (OMP_NUM_THREADS=1) decoded its stacks so.
            with ThreadPoolExecutor(workers, thread_name_prefix="olat-decode") as pool:
                try:
                    for li in pool.map(decode, todo):  # in order: the first failing frame's error is raised
                        valid[li] = True
                        bar.update(1)
                except BaseException:
                    pool.shutdown(wait=True, cancel_futures=True)  # the frames not started are not decoded
                    raise
    finally:
        bar.close()
    if not valid.any():
        raise OlatLayoutError(f"{capture.folder}: no usable OLAT frame")
    if out is not None:
        for li in np.flatnonzero(~valid):  # a reused array: the bad-frame lights' planes as a new one has them
            planes[:, li] = 0
    log.info("%s: decoded %d/%d lights at %dx%d", capture.folder, int(valid.sum()), n, w2, h2)
    return OlatStack(planes, valid, h2, w2)
