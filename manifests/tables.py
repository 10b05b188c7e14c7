"""Parquet tables with a schema version, a config hash and root-relative paths.

Conventions enforced here (and nowhere else):
- a column named ``path`` or ending in ``_path`` holds POSIX paths relative to the
  table's root (by default the folder holding the table); absolute paths and
  paths that escape the root are rejected on write *and* on read;
- metadata keys ``opendelight.kind``, ``opendelight.schema_version``,
  ``opendelight.config_hash`` and ``opendelight.config`` (canonical JSON);
- the file is written to a temporary name and renamed into place.
"""

from __future__ import annotations

import json
import os
from pathlib import Path, PurePosixPath
from typing import Any, Iterable, Mapping

import pyarrow as pa
import pyarrow.parquet as pq

from manifests.files import atomic_path, canonical_json, config_hash

META_PREFIX = "opendelight."


class ManifestError(ValueError):
    """A manifest that is malformed, of the wrong kind or version, or points outside its root."""


def is_path_column(name: str) -> bool:
    return name == "path" or name.endswith("_path")


def relative_to_root(path: str | os.PathLike[str], root: str | os.PathLike[str]) -> str:
    """POSIX path of ``path`` relative to ``root``; raises if it lies outside."""
    p = Path(path).resolve()
    r = Path(root).resolve()
    try:
        rel = p.relative_to(r)
    except ValueError as exc:
        raise ManifestError(f"{p} is outside the dataset root {r}") from exc
    return rel.as_posix()


def resolve_inside(root: str | os.PathLike[str], rel: str) -> Path:
    """Join a manifest path onto its root, rejecting absolute or escaping paths."""
    pure = PurePosixPath(rel)
    if pure.is_absolute() or rel.startswith("\\") or (len(rel) > 1 and rel[1] == ":"):
        raise ManifestError(f"manifest path {rel!r} is absolute; manifests hold root-relative paths only")
    root_resolved = Path(root).resolve()
    full = (root_resolved / Path(*pure.parts)).resolve() if pure.parts else root_resolved
    if full != root_resolved and root_resolved not in full.parents:
        raise ManifestError(f"manifest path {rel!r} escapes the dataset root {root_resolved}")
    return full


def _check_paths(table: pa.Table, root: Path, source: str) -> None:
    for name in table.column_names:
        if not is_path_column(name):
            continue
        for value in table.column(name).to_pylist():
            if value is None or value == "":
                continue
            if not isinstance(value, str):
                raise ManifestError(f"{source}: column {name!r} must hold strings, got {type(value).__name__}")
            resolve_inside(root, value)


def write_table(
    path: str | os.PathLike[str],
    rows: pa.Table | Iterable[Mapping[str, Any]],
    *,
    kind: str,
    schema_version: int,
    config: Any = None,
    schema: pa.Schema | None = None,
    root: str | os.PathLike[str] | None = None,
) -> pa.Table:
    """Atomically write ``rows`` as Parquet with versioned metadata; return the table written."""
    out = Path(path)
    root_dir = Path(root) if root is not None else out.parent
    if isinstance(rows, pa.Table):
        table = rows if schema is None else rows.cast(schema)
    else:
        rows = list(rows)
        table = pa.Table.from_pylist(rows, schema=schema) if (rows or schema is not None) else pa.table({})
    _check_paths(table, root_dir, str(out))
    meta = dict(table.schema.metadata or {})
    meta.update(
        {
            f"{META_PREFIX}kind".encode(): kind.encode(),
            f"{META_PREFIX}schema_version".encode(): str(int(schema_version)).encode(),
            f"{META_PREFIX}config_hash".encode(): config_hash(config).encode(),
            f"{META_PREFIX}config".encode(): canonical_json(config).encode(),
        }
    )
    table = table.replace_schema_metadata(meta)
    with atomic_path(out) as tmp:
        # Fixed writer options so identical inputs give identical bytes.
        pq.write_table(table, tmp, compression="zstd", write_statistics=False, store_schema=True)
    return table


def read_table_metadata(path: str | os.PathLike[str]) -> dict[str, Any]:
    """The opendelight metadata of a table: kind, schema_version, config_hash, config."""
    try:
        schema = pq.read_schema(path)
    except (pa.ArrowException, OSError) as exc:
        raise ManifestError(f"{path}: not a readable Parquet table ({type(exc).__name__}); regenerate it") from None
    meta = {k.decode(): v.decode() for k, v in (schema.metadata or {}).items()}
    if f"{META_PREFIX}kind" not in meta:
        raise ManifestError(f"{path}: not an opendelight table (no {META_PREFIX}kind metadata)")
    return {
        "kind": meta[f"{META_PREFIX}kind"],
        "schema_version": int(meta[f"{META_PREFIX}schema_version"]),
        "config_hash": meta[f"{META_PREFIX}config_hash"],
        "config": json.loads(meta[f"{META_PREFIX}config"]),
    }


def read_table(
    path: str | os.PathLike[str],
    *,
    kind: str | None = None,
    max_schema_version: int | None = None,
    root: str | os.PathLike[str] | None = None,
) -> pa.Table:
    """Read a table, checking its kind, version and that every path stays inside ``root``."""
    src = Path(path)
    if not src.is_file():
        raise ManifestError(f"{src}: no such manifest")
    meta = read_table_metadata(src)
    if kind is not None and meta["kind"] != kind:
        raise ManifestError(f"{src}: expected a {kind!r} table, found {meta['kind']!r}")
    if max_schema_version is not None and meta["schema_version"] > max_schema_version:
        raise ManifestError(
            f"{src}: schema version {meta['schema_version']} is newer than this toolkit reads "
            f"({max_schema_version}); upgrade opendelight-datagen"
        )
    try:
        table = pq.read_table(src)
    except (pa.ArrowException, OSError) as exc:
        raise ManifestError(f"{src}: not a readable Parquet table ({type(exc).__name__}); regenerate it") from None
    _check_paths(table, Path(root) if root is not None else src.parent, str(src))
    return table
