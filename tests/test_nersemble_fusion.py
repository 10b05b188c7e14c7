"""Texture fusion (visibility, robust combination) and the global SH light + albedo fit."""

from __future__ import annotations

import math
from dataclasses import replace

import numpy as np
import pytest

from hdri.library import builtin_hdri_dir, load_map
from hdri.sphere import luminance, project_sh9, sh9_irradiance
from nersemble_scan.fusion import (
    FusionConfig,
    View,
    fuse,
    fuse_texture,
    sample_scaled,
    silhouette_distance_px,
    view_silhouettes,
    weighted_median,
)
from nersemble_scan.raycast import Raycaster
from nersemble_scan.shfit import fit_sh_albedo, normalise_light
from renderers.camera import orbit_camera
from renderers.synth_scan import synth_head

pytestmark = pytest.mark.mitsuba


@pytest.fixture(scope="module")
def head():
    return synth_head(3, texture_size_px=32, resolution=40)


def _view(serial, yaw, colour, size=64, pitch=0.0):
    k = np.array([[size / 0.36, 0, size / 2], [0, size / 0.36, size / 2], [0, 0, 1.0]])
    img = np.empty((size, size, 3), np.float32)
    img[:] = colour
    return View(serial, img, k, orbit_camera((0, 0, 0), 1.0, pitch, yaw))


def test_back_view_contributes_nothing_to_the_face(head):
    a, b = (0.6, 0.3, 0.2), (0.1, 0.9, 0.1)
    views = [_view("front", 0.0, a), _view("back", 180.0, b)]
    # min_cos = -1 disables the front-facing test: only the Mitsuba ray cast can reject the back view on the face
    cfg = FusionConfig(texture_size_px=64, min_cos=-1.0, silhouette_ramp_frac=1e-6, silhouette_margin_px=0.0)
    res = fuse(head.vertices_m, head.faces, head.uvs, head.vertex_normals, views, cfg)
    s = res.surface
    face = (s.normals[:, 2] > 0.5) & (s.points_m[:, 2] > 0.03)
    assert face.sum() > 200
    assert np.all(res.samples.weights[1, face] == 0.0)  # occluded by the head itself
    back = (s.normals[:, 2] < -0.5) & (s.points_m[:, 2] < -0.03)
    assert np.all(res.samples.weights[0, back] == 0.0) and np.mean(res.samples.weights[1, back] > 0) > 0.9
    tex = res.texture[s.rows, s.cols]
    seen = face & (res.samples.weights[0] > 0)
    assert np.allclose(tex[seen], a, atol=1e-5)
    assert np.allclose(tex[back & (res.samples.weights[1] > 0)], b, atol=1e-5)


def test_robust_combination_suppresses_a_disagreeing_view(head):
    a, c = np.array([0.5, 0.35, 0.25]), np.array([0.05, 0.05, 0.9])
    views = [_view("l", -12.0, a), _view("m", 0.0, a, pitch=5.0), _view("r", 12.0, c)]
    res = fuse(head.vertices_m, head.faces, head.uvs, head.vertex_normals, views, FusionConfig(texture_size_px=64))
    w = res.samples.weights
    all3 = np.all(w > 0, axis=0) & (w[2] < w[0] + w[1])  # seen by all three, the odd view outweighed
    assert all3.sum() > 100
    tex = res.texture[res.surface.rows, res.surface.cols][all3]
    assert np.allclose(tex, a, atol=1e-5)  # a weighted mean would be pulled toward c
    assert np.all(res.inlier_weights[2, all3] == 0.0)
    assert res.covered[res.surface.rows, res.surface.cols][all3].all()


def test_weighted_median_matches_a_direct_computation():
    rng = np.random.default_rng(1)
    v, w = rng.normal(size=(7, 50)), rng.uniform(0, 1, size=(7, 50))
    got = weighted_median(v, w)
    for j in range(50):
        order = np.argsort(v[:, j])
        cw = np.cumsum(w[order, j])
        assert got[j] == v[order, j][np.searchsorted(cw, 0.5 * cw[-1])]


def test_sh_fit_recovers_a_known_light():
    rng = np.random.default_rng(2)
    n = rng.normal(size=(4000, 3))
    n /= np.linalg.norm(n, axis=1, keepdims=True)
    n = n[n[:, 2] > -0.3]  # mostly the front, like a face seen by a frontal rig
    env = load_map(builtin_hdri_dir() / "sunset.exr")
    true = project_sh9(env) * 0.7
    albedo = np.array([0.45, 0.3, 0.2]) * (1.0 + 0.05 * rng.standard_normal((len(n), 1)))
    e = sh9_irradiance(true, n)
    assert e.min() > 0
    obs = albedo * e / math.pi
    views = np.stack([obs * (1 + 0.01 * rng.standard_normal(obs.shape)) for _ in range(3)])
    weights = np.ones((3, len(n)))
    fit = fit_sh_albedo(views.mean(0), n, np.ones(len(n)), views, weights, ridge=0.0)  # plain least squares
    want = normalise_light(true)
    assert np.abs(fit.sh9 - want).max() < 0.03 * np.abs(want).max()
    damped = fit_sh_albedo(views.mean(0), n, np.ones(len(n)), views, weights)  # default ridge: a small bias only
    assert np.abs(damped.sh9 - want).max() < 0.08 * np.abs(want).max()
    # the albedo is recovered up to the normalisation's per-channel scale
    ratio = fit.albedo / albedo
    assert np.all(ratio.std(0) / ratio.mean(0) < 0.02)
    assert fit.data_rel < 0.02 and fit.light_rel == pytest.approx(0.05, rel=0.3)  # 5 % albedo texture left over
    # frontal irradiance of the normalised light is neutral with luminance pi (white_level 1)
    assert np.allclose(sh9_irradiance(fit.sh9, np.array([0, 0, 1.0])), math.pi)


def test_mixed_silhouette_pixels_are_not_observations():
    """A furnace bound: under a constant environment of radiance L no surface of albedo ρ is brighter than ρ·L
    (every incoming radiance is ≤ L, interreflection included), and the backdrop (L) is brighter than any of it. So
    a fused texel above ρ·L holds backdrop: a pixel the silhouette crosses. With the default margin none does;
    without it (the weight ramp alone) a clear share of the texels does."""
    from scipy.ndimage import maximum_filter

    from nersemble_scan.synth import image_size, render_rig, rig

    scan = synth_head(5, texture_size_px=64, resolution=48)
    w, h = image_size(128)
    cams = rig(h, 1.0, 0.5 * (scan.vertices_m.min(0) + scan.vertices_m.max(0)))
    radiance = 1.5
    images = render_rig(scan, cams, w, h, None, None, radiance, 16, 7)
    views = [View(s, img, k, w2c) for (s, k, w2c), img in zip(cams, images, strict=True)]
    bound = maximum_filter(luminance(scan.diffuse_albedo), size=(3, 3)) * radiance  # the texture is filtered
    over = {}
    for margin in (0.0, FusionConfig().silhouette_margin_px):
        res = fuse(scan.vertices_m, scan.faces, scan.uvs, scan.vertex_normals, views,
                   FusionConfig(texture_size_px=64, silhouette_margin_px=margin))
        s, cov = res.surface, res.covered[res.surface.rows, res.surface.cols]
        ratio = luminance(res.texture[s.rows, s.cols])[cov] / bound[s.rows, s.cols][cov]
        over[margin] = (float(np.mean(ratio > 1.05)), int(cov.sum()))
    (share0, n0), (share, n) = over[0.0], over[FusionConfig().silhouette_margin_px]
    assert share0 > 0.02 and share == 0.0
    assert n > 0.6 * n0  # what is dropped is the rim, not the face


def _textured_views(seed, size=64):
    rng = np.random.default_rng(seed)
    k = np.array([[size / 0.36, 0, size / 2], [0, size / 0.36, size / 2], [0, 0, 1.0]])
    return [View(f"v{i}", rng.uniform(0.1, 0.9, (size, size, 3)).astype(np.float32), k,
                 orbit_camera((0, 0, 0), 1.0, pitch, yaw), aux=rng.uniform(0, 1, (size, size)).astype(np.float32))
            for i, (pitch, yaw) in enumerate([(0.0, -20.0), (5.0, 0.0), (-10.0, 25.0)])]  # fmt: skip


def test_silhouettes_are_cast_once_per_view_and_shared(head, monkeypatch):
    """fuse then fuse_texture of the same views ray cast each view's silhouette once (the fine fusion reuses the
    analysis fusion's maps), and the shared maps give the fine texture bit for bit what its own casts give. The
    maps are cast below the image size (40 of 64 px), where each sample reads the cast map at the image's scaled
    pixel coordinates in both fusions: the streamed fusion equals the whole one at the same size."""
    views = _textured_views(7)
    cfg = FusionConfig(texture_size_px=64, silhouette_max_height_px=40)
    rc = Raycaster(head.vertices_m, head.faces)
    calls = []
    depth = rc.depth

    def counted(k, w2c, width, height):
        calls.append((width, height))
        return depth(k, w2c, width, height)

    monkeypatch.setattr(rc, "depth", counted)
    coarse = fuse(head.vertices_m, head.faces, head.uvs, head.vertex_normals, views, replace(cfg, texture_size_px=32),
                  rc)  # fmt: skip
    shared = fuse_texture(head.vertices_m, head.faces, head.uvs, head.vertex_normals, views, cfg, rc,
                          chunk_texels=97, silhouettes=coarse.samples.silhouettes)  # fmt: skip
    assert calls == [(40, 40)] * len(views)  # one cast per view, at the cast size, for both fusions
    own = fuse_texture(head.vertices_m, head.faces, head.uvs, head.vertex_normals, views, cfg, rc, chunk_texels=97)
    assert len(calls) == 2 * len(views)  # without shared maps it casts its own
    assert shared.covered.sum() > 300
    for name in ("texture", "weight_sum", "inlier_views", "covered", "aux"):
        np.testing.assert_array_equal(getattr(shared, name), getattr(own, name))
    whole = fuse(head.vertices_m, head.faces, head.uvs, head.vertex_normals, views, cfg, rc,
                 silhouettes=coarse.samples.silhouettes)  # fmt: skip
    assert len(calls) == 2 * len(views)
    np.testing.assert_array_equal(shared.covered, whole.covered)
    np.testing.assert_allclose(shared.texture, whole.texture, rtol=1e-6, atol=1e-7)
    np.testing.assert_allclose(shared.weight_sum, whole.weight_sum, rtol=1e-6)
    np.testing.assert_array_equal(shared.inlier_views, whole.inlier_views)
    with pytest.raises(ValueError, match="silhouette map"):  # maps cast for another size are refused
        fuse_texture(head.vertices_m, head.faces, head.uvs, head.vertex_normals, views, replace(cfg,
                     silhouette_max_height_px=64), rc, silhouettes=coarse.samples.silhouettes)  # fmt: skip
    # maps cast for other views (order, pose, or a box-downsampled copy: another K and size) are refused
    sils = coarse.samples.silhouettes
    moved = [replace(views[0], world_to_camera=views[1].world_to_camera), *views[1:]]
    half = [replace(v, image=v.image[::2, ::2], K=np.diag([0.5, 0.5, 1.0]) @ v.K) for v in views]
    for others, maps in ((views, sils[::-1]), (moved, sils), (half, sils), (views[:2], sils[:1] * 2)):
        with pytest.raises(ValueError, match="cast for view"):
            fuse_texture(head.vertices_m, head.faces, head.uvs, head.vertex_normals, others, cfg, rc, silhouettes=maps)


def test_a_silhouette_map_cast_smaller_reads_the_full_size_distances(head):
    """The map ray cast at half the image's height, sampled at the image's pixel coordinates, gives the distances
    of the map cast at the image's size (in the image's pixels) to within the cast's pixel (2 image pixels) plus the
    bilinear footprint: what every fusion now samples instead of a copy resized to the image."""
    view = _textured_views(3, size=96)[1]
    rc = Raycaster(head.vertices_m, head.faces)
    # the outer contour only (inner occlusion contours are found by a depth jump between neighbouring pixels, which
    # depends on the pixel size)
    full = silhouette_distance_px(rc, view.K, view.world_to_camera, 96, 96, 96, depth_jump_m=1.0)
    half = silhouette_distance_px(rc, view.K, view.world_to_camera, 96, 96, 48, depth_jump_m=1.0)
    assert full.shape == (96, 96) and half.shape == (48, 48)
    assert view_silhouettes([view], rc, FusionConfig(silhouette_max_height_px=48))[0].distance_px.shape == (48, 48)
    ys, xs = np.nonzero(full > 6.0)  # well inside the silhouette (the edge itself moves with the cast's pixels)
    assert len(ys) > 500 and full.max() > 15.0
    got = sample_scaled(half, np.stack([xs + 0.5, ys + 0.5], axis=1), 96, 96)
    assert np.abs(got - full[ys, xs]).max() <= 2.0 + math.sqrt(2.0)
