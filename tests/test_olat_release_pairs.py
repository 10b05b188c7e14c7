"""`datagen olat synth --release faceolat-avif` → `datagen olat relight` and `datagen pairs olat` (with the
paper's layout) on the released form, all with default reading options."""

from __future__ import annotations

import json

import numpy as np
import pytest

from datagen.cli import main as datagen_main
from manifests import read_table
from manifests.imageio import read_exr

pytestmark = [pytest.mark.mitsuba, pytest.mark.slow]


@pytest.fixture(scope="module")
def release(tmp_path_factory):
    root = tmp_path_factory.mktemp("olat_release")
    assert datagen_main(["-q", "scan", "synth", "--out", str(root / "scans"), "--count", "1", "--seed", "2",
                         "--texture-size", "256"]) == 0  # fmt: skip
    scan = next((root / "scans").iterdir())
    assert datagen_main(["-q", "olat", "synth", "--out", str(root / "olat"), "--cameras", "1", "--resolution", "160",
                         "--spp", "4", "--scan", str(scan), "--release", "faceolat-avif", "--extra-frame", "start",
                         "--capture-id", "ID20001"]) == 0  # fmt: skip
    return root


def _ideal_relit(root, weights, exposure):
    """Independent reading of the AVIF files: imagecodecs, code/255 ** 2.2, file = frame + 2 (extra frame first)."""
    import imagecodecs

    per_frame = json.loads((root / "light_pattern_per_frame.json").read_text())
    acc = None
    for frame, light in per_frame:
        if light:
            arr = imagecodecs.avif_decode((root / "Cam00" / "ID20001" / f"ID20001.{frame + 2:06d}.avif").read_bytes())
            term = (arr[..., :3] / 255.0) ** 2.2 * weights[light - 1]
            acc = term if acc is None else acc + term
    return acc * exposure


def test_release_layout(release):
    files = sorted((release / "olat" / "Cam00" / "ID20001").iterdir())
    assert len(files) == 350 and files[0].name == "ID20001.000001.avif"
    summary = json.loads((release / "olat" / "release.json").read_text())
    assert summary["frame_offset"] == 2 and summary["transfer"] == "gamma2.2"
    assert (release / "olat" / "groundtruth" / "Cam00" / "ID20001" / "albedo.exr").is_file()


def test_pairs_from_the_release_equal_the_ideal_reading(release, builtin_library):
    out = release / "pairs"
    args = ["-q", "pairs", "olat", "--olat", str(release / "olat"), "--hdri", str(builtin_library), "--out", str(out),
            "--per-view", "2", "--resolution", "128", "--keep-raw", "--layout", "opendelight", "--no-progress",
            "--eval-subject-fraction", "0"]  # fmt: skip
    assert datagen_main(args) == 0
    rows = read_table(out / "manifest.parquet").to_pylist()
    assert len(rows) == 2
    rec = json.loads((out / "samples" / rows[0]["sample_id"] / "record.json").read_text())
    assert rec["olat_capture"]["frame_offset"] == 2 and rec["olat_capture"]["transfer"] == "gamma2.2"
    raw = read_exr(out / rec["files"]["raw_image"]["path"]).astype(np.float64)
    assert raw.shape[0] > raw.shape[1]  # portrait frames
    ideal = _ideal_relit(release / "olat", np.asarray(rec["light_weights"]), rows[0]["exposure"])
    s = float((raw * ideal).sum() / (raw * raw).sum())
    assert np.linalg.norm(s * raw - ideal) / np.linalg.norm(ideal) < 0.01
    layout = out / "opendelight" / "train"
    assert sorted(p.name for p in (layout / "align_image" / "ID20001" / "Cam00").iterdir()) == ["000.png", "001.png"]


def test_relight_command_records_the_reading(release, tmp_path):
    from hdri.library import builtin_hdri_dir

    assert datagen_main(["-q", "olat", "relight", "--olat", str(release / "olat"), "--subject", "ID20001", "--camera",
                         "Cam00", "--hdri", str(builtin_hdri_dir() / "sunrise.exr"), "--rotations", "2",
                         "--out", str(tmp_path), "--downsample", "2"]) == 0  # fmt: skip
    doc = json.loads((tmp_path / "weights.json").read_text())
    cap = doc["capture"]
    assert cap["frame_offset"] == 2 and cap["transfer"] == "gamma2.2" and cap["capture_exposure"] == 1.0
    assert cap["extra_files"] == [1] and cap["offset_evidence"]["ratio"] > 2


def test_pairs_from_a_spilled_stack_match_the_in_memory_stack(release, builtin_library, tmp_path):
    """Under a memory bound the raw stack does not fit, `datagen pairs olat` spills it (float16, read back per tile):
    the raw relight still equals the ideal reading of the files within 1%, the aligned pairs equal the in-memory run's
    within float16 rounding, the record says how the stack was held, and no spill file is left in the run."""
    common = ["-q", "pairs", "olat", "--olat", str(release / "olat"), "--hdri", str(builtin_library), "--per-view", "2",
              "--resolution", "128", "--no-progress", "--eval-subject-fraction", "0", "--linear"]  # fmt: skip
    assert datagen_main([*common, "--out", str(tmp_path / "mem")]) == 0
    assert datagen_main([*common, "--out", str(tmp_path / "spill"), "--max-memory-gb", "0.001", "--keep-raw"]) == 0
    mem = read_table(tmp_path / "mem" / "manifest.parquet").to_pylist()
    spill = read_table(tmp_path / "spill" / "manifest.parquet").to_pylist()
    assert len(mem) == len(spill) == 2
    for a, b in zip(mem, spill, strict=True):
        rec = json.loads((tmp_path / "spill" / "samples" / b["sample_id"] / "record.json").read_text())
        assert rec["olat_capture"]["stack_storage"]["mode"] == "spill"
        raw = read_exr(tmp_path / "spill" / rec["files"]["raw_image"]["path"]).astype(np.float64)
        ideal = _ideal_relit(release / "olat", np.asarray(rec["light_weights"]), b["exposure"])
        s = float((raw * ideal).sum() / (raw * raw).sum())
        assert np.linalg.norm(s * raw - ideal) / np.linalg.norm(ideal) < 0.01
        rec_a = json.loads((tmp_path / "mem" / "samples" / a["sample_id"] / "record.json").read_text())
        assert "stack_storage" not in rec_a["olat_capture"]
        np.testing.assert_allclose(rec["light_weights"], rec_a["light_weights"], rtol=1e-12)
        img_a = read_exr(tmp_path / "mem" / rec_a["files"]["image_exr"]["path"])
        img_b = read_exr(tmp_path / "spill" / rec["files"]["image_exr"]["path"])
        assert np.abs(img_b - img_a).mean() < 0.01 * np.abs(img_a).mean()
    leftovers = [p for p in (tmp_path / "spill").rglob("*") if p.name.startswith(".olat-spill-")]
    assert leftovers == []
