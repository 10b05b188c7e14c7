"""The specular estimator's parts (nersemble_scan/specular.py): the renderers' GGX lobe, and the per-texel closed form
that separates the view-dependent part from the diffuse one."""

from __future__ import annotations

import math

import numpy as np

from nersemble_scan.specular import ggx_lobe, per_texel


def test_lobe_is_the_renderers_ggx_and_conserves_energy():
    """Directional albedo of D·G/(4 cos_i cos_o) over the hemisphere (Monte Carlo, uniform on the hemisphere): at
    most 1, close to 1 at α = 0.35² seen head-on (Smith masking loses a little), lower at grazing view; the peak at
    the mirror direction is D(0)·G/4 = 1 / (4 π α²) for cos = 1."""
    rng = np.random.default_rng(0)
    z, phi = rng.random(400_000), 2 * math.pi * rng.random(400_000)
    r = np.sqrt(1 - z * z)
    wi = np.stack([r * np.cos(phi), r * np.sin(phi), z], 1)
    albedo = {}
    for theta in (0.0, 70.0):
        wo = np.array([math.sin(math.radians(theta)), 0.0, math.cos(math.radians(theta))])
        h = wi + wo
        h /= np.linalg.norm(h, axis=1, keepdims=True)
        f = ggx_lobe(wi[:, 2], np.full(len(wi), wo[2]), h[:, 2], 0.35)
        albedo[theta] = float((f * wi[:, 2]).mean() * 2 * math.pi)
    assert 0.95 < albedo[0.0] <= 1.0 and albedo[70.0] < albedo[0.0]
    one = np.ones(1)
    assert math.isclose(float(ggx_lobe(one, one, one, 0.35)[0]), 1 / (4 * math.pi * 0.35**4), rel_tol=1e-6)


def test_closed_form_recovers_k_s_and_ignores_the_diffuse_level():
    """Observations ρE/π + k_s S_v + 2 % noise over 12 views: k̂ within 10 % (median over texels) whatever the
    diffuse level, and a texel whose lobe hardly changes between views gets a low precision."""
    rng = np.random.default_rng(1)
    v, m = 12, 500
    sig = np.abs(rng.gamma(0.5, 1.0, (v, m, 1))) * np.array([1.0, 0.9, 0.8])
    sig[:, :50] = 0.3  # no highlight in any view
    k_true = rng.uniform(0.03, 0.09, m)
    diffuse = rng.uniform(0.1, 0.6, (m, 3))
    obs = diffuse[None] + k_true[None, :, None] * sig
    obs *= 1 + 0.02 * rng.standard_normal(obs.shape)
    w = rng.uniform(0.3, 1.0, (v, m))
    k, prec, _, i_bar, s_bar = per_texel(obs, w, sig)
    assert abs(float(np.median(k[50:] / k_true[50:])) - 1) < 0.1
    assert float(np.max(prec[:50])) < 1e-6 < float(np.median(prec[50:]))
    rho = i_bar - k[:, None] * s_bar
    assert float(np.median(np.abs(rho[50:] / diffuse[50:] - 1))) < 0.05
