"""The specular map's regional value and the light refinement's k_s level are robust to texels that disagree
(issue 20's ksmap20)."""

from __future__ import annotations

import logging
import math
from dataclasses import replace

import numpy as np
from test_nersemble_specular import _shaded_sphere


def _true_light(c: dict):
    """The sphere's true light (its sky and sun) as an ``EnvFit``: the light held, the lobe right."""
    from hdri.sphere import direction_to_uv, pixel_solid_angles

    h = c["h"]
    cells = c["true_sky"].reshape(h, 2 * h, 3).copy()
    uu, vv = direction_to_uv(c["given"].sun_direction)
    j, i = min(int(vv * h), h - 1), min(int(uu * 2 * h), 2 * h - 1)
    cells[j, i] += c["sun_rgb"] / pixel_solid_angles(h, 2 * h)[j]
    return replace(c["given"], light=cells.astype(np.float32))


def _views(c: dict) -> tuple:
    """The sphere's ray caster, texel points and normals, and camera centres (the fit's first arguments)."""
    return c["rc"], c["pts"], c["nrm"], c["cams"]


def _strongest(c: dict) -> np.ndarray:
    """The texels in the order of how much their true lobe changes between views, strongest first."""
    lobe = np.einsum("vmj,jc->vmc", c["kern"], np.vstack([c["true_sky"], c["sun_rgb"][None]])).mean(2).std(0)
    return np.argsort(-lobe)


def test_the_regional_k_s_is_not_set_by_a_few_darkened_texels():
    """With the light held (the true one, no refinement), one texel of the strongest lobe darkened x0.1 in every
    view (its precision carries 1 / Ī², so it weighs 100x with a tenth of the k̂) took the shaded side's map from
    0.97 to 0.26 of the true k_s, ten such texels to 0.13 (the prior is strong: the map is close to the regional
    value). With the precision capped and the regional value Tukey-weighted the map stays within 3 % of the clean
    one; with both off (``precision_cap_quantile`` 1, ``regional_robust_c`` 0: before) it falls below half."""
    from nersemble_scan.specular import SpecularConfig, fit_specular

    k_true = 0.06
    c = _shaded_sphere(k_true, 0.005)
    light, top, shade = _true_light(c), _strongest(c), c["shade"]
    off = dict(precision_cap_quantile=1.0, regional_robust_c=0.0)

    def shaded_level(values, **kw):
        cfg = replace(SpecularConfig(), refine_light=False, roughness_grid=(0.3, 0.35, 0.4), **kw)
        texels = (np.ones(len(c["pts"]), bool), c["rows"], c["cols"], c["size"])
        fit = fit_specular(*_views(c), values, np.ones(values.shape[:2]), light, np.eye(3), c["h"], *texels, cfg)
        return float(np.median(fit.k_s[shade])) / k_true

    clean = shaded_level(c["values"])
    assert abs(clean - 1.0) < 0.05  # the case: with the true light the closed form is right
    for n in (1, 10):
        dark = c["values"].copy()
        dark[:, top[:n]] *= 0.1
        robust, before = shaded_level(dark), shaded_level(dark, **off)
        print(f"{n} darkened: shaded side's k_s / truth {robust:.3f} (clean {clean:.3f}; before {before:.3f})")
        assert abs(robust - clean) < 0.03 * clean, n
        assert before < 0.5 * clean, n  # what the robust value mends


def test_the_robust_k_s_level_starts_where_the_lobe_is_and_warns_when_it_leaves_the_pooled():
    """The light step's k_s level (``robust_level``) on the shaded-side sphere, whose given sky is too bright where
    only the shaded side reflects: started at the texels' median k̂ (low: the shaded texels read the too-bright
    reflection) the texels that carry the sun's highlight had the largest residuals, and at Tukey c = 6 the level
    stuck at 0.020 against the pooled 0.052 (the rows' own least squares; c = 20 gave 0.052). Started at the
    texels' median weighted by their precision (capped) it is within 3 % of the pooled level on the clean sphere;
    one texel darkened x0.1 (the pooled level pulled to a third) leaves it there and logs a warning."""
    import nersemble_scan.specular as S

    c = _shaded_sphere(0.06, 0.005)
    top = _strongest(c)
    seen: list[tuple[float, float]] = []
    real = S.robust_level

    def spy(num, den, yy, cfg):
        level, w = real(num, den, yy, cfg)
        seen.append((level, float(num.sum() / den.sum())))  # the pooled level, computed here
        return level, w

    def first_level(values):
        seen.clear()
        cfg = replace(S.SpecularConfig(), refine_robust_c=6.0)
        S.refine_light(*_views(c), values, np.ones(values.shape[:2]), c["given"], np.eye(3), c["h"], 0.35, cfg)
        return seen[0]

    S.robust_level = spy
    try:
        level, pooled = first_level(c["values"])
        assert abs(level / pooled - 1.0) < 0.03, (level, pooled)
        dark = c["values"].copy()
        dark[:, top[:1]] *= 0.1
        records: list[logging.LogRecord] = []
        handler = logging.Handler()
        handler.emit = records.append
        S.log.addHandler(handler)
        try:
            level_dark, pooled_dark = first_level(dark)
        finally:
            S.log.removeHandler(handler)
    finally:
        S.robust_level = real
    assert pooled_dark < 0.5 * pooled  # the case: one texel pulls the pooled level
    assert abs(level_dark / level - 1.0) < 0.03
    assert any(r.levelno == logging.WARNING and "differ 2x" in r.getMessage() for r in records)


def test_weighted_median():
    """The robust level's start uses the fusion's weighted median (one column: the texels)."""
    from nersemble_scan.fusion import weighted_median

    def median(v: np.ndarray, w: np.ndarray) -> float:
        return float(weighted_median(v[:, None], w[:, None])[0])

    v = np.array([3.0, 1.0, 2.0, 10.0])
    assert median(v, np.ones(4)) == 2.0
    assert median(v, np.array([1.0, 1.0, 1.0, 5.0])) == 10.0  # most of the weight on one value
    assert np.isnan(median(v, np.zeros(4)))


def _flat_region(frac: float, scatter_rel: float, seed: int = 1) -> tuple:
    """A 64² texture of one region, k_s 0.05, precisions log-normal around 1e6 (the prior's 1 / 0.001²), each k̂
    scattered by ``scatter_rel`` of the level at the median precision (∝ 1 / √precision); ``frac`` of the texels,
    at random, darkened x0.1 in every view: a tenth of the k̂ and 100x the precision (its 1 / Ī²)."""
    n = 64
    rows, cols = np.divmod(np.arange(n * n), n)
    rng = np.random.default_rng(seed)
    prec = 1e6 * np.exp(0.3 * rng.standard_normal(n * n))
    k_hat = 0.05 + scatter_rel * 0.05 * rng.standard_normal(n * n) / np.sqrt(prec / 1e6)
    bad = rng.permutation(n * n)[: int(round(frac * n * n))]
    k_hat[bad] *= 0.1
    prec[bad] *= 100.0
    good = np.setdiff1d(np.arange(n * n), bad)
    return k_hat, prec, np.ones(n * n, bool), rows, cols, n, good


def test_the_regional_k_s_holds_with_several_percent_of_heavy_outliers_in_a_scattered_region():
    """review17: 2 % of the texels at 100x the precision and a tenth of the k̂, the rest scattered 10 %: their
    Tukey weights (distance in MADs, unscaled) stayed near 1, so they held most of the weight and the map read 0.69
    of the truth (the plain weighted mean, as with the robust value off). Each distance scaled by
    ``(w_c / median)^regional_robust_exponent`` first: within 3 %. At 5 % the regional value itself (``sigma_px``
    0: no local smoothing, where each outlier's own 100x weight spreads to its neighbours) is within 3 % too."""
    from nersemble_scan.specular import SpecularConfig, regularised_map

    for frac, sigma in ((0.02, SpecularConfig().sigma_px), (0.05, 0.0)):
        k_hat, prec, skin, rows, cols, n, good = _flat_region(frac, 0.10)
        cfg = replace(SpecularConfig(), sigma_px=sigma)
        level = float(np.median(regularised_map(k_hat, prec, skin, rows, cols, n, cfg)[0][good])) / 0.05
        unscaled = replace(cfg, regional_robust_exponent=0.0)
        before = float(np.median(regularised_map(k_hat, prec, skin, rows, cols, n, unscaled)[0][good])) / 0.05
        print(f"{frac:.0%} outliers, 10 % scatter: map / truth {level:.3f} (unscaled {before:.3f})")
        assert abs(level - 1.0) < 0.03, frac
        assert before < 0.8, frac  # the case: unscaled, the outliers set the level


def test_the_regional_k_s_reweights_when_the_good_texels_agree_exactly():
    """review17: the good texels on one value (no scatter) make the MAD 0, and the reweighting stopped at once,
    leaving the capped weighted mean: 1 % of outliers (100x the precision, a tenth of the k̂) read 0.86 of the truth.
    The scale floored at 1e-3 of the level: the map is the truth."""
    from nersemble_scan.specular import SpecularConfig, regularised_map

    k_hat, prec, skin, rows, cols, n, good = _flat_region(0.01, 0.0)
    assert np.ptp(k_hat[good]) == 0.0  # the case: the good texels agree exactly
    k_s = regularised_map(k_hat, prec, skin, rows, cols, n, SpecularConfig())[0]
    assert abs(float(np.median(k_s[good])) / 0.05 - 1.0) < 0.01


def test_tukey_texel_weights_cut_a_texel_above_residuals_that_all_agree():
    """All but one residual equal (MAD 0): the one at twice their value was weighted 1 before; now 0."""
    from nersemble_scan.specular import tukey_texel_weights

    e = np.r_[np.full(99, 0.1), 0.2]
    w = tukey_texel_weights(e, 20.0)
    assert w[-1] == 0.0 and np.all(w[:-1] == 1.0)


def test_a_region_of_uniform_precision_reads_its_k_s_where_no_texel_is_strong():
    """review17: every texel of the same precision, none above the median, so the region's fallback was 0 and where
    the texels are weak (the prior dominates: the map is the regional value, its fallback where no texel is near)
    the map read 0.010 of the truth. Strong means at or above the median (one rule for the start and the fallback)."""
    from nersemble_scan.specular import SpecularConfig, regularised_map, strong_texels

    n = 64
    rows, cols = np.divmod(np.arange(n * n), n)
    k_hat, prec, skin = np.full(n * n, 0.05), np.full(n * n, 10.0), np.ones(n * n, bool)
    assert strong_texels(prec, skin).all()
    k_s = regularised_map(k_hat, prec, skin, rows, cols, n, SpecularConfig())[0]
    assert abs(float(np.median(k_s)) / 0.05 - 1.0) < 0.01


def test_specular_config_refuses_out_of_range_robust_options():
    import pytest

    from nersemble_scan.specular import SpecularConfig

    for kw, name in (
        (dict(precision_cap_quantile=1.5), "precision_cap_quantile"),
        (dict(precision_cap_quantile=math.nan), "precision_cap_quantile"),
        (dict(precision_cap_factor=0.0), "precision_cap_factor"),
        (dict(regional_robust_iterations=-1), "regional_robust_iterations"),
        (dict(regional_robust_exponent=-0.5), "regional_robust_exponent"),
    ):
        with pytest.raises(ValueError, match=name):
            SpecularConfig(**kw)


def _scattered(c: dict, scatter: float, seed: int = 7) -> np.ndarray:
    """The views of a noiseless sphere (``_shaded_sphere(k_true, 0)``) with relative noise drawn so that each
    texel's k̂ (the closed form under the true light's lobe) scatters by ``scatter`` of the true k_s at the median
    precision (∝ 1 / √precision, as ``_flat_region``): k̂ is linear in the views, so one unit draw calibrates it."""
    from nersemble_scan.specular import per_texel

    sig = np.einsum("vmj,jc->vmc", c["kern"], np.vstack([c["true_sky"], c["sun_rgb"][None]]))
    ones = np.ones(c["values"].shape[:2])
    noise = np.random.default_rng(seed).standard_normal(c["values"].shape)
    prec = per_texel(c["values"], ones, sig)[1]
    k_true = float(np.median(per_texel(c["values"], ones, sig)[0]))  # noiseless: the true k_s
    unit = per_texel(c["values"] * noise, ones, sig)[0]  # the k̂ error of unit relative noise
    live = prec > 0
    per_unit = 1.4826 * float(np.median(np.abs(unit[live]) * np.sqrt(prec[live] / np.median(prec[live])))) / k_true
    return c["values"] * (1.0 + scatter / per_unit * noise)


def _shaded_share(c: dict, values: np.ndarray, light, refine: bool, k_true: float, **kw) -> float:
    """The shaded side's median k_s map over the true k_s, fitted with ``light`` (refined when ``refine``)."""
    from nersemble_scan.specular import SpecularConfig, fit_specular

    cfg = replace(
        SpecularConfig(), refine_light=refine, roughness_grid=(0.3, 0.35, 0.4), refine_texels=len(c["pts"]) // 20, **kw
    )
    texels = (np.ones(len(c["pts"]), bool), c["rows"], c["cols"], c["size"])
    fit = fit_specular(*_views(c), values, np.ones(values.shape[:2]), light, np.eye(3), c["h"], *texels, cfg)
    return float(np.median(fit.k_s[c["shade"]])) / k_true


def test_the_shaded_side_holds_several_percent_of_darkened_texels_at_wider_scatter_with_the_true_light():
    """The sphere with the true light held, its views' noise drawn so that the k̂ scatter by 15 % of the true k_s at
    the median precision (``_scattered``; the flat region's 2 % case reads 0.69 there): 2 % and 5 % of the texels,
    at random, darkened x0.1 in every view leave the shaded side within 3 % of the clean map (0.97). On the sphere
    the precision spans far more than on the flat region (its 99th percentile ~400x the median), the darkened
    texels' scaled distances stand 15 MADs of the strong texels' from the start (c = 12) and weigh 0 (robust value
    off 0.39 / 0.24; unscaled distances, ``regional_robust_exponent`` 0, 0.97 / 0.73). What does not hold
    (docs/nersemble_scan.md, "Robust regional value and k_s level"): under the given light (too bright where only
    the shaded side reflects) the strong texels' k̂ split into the shaded side's 0.3 and the sunlit side's 0.96 of
    the truth, the darkened texels sit nearer the counted start than the sunlit ones and keep their weight."""
    k_true = 0.06
    c = _shaded_sphere(k_true, 0.0)
    vals = _scattered(c, 0.15)
    light, m = _true_light(c), len(c["pts"])
    clean = _shaded_share(c, vals, light, False, k_true)
    assert abs(clean - 1.0) < 0.05  # the case: with the true light the closed form is right
    for frac in (0.02, 0.05):
        dark = vals.copy()
        dark[:, np.random.default_rng(11).permutation(m)[: int(round(frac * m))]] *= 0.1
        share = _shaded_share(c, dark, light, False, k_true)
        print(f"true light, 15 % scatter, {frac:.0%} darkened: shaded side {share:.3f} (clean {clean:.3f})")
        assert abs(share - clean) < 0.03 * clean, frac
    off = _shaded_share(c, dark, light, False, k_true, precision_cap_quantile=1.0, regional_robust_c=0.0)
    assert off < 0.5 * clean  # the case: the plain weighted mean (the robust value off) falls below half
