"""Issue 20 (share20): a subject's Lambertian and reflection-modelled env fits share what neither computes from the
views (``envfit.env_fit_inputs``: the fitted texels' ray tests, the sun, the irradiance pass's ray tests). Each fit
given the shared inputs is the fit that computes them itself, to the bit, and the inputs are the ray tests
``envfit.transfer`` gives on its own; the irradiance a shared fit reports is its light through the transfer
computed directly. Inputs built from other arguments, or whose arrays changed in place since, are refused by the
fit and not passed by ``release.settle_albedo_light`` (which then refits)."""

from __future__ import annotations

import math
from dataclasses import fields, replace
from types import SimpleNamespace

import numpy as np
import pytest

from hdri.sphere import rotation_y
from nersemble_scan.envfit import EnvFitConfig, env_fit_inputs, fit_env_albedo, light_grid, transfer, view_lobes
from nersemble_scan.raycast import Raycaster

pytestmark = [pytest.mark.mitsuba]

# small and several chunks: the fitted texels an evenly spread subset, the ray tests made by chunks
CFG = EnvFitConfig(height_px=8, max_fit_texels=250, chunk_texels=150, specular_texels=120)
# J = 50 cells, not a multiple of 8 (the packed ray tests' padding bits), in chunks of a size not a multiple of 8
CFG_J50 = replace(CFG, height_px=5, chunk_texels=97)


def _scene():
    """A sphere with a slab above its top (cast shadows: the sky above the top, the sun on part of the upper front)
    in a frame turned 30° from the scan's; views of a textured albedo under a sky and a sun, rendered with the
    fit's own transfer plus the GGX reflection of every view (``view_lobes``), so the reflection model has a lobe
    to estimate."""
    import trimesh

    s = trimesh.creation.icosphere(subdivisions=3, radius=0.1)
    v, f = np.asarray(s.vertices, np.float64), np.asarray(s.faces, np.int64)
    slab = np.array([[-0.06, 0.14, -0.04], [0.06, 0.14, -0.04], [0.06, 0.14, 0.08], [-0.06, 0.14, 0.08]])
    rc = Raycaster(
        np.vstack([v, slab]), np.vstack([f, [[len(v), len(v) + 1, len(v) + 2], [len(v), len(v) + 2, len(v) + 3]]])
    )
    n = v / np.linalg.norm(v, axis=1, keepdims=True)
    front = n[:, 2] > -0.2
    pts, nrm = v[front], n[front]
    rot = rotation_y(math.radians(30.0))  # world -> scan
    dirs_scan, omega = light_grid(CFG.height_px)
    dirs = dirs_scan @ rot
    sky = (0.2 + 0.1 * np.maximum(dirs_scan[:, 1:2], 0.0)) * np.array([[0.6, 0.7, 1.0]])
    sun_w = np.array([0.4, 0.75, 0.5]) / np.linalg.norm([0.4, 0.75, 0.5])
    x = np.vstack([sky, [[2.0, 1.8, 1.5]]])  # the cells' radiance and the sun's irradiance
    t_c = transfer(rc, pts, nrm, dirs, omega)
    t_s = transfer(rc, pts, nrm, sun_w[None], np.ones(1))[:, 0]
    rng = np.random.default_rng(20)
    albedo = np.array([0.5, 0.35, 0.25]) * (1 + 0.1 * np.sin(40 * pts[:, :1]) + 0.02 * rng.normal(size=(len(pts), 1)))
    diffuse = albedo * (t_c @ sky + t_s[:, None] * x[-1]) / math.pi
    cams = np.array([[math.sin(math.radians(y)), 0.1, math.cos(math.radians(y))] for y in (-50, -20, 0, 20, 50)])
    views = np.stack([diffuse + 0.05 * (k @ x) for k in view_lobes(pts, nrm, cams, dirs, t_c, sun_w, t_s, 0.35)])
    weights = np.stack([((nrm * (c - pts)).sum(1) > 0.02).astype(np.float32) for c in cams])
    fused = (np.einsum("vm,vmc->mc", weights, views) / np.maximum(weights.sum(0), 1)[:, None]).astype(np.float32)
    fit_w = (weights.sum(0) >= 2).astype(np.float32)
    return rc, pts, nrm, rot, fused, fit_w, views.astype(np.float32), weights, cams


def _same(a, b) -> bool:
    if a is None or b is None:
        return a is b
    a, b = np.asarray(a), np.asarray(b)
    return a.dtype == b.dtype and a.shape == b.shape and np.array_equal(a, b, equal_nan=True)


@pytest.mark.parametrize("cfg", [CFG, CFG_J50], ids=["J128", "J50"])
def test_fits_with_the_shared_inputs_are_the_fits_without_them(cfg):
    from nersemble_scan.release import _cells_without_sun

    rc, pts, nrm, rot, fused, fit_w, views, weights, cams = _scene()
    shared = env_fit_inputs(rc, pts, nrm, rot, fused, fit_w, cfg)
    # the inputs are envfit.transfer's own ray tests: the cells' occlusion and the sun's transfer at every texel,
    # the fitted texels' transfer to the cells
    dirs_scan, omega = light_grid(cfg.height_px)
    dirs = dirs_scan @ rot
    t_all = transfer(rc, pts, nrm, dirs, omega)
    assert shared.blocked.shape == (len(pts), (len(dirs) + 7) // 8)
    padding = np.unpackbits(shared.blocked, axis=1)[:, len(dirs) :]
    assert padding.size == (-len(dirs) % 8) * len(pts) and not padding.any()
    blocked = np.unpackbits(shared.blocked, axis=1, count=len(dirs)).astype(bool)
    lit = nrm @ dirs.T > 0
    assert np.array_equal(blocked, lit & (t_all == 0))
    assert 0.01 < blocked.sum() / lit.sum() < 0.5  # the slab casts shadows, most directions are open
    assert shared.sun is not None and len(shared.fit.idx) == cfg.max_fit_texels < int((fit_w > 0).sum())
    t_sun = transfer(rc, pts, nrm, shared.sun.world[None], np.ones(1))[:, 0]
    assert np.array_equal(shared.sun_t, t_sun) and 0 < int((t_sun == 0).sum()) < len(t_sun)
    assert np.array_equal(shared.fit.t, t_all[shared.fit.idx])
    # each kind's fit with the shared inputs (one object for both) is the fit that computes them itself
    givens = []
    for centres in (None, cams):
        own = fit_env_albedo(rc, pts, nrm, rot, fused, fit_w, views, weights, cfg, cam_centres=centres)
        given = fit_env_albedo(rc, pts, nrm, rot, fused, fit_w, views, weights, cfg, cam_centres=centres, inputs=shared)
        for fld in fields(own):
            a, b = getattr(own, fld.name), getattr(given, fld.name)
            assert _same(a, b) if isinstance(a, np.ndarray) or a is None else a == b or (a != a and b != b), fld.name
        assert (own.specular_rgb is not None) == (centres is not None)
        assert own.sun_transfer is not shared.sun_t and np.array_equal(own.sun_transfer, shared.sun_t)
        # independent of env_fit_inputs: the irradiance the shared fit reports is its light (the cells with the sun
        # taken out, and the sun) through the transfer computed directly above
        sun_t = transfer(rc, pts, nrm, (given.sun_direction @ rot)[None], np.ones(1))[:, 0]
        expect = t_all.astype(np.float64) @ _cells_without_sun(given) + sun_t[:, None] * given.sun_rgb[None]
        np.testing.assert_allclose(given.irradiance, expect, rtol=1e-5, atol=1e-6 * float(expect.max()))
        givens.append(given)
    assert float(np.min(given.specular_rgb)) > 0  # the reflection was modelled on the shared inputs
    # each fit's record owns its arrays: the two fits' sun directions are not one array, nor the inputs'
    a, b = givens[0].sun_direction, givens[1].sun_direction
    assert np.array_equal(a, b) and not np.shares_memory(a, b) and not np.shares_memory(a, shared.sun.scan)


def test_inputs_built_from_other_arguments_are_refused():
    rc, pts, nrm, rot, fused, fit_w, views, weights, _ = _scene()
    shared = env_fit_inputs(rc, pts, nrm, rot, fused, fit_w, CFG)
    other_w = fit_w.copy()
    other_w[0] = 1.0 - other_w[0]
    for args, cfg, what in (
        ((rc, pts, nrm, rot, fused, other_w), CFG, "fit_weights"),
        ((rc, pts, nrm, rot, fused, fit_w), replace(CFG, smoothness=1e-2), "config"),
        ((rc, pts, nrm, rot.T, fused, fit_w), CFG, "to_scan_rot"),
        ((rc, pts, nrm.astype(np.float32), rot, fused, fit_w), CFG, "normals_world"),
    ):
        with pytest.raises(ValueError, match=what):
            fit_env_albedo(*args, views, weights, cfg, inputs=shared)
    # copies of the arguments are accepted; an argument changed in place after the inputs were built is refused
    assert shared.mismatches(rc, pts.copy(), nrm.copy(), rot.copy(), fused.copy(), fit_w.copy(), CFG) == []
    pts[:] += np.array([0.0, 0.05, 0.0])  # the head moved 5 cm up under the slab, in the very array
    fused[0] *= 1.5
    with pytest.raises(ValueError, match="points_m, fused"):
        fit_env_albedo(rc, pts, nrm, rot, fused, fit_w, views, weights, CFG, inputs=shared)
    assert shared.mismatches(rc, pts, nrm, rot, fused, fit_w, CFG) == ["points_m", "fused"]


def test_transfer_without_a_raycaster_needs_the_ray_tests():
    dirs, omega = light_grid(2)
    nrm = np.array([[0.0, 0.0, 1.0]])
    with pytest.raises(ValueError, match="blocked"):
        transfer(None, np.zeros((1, 3)), nrm, dirs, omega)
    open_sky = transfer(None, np.zeros((1, 3)), nrm, dirs, omega, blocked=np.zeros((1, len(dirs)), bool))
    assert np.allclose(open_sky, np.maximum(dirs[:, 2], 0.0) * omega)  # nothing blocked: the cosine × solid angle


def _scene_stages(rc, pts, nrm, rot, fused, fit_w, views, weights):
    """The scene as ``release``'s stage inputs (fused views, geometry, frame): one texture row per texel."""
    m = len(pts)
    rows, cols = np.arange(m), np.zeros(m, np.int64)
    surface = SimpleNamespace(rows=rows, cols=cols, points_m=pts, normals=nrm)
    samples = SimpleNamespace(values=views, weights=weights)
    fusion = SimpleNamespace(
        surface=surface, weight_sum=fit_w[:, None], texture=fused[:, None], samples=samples, inlier_weights=weights
    )
    to_scan = np.eye(4)
    to_scan[:3, :3] = rot
    return (
        SimpleNamespace(fused=fusion, skin_m=np.ones(m)),
        SimpleNamespace(rc=rc),
        SimpleNamespace(world_to_scan=to_scan),
    )


def test_a_settle_under_another_config_refits_rather_than_failing(monkeypatch):
    """review21b: ``settle_albedo_light`` passes the inputs ``fit_light`` kept only where they match its own
    arguments; under another white level (another env config) it refits the reflection light (it raised)."""
    from nersemble_scan import release as R

    rc, pts, nrm, rot, fused, fit_w, views, weights, cams = _scene()
    fv, geo, frame = _scene_stages(rc, pts, nrm, rot, fused, fit_w, views, weights)
    monkeypatch.setattr(R, "camera_centres", lambda _fv: cams)
    monkeypatch.setattr(R, "reflection_share", lambda *_a: 1.0)  # the auto rule picks the reflection light
    cfg = R.BuildConfig(env=CFG, specular="none", landmark_detector=None, light_jobs=R.LightJobs("auto"))
    lf = R.fit_light(fv, geo, frame, cfg)
    assert lf.env_inputs is not None  # kept: the settle may fit the reflection light
    calls, real = [], R.fit_env_albedo

    def spy(*args, **kwargs):
        calls.append(kwargs.get("inputs"))
        return real(*args, **kwargs)

    monkeypatch.setattr(R, "fit_env_albedo", spy)
    spec = R.SpecularResult(None, lf.albedo_m)
    same, _ = R.settle_albedo_light(fv, geo, frame, lf, spec, cfg)
    assert calls == [lf.env_inputs] and same.light["albedo_light"]["chosen"] == "reflection"
    other = replace(cfg, white_level=0.8)
    settled, _ = R.settle_albedo_light(fv, geo, frame, lf, spec, other)
    assert calls[-1] is None and settled.light["albedo_light"]["chosen"] == "reflection"
    fresh = real(
        *R._env_fit_args(fv, geo, frame, other)[0],
        views,
        weights,
        replace(CFG, white_level=0.8),
        cam_centres=cams,
        sample_weights=weights,
    )
    assert np.array_equal(settled.albedo_m, fresh.albedo) and np.array_equal(settled.efit.light, fresh.light)
    assert not np.array_equal(settled.efit.light, same.efit.light)  # the other white level did scale the light
