"""The release's stages up to the light fit on a fixture's first selected subject (tests of the scan half)."""

from __future__ import annotations

from pathlib import Path


def light_fit_inputs(root: Path, cfg):
    """``(fv, geo, lms, frame)``: the fused views, geometry, landmarks and scan frame that ``release.fit_light`` takes, for the
    fixture at ``root`` (sequence EXP-1-head, no landmark detector) under ``cfg`` (a ``release.BuildConfig``)."""
    from nersemble_scan import release as R
    from nersemble_scan.select import SelectionConfig, select_subjects

    sel = next(r for r in select_subjects(root, SelectionConfig(sequence="EXP-1-head"), None) if r.selected)
    cap = R.open_capture(root, sel, cfg.min_views)
    geo = R.load_geometry(root / "geometry", sel.pid, cfg.clean)
    lms = R.find_landmarks(geo, cap, sel.pid, None)
    frame = R.scan_frame(geo, lms, cap.cams)
    return R.fuse_views(cap, geo, lms, sel, cfg), geo, lms, frame
