"""Scan format: one folder per scan, loaded into a seam-split triangle mesh plus UV-space maps.

Format (full text: docs/scan_format.md; frame: docs/conventions.md):

- ``mesh.obj``: triangles (polygons are fan-triangulated) with ``vt`` UVs, metres, +Y up, face toward +Z.
- ``diffuse_albedo.png`` (sRGB-encoded) or ``diffuse_albedo.exr`` (linear).
- ``specular_albedo.{png,exr}``: non-colour, plain values (PNG value = map value).
- ``normal.{png,exr}``: tangent-space, OpenGL (green = +v = texture up); PNG value = 0.5·n + 0.5.
- ``skin_mask.png`` (optional): UV space, 1 = skin.
- ``scan.json``: ``id``, ``licence``, ``source``, optional ``landmarks68`` (68 0-based indices into the OBJ
  ``v`` list, iBUG order) and ``material`` (:class:`MaterialParams` fields). Unknown keys are rejected.

UV convention: OBJ ``v = 0`` is the bottom row of the texture image: texel row = (1 − v)·H, column = u·W.

The paper's public layout (``final_hack_aligned.obj`` stored rotated 180° about x, ``diff_sr_4x.png``,
``spec_sr_4x.png``, ``normal_sr_4x.png``, ``skin_mask_vis.png``) is detected and adapted automatically.
"""

from __future__ import annotations

import dataclasses
import json
import logging
import math
import re
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from manifests import atomic_write
from manifests.imageio import ImageReadError, read_exr, read_png, srgb_decode, write_exr, write_png

log = logging.getLogger(__name__)

MESH_NAME = "mesh.obj"
JSON_NAME = "scan.json"
DIFFUSE_STEM = "diffuse_albedo"
SPECULAR_STEM = "specular_albedo"
NORMAL_STEM = "normal"
MASK_NAME = "skin_mask.png"

PAPER_MESH = "final_hack_aligned.obj"
PAPER_DIFFUSE = "diff_sr_4x.png"
PAPER_SPECULAR = "spec_sr_4x.png"
PAPER_NORMAL = "normal_sr_4x.png"
PAPER_MASK = "skin_mask_vis.png"
PAPER_MM_THRESHOLD = 10.0  # paper layout: a bounding box larger than this (in file units) means millimetres

MAX_EXTENT_M = 10.0  # toolkit layout: a mesh larger than this is not in metres
DEFAULT_DIFFUSE_LINEAR = 0.5  # constant linear grey when no diffuse map exists
DEFAULT_SPECULAR = 1.0  # specular scale 1.0 everywhere: the lobe's F0 is material.specular_f0
DEFAULT_MAP_SIZE_PX = 16  # size of constant default maps when no map at all gives a size
NUM_LANDMARKS = 68
JSON_KEYS = frozenset({"id", "licence", "source", "landmarks68", "material"})


@dataclass(frozen=True)
class MaterialParams:
    """Shared material model parameters (both backends implement exactly these)."""

    specular_roughness: float = 0.35  # GGX roughness r (alpha = r**2)
    specular_f0: float = 0.028  # skin F0 at normal incidence
    normal_strength: float = 1.0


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
    - ``landmarks68_m`` (68, 3) float64 positions of the iBUG landmarks, or None
    - ``landmarks68_vertex_ids`` (68,) int64 indices into the OBJ's ``v`` list as stored in scan.json, or None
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
    source: str = "unknown"
    source_vertex_ids: np.ndarray | None = None


class ScanFormatError(ValueError):
    """A malformed scan folder; the message names the file and what is wrong."""


# --------------------------------------------------------------------------- pure geometry


@dataclass(frozen=True)
class ObjMesh:
    """Raw OBJ content after fan triangulation (no seam split yet).

    ``positions`` (N, 3) float64; ``texcoords`` (T, 2) float64; ``face_v`` / ``face_vt`` (F, 3) int64,
    0-based indices into positions / texcoords.
    """

    positions: np.ndarray
    texcoords: np.ndarray
    face_v: np.ndarray
    face_vt: np.ndarray


def split_seams(
    positions: np.ndarray, texcoords: np.ndarray, face_v: np.ndarray, face_vt: np.ndarray
) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """One vertex per distinct (v, vt) corner pair: returns (vertices, uvs, faces, source_vertex_ids).

    Output vertices are ordered by (v, vt), so the split is deterministic. Unreferenced ``v`` entries drop out.
    """
    n_t = max(int(texcoords.shape[0]), 1)
    keys = face_v.astype(np.int64).ravel() * n_t + face_vt.astype(np.int64).ravel()
    unique, inverse = np.unique(keys, return_inverse=True)
    src = unique // n_t
    vertices = positions[src]
    uvs = texcoords[unique % n_t]
    faces = inverse.reshape(-1, 3).astype(np.int64)
    return vertices, uvs, faces, src.astype(np.int64)


def area_weighted_normals(positions: np.ndarray, faces: np.ndarray) -> np.ndarray:
    """Unit vertex normals (N, 3) from face normals weighted by face area (counter-clockwise = outward).

    A vertex whose neighbouring faces all have zero area gets the direction from the mesh centroid.
    """
    p = np.asarray(positions, dtype=np.float64)
    f = np.asarray(faces, dtype=np.int64)
    cross = np.cross(p[f[:, 1]] - p[f[:, 0]], p[f[:, 2]] - p[f[:, 0]])  # |cross| = 2·area
    acc = np.zeros_like(p)
    for k in range(3):
        for c in range(3):
            acc[:, c] += np.bincount(f[:, k], weights=cross[:, c], minlength=p.shape[0])
    length = np.linalg.norm(acc, axis=1)
    bad = length < 1e-300
    if np.any(bad):
        fallback = p[bad] - p.mean(axis=0)
        fallback /= np.maximum(np.linalg.norm(fallback, axis=1, keepdims=True), 1e-300)
        acc[bad] = fallback
        length[bad] = np.linalg.norm(fallback, axis=1)
        length[length < 1e-300] = 1.0
    return acc / length[:, None]


def seam_continuous_normals(vertices: np.ndarray, faces: np.ndarray, source_ids: np.ndarray | None) -> np.ndarray:
    """Area-weighted normals accumulated over seam duplicates (same source id), so they are continuous."""
    if source_ids is None:
        return area_weighted_normals(vertices, faces)
    n_src = int(source_ids.max()) + 1 if source_ids.size else 0
    merged = np.zeros((n_src, 3))
    merged[source_ids] = vertices
    return area_weighted_normals(merged, source_ids[faces])[source_ids]


def vertex_tangents(vertices: np.ndarray, faces: np.ndarray, uvs: np.ndarray, normals: np.ndarray) -> np.ndarray:
    """Per-vertex unit tangents (V, 3) along +u, Gram-Schmidt against the normal (Lengyel's method).

    The bitangent along +v (OpenGL green-up) is ``cross(normal, tangent)`` for a non-mirrored UV layout.
    """
    p = np.asarray(vertices, np.float64)
    t = np.asarray(uvs, np.float64)
    f = np.asarray(faces, np.int64)
    e1, e2 = p[f[:, 1]] - p[f[:, 0]], p[f[:, 2]] - p[f[:, 0]]
    d1, d2 = t[f[:, 1]] - t[f[:, 0]], t[f[:, 2]] - t[f[:, 0]]
    det = d1[:, 0] * d2[:, 1] - d2[:, 0] * d1[:, 1]
    r = np.where(np.abs(det) > 1e-20, 1.0 / np.where(det == 0, 1.0, det), 0.0)
    tan_f = (e1 * d2[:, 1:2] - e2 * d1[:, 1:2]) * r[:, None]
    acc = np.zeros_like(p)
    for k in range(3):
        for c in range(3):
            acc[:, c] += np.bincount(f[:, k], weights=tan_f[:, c], minlength=p.shape[0])
    n = np.asarray(normals, np.float64)
    acc -= n * np.sum(acc * n, axis=1, keepdims=True)
    length = np.linalg.norm(acc, axis=1)
    bad = length < 1e-12
    if np.any(bad):  # any direction orthogonal to n
        helper = np.where(np.abs(n[bad, 0:1]) < 0.9, [[1.0, 0.0, 0.0]], [[0.0, 1.0, 0.0]])
        alt = np.cross(n[bad], helper)
        acc[bad] = alt
        length[bad] = np.linalg.norm(alt, axis=1)
    return acc / length[:, None]


def uv_to_pixel(uvs: np.ndarray, height: int, width: int) -> np.ndarray:
    """UVs (..., 2) → continuous pixel coordinates (..., 2) as (x = column, y = row), pixel centres at +0.5.

    OBJ/OpenGL convention: v = 0 is the bottom edge of the image, so row = (1 − v)·H.
    """
    uv = np.asarray(uvs, dtype=np.float64)
    return np.stack([uv[..., 0] * width, (1.0 - uv[..., 1]) * height], axis=-1)


def sample_texture(image: np.ndarray, uvs: np.ndarray, *, wrap: bool = True) -> np.ndarray:
    """Bilinear lookup of ``image`` (H, W[, C]) at ``uvs`` (N, 2) with the OBJ convention; (N[, C]) float32.

    ``wrap`` repeats the texture like both renderers' default; otherwise coordinates clamp to the edge.
    """
    img = np.asarray(image, dtype=np.float32)
    h, w = img.shape[:2]
    xy = uv_to_pixel(uvs, h, w) - 0.5
    x0 = np.floor(xy[:, 0]).astype(np.int64)
    y0 = np.floor(xy[:, 1]).astype(np.int64)
    fx = (xy[:, 0] - x0).astype(np.float32)
    fy = (xy[:, 1] - y0).astype(np.float32)

    def idx(i: np.ndarray, n: int) -> np.ndarray:
        return np.mod(i, n) if wrap else np.clip(i, 0, n - 1)

    xa, xb, ya, yb = idx(x0, w), idx(x0 + 1, w), idx(y0, h), idx(y0 + 1, h)
    if img.ndim == 3:
        fx, fy = fx[:, None], fy[:, None]
    top = img[ya, xa] * (1 - fx) + img[ya, xb] * fx
    bottom = img[yb, xa] * (1 - fx) + img[yb, xb] * fx
    return (top * (1 - fy) + bottom * fy).astype(np.float32)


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


def rotate_x_180(points: np.ndarray) -> np.ndarray:
    """(x, y, z) → (x, −y, −z): the paper layout's storage rotation (its own inverse)."""
    p = np.array(points, dtype=np.float64, copy=True)
    p[..., 1:] *= -1.0
    return p


# --------------------------------------------------------------------------- OBJ reading / writing


_TWO_SLASHES = re.compile(r"/[^\s/]*/")  # a corner with (at least) two slashes
_THREE_SLASHES = re.compile(r"/[^\s/]*/[^\s/]*/")


def _corner_error(p: Path, lineno: int, corner: str) -> ScanFormatError:
    return ScanFormatError(
        f"{p}:{lineno}: face corner {corner!r} has no texture coordinate; the mesh needs UVs "
        "(export with UVs, or unwrap it, e.g. with xatlas)"
    )


def _parse_faces(p: Path, faces: list[tuple[str, int, int, int]]) -> tuple[np.ndarray, np.ndarray, int]:
    """Face records → fan-triangulated (face_v, face_vt) (F, 3) int64, 0-based (invalid indices < 0).

    Fast path: every corner is ``v/vt`` or every corner is ``v/vt/vn`` (parsed with numpy); otherwise (mixed
    forms, or an error to locate) corner by corner.
    """
    if not faces:
        return np.zeros((0, 3), np.int64), np.zeros((0, 3), np.int64), 0
    n_corner = np.fromiter((len(f[0].split()) for f in faces), dtype=np.int64, count=len(faces))
    short = np.flatnonzero(n_corner < 3)
    if short.size:
        f = faces[int(short[0])]
        raise ScanFormatError(
            f"{p}:{f[1]}: face with {int(n_corner[short[0]])} corner(s) cannot be triangulated; "
            "remove it or give it at least 3 vertices"
        )
    joined = " ".join(f[0] for f in faces)
    total = int(n_corner.sum())
    n_slash = joined.count("/")
    k = n_slash // total if n_slash % total == 0 else 0
    parsed = None
    if k in (1, 2) and "//" not in joined:
        try:
            nums = np.array(joined.replace("/", " ").split(), dtype=np.int64)
        except ValueError:
            nums = None
        if nums is not None and nums.size == total * (k + 1):
            parsed = nums.reshape(total, k + 1)[:, :2]
            # every corner must have exactly k slashes: the totals match, so it suffices that none has k + 1
            if (_TWO_SLASHES if k == 1 else _THREE_SLASHES).search(joined):
                parsed = None
    if parsed is None:  # slow path: corner by corner, with precise errors
        rows: list[tuple[int, int]] = []
        for rest, lineno, _, _ in faces:
            for c in rest.split():
                parts = c.split("/")
                if len(parts) < 2 or not parts[1]:
                    raise _corner_error(p, lineno, c)
                try:
                    rows.append((int(parts[0]), int(parts[1])))
                except ValueError as exc:
                    raise ScanFormatError(f"{p}:{lineno}: bad face index {c!r}") from exc
        parsed = np.array(rows, dtype=np.int64)
    line_of_corner = np.repeat(np.arange(len(faces)), n_corner)
    seen = np.array([(f[2], f[3]) for f in faces], dtype=np.int64)[line_of_corner]
    invalid = -(10**12)
    idx = np.where(parsed > 0, parsed - 1, np.where(parsed < 0, seen + parsed, invalid))  # OBJ: 1-based, -1 = last
    # fan triangulation: polygon with corners c0..c(n-1) → (c0, ck, ck+1), k = 1..n-2
    start = np.concatenate([[0], np.cumsum(n_corner)[:-1]])
    n_tri = n_corner - 2
    tri_line = np.repeat(np.arange(len(faces)), n_tri)
    k_in = np.arange(int(n_tri.sum())) - np.repeat(np.concatenate([[0], np.cumsum(n_tri)[:-1]]), n_tri) + 1
    c0 = start[tri_line]
    corners = np.stack([c0, c0 + k_in, c0 + k_in + 1], axis=1)
    return idx[corners, 0], idx[corners, 1], len(faces)


def _read_obj_fast(p: Path, lines: list[str]) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray, int] | None:
    """Vectorised reading of the common case (plain ``v x y z``, ``vt u v``, positive face indices); None when
    the file needs the line-by-line reader (which also locates errors by line number)."""
    v = [ln[2:] for ln in lines if ln[:2] == "v "]
    vt = [ln[3:] for ln in lines if ln[:3] == "vt "]
    f = [ln[2:] for ln in lines if ln[:2] == "f "]
    if any(ln[:1] == " " for ln in lines):
        return None
    try:
        positions = np.array(" ".join(v).split(), dtype=np.float64)
        texcoords = np.array(" ".join(vt).split(), dtype=np.float64)
    except ValueError:
        return None
    if positions.size != 3 * len(v) or texcoords.size != 2 * len(vt) or any("-" in r for r in f):
        return None
    try:
        fv, fvt, n_poly = _parse_faces(p, [(r, 0, 0, 0) for r in f])
    except ScanFormatError:
        return None
    return positions.reshape(-1, 3), texcoords.reshape(-1, 2), fv, fvt, n_poly


def _read_obj_slow(p: Path, lines: list[str]) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray, int]:
    """Line-by-line reader: extra columns (vertex colours, vt w), relative indices, precise error lines."""
    pos: list[list[str]] = []
    tex: list[list[str]] = []
    faces: list[tuple[str, int, int, int]] = []  # (corners, line number, #v and #vt seen before the line)
    for lineno, raw in enumerate(lines, start=1):
        fields = raw.split(None, 1)
        if not fields or fields[0][0] == "#":
            continue
        tag, rest = fields[0], fields[1] if len(fields) > 1 else ""
        if tag == "v":
            vals = rest.split()
            if len(vals) < 3:
                raise ScanFormatError(f"{p}:{lineno}: vertex needs 3 coordinates, got {raw!r}")
            pos.append(vals[:3])
        elif tag == "vt":
            vals = rest.split()
            if len(vals) < 2:
                raise ScanFormatError(f"{p}:{lineno}: texture coordinate needs u and v, got {raw!r}")
            tex.append(vals[:2])
        elif tag == "f":
            faces.append((rest, lineno, len(pos), len(tex)))
    fv, fvt, n_poly = _parse_faces(p, faces)
    try:
        positions = np.array(pos, dtype=np.float64).reshape(-1, 3)
        texcoords = np.array(tex, dtype=np.float64).reshape(-1, 2)
    except ValueError as exc:
        raise ScanFormatError(f"{p}: a 'v' or 'vt' line holds a non-number ({exc})") from exc
    return positions, texcoords, fv, fvt, n_poly


def read_obj(path: str | Path) -> ObjMesh:
    """Parse a Wavefront OBJ (``v``, ``vt``, ``f`` with ``v/vt`` or ``v/vt/vn``; other records ignored).

    Polygons are fan-triangulated; negative (relative) indices are supported. Every face corner must carry a
    texture coordinate. Raises :class:`ScanFormatError` naming the file, the line and the fix.
    """
    p = Path(path)
    try:
        text = p.read_text(encoding="utf-8", errors="replace")
    except OSError as exc:
        raise ScanFormatError(f"{p}: cannot read the mesh ({exc})") from exc
    lines = text.replace("\\\n", " ").replace("\t", " ").splitlines()
    fast = _read_obj_fast(p, lines)
    if fast is not None:
        positions, texcoords, fv, fvt, n_poly = fast
    else:
        positions, texcoords, fv, fvt, n_poly = _read_obj_slow(p, lines)
    if not positions.size:
        raise ScanFormatError(f"{p}: no vertices ('v' lines); is this an OBJ mesh?")
    if not fv.size:
        raise ScanFormatError(f"{p}: no faces ('f' lines); export the mesh with its triangles")
    if not texcoords.size:
        raise ScanFormatError(f"{p}: no texture coordinates ('vt' lines); the mesh needs UVs (e.g. unwrap with xatlas)")
    if not np.all(np.isfinite(positions)):
        bad = int(np.flatnonzero(~np.all(np.isfinite(positions), axis=1))[0])
        raise ScanFormatError(f"{p}: vertex {bad} (0-based) is NaN or infinite; repair or re-export the mesh")
    if not np.all(np.isfinite(texcoords)):
        raise ScanFormatError(f"{p}: a texture coordinate is NaN or infinite; re-export the UVs")
    face_v, face_vt = fv, fvt
    if face_v.min() < 0 or face_v.max() >= positions.shape[0]:
        raise ScanFormatError(
            f"{p}: a face refers to a vertex index outside 1..{positions.shape[0]}; is the file truncated?"
        )
    if face_vt.min() < 0 or face_vt.max() >= texcoords.shape[0]:
        raise ScanFormatError(f"{p}: a face refers to a texture coordinate outside 1..{texcoords.shape[0]}")
    if face_v.shape[0] != n_poly:
        log.info("%s: fan-triangulated %d polygons into %d triangles", p, n_poly, face_v.shape[0])
    return ObjMesh(positions=positions, texcoords=texcoords, face_v=face_v, face_vt=face_vt)


def _format_rows(row: str, arr: np.ndarray) -> str:
    """``row`` is a %-template for one row of ``arr`` (N, K), ending in a newline."""
    if arr.size == 0:
        return ""
    return (row * arr.shape[0]) % tuple(arr.ravel().tolist())


def write_obj(path: str | Path, positions: np.ndarray, texcoords: np.ndarray, face_v: np.ndarray,
              face_vt: np.ndarray, header: str = "") -> str:
    """Write a triangle OBJ with ``v`` and ``vt`` (9 significant digits); returns the sha256."""
    parts = [f"# {line}\n" for line in header.splitlines()]
    parts.append(_format_rows("v %.9g %.9g %.9g\n", np.asarray(positions, np.float64)))
    parts.append(_format_rows("vt %.9g %.9g\n", np.asarray(texcoords, np.float64)))
    corners = np.stack([np.asarray(face_v) + 1, np.asarray(face_vt) + 1], axis=-1).reshape(-1, 6)
    parts.append(_format_rows("f %d/%d %d/%d %d/%d\n", corners.astype(np.int64)))
    return atomic_write(path, "".join(parts))


# --------------------------------------------------------------------------- maps


def _find_map(folder: Path, stem: str) -> Path | None:
    found = [folder / f"{stem}{ext}" for ext in (".png", ".exr") if (folder / f"{stem}{ext}").is_file()]
    if len(found) > 1:
        raise ScanFormatError(f"{found[0]} and {found[1]}: both exist; keep exactly one of them")
    return found[0] if found else None


def _read_raw(path: Path) -> np.ndarray:
    try:
        img = read_exr(path) if path.suffix.lower() == ".exr" else read_png(path)
    except ImageReadError as exc:
        raise ScanFormatError(f"{exc}; re-export it as 8/16-bit PNG or float OpenEXR") from exc
    if img.ndim not in (2, 3) or img.shape[0] == 0:
        raise ScanFormatError(f"{path}: unexpected image shape {img.shape}")
    if img.shape[0] != img.shape[1]:
        raise ScanFormatError(
            f"{path}: texture is {img.shape[1]}x{img.shape[0]} px; UV maps must be square (resample it to NxN)"
        )
    if not np.all(np.isfinite(img)):
        raise ScanFormatError(f"{path}: texture holds NaN or infinite values; re-export it")
    return img


def _as_rgb(img: np.ndarray) -> np.ndarray:
    return np.repeat(img[..., None], 3, axis=2) if img.ndim == 2 else img[..., :3]


def _load_diffuse(path: Path | None, size: int) -> np.ndarray:
    if path is None:
        log.warning("no diffuse albedo map: using constant linear grey %.2f", DEFAULT_DIFFUSE_LINEAR)
        return np.full((size, size, 3), DEFAULT_DIFFUSE_LINEAR, np.float32)
    img = _as_rgb(_read_raw(path))
    if path.suffix.lower() == ".png":
        img = srgb_decode(img)
    elif np.any(img < 0):
        raise ScanFormatError(f"{path}: diffuse albedo has negative values (min {img.min():.3g}); clamp to [0, 1]")
    if img.max() > 1.0 + 1e-6:
        log.warning("%s: diffuse albedo above 1 (max %.3g) is not physical", path, float(img.max()))
    return np.ascontiguousarray(img, dtype=np.float32)


def _load_specular(path: Path | None, size: int) -> np.ndarray:
    if path is None:
        log.info("no specular albedo map: using %.1f everywhere (F0 = material.specular_f0)", DEFAULT_SPECULAR)
        return np.full((size, size, 3), DEFAULT_SPECULAR, np.float32)
    img = _as_rgb(_read_raw(path))  # non-colour: plain values for PNG and EXR
    if np.any(img < 0):
        raise ScanFormatError(f"{path}: specular albedo has negative values; clamp to >= 0")
    return np.ascontiguousarray(img, dtype=np.float32)


def decode_normal_map(encoded: np.ndarray, *, from_png: bool) -> np.ndarray:
    """PNG values (0.5·n + 0.5) or EXR vectors → unit tangent-space normals (H, W, 3) float32.

    Texels of (near) zero length become the flat normal (0, 0, 1).
    """
    n = np.asarray(encoded, np.float32) * 2.0 - 1.0 if from_png else np.asarray(encoded, np.float32)
    length = np.linalg.norm(n, axis=2, keepdims=True)
    flat = np.zeros_like(n)
    flat[..., 2] = 1.0
    return np.where(length > 1e-6, n / np.maximum(length, 1e-6), flat).astype(np.float32)


def _load_normal(path: Path | None, size: int) -> np.ndarray:
    if path is None:
        log.info("no normal map: using the flat tangent-space normal (0, 0, 1)")
        out = np.zeros((size, size, 3), np.float32)
        out[..., 2] = 1.0
        return out
    raw = _read_raw(path)
    if raw.ndim != 3 or raw.shape[2] < 3:
        raise ScanFormatError(f"{path}: a normal map needs 3 channels (RGB = 0.5·n + 0.5)")
    n = decode_normal_map(raw[..., :3], from_png=path.suffix.lower() == ".png")
    mean_z = float(n[..., 2].mean())
    if mean_z < 0.5:
        log.warning(
            "%s: mean normal z = %.2f; a tangent-space map is mostly blue (z ≈ 1). Is it an object-space map?",
            path, mean_z,
        )
    return n


def _load_mask(path: Path | None, size: int) -> np.ndarray:
    if path is None:
        log.info("no skin mask: treating every texel as skin")
        return np.ones((size, size), np.float32)
    img = _read_raw(path)
    mask = img if img.ndim == 2 else img[..., :3].max(axis=2)
    return np.ascontiguousarray(np.clip(mask, 0.0, 1.0), dtype=np.float32)


def encode_normal_map(normals: np.ndarray) -> np.ndarray:
    """Unit normals in [-1, 1] → PNG values 0.5·n + 0.5 in [0, 1]."""
    return (np.asarray(normals, np.float32) * 0.5 + 0.5).astype(np.float32)


# --------------------------------------------------------------------------- scan.json


def _parse_json(path: Path | None, folder: Path) -> dict[str, Any]:
    if path is None or not path.is_file():
        log.info("%s: no %s; id = folder name, licence and source unknown", folder, JSON_NAME)
        return {"id": folder.name}
    try:
        data = json.loads(path.read_text(encoding="utf-8"))
    except (OSError, UnicodeDecodeError, json.JSONDecodeError) as exc:
        raise ScanFormatError(f"{path}: not valid JSON ({exc}); fix the syntax") from exc
    if not isinstance(data, dict):
        raise ScanFormatError(f"{path}: must hold a JSON object with keys {sorted(JSON_KEYS)}")
    unknown = sorted(set(data) - JSON_KEYS)
    if unknown:
        raise ScanFormatError(f"{path}: unknown key(s) {unknown}; allowed: {sorted(JSON_KEYS)}")
    for key in ("id", "licence", "source"):
        if key in data and not (isinstance(data[key], str) and data[key]):
            raise ScanFormatError(f"{path}: '{key}' must be a non-empty string")
    data.setdefault("id", folder.name)
    return data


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


def _parse_landmarks(value: Any, json_path: Path, mesh_path: Path, n_v: int, used: np.ndarray) -> np.ndarray | None:
    if value is None:
        return None
    if (
        not isinstance(value, list)
        or len(value) != NUM_LANDMARKS
        or not all(isinstance(i, int) and not isinstance(i, bool) for i in value)
    ):
        raise ScanFormatError(
            f"{json_path}: 'landmarks68' must be a list of {NUM_LANDMARKS} integer vertex indices (0-based, iBUG order)"
        )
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


def load_scan(folder: str | Path) -> Scan:
    """Load a scan folder in the toolkit's format (or the paper's public layout, detected automatically).

    Returns a :class:`Scan` split at UV seams. Missing maps get the defaults of docs/scan_format.md (logged).
    Raises :class:`ScanFormatError` naming the offending file and the fix.
    """
    root = Path(folder).resolve()
    layout = detect_layout(root)
    if layout == "toolkit":
        mesh_path = root / MESH_NAME
        diffuse_path = _find_map(root, DIFFUSE_STEM)
        specular_path = _find_map(root, SPECULAR_STEM)
        normal_path = _find_map(root, NORMAL_STEM)
        mask_path = root / MASK_NAME if (root / MASK_NAME).is_file() else None
    else:
        mesh_path = root / PAPER_MESH

        def opt(name: str) -> Path | None:
            return root / name if (root / name).is_file() else None

        diffuse_path, specular_path = opt(PAPER_DIFFUSE), opt(PAPER_SPECULAR)
        normal_path, mask_path = opt(PAPER_NORMAL), opt(PAPER_MASK)
    json_path = root / JSON_NAME
    meta = _parse_json(json_path if json_path.is_file() else None, root)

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
    uv_lo, uv_hi = obj.texcoords.min(axis=0), obj.texcoords.max(axis=0)
    if np.any(uv_lo < -1e-6) or np.any(uv_hi > 1 + 1e-6):
        log.warning("%s: UVs outside [0, 1] (range %s..%s); textures repeat", mesh_path, uv_lo, uv_hi)

    used = np.zeros(positions.shape[0], bool)
    used[obj.face_v.ravel()] = True
    landmark_ids = _parse_landmarks(meta.get("landmarks68"), json_path, mesh_path, positions.shape[0], used)
    material = _parse_material(meta.get("material"), json_path)

    vertices, uvs, faces, src = split_seams(positions, obj.texcoords, obj.face_v, obj.face_vt)
    normals = seam_continuous_normals(vertices, faces, src)

    size_hint = DEFAULT_MAP_SIZE_PX
    diffuse = _load_diffuse(diffuse_path, size_hint)
    size_hint = diffuse.shape[0] if diffuse_path is not None else size_hint
    specular = _load_specular(specular_path, size_hint)
    normal_map = _load_normal(normal_path, size_hint)
    mask = _load_mask(mask_path, size_hint)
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
        landmarks68_m=None if landmark_ids is None else positions[landmark_ids].copy(),
        landmarks68_vertex_ids=landmark_ids,
        material=material,
        licence=str(meta.get("licence", "unknown")),
        source=str(meta.get("source", "unknown")),
        source_vertex_ids=src,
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
    data: dict[str, Any] = {
        "id": scan.scan_id,
        "licence": scan.licence,
        "source": scan.source,
        "material": dataclasses.asdict(scan.material),
    }
    if landmark_ids is not None:
        data["landmarks68"] = [int(i) for i in landmark_ids]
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
        write_png(out / f"{NORMAL_STEM}.png", encode_normal_map(scan.normal_map), srgb=False, bits=16)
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
    write_png(out / PAPER_NORMAL, encode_normal_map(scan.normal_map), srgb=False)
    write_png(out / PAPER_MASK, scan.skin_mask, srgb=False)
    atomic_write(out / JSON_NAME, _scan_json(scan, lm))
    return out
