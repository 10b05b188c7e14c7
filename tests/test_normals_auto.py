"""``--normals auto`` (issue 20, item 3; docs/nersemble_scan.md "Normal detail", "Default"): the normal stage runs
where the views resolve its band (the inlier views' pixel footprint on the skin and the analysis texel within
``AUTO_NORMALS_BAND_FRACTION`` x its high-pass) and the light fit is env, else the flat map; a pure decision of the
measured footprint, the footprint itself checked against an independent pixel-corner projection, and one small build
where auto gives exactly what ``--normals flat`` writes."""

from __future__ import annotations

import json
import math
from dataclasses import replace

import numpy as np
import pytest

from nersemble_scan.normal_detail import NormalDetailConfig, pixel_footprint_m
from nersemble_scan.release import (
    AUTO_NORMALS_BAND_FRACTION,
    BuildConfig,
    auto_normals_limit_m,
    resolve_normals,
)


def test_auto_decides_on_both_sides_of_the_stage_band():
    cfg = NormalDetailConfig()
    limit = auto_normals_limit_m(cfg)
    assert limit == pytest.approx(AUTO_NORMALS_BAND_FRACTION * cfg.highpass_sigma_m)
    below, above = 0.9 * limit, 1.1 * limit
    assert resolve_normals("auto", "env", below, below, cfg).mode == "estimate"
    assert resolve_normals("auto", "env", above, below, cfg).mode == "flat"  # the views' pixels too coarse
    assert resolve_normals("auto", "env", below, above, cfg).mode == "flat"  # the analysis texel too coarse
    assert resolve_normals("auto", "env", limit, limit, cfg).mode == "estimate"  # the bound itself resolves
    for fit in ("sh", "none"):  # the stage needs the env fit: flat whatever the views resolve
        choice = resolve_normals("auto", fit, below, below, cfg)
        assert choice.mode == "flat" and "env light fit" in choice.reason
    assert resolve_normals("auto", "env", math.nan, below, cfg).mode == "flat"  # nothing measured
    # the threshold follows the stage's own high-pass: a 4 mm high-pass keeps a band the coarser views resolve
    wide = NormalDetailConfig(highpass_sigma_m=4e-3)
    assert resolve_normals("auto", "env", above, above, wide).mode == "estimate"
    # given modes are kept whatever was measured; the record keeps what was asked and what was measured
    for mode in ("estimate", "flat"):
        for foot in (below, above):
            c = resolve_normals(mode, "env", foot, foot, cfg)
            assert (c.asked, c.mode) == (mode, mode)
            assert c.to_json()["footprint_mm"] == pytest.approx(foot * 1e3, abs=1e-4)
    c = resolve_normals("auto", "env", above, below, cfg)
    assert c.asked == "auto" and "\n" not in c.reason and f"{above * 1e3:.2f} mm" in c.reason
    with pytest.raises(ValueError, match="normals mode"):
        resolve_normals("bumpy", "env", below, below, cfg)


def test_build_config_defaults_to_auto_and_refuses_other_modes():
    assert BuildConfig().normals == "auto"
    with pytest.raises(ValueError, match="normals mode"):
        BuildConfig(normals="bumpy")


def test_the_card_counts_the_decisions_and_names_no_converted_scan():
    from nersemble_scan.release import _normals_lines

    cfg = NormalDetailConfig()
    lim = auto_normals_limit_m(cfg)
    choices = [resolve_normals("auto", "env", f * lim, 0.5 * lim, cfg) for f in (0.4, 0.8, 2.0, 3.0, 4.0)]
    choices.append(resolve_normals("auto", "sh", 0.3 * lim, 0.5 * lim, cfg))
    records = [{"scan_id": f"nersemble_{i:03d}", "normals": c.to_json()} for i, c in enumerate(choices, 1)]
    (line,) = _normals_lines([*records, {"scan_id": "nersemble_009"}])  # a record of an older version: left out
    mm = lim * 1e3
    assert f"estimate (auto) in 2 scan(s), the views' footprint on the skin {0.4 * mm:.2f}–{0.8 * mm:.2f} mm" in line
    assert f"flat (auto) in 3 scan(s), the views' footprint on the skin {2 * mm:.2f}–{4 * mm:.2f} mm" in line
    assert "flat (auto) without the env light fit in 1 scan(s)" in line and "nersemble_0" not in line
    assert _normals_lines([{"scan_id": "nersemble_001"}]) == []


def _corner_footprint(centre, focal, point, normal):
    """sqrt of the area on the plane (point, normal) of the pixel whose centre ray hits ``point``: its four corners'
    rays (a pinhole of focal length ``focal`` px looking at the point) intersected with the plane."""
    fwd = point - centre
    fwd /= np.linalg.norm(fwd)
    right = np.cross(fwd, [0.0, 1.0, 0.0] if abs(fwd[1]) < 0.9 else [1.0, 0.0, 0.0])
    right /= np.linalg.norm(right)
    up = np.cross(right, fwd)
    hits = []
    for du, dv in ((-0.5, -0.5), (0.5, -0.5), (0.5, 0.5), (-0.5, 0.5)):
        d = fwd + (du * right + dv * up) / focal
        t = np.dot(point - centre, normal) / np.dot(d, normal)
        hits.append(centre + t * d)
    a, b, c, e = hits
    return math.sqrt(0.5 * np.linalg.norm(np.cross(c - a, e - b)))  # the quadrilateral's area


def test_pixel_footprint_is_the_projected_pixel_on_the_surface():
    rng = np.random.default_rng(3)
    m = 400
    pts = rng.normal(size=(m, 3)) * 0.05
    nrm = rng.normal(size=(m, 3))
    nrm /= np.linalg.norm(nrm, axis=1, keepdims=True)
    centres = np.array([[0.0, 0.0, 1.2], [0.9, 0.1, 0.8], [-0.4, 0.6, 1.0]])
    focal = np.array([2000.0, 1500.0, 3000.0])
    to_cam = centres[:, None] - pts[None]
    cos = np.sum(nrm[None] * to_cam, 2) / np.linalg.norm(to_cam, axis=2)
    weights = (cos > 0.3).astype(np.float32) * rng.uniform(0.5, 1.0, size=cos.shape)  # the views that face a texel
    truth = [_corner_footprint(centres[v], focal[v], pts[i], nrm[i]) for v in range(3) for i in range(m)
             if weights[v, i] > 0]
    got = pixel_footprint_m(pts, nrm, centres, focal, weights)
    assert got == pytest.approx(float(np.median(truth)), rel=1e-3)
    # a texel stride keeps the median close; no view with a weight: nothing measured
    assert pixel_footprint_m(pts, nrm, centres, focal, weights, max_texels=200) == pytest.approx(got, rel=0.1)
    assert math.isnan(pixel_footprint_m(pts, nrm, centres, focal, np.zeros_like(weights)))


@pytest.mark.mitsuba
def test_auto_at_96_px_writes_the_flat_map_exactly(nersemble_skin96, tmp_path):
    """On the 96 px fixture the views' pixel on the skin is several millimetres: auto resolves to flat, and the
    release's normal map is byte-identical to what ``--normals flat`` writes, with the decision and its footprint in
    the record and the card; the footprint lies between what the nearest and the farthest camera's frontal pixel
    spans and what the fusion's grazing limit (cos 0.15) stretches it to."""
    from nersemble_scan import reader
    from nersemble_scan.cli import main
    from nersemble_scan.release import load_geometry

    root = nersemble_skin96
    common = ["-q", "build", "--nersemble", str(root), "--geometry", str(root / "geometry"), "--texture-size", "64",
              "--detector", "none", "--specular", "none"]
    assert main([*common, "--out", str(tmp_path / "auto")]) == 0
    assert main([*common, "--out", str(tmp_path / "flat"), "--normals", "flat"]) == 0
    auto, flat = tmp_path / "auto" / "nersemble_001", tmp_path / "flat" / "nersemble_001"
    assert (auto / "normal.exr").read_bytes() == (flat / "normal.exr").read_bytes()
    assert not (auto / "normal_confidence.png").exists()
    rec = json.loads((auto / "nersemble_scan.json").read_text())
    choice = rec["normals"]
    assert rec["config"]["normals"] == "auto" and choice["asked"] == "auto" and choice["mode"] == "flat"
    assert max(choice["footprint_mm"], choice["texel_mm"]) > choice["limit_mm"]
    assert json.loads((flat / "nersemble_scan.json").read_text())["normals"]["mode"] == "flat"
    foot = f"{choice['footprint_mm']:.2f}"
    assert f"flat (auto) in 1 scan(s), the views' footprint on the skin {foot}–{foot} mm" in (
        tmp_path / "auto" / "README.md").read_text()
    # an independent bound: the frontal pixel d / f of the cameras, from the calibration and the mesh's extent
    vertices = load_geometry(root / "geometry", 1, "auto").mesh.vertices_m
    src = reader.open_sequence(root, 1, rec["sequence"])
    spans = []
    for cam in reader.read_cameras(root, 1, rec["sequence"]).values():
        img = reader.read_frame(src, rec["frame"], cam)
        k = cam.K_for(img.shape[1], img.shape[0])
        d = np.linalg.norm(vertices - cam.centre_m[None], axis=1)
        spans.append((d.min() / k[0, 0], d.max() / k[0, 0]))
    lo, hi = min(s[0] for s in spans), max(s[1] for s in spans) / math.sqrt(0.15)
    assert lo * 1e3 <= choice["footprint_mm"] <= hi * 1e3


def test_a_nan_texel_is_not_measured_either():
    """Both the views' footprint and the analysis texel must be finite: ``max`` alone passes over a NaN texel."""
    cfg = NormalDetailConfig()
    below = 0.5 * auto_normals_limit_m(cfg)
    for foot, texel in ((below, math.nan), (math.nan, below)):
        choice = resolve_normals("auto", "env", foot, texel, cfg)
        assert choice.mode == "flat" and "not measured" in choice.reason


def _publish(rel, sid: str, config: dict) -> None:
    from nersemble_scan.release import RECORD_NAME

    (rel / sid).mkdir(parents=True)
    (rel / sid / RECORD_NAME).write_text(json.dumps({"scan_id": sid, "config": config}))


def test_a_resume_refused_for_the_normals_mode_names_it_first(tmp_path):
    """A release built with the older default ``--normals flat`` resumed under ``auto`` (env fit): the refusal's
    first option is ``normals`` (the ``normal_detail.*`` options, set on one side only, follow from it and are left
    out), not hidden behind them in "and N more"."""
    from nersemble_scan.release import ResumeMismatch, check_resume, config_differences, config_record

    flat, auto = BuildConfig(texture_size_px=64, normals="flat"), BuildConfig(texture_size_px=64)
    assert config_differences(config_record(flat), config_record(auto)) == ["normals 'flat' (this build: 'auto')"]
    other = replace(auto, texture_size_px=128)  # a nested option differs too: the top-level one comes first
    diffs = config_differences(config_record(flat), config_record(other))
    assert [d.split(" ")[0] for d in diffs] == ["normals", "fusion.texture_size_px"]
    _publish(tmp_path, "nersemble_001", config_record(flat))
    with pytest.raises(ResumeMismatch, match=r"nersemble_001 was built with normals 'flat' \(this build: 'auto'\) —"):
        check_resume(tmp_path, ["nersemble_001"], auto)
    # the same mode's stage options still compared
    est = replace(auto, normal_config=replace(NormalDetailConfig(), highpass_sigma_m=4e-3))
    assert config_differences(config_record(est), config_record(auto)) == [
        f"normal_detail.highpass_sigma_m 0.004 (this build: {NormalDetailConfig().highpass_sigma_m!r})"]


def test_without_the_env_fit_auto_is_the_flat_build_it_gives(tmp_path):
    """Under ``--light-fit sh|none`` auto always gives flat: a release built there with the older default ``flat``
    resumes under ``auto`` (before: refused on ``normals`` and the eleven ``normal_detail`` options, for the same
    output); under the env fit the two still differ."""
    from nersemble_scan.release import ResumeMismatch, check_resume, config_differences, config_record

    for i, fit in enumerate(("sh", "none"), 1):
        flat, auto = BuildConfig(light_fit=fit, normals="flat"), BuildConfig(light_fit=fit)
        assert "normal_detail" not in config_record(auto)
        assert config_differences(config_record(flat), config_record(auto)) == []
        _publish(tmp_path, f"nersemble_00{i}", config_record(flat))
        check_resume(tmp_path, [f"nersemble_00{i}"], auto)
    _publish(tmp_path, "nersemble_003", config_record(BuildConfig(normals="flat")))
    with pytest.raises(ResumeMismatch, match="normals 'flat'"):
        check_resume(tmp_path, ["nersemble_003"], BuildConfig())


def _fake_subject(skin: float):
    """A fused subject as ``normals_footprint`` reads it: 16 texels on a plane 1 m before three cameras, every texel
    covered and seen by the views whose weight is set (texel i by ``i % 3 + 1`` views), ``skin`` its skin mask."""
    from types import SimpleNamespace

    n, m = 8, 16
    rows, cols = np.divmod(np.arange(m), n)
    pts = np.c_[np.linspace(-0.05, 0.05, m), np.zeros(m), np.zeros(m)]
    nrm = np.tile([0.0, 0.0, 1.0], (m, 1))
    centres = np.array([[0.0, 0.0, 1.0], [0.3, 0.0, 1.0], [0.0, 0.3, 1.0]])
    weights = np.array([[float(v <= i % 3) for i in range(m)] for v in range(3)], np.float32)
    views = []
    for v, c in enumerate(centres):
        w2c = np.eye(4)
        w2c[:3, 3] = -c
        views.append(SimpleNamespace(serial=f"cam{v}", K=np.diag([1000.0 + 500 * v, 1000.0 + 500 * v, 1.0]),
                                     world_to_camera=w2c))
    inlier_views = np.zeros((n, n), int)
    inlier_views[rows, cols] = (weights > 0).sum(0)
    fused = SimpleNamespace(covered=np.ones((n, n), bool), inlier_views=inlier_views, inlier_weights=weights,
                            surface=SimpleNamespace(rows=rows, cols=cols, points_m=pts, normals=nrm),
                            samples=SimpleNamespace(serials=[v.serial for v in views]))
    fv = SimpleNamespace(fused=fused, views=views, skin_m=np.full(m, skin, np.float32))
    quad = SimpleNamespace(vertices_m=np.array([[0, 0, 0], [0.2, 0, 0], [0.2, 0.2, 0], [0, 0.2, 0]], float),
                           uvs=np.array([[0, 0], [1, 0], [1, 1], [0, 1]], float), faces=np.array([[0, 1, 2], [0, 2, 3]]))
    return fv, SimpleNamespace(mesh=quad), centres, np.array([v.K[0, 0] for v in views]), weights, pts, nrm


def test_the_footprint_is_measured_on_the_stage_domain_only():
    """The footprint is the median over the normal stage's own domain (covered skin seen by two inlier views); with no
    such texel it is not measured (auto: flat, the map the stage would write) rather than taken over the covered
    texels, where auto could say estimate while the stage writes a flat map labelled estimated."""
    from nersemble_scan.release import choose_normals, normals_footprint

    cfg = BuildConfig(texture_size_px=64, analysis_size_px=64, landmark_detector=None)
    fv, geo, centres, focal, weights, pts, nrm = _fake_subject(skin=1.0)
    two = weights.sum(0) >= 2  # the texels two views see
    foot, texel = normals_footprint(fv, geo, cfg)
    assert foot == pytest.approx(pixel_footprint_m(pts[two], nrm[two], centres, focal, weights[:, two]), rel=1e-9)
    assert foot != pytest.approx(pixel_footprint_m(pts, nrm, centres, focal, weights), rel=1e-3)  # not all texels
    assert texel == pytest.approx(0.2 / 64)  # the 0.2 m square over the whole 64² layout
    fv, geo, *_ = _fake_subject(skin=0.0)  # covered, but no skin: the stage has no domain
    foot, _ = normals_footprint(fv, geo, cfg)
    assert math.isnan(foot)
    assert choose_normals(fv, geo, cfg).mode == "flat"
