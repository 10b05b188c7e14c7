"""nersemble_scan.normal_detail on closed-form cases: a plane with sinusoidal bumps, Lambertian, under a sun and an
ambient sky (irradiance in closed form, independent of the estimator's linearisation)."""

from __future__ import annotations

import math

import numpy as np
import pytest

from nersemble_scan import normal_detail as nd
from nersemble_scan.envfit import light_grid
from nersemble_scan.normal_detail import (
    NormalDetailConfig,
    NormalInputs,
    estimate_normal_detail,
    face_uv_jacobians,
    irradiance_gradient,
    irradiance_ratio,
    tangent_frames,
)

N = 128
SIDE_M = 0.0128  # 0.1 mm texels
WAVE_M = 0.0016  # bumps 1.6 mm apart: wrinkle scale
AMP_M = 12e-6  # slope amplitude 2π·12e-6/1.6e-3 = 0.047 (2.7°)


def _plane(height_fn):
    """Texel grid of the plane z = 0 (u = x / side, v = y / side; row 0 at v = 1): points, the true tangent-space
    normals of the height field, the metric G and the flat tangent frame."""
    c = (np.arange(N) + 0.5) / N
    x, y = np.meshgrid(c * SIDE_M, (1.0 - c) * SIDE_M)
    h = height_fn(x, y)
    hx = np.gradient(h, axis=1) / (SIDE_M / N)
    hy = -np.gradient(h, axis=0) / (SIDE_M / N)
    n = np.stack([-hx, -hy, np.ones_like(h)], -1)
    n /= np.linalg.norm(n, axis=-1, keepdims=True)
    verts = np.array([[0, 0, 0], [SIDE_M, 0, 0], [0, SIDE_M, 0]], float)
    jac = face_uv_jacobians(verts, np.array([[0, 1, 2]]), np.array([[0, 0], [1, 0], [0, 1]], float))
    t, b, g = tangent_frames(np.array([[0.0, 0.0, 1.0]]), jac)
    return n, np.broadcast_to(g[0], (N, N, 2, 2)).copy(), t[0], b[0]


def _observe(n_true, sun_dir, sun, ambient, albedo):
    """log of the albedo a Lambertian fit with the flat normal returns: ρ E(n) / E(z), E in closed form."""
    e = lambda n: math.pi * ambient + sun * np.maximum(n @ sun_dir, 0.0)  # noqa: E731
    e0 = e(np.array([0.0, 0.0, 1.0]))
    return np.log(albedo * e(n_true) / e0), sun * sun_dir / e0


def _angle_deg(a, b):
    return np.degrees(np.arccos(np.clip(np.sum(a * b, -1), -1.0, 1.0)))


def test_bumps_across_the_light_are_recovered_within_a_quarter_degree():
    n_true, metric, t, b = _plane(lambda x, y: AMP_M * np.sin(2 * math.pi * x / WAVE_M))
    sun_dir = np.array([math.sin(math.radians(50)), 0.0, math.cos(math.radians(50))])
    log_rho, g = _observe(n_true, sun_dir, 2.0, 0.15, 0.45)
    grad = np.broadcast_to([g @ t, g @ b], (N, N, 2)).copy()
    domain = np.ones((N, N), bool)
    cfg = NormalDetailConfig(smoothness=1e-3)
    est = estimate_normal_detail(log_rho, grad, metric, domain, np.ones((N, N)), SIDE_M / N, cfg)
    inner = np.zeros((N, N), bool)
    inner[16:-16, 16:-16] = True
    flat_err = np.median(_angle_deg(n_true, np.array([0, 0, 1.0]))[inner])
    err = _angle_deg(n_true, est.normal_map)[inner]
    assert flat_err > 1.5  # the bumps are there (2.7° amplitude)
    assert np.median(err) < 0.25 and np.percentile(err, 95) < 0.5
    assert est.confidence[inner].min() > 0.9


def test_flat_where_nothing_supports_detail():
    """The same bumps, but the left half gives no data (gate 0): it stays flat with confidence 0, the right half
    is still recovered."""
    n_true, metric, t, b = _plane(lambda x, y: AMP_M * np.sin(2 * math.pi * x / WAVE_M))
    sun_dir = np.array([math.sin(math.radians(50)), 0.0, math.cos(math.radians(50))])
    log_rho, g = _observe(n_true, sun_dir, 2.0, 0.15, 0.45)
    grad = np.broadcast_to([g @ t, g @ b], (N, N, 2)).copy()
    gate = np.ones((N, N))
    gate[:, : N // 2] = 0.0
    est = estimate_normal_detail(
        log_rho, grad, metric, np.ones((N, N), bool), gate, SIDE_M / N, NormalDetailConfig(smoothness=1e-3)
    )
    left = np.zeros((N, N), bool)
    left[:, 8 : N // 2 - 24] = True
    assert np.max(_angle_deg(est.normal_map, np.array([0, 0, 1.0]))[left]) < 0.3
    assert np.all(est.confidence[:, : N // 2] == 0)
    right = np.zeros((N, N), bool)
    right[16:-16, N // 2 + 24 : -16] = True
    assert np.median(_angle_deg(n_true, est.normal_map)[right]) < 0.3


def test_relief_shading_under_a_coloured_light_leaves_every_channel_of_the_albedo():
    """The bumps under a warm sun and a blue sky: the relief shades the red channel (sun-lit) ~3x as strongly as the
    blue one (mostly sky), so dividing the albedo by the luminance shading ``exp(ĝ · δn)`` (what the release did)
    leaves the relief embossed in red and inverted in blue. The per-channel irradiance ratio of the estimated
    detail (``shading_ratio``, ``E_c(n̂) / E_c(n0)`` with each channel's gradient) takes it out of every channel,
    and it agrees with the closed-form ratio of the estimated normals."""
    n_true, metric, t, b = _plane(lambda x, y: AMP_M * np.sin(2 * math.pi * x / WAVE_M))
    sun_dir = np.array([math.sin(math.radians(50)), 0.0, math.cos(math.radians(50))])
    sun, sky = 2.0 * np.array([1.0, 0.55, 0.25]), np.array([0.05, 0.10, 0.25])
    lum_w = np.array([0.2126, 0.7152, 0.0722])
    albedo = np.array([0.55, 0.40, 0.32])

    def irradiance(n):  # (..., 3) per channel: uniform sky (π L, any tilt) + the sun
        return math.pi * sky + sun * np.maximum(n @ sun_dir, 0.0)[..., None]

    e0 = irradiance(np.array([0.0, 0.0, 1.0]))
    rho_fit = albedo * irradiance(n_true) / e0  # the Lambertian fit's albedo with the flat (mesh) normal
    g_rgb = (sun[:, None] * sun_dir[None, :]) / e0[:, None]  # ∇_n E_c / E_c, (3, 3)
    g_lum = (lum_w @ sun) * sun_dir / (lum_w @ e0)
    grad = np.broadcast_to([g_lum @ t, g_lum @ b], (N, N, 2)).copy()
    grad_rgb = np.broadcast_to(np.stack([g_rgb @ t, g_rgb @ b], -1), (N, N, 3, 2)).copy()
    domain = np.ones((N, N), bool)
    est = NormalInputs(
        np.log(rho_fit @ lum_w), grad, metric, domain, np.ones((N, N)), SIDE_M / N, None, grad_rgb
    ).estimate(NormalDetailConfig(smoothness=1e-3))
    inner = np.zeros((N, N), bool)
    inner[16:-16, 16:-16] = True

    def rms(log_ratio):  # per channel over the inner texels
        return np.sqrt(np.mean(log_ratio[inner] ** 2, axis=0))

    baked = rms(np.log(rho_fit / albedo))  # the relief's shading in each channel
    luminance_only = rms(np.log(rho_fit * np.exp(-est.log_shading)[..., None] / albedo))
    per_channel = rms(np.log(rho_fit / est.shading_ratio / albedo))
    print(
        f"relief shading in the albedo (rms log, R G B): baked {baked}, luminance-only {luminance_only}, "
        f"per channel {per_channel}"
    )
    assert baked[0] > 2.5 * baked[2] > 0.02  # the light's colour shades the channels differently
    assert luminance_only[0] > 0.2 * baked[0] and luminance_only[2] > 0.5 * baked[2]  # what the release left
    assert np.all(per_channel < 0.1 * baked) and est.ratio_clamped_texels == 0  # the bounds leave it exact
    closed_form = irradiance(est.normal_map.astype(np.float64)) / e0
    # the sun's share exactly; the uniform sky's (π L at any tilt: light from below the mesh's horizon tilts in)
    # to second order in the tilt (|s|² / 2 ≈ 1e-3)
    np.testing.assert_allclose(est.shading_ratio[inner], closed_form[inner], rtol=2e-3)
    assert np.array_equal(
        NormalInputs.from_arrays(
            NormalInputs(
                np.zeros((2, 2)),
                grad[:2, :2],
                metric[:2, :2],
                domain[:2, :2],
                np.ones((2, 2)),
                1.0,
                None,
                grad_rgb[:2, :2],
            ).to_arrays()
        ).grad_rgb,
        grad_rgb[:2, :2],
    )


def test_irradiance_ratio_is_bounded_near_the_terminator_and_nan_gives_one():
    """Near the sun's terminator ĝ grows without bound: a red-only sun there (ĝ_R = 20 per radian, ĝ_G = ĝ_B = 1)
    and a 0.1 slope give a negative linear red ratio (1 − 2) / √1.01, which a lone floor held at 0.2 while green
    and blue stay 0.895: albedo ×5 in red and ×1.1 in blue, a hue shift. Bounded, every channel stays within
    ``RATIO_BOUNDS`` and the channels within ``RATIO_CHANNEL_FACTOR`` of one another's luminance reference, the
    texel is reported clamped; a small tilt under mild gradients is left exact (the closed form); NaN gives 1."""
    lo, hi = nd.RATIO_BOUNDS
    grazing = np.array([[20.0, 0.0], [1.0, 0.0], [1.0, 0.0]])
    ratio, clamped = irradiance_ratio(grazing, np.array([0.1, 0.0]))
    assert bool(clamped) and np.all((ratio >= lo) & (ratio <= hi))
    assert ratio.max() / ratio.min() <= nd.RATIO_CHANNEL_FACTOR**2 + 1e-12
    mild = np.array([[0.6, 0.1], [0.4, 0.0], [0.2, -0.1]])
    s = np.array([0.05, -0.02])
    ratio, clamped = irradiance_ratio(mild, s)
    assert not bool(clamped)
    np.testing.assert_allclose(ratio, (1.0 - mild @ s) / math.sqrt(1.0 + s @ s), rtol=1e-12)
    ratio, clamped = irradiance_ratio(np.array([[np.nan, 0.0], [1.0, 0.0], [1.0, 0.0]]), np.array([0.1, 0.0]))
    assert ratio[0] == 1.0 and bool(clamped)
    ratio, _ = irradiance_ratio(grazing, np.array([np.nan, 0.0]))
    assert np.all(ratio == 1.0)


def test_release_gradients_per_channel_equal_the_luminance_ones_under_a_grey_light():
    """The release's per-channel ĝ (``release.tangent_gradients``, what ``normal_inputs`` stores as ``grad_rgb``):
    under a grey light (every cell and the sun equal in R, G and B) each channel's ∇E_c / E_c is the luminance's
    ĝ, texel by texel; under a coloured light channel c's equals the luminance ĝ of a grey light of channel c's
    values (the channel axis in its place, T and B in theirs). Random normals, frames, visibility and light."""
    from nersemble_scan.release import tangent_gradients

    rng = np.random.default_rng(5)
    dirs, omega = light_grid(8)
    c = 7
    nrm = rng.normal(size=(c, 3))
    nrm /= np.linalg.norm(nrm, axis=1, keepdims=True)
    t_vec = np.cross(nrm, rng.normal(size=(c, 3)))
    t_vec /= np.linalg.norm(t_vec, axis=1, keepdims=True)
    b_vec = np.cross(nrm, t_vec)
    cos = nrm @ dirs.T
    t_cells = (rng.random(cos.shape) > 0.3) * np.maximum(cos, 0.0) * omega[None]
    sun_dir = np.array([[0.3, 0.5, 0.8]]) / np.linalg.norm([0.3, 0.5, 0.8])
    cos_sun = nrm @ sun_dir.T
    t_sun = (rng.random((c, 1)) > 0.3) * np.maximum(cos_sun, 0.0)
    grey = rng.uniform(0.1, 1.0, len(dirs))
    for sun in (None, (t_sun, cos_sun, sun_dir, np.full(3, 2.0))):
        grad, grad_rgb, _ = tangent_gradients(t_cells, cos, np.repeat(grey[:, None], 3, 1), dirs, t_vec, b_vec, sun)
        assert grad_rgb.shape == (c, 3, 2) and np.abs(grad).max() > 0.1
        for ch in range(3):
            np.testing.assert_allclose(grad_rgb[:, ch], grad, rtol=1e-10, atol=1e-12)
    rgb = rng.uniform(0.1, 1.0, (len(dirs), 3))
    sun_rgb = np.array([2.0, 1.0, 0.5])
    _, grad_rgb, seen = tangent_gradients(t_cells, cos, rgb, dirs, t_vec, b_vec, (t_sun, cos_sun, sun_dir, sun_rgb))
    assert np.array_equal(seen, t_sun[:, 0] > 0)
    for ch in range(3):
        one = (t_sun, cos_sun, sun_dir, np.full(3, sun_rgb[ch]))
        grad, _, _ = tangent_gradients(t_cells, cos, np.repeat(rgb[:, ch : ch + 1], 3, 1), dirs, t_vec, b_vec, one)
        np.testing.assert_allclose(grad_rgb[:, ch], grad, rtol=1e-10, atol=1e-12)


def test_grad_rgb_of_another_shape_is_refused():
    """A per-channel gradient that is not (N, N, 3, 2) (here one (3, 2) for every texel, which would broadcast)
    is refused with its shape in the message rather than read as something else."""
    n_true, metric, t, b = _plane(lambda x, y: AMP_M * np.sin(2 * math.pi * x / WAVE_M))
    grad = np.broadcast_to([0.5, 0.0], (N, N, 2)).copy()
    with pytest.raises(ValueError, match=r"grad_rgb has shape \(3, 2\)"):
        NormalInputs(
            np.zeros((N, N)), grad, metric, np.ones((N, N), bool), np.ones((N, N)), SIDE_M / N, None, np.ones((3, 2))
        ).estimate()


def test_irradiance_gradient_matches_finite_differences():
    dirs, omega = light_grid(16)
    rng = np.random.default_rng(3)
    light = rng.uniform(0.2, 1.0, len(dirs))
    n0 = np.array([[0.3, 0.2, 0.9]])
    n0 /= np.linalg.norm(n0)
    cos = n0 @ dirs.T
    e, grad = irradiance_gradient(np.maximum(cos, 0.0) * omega, cos, light, dirs)
    tilt = np.cross(n0[0], [0.0, 1.0, 0.0])
    tilt *= 1e-4 / np.linalg.norm(tilt)
    e_plus = (np.maximum((n0 + tilt) @ dirs.T, 0.0) * omega) @ light
    e_minus = (np.maximum((n0 - tilt) @ dirs.T, 0.0) * omega) @ light
    assert abs(float(e[0]) - float(((np.maximum(cos, 0) * omega) @ light)[0])) < 1e-12
    np.testing.assert_allclose((e_plus - e_minus)[0] / 2.0, grad[0] @ tilt, rtol=2e-3)
    rgb = np.stack([light, light[::-1], np.sqrt(light)], 1)  # per channel: each column as its own light
    e_c, g_c = irradiance_gradient(np.maximum(cos, 0.0) * omega, cos, rgb, dirs)
    for c in range(3):
        e1, g1 = irradiance_gradient(np.maximum(cos, 0.0) * omega, cos, rgb[:, c], dirs)
        np.testing.assert_allclose(e_c[:, c], e1, rtol=1e-12)
        np.testing.assert_allclose(g_c[:, c], g1, rtol=1e-12)


def _ggx_sun(n, wo, sun_dir, sun, roughness):
    """The renderers' lobe per unit k_s under a sun (specular.ggx_lobe × cos θ_i × E_sun), n (…, 3), wo (…, 3)."""
    from nersemble_scan.specular import ggx_lobe

    cos_i, cos_o = n @ sun_dir, np.sum(n * wo, -1)
    hv = sun_dir + wo
    cos_h = np.sum(n * hv, -1) / np.linalg.norm(hv, axis=-1)
    return np.where((cos_i > 0) & (cos_o > 0), ggx_lobe(cos_i, cos_o, cos_h, roughness) * cos_i * sun, 0.0)


def test_lobe_gradient_matches_finite_differences_of_the_renderers_lobe():
    from nersemble_scan.normal_detail import lobe_and_gradient

    rng = np.random.default_rng(5)
    sun_dir = np.array([math.sin(math.radians(40)), 0.1, math.cos(math.radians(40))])
    sun_dir /= np.linalg.norm(sun_dir)
    n0 = np.array([[0.0, 0.0, 1.0]]) + rng.normal(0, 0.05, (64, 3))
    n0 /= np.linalg.norm(n0, axis=1, keepdims=True)
    wo = np.array([-math.sin(math.radians(35)), 0.05, math.cos(math.radians(35))]) + rng.normal(0, 0.1, (64, 3))
    wo /= np.linalg.norm(wo, axis=1, keepdims=True)
    no_sky = np.zeros((64, 1))
    s, g = lobe_and_gradient(
        no_sky, np.array([[0.0, 0.0, 1.0]]), np.zeros(1), n0, wo[None], 0.35, 0.0, sun_dir, np.ones(64), 2.0
    )
    s, g = s[0], g[0]
    np.testing.assert_allclose(s, _ggx_sun(n0, wo, sun_dir, 2.0, 0.35), rtol=1e-6)
    for axis in (np.array([1.0, 0.0, 0.0]), np.array([0.0, 1.0, 0.0])):
        tilt = axis - n0 * (n0 @ axis)[:, None]
        eps = 1e-4
        fd = _ggx_sun(n0 + eps * tilt, wo, sun_dir, 2.0, 0.35) - _ggx_sun(n0 - eps * tilt, wo, sun_dir, 2.0, 0.35)
        fd /= 2 * eps
        big = np.abs(fd) > 0.1 * np.abs(fd).max()
        # the Smith terms are held fixed in the gradient: a few per cent off where the lobe is steep
        np.testing.assert_allclose(np.sum(g * tilt, 1)[big], fd[big], rtol=0.08)


VIEWS = ((-45, -8), (-45, 8), (-38, -4), (-52, 4), (-45, 0), (-30, 12))  # camera azimuth / elevation tilts (°)


def _highlight_case(view_noise=(0.01,) * len(VIEWS)):
    """Bumps whose slope is along B while the sun (and so ĝ) lies along T, seen by the six ``VIEWS`` near the sun's
    mirror direction (observations rendered with the renderers' lobe at the true normals, relative camera noise
    ``view_noise`` per view, 2 % albedo texture; the estimator only linearises the lobe about the flat normal).
    Returns (true normals, the diffuse rows' inputs, the highlight rows)."""
    from nersemble_scan.normal_detail import SpecularRows, lobe_and_gradient, specular_rows

    n_true, metric, t, b = _plane(lambda x, y: AMP_M * np.sin(2 * math.pi * y / WAVE_M))
    sun_dir = np.array([math.sin(math.radians(45)), 0.0, math.cos(math.radians(45))])
    sun, ambient, k_s, rough = 2.0, 0.15, 0.05, 0.35
    rng = np.random.default_rng(11)
    rho = 0.45 * (1.0 + 0.02 * rng.standard_normal((N, N)))  # albedo texture: noise in every diffuse row
    log_rho, g = _observe(n_true, sun_dir, sun, ambient, rho)
    grad = np.broadcast_to([g @ t, g @ b], (N, N, 2)).copy()
    assert abs(g @ b) < 1e-12  # ĝ has no component across the light
    c = (np.arange(N) + 0.5) / N
    x, y = np.meshgrid(c * SIDE_M, (1.0 - c) * SIDE_M)
    pts = np.stack([x - SIDE_M / 2, y - SIDE_M / 2, np.zeros_like(x)], -1).reshape(-1, 3)
    n_t = n_true.reshape(-1, 3)
    e_true = math.pi * ambient + sun * np.maximum(n_t @ sun_dir, 0.0)
    flat_n = np.broadcast_to([0.0, 0.0, 1.0], pts.shape)
    values, lobe, lobe_tb = [], [], []
    for (ax, ay), noise in zip(VIEWS, view_noise, strict=True):
        cam = np.array([math.sin(math.radians(ax)), math.sin(math.radians(ay)), 1.0])
        cam = cam / np.linalg.norm(cam)
        wo = cam[None, :] - pts
        wo /= np.linalg.norm(wo, axis=1, keepdims=True)
        clean = rho.ravel() * e_true / math.pi + k_s * _ggx_sun(n_t, wo, sun_dir, sun, rough)
        values.append(clean * (1.0 + noise * rng.standard_normal(len(pts))))
        s, gr = lobe_and_gradient(
            np.zeros((len(pts), 1)),
            np.array([[0.0, 0.0, 1.0]]),
            np.zeros(1),
            flat_n,
            wo[None],
            rough,
            0.0,
            sun_dir,
            np.ones(len(pts)),
            sun,
        )
        lobe.append(s[0])
        lobe_tb.append(np.c_[gr[0] @ t, gr[0] @ b])
    rows = SpecularRows(
        *specular_rows(
            np.array(lobe),
            np.array(lobe_tb),
            np.array(values),
            np.ones((len(values), len(pts))),
            np.full(len(pts), k_s),
        )
    )
    return n_true, (log_rho, grad, metric), rows


def test_highlights_recover_a_slope_the_diffuse_shading_cannot_see():
    """The diffuse rows constrain nothing across the light, so the shading alone leaves the map flat; the six views'
    highlights, each with a different half vector, recover the slope (:func:`_highlight_case`, 1 % camera noise)."""
    n_true, (log_rho, grad, metric), rows = _highlight_case()
    domain = np.ones((N, N), bool)
    cfg = NormalDetailConfig(smoothness=1e-3)
    inner = np.zeros((N, N), bool)
    inner[16:-16, 16:-16] = True
    flat_err = np.median(_angle_deg(n_true, np.array([0, 0, 1.0]))[inner])
    diffuse_only = estimate_normal_detail(log_rho, grad, metric, domain, np.ones((N, N)), SIDE_M / N, cfg)
    both = estimate_normal_detail(log_rho, grad, metric, domain, np.ones((N, N)), SIDE_M / N, cfg, rows)
    assert flat_err > 1.5
    assert np.median(_angle_deg(n_true, diffuse_only.normal_map)[inner]) > 0.9 * flat_err
    err = _angle_deg(n_true, both.normal_map)[inner]
    print(
        f"slope across the light: flat {flat_err:.2f}°, diffuse only "
        f"{np.median(_angle_deg(n_true, diffuse_only.normal_map)[inner]):.2f}°, with highlights {np.median(err):.2f}°"
    )
    assert np.median(err) < 0.25 * flat_err
    assert both.confidence[inner].min() > 0.5


def test_each_views_highlight_rows_weighed_by_that_views_noise_lower_the_error():
    """Two of the six views 8x noisier than the others (8 % against 1 %): one noise model over all views weighs the
    quiet views' rows as if they were as noisy as the mean (and the noisy views' as quiet), the per-view model
    weighs each view by its own measured spread, so the estimate's error falls."""
    n_true, (log_rho, grad, metric), rows = _highlight_case((0.01, 0.08, 0.01, 0.08, 0.01, 0.01))
    domain = np.ones((N, N), bool)
    inner = np.zeros((N, N), bool)
    inner[16:-16, 16:-16] = True
    errs = {}
    for per_view in (False, True):
        cfg = NormalDetailConfig(smoothness=1e-3, noise_per_view=per_view)
        est = estimate_normal_detail(log_rho, grad, metric, domain, np.ones((N, N)), SIDE_M / N, cfg, rows)
        errs[per_view] = float(np.median(_angle_deg(n_true, est.normal_map)[inner]))
    flat_err = float(np.median(_angle_deg(n_true, np.array([0, 0, 1.0]))[inner]))
    print(f"flat {flat_err:.3f}°, one noise model {errs[False]:.3f}°, per view {errs[True]:.3f}°")
    assert errs[True] < 0.85 * errs[False] < flat_err


def test_highlight_noise_balance_with_too_few_rows_for_a_bin_is_neutral():
    # fewer live highlight rows than the 8 quantile bins x 10 rows need: no noise model, weight 1 (it raised before)
    from nersemble_scan.normal_detail import _balance

    rng = np.random.default_rng(0)
    res_d, live_d = rng.normal(0.0, 0.1, 500), np.ones(500, bool)
    res_s, live_s = rng.normal(0.0, 0.2, 60), np.ones(60, bool)
    w = _balance(res_d, live_d, res_s, live_s, np.abs(rng.normal(1.0, 0.3, 60)))
    assert np.array_equal(w, np.ones(60))
    many = rng.normal(0.0, 0.2, 4000)
    w = _balance(res_d, live_d, many, np.ones(4000, bool), np.abs(rng.normal(1.0, 0.3, 4000)))
    assert np.all(w > 0) and abs(float(np.median(w)) - (0.1 / 0.2) ** 2) < 0.15  # sigma_d^2 / sigma_s^2


def test_lobe_of_a_view_that_does_not_see_the_texel_raises_no_floating_point_error():
    """A view behind the texel (n·ω_o = −0.6) and a sky cell whose half-vector cosine, with n·ω_o clamped to 1e-3 as
    the lobe did before, fell on GGX's pole 1 / √(1 − α²) in float32: the build's divide-by-zero and invalid-value
    warnings (the cell and α² found by a search over float32 values; α² = 0.3499⁴ + the footprint's widening). The
    view that does not see the texel gives 0 without computing it; the view that does equals the renderers' lobe."""
    import warnings

    from nersemble_scan.normal_detail import lobe_and_gradient
    from renderers.material import ggx_lobe

    rough = 0.3499
    n = np.array([[0.0, 0.0, 1.0]])
    dirs = np.array([[0.10575502415919147, 0.0, 0.9943922137995093], [0.5, 0.3, math.sqrt(1.0 - 0.34)]])
    behind = np.array([0.8, 0.0, -0.6])
    front = np.array([-0.3, 0.1, 0.9])
    front /= np.linalg.norm(front)
    wo = np.stack([behind, front])[:, None, :]  # (V, c, 3)
    extra = np.array([[1.7047280928824543e-05], [2e-3]])
    vis = np.array([[0.2, 0.1]])
    sky = np.array([1.5, 0.7])
    with warnings.catch_warnings():
        warnings.simplefilter("error", RuntimeWarning)
        s, g = lobe_and_gradient(vis, dirs, sky, n, wo, rough, extra)
    assert np.all(np.isfinite(s)) and np.all(np.isfinite(g))
    assert s[0, 0] == 0.0 and np.all(g[0, 0] == 0.0)
    cos_i = dirs @ n[0]
    hv = dirs + front
    cos_h = hv @ n[0] / np.linalg.norm(hv, axis=1)
    # the lobe with α² = roughness⁴ + extra in D (G1 with the roughness's own α²), as specular.lobe_signal
    a2 = rough**4 + extra[1, 0]
    d = a2 / (math.pi * (cos_h**2 * (a2 - 1.0) + 1.0) ** 2)
    d_r = (rough**4) / (math.pi * (cos_h**2 * (rough**4 - 1.0) + 1.0) ** 2)
    want = np.sum(sky * vis[0] * ggx_lobe(cos_i, front @ n[0], cos_h, rough) * cos_i * d / d_r)
    np.testing.assert_allclose(s[1, 0], want, rtol=1e-5)
    assert s[1, 0] > 0 and np.linalg.norm(g[1, 0]) > 0


def _four_view_highlight_residuals():
    """4 views of 4000 highlight rows, every view's residuals of std 0.5, the diffuse rows' 0.01 (weight ~4e-4)."""
    rng = np.random.default_rng(0)
    res_d, live_d = rng.normal(0.0, 0.01, 5000), np.ones(5000, bool)
    res_s = rng.normal(0.0, 0.5, (4, 4000))
    g_len = np.abs(rng.normal(1.0, 0.3, (4, 4000)))
    return res_d, live_d, res_s, g_len


def test_a_view_with_too_few_rows_for_its_own_noise_fit_is_weighed_by_the_pooled_fit():
    """Per view, a view with 50 or 3 live rows has no fit of its own: it takes the noise of all views' rows pooled
    (here the same 0.5 as every view's), not weight 1, which is in other units (~2700x too heavy here)."""
    from nersemble_scan.normal_detail import _balance

    res_d, live_d, res_s, g_len = _four_view_highlight_residuals()
    live = np.ones(res_s.shape, bool)
    live[0, 50:] = False
    live[1, 3:] = False
    pooled = _balance(res_d, live_d, res_s, live, g_len, per_view=False)
    w = _balance(res_d, live_d, res_s, live, g_len, per_view=True)
    for v in (0, 1):
        np.testing.assert_array_equal(w[v][live[v]], pooled[v][live[v]])
    want = (0.01 / 0.5) ** 2  # sigma_d^2 / sigma_s^2 of the generating noise
    for v in range(4):
        assert abs(float(np.median(w[v][live[v]])) / want - 1.0) < 0.3, v


def test_a_view_whose_residuals_are_all_zero_gets_finite_weights_without_a_warning():
    """Every bin's robust spread 0 (the view's residuals exactly 0): no noise model for that view (σ² = 0 gave
    infinite weights and a divide-by-zero warning); it takes the pooled fit's weights."""
    import warnings

    from nersemble_scan.normal_detail import _balance, _noise_fit

    res_d, live_d, res_s, g_len = _four_view_highlight_residuals()
    res_s[3] = 0.0
    live = np.ones(res_s.shape, bool)
    assert _noise_fit(res_s[3], live[3], g_len[3]) is None
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        w = _balance(res_d, live_d, res_s, live, g_len, per_view=True)
        pooled = _balance(res_d, live_d, res_s, live, g_len, per_view=False)
    assert np.all(np.isfinite(w))
    np.testing.assert_array_equal(w[3], pooled[3])
