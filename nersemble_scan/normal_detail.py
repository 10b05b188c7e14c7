"""Normal detail beyond the mesh from the diffuse shading and the views' highlights under the fitted light
(docs/nersemble_scan.md, "Normal detail"; issue 20).

Pure math: arrays in, arrays out; the ray tests that give the light's visibility are the caller's
(``release.normal_inputs``).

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
``c / (c + smoothness)`` with ``c = w |ĝ|² + Σ_v w_v |g_v|²`` in [0, 1] (0 where no data row: flat).

The diffuse rows cannot tell albedo texture at the detail's own scale from shading (one light; the views' diffuse
shading is view-independent), so albedo texture in the high-pass band becomes false slopes of about
``Δρ/ρ / |ĝ|`` radians, and one light constrains only the slope along ĝ. **Highlights** (:class:`SpecularRows`,
:func:`specular_rows`): each observation is ``I_v = ρ E(n)/π + k_s S_v(n)`` (the specular stage's k_s, roughness
and the light its lobe was fitted with); the deviations from the views' weighted mean drop ``ρ E`` exactly, and
linearised in the tilt (:func:`lobe_and_gradient`) each view gives ``k_s (∇S_v − ∇S̄) · ∇h = k_s (S_v − S̄) −
(I_v − Ī)`` (over Ī). The views' half vectors differ, so the rows of one texel constrain both slope directions, and
none depends on the albedo. Their targets are high-passed like the albedo (:func:`highpass_rows`); they are weighed
against the diffuse rows by the two kinds' measured residual spread (the highlight rows' as a function of |g|,
:func:`solve_height`), then Cauchy-reweighted like them.

**The albedo** the release writes is the fit's divided, per colour channel, by the irradiance ratio the estimated
detail gives under the fitted light, ``E_c(n̂) / E_c(n0)`` (:func:`irradiance_ratio`, exact up to light cells that
cross the texel's horizon), so the scan rendered with the detail normals under the capture's light gives back the
observations and the relief's shading leaves the albedo to the extent the normal map holds it. The luminance
``exp(ĝ · δn)`` used before differs from it by the light's colour (a warm sun and a blue sky shade the same
relief differently per channel) and at second order in the tilt.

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

from renderers.material import smith_g1

log = logging.getLogger(__name__)


@dataclass(frozen=True)
class NormalDetailConfig:
    """``highpass_sigma_m``: the shading ratio's high-pass (Gaussian std in metres on the surface; albedo variation
    broader than this stays in the albedo); ``smoothness``: the slope ridge (relative to a data row of unit weight
    and |ĝ| = 1 per radian); ``robust_scale``: the Cauchy scale of the data residual, in units of its median
    absolute deviation; ``passes``: solves (the first unweighted, then reweighted); ``max_slope``: tilts beyond
    this (tan) are clipped; ``min_gradient``: texels whose |ĝ| (per radian) is below this give no data row;
    ``edge_margin_m``: the caller's :func:`edge_gate` margin (albedo edges at the skin mask's border, the point sun's
    hard shadow edge); ``specular``: use the views' highlights (:class:`SpecularRows`, when the caller gives them);
    ``specular_weight``: a factor on their weight (1: each kind of row weighed by its measured noise,
    :func:`solve_height`); ``specular_highpass``: the highlight rows'
    targets high-passed per view like the albedo (the mesh is right above ``highpass_sigma_m``; what the lobe model
    gets wrong there — the light's distribution, the regional k_s — is smooth and would integrate to false tilt);
    ``noise_per_view``: the highlight rows' noise model measured per view, not over all views (:func:`_balance`;
    nrm23); ``highlight_roughness_scale``: the highlight rows' lobe roughness is the specular fit's times this (the
    rows' slopes come out better from a lobe a little wider than the one the fit finds; docs/nersemble_scan.md
    "Censored, kept or dropped", cens24)."""

    highpass_sigma_m: float = 1.5e-3
    smoothness: float = 0.5
    edge_margin_m: float = 2e-3  # no data rows this close to the domain's boundary or the sun's shadow edge
    robust_scale: float = 3.0
    passes: int = 2
    max_slope: float = 0.35
    min_gradient: float = 0.05
    specular: bool = True
    specular_highpass: bool = True
    specular_weight: float = 1.0
    noise_per_view: bool = True
    highlight_roughness_scale: float = 1.1

    def __post_init__(self) -> None:
        if not 0.5 <= self.highlight_roughness_scale <= 2.0:
            raise ValueError(f"highlight_roughness_scale {self.highlight_roughness_scale}: within [0.5, 2]")


@dataclass(frozen=True)
class NormalDetail:
    """``normal_map`` (N, N, 3) float32 unit tangent-space normals (flat (0, 0, 1) outside the domain);
    ``height_m`` (N, N) float32 (0 outside); ``confidence`` (N, N) float32 in [0, 1]; ``log_shading`` (N, N)
    float32 the model's ``ĝ · δn`` of the estimate (the log of the luminance shading the detail adds, linearised);
    ``shading_ratio`` (N, N, 3) float32 ``E_c(n̂) / E_c(n0)`` per colour channel (:func:`irradiance_ratio`: what the
    albedo is divided by so that the released albedo under the detail normals gives back the observations; 1
    outside the domain); ``domain_texels`` / ``data_texels`` counts; ``ratio_clamped_texels``: domain texels whose
    ratio the bounds of :func:`irradiance_ratio` moved (or that were NaN)."""

    normal_map: np.ndarray
    height_m: np.ndarray
    confidence: np.ndarray
    log_shading: np.ndarray
    shading_ratio: np.ndarray
    domain_texels: int
    data_texels: int
    ratio_clamped_texels: int = 0

    def to_json(self) -> dict:
        return {
            "domain_texels": int(self.domain_texels),
            "data_texels": int(self.data_texels),
            "ratio_clamped_texels": int(self.ratio_clamped_texels),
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
    """Irradiance and its gradient in the normal, per texel, for one channel or the luminance of the light, or for
    each of C channels.

    ``transfer`` (M, J) = ``V max(0, n·ω_j) Δω_j`` (``envfit.transfer``), ``cos`` (M, J) = ``n·ω_j``, ``light``
    (J,) or (J, C) radiance per cell, ``dirs`` (J, 3) unit cell directions (same frame as the normals). Returns (E
    (M,), ∇_n E (M, 3)), or (M, C) and (M, C, 3) per channel: ``∂E/∂n = Σ_j L_j V_j Δω_j ω_j`` over the cells
    above the horizon (``V Δω = transfer / cos``)."""
    t = np.asarray(transfer, np.float64)
    c = np.asarray(cos, np.float64)
    light = np.asarray(light, np.float64)
    d = np.asarray(dirs, np.float64)
    vd = np.where(c > 0, t / np.maximum(c, 1e-12), 0.0)  # V Δω
    if light.ndim == 1:
        return t @ light, (vd * light[None, :]) @ d
    weighted = (light[:, :, None] * d[:, None, :]).reshape(len(d), -1)  # (J, C·3)
    return t @ light, (vd @ weighted).reshape(len(t), light.shape[1], 3)


RATIO_BOUNDS = (0.5, 2.0)  # irradiance_ratio: each channel's ratio (and the luminance's) stays within these
RATIO_CHANNEL_FACTOR = 1.25  # irradiance_ratio: each channel's ratio within this factor of the luminance's


def irradiance_ratio(
    grad_tb: np.ndarray,
    slope: np.ndarray,
    grad_ref: np.ndarray | None = None,
    bounds: tuple[float, float] = RATIO_BOUNDS,
    channel_factor: float = RATIO_CHANNEL_FACTOR,
) -> tuple[np.ndarray, np.ndarray]:
    """``E(n̂) / E(n0)`` per texel and channel for the detail normal ``n̂ = normalize(n0 − s_T T − s_B B)`` of the
    slopes ``slope`` (..., 2) = (∂h/∂T, ∂h/∂B), from ``grad_tb`` (..., C, 2) = ``∇_n E_c / E_c`` in the tangent
    frame (per radian; :func:`irradiance_gradient`). Exact while no light cell crosses the texel's horizon (the
    visibility is the mesh's, a geometric term the shading normal does not change): ``n̂ · ω = (n0 · ω − s · ω_TB) /
    √(1 + |s|²)`` for every direction, so ``E_c(n̂) = (E_c(n0) − ∇E_c · s) / √(1 + |s|²)``.

    Bounded (the linear model is beyond its range where a tilt turns a texel toward or away from most of its light,
    near the sun's terminator, where |ĝ| grows without bound): the luminance's ratio (from ``grad_ref`` (..., 2),
    the luminance ĝ; None: the channels' mean gradient) within ``bounds``, and each channel's within ``bounds`` and
    within ``channel_factor`` of the bounded luminance ratio, so a clamp changes the albedo's brightness by at most
    2× and its hue by at most the factor (1.25: the channels' ratios differ by ``(ĝ_c − ĝ) · s``; the tests' warm
    sun over a blue sky gives |ĝ_c − ĝ| up to 0.67 per radian (blue), so log 1.25 = 0.22 admits slopes up to 0.33
    along ĝ, about ``max_slope``, before a clamp). NaN (a NaN gradient or slope) falls back to 1. Returns (ratio (..., C),
    clamped (...) bool: a channel was moved by the bounds or was NaN)."""
    s = np.asarray(slope, np.float64)
    g = np.asarray(grad_tb, np.float64)
    g_ref = np.mean(g, axis=-2) if grad_ref is None else np.asarray(grad_ref, np.float64)
    norm = 1.0 / np.sqrt(1.0 + np.sum(s * s, -1))
    raw = (1.0 - np.einsum("...ci,...i->...c", g, s)) * norm[..., None]
    lo, hi = bounds
    ref = np.fmin(np.fmax(np.nan_to_num((1.0 - np.sum(g_ref * s, -1)) * norm, nan=1.0), lo), hi)[..., None]
    ratio = np.fmin(np.fmax(np.nan_to_num(raw, nan=1.0), np.fmax(lo, ref / channel_factor)),
                    np.fmin(hi, ref * channel_factor))  # fmt: skip
    return ratio, np.any(ratio != raw, axis=-1)


@dataclass(frozen=True)
class SpecularRows:
    """The views' highlights as rows on the slope, per domain texel (K, in the row-major order of the domain
    image) and view (V): ``grad`` (V, K, 2) float32 ``g_v = k_s (∇S_v − ∇S̄) / Ī`` in the tangent frame (T, B), per
    radian; ``target`` (V, K) float32 ``y_v = (k_s (S_v − S̄) − (I_v − Ī)) / Ī``; ``weight`` (V, K) float32
    ``w̃_v n_eff`` (0: no row). The row is ``g_v · ∇h = y_v`` (:func:`specular_rows`)."""

    grad: np.ndarray
    target: np.ndarray
    weight: np.ndarray


def lobe_and_gradient(
    vis_domega: np.ndarray,
    dirs: np.ndarray,
    sky: np.ndarray,
    normals: np.ndarray,
    wo: np.ndarray,
    roughness: float,
    extra_a2: np.ndarray | float = 0.0,
    sun_dir: np.ndarray | None = None,
    sun_vis: np.ndarray | None = None,
    sun_irradiance: float = 0.0,
) -> tuple[np.ndarray, np.ndarray]:
    """The renderers' GGX lobe per unit k_s seen from each view and its gradient in the normal, per texel.

    ``S = Σ_j L_j V_j Δω_j D(n·h_j) G1(n·ω_j) G1(n·ω_o) / (4 n·ω_o)`` (+ the sun: ``E_sun V_sun D G1 G1 / (4 n·ω_o)``;
    the same lobe as ``specular.lobe_signal``, α² = roughness⁴ + ``extra_a2``). ``vis_domega`` (c, J) = V_j Δω_j
    (0 where occluded), ``dirs`` (J, 3), ``sky`` (J,) radiance, ``normals`` (c, 3) unit, ``wo`` (V, c, 3) unit
    directions to the views, ``extra_a2`` scalar or (V, c). Gradient: ``∂S/∂n = Σ_j A_j D'_j (ω_j + ω_o) / |ω_j + ω_o|
    − S ω_o / (n·ω_o)`` (the half vector's cosine and the 1 / cos θ_o factor; the Smith terms and the horizon are
    held fixed — they vary slowly next to the lobe). Returns (S (V, c), ∂S/∂n (V, c, 3)), zero where ``n·ω_o ≤ 0``;
    the sky's part in float32."""
    a2_r = float(roughness) ** 4
    nv, c = wo.shape[0], len(normals)
    extra = np.broadcast_to(np.asarray(extra_a2, np.float64), (nv, c))
    cos_i = (normals @ dirs.T).astype(np.float32)
    base = np.where(cos_i > 0, vis_domega, 0.0).astype(np.float32) * sky.astype(np.float32)[None, :]
    base *= smith_g1(np.maximum(cos_i, 1e-4), a2_r).astype(np.float32)
    dirs32 = dirs.astype(np.float32)
    cs = None
    if sun_dir is not None and sun_vis is not None:
        cs = normals @ sun_dir
        sun_base = np.where(cs > 0, sun_vis, 0.0) * sun_irradiance * smith_g1(np.maximum(cs, 1e-4), a2_r)
    s_out, g_out = np.zeros((nv, c)), np.zeros((nv, c, 3))
    for v in range(nv):
        # only the texels the view sees: where n·ω_o ≤ 0 the lobe is 0, and the half vector's cosine written as
        # (n·ω_j + n·ω_o) / |ω_j + ω_o| is n·h only with the true n·ω_o — a clamped one gives values beyond 1, up to
        # GGX's pole 1 / √(1 − α²), where the lobe divides by zero
        f = np.flatnonzero(np.sum(normals * wo[v], 1) > 1e-3)
        if not len(f):
            continue
        w = wo[v][f]
        co = np.sum(normals[f] * w, 1)
        a2 = a2_r + extra[v][f]
        amp_o = smith_g1(co, a2_r) / (4.0 * co)
        length = np.sqrt(np.maximum(2.0 + 2.0 * (w.astype(np.float32) @ dirs32.T), 1e-8))
        # n·h ≤ 1 (a rounding above it where ω_j ≈ −ω_o, a cell below the horizon: no light there)
        cos_h = np.minimum((cos_i[f] + co.astype(np.float32)[:, None]) / length, np.float32(1.0))
        a2c = a2.astype(np.float32)[:, None]
        r = 1.0 / (cos_h * cos_h * (a2c - 1.0) + 1.0)
        r2 = r * r
        amp = base[f] * (amp_o.astype(np.float32) / np.float32(math.pi))[:, None]
        s = np.sum(amp * r2, 1, dtype=np.float64) * a2
        bj = amp * (cos_h * r2 * r / length)
        bj *= -4.0 * a2c * (a2c - 1.0)
        g = bj @ dirs32 + w * np.sum(bj, 1, dtype=np.float64)[:, None]
        if cs is not None:
            ls = math.sqrt(2.0) * np.sqrt(np.maximum(1.0 + w @ sun_dir, 1e-8))
            chs = np.minimum((cs[f] + co) / ls, 1.0)
            rs = 1.0 / (chs * chs * (a2 - 1.0) + 1.0)
            ampl = sun_base[f] * amp_o / math.pi
            s = s + ampl * a2 * rs * rs
            bs = ampl * (-4.0 * a2 * (a2 - 1.0)) * chs * rs**3 / ls
            g = g + bs[:, None] * (sun_dir[None, :] + w)
        s_out[v, f], g_out[v, f] = s, g - s[:, None] * w / co[:, None]
    return s_out, g_out


def specular_rows(
    lobe: np.ndarray,
    lobe_grad_tb: np.ndarray,
    values: np.ndarray,
    weights: np.ndarray,
    k_s: np.ndarray,
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The rows of :class:`SpecularRows` for a set of texels from the views' lobe and observations.

    ``lobe`` (V, c) = S_v, ``lobe_grad_tb`` (V, c, 2) = ∂S_v/∂n along (T, B), ``values`` (V, c) the observations'
    luminance, ``weights`` (V, c) ≥ 0 the samples' weights, ``k_s`` (c,). Each observation is
    ``I_v = ρ E(n) / π + k_s S_v(n)``; ``E`` does not depend on the view, so the deviations from the weighted mean
    over the views take out the albedo and the diffuse shading entirely: ``I_v − Ī = k_s (S_v − S̄)(n)``, and to first
    order in the tilt ``δn = −∇h``: ``k_s (∇S_v − ∇S̄) · ∇h = k_s (S_v − S̄) − (I_v − Ī)``, divided by Ī (relative
    units, so the rows' noise is the observations' relative noise). Texels with fewer than two views: no rows."""
    w = np.asarray(weights, np.float64)
    wsum = w.sum(0)
    ok = ((w > 0).sum(0) >= 2) & (wsum > 0)
    wt = w / np.maximum(wsum, 1e-12)[None]
    i_bar = np.sum(wt * values, 0)
    s_bar = np.sum(wt * lobe, 0)
    g_bar = np.einsum("vc,vci->ci", wt, lobe_grad_tb)
    inv = np.where(ok & (i_bar > 1e-6), 1.0 / np.maximum(i_bar, 1e-6), 0.0)
    grad = (k_s * inv)[None, :, None] * (lobe_grad_tb - g_bar[None])
    target = (k_s[None] * (lobe - s_bar[None]) - (values - i_bar[None])) * inv[None]
    n_eff = wsum**2 / np.maximum((w * w).sum(0), 1e-20)
    weight = np.where(ok[None] & (inv[None] > 0), wt * n_eff[None], 0.0)
    return grad.astype(np.float32), target.astype(np.float32), weight.astype(np.float32)


def highpass_rows(rows: SpecularRows, domain: np.ndarray, sigma_px: float) -> SpecularRows:
    """The rows with each view's target high-passed over the texels where that view has a row (a Gaussian of
    ``sigma_px`` normalised by the rows' weights, as :func:`highpass`)."""
    rr, cc = np.nonzero(domain)
    target = np.zeros_like(rows.target)
    img_w, img_y = np.zeros(domain.shape), np.zeros(domain.shape)
    for v in range(rows.target.shape[0]):
        img_w[rr, cc] = rows.weight[v]
        img_y[rr, cc] = rows.weight[v] * rows.target[v]
        low = gaussian_filter(img_y, sigma_px, mode="nearest") / np.maximum(
            gaussian_filter(img_w, sigma_px, mode="nearest"), 1e-12
        )
        target[v] = np.where(rows.weight[v] > 0, rows.target[v] - low[rr, cc], 0.0)
    return SpecularRows(rows.grad, target.astype(np.float32), rows.weight)


@dataclass(frozen=True)
class NormalInputs:
    """What :func:`estimate_normal_detail` reads, as one object (the release builds it; bench/bench_normal_detail.py
    saves it and solves on it again): the diffuse rows' images, the gate, the texel size and the highlight rows;
    ``grad_rgb`` (N, N, 3, 2): ``∇_n E_c / E_c`` per colour channel (for the albedo's :func:`irradiance_ratio`;
    None: the luminance ``grad_dir`` for every channel)."""

    log_albedo: np.ndarray
    grad_dir: np.ndarray
    metric: np.ndarray
    domain: np.ndarray
    data_weight: np.ndarray
    texel_m: float
    specular: SpecularRows | None = None
    grad_rgb: np.ndarray | None = None

    def to_arrays(self) -> dict[str, np.ndarray]:
        out = {
            "log_albedo": self.log_albedo,
            "grad_dir": self.grad_dir,
            "metric": self.metric,
            "domain": self.domain,
            "data_weight": self.data_weight,
            "texel_m": np.asarray(self.texel_m),
        }
        if self.specular is not None:
            out.update(spec_grad=self.specular.grad, spec_target=self.specular.target, spec_weight=self.specular.weight)
        if self.grad_rgb is not None:
            out["grad_rgb"] = self.grad_rgb
        return out

    @classmethod
    def from_arrays(cls, a: dict[str, np.ndarray]) -> NormalInputs:
        spec = SpecularRows(a["spec_grad"], a["spec_target"], a["spec_weight"]) if "spec_grad" in a else None
        return cls(
            a["log_albedo"],
            a["grad_dir"],
            a["metric"],
            a["domain"],
            a["data_weight"],
            float(a["texel_m"]),
            spec,
            a.get("grad_rgb"),
        )

    def estimate(self, config: NormalDetailConfig | None = None) -> NormalDetail:
        return estimate_normal_detail(
            self.log_albedo,
            self.grad_dir,
            self.metric,
            self.domain,
            self.data_weight,
            self.texel_m,
            config,
            self.specular,
            self.grad_rgb,
        )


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


def edge_gate(
    domain: np.ndarray,
    edges_of: tuple[np.ndarray, ...],
    margin_px: float,
    border: bool = True,
) -> np.ndarray:
    """(N, N) float64 data gate: 1 on ``domain`` texels at least ``margin_px`` from its boundary (``border``: the
    albedo edges of brows, eyes, lips, which only the diffuse rows see) and from every boundary of the (N, N) bool
    maps in ``edges_of`` (e.g. where the sun is visible: the model's point-sun shadow edge is hard where the
    capture's is a penumbra, and the ratio there is no normal), else 0."""
    from scipy.ndimage import distance_transform_edt

    ok = distance_transform_edt(domain) >= margin_px if border else domain.copy()
    for m in edges_of:
        inside, outside = m & domain, ~m & domain
        if inside.any() and outside.any():
            # the distance of each texel to the nearest texel of the other side of the edge (not to the domain's
            # border, which ``border`` handles)
            ok &= (
                np.where(inside, distance_transform_edt(~outside), distance_transform_edt(~inside)) >= margin_px
            ) | ~domain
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


def _cauchy(res: np.ndarray, w0: np.ndarray, robust_scale: float) -> np.ndarray:
    """``w0 / (1 + (r / (robust_scale · 1.4826 · MAD))²)`` with the MAD over the rows of positive weight."""
    live = w0 > 0
    mad = float(np.median(np.abs(res[live]))) if np.any(live) else 0.0
    if mad <= 0:
        return w0
    return w0 / (1.0 + (res / (robust_scale * 1.4826 * mad)) ** 2)


def _noise_fit(res: np.ndarray, live: np.ndarray, g_len: np.ndarray) -> tuple[float, float] | None:
    """``σ² = a + b |g|²`` fitted to the squared robust spread (1.4826 MAD) of the residuals ``res`` of the rows
    ``live`` in 8 quantile bins of their gradient's length ``g_len`` (``a``: the observations' noise; ``b |g|²``: what
    grows with the gradient — the linearisation and a wrong gain multiply the slope); ``a`` at least 1e-3 of the
    largest bin's. None with fewer than ~90 rows (no bin of more than 10), or when every bin's spread is 0 (σ² = 0:
    infinite weights)."""
    gl, rs = g_len[live], np.abs(res[live])
    if not len(gl):
        return None
    edges = np.quantile(gl, np.linspace(0.0, 1.0, 9))
    x, y = [], []
    for lo, hi in zip(edges[:-1], edges[1:], strict=True):
        m = (gl >= lo) & (gl <= hi)
        if m.sum() > 10:
            x.append(float(np.median(gl[m])) ** 2)
            y.append((1.4826 * float(np.median(rs[m]))) ** 2)
    if not y or max(y) <= 0.0:
        return None
    a_mat = np.c_[np.ones(len(x)), x]
    a, b = np.maximum(np.linalg.lstsq(a_mat, np.asarray(y), rcond=None)[0], 0.0) if len(x) >= 2 else (max(y), 0.0)
    return max(float(a), 1e-3 * max(y)), float(b)


def _balance(
    res_d: np.ndarray,
    live_d: np.ndarray,
    res_s: np.ndarray,
    live_s: np.ndarray,
    g_len: np.ndarray,
    per_view: bool = False,
) -> np.ndarray:
    """Per highlight row (``res_s`` (V, R)) ``σ_d² / σ_s²(|g|)``: the diffuse rows' noise (1.4826 MAD of their
    residuals) over the highlight rows' noise measured as a function of their gradient's length (:func:`_noise_fit`),
    over all views, or (``per_view``) for each view on its own rows: the views' noise differs (their footprint,
    their angle to the surface, how right the lobe's light is for their half vectors; 0.036–0.13 at the truth's
    slopes on the half-resolution fixtures). A view with no fit of its own (too few rows, or a spread of 0) takes the
    pooled fit over all views; 1 where either kind has no rows, or the pooled rows too have no fit."""
    out = np.ones_like(res_s)
    if not np.any(live_d) or not np.any(live_s):
        return out
    sd2 = (1.4826 * float(np.median(np.abs(res_d[live_d])))) ** 2
    pooled = _noise_fit(res_s, live_s, g_len)
    if pooled is None:
        return out
    for sl in [slice(v, v + 1) for v in range(len(res_s))] if per_view else [slice(None)]:
        fit = (_noise_fit(res_s[sl], live_s[sl], g_len[sl]) if per_view else None) or pooled
        out[sl] = sd2 / (fit[0] + fit[1] * g_len[sl] ** 2)
    return out


def solve_height(
    grad_dir: np.ndarray,
    target: np.ndarray,
    weights: np.ndarray,
    metric: np.ndarray,
    domain: np.ndarray,
    smoothness: float,
    robust_scale: float = 3.0,
    passes: int = 2,
    specular: SpecularRows | None = None,
    specular_weight: float = 1.0,
    noise_per_view: bool = True,
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Regularised least squares for a height field ``h`` (metres) on ``domain`` (N, N) bool.

    Diffuse rows: ``weights (ĝ · ∇h + target)`` with ``grad_dir`` (N, N, 2) = ĝ in the tangent frame (per radian),
    ``target`` (N, N) = b, ``weights`` (N, N) ≥ 0, ``metric`` (N, N, 2, 2) = G of :func:`tangent_frames` (so
    ``∇h = G⁻¹ (∂h/∂u, ∂h/∂v)``). Highlight rows (``specular``, per domain texel and view): ``weight (g_v · ∇h −
    y_v)`` times ``specular_weight · (σ_d / σ_s)²``, the two kinds' robust spreads (1.4826 MAD) of the targets in the
    first pass and of the residuals after it — each kind weighed by its own measured noise, so the diffuse rows keep
    unit weight and ``smoothness`` its meaning (``noise_per_view``: the highlight rows' noise measured per view). Regulariser: ``smoothness`` × the squared forward differences of h per metre (u and
    v steps, their lengths |P_u|/N, |P_v|/N), plus a 1e-9 ridge on h (its constant is free). The rows of one texel
    enter the normal equations as a 2 x 2 tensor on its slope (``Σ w g gᵀ``), so two views with different half
    vectors constrain both slope directions. Passes after the first reweight each row by Cauchy on its residual
    (scale ``robust_scale`` × the MAD of its kind). Returns (h (N, N), the final diffuse weights (N, N), the data's
    curvature on the slope ``tr Σ w g gᵀ`` (N, N))."""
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
    )  # G⁻ᵀ
    one, zero = np.ones(domain.shape), np.zeros(domain.shape)
    d_u, tex = derivative_rows(idx, one, zero, n)  # ∂h/∂u at the texels ``tex`` (domain index)
    d_v, _ = derivative_rows(idx, zero, one, n)
    rr, cc = np.nonzero(domain)
    git = inv_t[rr, cc][tex]  # (R, 2, 2) G⁻ᵀ of each row's texel
    g_d = grad_dir[rr, cc][tex]
    y_d = -target[rr, cc][tex]
    w0 = weights[rr, cc][tex]
    if specular is not None:
        g_s = specular.grad[:, tex].astype(np.float64)
        y_s = specular.target[:, tex].astype(np.float64)
        ws_base = specular.weight[:, tex].astype(np.float64)
        live_s = ws_base > 0
        g_len_s = np.linalg.norm(g_s, axis=-1)
        ws0 = ws_base * float(specular_weight) * _balance(y_d, w0 > 0, y_s, live_s, g_len_s, noise_per_view)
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
    ws = ws0.copy() if specular is not None else None
    h = np.zeros(k)
    for p in range(max(1, passes)):
        tensor = w[:, None, None] * g_d[:, :, None] * g_d[:, None, :]
        vec = (w * y_d)[:, None] * g_d
        if ws is not None:
            tensor = tensor + np.einsum("vr,vri,vrj->rij", ws, g_s, g_s)
            vec = vec + np.einsum("vr,vri->ri", ws * y_s, g_s)
        # in (h_u, h_v): G⁻ᵀ M G⁻¹ and G⁻ᵀ B
        t_uv = np.einsum("rij,rjk,rlk->ril", git, tensor, git)
        b_uv = np.einsum("rij,rj->ri", git, vec)
        lhs = (
            d_u.T @ sp.diags(t_uv[:, 0, 0]) @ d_u
            + d_u.T @ sp.diags(t_uv[:, 0, 1]) @ d_v
            + d_v.T @ sp.diags(t_uv[:, 1, 0]) @ d_u
            + d_v.T @ sp.diags(t_uv[:, 1, 1]) @ d_v
            + lhs_reg
        ).tocsr()
        h = _solve_spd(lhs, d_u.T @ b_uv[:, 0] + d_v.T @ b_uv[:, 1], h)
        if p + 1 < passes:
            slope = np.einsum("rji,rj->ri", git, np.stack([d_u @ h, d_v @ h], 1))  # G⁻¹ (h_u, h_v)
            res_d = np.sum(g_d * slope, 1) - y_d
            w = _cauchy(res_d, w0, robust_scale)
            if ws is not None:
                res_s = np.einsum("vri,ri->vr", g_s, slope) - y_s
                ws0 = ws_base * float(specular_weight) * _balance(res_d, w0 > 0, res_s, live_s, g_len_s, noise_per_view)
                ws = _cauchy(res_s, ws0, robust_scale)
    out = np.zeros(domain.shape)
    out[domain] = h
    wimg = np.zeros(domain.shape)
    wimg[rr[tex], cc[tex]] = w
    curv = w * np.sum(g_d * g_d, 1)
    if ws is not None:
        curv = curv + np.einsum("vr,vri,vri->r", ws, g_s, g_s)
    cimg = np.zeros(domain.shape)
    cimg[rr[tex], cc[tex]] = curv
    return out, wimg, cimg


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
    specular: SpecularRows | None = None,
    grad_rgb: np.ndarray | None = None,
) -> NormalDetail:
    """Normal detail from the shading left in the albedo (module docstring).

    ``log_albedo`` (N, N): log luminance of the albedo solved with the mesh normals; ``grad_dir`` (N, N, 2): ĝ =
    ∇_n E / E in the tangent frame (T, B), per radian; ``metric`` (N, N, 2, 2): G of :func:`tangent_frames`;
    ``domain`` (N, N) bool: texels that may carry detail (covered skin); ``data_weight`` (N, N) ≥ 0: the gate (0:
    no data row, e.g. too few views); ``texel_m``: the texels' typical size on the surface (metres), which turns
    ``highpass_sigma_m`` into texels; ``specular``: the views' highlight rows (:class:`SpecularRows`; used when
    ``config.specular``), weighed against the diffuse rows by the two kinds' measured noise (:func:`solve_height`);
    ``grad_rgb`` (N, N, 3, 2): ``∇_n E_c / E_c`` per colour channel for the albedo's ``shading_ratio`` (None: ĝ for
    every channel)."""
    cfg = config or NormalDetailConfig()
    if not cfg.specular:
        specular = None
    n = domain.shape[0]
    if grad_rgb is not None and np.shape(grad_rgb) != (n, n, 3, 2):
        raise ValueError(f"grad_rgb has shape {np.shape(grad_rgb)}; it must be ({n}, {n}, 3, 2): (T, B) per channel")
    g_len = np.linalg.norm(grad_dir, axis=-1)
    weight = np.where(domain & (g_len >= cfg.min_gradient), np.maximum(data_weight, 0.0), 0.0)
    flat = np.zeros((n, n, 3), np.float32)
    flat[..., 2] = 1.0
    has_spec = specular is not None and bool(np.any(specular.weight > 0))
    if int(domain.sum()) < 16 or not (np.any(weight > 0) or has_spec):
        zero = np.zeros((n, n), np.float32)
        return NormalDetail(flat, zero, zero, zero, np.ones((n, n, 3), np.float32), int(domain.sum()), 0)
    sigma_px = max(cfg.highpass_sigma_m / max(texel_m, 1e-12), 0.5)
    b = highpass(np.where(domain, log_albedo, 0.0), domain, sigma_px)
    if has_spec and cfg.specular_highpass:
        specular = highpass_rows(specular, domain, sigma_px)
    h, w_final, curv = solve_height(
        grad_dir,
        b,
        weight,
        metric,
        domain,
        cfg.smoothness,
        cfg.robust_scale,
        cfg.passes,
        specular if has_spec else None,
        cfg.specular_weight,
        cfg.noise_per_view,
    )
    normals, slope = height_to_normals(h, metric, domain, cfg.max_slope)
    normals = np.where(domain[..., None], normals, flat)
    shading = np.where(domain, -np.sum(grad_dir * slope, axis=-1), 0.0)
    g_c = np.repeat(grad_dir[..., None, :], 3, -2) if grad_rgb is None else np.asarray(grad_rgb, np.float64)
    ratio, clamped = irradiance_ratio(g_c, slope, grad_dir)
    ratio = np.where(domain[..., None], ratio, 1.0)
    confidence = np.where(curv > 0, curv / (curv + cfg.smoothness), 0.0)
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
        ratio.astype(np.float32),
        int(domain.sum()),
        int(((w_final > 0) | (curv > 0)).sum()),
        int((clamped & domain).sum()),
    )


def pixel_footprint_m(
    points_m: np.ndarray,
    normals: np.ndarray,
    centres: np.ndarray,
    focal_px: np.ndarray,
    weights: np.ndarray,
    max_texels: int = 1 << 18,
) -> float:
    """The median, over the (texel, view) pairs with ``weights`` > 0, of the view's pixel footprint on the surface
    at the texel: the square root of its area, ``d / (f √cos θ)`` (``d`` the distance to the camera centre, ``f`` the
    focal length in pixels, θ the angle between the texel's normal and the direction to the camera: a pixel spans
    ``d / f`` across the line of sight, ``1 / cos θ`` more along the tilt). ``points_m`` / ``normals`` (M, 3) unit,
    ``centres`` (V, 3), ``focal_px`` (V,), ``weights`` (V, M) (e.g. the fusion's inlier weights of a domain's
    texels). At most ``max_texels`` texels, evenly strided (the median of a few hundred thousand pairs is settled).
    NaN when no pair has a weight."""
    pts, nrm = np.asarray(points_m, np.float64), np.asarray(normals, np.float64)
    w = np.asarray(weights)
    step = max(1, -(-len(pts) // max(int(max_texels), 1)))
    pts, nrm, w = pts[::step], nrm[::step], w[:, ::step]
    out = []
    for v, (c, f) in enumerate(zip(np.asarray(centres, np.float64), np.asarray(focal_px, np.float64), strict=True)):
        seen = w[v] > 0
        if not seen.any():
            continue
        to_cam = c[None] - pts[seen]
        d = np.linalg.norm(to_cam, axis=1)
        cos = np.sum(nrm[seen] * to_cam, axis=1) / np.maximum(d, 1e-12)
        out.append(d / (f * np.sqrt(np.maximum(cos, 1e-3))))
    return float(np.median(np.concatenate(out))) if out else math.nan
