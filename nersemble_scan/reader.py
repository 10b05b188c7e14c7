"""Reader for NeRSemble captures in the official v2 and v1 layouts (docs/nersemble_scan.md).

v2 (``tobias-kirschstein/nersemble-data``)::

    ROOT/metadata_participants.csv                    ``ID`` + demographic columns
    ROOT/metadata_sequences.csv                       ``ID``, ``wears_glasses``, one column per sequence (x / m = there)
    ROOT/<pid:03d>/calibration/camera_params.json     {"world_2_cam": {serial: 4x4}, "intrinsics": 3x3}
    ROOT/<pid:03d>/calibration/color_calibration.json {serial: 3 x terms} Cheung 2004 CCM, applied in linear RGB
    ROOT/<pid:03d>/sequences/<SEQ>/images/cam_<serial>.mp4
    ROOT/<pid:03d>/sequences/BACKGROUND/image_<serial>.jpg                 (no face: never selected)

v1 (``tobias-kirschstein/nersemble``)::

    ROOT/<pid:03d>/camera_params.json                 same keys as v2, at the participant root
    ROOT/<pid:03d>/sequences/<SEQ>/frame_<t:05d>/images-2x[-73fps]/cam_<serial>.png   (half resolution)
    ROOT/<pid:03d>/annotations/<SEQ>/color_correction/<serial>.npy   4x4 (or 3x4) affine applied to sRGB values:
                                                                      ``img @ A[:3, :3] + A[:3, 3]``, clipped to [0, 1]

Extrinsics are OpenCV world→camera (docs/conventions.md). Intrinsics refer to the full 2200x3208 (W x H) frame;
an image of another size (e.g. ``images-2x``) gets ``K`` scaled by (w / 2200, h / 3208). Images are sRGB-encoded
8-bit data. The v2 colour calibration is the Cheung 2004 augmented form with any term count colour-science knows
(3, 4, 5, 7, 8, 10, 11, 14, 16, 17, 19, 20, 22, 35), applied as the official loader does: sRGB-decode, then
``CCM @ matrix_augmented_Cheung2004(rgb, terms)`` (colour-science's own function); we keep the result linear. The
v1 correction is applied to the sRGB values, as the official v1 loader does, clipped, then decoded.

Clipped pixels: the sensor clips its 8-bit values at 255 BEFORE the colour calibration, so after it a channel of
gain < 1 (or any channel the 3x3 matrix mixes) of a cut highlight lands below 1, where no threshold on the corrected
linear values finds it. :func:`read_frame_clipped` therefore also returns a bool mask of the pixels with a channel
at or above ``CLIPPED_CODE`` (250 of 255) in the ENCODED values, as decoded: H.264 (yuv420p: chroma at half
resolution, DCT quantisation, deblocking) and JPEG (8x8 DCT) ring around a plateau cut at 255, so its pixels come
back a few codes below 255 (docs/nersemble_scan.md, "Clipped highlights").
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
from renderers.camera import camera_centre

log = logging.getLogger(__name__)

SERIALS: tuple[str, ...] = tuple(str(s) for s in range(222200036, 222200050)) + ("220700191", "221501007")
FULL_WIDTH_PX = 2200
FULL_HEIGHT_PX = 3208
CALIBRATION_DIR = "calibration"
CAMERA_PARAMS = "camera_params.json"
COLOUR_CALIBRATION = "color_calibration.json"
METADATA_CSV = "metadata_sequences.csv"
PARTICIPANTS_CSV = "metadata_participants.csv"
PARTICIPANT_COLUMNS = ("ID", "participant_id", "id", "participant", "pid")
TRUE_STRINGS = frozenset({"1", "true", "yes", "y", "x", "t"})
AVAILABLE_MARKS = frozenset({"x", "m"})  # metadata_sequences.csv: the sequence was recorded
NON_SEQUENCE_COLUMNS = frozenset({"wears_glasses"})
NON_FACE_SEQUENCES = frozenset({"BACKGROUND", "BACKGROUND_OLAT", "GLASSES"})  # no usable neutral face
FRAME_RE = re.compile(r"^frame_(\d{5})$")
IMAGE_EXTS = (".png", ".jpg", ".jpeg")
IMAGE_FOLDER_PREFERENCE = ("images", "images-2x", "images-2x-73fps")
CHEUNG_TERMS = (3, 4, 5, 7, 8, 10, 11, 14, 16, 17, 19, 20, 22, 35)
V1, V2 = "v1", "v2"
CLIPPED_CODE = 250  # 8-bit code value at or above which an encoded channel counts as clipped (module docstring)


class NersembleError(ValueError):
    """Malformed or missing NeRSemble input; the message names the file and the fix."""


@dataclass(frozen=True)
class ColourCorrection:
    """One camera's colour correction. ``space`` ``"linear"`` (v2): ``matrix`` (3, terms) Cheung 2004 CCM applied to
    linear RGB; ``"srgb"`` (v1): ``matrix`` (3, 4) = ``[A[:3, :3].T | A[:3, 3]]`` applied to sRGB values."""

    matrix: np.ndarray
    space: str

    def to_linear(self, encoded: np.ndarray) -> np.ndarray:
        """sRGB-encoded (H, W, 3) in [0, 1] → corrected linear Rec.709 float32."""
        if self.space == "srgb":
            m = self.matrix
            enc = np.clip(encoded @ m[:, :3].T + m[:, 3], 0.0, 1.0)
            return srgb_decode(enc).astype(np.float32)
        from colour.characterisation import matrix_augmented_Cheung2004

        lin = srgb_decode(encoded).astype(np.float64)
        aug = matrix_augmented_Cheung2004(lin.reshape(-1, 3), self.matrix.shape[1])
        return (aug @ self.matrix.T).reshape(lin.shape).astype(np.float32)


@dataclass(frozen=True)
class Camera:
    """One calibrated camera. ``K_full`` (3x3) is for the full 2200x3208 frame; ``world_to_camera`` (4x4) OpenCV;
    ``colour`` the camera's colour correction or None."""

    serial: str
    K_full: np.ndarray
    world_to_camera: np.ndarray
    colour: ColourCorrection | None = None

    def K_for(self, width_px: int, height_px: int) -> np.ndarray:
        """Intrinsics for an image of ``width_px`` x ``height_px`` (continuous pixel coordinates scale exactly)."""
        s = np.diag([width_px / FULL_WIDTH_PX, height_px / FULL_HEIGHT_PX, 1.0])
        return s @ self.K_full

    @property
    def centre_m(self) -> np.ndarray:
        """Camera centre (3,) in world metres."""
        return camera_centre(self.world_to_camera)

    @property
    def forward(self) -> np.ndarray:
        """Viewing direction (camera +z) in world coordinates."""
        return self.world_to_camera[2, :3].copy()

    def to_linear(self, encoded: np.ndarray) -> np.ndarray:
        """sRGB-encoded image (H, W, 3) in [0, 1] → linear Rec.709 float32, colour-corrected when calibrated."""
        if self.colour is None:
            return srgb_decode(encoded).astype(np.float32)
        return self.colour.to_linear(encoded)


def participant_dir(root: str | Path, pid: int) -> Path:
    return Path(root) / f"{int(pid):03d}"


def participant_layout(root: str | Path, pid: int) -> str | None:
    """``"v2"`` (``<pid>/calibration/camera_params.json``), ``"v1"`` (``<pid>/camera_params.json``) or None."""
    d = participant_dir(root, pid)
    if (d / CALIBRATION_DIR / CAMERA_PARAMS).is_file():
        return V2
    if (d / CAMERA_PARAMS).is_file():
        return V1
    return None


def camera_params_path(root: str | Path, pid: int) -> Path:
    d = participant_dir(root, pid)
    return d / CAMERA_PARAMS if participant_layout(root, pid) == V1 else d / CALIBRATION_DIR / CAMERA_PARAMS


def list_participants(root: str | Path) -> list[int]:
    """Participant ids: the ``NNN`` folders of ``root`` holding a ``camera_params.json`` (v2 or v1 place)."""
    r = Path(root)
    out = [int(d.name) for d in (r.iterdir() if r.is_dir() else [])
           if d.is_dir() and re.fullmatch(r"\d{3,}", d.name) and participant_layout(r, int(d.name)) is not None]
    return sorted(out)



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


def _cheung_matrix(value, what: str) -> np.ndarray:
    try:
        arr = np.asarray(value, np.float64)
    except (TypeError, ValueError) as exc:
        raise NersembleError(f"{what}: expected a 3 x terms matrix of numbers") from exc
    if arr.ndim != 2 or arr.shape[0] != 3 or arr.shape[1] not in CHEUNG_TERMS or not np.all(np.isfinite(arr)):
        raise NersembleError(f"{what}: expected a finite 3 x terms Cheung 2004 matrix with terms in {CHEUNG_TERMS}, "
                             f"got shape {arr.shape}")
    return arr


def read_colour_calibration(path: str | Path) -> dict[str, ColourCorrection]:
    """v2 ``color_calibration.json`` {serial: 3 x terms} → {serial: linear-space Cheung 2004 correction}."""
    p = Path(path)
    try:
        data = json.loads(p.read_text(encoding="utf-8"))
    except (OSError, UnicodeDecodeError, json.JSONDecodeError) as exc:
        raise NersembleError(f"{p}: cannot read colour calibration ({exc})") from exc
    if not isinstance(data, dict):
        raise NersembleError(f"{p}: expected {{serial: 3 x terms matrix}}")
    return {str(k): ColourCorrection(_cheung_matrix(v, f"{p}: entry {k!r}"), "linear") for k, v in data.items()}


def read_v1_colour_correction(path: str | Path) -> ColourCorrection:
    """v1 ``annotations/<SEQ>/color_correction/<serial>.npy``: a 4x4 (or 3x4) affine on sRGB row vectors."""
    p = Path(path)
    try:
        a = np.asarray(np.load(p, allow_pickle=False), np.float64)
    except (OSError, ValueError) as exc:
        raise NersembleError(f"{p}: cannot read colour correction ({exc}); re-download it") from exc
    if a.shape not in ((4, 4), (3, 4)) or not np.all(np.isfinite(a)):
        raise NersembleError(f"{p}: expected a finite 4x4 (or 3x4) affine colour transform, got shape {a.shape}")
    return ColourCorrection(np.c_[a[:3, :3].T, a[:3, 3]], "srgb")


def read_cameras(root: str | Path, pid: int, sequence: str | None = None) -> dict[str, Camera]:
    """All cameras of participant ``pid`` (sorted by serial), with colour corrections when present (v1: those of
    ``sequence``)."""
    d = participant_dir(root, pid)
    layout = participant_layout(root, pid)
    if layout is None:
        raise NersembleError(f"{d}: no calibration/camera_params.json (v2) or camera_params.json (v1)")
    params = read_camera_params(camera_params_path(root, pid))
    colour: dict[str, ColourCorrection] = {}
    if layout == V2 and (d / CALIBRATION_DIR / COLOUR_CALIBRATION).is_file():
        colour = read_colour_calibration(d / CALIBRATION_DIR / COLOUR_CALIBRATION)
    elif layout == V1 and sequence is not None:
        folder = d / "annotations" / sequence / "color_correction"
        for s in params["world_2_cam"]:
            if (folder / f"{s}.npy").is_file():
                colour[s] = read_v1_colour_correction(folder / f"{s}.npy")
    unknown = sorted(set(params["world_2_cam"]) - set(SERIALS))
    if unknown:
        log.warning("%s: serial(s) %s are not in the NeRSemble rig list", camera_params_path(root, pid), unknown)
    return {s: Camera(s, params["K"][s], params["world_2_cam"][s], colour.get(s)) for s in sorted(params["world_2_cam"])}


# --------------------------------------------------------------------------- sequences and frames


def list_sequences(root: str | Path, pid: int) -> list[str]:
    """Every sequence folder on disk (face or not)."""
    d = participant_dir(root, pid) / "sequences"
    return sorted(p.name for p in d.iterdir() if p.is_dir()) if d.is_dir() else []


def is_face_sequence(name: str) -> bool:
    """False for sequences without a usable face (BACKGROUND*, GLASSES)."""
    return name not in NON_FACE_SEQUENCES and not name.startswith("BACKGROUND")


def _frame_dirs(seq_dir: Path) -> dict[int, Path]:
    out: dict[int, Path] = {}
    for base in (seq_dir, seq_dir / "timesteps"):
        if base.is_dir():
            for d in base.iterdir():
                m = FRAME_RE.match(d.name)
                if m and d.is_dir():
                    out.setdefault(int(m.group(1)), d)
    return dict(sorted(out.items()))


def _image_folder(frame_dir: Path) -> Path:
    """``images``, else ``images-2x``, else ``images-2x-73fps``, else the first other ``images*`` folder."""
    cands = sorted(p.name for p in frame_dir.iterdir() if p.is_dir() and p.name.startswith("images"))
    if not cands:
        raise NersembleError(f"{frame_dir}: no images* folder with cam_<serial>.png/jpg files")
    name = next((n for n in IMAGE_FOLDER_PREFERENCE if n in cands), cands[0])
    return frame_dir / name


@dataclass(frozen=True)
class SequenceSource:
    """Where a sequence's frames come from: ``"video"`` (v2 ``images/cam_<serial>.mp4``) or ``"frames"`` (v1)."""

    pid: int
    name: str
    path: Path
    layout: str
    frames: tuple[int, ...] | None  # frame indices of the extracted layout; None for video (count from decoding)

    def serials(self, frame: int | None = None) -> list[str]:
        """Serials whose images exist (for ``frame``, default the first): a partial download lacks some."""
        if self.layout == "video":
            return sorted(p.stem[4:] for p in (self.path / "images").glob("cam_*.mp4"))
        t = self.frames[0] if frame is None else frame
        dirs = _frame_dirs(self.path)
        if t not in dirs:
            return []
        return sorted(p.stem[4:] for p in _image_folder(dirs[t]).iterdir() if p.name.startswith("cam_")
                      and p.suffix.lower() in IMAGE_EXTS)


def open_sequence(root: str | Path, pid: int, name: str) -> SequenceSource:
    seq = participant_dir(root, pid) / "sequences" / name
    if not seq.is_dir():
        raise NersembleError(f"{seq}: no such sequence; available: {list_sequences(root, pid)}")
    videos = sorted((seq / "images").glob("cam_*.mp4")) if (seq / "images").is_dir() else []
    if videos:
        return SequenceSource(int(pid), name, seq, "video", None)
    frames = _frame_dirs(seq)
    if not frames:
        raise NersembleError(f"{seq}: neither images/cam_<serial>.mp4 (v2) nor frame_<t:05d>/images*/ folders (v1)")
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


def read_encoded(source: SequenceSource, frame: int, camera: Camera) -> np.ndarray:
    """sRGB-encoded float32 (H, W, 3) in [0, 1] of one camera at one frame, as decoded (before any calibration)."""
    p = frame_path(source, frame, camera.serial)
    if source.layout == "video":
        return decode_video_frame(p, frame).astype(np.float32) / 255.0
    try:
        encoded = read_png(p)
    except ImageReadError as exc:
        raise NersembleError(str(exc)) from exc
    if encoded.ndim == 2:
        encoded = np.repeat(encoded[..., None], 3, axis=2)
    return encoded[..., :3]


def clipped_mask(encoded: np.ndarray, code: int = CLIPPED_CODE) -> np.ndarray:
    """(H, W) bool: pixels of an sRGB-encoded (H, W, 3) image in [0, 1] with any channel at or above ``code`` / 255
    (the sensor's clip, seen before the colour calibration; module docstring)."""
    return np.asarray(encoded).max(axis=2) >= (code - 0.5) / 255.0


def read_frame_clipped(source: SequenceSource, frame: int, camera: Camera,
                       code: int = CLIPPED_CODE) -> tuple[np.ndarray, np.ndarray]:
    """:func:`read_frame`'s linear image and the (H, W) bool mask of its clipped pixels (:func:`clipped_mask` of the
    encoded values, before the colour calibration)."""
    encoded = read_encoded(source, frame, camera)
    return camera.to_linear(encoded), clipped_mask(encoded, code)


def read_frame(source: SequenceSource, frame: int, camera: Camera) -> np.ndarray:
    """Linear Rec.709 float32 (H, W, 3) of one camera at one frame, colour-corrected as the official loaders do."""
    return camera.to_linear(read_encoded(source, frame, camera))


# --------------------------------------------------------------------------- metadata


def _truthy(value: str | None) -> bool:
    return value is not None and value.strip().lower() in TRUE_STRINGS


def _read_csv(p: Path) -> dict[int, dict[str, str]]:
    with p.open(newline="", encoding="utf-8") as fh:
        reader = csv.DictReader(fh)
        cols = reader.fieldnames or []
        id_col = next((c for c in PARTICIPANT_COLUMNS if c in cols), None)
        if id_col is None:
            raise NersembleError(f"{p}: needs a participant id column (one of {PARTICIPANT_COLUMNS}); has {cols}")
        out = {}
        for row in reader:
            try:
                pid = int(str(row[id_col]).strip())
            except ValueError as exc:
                raise NersembleError(f"{p}: participant id {row[id_col]!r} is not an integer") from exc
            out[pid] = {k: (v or "").strip() for k, v in row.items() if k and k != id_col}
    return out


def read_metadata(root: str | Path) -> dict[int, dict[str, str]]:
    """``metadata_sequences.csv`` (accessories, sequence availability) → {pid: row}; {} when absent. The id column
    (``ID``, or ``participant_id``, ``id``, ``participant``, ``pid``) is dropped from the rows."""
    p = Path(root) / METADATA_CSV
    if not p.is_file():
        log.info("%s: not found; no metadata-based exclusion or sequence availability", p)
        return {}
    return _read_csv(p)


def read_participants(root: str | Path) -> dict[int, dict[str, str]]:
    """``metadata_participants.csv`` (demographics) → {pid: {column: value}}; {} when absent."""
    p = Path(root) / PARTICIPANTS_CSV
    return _read_csv(p) if p.is_file() else {}


def available_sequences(row: dict[str, str]) -> list[str] | None:
    """Sequences marked ``x`` or ``m`` in a ``metadata_sequences.csv`` row (the official availability marks); None
    when the row marks none (then every sequence on disk counts)."""
    marked = [k for k, v in row.items() if k not in NON_SEQUENCE_COLUMNS and not k.startswith(("wears_", "has_accessor"))
              and k != "accessories" and v.strip().lower() in AVAILABLE_MARKS]
    return marked or None


def accessory_flags(row: dict[str, str]) -> list[str]:
    """Names of truthy accessory columns (``wears_*``, ``has_accessor*``, ``accessories``) of one metadata row."""
    return sorted(k for k, v in row.items()
                  if (k.startswith("wears_") or k.startswith("has_accessor") or k == "accessories") and _truthy(v))
