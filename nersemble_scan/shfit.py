"""Global spherical-harmonics light fitted jointly with the albedo (the paper's light-model optimisation
without its diffusion prior; docs/nersemble_scan.md).

Model (Lambertian, docs/conventions.md SH): observed radiance ``I_v(x) = ρ(x) · E(n(x)) / π`` with
``E(n) = Σ_k Â_l c_k Y_k(n)`` per channel (9 x 3 radiance coefficients c, scan frame). ρ and c are only
determined up to a per-channel scale, and ρ can absorb any c unless something ties it down: the **albedo prior**
P. Alternating least squares:

1. light | prior: per channel, ``c = argmin Σ_x w(x) (P(x)·E_c(n(x))/π − F(x))²`` (linear; F = the fused texture,
   w = fusion coverage on skin texels). The default prior is a constant skin albedo (it fits the prior's scale
   together with the light, i.e. "albedo is as uniform as possible at the scale of the light");
2. albedo | light: ``ρ(x) = π Σ_v w_v I_v E / Σ_v w_v E²`` over the per-view observations (inlier weights);
3. prior | albedo: ``P = prior(ρ)`` — the hook for a learned prior (:class:`AlbedoPrior`); the constant prior
   makes step 3 a fixed point, so one pass is exact.

Normalisation (the scale ambiguity): the light is scaled per channel so that the irradiance on a surface facing
+Z (the face's frontal direction) is neutral with luminance ``π · white_level``, i.e. an image value of
``white_level`` on a frontal surface means albedo 1 — valid for a rig whose light and exposure are constant, as
NeRSemble's are. Residuals reported: ``data_rel`` = weighted RMS of (ρE/π − I_v) over all observations relative
to their weighted mean, and ``light_rel`` = RMS of (P·E/π − F) over skin texels relative to mean F (how much of
the fused image a prior-albedo × SH light leaves unexplained: albedo texture, shadows, interreflections).
"""

from __future__ import annotations

import logging
import math
from dataclasses import dataclass
from typing import Protocol

import numpy as np

from hdri.sphere import RH_BAND_FACTORS, SH_BAND_OF_COEFF, sh9_basis, sh9_irradiance

log = logging.getLogger(__name__)

RH_FACTORS = RH_BAND_FACTORS[SH_BAND_OF_COEFF]  # the toolkit's Ramamoorthi–Hanrahan factors per coefficient
BAND_OF_COEFF = SH_BAND_OF_COEFF
DEFAULT_RIDGE = 3e-3
MIN_IRRADIANCE_FRAC = 0.02  # irradiance below this fraction of the mean is clamped (grazing/back-lit normals)


class AlbedoPrior(Protocol):
    """Maps the current albedo estimate to the prior albedo used to fit the light (hook for a learned prior).

    ``albedo`` (M, 3) linear on the fitted texels, ``normals`` (M, 3), ``weights`` (M,). Returns (M, 3) > 0.
    """

    name: str

    def __call__(self, albedo: np.ndarray | None, normals: np.ndarray, weights: np.ndarray) -> np.ndarray: ...


class ConstantPrior:
    """The albedo is one colour over the skin: any constant works (its scale is fitted with the light)."""

    name = "constant"

    def __call__(self, albedo: np.ndarray | None, normals: np.ndarray, weights: np.ndarray) -> np.ndarray:
        return np.ones((len(normals), 3))


@dataclass(frozen=True)
class ShFit:
    """``sh9`` (9, 3) radiance SH of the fitted light (normalised, scan frame); ``albedo`` (M, 3);
    ``irradiance`` (M, 3); residuals (module docstring); ``iterations`` run; ``prior`` name."""

    sh9: np.ndarray
    albedo: np.ndarray
    irradiance: np.ndarray
    data_rel: float
    light_rel: float
    iterations: int
    prior: str

    def to_json(self) -> dict:
        return {"sh9": np.asarray(self.sh9).T.reshape(-1).tolist(), "sh9_layout": "27 floats: nine R, nine G, nine B",
                "data_residual_rel": float(self.data_rel), "light_residual_rel": float(self.light_rel),
                "iterations": int(self.iterations), "prior": self.prior}


def fit_light(fused: np.ndarray, normals: np.ndarray, weights: np.ndarray, prior_albedo: np.ndarray,
              ridge: float = DEFAULT_RIDGE) -> np.ndarray:
    """Per-channel weighted least squares: radiance SH (9, 3) with ``prior_albedo · E_c(n) / π ≈ fused`` (all (M, 3)).

    ``ridge`` adds ``ridge · tr(AᵀA)/9 · l²`` to the normal equations of band l (0 for the constant term): a weak
    smoothness prior on the light. A frontal rig sees normals from one hemisphere only, where the band-2 terms are
    poorly determined; the penalty keeps them from exploding (on the synthetic fixture it halves the coefficient
    error and extrapolates better to the unseen back of the head).
    """
    basis = sh9_basis(normals) * RH_FACTORS / math.pi  # (M, 9): radiance/albedo = E/π = basis @ c
    sw = np.sqrt(np.maximum(weights, 0.0))
    out = np.zeros((9, 3))
    for ch in range(3):
        a = basis * (prior_albedo[:, ch] * sw)[:, None]
        ata = a.T @ a
        reg = ridge * np.trace(ata) / 9.0 * np.diag(BAND_OF_COEFF.astype(np.float64) ** 2)
        out[:, ch] = np.linalg.solve(ata + reg, a.T @ (fused[:, ch] * sw))
    return out


def normalise_light(sh9: np.ndarray, white_level: float = 1.0) -> np.ndarray:
    """Scale each channel so that E(+Z) is neutral with luminance π · white_level (module docstring)."""
    e = sh9_irradiance(sh9, np.array([0.0, 0.0, 1.0]))
    if np.any(e <= 0):
        raise ValueError(f"fitted light gives non-positive frontal irradiance {e}; is the face lit from the front?")
    return sh9 * (math.pi * white_level / e)[None, :]


def solve_albedo(values: np.ndarray, weights: np.ndarray, irradiance: np.ndarray) -> np.ndarray:
    """ρ = π Σ_v w I E / Σ_v w E² per texel and channel: values (V, M, 3), weights (V, M), irradiance (M, 3)."""
    num = np.einsum("vm,vmc->mc", weights, values) * irradiance
    den = weights.sum(axis=0)[:, None] * irradiance**2
    return math.pi * num / np.maximum(den, 1e-20)


def fit_residuals(values: np.ndarray, view_weights: np.ndarray, albedo: np.ndarray, irradiance: np.ndarray,
                  fused: np.ndarray, fit_weights: np.ndarray, prior_shading: np.ndarray) -> tuple[float, float]:
    """(data_rel, light_rel) of a light fit (module docstring): ``values``/``view_weights`` (V, M, 3) / (V, M),
    ``albedo``/``irradiance`` (M, 3); ``fused`` (M', 3), ``fit_weights`` (M',) and ``prior_shading`` (M', 3) = P·E/π on
    the fitted texels (scaled per channel by its best fit before the residual is taken)."""
    pred = albedo[None] * irradiance[None] / math.pi
    w = view_weights[..., None]
    data_rel = math.sqrt(float((w * (pred - values) ** 2).sum() / max(w.sum() * 3, 1e-20))) / max(
        float((w * values).sum() / max(w.sum() * 3, 1e-20)), 1e-20)
    pe, fw = prior_shading, fit_weights[:, None]
    scale = (fw * pe * fused).sum(0) / np.maximum((fw * pe**2).sum(0), 1e-20)
    light_rel = math.sqrt(float((fw * (fused - pe * scale) ** 2).sum() / max(fit_weights.sum() * 3, 1e-20))) / max(
        float((fw * fused).sum() / max(fit_weights.sum() * 3, 1e-20)), 1e-20)
    return data_rel, light_rel


def fit_sh_albedo(fused: np.ndarray, normals: np.ndarray, fit_weights: np.ndarray, values: np.ndarray,
                  view_weights: np.ndarray, prior: AlbedoPrior | None = None, iterations: int = 3,
                  white_level: float = 1.0, tol: float = 1e-6, ridge: float = DEFAULT_RIDGE) -> ShFit:
    """Alternating least squares (module docstring). ``fused`` (M, 3) and ``normals`` (M, 3) of the texels;
    ``fit_weights`` (M,) weights of the light fit (0 outside the skin); ``values``/``view_weights`` the per-view
    observations (V, M, 3) / (V, M)."""
    pri = prior or ConstantPrior()
    p = pri(None, normals, fit_weights)
    sh = None
    done = 0
    for _ in range(max(1, iterations)):
        done += 1
        new = normalise_light(fit_light(fused, normals, fit_weights, p, ridge), white_level)
        e = sh9_irradiance(new, normals)
        e = np.maximum(e, MIN_IRRADIANCE_FRAC * np.mean(e, axis=0, keepdims=True))
        albedo = solve_albedo(values, view_weights, e)
        change = math.inf if sh is None else float(np.abs(new - sh).max() / np.abs(new).max())
        sh = new
        if isinstance(pri, ConstantPrior) or change < tol:
            break
        p = pri(albedo, normals, fit_weights)
    data_rel, light_rel = fit_residuals(values, view_weights, albedo, e, fused, fit_weights, p * e / math.pi)
    log.info("SH fit (%s prior): data residual %.4f, light residual %.4f (relative)", pri.name, data_rel, light_rel)
    return ShFit(sh, albedo, e, data_rel, light_rel, done, pri.name)
