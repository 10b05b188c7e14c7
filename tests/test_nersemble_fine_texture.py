"""The large-texture path (issue 20, item 5): a texture above the analysis size is fused from the views at its own
size (streamed in chunks of texels), not upsampled from a smaller fusion; and the spectral score that tells the
two apart."""

from __future__ import annotations

import math
from dataclasses import replace

import cv2
import numpy as np
import pytest
from scipy.ndimage import convolve1d, gaussian_filter, uniform_filter1d

from nersemble_scan.fusion import FusionConfig, View, fuse, fuse_texture
from nersemble_scan.maps import combine_bands
from nersemble_scan.raycast import Raycaster
from nersemble_scan.truth import resolution
from renderers.camera import orbit_camera
from renderers.synth_scan import synth_head


def test_resolution_gain_is_the_transfer_function_of_a_known_blur():
    """A Gaussian blur of σ texels multiplies the spectrum by exp(−2π²σ²f²): the measured gain follows it, the
    cutoff (gain 0.5) is at √(ln 2 / 2π²) / σ, and noise added to the estimate leaves the gain where it was."""
    rng = np.random.default_rng(3)
    truth = 0.5 + 0.05 * rng.standard_normal((256, 256))
    mask = np.ones(truth.shape, bool)
    for sigma in (1.0, 2.0):
        blurred = gaussian_filter(truth, sigma, mode="wrap")
        r = resolution(blurred, truth, mask, 64)
        expected = np.exp(-2.0 * math.pi**2 * sigma**2 * r.centres**2)
        assert r.patches == 16
        assert np.allclose(r.gain[:6], expected[:6], atol=0.05)
        assert r.cutoff == pytest.approx(math.sqrt(math.log(2.0) / (2.0 * math.pi**2)) / sigma, rel=0.05)
        noisy = blurred + blurred.std() * rng.standard_normal(truth.shape)  # white noise as strong as the signal
        assert np.allclose(resolution(noisy, truth, mask, 64).gain[1:6], r.gain[1:6], atol=0.05)
    assert resolution(truth, truth, np.zeros(truth.shape, bool), 64).patches == 0


@pytest.mark.mitsuba
def test_streamed_fusion_equals_the_whole_fusion():
    """fuse_texture (chunks of texels, every view per chunk) gives what fuse (every texel per view) gives."""
    head = synth_head(3, texture_size_px=32, resolution=40)
    rng = np.random.default_rng(5)
    k = np.array([[64 / 0.36, 0, 32], [0, 64 / 0.36, 32], [0, 0, 1.0]])
    views = [View(f"v{i}", rng.uniform(0.1, 0.9, (64, 64, 3)).astype(np.float32), k,
                  orbit_camera((0, 0, 0), 1.0, pitch, yaw), aux=rng.uniform(0, 1, (64, 64)).astype(np.float32))
             for i, (pitch, yaw) in enumerate([(0.0, -20.0), (5.0, 0.0), (-10.0, 25.0)])]  # fmt: skip
    cfg, rc = FusionConfig(texture_size_px=64), Raycaster(head.vertices_m, head.faces)
    whole = fuse(head.vertices_m, head.faces, head.uvs, head.vertex_normals, views, cfg, rc)
    parts = fuse_texture(head.vertices_m, head.faces, head.uvs, head.vertex_normals, views, cfg, rc, chunk_texels=97)
    assert whole.covered.sum() > 300
    np.testing.assert_array_equal(parts.covered, whole.covered)
    np.testing.assert_allclose(parts.texture, whole.texture, rtol=1e-6, atol=1e-7)
    np.testing.assert_allclose(parts.weight_sum, whole.weight_sum, rtol=1e-6)
    np.testing.assert_array_equal(parts.inlier_views, whole.inlier_views)
    np.testing.assert_allclose(parts.aux, whole.aux, rtol=1e-6, equal_nan=True)


@pytest.mark.mitsuba
def test_a_texture_fused_at_its_size_holds_detail_an_upsampled_fusion_does_not():
    """Stripes of 3 texels at 128² (0.33 cycles per texel: beyond the Nyquist frequency of a 64² texture, within what
    the 256 px views resolve): fused at 128² they are there (gain ≥ 0.5), fused at 64² and upsampled they are not
    (gain ≤ 0.15). Rendered under a constant environment with Mitsuba, 8 of the rig's 16 views."""
    from nersemble_scan.synth import image_size, render_rig, rig

    size, period = 128, 3.0
    head = synth_head(2, texture_size_px=size, resolution=64)
    cols = np.arange(size)[None, :].repeat(size, 0)
    stripes = (0.45 + 0.15 * np.sin(2.0 * math.pi * cols / period)).astype(np.float32)
    head = replace(head, diffuse_albedo=np.repeat(stripes[..., None], 3, axis=2))
    w, h = image_size(256)
    cams = rig(h, 1.0, 0.5 * (head.vertices_m.min(0) + head.vertices_m.max(0)))[:8]
    images = render_rig(head, cams, w, h, None, None, 1.0, 16, 11)
    views = [View(s, img, k, w2c) for (s, k, w2c), img in zip(cams, images, strict=True)]
    rc = Raycaster(head.vertices_m, head.faces)
    fine = fuse_texture(head.vertices_m, head.faces, head.uvs, head.vertex_normals, views,
                        FusionConfig(texture_size_px=size), rc, chunk_texels=4096)  # fmt: skip
    coarse = fuse(head.vertices_m, head.faces, head.uvs, head.vertex_normals, views,
                  FusionConfig(texture_size_px=size // 2), rc)  # fmt: skip
    upsampled = cv2.resize(coarse.texture, (size, size), interpolation=cv2.INTER_CUBIC)
    mask = fine.covered & (cv2.resize(coarse.covered.astype(np.uint8), (size, size)) > 0)
    edges = np.array([0.0, 0.1, 0.2, 0.3, 0.37, 0.5])
    band = 3  # 0.30-0.37 cycles per texel: the stripes' 0.33
    r_fine = resolution(fine.texture, head.diffuse_albedo, mask, 16, edges)
    r_up = resolution(upsampled, head.diffuse_albedo, mask, 16, edges)
    assert r_fine.patches >= 4
    assert r_fine.gain[band] >= 0.5, r_fine.gain
    assert r_up.gain[band] <= 0.15, r_up.gain


def test_band_combination_takes_the_low_band_from_the_small_map_and_keeps_the_fine_detail():
    """maps.combine_bands on a synthetic albedo: a smooth field times stripes of 3 texels at 256² (0.33 cycles per
    texel, beyond the Nyquist frequency of the 64² map). The fine estimate carries a smooth error (a light error,
    σ 8 %) and white noise (3 %), the 64² one only noise of 1 %: the combination's ratio spread against the truth
    falls to what the fine map's high-band noise and the small map leave, and the stripes are kept (gain ≥ 0.9).
    Exact cases: the small map equal to the fine one's area average gives the fine map back; gain 0 gives the
    small map upsampled."""
    rng = np.random.default_rng(11)
    size, small = 256, 64
    yy, xx = np.mgrid[0:size, 0:size] / size
    base = 0.45 + 0.15 * np.sin(2.0 * math.pi * xx) * np.cos(math.pi * yy)
    truth = (base * (1.0 + 0.2 * np.sin(2.0 * math.pi * np.arange(size) / 3.0))[None, :]).astype(np.float32)
    smooth_err = gaussian_filter(rng.standard_normal((size, size)), 24.0, mode="wrap")
    smooth_err *= 0.08 / smooth_err.std()
    fine = truth * (1.0 + smooth_err + 0.03 * rng.standard_normal((size, size)))
    low = cv2.resize(truth, (small, small), interpolation=cv2.INTER_AREA)
    low = low * (1.0 + 0.01 * rng.standard_normal(low.shape))
    out = combine_bands(low.astype(np.float32), fine.astype(np.float32))

    def spread(img):
        ratio = img / truth
        return float(ratio.std() / ratio.mean())

    assert spread(fine) > 0.08
    assert spread(out) < 0.5 * spread(fine)
    assert spread(out) < 1.5 * math.hypot(0.03, 0.01)  # what is left: the fine map's high band, the small map's noise
    mask = np.ones((size, size), bool)
    edges = np.array([0.0, 0.1, 0.2, 0.3, 0.37, 0.5])
    assert resolution(fine, truth, mask, 64, edges).gain[3] >= 0.9  # the stripes, in the fine map
    assert resolution(out, truth, mask, 64, edges).gain[3] >= 0.9  # and kept by the combination
    upsampled = cv2.resize(low.astype(np.float32), (size, size), interpolation=cv2.INTER_CUBIC)
    assert resolution(upsampled, truth, mask, 64, edges).gain[3] <= 0.1  # not in the small map
    rgb = np.repeat(fine[..., None], 3, axis=2).astype(np.float32)
    own = cv2.resize(rgb, (small, small), interpolation=cv2.INTER_AREA)
    np.testing.assert_allclose(combine_bands(own, rgb), rgb, rtol=1e-5)
    np.testing.assert_allclose(combine_bands(low.astype(np.float32), fine.astype(np.float32), 0.0), upsampled,
                               rtol=1e-6)  # fmt: skip


def test_band_combination_stays_bounded_next_to_a_sharp_edge_against_a_dark_region():
    """A bright (0.5) to dark (0.01–0.1) step at 256², the fine map exact up to 3 % noise, the 64² map blurrier than
    the fine one's area average (its views box-averaged over 4 texels then sampled bilinearly, as the analysis
    fusion reads its prefiltered views): the combined map stays within the ratio bound of the fine one, so against
    the truth within about 2 x (a rim on the dark side) at every position of the edge against the small map's
    texels. Dividing the fine map by its own low band upsampled bicubically (the formulation before) reached
    ≈ 1000 x there: the bicubic undershoots to ≤ 0 next to the step. Far from the edge the result is the truth
    within the noise."""
    rng = np.random.default_rng(5)
    size, small = 256, 64
    tent = np.array([1.0, 2.0, 3.0, 4.0, 3.0, 2.0, 1.0]) / 16.0  # bilinear at 4-texel spacing
    for dark in (0.01, 0.05, 0.1):
        for edge in range(124, 132):
            truth = np.full((size, size), 0.5, np.float32)
            truth[:, edge:] = dark
            fine = np.maximum(truth * (1.0 + 0.03 * rng.standard_normal(truth.shape)), 0.0).astype(np.float32)
            seen = convolve1d(uniform_filter1d(truth, 4, axis=1), tent, axis=1)
            low = cv2.resize(seen.astype(np.float32), (small, small), interpolation=cv2.INTER_AREA)
            out = combine_bands(low, fine)
            assert (out / truth).max() <= 2.5, (dark, edge, (out / truth).max())
            assert (out / truth).min() >= 0.4, (dark, edge, (out / truth).min())
            far = np.abs(np.arange(size) - edge) > 16
            assert np.abs(out[:, far] / truth[:, far] - 1.0).mean() < 0.05, (dark, edge)
