"""The analysis prefilter (``BuildConfig.analysis_prefilter``) on the release path: views box-downsampled by
``analysis_view_factor`` with K scaled to match, the fine fusion (which casts the views' silhouettes again) equal
to the one without the prefilter, and ``assemble_maps`` refusing a texture that ``fuse_fine`` has not fused."""

from __future__ import annotations

from dataclasses import replace

import cv2
import numpy as np
import pytest

pytestmark = pytest.mark.mitsuba


def test_prefiltered_analysis_views_and_the_fine_fusion_it_leaves_alone(nersemble_skin96):
    from nersemble_scan import release as R
    from nersemble_scan.select import SelectionConfig, select_subjects

    root = nersemble_skin96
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
    fv_fine, plain_fine = R.fuse_fine(fv, geo, lms, cfg), R.fuse_fine(plain, geo, lms, cfg)
    fine, fine_plain = fv_fine.fine, plain_fine.fine
    assert fine is not None and fine.size_px == 64
    for name in ("texture", "weight_sum", "inlier_views", "covered", "geometry"):
        assert np.array_equal(getattr(fine, name), getattr(fine_plain, name)), name
    assert np.array_equal(fine.aux, fine_plain.aux, equal_nan=True)
    # the fine albedo takes its low band from the analysis albedo when the analysis fusion read prefiltered views
    # (release.fine_albedo, maps.combine_bands); without a prefilter it keeps its own
    assert fv_fine.analysis_prefiltered and not plain_fine.analysis_prefiltered
    frame = R.scan_frame(geo, lms, cap.cams)
    own = replace(cfg, fine_low_band=False)
    lf_plain = R.fit_light(plain_fine, geo, frame, cfg)
    assert np.array_equal(R.fine_albedo(plain_fine, geo, frame, lf_plain, lf_plain.albedo_m, cfg),
                          R.fine_albedo(plain_fine, geo, frame, lf_plain, lf_plain.albedo_m, own))  # fmt: skip
    lf = R.fit_light(fv_fine, geo, frame, cfg)
    s, sf = fv_fine.fused.surface, fine.surface

    def low_band(rho):  # the fine map area-averaged to the analysis size, at the analysis texels
        img = R.dilate_fill(sf.to_image(rho.astype(np.float32)), fine.covered)
        return cv2.resize(img, (s.size_px, s.size_px), interpolation=cv2.INTER_AREA)[s.rows, s.cols]

    cov = fv_fine.fused.covered[s.rows, s.cols]
    err = {}
    for name, c in (("analysis", cfg), ("own", own)):
        err[name] = np.abs(low_band(R.fine_albedo(fv_fine, geo, frame, lf, lf.albedo_m, c)) - lf.albedo_m)[cov].mean()
    print(f"fine albedo low band against the analysis albedo: {err}")
    assert err["analysis"] < 0.5 * err["own"], err
