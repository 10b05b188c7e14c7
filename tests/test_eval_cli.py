"""`datagen eval`: the fit removes a per-channel affine change, a noisy prediction scores the closed-form PSNR
of its noise inside the mask, missing and wrongly sized predictions are reported."""

from __future__ import annotations

import json
import math
from pathlib import Path

import cv2
import numpy as np
import pytest

from datagen.cli import main
from datagen.jobs import JobConfig
from datagen.metrics import lpips_status
from datagen.pairs.plan import PlanConfig, Subject, scan_view_name
from datagen.pairs.run import generate
from manifests import read_table
from manifests.imageio import read_exr, write_exr, write_png

VIEWS = tuple((scan_view_name(p, y), float(p), float(y)) for p in (-20, 20) for y in (-40, 0, 40))
SCALE = np.array([0.6, 0.8, 0.7])
BIAS = np.array([0.1, 0.15, 0.05])


@pytest.fixture(scope="module")
def dataset(builtin_library, tmp_path_factory) -> Path:
    """12 analytic samples at 32 px (6 eval), with linear EXRs."""
    out = tmp_path_factory.mktemp("eval_set") / "ds"
    cfg = PlanConfig(source="analytic", hdri_library=str(builtin_library), per_view=1, renderer="closed-form", spp=0,
                     resolution_px=32, eval_subjects=("sphere001",))
    subjects = [Subject(s, VIEWS) for s in ("sphere000", "sphere001")]
    generate(subjects, cfg, {"hdri_library": str(builtin_library), "linear": True}, out, JobConfig(progress=False))
    return out


def _eval_rows(root: Path) -> list[dict]:
    return [r for r in read_table(root / "manifest.parquet").to_pylist() if r["split"] == "eval"]


def _png(path: Path) -> np.ndarray:
    """Independent 8/16-bit PNG read: values in [0, 1], RGB or single channel."""
    arr = cv2.imread(str(path), cv2.IMREAD_UNCHANGED)
    out = arr.astype(np.float64) / (65535.0 if arr.dtype == np.uint16 else 255.0)
    return out[..., ::-1] if out.ndim == 3 else out


def _run(capsys, *args: str) -> tuple[int, str]:
    rc = main(["eval", *map(str, args), "--no-progress"])
    return rc, capsys.readouterr().out


def test_affine_prediction_is_removed_by_the_fit(dataset, tmp_path, capsys):
    rng = np.random.default_rng(np.random.SeedSequence([5]))
    srgb_dir, lin_dir = tmp_path / "srgb", tmp_path / "lin"
    for r in _eval_rows(dataset):
        gt = _png(dataset / r["albedo_path"])
        inside = _png(dataset / r["mask_path"]) > 0.5
        pred = np.where(inside[..., None], gt * SCALE + BIAS, rng.uniform(0, 1, gt.shape))  # outside: garbage
        write_png(srgb_dir / f"{r['sample_id']}.png", pred, srgb=False, bits=16)  # values already sRGB
        gt_lin = read_exr(dataset / r["albedo_exr_path"])
        write_exr(lin_dir / f"{r['sample_id']}.exr", np.where(inside[..., None], gt_lin * SCALE + BIAS, 5.0))
    rc, out = _run(capsys, srgb_dir, "--manifest", dataset, "--out", tmp_path / "r.json")
    assert rc == 0
    report = json.loads((tmp_path / "r.json").read_text())
    assert report["evaluated"] == 6 and not report["missing"] and not report["errors"]
    for s in report["samples"]:
        assert s["psnr_is_inf"] or s["psnr_db"] >= 60.0, s
        assert s["ssim"] > 0.999
        np.testing.assert_allclose(s["fit_scale"], 1.0 / SCALE, rtol=1e-3)
        np.testing.assert_allclose(s["fit_bias"], -BIAS / SCALE, atol=1e-3)
    assert report["summary"]["analytic"]["images"] == 6 and "mean" in out and "analytic" in out
    if not lpips_status()[0]:
        assert "LPIPS omitted" in out and report["lpips_note"].startswith("LPIPS omitted")
    rc, _ = _run(capsys, lin_dir, "--manifest", dataset / "manifest.parquet", "--space", "linear",
                 "--out", tmp_path / "l.json")
    lin = json.loads((tmp_path / "l.json").read_text())
    assert rc == 0 and lin["evaluated"] == 6
    assert all(s["psnr_is_inf"] or s["psnr_db"] >= 60.0 for s in lin["samples"])
    # the same linear files compared in sRGB: the affine change is no longer affine, so the fit cannot undo it
    rc, _ = _run(capsys, lin_dir, "--manifest", dataset, "--out", tmp_path / "x.json")
    assert max(s["psnr_db"] for s in json.loads((tmp_path / "x.json").read_text())["samples"]) < 60.0


def test_noisy_prediction_scores_the_closed_form_psnr(dataset, tmp_path, capsys):
    sigma = 0.02
    rng = np.random.default_rng(np.random.SeedSequence([9]))
    expected = {}
    for r in _eval_rows(dataset):
        gt = _png(dataset / r["albedo_path"])
        inside = _png(dataset / r["mask_path"]) > 0.5
        noisy = gt + rng.normal(0.0, sigma, gt.shape)
        pred = np.where(inside[..., None], noisy * SCALE + BIAS, 0.0)
        write_png(tmp_path / "p" / f"{r['sample_id']}.png", pred, srgb=False, bits=16)
        # least squares of G on P = G + n leaves var(G)·σ²/(var(G)+σ²) per channel (n independent of G)
        var_g = gt[inside].var(axis=0)
        mse = np.mean(var_g * sigma**2 / (var_g + sigma**2))
        expected[r["sample_id"]] = 10.0 * math.log10(1.0 / mse)
    rc, _ = _run(capsys, tmp_path / "p", "--manifest", dataset, "--out", tmp_path / "r.json")
    report = json.loads((tmp_path / "r.json").read_text())
    assert rc == 0 and report["evaluated"] == 6
    got = {s["sample_id"]: s["psnr_db"] for s in report["samples"]}
    # ~650 masked pixels x 3 channels: the MSE estimate has a relative sd of ~3 % (0.14 dB); 0.6 dB is > 4 sd
    for sid, psnr in got.items():
        assert abs(psnr - expected[sid]) < 0.6, (sid, psnr, expected[sid])
    assert abs(np.mean(list(got.values())) - np.mean(list(expected.values()))) < 0.3
    assert abs(report["summary"]["all"]["psnr_db_mean"] - np.mean(list(got.values()))) < 1e-9
    assert all(s["ssim"] < 0.999 for s in report["samples"])


def test_missing_and_wrongly_sized_predictions_are_reported(dataset, tmp_path, capsys):
    rows = _eval_rows(dataset)
    pred = tmp_path / "p"
    for r in rows[1:]:
        write_png(pred / f"{r['sample_id']}.png", _png(dataset / r["albedo_path"]), srgb=False)
    rc, out = _run(capsys, pred, "--manifest", dataset, "--out", tmp_path / "r.json")
    report = json.loads((tmp_path / "r.json").read_text())
    assert rc == 0
    assert report["missing"] == [rows[0]["sample_id"]] and report["evaluated"] == len(rows) - 1
    assert report["summary"]["all"]["missing_count"] == 1
    assert f"missing prediction: {pred / rows[0]['sample_id']}.png" in out
    rc, out = _run(capsys, pred, "--manifest", dataset, "--strict")
    assert rc == 1 and "--strict" in out
    bad = pred / f"{rows[2]['sample_id']}.png"
    write_png(bad, np.full((16, 20, 3), 0.5), srgb=False)
    rc, out = _run(capsys, pred, "--manifest", dataset, "--out", tmp_path / "s.json")
    report = json.loads((tmp_path / "s.json").read_text())
    assert rc == 1
    assert [e["sample_id"] for e in report["errors"]] == [rows[2]["sample_id"]]
    assert str(bad) in report["errors"][0]["error"] and "32x32" in report["errors"][0]["error"]
    assert "20x16" in out and report["evaluated"] == len(rows) - 2
