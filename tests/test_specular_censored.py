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
    assert SpecularConfig().clipped == "keep"
    for mode in ("keep", "drop", "censored"):
        assert SpecularConfig(clipped=mode).clipped == mode
    with pytest.raises(ValueError, match="clipped"):
        SpecularConfig(clipped="tobit")
