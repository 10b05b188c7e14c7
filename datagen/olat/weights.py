"""HDRI → per-light RGB weights (pure math, no I/O).

Definition (physical units, no hidden scale): for light ``i`` with world direction ``l_i``,

    w_i = ∫_{cell i} L(ω) dω  ≈  Σ_{map pixels p in cell i} L(p) · Ω(p)

with ``Ω(p) = sin θ · (π/H) · (2π/W)`` the exact pixel solid angle of docs/conventions.md and the cell of
a map pixel decided by its *world* direction ``R · d_p`` (``R = env_to_world``). Units: radiance · sr, i.e.
each light stands for a directional light delivering irradiance ``w_i`` (W/m² if L is W/m²/sr) on a surface
facing it. Exposure is not part of the weights; it is a separate recorded factor.

Bases:
- ``nearest``: cells are the spherical Voronoi cells of the light directions (exact nearest direction per
  map pixel). Computed through a cached world-frame look-up table plus an exact re-test of every pixel whose
  look-up cell is within a provable margin of a cell boundary, so the result equals the brute-force argmax.
- ``smooth``: each map pixel's energy is split over the three lights of the spherical triangle (convex hull of
  the light directions) that contains it, by barycentric coordinates (a piecewise-linear "hat" basis). Weights
  vary continuously as the map rotates; energy is conserved exactly as with ``nearest``.
- a given cell map (e.g. the official 1024x512 ``voronoi_indices.exr``): cell indices per map pixel, read in
  our equirect convention; used as is for an identical map size and identity rotation (exact parity with the
  official script), else looked up at the world direction's nearest cell-map pixel.
"""

from __future__ import annotations

import functools
import hashlib
import math
from collections import OrderedDict
from dataclasses import dataclass

import numpy as np

from hdri.sphere import (
    check_rotation,
    direction_to_uv,
    pixel_directions,
    pixel_radiance_sr,
    rotation_y,
)

BASES = ("nearest", "smooth")
LUT_CANDIDATES = 8
LUT_HEIGHT = 512  # world-frame look-up table rows (x2 columns); ~1.5 s to build for 331 lights
_CACHE_SIZE = 16


def _key(*arrays: np.ndarray) -> str:
    h = hashlib.sha256()
    for a in arrays:
        a = np.ascontiguousarray(a)
        h.update(str(a.shape).encode())
        h.update(a.tobytes())
    return h.hexdigest()


class _Lru(OrderedDict):
    def get_or(self, key, make):
        if key in self:
            self.move_to_end(key)
            return self[key]
        value = make()
        self[key] = value
        while len(self) > _CACHE_SIZE:
            self.popitem(last=False)
        return value


_LUTS = _Lru()
_CELLS = _Lru()
_BARY = _Lru()


def _unit(d: np.ndarray) -> np.ndarray:
    d = np.asarray(d, dtype=np.float64)
    return d / np.linalg.norm(d, axis=-1, keepdims=True)


def nearest_light_bruteforce(directions: np.ndarray, light_dirs: np.ndarray, chunk: int = 65536) -> np.ndarray:
    """Exact nearest light (max dot product) for ``directions`` ``(P, 3)`` → ``(P,)`` int64 (float64 math)."""
    d = np.asarray(directions, dtype=np.float64).reshape(-1, 3)
    lt = np.ascontiguousarray(_unit(light_dirs).T)
    out = np.empty(d.shape[0], dtype=np.int64)
    for s in range(0, d.shape[0], chunk):
        out[s : s + chunk] = np.argmax(d[s : s + chunk] @ lt, axis=1)
    return out


@dataclass(frozen=True)
class _CellLut:
    """World-frame equirect table: nearest light at each cell centre, and whether it holds for the whole cell."""

    best: np.ndarray  # (Hl, Wl) int16
    safe: np.ndarray  # (Hl, Wl) bool
    candidates: np.ndarray  # (Hl, Wl, LUT_CANDIDATES) int16: every light that can win somewhere in the cell
    contenders: np.ndarray  # (Hl, Wl) int16: how many lights can win in the cell (the first ones of candidates,
    # in light-index order; more than LUT_CANDIDATES: brute force)

    @functools.cached_property
    def code(self) -> np.ndarray:
        """The winner where it holds for the whole cell, else -1 (one gather per pixel)."""
        return np.where(self.safe, self.best, -1).astype(np.int16)


def _cell_table(light_dirs: np.ndarray, centres: np.ndarray, rho: np.ndarray, shape: tuple[int, ...]) -> _CellLut:
    """A look-up table of cells with unit ``centres`` ``(M, 3)`` and angular radius bounds ``rho`` ``(M,)``:
    the nearest light at each centre, whether it holds for the whole cell, and every light that can win there."""
    import torch

    lt = torch.from_numpy(np.ascontiguousarray(light_dirs.T, dtype=np.float32))
    gram = light_dirs @ light_dirs.T
    dist = torch.from_numpy(np.sqrt(np.clip(2.0 - 2.0 * gram, 0.0, None)).astype(np.float32))  # |l_a - l_b|
    m, n = centres.shape[0], light_dirs.shape[0]
    best = np.empty(m, dtype=np.int16)
    safe = np.empty(m, dtype=bool)
    cand = np.empty((m, LUT_CANDIDATES), dtype=np.int16)
    count = np.empty(m, dtype=np.int16)
    step = 65536
    for s0 in range(0, m, step):
        s1_ = min(m, s0 + step)
        d = torch.from_numpy(np.ascontiguousarray(centres[s0:s1_], dtype=np.float32))
        dots = d @ lt
        s1, b = dots.max(dim=1)
        r = torch.from_numpy(np.ascontiguousarray(rho[s0:s1_], dtype=np.float32))
        # For any d in the cell: d·(l_b - l_j) >= c·(l_b - l_j) - rho |l_b - l_j|; the winner b holds
        # if that stays positive for every j != b (float32 slack 1e-5 >> its rounding error).
        gap = s1[:, None] - dots - r[:, None] * dist[b]
        gap.scatter_(1, b[:, None], -1.0)  # the winner itself is always a candidate
        contenders = (gap <= 1e-5).sum(dim=1)
        top = torch.topk(-gap, min(LUT_CANDIDATES, n), dim=1).indices
        best[s0:s1_] = b.numpy()
        safe[s0:s1_] = (contenders == 1).numpy()
        count[s0:s1_] = contenders.clamp(max=np.iinfo(np.int16).max).numpy().astype(np.int16)
        cand[s0:s1_, : top.shape[1]] = top.numpy().astype(np.int16)
        cand[s0:s1_, top.shape[1] :] = best[s0:s1_, None]  # fewer lights than slots: never read (contenders <= n)
    _contenders_in_index_order(cand, count)
    return _CellLut(best.reshape(shape), safe.reshape(shape), cand.reshape(shape + (LUT_CANDIDATES,)),
                    count.reshape(shape))  # fmt: skip


def _contenders_in_index_order(cand: np.ndarray, count: np.ndarray) -> None:
    """Sort each cell's contenders (the first ``count`` of its candidates, in margin order) by light index, in place:
    the re-test's first maximum is then the lowest index among lights whose dot products tie exactly, as the brute
    force's argmax (a tied light is a contender: its margin is 0). Only cells with two or more contenders change."""
    rows = np.flatnonzero(count >= 2)
    sub = cand[rows]
    first = np.arange(LUT_CANDIDATES)[None, :] < count[rows, None]
    cand[rows] = np.where(first, np.sort(np.where(first, sub, np.iinfo(np.int16).max), axis=1), sub)


def _build_lut(light_dirs: np.ndarray, height: int) -> _CellLut:
    width = 2 * height
    # Angular radius bound of each LUT cell around its centre: dθ/2 + max sinθ over the row · dφ/2.
    dtheta, dphi = math.pi / height, 2.0 * math.pi / width
    th0 = np.arange(height) * dtheta
    th1 = th0 + dtheta
    smax = np.where((th0 <= math.pi / 2) & (th1 >= math.pi / 2), 1.0, np.maximum(np.sin(th0), np.sin(th1)))
    rho_row = dtheta / 2 + smax * dphi / 2  # (Hl,)
    centres = pixel_directions(height, width).reshape(-1, 3)
    return _cell_table(light_dirs, centres, np.repeat(rho_row, width), (height, width))


def _lut_for(light_dirs: np.ndarray) -> _CellLut:
    # Keyed on rounded directions: re-normalising a unit vector may flip its last bit.
    return _LUTS.get_or((_key(np.round(light_dirs, 9)), LUT_HEIGHT), lambda: _build_lut(light_dirs, LUT_HEIGHT))


CUBE_FACE = 256  # cells per cube-map face side: 6 x 256² cells, their radius <= 0.0055 rad (atan(sqrt(2) / 256))


def _cube_axes() -> tuple[tuple[int, int, int, float], ...]:
    """Face f = 2 m + (negative): major axis m, its sign, and the two other axes (u, v), in that order."""
    return tuple((m, u, v, sign) for m, u, v in ((0, 1, 2), (1, 0, 2), (2, 0, 1)) for sign in (1.0, -1.0))


def _cube_direction(axes: tuple[int, int, int, float], u: np.ndarray, v: np.ndarray) -> np.ndarray:
    """Unit directions of face ``axes`` (:func:`_cube_axes`) at face coordinates ``u, v`` in [-1, 1]."""
    m, ua, va, sign = axes
    d = np.zeros(np.shape(u) + (3,))
    d[..., m], d[..., ua], d[..., va] = sign, u, v
    return d / np.linalg.norm(d, axis=-1, keepdims=True)


def _build_cube_lut(light_dirs: np.ndarray, face: int, extra_rad: float = 0.0) -> _CellLut:
    """The nearest-light table on a cube map (``(6, F, F)`` cells): a direction's cell takes two divisions, no
    trigonometry (:func:`_cube_cells`). Cube-map cells are bounded by great circles (``u = const`` is a plane
    through the centre), so each is convex and its farthest point from its centre is a corner: ``rho`` is the
    largest corner angle (float64, + 1e-9), widened by ``extra_rad`` (:func:`_block_lut_for`)."""
    edges = np.linspace(-1.0, 1.0, face + 1)
    mid = 0.5 * (edges[:-1] + edges[1:])
    centres, rho = [], []
    for axes in _cube_axes():
        c = _cube_direction(axes, *np.meshgrid(mid, mid, indexing="ij"))
        worst = np.zeros(c.shape[:2])
        for du in (0, 1):
            for dv in (0, 1):
                corner = _cube_direction(axes, *np.meshgrid(edges[du : face + du], edges[dv : face + dv], indexing="ij"))
                worst = np.maximum(worst, np.arccos(np.clip((c * corner).sum(-1), -1.0, 1.0)))
        centres.append(c.reshape(-1, 3))
        rho.append(worst.reshape(-1) + 1e-9 + extra_rad)
    return _cell_table(light_dirs, np.concatenate(centres), np.concatenate(rho), (6, face, face))


def _cube_lut_for(light_dirs: np.ndarray) -> _CellLut:
    return _LUTS.get_or((_key(np.round(light_dirs, 9)), "cube", CUBE_FACE),
                        lambda: _build_cube_lut(light_dirs, CUBE_FACE))  # fmt: skip


def _cube_cells(d: np.ndarray, face: int) -> np.ndarray:
    """The cube-map cell ``(f * F + i) * F + j`` of each unit direction ``d`` ``(P, 3)`` (:func:`_build_cube_lut`),
    in float32: the major axis (ties to the first), then ``u, v`` = the other two components over its magnitude.
    A direction on the edge between two faces is within float32 rounding (~1e-7 rad) of both faces' edge cells;
    the table's 1e-5 margin covers that, so either gives the exact winner."""
    x, y, z = np.ascontiguousarray(d.T, dtype=np.float32)  # (3, P)
    ax, ay, az = np.abs(x), np.abs(y), np.abs(z)
    big = np.maximum(np.maximum(ax, ay), az)
    on_x = ax >= np.maximum(ay, az)
    on_z = ~on_x & (az > ay)
    major = np.where(on_x, 0, np.where(on_z, 2, 1))
    negative = np.where(on_x, x, np.where(on_z, z, y)) < 0
    half = np.float32(face / 2)
    i = np.clip(((np.where(on_x, y, x) / big + 1) * half).astype(np.int64), 0, face - 1)
    j = np.clip(((np.where(on_z, y, z) / big + 1) * half).astype(np.int64), 0, face - 1)
    return ((2 * major + negative) * face + i) * face + j


def _lut_lookup(lut: _CellLut, flat: np.ndarray, world_dirs, ld: np.ndarray) -> np.ndarray:
    """Winners for LUT cells ``flat`` (P,); ``world_dirs(idx)`` gives the exact (float64) directions of a subset.

    A pixel of an unsafe cell is re-tested against that cell's contenders only (the first ``contenders`` of its
    candidates, most often 2): the other candidates lose to the cell's winner by more than the margin everywhere
    in the cell, so the first maximum is the same one as over all ``LUT_CANDIDATES``, and ``einsum`` gives every
    dot product the same bits whatever the number of candidates taken (checked in ``test_olat_weights``). The
    contenders are in light-index order (:func:`_contenders_in_index_order`), so exact ties go to the lowest index,
    as in :func:`nearest_light_bruteforce`."""
    code = lut.code.ravel()[flat]
    out = code.astype(np.int64)
    unsafe = np.flatnonzero(code < 0)
    if unsafe.size:
        fu = flat[unsafe]
        d = world_dirs(unsafe)
        count = lut.contenders.ravel()[fu]
        incomplete = count > LUT_CANDIDATES
        for k in np.flatnonzero(np.bincount(np.minimum(count, LUT_CANDIDATES), minlength=LUT_CANDIDATES + 1)):
            sel = np.flatnonzero((count == k) if k < LUT_CANDIDATES else (count >= k))
            cand = lut.candidates.reshape(-1, LUT_CANDIDATES)[fu[sel], :k].astype(np.int64)  # (U_k, k)
            dots = np.einsum("uj,ukj->uk", d[sel], ld[cand])
            out[unsafe[sel]] = np.take_along_axis(cand, np.argmax(dots, axis=1)[:, None], axis=1)[:, 0]
        if incomplete.any():
            out[unsafe[incomplete]] = nearest_light_bruteforce(d[incomplete], ld)
    return out


def nearest_light(directions: np.ndarray, light_dirs: np.ndarray) -> np.ndarray:
    """Exact nearest light for unit ``directions`` ``(..., 3)`` → int64 ``(...)`` (fast: cached LUT + re-test)."""
    ld = _unit(light_dirs)
    d = np.asarray(directions, dtype=np.float64)
    shape = d.shape[:-1]
    d = d.reshape(-1, 3)
    lut = _cube_lut_for(ld)
    return _lut_lookup(lut, _cube_cells(d, CUBE_FACE), lambda idx: d[idx], ld).reshape(shape)


def _yaw_angle(r: np.ndarray) -> float | None:
    """``alpha`` if ``r`` is ``rotation_y(alpha)`` (a spin about +Y, the map's pole), else None."""
    if abs(r[1, 1] - 1.0) > 1e-12 or np.abs(r[1, [0, 2]]).max() > 1e-12 or np.abs(r[[0, 2], 1]).max() > 1e-12:
        return None
    return math.atan2(r[0, 2], r[0, 0])


def _nearest_light_yaw(height: int, width: int, ld: np.ndarray, alpha: float) -> np.ndarray:
    """Cells of a map spun by ``alpha`` about +Y: the world direction of pixel (j, i) is (θ_j, φ_i - α),
    so the LUT cell follows from two 1-D index vectors (no per-pixel trigonometry)."""
    lut = _lut_for(ld)
    hl, wl = lut.best.shape
    theta = (np.arange(height) + 0.5) * (math.pi / height)
    phi = (np.arange(width) + 0.5) * (2 * math.pi / width) - alpha
    row = np.minimum(np.floor(theta * (hl / math.pi)).astype(np.int64), hl - 1)
    col = np.floor(phi * (wl / (2 * math.pi))).astype(np.int64) % wl
    flat = (row[:, None] * wl + col[None, :]).ravel()
    r = rotation_y(alpha)
    base = _pixel_dirs(height, width).reshape(-1, 3)
    return _lut_lookup(lut, flat, lambda idx: base[idx] @ r.T, ld).reshape(height, width)


@functools.lru_cache(maxsize=8)
def _pixel_dirs(height: int, width: int) -> np.ndarray:
    d = pixel_directions(height, width)
    d.flags.writeable = False
    return d


def _world_pixel_dirs(height: int, width: int, env_to_world: np.ndarray | None) -> np.ndarray:
    d = _pixel_dirs(height, width)
    if env_to_world is not None:
        d = d @ check_rotation(env_to_world).T
    return d


BLOCK_PX = 4  # map pixels per side of a block whose pixels are settled at once (:func:`_nearest_light_rotated`)
BLOCK_FACE = 128  # cells per cube-map face side of the blocks' table


@functools.lru_cache(maxsize=8)
def _blocks(height: int, width: int) -> tuple[np.ndarray, float]:
    """The centre directions of the map's ``BLOCK_PX`` x ``BLOCK_PX`` pixel blocks ``(H/B * W/B, 3)`` (the pixel
    centres of the map at 1/B the size) and the largest angle from a block's centre to one of its pixel
    centres (float64, + 1e-9): rotation-invariant, so one bound serves every rotation."""
    b = BLOCK_PX
    centres = pixel_directions(height // b, width // b)
    pixels = _pixel_dirs(height, width).reshape(height // b, b, width // b, b, 3)
    cos = np.einsum("jbiac,jic->jbia", pixels, centres)
    radius = float(np.arccos(np.clip(cos.min(), -1.0, 1.0))) + 1e-9
    centres.flags.writeable = False
    return centres.reshape(-1, 3), radius


def _block_lut_for(light_dirs: np.ndarray, radius: float) -> _CellLut:
    """A cube-map table whose every cell radius is widened by ``radius``: a block whose centre lies in one of its
    safe cells has that cell's winner at every point within ``radius`` of the centre, so at each of its pixels."""
    key = (_key(np.round(light_dirs, 9)), "cube-blocks", BLOCK_FACE, radius)
    return _LUTS.get_or(key, lambda: _build_cube_lut(light_dirs, BLOCK_FACE, extra_rad=radius))


def _nearest_light_rotated(height: int, width: int, ld: np.ndarray, r: np.ndarray) -> np.ndarray:
    """:func:`nearest_light` of the map's pixels placed by ``r``, ``(H, W)``: first per ``BLOCK_PX``² block, whose
    centre (rotated) settles all its pixels where the widened table (:func:`_block_lut_for`) is safe there; the
    pixels of the other blocks one by one. The same cells as :func:`nearest_light` of every pixel (both exact;
    each pixel's float64 direction is the same row of the one ``_world_pixel_dirs`` product)."""
    d = _world_pixel_dirs(height, width, r).reshape(-1, 3)
    b = BLOCK_PX
    if height % b or width % b:
        return nearest_light(d, ld).reshape(height, width)
    centres, radius = _blocks(height, width)
    table = _block_lut_for(ld, radius)
    settled = table.code.ravel()[_cube_cells(centres @ r.T, BLOCK_FACE)].reshape(height // b, width // b)
    cells = np.repeat(np.repeat(settled.astype(np.int64), b, axis=0), b, axis=1)
    rows, cols = np.nonzero(settled < 0)
    if rows.size:
        offsets = (np.arange(b)[:, None] * width + np.arange(b)[None, :]).ravel()
        idx = ((rows * b * width + cols * b)[:, None] + offsets[None, :]).ravel()
        du = d[idx]
        lut = _cube_lut_for(ld)
        cells.reshape(-1)[idx] = _lut_lookup(lut, _cube_cells(du, CUBE_FACE), lambda k: du[k], ld)
    return cells


def _remap_invalid(light_dirs: np.ndarray, valid: np.ndarray | None) -> np.ndarray | None:
    """Index map light → nearest valid light (identity on valid ones), or None when all are valid."""
    if valid is None or bool(np.all(valid)):
        return None
    valid = np.asarray(valid, dtype=bool)
    if not valid.any():
        raise ValueError("no valid light left (all frames are bad)")
    ld = _unit(light_dirs)
    vidx = np.flatnonzero(valid)
    return vidx[nearest_light_bruteforce(ld, ld[vidx])]


def cell_index(
    height: int,
    width: int,
    light_dirs: np.ndarray,
    env_to_world: np.ndarray | None = None,
    valid: np.ndarray | None = None,
) -> np.ndarray:
    """Nearest-light cell of every map pixel, ``(H, W)`` int32; cached per (lights, size, rotation, valid)."""
    ld = _unit(light_dirs)
    r = np.eye(3) if env_to_world is None else check_rotation(env_to_world)
    vmask = np.ones(ld.shape[0], dtype=bool) if valid is None else np.asarray(valid, dtype=bool)
    key = (_key(ld, r, vmask), height, width)

    def make() -> np.ndarray:
        vidx = np.flatnonzero(vmask)
        alpha = _yaw_angle(r)
        if alpha is not None:
            cells = _nearest_light_yaw(height, width, ld[vidx], alpha)
        else:
            cells = _nearest_light_rotated(height, width, ld[vidx], r)
        return vidx[cells].astype(np.int32)

    return _CELLS.get_or(key, make)


def cell_map_index(
    cell_map: np.ndarray,
    height: int,
    width: int,
    env_to_world: np.ndarray | None = None,
    light_dirs: np.ndarray | None = None,
    valid: np.ndarray | None = None,
) -> np.ndarray:
    """Cells from a given cell map (``(Hc, Wc)`` light indices over world directions, our equirect convention).

    Same size and identity rotation: returned unchanged (exact parity). Otherwise each map pixel takes the
    cell-map pixel its world direction falls in. Cells of invalid lights move to the nearest valid light
    (needs ``light_dirs``).
    """
    cm = np.asarray(cell_map)
    if cm.ndim != 2:
        raise ValueError(f"cell map must be a single-channel (H, W) image, got shape {cm.shape}")
    idx = np.rint(cm).astype(np.int64)
    if np.any(np.abs(cm - idx) > 1e-3) or idx.min() < 0:
        raise ValueError("cell map must hold non-negative integer light indices")
    identity = env_to_world is None or np.allclose(check_rotation(env_to_world), np.eye(3), atol=1e-12)
    if not (identity and cm.shape == (height, width)):
        u, v = direction_to_uv(_world_pixel_dirs(height, width, env_to_world))
        hc, wc = cm.shape
        idx = idx[np.minimum((v * hc).astype(np.int64), hc - 1), np.minimum((u * wc).astype(np.int64), wc - 1)]
    if valid is not None and not np.all(valid):
        if light_dirs is None:
            raise ValueError("light_dirs are needed to reassign the cells of invalid lights")
        remap = _remap_invalid(light_dirs, valid)
        idx = remap[idx]
    return idx.astype(np.int32)


def _hull(light_dirs: np.ndarray):
    from scipy.spatial import ConvexHull

    hull = ConvexHull(light_dirs)
    tri = hull.simplices  # (F, 3)
    normals = hull.equations[:, :3]
    offsets = -hull.equations[:, 3]  # n·x = offset > 0 when the centre is inside
    if offsets.min() <= 1e-6:
        raise ValueError(
            "the smooth basis needs lights all around the centre (the light directions' convex hull must contain "
            "it); use --basis nearest for this rig"
        )
    inv = np.linalg.inv(np.transpose(light_dirs[tri], (0, 2, 1)))  # columns = triangle corners
    return tri, normals / offsets[:, None], inv


def barycentric_cells(
    height: int,
    width: int,
    light_dirs: np.ndarray,
    env_to_world: np.ndarray | None = None,
    valid: np.ndarray | None = None,
) -> tuple[np.ndarray, np.ndarray]:
    """Smooth basis: per map pixel the three lights ``(H, W, 3)`` int32 and barycentric weights ``(H, W, 3)``."""
    ld = _unit(light_dirs)
    r = np.eye(3) if env_to_world is None else check_rotation(env_to_world)
    vmask = np.ones(ld.shape[0], dtype=bool) if valid is None else np.asarray(valid, dtype=bool)

    def make():
        vidx = np.flatnonzero(vmask)
        tri, scaled_normals, inv = _hull(ld[vidx])
        d = _world_pixel_dirs(height, width, r).reshape(-1, 3)
        face = np.empty(d.shape[0], dtype=np.int64)
        for s in range(0, d.shape[0], 65536):
            face[s : s + 65536] = np.argmax(d[s : s + 65536] @ scaled_normals.T, axis=1)
        coef = np.einsum("pij,pj->pi", inv[face], d)
        coef = np.clip(coef, 0.0, None)
        coef /= coef.sum(axis=1, keepdims=True)
        lights = vidx[tri[face]].astype(np.int32)
        return lights.reshape(height, width, 3), coef.reshape(height, width, 3)

    return _BARY.get_or((_key(ld, r, vmask), height, width), make)


def _radiance(env: np.ndarray) -> np.ndarray:
    """``L · Ω`` per map pixel (:func:`hdri.sphere.pixel_radiance_sr`), channel-major ``(C, H*W)`` float64
    (contiguous rows for bincount)."""
    return np.ascontiguousarray(pixel_radiance_sr(env).T)


def _weights(
    radiance: np.ndarray,
    height: int,
    width: int,
    light_dirs: np.ndarray,
    env_to_world: np.ndarray | None,
    basis: str,
    cell_map: np.ndarray | None,
    valid: np.ndarray | None,
) -> np.ndarray:
    n = int(np.asarray(light_dirs).shape[0])
    c = radiance.shape[0]
    out = np.empty((n, c), dtype=np.float64)
    if cell_map is not None or basis == "nearest":
        if cell_map is not None:
            cells = cell_map_index(cell_map, height, width, env_to_world, light_dirs, valid).ravel()
            if cells.max() >= n:
                raise ValueError(f"cell map holds light index {int(cells.max())} but the rig has {n} lights")
        else:
            cells = cell_index(height, width, light_dirs, env_to_world, valid).ravel()
        cells = cells.astype(np.intp)  # bincount's index type: converted once, not once per channel
        for k in range(c):
            out[:, k] = np.bincount(cells, weights=radiance[k], minlength=n)
    elif basis == "smooth":
        lights, bary = barycentric_cells(height, width, light_dirs, env_to_world, valid)
        li = lights.reshape(-1)
        bw = bary.reshape(-1, 3)
        for k in range(c):
            out[:, k] = np.bincount(li, weights=(bw * radiance[k][:, None]).reshape(-1), minlength=n)
    else:
        raise ValueError(f"unknown basis {basis!r}; choose one of {BASES}")
    return out


def light_weights(
    env: np.ndarray,
    light_dirs: np.ndarray,
    env_to_world: np.ndarray | None = None,
    *,
    basis: str = "nearest",
    cell_map: np.ndarray | None = None,
    valid: np.ndarray | None = None,
) -> np.ndarray:
    """Per-light weights ``(N, C)`` float64 (radiance·sr) of ``env`` ``(H, W, C)`` placed by ``env_to_world``.

    ``valid`` ``(N,)`` marks usable lights (bad frames): invalid lights get weight 0 and their cells go to
    the nearest valid light, so energy is kept.
    """
    h, w = np.asarray(env).shape[:2]
    return _weights(_radiance(env), h, w, light_dirs, env_to_world, basis, cell_map, valid)


def _yaw_column_shift(r: np.ndarray, width: int) -> int | None:
    """``s`` if ``r`` is a yaw by a whole number ``s`` of map columns (``alpha = 2π s / W``), else None."""
    alpha = _yaw_angle(check_rotation(r))
    if alpha is None:
        return None
    s = alpha * width / (2.0 * math.pi)
    k = round(s)
    return k % width if abs(s - k) < 1e-7 else None


@dataclass(frozen=True)
class _Runs:
    """Cells of an unrotated map as runs along rows: run r covers row ``row[r]``, columns ``[start[r], stop[r])``."""

    row: np.ndarray
    start: np.ndarray
    stop: np.ndarray
    cell: np.ndarray


def _runs(cells: np.ndarray) -> _Runs:
    h, w = cells.shape
    change = np.ones((h, w), dtype=bool)
    change[:, 1:] = cells[:, 1:] != cells[:, :-1]
    row, start = np.nonzero(change)
    order = np.lexsort((start, row))
    row, start = row[order], start[order]
    stop = np.empty_like(start)
    stop[:-1] = start[1:]
    last = np.ones(len(row), dtype=bool)
    last[:-1] = row[1:] != row[:-1]
    stop[last] = w
    return _Runs(row, start, stop, cells[row, start].astype(np.int64))


def _weights_by_shift(radiance: np.ndarray, height: int, width: int, cells0: np.ndarray, shifts: np.ndarray, n: int) -> np.ndarray:
    """Weights of yaw rotations by whole columns, ``(K, N, C)``: a yaw by ``s`` columns gives the cells of the
    unrotated map shifted by ``s`` columns (world direction of pixel (j, i) = unrotated direction of (j, i - s)),
    so ``w[n] = Σ_runs of cell n Σ_{i in run} R[j, i + s]``: two look-ups in per-row prefix sums per run."""
    runs = _runs(cells0)
    c = radiance.shape[0]
    rows = radiance.reshape(c, height, width)
    pre = np.zeros((c, height, 2 * width + 1))
    np.cumsum(np.concatenate([rows, rows], axis=2), axis=2, out=pre[:, :, 1:])
    pre = pre.reshape(c, -1)
    base = runs.row * (2 * width + 1)
    k = len(shifts)
    out = np.empty((k, n, c))
    bins = (runs.cell[None, :] + n * np.arange(k)[:, None]).ravel()
    lo = (base[None, :] + runs.start[None, :] + shifts[:, None]).ravel()
    hi = (base[None, :] + runs.stop[None, :] + shifts[:, None]).ravel()
    for ch in range(c):
        vals = pre[ch, hi] - pre[ch, lo]
        out[:, :, ch] = np.bincount(bins, weights=vals, minlength=k * n).reshape(k, n)
    return out


def light_weights_batch(
    env: np.ndarray,
    light_dirs: np.ndarray,
    rotations: np.ndarray,
    *,
    basis: str = "nearest",
    cell_map: np.ndarray | None = None,
    valid: np.ndarray | None = None,
) -> np.ndarray:
    """Weights for many ``env_to_world`` rotations ``(K, 3, 3)`` → ``(K, N, C)`` float64.

    Yaw rotations by a whole number of map columns (e.g. ``--rotations N`` with N dividing the map width) are
    column shifts of one cell map (nearest cells or a given cell map of the map's size): their weights come
    from per-row prefix sums, a few ms for hundreds of rotations. Other rotations take the general path.
    """
    h, w = np.asarray(env).shape[:2]
    rad = _radiance(env)
    rots = np.asarray(rotations, dtype=np.float64).reshape(-1, 3, 3)
    n = int(np.asarray(light_dirs).shape[0])
    out = np.empty((len(rots), n, rad.shape[0]))
    shifts = [_yaw_column_shift(r, w) for r in rots]
    fast = [i for i, s in enumerate(shifts) if s is not None]
    shiftable = basis == "nearest" or (cell_map is not None and np.asarray(cell_map).shape == (h, w))
    if shiftable and len(fast) > 1:
        if cell_map is not None:
            cells0 = cell_map_index(cell_map, h, w, None, light_dirs, valid)
            if cells0.max() >= n:
                raise ValueError(f"cell map holds light index {int(cells0.max())} but the rig has {n} lights")
        else:
            cells0 = cell_index(h, w, light_dirs, None, valid)
        out[fast] = _weights_by_shift(rad, h, w, cells0, np.asarray([shifts[i] for i in fast], dtype=np.int64), n)
    else:
        fast = []
    done = set(fast)
    for i, r in enumerate(rots):
        if i not in done:
            out[i] = _weights(rad, h, w, light_dirs, r, basis, cell_map, valid)
    return out


def cell_solid_angles(height: int, width: int, light_dirs: np.ndarray, basis: str = "nearest", valid=None) -> np.ndarray:
    """Weights of a constant unit environment (L = 1): each light's cell solid angle (sr), ``(N,)``."""
    ones = np.ones((height, width, 1))
    return light_weights(ones, light_dirs, None, basis=basis, valid=valid)[:, 0]


def cell_agreement(cells_a: np.ndarray, cells_b: np.ndarray) -> float:
    """Fraction of the sphere's solid angle whose pixels get the same light in both ``(H, W)`` cell maps."""
    a, b = np.asarray(cells_a), np.asarray(cells_b)
    if a.shape != b.shape:
        raise ValueError(f"cell maps differ in size: {a.shape} vs {b.shape}")
    same = pixel_radiance_sr(a == b)  # solid angle (sr) of each agreeing pixel, 0 elsewhere
    return float(same.sum() / pixel_radiance_sr(np.ones(a.shape)).sum())


def cell_centroid_directions(cell_map: np.ndarray, n_lights: int) -> np.ndarray:
    """Solid-angle-weighted mean direction of every cell of a ``(H, W)`` cell map, unit ``(N, 3)``."""
    cm = np.rint(np.asarray(cell_map)).astype(np.int64)
    h, w = cm.shape
    d = pixel_radiance_sr(pixel_directions(h, w))  # direction x solid angle (sr) per pixel, (H*W, 3)
    acc = np.stack([np.bincount(cm.ravel(), d[:, k], n_lights) for k in range(3)], axis=1)
    return _unit(acc)


def fit_centre_to_cells(positions_mm: np.ndarray, cell_map: np.ndarray, rig_to_world: np.ndarray) -> np.ndarray:
    """Rig centre (mm) whose light directions best point at the cell-map cells' centroids (linear least squares).

    Solves ``(p_i - c) × m_i = 0`` for all lights, with ``m_i`` the centroid direction of cell ``i``
    taken back to the rig frame. Used to explain a given cell map (e.g. the official one).
    """
    p = np.asarray(positions_mm, dtype=np.float64)
    m = cell_centroid_directions(cell_map, p.shape[0]) @ np.linalg.inv(np.asarray(rig_to_world)).T

    def skew(a: np.ndarray) -> np.ndarray:
        return np.array([[0, -a[2], a[1]], [a[2], 0, -a[0]], [-a[1], a[0], 0]])

    a = np.concatenate([skew(mi) for mi in m])
    b = np.concatenate([skew(mi) @ pi for mi, pi in zip(m, p, strict=True)])
    return np.linalg.lstsq(a, b, rcond=None)[0]
