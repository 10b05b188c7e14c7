"""Reader for NeRSemble captures: camera calibration, colour calibration, frames (mp4 or extracted images), metadata.

Layout (v2; docs/nersemble_scan.md)::

    ROOT/metadata_sequences.csv                       participant rows, e.g. a ``wears_glasses`` column
    ROOT/<pid:03d>/calibration/camera_params.json     {"world_2_cam": {serial: 4x4}, "intrinsics": 3x3 | {serial: 3x3}}
    ROOT/<pid:03d>/calibration/color_calibration.json optional {serial: 3x3 (or 3x4 affine)}, applied in linear RGB
    ROOT/<pid:03d>/sequences/<SEQ>/images/cam_<serial>.mp4
    ROOT/<pid:03d>/sequences/<SEQ>/[timesteps/]frame_<t:05d>/images*/cam_<serial>.{png,jpg}   (v1, extracted)

Extrinsics are OpenCV world→camera (docs/conventions.md). Intrinsics refer to the full 2200x3208 (W x H) frame;
an image of another size (e.g. ``images-2x``) gets ``K`` scaled by (w / 2200, h / 3208). Images are sRGB-encoded
8-bit data, decoded to linear Rec.709 float32 and then multiplied by the colour matrix (if any).
"""

from __future__ import annotations

import csv
import json
import logging
import re
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from manifests.imageio import ImageReadError, read_png, srgb_decode

log = logging.getLogger(__name__)

SERIALS: tuple[str, ...] = tuple(str(s) for s in range(222200036, 222200050)) + ("220700191", "221501007")
FULL_WIDTH_PX = 2200
FULL_HEIGHT_PX = 3208
CALIBRATION_DIR = "calibration"
CAMERA_PARAMS = "camera_params.json"
COLOUR_CALIBRATION = "color_calibration.json"
METADATA_CSV = "metadata_sequences.csv"
PARTICIPANT_COLUMNS = ("participant_id", "id", "ID", "participant", "pid")
TRUE_STRINGS = frozenset({"1", "true", "yes", "y", "x", "t"})
FRAME_RE = re.compile(r"^frame_(\d{5})$")
IMAGE_EXTS = (".png", ".jpg", ".jpeg")


class NersembleError(ValueError):
    """Malformed or missing NeRSemble input; the message names the file and the fix."""


@dataclass(frozen=True)
class Camera:
    """One calibrated camera. ``K_full`` (3x3) is for the full 2200x3208 frame; ``world_to_camera`` (4x4) OpenCV;
    ``colour_matrix`` (3x4 affine in linear RGB, the last column an offset) or None."""

    serial: str
    K_full: np.ndarray
    world_to_camera: np.ndarray
    colour_matrix: np.ndarray | None = None

    def K_for(self, width_px: int, height_px: int) -> np.ndarray:
        """Intrinsics for an image of ``width_px`` x ``height_px`` (continuous pixel coordinates scale exactly)."""
        s = np.diag([width_px / FULL_WIDTH_PX, height_px / FULL_HEIGHT_PX, 1.0])
        return s @ self.K_full

    @property
    def centre_m(self) -> np.ndarray:
        r, t = self.world_to_camera[:3, :3], self.world_to_camera[:3, 3]
        return -r.T @ t

    @property
    def forward(self) -> np.ndarray:
        """Viewing direction (camera +z) in world coordinates."""
        return self.world_to_camera[2, :3].copy()

    def apply_colour(self, linear: np.ndarray) -> np.ndarray:
        if self.colour_matrix is None:
            return linear
        m = self.colour_matrix
        return (linear @ m[:, :3].T + m[:, 3]).astype(np.float32)


def participant_dir(root: str | Path, pid: int) -> Path:
    return Path(root) / f"{int(pid):03d}"


def list_participants(root: str | Path) -> list[int]:
    """Participant ids: the ``NNN`` folders of ``root`` that hold ``calibration/camera_params.json``."""
    out = []
    for d in sorted(Path(root).iterdir()) if Path(root).is_dir() else []:
        if d.is_dir() and re.fullmatch(r"\d{3,}", d.name) and (d / CALIBRATION_DIR / CAMERA_PARAMS).is_file():
            out.append(int(d.name))
    return out


def _matrix(value, shape: tuple[int, int], what: str) -> np.ndarray:
    try:
        arr = np.asarray(value, np.float64)
    except (TypeError, ValueError) as exc:
        raise NersembleError(f"{what}: expected a {shape[0]}x{shape[1]} matrix of numbers") from exc
    if arr.shape != shape or not np.all(np.isfinite(arr)):
        raise NersembleError(f"{what}: expected a finite {shape[0]}x{shape[1]} matrix, got shape {arr.shape}")
    return arr


def read_camera_params(path: str | Path) -> dict[str, np.ndarray | dict]:
    """Parse ``camera_params.json`` → {"world_2_cam": {serial: (4,4)}, "K": {serial: (3,3)}} (full-frame K)."""
    p = Path(path)
    try:
        data = json.loads(p.read_text(encoding="utf-8"))
    except (OSError, UnicodeDecodeError, json.JSONDecodeError) as exc:
        raise NersembleError(f"{p}: cannot read camera parameters ({exc})") from exc
    if not isinstance(data, dict) or "world_2_cam" not in data or "intrinsics" not in data:
        raise NersembleError(f"{p}: needs keys 'world_2_cam' ({{serial: 4x4}}) and 'intrinsics' (3x3 or {{serial: 3x3}})")
    unknown = sorted(set(data) - {"world_2_cam", "intrinsics"})
    if unknown:
        log.info("%s: ignoring extra key(s) %s", p, unknown)
    w2c = {str(k): _matrix(v, (4, 4), f"{p}: world_2_cam[{k}]") for k, v in data["world_2_cam"].items()}
    intr = data["intrinsics"]
    if isinstance(intr, dict):
        ks = {str(k): _matrix(v, (3, 3), f"{p}: intrinsics[{k}]") for k, v in intr.items()}
        missing = sorted(set(w2c) - set(ks))
        if missing:
            raise NersembleError(f"{p}: intrinsics missing for serial(s) {missing}")
    else:
        k = _matrix(intr, (3, 3), f"{p}: intrinsics")
        ks = {s: k for s in w2c}
    for s, m in w2c.items():
        r = m[:3, :3]
        if not (np.allclose(m[3], [0, 0, 0, 1]) and np.allclose(r @ r.T, np.eye(3), atol=1e-4)
                and np.linalg.det(r) > 0):
            raise NersembleError(f"{p}: world_2_cam[{s}] is not a rigid transform (rotation + translation)")
    return {"world_2_cam": w2c, "K": ks}


def read_colour_calibration(path: str | Path) -> dict[str, np.ndarray]:
    """``color_calibration.json`` → {serial: (3, 4) affine}; a 3x3 entry gets a zero offset column."""
    p = Path(path)
    try:
        data = json.loads(p.read_text(encoding="utf-8"))
    except (OSError, UnicodeDecodeError, json.JSONDecodeError) as exc:
        raise NersembleError(f"{p}: cannot read colour calibration ({exc})") from exc
    if not isinstance(data, dict):
        raise NersembleError(f"{p}: expected {{serial: 3x3 matrix}}")
    out = {}
    for k, v in data.items():
        arr = np.asarray(v, np.float64)
        if arr.shape == (3, 3):
            arr = np.c_[arr, np.zeros(3)]
        if arr.shape != (3, 4) or not np.all(np.isfinite(arr)):
            raise NersembleError(f"{p}: entry {k!r} must be a finite 3x3 (or 3x4 affine) matrix, got {arr.shape}")
        out[str(k)] = arr
    return out


def read_cameras(root: str | Path, pid: int) -> dict[str, Camera]:
    """All cameras of participant ``pid`` (sorted by serial), with colour matrices when calibrated."""
    cal = participant_dir(root, pid) / CALIBRATION_DIR
    params = read_camera_params(cal / CAMERA_PARAMS)
    colour = read_colour_calibration(cal / COLOUR_CALIBRATION) if (cal / COLOUR_CALIBRATION).is_file() else {}
    unknown = sorted(set(params["world_2_cam"]) - set(SERIALS))
    if unknown:
        log.warning("%s: serial(s) %s are not in the NeRSemble rig list", cal / CAMERA_PARAMS, unknown)
    return {s: Camera(s, params["K"][s], params["world_2_cam"][s], colour.get(s)) for s in sorted(params["world_2_cam"])}


# --------------------------------------------------------------------------- sequences and frames


def list_sequences(root: str | Path, pid: int) -> list[str]:
    d = participant_dir(root, pid) / "sequences"
    return sorted(p.name for p in d.iterdir() if p.is_dir()) if d.is_dir() else []


def _frame_dirs(seq_dir: Path) -> dict[int, Path]:
    out: dict[int, Path] = {}
    for base in (seq_dir, seq_dir / "timesteps"):
        if base.is_dir():
            for d in base.iterdir():
                m = FRAME_RE.match(d.name)
                if m and d.is_dir():
                    out.setdefault(int(m.group(1)), d)
    return dict(sorted(out.items()))


@dataclass(frozen=True)
class SequenceSource:
    """Where a sequence's frames come from: ``"video"`` (``images/cam_<serial>.mp4``) or ``"frames"``."""

    pid: int
    name: str
    path: Path
    layout: str
    frames: tuple[int, ...] | None  # frame indices of the extracted layout; None for video (count from decoding)

    def serials(self) -> list[str]:
        if self.layout == "video":
            return sorted(p.stem[4:] for p in (self.path / "images").glob("cam_*.mp4"))
        first = _frame_dirs(self.path)[self.frames[0]]
        return sorted(p.stem[4:] for p in _image_folder(first).iterdir() if p.name.startswith("cam_")
                      and p.suffix.lower() in IMAGE_EXTS)


def _image_folder(frame_dir: Path) -> Path:
    """``images`` (full resolution) when present, else the first ``images*`` folder (e.g. ``images-2x``)."""
    cands = sorted(p for p in frame_dir.iterdir() if p.is_dir() and p.name.startswith("images"))
    if not cands:
        raise NersembleError(f"{frame_dir}: no images* folder with cam_<serial>.png/jpg files")
    return next((p for p in cands if p.name == "images"), cands[0])


def open_sequence(root: str | Path, pid: int, name: str) -> SequenceSource:
    seq = participant_dir(root, pid) / "sequences" / name
    if not seq.is_dir():
        raise NersembleError(f"{seq}: no such sequence; available: {list_sequences(root, pid)}")
    videos = sorted((seq / "images").glob("cam_*.mp4")) if (seq / "images").is_dir() else []
    if videos:
        return SequenceSource(int(pid), name, seq, "video", None)
    frames = _frame_dirs(seq)
    if not frames:
        raise NersembleError(f"{seq}: neither images/cam_<serial>.mp4 nor frame_<t:05d>/images*/ folders")
    return SequenceSource(int(pid), name, seq, "frames", tuple(frames))


def decode_video_frame(path: str | Path, index: int) -> np.ndarray:
    """Frame ``index`` (0-based) of a video as uint8 RGB (H, W, 3), decoded with PyAV."""
    try:
        import av
    except ImportError as exc:  # pragma: no cover - av is a dependency
        raise NersembleError("decoding NeRSemble mp4 files needs PyAV: pip install av") from exc
    p = Path(path)
    if not p.is_file():
        raise NersembleError(f"{p}: no such video")
    try:
        with av.open(str(p)) as container:
            for i, frame in enumerate(container.decode(video=0)):
                if i == index:
                    return frame.to_ndarray(format="rgb24")
    except (av.error.FFmpegError, OSError, ValueError) as exc:
        raise NersembleError(f"{p}: unreadable video ({exc}); re-download the file or extract frames") from exc
    raise NersembleError(f"{p}: has no frame {index} (it ends earlier)")


def count_video_frames(path: str | Path) -> int:
    import av

    try:
        with av.open(str(path)) as container:
            return sum(1 for _ in container.demux(video=0) if _.size > 0)
    except (av.error.FFmpegError, OSError) as exc:
        raise NersembleError(f"{path}: unreadable video ({exc})") from exc


def frame_path(source: SequenceSource, frame: int, serial: str) -> Path:
    if source.layout == "video":
        return source.path / "images" / f"cam_{serial}.mp4"
    dirs = _frame_dirs(source.path)
    if frame not in dirs:
        raise NersembleError(f"{source.path}: no frame_{frame:05d}; available {list(dirs)[:5]}...")
    folder = _image_folder(dirs[frame])
    for ext in IMAGE_EXTS:
        p = folder / f"cam_{serial}{ext}"
        if p.is_file():
            return p
    raise NersembleError(f"{folder}: no cam_{serial}.png/jpg")


def read_frame(source: SequenceSource, frame: int, camera: Camera) -> np.ndarray:
    """Linear Rec.709 float32 (H, W, 3) of one camera at one frame, colour-calibrated."""
    p = frame_path(source, frame, camera.serial)
    if source.layout == "video":
        encoded = decode_video_frame(p, frame).astype(np.float32) / 255.0
    else:
        try:
            encoded = read_png(p)
        except ImageReadError as exc:
            raise NersembleError(str(exc)) from exc
        if encoded.ndim == 2:
            encoded = np.repeat(encoded[..., None], 3, axis=2)
    return camera.apply_colour(srgb_decode(encoded).astype(np.float32))


# --------------------------------------------------------------------------- metadata


def _truthy(value: str | None) -> bool:
    return value is not None and value.strip().lower() in TRUE_STRINGS


def read_metadata(root: str | Path) -> dict[int, dict[str, str]]:
    """``metadata_sequences.csv`` → {pid: row}; {} when the file is absent. The id column is one of
    ``participant_id``, ``id``, ``ID``, ``participant``, ``pid``."""
    p = Path(root) / METADATA_CSV
    if not p.is_file():
        log.info("%s: not found; no metadata-based exclusion", p)
        return {}
    with p.open(newline="", encoding="utf-8") as fh:
        reader = csv.DictReader(fh)
        cols = reader.fieldnames or []
        id_col = next((c for c in PARTICIPANT_COLUMNS if c in cols), None)
        if id_col is None:
            raise NersembleError(f"{p}: needs a participant id column (one of {PARTICIPANT_COLUMNS}); has {cols}")
        out = {}
        for row in reader:
            try:
                out[int(str(row[id_col]).strip())] = {k: (v or "").strip() for k, v in row.items() if k}
            except ValueError as exc:
                raise NersembleError(f"{p}: participant id {row[id_col]!r} is not an integer") from exc
    return out


def accessory_flags(row: dict[str, str]) -> list[str]:
    """Names of truthy accessory columns (``wears_*``, ``has_accessor*``, ``accessories``) of one metadata row."""
    return sorted(k for k, v in row.items()
                  if (k.startswith("wears_") or k.startswith("has_accessor") or k == "accessories") and _truthy(v))
