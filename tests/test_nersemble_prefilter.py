"""The analysis prefilter (``BuildConfig.analysis_prefilter``) on the release path: views box-downsampled by
``analysis_view_factor`` with K scaled to match, the fine fusion (which casts the views' silhouettes again) equal
to the one without the prefilter, and ``assemble_maps`` refusing a texture that ``fuse_fine`` has not fused."""

from __future__ import annotations

from dataclasses import replace

import numpy as np
import pytest

pytestmark = pytest.mark.mitsuba


def test_prefiltered_analysis_views_and_the_fine_fusion_it_leaves_alone(tmp_path):
    from nersemble_scan import release as R
    from nersemble_scan.select import SelectionConfig, select_subjects
    from nersemble_scan.synth import SynthConfig, write_fixture

    root = tmp_path / "fx"
    write_fixture(root, SynthConfig(subjects=1, image_height_px=96, texture_size_px=64, mesh_resolution=48, spp=4,
                                    lightings=("sunrise",), material="skin"))  # fmt: skip
    cfg = R.BuildConfig(texture_size_px=64, analysis_size_px=32, landmark_detector=None, light_fit="none")
    sel = next(r for r in select_subjects(root, SelectionConfig(sequence="EXP-1-head"), None) if r.selected)
    cap = R.open_capture(root, sel, cfg.min_views)
    geo = R.load_geometry(root / "geometry", sel.pid, cfg.clean)
    lms = R.find_landmarks(geo, cap, sel.pid, None)
    # a 32² layout's texel spans about 2 of the 96 px views' pixels on the head (64²: 1)
    assert R.analysis_view_factor(geo.mesh, cap.cams, cap.images, 32) == 2
    assert R.analysis_view_factor(geo.mesh, cap.cams, cap.images, 64) == 1
    fv = R.fuse_views(cap, geo, lms, sel, cfg)
    plain = R.fuse_views(cap, geo, lms, sel, replace(cfg, analysis_prefilter=False))
    assert fv.source_views is not None and fv.views is not fv.source_views and plain.views is plain.source_views
    for a, src in zip(fv.views, fv.source_views, strict=True):
        h, w = src.image.shape[:2]
        assert a.serial == src.serial and a.image.shape == (h // 2, w // 2, 3)
        assert np.allclose(a.K, np.diag([0.5, 0.5, 1.0]) @ src.K, rtol=0, atol=1e-12)
        assert np.allclose(a.image[1, 1], src.image[2:4, 2:4].mean(axis=(0, 1)), atol=1e-6)
    # the analysis fusion read other views, so it differs; the fine one reads the views as captured either way
    assert not np.array_equal(fv.fused.texture, plain.fused.texture)
    with pytest.raises(ValueError, match="fuse_fine"):
        R.assemble_maps(fv, geo, None, None, None, cfg)  # the check comes before any stage reads its inputs
    fine, fine_plain = R.fuse_fine(fv, geo, lms, cfg).fine, R.fuse_fine(plain, geo, lms, cfg).fine
    assert fine is not None and fine.size_px == 64
    for name in ("texture", "weight_sum", "inlier_views", "covered", "geometry"):
        assert np.array_equal(getattr(fine, name), getattr(fine_plain, name)), name
    assert np.array_equal(fine.aux, fine_plain.aux, equal_nan=True)
