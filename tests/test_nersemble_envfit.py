"""The visibility-aware inverse-lighting fit: transfer against closed forms, light and albedo against truth."""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
import pytest

from hdri.frequency import key_light
from hdri.library import builtin_hdri_dir, load_map
from hdri.sphere import irradiance_direct, luminance
from nersemble_scan.envfit import (
    EnvFitConfig,
    fit_env_albedo,
    key_direction,
    light_grid,
    nnls_quadratic,
    sun_share,
    transfer,
)
from nersemble_scan.raycast import Raycaster

pytestmark = [pytest.mark.mitsuba]


def _sphere(subdivisions: int = 4):
    import trimesh

    s = trimesh.creation.icosphere(subdivisions=subdivisions, radius=0.1)
    return np.asarray(s.vertices, np.float64), np.asarray(s.faces, np.int64)


def test_transfer_integrates_the_cosine_and_sees_the_blocker():
    v, f = _sphere(3)
    # a 10 cm square slab 5 cm above a point on the sphere's top blocks the sky right above it
    slab = np.array([[-0.05, 0.15, -0.05], [0.05, 0.15, -0.05], [0.05, 0.15, 0.05], [-0.05, 0.15, 0.05]])
    rc = Raycaster(np.vstack([v, slab]), np.vstack([f, [[len(v), len(v) + 1, len(v) + 2],
                                                        [len(v), len(v) + 2, len(v) + 3]]]))
    dirs, omega = light_grid(16)
    pts = np.array([[0.0, 0.1, 0.0], [0.1, 0.0, 0.0], [0.0, 0.0, 0.1]])
    t = transfer(rc, pts, pts / 0.1, dirs, omega)
    # unblocked: sum_j max(0, n.w_j) dw_j = pi (quadrature on the 16 x 32 grid within 1 %)
    assert t[1].sum() == pytest.approx(math.pi, rel=0.01) and t[2].sum() == pytest.approx(math.pi, rel=0.01)
    # blocked: the slab spans atan(0.05 / 0.05) = 45 deg around the zenith -> cos-weighted loss 1 - cos^2(45) = 0.5
    assert t[0].sum() == pytest.approx(0.5 * math.pi, rel=0.12)
    assert np.all(t[0][dirs[:, 1] > 0.95] == 0)


def test_nnls_quadratic_matches_an_active_set_solution():
    rng = np.random.default_rng(0)
    a = rng.normal(size=(40, 6))
    b = a @ np.array([1.0, 0.0, 2.0, 0.0, 0.5, 0.0]) + 0.01 * rng.normal(size=40) - a[:, 1] * 0.7
    from scipy.optimize import nnls

    want, _ = nnls(a, b)
    assert np.allclose(nnls_quadratic(a.T @ a, a.T @ b), want, atol=1e-6)


@pytest.mark.parametrize("start", ["truth", "scrambled", "all"])
def test_warm_started_nnls_reaches_the_cold_minimum(start):
    """The warm solver (nnls_active_set via nnls_quadratic's ``start``) ends at scipy's minimum whatever the start:
    the exact solution's support, one with a tenth of its entries flipped, every variable free. Problems as the
    light fit's: more unknowns than a quarter of them positive, badly scaled columns, a smoothness-like ridge."""
    from scipy.optimize import nnls

    from nersemble_scan.envfit import nnls_active_set

    rng = np.random.default_rng(3)
    for _ in range(5):
        m, k = 300, 120
        a = rng.normal(size=(m, k)) * rng.uniform(0.05, 3.0, size=k)
        b = a @ np.where(rng.uniform(size=k) < 0.4, rng.uniform(0.0, 2.0, k), 0.0) + rng.normal(size=m)
        d = np.eye(k) - np.eye(k, k=1)
        q, c = a.T @ a + 0.5 * d.T @ d, a.T @ b
        r = np.linalg.cholesky(q).T
        want, _ = nnls(r, np.linalg.solve(r.T, c), maxiter=50 * k)
        assert 0 < np.count_nonzero(want) < k
        if start == "truth":
            s0 = want
        elif start == "scrambled":
            flip = rng.uniform(size=k) < 0.1
            s0 = np.where(flip, np.where(want > 0, 0.0, 1.0), want)
        else:
            s0 = np.ones(k)
        got = nnls_quadratic(q, c, s0)
        assert np.all(got >= 0)
        assert np.allclose(got, want, atol=1e-7 * np.abs(want).max())
        grad = c - q @ got  # KKT: zero on the support, at most 0 off it
        assert np.abs(grad[got > 0]).max() < 1e-8 * np.abs(c).max()
        assert grad[got == 0].max() < 1e-8 * np.abs(c).max()
        direct = nnls_active_set(q, c, s0 > 0)
        assert direct is not None and np.array_equal(direct, got)


def test_fit_recovers_sun_and_albedo_on_a_sphere_under_sunrise():
    """A sphere (no self-shadowing, so E(n) is the map's exact cosine integral) with a textured albedo under the
    bundled sunrise map: the fit recovers the albedo up to one colour scale and the sun direction."""
    v, f = _sphere(4)
    rc = Raycaster(v, f)
    env = load_map(builtin_hdri_dir() / "sunrise.exr")
    n = v / np.linalg.norm(v, axis=1, keepdims=True)
    front = n[:, 2] > -0.2  # the texels a frontal rig sees
    pts, nrm = v[front], n[front]
    rng = np.random.default_rng(3)
    albedo = np.clip(np.array([0.55, 0.4, 0.3]) * (1 + 0.15 * np.sin(40 * pts[:, :1]) * np.cos(30 * pts[:, 1:2]))
                     + 0.02 * rng.normal(size=(len(pts), 3)), 0.05, 1)
    e_true = irradiance_direct(env, nrm)
    obs = (albedo * e_true / math.pi).astype(np.float32)
    w = np.ones(len(pts), np.float32)
    fit = fit_env_albedo(rc, pts, nrm, np.eye(3), obs, w, obs[None], w[None], EnvFitConfig(height_px=16))
    lit = luminance(e_true) > 0.3 * np.median(luminance(e_true))
    ratio = fit.albedo[lit] / albedo[lit]
    spread = float(np.max(ratio.std(0) / ratio.mean(0)))
    key_true = key_light(env)[0]
    err = math.degrees(math.acos(np.clip(key_direction(fit.light) @ key_true, -1, 1)))
    print(f"sphere/sunrise: albedo ratio spread {spread:.3f}, sun error {err:.1f} deg, data residual {fit.data_rel:.4f}")
    share_fit, share_true = sun_share(fit.light, key_true), sun_share(_coarse(env, fit.light.shape[:2]), key_true)
    print(f"sun share {share_fit:.3f} (true {share_true:.3f}), key {key_true}")
    flat = obs[lit] / albedo[lit]  # no light fit: the shading stays in the albedo
    spread_flat = float(np.max(flat.std(0) / flat.mean(0)))
    # the albedo's own smooth variation is partly taken for light (the light/albedo ambiguity on a sphere)
    assert spread < 0.08 and spread < 0.2 * spread_flat
    assert err < 10.0
    assert fit.data_rel < 0.03
    assert share_fit == pytest.approx(share_true, rel=0.2)
    assert fit.kept > 0.95  # a directional light is kept almost whole by the shrinkage toward uniform light


def _coarse(env, hw):
    from hdri.sphere import resample_equirect

    return resample_equirect(env, hw[0], hw[1])


@dataclass(frozen=True)
class _SideSunSphere:
    rc: Raycaster
    pts: np.ndarray
    nrm: np.ndarray
    env: np.ndarray  # (64, 128, 3) the map, rotated
    key: np.ndarray  # (3,) the sun's direction
    albedo: np.ndarray
    e_true: np.ndarray
    cams: np.ndarray
    views: np.ndarray
    weights: np.ndarray
    seen: np.ndarray
    fused: np.ndarray


def _side_sun_sphere(albedo_rgb: tuple[float, float, float], k_s: float, rough: float = 0.35) -> _SideSunSphere:
    """A sphere under sunrise with the sun 60° to the side (as on the fixture), a textured albedo, ten views (1 m,
    two rows like the rig) rendered by direct quadrature of the map at 64 x 128 (finer than the fit's 16 x 32) with
    the GGX lobe of the renderers' material; the fused texture is the seen views' mean."""
    from hdri.sphere import pixel_directions, pixel_solid_angles, resample_equirect, rotation_y
    from renderers.material import ggx_lobe

    v, f = _sphere(4)
    raw = load_map(builtin_hdri_dir() / "sunrise.exr")
    key = key_light(raw)[0]
    rot = rotation_y(math.radians(60.0) - math.atan2(key[0], key[2]))
    env = resample_equirect(raw, 64, 128, rot)
    n = v / np.linalg.norm(v, axis=1, keepdims=True)
    front = n[:, 2] > -0.2
    pts, nrm = v[front], n[front]
    rng = np.random.default_rng(5)
    albedo = np.array(albedo_rgb) * (1 + 0.1 * np.sin(40 * pts[:, :1]) * np.cos(30 * pts[:, 1:2])
                                     + 0.02 * rng.normal(size=(len(pts), 1)))
    dirs = pixel_directions(64, 128).reshape(-1, 3)
    rad = env.reshape(-1, 3) * np.repeat(pixel_solid_angles(64, 128), 128)[:, None]
    cos_i = nrm @ dirs.T
    e_true = np.maximum(cos_i, 0.0) @ rad
    cams = np.array([[math.sin(math.radians(y)) * math.cos(math.radians(p)), math.sin(math.radians(p)),
                      math.cos(math.radians(y)) * math.cos(math.radians(p))]
                     for p in (3.0, -30.0) for y in np.linspace(-60.0, 60.0, 5)])
    views, weights = [], []
    for c in cams:
        wo = c[None] - pts
        wo /= np.linalg.norm(wo, axis=1, keepdims=True)
        cos_o = (nrm * wo).sum(1)
        cos_h = (cos_i + cos_o[:, None]) / np.sqrt(np.maximum(2.0 + 2.0 * (wo @ dirs.T), 1e-8))
        lobe = np.where(cos_i > 0, cos_i * ggx_lobe(cos_i, cos_o[:, None], cos_h, rough), 0.0)
        views.append(albedo * e_true / math.pi + k_s * (lobe @ rad))
        weights.append(np.where(cos_o > 0.15, 1.0, 0.0))
    views, weights = np.asarray(views, np.float32), np.asarray(weights, np.float32)
    seen = weights.sum(0) >= 2
    fused = (np.einsum("vm,vmc->mc", weights, views) / np.maximum(weights.sum(0), 1)[:, None]).astype(np.float32)
    return _SideSunSphere(Raycaster(v, f), pts, nrm, env, rot @ key, albedo, e_true, cams, views, weights, seen, fused)


def test_quality_record_flags_each_limit():
    from nersemble_scan.release import QUALITY_LIMITS, quality_record

    rng = np.random.default_rng(5)
    albedo = rng.uniform(0.2, 0.6, (1000, 3))
    irr = np.full((1000, 3), 2.0)
    ok = quality_record(0.03, albedo, irr, 16, 8, 0.25)
    assert not ok["flagged"] and ok["skin_at_bounds_frac"] == 0.0 and ok["skin_shadow_frac"] == 0.0
    clipped = albedo.copy()
    clipped[:30, 1] = 1.2  # 3 % of the skin above 1
    shadow = irr.copy()
    shadow[:300] = 0.2  # 30 % of the skin below a quarter of the median irradiance
    cases = {"skin_at_bounds_frac": quality_record(0.03, clipped, irr, 16, 8, 0.25),
             "skin_shadow_frac": quality_record(0.03, albedo, shadow, 16, 8, 0.25),
             "data_residual_rel": quality_record(0.2, albedo, irr, 16, 8, 0.25),
             "views_used": quality_record(0.03, albedo, irr, 6, 8, 0.25)}
    assert cases["skin_at_bounds_frac"]["skin_at_bounds_frac"] == pytest.approx(0.03)
    assert cases["skin_shadow_frac"]["skin_shadow_frac"] == pytest.approx(0.3)
    for key, q in cases.items():
        assert q["flagged"] and len(q["reasons"]) == 1 and q["reasons"][0].startswith(key)
    assert set(QUALITY_LIMITS) <= set(ok["limits"])


def test_uniform_light_is_not_taken_for_albedo_variation():
    """A sphere under a uniform white light whose albedo is darker toward its sides (a low-frequency variation that
    correlates with the normal, like a face's): without shrinkage the fit takes that variation for light and leaves
    the albedo flatter than it is; the shrinkage toward the uniform light (``albedo_contrast``) keeps it."""
    v, f = _sphere(4)
    rc = Raycaster(v, f)
    n = v / np.linalg.norm(v, axis=1, keepdims=True)
    front = n[:, 2] > -0.2
    pts, nrm = v[front], n[front]
    rng = np.random.default_rng(11)
    albedo = np.array([0.55, 0.4, 0.3]) * np.exp(0.06 * (nrm[:, 2:3] - 0.5)) * (1 + 0.02 * rng.normal(size=(len(pts), 1)))
    obs = (albedo * 0.8).astype(np.float32)  # uniform radiance 0.8: E = 0.8 π on every normal of a convex sphere
    w = np.ones(len(pts), np.float32)
    spreads = {}
    for contrast in (0.0, EnvFitConfig().albedo_contrast):
        fit = fit_env_albedo(rc, pts, nrm, np.eye(3), obs, w, obs[None], w[None],
                             EnvFitConfig(height_px=8, albedo_contrast=contrast))
        ratio = luminance(fit.albedo) / luminance(albedo)
        spreads[contrast] = float(ratio.std() / ratio.mean())
        if contrast > 0:
            assert fit.kept < 0.5 and fit.shading_std < 2 * contrast
    print(f"uniform sphere: albedo ratio spread {spreads}")
    true_spread = float(luminance(albedo).std() / luminance(albedo).mean())
    assert spreads[EnvFitConfig().albedo_contrast] < 0.5 * spreads[0.0]
    assert spreads[EnvFitConfig().albedo_contrast] < 0.3 * true_spread


def test_scad_keep_is_continuous_and_leaves_large_amplitudes_alone():
    from nersemble_scan.envfit import scad_keep

    t = 0.04
    assert scad_keep(0.5 * t, t) == 0.0 and scad_keep(1.5 * t, t) == pytest.approx(1 / 3)
    for edge in (2 * t, 3.7 * t):  # the three pieces meet
        assert scad_keep(edge * (1 - 1e-9), t) == pytest.approx(scad_keep(edge * (1 + 1e-9), t), abs=1e-6)
    assert scad_keep(3.8 * t, t) == 1.0 and scad_keep(10 * t, t) == 1.0
    ks = [scad_keep(s, t) for s in np.linspace(0.01, 0.2, 50)]
    assert all(b >= a - 1e-12 for a, b in zip(ks, ks[1:], strict=False))  # keeps more of a larger amplitude


def test_shot_noise_weights_recover_the_sky_lit_shadow():
    """Camera noise grows with the signal (shot noise: variance ∝ signal). The sphere under sunrise of the test
    above, seen by four views with that noise: weighting the light fit by 1 / signal (``shot_noise``, the inverse
    variance) rather than uniformly lets the sky-lit shadow count by its relative error, and its albedo follows."""
    from nersemble_scan.envfit import shot_noise_weights

    v, f = _sphere(4)
    rc = Raycaster(v, f)
    env = load_map(builtin_hdri_dir() / "sunrise.exr")
    n = v / np.linalg.norm(v, axis=1, keepdims=True)
    front = n[:, 2] > -0.2
    pts, nrm = v[front], n[front]
    rng = np.random.default_rng(3)
    albedo = np.clip(np.array([0.55, 0.4, 0.3]) * (1 + 0.15 * np.sin(40 * pts[:, :1]) * np.cos(30 * pts[:, 1:2]))
                     + 0.02 * rng.normal(size=(len(pts), 3)), 0.05, 1)
    e_true = irradiance_direct(env, nrm)
    clean = albedo * e_true / math.pi
    gain = 0.03**2 * float(np.median(luminance(clean)))  # 3 % noise at the median signal
    views = np.stack([clean + np.sqrt(gain * clean) * rng.normal(size=clean.shape) for _ in range(4)]).astype(np.float32)
    ones = np.ones(len(pts), np.float32)
    shadow = luminance(e_true) < 0.3 * np.median(luminance(e_true))
    assert shadow.sum() > 200
    spread = {}
    for shot in (False, True):
        fit = fit_env_albedo(rc, pts, nrm, np.eye(3), views.mean(0), ones, views, np.ones((4, len(pts)), np.float32),
                             EnvFitConfig(height_px=16, shot_noise=shot))
        r = fit.albedo / albedo
        spread[shot] = [float(np.max(r[m].std(0) / r[m].mean(0))) for m in (shadow, ~shadow)]
    print(f"sphere/sunrise with shot noise: albedo ratio spread (shadow, lit) uniform weights {spread[False]}, "
          f"shot-noise weights {spread[True]}")
    assert spread[True][0] < 0.6 * spread[False][0] and spread[True][1] <= 1.05 * spread[False][1]
    sig = np.array([[0.001, 0.001, 0.001], [0.1, 0.1, 0.1], [0.2, 0.2, 0.2], [0.4, 0.4, 0.4]])
    assert np.allclose(shot_noise_weights(sig), [0.15 / 0.0075, 1.5, 0.75, 0.375])  # floor 0.05 x median 0.15


def test_specular_reflection_of_the_sky_is_not_taken_for_sky_light():
    """Dark skin under a side sun (the fixture's second head, ``--seed 1``: albedo luminance ≈ 0.07, k_s ≈ 0.06).
    The GGX lobe reflects the sky into every view, an additive term as large as the diffuse one in the sun's shadow;
    a Lambertian fit explains it as more sky, so the sun's share falls and the shading stays in the albedo. Views
    rendered by direct quadrature of the map (a sphere: no self-shadowing) and the lobe of the renderers' material:
    with the cameras, the fit models the reflection and the albedo and the sun share follow the truth."""
    k_s = 0.06
    sc = _side_sun_sphere((0.11, 0.06, 0.04), k_s)
    rc, pts, nrm, env, key_true, albedo, cams = sc.rc, sc.pts, sc.nrm, sc.env, sc.key, sc.albedo, sc.cams
    views, weights, seen, fused = sc.views, sc.weights, sc.seen, sc.fused
    res = {}
    for name, centres in (("lambertian", None), ("specular", cams)):
        fit = fit_env_albedo(rc, pts, nrm, np.eye(3), fused, seen.astype(np.float32), views, weights,
                             EnvFitConfig(height_px=16), cam_centres=centres)
        ratio = luminance(fit.albedo[seen]) / luminance(albedo[seen])
        res[name] = (float(ratio.std() / ratio.mean()), sun_share(fit.light, key_true), fit)
    share_true = sun_share(_coarse(env, (16, 32)), key_true)
    (s_lam, sh_lam, _), (s_spec, sh_spec, fit) = res["lambertian"], res["specular"]
    # k_s in the fit's units: the light is normalised, so k_s carries the albedo's per-channel scale
    k_true = k_s * np.median(fit.albedo[seen] / albedo[seen], axis=0)
    print(f"dark sphere, side sun, k_s {k_s}: albedo ratio spread {s_lam:.3f} (Lambertian fit) -> {s_spec:.3f} (with "
          f"the lobe), sun share {sh_lam:.3f} -> {sh_spec:.3f} (true {share_true:.3f}); k_s {fit.specular_rgb} "
          f"(true {k_true})")
    assert s_spec < 0.6 * s_lam
    assert abs(sh_spec - share_true) < 0.75 * abs(sh_lam - share_true)
    assert np.all(np.abs(fit.specular_rgb / k_true - 1) < 0.35)
    # Issue 20 (away20): on the half-resolution fixture the Lambertian fit's irradiance on the side away from the sun
    # is 1.12 x the truth relative to the sun side: the views' reflection of the sky weighs more against the diffuse
    # signal where only the sky lights the face, and the fit takes it for sky; with the reflection modelled the
    # shadow side gets its irradiance back. The same two fits show it here.
    sun_cos = nrm @ key_true
    lit, shadow = seen & (sun_cos > 0.3), seen & (sun_cos < -0.1)
    assert lit.sum() > 300 and shadow.sum() > 300
    dif = luminance(albedo * sc.e_true / math.pi)
    excess = [float(np.median(luminance(fused[m]) / dif[m])) - 1.0 for m in (lit, shadow)]
    assert excess[1] > 2.0 * excess[0]  # the reflection weighs more where only the sky lights the sphere
    e_ratio = {}
    for name in res:
        r = luminance(res[name][2].irradiance) / luminance(sc.e_true)
        e_ratio[name] = float(np.median(r[shadow]) / np.median(r[lit]))
    print(f"reflection / diffuse lit {excess[0]:.3f} shadow {excess[1]:.3f}; shadow irradiance / truth (relative to "
          f"the lit side) {e_ratio}")
    assert e_ratio["lambertian"] > 1.05  # the reflection taken for sky
    assert abs(e_ratio["specular"] - 1.0) < 0.3 * (e_ratio["lambertian"] - 1.0)


def test_light_reflection_option_reaches_the_light_fit(monkeypatch, nersemble_skin96):
    """``BuildConfig.light_jobs`` on the reflection light (CLI ``--light-reflection``) hands the env fit the views'
    camera centres in the samples' order and every sample's weight: on a skin fixture (speculars) the fitted k_s is
    recorded and the albedo moves; on the Lambertian light (``--no-light-reflection``), the fit is called as before
    (no cameras) and gives the albedo of a call built here."""
    from dataclasses import replace

    from scan_stages import light_fit_inputs

    from nersemble_scan import release as R
    from nersemble_scan.cli import _light_jobs, build_parser
    from renderers.camera import camera_centre

    args = ["build", "--nersemble", "n", "--geometry", "g", "--out", "o"]
    assert _light_jobs(build_parser().parse_args([*args, "--no-light-reflection"])) == R.LightJobs.every("lambertian")
    assert _light_jobs(build_parser().parse_args([*args, "--light-reflection"])) == R.LightJobs.every("reflection")
    root = nersemble_skin96
    off = R.BuildConfig(texture_size_px=64, analysis_size_px=64, landmark_detector=None, specular="none",
                        light_jobs=R.LightJobs.every("lambertian"))
    fv, geo, _, frame = light_fit_inputs(root, off)
    calls = []
    real = R.fit_env_albedo

    def spy(*a, **k):
        calls.append((a, k))
        return real(*a, **k)

    monkeypatch.setattr(R, "fit_env_albedo", spy)
    lf_off = R.fit_light(fv, geo, frame, off)
    lf_on = R.fit_light(fv, geo, frame, replace(off, light_jobs=R.LightJobs.every("reflection")))
    (_, k_off), (_, k_on) = calls
    assert k_off["cam_centres"] is None and k_off["sample_weights"] is None
    serial_of = {v.serial: v for v in fv.views}
    for c, serial in zip(k_on["cam_centres"], fv.fused.samples.serials, strict=True):
        assert np.allclose(c, camera_centre(serial_of[serial].world_to_camera))
    assert k_on["sample_weights"] is fv.fused.samples.weights
    # an independent call, its arguments built here from the documented contract (docs/nersemble_scan.md, step 5:
    # the whole covered head, texels outside the landmark skin at outside_skin_weight; the scan frame's rotation)
    s = fv.fused.surface
    env_w = fv.fused.weight_sum[s.rows, s.cols] * np.where(fv.skin_m > 0.5, 1.0, off.env.outside_skin_weight)
    direct = real(geo.rc, s.points_m, s.normals, frame.world_to_scan[:3, :3], fv.fused.texture[s.rows, s.cols], env_w,
                  fv.fused.samples.values, fv.fused.inlier_weights, replace(off.env, white_level=off.white_level))
    assert np.array_equal(lf_off.albedo_m, direct.albedo) and lf_off.efit.specular_rgb is None
    assert "specular_k_s_rgb" not in lf_off.light and len(lf_on.light["specular_k_s_rgb"]) == 3
    assert lf_on.efit.specular_rgb is not None and float(np.min(lf_on.efit.specular_rgb)) > 0
    assert float(np.abs(lf_on.albedo_m - lf_off.albedo_m).max()) > 1e-3


def test_lobe_scale_falls_back_to_the_whole_lobe_without_a_sun():
    """``lobe_scale`` keeps the sun's coefficient of a two-column regression (sky, sun); with a sun of zero (a sky
    without one, or NNLS putting none in a channel) that column is empty and β would silently be 0, the reflection
    turned off. Views synthesised from random kernels: diffuse (the same in every view) + k_s · kernel @ light."""
    from nersemble_scan.envfit import lobe_scale

    rng = np.random.default_rng(2)
    v, b, k = 6, 300, 9  # views, texels, unknowns (8 cells + the sun)
    kernels = rng.uniform(0.0, 1.0, (v, b, k)).astype(np.float32)
    k_s = np.array([0.05, 0.04, 0.03])
    diffuse = rng.uniform(0.1, 0.3, (b, 3))
    weights = np.ones((v, b))
    for sun in (np.array([0.0, 0.0, 0.0]), np.array([0.0, 2.0, 0.0]), np.array([3.0, 2.0, 1.0])):
        light = np.vstack([rng.uniform(0.2, 1.0, (k - 1, 3)), sun[None]])
        values = diffuse[None] + k_s[None, None] * np.einsum("vbk,kc->vbc", kernels.astype(np.float64), light)
        beta = lobe_scale(values, weights, kernels, light, np.ones(b), sun=True)
        assert np.allclose(beta, k_s, rtol=1e-6), (sun, beta)  # the sun's coefficient or, without it, the whole lobe's
        assert np.allclose(lobe_scale(values, weights, kernels, light, np.ones(b)), k_s, rtol=1e-6)


def test_inlier_view_kernels_are_the_full_kernels_rows():
    """The reflection's per-view kernels are computed on each view's weighted texels only (``_view_rows``): every
    row is the row the kernel of all texels has there, and views without a weighted texel are skipped."""
    from nersemble_scan.envfit import _view_rows, view_lobes

    rng = np.random.default_rng(4)
    m = 50
    nrm = rng.normal(size=(m, 3))
    nrm /= np.linalg.norm(nrm, axis=1, keepdims=True)
    pts = 0.1 * nrm
    dirs, omega = light_grid(4)
    t = np.where(nrm @ dirs.T > 0, (nrm @ dirs.T) * omega, 0.0).astype(np.float32)
    sun = np.array([0.6, 0.0, 0.8])
    t_sun = np.maximum(nrm @ sun, 0.0).astype(np.float32)
    cams = np.array([[0.0, 0.0, 1.0], [0.7, 0.0, 0.7], [-0.7, 0.2, 0.7]])
    w = (rng.uniform(size=(3, m)) > 0.5).astype(np.float32)
    w[2] = 0.0
    full = list(view_lobes(pts, nrm, cams, dirs, t, sun, t_sun, 0.35))
    got = list(_view_rows(pts, nrm, cams, w, dirs, t, sun, t_sun, 0.35))
    assert [g[0] for g in got] == [0, 1]
    for v, rows, kern in got:
        assert np.array_equal(rows, np.flatnonzero(w[v] > 0))
        assert np.allclose(kern, full[v][rows], rtol=1e-6, atol=1e-9)
