"""Pure mesh geometry over arrays (no I/O): seam splitting, vertex normals and tangents, UV ↔ pixel, texture
lookups. Units: positions in the caller's units (metres for scans), UVs in the OBJ/OpenGL convention
(v = 0 at the bottom row of a texture; docs/conventions.md).
"""

from __future__ import annotations

import numpy as np

from hdri.sampling import bilinear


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


def surface_and_uv_areas(
    positions: np.ndarray, texcoords: np.ndarray, face_v: np.ndarray, face_vt: np.ndarray
) -> tuple[float, float]:
    """(area_3d, area_uv): the summed areas of the (F, 3) triangles ``face_v`` into ``positions`` (N, 3) (in the
    positions' units squared, m² for scans) and ``face_vt`` into ``texcoords`` (T, 2) (UV units², the unit square
    is 1). Faces with no area in either space count in both sums as they are. sqrt(area_3d / area_uv) is the UV
    layout's scale: one texel of an N² map spans sqrt(area_3d / area_uv) / N."""
    p = np.asarray(positions, np.float64)
    t = np.asarray(texcoords, np.float64)
    a, b, c = (p[face_v[:, k]] for k in range(3))
    area_3d = 0.5 * float(np.linalg.norm(np.cross(b - a, c - a), axis=1).sum())
    ta, tb, tc = (t[face_vt[:, k]] for k in range(3))
    e1, e2 = tb - ta, tc - ta
    area_uv = 0.5 * float(np.abs(e1[:, 0] * e2[:, 1] - e1[:, 1] * e2[:, 0]).sum())
    return area_3d, area_uv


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
    xy = uv_to_pixel(uvs, *img.shape[:2])
    rule = "wrap" if wrap else "clamp"
    return bilinear(img, xy[:, 0], xy[:, 1], border_x=rule, border_y=rule).astype(np.float32)


def rotate_x_180(points: np.ndarray) -> np.ndarray:
    """(x, y, z) → (x, −y, −z): the paper layout's storage rotation (its own inverse)."""
    p = np.array(points, dtype=np.float64, copy=True)
    p[..., 1:] *= -1.0
    return p


def barycentric_interpolate(
    values: np.ndarray, faces: np.ndarray, face_ids: np.ndarray, weights: np.ndarray
) -> np.ndarray:
    """(N, C) per-vertex ``values`` (V, C) (positions, UVs, normals) at points on triangles ``faces[face_ids]``
    given by the ``weights`` (N, 3) of their corners."""
    tri = np.asarray(values, np.float64)[np.asarray(faces, np.int64)[np.asarray(face_ids, np.int64)]]
    return np.einsum("nk,nkc->nc", np.asarray(weights, np.float64), tri)


def closest_surface_points(
    vertices: np.ndarray, faces: np.ndarray, points: np.ndarray
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The point of the triangle mesh nearest to each of ``points`` (N, 3): ``(face ids (N,), barycentric
    weights (N, 3) of the triangle's corners, in [0, 1] and summing to 1, closest points (N, 3))``.

    Exact (trimesh's point–triangle distance); only the triangles that can be nearest are tested: a triangle
    farther than its corners' bounding sphere allows from the point cannot beat the nearest vertex.
    Degenerate (zero-area) triangles are never chosen when another is as near.
    """
    from scipy.spatial import cKDTree
    from trimesh.triangles import closest_point, points_to_barycentric

    v = np.asarray(vertices, np.float64)
    f = np.asarray(faces, np.int64)
    p = np.asarray(points, np.float64).reshape(-1, 3)
    tri = v[f]
    area2 = np.linalg.norm(np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0]), axis=1)
    good = np.flatnonzero(area2 > 1e-18 * max(float(area2.max(initial=0.0)), 1e-300))
    if good.size == 0:
        raise ValueError("closest_surface_points: the mesh has no triangle of non-zero area")
    centre = tri[good].mean(axis=1)
    radius = np.linalg.norm(tri[good] - centre[:, None], axis=2).max(axis=1)
    used = np.unique(f[good])
    nearest_vertex, _ = cKDTree(v[used]).query(p)
    centres = cKDTree(centre)
    face_ids = np.empty(len(p), np.int64)
    weights = np.empty((len(p), 3))
    out = np.empty((len(p), 3))
    for i, q in enumerate(p):
        bound = nearest_vertex[i] * (1.0 + 1e-9) + 1e-15
        near = np.asarray(centres.query_ball_point(q, bound + float(radius.max())), np.int64)
        near = near[np.linalg.norm(centre[near] - q, axis=1) - radius[near] <= bound]
        cand = good[near]
        hits = closest_point(tri[cand], np.broadcast_to(q, (cand.size, 3)))
        j = int(np.argmin(np.linalg.norm(hits - q, axis=1)))
        face_ids[i], out[i] = cand[j], hits[j]
        w = points_to_barycentric(tri[cand[j] : cand[j] + 1], hits[j : j + 1])[0]
        w = np.clip(w, 0.0, 1.0)
        weights[i] = w / w.sum()
    return face_ids, weights, out
