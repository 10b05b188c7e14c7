"""Streaming shards: `datagen manifest export DIR --format webdataset` read back by the `webdataset` package,
by Hugging Face `datasets` and by a plain tar reader; every member's sha256 is the manifest's."""

from __future__ import annotations

import hashlib
import json
import tarfile
from collections import defaultdict

import pytest

from datagen.cli import main as datagen_main
from manifests import read_table, sha256_file

KINDS = ("image", "albedo", "mask", "normal")


@pytest.fixture(scope="module")
def exported(builtin_library, tmp_path_factory):
    root = tmp_path_factory.mktemp("wds")
    out = root / "pairs"
    args = ["-q", "pairs", "analytic", "--hdri", str(builtin_library), "--out", str(out), "--subjects", "3",
            "--per-view", "1", "--resolution", "16", "--no-progress"]  # fmt: skip
    assert datagen_main(args) == 0
    assert datagen_main(["-q", "manifest", "export", str(out), "--format", "webdataset", "--shard-size", "5"]) == 0
    rows = {r["sample_id"]: r for r in read_table(out / "manifest.parquet").to_pylist()}
    return out, rows


def _sha(data: bytes) -> str:
    return hashlib.sha256(data).hexdigest()


def _check_sample(rows, key: str, members: dict[str, bytes], row: dict) -> None:
    assert row == rows[row["sample_id"]]  # the json member is the manifest row
    assert key == row["sample_id"]  # analytic ids have no dots: the key is the id
    for kind in KINDS:
        if row[f"{kind}_path"] is None:
            assert f"{kind}.png" not in members
        else:
            assert _sha(members[f"{kind}.png"]) == row[f"{kind}_sha256"]


def test_webdataset_package_streams_every_sample_back(exported):
    import webdataset as wds

    out, rows = exported
    shards = sorted(str(p) for p in (out / "webdataset").glob("*.tar"))
    seen = []
    for sample in wds.WebDataset(shards, shardshuffle=False):
        row = json.loads(sample["json"])
        _check_sample(rows, sample["__key__"], {k: v for k, v in sample.items() if k.endswith(".png")}, row)
        seen.append(row["sample_id"])
    assert sorted(seen) == sorted(rows)


def test_hugging_face_datasets_streams_every_sample_back(exported, monkeypatch):
    datasets = pytest.importorskip("datasets")
    monkeypatch.setenv("HF_HUB_OFFLINE", "1")
    monkeypatch.setenv("HF_DATASETS_OFFLINE", "1")
    out, rows = exported
    files = {s: sorted(str(p) for p in (out / "webdataset").glob(f"{s}-*.tar")) for s in ("train", "eval")}
    seen = []
    for split, data_files in files.items():
        ds = datasets.load_dataset("webdataset", data_files={split: data_files}, split=split, streaming=True)
        for column in ("image.png", "albedo.png", "mask.png"):
            ds = ds.cast_column(column, datasets.Image(decode=False))
        for sample in ds:
            row = sample["json"]
            assert row["split"] == split
            members = {c: sample[c]["bytes"] for c in ("image.png", "albedo.png", "mask.png")}
            assert all(_sha(members[f"{k}.png"]) == row[f"{k}_sha256"] for k in ("image", "albedo", "mask"))
            assert row["image_sha256"] == rows[row["sample_id"]]["image_sha256"]
            seen.append(row["sample_id"])
    assert sorted(seen) == sorted(rows)


def test_plain_tar_reader_index_and_determinism(exported):
    out, rows = exported
    index = json.loads((out / "webdataset" / "shards.json").read_text())
    assert index["samples"] == len(rows)
    per_split = defaultdict(int)
    for shard in index["shards"]:
        path = out / "webdataset" / shard["name"]
        assert sha256_file(path) == shard["sha256"]
        with tarfile.open(path) as tar:
            names = tar.getnames()
            groups: dict[str, dict[str, bytes]] = defaultdict(dict)
            for m in tar.getmembers():
                key, ext = m.name.split(".", 1)
                groups[key][ext] = tar.extractfile(m).read()
                assert m.mtime == 0 and m.uid == 0
        runs = [k for i, k in enumerate(n.split(".", 1)[0] for n in names) if i == 0 or names[i - 1].split(".", 1)[0] != k]
        assert len(runs) == len(set(runs))  # one key's members are consecutive
        assert len(groups) == shard["samples"] <= 5
        for key, members in groups.items():
            row = json.loads(members.pop("json"))
            assert row["split"] == shard["split"]
            _check_sample(rows, key, members, row)
        per_split[shard["split"]] += shard["samples"]
    assert dict(per_split) == {s: sum(r["split"] == s for r in rows.values()) for s in ("eval", "train")}
    before = {p.name: p.read_bytes() for p in (out / "webdataset").iterdir()}
    assert datagen_main(["-q", "manifest", "export", str(out), "--shard-size", "5"]) == 0
    assert {p.name: p.read_bytes() for p in (out / "webdataset").iterdir()} == before
    # another shard size replaces the shards, leaving no stale tar behind
    assert datagen_main(["-q", "manifest", "export", str(out), "--shard-size", "100"]) == 0
    assert sorted(p.name for p in (out / "webdataset").glob("*.tar")) == ["eval-000000.tar", "train-000000.tar"]
