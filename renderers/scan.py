"""Scan format: one folder per scan, loaded into a seam-split triangle mesh plus UV-space maps.

Format (full text: docs/scan_format.md; frame: docs/conventions.md):

- ``mesh.obj``: triangles (polygons are fan-triangulated) with ``vt`` UVs, metres, +Y up, face toward +Z.
- ``diffuse_albedo.png`` (sRGB-encoded) or ``diffuse_albedo.exr`` (linear).
- ``specular_albedo.{png,exr}``: non-colour, plain values (PNG value = map value).
- ``normal.{png,exr}``: tangent-space, OpenGL (green = +v = texture up); PNG value = 0.5·n + 0.5.
- ``skin_mask.png`` (optional): UV space, 1 = skin.
- ``scan.json``: ``id``, ``licence``, ``source``, optional ``landmarks68`` (68 0-based indices into the OBJ
  ``v`` list, iBUG order), ``landmarks68_surface`` (68 × [triangle, w1, w2]: the landmarks as points on the
  OBJ's triangles, below the vertex spacing; needs ``landmarks68``), ``landmarks68_confidence`` (68 numbers in
  [0, 1]), ``landmarks68_spread_mm`` (68 numbers >= 0 or null: the landmark search's cross-view spread) and
  ``material`` (:class:`MaterialParams` fields). Unknown keys are rejected.

UV convention: OBJ ``v = 0`` is the bottom row of the texture image: texel row = (1 − v)·H, column = u·W.

The paper's public layout (``final_hack_aligned.obj`` stored rotated 180° about x, ``diff_sr_4x.png``,
``spec_sr_4x.png``, ``normal_sr_4x.png``, ``skin_mask_vis.png``) is detected and adapted automatically.
"""

from __future__ import annotations

import dataclasses
import json
import logging
import math
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Callable

import numpy as np

from manifests import atomic_write
from manifests.imageio import write_exr, write_png
from renderers.exchange import ScanFormatError
from renderers.exchange.maps import (
    encode_normal_map,
    find_map,
    load_diffuse,
    load_mask,
    load_normal,
    load_specular,
)
from renderers.exchange.obj import ObjMesh, count_obj_vertices, read_obj, write_obj
from renderers.mesh import barycentric_interpolate, rotate_x_180, seam_continuous_normals, split_seams

log = logging.getLogger(__name__)

MESH_NAME = "mesh.obj"
JSON_NAME = "scan.json"
DIFFUSE_STEM = "diffuse_albedo"
SPECULAR_STEM = "specular_albedo"
NORMAL_STEM = "normal"
MASK_NAME = "skin_mask.png"
FACE_MASK_NAME = "face_mask.png"  # UV face region (datagen scan landmarks --masks); the loader does not read it

PAPER_MESH = "final_hack_aligned.obj"
PAPER_DIFFUSE = "diff_sr_4x.png"
PAPER_SPECULAR = "spec_sr_4x.png"
PAPER_NORMAL = "normal_sr_4x.png"
PAPER_MASK = "skin_mask_vis.png"
PAPER_MM_THRESHOLD = 10.0  # paper layout: a bounding box larger than this (in file units) means millimetres

MAX_EXTENT_M = 10.0  # toolkit layout: a mesh larger than this is not in metres
DEFAULT_MAP_SIZE_PX = 16  # size of constant default maps when no map at all gives a size
NUM_LANDMARKS = 68
UNKNOWN = "unknown"  # licence and source of a scan whose scan.json does not give them
JSON_KEYS = frozenset({"id", "licence", "source", "landmarks68", "landmarks68_surface", "landmarks68_confidence",
                       "landmarks68_spread_mm", "material"})
SURFACE_DECIMALS = 9  # landmarks68_surface weights are written rounded to this many decimals (byte-determinism)
WEIGHT_TOLERANCE = 1e-6  # landmarks68_surface: w1 + w2 may exceed 1 by this much (rounding)
# `source` as an object (written by `datagen scan import`, renderers.scan_import): what was imported and how
SOURCE_KEYS = frozenset({"importer", "files", "format", "units", "transform", "orientation", "maps", "notes"})
SOURCE_LIST_KEYS = frozenset({"files", "notes"})
SOURCE_DICT_KEYS = frozenset({"units", "transform", "orientation", "maps"})


@dataclass(frozen=True)
class MaterialParams:
    """Shared material model parameters (both backends implement exactly these)."""

    specular_roughness: float = 0.35  # GGX roughness r (alpha = r**2)
    specular_f0: float = 0.028  # skin F0 at normal incidence
    normal_strength: float = 1.0


@dataclass(frozen=True)
class SurfacePoints:
    """Points on a scan's triangles (``landmarks68_surface``): ``face_ids`` (N,) int64 into ``Scan.faces``, which
    are the OBJ's triangles in file order (polygons fan-triangulated; the seam split keeps the order and the
    corners), and ``weights`` (N, 3) float64 barycentric weights of the triangle's three corners in their ``f``
    order, each in [0, 1], summing to 1. Barycentric weights survive any affine transform of the mesh (the
    importer's unit scale and axis turn, the paper layout's rotation), positions would not."""

    face_ids: np.ndarray
    weights: np.ndarray

    def interpolate(self, values: np.ndarray, faces: np.ndarray) -> np.ndarray:
        """(N, C) per-vertex ``values`` at the points: the vertices give the positions, ``Scan.uvs`` the UVs
        (``faces`` and ``values`` at one level: the split vertices or the OBJ's ``v`` list; same triangles)."""
        return barycentric_interpolate(values, faces, self.face_ids, self.weights)


@dataclass(frozen=True)
class Scan:
    """A loaded scan. Geometry is split at UV seams: one UV and one normal per vertex.

    - ``vertices_m`` (V, 3) float64, metres, world frame (docs/conventions.md)
    - ``faces`` (F, 3) int64 indices into vertices
    - ``uvs`` (V, 2) float64, OpenGL convention: v = 0 at the *bottom* row of a texture
    - ``vertex_normals`` (V, 3) float64 unit
    - ``diffuse_albedo`` (H, W, 3) float32 linear; ``specular_albedo`` (H, W, 3) float32 linear
    - ``normal_map`` (H, W, 3) float32 tangent-space unit vectors (OpenGL, green up), in [-1, 1]
    - ``skin_mask`` (H, W) float32 in [0, 1] (UV space)
    - ``landmarks68_m`` (68, 3) float64 positions of the iBUG landmarks, or None: the surface points of
      ``landmarks68_surface`` when present, else the vertices of ``landmarks68_vertex_ids``
      (:func:`landmark_positions` computes them)
    - ``landmarks68_vertex_ids`` (68,) int64 indices into the OBJ's ``v`` list as stored in scan.json, or None;
      with ``landmarks68_surface``, each is a corner of its landmark's triangle (writers take the nearest one)
    - ``landmarks68_surface`` (:class:`SurfacePoints` of 68) the landmarks on the triangles, or None
    - ``landmarks68_confidence`` (68,) float64 in [0, 1] (found landmarks, ``datagen scan landmarks``), or None
    - ``landmarks68_spread_mm`` (68,) float64 >= 0, NaN where fewer than 2 views counted (a preset: zeros): the
      found landmarks' cross-view spread (RMS distance of the inlier views' points to their mean, mm), or None
    - ``source_vertex_ids`` (V,) int64: for each (split) vertex, its index in the OBJ ``v`` list; None means
      the identity (the vertices *are* the ``v`` list). Seam duplicates share a source id.
    """

    scan_id: str
    root: Path
    vertices_m: np.ndarray
    faces: np.ndarray
    uvs: np.ndarray
    vertex_normals: np.ndarray
    diffuse_albedo: np.ndarray
    specular_albedo: np.ndarray
    normal_map: np.ndarray
    skin_mask: np.ndarray
    landmarks68_m: np.ndarray | None = None
    landmarks68_vertex_ids: np.ndarray | None = None
    material: MaterialParams = field(default_factory=MaterialParams)
    licence: str = "unknown"
    source: str | dict[str, Any] = "unknown"  # a string, or the import record (docs/scan_format.md, "source")
    source_vertex_ids: np.ndarray | None = None
    landmarks68_confidence: np.ndarray | None = None
    landmarks68_surface: SurfacePoints | None = None
    landmarks68_spread_mm: np.ndarray | None = None


def landmark_positions(positions: np.ndarray, faces: np.ndarray, vertex_ids: np.ndarray | None,
                       surface: SurfacePoints | None) -> np.ndarray | None:
    """The landmark positions (68, 3) a :class:`Scan` holds: the points of ``surface`` on the triangles
    ``faces`` when given, else the vertices ``positions[vertex_ids]``; None without landmarks. ``positions`` /
    ``faces`` / ``vertex_ids`` at one level: the OBJ's ``v`` list and triangles, or the split vertices."""
    if surface is not None:
        return surface.interpolate(positions, faces)
    if vertex_ids is None:
        return None
    return np.asarray(positions, np.float64)[np.asarray(vertex_ids, np.int64)].copy()


def nearest_corners(positions: np.ndarray, faces: np.ndarray, surface: SurfacePoints) -> np.ndarray:
    """For each surface point, the corner of its triangle nearest to it (indices into ``positions``): the
    ``landmarks68`` vertex id that goes with ``landmarks68_surface``."""
    corners = np.asarray(faces, np.int64)[np.asarray(surface.face_ids, np.int64)]
    pts = surface.interpolate(positions, faces)
    d = np.linalg.norm(np.asarray(positions, np.float64)[corners] - pts[:, None], axis=2)
    return corners[np.arange(len(corners)), np.argmin(d, axis=1)]


def without_landmarks(scan: Scan) -> Scan:
    """``scan`` with every landmark field cleared (positions, vertex ids, surface points, confidence, spread)."""
    return dataclasses.replace(scan, landmarks68_m=None, landmarks68_vertex_ids=None, landmarks68_surface=None,
                               landmarks68_confidence=None, landmarks68_spread_mm=None)


def landmark_vertex_ids(scan: Scan) -> np.ndarray | None:
    """Indices into ``scan.vertices_m`` (split vertices) of the 68 landmarks (first seam duplicate), or None."""
    if scan.landmarks68_vertex_ids is None:
        return None
    ids = np.asarray(scan.landmarks68_vertex_ids, np.int64)
    if scan.source_vertex_ids is None:
        return ids
    src = np.asarray(scan.source_vertex_ids, np.int64)
    first = np.full(int(max(src.max(), ids.max())) + 1, -1, np.int64)
    order = np.arange(src.size)[::-1]
    first[src[order]] = order  # reversed assignment leaves the first occurrence
    out = first[ids]
    if np.any(out < 0):
        raise ValueError("landmark vertex id not used by any face")
    return out


# --------------------------------------------------------------------------- scan.json


def _parse_json(path: Path | None, folder: Path) -> dict[str, Any]:
    if path is None or not path.is_file():
        log.info("%s: no %s; id = folder name, licence and source unknown", folder, JSON_NAME)
        return {"id": folder.name, "licence": UNKNOWN}
    try:
        data = json.loads(path.read_text(encoding="utf-8"))
    except (OSError, UnicodeDecodeError, json.JSONDecodeError) as exc:
        raise ScanFormatError(f"{path}: not valid JSON ({exc}); fix the syntax") from exc
    if not isinstance(data, dict):
        raise ScanFormatError(f"{path}: must hold a JSON object with keys {sorted(JSON_KEYS)}")
    unknown = sorted(set(data) - JSON_KEYS)
    if unknown:
        raise ScanFormatError(f"{path}: unknown key(s) {unknown}; allowed: {sorted(JSON_KEYS)} (scan.json has no "
                              "format version: a key a newer toolkit writes is refused here; update this checkout, "
                              "or delete the key if you do not need it)")
    for key in ("id", "licence"):
        if key in data and not (isinstance(data[key], str) and data[key]):
            raise ScanFormatError(f"{path}: '{key}' must be a non-empty string")
    if "source" in data:
        check_source(data["source"], str(path))
    data.setdefault("id", folder.name)
    data.setdefault("licence", UNKNOWN)
    return data


def check_source(value: Any, where: str) -> None:
    """``source`` is a non-empty string or an import record: an object with keys of :data:`SOURCE_KEYS`
    (unknown keys rejected); ``files`` a list of ``{"path", "sha256"}``, ``notes`` a list of strings,
    ``transform`` ``{"matrix": 4x4 numbers, ...}``, ``units``/``orientation``/``maps`` objects."""
    if isinstance(value, str):
        if not value:
            raise ScanFormatError(f"{where}: 'source' must be a non-empty string or an object")
        return
    if not isinstance(value, dict):
        raise ScanFormatError(f"{where}: 'source' must be a string or an object with keys {sorted(SOURCE_KEYS)}")
    unknown = sorted(set(value) - SOURCE_KEYS)
    if unknown:
        raise ScanFormatError(f"{where}: unknown source key(s) {unknown}; allowed: {sorted(SOURCE_KEYS)}")
    for key in SOURCE_LIST_KEYS & set(value):
        if not isinstance(value[key], list):
            raise ScanFormatError(f"{where}: source.{key} must be a list")
    for key in SOURCE_DICT_KEYS & set(value):
        if not isinstance(value[key], dict):
            raise ScanFormatError(f"{where}: source.{key} must be an object")
    for k in ("importer", "format"):
        if k in value and not isinstance(value[k], str):
            raise ScanFormatError(f"{where}: source.{k} must be a string")
    for i, entry in enumerate(value.get("files", [])):
        if (not isinstance(entry, dict) or set(entry) != {"path", "sha256"} or not isinstance(entry["path"], str)
                or not (isinstance(entry["sha256"], str) and len(entry["sha256"]) == 64)):
            raise ScanFormatError(f"{where}: source.files[{i}] must be {{\"path\": ..., \"sha256\": <64 hex>}}")
    if not all(isinstance(n, str) for n in value.get("notes", [])):
        raise ScanFormatError(f"{where}: source.notes must be a list of strings")
    if "transform" in value:
        m = value["transform"].get("matrix")
        ok = isinstance(m, list) and len(m) == 4 and all(
            isinstance(r, list) and len(r) == 4
            and all(isinstance(x, (int, float)) and not isinstance(x, bool) and math.isfinite(x) for x in r)
            for r in m)
        if not ok:
            raise ScanFormatError(f"{where}: source.transform.matrix must be a 4x4 list of finite numbers")


def _parse_material(value: Any, path: Path) -> MaterialParams:
    if value is None:
        return MaterialParams()
    if not isinstance(value, dict):
        raise ScanFormatError(f"{path}: 'material' must be an object with keys {_material_keys()}")
    unknown = sorted(set(value) - set(_material_keys()))
    if unknown:
        raise ScanFormatError(f"{path}: unknown material key(s) {unknown}; allowed: {_material_keys()}")
    for k, v in value.items():
        if isinstance(v, bool) or not isinstance(v, (int, float)) or not math.isfinite(v):
            raise ScanFormatError(f"{path}: material.{k} must be a finite number, got {v!r}")
    mat = MaterialParams(**{k: float(v) for k, v in value.items()})
    if not 0.0 < mat.specular_roughness <= 1.0:
        raise ScanFormatError(f"{path}: material.specular_roughness must be in (0, 1]")
    if not 0.0 <= mat.specular_f0 <= 1.0:
        raise ScanFormatError(f"{path}: material.specular_f0 must be in [0, 1]")
    if mat.normal_strength < 0.0:
        raise ScanFormatError(f"{path}: material.normal_strength must be >= 0")
    return mat


def _material_keys() -> list[str]:
    return [f.name for f in dataclasses.fields(MaterialParams)]


def _check_landmark_list(value: Any, json_path: Path) -> None:
    """Refuse a ``landmarks68`` that is neither None nor a list of 68 integers (the checks against the mesh are in
    :func:`_parse_landmarks`)."""
    if value is not None and (
        not isinstance(value, list)
        or len(value) != NUM_LANDMARKS
        or not all(isinstance(i, int) and not isinstance(i, bool) for i in value)
    ):
        raise ScanFormatError(
            f"{json_path}: 'landmarks68' must be a list of {NUM_LANDMARKS} integer vertex indices (0-based, iBUG order)"
        )


def _parse_landmarks(value: Any, json_path: Path, mesh_path: Path, n_v: int, used: np.ndarray) -> np.ndarray | None:
    """``landmarks68`` against the mesh (its shape was checked by :func:`_check_landmark_list`)."""
    if value is None:
        return None
    ids = np.array(value, dtype=np.int64)
    bad = np.flatnonzero((ids < 0) | (ids >= n_v))
    if bad.size:
        raise ScanFormatError(
            f"{json_path}: landmarks68[{int(bad[0])}] = {int(ids[bad[0]])} is outside the {n_v} vertices of "
            f"{mesh_path.name} (indices are 0-based into its 'v' list)"
        )
    unused = np.flatnonzero(~used[ids])
    if unused.size:
        raise ScanFormatError(
            f"{json_path}: landmarks68[{int(unused[0])}] = {int(ids[unused[0]])} is a vertex of {mesh_path.name} "
            "that no face uses; pick a vertex on the surface"
        )
    return ids


def _check_surface_shape(value: Any, json_path: Path, has_landmarks: bool) -> None:
    """The mesh-independent checks of ``landmarks68_surface``: it needs ``landmarks68`` and is 68 [triangle, w1, w2]
    with weights in [0, 1], w1 + w2 <= 1 (the triangles against the mesh are in :func:`_parse_surface`)."""
    if value is None:
        return
    key = "landmarks68_surface"
    if not has_landmarks:
        raise ScanFormatError(f"{json_path}: '{key}' without 'landmarks68'; give the vertex ids too (the nearest "
                              "corner of each landmark's triangle)")

    def number(x: Any) -> bool:
        return isinstance(x, (int, float)) and not isinstance(x, bool) and math.isfinite(x)

    if not (isinstance(value, list) and len(value) == NUM_LANDMARKS and all(
            isinstance(e, list) and len(e) == 3 and isinstance(e[0], int) and not isinstance(e[0], bool)
            and number(e[1]) and number(e[2]) for e in value)):
        raise ScanFormatError(f"{json_path}: '{key}' must be a list of {NUM_LANDMARKS} [triangle index, w1, w2] "
                              "(0-based into the OBJ's triangles, barycentric weights of its 2nd and 3rd corner)")
    for i, (_, w1, w2) in enumerate(value):
        if not (0.0 <= w1 <= 1.0 and 0.0 <= w2 <= 1.0 and w1 + w2 <= 1.0 + WEIGHT_TOLERANCE):
            raise ScanFormatError(f"{json_path}: {key}[{i}] weights {w1!r}, {w2!r} must be in [0, 1] with "
                                  "w1 + w2 <= 1 (w0 = 1 - w1 - w2)")


def _parse_surface(value: Any, json_path: Path, mesh_path: Path, face_v: np.ndarray,
                   ids: np.ndarray | None) -> SurfacePoints | None:
    """``landmarks68_surface`` against the mesh (its shape was checked by :func:`_check_surface_shape`)."""
    if value is None or ids is None:
        return None
    key = "landmarks68_surface"
    n_f = int(face_v.shape[0])
    for i, (t, _, _) in enumerate(value):
        if not 0 <= t < n_f:
            raise ScanFormatError(f"{json_path}: {key}[{i}] triangle {t} is outside the {n_f} triangles of "
                                  f"{mesh_path.name} (0-based, in file order, polygons fan-triangulated)")
        if int(ids[i]) not in face_v[t]:
            raise ScanFormatError(f"{json_path}: landmarks68[{i}] = {int(ids[i])} is not a corner of "
                                  f"{key}[{i}]'s triangle {t} (corners {[int(c) for c in face_v[t]]}); the "
                                  "vertex id must be the triangle corner nearest the point")
    arr = np.array([[e[1], e[2]] for e in value], np.float64)
    w = np.c_[np.maximum(1.0 - arr.sum(axis=1), 0.0), arr]
    return SurfacePoints(np.array([e[0] for e in value], np.int64), w / w.sum(axis=1, keepdims=True))


def surface_json(surface: SurfacePoints) -> list[list[int | float]]:
    """``landmarks68_surface`` as written: [triangle, w1, w2] with the weights rounded to ``SURFACE_DECIMALS``."""
    w = np.asarray(surface.weights, np.float64)
    return [[int(t), round(float(a), SURFACE_DECIMALS), round(float(b), SURFACE_DECIMALS)]
            for t, a, b in zip(np.asarray(surface.face_ids, np.int64), w[:, 1], w[:, 2], strict=True)]


def _parse_per_landmark(value: Any, json_path: Path, has_landmarks: bool, key: str, what: str,
                        valid: Callable[[float], bool], nullable: bool = False) -> np.ndarray | None:
    """One number per landmark under ``key`` (68 of them, each passing ``valid``; null → NaN when ``nullable``),
    or None when absent; it needs ``landmarks68``."""
    if value is None:
        return None
    if not has_landmarks:
        raise ScanFormatError(f"{json_path}: '{key}' without 'landmarks68'; give both or neither")

    def number(c: Any) -> bool:
        return isinstance(c, (int, float)) and not isinstance(c, bool) and math.isfinite(c) and valid(c)

    if not isinstance(value, list) or len(value) != NUM_LANDMARKS or not all(
            (nullable and c is None) or number(c) for c in value):
        raise ScanFormatError(f"{json_path}: '{key}' must be a list of {NUM_LANDMARKS} {what}")
    return np.array([np.nan if c is None else c for c in value], dtype=np.float64)


# The landmark search's reliability rule (datagen.scan_landmarks.reliability_problem; `scan check` applies it to
# a stored landmarks68_spread_mm, null where fewer than 2 views counted, so the same count, with the lip bound below
# where the stored scan is geometry-only): landmarks whose inner ones' median cross-view spread exceeds this are
# refused.
# Measured with the median over all landmarks, before the 2-view count (find_landmarks defaults, procedural heads
# seeds 0-9, 512² maps; docs/scan_format.md "Reliability rule"; not re-run since): inner spread median 0.68-1.13 mm on the textured heads (inner error 0.93-1.14 mm mean), 2.17-3.75 mm on
# the same heads geometry-only (grey; 5.2-11.8 mm mean error): the bound is 1.3x above the textured maximum and
# 1.4x below the geometry-only minimum. The spread is what the scan itself shows of the error: the views of a
# mis-read face disagree. Not where the points were refined on the scan's own geometry (geometry-only scans,
# datagen.scan_landmarks.refine_views_on_geometry): every view refined on the same geometry lands on the same
# feature, right or false (a noisy relief head's four views fell from 4.0 to 0.9 mm on brow contours up to 24 mm off,
# issue 19 review), so there the agreement is only as good as refine_features' evidence (its noise floors), not a
# check of it. The raw detections' spread is no substitute: 1.9-2.7 mm on clean relief heads 0-3 whose refined points
# are right (docs/scan_format.md "What a geometry-only scan needs to be annotated").
RELIABLE_INNER_SPREAD_MM = 1.5
INNER_LANDMARKS = np.arange(17, 68)  # iBUG 17-67: brows, nose, eyes, mouth (0-16: the jaw contour)
# The rule's median needs this many inner landmarks with a spread (seen in 2+ views: one view's spread is 0)
MIN_SPREAD_LANDMARKS = 26  # half of the 51 inner ones


# The rule's second bound, on a geometry-only scan (``geometry_only_scan``): the outer lip's (48-59) median cross-view
# spread, counted as the inner one is, must not exceed this (scaled with the rule's bound, RELIABLE_INNER_SPREAD_MM
# by default). Each view's mouth is refined on its own (datagen.scan_landmarks.refine_views_on_geometry), so views
# that find the slit agree on it to a fraction of a mm; views that find it in some views and not in others, or that
# keep the detector's mouth (5-20 mm off on the shaded renders), do not, while the whole face's median can stay
# under the bound. Relief heads (issue 19, mouth19; seeds 0-9) meeting the goal: 0.16-0.30 mm on the default and
# 128-row meshes; relief seed 2 on 128 rows, the mouth 7.7-10.5 mm off and accepted: 1.64-2.70; seed 8 there
# (7.3 mm, refused by the inner median): 1.97; the smooth heads (seeds 0-2, refused): 1.81-5.29. 0.8 sits between
# (margins 2.7 / 2.05). Here, not in datagen, so that `scan check` applies it to a stored spread too.
LIP_RELIABLE_SPREAD_MM = 0.8
OUTER_LIP = np.arange(48, 60)
CONSTANT_ALBEDO_CV = 0.02  # albedo luminance std / mean below this: a geometry-only scan


def geometry_only(scan: Scan) -> bool:
    """True when the diffuse albedo is (nearly) constant: the features must come from the shaded geometry (the
    landmark search's geometry-only path, and the reliability rule's lip bound)."""
    lum = np.asarray(scan.diffuse_albedo, np.float32) @ np.array([0.2126, 0.7152, 0.0722], np.float32)
    mean = float(lum.mean())
    return mean <= 0.0 or float(lum.std()) / mean < CONSTANT_ALBEDO_CV


def inner_spread_problem(spread_mm: np.ndarray, max_spread_mm: float = RELIABLE_INNER_SPREAD_MM,
                         counted: np.ndarray | None = None, geometry_only_scan: bool = False) -> str | None:
    """The reliability rule on a cross-view spread (68,) in mm, NaN where no view counted: why the landmarks are
    not reliable, or None. The median over the inner landmarks (17-67) that have a spread (and ``counted``, a (68,)
    bool, where given: the search passes its landmarks seen in 2 or more views, since a landmark only one view
    hits has spread 0) must not exceed ``max_spread_mm``; fewer than ``MIN_SPREAD_LANDMARKS`` such landmarks
    fail too (the views agree on too little of the face to tell). On a ``geometry_only_scan`` (:func:`geometry_only`)
    the outer lip's (48-59) median spread, counted the same way, must also stay within ``LIP_RELIABLE_SPREAD_MM``
    (scaled by ``max_spread_mm / RELIABLE_INNER_SPREAD_MM``): a mouth the views disagree on is mis-read even where
    the rest of the face is not."""
    spread = np.asarray(spread_mm, np.float64)
    keep = np.isfinite(spread) if counted is None else np.isfinite(spread) & np.asarray(counted, bool)
    inner = spread[INNER_LANDMARKS][keep[INNER_LANDMARKS]]
    if inner.size < MIN_SPREAD_LANDMARKS:
        return (f"landmarks not reliable: only {inner.size} of the {len(INNER_LANDMARKS)} inner landmarks 17-67 "
                f"were seen in 2 or more views (the cross-view spread needs {MIN_SPREAD_LANDMARKS})")
    median = float(np.median(inner))
    if median > float(max_spread_mm):
        return (f"landmarks not reliable: the views disagree by {median:.1f} mm (median cross-view spread of the "
                f"inner landmarks 17-67; reliable up to {float(max_spread_mm):g} mm)")
    lip = spread[OUTER_LIP][keep[OUTER_LIP]]
    bound = LIP_RELIABLE_SPREAD_MM * float(max_spread_mm) / RELIABLE_INNER_SPREAD_MM
    if geometry_only_scan and lip.size and float(np.median(lip)) > bound:
        return (f"landmarks not reliable: the views disagree on the mouth by {float(np.median(lip)):.1f} mm (median "
                f"cross-view spread of the outer lip 48-59 on a geometry-only scan; reliable up to {bound:.2g} mm)")
    return None


def spread_json(spread_mm: np.ndarray) -> list[float | None]:
    """``landmarks68_spread_mm`` as written: millimetres to 3 decimals, null for NaN (fewer than 2 views counted)."""
    return [None if not math.isfinite(float(c)) else round(float(c), 3) for c in np.asarray(spread_mm, np.float64)]


# --------------------------------------------------------------------------- load / write


def detect_layout(folder: str | Path) -> str:
    """``"toolkit"`` (mesh.obj) or ``"paper"`` (final_hack_aligned.obj); ScanFormatError otherwise."""
    f = Path(folder)
    if not f.is_dir():
        raise ScanFormatError(f"{f}: not a folder; a scan is a folder holding {MESH_NAME} and its maps")
    has_toolkit, has_paper = (f / MESH_NAME).is_file(), (f / PAPER_MESH).is_file()
    if has_toolkit and has_paper:
        raise ScanFormatError(f"{f}: holds both {MESH_NAME} and {PAPER_MESH}; keep one layout per folder")
    if has_toolkit:
        return "toolkit"
    if has_paper:
        return "paper"
    raise ScanFormatError(f"{f / MESH_NAME}: missing; a scan folder needs {MESH_NAME} (or the paper's {PAPER_MESH})")


@dataclass(frozen=True)
class _ScanJson:
    """scan.json with every check that needs no mesh done: the raw fields plus the parsed per-landmark numbers and
    material."""

    meta: dict[str, Any]
    confidence: np.ndarray | None
    spread_mm: np.ndarray | None
    material: MaterialParams


def _read_checked_json(root: Path, json_path: Path) -> _ScanJson:
    meta = _parse_json(json_path if json_path.is_file() else None, root)
    _check_landmark_list(meta.get("landmarks68"), json_path)
    has_ids = meta.get("landmarks68") is not None
    _check_surface_shape(meta.get("landmarks68_surface"), json_path, has_ids)
    confidence = _parse_per_landmark(meta.get("landmarks68_confidence"), json_path, has_ids,
                                     "landmarks68_confidence", "numbers in [0, 1]", lambda c: 0 <= c <= 1)
    spread = _parse_per_landmark(meta.get("landmarks68_spread_mm"), json_path, has_ids, "landmarks68_spread_mm",
                                 "numbers >= 0 (null where fewer than 2 views counted)", lambda c: c >= 0, nullable=True)
    return _ScanJson(meta, confidence, spread, _parse_material(meta.get("material"), json_path))


def read_scan_json(folder: str | Path) -> dict[str, Any]:
    """The scan folder's scan.json as :func:`load_scan` reads it (``id`` defaulting to the folder name, ``licence``
    to ``"unknown"``, also when there is none), with every check that needs no mesh: unknown keys,
    ``id``/``licence``/``source``, the shape of ``landmarks68`` and ``landmarks68_surface``, the ranges of
    ``landmarks68_confidence``/``landmarks68_spread_mm`` (and that they come with ``landmarks68``), ``material``.
    Reads neither the mesh nor the maps: for start-up checks over many scans. Whether the landmark indices fit the
    mesh is :func:`check_scan_mesh`'s."""
    root = Path(folder).resolve()
    detect_layout(root)
    return _read_checked_json(root, root / JSON_NAME).meta


@dataclass(frozen=True)
class _CheckedMesh:
    """The OBJ as :func:`load_scan` reads it, before the seam split: positions in metres in the toolkit's frame,
    and the scan.json landmarks checked against it."""

    obj: ObjMesh
    positions_m: np.ndarray
    landmark_ids: np.ndarray | None
    surface: SurfacePoints | None


def _mesh_path(root: Path, layout: str) -> Path:
    return root / (MESH_NAME if layout == "toolkit" else PAPER_MESH)


def _read_checked_mesh(mesh_path: Path, layout: str, json_path: Path, meta: dict[str, Any]) -> _CheckedMesh:
    obj = read_obj(mesh_path)
    positions = obj.positions
    extent = float(np.max(positions.max(axis=0) - positions.min(axis=0)))
    if layout == "paper":
        positions = rotate_x_180(positions)
        log.info("%s: paper layout, rotated 180° about x (face toward +Z, +Y up)", mesh_path)
        if extent > PAPER_MM_THRESHOLD:
            positions = positions / 1000.0
            log.info("%s: bounding box %.4g > %g units: millimetres, scaled by 1/1000", mesh_path, extent,
                     PAPER_MM_THRESHOLD)
        else:
            log.info("%s: bounding box %.4g <= %g units: metres", mesh_path, extent, PAPER_MM_THRESHOLD)
    elif extent > MAX_EXTENT_M:
        raise ScanFormatError(
            f"{mesh_path}: bounding box is {extent:.4g} units; the format is metres (scale millimetres by 0.001)"
        )
    if extent <= 0.0:
        raise ScanFormatError(f"{mesh_path}: all vertices coincide; the mesh is empty")
    used = np.zeros(positions.shape[0], bool)
    used[obj.face_v.ravel()] = True
    landmark_ids = _parse_landmarks(meta.get("landmarks68"), json_path, mesh_path, positions.shape[0], used)
    surface = _parse_surface(meta.get("landmarks68_surface"), json_path, mesh_path, obj.face_v, landmark_ids)
    return _CheckedMesh(obj, positions, landmark_ids, surface)


def check_scan_mesh(folder: str | Path, meta: dict[str, Any] | None = None) -> None:
    """The light start-up pass over the mesh: every ``landmarks68`` index is inside the OBJ's ``v`` list (counted
    by :func:`renderers.exchange.obj.count_obj_vertices`, which stops reading once it is past the largest: no
    parse, no maps, no seam split). What needs the faces (a landmark on a vertex no face uses,
    ``landmarks68_surface``'s triangles) is checked by :func:`load_scan`. ``meta``: :func:`read_scan_json` of the
    folder, when the caller has it."""
    root = Path(folder).resolve()
    layout = detect_layout(root)
    json_path = root / JSON_NAME
    if meta is None:
        meta = _read_checked_json(root, json_path).meta
    if meta.get("landmarks68") is None:
        return
    mesh_path = _mesh_path(root, layout)
    ids = meta["landmarks68"]
    # reading stops once every index is inside (exact count, for the message, when one is not)
    n_v = count_obj_vertices(mesh_path, stop_above=max(ids) if ids else None)
    _parse_landmarks(ids, json_path, mesh_path, n_v, np.ones(n_v, bool))


def load_scan(folder: str | Path) -> Scan:
    """Load a scan folder in the toolkit's format (or the paper's public layout, detected automatically).

    Returns a :class:`Scan` split at UV seams. Missing maps get the defaults of docs/scan_format.md (logged).
    Raises :class:`ScanFormatError` naming the offending file and the fix.
    """
    root = Path(folder).resolve()
    layout = detect_layout(root)
    mesh_path = _mesh_path(root, layout)
    if layout == "toolkit":
        diffuse_path = find_map(root, DIFFUSE_STEM)
        specular_path = find_map(root, SPECULAR_STEM)
        normal_path = find_map(root, NORMAL_STEM)
        mask_path = root / MASK_NAME if (root / MASK_NAME).is_file() else None
    else:

        def opt(name: str) -> Path | None:
            return root / name if (root / name).is_file() else None

        diffuse_path, specular_path = opt(PAPER_DIFFUSE), opt(PAPER_SPECULAR)
        normal_path, mask_path = opt(PAPER_NORMAL), opt(PAPER_MASK)
    json_path = root / JSON_NAME
    checked = _read_checked_json(root, json_path)
    meta = checked.meta
    mesh = _read_checked_mesh(mesh_path, layout, json_path, meta)
    obj, positions = mesh.obj, mesh.positions_m
    uv_lo, uv_hi = obj.texcoords.min(axis=0), obj.texcoords.max(axis=0)
    if np.any(uv_lo < -1e-6) or np.any(uv_hi > 1 + 1e-6):
        log.warning("%s: UVs outside [0, 1] (range %s..%s); textures repeat", mesh_path, uv_lo, uv_hi)

    vertices, uvs, faces, src = split_seams(positions, obj.texcoords, obj.face_v, obj.face_vt)
    normals = seam_continuous_normals(vertices, faces, src)

    size_hint = DEFAULT_MAP_SIZE_PX
    diffuse = load_diffuse(diffuse_path, size_hint)
    size_hint = diffuse.shape[0] if diffuse_path is not None else size_hint
    specular = load_specular(specular_path, size_hint)
    normal_map = load_normal(normal_path, size_hint)
    mask = load_mask(mask_path, size_hint)
    return Scan(
        scan_id=str(meta["id"]),
        root=root,
        vertices_m=vertices,
        faces=faces,
        uvs=uvs,
        vertex_normals=normals,
        diffuse_albedo=diffuse,
        specular_albedo=specular,
        normal_map=normal_map,
        skin_mask=mask,
        landmarks68_m=landmark_positions(positions, obj.face_v, mesh.landmark_ids, mesh.surface),
        landmarks68_vertex_ids=mesh.landmark_ids,
        landmarks68_surface=mesh.surface,
        material=checked.material,
        licence=str(meta["licence"]),
        source=meta.get("source", UNKNOWN),
        source_vertex_ids=src,
        landmarks68_confidence=checked.confidence,
        landmarks68_spread_mm=checked.spread_mm,
    )


def validate_scan(scan: Scan) -> None:
    """Shape/dtype/range checks of an in-memory :class:`Scan`; raises ValueError naming the field."""
    v = np.asarray(scan.vertices_m)
    f = np.asarray(scan.faces)
    if v.ndim != 2 or v.shape[1] != 3 or not np.all(np.isfinite(v)):
        raise ValueError(f"Scan.vertices_m must be finite (V, 3), got {v.shape}")
    if f.ndim != 2 or f.shape[1] != 3 or f.size == 0 or f.min() < 0 or f.max() >= v.shape[0]:
        raise ValueError("Scan.faces must be (F, 3) indices into vertices_m")
    if np.asarray(scan.uvs).shape != (v.shape[0], 2):
        raise ValueError("Scan.uvs must be (V, 2)")
    for name in ("diffuse_albedo", "specular_albedo", "normal_map"):
        img = np.asarray(getattr(scan, name))
        if img.ndim != 3 or img.shape[2] != 3 or img.shape[0] != img.shape[1]:
            raise ValueError(f"Scan.{name} must be square (N, N, 3), got {img.shape}")
    m = np.asarray(scan.skin_mask)
    if m.ndim != 2 or m.shape[0] != m.shape[1]:
        raise ValueError(f"Scan.skin_mask must be square (N, N), got {m.shape}")
    if scan.landmarks68_vertex_ids is not None and np.asarray(scan.landmarks68_vertex_ids).shape != (NUM_LANDMARKS,):
        raise ValueError("Scan.landmarks68_vertex_ids must be (68,)")
    if scan.source_vertex_ids is not None and np.asarray(scan.source_vertex_ids).shape != (v.shape[0],):
        raise ValueError("Scan.source_vertex_ids must be (V,)")
    if scan.landmarks68_surface is not None:
        _validate_surface(scan, scan.landmarks68_surface, v, f)
    check_source(scan.source, "Scan.source")


def _validate_surface(scan: Scan, sp: SurfacePoints, v: np.ndarray, f: np.ndarray) -> None:
    fid, w = np.asarray(sp.face_ids), np.asarray(sp.weights, np.float64)
    if scan.landmarks68_vertex_ids is None:
        raise ValueError("Scan.landmarks68_surface needs landmarks68_vertex_ids (the nearest triangle corners)")
    if fid.shape != (NUM_LANDMARKS,) or w.shape != (NUM_LANDMARKS, 3):
        raise ValueError("Scan.landmarks68_surface must hold (68,) face ids and (68, 3) weights")
    if fid.min() < 0 or fid.max() >= f.shape[0]:
        raise ValueError("Scan.landmarks68_surface.face_ids must index Scan.faces")
    if not (np.all(w >= 0.0) and np.all(w <= 1.0) and np.allclose(w.sum(axis=1), 1.0, atol=WEIGHT_TOLERANCE)):
        raise ValueError("Scan.landmarks68_surface.weights must be in [0, 1] and sum to 1")
    corners = f[fid.astype(np.int64)]
    if scan.source_vertex_ids is not None:
        corners = np.asarray(scan.source_vertex_ids, np.int64)[corners]
    if not np.all(np.any(corners == np.asarray(scan.landmarks68_vertex_ids, np.int64)[:, None], axis=1)):
        raise ValueError("Scan.landmarks68_vertex_ids must be corners of the landmarks68_surface triangles")
    pts = sp.interpolate(v, f)
    if scan.landmarks68_m is None or not np.allclose(np.asarray(scan.landmarks68_m, np.float64), pts, atol=1e-6):
        raise ValueError("Scan.landmarks68_m must be the landmarks68_surface points (renderers.scan.landmark_positions)")


def obj_arrays(scan: Scan) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray, np.ndarray | None]:
    """(positions, texcoords, face_v, face_vt, landmark ids) of the OBJ that represents ``scan``.

    With ``source_vertex_ids`` the original ``v`` list is rebuilt (landmark ids unchanged); without, seam
    duplicates at bit-identical positions are welded so normals stay continuous, and landmark ids (which then
    index ``vertices_m``) are mapped onto the welded list.
    """
    v = np.asarray(scan.vertices_m, np.float64)
    faces = np.asarray(scan.faces, np.int64)
    lm = None if scan.landmarks68_vertex_ids is None else np.asarray(scan.landmarks68_vertex_ids, np.int64)
    if scan.source_vertex_ids is not None:
        src = np.asarray(scan.source_vertex_ids, np.int64)
        n_src = int(max(src.max(), -1 if lm is None else lm.max())) + 1
        positions = np.zeros((n_src, 3))
        positions[src] = v
        return positions, np.asarray(scan.uvs, np.float64), src[faces], faces, lm
    positions, inverse = np.unique(v, axis=0, return_inverse=True)
    inverse = inverse.reshape(-1)
    return positions, np.asarray(scan.uvs, np.float64), inverse[faces], faces, None if lm is None else inverse[lm]


def _remove(path: Path) -> None:
    if path.is_file():
        path.unlink()


def _scan_json(scan: Scan, landmark_ids: np.ndarray | None) -> str:
    """scan.json text: sorted keys, fixed rounding of the surface weights, so equal scans give equal bytes."""
    data: dict[str, Any] = {
        "id": scan.scan_id,
        "licence": scan.licence,
        "source": scan.source,
        "material": dataclasses.asdict(scan.material),
    }
    if landmark_ids is not None:
        data["landmarks68"] = [int(i) for i in landmark_ids]
        if scan.landmarks68_surface is not None:
            data["landmarks68_surface"] = surface_json(scan.landmarks68_surface)
        if scan.landmarks68_confidence is not None:
            data["landmarks68_confidence"] = [float(c) for c in scan.landmarks68_confidence]
        if scan.landmarks68_spread_mm is not None:
            data["landmarks68_spread_mm"] = spread_json(scan.landmarks68_spread_mm)
    return json.dumps(data, indent=2, sort_keys=True) + "\n"


def write_scan(scan: Scan, folder: str | Path, *, texture_format: str = "png", png_bits: int = 8) -> Path:
    """Write ``scan`` as a scan folder in the toolkit's format; returns the folder.

    ``texture_format`` ``"png"`` (diffuse sRGB-encoded, specular and mask plain, ``png_bits`` deep; the normal
    map always 16 bit) or ``"exr"``
    (linear float32, exact). A specular map above 1 cannot live in a PNG and is written as EXR. Every file is
    written atomically; a stale map of the other extension is removed so the folder stays unambiguous.
    """
    if texture_format not in ("png", "exr"):
        raise ValueError("texture_format must be 'png' or 'exr'")
    validate_scan(scan)
    out = Path(folder)
    out.mkdir(parents=True, exist_ok=True)
    positions, texcoords, face_v, face_vt, lm = obj_arrays(scan)
    write_obj(out / MESH_NAME, positions, texcoords, face_v, face_vt, header=f"opendelight scan {scan.scan_id}")

    def put(stem: str, img: np.ndarray, *, srgb: bool, fmt: str) -> None:
        other = "exr" if fmt == "png" else "png"
        _remove(out / f"{stem}.{other}")
        if fmt == "exr":
            write_exr(out / f"{stem}.exr", np.asarray(img, np.float32))
        else:
            write_png(out / f"{stem}.png", img, srgb=srgb, bits=png_bits)

    put(DIFFUSE_STEM, scan.diffuse_albedo, srgb=True, fmt=texture_format)
    spec_fmt = texture_format
    if texture_format == "png" and float(np.max(scan.specular_albedo)) > 1.0:
        log.info("specular albedo above 1: writing %s.exr instead of PNG", SPECULAR_STEM)
        spec_fmt = "exr"
    put(SPECULAR_STEM, scan.specular_albedo, srgb=False, fmt=spec_fmt)
    if texture_format == "exr":
        put(NORMAL_STEM, scan.normal_map, srgb=False, fmt="exr")
    else:  # 16 bit: 8-bit 0.5·n + 0.5 cannot store a flat normal exactly (128/255 tilts it by 0.2°)
        _remove(out / f"{NORMAL_STEM}.exr")
        write_png(out / f"{NORMAL_STEM}.png", scan.normal_map, srgb=False, bits=16,
                  encode=encode_normal_map)
    write_png(out / MASK_NAME, scan.skin_mask, srgb=False, bits=png_bits)
    atomic_write(out / JSON_NAME, _scan_json(scan, lm))
    return out


def write_paper_layout(scan: Scan, folder: str | Path, *, units_per_metre: float = 1.0) -> Path:
    """Write ``scan`` in the paper's public layout (for tests of the adapter); returns the folder.

    The mesh is stored rotated 180° about x and multiplied by ``units_per_metre`` (1000 gives millimetres).
    Landmarks, if any, go to an optional ``scan.json`` (indices into ``final_hack_aligned.obj``'s ``v`` list).
    """
    validate_scan(scan)
    out = Path(folder)
    out.mkdir(parents=True, exist_ok=True)
    positions, texcoords, face_v, face_vt, lm = obj_arrays(scan)
    write_obj(out / PAPER_MESH, rotate_x_180(positions) * units_per_metre, texcoords, face_v, face_vt)
    write_png(out / PAPER_DIFFUSE, scan.diffuse_albedo, srgb=True)
    write_png(out / PAPER_SPECULAR, np.clip(scan.specular_albedo, 0.0, 1.0), srgb=False)
    write_png(out / PAPER_NORMAL, scan.normal_map, srgb=False, encode=encode_normal_map)
    write_png(out / PAPER_MASK, scan.skin_mask, srgb=False)
    atomic_write(out / JSON_NAME, _scan_json(scan, lm))
    return out
