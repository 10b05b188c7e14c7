"""Subject, sequence and neutral-frame selection, written as a table with a reason per subject.

Subjects: every participant folder with calibration; excluded when the metadata flags glasses or other
accessories (``wears_*``, ``has_accessor*``, ``accessories`` columns truthy), when listed in ``exclude``, or —
when ``include`` is given — when not listed (``include`` overrides the metadata: a subject you list is taken).
Sequence: ``sequence`` if given, else among the face sequences on disk (never BACKGROUND*, GLASSES) that the
metadata marks available (``x``/``m``; every one when the row marks none) and that hold at least ``min_views``
cameras' images: the first of ``SEQUENCE_PREFERENCE``, else the first by name. Partial downloads: cameras without
images are left out and listed (``views_missing``); fewer than ``min_views`` skips the subject with its reason.
Damaged downloads: a participant whose calibration files exist but cannot be read (a truncated
``camera_params.json``) is not selected and is marked ``failed``: the build reports it as a failure, unlike
a participant that is merely absent from the metadata (taken, "no metadata row") or excluded by it.
Neutral frame: ``frames[pid]`` if given, else ``frame`` if given, else, among candidate frames (every
``stride``-th), the one minimising ``mouth openness + |eye openness − median eye openness|`` from 68 landmarks in
the most frontal camera: the mouth closed and the eyes at their usual opening (neither wide nor blinking).
Mouth openness = mean inner-lip gap (62–66, 61–67, 63–65) / mouth width (48–54); eye openness = mean eye aspect
ratio ((|37−41| + |38−40|) / (2 |36−39|), both eyes). Without a detector (or with a single frame) the first
frame is taken and the reason says so.
"""

from __future__ import annotations

import logging
from collections.abc import Callable, Sequence
from dataclasses import asdict, dataclass, field
from pathlib import Path

import numpy as np

from manifests import write_table
from nersemble_scan import reader

log = logging.getLogger(__name__)

SEQUENCE_PREFERENCE = ("EXP-1-head", "EXP-2-eyes", "FREE")
SELECTION_KIND = "nersemble_selection"
SELECTION_SCHEMA_VERSION = 3  # 2: views_available, views_missing; 3: failed


@dataclass(frozen=True)
class SelectionConfig:
    sequence: str | None = None
    frame: int | None = None
    frames: dict[int, int] = field(default_factory=dict)
    include: tuple[int, ...] = ()
    exclude: tuple[int, ...] = ()
    stride: int = 10
    max_candidates: int = 30
    min_views: int = 8


@dataclass(frozen=True)
class Selection:
    pid: int
    selected: bool
    reason: str
    sequence: str = ""
    frame: int = -1
    frame_reason: str = ""
    views_available: str = ""  # comma-separated serials with images for the chosen frame
    views_missing: str = ""  # calibrated serials without images (partial download)
    failed: bool = False  # its files exist but cannot be read (a damaged download): a failure of the build, not a skip

    def available_serials(self) -> list[str]:
        return [s for s in self.views_available.split(",") if s]


def mouth_openness(lm: np.ndarray) -> float:
    lm = np.asarray(lm, np.float64)
    width = np.linalg.norm(lm[54] - lm[48])
    gap = np.mean([np.linalg.norm(lm[a] - lm[b]) for a, b in ((62, 66), (61, 67), (63, 65))])
    return float(gap / max(width, 1e-9))


def eye_openness(lm: np.ndarray) -> float:
    lm = np.asarray(lm, np.float64)

    def ear(o: int) -> float:
        return (np.linalg.norm(lm[o + 1] - lm[o + 5]) + np.linalg.norm(lm[o + 2] - lm[o + 4])) / (
            2.0 * max(np.linalg.norm(lm[o] - lm[o + 3]), 1e-9))

    return float(0.5 * (ear(36) + ear(42)))


def neutral_frame(landmarks: Sequence[np.ndarray | None]) -> tuple[int, float]:
    """Index of the most neutral frame among per-frame landmarks (None = no face) and its score (lower = better)."""
    ok = [i for i, lm in enumerate(landmarks) if lm is not None]
    if not ok:
        raise ValueError("no frame has landmarks")
    eyes = np.array([eye_openness(landmarks[i]) for i in ok])
    med = float(np.median(eyes))
    scores = [mouth_openness(landmarks[i]) + abs(e - med) for i, e in zip(ok, eyes, strict=True)]
    k = int(np.argmin(scores))
    return ok[k], float(scores[k])


def frontal_serial(cameras: dict[str, reader.Camera]) -> str:
    """The camera whose centre is closest in direction to the rig's mean camera direction (seen from the rig centre)."""
    centres = np.stack([c.centre_m for c in cameras.values()])
    target = centres.mean(0) - _rig_focus(cameras)
    dirs = centres - _rig_focus(cameras)
    cos = dirs @ target / (np.linalg.norm(dirs, axis=1) * np.linalg.norm(target) + 1e-12)
    return list(cameras)[int(np.argmax(cos))]


def _rig_focus(cameras: dict[str, reader.Camera]) -> np.ndarray:
    """Least-squares point closest to all optical axes (where the rig looks)."""
    a = np.zeros((3, 3))
    b = np.zeros(3)
    for c in cameras.values():
        d = c.forward / np.linalg.norm(c.forward)
        p = np.eye(3) - np.outer(d, d)
        a += p
        b += p @ c.centre_m
    return np.linalg.lstsq(a, b, rcond=None)[0]


def choose_sequence(root: Path, pid: int, wanted: str | None, meta_row: dict[str, str] | None = None,
                    min_views: int = 1) -> str:
    """The sequence to convert (module docstring); a clear error listing what is there when none is usable."""
    seqs = reader.list_sequences(root, pid)
    if not seqs:
        raise reader.NersembleError(f"{reader.participant_dir(root, pid)}/sequences: no sequences")
    if wanted is not None:
        if wanted not in seqs:
            raise reader.NersembleError(f"participant {pid:03d}: no sequence {wanted!r}; has {seqs}")
        return wanted
    marked = reader.available_sequences(meta_row or {})
    faces = [s for s in seqs if reader.is_face_sequence(s) and (marked is None or s in marked)]
    ordered = [s for s in SEQUENCE_PREFERENCE if s in faces] + [s for s in faces if s not in SEQUENCE_PREFERENCE]
    notes = []
    for name in ordered:
        try:
            n = len(reader.open_sequence(root, pid, name).serials())
        except reader.NersembleError as exc:
            notes.append(f"{name}: {exc}")
            continue
        if n >= min_views:
            return name
        notes.append(f"{name}: {n} camera(s) with images")
    skipped = [s for s in seqs if not reader.is_face_sequence(s)]
    unmarked = [s for s in seqs if reader.is_face_sequence(s) and marked is not None and s not in marked]
    raise reader.NersembleError(
        f"participant {pid:03d}: no usable face sequence with >= {min_views} views; on disk: {seqs}"
        + (f"; not a face sequence: {skipped}" if skipped else "")
        + (f"; not marked available in {reader.METADATA_CSV}: {unmarked}" if unmarked else "")
        + (f"; {'; '.join(notes)}" if notes else ""))


def choose_frame(root: Path, pid: int, sequence: str, config: SelectionConfig,
                 detector: Callable[[np.ndarray], np.ndarray | None] | None) -> tuple[int, str]:
    if pid in config.frames:
        return int(config.frames[pid]), "given per subject"
    if config.frame is not None:
        return int(config.frame), "given for all subjects"
    src = reader.open_sequence(root, pid, sequence)
    if src.layout == "frames":
        cands = list(src.frames)[:: config.stride][: config.max_candidates]
    else:
        serials = src.serials()
        if not serials:
            raise reader.NersembleError(f"{src.path}/images: no cam_<serial>.mp4")
        n = reader.count_video_frames(reader.frame_path(src, 0, serials[0]))
        cands = list(range(0, n, config.stride))[: config.max_candidates]
    if len(cands) == 1 or detector is None:
        return cands[0], "first frame (single candidate)" if len(cands) == 1 else "first frame (no landmark detector)"
    present = set(src.serials())
    cams = {s: c for s, c in reader.read_cameras(root, pid, sequence).items() if s in present}
    cam = cams[frontal_serial(cams)]
    lms = [detector(reader.read_frame(src, t, cam)) for t in cands]
    try:
        k, score = neutral_frame(lms)
    except ValueError:
        return cands[0], "first frame (no face detected in any candidate)"
    return cands[k], f"neutral criterion (score {score:.3f}, camera {cam.serial}, {len(cands)} candidates)"


class LazyLandmarks:
    """Landmark function for :func:`choose_frame` from a registered ``datagen.landmarks`` detector, built on first
    use (so runs with a single candidate frame never load it). Input: linear (H, W, 3); output (68, 2) or None."""

    def __init__(self, name: str = "mediapipe") -> None:
        self.name = name
        self._det = None

    def __call__(self, image: np.ndarray) -> np.ndarray | None:
        from datagen.landmarks import get_detector, to_uint8_rgb
        from manifests.imageio import srgb_encode

        if self._det is None:
            self._det = get_detector(self.name)
        faces = self._det.detect(to_uint8_rgb(np.clip(srgb_encode(np.clip(image, 0.0, 1.0)), 0.0, 1.0)))
        return faces[0] if faces else None


def select_subjects(root: str | Path, config: SelectionConfig | None = None,
                    detector: Callable[[np.ndarray], np.ndarray | None] | None = None) -> list[Selection]:
    """One :class:`Selection` per participant folder (module docstring)."""
    cfg = config or SelectionConfig()
    r = Path(root)
    meta = reader.read_metadata(r)
    out = []
    for pid in reader.list_participants(r):
        flags = reader.accessory_flags(meta.get(pid, {}))
        if pid in cfg.exclude:
            out.append(Selection(pid, False, "excluded by list"))
            continue
        if cfg.include and pid not in cfg.include:
            out.append(Selection(pid, False, "not in the include list"))
            continue
        if flags and pid not in cfg.include:
            out.append(Selection(pid, False, "accessories in metadata: " + ", ".join(flags)))
            continue
        try:
            reader.read_camera_params(reader.camera_params_path(r, pid))
        except reader.NersembleError as exc:
            log.warning("participant %03d: unreadable, a failure: %s", pid, exc)
            out.append(Selection(pid, False, f"unreadable: {exc}", failed=True))
            continue
        try:
            seq = choose_sequence(r, pid, cfg.sequence, meta.get(pid), cfg.min_views)
        except reader.NersembleError as exc:
            out.append(Selection(pid, False, f"not usable: {exc}"))
            continue
        try:
            frame, why = choose_frame(r, pid, seq, cfg, detector)
            calibrated = list(reader.read_cameras(r, pid, seq))
            present = set(reader.open_sequence(r, pid, seq).serials(frame))
        except reader.NersembleError as exc:  # files that are there (the sequence is) but cannot be read
            log.warning("participant %03d: unreadable, a failure: %s", pid, exc)
            out.append(Selection(pid, False, f"unreadable: {exc}", seq, failed=True))
            continue
        have = [s for s in calibrated if s in present]
        missing = [s for s in calibrated if s not in present]
        if missing:
            log.warning("participant %03d: %s: no images for %d camera(s): %s", pid, seq, len(missing), missing)
        if len(have) < cfg.min_views:
            out.append(Selection(pid, False, f"partial download: {len(have)} of {len(calibrated)} views in {seq} "
                                 f"(< min views {cfg.min_views}); missing {','.join(missing)}", seq, frame, why,
                                 ",".join(have), ",".join(missing)))
            continue
        reason = "included by list" if pid in cfg.include else ("no accessories in metadata" if pid in meta
                                                                  else "no metadata row")
        out.append(Selection(pid, True, reason, seq, frame, why, ",".join(have), ",".join(missing)))
    return out


def write_selection(path: str | Path, rows: list[Selection], config: SelectionConfig) -> None:
    cfg = asdict(config)
    cfg["frames"] = {str(k): v for k, v in config.frames.items()}
    write_table(path, [asdict(r) for r in rows], kind=SELECTION_KIND, schema_version=SELECTION_SCHEMA_VERSION,
                config=cfg)
