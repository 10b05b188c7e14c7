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


def test_default_release_estimates_a_specular_map_that_relights_better(tmp_path):
    """End to end on a small skin fixture (sunrise, 16 views, 128 px): the default build (``--specular estimate``)
    gets the roughness within 30 % and k_s (after the albedo scale) closer to the truth than the default map, and
    under a held-out studio light from held-out views the release renders closer to the true head than the same
    release with the default specular map (``--specular none``)."""
    from dataclasses import replace

    from nersemble_scan.release import BuildConfig, build_release
    from nersemble_scan.select import SelectionConfig
    from nersemble_scan.synth import SynthConfig, write_fixture
    from nersemble_scan.truth import RelightConfig, relight_score, score_scan
    from renderers.scan import MaterialParams, load_scan

    root = tmp_path / "fx"
    write_fixture(root, SynthConfig(subjects=1, image_height_px=128, texture_size_px=128, spp=16,
                                    lightings=("sunrise",), material="skin"))
    assert BuildConfig().specular == "estimate"
    res = build_release(root, root / "geometry", tmp_path / "rel", BuildConfig(texture_size_px=128),
                        SelectionConfig(sequence="EXP-1-head"), progress=False)
    assert res.produced == 1
    d = tmp_path / "rel" / "nersemble_001"
    sc = score_scan(d, root, 1)
    est = load_scan(d)
    default = replace(est, specular_albedo=np.ones_like(est.specular_albedo), material=MaterialParams())
    assert abs(sc["roughness_est"] / sc["roughness_true"] - 1) <= 0.3
    cfg = RelightConfig(height_px=96, spp=16, lights=("studio",), views_deg=((35.0, 0.0), (0.0, 70.0)))
    r_est = relight_score(d, root, 1, cfg)
    r_def = relight_score(d, root, 1, cfg, scan=default)
    print(f"k_s error {sc['specular_rel_err']:.2f} (default map {r_def['specular_rel_err']:.2f}); relit "
          f"{r_est['image_psnr_db']} vs default map {r_def['image_psnr_db']}")
    assert sc["specular_rel_err"] < r_def["specular_rel_err"]
    assert r_est["image_psnr_min_db"] > r_def["image_psnr_min_db"]
