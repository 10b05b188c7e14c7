"""Versioned, hashed, relative-path Parquet manifests shared by every stage."""

from manifests.files import (
    atomic_path,
    atomic_write,
    canonical_json,
    config_hash,
    link_or_copy,
    sha256_bytes,
    sha256_file,
)
from manifests.tables import (
    ManifestError,
    read_table,
    read_table_metadata,
    relative_to_root,
    resolve_inside,
    write_table,
)

__all__ = [
    "atomic_write",
    "atomic_path",
    "link_or_copy",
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
