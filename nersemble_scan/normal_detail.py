"""Normal detail beyond the mesh from shading under the fitted light (docs/nersemble_scan.md, step 6; issue 20).

Pure math: arrays in, arrays out; the ray tests that give the light's visibility are the caller's
(``release._normal_detail``).

Model. Under the fitted environment the diffuse irradiance ``E(n)`` of a texel is smooth in its normal ``n``; to
first order about the mesh normal ``n0``, for a small tilt ``δn`` in the tangent plane

    E(n0 + δn) ≈ E(n0) + ∇_n E · δn,     ∇_n E = Σ_j L_j V_j [n0·ω_j > 0] ω_j Δω_j    (+ the sun's term),

(:func:`irradiance_gradient`). The env fit solved the albedo with the mesh normals, so its albedo carries the
detail's shading: ``log ρ_fit ≈ log ρ + ĝ · δn`` with ``ĝ = ∇_n E / E`` in the tangent frame (per radian). Where
the albedo is locally smooth the **high-pass** of ``log ρ_fit`` (a Gaussian of ``highpass_sigma_m``, normalised over
the domain) is ``ĝ · δn`` plus noise and whatever albedo texture the high-pass lets through. With ``δn = −∇h`` of
a height field ``h`` (integrable by construction) each texel gives one linear equation in ``h``:

    ĝ · ∇h = −b,      b = HP(log ρ_fit),

and ``h`` is the regularised least-squares solution (:func:`solve_height`): data rows weighted by
``w`` (the caller's gate: covered skin, enough views) and a Cauchy reweighting of the residual (pores, moles and
albedo edges are not shading), plus ``smoothness · ‖∇h‖²`` (a ridge on the slopes: where ``ĝ`` is weak or a
direction is unconstrained — a single light constrains only the slope along ``ĝ`` locally — the map stays flat).
The normal map is ``normalize(−∂h/∂T, −∂h/∂B, 1)`` in the scan format's tangent frame (T along +u, B = N × T);
the per-texel confidence is the data's share of the curvature of the objective,
``w |ĝ|² / (w |ĝ|² + smoothness)`` in [0, 1] (0 where no data row: flat).

What it cannot do: tell albedo texture at the detail's own scale from shading (one light; the views' diffuse
shading is view-independent), so albedo texture in the high-pass band becomes false slopes of about
``Δρ/ρ / |ĝ|`` radians; the smoothness weight trades that against the detail it keeps. The view-dependent
(specular) part, which would constrain the normal independently of the albedo, is not used yet.

Units: heights in metres, slopes dimensionless (per metre along the surface), angles in radians; texture arrays
are (N, N, ...) with row 0 at the top (v = 1), columns along +u (docs/scan_format.md, UV convention).
"""

from __future__ import annotations

import logging
import math
from dataclasses import dataclass

import numpy as np
import scipy.sparse as sp
from scipy.ndimage import gaussian_filter
from scipy.sparse.linalg import cg

log = logging.getLogger(__name__)


@dataclass(frozen=True)
class NormalDetailConfig:
    """``highpass_sigma_m``: the shading ratio's high-pass (Gaussian std in metres on the surface; albedo variation
    broader than this stays in the albedo); ``smoothness``: the slope ridge (relative to a data row of unit weight
    and |ĝ| = 1 per radian); ``robust_scale``: the Cauchy scale of the data residual, in units of its median
    absolute deviation; ``passes``: solves (the first unweighted, then reweighted); ``max_slope``: tilts beyond
    this (tan) are clipped; ``min_gradient``: texels whose |ĝ| (per radian) is below this give no data row;
    ``edge_margin_m``: the caller's :func:`edge_gate` margin (albedo edges at the skin mask's border, the point sun's
    hard shadow edge)."""

    highpass_sigma_m: float = 1.5e-3
    smoothness: float = 1.0
    edge_margin_m: float = 2e-3  # no data rows this close to the domain's boundary or the sun's shadow edge
    robust_scale: float = 3.0
    passes: int = 2
    max_slope: float = 0.35
    min_gradient: float = 0.05


@dataclass(frozen=True)
class NormalDetail:
    """``normal_map`` (N, N, 3) float32 unit tangent-space normals (flat (0, 0, 1) outside the domain);
    ``height_m`` (N, N) float32 (0 outside); ``confidence`` (N, N) float32 in [0, 1]; ``log_shading`` (N, N)
    float32 the model's ``ĝ · δn`` of the estimate (the log of the shading the detail adds, for the albedo);
    ``domain_texels`` / ``data_texels`` counts."""

    normal_map: np.ndarray
    height_m: np.ndarray
    confidence: np.ndarray
    log_shading: np.ndarray
    domain_texels: int
    data_texels: int

    def to_json(self) -> dict:
        return {
            "domain_texels": int(self.domain_texels),
            "data_texels": int(self.data_texels),
            "confidence_mean_domain": float(self.confidence[self.confidence > 0].mean())
            if np.any(self.confidence > 0)
            else 0.0,
        }


def irradiance_gradient(
    transfer: np.ndarray,
    cos: np.ndarray,
    light: np.ndarray,
    dirs: np.ndarray,
) -> tuple[np.ndarray, np.ndarray]:
    """Irradiance and its gradient in the normal, per texel, for one channel or the luminance of the light.

    ``transfer`` (M, J) = ``V max(0, n·ω_j) Δω_j`` (``envfit.transfer``), ``cos`` (M, J) = ``n·ω_j``, ``light``
    (J,) radiance per cell, ``dirs`` (J, 3) unit cell directions (same frame as the normals). Returns (E (M,),
    ∇_n E (M, 3)): ``∂E/∂n = Σ_j L_j V_j Δω_j ω_j`` over the cells above the horizon (``V Δω = transfer / cos``)."""
    t = np.asarray(transfer, np.float64)
    c = np.asarray(cos, np.float64)
    lv = np.where(c > 0, t / np.maximum(c, 1e-12), 0.0) * np.asarray(light, np.float64)[None, :]
    return t @ np.asarray(light, np.float64), lv @ np.asarray(dirs, np.float64)


def face_uv_jacobians(vertices_m: np.ndarray, faces: np.ndarray, uvs: np.ndarray) -> np.ndarray:
    """(F, 3, 2) float64: per triangle ``[∂P/∂u, ∂P/∂v]`` in metres per unit of u and v (zero for a degenerate UV
    triangle)."""
    v = np.asarray(vertices_m, np.float64)[faces]
    t = np.asarray(uvs, np.float64)[faces]
    e = np.stack([v[:, 1] - v[:, 0], v[:, 2] - v[:, 0]], axis=2)  # (F, 3, 2)
    d = np.stack([t[:, 1] - t[:, 0], t[:, 2] - t[:, 0]], axis=2)  # (F, 2, 2): columns are the uv edges
    det = d[:, 0, 0] * d[:, 1, 1] - d[:, 0, 1] * d[:, 1, 0]
    ok = np.abs(det) > 1e-14
    inv = np.zeros_like(d)
    inv[ok, 0, 0], inv[ok, 1, 1] = d[ok, 1, 1] / det[ok], d[ok, 0, 0] / det[ok]
    inv[ok, 0, 1], inv[ok, 1, 0] = -d[ok, 0, 1] / det[ok], -d[ok, 1, 0] / det[ok]
    return np.einsum("fcj,fjk->fck", e, inv)


def tangent_frames(normals: np.ndarray, jac_uv: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Per texel the scan format's tangent frame and metric: (T (M, 3), B (M, 3), G (M, 2, 2)) with T = ∂P/∂u made
    orthogonal to the unit normal, B = N × T, and ``G = [[P_u·T, P_u·B], [P_v·T, P_v·B]]`` so that
    ``(∂h/∂u, ∂h/∂v) = G (∂h/∂T, ∂h/∂B)``. ``jac_uv`` (M, 3, 2) = ``[P_u, P_v]`` of each texel's triangle."""
    n = np.asarray(normals, np.float64)
    pu, pv = jac_uv[:, :, 0], jac_uv[:, :, 1]
    t = pu - n * np.sum(pu * n, axis=1, keepdims=True)
    t /= np.maximum(np.linalg.norm(t, axis=1, keepdims=True), 1e-15)
    b = np.cross(n, t)
    g = np.stack(
        [np.stack([np.sum(pu * t, 1), np.sum(pu * b, 1)], 1), np.stack([np.sum(pv * t, 1), np.sum(pv * b, 1)], 1)], 1
    )
    return t, b, g


def highpass(image: np.ndarray, domain: np.ndarray, sigma_px: float) -> np.ndarray:
    """``image − G_σ * image`` with the Gaussian normalised over ``domain`` (N, N) bool (0 outside it)."""
    d = domain.astype(np.float64)
    x = np.where(domain, image, 0.0).astype(np.float64)
    low = gaussian_filter(x, sigma_px, mode="nearest") / np.maximum(gaussian_filter(d, sigma_px, mode="nearest"), 1e-9)
    return np.where(domain, x - low, 0.0)


def edge_gate(domain: np.ndarray, edges_of: tuple[np.ndarray, ...], margin_px: float) -> np.ndarray:
    """(N, N) float64 data gate: 1 on ``domain`` texels at least ``margin_px`` from its boundary and from every
    boundary of the (N, N) bool maps in ``edges_of`` (e.g. where the sun is visible: the model's point-sun shadow edge
    is hard where the capture's is a penumbra, and the ratio there is no normal), else 0."""
    from scipy.ndimage import distance_transform_edt

    ok = distance_transform_edt(domain) >= margin_px
    for m in edges_of:
        inside, outside = m & domain, ~m & domain
        if inside.any() and outside.any():
            ok &= (
                np.minimum(
                    np.where(inside, distance_transform_edt(inside), np.inf),
                    np.where(outside, distance_transform_edt(outside), np.inf),
                )
                >= margin_px
            )
    return ok.astype(np.float64)


def _grid_index(domain: np.ndarray) -> np.ndarray:
    idx = np.full(domain.shape, -1, np.int64)
    idx[domain] = np.arange(int(domain.sum()))
    return idx


def _pairs(idx: np.ndarray, dr: int, dc: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Texels (r, c) in the domain whose neighbour (r + dr, c + dc) is too: (rows, cols, neighbour index)."""
    n0, n1 = idx.shape
    r, c = np.nonzero(idx >= 0)
    rr, cc = r + dr, c + dc
    ok = (rr >= 0) & (rr < n0) & (cc >= 0) & (cc < n1)
    r, c, rr, cc = r[ok], c[ok], rr[ok], cc[ok]
    ok = idx[rr, cc] >= 0
    return r[ok], c[ok], idx[rr[ok], cc[ok]]


def derivative_rows(
    idx: np.ndarray,
    coef_u: np.ndarray,
    coef_v: np.ndarray,
    size_px: int,
) -> tuple[sp.csr_matrix, np.ndarray]:
    """Sparse rows ``coef_u ∂h/∂u + coef_v ∂h/∂v`` (central differences on the N x N grid: one texel is 1/N of u
    and v; row − 1 is +v) for every domain texel whose four neighbours are in the domain; returns (matrix
    (R, K), the rows' texel indices (R,))."""
    n = float(size_px)
    r, c = np.nonzero(idx >= 0)
    n0, n1 = idx.shape
    inner = (r > 0) & (r < n0 - 1) & (c > 0) & (c < n1 - 1)
    r, c = r[inner], c[inner]
    e, w, nn, s = idx[r, c + 1], idx[r, c - 1], idx[r - 1, c], idx[r + 1, c]
    ok = (e >= 0) & (w >= 0) & (nn >= 0) & (s >= 0)
    r, c, e, w, nn, s = r[ok], c[ok], e[ok], w[ok], nn[ok], s[ok]
    cu, cv = coef_u[r, c] * n / 2.0, coef_v[r, c] * n / 2.0
    k = len(r)
    rows = np.repeat(np.arange(k), 4)
    cols = np.stack([e, w, nn, s], 1).ravel()
    vals = np.stack([cu, -cu, cv, -cv], 1).ravel()
    return sp.csr_matrix((vals, (rows, cols)), shape=(k, int((idx >= 0).sum()))), idx[r, c]


def _solve_spd(lhs: sp.csr_matrix, rhs: np.ndarray, x0: np.ndarray) -> np.ndarray:
    """Conjugate gradients with a Jacobi preconditioner (relative tolerance 1e-6, at most 2000 iterations): the
    slopes converge fast; what converges slowly is the height's lowest frequencies, which carry almost no slope."""
    diag = lhs.diagonal()
    pre = sp.diags(1.0 / np.maximum(diag, 1e-30 + 1e-12 * float(diag.max(initial=0.0))))
    x, info = cg(lhs, rhs, x0=x0, rtol=1e-6, maxiter=2000, M=pre)
    if info > 0:
        log.info("normal detail: conjugate gradients stopped after %d iterations (tolerance not reached)", info)
    return x


def solve_height(
    grad_dir: np.ndarray,
    target: np.ndarray,
    weights: np.ndarray,
    metric: np.ndarray,
    domain: np.ndarray,
    smoothness: float,
    robust_scale: float = 3.0,
    passes: int = 2,
) -> tuple[np.ndarray, np.ndarray]:
    """Regularised least squares for a height field ``h`` (metres) on ``domain`` (N, N) bool.

    Data rows: ``weights (ĝ · ∇h + target)`` with ``grad_dir`` (N, N, 2) = ĝ in the tangent frame (per radian),
    ``target`` (N, N) = b, ``weights`` (N, N) ≥ 0, ``metric`` (N, N, 2, 2) = G of :func:`tangent_frames` (so
    ``∇h = G⁻¹ (∂h/∂u, ∂h/∂v)``). Regulariser: ``smoothness`` × the squared forward differences of h per metre
    (u and v steps, their lengths |P_u|/N, |P_v|/N), plus a 1e-9 ridge on h (its constant is free). Passes after
    the first reweight the data rows by Cauchy on the residual (scale ``robust_scale`` × its MAD). Returns
    (h (N, N), the final data weights (N, N))."""
    n = domain.shape[0]
    idx = _grid_index(domain)
    k = int(domain.sum())
    det = metric[..., 0, 0] * metric[..., 1, 1] - metric[..., 0, 1] * metric[..., 1, 0]
    safe = np.where(np.abs(det) > 1e-18, det, np.inf)
    inv_t = (
        np.stack(
            [
                np.stack([metric[..., 1, 1], -metric[..., 1, 0]], -1),
                np.stack([-metric[..., 0, 1], metric[..., 0, 0]], -1),
            ],
            -2,
        )
        / safe[..., None, None]
    )
    # ĝ · G⁻¹ (h_u, h_v) = (G⁻ᵀ ĝ) · (h_u, h_v)
    coef = np.einsum("...ij,...j->...i", inv_t, grad_dir)
    a_data, tex = derivative_rows(idx, coef[..., 0], coef[..., 1], n)
    rr, cc = np.nonzero(domain)
    y = -target[rr, cc][tex]
    w0 = weights[rr, cc][tex]
    reg = []
    for dr, dc, axis in ((0, 1, 0), (-1, 0, 1)):  # +u (next column) and +v (previous row)
        r, c, j = _pairs(idx, dr, dc)
        step = np.linalg.norm(metric[r, c, axis, :], axis=-1) / n  # metres per texel along that axis
        inv = 1.0 / np.maximum(step, 1e-9)
        i = idx[r, c]
        m = len(i)
        reg.append(sp.csr_matrix((np.r_[-inv, inv], (np.r_[np.arange(m), np.arange(m)], np.r_[i, j])), shape=(m, k)))
    a_reg = sp.vstack(reg).tocsr()
    scale2 = float(np.median(np.concatenate([np.abs(x.data) for x in reg]))) ** 2 if k else 1.0
    lhs_reg = smoothness * (a_reg.T @ a_reg) + 1e-9 * scale2 * sp.identity(k, format="csr")
    w = w0.copy()
    h = np.zeros(k)
    for p in range(max(1, passes)):
        aw = sp.diags(w) @ a_data
        lhs = (aw.T @ a_data + lhs_reg).tocsr()
        h = _solve_spd(lhs, aw.T @ y, h)
        if p + 1 < passes:
            res = a_data @ h - y
            mad = float(np.median(np.abs(res[w0 > 0]))) if np.any(w0 > 0) else 0.0
            if mad <= 0:
                break
            w = w0 / (1.0 + (res / (robust_scale * 1.4826 * mad)) ** 2)
    out = np.zeros(domain.shape)
    out[domain] = h
    wimg = np.zeros(domain.shape)
    wimg[rr[tex], cc[tex]] = w
    return out, wimg


def height_to_normals(
    height_m: np.ndarray,
    metric: np.ndarray,
    domain: np.ndarray,
    max_slope: float,
) -> tuple[np.ndarray, np.ndarray]:
    """Tangent-space normals (N, N, 3) and slopes (N, N, 2) = (∂h/∂T, ∂h/∂B) of a height field (central differences
    where both neighbours are in ``domain``, else 0: flat), the slope clipped to ``max_slope`` in length."""
    n = height_m.shape[0]
    h = np.where(domain, height_m, 0.0)
    d = domain
    hu = np.zeros_like(h)
    hv = np.zeros_like(h)
    both_u = d[:, 2:] & d[:, :-2] & d[:, 1:-1]
    hu[:, 1:-1] = np.where(both_u, (h[:, 2:] - h[:, :-2]) * n / 2.0, 0.0)
    both_v = d[:-2, :] & d[2:, :] & d[1:-1, :]
    hv[1:-1, :] = np.where(both_v, (h[:-2, :] - h[2:, :]) * n / 2.0, 0.0)
    det = metric[..., 0, 0] * metric[..., 1, 1] - metric[..., 0, 1] * metric[..., 1, 0]
    safe = np.where(np.abs(det) > 1e-18, det, np.inf)
    gt = (metric[..., 1, 1] * hu - metric[..., 0, 1] * hv) / safe
    gb = (-metric[..., 1, 0] * hu + metric[..., 0, 0] * hv) / safe
    slope = np.stack([gt, gb], -1)
    length = np.linalg.norm(slope, axis=-1, keepdims=True)
    slope = slope * np.minimum(1.0, max_slope / np.maximum(length, 1e-15))
    nrm = np.concatenate([-slope, np.ones(h.shape + (1,))], -1)
    return (nrm / np.linalg.norm(nrm, axis=-1, keepdims=True)).astype(np.float32), slope


def estimate_normal_detail(
    log_albedo: np.ndarray,
    grad_dir: np.ndarray,
    metric: np.ndarray,
    domain: np.ndarray,
    data_weight: np.ndarray,
    texel_m: float,
    config: NormalDetailConfig | None = None,
) -> NormalDetail:
    """Normal detail from the shading left in the albedo (module docstring).

    ``log_albedo`` (N, N): log luminance of the albedo solved with the mesh normals; ``grad_dir`` (N, N, 2): ĝ =
    ∇_n E / E in the tangent frame (T, B), per radian; ``metric`` (N, N, 2, 2): G of :func:`tangent_frames`;
    ``domain`` (N, N) bool: texels that may carry detail (covered skin); ``data_weight`` (N, N) ≥ 0: the gate (0:
    no data row, e.g. too few views); ``texel_m``: the texels' typical size on the surface (metres), which turns
    ``highpass_sigma_m`` into texels."""
    cfg = config or NormalDetailConfig()
    n = domain.shape[0]
    g_len = np.linalg.norm(grad_dir, axis=-1)
    weight = np.where(domain & (g_len >= cfg.min_gradient), np.maximum(data_weight, 0.0), 0.0)
    flat = np.zeros((n, n, 3), np.float32)
    flat[..., 2] = 1.0
    if int(domain.sum()) < 16 or not np.any(weight > 0):
        zero = np.zeros((n, n), np.float32)
        return NormalDetail(flat, zero, zero, zero, int(domain.sum()), 0)
    sigma_px = max(cfg.highpass_sigma_m / max(texel_m, 1e-12), 0.5)
    b = highpass(np.where(domain, log_albedo, 0.0), domain, sigma_px)
    h, w_final = solve_height(grad_dir, b, weight, metric, domain, cfg.smoothness, cfg.robust_scale, cfg.passes)
    normals, slope = height_to_normals(h, metric, domain, cfg.max_slope)
    normals = np.where(domain[..., None], normals, flat)
    shading = np.where(domain, -np.sum(grad_dir * slope, axis=-1), 0.0)
    k = w_final * g_len**2
    confidence = np.where(w_final > 0, k / (k + cfg.smoothness), 0.0)
    log.info(
        "normal detail: %d domain texels, %d data rows, median slope %.2f°, high-pass %.1f px",
        int(domain.sum()),
        int((w_final > 0).sum()),
        math.degrees(float(np.median(np.linalg.norm(slope[domain], axis=-1)))),
        sigma_px,
    )
    return NormalDetail(
        normals.astype(np.float32),
        h.astype(np.float32),
        confidence.astype(np.float32),
        shading.astype(np.float32),
        int(domain.sum()),
        int((w_final > 0).sum()),
    )
