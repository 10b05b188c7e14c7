"""Manifests core: atomic writes, metadata, relative paths that never escape the root."""

from __future__ import annotations

import os

import pyarrow as pa
import pyarrow.parquet as pq
import pytest

from manifests import (
    ManifestError,
    atomic_path,
    config_hash,
    read_table,
    read_table_metadata,
    resolve_inside,
    sha256_bytes,
    sha256_file,
    write_table,
)


def test_round_trip_with_metadata(tmp_path):
    (tmp_path / "img").mkdir()
    (tmp_path / "img" / "a.png").write_bytes(b"x")
    rows = [{"sample_id": "s0", "image_path": "img/a.png", "sha256": sha256_file(tmp_path / "img" / "a.png")}]
    cfg = {"seed": 3, "spp": 16}
    write_table(tmp_path / "m.parquet", rows, kind="pairs", schema_version=2, config=cfg)
    meta = read_table_metadata(tmp_path / "m.parquet")
    assert meta == {"kind": "pairs", "schema_version": 2, "config_hash": config_hash(cfg), "config": cfg}
    assert read_table(tmp_path / "m.parquet", kind="pairs").to_pylist() == rows
    with pytest.raises(ManifestError, match="expected a 'hdri_library' table"):
        read_table(tmp_path / "m.parquet", kind="hdri_library")
    with pytest.raises(ManifestError, match="newer than this toolkit"):
        read_table(tmp_path / "m.parquet", max_schema_version=1)


@pytest.mark.parametrize("bad", ["../outside.png", "/etc/passwd", "img/../../x.png"])
def test_paths_outside_the_root_are_rejected_on_write_and_read(tmp_path, bad):
    with pytest.raises(ManifestError):
        write_table(tmp_path / "m.parquet", [{"image_path": bad}], kind="pairs", schema_version=1)
    # a table crafted by someone else is rejected on read
    table = pa.table({"image_path": [bad]}).replace_schema_metadata(
        {
            b"opendelight.kind": b"pairs",
            b"opendelight.schema_version": b"1",
            b"opendelight.config_hash": b"x",
            b"opendelight.config": b"null",
        }
    )
    pq.write_table(table, tmp_path / "crafted.parquet")
    with pytest.raises(ManifestError):
        read_table(tmp_path / "crafted.parquet")


def test_symlink_escaping_the_root_is_rejected(tmp_path):
    root = tmp_path / "root"
    root.mkdir()
    (tmp_path / "secret").write_text("s")
    os.symlink(tmp_path / "secret", root / "link")
    with pytest.raises(ManifestError):
        resolve_inside(root, "link")


def test_atomic_path_leaves_nothing_on_failure(tmp_path):
    target = tmp_path / "out.bin"
    target.write_bytes(b"old")
    with pytest.raises(RuntimeError):
        with atomic_path(target) as tmp:
            tmp.write_bytes(b"half")
            raise RuntimeError("crash")
    assert target.read_bytes() == b"old"
    assert sorted(p.name for p in tmp_path.iterdir()) == ["out.bin"]


def test_hashes_agree():
    assert sha256_bytes(b"abc") == "ba7816bf8f01cfea414140de5dae2223b00361a396177a9cb410ff61f20015ad"
