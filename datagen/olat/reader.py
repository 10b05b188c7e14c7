"""FaceOLAT reader: light pattern files, capture layout, lazy (downsampled) OLAT stack loading.

Layout (the released extracted data)::

    ROOT/CamXX/<capture id>/<capture id>.<file:06d>.exr   (float, linear; or .avif, 8-bit)
    ROOT/light_pattern_per_frame.json                       (or ROOT/lights/, or --lights DIR)
    ROOT/light_pattern_metadata.json

Pattern frame ``f`` is stored in file number ``f + 1`` (``.000001`` holds frame 0).
``light_pattern_per_frame.json`` is a list of ``[frame, light_id]`` (frames 0..F-1); ``light_id`` 0 is a
fully lit tracking frame, otherwise a 1-based index into ``light_positions`` of
``light_pattern_metadata.json`` (331 xyz in mm, rig frame).
"""

from __future__ import annotations

import json
import logging
import os
import re
from collections.abc import Iterator, Sequence
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from manifests import atomic_write
from manifests.imageio import ImageReadError, read_exr

log = logging.getLogger(__name__)

PER_FRAME_NAME = "light_pattern_per_frame.json"
METADATA_NAME = "light_pattern_metadata.json"
METADATA_KEYS = {"light_positions", "light_patterns"}
FRAME_SUFFIXES = (".exr", ".avif")
FULL_PATTERN_DURATION = 16.55  # the duration value the released metadata stores for each light of "full"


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
    if pos.ndim != 2 or pos.shape[1] != 3 or not np.all(np.isfinite(pos)):
        raise OlatLayoutError(f"{source}: light_positions must be N finite [x, y, z] triples, got shape {pos.shape}")
    n = pos.shape[0]
    if not isinstance(per_frame, list) or not all(isinstance(x, list) and len(x) == 2 for x in per_frame):
        raise OlatLayoutError(f"{source}: {PER_FRAME_NAME} must be a list of [frame, light_id] pairs")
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


def frame_file_name(capture_id: str, frame: int, suffix: str = ".exr") -> str:
    """File name of pattern ``frame`` (file number = frame + 1)."""
    return f"{capture_id}.{frame + 1:06d}{suffix}"


def _downsample(img: np.ndarray, factor: int) -> np.ndarray:
    if factor == 1:
        return img
    h, w = img.shape[:2]
    h2, w2 = h // factor, w // factor
    crop = img[: h2 * factor, : w2 * factor]
    return crop.reshape(h2, factor, w2, factor, -1).mean(axis=(1, 3), dtype=np.float64).astype(np.float32)


def read_frame_image(path: Path) -> np.ndarray:
    """One frame as float32 ``(H, W, 3)`` linear RGB (EXR; AVIF decoded to [0, 1] without a curve)."""
    if path.suffix.lower() == ".exr":
        img = read_exr(path)
    else:
        import cv2

        arr = cv2.imread(str(path), cv2.IMREAD_UNCHANGED)
        if arr is None:
            raise ImageReadError(
                f"{path}: cannot decode AVIF (this OpenCV build lacks an AVIF reader); use the EXR release"
            )
        scale = 65535.0 if arr.dtype == np.uint16 else 255.0
        img = np.ascontiguousarray(arr[..., 2::-1], dtype=np.float32) / scale  # linear: no colour curve
    if img.ndim != 3 or img.shape[2] != 3:
        raise ImageReadError(f"{path}: expected an RGB image, got shape {img.shape}")
    return img


@dataclass(frozen=True)
class OlatCapture:
    """One subject-camera capture folder ``ROOT/<camera>/<capture_id>``."""

    root: Path
    camera: str
    capture_id: str
    lights: LightFiles
    suffix: str = ".exr"

    @property
    def folder(self) -> Path:
        return self.root / self.camera / self.capture_id

    def frame_path(self, frame: int) -> Path:
        return self.folder / frame_file_name(self.capture_id, frame, self.suffix)

    def present_frames(self) -> set[int]:
        pat = re.compile(re.escape(self.capture_id) + r"\.(\d{6})" + re.escape(self.suffix) + "$")
        out = set()
        for f in self.folder.iterdir():
            m = pat.match(f.name)
            if m:
                out.add(int(m.group(1)) - 1)
        return out

    def check(self, bad_frames: Sequence[int] = ()) -> None:
        """Frame count and light coverage; raises :class:`OlatLayoutError` naming what is wrong."""
        present = self.present_frames()
        n = self.lights.n_frames
        extra = sorted(f for f in present if f >= n or f < 0)
        if extra:
            raise OlatLayoutError(
                f"{self.folder}: {len(present)} frame files but the light pattern has {n} frames (files "
                f"{[f + 1 for f in extra[:5]]} are beyond it); wrong light files? pass --lights DIR"
            )
        bad = set(int(b) for b in bad_frames)
        missing = sorted(set(range(n)) - present - bad)
        if missing:
            lids = [int(self.lights.frame_light[f]) for f in missing[:5]]
            raise OlatLayoutError(
                f"{self.folder}: wrong frame count: {len(present)} of {n} frame files; missing file numbers "
                f"{[f + 1 for f in missing[:5]]} (light ids {lids}); list them as bad frames to skip them"
            )

    def image_size(self, bad_frames: Sequence[int] = ()) -> tuple[int, int]:
        """``(H, W)`` of the first readable OLAT frame."""
        bad = set(bad_frames)
        for frame in self.lights.frame_of_light():
            if frame not in bad:
                return read_frame_image(self.frame_path(int(frame))).shape[:2]
        raise OlatLayoutError(f"{self.folder}: every OLAT frame is listed as bad")

    def iter_olat(self, bad_frames: Sequence[int] = (), downsample: int = 1) -> Iterator[tuple[int, np.ndarray]]:
        """Yield ``(light index (0-based), image (H', W', 3) float32)`` lazily, skipping bad frames."""
        bad = set(int(b) for b in bad_frames)
        for li, frame in enumerate(self.lights.frame_of_light()):
            if int(frame) in bad:
                continue
            yield li, _downsample(read_frame_image(self.frame_path(int(frame))), downsample)

    def full_lit(self, downsample: int = 1) -> list[np.ndarray]:
        return [_downsample(read_frame_image(self.frame_path(int(f))), downsample) for f in self.lights.full_lit_frames()]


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
) -> OlatCapture:
    """Locate ``ROOT/<camera>/<subject>``; ``subject`` may be a unique prefix of the capture id."""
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
    suffix = next((s for s in FRAME_SUFFIXES if any(folder.glob(f"{capture_id}.*{s}"))), ".exr")
    return OlatCapture(r, camera, capture_id, lights, suffix)


def load_stack(
    capture: OlatCapture,
    bad_frames: Sequence[int] = (),
    downsample: int = 1,
    progress: bool = True,
) -> OlatStack:
    """Decode one subject-camera stack into a preallocated planar array (one stack in memory at a time).

    Bad frames are skipped: their lights are marked invalid and get no weight (their cells go to the
    nearest valid light in :mod:`datagen.olat.weights`).
    """
    from tqdm import tqdm

    capture.check(bad_frames)
    h, w = capture.image_size(bad_frames)
    h2, w2 = h // downsample, w // downsample
    n = capture.lights.n_lights
    planes = np.zeros((3, n, h2 * w2), dtype=np.float32)
    valid = np.zeros(n, dtype=bool)
    frames = capture.lights.frame_of_light()
    it = capture.iter_olat(bad_frames, downsample)
    for li, img in tqdm(it, total=n - len(set(bad_frames) & set(frames.tolist())), desc=f"decode {capture.camera}",
                        disable=not progress, unit="img"):
        if img.shape[:2] != (h2, w2):
            raise OlatLayoutError(
                f"{capture.frame_path(int(frames[li]))}: mismatched image size {img.shape[1]}x{img.shape[0]} "
                f"(after downsampling), the stack is {w2}x{h2}; all frames of a capture must have one size"
            )
        planes[:, li] = img.reshape(-1, 3).T
        valid[li] = True
    if not valid.any():
        raise OlatLayoutError(f"{capture.folder}: no usable OLAT frame")
    log.info("%s: decoded %d/%d lights at %dx%d", capture.folder, int(valid.sum()), n, w2, h2)
    return OlatStack(planes, valid, h2, w2)
