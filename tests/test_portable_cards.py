"""Portable configs and cards: two shards run from two copies of the inputs at different paths merge into
the manifest of one unsharded run; nothing a run writes holds an absolute path; the card has a dataset-card
YAML header and per-split tables that agree with the manifest."""

from __future__ import annotations

import os
import shutil
from collections import Counter

import pyarrow.parquet as pq
import pytest
import yaml

from datagen.cli import main as datagen_main
from datagen.pairs.manifest import verify
from datagen.pairs.portable import folder_digest, portable_config
from manifests import read_table, read_table_metadata


def _pairs(lib, out, *extra):
    args = ["-q", "pairs", "analytic", "--hdri", str(lib), "--out", str(out), "--subjects", "5", "--per-view", "1",
            "--resolution", "16", "--no-progress", *extra]  # fmt: skip
    assert datagen_main(args) == 0


def test_shards_from_two_mount_points_merge_into_the_unsharded_run(builtin_library, tmp_path):
    mount_a, mount_b = tmp_path / "mnt_a" / "data", tmp_path / "elsewhere" / "b"
    shutil.copytree(builtin_library, mount_a / "lib")
    shutil.copytree(builtin_library, mount_b / "lib")
    out = tmp_path / "out"
    _pairs(mount_a / "lib", out, "--shard", "0/2")
    _pairs(mount_b / "lib", out, "--shard", "1/2")
    metas = [read_table_metadata(p) for p in sorted(out.glob("manifest.shard-*.parquet"))]
    assert len(metas) == 2 and metas[0]["config_hash"] == metas[1]["config_hash"]
    assert datagen_main(["-q", "manifest", "merge", str(out)]) == 0
    assert verify(out) == []
    # the same run, unsharded, from a relative path given in a third place
    cwd = os.getcwd()
    try:
        os.chdir(mount_a)
        _pairs("lib", tmp_path / "single")
    finally:
        os.chdir(cwd)
    merged, single = read_table(out / "manifest.parquet"), read_table(tmp_path / "single" / "manifest.parquet")
    assert merged.equals(single)
    assert read_table_metadata(out / "manifest.parquet")["config_hash"] == read_table_metadata(tmp_path / "single" / "manifest.parquet")["config_hash"]
    # no absolute path anywhere in what the runs wrote
    for folder in (out, tmp_path / "single"):
        for f in [folder / "plan.json", folder / "README.md"]:
            if not f.is_file():  # merge writes no card
                continue
            text = f.read_text()
            assert str(tmp_path) not in text and "/mnt_a/" not in text, f
        meta = pq.read_schema(folder / "manifest.parquet").metadata
        assert all(str(tmp_path).encode() not in v for v in meta.values())


def test_digests_follow_content_not_location(tmp_path):
    a, b = tmp_path / "a" / "scan0", tmp_path / "b" / "scan0"
    for d in (a, b):
        d.mkdir(parents=True)
        (d / "mesh.obj").write_text("v 0 0 0\n")
        (d / "scan.json").write_text("{}")
    ctx = {"hdri_library": None, "scans": {"scan0": str(a)}, "linear": False}
    plan = {"hdri_library": str(tmp_path / "lib"), "seed": 0}
    (tmp_path / "lib").mkdir()
    (tmp_path / "lib" / "hdri.parquet").write_bytes(b"table")
    cfg_a, names_a = portable_config(plan, ctx, tmp_path / "out")
    cfg_b, names_b = portable_config(plan, {**ctx, "scans": {"scan0": str(b)}}, tmp_path / "out")
    assert cfg_a == cfg_b and names_a == names_b  # same content; names never hold the absolute location
    assert names_a["scans"]["scan0"]["name"] == "scan0"
    rel_names = portable_config(plan, {**ctx, "scans": {"scan0": "a/scan0"}}, tmp_path / "out")[1]
    assert rel_names["scans"]["scan0"]["name"] == "a/scan0"  # a relative path is kept as given
    (b / "mesh.obj").write_text("v 0 0 1\n")  # one vertex moved: a different input
    folder_digest.cache_clear()
    cfg_c, _ = portable_config(plan, {**ctx, "scans": {"scan0": str(b)}}, tmp_path / "out")
    assert cfg_c != cfg_a


def test_card_header_and_split_tables_agree_with_the_manifest(builtin_library, tmp_path):
    out = tmp_path / "card"
    _pairs(builtin_library, out)
    text = (out / "README.md").read_text()
    assert text.startswith("---\n")
    header = yaml.safe_load(text.split("---\n")[1])
    rows = read_table(out / "manifest.parquet").to_pylist()
    per_split = Counter(r["split"] for r in rows)
    assert header["license"] == "cc0-1.0"  # the bundled Poly Haven maps; the analytic source has no other input
    assert header["size_categories"] == ["n<1K"] and header["task_categories"] == ["image-to-image"]
    assert {s["name"]: s["num_examples"] for s in header["dataset_info"]["splits"]} == {"train": per_split["train"], "eval": per_split["eval"]}
    assert len({r["subject"] for r in rows if r["split"] == "eval"}) == 1  # round(0.2 · 5) subjects
    assert [s["input"] for s in header["sources"]] == ["hdri_library"]
    assert header["sources"][0]["sha256"] == folder_digest(str(builtin_library), "library")
    for split in ("train", "eval"):
        section = text.split(f"### {split}\n")[1].split("###")[0]
        line = next(ln for ln in section.splitlines() if ln.startswith("| analytic |"))
        cells = [c.strip() for c in line.strip("|").split("|")]
        mine = [r for r in rows if r["split"] == split]
        assert int(cells[1]) == len(mine) and int(cells[2]) == len({r["subject"] for r in mine})


@pytest.mark.parametrize("n,label", [(0, "n<1K"), (999, "n<1K"), (1000, "1K<n<10K"), (250_000, "100K<n<1M")])
def test_size_category(n, label):
    from datagen.pairs.manifest import size_category

    assert size_category(n) == label
