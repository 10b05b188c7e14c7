"""Visibility-aware inverse lighting: a coarse equirect environment fitted jointly with the albedo
(docs/nersemble_scan.md, "Global light fit").

With the geometry known, irradiance is linear in the environment radiance ``L`` (one value per channel and cell of
a coarse H x 2H equirect in the scan frame, docs/conventions.md)::

    E(x) = Σ_j L_j · V(x, ω_j) · max(0, n(x)·ω_j) · Δω_j

``V`` is a Mitsuba ray test from the texel (offset along its normal) toward the cell centre ω_j: cast shadows of
the head on itself (nose, brows, chin) are in the model. Interreflection is ignored (the head's own bounce light
is then explained as a little extra environment light). Observed radiance is Lambertian: ``I_v(x) = ρ(x) E(x)/π``.

Fit (alternating, robust):

1. light | albedo prior ``P``: per channel, non-negative least squares
   ``min_{L ≥ 0} Σ_x w(x) (P(x) (T L)(x)/π − F(x))² + λ ‖D L‖²`` over the fitted texels (F the fused texture, w the
   fusion weights — the caller gives texels outside the skin a lower one, ``outside_skin_weight`` — times the
   shot-noise weights 1 / F; T the transfer matrix above, D the differences between 4-neighbour cells, wrapping in
   longitude, λ = ``smoothness`` · tr(AᵀWA) / J). The constant prior fits "albedo as uniform as possible", its
   scale with L;
2. albedo | light: ``ρ = π Σ_v w_v I_v E / Σ_v w_v E²`` over all inlier observations of every texel;
3. robust reweighting: texels whose albedo luminance is far from the median (brows, lips, moles) lose weight
   (Cauchy, scale ``robust_scale``) and step 1 runs again; a learned :class:`shfit.AlbedoPrior` can replace the
   constant prior;
4. shrinkage toward a uniform light: no light fit can tell low-frequency albedo variation that correlates with
   the normals (darker sides, redder cheeks) from shading, so a constant prior puts it into the light. With
   ``s`` the weighted std of ``log(E_fit / E_uniform)`` over the fitted texels (the shading the fit added beyond
   the ambient visibility) and ``c = albedo_contrast`` the prior std of such albedo variation, the light keeps
   ``k`` of its departure from the best uniform light (:func:`shrink_to_uniform`): the SCAD threshold rule on
   the amplitude ``s`` with threshold ``c`` (:func:`scad_keep`: ``k = max(0, s − c)/s`` up to 2c, all of it beyond
   3.7c): a sun or a sky (s ≫ c) stays as fitted, a uniform light stage (s ≈ c) is not turned into a directional
   one.

A sun is a point: in a cell model its shadow edges fall at the cell centre's direction, up to half a cell (5.6° at
16 x 32) off. With ``sun`` on, after the first pass a directional light with exact visibility is added as one more
non-negative unknown, its direction searched on a grid around the brightest cell (two passes, one cell then a
third of it); the cells keep the sky.

The scale ambiguity is fixed as for the SH fit: per channel, the unoccluded irradiance on a surface facing +Z (scan
frame) is neutral with luminance π · ``white_level``.
"""

from __future__ import annotations

import logging
import math
from dataclasses import dataclass

import numpy as np
from scipy.linalg import cho_factor, solve_triangular
from scipy.optimize import nnls

from hdri.sphere import direction_to_uv, luminance, pixel_directions, pixel_solid_angles
from nersemble_scan.raycast import Raycaster
from nersemble_scan.shfit import AlbedoPrior, ConstantPrior, fit_residuals, solve_albedo

log = logging.getLogger(__name__)


@dataclass(frozen=True)
class EnvFitConfig:
    height_px: int = 16  # the light map is height x 2·height cells
    smoothness: float = 3e-3
    normal_offset_m: float = 5e-4
    max_fit_texels: int = 24000
    outside_skin_weight: float = 0.3  # covered texels outside the landmark skin mask count this much in the light fit
    iterations: int = 3
    robust_scale: float = 0.25
    white_level: float = 1.0
    chunk_texels: int = 4096
    shadow_fraction: float = 0.25  # a skin texel is "in shadow" when E < this × median skin E
    sun: bool = True  # refine a directional sun (continuous direction, exact visibility) on top of the cells
    sun_search_steps: int = 7  # candidates per axis in each of the two search passes
    albedo_contrast: float = 0.04  # prior std of the skin's log-albedo variation a light can mimic; 0: no shrinkage
    shot_noise: bool = True  # weight the light fit's residuals by 1 / signal (shot noise); False: by the fusion weight
    shot_floor: float = 0.05  # ... with the signal floored at this share of its median


@dataclass(frozen=True)
class EnvFit:
    """``light`` (H, 2H, 3) radiance in the scan frame (normalised); ``albedo`` (M, 3) and ``irradiance`` (M, 3) of
    every texel; residuals as in ``shfit``; ``iterations`` run; ``prior`` name."""

    light: np.ndarray
    albedo: np.ndarray
    irradiance: np.ndarray
    data_rel: float
    light_rel: float
    iterations: int
    prior: str
    sun_direction: np.ndarray | None = None  # (3,) scan frame, when the sun was refined
    sun_rgb: np.ndarray | None = None  # (3,) its radiance × solid angle (irradiance at normal incidence)
    shading_std: float = math.nan  # weighted std of log(E_fit / E_uniform) on the fitted texels, before shrinkage
    kept: float = 1.0  # share of the fitted light's departure from a uniform light that was kept (shrinkage)

    def to_json(self) -> dict:
        out = {"light_map_hw": list(self.light.shape[:2]), "light_map_frame": "scan (docs/conventions.md equirect)",
               "data_residual_rel": float(self.data_rel), "light_residual_rel": float(self.light_rel),
               "iterations": int(self.iterations), "prior": self.prior,
               "shading_std_log": float(self.shading_std), "kept_vs_uniform": float(self.kept)}
        if self.sun_direction is not None:
            out["sun"] = {"direction_scan": [float(x) for x in self.sun_direction],
                          "irradiance_rgb": [float(x) for x in self.sun_rgb],
                          "note": "a directional light on top of the cells; light_env.exr holds it in its cell"}
        return out


def light_grid(height_px: int) -> tuple[np.ndarray, np.ndarray]:
    """Cell directions (J, 3) and solid angles (J,) of the H x 2H light map, row-major."""
    h, w = int(height_px), 2 * int(height_px)
    dirs = pixel_directions(h, w).reshape(-1, 3)
    omega = np.repeat(pixel_solid_angles(h, w), w)
    return dirs, omega


def transfer(rc: Raycaster, points_m: np.ndarray, normals: np.ndarray, dirs: np.ndarray, omega: np.ndarray,
             offset_m: float = 5e-4) -> np.ndarray:
    """(M, J) float32: ``V(x, ω_j) max(0, n·ω_j) Δω_j`` — points, normals and directions in the mesh's frame."""
    cos = np.asarray(normals, np.float64) @ dirs.T
    lit = cos > 0
    out = np.where(lit, cos * omega[None, :], 0.0).astype(np.float32)
    rows, cols = np.nonzero(lit)
    if len(rows):
        origins = points_m[rows] + offset_m * normals[rows]
        far = origins + dirs[cols] * 10.0  # 10 m: beyond any head
        blocked = rc.occluded(origins, far)
        out[rows[blocked], cols[blocked]] = 0.0
    return out


def smoothness_operator(height_px: int) -> np.ndarray:
    """(K, J) differences of 4-neighbour cells (longitude wraps)."""
    h, w = int(height_px), 2 * int(height_px)
    idx = np.arange(h * w).reshape(h, w)
    pairs = [np.stack([idx.ravel(), np.roll(idx, -1, axis=1).ravel()], 1),
             np.stack([idx[:-1].ravel(), idx[1:].ravel()], 1)]
    p = np.concatenate(pairs)
    d = np.zeros((len(p), h * w))
    d[np.arange(len(p)), p[:, 0]] = 1.0
    d[np.arange(len(p)), p[:, 1]] = -1.0
    return d


def nnls_quadratic(q: np.ndarray, c: np.ndarray) -> np.ndarray:
    """argmin_{x ≥ 0} xᵀQx − 2cᵀx for symmetric positive definite Q (via Cholesky: ‖Rx − R⁻ᵀc‖²)."""
    jitter = 1e-10 * float(np.trace(q)) / len(q)
    r, _ = cho_factor(q + jitter * np.eye(len(q)), lower=False)
    r = np.triu(r)
    b = solve_triangular(r, c, trans="T", lower=False)
    x, _ = nnls(r, b, maxiter=50 * len(q))
    return x


def fit_light_env(a: np.ndarray, fused: np.ndarray, weights: np.ndarray, prior_albedo: np.ndarray,
                  dmat: np.ndarray, smoothness: float) -> np.ndarray:
    """Per channel NNLS with the smoothness prior: L (K, 3) ≥ 0 with ``P · (A L) ≈ F`` (A = T / π, (M, K); ``dmat``
    (R, K) with zero columns for unknowns it does not smooth, e.g. the sun)."""
    out = np.zeros((a.shape[1], 3))
    dtd = dmat.T @ dmat
    for ch in range(3):
        ap = a * (prior_albedo[:, ch] * np.sqrt(np.maximum(weights, 0.0)))[:, None]
        q = ap.T @ ap
        lam = smoothness * float(np.trace(q)) / len(q)
        rhs = ap.T @ (fused[:, ch] * np.sqrt(np.maximum(weights, 0.0)))
        out[:, ch] = nnls_quadratic(q + lam * dtd, rhs)
    return out


def _tangent_basis(d: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    helper = np.array([0.0, 1.0, 0.0]) if abs(d[1]) < 0.9 else np.array([1.0, 0.0, 0.0])
    u = np.cross(d, helper)
    u /= np.linalg.norm(u)
    return u, np.cross(d, u)


def search_sun(rc: Raycaster, points_m: np.ndarray, normals: np.ndarray, a_sky: np.ndarray, target: np.ndarray,
               weights: np.ndarray, dmat: np.ndarray, smoothness: float, start_scan: np.ndarray,
               to_scan_rot: np.ndarray, radius_deg: float, steps: int = 7, offset_m: float = 5e-4) -> np.ndarray:
    """The sun direction (scan frame, unit (3,)) that best explains ``target`` (M,) (luminance of the fused texels)
    as a smooth sky plus one directional light with exact visibility. The sky is fitted once without the cells
    within 1.5 ``radius_deg`` of ``start_scan`` (the smoothness prior fills them in); each candidate direction then
    gets its best non-negative intensity in closed form on the sky's residual. Candidates: two passes of a
    ``steps`` x ``steps`` grid on the tangent plane, ``radius_deg`` then a third of it, around the best so far."""
    h = int(round(math.sqrt(a_sky.shape[1] / 2)))
    dirs, _ = light_grid(h)
    near = dirs @ np.asarray(start_scan, np.float64) >= math.cos(math.radians(1.5 * radius_deg))
    sw = np.sqrt(np.maximum(weights, 0.0))
    a_ex = np.where(near[None, :], 0.0, a_sky) * sw[:, None]
    q = a_ex.T @ a_ex
    lam = smoothness * float(np.trace(q)) / len(q)
    sky = nnls_quadratic(q + lam * dmat.T @ dmat, a_ex.T @ (target * sw))
    resid = target - a_sky @ sky
    best, best_gain = np.asarray(start_scan, np.float64), -math.inf
    radius = math.radians(radius_deg)
    for _ in range(2):
        u, v = _tangent_basis(best)
        centre = best
        cands = []
        for du in np.linspace(-radius, radius, steps):
            for dv in np.linspace(-radius, radius, steps):
                d = centre + math.tan(du) * u + math.tan(dv) * v
                cands.append(d / np.linalg.norm(d))
        t = transfer(rc, points_m, normals, np.asarray(cands) @ to_scan_rot, np.ones(len(cands)), offset_m)
        num = (weights[:, None] * t * resid[:, None]).sum(0)
        den = (weights[:, None] * t * t).sum(0)
        gain = np.where((num > 0) & (den > 0), num**2 / np.maximum(den, 1e-30), -math.inf)
        k = int(np.argmax(gain))
        if gain[k] > best_gain:
            best, best_gain = cands[k], float(gain[k])
        radius /= 3.0
    return best


def frontal_irradiance(light: np.ndarray, dirs: np.ndarray, omega: np.ndarray) -> np.ndarray:
    """(3,) unoccluded irradiance of a (J, 3) light on a surface facing +Z."""
    return (np.maximum(dirs[:, 2], 0.0) * omega) @ light


def fit_env_albedo(rc: Raycaster, points_m: np.ndarray, normals_world: np.ndarray, to_scan_rot: np.ndarray,
                   fused: np.ndarray, fit_weights: np.ndarray, values: np.ndarray, view_weights: np.ndarray,
                   config: EnvFitConfig | None = None, prior: AlbedoPrior | None = None) -> EnvFit:
    """The joint fit (module docstring). Texel arrays: ``points_m``/``normals_world`` (M, 3) in the mesh's (world)
    frame, ``fused`` (M, 3), ``fit_weights`` (M,) (0: not in the light fit), ``values``/``view_weights`` (V, M, 3) /
    (V, M) the per-view observations; ``to_scan_rot`` (3, 3) world → scan rotation (the light map's frame)."""
    from tqdm import tqdm

    cfg = config or EnvFitConfig()
    pri = prior or ConstantPrior()
    dirs_scan, omega = light_grid(cfg.height_px)
    dirs_world = dirs_scan @ np.asarray(to_scan_rot, np.float64)  # R^T d for row vectors
    m = len(points_m)
    fit_idx = np.flatnonzero(fit_weights > 0)
    if len(fit_idx) == 0:
        raise ValueError("light fit: no texel with weight > 0 (nothing covered on the skin)")
    if len(fit_idx) > cfg.max_fit_texels:  # deterministic, evenly spread subset
        fit_idx = fit_idx[np.linspace(0, len(fit_idx) - 1, cfg.max_fit_texels).astype(np.int64)]
    t_fit = np.concatenate([transfer(rc, points_m[fit_idx[i:i + cfg.chunk_texels]],
                                     normals_world[fit_idx[i:i + cfg.chunk_texels]], dirs_world, omega,
                                     cfg.normal_offset_m) for i in range(0, len(fit_idx), cfg.chunk_texels)])
    a = t_fit.astype(np.float64) / math.pi
    dmat_sky = smoothness_operator(cfg.height_px)
    f_fit, w0 = fused[fit_idx].astype(np.float64), fit_weights[fit_idx].astype(np.float64)
    wl = w0 * shot_noise_weights(f_fit, cfg.shot_floor) if cfg.shot_noise else w0
    w = wl.copy()
    p = pri(None, normals_world[fit_idx], w0)
    sun_dir, t_sun = None, None
    light = np.zeros((len(omega), 3))
    sun_rgb = np.zeros(3)
    done = 0
    for it in range(max(1, cfg.iterations)):
        done = it + 1
        if it == 0 and cfg.sun:
            light = fit_light_env(a, f_fit, w, p, dmat_sky, cfg.smoothness)
            start = key_direction(light.reshape(cfg.height_px, 2 * cfg.height_px, 3))
            sun_dir = search_sun(rc, points_m[fit_idx], normals_world[fit_idx], a, luminance(f_fit / p), w, dmat_sky,
                                 cfg.smoothness, start, to_scan_rot, 180.0 / cfg.height_px, cfg.sun_search_steps,
                                 cfg.normal_offset_m)
            t_sun = transfer(rc, points_m[fit_idx], normals_world[fit_idx], (sun_dir @ to_scan_rot)[None], np.ones(1),
                             cfg.normal_offset_m)[:, 0].astype(np.float64)
        if t_sun is None:
            light = fit_light_env(a, f_fit, w, p, dmat_sky, cfg.smoothness)
            e_fit = t_fit @ light
        else:
            x = fit_light_env(np.c_[a, t_sun / math.pi], f_fit, w, p, np.c_[dmat_sky, np.zeros(len(dmat_sky))],
                              cfg.smoothness)
            light, sun_rgb = x[:-1], x[-1]
            e_fit = t_fit @ light + t_sun[:, None] * sun_rgb[None, :]
        rho = math.pi * f_fit / np.maximum(e_fit, 1e-12)
        lum = luminance(rho)
        med = float(np.median(lum[w0 > 0])) if np.any(w0 > 0) else 1.0
        dev = lum / max(med, 1e-12) - 1.0
        w = wl / (1.0 + (dev / cfg.robust_scale) ** 2)
        if not isinstance(pri, ConstantPrior):
            p = pri(rho, normals_world[fit_idx], w0)
    e_fit = t_fit @ light + (0.0 if t_sun is None else t_sun[:, None] * sun_rgb[None, :])
    light, sun_rgb, shading_std, kept = shrink_to_uniform(light, sun_rgb, e_fit, t_fit.sum(axis=1), p, f_fit, w0,
                                                          cfg.albedo_contrast)
    e0 = frontal_irradiance(light, dirs_scan, omega)
    if sun_dir is not None:
        e0 = e0 + max(float(sun_dir[2]), 0.0) * sun_rgb
    if np.any(e0 <= 0):
        raise ValueError(f"fitted light gives non-positive frontal irradiance {e0}; is the face lit from the front?")
    scale = math.pi * cfg.white_level / e0
    light, sun_rgb = light * scale[None, :], sun_rgb * scale
    irr = np.zeros((m, 3))
    for start in tqdm(range(0, m, cfg.chunk_texels), desc="irradiance", unit="chunk", leave=False,
                      disable=m < 8 * cfg.chunk_texels):
        sl = slice(start, start + cfg.chunk_texels)
        irr[sl] = transfer(rc, points_m[sl], normals_world[sl], dirs_world, omega, cfg.normal_offset_m) @ light
        if sun_dir is not None:
            irr[sl] += transfer(rc, points_m[sl], normals_world[sl], (sun_dir @ to_scan_rot)[None], np.ones(1),
                                cfg.normal_offset_m) @ sun_rgb[None, :]
    e_fit = t_fit @ light + (0.0 if t_sun is None else t_sun[:, None] * sun_rgb[None, :])
    floor = 0.02 * np.mean(irr[fit_weights > 0], axis=0, keepdims=True) if np.any(fit_weights > 0) else 1e-6
    e = np.maximum(irr, floor)
    albedo = solve_albedo(values, view_weights, e)
    data_rel, light_rel = fit_residuals(values, view_weights, albedo, e, f_fit, w0, p * e_fit / math.pi)
    log.info("env fit (%dx%d, %s prior): data residual %.4f, light residual %.4f; shading std %.3f, kept %.2f",
             cfg.height_px, 2 * cfg.height_px, pri.name, data_rel, light_rel, shading_std, kept)
    cells = light.reshape(cfg.height_px, 2 * cfg.height_px, 3).copy()
    if sun_dir is not None:  # the map holds the sun in its cell (energy preserving), the record its exact direction
        u, v = direction_to_uv(sun_dir)
        j, i = min(int(v * cfg.height_px), cfg.height_px - 1), min(int(u * 2 * cfg.height_px), 2 * cfg.height_px - 1)
        cells[j, i] += sun_rgb / pixel_solid_angles(cfg.height_px, 2 * cfg.height_px)[j]
    return EnvFit(cells.astype(np.float32), albedo, irr, data_rel, light_rel, done, pri.name,
                  None if sun_dir is None else sun_dir, None if sun_dir is None else sun_rgb, shading_std, kept)


def shot_noise_weights(signal: np.ndarray, floor: float = 0.05) -> np.ndarray:
    """(M,) relative weights ``median / max(lum, floor · median)`` of (M, 3) linear signals: the inverse variance
    of shot noise (variance ∝ signal), normalised to 1 at the median, so that a texel in the sky-lit shadow counts
    by its relative error rather than by its small absolute one. The floor keeps near-black texels (pupils,
    nostrils) from dominating."""
    lum = luminance(np.asarray(signal, np.float64))
    med = float(np.median(lum)) if len(lum) else 1.0
    if med <= 0:
        return np.ones(len(lum))
    return med / np.maximum(lum, floor * med)


def scad_keep(s: float, threshold: float, a: float = 3.7) -> float:
    """The share ``ŝ / s`` of an amplitude ``s`` ≥ 0 that the SCAD threshold rule (Fan & Li 2001, ``a`` = 3.7)
    keeps with threshold ``threshold``: soft thresholding up to 2·threshold (``ŝ = max(0, s − t)``), a linear blend up
    to ``a``·threshold, the amplitude untouched beyond (a clearly directional light is not biased toward uniform)."""
    t = float(threshold)
    if s <= 0:
        return 0.0
    if s <= 2.0 * t:
        est = max(0.0, s - t)
    elif s <= a * t:
        est = ((a - 1.0) * s - a * t) / (a - 2.0)
    else:
        est = s
    return est / s


def shrink_to_uniform(light: np.ndarray, sun_rgb: np.ndarray, e_fit: np.ndarray, e_unit: np.ndarray,
                      prior_albedo: np.ndarray, fused: np.ndarray, weights: np.ndarray, albedo_contrast: float,
                      ) -> tuple[np.ndarray, np.ndarray, float, float]:
    """Shrink a fitted light toward the uniform light by the share of its shading that the albedo could explain.

    ``e_fit`` (M, 3) the fitted irradiance on the fitted texels, ``e_unit`` (M,) the irradiance of a unit uniform
    light there (the ambient visibility), ``prior_albedo``/``fused``/``weights`` as in :func:`fit_light_env`. The
    uniform light ``L_u`` (per channel the best constant) is fitted to the same data; ``s² `` is the weighted
    variance of ``log(lum E_fit / E_unit)``: the shading the fit put in beyond the visibility. Of it, up to
    ``albedo_contrast²`` is what a light takes from an albedo that is not constant (darker sides, redder cheeks:
    low-frequency variation that correlates with normals, which no light fit can tell from shading). The departure
    is thresholded like a noisy amplitude (:func:`scad_keep`, threshold ``albedo_contrast``): ``L = L_u + k (L_fit −
    L_u)``, sun × k. A directional light (s > 3.7 albedo_contrast) is kept whole; under a uniform light (s ≈
    albedo_contrast) the fit falls back to the uniform light. Returns (light, sun_rgb, s, k)."""
    sw = np.maximum(weights, 0.0)
    floor = 0.02 * float(np.mean(e_unit[sw > 0])) if np.any(sw > 0) else 1e-6
    ratio = np.log(np.maximum(luminance(e_fit), floor) / np.maximum(e_unit, floor))
    mean = float((sw * ratio).sum() / max(sw.sum(), 1e-30))
    s = math.sqrt(float((sw * (ratio - mean) ** 2).sum() / max(sw.sum(), 1e-30)))
    if albedo_contrast <= 0:
        return light, sun_rgb, s, 1.0
    k = scad_keep(s, albedo_contrast)
    basis = prior_albedo * (e_unit / math.pi)[:, None]  # per channel the model of a unit uniform light
    level = (sw[:, None] * basis * fused).sum(0) / np.maximum((sw[:, None] * basis**2).sum(0), 1e-30)
    return (1.0 - k) * level[None, :] + k * light, k * np.asarray(sun_rgb, np.float64), s, k


# --------------------------------------------------------------------------- light diagnostics (pure)


def key_direction(light: np.ndarray, cone_deg: float = 25.0) -> np.ndarray:
    """Unit (3,) direction of the brightest compact light of an (H, W, 3) map: the power-weighted mean direction of
    the cells within ``cone_deg`` of the cell with the most power (luminance × solid angle)."""
    h, w = light.shape[:2]
    dirs = pixel_directions(h, w).reshape(-1, 3)
    power = luminance(light).reshape(-1) * np.repeat(pixel_solid_angles(h, w), w)
    top = dirs[int(np.argmax(power))]
    near = dirs @ top >= math.cos(math.radians(cone_deg))
    d = (power[near, None] * dirs[near]).sum(0)
    return d / max(float(np.linalg.norm(d)), 1e-12)


def sun_share(light: np.ndarray, sun_dir: np.ndarray, cone_deg: float = 20.0,
              normal: tuple[float, float, float] = (0.0, 0.0, 1.0)) -> float:
    """Share of the unoccluded irradiance on a surface facing ``normal`` that comes from within ``cone_deg`` of
    ``sun_dir`` (the sun/sky split of a map, on the face's front)."""
    h, w = light.shape[:2]
    dirs = pixel_directions(h, w).reshape(-1, 3)
    lum = luminance(light).reshape(-1)
    contrib = lum * np.repeat(pixel_solid_angles(h, w), w) * np.maximum(dirs @ np.asarray(normal, np.float64), 0.0)
    cone = dirs @ (np.asarray(sun_dir, np.float64) / np.linalg.norm(sun_dir)) >= math.cos(math.radians(cone_deg))
    total = float(contrib.sum())
    return float(contrib[cone].sum() / total) if total > 0 else 0.0
