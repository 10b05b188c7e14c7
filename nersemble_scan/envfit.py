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
5. the views' specular reflection (with the cameras given, ``EnvFitConfig.specular``): the renderers' GGX lobe
   reflects the sky into every view, an additive term that is view-independent to first order and on dark skin as
   large as the diffuse one in the sun's shadow (the fixture's second head: albedo luminance 0.07, k_s ≈ 0.06). A
   Lambertian model explains it as more sky, so the sun's share falls and the sun's shading stays in the albedo.
   The model of the fused texture becomes ``F = P (A L) + β Ḡ L`` (Ḡ: the fusion inliers' mean lobe kernel per
   cell and for the sun, :func:`view_lobes`, at ``specular_roughness``), β (3,) the specular albedo relative to
   the prior's, estimated after each light pass from the views' deviations from their mean, which are specular
   alone (:func:`lobe_scale`, on ``specular_texels`` texels, all the fusion's samples): with the sun, its column
   and the sky's are regressed separately and the sun's scale kept (the point sun's highlight is where the fit
   puts it; the smooth sky's reflections are not: on the test's sphere β came out 0.4–0.7 of the truth with one
   column, 0.73–0.78 with the sun's; where the sun's column is empty or negligible, a zero or a shadowed sun, the
   one column of the whole lobe instead, so the reflection is not silently turned off);
   after the shrinkage (step 4) changed the light, β is fitted again against the light it is removed with;
   the albedo is solved from the observations with each view's modelled reflection removed.

:func:`fit_env_albedo` runs these as named stages: inputs (:func:`_fit_texels`) → sun (:func:`_find_sun`) →
reflection model (:func:`_reflection`) → light (:func:`_alternate`, steps 1–3 and 5) → shrinkage
(:func:`_shrink`) → scale (:func:`_normalise`) → irradiance and diffuse observations at every texel
(:func:`_irradiance_pass`) → albedo. What does not read the views — the first two stages, the light's first pass
and the ray tests of the irradiance pass — is :func:`env_fit_inputs` (:class:`EnvFitInputs`), which one subject's
fits of both kinds (the views taken as Lambertian, their reflection modelled) can share.

A sun is a point: in a cell model its shadow edges fall at the cell centre's direction, up to half a cell (5.6° at
16 x 32) off. With ``sun`` on, after the first pass a directional light with exact visibility is added as one more
non-negative unknown, its direction searched on a grid around the brightest cell (two passes, one cell then a
third of it), each candidate scored by the light fit's own objective with the sky refitted (``sun_search``
"joint"; "residual", before sky23: on one sky's residual, which lands a few degrees off under cast shadows and
puts the misplaced shading into the cells, the lower sky too); the cells keep the sky.

The scale ambiguity is fixed as for the SH fit: per channel, the unoccluded irradiance on a surface facing +Z (scan
frame) is neutral with luminance π · ``white_level``.
"""

from __future__ import annotations

import hashlib
import logging
import math
from dataclasses import dataclass, replace

import numpy as np
from scipy.linalg import cho_factor, cho_solve, solve_triangular
from scipy.optimize import nnls

from hdri.sphere import direction_to_uv, luminance, pixel_directions, pixel_solid_angles
from nersemble_scan.raycast import Raycaster
from nersemble_scan.shfit import AlbedoPrior, ConstantPrior, fit_residuals, solve_albedo
from renderers.material import ggx_lobe

log = logging.getLogger(__name__)


SATURATED = 0.97  # linear value at which a sample counts as clipped (a cut highlight): not an observation of a lobe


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
    # how the search scores a candidate direction: "joint" the whole sky refitted with it (the light's objective
    # itself; sky23: on the 192 px fixture 1.0 deg off instead of 4.5); "residual" (before sky23) its best intensity on
    # one sky's residual (the sky fitted once without the cells near the start)
    sun_search: str = "joint"
    albedo_contrast: float = 0.04  # prior std of the skin's log-albedo variation a light can mimic; 0: no shrinkage
    shot_noise: bool = True  # weight the light fit's residuals by 1 / signal (shot noise); False: by the fusion weight
    shot_floor: float = 0.05  # ... with the signal floored at this share of its median
    specular: bool = True  # with the cameras given: model the views' specular reflection (k_s / albedo per channel)
    specular_roughness: float = 0.35  # GGX roughness r of that lobe (alpha = r²; the release's default roughness)
    specular_texels: int = 4000  # fitted texels whose views' deviations estimate it (evenly spread)
    specular_from_sun: bool = True
    specular_passes: int = 1  # light | scale, scale | light alternations per pass of the robust loop

    def __post_init__(self) -> None:
        if self.sun_search not in SUN_SEARCHES:
            raise ValueError(f"EnvFitConfig.sun_search {self.sun_search!r}: use one of {', '.join(SUN_SEARCHES)}")


SUN_SEARCHES = ("residual", "joint")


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
    specular_rgb: np.ndarray | None = None  # (3,) k_s in the normalised light's units, when the reflection was modelled
    sun_transfer: np.ndarray | None = None  # (M,) float32 the sun's V max(0, n·ω) at every texel, as ray-tested here

    def to_json(self) -> dict:
        out = {"light_map_hw": list(self.light.shape[:2]), "light_map_frame": "scan (docs/conventions.md equirect)",
               "data_residual_rel": float(self.data_rel), "light_residual_rel": float(self.light_rel),
               "iterations": int(self.iterations), "prior": self.prior,
               "shading_std_log": float(self.shading_std), "kept_vs_uniform": float(self.kept)}
        if self.specular_rgb is not None:
            out["specular_k_s_rgb"] = [float(x) for x in self.specular_rgb]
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


def transfer(rc: Raycaster | None, points_m: np.ndarray, normals: np.ndarray, dirs: np.ndarray, omega: np.ndarray,
             offset_m: float = 5e-4, blocked: np.ndarray | None = None) -> np.ndarray:
    """(M, J) float32: ``V(x, ω_j) max(0, n·ω_j) Δω_j`` — points, normals and directions in the mesh's frame.
    ``blocked`` (M, J) bool: the ray tests (:func:`occlusion`) of these very arguments, done before (then ``rc``
    is not read): the same values without casting a ray. ``rc`` None needs ``blocked`` (else a ValueError)."""
    if rc is None and blocked is None:
        raise ValueError("transfer: no raycaster and no ray tests (blocked) given: pass one of them")
    cos = np.asarray(normals, np.float64) @ dirs.T
    lit = cos > 0
    out = np.where(lit, cos * omega[None, :], 0.0).astype(np.float32)
    out[occlusion(rc, points_m, normals, dirs, lit, offset_m) if blocked is None else blocked] = 0.0
    return out


def occlusion(rc: Raycaster, points_m: np.ndarray, normals: np.ndarray, dirs: np.ndarray, lit: np.ndarray,
              offset_m: float) -> np.ndarray:
    """(M, J) bool: the ray from each texel (offset along its normal) toward ``dirs[j]`` is blocked, tested where
    ``lit`` (M, J) (``n·ω_j > 0``) only (False elsewhere)."""
    out = np.zeros(lit.shape, bool)
    rows, cols = np.nonzero(lit)
    if len(rows):
        origins = points_m[rows] + offset_m * normals[rows]
        far = origins + dirs[cols] * 10.0  # 10 m: beyond any head
        out[rows, cols] = rc.occluded(origins, far)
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


def nnls_quadratic(q: np.ndarray, c: np.ndarray, start: np.ndarray | None = None) -> np.ndarray:
    """argmin_{x ≥ 0} xᵀQx − 2cᵀx for symmetric positive definite Q (K, K), c (K,).

    Cold (``start`` None): scipy's NNLS on the Cholesky form ``‖Rx − R⁻ᵀc‖²``. Warm (``start`` (K,), e.g. the
    solution of a neighbouring problem): :func:`nnls_active_set` from the variables positive in ``start`` — the
    same minimum (Q is positive definite: it is unique), reached in a few sub-solves where the active set barely
    changes (the joint sun search's candidates, each the sky's problem bordered by one sun column); scipy's solver
    takes ≈ 0.46 s at K = 513 from any start, the warm one a few hundredths."""
    if start is not None and np.any(np.asarray(start) > 0):
        x = nnls_active_set(q, c, np.asarray(start) > 0)
        if x is not None:
            return x
    jitter = 1e-10 * float(np.trace(q)) / len(q)
    r, _ = cho_factor(q + jitter * np.eye(len(q)), lower=False)
    r = np.triu(r)
    b = solve_triangular(r, c, trans="T", lower=False)
    x, _ = nnls(r, b, maxiter=50 * len(q))
    return x


def nnls_active_set(q: np.ndarray, c: np.ndarray, passive: np.ndarray, max_iter: int | None = None,
                    ) -> np.ndarray | None:
    """Lawson–Hanson's active-set NNLS on the normal equations (Bro & de Jong's form): min xᵀQx − 2cᵀx over x ≥ 0
    for symmetric positive definite Q (K, K), started from the passive (free) set ``passive`` (K,) bool. The start
    is made feasible by dropping the variables its unconstrained sub-solve makes non-positive; then the usual
    loop: the most violated KKT multiplier ``w = c − Qx`` enters, the sub-solve on the passive set, a step back to
    the boundary whenever it leaves the feasible set. Ends at the KKT point (every ``w_j`` off the passive set at
    most 1e-10 of ``max |c|``, ``x_P > 0``). Returns None when ``max_iter`` (default 3K) outer steps do not reach it
    (the caller falls back to a cold solve)."""
    q, c = np.asarray(q, np.float64), np.asarray(c, np.float64)
    k = len(c)
    jitter = 1e-10 * float(np.trace(q)) / k
    p = np.asarray(passive, bool).copy()
    x = np.zeros(k)

    def sub(mask: np.ndarray) -> np.ndarray:
        idx = np.flatnonzero(mask)
        qq = q[np.ix_(idx, idx)]
        return cho_solve(cho_factor(qq + jitter * np.eye(len(idx)), lower=False), c[idx])

    while p.any():  # a feasible start on (part of) the given set
        s = sub(p)
        if np.all(s > 0):
            x[p] = s
            break
        p[np.flatnonzero(p)[s <= 0]] = False
    tol = 1e-10 * max(float(np.max(np.abs(c))), 1e-300)
    for _ in range(3 * k if max_iter is None else max_iter):
        w = c - q @ x
        free = ~p & (w > tol)
        if not free.any():
            return x
        p[int(np.argmax(np.where(free, w, -np.inf)))] = True
        for _ in range(k):
            s = np.zeros(k)
            s[p] = sub(p)
            if np.all(s[p] > 0):
                x = s
                break
            out = p & (s <= 0)
            alpha = float(np.min(x[out] / (x[out] - s[out])))
            x = x + alpha * (s - x)
            p &= x > 0
            p[out & (x <= 1e-300)] = False
            x[~p] = 0.0
        else:
            return None
    return None


def fit_light_env(a: np.ndarray, fused: np.ndarray, weights: np.ndarray, prior_albedo: np.ndarray,
                  dmat: np.ndarray, smoothness: float, lobe: np.ndarray | None = None,
                  lobe_scale: np.ndarray | None = None, start: np.ndarray | None = None) -> np.ndarray:
    """Per channel NNLS with the smoothness prior: L (K, 3) ≥ 0 with ``P · (A L) ≈ F`` (A = T / π, (M, K); ``dmat``
    (R, K) with zero columns for unknowns it does not smooth, e.g. the sun). With ``lobe`` (M, K), the views' mean
    specular kernel, and ``lobe_scale`` (3,) the specular albedo relative to the prior's: ``(P A + β G) L ≈ F``.
    ``start`` (K, 3): a neighbouring solution (the previous pass's light) each channel's solve starts from
    (:func:`nnls_quadratic`; the minimum is the same); None: the first channel cold, the others from it."""
    out = np.zeros((a.shape[1], 3))
    dtd = dmat.T @ dmat
    for ch in range(3):
        sw = np.sqrt(np.maximum(weights, 0.0))
        ap = a * prior_albedo[:, ch, None]
        if lobe is not None and lobe_scale is not None and lobe_scale[ch] > 0:
            ap = ap + float(lobe_scale[ch]) * lobe
        ap = ap * sw[:, None]
        q = ap.T @ ap
        lam = smoothness * float(np.trace(q)) / len(q)
        rhs = ap.T @ (fused[:, ch] * sw)
        warm = start[:, ch] if start is not None else (out[:, ch - 1] if ch > 0 else None)
        out[:, ch] = nnls_quadratic(q + lam * dtd, rhs, warm)
    return out


def _tangent_basis(d: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    helper = np.array([0.0, 1.0, 0.0]) if abs(d[1]) < 0.9 else np.array([1.0, 0.0, 0.0])
    u = np.cross(d, helper)
    u /= np.linalg.norm(u)
    return u, np.cross(d, u)


def search_sun(rc: Raycaster, points_m: np.ndarray, normals: np.ndarray, a_sky: np.ndarray, target: np.ndarray,
               weights: np.ndarray, dmat: np.ndarray, smoothness: float, start_scan: np.ndarray,
               to_scan_rot: np.ndarray, radius_deg: float, steps: int = 7, offset_m: float = 5e-4,
               joint: bool = False) -> np.ndarray:
    """The sun direction (scan frame, unit (3,)) that best explains ``target`` (M,) (luminance of the fused texels)
    as a smooth sky plus one directional light with exact visibility. The sky is fitted once without the cells
    within 1.5 ``radius_deg`` of ``start_scan`` (the smoothness prior fills them in); each candidate direction then
    gets its best non-negative intensity in closed form on the sky's residual. Candidates: two passes of a
    ``steps`` x ``steps`` grid on the tangent plane, ``radius_deg`` then a third of it, around the best so far.

    ``joint``: each candidate is scored by the light fit's own objective instead — the whole sky (every cell, the
    smoothness prior) and the sun's intensity fitted together by non-negative least squares, the lowest weighted
    residual plus prior wins. The one-sky residual leaves the near cells to the prior and credits a candidate with
    what that sky missed; with the sky refitted, a sun a few degrees off is not compensated by the cells (on the
    192 px fixture the residual search lands 4.5° off and the fitted sky puts 1.6x the truth's light below the
    horizon; the joint search 1°; docs/nersemble_scan.md, sky23). Costs one (J+1)-unknown NNLS a candidate, warm-started from the previous candidate's solution."""
    if joint:
        return _search_sun_joint(rc, points_m, normals, a_sky, target, weights, dmat, smoothness, start_scan,
                                 to_scan_rot, radius_deg, steps, offset_m)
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
        cands = _grid_candidates(best, radius, steps)
        t = transfer(rc, points_m, normals, np.asarray(cands) @ to_scan_rot, np.ones(len(cands)), offset_m)
        num = (weights[:, None] * t * resid[:, None]).sum(0)
        den = (weights[:, None] * t * t).sum(0)
        gain = np.where((num > 0) & (den > 0), num**2 / np.maximum(den, 1e-30), -math.inf)
        k = int(np.argmax(gain))
        if gain[k] > best_gain:
            best, best_gain = cands[k], float(gain[k])
        radius /= 3.0
    return best


def _grid_candidates(centre: np.ndarray, radius: float, steps: int) -> list[np.ndarray]:
    """``steps`` x ``steps`` unit directions on the tangent plane of ``centre``, ± ``radius`` (radians) each way."""
    u, v = _tangent_basis(centre)
    out = []
    for du in np.linspace(-radius, radius, steps):
        for dv in np.linspace(-radius, radius, steps):
            d = centre + math.tan(du) * u + math.tan(dv) * v
            out.append(d / np.linalg.norm(d))
    return out


def _search_sun_joint(rc: Raycaster, points_m: np.ndarray, normals: np.ndarray, a_sky: np.ndarray,
                      target: np.ndarray, weights: np.ndarray, dmat: np.ndarray, smoothness: float,
                      start_scan: np.ndarray, to_scan_rot: np.ndarray, radius_deg: float, steps: int,
                      offset_m: float) -> np.ndarray:
    """:func:`search_sun` with ``joint``: every candidate scored by the minimum of ``Σ w (A_sky L + t_sun s −
    target)² + λ ‖D L‖²`` over ``L, s ≥ 0`` (λ as :func:`fit_light_env`'s, from the sky's normal matrix)."""
    sw = np.sqrt(np.maximum(weights, 0.0))
    aw = a_sky * sw[:, None]
    yw = target * sw
    q_sky = aw.T @ aw
    q_sky = q_sky + smoothness * float(np.trace(q_sky)) / len(q_sky) * (dmat.T @ dmat)
    b_sky = aw.T @ yw
    k = len(q_sky)
    warm = [np.r_[nnls_quadratic(q_sky, b_sky), 1.0]]  # each candidate starts from the last one's solution

    def objective(direction_scan: list[np.ndarray]) -> np.ndarray:
        t = transfer(rc, points_m, normals, np.asarray(direction_scan) @ to_scan_rot, np.ones(len(direction_scan)),
                     offset_m).astype(np.float64)
        out = np.full(len(direction_scan), math.inf)
        q = np.zeros((k + 1, k + 1))
        q[:k, :k] = q_sky
        for i in range(len(direction_scan)):
            c = t[:, i] / math.pi * sw
            if not np.any(c > 0):
                continue
            q[:k, k] = q[k, :k] = aw.T @ c
            q[k, k] = c @ c
            b = np.r_[b_sky, c @ yw]
            x = nnls_quadratic(q, b, warm[0])
            warm[0] = x
            out[i] = float(x @ q @ x - 2.0 * b @ x)
        return out

    best = np.asarray(start_scan, np.float64)
    best_obj = float(objective([best])[0])
    radius = math.radians(radius_deg)
    for _ in range(2):
        cands = _grid_candidates(best, radius, steps)
        obj = objective(cands)
        i = int(np.argmin(obj))
        if obj[i] < best_obj:
            best, best_obj = cands[i], float(obj[i])
        radius /= 3.0
    return best


def frontal_irradiance(light: np.ndarray, dirs: np.ndarray, omega: np.ndarray) -> np.ndarray:
    """(3,) unoccluded irradiance of a (J, 3) light on a surface facing +Z."""
    return (np.maximum(dirs[:, 2], 0.0) * omega) @ light


def view_lobes(points_m: np.ndarray, normals: np.ndarray, cam_centres: np.ndarray, dirs: np.ndarray,
               t_cells: np.ndarray, sun_w: np.ndarray | None, t_sun: np.ndarray | None, roughness: float):
    """Per camera, the (M, J [+ 1]) specular kernel of the renderers' GGX lobe (renderers/material.py's
    :func:`ggx_lobe`) against each light cell (and, last, a unit sun) with the visibility of ``t_cells`` (M, J) / ``t_sun`` (M,) (``transfer``):
    ``S_v = kernel @ [cells; sun]`` per unit specular albedo (world-frame geometry and directions)."""
    f32 = np.float32
    cos_i = (normals @ dirs.T).astype(f32)  # float32: the (M, J) lobe per view is the stage's cost
    t32 = np.asarray(t_cells, f32)
    cos_is = None if sun_w is None else normals @ sun_w
    for c in np.asarray(cam_centres, np.float64):
        wo = c[None, :] - points_m
        wo /= np.maximum(np.linalg.norm(wo, axis=1, keepdims=True), 1e-12)
        cos_o = (normals * wo).sum(1)
        front = cos_o > 0
        cos_h = (cos_i + cos_o[:, None].astype(f32)) / np.sqrt(np.maximum(2.0 + 2.0 * (wo @ dirs.T), 1e-8)).astype(f32)
        k = t32 * ggx_lobe(cos_i, cos_o[:, None].astype(f32), cos_h, roughness) * front[:, None]
        if sun_w is not None:
            cos_hs = (cos_is + cos_o) / np.sqrt(np.maximum(2.0 + 2.0 * (wo @ sun_w), 1e-8))
            k = np.c_[k, (t_sun * ggx_lobe(cos_is, cos_o, cos_hs, roughness) * front).astype(f32)]
        yield k


def _view_rows(points_m: np.ndarray, normals: np.ndarray, cam_centres: np.ndarray, view_weights: np.ndarray,
               dirs: np.ndarray, t_cells: np.ndarray, sun_w: np.ndarray | None, t_sun: np.ndarray | None,
               roughness: float):
    """Per camera ``v`` with any texel of weight > 0 in ``view_weights`` (V, M): ``(v, rows, kernel)``, the
    :func:`view_lobes` kernel (R, J [+ 1]) of those texels ``rows`` (R,) only — each row is its texel's alone, so
    the rows are what the kernel of every texel gives there up to float64 rounding (a matrix product over a subset of
    rows may sum in another order, in the last bits; identical after the float32 cast in practice, not guaranteed),
    and a texel's views outside the fusion's inliers (about half of the 16 on the fixture) cost nothing."""
    for v, c in enumerate(np.asarray(cam_centres, np.float64)):
        rows = np.flatnonzero(view_weights[v] > 0)
        if len(rows):
            yield v, rows, next(view_lobes(points_m[rows], normals[rows], c[None], dirs, t_cells[rows], sun_w,
                                           None if t_sun is None else t_sun[rows], roughness))


def lobe_scale(values: np.ndarray, weights: np.ndarray, kernels: np.ndarray, light: np.ndarray,
               texel_weights: np.ndarray, sun: bool = False, min_sun_share: float = 0.02) -> np.ndarray:
    """(3,) ≥ 0 the specular albedo per channel in the light's units (the prior albedo's): the views' deviations
    from their mean are specular alone (the diffuse term does not depend on the view), so per channel
    ``β = Σ_x t_x Σ_v w̃ (I_v − Ī)(S_v − S̄) / Σ_x t_x Σ_v w̃ (S_v − S̄)²`` with ``S_v = kernel_v @ light``.
    ``values`` (V, B, 3), ``weights`` (V, B) (0: unusable), ``kernels`` (V, B, K), ``light`` (K, 3),
    ``texel_weights`` (B,). With ``sun`` (the last unknown is the sun) the sun's deviations and the sky's are two
    columns and the sun's coefficient is kept; where the sun's column holds less than ``min_sun_share`` of the two
    columns' weighted energy (a weak, a zero or a shadowed sun: its coefficient is undetermined) the channel falls
    back to the one column of the whole lobe."""
    w = np.asarray(weights, np.float64)
    wt = w / np.maximum(w.sum(0), 1e-12)[None]
    tw = np.where((w > 0).sum(0) >= 2, np.maximum(texel_weights, 0.0), 0.0)
    di = values - np.einsum("vb,vbc->bc", wt, values)[None]
    rw = (wt * tw[None]).ravel()
    parts = [kernels] if not sun else [kernels[..., :-1], kernels[..., -1:]]
    lights = [light] if not sun else [light[:-1], light[-1:]]
    ds = []
    for kp, lp in zip(parts, lights, strict=True):
        sig = np.matmul(kp, lp.astype(kernels.dtype)).astype(np.float64)
        ds.append(sig - np.einsum("vb,vbc->bc", wt, sig)[None])
    out = np.zeros(3)
    for ch in range(3):
        x = np.stack([d[..., ch].ravel() for d in ds], 1)
        energy = (rw[:, None] * x * x).sum(0)
        if sun and energy[1] < min_sun_share * max(float(energy.sum()), 1e-300):
            x = x.sum(1, keepdims=True)  # the sun adds nothing to fit on: the whole lobe, one column
        xw = x * rw[:, None]
        coef = np.linalg.lstsq(xw.T @ x + 1e-30 * np.eye(x.shape[1]), xw.T @ di[..., ch].ravel(), rcond=None)[0]
        out[ch] = coef[-1]
    return np.maximum(out, 0.0)


@dataclass(frozen=True)
class _FitTexels:
    """The light fit's texels (an evenly spread subset of those with weight > 0) and what every pass reads there."""

    idx: np.ndarray  # (N,) indices into the texel arrays
    t: np.ndarray  # (N, J) float32 transfer to the cells
    fused: np.ndarray  # (N, 3) float64
    w0: np.ndarray  # (N,) the caller's fit weights
    wl: np.ndarray  # (N,) ... times the shot-noise weights (the fit's base weights)

    @property
    def a(self) -> np.ndarray:
        """(N, J) float64 t / π (computed where read: :class:`EnvFitInputs` keeps the float32 transfer alone)."""
        return self.t.astype(np.float64) / math.pi


@dataclass(frozen=True)
class _Sun:
    """The refined point sun: direction in the scan and world frames, its transfer at the fitted texels."""

    scan: np.ndarray  # (3,)
    world: np.ndarray  # (3,)
    t_fit: np.ndarray  # (N,) float64


@dataclass(frozen=True)
class _Reflection:
    """The views' reflection model on the fitted texels (:func:`_lobe_kernels`) and the subset's observations."""

    g_bar: np.ndarray  # (N, K) the inliers' mean lobe kernel
    sub: np.ndarray  # (B,) indices into the fitted texels
    kernels: np.ndarray  # (V, B, K) float32
    values: np.ndarray  # (V, B, 3) float64
    weights: np.ndarray  # (V, B) unsaturated sample weights


@dataclass(frozen=True)
class _Light:
    """A fitted light in the fit's units: cells (J, 3), the sun's (3,) (zeros without one), the specular albedo β
    (3,) relative to the prior's (zeros without the reflection model), the robust weights and prior it ended with."""

    cells: np.ndarray
    sun_rgb: np.ndarray
    beta: np.ndarray
    weights: np.ndarray
    prior: np.ndarray
    iterations: int

    def unknowns(self, sun: _Sun | None) -> np.ndarray:
        """(K, 3) the cells and, with a sun, its row last (the transfer's and the lobe's column order)."""
        return self.cells if sun is None else np.vstack([self.cells, self.sun_rgb[None]])

    def irradiance(self, ft: _FitTexels, sun: _Sun | None) -> np.ndarray:
        """(N, 3) at the fitted texels."""
        return ft.t @ self.cells + (0.0 if sun is None else sun.t_fit[:, None] * self.sun_rgb[None, :])


def _fit_texels(rc: Raycaster, points_m: np.ndarray, normals: np.ndarray, dirs_world: np.ndarray, omega: np.ndarray,
                fused: np.ndarray, fit_weights: np.ndarray, cfg: EnvFitConfig) -> _FitTexels:
    """Stage 1, inputs: at most ``max_fit_texels`` of the weighted texels, their transfer (ray tests) and weights."""
    idx = np.flatnonzero(fit_weights > 0)
    if len(idx) == 0:
        raise ValueError("light fit: no texel with weight > 0 (nothing covered on the skin)")
    if len(idx) > cfg.max_fit_texels:  # deterministic, evenly spread subset
        idx = idx[np.linspace(0, len(idx) - 1, cfg.max_fit_texels).astype(np.int64)]
    t = np.concatenate([transfer(rc, points_m[idx[i:i + cfg.chunk_texels]], normals[idx[i:i + cfg.chunk_texels]],
                                 dirs_world, omega, cfg.normal_offset_m) for i in range(0, len(idx), cfg.chunk_texels)])
    f_fit, w0 = fused[idx].astype(np.float64), fit_weights[idx].astype(np.float64)
    wl = w0 * shot_noise_weights(f_fit, cfg.shot_floor) if cfg.shot_noise else w0
    return _FitTexels(idx, t, f_fit, w0, wl)


def _find_sun(rc: Raycaster, points_m: np.ndarray, normals: np.ndarray, ft: _FitTexels, prior: np.ndarray,
              dmat: np.ndarray, to_scan_rot: np.ndarray, cfg: EnvFitConfig) -> _Sun:
    """Stage 2, the sun: a first cells-only light, its key direction, the search (:func:`search_sun`)."""
    a = ft.a
    cells = fit_light_env(a, ft.fused, ft.wl, prior, dmat, cfg.smoothness)
    start = key_direction(cells.reshape(cfg.height_px, 2 * cfg.height_px, 3))
    pts, nrm = points_m[ft.idx], normals[ft.idx]
    scan = search_sun(rc, pts, nrm, a, luminance(ft.fused / prior), ft.wl, dmat, cfg.smoothness, start,
                      to_scan_rot, 180.0 / cfg.height_px, cfg.sun_search_steps, cfg.normal_offset_m,
                      joint=cfg.sun_search == "joint")
    world = scan @ to_scan_rot
    t_fit = transfer(rc, pts, nrm, world[None], np.ones(1), cfg.normal_offset_m)[:, 0].astype(np.float64)
    return _Sun(scan, world, t_fit)


def _reflection(points_m: np.ndarray, normals: np.ndarray, ft: _FitTexels, sun: _Sun | None, cam_centres: np.ndarray,
                dirs_world: np.ndarray, values: np.ndarray, view_weights: np.ndarray, sample_weights: np.ndarray,
                cfg: EnvFitConfig) -> _Reflection:
    """Stage 3, the reflection model's kernels (module docstring, step 5)."""
    idx = ft.idx
    g_bar, sub, kern = _lobe_kernels(points_m[idx], normals[idx], cam_centres, dirs_world, ft.t,
                                     None if sun is None else sun.world, None if sun is None else sun.t_fit,
                                     view_weights[:, idx], sample_weights[:, idx], cfg)
    return _Reflection(g_bar, sub, kern, values[:, idx[sub]].astype(np.float64),
                       unsaturated_weights(values, sample_weights, idx[sub]))


def _fit_scale(refl: _Reflection, ft: _FitTexels, sun: _Sun | None, x: np.ndarray, cfg: EnvFitConfig) -> np.ndarray:
    """β (3,) for the unknowns ``x`` (K, 3) (:func:`lobe_scale` on the reflection's texel subset)."""
    return lobe_scale(refl.values, refl.weights, refl.kernels, x, ft.wl[refl.sub],
                      cfg.specular_from_sun and sun is not None)


def _diffuse_part(ft: _FitTexels, refl: _Reflection | None, x: np.ndarray, beta: np.ndarray) -> np.ndarray:
    """(N, 3) the fused texture with the modelled reflection ``β Ḡ x`` removed (as it is without the model)."""
    return ft.fused if refl is None else ft.fused - beta[None, :] * (refl.g_bar @ x)


def _light_basis(ft: _FitTexels, sun: _Sun | None, dmat_sky: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """The light's unknowns at the fitted texels: A (N, K) (the cells' transfer / π and, with a sun, its column
    last) and the smoothness operator with a zero column for the sun (:func:`fit_light_env`'s ``a``, ``dmat``)."""
    a_full = ft.a if sun is None else np.c_[ft.a, sun.t_fit / math.pi]
    d_full = dmat_sky if sun is None else np.c_[dmat_sky, np.zeros(len(dmat_sky))]
    return a_full, d_full


def _first_light(ft: _FitTexels, sun: _Sun | None, prior: np.ndarray, dmat_sky: np.ndarray,
                 cfg: EnvFitConfig) -> np.ndarray:
    """(K, 3) the first light pass of :func:`_alternate`: the base weights, the prior's start and β = 0, where
    :func:`fit_light_env` adds no lobe, so the pass is the same with the reflection modelled and without it."""
    a_full, d_full = _light_basis(ft, sun, dmat_sky)
    return fit_light_env(a_full, ft.fused, ft.wl, prior, d_full, cfg.smoothness)


def _alternate(ft: _FitTexels, sun: _Sun | None, refl: _Reflection | None, pri: AlbedoPrior, prior: np.ndarray,
               normals: np.ndarray, dmat_sky: np.ndarray, first: np.ndarray, cfg: EnvFitConfig) -> _Light:
    """Stage 4, the light: alternating light | albedo prior (and scale | light with the reflection), robust;
    ``first`` its first pass (:func:`_first_light`)."""
    a_full, d_full = _light_basis(ft, sun, dmat_sky)
    w, p, beta, x, done = ft.wl.copy(), prior, np.zeros(3), None, 0
    g_bar = None if refl is None else refl.g_bar
    for it in range(max(1, cfg.iterations)):
        done = it + 1
        for k in range(cfg.specular_passes if refl is not None else 1):
            x = first if it == 0 and k == 0 else fit_light_env(a_full, ft.fused, w, p, d_full, cfg.smoothness, g_bar,
                                                               beta, start=x)
            if refl is not None:  # the views' deviations under this light: β relative to the prior
                beta = _fit_scale(refl, ft, sun, x, cfg)
        cells, sun_rgb = (x, np.zeros(3)) if sun is None else (x[:-1], x[-1])
        e_fit = ft.t @ cells + (0.0 if sun is None else sun.t_fit[:, None] * sun_rgb[None, :])
        rho = math.pi * _diffuse_part(ft, refl, x, beta) / np.maximum(e_fit, 1e-12)
        lum = luminance(rho)
        med = float(np.median(lum[ft.w0 > 0])) if np.any(ft.w0 > 0) else 1.0
        dev = lum / max(med, 1e-12) - 1.0
        w = ft.wl / (1.0 + (dev / cfg.robust_scale) ** 2)
        if not isinstance(pri, ConstantPrior):
            p = pri(rho, normals[ft.idx], ft.w0)
    if refl is not None:  # the last light with the last scale
        x = fit_light_env(a_full, ft.fused, w, p, d_full, cfg.smoothness, g_bar, beta, start=x)
    cells, sun_rgb = (x, np.zeros(3)) if sun is None else (x[:-1], x[-1])
    return _Light(cells, np.asarray(sun_rgb, np.float64), beta, w, p, done)


def _shrink(ft: _FitTexels, sun: _Sun | None, refl: _Reflection | None, lt: _Light,
            cfg: EnvFitConfig) -> tuple[_Light, float, float]:
    """Stage 5, shrinkage toward a uniform light (:func:`shrink_to_uniform`); with the reflection modelled and the
    light changed, β is fitted again against the light it will be removed with. Returns (light, s, k)."""
    f_dif = _diffuse_part(ft, refl, lt.unknowns(sun), lt.beta)
    cells, sun_rgb, s, k = shrink_to_uniform(lt.cells, lt.sun_rgb, lt.irradiance(ft, sun), ft.t.sum(axis=1), lt.prior,
                                             f_dif, ft.w0, cfg.albedo_contrast)
    out = replace(lt, cells=cells, sun_rgb=np.asarray(sun_rgb, np.float64))
    if refl is not None and k < 1.0:
        out = replace(out, beta=_fit_scale(refl, ft, sun, out.unknowns(sun), cfg))
    return out, s, k


def _normalise(lt: _Light, sun: _Sun | None, dirs_scan: np.ndarray, omega: np.ndarray, white_level: float) -> _Light:
    """Stage 6, the scale: the unoccluded irradiance facing +Z neutral with luminance π · ``white_level`` (β follows
    into the normalised light's units: k_s = β / scale)."""
    e0 = frontal_irradiance(lt.cells, dirs_scan, omega)
    if sun is not None:
        e0 = e0 + max(float(sun.scan[2]), 0.0) * lt.sun_rgb
    if np.any(e0 <= 0):
        raise ValueError(f"fitted light gives non-positive frontal irradiance {e0}; is the face lit from the front?")
    scale = math.pi * white_level / e0
    return replace(lt, cells=lt.cells * scale[None, :], sun_rgb=lt.sun_rgb * scale, beta=lt.beta / scale)


def _irradiance_pass(inp: EnvFitInputs, points_m: np.ndarray, normals: np.ndarray, dirs_world: np.ndarray,
                     omega: np.ndarray, lt: _Light, sun: _Sun | None, cam_centres: np.ndarray | None,
                     values: np.ndarray, view_weights: np.ndarray, cfg: EnvFitConfig,
                     ) -> tuple[np.ndarray, np.ndarray, np.ndarray | None]:
    """Stage 7, every texel: the irradiance (M, 3), the observations with each view's modelled reflection removed
    (``values`` itself without the model) and the sun's transfer (M,) float32 (None without a sun), from the ray
    tests of ``inp`` (:func:`env_fit_inputs`, made by chunks of ``chunk_texels`` texels as here). The reflection
    is removed from the inlier samples only (``view_weights`` > 0: the only ones the albedo and the residuals read;
    the others keep their value), so each view's lobe is computed on its inlier texels alone (:func:`_view_rows`)."""
    from manifests.progress import tqdm

    m, j = len(points_m), len(dirs_world)
    x_all, k_s = lt.unknowns(sun), lt.beta
    irr = np.zeros((m, 3))
    diffuse_values = np.array(values, np.float32, copy=True) if cam_centres is not None else values
    for start in tqdm(range(0, m, cfg.chunk_texels), desc="irradiance", unit="chunk", leave=False,
                      disable=m < 8 * cfg.chunk_texels):
        sl = slice(start, start + cfg.chunk_texels)
        blocked = np.unpackbits(inp.blocked[sl], axis=1, count=j).astype(bool)
        t_c = transfer(None, points_m[sl], normals[sl], dirs_world, omega, cfg.normal_offset_m, blocked)
        irr[sl] = t_c @ lt.cells
        t_s = None
        if sun is not None:
            t_s = inp.sun_t[sl]
            irr[sl] += t_s[:, None] * lt.sun_rgb[None, :]
        if cam_centres is not None:  # each inlier observation with its view's modelled reflection removed
            for v, rows, kern in _view_rows(points_m[sl], normals[sl], cam_centres, view_weights[:, sl], dirs_world,
                                            t_c, None if sun is None else sun.world, t_s, cfg.specular_roughness):
                diffuse_values[v, start + rows] -= (kern @ x_all * k_s[None, :]).astype(np.float32)
    # a copy: each fit's record owns its own (later stages reuse the ray tests; inputs may be shared by fits)
    return irr, diffuse_values, None if inp.sun_t is None else inp.sun_t.copy()


def _light_map(lt: _Light, sun: _Sun | None, height_px: int) -> np.ndarray:
    """(H, 2H, 3) float32 the cells, the sun added to its cell (energy preserving; the record keeps its direction)."""
    cells = lt.cells.reshape(height_px, 2 * height_px, 3).copy()
    if sun is not None:
        u, v = direction_to_uv(sun.scan)
        j, i = min(int(v * height_px), height_px - 1), min(int(u * 2 * height_px), 2 * height_px - 1)
        cells[j, i] += lt.sun_rgb / pixel_solid_angles(height_px, 2 * height_px)[j]
    return cells.astype(np.float32)


@dataclass(frozen=True)
class EnvFitInputs:
    """What :func:`fit_env_albedo` computes from the geometry, the fused texture and the fit weights alone (not from
    the views' observations, cameras or sample weights: the same for the Lambertian and the reflection-modelled
    fit of one subject), built once by :func:`env_fit_inputs` and handed to each fit (``inputs=``): the fitted
    texels and their transfer to the cells (stage 1), the sun (stage 2: searched on a cells-only light, before and
    without the reflection model), the light stage's first pass (stage 4: β = 0, no lobe in it yet), the irradiance
    pass's ray tests toward the cells and the sun's transfer at every texel (stage 7). It keeps the raycaster it was
    built from and digests of the arrays (:func:`array_digest`); a fit given it with other arguments, or with an
    array changed in place since, is refused (:meth:`mismatches`)."""

    rc: Raycaster
    digests: dict[str, str]  # the texel arrays and rotation it was built from: name -> array_digest (checked by fit)
    config: EnvFitConfig
    prior_fit: np.ndarray  # (N, 3) the prior at the fitted texels the sun was searched with
    fit: _FitTexels
    sun: _Sun | None
    blocked: np.ndarray  # (M, ceil(J / 8)) uint8: np.packbits of occlusion(...) toward the cells, by
    # chunk_texels chunks (each row padded with zero bits to a whole byte)
    sun_t: np.ndarray | None  # (M,) float32 the sun's transfer (None without a sun)
    first_light: np.ndarray  # (K, 3) stage 4's first light pass (_first_light: no reflection in it yet)

    def mismatches(self, rc: Raycaster, points_m: np.ndarray, normals_world: np.ndarray, to_scan_rot: np.ndarray,
                   fused: np.ndarray, fit_weights: np.ndarray, config: EnvFitConfig,
                   prior: AlbedoPrior | None = None) -> list[str]:
        """The names of the arguments that differ from those it was built from (``rc``: the same object; arrays: the
        same dtype, shape and bytes now, by :func:`array_digest`, so an array changed in place since is caught;
        ``prior`` (None: the constant prior): its values at the fitted texels); [] if none."""
        out = [] if rc is self.rc else ["rc"]
        given = _input_arrays(points_m, normals_world, to_scan_rot, fused, fit_weights)
        out += [name for name, a in given.items() if array_digest(a) != self.digests[name]]
        pri = prior or ConstantPrior()
        if not out and not _same_array(pri(None, normals_world[self.fit.idx], self.fit.w0), self.prior_fit):
            out.append("prior")
        return out if config == self.config else [*out, "config"]


def array_digest(a: np.ndarray) -> str:
    """A 128-bit BLAKE2b digest of an array's dtype, shape and bytes (C order): equal for equal arrays, different
    (up to a collision) after any change, in place or not."""
    a = np.ascontiguousarray(a)
    h = hashlib.blake2b(f"{a.dtype.str}{a.shape}".encode(), digest_size=16)
    h.update(a.reshape(-1).view(np.uint8))
    return h.hexdigest()


def _input_arrays(points_m: np.ndarray, normals_world: np.ndarray, to_scan_rot: np.ndarray, fused: np.ndarray,
                  fit_weights: np.ndarray) -> dict[str, np.ndarray]:
    return {"points_m": points_m, "normals_world": normals_world, "to_scan_rot": to_scan_rot, "fused": fused,
            "fit_weights": fit_weights}


def _same_array(a: np.ndarray, b: np.ndarray) -> bool:
    a, b = np.asarray(a), np.asarray(b)
    return a.dtype == b.dtype and a.shape == b.shape and np.array_equal(a, b, equal_nan=True)


def env_fit_inputs(rc: Raycaster, points_m: np.ndarray, normals_world: np.ndarray, to_scan_rot: np.ndarray,
                   fused: np.ndarray, fit_weights: np.ndarray, config: EnvFitConfig | None = None,
                   prior: AlbedoPrior | None = None) -> EnvFitInputs:
    """The stages of :func:`fit_env_albedo` that do not read the views (:class:`EnvFitInputs`), its arguments of the
    same names: stage 1 (:func:`_fit_texels`), stage 2 (:func:`_find_sun`, with ``config.sun``), stage 4's first
    pass (:func:`_first_light`) and the ray tests of stage 7 (:func:`occlusion` and the sun's :func:`transfer`, by
    the same chunks as :func:`_irradiance_pass`)."""
    from manifests.progress import tqdm

    cfg = config or EnvFitConfig()
    pri = prior or ConstantPrior()
    dirs_scan, omega = light_grid(cfg.height_px)
    dirs_world = dirs_scan @ np.asarray(to_scan_rot, np.float64)  # R^T d for row vectors
    ft = _fit_texels(rc, points_m, normals_world, dirs_world, omega, fused, fit_weights, cfg)
    p0 = pri(None, normals_world[ft.idx], ft.w0)
    dmat_sky = smoothness_operator(cfg.height_px)
    sun = _find_sun(rc, points_m, normals_world, ft, p0, dmat_sky, to_scan_rot, cfg) if cfg.sun else None
    first = _first_light(ft, sun, p0, dmat_sky, cfg)
    m = len(points_m)
    blocked = np.zeros((m, (len(dirs_world) + 7) // 8), np.uint8)
    sun_t = None if sun is None else np.zeros(m, np.float32)
    for start in tqdm(range(0, m, cfg.chunk_texels), desc="ray tests", unit="chunk", leave=False,
                      disable=m < 8 * cfg.chunk_texels):
        sl = slice(start, start + cfg.chunk_texels)
        lit = np.asarray(normals_world[sl], np.float64) @ dirs_world.T > 0  # transfer's test, as in the pass
        blocked[sl] = np.packbits(occlusion(rc, points_m[sl], normals_world[sl], dirs_world, lit, cfg.normal_offset_m),
                                  axis=1)
        if sun is not None:
            sun_t[sl] = transfer(rc, points_m[sl], normals_world[sl], sun.world[None], np.ones(1),
                                 cfg.normal_offset_m)[:, 0]
    digests = {name: array_digest(a) for name, a in _input_arrays(points_m, normals_world, to_scan_rot, fused,
                                                                  fit_weights).items()}
    return EnvFitInputs(rc, digests, cfg, p0, ft, sun, blocked, sun_t, first)


def fit_env_albedo(rc: Raycaster, points_m: np.ndarray, normals_world: np.ndarray, to_scan_rot: np.ndarray,
                   fused: np.ndarray, fit_weights: np.ndarray, values: np.ndarray, view_weights: np.ndarray,
                   config: EnvFitConfig | None = None, prior: AlbedoPrior | None = None,
                   cam_centres: np.ndarray | None = None, sample_weights: np.ndarray | None = None,
                   inputs: EnvFitInputs | None = None) -> EnvFit:
    """The joint fit (module docstring). Texel arrays: ``points_m``/``normals_world`` (M, 3) in the mesh's (world)
    frame, ``fused`` (M, 3), ``fit_weights`` (M,) (0: not in the light fit), ``values``/``view_weights`` (V, M, 3) /
    (V, M) the per-view observations (``view_weights``: the fusion's inliers, whose mean ``fused`` is);
    ``to_scan_rot`` (3, 3) world → scan rotation (the light map's frame). ``cam_centres`` (V, 3) world: the views'
    specular reflection is modelled (``EnvFitConfig.specular``; module docstring, step 5), its scale estimated from
    the views' deviations with ``sample_weights`` (V, M) (all the fusion's samples; default ``view_weights``).
    ``inputs``: :func:`env_fit_inputs` of the same ``rc``, texel arrays (unchanged since: their digests are checked),
    ``to_scan_rot``, config and prior (else a ValueError naming what differs, :meth:`EnvFitInputs.mismatches`),
    e.g. shared by a subject's two fits; None: computed here.

    A pipeline of named stages: inputs (:func:`_fit_texels`) → sun (:func:`_find_sun`) (those two and the ray
    tests of the irradiance pass: :func:`env_fit_inputs`) → reflection model
    (:func:`_reflection`) → light (:func:`_alternate`) → shrinkage (:func:`_shrink`) → scale (:func:`_normalise`)
    → irradiance and diffuse observations (:func:`_irradiance_pass`) → albedo (``shfit.solve_albedo``)."""
    cfg = config or EnvFitConfig()
    pri = prior or ConstantPrior()
    dirs_scan, omega = light_grid(cfg.height_px)
    dirs_world = dirs_scan @ np.asarray(to_scan_rot, np.float64)  # R^T d for row vectors
    dmat_sky = smoothness_operator(cfg.height_px)
    if inputs is None:
        inputs = env_fit_inputs(rc, points_m, normals_world, to_scan_rot, fused, fit_weights, cfg, pri)
    else:
        bad = inputs.mismatches(rc, points_m, normals_world, to_scan_rot, fused, fit_weights, cfg, pri)
        if bad:
            raise ValueError(f"env fit inputs built from other arguments, or changed in place since ({', '.join(bad)}):"
                             " build them with these")
    ft, sun = inputs.fit, inputs.sun
    p0 = inputs.prior_fit
    centres = cam_centres if cfg.specular else None
    refl = None
    if centres is not None:  # (V, M) float64 sample weights: only the reflection model reads them
        spw = np.asarray(view_weights if sample_weights is None else sample_weights, np.float64)
        refl = _reflection(points_m, normals_world, ft, sun, centres, dirs_world, values, view_weights, spw, cfg)
    lt = _alternate(ft, sun, refl, pri, p0, normals_world, dmat_sky, inputs.first_light, cfg)
    lt, shading_std, kept = _shrink(ft, sun, refl, lt, cfg)
    f_dif = _diffuse_part(ft, refl, lt.unknowns(sun), lt.beta)  # in the fit's units, for the light residual
    lt_n = _normalise(lt, sun, dirs_scan, omega, cfg.white_level)
    irr, diffuse_values, sun_t = _irradiance_pass(inputs, points_m, normals_world, dirs_world, omega, lt_n, sun,
                                                  centres, values, view_weights, cfg)
    floor = 0.02 * np.mean(irr[fit_weights > 0], axis=0, keepdims=True) if np.any(fit_weights > 0) else 1e-6
    e = np.maximum(irr, floor)
    albedo = solve_albedo(diffuse_values, view_weights, e)
    if refl is not None:
        albedo = np.maximum(albedo, 0.0)
    e_fit = lt_n.irradiance(ft, sun)
    model = lt.prior * e_fit / math.pi
    data_rel, light_rel = fit_residuals(diffuse_values, view_weights, albedo, e, f_dif, ft.w0, model)
    k_s = lt_n.beta if refl is not None else None
    log.info("env fit (%dx%d, %s prior): data residual %.4f, light residual %.4f; shading std %.3f, kept %.2f%s",
             cfg.height_px, 2 * cfg.height_px, pri.name, data_rel, light_rel, shading_std, kept,
             f"; specular k_s {np.round(k_s, 4).tolist()}" if k_s is not None else "")
    return EnvFit(_light_map(lt_n, sun, cfg.height_px), albedo, irr, data_rel, light_rel, lt.iterations, pri.name,
                  None if sun is None else sun.scan.copy(), None if sun is None else lt_n.sun_rgb, shading_std, kept,
                  k_s, sun_t)  # the sun's direction and transfer copied: each fit's record owns its own


def unsaturated_weights(values: np.ndarray, weights: np.ndarray, idx: np.ndarray | slice = slice(None),
                        saturated: float = SATURATED, clipped: np.ndarray | None = None) -> np.ndarray:
    """(V, B) the sample weights (V, M) of texels ``idx`` (all by default), 0 where a channel of the sample (V, M, 3)
    is at the sensor's top (a cut highlight: not an observation of the lobe): a corrected linear value at or above
    ``saturated``, or, in addition, ``clipped`` (V, M) bool (``fusion.ViewSamples.clipped``: clipped in the encoded
    values, before the colour calibration, which takes a channel of gain < 1 below ``saturated``)."""
    cut = np.asarray(values[:, idx]).max(axis=2) >= saturated
    if clipped is not None:
        cut = cut | np.asarray(clipped)[:, idx]
    return np.where(cut, 0.0, weights[:, idx])


def _lobe_kernels(points_m: np.ndarray, normals: np.ndarray, cam_centres: np.ndarray, dirs: np.ndarray,
                  t_fit: np.ndarray, sun_w: np.ndarray | None, t_sun: np.ndarray | None, inlier_w: np.ndarray,
                  sample_w: np.ndarray, cfg: EnvFitConfig) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """On the fitted texels: the inlier views' mean lobe kernel Ḡ (M, K) (the fused texture is the inliers' mean,
    so it holds ``k_s Ḡ L``), an evenly spread subset (B,) of the texels seen by two views or more, and every
    view's kernel there (V, B, K) float32 (:func:`view_lobes`)."""
    m = len(points_m)
    wt = inlier_w / np.maximum(inlier_w.sum(0), 1e-12)[None]
    k = t_fit.shape[1] + (0 if sun_w is None else 1)
    g_bar = np.zeros((m, k))
    for s in range(0, m, cfg.chunk_texels):
        sl = slice(s, s + cfg.chunk_texels)
        for v, rows, kern in _view_rows(points_m[sl], normals[sl], cam_centres, wt[:, sl], dirs, t_fit[sl], sun_w,
                                        None if t_sun is None else t_sun[sl], cfg.specular_roughness):
            g_bar[s + rows] += wt[v, s + rows, None] * kern
    seen = np.flatnonzero((sample_w > 0).sum(0) >= 2)
    sub = seen[np.linspace(0, len(seen) - 1, min(cfg.specular_texels, len(seen))).astype(np.int64)] if len(seen) \
        else np.zeros(0, np.int64)
    kern_sub = np.stack(list(view_lobes(
        points_m[sub], normals[sub], cam_centres, dirs, t_fit[sub], sun_w,
        None if t_sun is None else t_sun[sub], cfg.specular_roughness)))
    return g_bar, sub, kern_sub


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
