"""Write a subject exactly in FaceOLAT's released form (the official pipeline's output), with its linear truth.

The official pipeline (public FaceOLAT repository): ``extraction/`` writes 350 EXR files per capture from
``.000001``; ``color-calibration/exr2avif.py`` writes ``uint8(clip(255 · max(M (rgb - b), 0) ** (1/2.2)))`` as
AVIF at quality 95 (``astype(uint8)``: truncation); the relighting script re-exposes captures ID20088..ID20116 by 2
and can apply ``colorcalib.mat`` (``M (e · rgb - b)``) on read. The pattern has 349 frames, so one file is
outside it: with the extra frame at the end file = frame + 1; at the start file = frame + 2.

Given a linear OLAT stack ``T`` (the truth: what an ideal reading of the files returns), this writes:

- ``ROOT/CamXX/<id>/<id>.<file:06d>.avif`` for files 1..350: the camera's raw values ``raw = (M^-1 T + b) / e``
  (``e`` the capture's re-exposure, ``M, b`` the camera colour matrix) and then, like the official step,
  ``max(M (raw·e - b), 0)`` (colour-calibrated release, the official default; ``colour_calibrated=False`` keeps
  ``raw``, the ``--no-color-calibration`` form, to be read with ``--colour-matrix ROOT/colorcalib.mat``), gamma 2.2,
  truncated to 8 bits (or 10/12 bits through imagecodecs), AVIF quality 95. Full-lit frames are the sum of all
  OLAT frames times the released duration ratio (16.55 / 331 per light). The extra file repeats the
  neighbouring full-lit frame of the next (end) or previous (start) cycle.
- both official light files in ROOT, ``ROOT/colorcalib.mat`` (the official 4x4 text form),
- ``ROOT/groundtruth/CamXX/<id>/olat/<id>.<file:06d>.exr``: ``T`` per OLAT file (linear, what the files encode),
- ``ROOT/release.json``: how it was written (offset, depth, quality, scale, exposure, matrix, sha256 of every file).
"""

from __future__ import annotations

import json
import logging
from dataclasses import asdict, dataclass, field
from pathlib import Path

import numpy as np

from datagen.olat.calibration import ColourCalibration, write_colour_calibration
from datagen.olat.codec import AVIF_QUALITY, encode_avif, encode_transfer, quantize
from datagen.olat.reader import FULL_PATTERN_DURATION, capture_exposure, frame_file_name, write_light_files
from manifests import atomic_write
from manifests.imageio import write_exr

log = logging.getLogger(__name__)

RELEASES = ("faceolat-avif",)
RELEASE_FILES = 350
RELEASE_SIZE_PX = (2160, 4096)  # width, height: portrait
COLOUR_MATRIX_NAME = "colorcalib.mat"


def synthetic_camera_colour() -> ColourCalibration:
    """Our own FaceOLAT-like camera matrix with black level (diagonal gains ~1.3-1.6, small cross terms);
    not the official numbers."""
    m = np.array([[1.42, -0.04, 0.09], [-0.03, 1.30, 0.08], [-0.05, 0.03, 1.58]])
    return ColourCalibration(m, np.array([0.0010, 0.0009, 0.0008]), "synthetic")


@dataclass(frozen=True)
class ReleaseConfig:
    bit_depth: int = 8
    quality: int = AVIF_QUALITY
    extra_frame: str = "end"  # "end": file = frame + 1; "start": file = frame + 2
    colour_calibrated: bool = True
    olat_peak: float = 0.5  # the 99.9th percentile of the OLAT frames' linear values after scaling
    colour: ColourCalibration = field(default_factory=synthetic_camera_colour)

    def __post_init__(self) -> None:
        if self.bit_depth not in (8, 10, 12):
            raise ValueError(f"bit depth must be 8, 10 or 12, got {self.bit_depth}")
        if self.extra_frame not in ("start", "end"):
            raise ValueError(f"extra_frame must be 'start' or 'end', got {self.extra_frame!r}")

    @property
    def frame_offset(self) -> int:
        return 1 if self.extra_frame == "end" else 2


def release_size(width_px: int) -> tuple[int, int]:
    """Portrait ``(W, H)`` with the release's aspect (2160x4096) for a given width."""
    w0, h0 = RELEASE_SIZE_PX
    return int(width_px), int(round(width_px * h0 / w0))


def portrait(images: np.ndarray, height_px: int) -> np.ndarray:
    """Pad square ``(..., S, S, 3)`` images with black rows (a light stage's dark background) to ``height_px``."""
    s = images.shape[-2]
    top = (height_px - images.shape[-3]) // 2
    out = np.zeros(images.shape[:-3] + (height_px, s, images.shape[-1]), dtype=np.float32)
    out[..., top : top + images.shape[-3], :, :] = images
    return out


def release_scale(olat: np.ndarray, peak: float) -> float:
    """Linear factor putting the OLAT frames' 99.9th percentile at ``peak``."""
    p = float(np.percentile(np.asarray(olat, dtype=np.float32)[::max(1, len(olat) // 64)], 99.9))
    return peak / p if p > 0 else 1.0


def encode_release_frame(truth: np.ndarray, exposure: float, cfg: ReleaseConfig) -> np.ndarray:
    """Linear truth ``(H, W, 3)`` → integer codes of the released file (pure math)."""
    raw = cfg.colour.invert(truth) / exposure  # what the camera recorded, before the calibration step
    stored = np.maximum(cfg.colour.apply(raw * exposure) / exposure, 0.0) if cfg.colour_calibrated else raw
    return quantize(encode_transfer(stored, "gamma2.2"), cfg.bit_depth)


def write_release_capture(
    root: str | Path,
    camera: str,
    capture_id: str,
    olat: np.ndarray,
    frame_light: np.ndarray,
    cfg: ReleaseConfig,
    ground_truth: bool = True,
    progress: bool = False,
) -> dict[str, str]:
    """One capture: ``olat`` ``(N, H, W, 3)`` linear by light index, already scaled. Returns ``{relpath: sha256}``."""
    from manifests.progress import tqdm

    root = Path(root)
    n = olat.shape[0]
    e = capture_exposure(capture_id)
    full = olat.sum(axis=0, dtype=np.float64) * (FULL_PATTERN_DURATION / n)
    frames = [int(x) for x in frame_light]
    extra = frames[0] if cfg.extra_frame == "end" else frames[-1]  # next cycle's first / previous cycle's last frame
    pattern = ([extra] if cfg.extra_frame == "start" else []) + frames + ([extra] if cfg.extra_frame == "end" else [])
    folder = root / camera / capture_id
    files: dict[str, str] = {}
    for k, lid in enumerate(tqdm(pattern, desc=f"release {camera}", unit="file", disable=not progress)):
        number = k + 1
        truth = full if lid == 0 else olat[lid - 1]
        codes = encode_release_frame(truth, e, cfg)
        path = folder / f"{capture_id}.{number:06d}.avif"
        files[path.relative_to(root).as_posix()] = atomic_write(path, encode_avif(codes, cfg.bit_depth, cfg.quality))
        if ground_truth and lid > 0:
            gt = root / "groundtruth" / camera / capture_id / "olat" / f"{capture_id}.{number:06d}.exr"
            files[gt.relative_to(root).as_posix()] = write_exr(gt, truth)
    return files


def write_release(
    root: str | Path,
    stacks: dict[str, np.ndarray],
    capture_id: str,
    positions_mm: np.ndarray,
    frame_light: np.ndarray,
    cfg: ReleaseConfig,
    ground_truth: bool = True,
    extra_summary: dict | None = None,
    progress: bool = False,
) -> dict:
    """Write every camera of ``stacks`` ``{camera: (N, H, W, 3) linear}`` in the released form; returns the summary
    (also ``ROOT/release.json``). One scale for the whole subject (from the first camera)."""
    root = Path(root)
    first = next(iter(stacks.values()))
    scale = release_scale(first, cfg.olat_peak)
    files = write_light_files(root, positions_mm, frame_light)
    files[COLOUR_MATRIX_NAME] = write_colour_calibration(root / COLOUR_MATRIX_NAME, cfg.colour)
    for cam, stack in stacks.items():
        files.update(write_release_capture(root, cam, capture_id, np.asarray(stack, np.float32) * np.float32(scale),
                                           frame_light, cfg, ground_truth, progress))
    summary = {
        "release": "faceolat-avif",
        "config": {**asdict(cfg), "colour": cfg.colour.to_json()},
        "capture_id": capture_id,
        "cameras": sorted(stacks),
        "frame_offset": cfg.frame_offset,
        "file_numbers": f"file = pattern frame + {cfg.frame_offset}; files 1..{RELEASE_FILES}",
        "example_first_olat_file": frame_file_name(capture_id, int(np.flatnonzero(np.asarray(frame_light) > 0)[0]),
                                                   ".avif", cfg.frame_offset),
        "linear_scale": scale,
        "capture_exposure": capture_exposure(capture_id),
        "transfer": "gamma2.2",
        "ground_truth": "groundtruth/<camera>/<id>/olat/<id>.<file>.exr: the linear values the OLAT files encode"
        if ground_truth else None,
        **(extra_summary or {}),
        "files": files,
    }
    atomic_write(root / "release.json", json.dumps(summary, indent=1, sort_keys=True))
    return summary


def write_synth_release(out_root: str | Path, cfg, rcfg: ReleaseConfig, capture_id: str | None = None,
                        progress: bool = True) -> dict:
    """Render a synthetic subject (``datagen.olat.synth``, portrait) and write it in the released form, with
    the ground truth of ``write_synth_subject`` (albedo, normal, mask) beside the linear OLAT truth."""
    from datagen.olat.calibration import write_metashape_xml
    from datagen.olat.reader import default_frame_schedule
    from datagen.olat.rig import LightRig, fibonacci_dome
    from datagen.olat.synth import _load_scan, render_ground_truth, render_olat, synth_cameras

    root = Path(out_root)
    positions = fibonacci_dome(cfg.n_lights)
    rig = LightRig.from_positions(positions)
    schedule = default_frame_schedule(cfg.n_lights, seed=cfg.seed)
    cid = capture_id or ("ID20001" if cfg.scan is None else _load_scan(cfg.scan).scan_id)
    cams = synth_cameras(cfg)
    stacks, gt_files = {}, {}
    for cam in cams:
        stacks[cam.name] = render_olat(cfg, cam, rig.directions_world, progress=progress)
        for name, arr in render_ground_truth(cfg, cam).items():
            rel = f"groundtruth/{cam.name}/{cid}/{name}.exr"
            gt_files[rel] = write_exr(root / rel, arr)
    gt_files["calibration/cameras/000.xml"] = write_metashape_xml(root / "calibration" / "cameras" / "000.xml", cams)
    summary = write_release(root, stacks, cid, positions, schedule, rcfg, extra_summary={
        "synth": {**asdict(cfg), "rig": rig.to_json()}}, progress=progress)
    summary["files"].update(gt_files)
    atomic_write(root / "release.json", json.dumps(summary, indent=1, sort_keys=True))
    return summary
