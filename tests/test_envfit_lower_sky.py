"""The env fit's sun search (issue 20, sky23): with cast shadows a candidate scored on one sky's residual lands a few
degrees off, and the fitted sky compensates (on the 192 px fixture: 4.5° off, 1.6x the truth's light below the
horizon); scored by the light fit's own objective (sky and sun refitted together) it finds the sun."""

from __future__ import annotations

import math

import numpy as np
import pytest

from hdri.sphere import direction_to_uv, luminance, pixel_solid_angles
from nersemble_scan.envfit import EnvFitConfig, fit_env_albedo, light_grid, transfer
from nersemble_scan.raycast import Raycaster

pytestmark = [pytest.mark.mitsuba]


def _head_with_nose_and_chin():
    """A 10 cm sphere with two smaller ones on its front (a nose, a chin) that cast shadows on it; the big sphere's
    front texels outside them."""
    import trimesh

    head = trimesh.creation.icosphere(subdivisions=4, radius=0.1)
    parts = [head]
    for centre, radius in (([0.0, 0.0, 0.095], 0.03), ([0.0, -0.06, 0.05], 0.05)):
        p = trimesh.creation.icosphere(subdivisions=3, radius=radius)
        p.apply_translation(centre)
        parts.append(p)
    mesh = trimesh.util.concatenate(parts)
    v = np.asarray(head.vertices, np.float64)
    n = v / np.linalg.norm(v, axis=1, keepdims=True)
    keep = (n[:, 2] > -0.3) & (np.linalg.norm(v - [0.0, 0.0, 0.095], axis=1) > 0.031) \
        & (np.linalg.norm(v - [0.0, -0.06, 0.05], axis=1) > 0.051)
    return Raycaster(np.asarray(mesh.vertices), np.asarray(mesh.faces)), v[keep], n[keep]


def _sky_without_sun(fit, height_px):
    cells = np.asarray(fit.light, np.float64).copy()
    u, v = direction_to_uv(fit.sun_direction)
    j, i = min(int(v * height_px), height_px - 1), min(int(u * 2 * height_px), 2 * height_px - 1)
    cells[j, i] -= fit.sun_rgb / pixel_solid_angles(height_px, 2 * height_px)[j]
    return cells.reshape(-1, 3)


def test_joint_sun_search_finds_the_sun_that_the_residual_search_misses():
    rc, pts, nrm = _head_with_nose_and_chin()
    # the truth: a sky brighter toward the zenith, a dim ground, a point sun off the cell centres; the views'
    # irradiance by quadrature on a 64 x 128 grid with the ray-tested visibility (independent of the 16 x 32 fit)
    dirs, omega = light_grid(64)
    sky = np.where(dirs[:, 1:2] > 0, np.array([0.25, 0.3, 0.4]) * (0.5 + dirs[:, 1:2]), 0.03)
    sun_d = np.array([-0.55, 0.45, 0.70])
    sun_d /= np.linalg.norm(sun_d)
    sun_rgb = np.array([3.0, 2.6, 1.8])
    e_true = (transfer(rc, pts, nrm, dirs, omega).astype(np.float64) @ sky
              + transfer(rc, pts, nrm, sun_d[None], np.ones(1)).astype(np.float64) * sun_rgb)
    albedo = np.clip(np.array([0.5, 0.38, 0.3]) * (1 + 0.1 * np.random.default_rng(1).normal(size=(len(pts), 1))),
                     0.05, 1.0)
    obs = (albedo * e_true / math.pi).astype(np.float32)
    w = np.ones(len(pts), np.float32)
    d16, _ = light_grid(16)
    below = d16[:, 1] < 0
    res = {}
    for mode in ("residual", "joint"):
        fit = fit_env_albedo(rc, pts, nrm, np.eye(3), obs, w, obs[None], w[None],
                             EnvFitConfig(height_px=16, sun_search=mode))
        err = math.degrees(math.acos(np.clip(fit.sun_direction @ sun_d, -1.0, 1.0)))
        cells = _sky_without_sun(fit, 16)
        # the lower sky against the sun (both in the fit's normalised units; the truth's ratio is scale-free)
        lower = float(luminance(cells[below]).mean() / luminance(fit.sun_rgb))
        ratio = luminance(fit.albedo) / luminance(albedo)
        res[mode] = (err, lower, float(ratio.std() / ratio.mean()))
    lower_true = float(luminance(sky[dirs[:, 1] < 0]).mean() / luminance(sun_rgb))
    print(f"sun error, lower sky / sun (true {lower_true:.4f}), albedo spread: {res}")
    assert res["residual"][0] > 3.0  # the one-sky residual search lands off (it is what the option fixes)
    assert res["joint"][0] < 1.5
    assert res["joint"][2] <= res["residual"][2]  # the albedo follows the sun's shadows better
    assert abs(res["joint"][1] / lower_true - 1.0) < 0.5


def test_sun_search_is_validated():
    with pytest.raises(ValueError, match="sun_search"):
        EnvFitConfig(sun_search="grid")
