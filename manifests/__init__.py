"""Versioned, hashed, relative-path Parquet manifests shared by every stage."""

from manifests.files import atomic_write, atomic_path, sha256_file, sha256_bytes, canonical_json, config_hash
from manifests.tables import (
    ManifestError,
    write_table,
    read_table,
    read_table_metadata,
    resolve_inside,
    relative_to_root,
)

__all__ = [
    "atomic_write",
    "atomic_path",
    "sha256_file",
    "sha256_bytes",
    "canonical_json",
    "config_hash",
    "ManifestError",
    "write_table",
    "read_table",
    "read_table_metadata",
    "resolve_inside",
    "relative_to_root",
]
