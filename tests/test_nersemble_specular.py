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


def test_the_sun_ray_tested_once_gives_the_stages_what_they_cast_themselves(nersemble_skin96):
    """The light fit's ``sun_transfer`` (one ray test of the sun per analysis texel) is what the specular fit, the
    normal detail's diffuse and highlight rows and the fine albedo each cast for themselves before: with it and with
    it left out (each stage ray-tests again) their outputs are identical; ``highlight_setup`` takes the views'
    centres, focal lengths, curvature and weights from the specular stage, and with the footprint off the highlight
    rows are the lobe without footprint widening."""
    from dataclasses import replace

    from scan_stages import light_fit_inputs

    from nersemble_scan import release as R
    from nersemble_scan.envfit import transfer

    root = nersemble_skin96
    cfg = R.BuildConfig(texture_size_px=96, analysis_size_px=64, landmark_detector=None, normals="estimate",
                        specular_config=replace(R.SpecularConfig(), max_fit_texels=300, refine_texels=200))
    fv, geo, lms, frame = light_fit_inputs(root, cfg)
    lf = R.fit_light(fv, geo, frame, cfg)
    s = fv.fused.surface
    assert lf.efit.sun_direction is not None and lf.sun_transfer is not None
    sun_w = np.asarray(lf.efit.sun_direction) @ frame.world_to_scan[:3, :3]
    direct = transfer(geo.rc, s.points_m, s.normals, sun_w[None], np.ones(1), lf.env_cfg.normal_offset_m)[:, 0]
    assert np.array_equal(lf.sun_transfer, direct) and (direct > 0).mean() > 0.2
    lf_none = replace(lf, sun_transfer=None)
    spec, spec_none = R.estimate_specular(fv, geo, frame, lf, cfg), R.estimate_specular(fv, geo, frame, lf_none, cfg)
    assert np.array_equal(spec.fit.k_s, spec_none.fit.k_s) and spec.fit.roughness == spec_none.fit.roughness
    # with the shared transfer, the normal detail and the fine albedo cast no sun ray of their own (one direction)
    sun_casts = []

    def counting(rc, points, normals, dirs, omega, offset):
        if len(dirs) == 1:
            sun_casts.append(len(points))
        return transfer(rc, points, normals, dirs, omega, offset)

    R.transfer = counting
    try:
        ni = R.normal_inputs(fv, geo, frame, lf.efit, lf.env_cfg, spec, cfg, lf.sun_transfer)
        assert sun_casts == []
        R.normal_inputs(fv, geo, frame, lf.efit, lf.env_cfg, spec, cfg)
        assert sum(sun_casts) > 0  # without it, the stage casts the sun itself
    finally:
        R.transfer = transfer
    ni_none = R.normal_inputs(fv, geo, frame, lf.efit, lf.env_cfg, spec, cfg)
    for a, b in zip(ni.to_arrays().values(), ni_none.to_arrays().values(), strict=True):
        assert np.array_equal(a, b)
    assert float(np.abs(ni.specular.weight).sum()) > 0
    # the highlight rows' lobe: the fit's roughness x NormalDetailConfig.highlight_roughness_scale
    scale = cfg.normal_config.highlight_roughness_scale
    assert scale > 1.0
    unscaled = replace(cfg, normal_config=replace(cfg.normal_config, highlight_roughness_scale=1.0))
    wider = replace(spec, fit=replace(spec.fit, roughness=min(1.0, spec.fit.roughness * scale)))
    ni_wider = R.normal_inputs(fv, geo, frame, lf.efit, lf.env_cfg, wider, unscaled, lf.sun_transfer)
    ni_unscaled = R.normal_inputs(fv, geo, frame, lf.efit, lf.env_cfg, spec, unscaled, lf.sun_transfer)
    assert np.array_equal(ni_wider.specular.grad, ni.specular.grad)
    assert not np.allclose(ni_unscaled.specular.grad, ni.specular.grad)
    fv = R.fuse_fine(fv, geo, lms, cfg)
    assert fv.fine is not None and fv.source_views is None
    sun_casts.clear()
    R.transfer = counting
    try:
        albedo = R.fine_albedo(fv, geo, frame, lf, lf.albedo_m, cfg)
        assert sum(sun_casts) == len(fv.fine.surface.rows)  # the fine texels' own, none at the analysis texels
    finally:
        R.transfer = transfer
    assert np.array_equal(albedo, R.fine_albedo(fv, geo, frame, lf_none, lf.albedo_m, cfg))
    # the highlight rows' footprint follows the specular stage's: none when it had none
    hl = R.highlight_setup(spec, lf.env_cfg, frame.world_to_scan[:3, :3])
    assert hl["focal"] is not None and np.array_equal(hl["weights"], spec.weights)
    no_fp = replace(cfg, specular_config=replace(cfg.specular_config, footprint=False))
    spec_nf = R.estimate_specular(fv, geo, frame, lf, no_fp)
    assert spec_nf.focal_px is None and spec_nf.curvature is None
    ni_nf = R.normal_inputs(fv, geo, frame, lf.efit, lf.env_cfg, replace(spec_nf, fit=spec.fit), no_fp,
                            lf.sun_transfer)
    assert not np.array_equal(ni_nf.specular.grad, ni.specular.grad)


def test_roughness_between_grid_points_is_the_vertex_of_the_search_parabola():
    from nersemble_scan.specular import SpecularConfig, search_vertex

    grid = SpecularConfig().roughness_grid
    assert abs(search_vertex({r: (r - 0.37) ** 2 + 0.03 for r in grid}) - 0.37) < 1e-9
    assert search_vertex({r: (r - 0.1) ** 2 for r in grid}) == min(grid)  # minimum at the grid's edge: kept
    flat = {r: 3.0 for r in grid} | {0.3: 2.0, 0.35: 1.0, 0.4: 1.0}  # a tie: the vertex lies midway
    assert abs(search_vertex(flat) - 0.375) < 1e-9


def test_a_region_with_much_precision_does_not_pull_the_skin_map():
    """The head beyond the face (its sides and top) can hold most of the precision with estimates far from the
    skin's: per region, the skin's map keeps the skin's level; one regional value across both does not."""
    from dataclasses import replace

    from nersemble_scan.specular import SpecularConfig, regularised_map

    n = 64
    rows, cols = np.mgrid[0:n, 0:n]
    rows, cols = rows.ravel(), cols.ravel()
    skin = cols < n // 2
    rng = np.random.default_rng(3)
    k_hat = np.where(skin, 0.06, 0.02) + 0.01 * rng.standard_normal(len(rows))
    prec = np.where(skin, 1.0, 10.0) * 1e6 * rng.uniform(0.5, 1.5, len(rows))
    cfg = SpecularConfig()
    k_reg, conf, k_med = regularised_map(k_hat, prec, skin, rows, cols, n, cfg)
    k_one, _, _ = regularised_map(k_hat, prec, skin, rows, cols, n, replace(cfg, by_region=False))
    assert abs(float(np.median(k_reg[skin])) / 0.06 - 1) < 0.05
    assert abs(float(np.median(k_reg[~skin])) / 0.02 - 1) < 0.1
    assert float(np.median(k_one[skin])) < 0.8 * 0.06
    assert abs(k_med / 0.06 - 1) < 0.1 and 0 < conf.min() <= conf.max() <= 1


def test_refined_light_keeps_the_diffuse_fits_irradiance_at_its_texels():
    """``refine_scale="texels"``: the light refined on the views' deviations is scaled so that the texels it is
    refined on receive, summed, the diffuse fit's irradiance (what the diffuse data fix, and what the albedo's
    scale, which k_s shares, comes from), checked by ray-testing the refined light's cells and sun independently;
    the old rule ``"front"`` keeps the frontal irradiance instead, and the two differ when the refinement moves light
    between directions."""
    from dataclasses import replace

    import trimesh

    from hdri.sphere import pixel_solid_angles
    from nersemble_scan.envfit import EnvFit, light_grid, transfer
    from nersemble_scan.raycast import Raycaster
    from nersemble_scan.specular import SpecularConfig, lobe_kernel, refine_light, sky_and_sun

    s = trimesh.creation.icosphere(subdivisions=3, radius=0.1)
    v, f = np.asarray(s.vertices, np.float64), np.asarray(s.faces, np.int64)
    rc = Raycaster(v, f)
    pts = v[v[:, 2] > 0.05]
    nrm = pts / np.linalg.norm(pts, axis=1, keepdims=True)
    cams = np.array([[x, y, 1.0] for x in (-0.6, 0.0, 0.6) for y in (-0.4, 0.0, 0.4)])
    h = 8
    dirs, omega = light_grid(h)
    sun_d = np.array([0.5, 0.5, 0.7071])
    sun_d /= np.linalg.norm(sun_d)
    sun_rgb = np.array([2.0, 1.8, 1.5])
    true_sky = np.full((len(omega), 3), 0.2) + 1.5 * (dirs[:, 0] < -0.5)[:, None]  # a bright side the fit misses
    diffuse_sky = np.full((len(omega), 3), 0.35)

    def efit_of(sky):
        cells = sky.reshape(h, 2 * h, 3).copy()
        from hdri.sphere import direction_to_uv

        uu, vv = direction_to_uv(sun_d)
        j, i = min(int(vv * h), h - 1), min(int(uu * 2 * h), 2 * h - 1)
        cells[j, i] += sun_rgb / pixel_solid_angles(h, 2 * h)[j]
        return EnvFit(light=cells.astype(np.float32), albedo=np.zeros((len(pts), 3)), irradiance=np.zeros((len(pts), 3)),
                      data_rel=0.0, light_rel=0.0, iterations=1, prior="test", sun_direction=sun_d, sun_rgb=sun_rgb)

    rng = np.random.default_rng(3)
    k_true = rng.uniform(0.03, 0.08, len(pts))
    kern = lobe_kernel(rc, pts, nrm, cams, dirs, omega, sun_d, 0.35, SpecularConfig())
    values = 0.3 + k_true[None, :, None] * np.einsum("vmj,jc->vmc", kern, np.vstack([true_sky, sun_rgb[None]]))
    weights = np.ones(values.shape[:2])
    given = efit_of(diffuse_sky)
    t_cells = transfer(rc, pts, nrm, dirs, omega).astype(np.float64)
    t_sun = transfer(rc, pts, nrm, sun_d[None], np.ones(1))[:, 0].astype(np.float64)

    def irradiance_sum(efit):
        sky, _, sun = sky_and_sun(efit, h)
        return (t_cells @ sky).sum(0) + t_sun.sum() * np.asarray(sun)

    def frontal(efit):
        sky, _, sun = sky_and_sun(efit, h)
        return (np.maximum(dirs[:, 2], 0) * omega) @ sky + max(float(sun_d[2]), 0.0) * np.asarray(sun)

    out = {}
    for mode in ("texels", "front"):
        cfg = replace(SpecularConfig(), refine_scale=mode, refine_iterations=3)
        out[mode] = refine_light(rc, pts, nrm, cams, values, weights, given, np.eye(3), h, 0.35, cfg)
    assert np.allclose(irradiance_sum(out["texels"]), irradiance_sum(given), rtol=1e-5)
    assert np.allclose(frontal(out["front"]), frontal(given), rtol=1e-5)
    # the refinement moved light toward the bright side, so the two constraints give different scales
    assert not np.allclose(irradiance_sum(out["front"]), irradiance_sum(given), rtol=1e-2)


def _shaded_sphere(k_true: float, noise: float) -> dict:
    """The sphere of the shaded-side test: sun from the side, fifteen frontal views, the diffuse data the given
    light's and the views' lobe (``k_true``) the true sky's, relative noise ``noise``."""
    import trimesh

    from hdri.sphere import direction_to_uv, pixel_solid_angles
    from nersemble_scan.envfit import EnvFit, light_grid, transfer
    from nersemble_scan.raycast import Raycaster
    from nersemble_scan.specular import SpecularConfig, lobe_kernel

    s = trimesh.creation.icosphere(subdivisions=4, radius=0.1)
    v, f = np.asarray(s.vertices, np.float64), np.asarray(s.faces, np.int64)
    rc = Raycaster(v, f)
    pts = v[v[:, 2] > 0.02]
    nrm = pts / np.linalg.norm(pts, axis=1, keepdims=True)
    cams = np.array([[x, y, 1.0] for x in (-0.8, -0.4, 0.0, 0.4, 0.8) for y in (-0.4, 0.0, 0.4)])
    h = 8
    dirs, omega = light_grid(h)
    sun_d = np.array([0.85, 0.3, 0.35]) / np.linalg.norm([0.85, 0.3, 0.35])
    sun_rgb = np.array([6.0, 5.4, 4.4])
    shade = transfer(rc, pts, nrm, sun_d[None], np.ones(1))[:, 0] == 0
    # the cells the shaded texels' mirror directions hit (twice as often as the sunlit texels')
    wo = cams[None] - pts[:, None]
    wo /= np.linalg.norm(wo, axis=2, keepdims=True)
    mirror = 2 * (wo * nrm[:, None]).sum(2, keepdims=True) * nrm[:, None] - wo
    hits = [np.bincount(np.argmax(mirror[sel].reshape(-1, 3) @ dirs.T, axis=1), minlength=len(dirs)) / sel.sum()
            for sel in (shade, ~shade)]
    patch = (hits[0] > 2 * hits[1]) & (hits[0] > 0)
    true_sky = np.full((len(omega), 3), 0.25) * np.array([0.8, 0.9, 1.0]) + 0.15 * np.maximum(dirs[:, 1], 0)[:, None]
    given_sky = true_sky + 0.5 * patch[:, None]
    cells = given_sky.reshape(h, 2 * h, 3).copy()
    uu, vv = direction_to_uv(sun_d)
    j, i = min(int(vv * h), h - 1), min(int(uu * 2 * h), 2 * h - 1)
    cells[j, i] += sun_rgb / pixel_solid_angles(h, 2 * h)[j]
    given = EnvFit(light=cells.astype(np.float32), albedo=np.zeros((len(pts), 3)), irradiance=np.zeros((len(pts), 3)),
                   data_rel=0.0, light_rel=0.0, iterations=1, prior="test", sun_direction=sun_d, sun_rgb=sun_rgb)
    rng = np.random.default_rng(3)
    kern = lobe_kernel(rc, pts, nrm, cams, dirs, omega, sun_d, 0.35, SpecularConfig())
    t_sun = transfer(rc, pts, nrm, sun_d[None], np.ones(1))[:, 0]
    e_given = transfer(rc, pts, nrm, dirs, omega) @ given_sky + t_sun[:, None] * sun_rgb[None]
    values = 0.5 * e_given / math.pi + k_true * np.einsum("vmj,jc->vmc", kern, np.vstack([true_sky, sun_rgb[None]]))
    values *= 1 + noise * rng.standard_normal(values.shape)
    size = 64
    uv = np.array([direction_to_uv(n) for n in nrm])
    cols, rows = (np.minimum((uv[:, k] * size).astype(int), size - 1) for k in (0, 1))
    return dict(rc=rc, pts=pts, nrm=nrm, cams=cams, h=h, kern=kern, shade=shade, true_sky=true_sky,
                given_sky=given_sky, sun_rgb=sun_rgb, given=given, values=values, rows=rows, cols=cols, size=size)


def test_refinement_takes_the_sky_out_where_only_the_shaded_side_reflects():
    """Issue 20's k_s level: a diffuse fit puts the shaded side's unmodelled light (the head's bounce light) into the
    sky it faces, so the lobe computed with it is too bright where only that side reflects. Sphere, sun from the
    side, fifteen frontal views; the diffuse data are the given light's (it explains them), the views' lobe is the true
    sky's. The default refinement (texels across the surface, one k_s level in its light step, relative weights,
    each texel's diffuse irradiance held) brings the shaded side's predicted lobe toward the truth's and its k̂ up;
    refined on the strongest highlights alone (the sun side; ``refine_spread_texels=0`` and the light step of
    before) the sky it reflects stays the given one."""
    from dataclasses import replace

    from nersemble_scan.specular import SpecularConfig, fit_specular, sky_and_sun

    k_true = 0.06
    c = _shaded_sphere(k_true, 0.005)
    rc, pts, nrm, cams, h, kern, shade = (c[k] for k in ("rc", "pts", "nrm", "cams", "h", "kern", "shade"))
    true_sky, given_sky, sun_rgb, given, values = (c[k] for k in ("true_sky", "given_sky", "sun_rgb", "given", "values"))
    rows, cols, size = c["rows"], c["cols"], c["size"]

    def lobe_dev(light):  # per shaded texel, the std over the views of the predicted lobe (luminance-free mean)
        sig = np.einsum("vmj,jc->vmc", kern[:, shade], light).mean(2)
        return np.sqrt(((sig - sig.mean(0)) ** 2).mean(0))

    truth = lobe_dev(np.vstack([true_sky, sun_rgb[None]]))
    out = {}
    old = dict(refine_spread_texels=0, refine_hold=0.0, refine_k="texel", refine_relative=False)
    for name, kw in (("default", {}), ("strongest only", old)):
        cfg = replace(SpecularConfig(), refine_texels=len(pts) // 20, roughness_grid=(0.3, 0.35, 0.4), **kw)
        fit = fit_specular(rc, pts, nrm, cams, values, np.ones(values.shape[:2]), given, np.eye(3), h,
                           np.ones(len(pts), bool), rows, cols, size, cfg)
        sky, _, sun = sky_and_sun(fit.light, h)
        out[name] = (float(np.median(lobe_dev(np.vstack([sky, np.asarray(sun)[None]])) / truth)),
                     float(np.median(fit.k_s[shade]) / k_true))
    given_ratio = float(np.median(lobe_dev(np.vstack([given_sky, sun_rgb[None]])) / truth))
    print(f"shaded side's lobe / truth's: given {given_ratio:.2f}, {out}")
    assert given_ratio > 2.5  # the case: the given sky's lobe is far too bright there
    assert out["strongest only"][0] > 0.9 * given_ratio  # the sun side's texels do not see it
    assert out["default"][0] < 0.6 * given_ratio  # the default refinement takes much of it out ...
    assert out["default"][1] > out["strongest only"][1] + 0.08  # ... and the shaded side's k_s level rises


def test_refinement_keeps_the_light_where_the_views_show_no_lobe():
    """A matte (or cross-polarised) subject: the views show no view-dependent signal, so more than half of the
    texels' k̂ clip at 0; the default light step (one k_s level) must not be singular (it was: the median k_s 0 made
    its normal equations, ridge and hold all 0) and, with nothing to refine on, gives the light back as given; the
    k_s map is then the prior's floor."""
    from dataclasses import replace

    from nersemble_scan.specular import SpecularConfig, fit_specular

    c = _shaded_sphere(0.0, 0.0)
    cfg = replace(SpecularConfig(), refine_texels=len(c["pts"]) // 20, roughness_grid=(0.3, 0.35, 0.4))
    fit = fit_specular(c["rc"], c["pts"], c["nrm"], c["cams"], c["values"], np.ones(c["values"].shape[:2]),
                       c["given"], np.eye(3), c["h"], np.ones(len(c["pts"]), bool), c["rows"], c["cols"], c["size"], cfg)
    assert np.array_equal(fit.light.light, c["given"].light)
    assert np.array_equal(np.asarray(fit.light.sun_rgb), np.asarray(c["given"].sun_rgb))
    assert float(np.median(fit.k_s)) < 1e-3


def test_refinement_keeps_the_light_where_the_views_show_only_noise():
    """A matte subject with 0.5 % relative noise: the k_s level of the first light step is the noise's (either sign,
    well within 5 standard errors of 0), so the light comes back bit for bit for every draw (draw 2 once moved it by
    163 % L1, the sun [6, 5.4, 4.4] -> [0.61, 0.26, 0.48]: a light fitted to the noise)."""
    from dataclasses import replace

    from nersemble_scan.specular import SpecularConfig, fit_specular

    c = _shaded_sphere(0.0, 0.0)
    cfg = replace(SpecularConfig(), refine_texels=len(c["pts"]) // 20, roughness_grid=(0.35,))
    for seed in (0, 1, 2, 3):
        vals = c["values"] * (1 + 0.005 * np.random.default_rng(seed).standard_normal(c["values"].shape))
        fit = fit_specular(c["rc"], c["pts"], c["nrm"], c["cams"], vals, np.ones(vals.shape[:2]), c["given"],
                           np.eye(3), c["h"], np.ones(len(c["pts"]), bool), c["rows"], c["cols"], c["size"], cfg)
        assert np.array_equal(fit.light.light, c["given"].light), seed
        assert np.array_equal(np.asarray(fit.light.sun_rgb), np.asarray(c["given"].sun_rgb)), seed


def test_release_record_tells_the_pooled_k_s_level_from_the_median():
    """``refine_level`` is recorded by ``asdict`` (the release's config record), and only "pooled" is accepted."""
    from dataclasses import asdict, replace

    import pytest

    from nersemble_scan.specular import SpecularConfig

    assert asdict(SpecularConfig())["refine_level"] == "pooled"
    with pytest.raises(ValueError, match="refine_level"):
        replace(SpecularConfig(), refine_level="median")


def test_refinement_is_robust_to_a_few_texels_that_disagree():
    """Issue 20's robust20: the light step weights each texel's rows by its Tukey biweight (its residual norm under
    the current light and k_s level, in MADs of all the texels'). One texel of the strongest lobe darkened x0.1 in
    all views (its relative rows weigh 100x, and it votes for a tenth of the lobe) takes the pooled level's refined
    sun from [6.15, 5.58, 4.57] to [1.70, 1.56, 1.31] (given [6, 5.4, 4.4]); with the weights the refined light stays within 1 % (sun) and 3 % (sky, L1) of the clean
    refinement's with one or ten such texels, or thirty texels each with one view 3x brighter (a glint the model
    lacks); the same corruptions with the weights off (``refine_robust_c=0``) move the sun by half."""
    from dataclasses import replace

    from nersemble_scan.specular import SpecularConfig, refine_light, sky_and_sun

    c = _shaded_sphere(0.06, 0.005)
    lobe = np.einsum("vmj,jc->vmc", c["kern"], np.vstack([c["true_sky"], c["sun_rgb"][None]])).mean(2).std(0)
    top = np.argsort(-lobe)  # the texels whose lobe changes most between views

    def refined(values, **kw):
        e = refine_light(c["rc"], c["pts"], c["nrm"], c["cams"], values, np.ones(values.shape[:2]), c["given"],
                         np.eye(3), c["h"], 0.35, replace(SpecularConfig(), **kw))
        sky, _, sun = sky_and_sun(e, c["h"])
        return sky, np.asarray(sun)

    dark1, dark10, glint = (c["values"].copy() for _ in range(3))
    dark1[:, top[:1]] *= 0.1
    dark10[:, top[:10]] *= 0.1
    glint[np.arange(30) % glint.shape[0], top[:30]] *= 3.0
    sky0, sun0 = refined(c["values"])
    assert np.abs(sun0 - np.asarray(c["sun_rgb"])).max() < 0.2 * sun0.max()  # the clean refinement: the sun kept
    for name, vals in (("one dark", dark1), ("ten dark", dark10), ("glints", glint)):
        sky, sun = refined(vals)
        assert np.abs(sun - sun0).max() < 0.01 * sun0.max(), name
        assert np.abs(sky - sky0).sum() < 0.03 * np.abs(sky0).sum(), name
    _, sun_off0 = refined(c["values"], refine_robust_c=0.0)
    for vals in (dark1, dark10):
        assert np.abs(refined(vals, refine_robust_c=0.0)[1] - sun_off0).max() > 0.5 * sun_off0.max()
