"""The specular light refinement's fixed point (issue 20's ksfix23): started from the true light it keeps it where
the true k_s varies over the surface, and from a wrong light it moves toward the truth."""

from __future__ import annotations

from dataclasses import replace

import numpy as np
from test_nersemble_specular import _shaded_sphere
from test_nersemble_specular_robust import _true_light


def _varying_k(c: dict) -> np.ndarray:
    """(M,) a k_s that varies over the sphere as a face's does (a T-zone): 0.09 on the upper half, 0.03 below,
    blended over ±0.03 m."""
    return 0.03 + 0.06 / (1.0 + np.exp(-c["pts"][:, 1] / 0.01))


def _views_of(c: dict, k: np.ndarray, light) -> np.ndarray:
    """(V, M, 3) the views: the given light's diffuse part (as in ``_shaded_sphere``) and ``k`` x the lobe of
    ``light`` (the model's own kernel at roughness 0.35), noise-free."""
    from nersemble_scan.specular import sky_and_sun

    sky, _, sun = sky_and_sun(light, c["h"])
    lobe = np.einsum("vmj,jc->vmc", c["kern"], np.vstack([sky, np.asarray(sun)[None]]))
    diffuse = c["values"] - 0.06 * np.einsum("vmj,jc->vmc", c["kern"],
                                             np.vstack([c["true_sky"], c["sun_rgb"][None]]))
    return diffuse + k[None, :, None] * lobe


def _refined(c: dict, values: np.ndarray, start, **kw) -> np.ndarray:
    """(J + 1, 3) the refined light (cells without the sun, then the sun) from ``start``."""
    from nersemble_scan.specular import SpecularConfig, refine_light, sky_and_sun

    e = refine_light(c["rc"], c["pts"], c["nrm"], c["cams"], values, np.ones(values.shape[:2]), start, np.eye(3),
                     c["h"], 0.35, replace(SpecularConfig(), **kw))
    sky, _, sun = sky_and_sun(e, c["h"])
    return np.vstack([sky, np.asarray(sun)[None]])


def _off(light: np.ndarray, truth: np.ndarray) -> tuple[float, float]:
    """(the sun's largest relative channel error, the sky's relative L1 error)."""
    sun = float(np.max(np.abs(light[-1] / truth[-1] - 1.0)))
    return sun, float(np.abs(light[:-1] - truth[:-1]).sum() / np.abs(truth[:-1]).sum())


def test_refinement_started_from_the_true_light_keeps_it_where_the_k_s_varies():
    """The views are the model's own (kernel at the refinement's roughness, no noise) under the true light with a
    k_s 3x higher on the upper half: the one k_s level of the default light step (``refine_k="global"``) makes the
    light absorb the k_s map (the upper half's lobe reads as light), so the light it returns from the truth is off by
    more than 5 % (sun or sky); each texel's closed form from the first step (``refine_k="closed"``) returns the
    true light within 1 %."""
    c = _shaded_sphere(0.06, 0.0)
    true = _true_light(c)
    truth = np.vstack([c["true_sky"], c["sun_rgb"][None]])
    values = _views_of(c, _varying_k(c), true)
    glob = _off(_refined(c, values, true, refine_iterations=3), truth)
    closed = _off(_refined(c, values, true, refine_iterations=3, refine_k="closed"), truth)
    print(f"from the true light (sun, sky L1 off): global {glob}, closed {closed}")
    assert max(glob) > 0.05
    assert max(closed) < 0.01


def _lobe_off(c: dict, light: np.ndarray) -> float:
    """The views' predicted lobe deviations under ``light`` against the true light's, relative RMS over all views
    and texels (what the views constrain: a cell no texel reflects moves the L1 of the sky, not this)."""
    truth = np.vstack([c["true_sky"], c["sun_rgb"][None]])
    s, t = (np.einsum("vmj,jc->vmc", c["kern"], x) for x in (light, truth))
    s, t = s - s.mean(0), t - t.mean(0)
    return float(np.sqrt(((s - t) ** 2).sum() / (t**2).sum()))


def test_refinement_from_a_wrong_sky_moves_toward_the_true_one_with_each_texels_k_s():
    """The same views, the refinement started from ``_shaded_sphere``'s given light (the true light with a bright
    patch where the shaded side reflects): with each texel's closed form (``refine_k="closed"``) two steps bring the
    predicted lobe closer to the truth's (below 0.9 of the given light's error), but less far than the one level
    (``"global"``), which the per-texel k_s cannot absorb: the price of the fixed point (ksfix23: on the 192 px
    fixture the same, docs/nersemble_scan.md "The refinement's fixed point")."""
    c = _shaded_sphere(0.06, 0.0)
    values = _views_of(c, _varying_k(c), _true_light(c))
    given = _lobe_off(c, np.vstack([c["given_sky"], c["sun_rgb"][None]]))
    closed = _lobe_off(c, _refined(c, values, c["given"], refine_iterations=2, refine_k="closed"))
    glob = _lobe_off(c, _refined(c, values, c["given"], refine_iterations=2))
    print(f"predicted lobe off the truth's: given {given:.3f}, closed {closed:.3f}, global {glob:.3f}")
    assert closed < 0.9 * given
    assert glob < closed


def test_refine_options_are_validated():
    """The ksfix23 options refuse values they do not know."""
    import pytest

    from nersemble_scan.specular import SpecularConfig

    for kw in ({"refine_k": "map"}, {"refine_roughness": "truth"}, {"refine_clip_rel": 1.5},
               {"refine_clip_rel": float("nan")}, {"refine_k_shrink": -1.0}):
        with pytest.raises(ValueError):
            replace(SpecularConfig(), **kw)


def test_the_light_steps_kernel_widened_by_the_footprint_is_lobe_signals_lobe():
    """``refine_footprint``: the light step's kernel with each observation's footprint spread, times the light, is
    the lobe ``lobe_signal`` computes with the same spread (its separate implementation, the fit's), to float32
    rounding; and the widening lowers the sun's peak (a wider, lower lobe)."""
    from nersemble_scan.envfit import light_grid
    from nersemble_scan.specular import SpecularConfig, lobe_kernel, lobe_signal, sky_and_sun

    c = _shaded_sphere(0.06, 0.0)
    true = _true_light(c)
    cfg = SpecularConfig()
    dirs, omega = light_grid(c["h"])
    spread = np.random.default_rng(0).uniform(0.0, 0.15, (len(c["cams"]), len(c["pts"])))
    sky, sun_d, sun = sky_and_sun(true, c["h"])
    light = np.vstack([sky, np.asarray(sun)[None]])
    wide = lobe_kernel(c["rc"], c["pts"], c["nrm"], c["cams"], dirs, omega, sun_d, 0.35, cfg, spread=spread)
    sig = lobe_signal(c["rc"], c["pts"], c["nrm"], c["cams"], true, np.eye(3), c["h"], (0.35,), cfg, spread)[0]
    got = np.einsum("vmj,jc->vmc", wide.astype(np.float64), light)
    assert np.allclose(got, sig, rtol=1e-3, atol=1e-4 * float(np.abs(sig).max()))
    narrow = lobe_kernel(c["rc"], c["pts"], c["nrm"], c["cams"], dirs, omega, sun_d, 0.35, cfg)
    assert float(wide[..., -1].max()) < float(narrow[..., -1].max())


def test_refine_footprint_without_the_footprint_spread_is_logged(caplog):
    """``refine_footprint`` asks for the widened lobe, which needs each view's footprint (``fit_specular``'s
    ``focal_px``): without the spread the light step runs unwidened, and a warning says so (it was silent); with the
    spread no warning."""
    import logging

    from nersemble_scan.specular import SpecularConfig, refine_light

    c = _shaded_sphere(0.06, 0.0)
    values = _views_of(c, _varying_k(c), _true_light(c))
    cfg = replace(SpecularConfig(), refine_iterations=1, refine_footprint=True)
    args = (c["rc"], c["pts"], c["nrm"], c["cams"], values, np.ones(values.shape[:2]), c["given"], np.eye(3), c["h"],
            0.35, cfg)
    with caplog.at_level(logging.WARNING, logger="nersemble_scan.specular"):
        refine_light(*args)
    assert any("refine_footprint" in r.getMessage() for r in caplog.records if r.levelno == logging.WARNING)
    caplog.clear()
    with caplog.at_level(logging.WARNING, logger="nersemble_scan.specular"):
        refine_light(*args, spread=np.full(values.shape[:2], 0.05))
    assert not [r for r in caplog.records if r.levelno >= logging.WARNING]
