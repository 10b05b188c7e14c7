"""Ray casting against a triangle mesh with Mitsuba 3 (visibility, silhouettes, UV rasterisation).

Only geometry queries: no rendering. The scene holds one mesh; queries are batched numpy arrays.
"""

from __future__ import annotations

import numpy as np

from renderers.camera import pixel_rays
from renderers.mitsuba_variant import mitsuba


def _mesh(mi, vertices: np.ndarray, faces: np.ndarray, name: str = "mesh"):
    import drjit as dr

    v = np.ascontiguousarray(np.asarray(vertices, np.float32))
    f = np.ascontiguousarray(np.asarray(faces, np.uint32))
    mesh = mi.Mesh(name, len(v), len(f), has_vertex_normals=False, has_vertex_texcoords=False)
    params = mi.traverse(mesh)
    params["vertex_positions"] = dr.ravel(mi.TensorXf(v))
    params["faces"] = dr.ravel(mi.TensorXu(f))
    params.update()
    return mesh


class Raycaster:
    """A Mitsuba scene holding one mesh (``vertices`` (V, 3) float, ``faces`` (F, 3) int)."""

    def __init__(self, vertices: np.ndarray, faces: np.ndarray) -> None:
        self.mi = mitsuba()
        self.scene = self.mi.load_dict({"type": "scene", "mesh": _mesh(self.mi, vertices, faces)})

    def _rays(self, origins: np.ndarray, directions: np.ndarray, maxt: np.ndarray | None):
        mi = self.mi
        o = np.ascontiguousarray(np.asarray(origins, np.float32))
        d = np.ascontiguousarray(np.asarray(directions, np.float32))
        ray = mi.Ray3f(mi.Point3f(o[:, 0], o[:, 1], o[:, 2]), mi.Vector3f(d[:, 0], d[:, 1], d[:, 2]))
        if maxt is not None:
            ray.maxt = mi.Float(np.ascontiguousarray(np.asarray(maxt, np.float32)))
        return ray

    def occluded(self, origins: np.ndarray, targets: np.ndarray, eps_m: float = 1e-4) -> np.ndarray:
        """(N,) bool: something lies on the segment from each origin to its target (ends excluded by ``eps_m``)."""
        if len(origins) == 0:
            return np.zeros(0, bool)
        delta = np.asarray(targets, np.float64) - np.asarray(origins, np.float64)
        dist = np.linalg.norm(delta, axis=1)
        d = delta / np.maximum(dist[:, None], 1e-12)
        o = np.asarray(origins, np.float64) + eps_m * d
        hit = self.scene.ray_test(self._rays(o, d, np.maximum(dist - 2 * eps_m, 0.0)))
        return np.array(hit, dtype=bool).reshape(-1)

    def first_hit(self, origins: np.ndarray, directions: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """(hit (N,) bool, distance (N,) float, primitive index (N,) int) of the first intersection."""
        si = self.scene.ray_intersect(self._rays(origins, directions, None))
        valid = np.array(si.is_valid(), dtype=bool).reshape(-1)
        t = np.array(si.t, dtype=np.float64).reshape(-1)
        prim = np.array(si.prim_index, dtype=np.int64).reshape(-1)
        return valid, np.where(valid, t, np.inf), np.where(valid, prim, -1)

    def coverage(self, K: np.ndarray, world_to_camera: np.ndarray, width: int, height: int) -> np.ndarray:
        """(H, W) bool silhouette: the pixel centre's ray hits the mesh."""
        return np.isfinite(self.depth(K, world_to_camera, width, height))

    def depth(self, K: np.ndarray, world_to_camera: np.ndarray, width: int, height: int) -> np.ndarray:
        """(H, W) float64 distance along each pixel centre's ray to the first hit (inf where nothing is hit)."""
        xs, ys = np.meshgrid(np.arange(width) + 0.5, np.arange(height) + 0.5)
        origins, dirs = pixel_rays(K, world_to_camera, np.stack([xs.ravel(), ys.ravel()], axis=1))
        _, t, _ = self.first_hit(origins, dirs)
        return t.reshape(height, width)


def rasterize_uv(uvs: np.ndarray, faces: np.ndarray, size_px: int) -> tuple[np.ndarray, np.ndarray]:
    """Which triangle covers each texel centre of an N x N texture, and its barycentric coordinates.

    UVs follow the OBJ convention (v = 0 bottom row; texel row = (1 - v)·N). Returns (face index (N, N) int64,
    -1 where no triangle covers the centre; barycentrics (N, N, 3) float64). Done by casting rays at a flat
    copy of the mesh laid out in UV space.
    """
    n = int(size_px)
    uv = np.asarray(uvs, np.float64)
    f = np.asarray(faces, np.int64)
    flat = np.c_[uv[:, 0], uv[:, 1], np.zeros(len(uv))]
    rc = Raycaster(flat, f)
    face = np.full((n, n), -1, np.int64)
    bary = np.zeros((n, n, 3))
    block = max(1, (1 << 20) // n)  # rows per ray batch: about a million rays (memory bound at 4096² and up)
    for r0 in range(0, n, block):
        rows = np.arange(r0, min(r0 + block, n))
        cols, rr = np.meshgrid(np.arange(n), rows)
        u = (cols.ravel() + 0.5) / n
        v = 1.0 - (rr.ravel() + 0.5) / n
        origins = np.c_[u, v, np.ones(u.size)]
        dirs = np.broadcast_to(np.array([0.0, 0.0, -1.0]), origins.shape)
        hit, _, prim = rc.first_hit(origins, dirs)
        fb = np.where(hit, prim, -1)
        bb = np.zeros((u.size, 3))
        ok = fb >= 0
        tri = uv[f[fb[ok]]]  # (M, 3, 2)
        p = np.c_[u[ok], v[ok]]
        a, b, c = tri[:, 0], tri[:, 1], tri[:, 2]
        v0, v1, v2 = b - a, c - a, p - a
        den = v0[:, 0] * v1[:, 1] - v1[:, 0] * v0[:, 1]
        den = np.where(np.abs(den) < 1e-30, 1e-30, den)
        l1 = (v2[:, 0] * v1[:, 1] - v1[:, 0] * v2[:, 1]) / den
        l2 = (v0[:, 0] * v2[:, 1] - v2[:, 0] * v0[:, 1]) / den
        bb[ok] = np.clip(np.c_[1.0 - l1 - l2, l1, l2], 0.0, 1.0)
        face[rows] = fb.reshape(len(rows), n)
        bary[rows] = bb.reshape(len(rows), n, 3)
    return face, bary
