"""Clipped highlights as censored observations in the per-texel specular closed form (specular.per_texel,
SpecularConfig.clipped; docs/nersemble_scan.md "Clipped highlights")."""

from __future__ import annotations

import numpy as np
import pytest

from nersemble_scan.specular import SpecularConfig, per_texel

K_TRUE = 0.05


def _texels(noise: float, clip: float, seed: int = 0, v: int = 16, m: int = 4000):
    """Texels of the closed form's model I_v = D + k S_v (D and S_v known, k = K_TRUE), relative noise ``noise``,
    the observed values cut at ``clip`` in each channel as a camera's top does; (values, sig, clipped, truth)."""
    rng = np.random.default_rng(seed)
    sig = rng.gamma(0.6, 4.0, (v, m, 1)) * np.array([1.0, 0.9, 0.8])
    d = rng.uniform(0.3, 0.5, (m, 3)) * np.array([1.0, 0.7, 0.6])
    truth = d[None] + K_TRUE * sig
    obs = truth * (1.0 + noise * rng.standard_normal(truth.shape))
    return np.minimum(obs, clip), sig, (obs >= clip).any(2), obs


def test_censored_recovers_k_where_keep_and_drop_are_biased_low():
    values, sig, clipped, _ = _texels(noise=0.15, clip=0.7)
    w = np.ones(clipped.shape)
    some = clipped.any(0) & ((~clipped).sum(0) >= 4)  # texels with a cut highlight and enough other views
    assert some.mean() > 0.5
    k_keep = per_texel(values, w, sig)[0][some].mean()  # the cut values as equalities: a lower bound taken as the value
    k_drop = per_texel(values, np.where(clipped, 0.0, w), sig)[0][some].mean()  # the kept ones selected for low noise
    k_cens = per_texel(values, w, sig, clipped)[0][some].mean()
    assert k_keep < 0.85 * K_TRUE
    assert k_drop < 0.95 * K_TRUE
    assert abs(k_cens - K_TRUE) < 0.04 * K_TRUE
    assert abs(k_cens - K_TRUE) < 0.5 * abs(k_drop - K_TRUE)


def test_censored_without_noise_is_exact_and_keeps_the_cut_samples_out_that_it_predicts_above():
    values, sig, clipped, _ = _texels(noise=0.0, clip=0.7)
    w = np.ones(clipped.shape)
    some = clipped.any(0) & ((~clipped).sum(0) >= 2)
    k = per_texel(values, w, sig, clipped)[0][some]
    np.testing.assert_allclose(k, K_TRUE, rtol=1e-9)  # every cut sample predicted at or above its value: all out


def test_texels_without_clipped_samples_are_bit_identical_to_keep():
    values, sig, clipped, _ = _texels(noise=0.1, clip=0.7)
    w = np.random.default_rng(1).uniform(0.2, 1.0, clipped.shape)
    w[0, :10] = 0.0
    clean = ~clipped.any(0)
    assert 0 < clean.sum() < len(clean)
    keep = per_texel(values, w, sig)
    cens = per_texel(values, w, sig, clipped)
    for a, b in zip(keep, cens, strict=True):
        np.testing.assert_array_equal(a[clean], b[clean])
    assert not np.array_equal(keep[0][~clean], cens[0][~clean])
    np.testing.assert_array_equal(keep[1], cens[1])  # the precision counts every sample, censored ones too
    for a, b in zip(keep, per_texel(values, w, sig, np.zeros_like(clipped)), strict=True):
        np.testing.assert_array_equal(a, b)


def test_the_config_takes_only_the_three_modes():
    assert SpecularConfig().clipped == "censored"
    for mode in ("keep", "drop", "censored"):
        assert SpecularConfig(clipped=mode).clipped == mode
    with pytest.raises(ValueError, match="clipped"):
        SpecularConfig(clipped="tobit")


def _cut_sphere():
    """The sphere of the shaded-side test under its true light, every texel k_s 0.06, the views the model's own lobe
    at roughness 0.35 without noise: (values (V, M, 3), the level the brightest 1 % of the samples exceed, the
    samples at or above it (V, M) bool, ``fit(values, mode, clipped, weights)`` -> (roughness, median k_s) with
    the light step off)."""
    from dataclasses import replace

    from test_nersemble_specular import _shaded_sphere
    from test_nersemble_specular_robust import _true_light
    from test_specular_refine_fixed_point import _views_of

    from nersemble_scan.specular import fit_specular

    c = _shaded_sphere(0.06, 0.0)
    true = _true_light(c)
    values = _views_of(c, np.full(len(c["pts"]), 0.06), true)
    top = values.max(axis=2)
    cut_at = float(np.quantile(top, 0.99))

    def fit(vals, mode, clipped=None, weights=None):
        cfg = replace(SpecularConfig(), refine_light=False, clipped=mode)
        w = np.ones(vals.shape[:2]) if weights is None else weights
        f = fit_specular(c["rc"], c["pts"], c["nrm"], c["cams"], vals, w, true, np.eye(3), c["h"],
                         np.ones(len(c["pts"]), bool), c["rows"], c["cols"], c["size"], cfg, clipped=clipped)
        return f.roughness, float(np.median(f.k_s))

    return values, cut_at, top >= cut_at, fit


def test_cut_highlights_kept_as_equalities_widen_the_roughness_censored_do_not():
    """Why ``"censored"`` is the default (issue 20, this stop): a cut peak kept as an equality reads like a wider,
    weaker lobe, so the roughness search lands high and the k_s low — at 2200 x 3208 / 2 the fixture's 0.386 against
    its true 0.35, and the relighting is that sensitive (docs/nersemble_scan.md "Censored, kept or dropped"). The
    sphere of the shaded-side test under its true light, every texel k_s 0.06, the views the model's own lobe at
    roughness 0.35 without noise, each sample cut at the level the brightest 1 % exceed (12 % of the texels lose
    their peak), the light step off: kept, the roughness is 0.03 or more above the uncut views' and k_s 10 % low;
    censored, both within 0.01 / 5 % of the uncut fit's."""
    values, cut_at, cut, fit = _cut_sphere()
    assert 0.05 < cut.any(axis=0).mean() < 0.2

    r0, k0 = fit(values, "keep")
    r_keep, k_keep = fit(np.minimum(values, cut_at), "keep", cut)
    r_cens, k_cens = fit(np.minimum(values, cut_at), "censored", cut)
    print(f"uncut r {r0:.3f} k {k0:.4f}; kept r {r_keep:.3f} k {k_keep:.4f}; censored r {r_cens:.3f} k {k_cens:.4f}")
    assert abs(r0 - 0.35) < 0.01
    assert r_keep > r0 + 0.03 and k_keep < 0.9 * k0
    assert abs(r_cens - r0) < 0.01 and abs(k_cens / k0 - 1.0) < 0.05


def test_flagged_samples_at_the_linear_top_are_lower_bounds_not_gaps():
    """A camera's cut peak usually lands at the linear top too (``envfit.SATURATED``, 0.97), where the fit drops a
    sample as no observation of the lobe (``specular.fit_weights``). Under ``"censored"`` a flagged one stays, as a
    lower bound: left out, the texel loses its peak view and the lobe reads wider (at 2200 x 3208 / 2 the fixture's
    roughness 0.368 for 0.35 with them out, 0.351 in). The sphere above, its views scaled so the cut lands at 0.985
    (12 % of the texels lose their peak): with keep's weights (the samples at the top out) the roughness is 0.006
    high on this sphere; with censored's within 0.002 of the uncut fit and k_s within 5 %; without flags the
    censored weights are keep's (an unflagged sample at the top is still out)."""
    from nersemble_scan.envfit import SATURATED
    from nersemble_scan.specular import fit_weights

    values, cut_at, cut, fit_w = _cut_sphere()
    scale = 0.985 / cut_at  # the light x scale: the same roughness, k_s x scale
    ones = np.ones(values.shape[:2])

    def fit(vals, mode, clipped=None):
        return fit_w(vals, mode, clipped, fit_weights(vals, ones, clipped, mode))

    below = 0.9 / values.max()
    r0, k0 = fit(values * below, "keep")  # uncut and below the top: every sample in
    k0 *= scale / below
    cut_values = np.minimum(values, cut_at) * scale
    assert (cut_values.max(axis=2)[cut] >= SATURATED).all()
    r_keep, k_keep = fit(cut_values, "keep", cut)
    r_cens, k_cens = fit(cut_values, "censored", cut)
    print(f"uncut r {r0:.4f} k {k0:.4f}; keep r {r_keep:.4f} k {k_keep:.4f}; censored r {r_cens:.4f} k {k_cens:.4f}")
    assert abs(r0 - 0.35) < 0.01
    assert r_keep > r0 + 0.004
    assert abs(r_cens - r0) < 0.002 and abs(k_cens / k0 - 1.0) < 0.05
    w_keep = fit_weights(cut_values, ones, cut, "keep")
    assert np.array_equal(fit_weights(cut_values, ones, None, "censored"), w_keep)
    assert (w_keep[cut] == 0).all() and (fit_weights(cut_values, ones, cut, "censored")[cut] == 1).all()
