"""Render consistency: metrics against closed forms, and the thresholds on the built-in scenes."""

from __future__ import annotations

import json
import math
from pathlib import Path

import numpy as np
import pytest

from datagen.cli import main
from datagen.consistency import (
    THRESHOLDS,
    compare_renders,
    failures,
    landmark_disagreement_px,
    psnr_db,
    soft_iou,
    uv_sphere_scan,
)
from manifests.imageio import read_png
from renderers.camera import intrinsics, look_at
from renderers.passes import RenderPasses
from renderers.scan import write_scan
from renderers.scene import CameraSpec, EnvironmentSpec, RenderSpec, Scene, write_scene


def _passes(image, albedo, mask, alpha) -> RenderPasses:
    return RenderPasses(image=image, albedo=albedo, mask=mask, alpha=alpha, normal=np.zeros_like(image),
                        renderer="test", renderer_version="0")


def test_psnr_and_relative_difference_closed_form():
    rng = np.random.default_rng(np.random.SeedSequence([3]))
    ref = rng.uniform(0.1, 0.8, size=(32, 32, 3))
    ref[0, 0] = 0.9  # the peak
    region = np.ones((32, 32), bool)
    assert math.isclose(psnr_db(ref + 0.01, ref, region), 20 * math.log10(0.9 / 0.01), rel_tol=1e-9)
    assert math.isclose(psnr_db(ref + 0.01, ref, region, peak=1.0), 40.0, rel_tol=1e-9)
    assert psnr_db(ref, ref, region) == math.inf
    mask = np.zeros((32, 32))
    mask[8:24, 8:24] = 1.0
    a = _passes(1.02 * ref, ref, mask, mask)
    figures = compare_renders(a, _passes(ref, ref, mask, mask))
    assert math.isclose(figures["image"]["mean_rel_diff"], 0.02, rel_tol=1e-6)
    assert figures["region_px"] == 256 and figures["albedo"]["psnr_db"] == math.inf


def test_soft_iou():
    a = np.zeros((10, 10))
    b = np.zeros((10, 10))
    a[:, :6] = 1
    b[:, 4:] = 1
    assert math.isclose(soft_iou(a, b), 20 / 100)
    assert math.isclose(soft_iou(0.5 * a, a), 0.5)
    assert soft_iou(np.zeros((3, 3)), np.zeros((3, 3))) == 1.0


def test_failures_name_each_missed_threshold():
    ok = {"image": {"psnr_db": 35.0}, "albedo": {"psnr_db": 45.0}, "mask": {"iou": 0.995}, "alpha": {"iou": 0.999},
          "landmarks": {"max_px": 0.0}}
    assert failures(ok) == []
    bad = json.loads(json.dumps(ok))
    bad["albedo"]["psnr_db"] = 39.9
    bad["landmarks"]["max_px"] = 0.6
    bad["mask"]["iou"] = float("nan")
    missed = failures(bad)
    assert len(missed) == 3 and any("albedo" in m for m in missed) and any("landmarks" in m for m in missed)
    lm_a = {"points_px": [[1.0, 2.0], [None, None], [5.0, 5.0]], "visible": [True, False, True]}
    lm_b = {"points_px": [[1.0, 2.3], [None, None], [5.0, 5.0]], "visible": [True, False, False]}
    d = landmark_disagreement_px(lm_a, lm_b)
    assert math.isclose(d["max_px"], 0.3, abs_tol=1e-12) and math.isclose(d["visibility_agreement"], 2 / 3)


@pytest.mark.blender
@pytest.mark.mitsuba
def test_cli_exits_1_when_a_threshold_is_missed(tmp_path):
    """One sample per pixel at 24 px: Monte Carlo noise alone must fail the image PSNR threshold."""
    scan_dir = write_scan(uv_sphere_scan(segments=16, rings=8), tmp_path / "scan")
    from hdri.library import builtin_hdri_dir

    scene = Scene(scan=scan_dir, camera=CameraSpec(24, 24, intrinsics(24, 24, 25.0), look_at((0, 0, 0.6), (0, 0, 0))),
                  environment=EnvironmentSpec(builtin_hdri_dir() / "studio.exr"), render=RenderSpec(spp=1, max_bounces=2))
    write_scene(scene, tmp_path / "noisy.json")
    assert main(["consistency", str(tmp_path / "noisy.json"), "--out", str(tmp_path / "out")]) == 1
    report = json.loads((tmp_path / "out" / "report.json").read_text())
    s = report["scenes"][0]
    assert not report["passed"] and s["image"]["psnr_db"] < THRESHOLDS["image_psnr_db"]
    assert any("image psnr_db" in f for f in s["failures"])


@pytest.mark.blender
@pytest.mark.mitsuba
@pytest.mark.slow
def test_builtin_scenes_meet_the_thresholds(tmp_path):
    """Synthetic head at 256x256, 64 spp, under sunset (low frequency) and studio (high frequency), and the same
    head cut open at the neck and mouth seen from 35 degrees below (back faces, docs/rendering.md)."""
    out = tmp_path / "consistency"
    assert main(["consistency", "--builtin", "--spp", "64", "--out", str(out)]) == 0
    report = json.loads((out / "report.json").read_text())
    assert report["passed"] and len(report["scenes"]) == 3 and report["subsurface"] is False
    assert [s["name"] for s in report["scenes"]] == ["scene_sunset", "scene_studio", "scene_open_below_studio"]
    for s in report["scenes"]:
        assert (s["width"], s["height"], s["spp"]) == (256, 256, 64)
        assert s["region_px"] > 10000  # the head fills the frame
        assert s["albedo"]["psnr_db"] >= 40.0 and s["image"]["psnr_db"] >= 32.0
        assert s["mask"]["iou"] >= 0.99 and s["alpha"]["iou"] >= 0.99
        assert s["landmarks"]["max_px"] <= 0.5 and s["landmarks"]["visible"] > 30
        assert s["image"]["mean_rel_diff"] < 0.01  # no bias beyond noise
        # Each backend's output folder is complete and its passes agree with the report's region.
        for renderer in ("blender", "mitsuba"):
            folder = out / s["name"] / renderer
            assert json.loads((folder / "render.json").read_text())["renderer"] == renderer
            assert read_png(folder / "mask.png").shape == (256, 256)
    sheet = read_png(out / "compare.png")
    assert sheet.shape[0] > 4 * 256 and sheet.shape[1] > 3 * 256  # 2 scenes x (image, albedo) rows, 3 columns
    assert Path(report["scenes"][0]["scene"]).is_file()


def test_builtin_scenes_written_under_a_relative_folder_point_at_their_scans(tmp_path, monkeypatch):
    """`datagen consistency --builtin --out rel` once doubled the relative path (rel/builtin/rel/builtin/scan)."""
    from datagen.consistency import BuiltinConfig, write_builtin_scenes
    from renderers.scene import load_scene

    monkeypatch.chdir(tmp_path)
    paths = write_builtin_scenes("rel/builtin", BuiltinConfig(size_px=32, texture_size_px=64, hdris=("studio",)))
    assert len(paths) == 2  # one HDRI plus the open head
    for p in paths:
        scan = load_scene(p).scan
        assert scan.is_dir() and scan.resolve().parent == (tmp_path / "rel" / "builtin").resolve()
