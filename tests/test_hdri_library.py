"""HDRI indexing: validation, rejection, determinism, splits, pre-sorted libraries, CLI."""

from __future__ import annotations

import json
import shutil
from pathlib import Path

import numpy as np
import pyarrow.parquet as pq
import pytest

from datagen.cli import main as datagen_main
from hdri.library import (
    HdriValidationError,
    IndexConfig,
    assign_splits,
    builtin_hdri_dir,
    index_library,
    load_library,
    load_map,
)
from manifests.imageio import write_exr, write_hdr


def _sky(h: int = 32, seed: int = 0) -> np.ndarray:
    rng = np.random.default_rng(np.random.SeedSequence([seed]))
    return (0.2 + rng.random((h, 2 * h, 3))).astype(np.float32)


def _bad_files(folder: Path) -> dict[str, str]:
    """name → fragment of the expected reason."""
    good = _sky()
    nan = good.copy()
    nan[3, 4, 1] = np.nan
    neg = good.copy()
    neg[5, 6, 0] = -1.0
    write_exr(folder / "nan.exr", nan)
    write_exr(folder / "negative.exr", neg)
    write_exr(folder / "square.exr", _sky()[:, :32])
    write_exr(folder / "tiny.exr", _sky(8))
    write_exr(folder / "full.exr", good)
    data = (folder / "full.exr").read_bytes()
    (folder / "truncated.exr").write_bytes(data[: len(data) // 2])
    (folder / "full.exr").unlink()
    write_hdr(folder / "whole.hdr", good)
    raw = (folder / "whole.hdr").read_bytes()
    (folder / "truncated.hdr").write_bytes(raw[: len(raw) // 3])
    (folder / "whole.hdr").unlink()
    (folder / "notanimage.hdr").write_text("hello")
    return {
        "nan.exr": "non-finite",
        "negative.exr": "negative",
        "square.exr": "2:1",
        "tiny.exr": "too small",
        "truncated.exr": "EXR",
        "truncated.hdr": "truncated",
        "notanimage.hdr": "Radiance",
    }


def test_bad_files_are_rejected_with_reasons_and_indexing_goes_on(tmp_path):
    src = tmp_path / "src"
    src.mkdir()
    expected = _bad_files(src)
    write_exr(src / "good.exr", _sky(32, seed=1))
    result = index_library([src], tmp_path / "lib", progress=False)
    assert [r["hdri_id"] for r in result.rows] == ["good"]
    reasons = {Path(r["source"]).name: r["reason"] for r in json.loads((tmp_path / "lib" / "rejected.json").read_text())}
    assert set(reasons) == set(expected)
    for name, fragment in expected.items():
        assert fragment in reasons[name], (name, reasons[name])
    assert "1 maps indexed, 7 rejected" in (tmp_path / "lib" / "README.md").read_text()


def test_codec_ringing_is_clamped_but_real_negatives_are_not(tmp_path):
    img = _sky()
    img[0, 0, 0] = -0.001  # ringing well below 5% of the mean
    write_exr(tmp_path / "ring.exr", img)
    assert load_map(tmp_path / "ring.exr").min() == 0.0
    img[0, 0, 0] = -0.5
    write_exr(tmp_path / "bad.exr", img)
    with pytest.raises(HdriValidationError, match="negative"):
        load_map(tmp_path / "bad.exr")


def test_strict_exits_2_and_default_exits_0(tmp_path):
    src = tmp_path / "src"
    src.mkdir()
    write_exr(src / "good.exr", _sky(32, seed=2))
    write_exr(src / "square.exr", _sky()[:, :32])
    assert datagen_main(["-q", "hdri", "index", str(src), "--out", str(tmp_path / "a")]) == 0
    assert datagen_main(["-q", "hdri", "index", str(src), "--out", str(tmp_path / "b"), "--strict"]) == 2


def test_builtin_library_classes_and_outputs(builtin_library):
    entries = load_library(builtin_library)
    assert {e.hdri_id for e in entries} == {p.stem for p in builtin_hdri_dir().glob("*.exr")}
    assert len(entries) == 8
    for e in entries:
        assert e.path.is_file() and builtin_library in e.path.parents
        assert e.frequency_class in {"low", "med", "high"}
    table = pq.read_table(builtin_library / "hdri.parquet")
    for col in ("hdri_id", "path", "sha256", "width", "height", "frequency_score", "frequency_class", "split", "sh9"):
        assert col in table.column_names
    assert len(table.column("sh9")[0]) == 27
    # the sh9 column is the radiance projection of the stored map (nine R, nine G, nine B)
    from hdri import frequency, sphere

    e = entries[0]
    direct = sphere.project_sh9(frequency.analysis_map(load_map(e.path)))
    np.testing.assert_allclose(e.sh9, direct, rtol=1e-9)
    # exact frontal irradiance (cached reduced map) agrees with RH irradiance to RH's known accuracy
    r = sphere.yaw_tilt_rotation(0.7, 0.1, -0.2)
    rh = sphere.sh9_irradiance(e.sh9, (r.T @ np.array([0.0, 0.0, 1.0]))[None])[0]
    np.testing.assert_allclose(e.frontal_irradiance(r), rh, rtol=0.1)


def test_indexing_twice_gives_identical_tables(tmp_path):
    a = index_library([], tmp_path / "a", builtin=True, progress=False)
    b = index_library([], tmp_path / "b", builtin=True, progress=False)
    assert (tmp_path / "a" / "hdri.parquet").read_bytes() == (tmp_path / "b" / "hdri.parquet").read_bytes()
    assert a.rows == b.rows


def test_split_is_stable_under_renames_and_additions(tmp_path):
    src = tmp_path / "src"
    src.mkdir()
    for k in range(12):
        write_exr(src / f"map{k:02d}.exr", _sky(32, seed=100 + k))
    cfg = IndexConfig(eval_fraction=0.4)
    first = {r["sha256"]: r["split"] for r in index_library([src], tmp_path / "l1", cfg, progress=False).rows}
    assert 0 < sum(s == "eval" for s in first.values()) < 12
    (src / "map03.exr").rename(src / "renamed.exr")
    renamed = {r["sha256"]: r["split"] for r in index_library([src], tmp_path / "l1b", cfg, progress=False).rows}
    assert renamed == first  # a rename moves nothing
    for k in range(5):
        write_exr(src / f"extra{k}.exr", _sky(32, seed=200 + k))
    second = {r["sha256"]: r["split"] for r in index_library([src], tmp_path / "l2", cfg, progress=False).rows}
    assert sum(s == "eval" for s in first.values()) == round(0.4 * 12)
    assert sum(s == "eval" for s in second.values()) == round(0.4 * 17)
    # the eval set is a prefix of one fixed order: adding 5 maps moves at most 5 of the old ones
    assert sum(second[sha] != split for sha, split in first.items()) <= 5


def test_eval_count_is_exact():
    shas = [f"{k:064x}" for k in range(20)]
    assert assign_splits(shas, None, 7).count("eval") == 7
    assert assign_splits(shas, None, 0).count("eval") == 0


def test_presorted_library_keeps_given_classes_and_reports_agreement(tmp_path):
    src = tmp_path / "archive"
    for cls, name in [("high", "sunrise"), ("high", "studio"), ("low", "sunset"), ("med", "courtyard")]:
        (src / cls).mkdir(parents=True, exist_ok=True)
        shutil.copy(builtin_hdri_dir() / f"{name}.exr", src / cls / f"{name}.exr")
    result = index_library([src], tmp_path / "lib", progress=False)
    by_id = {r["hdri_id"]: r for r in result.rows}
    assert by_id["courtyard"]["frequency_class"] == "med"  # given class wins
    assert by_id["courtyard"]["given_class"] == "med"
    agree = result.agreement
    assert agree["n"] == 4
    matches = sum(r["given_class"] == r["auto_class"] for r in result.rows)
    assert agree["agreement"] == pytest.approx(matches / 4)
    assert "Agreement of the score" in (tmp_path / "lib" / "README.md").read_text()


def test_show_prints_every_map(builtin_library, capsys):
    assert datagen_main(["hdri", "show", str(builtin_library)]) == 0
    out = capsys.readouterr().out
    for e in load_library(builtin_library):
        assert e.hdri_id in out


def test_validation_errors_name_the_file(tmp_path):
    write_exr(tmp_path / "square.exr", _sky()[:, :32])
    with pytest.raises(HdriValidationError, match=r"square\.exr: not an equirect map"):
        load_map(tmp_path / "square.exr")
