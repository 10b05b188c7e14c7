"""Clipped highlights found in the encoded values, before the colour calibration (reader.read_frame_clipped,
fusion's ViewSamples.clipped, envfit.unsaturated_weights): docs/nersemble_scan.md "Clipped highlights"."""

from __future__ import annotations

import numpy as np
import pytest

from manifests.imageio import srgb_decode
from nersemble_scan import reader
from nersemble_scan.envfit import SATURATED, unsaturated_weights
from nersemble_scan.fusion import FusionConfig, View, fuse
from renderers.camera import orbit_camera, project_points
from renderers.synth_scan import synth_head

# a v2 (linear, 3-term Cheung = a 3x3 matrix) CCM whose red gain is below 1 and which mixes the channels
CCM = np.array([[0.85, 0.05, 0.02], [0.04, 0.92, 0.03], [0.01, 0.06, 0.90]])
BASE = (150, 110, 90)  # a skin-like code value, far from the top in every channel


def test_clipped_mask_counts_code_values_at_or_above_the_threshold():
    codes = np.array([[[249, 0, 0], [250, 0, 0], [0, 0, 255], [248, 249, 249]]], np.uint8)
    got = reader.clipped_mask(codes.astype(np.float32) / 255.0)
    assert got.tolist() == [[False, True, True, False]]
    assert reader.clipped_mask(codes.astype(np.float32) / 255.0, code=255).tolist() == [[False, False, True, False]]


@pytest.mark.mitsuba
def test_a_region_clipped_before_the_ccm_is_dropped_where_the_linear_threshold_keeps_it():
    head = synth_head(3, texture_size_px=32, resolution=40)
    size, cut = 64, 32  # columns < cut: red at 255 in the encoded image
    enc = np.empty((size, size, 3), np.uint8)
    enc[:] = BASE
    enc[:, :cut, 0] = 255
    cam = reader.Camera("c", np.eye(3), np.eye(4), reader.ColourCorrection(CCM, "linear"))
    linear = cam.to_linear(enc.astype(np.float32) / 255.0)
    clipped = reader.clipped_mask(enc.astype(np.float32) / 255.0)
    # the calibrated clipped red: 0.85 + mixing of the other channels, below the linear threshold in every channel
    assert np.all(linear[:, :cut].max(axis=2) < SATURATED)
    assert np.allclose(linear[0, 0], CCM @ srgb_decode(np.array(enc[0, 0], np.float64) / 255.0), atol=1e-5)
    k = np.array([[size / 0.36, 0, size / 2], [0, size / 0.36, size / 2], [0, 0, 1.0]])
    w2c = orbit_camera((0, 0, 0), 1.0, 0.0, 0.0)
    cfg = FusionConfig(texture_size_px=64)
    args = (head.vertices_m, head.faces, head.uvs, head.vertex_normals)
    res = fuse(*args, [View("c", linear, k, w2c, clipped=clipped)], cfg)
    with_mask = res.samples
    without = fuse(*args, [View("c", linear, k, w2c)], cfg).samples
    assert not without.clipped.any()
    assert np.array_equal(with_mask.weights, without.weights)  # the flag leaves the fusion's weights alone
    seen = with_mask.weights[0] > 0
    # independent: the left tap of a bilinear sample at x is column floor(x - 0.5), so a sample touches a column
    # < cut iff x < cut + 0.5 (its tap there has a non-zero weight); away from the boundary by 0.1 px
    x = project_points(k, w2c, res.surface.points_m)[0][:, 0]
    left, right = seen & (x < cut + 0.4), seen & (x > cut + 0.6)
    assert left.sum() > 100 and right.sum() > 100
    assert with_mask.clipped[0, left].all() and not with_mask.clipped[0, right].any()
    old = unsaturated_weights(without.values, without.weights)
    new = unsaturated_weights(with_mask.values, with_mask.weights, clipped=with_mask.clipped)
    assert np.all(old[0, left] > 0)  # the corrected values alone keep the cut highlight
    assert np.all(new[0, left] == 0)  # the encoded mask drops it
    assert np.array_equal(new[0, right], without.weights[0, right])  # an unclipped region is untouched
    assert np.array_equal(new[0, right], old[0, right])


def test_the_linear_threshold_still_applies_with_the_encoded_mask():
    values = np.array([[[0.5, 0.5, 0.5], [0.98, 0.2, 0.2], [0.5, 0.5, 0.5]]], np.float32)
    weights = np.ones((1, 3), np.float32)
    clipped = np.array([[False, False, True]])
    got = unsaturated_weights(values, weights, clipped=clipped)
    assert got.tolist() == [[1.0, 0.0, 0.0]]
    assert unsaturated_weights(values, weights, np.array([0, 2]), clipped=clipped).tolist() == [[1.0, 0.0]]


def test_h264_rings_a_plateau_cut_at_255_below_255_but_not_below_the_threshold(tmp_path):
    """Why ``CLIPPED_CODE`` is below 255: H.264 (yuv420p, chroma at half resolution) brings a highlight cut at 255 back
    a few codes lower, while a pixel that was not cut rarely decodes that high (docs "Clipped highlights")."""
    from nersemble_scan.synth import write_mp4

    h, w = 96, 64
    yy, xx = np.mgrid[:h, :w]
    base = np.stack([150 + 20 * np.sin(xx / 7.0), 110 + 15 * np.cos(yy / 5.0), 90 + 10 * np.sin((xx + yy) / 9.0)], -1)
    lobe = 300.0 * np.exp(-((xx - 32) ** 2 + (yy - 48) ** 2) / (2 * 9.0**2))
    img = np.clip(base + lobe[..., None] * np.array([1.0, 0.8, 0.7]), 0, 255).round().astype(np.uint8)
    cut = img.max(axis=2) == 255
    assert cut.sum() > 200
    write_mp4(tmp_path / "cam_x.mp4", [img], crf=8)  # the synthetic fixture's quality
    dec = reader.decode_video_frame(tmp_path / "cam_x.mp4", 0).astype(np.float32) / 255.0
    at_top = reader.clipped_mask(dec, code=255)
    got = reader.clipped_mask(dec)
    assert np.mean(cut & ~at_top) / np.mean(cut) > 0.15  # 255 alone misses a good part of the cut highlight
    assert np.mean(cut & ~got) / np.mean(cut) < 0.15  # the threshold finds most of it
    assert (got & ~cut).sum() < 0.05 * cut.sum()  # and flags few pixels that were not cut,
    assert np.all(img.max(axis=2)[got & ~cut] >= 240)  # those within 15 codes of the top


@pytest.mark.mitsuba
def test_the_fixture_has_samples_clipped_before_the_ccm_that_the_linear_threshold_keeps(nersemble_skin96):
    from scan_stages import light_fit_inputs

    from nersemble_scan import release as R

    root = nersemble_skin96
    fv = light_fit_inputs(root, R.BuildConfig(texture_size_px=64, analysis_size_px=32, landmark_detector=None,
                                              light_fit="none"))[0]
    src_seq = reader.open_sequence(root, 1, "EXP-1-head")
    for a, src in zip(fv.views, fv.source_views, strict=True):  # the prefiltered (2x) views' masks: any of a block
        encoded = reader.decode_video_frame(reader.frame_path(src_seq, 0, src.serial), 0)
        assert np.array_equal(src.clipped, encoded.max(axis=2) >= reader.CLIPPED_CODE)
        blocks = R.box_downsample(src.clipped.astype(np.float32), 2) > 0
        assert a.clipped.shape == a.image.shape[:2] and np.array_equal(a.clipped, blocks)
    s = fv.fused.samples
    old = unsaturated_weights(s.values, s.weights)
    new = unsaturated_weights(s.values, s.weights, clipped=s.clipped)
    only = (old > 0) & (new == 0)
    assert only.sum() > 0  # the real case: cut highlights the corrected values put below 0.97
    assert np.all(s.values[only].max(axis=-1) < SATURATED) and np.all(s.clipped[only])
    assert np.array_equal(new[~s.clipped], old[~s.clipped])
