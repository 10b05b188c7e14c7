"""`datagen scan landmarks FOLDER...`: find a scan's 68 landmarks (and its UV masks) from its own renders.

Adds ``landmarks`` to the ``datagen scan`` group (``renderers.scan_cli.scan_subcommands``). The method is
``datagen.scan_landmarks`` (renders, MediaPipe, ray casting, robust combination); the format is
docs/scan_format.md (``landmarks68``, ``landmarks68_surface``, ``landmarks68_confidence``,
``landmarks68_spread_mm``, ``skin_mask.png``, ``face_mask.png``).
"""

from __future__ import annotations

import argparse
import contextlib
import json
import logging
import math
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import numpy as np

from manifests.cli_types import float_range, int_range

log = logging.getLogger(__name__)


EPILOG = """\
examples:
  datagen scan landmarks scans/head_0001                 # writes landmarks68 (+ _surface, _confidence)
  datagen scan landmarks scans/*                          # every scan folder, one line each
  datagen scan landmarks scans/head_0001 --masks          # also skin_mask.png / face_mask.png (if absent)
  datagen scan landmarks scans/head_0001 --masks --force  # replace existing masks

Each scan (in our frame: +Y up, face toward +Z, metres) is rendered from a few views around the front with
the renderer under uniform light, shaded so geometry-only scans work too; MediaPipe's landmarks are lifted
onto the mesh by ray casting, combined over views (outlier views dropped, jaw contour only from views
where it is visible or the silhouette) and put on the mesh (its closest point: a triangle and barycentric
weights, `landmarks68_surface`; `landmarks68` are the nearest triangle corners). scan.json is rewritten
atomically with only `landmarks68`, `landmarks68_surface`, `landmarks68_confidence` and
`landmarks68_spread_mm` (the cross-view spread, mm) changed (every other
key kept; a topology preset gives vertex ids and drops `landmarks68_surface`). A scan on which no face is
found, or whose landmarks are not reliable (the inner landmarks' median cross-view spread above 1.5 mm, as on
a geometry-only scan's shaded renders; --max-landmark-spread-mm sets the bound), is refused with one line (exit 2), never annotated; with several folders the run stops at the first
refused one (those before it are annotated). --masks back-projects landmark-based image
masks from the views into UV space: skin_mask.png (the skin-mask convention of datagen align) and
face_mask.png (the face region), each only when absent unless --force. A mesh with a known topology
(ICT-FaceKit recognised by the 272 quads around its landmarks, the paper's released final_hack_aligned.obj,
FLAME by its 67 landmark triangles) gets its landmarks from the topology's published index list (confidence 1)
when they form a plausible face; --detect detects anyway.
"""


def _scan_json_path(folder: Path) -> Path:
    from renderers.scan import JSON_NAME

    return folder / JSON_NAME


def _read_json(path: Path) -> dict[str, Any]:
    if not path.is_file():
        return {"id": path.parent.name}
    return json.loads(path.read_text(encoding="utf-8"))  # load_scan validated it already


def annotate(folder: Path, *, masks: bool = False, force: bool = False, size_px: int = 256,
             renderer: str = "mitsuba", detector: Any = None, detector_name: str = "mediapipe",
             detect: bool = False, where: str | None = None, max_spread_mm: float | None = None) -> dict[str, Any]:
    """Find the landmarks of the scan in ``folder``, write them into its scan.json (and the masks); returns a
    summary (preset name or None, mean / min confidence, median spread, views with a face, mask files written).

    A known topology (``datagen.scan_landmarks.PRESETS``) gives the landmarks directly unless ``detect``.
    ``where`` names the scan in a refusal (default the folder; ``scan import`` names the source file);
    ``max_spread_mm`` is the reliability rule's bound (default ``RELIABLE_INNER_SPREAD_MM``)."""
    from datagen.scan_landmarks import (
        LandmarkOptions,
        find_landmarks,
        from_preset,
        preset_landmarks,
        stored_spread_mm,
        uv_masks,
    )
    from manifests import atomic_write
    from manifests.imageio import write_png
    from renderers.scan import (
        FACE_MASK_NAME,
        MASK_NAME,
        PAPER_MASK,
        detect_layout,
        load_scan,
        spread_json,
        surface_json,
    )

    scan = load_scan(folder)
    opt = LandmarkOptions(size_px=size_px, renderer=renderer, detector=detector_name,
                          **({} if max_spread_mm is None else {"max_inner_spread_mm": float(max_spread_mm)}))
    preset = None if detect else preset_landmarks(scan, detect_layout(folder))
    if preset is not None:
        log.info("%s: topology preset %s (%s)", folder, preset[0].name, preset[0].citation)
        found = from_preset(scan, preset[1], opt, with_views=masks)
    else:
        found = find_landmarks(scan, opt, detector=detector, where=where or str(folder))
    json_path = _scan_json_path(folder)
    data = _read_json(json_path)
    data["landmarks68"] = [int(i) for i in found.source_vertex_ids]
    if found.surface is not None:  # triangle ids of the loaded scan's faces = the OBJ's triangles, in order
        data["landmarks68_surface"] = surface_json(found.surface)
    else:  # a preset gives vertices: a surface record of earlier landmarks would contradict them
        data.pop("landmarks68_surface", None)
    data["landmarks68_confidence"] = [round(float(c), 4) for c in found.confidence]
    data["landmarks68_spread_mm"] = spread_json(stored_spread_mm(found))  # `scan check` reports it (and its rule)
    pose = head_pose_note(found)
    if pose is not None and isinstance(data.get("source"), dict):  # an import record: scan check shows its notes
        notes = [n for n in data["source"].get("notes", []) if not n.startswith(HEAD_POSE_NOTE)]
        data["source"]["notes"] = [*notes, pose]
    written = []
    if masks:
        skin_name = MASK_NAME if detect_layout(folder) == "toolkit" else PAPER_MASK
        todo = [name for name in (skin_name, FACE_MASK_NAME) if force or not (folder / name).is_file()]
        if todo:
            skin_uv, face_uv = uv_masks(scan, found)
            for name in todo:
                write_png(folder / name, skin_uv if name == skin_name else face_uv, srgb=False)
                written.append(name)
        for name in sorted({skin_name, FACE_MASK_NAME} - set(todo)):
            log.info("%s: %s exists; kept (--force replaces it)", folder, name)
    atomic_write(json_path, json.dumps(data, indent=2, sort_keys=True) + "\n")
    load_scan(folder)  # what we wrote must load
    return {
        "confidence_mean": float(found.confidence.mean()),
        "confidence_min": float(found.confidence.min()),
        "confidence_median": float(np.median(found.confidence)),
        "spread_mm_median": float(np.nanmedian(found.spread_mm)) if np.isfinite(found.spread_mm).any() else math.nan,
        "views_with_face": found.views_with_face,
        "views": len(found.views),
        "masks": written,
        "preset": None if preset is None else preset[0].name,
        "head_pose": pose,
    }


HEAD_POSE_NOTE = "head pose in the scan's frame"


def head_pose_note(found: Any) -> str | None:
    """One line on the head pose that ``find_landmarks`` estimated (None for a preset): its angles against
    MediaPipe's mean face (datagen.head_pose) and whether the views were set up again in the face's frame."""
    pose = found.head_pose
    if pose is None:
        return None
    how = "views set up again in the face's frame" if found.passes == 2 else "views in the scan's frame"
    return f"{HEAD_POSE_NOTE} (landmarks vs a mean face): {pose.describe()}, {pose.angle_deg:.1f} deg off; {how}"


@contextlib.contextmanager
def open_detector(name: str) -> Iterator[Any]:
    """The landmark detector ``name``, built once for all scans of a command and closed at its end."""
    from datagen.landmarks import get_detector

    det = get_detector(name)
    try:
        yield det
    finally:
        close = getattr(det, "close", None)
        if close is not None:
            close()


def add_view_options(p: argparse.ArgumentParser, views: str) -> None:
    """``--size``, ``--renderer``, ``--detector``: how the face-finding views are rendered and read (``scan
    landmarks`` and ``scan import``); ``views`` names them in the help."""
    from datagen.landmarks import available_detectors
    from datagen.scan_landmarks import RELIABLE_INNER_SPREAD_MM
    from renderers.registry import RENDERERS

    p.add_argument("--size", type=int_range(128, 2048), default=256, metavar="PX",
                   help=f"square render size of the {views}, 128-2048 (default 256)")
    p.add_argument("--renderer", choices=RENDERERS, default="mitsuba", help=f"renderer of the {views} (default mitsuba)")
    p.add_argument("--detector", choices=available_detectors(), default="mediapipe",
                   help="landmark detector (default mediapipe)")
    p.add_argument("--max-landmark-spread-mm", type=float_range(0.0, lo_open=True), default=None, metavar="MM",
                   help="refuse landmarks whose inner median cross-view spread exceeds this (default "
                        f"{RELIABLE_INNER_SPREAD_MM:g}, calibrated on procedural heads; a real textured scan it "
                        "does not fit may need more)")


def _run(args: argparse.Namespace) -> int:
    from manifests.progress import tqdm

    with open_detector(args.detector) as det:  # a preset scan does not use it
        for folder in tqdm(args.folders, desc="scan landmarks", unit="scan", disable=len(args.folders) < 2):
            s = annotate(folder, masks=args.masks, force=args.force, size_px=args.size, renderer=args.renderer,
                         detector=det, detector_name=args.detector, detect=args.detect,
                         max_spread_mm=args.max_landmark_spread_mm)
            masks = f" masks={','.join(s['masks'])}" if s["masks"] else ""
            if s["preset"] is not None:
                print(f"{folder}: landmarks68 written from the {s['preset']} topology preset{masks}")
                continue
            print(f"{folder}: landmarks68 written, confidence mean {s['confidence_mean']:.2f} "
                  f"(min {s['confidence_min']:.2f}), spread median {s['spread_mm_median']:.1f} mm, "
                  f"face in {s['views_with_face']}/{s['views']} views{masks}")
            if s["head_pose"] is not None:
                print(f"  {s['head_pose']}")
    return 0


def register(subparsers: argparse._SubParsersAction) -> None:
    """Add ``scan landmarks`` to the ``datagen scan`` group."""
    from renderers.scan_cli import scan_subcommands

    sub = scan_subcommands(subparsers)
    p = sub.add_parser("landmarks", help="find a scan's 68 landmarks (and UV masks) from its renders",
                       description="Find the 68 iBUG landmarks of scan folders from renders of the scan and "
                                   "write them into scan.json (in place, atomically).",
                       epilog=EPILOG, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("folders", nargs="+", type=Path, help="scan folders (our format or the paper's layout)")
    p.add_argument("--masks", action="store_true", help="also write skin_mask.png and face_mask.png (UV space)")
    p.add_argument("--force", action="store_true", help="with --masks: replace existing mask files")
    p.add_argument("--detect", action="store_true",
                   help="detect even when the mesh matches a known topology preset (ICT-FaceKit, the paper's release, FLAME)")
    add_view_options(p, "detection views")
    p.set_defaults(func=_run)
