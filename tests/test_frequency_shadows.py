"""The frequency score predicts shadow hardness: validated by rendering cast shadows.

For every bundled map we ray-trace a sphere hovering over a diffuse plane (exact
visibility, every map pixel integrated; tests/shadow_render.py) with the plane facing the
map's brightest *irradiance* direction — chosen independently of the score's key light —
and an occluder larger than the score's cone. Shadow depth must rise with the score.
"""

from __future__ import annotations

import numpy as np
import pytest
from shadow_render import shadow_contrast

from hdri.frequency import frequency_class, frequency_score
from hdri.library import builtin_hdri_dir, load_map
from hdri.sphere import pixel_directions


def _spearman(a, b) -> float:
    ra = np.argsort(np.argsort(a)).astype(float)
    rb = np.argsort(np.argsort(b)).astype(float)
    return float(np.corrcoef(ra, rb)[0, 1])


@pytest.mark.slow
def test_higher_scores_cast_harder_shadows():
    maps = {p.stem: load_map(p) for p in sorted(builtin_hdri_dir().glob("*.exr"))}
    scores = {k: frequency_score(v) for k, v in maps.items()}
    contrast = {k: shadow_contrast(v) for k, v in maps.items()}
    names = sorted(maps)
    rho = _spearman([scores[n] for n in names], [contrast[n] for n in names])
    print({n: (round(scores[n], 3), round(contrast[n], 3)) for n in names}, "spearman", rho)
    assert rho > 0.6
    by_class: dict[str, list[float]] = {}
    for n in names:
        by_class.setdefault(frequency_class(scores[n]), []).append(contrast[n])
    means = {c: float(np.mean(v)) for c, v in by_class.items()}
    assert set(means) == {"low", "med", "high"}
    assert means["low"] < means["med"] < means["high"]


def test_score_extremes_uniform_sky_and_lone_sun():
    h, w = 64, 128
    assert frequency_score(np.ones((h, w, 3))) < 0.05
    sun = np.full((h, w, 3), 1e-6)
    sun[20, 40] = 1e4
    assert frequency_score(sun) > 0.99
    # a sun under a sky: the score is the sun's share of the irradiance facing it
    d = pixel_directions(h, w)[20, 40]
    from hdri.sphere import irradiance_direct

    sky = np.ones((h, w, 3))
    sky_sun = sky.copy()
    sky_sun[20, 40] += 3000.0
    e_sky = irradiance_direct(sky, d[None])[0, 0]
    e_all = irradiance_direct(sky_sun, d[None])[0, 0]
    expected = (e_all - e_sky * (1 - 0.0199)) / e_all  # the cone holds ~2% of the sky's cosine-weighted light
    assert frequency_score(sky_sun) == pytest.approx(expected, abs=0.02)


def test_score_is_nearly_resolution_independent():
    img = load_map(builtin_hdri_dir() / "sunrise.exr")
    from hdri.sphere import downsample_equirect

    assert frequency_score(downsample_equirect(img, 4)) == pytest.approx(frequency_score(img), abs=0.03)


def test_sun_direction_is_the_suns_centroid_not_the_key_cone():
    """A small sun (Gaussian, σ 0.4°, off the pixel grid) beside a bright patch of sky 8° away (like the
    bundled sunset): the key cone leans toward the patch, the sun direction stays on the sun."""
    import math

    from hdri.frequency import key_light, sun_direction

    h, w = 512, 1024
    dirs = pixel_directions(h, w)
    el, az = math.radians(12.3), math.radians(40.17)
    true = np.array([math.cos(el) * math.sin(az), math.sin(el), math.cos(el) * math.cos(az)])
    ang = np.degrees(np.arccos(np.clip(dirs @ true, -1, 1)))
    img = np.full((h, w, 3), 0.2) + 2e4 * np.exp(-0.5 * (ang / 0.4) ** 2)[..., None]
    centre = true + np.array([0.0, 0.14, 0.0])
    img[np.degrees(np.arccos(np.clip(dirs @ (centre / np.linalg.norm(centre)), -1, 1))) < 6.0] += 40.0
    err = math.degrees(math.acos(min(1.0, float(sun_direction(img) @ true))))
    key_err = math.degrees(math.acos(min(1.0, float(key_light(img)[0] @ true))))
    print(f"sun direction error {err:.3f} deg, key cone {key_err:.2f} deg")
    assert err < 0.1 and key_err > 1.0
