"""`datagen scan import SRC... --out DIR`: scans as users hold them (OBJ + MTL, glTF/GLB, vertex-colour PLY/OBJ)
→ scan folders in the toolkit's format (pipeline: renderers.scan_import; format: docs/scan_format.md).

The face-based steps (default ``--landmarks auto``) plug into the library's two hooks: ``orient``
(:func:`face_orient`, ``datagen.scan_landmarks.find_orientation`` on top of the geometric guess) and ``finish``
(:class:`LandmarkStep`, landmarks68 and optional UV masks written into the staged folder before it is renamed
into place). The library (renderers floor) knows nothing of faces."""

from __future__ import annotations

import argparse
import contextlib
import json
import logging
import re
from collections.abc import Callable
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np

from manifests.cli_types import InputError, int_range, out_dir

if TYPE_CHECKING:
    from renderers.scan_import import OrientFn

log = logging.getLogger(__name__)

NO_FACE_FIX = ("nothing written; a mesh that is not a face imports with --landmarks none; for a head check the "
               "units (--units) or give --up/--front")

EPILOG = """\
examples:
  datagen scan import Head.obj --out scans                      # scans/Head/: units, axes and landmarks found
  datagen scan import Head.obj --out scans --masks              # also skin_mask.png / face_mask.png in UV space
  datagen scan import Head.obj --out scans --up +z --front -y   # Z up, face toward -Y (landmarks still found)
  datagen scan import bunny.obj --out scans --landmarks none    # not a face: import the mesh only
  datagen scan import scan.glb bust.ply --out scans --units mm  # one folder per input
  datagen scan import Head.obj --out scans --normal-green directx
  datagen scan import Head.obj --out scans --normal-space object  # an object-space normal map, converted

Reads OBJ + MTL (map_Kd, map_Ks, map_Pr/Pr, norm/map_Bump/bump with -bm), glTF/GLB (baseColorTexture,
normalTexture, metallicRoughnessTexture), PLY/OBJ with vertex colours and no UVs and PLY with face colours
(unwrapped with xatlas, colours baked into a --bake-size texture), PLY with UVs and `comment TextureFile`
(a textured mesh; one texture page only), PLY with UVs and vertex colours but no texture named (the colours
baked, UVs ignored), and PLY/OBJ with geometry only (no maps).
Textures: JPEG, PNG (8/16-bit), TIFF (8/16/32-bit), EXR.
Colour maps are sRGB-decoded (float maps kept linear); specular, roughness and normal maps are plain values;
a normal map's green convention is detected (an integrability test), an object-space one refused unless
--normal-space object converts it.
Units: m / cm / mm from the head's size unless --units; axes: --up/--front, else glTF's own (+Y up, +Z front),
else the face: the geometric guess (longest axis up, the nose's end front) corrected by the face finder
(the 24 axis-aligned turns rendered, the upright frontal face kept). Then the 68 landmarks are found from
renders (as `datagen scan landmarks`) and written into scan.json with their confidence before the folder is
published. A scan on which no face is found is refused in one line (exit 2) and nothing is written; one whose
face is found but whose landmarks are not reliable (the views disagree: a geometry-only scan's shaded renders;
the bound is --max-landmark-spread-mm) is imported without landmarks68 (and without the --masks, built from
them), said in its line with the fix (a textured export, or landmarks68 by hand);
--landmarks none skips both face-based steps (geometric guess, no landmarks68).
Everything done is recorded in scan.json "source" (transform, units, files with sha256, conversions per
map); `datagen scan check` shows it and the landmark confidence. Axes are +x -x +y -y +z -z.
"""


def face_orient(detector: Any, where: str, size_px: int = 256, renderer: str = "mitsuba") -> OrientFn:
    """The ``orient`` hook of ``renderers.scan_import.import_scan`` backed by the face finder
    (``datagen.scan_landmarks.find_orientation``): the scan arrives turned by the geometric guess and the finder's
    axis-aligned rotation is applied on top. Formats with axes of their own (glTF) keep them. A scan on which no
    face is found in any of the 24 orientations is refused (``NoFaceError``, named ``where``)."""
    from datagen.scan_landmarks import LandmarkOptions, NoFaceError, find_orientation

    opt = LandmarkOptions(size_px=size_px, renderer=renderer)

    def orient(scan: Any, guess: np.ndarray) -> np.ndarray | None:
        if isinstance(scan.source, dict) and scan.source.get("format") == "gltf":
            return None  # glTF defines +Y up, +Z front
        try:
            return find_orientation(scan, opt, detector=detector, where=where)
        except NoFaceError as err:
            raise NoFaceError(err.where, err.what, NO_FACE_FIX) from None

    return orient


class LandmarkStep:
    """The ``finish`` hook of ``import_scan``: finds the landmarks of the staged scan
    (``datagen.scan_landmarks_cli.annotate``) and writes ``landmarks68``, ``landmarks68_surface`` and
    ``landmarks68_confidence`` (and with
    ``masks`` the UV skin and face masks) into it before it is published; no face found refuses the scan;
    landmarks that are not reliable (``datagen.scan_landmarks.reliability_problem``) are not written: the scan
    imports without them, with a note, and ``summary`` is ``{"unreliable": reason and fix}``.
    ``summary`` holds annotate's summary once it has run."""

    def __init__(self, detector: Any, where: str, masks: bool, size_px: int = 256, renderer: str = "mitsuba",
                 max_spread_mm: float | None = None):
        self.detector, self.where, self.masks = detector, where, masks
        self.size_px, self.renderer, self.max_spread_mm = size_px, renderer, max_spread_mm
        self.summary: dict[str, Any] | None = None

    def __call__(self, stage: Path) -> None:
        from datagen.scan_landmarks import NoFaceError, UnreliableLandmarksError
        from datagen.scan_landmarks_cli import annotate

        try:
            s = annotate(stage, masks=self.masks, size_px=self.size_px, renderer=self.renderer,
                         detector=self.detector, where=self.where, max_spread_mm=self.max_spread_mm)
        except UnreliableLandmarksError as err:  # a face, mis-read: the scan imports without landmarks68
            log.info("%s: %s; imported without landmarks68 (%s)", err.where, err.what, err.fix)
            _note(stage, f"no landmarks68: {err.what} ({err.fix})")
            self.summary = {"unreliable": f"{err.what} ({err.fix})"}
            return
        except NoFaceError as err:
            raise NoFaceError(err.where, err.what, NO_FACE_FIX) from None
        log.info("%s: landmarks68 found, confidence median %.2f (min %.2f), face in %d/%d views%s", self.where,
                 s["confidence_median"], s["confidence_min"], s["views_with_face"], s["views"],
                 f", masks {', '.join(s['masks'])}" if s["masks"] else "")
        if s["masks"]:
            _note_masks(stage, s["masks"])
        self.summary = s


def _edit_notes(stage: Path, edit: Callable[[list[str]], list[str]]) -> None:
    """Rewrite the staged scan.json's ``source.notes`` (what `scan check` shows) as ``edit`` of them: read,
    changed, written atomically (temp name, then rename)."""
    from manifests import atomic_write
    from renderers.scan import JSON_NAME

    path = stage / JSON_NAME
    data = json.loads(path.read_text(encoding="utf-8"))
    data["source"]["notes"] = edit(list(data["source"].get("notes", [])))
    atomic_write(path, json.dumps(data, indent=2, sort_keys=True) + "\n")


def _note(stage: Path, note: str) -> None:
    """Append ``note`` to the staged scan.json's ``source.notes``."""
    _edit_notes(stage, lambda notes: [*notes, note])


def _note_masks(stage: Path, written: list[str]) -> None:
    """Replace the importer's "no skin mask" note: the masks were back-projected from the landmark views."""
    masks = (f"no masks in the source: {', '.join(written)} back-projected from the landmark views "
             "(datagen.scan_landmarks.uv_masks)")
    _edit_notes(stage, lambda notes: [*(n for n in notes if not n.startswith("no skin mask in the source")), masks])


def _import(args: argparse.Namespace) -> int:
    from datagen.scan_landmarks_cli import open_detector
    from manifests.progress import tqdm
    from renderers.scan_import import ImportOptions, import_scan

    stems: dict[str, Path] = {}
    for src in args.sources:
        stem = (src.stem if src.suffix else src.name)
        if stem in stems:
            raise InputError(str(src), f"gives the same scan id {stem!r} as {stems[stem]}",
                             "import them into different --out folders")
        stems[stem] = src
    if args.masks and args.landmarks == "none":
        raise InputError("--masks", "needs the landmarks (the masks are built from them)",
                         "drop --landmarks none, or --masks")
    opts = ImportOptions(units=args.units, up=args.up, front=args.front, normal_green=args.normal_green,
                         normal_space=args.normal_space,
                         bake_px=args.bake_size, texture_format=args.format)
    with open_detector(args.detector) if args.landmarks == "auto" else contextlib.nullcontext() as det:
        for src in tqdm(args.sources, desc="scan import", unit="scan", disable=len(args.sources) < 2):
            orient, finish = None, None
            if det is not None:
                orient = face_orient(det, str(src), args.size, args.renderer)
                finish = LandmarkStep(det, str(src), args.masks, args.size, args.renderer,
                                      args.max_landmark_spread_mm)
            folder = import_scan(src, args.out, opts, orient=orient, finish=finish)
            s = None if finish is None else finish.summary
            if s is None:
                print(f"{folder}: imported, no landmarks (--landmarks none)")
            elif "unreliable" in s:
                skipped = " and no masks (--masks needs the landmarks)" if args.masks else ""
                print(f"{folder}: imported, no landmarks68{skipped}: {s['unreliable']}")
            else:
                masks = f", masks {','.join(s['masks'])}" if s["masks"] else ""
                how = (f"from the {s['preset']} topology preset" if s["preset"] else
                       f"confidence median {s['confidence_median']:.2f} (min {s['confidence_min']:.2f}), "
                       f"face in {s['views_with_face']}/{s['views']} views")
                print(f"{folder}: imported, landmarks68 {how}{masks}")
    return 0


def register(subparsers: argparse._SubParsersAction) -> None:
    """Add ``scan import`` to the ``datagen scan`` group (renderers.scan_cli registers the group)."""
    from datagen.scan_landmarks_cli import add_view_options
    from renderers.scan_cli import scan_subcommands
    from renderers.scan_import import AXES, UNITS_PER_METRE

    sub = scan_subcommands(subparsers)
    p = sub.add_parser("import", help="import user scans (OBJ+MTL, glTF/GLB, PLY with colours or a texture) as scan folders",
                       description="Import textured head meshes as exported by scanning services and DCC tools "
                                   "into scan folders of the toolkit's format, one per input.",
                       epilog=EPILOG, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("sources", nargs="+", type=Path, metavar="SRC", help="mesh files (.obj .gltf .glb .ply) or "
                   "folders holding exactly one")
    p.add_argument("--out", type=out_dir, required=True, help="output folder; one sub-folder per input (its stem)")
    p.add_argument("--units", choices=tuple(UNITS_PER_METRE), help="units of the source (default: detected from "
                   "the head's size: m, cm or mm)")
    p.add_argument("--up", choices=tuple(AXES), help="the source's up axis (give --front too)")
    p.add_argument("--front", choices=tuple(AXES), help="the axis the face looks along (e.g. --front -y)")
    p.add_argument("--normal-green", choices=("auto", "opengl", "directx"), default="auto",
                   help="green convention of the normal map (default auto: detected by an integrability test)")
    p.add_argument("--normal-space", choices=("auto", "tangent", "object"), default="auto",
                   help="space of the normal map (default auto: tangent, an object-space-looking map refused; "
                        "object: converted to tangent space from the geometry)")
    p.add_argument("--bake-size", type=int_range(64, 16384), default=1024, metavar="PX",
                   help="texture size for vertex-colour bakes, 64-16384 (default 1024)")
    p.add_argument("--format", choices=("png", "exr"), default="png",
                   help="written maps: png (sRGB diffuse, 16-bit normal) or exr (linear float)")
    # "-y" after --front is a value, not an option: argparse treats strings matching this (private) pattern like
    # negative numbers, i.e. as values, when the parser has no option that looks like one (tests/test_scan_import)
    p._negative_number_matcher = re.compile(r"^-\d+$|^-\d*\.\d+$|^-[xyz]$")
    p.add_argument("--landmarks", choices=("auto", "none"), default="auto",
                   help="auto (default): the face-based steps, i.e. the up axis and facing found from the face "
                        "(unless --up/--front or glTF) and landmarks68 found from renders; a scan without a face "
                        "is refused. none: the geometric axis guess, no landmarks (any mesh imports)")
    p.add_argument("--masks", action="store_true",
                   help="also write skin_mask.png and face_mask.png (UV space, from the landmark views)")
    add_view_options(p, "landmark views")
    p.set_defaults(func=_import)
