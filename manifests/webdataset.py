"""Streaming shards: a pair manifest as WebDataset tar files.

``export_webdataset(root, out, shard_size)`` writes ``out/{split}-{k:06d}.tar`` (``split`` = train / eval), each
holding up to ``shard_size`` samples in manifest order. One sample is one key (its ``sample_id``, with any
``.`` replaced by ``_``: WebDataset splits a member name at its first dot) and the members
``KEY.image.png``, ``KEY.albedo.png``, ``KEY.mask.png``, ``KEY.normal.png`` (when the sample has one) and
``KEY.json`` (the manifest row, with the real ``sample_id``). Members are the sample files' bytes unchanged,
so their sha256 is the manifest's. Readable by the ``webdataset`` package, by Hugging Face ``datasets``
(``load_dataset("webdataset", data_files=...)``) and by any tar reader.

Tars are deterministic (sorted members, mtime 0, uid/gid 0, no user names) and written atomically; beside
them ``out/shards.json`` lists every shard with its sample count and sha256.
"""

from __future__ import annotations

import io
import json
import os
import tarfile
from pathlib import Path
from typing import Any, Sequence

from manifests.files import atomic_path, atomic_write, canonical_json, sha256_file
from manifests.pairs import MANIFEST_NAME
from manifests.tables import read_table, resolve_inside

MEMBER_KINDS = ("image", "albedo", "mask", "normal")
INDEX_NAME = "shards.json"


def sample_key(sample_id: str) -> str:
    """The WebDataset key of a sample: its id without dots (the first dot of a member name ends the key)."""
    key = sample_id.replace(".", "_")
    if not key or "/" in key:
        raise ValueError(f"sample id {sample_id!r} cannot be a WebDataset key")
    return key


def _add(tar: tarfile.TarFile, name: str, data: bytes) -> None:
    info = tarfile.TarInfo(name)
    info.size = len(data)
    info.mtime = 0
    info.mode = 0o644
    info.uid = info.gid = 0
    info.uname = info.gname = ""
    tar.addfile(info, io.BytesIO(data))


def write_shard(path: Path, root: Path, rows: Sequence[dict[str, Any]]) -> str:
    """Write one tar of ``rows`` (manifest rows of ``root``); returns its sha256."""
    with atomic_path(path) as tmp, tarfile.open(tmp, "w", format=tarfile.GNU_FORMAT) as tar:
        for row in rows:
            key = sample_key(row["sample_id"])
            for kind in MEMBER_KINDS:
                rel = row.get(f"{kind}_path")
                if rel:
                    _add(tar, f"{key}.{kind}.png", resolve_inside(root, rel).read_bytes())
            _add(tar, f"{key}.json", canonical_json(row).encode())
    return sha256_file(path)


def export_webdataset(root: str | os.PathLike[str], out: str | os.PathLike[str], shard_size: int, manifest_name: str = MANIFEST_NAME) -> dict[str, Any]:
    """Write the shards of ``root/manifest_name`` into ``out``; returns the index written to ``out/shards.json``."""
    if shard_size < 1:
        raise ValueError("--shard-size must be >= 1")
    root, out = Path(root), Path(out)
    rows = read_table(root / manifest_name, kind="pairs").to_pylist()
    keys = [sample_key(r["sample_id"]) for r in rows]
    if len(set(keys)) != len(keys):
        raise ValueError("two sample ids map to the same WebDataset key")
    shards = []
    for split in sorted({r["split"] for r in rows}):
        mine = [r for r in rows if r["split"] == split]
        for k in range(0, len(mine), shard_size):
            name = f"{split}-{k // shard_size:06d}.tar"
            chunk = mine[k : k + shard_size]
            sha = write_shard(out / name, root, chunk)
            shards.append({"name": name, "split": split, "samples": len(chunk), "sha256": sha, "first": chunk[0]["sample_id"]})
    written = {s["name"] for s in shards}
    for stale in out.glob("*-[0-9][0-9][0-9][0-9][0-9][0-9].tar"):  # an earlier export with other sizes
        if stale.name not in written:
            stale.unlink()
    index = {"manifest": manifest_name, "shard_size": shard_size, "samples": len(rows), "shards": shards}
    atomic_write(out / INDEX_NAME, json.dumps(index, indent=1, sort_keys=True) + "\n")
    return index
