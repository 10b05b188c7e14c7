"""Pure UV-space rasterisation over arrays (no I/O): which triangle covers each texel and where (barycentrics),
UV coverage, vertex-attribute baking and gutter filling. UV convention of docs/scan_format.md: a UV (u, v) lands
at continuous pixel (x, y) = (u·W, (1 − v)·H), texel centres at +0.5.

Used by the scan importer (``renderers.scan_import``: merging materials, baking vertex colours, overlap tests)
and by ``datagen scan check`` (mask coverage).
"""

from __future__ import annotations

import numpy as np

from renderers.mesh import uv_to_pixel

_CHUNK_TEXELS = 1 << 22  # candidate texels per vectorised chunk (bounds the temporaries to ~100 MB)


def rasterize_uv(uvs: np.ndarray, faces: np.ndarray, size: int) -> tuple[np.ndarray, np.ndarray]:
    """For a ``size``² texture: ``tri`` (size, size) int32, the index of the triangle whose UV footprint holds
    each texel centre (−1 where none; where triangles overlap, one of them, deterministically), and ``bary``
    (size, size, 3) float32 barycentric coordinates of the texel centre in that triangle (0 where none).
    """
    n = int(size)
    tri = np.full((n, n), -1, np.int32)
    bary = np.zeros((n, n, 3), np.float32)
    f = np.asarray(faces, np.int64)
    if f.size == 0:
        return tri, bary
    xy = uv_to_pixel(np.asarray(uvs, np.float64)[f], n, n) - 0.5  # (F, 3, 2); texel centres at integers
    lo = np.ceil(xy.min(axis=1) - 1e-9).astype(np.int64)
    hi = np.floor(xy.max(axis=1) + 1e-9).astype(np.int64)
    lo, hi = np.clip(lo, 0, n - 1), np.clip(hi, 0, n - 1)
    ext = np.maximum(hi - lo + 1, 0)
    visible = np.flatnonzero((xy.max(axis=1) >= -0.5).all(axis=1) & (xy.min(axis=1) <= n - 0.5).all(axis=1))
    area_key = ext[visible, 0] * ext[visible, 1]
    order = visible[np.argsort(area_key, kind="stable")]
    start = 0
    while start < order.size:
        bw0, bh0 = ext[order[start]]
        per = max(1, _CHUNK_TEXELS // max(1, int(bw0 * bh0)))
        chunk = order[start : start + per]
        bw, bh = int(ext[chunk, 0].max()), int(ext[chunk, 1].max())
        per = max(1, _CHUNK_TEXELS // max(1, bw * bh))
        chunk = chunk[:per]
        start += chunk.size
        if bw <= 0 or bh <= 0:
            continue
        gx = lo[chunk, 0][:, None] + np.tile(np.arange(bw), bh)[None, :]  # (C, bw·bh)
        gy = lo[chunk, 1][:, None] + np.repeat(np.arange(bh), bw)[None, :]
        a, b, c = xy[chunk, 0], xy[chunk, 1], xy[chunk, 2]  # (C, 2)
        den = (b[:, 1] - c[:, 1]) * (a[:, 0] - c[:, 0]) + (c[:, 0] - b[:, 0]) * (a[:, 1] - c[:, 1])
        ok = np.abs(den) > 1e-18
        den = np.where(ok, den, 1.0)[:, None]
        dx, dy = gx - c[:, 0:1], gy - c[:, 1:2]
        w0 = ((b[:, 1] - c[:, 1])[:, None] * dx + (c[:, 0] - b[:, 0])[:, None] * dy) / den
        w1 = ((c[:, 1] - a[:, 1])[:, None] * dx + (a[:, 0] - c[:, 0])[:, None] * dy) / den
        w2 = 1.0 - w0 - w1
        eps = -1e-7
        inside = ok[:, None] & (w0 >= eps) & (w1 >= eps) & (w2 >= eps) & (gx <= hi[chunk, 0:1]) & (gy <= hi[chunk, 1:2])
        ci, ti = np.nonzero(inside)
        ids = chunk[ci]
        yy, xx = gy[ci, ti], gx[ci, ti]
        tri[yy, xx] = ids.astype(np.int32)
        bary[yy, xx] = np.stack([w0[ci, ti], w1[ci, ti], w2[ci, ti]], axis=1).astype(np.float32)
    return tri, bary


def uv_coverage(uvs: np.ndarray, faces: np.ndarray, size: int) -> np.ndarray:
    """(size, size) bool: texel centres inside some triangle's UV footprint."""
    return rasterize_uv(uvs, faces, size)[0] >= 0


def bake_vertex_attribute(values: np.ndarray, faces: np.ndarray, tri: np.ndarray, bary: np.ndarray) -> np.ndarray:
    """Interpolate per-vertex ``values`` (V, C) over the texels of a :func:`rasterize_uv` result: (H, W, C)
    float32, 0 where no triangle covers the texel."""
    vals = np.asarray(values, np.float32)
    f = np.asarray(faces, np.int64)
    out = np.zeros(tri.shape + (vals.shape[1],), np.float32)
    yy, xx = np.nonzero(tri >= 0)
    corners = f[tri[yy, xx]]  # (K, 3)
    w = bary[yy, xx]  # (K, 3)
    out[yy, xx] = np.einsum("kj,kjc->kc", w, vals[corners])
    return out


def fill_gutters(image: np.ndarray, covered: np.ndarray, iterations: int = 8) -> np.ndarray:
    """Extend the covered texels of ``image`` (H, W[, C]) into the uncovered ones by ``iterations`` rings of
    3x3 neighbour means (so bilinear lookups at chart borders see chart colours), the rest with the covered mean.
    """
    import cv2

    img = np.asarray(image, np.float32)
    squeeze = img.ndim == 2
    cur = (img[..., None] if squeeze else img).copy()
    known = np.asarray(covered, bool).copy()
    if not known.any():
        return image.astype(np.float32)
    for _ in range(int(iterations)):
        if known.all():
            break
        weight = cv2.blur(known.astype(np.float32), (3, 3), borderType=cv2.BORDER_CONSTANT)
        acc = cv2.blur(cur * known[..., None], (3, 3), borderType=cv2.BORDER_CONSTANT)
        if acc.ndim == 2:
            acc = acc[..., None]
        grow = (~known) & (weight > 0)
        cur[grow] = acc[grow] / weight[grow][:, None]
        known |= grow
    if not known.all():
        cur[~known] = cur[known].mean(axis=0)
    return cur[..., 0] if squeeze else cur


def object_to_tangent_space(normal_os: np.ndarray, vertices: np.ndarray, faces: np.ndarray, uvs: np.ndarray,
                            vertex_normals: np.ndarray) -> np.ndarray:
    """An object-space normal map (H, W, 3 unit vectors, in the frame of ``vertices``) → the tangent-space map
    (OpenGL, green = +v) that the renderers turn back into it: per texel the mesh's interpolated normal N and
    tangent T (``renderers.mesh.vertex_tangents``, Gram-Schmidt against N), B = N × T, value (T·n, B·n, N·n).
    Texels no triangle covers are filled from their neighbours. Rigid motions and uniform scale of the mesh
    change nothing (the map and the mesh must share the frame)."""
    from renderers.mesh import vertex_tangents

    n_os = np.asarray(normal_os, np.float32)
    size = n_os.shape[0]
    tri, bary = rasterize_uv(uvs, faces, size)
    covered = tri >= 0
    tangents = vertex_tangents(vertices, faces, uvs, vertex_normals)
    out = np.zeros(n_os.shape, np.float32)
    out[..., 2] = 1.0
    f = np.asarray(faces, np.int64)
    for r in range(0, size, 256):  # by strips of rows: the per-texel frames stay small
        t_s, b_s, cov = tri[r : r + 256], bary[r : r + 256], covered[r : r + 256]
        yy, xx = np.nonzero(cov)
        corners = f[t_s[yy, xx]]
        w = b_s[yy, xx].astype(np.float64)
        nrm = np.einsum("kj,kjc->kc", w, np.asarray(vertex_normals, np.float64)[corners])
        nrm /= np.maximum(np.linalg.norm(nrm, axis=1, keepdims=True), 1e-12)
        tan = np.einsum("kj,kjc->kc", w, tangents[corners])
        tan -= nrm * np.sum(tan * nrm, axis=1, keepdims=True)
        tan /= np.maximum(np.linalg.norm(tan, axis=1, keepdims=True), 1e-12)
        bit = np.cross(nrm, tan)
        n = n_os[r : r + 256][yy, xx].astype(np.float64)
        out[r + yy, xx] = np.stack([np.sum(tan * n, 1), np.sum(bit * n, 1), np.sum(nrm * n, 1)], axis=1)
    out = fill_gutters(out, covered)
    out /= np.maximum(np.linalg.norm(out, axis=2, keepdims=True), 1e-6)
    return out
