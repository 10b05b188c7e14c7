"""Specular albedo and roughness from the views' view-dependent signal, jointly with the diffuse albedo
(docs/nersemble_scan.md, step 5b; issue 20).

With the light fitted (``envfit``: the cells of the coarse environment and the directional sun, scan frame) and the
geometry known, the renderers' material (renderers/material.py: Lambertian + one GGX lobe with Smith masking, no
Fresnel growth, ``alpha = r**2``) predicts each observation of texel ``x`` from view ``v`` as::

    I_v(x) = ρ(x) E(x) / π  +  k_s(x) · S_v(x; r),
    S_v(x; r) = Σ_j L_j V(x, ω_j) cos θ_j Δω_j · D(h_vj) G(ω_j, ω_v) / (4 cos θ_j cos θ_v)   (+ the sun's term)

linear in ``ρ`` and ``k_s`` for a fixed roughness ``r``. ``E`` does not depend on the view, so per texel the mean
over the views takes ``ρ`` and the deviations from it take ``k_s`` alone (weighted least squares with the fusion's
sample weights ``w̃``, normalised per texel)::

    k̂(x) = Σ_v w̃ ⟨I_v − Ī, S_v − S̄⟩ / Σ_v w̃ |S_v − S̄|²,    ρ(x) = π (Ī − k_s S̄) / E

- **Roughness**: one global value, a grid search (``SpecularConfig.roughness_grid``) for the least relative residual
  on the skin texels that see a highlight (``max_fit_texels`` of them, evenly spread), refined to the vertex of the
  parabola through the best grid point and its neighbours (:func:`search_vertex`). It is the lobe's *effective*
  width: relief the mesh does not hold (pores, wrinkles) widens the lobe the views see, and a flat-normal release
  renders right with that width.
- **Regularisation** (non-negative, smooth, regional where few views see a highlight): each texel's ``k̂`` comes with
  its precision ``W = n_eff · Σ_v w̃ |S_v − S̄|² / (3 Ī²) / noise_rel²`` (how strongly the views' lobe differs, in
  units of the relative image noise); the map is the normalised convolution
  ``k = (G_σ * (W k̂) + τ k_reg) / (G_σ * W + τ)`` with ``τ = 1 / prior_std²`` and ``k_reg`` the same convolution at
  the regional scale (``regional_sigma_px``; the skin median where even that has no support), clipped at 0; per
  region (``by_region``: the skin, the rest of the head), so that neither pulls the other (:func:`regularised_map`);
  each texel's precision capped and the regional value Tukey-weighted, so that a few texels that disagree grossly
  (darkened in every view: their 1 / Ī² weighs them 100x) do not set a region's level.
  ``confidence = G_σ * W / (G_σ * W + τ)`` is written as ``specular_confidence.png``.
- The lobe is widened by each observation's pixel footprint (``footprint``: the normal's spread over what one
  pixel averages, :func:`footprint_spread`); without it a coarse view sees a lower, broader peak than the model.
- The diffuse albedo ``diffuse_radiance`` = Ī − k_s S̄ (the views' mean with the specular part removed); the release
  keeps the light fit's albedo unless ``resolve_diffuse`` (docs/nersemble_scan.md, "Specular estimation": the
  re-solved albedo relit worse on the fixture, the fusion's luminance inliers already drop the highlight views).

All samples the fusion kept (not only its luminance inliers: a highlight is exactly the view that disagrees) enter.
"""

from __future__ import annotations

import logging
import math
from dataclasses import dataclass

import numpy as np
from scipy.ndimage import gaussian_filter

from hdri.sphere import luminance, pixel_solid_angles
from nersemble_scan.envfit import EnvFit, light_grid, transfer, unsaturated_weights
from nersemble_scan.fusion import weighted_median
from nersemble_scan.raycast import Raycaster
from renderers.material import ggx_d, ggx_lobe, smith_g1

log = logging.getLogger(__name__)


CLIPPED_MODES = ("keep", "drop", "censored")
CENSORED_ITERATIONS = 3  # per_texel's refits of the censored samples


@dataclass(frozen=True)
class SpecularConfig:
    roughness_grid: tuple[float, ...] = (0.2, 0.25, 0.3, 0.35, 0.4, 0.45, 0.5, 0.6)
    max_fit_texels: int = 6000  # skin texels of the roughness search
    noise_rel: float = 0.02  # relative noise of one observation (camera + codec + model error)
    prior_std: float = 0.001  # prior std of k_s around its regional value (strong: a patchy lobe relights worse)
    sigma_px: float = 3.0  # smoothing of the per-texel estimates, in texels at 256² (scaled with the texture)
    regional_sigma_px: float = 60.0  # the regional value's scale, in texels at 256² (forehead / cheek / chin scale)
    chunk_texels: int = 2048
    normal_offset_m: float = 5e-4
    refine_light: bool = True  # refine the light on the view-dependent signal first (refine_light)
    refine_texels: int = 2500  # strongest-highlight skin texels it uses
    refine_iterations: int = 2
    refine_ridge: float = 1e-2
    refine_scale: str = "texels"  # the refined light's scale: the diffuse fit's irradiance at the refinement's
    # texels (what the diffuse data fix; refine_light), or "front": its frontal irradiance (before issue 20's ks20)
    refine_spread_texels: int = 2500  # texels evenly spread over refine_spread_region added to them (refine_light)
    refine_spread_region: str = "covered"  # "covered": the whole covered head (the sides and the top, whose lobes see
    # the horizon and the lower sky: refined on the face alone, a dark head's lower sky came out x1.75 and the k_s
    # there 0.24 of the truth; dark20), or "skin": the landmark skin mask only (before)
    refine_hold: float = 1.0  # weight of holding the diffuse fit's irradiance at each refinement texel (0: off)
    refine_k: str = "global"  # k_s in the light step: "global" (one level for all texels), "texel" (each closed form,
    # the first step at k = 0.05) or "closed" (each texel's closed form under the current light from the first step:
    # the true light is then a fixed point where the true k_s varies — the T-zone — which "global" bends, ksfix23)
    # or "shrunk" (each texel's closed form shrunk toward the one level by its precision in the step's rows,
    # (num + τ level) / (den + τ), τ = refine_k_shrink x the texels' median den: strong texels keep their own k_s,
    # weak ones read the level, so the light still moves where they disagree)
    refine_k_shrink: float = 1.0  # refine_k="shrunk"'s τ in units of the texels' median precision (0: "closed")
    refine_footprint: bool = False  # the light step's lobe widened by each observation's pixel footprint as
    # lobe_signal's (footprint_spread; the kernel was the unwidened lobe: ksfix23), when fit_specular has focal_px
    # (without: unwidened, and a warning)
    refine_roughness: str = "mid"  # the light step's roughness: "mid" (the grid's middle) or "search" (the roughness
    # search run first under the given light, its vertex used; ksfix23: the truth's 0.35 vs the grid's 0.4)
    refine_clip_rel: float = 0.0  # the light step drops each sample with a channel at or above this x its view's
    # largest value of that channel among the samples given (0: off). A camera clips its 8-bit values before the colour calibration, so a
    # view whose channel gain is above 1 clips below the fusion's 0.97 and its clipped highlights read too little red
    # (ksfix23: from the true light they took the refined sun's red to 0.68 of the truth)
    refine_level: str = "pooled"  # refine_k="global"'s level: "pooled" (least squares on the light step's rows;
    # review12 replaced the texels' median k̂, which is 0 when over half clip) — recorded so a release tells them apart
    refine_relative: bool = True  # the light step's rows weighted by 1 / Ī² (relative noise), not absolute
    refine_robust_c: float = 20.0  # Tukey's c for the light step's per-texel weights, in 1.4826 MADs of the texels'
    # residual norms above their median (robust_level; 0: off, every texel weight 1 and the pooled level)
    refine_robust_iterations: int = 5  # reweighting steps of the robust k_s level per light step (0: off)
    footprint: bool = True  # widen the lobe by each observation's pixel footprint (footprint_spread; the release)
    resolve_diffuse: bool = False  # the release's diffuse albedo = π (Ī − k_s S̄) / E instead of the light fit's
    by_region: bool = True  # the map's regional value per region (skin, the rest), not across them (regularised_map)
    roughness_vertex: bool = True  # the roughness between grid points (search_vertex), not the grid's minimum
    precision_cap_quantile: float = 0.99  # each texel's precision capped at precision_cap_factor x this quantile of
    # its region's (capped_precision, regularised_map; 1: uncapped, before ksmap20)
    precision_cap_factor: float = 10.0
    regional_robust_c: float = 12.0  # Tukey's c of the regional value, in 1.4826 MADs (0: off, before ksmap20; at
    # 4.685, 6 and 8 the 192 px fixture's k_s inside the skin mask read 0.128, 0.124, 0.122 off after the albedo
    # scale, 0.119 off; 12: 0.120)
    regional_robust_iterations: int = 3  # reweighting steps of the regional value (regularised_map)
    regional_robust_exponent: float = 0.1  # each texel's distance from the regional value scaled by (w_c / median
    # w_c)^this before the MAD and Tukey (robust_regional; 0: unscaled, before mend18 — 2 % of texels at 100x the
    # precision and a tenth of the k̂ took the map to 0.69; 0.5, fully standardised, took the 192 px fixture's k_s
    # outside the skin mask from 0.060 / 0.133 to 0.168 / 0.266 off: its heaviest texels are right; 0.1: 0.059 / 0.138)
    clipped: str = "censored"  # the samples clipped in the encoded values (fusion.ViewSamples.clipped) in the
    # per-texel closed form (per_texel): "censored" (a lower bound I_v >= value: out unless the fit predicts it below
    # its value, then an equality; per_texel), "keep" (equalities, only the linear 0.97 drops a sample: a cut peak
    # reads as a wider, weaker lobe, the roughness high — 0.386 for 0.35 at 2200 x 3208 / 2 —, the default before
    # cens24) or "drop" (out: the brightest samples gone, k_s biased low, sat23). The light step (refine_light)
    # takes them as given, except the censored ones at the linear top (fit_weights): its own clip option is
    # refine_clip_rel

    def __post_init__(self) -> None:
        if self.clipped not in CLIPPED_MODES:
            raise ValueError(f"clipped {self.clipped!r}: one of {', '.join(CLIPPED_MODES)}")
        if self.refine_spread_region not in ("covered", "skin"):
            raise ValueError(f"refine_spread_region {self.refine_spread_region!r}: 'covered' or 'skin'")
        if self.refine_k not in ("global", "texel", "closed", "shrunk"):
            raise ValueError(f"refine_k {self.refine_k!r}: 'global', 'texel', 'closed' or 'shrunk'")
        if not (math.isfinite(self.refine_k_shrink) and self.refine_k_shrink >= 0):
            raise ValueError(f"refine_k_shrink {self.refine_k_shrink!r}: finite and >= 0")
        if self.refine_roughness not in ("mid", "search"):
            raise ValueError(f"refine_roughness {self.refine_roughness!r}: 'mid' or 'search'")
        if not (math.isfinite(self.refine_clip_rel) and 0.0 <= self.refine_clip_rel <= 1.0):
            raise ValueError(f"refine_clip_rel {self.refine_clip_rel!r}: in [0, 1] (0: off)")
        if self.refine_level != "pooled":
            raise ValueError(f"refine_level {self.refine_level!r}: only 'pooled' (the median level was dropped)")
        if not 0.0 < self.precision_cap_quantile <= 1.0:
            raise ValueError(f"precision_cap_quantile {self.precision_cap_quantile!r}: in (0, 1] (1: uncapped)")
        if not (math.isfinite(self.precision_cap_factor) and self.precision_cap_factor > 0):
            raise ValueError(f"precision_cap_factor {self.precision_cap_factor!r}: finite and > 0")
        if not (isinstance(self.regional_robust_iterations, int) and self.regional_robust_iterations >= 0):
            raise ValueError(f"regional_robust_iterations {self.regional_robust_iterations!r}: >= 0 (0: off)")
        if not (math.isfinite(self.regional_robust_exponent) and self.regional_robust_exponent >= 0):
            raise ValueError(f"regional_robust_exponent {self.regional_robust_exponent!r}: finite and >= 0")


@dataclass(frozen=True)
class SpecularFit:
    """``k_s`` (M,) per texel (regularised), ``confidence`` (M,) in [0, 1], ``roughness`` (global),
    ``diffuse_radiance`` (M, 3) = Ī − k_s S̄ (the views' mean with the specular part removed; ρ = π · it / E), the
    per-roughness search residuals, the skin median k_s; ``light`` the light the lobe was computed with (the
    refined one when ``refine_light``; the normal-detail stage reuses it)."""

    k_s: np.ndarray
    confidence: np.ndarray
    roughness: float
    diffuse_radiance: np.ndarray
    search: dict[float, float]
    k_s_skin_median: float
    light: EnvFit | None = None

    def to_json(self) -> dict:
        return {"model": "GGX (Smith), no Fresnel growth, alpha = r^2 (renderers/material.py)",
                "roughness": float(self.roughness), "k_s_skin_median": float(self.k_s_skin_median),
                "roughness_search_residual": {f"{r:.3f}": float(v) for r, v in sorted(self.search.items())},
                "confidence_mean": float(self.confidence.mean()) if len(self.confidence) else 0.0}


def sky_and_sun(efit: EnvFit, height_px: int) -> tuple[np.ndarray, np.ndarray | None, np.ndarray | None]:
    """The fitted light as (J, 3) cell radiance without the sun (``light_env.exr`` holds the sun in its cell), the
    sun's direction (scan frame) and irradiance at normal incidence."""
    cells = np.asarray(efit.light, np.float64).copy()
    if efit.sun_direction is not None:
        from hdri.sphere import direction_to_uv

        u, v = direction_to_uv(np.asarray(efit.sun_direction))
        j, i = min(int(v * height_px), height_px - 1), min(int(u * 2 * height_px), 2 * height_px - 1)
        cells[j, i] -= np.asarray(efit.sun_rgb) / pixel_solid_angles(height_px, 2 * height_px)[j]
    return cells.reshape(-1, 3), efit.sun_direction, efit.sun_rgb


def curvature_per_m(points_m: np.ndarray, normals: np.ndarray, rows: np.ndarray, cols: np.ndarray,
                    size_px: int) -> np.ndarray:
    """(M,) how fast the shading normal turns along the surface (radians per metre, the larger of the two texture
    directions), from neighbouring texels (u wraps; neighbours farther than 3 median texel spacings, i.e. across a
    seam, are ignored)."""
    pts = np.full((size_px, size_px, 3), np.nan)
    nrm = np.full((size_px, size_px, 3), np.nan)
    pts[rows, cols], nrm[rows, cols] = points_m, normals
    out = np.zeros(len(rows))
    steps = []
    for axis in (0, 1):
        dp = np.linalg.norm(np.roll(pts, -1, axis=axis) - pts, axis=2)
        dn = np.linalg.norm(np.roll(nrm, -1, axis=axis) - nrm, axis=2)
        steps.append((dp, dn))
    med = np.nanmedian(np.concatenate([dp[np.isfinite(dp)] for dp, _ in steps]))
    for dp, dn in steps:
        k = np.where(np.isfinite(dp) & (dp < 3.0 * med) & (dp > 0), dn / np.maximum(dp, 1e-12), 0.0)
        out = np.maximum(out, k[rows, cols])
    return out


def footprint_spread(points_m: np.ndarray, normals: np.ndarray, curvature: np.ndarray, cam_centres: np.ndarray,
                     focal_px: np.ndarray) -> np.ndarray:
    """(V, M) std (radians) of the shading normal over what one observation averages: the pixel's footprint on the
    surface (``distance / focal`` metres, stretched by 1 / sqrt(cos θ_o)) and the bilinear sampling of the texel's
    projection (together a std of 0.5 of that length) times the curvature. The views see the lobe filtered by it."""
    out = np.zeros((len(cam_centres), len(points_m)))
    for v, c in enumerate(cam_centres):
        wo = c[None, :] - points_m
        dist = np.linalg.norm(wo, axis=1)
        cos_o = np.clip((normals * wo).sum(1) / np.maximum(dist, 1e-12), 0.05, 1.0)
        out[v] = 0.5 * curvature * dist / float(focal_px[v]) / np.sqrt(cos_o)
    return out


def lobe_signal(rc: Raycaster, points_m: np.ndarray, normals: np.ndarray, cam_centres: np.ndarray,
                efit: EnvFit, to_scan_rot: np.ndarray, height_px: int, roughness: tuple[float, ...],
                cfg: SpecularConfig, spread: np.ndarray | None = None,
                sun_transfer: np.ndarray | None = None) -> np.ndarray:
    """(R, V, M, 3) float32: ``S_v(x; r)`` for every roughness, view and texel (world-frame points and normals).
    ``spread`` (V, M): the normal's std over each observation's footprint (:func:`footprint_spread`); the lobe is
    widened to ``alpha² + 2 spread²`` (filtering the distribution of normals, Toksvig-style), energy kept.
    ``sun_transfer`` (M,): the sun's ``V max(0, n·ω)`` at the texels when already ray-tested (the light fit's,
    ``release.LightFit.sun_transfer``, same offset); None: ray-tested here."""
    sky, sun_dir, sun_rgb = sky_and_sun(efit, height_px)
    dirs_scan, omega = light_grid(height_px)
    dirs = dirs_scan @ np.asarray(to_scan_rot, np.float64)
    sun_w = None if sun_dir is None else (np.asarray(sun_dir) @ np.asarray(to_scan_rot, np.float64))
    m, nv = len(points_m), len(cam_centres)
    out = np.zeros((len(roughness), nv, m, 3), np.float32)
    sky32 = sky.astype(np.float32)
    for s in range(0, m, cfg.chunk_texels):
        sl = slice(s, s + cfg.chunk_texels)
        p, n = points_m[sl], normals[sl]
        t = transfer(rc, p, n, dirs, omega, cfg.normal_offset_m)  # V cos Δω  (c, J) float32
        lit = t > 0
        cos_i = (n @ dirs.T).astype(np.float32)
        g1_i = [smith_g1(cos_i, float(r) ** 4) for r in roughness]
        t_sun = None
        if sun_w is not None:
            t_sun = (transfer(rc, p, n, sun_w[None], np.ones(1), cfg.normal_offset_m)[:, 0] if sun_transfer is None
                     else sun_transfer[sl]).astype(np.float64)
            cos_is = n @ sun_w
        for v, c in enumerate(cam_centres):
            # ω_o in float64 whatever the inputs' type: |ω_i + ω_o|² = 2 + 2 ω_o·ω_i cancels to 4 (n·ω_o)² at a grazing
            # mirror view, below a float32 unit vector's rounding (review23a)
            wo = np.asarray(c, np.float64)[None, :] - np.asarray(p, np.float64)
            wo /= np.linalg.norm(wo, axis=1, keepdims=True)
            cos_o = (n * wo).sum(1)
            # cos θ_h = n·(ω_i + ω_o) / |ω_i + ω_o| without forming the half vectors, ≤ 1 (its rounding above 1 moves
            # towards GGX's pole 1 / √(1 − α²); as normal_detail.lobe_and_gradient)
            cos_h = np.minimum((cos_i + cos_o[:, None].astype(np.float32)) / np.sqrt(
                np.maximum(2.0 + 2.0 * (wo @ dirs.T), 1e-8)).astype(np.float32), np.float32(1.0))
            front = (cos_o > 0)[:, None]
            if t_sun is not None:
                cos_hs = np.minimum((cos_is + cos_o) / np.sqrt(np.maximum(2.0 + 2.0 * (wo @ sun_w), 1e-8)), 1.0)
            extra = 0.0 if spread is None else 2.0 * spread[v, sl] ** 2
            for k, r in enumerate(roughness):
                a2 = float(r) ** 4 + extra  # (c,) or scalar
                a2c = np.asarray(a2, np.float32).reshape(-1, 1) if spread is not None else np.float32(a2)
                d = a2c / (math.pi * (cos_h * cos_h * (a2c - 1.0) + 1.0) ** 2)
                f = np.where(lit & front, t * d * g1_i[k] / (4.0 * np.maximum(cos_i, 1e-4)), 0.0).astype(np.float32)
                sig = (f @ sky32) * (smith_g1(cos_o, float(r) ** 4) / np.maximum(cos_o, 1e-4))[:, None]
                if t_sun is not None:
                    a2s = np.asarray(a2, np.float64)
                    ds = a2s / (math.pi * (cos_hs * cos_hs * (a2s - 1.0) + 1.0) ** 2)
                    fs = ds * smith_g1(cos_is, float(r) ** 4) * smith_g1(cos_o, float(r) ** 4) / (
                        4.0 * np.maximum(cos_is, 1e-4) * np.maximum(cos_o, 1e-4)) * (cos_o > 0) * (cos_is > 0)
                    sig = sig + (t_sun * fs)[:, None] * np.asarray(sun_rgb)[None, :]
                out[k, v, sl] = sig
    return out


def per_texel(values: np.ndarray, weights: np.ndarray, sig: np.ndarray,
              censored: np.ndarray | None = None) -> tuple[np.ndarray, ...]:
    """(k̂, precision W without the noise scale, relative residual, Ī (M, 3), S̄ (M, 3)) of the closed form.

    ``censored`` (V, M) bool: samples that are lower bounds (clipped: the true ``I_v`` at or above the value). The
    fit starts on the others; then :data:`CENSORED_ITERATIONS` times a censored sample whose prediction
    ``Ī + k̂ (S_v − S̄)`` (the model ``I_v = D + k S_v``, ``D`` free) is below its value in luminance enters as an
    equality (it bounds the lobe from below), one predicted at or above stays out (consistent with ``≥``), and the
    texel is refitted. The precision counts every sample (a censored one still sees the lobe's view-to-view
    deviation; from the equalities alone the 192 px fixture's k_s read 0.25 / 0.15 off, relit min 33.78 dB, against
    0.23 / 0.13, 34.02: docs/nersemble_scan.md "Clipped highlights"). A texel without censored samples gets the plain
    fit, bit for bit."""
    w = weights.astype(np.float64)
    if censored is None or not np.any(censored):
        return _closed_form(values, w, sig)
    cens = np.asarray(censored, bool) & (w > 0)
    w_in = np.where(cens, 0.0, w)
    out = _closed_form(values, w_in, sig)
    lum_v = luminance(values)
    for _ in range(CENSORED_ITERATIONS):
        k, _, _, i_bar, s_bar = out
        pred = i_bar[None] + k[None, :, None] * (sig - s_bar[None])
        below = cens & (luminance(pred) < lum_v)
        out = _closed_form(values, np.where(below, w, w_in), sig)
    return out[0], _closed_form(values, w, sig)[1], *out[2:]


def _closed_form(values: np.ndarray, w: np.ndarray, sig: np.ndarray) -> tuple[np.ndarray, ...]:
    """:func:`per_texel`'s closed form under the sample weights ``w`` (V, M) float64."""
    wsum = w.sum(0)
    wt = w / np.maximum(wsum, 1e-12)[None]
    i_bar = np.einsum("vm,vmc->mc", wt, values)
    s_bar = np.einsum("vm,vmc->mc", wt, sig)
    di, ds = values - i_bar[None], sig - s_bar[None]
    num = np.einsum("vm,vmc->m", wt, di * ds)
    den = np.einsum("vm,vmc->m", wt, ds * ds)
    k = num / np.maximum(den, 1e-20)
    kp = np.maximum(k, 0.0)
    res = np.einsum("vm,vmc->m", wt, (di - kp[None, :, None] * ds) ** 2)
    scale = np.maximum(luminance(i_bar), 1e-6) ** 2
    n_eff = wsum**2 / np.maximum((w * w).sum(0), 1e-20)
    return k, n_eff * den / (3.0 * scale), res / scale, i_bar, s_bar


def normalised_conv(values: np.ndarray, weights: np.ndarray, known: np.ndarray, sigma: float) -> tuple[np.ndarray, ...]:
    """(G * (W v), G * W) on an (N, N) texture, u wrapping."""
    mode = ("nearest", "wrap")
    wv = gaussian_filter(np.where(known, weights * values, 0.0), sigma, mode=mode)
    ww = gaussian_filter(np.where(known, weights, 0.0), sigma, mode=mode)
    return wv, ww


def search_vertex(search: dict[float, float]) -> float:
    """The roughness at the least search residual: the vertex of the parabola through the grid's minimum and its two
    neighbours (when the minimum is inside the grid and the three are convex), kept between those neighbours; else
    the grid's minimum. The residual is smooth in the roughness and the grid coarse (steps of 0.05): at 2200 x 3208
    / 2 its two best values differed by 0.2 % (docs/nersemble_scan.md, "Specular estimation at larger sizes")."""
    rs = sorted(search)
    i = min(range(len(rs)), key=lambda j: search[rs[j]])
    if i == 0 or i == len(rs) - 1:
        return float(rs[i])
    (r0, f0), (r1, f1), (r2, f2) = ((r, search[r]) for r in rs[i - 1:i + 2])
    den = (r1 - r0) * (f1 - f2) - (r1 - r2) * (f1 - f0)
    if den == 0:
        return float(r1)
    vertex = r1 - 0.5 * ((r1 - r0) ** 2 * (f1 - f2) - (r1 - r2) ** 2 * (f1 - f0)) / den
    return float(np.clip(vertex, r0, r2))


def capped_precision(prec: np.ndarray, sel: np.ndarray, quantile: float, factor: float) -> np.ndarray:
    """(M,) ``prec`` capped at ``factor`` × its ``quantile`` over the region ``sel``'s texels of positive precision
    (``quantile`` 1 or more: uncapped). The precision carries 1 / Ī² (relative noise), so a texel darkened x0.1 in
    every view (a mole, a shadow or an occlusion the model lacks) weighs 100x its neighbours with a tenth of their
    k̂; on the 192 px skin fixture the largest precision is 4.3x (skin) and 5.7x (the rest) the 99th percentile, and
    the top 1 % hold 17 % and 40 % of the weight with the right k̂ (capped at the 99th percentile itself, the rest's
    k_s outside the skin mask went from 0.13 to 0.16 off raw), so the cap sits a factor above it."""
    live = sel & (prec > 0)
    if not (quantile < 1.0) or not live.any():
        return prec
    return np.minimum(prec, factor * float(np.quantile(prec[live], quantile)))


def strong_texels(prec: np.ndarray, sel: np.ndarray) -> np.ndarray:
    """(M,) bool: the region ``sel``'s texels of positive precision at or above their median precision (the one rule
    of the regional value's start and scale; at or above, so that a region of uniform precision is all strong — with
    "above" it had none and its map read the 0 fallback where no texel is near, review17)."""
    live = sel & (prec > 0)
    if not live.any():
        return live
    return live & (prec >= np.median(prec[live]))


def robust_regional(kh: np.ndarray, w_c: np.ndarray, strong: np.ndarray, live: np.ndarray, regional,
                    rows: np.ndarray, cols: np.ndarray, cfg: SpecularConfig) -> np.ndarray | None:
    """The region's Tukey-weighted regional map (size², :func:`regularised_map`), or None when nothing deviates.
    Each texel's distance from the regional value at its place is scaled by its capped precision,
    ``d = |k̂ − k_reg(x)| · (w_c / median w_c)^e`` (``regional_robust_exponent``; e = 0.5 would be its error in
    units of a median-precision texel's. Unscaled, an outlier of 100x the precision kept 55 % of its weight at 5 %
    of such texels, the MAD grew with them and the weights went back to 1 — the plain weighted mean, review17; but
    on the 192 px fixture the heaviest texels are right where the many weak ones read low — model error, not noise
    — and e = 0.5 cut them: docs/nersemble_scan.md), ``z = d / (regional_robust_c · 1.4826 MAD d)``
    with the MAD over the ``strong`` texels (counted), floored at 1e-3 of the start's |k̂| (the strong texels
    agreeing exactly: MAD 0), else their mean ``d``; weights ``w_c (1 − z²)²`` below 1, 0 above. ``regional``
    (weights (M,) → map) is the region's normalised convolution at the regional scale; the last step's map is
    returned (no pass after it)."""
    sw = (w_c / float(np.median(w_c[live]))) ** cfg.regional_robust_exponent
    start = float(np.median(kh[strong]))
    d = np.abs(kh - start) * sw
    k_reg = None
    for it in range(cfg.regional_robust_iterations):
        mad = max(1.4826 * float(np.median(d[strong])), 1e-3 * abs(start))
        if not mad > 0:  # the start 0 and the strong texels on it: their mean distance, else nothing deviates
            mad = float(np.mean(d[strong]))
            if not mad > 0:
                return k_reg
        z = d / (cfg.regional_robust_c * mad)
        k_reg = regional(w_c * np.where(live & (z < 1.0), (1.0 - z * z) ** 2, 0.0))
        if it + 1 < cfg.regional_robust_iterations:
            d = np.abs(kh - k_reg[rows, cols]) * sw
    return k_reg


def regularised_map(k_hat: np.ndarray, prec: np.ndarray, skin: np.ndarray, rows: np.ndarray, cols: np.ndarray,
                    size_px: int, cfg: SpecularConfig) -> tuple[np.ndarray, np.ndarray, float]:
    """(k_s (M,), confidence (M,), the skin's median) from the per-texel estimates and precisions: the normalised
    convolution of the module docstring, per region when ``cfg.by_region`` (the skin texels' map from skin texels
    only, the rest's from the rest: on the head beyond the face — its sides and top, seen at grazing angles, under
    the least constrained part of the light — the estimates run low and at 2200 x 3208 / 2 they held 72 % of the
    precision, so one regional value pulled the skin down by a third; docs/nersemble_scan.md).

    Robust (issue 20's ksmap20): each texel's precision is capped at ``precision_cap_factor`` × the region's
    ``precision_cap_quantile`` (:func:`capped_precision`), and the regional value is an M-estimate:
    ``regional_robust_iterations`` steps of Tukey biweights on each texel's distance from the regional value at its
    place, ``|k̂ − k_reg(x)|`` scaled by ``(w_c / median w_c)^regional_robust_exponent`` (:func:`robust_regional`),
    in units of ``regional_robust_c`` × 1.4826 × their median over the region's texels of precision at or above the
    median (:func:`strong_texels`; counted, not weighted; started from those texels' median k̂), so texels that
    disagree grossly (darkened x0.1 in every view: with the light held, one took the sphere's shaded-side map to
    0.26 of the truth, ten to 0.13) do not set a region's level. The local term (σ ``sigma_px``) keeps every texel
    (capped): a texel's own estimate still shows where its views see it."""
    scale = size_px / 256.0
    tau = 1.0 / cfg.prior_std**2
    img_k = np.zeros((size_px, size_px))
    img_k[rows, cols] = np.nan_to_num(k_hat)

    def median_strong(sel: np.ndarray) -> float | None:
        """The median k̂ (clipped at 0) over the region's strong texels (:func:`strong_texels`; None: none live)."""
        strong = strong_texels(prec, sel)
        return float(np.median(np.maximum(k_hat[strong], 0.0))) if strong.any() else None

    fallback = median_strong(skin)
    if fallback is None:  # no skin texel of positive precision: the live texels' median, else 0
        fallback = float(np.median(np.maximum(k_hat[prec > 0], 0.0))) if (prec > 0).any() else 0.0
    regions = ([(skin, fallback), (~skin, median_strong(~skin))] if cfg.by_region
               else [(np.ones(len(k_hat), bool), fallback)])
    k_s, confidence = np.zeros(len(k_hat)), np.zeros(len(k_hat))
    robust = math.isfinite(cfg.regional_robust_c) and cfg.regional_robust_c > 0 and cfg.regional_robust_iterations > 0
    for sel, k_global in regions:
        if not sel.any():
            continue
        k_global = fallback if k_global is None else k_global
        known = np.zeros((size_px, size_px), bool)
        known[rows[sel], cols[sel]] = True
        w_c = capped_precision(prec, sel, cfg.precision_cap_quantile, cfg.precision_cap_factor)
        img_w = np.zeros((size_px, size_px))
        img_w[rows, cols] = w_c
        wv, ww = normalised_conv(img_k, img_w, known, cfg.sigma_px * scale)

        def regional(weights: np.ndarray, known: np.ndarray = known, k_global: float = k_global) -> np.ndarray:
            img_r = np.zeros((size_px, size_px))
            img_r[rows, cols] = weights
            rv, rw = normalised_conv(img_k, img_r, known, cfg.regional_sigma_px * scale)
            return (rv + tau * 1e-3 * k_global) / (rw + tau * 1e-3)  # the region's median only where no texel is near

        live = sel & (w_c > 0)
        k_reg = None
        if robust and live.any():
            k_reg = robust_regional(np.nan_to_num(k_hat), w_c, strong_texels(prec, live), live, regional, rows, cols,
                                    cfg)
        if k_reg is None:
            k_reg = regional(w_c)
        k_map = np.maximum((wv + tau * k_reg) / (ww + tau), 0.0)
        conf = ww / (ww + tau)
        k_s[sel], confidence[sel] = k_map[rows[sel], cols[sel]], conf[rows[sel], cols[sel]]
    return k_s, confidence, fallback


def cell_and_sun_transfer(rc: Raycaster, points_m: np.ndarray, normals: np.ndarray, dirs: np.ndarray,
                          omega: np.ndarray, sun_w: np.ndarray | None, cfg: SpecularConfig,
                          sun_transfer: np.ndarray | None = None) -> np.ndarray:
    """(M, J + 1) float64: ``V cos Δω`` per light cell and, last, the sun's ``V max(0, n·ω)`` at the texels (0 without
    a sun); ``sun_transfer`` (M,) the sun's when already ray-tested (same offset), else cast here."""
    t = transfer(rc, points_m, normals, dirs, omega, cfg.normal_offset_m)
    if sun_w is None:
        ts = np.zeros(len(points_m))
    elif sun_transfer is None:
        ts = transfer(rc, points_m, normals, sun_w[None], np.ones(1), cfg.normal_offset_m)[:, 0]
    else:
        ts = sun_transfer
    return np.c_[t, ts].astype(np.float64)


def lobe_kernel(rc: Raycaster, points_m: np.ndarray, normals: np.ndarray, cam_centres: np.ndarray,
                dirs: np.ndarray, omega: np.ndarray, sun_w: np.ndarray | None, roughness: float,
                cfg: SpecularConfig, t_all: np.ndarray | None = None, spread: np.ndarray | None = None) -> np.ndarray:
    """(V, M, J + 1) float32: each light cell's (and, last, the unit sun's) contribution to ``S_v`` per unit
    radiance (world-frame geometry and directions): ``S_v = kernel @ [cells; sun]``. ``t_all``: the texels'
    :func:`cell_and_sun_transfer` when the caller has it (``refine_light`` needs it too), else ray-tested here.
    ``spread`` (V, M): the normal's std over each observation's footprint; the distribution widened to
    ``alpha² + 2 spread²`` as :func:`lobe_signal`'s (the masking at ``alpha``), None: unwidened."""
    m = len(points_m)
    out = np.zeros((len(cam_centres), m, len(omega) + 1), np.float32)
    if t_all is None:
        t_all = cell_and_sun_transfer(rc, points_m, normals, dirs, omega, sun_w, cfg)
    t, ts = t_all[:, :-1], t_all[:, -1]
    cos_i = normals @ dirs.T
    cos_is = normals @ (np.zeros(3) if sun_w is None else sun_w)
    for v, c in enumerate(cam_centres):
        wo = c[None, :] - points_m
        wo /= np.linalg.norm(wo, axis=1, keepdims=True)
        cos_o = (normals * wo).sum(1)
        cos_h = (cos_i + cos_o[:, None]) / np.sqrt(np.maximum(2.0 + 2.0 * (wo @ dirs.T), 1e-8))
        if spread is None:
            out[v, :, :-1] = t * ggx_lobe(cos_i, cos_o[:, None], cos_h, roughness) * (cos_o[:, None] > 0) * (t > 0)
        else:
            a2 = float(roughness) ** 4
            a2w = (a2 + 2.0 * spread[v] ** 2)[:, None]
            g_o = smith_g1(cos_o, a2) / (4.0 * np.maximum(cos_o, 1e-4))
            out[v, :, :-1] = t * (ggx_d(cos_h, a2w) * smith_g1(cos_i, a2) / np.maximum(cos_i, 1e-4) * g_o[:, None]
                                  ) * (cos_o[:, None] > 0) * (t > 0)
        if sun_w is not None:
            cos_hs = (cos_is + cos_o) / np.sqrt(np.maximum(2.0 + 2.0 * (wo @ sun_w), 1e-8))
            if spread is None:
                out[v, :, -1] = ts * ggx_lobe(cos_is, cos_o, cos_hs, roughness) * (cos_o > 0)
            else:
                out[v, :, -1] = ts * (ggx_d(cos_hs, a2w[:, 0]) * smith_g1(cos_is, a2) / np.maximum(cos_is, 1e-4)
                                      * g_o) * (cos_o > 0)
    return out


def tukey_texel_weights(e: np.ndarray, c: float) -> np.ndarray:
    """(M,) Tukey biweights of the texels' residual norms ``e`` (M,): ``z = max(e − med, 0) / (c · 1.4826 MAD)``
    over the texels with ``e`` > 0 (the median and the median absolute deviation from it), ``(1 − z²)²`` below 1,
    0 above; a texel at or below the median residual keeps 1. All 1 when ``c`` is not finite and
    positive (off); the MAD floored at 1e-3 of the median (the texels' residuals all equal: MAD 0, and a texel above
    them was kept whole, review17)."""
    w = np.ones(len(e))
    live = e > 0
    if not (math.isfinite(c) and c > 0) or not live.any():
        return w
    med = float(np.median(e[live]))
    mad = 1.4826 * max(float(np.median(np.abs(e[live] - med))), 1e-3 * med)
    z = np.maximum(e - med, 0.0) / (c * mad)
    return np.where(z < 1.0, (1.0 - z * z) ** 2, 0.0)


def robust_level(num: np.ndarray, den: np.ndarray, yy: np.ndarray, cfg: SpecularConfig) -> tuple[float, np.ndarray]:
    """(level, weights (M,)): ``refine_k="global"``'s k_s level, an M-estimate with Tukey biweights per texel
    (:func:`tukey_texel_weights`, ``refine_robust_c``) by ``refine_robust_iterations`` reweighting steps, from the
    per-texel sums of the light step's rows ``num = Σ sw² ⟨ΔI, ΔS⟩``, ``den = Σ sw² |ΔS|²``, ``yy = Σ sw² |ΔI|²``
    (a texel's residual norm at level λ: ``sqrt(yy − 2 λ num + λ² den)``; its rows' weights ``sw²`` sum to 1 / Ī²
    over its views whatever their number — the fusion's weights are normalised per texel — so it is the views'
    weighted RMS relative residual; divided by ``sqrt(Σ sw²)``, i.e. made absolute, the sun side's highlights were
    cut first and the clean sphere's level fell to 0.021 of 0.052 at c = 20: not done, ksmap20). Each step weights
    the texels by their residual at the level and takes the pooled level under those weights.

    The start (ksmap20): the texels' own ``num / den`` median weighted by ``den`` (what each texel weighs in the
    pooled level) capped at its 99th percentile, i.e. the pooled level's median, unmoved by a few texels that
    disagree (a texel darkened x0.1 in all views, its rows weighted 100x by the relative weights, pulled the pooled
    level to a third). The unweighted median it replaces is the level of the many weak texels: on the shaded-side
    sphere, whose given sky is too bright where only the shaded side reflects, it started at 0.020, where the texels
    that carry the sun's highlight had the largest residuals, and at c = 6 the level stayed there (pooled 0.052).
    A warning is logged when the robust level and the pooled one differ 2x or more (the texels disagree: worth a
    look). Off (``refine_robust_c`` 0): the pooled level, all weights 1."""
    w = np.ones(len(num))
    d = float(den.sum())
    pooled = float(num.sum()) / d if d > 0 else 0.0
    if not (math.isfinite(cfg.refine_robust_c) and cfg.refine_robust_c > 0) or cfg.refine_robust_iterations < 1:
        return pooled, w
    has = den > 0
    if not has.any():
        return 0.0, w

    def resid(level: float) -> np.ndarray:
        return np.sqrt(np.maximum(yy - 2.0 * level * num + level * level * den, 0.0))

    # the start: the texels' k̂ median weighted by their precision in the pooled level (den), capped at its 99th
    # percentile — the pooled level's texels without the few whose relative rows weigh 100x
    k_t = num[has] / den[has]
    level = float(weighted_median(k_t[:, None], np.minimum(den[has], float(np.quantile(den[has], 0.99)))[:, None])[0])
    for _ in range(cfg.refine_robust_iterations):
        w = tukey_texel_weights(resid(level), cfg.refine_robust_c)
        d = float(w @ den)
        level = float(w @ num) / d if d > 0 else 0.0
    if (pooled > 0 and level > 0 and max(level / pooled, pooled / level) >= 2.0) or (pooled > 0) != (level > 0):
        log.warning("specular light refinement: the robust k_s level %.3g and the pooled %.3g differ 2x or more "
                    "(%d of %d texels weighted below 0.5): the texels disagree", level, pooled,
                    int(np.count_nonzero(w < 0.5)), len(w))
    return level, w


@dataclass(frozen=True)
class LightRows:
    """The light step's rows at the refinement's texels (:func:`light_rows`; M texels, V views, J cells + the sun):
    ``kern`` (V, M, J + 1) float32 the lobe kernel (:func:`lobe_kernel`), ``k_mean`` (M, J + 1) its views' mean
    under the fusion's normalised weights, ``yd`` (V, M, 3) the views' deviations ``I_v − Ī``, ``sw`` (V, M) each
    row's weight (``sqrt(w̃)``, over Ī when ``refine_relative``), ``sw2`` (V, M, 1) its square, ``yy`` (M,)
    ``Σ sw² |ΔI|²`` per texel, ``chunks`` the texel slices the sums run over."""

    kern: np.ndarray
    k_mean: np.ndarray
    yd: np.ndarray
    sw: np.ndarray
    sw2: np.ndarray
    yy: np.ndarray
    chunks: tuple[slice, ...]

    def kern_dev(self, sl: slice) -> np.ndarray:
        """(V, m, J + 1) float64: the chunk's kernel deviations from the views' mean (no full-size copy: at
        M = 5000 the full float64 deviations and a cast copy of each chunk held 883 MiB, this 462)."""
        return self.kern[:, sl] - self.k_mean[None, sl]


def light_rows(values: np.ndarray, weights: np.ndarray, kern: np.ndarray, cfg: SpecularConfig) -> LightRows:
    """The light step's rows (:class:`LightRows`) from the views' samples ``values`` / ``weights`` (V, M, 3) /
    (V, M) and the lobe kernel ``kern`` (V, M, J + 1); ``refine_relative`` weights each texel's rows by 1 / Ī² (the
    views' noise is relative: the side away from the sun, dim, counts by its relative error)."""
    w = np.asarray(weights, np.float64)
    wt = w / np.maximum(w.sum(0), 1e-12)[None]
    k_mean = np.einsum("vm,vmj->mj", wt, kern)  # (M, J + 1) float64; the deviations kern - k_mean by chunks
    yd = values - np.einsum("vm,vmc->mc", wt, values)[None]
    sw = np.sqrt(wt)
    if cfg.refine_relative:  # the views' noise is relative: a texel's rows count by their error relative to Ī
        i_bar = luminance(np.einsum("vm,vmc->mc", wt, values))
        sw = sw / np.maximum(i_bar, 1e-3 * max(float(np.median(i_bar)), 1e-12))[None, :]
    sw2 = sw[..., None] ** 2
    yy = np.einsum("vmc,vmc->m", sw2 * yd, yd)  # (M,) Σ sw² |ΔI|² per texel
    chunks = tuple(slice(s0, s0 + cfg.chunk_texels) for s0 in range(0, kern.shape[1], cfg.chunk_texels))
    return LightRows(kern, k_mean, yd, sw, sw2, yy, chunks)


def refine_scale_weights(t_all: np.ndarray, dirs_scan: np.ndarray, omega: np.ndarray,
                         sun_dir: np.ndarray | None, cfg: SpecularConfig) -> np.ndarray:
    """(J + 1,) ``f`` with ``f @ light`` the irradiance the refinement keeps (``refine_scale``): ``"texels"`` the
    refinement's texels' summed (``t_all`` (M, J + 1), :func:`cell_and_sun_transfer`), ``"front"`` the frontal
    irradiance (scan frame +z)."""
    front = np.append(np.maximum(dirs_scan[:, 2], 0.0) * omega, 0.0 if sun_dir is None else max(float(sun_dir[2]), 0))
    if cfg.refine_scale == "texels":  # the irradiance the refinement's texels receive, summed
        front = t_all.sum(0)
    elif cfg.refine_scale != "front":
        raise ValueError(f"refine_scale {cfg.refine_scale!r}: 'front' or 'texels'")
    return front


def irradiance_hold(t_all: np.ndarray, l_d: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(Q (J + 1, J + 1), c (J + 1, 3)): the normal equations of holding each texel's irradiance ``t_all @ light``
    to the diffuse fit's ``t_all @ l_d``, relative (rows over its luminance: ``refine_hold``)."""
    e_d = t_all @ l_d
    inv = 1.0 / np.maximum(luminance(e_d), 1e-6 * max(float(luminance(e_d).max()), 1e-30))
    return (t_all * inv[:, None] ** 2).T @ t_all, (t_all * inv[:, None] ** 2).T @ e_d


def lobe_deviations(rows: LightRows, light: np.ndarray) -> np.ndarray:
    """(V, M, 3): the predicted lobe's deviations under ``light`` (J + 1, 3), ``S_v − S̄ = kern @ L − k_mean @ L``:
    no deviation pass, and by chunks cast to float64 for one matrix product each (the float32 x float64 einsum over
    the full kernel was 2x slower than the deviations' pass it replaces)."""
    kern, nk = rows.kern, rows.kern.shape[2]
    sd = np.empty(rows.yd.shape)
    for sl in rows.chunks:
        sd[:, sl] = (kern[:, sl].astype(np.float64).reshape(-1, nk) @ light).reshape(len(kern), -1, 3)
    sd -= (rows.k_mean @ light)[None]
    return sd


def light_step_weights(rows: LightRows, sd: np.ndarray, k: np.ndarray, first: bool,
                       cfg: SpecularConfig) -> tuple[float | None, np.ndarray, np.ndarray | None] | None:
    """(level, rw (M,), ku) for the light step under the lobe deviations ``sd`` (:func:`lobe_deviations`), or None
    where the light is to be kept. ``refine_k="global"``: the one k_s level (:func:`robust_level`, the least squares
    of the step's own rows, each texel Tukey-weighted by its residual), ``ku`` None; None when no level is above 0,
    or on the ``first`` step a level within 5 standard errors of 0. ``"texel"`` / ``"closed"``: each texel's own
    ``k`` (M,) as ``ku``, its weight its residual's under it, level None; ``"closed"`` keeps the light on the first
    step where the one level would (no lobe, or only noise)."""
    num = np.einsum("vmc,vmc->m", rows.sw2 * rows.yd, sd)  # (M,) per texel Σ sw² ⟨ΔI, ΔS⟩ and Σ sw² |ΔS|²
    den = np.einsum("vmc,vmc->m", rows.sw2 * sd, sd)
    yy = rows.yy
    if cfg.refine_k == "texel" or (cfg.refine_k == "closed" and not first):  # each texel its own k_s, weighted by
        return None, texel_residual_weights(num, den, yy, k, cfg), k  # its residual under it
    # the one k_s level: least squares on the light step's own rows, this light, each texel weighted by its residual
    # (robust_level: a few texels that disagree do not set it)
    level, rw = robust_level(num, den, yy, cfg)
    if not level > 1e-9:  # no lobe the views show (matte, cross-polarised, uniform light; 1e-9: a reflectance far
        return None  # below what an image holds, above the rounding of no signal): keep the light
    if first:  # the level must stand out of the views' noise (its standard error; a matte subject's noise gives a
        # level of either sign, and a light fitted to it moved 163 % L1). Only the first iteration: there the light
        # is the given one, independent of these rows, so level / se is a t-statistic; after a light step the light
        # was fitted to the same rows and the ratio no longer tests for a lobe.
        n_rows = float(np.count_nonzero(rows.sw * (rw > 0)[None]))
        res = float(rw @ np.maximum(yy - 2.0 * level * num + level * level * den, 0.0))
        se = math.sqrt(res / max(n_rows - 1.0, 1.0) / float(rw @ den))
        if level < 5.0 * se:
            log.info("specular light refinement: k_s level %.3g below 5 standard errors (%.3g), the light kept",
                     level, se)
            return None
    if cfg.refine_k == "closed":  # the lobe stands out of the noise: each texel its own closed form from here on
        return None, texel_residual_weights(num, den, yy, k, cfg), k
    if cfg.refine_k == "shrunk":  # each texel's closed form in these rows, shrunk toward the level by its precision
        tau = cfg.refine_k_shrink * float(np.median(den[den > 0])) if (den > 0).any() else 0.0
        ku = np.maximum((num + tau * level) / np.maximum(den + tau, 1e-30), 0.0)
        return None, texel_residual_weights(num, den, yy, ku, cfg), ku
    return level, rw, None


def texel_residual_weights(num: np.ndarray, den: np.ndarray, yy: np.ndarray, k: np.ndarray,
                           cfg: SpecularConfig) -> np.ndarray:
    """(M,) each texel's Tukey biweight (:func:`tukey_texel_weights`) of its residual norm under its own ``k``."""
    return tukey_texel_weights(np.sqrt(np.maximum(yy - 2.0 * k * num + k * k * den, 0.0)),
                               cfg.refine_robust_c if cfg.refine_robust_iterations > 0 else 0.0)


def light_step(rows: LightRows, rw: np.ndarray, level: float | None, ku: np.ndarray | None, l_d: np.ndarray,
               hold: tuple[np.ndarray, np.ndarray] | None, front: np.ndarray, e0: np.ndarray,
               cfg: SpecularConfig) -> np.ndarray | None:
    """(J + 1, 3) the light of one step (None: the step has no rows, k_s 0 everywhere): the normal equations of the
    rows weighted by ``rw`` (by chunks of texels; ``ku`` None: ``level² Σ (dev sw)ᵀ(dev sw)``, else each texel's own
    ``ku``), ridged toward the diffuse fit's ``l_d``, with the irradiance ``hold`` (:func:`irradiance_hold`) when
    given, solved, clipped at 0 and scaled to keep ``front @ light == e0``."""
    nk = rows.kern.shape[2]
    swr = rows.sw * np.sqrt(rw)[None]
    ata, atb = np.zeros((nk, nk)), np.zeros((nk, 3))
    for sl in rows.chunks:  # the normal equations by chunks of texels; "global": level² Σ (dev sw)ᵀ(dev sw)
        a = rows.kern_dev(sl)
        a *= (swr[:, sl] if ku is None else ku[None, sl] * swr[:, sl])[..., None]
        a = a.reshape(-1, nk)
        ata += a.T @ a
        atb += a.T @ (rows.yd[:, sl] * swr[:, sl, None]).reshape(-1, 3)
    if ku is None:
        ata *= level * level
        atb *= level
    if not np.trace(ata) > 0:  # k_s 0 everywhere: the light step has no rows
        return None
    lam = cfg.refine_ridge * np.trace(ata) / nk
    rhs = atb + lam * l_d
    q = ata + lam * np.eye(nk)
    if hold is not None:
        hold_q, hold_c = hold
        mu = cfg.refine_hold * np.trace(ata) / max(float(np.trace(hold_q)), 1e-30)
        q, rhs = q + mu * hold_q, rhs + mu * hold_c
    light = np.maximum(np.linalg.solve(q, rhs), 0.0)
    light *= (e0 / np.maximum(front @ light, 1e-12))[None]
    return light


def refined_envfit(efit: EnvFit, light: np.ndarray, l_d: np.ndarray, sky: np.ndarray, sun_dir: np.ndarray | None,
                   dirs_scan: np.ndarray, height_px: int) -> EnvFit:
    """``efit`` with the refined ``light`` (J + 1, 3: the cells, then the sun) as its cells (the sun back in its
    cell, as ``light_env.exr`` holds it) and sun; logs the upper / lower sky and the sun against the diffuse fit's
    (``sky``, ``l_d``)."""
    from dataclasses import replace

    cells = light[:-1].reshape(efit.light.shape).copy()
    new_sun = None if sun_dir is None else light[-1]
    if sun_dir is not None:
        from hdri.sphere import direction_to_uv

        u, v = direction_to_uv(np.asarray(sun_dir))
        j, i = min(int(v * height_px), height_px - 1), min(int(u * 2 * height_px), 2 * height_px - 1)
        cells[j, i] += new_sun / pixel_solid_angles(height_px, 2 * height_px)[j]
    up = dirs_scan[:, 1] > 0
    log.info("specular light refinement: upper sky x%.2f, lower x%.2f, sun x%.2f of the diffuse fit",
             luminance(light[:-1][up]).sum() / max(luminance(sky[up]).sum(), 1e-12),
             luminance(light[:-1][~up]).sum() / max(luminance(sky[~up]).sum(), 1e-12),
             float(luminance(light[-1]) / max(float(luminance(l_d[-1])), 1e-12)))
    return replace(efit, light=cells.astype(np.float32), sun_rgb=new_sun)


def refine_light(rc: Raycaster, points_m: np.ndarray, normals: np.ndarray, cam_centres: np.ndarray,
                 values: np.ndarray, weights: np.ndarray, efit: EnvFit, to_scan_rot: np.ndarray, height_px: int,
                 roughness: float, cfg: SpecularConfig, sun_transfer: np.ndarray | None = None,
                 spread: np.ndarray | None = None) -> EnvFit:
    """The fitted light refined on the view-dependent signal of the texels given (by :func:`fit_specular`: those that
    see the strongest highlight and ``refine_spread_texels`` spread over the skin): the diffuse-only fit is a smooth
    sky that explains the shading but not the reflections (docs/nersemble_scan.md, "Specular estimation"). The
    views' deviations ``I_v − Ī = k_s(x) Σ_j ΔK_vj(x) L_j`` are bilinear in (k_s, L): alternate L | k_s (ridge toward
    the diffuse fit's light, ``refine_ridge`` · tr(AᵀA)/(J + 1) over the J cells and the sun, clipped at 0) and
    k_s | L (the closed form), the scale fixed by keeping the diffuse fit's irradiance summed over these texels (``refine_scale="texels"``: what the
    diffuse data fix, and the albedo's scale, which k_s shares, comes from; or ``"front"``: its frontal irradiance,
    its white level). The light step (issue 20's sky20; docs/nersemble_scan.md, "The sky the lobe sees"):
    ``refine_k="global"`` gives every texel one k_s level, the least squares of the light step's own rows under the
    current light (Σ sw² ⟨ΔI, ΔS⟩ / Σ sw² |ΔS|²; not the median k̂, which is 0 — a singular step — when over half
    the texels' k̂ clip at 0), so a texel whose views show less lobe than the light predicts darkens the light rather
    than its own k_s (``"texel"``: its own closed form, which absorbs it); no level above 0 (a matte or
    cross-polarised subject, a uniform light), a first level within 5 of its standard errors of 0 (a matte subject's
    noise: ``se = sqrt(Σ sw² |ΔI − level ΔS|² / (n − 1) / Σ sw² |ΔS|²)`` over the n rows, tested on the first
    iteration only, where the light is the given one and not yet fitted to these rows) or no rows keep the light as
    it is;
    ``refine_relative`` weights each texel's rows by 1 / Ī² (the views' noise is relative: the side away from the
    sun, dim, counts by its relative error); ``refine_hold`` > 0 adds rows that hold each texel's irradiance to the
    diffuse fit's, relative (what the diffuse data fix: the low-frequency sky), weighted ``refine_hold`` times the
    deviations' trace. Each light step weights each texel's rows by its Tukey biweight (its residual norm under the
    current light and level, ``refine_robust_c`` MADs above the median: :func:`robust_level`, issue 20's robust20),
    so a few texels that disagree (darkened in every view, a glint) do not set the level or the light; the hold rows
    are not reweighted (they do not read the views). ``refine_k="closed"`` gives each texel its own closed form
    under the current light from the first step (the first step's lobe test still the one level's), ``"shrunk"``
    that closed form shrunk toward the level; ``spread`` (V, M) widens the step's lobe by the footprint when
    ``refine_footprint`` (issue 20's ksfix23: with both and the views' clipped samples out, the fixture's true light
    is kept; docs/nersemble_scan.md, "The refinement's fixed point"). ``sun_transfer`` (M,): the sun's transfer at
    the texels when already ray-tested (the light fit's, same offset); the cells' are cast once
    (:func:`cell_and_sun_transfer`) for the kernel, the scale and the hold.

    Stages: the rows (:func:`light_rows`), the scale (:func:`refine_scale_weights`) and the hold
    (:func:`irradiance_hold`) once; per iteration the predicted lobe's deviations (:func:`lobe_deviations`), the
    texels' weights and the k_s level (:func:`light_step_weights`) and the light step (:func:`light_step`); the
    refined light as an ``EnvFit`` (:func:`refined_envfit`)."""
    if cfg.refine_footprint and spread is None:
        log.warning("specular light refinement: refine_footprint without the views' footprint spread (fit_specular "
                    "without focal_px): the light step's lobe is not widened")
    sky, sun_dir, sun_rgb = sky_and_sun(efit, height_px)
    dirs_scan, omega = light_grid(height_px)
    rot = np.asarray(to_scan_rot, np.float64)
    dirs = dirs_scan @ rot
    sun_w = None if sun_dir is None else np.asarray(sun_dir) @ rot
    # the cells' and the sun's transfer at the texels, ray-tested once: the kernel, the scale and the hold need it
    t_all = cell_and_sun_transfer(rc, points_m, normals, dirs, omega, sun_w, cfg, sun_transfer)
    kern = lobe_kernel(rc, points_m, normals, cam_centres, dirs, omega, sun_w, roughness, cfg, t_all,
                       spread if cfg.refine_footprint else None)
    l_d = np.vstack([sky, np.zeros((1, 3)) if sun_rgb is None else np.asarray(sun_rgb)[None]])
    front = refine_scale_weights(t_all, dirs_scan, omega, sun_dir, cfg)
    e0 = front @ l_d
    rows = light_rows(values, weights, kern, cfg)
    hold = irradiance_hold(t_all, l_d) if cfg.refine_hold > 0 else None  # each texel's irradiance held, relative
    k = np.full(len(points_m), 0.05)
    light = l_d
    stepped = False  # whether a light step ran (none: the light comes back as given)
    for it in range(cfg.refine_iterations):
        if cfg.refine_k == "closed":  # each texel's closed form under the current light, from the first step
            k = np.maximum(per_texel(values, weights, np.einsum("vmj,jc->vmc", kern, light))[0], 0.0)
        step = light_step_weights(rows, lobe_deviations(rows, light), k, it == 0, cfg)
        if step is None:
            break
        level, rw, ku = step
        new = light_step(rows, rw, level, ku, l_d, hold, front, e0, cfg)
        if new is None:
            break
        light, stepped = new, True
        log.debug("specular light refinement, step %d: %d of %d texels weighted below 0.5", it,
                  int(np.count_nonzero(rw < 0.5)), len(rw))
        if cfg.refine_k == "texel":  # each texel's k_s for the next light step ("global" takes its level instead)
            k = np.maximum(per_texel(values, weights, np.einsum("vmj,jc->vmc", kern, light))[0], 0.0)
    if not stepped:
        log.info("specular light refinement: no view-dependent signal at the texels, the light kept")
        return efit
    return refined_envfit(efit, light, l_d, sky, sun_dir, dirs_scan, height_px)


def fit_weights(values: np.ndarray, weights: np.ndarray, clipped: np.ndarray | None, mode: str) -> np.ndarray:
    """(V, M) the specular fit's sample weights from the fused ``weights`` (V, M) and ``values`` (V, M, 3): a sample
    with a channel at the sensor's linear top (``envfit.SATURATED``) is no observation of the lobe and is out
    (``envfit.unsaturated_weights``), and so is one ``clipped`` (V, M) flags under ``mode`` "drop"; under
    "censored" a flagged sample stays, at the top too: a lower bound in the per-texel fits (left out, its texel
    loses the peak view and the lobe reads wider: the roughness 0.368 for 0.35 at 2200 x 3208 / 2, 0.351 with
    them in; docs/nersemble_scan.md "Censored, kept or dropped", cens24)."""
    uncut = unsaturated_weights(values, weights, clipped=clipped if mode == "drop" else None)
    if clipped is None or mode != "censored":
        return uncut
    return np.where(np.asarray(clipped, bool), weights, uncut)


def fit_specular(rc: Raycaster, points_m: np.ndarray, normals: np.ndarray, cam_centres: np.ndarray,
                 values: np.ndarray, weights: np.ndarray, efit: EnvFit, to_scan_rot: np.ndarray, height_px: int,
                 skin: np.ndarray, rows: np.ndarray, cols: np.ndarray, size_px: int,
                 config: SpecularConfig | None = None, focal_px: np.ndarray | None = None,
                 curvature: np.ndarray | None = None, sun_transfer: np.ndarray | None = None,
                 clipped: np.ndarray | None = None) -> SpecularFit:
    """The fit of the module docstring. Texel arrays (M, ...): world-frame ``points_m``/``normals``; ``values`` /
    ``weights`` (V, M, 3) / (V, M) the views' samples; ``skin`` (M,) bool; ``rows``/``cols`` the texels' places in
    the ``size_px``² texture; ``cam_centres`` (V, 3) world; ``focal_px`` (V,) the views' focal lengths in pixels of
    the images sampled (None: no footprint filtering); ``curvature`` (M,) :func:`curvature_per_m` when the caller
    has it; ``sun_transfer`` (M,) the sun's transfer at the texels when ray-tested already (:func:`lobe_signal`);
    ``clipped`` (V, M) bool the samples clipped in the encoded values, as ``SpecularConfig.clipped`` says (None:
    none known). The release passes :func:`fit_weights` as ``weights``: under ``"censored"`` a flagged sample at the
    linear top has its weight, and the light step (``refine_light``) leaves those out."""
    cfg = config or SpecularConfig()
    spread = None
    if focal_px is not None:
        if curvature is None:
            curvature = curvature_per_m(points_m, normals, rows, cols, size_px)
        spread = footprint_spread(points_m, normals, curvature, cam_centres, np.asarray(focal_px, np.float64))
    m = len(points_m)
    values = np.asarray(values, np.float64)
    weights = np.asarray(weights, np.float64)
    cens = None  # the per-texel fits' censored samples ("censored")
    if clipped is not None and cfg.clipped == "drop":
        weights = np.where(clipped, 0.0, weights)
    elif clipped is not None and cfg.clipped == "censored":
        cens = np.asarray(clipped, bool)
    seen = (weights > 0).sum(0) >= 2
    # roughness: a search on the skin texels where some view sees a highlight
    cand = np.flatnonzero(skin & seen)
    if len(cand) > 4 * cfg.max_fit_texels:
        cand = cand[np.linspace(0, len(cand) - 1, 4 * cfg.max_fit_texels).astype(np.int64)]
    mid = cfg.roughness_grid[len(cfg.roughness_grid) // 2]
    def sun_at(idx):
        return None if sun_transfer is None else sun_transfer[idx]

    probe = lobe_signal(rc, points_m[cand], normals[cand], cam_centres, efit, to_scan_rot, height_px, (mid,), cfg,
                        None if spread is None else spread[:, cand], sun_at(cand))[0]
    _, prec, _, _, _ = per_texel(values[:, cand], weights[:, cand], probe, None if cens is None else cens[:, cand])
    strong = cand[np.argsort(-prec)[: cfg.max_fit_texels]]
    strong.sort()

    def roughness_search(light: EnvFit) -> tuple[float, dict[float, float]]:
        """The roughness of the least relative residual on the strong texels under ``light`` (and the residuals)."""
        sig = lobe_signal(rc, points_m[strong], normals[strong], cam_centres, light, to_scan_rot, height_px,
                          cfg.roughness_grid, cfg, None if spread is None else spread[:, strong], sun_at(strong))
        c_s = None if cens is None else cens[:, strong]
        res = {float(r): float(np.mean(per_texel(values[:, strong], weights[:, strong], sig[k], c_s)[2]))
               for k, r in enumerate(cfg.roughness_grid)}
        return (search_vertex(res) if cfg.roughness_vertex else min(res, key=res.get)), res

    if cfg.refine_light:
        r_refine = roughness_search(efit)[0] if cfg.refine_roughness == "search" else mid
        few = cand[np.argsort(-prec)[: cfg.refine_texels]]
        if cfg.refine_spread_texels > 0:  # and texels evenly spread over the head: the side away from the sun too
            region = seen if cfg.refine_spread_region == "covered" else skin & seen
            rest = np.setdiff1d(np.flatnonzero(region), few)
            if len(rest):
                pick = np.linspace(0, len(rest) - 1, min(cfg.refine_spread_texels, len(rest))).astype(np.int64)
                few = np.union1d(few, rest[pick])
        few.sort()
        w_refine = weights[:, few]
        if cens is not None:  # the censored samples at the linear top: lower bounds, not the light step's data
            w_refine = np.where(cens[:, few], unsaturated_weights(values[:, few], w_refine), w_refine)
        if cfg.refine_clip_rel > 0:  # each view's clipped samples out (the clip level: the view's largest value)
            vmax = np.array([values[v][weights[v] > 0].max(0) if (weights[v] > 0).any() else np.full(3, np.inf)
                             for v in range(len(values))])
            near_top = (values[:, few] >= cfg.refine_clip_rel * vmax[:, None, :]).any(2)
            w_refine = np.where(near_top, 0.0, w_refine)
        efit = refine_light(rc, points_m[few], normals[few], cam_centres, values[:, few], w_refine, efit,
                            to_scan_rot, height_px, r_refine, cfg, sun_at(few),
                            None if spread is None else spread[:, few])
    rough, search = roughness_search(efit)
    # k_s per texel at that roughness, then regularised in the texture
    sig_all = lobe_signal(rc, points_m, normals, cam_centres, efit, to_scan_rot, height_px, (rough,), cfg, spread,
                          sun_transfer)[0]
    k_hat, prec, _, i_bar, s_bar = per_texel(values, weights, sig_all, cens)
    prec = np.where(seen, prec / cfg.noise_rel**2, 0.0)
    k_s, confidence, k_global = regularised_map(k_hat, prec, skin, rows, cols, size_px, cfg)
    diffuse_radiance = i_bar - k_s[:, None] * s_bar
    log.info("specular fit: roughness %.2f (search %s), k_s on skin median %.4f, mean confidence %.2f", rough,
             ", ".join(f"{r:.2f}:{v:.2e}" for r, v in search.items()), float(np.median(k_s[skin])) if skin.any()
             else math.nan, float(confidence.mean()) if m else 0.0)
    return SpecularFit(k_s.astype(np.float32), confidence.astype(np.float32), float(rough),
                       diffuse_radiance, search,
                       float(np.median(k_s[skin])) if skin.any() else k_global, efit)
