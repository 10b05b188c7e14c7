"""Scans as users hold them → scan folders in the toolkit's format (``datagen scan import``; docs/scan_format.md,
"Importing scans").

One pipeline, one direction: **read** the source (OBJ + MTL; glTF/GLB; PLY/OBJ with vertex colours and no UVs)
into a validated :class:`SourceMesh` → check the UV layout (one 0–1 tile, materials that do not overlap) →
**maps** merged per kind over the materials, with the colour handling of each map (colour maps sRGB-decoded,
data maps plain values; normal maps checked for object space and DirectX green) → **units** (m / cm / mm from the
head's size, or given) and **axes** (``up``/``front`` given, or a face-based finder ``orient``, or the geometric
guess) → a :class:`renderers.scan.Scan` written by :func:`renderers.scan.write_scan`, with everything that was
done recorded in ``scan.json`` ``source``.

Orientation, in order: ``up`` and ``front`` (both given) fix it; otherwise the format's own axes (glTF) or
:func:`guess_orientation` (documented geometric rule) give a first rotation and, when ``orient`` is passed,
``orient(scan, guess)`` may correct it:
it receives the scan in metres already turned by ``guess`` (3x3, source → world) and returns a 3x3 world
rotation applied on top (``None`` keeps the guess). A face-based finder plugs in there. ``finish(stage)`` runs on
the complete staged folder before it is renamed into place (``datagen scan import`` writes the landmarks there).
"""

from __future__ import annotations

import logging
import math
import os
import shutil
from dataclasses import dataclass, replace
from pathlib import Path
from typing import Any, Callable

import numpy as np

from manifests.files import sha256_file
from renderers.exchange import ScanFormatError
from renderers.exchange.gltf import read_gltf_source
from renderers.exchange.maps import height_to_normal_map
from renderers.exchange.mtl import read_obj_source
from renderers.exchange.source import MapSource, MaterialSource, SourceMesh
from renderers.exchange.textures import Texture
from renderers.exchange.vertex_colours import read_vertex_colour_source
from renderers.mesh import seam_continuous_normals, split_seams, surface_and_uv_areas
from renderers.scan import MAX_EXTENT_M, MaterialParams, Scan, write_scan
from renderers.uv_raster import object_to_tangent_space, rasterize_uv

log = logging.getLogger(__name__)

IMPORTER = "datagen scan import (renderers.scan_import)"
MESH_SUFFIXES = (".obj", ".gltf", ".glb", ".ply")
UNITS_PER_METRE = {"m": 1.0, "cm": 100.0, "mm": 1000.0, "in": 1000.0 / 25.4}
HEAD_EXTENT_M = 0.25  # a head (with some neck) is about this large along its longest axis
UNIT_TOLERANCE = 3.2  # the detected unit must bring the size within this factor of HEAD_EXTENT_M
AXES = {"+x": (1.0, 0.0, 0.0), "-x": (-1.0, 0.0, 0.0), "+y": (0.0, 1.0, 0.0), "-y": (0.0, -1.0, 0.0),
        "+z": (0.0, 0.0, 1.0), "-z": (0.0, 0.0, -1.0)}
UDIM_TOLERANCE = 1e-4  # UVs this far outside [0, 1] still count as the first tile (exporters round)
OVERLAP_RASTER_PX = 512  # resolution of the material-overlap and material-id rasters
OVERLAP_FRACTION = 0.002  # materials sharing more than this fraction of the tile overlap
OBJECT_SPACE_MEAN_Z = 0.5  # a tangent-space map is mostly blue: mean z below this looks object-space
GREEN_CORRELATION = 0.2  # |integrability correlation| above this decides the green convention
MIN_GREEN_TEXELS = 256  # layout texels the green test needs (noise of the correlation ~ 1/sqrt(n) = 0.06 here)
DEFAULT_BAKE_PX = 1024

OrientFn = Callable[[Scan, np.ndarray], "np.ndarray | None"]


@dataclass(frozen=True)
class BumpFrame:
    """What turns a bump (height) map into normals: heights are texel value × ``-bm`` in the source's units
    (``metres_per_unit`` each), and one UV unit spans ``metres_per_uv`` on the surface (see
    :func:`metres_per_uv`)."""

    metres_per_unit: float
    metres_per_uv: float


def metres_per_uv(positions_m: np.ndarray, texcoords: np.ndarray, face_v: np.ndarray, face_vt: np.ndarray) -> float:
    """The UV layout's scale: sqrt(the mesh's surface area / the UV area its faces cover), metres per UV unit
    (one texel of an N² map spans this / N). Faces with no area in either space count in both sums as they are."""
    area_3d, area_uv = surface_and_uv_areas(positions_m, texcoords, face_v, face_vt)
    if not (area_uv > 0 and area_3d > 0):
        raise ScanFormatError("the UV layout (or the mesh) has no area; a bump map cannot be converted to normals "
                              "without it: give a tangent-space normal map instead")
    return math.sqrt(area_3d / area_uv)


def is_height_map(tex: Texture) -> bool:
    """A bump (height) map: one or two channels (grey, grey + alpha), or RGB with equal channels everywhere."""
    if tex.channels < 3:
        return True
    d = tex.data
    return bool(np.array_equal(d[..., 0], d[..., 1]) and np.array_equal(d[..., 1], d[..., 2]))


@dataclass(frozen=True)
class ImportOptions:
    """``units`` (m/cm/mm/in) or None = detect; ``up``/``front`` (``+x`` …) or None = find; ``normal_green``
    ``auto``/``opengl``/``directx``; ``normal_space`` ``auto`` (tangent; object-space refused), ``tangent`` or
    ``object`` (converted from the geometry); ``bake_px`` texture size for vertex-colour bakes; ``texture_format`` of
    the written maps; ``scan_id`` (default: the source's file stem)."""

    units: str | None = None
    up: str | None = None
    front: str | None = None
    normal_green: str = "auto"
    normal_space: str = "auto"
    bake_px: int = DEFAULT_BAKE_PX
    texture_format: str = "png"
    scan_id: str | None = None


# --------------------------------------------------------------------------- readers


def _has_texcoords(path: Path) -> bool:
    with open(path, encoding="utf-8", errors="replace") as fh:
        return any(line.startswith("vt ") or line.startswith("vt\t") for line in fh)


def read_source(path: str | Path, bake_px: int = DEFAULT_BAKE_PX) -> SourceMesh:
    """The reader for ``path``'s format (a mesh file, or a folder holding exactly one)."""
    p = Path(path)
    if p.is_dir():
        found = sorted(q for q in p.iterdir() if q.suffix.lower() in MESH_SUFFIXES and q.is_file())
        if len(found) != 1:
            raise ScanFormatError(f"{p}: holds {len(found)} mesh files ({', '.join(q.name for q in found) or 'none'}); "
                                  f"give the mesh file itself ({'/'.join(MESH_SUFFIXES)})")
        p = found[0]
    if not p.is_file():
        raise ScanFormatError(f"{p}: no such file; give an .obj, .gltf, .glb or .ply mesh")
    suffix = p.suffix.lower()
    if suffix == ".obj":
        return read_obj_source(p) if _has_texcoords(p) else read_vertex_colour_source(p, bake_px)
    if suffix in (".gltf", ".glb"):
        return read_gltf_source(p)
    if suffix == ".ply":
        return read_vertex_colour_source(p, bake_px)
    raise ScanFormatError(f"{p}: format {suffix or '(none)'} is not imported; export OBJ + MTL, glTF/GLB or PLY")


# --------------------------------------------------------------------------- UV layout checks


def check_uv_layout(src: SourceMesh) -> None:
    """Refuse UDIM tiles (UVs outside [0, 1]) and materials with different maps whose UV footprints overlap (their
    maps cannot be merged into one map set)."""
    used = src.texcoords[np.unique(src.face_vt)]
    lo, hi = used.min(axis=0), used.max(axis=0)
    if np.any(lo < -UDIM_TOLERANCE) or np.any(hi > 1 + UDIM_TOLERANCE):
        tiles_u = int(math.floor(hi[0] - UDIM_TOLERANCE)) - int(math.floor(lo[0] + UDIM_TOLERANCE)) + 1
        tiles_v = int(math.floor(hi[1] - UDIM_TOLERANCE)) - int(math.floor(lo[1] + UDIM_TOLERANCE)) + 1
        raise ScanFormatError(
            f"{src.path}: UVs span u {lo[0]:.3g}..{hi[0]:.3g}, v {lo[1]:.3g}..{hi[1]:.3g} ({tiles_u}x{tiles_v} "
            "UDIM tiles or repeats); the format holds one 0-1 tile: re-pack the UVs into 0-1 with one texture set")
    n_mat = len(src.materials)
    used_mats = np.unique(src.face_material).tolist()
    signatures = {(tuple(sorted((k, ms.key, ms.channel, ms.scale) for k, ms in src.materials[m].maps.items())),
                   src.materials[m].diffuse_constant, src.materials[m].roughness_constant) for m in used_mats}
    if len(signatures) < 2:  # the same maps everywhere: nothing to merge, overlaps are harmless
        return
    import cv2

    cover = []
    kernel = np.ones((3, 3), np.uint8)
    for m in range(n_mat):
        sel = src.face_material == m
        if not sel.any():
            cover.append(np.zeros((OVERLAP_RASTER_PX,) * 2, bool))
            continue
        c = rasterize_uv(src.texcoords, src.face_vt[sel], OVERLAP_RASTER_PX)[0] >= 0
        cover.append(cv2.erode(c.astype(np.uint8), kernel).astype(bool))  # shared chart borders are no overlap
    for a in range(n_mat):
        for b in range(a + 1, n_mat):
            frac = float(np.mean(cover[a] & cover[b]))
            if frac > OVERLAP_FRACTION:
                raise ScanFormatError(
                    f"{src.path}: materials {src.materials[a].name!r} and {src.materials[b].name!r} overlap on "
                    f"{100 * frac:.1f} % of the UV tile, so their maps cannot be merged into one map set; give "
                    "each material its own UV region (re-pack the UVs) or bake them into one texture")


# --------------------------------------------------------------------------- maps


def _height_normals(tex: Texture, ms: MapSource, bump: BumpFrame) -> tuple[np.ndarray, str]:
    """Tangent-space (OpenGL) normals of a bump map: height (m) = value × ``-bm`` × the unit, on texels
    ``metres_per_uv / N`` apart; and the record line."""
    size = tex.data.shape[0]
    m_per_value = ms.scale * bump.metres_per_unit
    texel_m = bump.metres_per_uv / size
    height = tex.pixels[..., 0] * np.float32(m_per_value)
    normals = height_to_normal_map(height, texel_m)
    tilt = float(np.degrees(np.arccos(np.clip(normals[..., 2].min(), -1.0, 1.0))))
    return normals, (f"{tex.encoding} bump (height) map converted to tangent-space normals (OpenGL): height = value "
                     f"× -bm {ms.scale:g} source units = value × {m_per_value * 1e3:.6g} mm; texel {texel_m * 1e3:.6g} "
                     f"mm (sqrt(surface area / UV area) = {bump.metres_per_uv:.6g} m per UV unit, {size} texels); "
                     f"central differences; steepest tilt {tilt:.3g}°")


def _decode(kind: str, tex: Texture, ms: MapSource, bump: BumpFrame | None = None) -> tuple[np.ndarray, list[str]]:
    """Linear values of one texture for ``kind`` and the conversions done (a bump map for ``normal`` becomes
    normals through ``bump``)."""
    conv = list(ms.notes) + ([tex.note] if tex.note else [])
    if kind == "roughness":
        ch = min(ms.channel if ms.channel is not None else 0, tex.channels - 1)
        conv.append(f"{tex.encoding}, plain values, channel {'RGBA'[ch]}")
        out = tex.pixels[..., ch : ch + 1]
    elif kind == "normal" and is_height_map(tex):
        if bump is None:
            raise ValueError("_decode: a bump (height) map needs the BumpFrame to become normals")
        out, text = _height_normals(tex, ms, bump)
        conv.append(text)
    elif kind == "normal":
        signed = tex.is_float and float(tex.data[..., :3].min()) < 0.0
        conv.append(f"{tex.encoding}, plain values" + (", vectors as stored" if signed else ", decoded as 2·v − 1"))
        out = tex.unit_vectors()
    elif kind == "diffuse" and not tex.is_float:
        out = tex.srgb_decoded_rgb()
        conv.append(f"{tex.encoding}, sRGB-decoded to linear")
    else:
        pix = tex.pixels
        out = np.repeat(pix[..., :1], 3, axis=2) if tex.channels < 3 else pix[..., :3]
        conv.append(f"{tex.encoding}, " + ("linear as stored" if kind == "diffuse" else "plain values"))
    if ms.scale != 1.0 and kind != "normal":
        out = out * np.float32(ms.scale)
        conv.append(f"multiplied by {ms.scale:.6g}")
    return np.ascontiguousarray(out, np.float32), conv


def _material_id_map(src: SourceMesh, size: int) -> np.ndarray:
    """(size, size) int: the material whose faces cover each texel; uncovered texels take the nearest one."""
    import cv2

    n = min(size, OVERLAP_RASTER_PX * 2)
    tri = rasterize_uv(src.texcoords, src.face_vt, n)[0]
    ids = np.where(tri >= 0, src.face_material[np.maximum(tri, 0)], -1)
    if np.any(ids < 0):
        _, labels = cv2.distanceTransformWithLabels((ids < 0).astype(np.uint8), cv2.DIST_L2, 5,
                                                    labelType=cv2.DIST_LABEL_PIXEL)
        covered = ids >= 0
        label_of = np.zeros(int(labels.max()) + 1, np.int64)
        label_of[labels[covered]] = ids[covered]
        ids = label_of[labels]
    if n != size:
        ids = cv2.resize(ids.astype(np.int32), (size, size), interpolation=cv2.INTER_NEAREST)
    return ids


def _constant(kind: str, m: MaterialSource) -> tuple[np.ndarray | None, str]:
    if kind == "diffuse" and m.diffuse_constant is not None:
        return np.array(m.diffuse_constant, np.float32), f"material {m.name!r}: constant {m.diffuse_constant} (linear)"
    if kind == "roughness" and m.roughness_constant is not None:
        return np.array([m.roughness_constant], np.float32), f"material {m.name!r}: constant {m.roughness_constant}"
    return None, ""


def merge_maps(src: SourceMesh, kind: str, bump: BumpFrame | None = None) -> tuple[np.ndarray | None, dict[str, Any]]:
    """The linear map of ``kind`` over all materials (None when no material has one) and its record
    ``{"files": [...], "conversions": [...]}`` (plus ``"from_height": [files]`` for normal maps converted from
    bump maps through ``bump``). Materials with different textures are merged by the UV region their faces cover;
    a material without a map of this kind contributes its constant (or the default)."""
    import cv2

    used_mats = sorted(set(np.unique(src.face_material).tolist()))
    sources = {m: src.materials[m].maps.get(kind) for m in used_mats}
    constants = {m: _constant(kind, src.materials[m]) for m in used_mats}
    if all(s is None for s in sources.values()) and all(c[0] is None for c in constants.values()):
        return None, {}
    record: dict[str, Any] = {"files": [], "conversions": []}
    decoded: dict[str, np.ndarray] = {}
    for ms in sources.values():
        if ms is not None and ms.key not in decoded:
            tex = ms.load()
            decoded[ms.key], conv = _decode(kind, tex, ms, bump)
            if kind == "normal" and is_height_map(tex):
                record.setdefault("from_height", []).append(ms.label)
            record["files"].append(ms.label)
            record["conversions"].extend(f"{ms.label}: {c}" for c in conv)
    keys = {None if s is None else s.key for s in sources.values()}
    if len(keys) == 1 and None not in keys:
        return decoded[next(iter(keys))], record
    size = max([d.shape[0] for d in decoded.values()] or [DEFAULT_BAKE_PX // 2])
    channels = 1 if kind == "roughness" else 3
    default = {"diffuse": 0.5, "specular": 1.0, "roughness": float("nan"), "normal": 0.0}[kind]
    ids = _material_id_map(src, size)
    out = np.empty((size, size, channels), np.float32)
    for m in used_mats:
        sel = ids == m
        ms = sources[m]
        if ms is not None:
            img = decoded[ms.key]
            if img.shape[0] != size:
                img = cv2.resize(img, (size, size), interpolation=cv2.INTER_LINEAR).reshape(size, size, -1)
            out[sel] = img[sel]
        else:
            const, text = constants[m]
            if const is None:
                const = np.array([0.0, 0.0, 1.0] if kind == "normal" else [default] * channels, np.float32)
                text = f"material {src.materials[m].name!r}: no {kind} map, default"
            out[sel] = const[:channels]
            record["conversions"].append(text)
    if len(used_mats) > 1:
        record["conversions"].append(f"{len(used_mats)} materials merged into one {size}x{size} map by UV region")
    return out, record


def normal_green_correlation(normal_map: np.ndarray, stride: int = 1, valid: np.ndarray | None = None) -> float:
    """Integrability test of a tangent-space normal map: for n ∝ (−∂h/∂u, −∂h/∂v, 1) (OpenGL, green = +v) the
    mixed derivatives agree, ∂n_x/∂v = ∂n_y/∂u; with DirectX green (n_y negated) they are opposite. Returns the
    correlation of ∂n_x/∂v with ∂n_y/∂u over the map (image rows run toward −v): > 0 OpenGL, < 0 DirectX,
    near 0 undetermined (a map without relief). ``valid`` (the strided map's shape, bool): the texels the UV
    layout covers; differences touching any other texel are left out (gutters, and the black or grey fill
    outside a material's footprint in a merged map, are no surface and would swamp the relief)."""
    n = np.asarray(normal_map, np.float32)[::stride, ::stride]
    z = np.maximum(n[..., 2], 0.05)
    gx, gy = n[..., 0] / z, n[..., 1] / z  # −∂h/∂u, −∂h/∂v (up to scale)
    dgx_dv = -(gx[2:, 1:-1] - gx[:-2, 1:-1])  # rows increase toward −v
    dgy_du = gy[1:-1, 2:] - gy[1:-1, :-2]
    a, b = dgx_dv.ravel().astype(np.float64), dgy_du.ravel().astype(np.float64)
    if valid is not None:
        v = np.asarray(valid, bool)
        if v.shape != n.shape[:2]:
            raise ValueError(f"normal_green_correlation: valid is {v.shape}, the strided map {n.shape[:2]}")
        keep = (v[1:-1, 1:-1] & v[2:, 1:-1] & v[:-2, 1:-1] & v[1:-1, 2:] & v[1:-1, :-2]).ravel()
        a, b = a[keep], b[keep]
        if a.size < 2:
            return 0.0
    a, b = a - a.mean(), b - b.mean()
    den = math.sqrt(float(np.dot(a, a)) * float(np.dot(b, b)))
    return float(np.dot(a, b) / den) if den > 0 else 0.0


def layout_texels(texcoords: np.ndarray, face_vt: np.ndarray, rows: int, cols: int) -> np.ndarray:
    """(rows, cols) bool: the texels whose centre the UV layout's triangles cover, shrunk by one texel (a texel
    on a chart's edge holds the gutter's bleed as much as the surface)."""
    import cv2

    size = max(rows, cols)
    covered = (rasterize_uv(texcoords, face_vt, size)[0] >= 0).astype(np.uint8)
    if (rows, cols) != (size, size):
        covered = cv2.resize(covered, (cols, rows), interpolation=cv2.INTER_NEAREST)
    return cv2.erode(covered, np.ones((3, 3), np.uint8)).astype(bool)


def normal_map_layout(src: SourceMesh) -> tuple[np.ndarray, np.ndarray]:
    """(texcoords, face_vt) of the faces whose material has a normal (or bump) map file: the green test's texels.
    The other materials' UV regions hold the flat default in a merged map: no relief, and steps at the borders."""
    has_map = np.array(["normal" in m.maps for m in src.materials], bool)
    return src.texcoords, src.face_vt[has_map[src.face_material]]


def check_normal_map(normal_map: np.ndarray, label: str, green: str, space: str = "auto",
                     geometry: tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray] | None = None,
                     layout: tuple[np.ndarray, np.ndarray] | None = None) -> tuple[np.ndarray, list[str]]:
    """Object-space maps (mean z below :data:`OBJECT_SPACE_MEAN_Z`) are refused (``space="auto"``) or converted
    from the geometry (``space="object"``; ``geometry`` = (vertices, faces, uvs, vertex normals) in the map's
    frame); tangent-space maps get their green convention detected (``green="auto"``, on the texels the UV
    ``layout`` = (texcoords, face_vt) covers when given, :func:`normal_map_layout`; over the whole map, with a
    note, when that is under :data:`MIN_GREEN_TEXELS` texels) or applied (flipping green in place). Returns the
    OpenGL tangent-space map and what was done."""
    mean_z = float(normal_map[..., 2].mean())
    if space == "object" or (space == "auto" and mean_z < OBJECT_SPACE_MEAN_Z):
        if space == "auto":
            raise ScanFormatError(
                f"{label}: looks like an object-space normal map (mean z = {mean_z:.2f}; a tangent-space map is "
                "mostly blue, z ≈ 1); re-bake it as a tangent-space (OpenGL) normal map, or pass "
                "--normal-space object to convert it from the geometry")
        if geometry is None:
            raise ValueError("check_normal_map: converting an object-space map needs the geometry")
        converted = object_to_tangent_space(normal_map, *geometry)
        return converted, [f"object space (mean z {mean_z:.2f}) converted to tangent space (OpenGL) from the mesh's "
                           "interpolated normal and tangent frames"]
    notes = []
    if green == "auto":
        stride = max(1, normal_map.shape[0] // 2048)
        valid = None
        if layout is not None:
            valid = layout_texels(*layout, -(-normal_map.shape[0] // stride), -(-normal_map.shape[1] // stride))
            if int(valid.sum()) < MIN_GREEN_TEXELS:
                notes.append(f"the UV layout of the normal-mapped faces covers {int(valid.sum())} texels "
                             f"(< {MIN_GREEN_TEXELS}): green tested over the whole map")
                valid = None
        corr = normal_green_correlation(normal_map, stride=stride, valid=valid)
        if corr < -GREEN_CORRELATION:
            green = "directx"
            notes.append(f"DirectX green detected (integrability correlation {corr:.2f}): green flipped to OpenGL")
        elif corr > GREEN_CORRELATION:
            green = "opengl"
            notes.append(f"OpenGL green (integrability correlation {corr:.2f})")
        else:
            green = "opengl"
            notes.append(f"green convention undetermined (correlation {corr:.2f}): kept as OpenGL")
    else:
        notes.append(f"green convention {green} (given)" + (": green flipped to OpenGL" if green == "directx" else ""))
    if green == "directx":
        normal_map[..., 1] *= -1.0  # in place: the caller's decoded map
    return normal_map, notes


# --------------------------------------------------------------------------- units and axes


def detect_units(positions: np.ndarray, where: str = "mesh") -> tuple[str, float]:
    """(unit, extent) from the bounding box's largest side: the unit among m / cm / mm that brings it nearest (in
    ratio) to a head's :data:`HEAD_EXTENT_M`; refused when even that one is off by more than
    :data:`UNIT_TOLERANCE`."""
    extent = float(np.max(np.ptp(positions, axis=0)))
    if not extent > 0:
        raise ScanFormatError(f"{where}: all vertices coincide; the mesh is empty")
    best = min(("m", "cm", "mm"), key=lambda u: abs(math.log(extent / UNITS_PER_METRE[u] / HEAD_EXTENT_M)))
    size_m = extent / UNITS_PER_METRE[best]
    if not HEAD_EXTENT_M / UNIT_TOLERANCE <= size_m <= HEAD_EXTENT_M * UNIT_TOLERANCE:
        raise ScanFormatError(
            f"{where}: bounding box is {extent:.4g} units, not a head in m, cm or mm; give the unit with --units")
    return best, extent


def axes_rotation(up: str, front: str) -> np.ndarray:
    """3x3 rotation taking the source's ``up`` axis to +Y and its ``front`` (where the face looks) to +Z."""
    u, f = np.array(AXES[up]), np.array(AXES[front])
    if abs(float(np.dot(u, f))) > 0.5:
        raise ScanFormatError(f"--up {up} --front {front}: the axes must be perpendicular; pick two different axes")
    return np.stack([np.cross(u, f), u, f])


def guess_orientation(positions: np.ndarray) -> tuple[np.ndarray, str, str, str]:
    """Geometric guess of (rotation, up, front, rule): up = the bounding box's longest axis, positive end; front =
    the longer of the other two (a head is deeper than wide), toward its sharper end (the nose: fewer vertices
    within 3 % of the extent from the extreme than the back of the head)."""
    p = np.asarray(positions, np.float64)
    ext = np.ptp(p, axis=0)
    order = np.argsort(-ext, kind="stable")
    up_axis, front_axis = int(order[0]), int(order[1])
    c = p[:, front_axis]
    band = 0.03 * ext[front_axis]
    n_plus = int(np.sum(c >= c.max() - band))
    n_minus = int(np.sum(c <= c.min() + band))
    up = "+" + "xyz"[up_axis]
    front = ("+" if n_plus <= n_minus else "-") + "xyz"[front_axis]
    rule = (f"geometric guess: up = longest axis ({up}), front = sharper end of the next longest ({front}; "
            f"{min(n_plus, n_minus)} vs {max(n_plus, n_minus)} vertices near the ends)")
    return axes_rotation(up, front), up, front, rule


# --------------------------------------------------------------------------- the pipeline


def _rel(path: Path, base: Path) -> str:
    return Path(os.path.relpath(path.resolve(), base.resolve())).as_posix()


def _axis_name(row: np.ndarray) -> str:
    """The source axis (``+x`` …) that a row of an axis-aligned rotation (source → world) picks; ``?`` if none."""
    for name, axis in AXES.items():
        if np.allclose(row, axis, atol=1e-6):
            return name
    return "?"


def build_scan(src: SourceMesh, options: ImportOptions, orient: OrientFn | None = None) -> Scan:
    """A :class:`Scan` in the toolkit's frame from ``src``, with the import record as ``source``."""
    check_uv_layout(src)
    base = src.path.parent
    # units
    if options.units is not None:
        unit = options.units
        extent = float(np.max(np.ptp(src.positions, axis=0)))
        units_record = {"unit": unit, "how": "given (--units)", "extent_units": extent}
    else:
        unit, extent = detect_units(src.positions, str(src.path))
        units_record = {"unit": unit, "how": f"detected: bounding box {extent:.4g} units is a head in {unit}",
                        "extent_units": extent}
    scale = 1.0 / UNITS_PER_METRE[unit]
    units_record["scale_to_m"] = scale
    if units_record["extent_units"] * scale > MAX_EXTENT_M:
        raise ScanFormatError(f"{src.path}: in {unit} the mesh is {units_record['extent_units'] * scale:.4g} m "
                              f"large, beyond the format's {MAX_EXTENT_M:g} m; give the right --units")
    # axes (units and axes first: they are cheap and may refuse the scan before its maps are decoded)
    if options.up is not None or options.front is not None:
        if options.up is None or options.front is None:
            raise ScanFormatError("--up/--front: give both (e.g. --up +z --front -y) or neither; the face finder "
                                  "or the geometric guess decides otherwise")
        rot = axes_rotation(options.up, options.front)
        orient_record = {"method": "given (--up/--front)", "up": options.up, "front": options.front}
    elif src.file_axes is not None:
        rot = axes_rotation(*src.file_axes)
        orient_record = {"method": f"the format's axes ({src.format}: up {src.file_axes[0]}, front "
                                   f"{src.file_axes[1]})", "up": src.file_axes[0], "front": src.file_axes[1]}
    else:
        rot, up, front, rule = guess_orientation(src.positions)
        orient_record = {"method": rule, "up": up, "front": front}
    maps_record: dict[str, Any] = {}
    merged: dict[str, np.ndarray] = {}
    bump = None
    if any("normal" in m.maps for m in src.materials) and len(src.face_vt):
        bump = BumpFrame(scale, metres_per_uv(src.positions * scale, src.texcoords, src.face_v, src.face_vt))
    for kind in ("diffuse", "specular", "roughness", "normal"):
        if kind in src.baked:
            merged[kind] = src.baked[kind]
            maps_record[kind] = {"files": [src.path.name], "conversions": ["baked from vertex colours (linear)"]}
            continue
        img, rec = merge_maps(src, kind, bump)
        if img is not None:
            merged[kind], maps_record[kind] = img, rec
    material = MaterialParams()
    from_height = set(maps_record.get("normal", {}).pop("from_height", []))
    normal_strengths = {ms.scale for m in src.materials for k, ms in m.maps.items()
                        if k == "normal" and ms.label not in from_height}  # a bump map's -bm is in its heights
    if "normal" in merged and from_height == set(maps_record["normal"]["files"]):
        maps_record["normal"]["conversions"].append(
            "tangent space, OpenGL green by construction (no object-space or green test on converted heights)")
    elif "normal" in merged:
        label = ", ".join(maps_record["normal"]["files"]) or src.path.name
        geometry = None
        if options.normal_space == "object":
            sv, suv, sf, sids = split_seams(src.positions, src.texcoords, src.face_v, src.face_vt)
            geometry = (sv, sf, suv, seam_continuous_normals(sv, sf, sids))
        merged["normal"], notes = check_normal_map(merged["normal"], label, options.normal_green,
                                                   options.normal_space, geometry, normal_map_layout(src))
        maps_record["normal"]["conversions"].extend(notes)
        if len(normal_strengths) > 1:
            maps_record["normal"]["conversions"].append(
                f"-bm differs between materials ({sorted(normal_strengths)}): ignored, normal_strength 1")
        elif len(normal_strengths) == 1 and next(iter(normal_strengths)) != 1.0:
            material = replace(material, normal_strength=float(next(iter(normal_strengths))))
            maps_record["normal"]["conversions"].append(f"-bm {material.normal_strength:g} → material.normal_strength")
    if "roughness" in merged:
        import cv2

        rough = merged.pop("roughness")[..., 0]
        tri = rasterize_uv(src.texcoords, src.face_vt, min(rough.shape[0], 512))[0] >= 0
        small = cv2.resize(rough, tri.shape[::-1], interpolation=cv2.INTER_AREA) if rough.shape[0] != tri.shape[0] else rough
        vals = small[tri & np.isfinite(small)]
        r = float(np.clip(np.mean(vals) if vals.size else 0.35, 1e-3, 1.0))
        material = replace(material, specular_roughness=r)
        maps_record["roughness"]["conversions"].append(
            f"mean over the UV layout {r:.4g} → material.specular_roughness (the format holds one roughness)")
    positions_m = (src.positions * scale) @ rot.T

    vertices, uvs, faces, ids = split_seams(positions_m, src.texcoords, src.face_v, src.face_vt)
    size = max([m.shape[0] for m in merged.values()] or [16])
    diffuse = merged.get("diffuse")
    if diffuse is None:
        diffuse = np.full((size, size, 3), 0.5, np.float32)
        maps_record["diffuse"] = {"files": [], "conversions": ["no diffuse map: constant linear grey 0.5"]}
    specular = merged.get("specular")
    if specular is None:
        specular = np.ones((diffuse.shape[0],) * 2 + (3,), np.float32)
    normal = merged.get("normal")
    if normal is None:
        normal = np.zeros((diffuse.shape[0],) * 2 + (3,), np.float32)
        normal[..., 2] = 1.0
    notes = list(src.notes)
    record: dict[str, Any] = {
        "importer": IMPORTER,
        "format": src.format,
        "files": [{"path": _rel(f, base), "sha256": sha256_file(f)} for f in src.files],
        "units": units_record,
        "orientation": orient_record,
        "maps": maps_record,
        "notes": notes,
    }

    def make(v: np.ndarray, n_rec: dict[str, Any]) -> Scan:
        return Scan(
            scan_id=options.scan_id or src.path.stem, root=Path("."), vertices_m=v, faces=faces, uvs=uvs,
            vertex_normals=seam_continuous_normals(v, faces, ids), diffuse_albedo=diffuse, specular_albedo=specular,
            normal_map=normal, skin_mask=np.ones((16, 16), np.float32), material=material, source=n_rec,
            source_vertex_ids=ids)

    final_rot = rot
    if orient is not None and options.up is None:  # the axes were not given: the finder may correct them
        correction = orient(make(vertices, record), rot)
        if correction is not None:
            corr = np.asarray(correction, np.float64)
            if corr.shape != (3, 3) or not np.allclose(corr @ corr.T, np.eye(3), atol=1e-6):
                raise ValueError("orient() must return a 3x3 rotation or None")
            final_rot = corr @ rot
            vertices = vertices @ corr.T
            orient_record.update(method=f"face finder (on top of: {orient_record['method']})",
                                 up=_axis_name(final_rot[1]), front=_axis_name(final_rot[2]))
    matrix = np.eye(4)
    matrix[:3, :3] = scale * final_rot
    record["transform"] = {"matrix": [[float(x) + 0.0 for x in row] for row in matrix],
                           "maps": "world = matrix @ [x, y, z, 1] of the source vertices (no translation)"}
    notes.append("no skin mask in the source: none written (every texel counts as skin)")
    return make(vertices, record)


def import_scan(source: str | Path, out_dir: str | Path, options: ImportOptions | None = None,
                orient: OrientFn | None = None, finish: Callable[[Path], None] | None = None) -> Path:
    """Import one scan into ``out_dir/<scan id>`` (written in a staging folder, then renamed into place; an existing
    folder of that name is replaced). Returns the folder.

    ``finish(stage)`` runs on the complete staged folder before it is published (e.g. landmarks written into its
    scan.json); when it raises, nothing is published and an existing folder is kept."""
    opts = options or ImportOptions()
    src = read_source(source, bake_px=opts.bake_px)
    scan = build_scan(src, opts, orient)
    out = Path(out_dir)
    final = out / scan.scan_id
    stage = out / f".staging-{scan.scan_id}.{os.getpid()}"
    if stage.exists():
        shutil.rmtree(stage)
    try:
        write_scan(scan, stage, texture_format=opts.texture_format)
        (stage / "skin_mask.png").unlink()  # none in the source: the loader's default (all skin) says the same
        if finish is not None:
            finish(stage)
        if final.exists():
            old = out / f".old-{scan.scan_id}.{os.getpid()}"
            final.rename(old)
            stage.rename(final)
            shutil.rmtree(old)
        else:
            stage.rename(final)
    finally:
        if stage.exists():
            shutil.rmtree(stage, ignore_errors=True)
    log.info("%s → %s", src.path, final)
    return final


# --------------------------------------------------------------------------- reporting (datagen scan check)


def source_summary(source: str | dict[str, Any]) -> list[str]:
    """Lines for ``datagen scan check``: units and transform applied, maps found and their colour handling, and
    the import record's notes (what was converted or assumed; the head pose the landmark step estimated)."""
    if not isinstance(source, dict):
        return [f"source: {source}"]
    units = source.get("units", {})
    orient = source.get("orientation", {})
    m = source.get("transform", {}).get("matrix")
    lines = [f"imported from {source.get('format', '?')}: units {units.get('unit', '?')} ({units.get('how', '?')}), "
             f"scale to m {units.get('scale_to_m', '?')}; up {orient.get('up', '?')} front {orient.get('front', '?')} "
             f"({orient.get('method', '?')})"]
    if m is not None:
        lines.append("transform (world = M·[p, 1]): " + " | ".join(" ".join(f"{x:.6g}" for x in row[:3]) for row in m[:3]))
    for kind, rec in sorted(source.get("maps", {}).items()):
        lines.append(f"map {kind}: {'; '.join(rec.get('conversions', [])) or 'as stored'}")
    lines.append(f"files: {len(source.get('files', []))} with sha256")
    lines.extend(f"note: {n}" for n in source.get("notes", []))
    return lines


def mask_coverage(scan: Scan, size: int = 256, mask: np.ndarray | None = None) -> float:
    """Fraction of the texels the UV layout covers (at ``size``²) that the skin mask (or ``mask``, a UV-space
    mask of any size) marks (≥ 0.5)."""
    import cv2

    covered = rasterize_uv(scan.uvs, scan.faces, size)[0] >= 0
    mask = np.asarray(scan.skin_mask if mask is None else mask, np.float32)
    if mask.shape[0] != size:
        mask = cv2.resize(mask, (size, size), interpolation=cv2.INTER_AREA)
    return float(np.mean(mask[covered] >= 0.5)) if covered.any() else 0.0
