"""The pair-manifest schema and its one reader, shared by the writer (``datagen.pairs.manifest``) and every
consumer (``manifests.torch``, ``datagen eval``).

A pair manifest is ``ROOT/manifest.parquet`` (kind ``pairs``) with one row per sample; every
``<kind>_path``/``<kind>_sha256`` column pair is relative to ROOT, the folder holding the manifest.
Colour files: ``image``/``albedo`` are sRGB-encoded PNGs, ``image_exr``/``albedo_exr`` linear EXRs; ``mask``
is a grey PNG in [0, 1] (the skin mask times coverage); ``head_mask`` the whole-head matte (OLAT); ``face_mask``
the face region in the paper's ``align_mask_face`` convention (``datagen.paper_masks``; scan and OLAT pairs).
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import Callable

import numpy as np
import pyarrow as pa

from manifests.tables import ManifestError, read_table, resolve_inside

MANIFEST_NAME = "manifest.parquet"
MANIFEST_KIND = "pairs"
SCHEMA_VERSION = 1
SOURCE_INDEX = {"scan": 0, "olat": 1, "analytic": 0}  # the paper's source-aware tokens: scan = 0, olat = 1
FILE_NAMES = (
    "image",
    "albedo",
    "mask",
    "image_exr",
    "albedo_exr",
    "normal",
    "shadow_mask",
    "raw_image",
    "raw_albedo",
    "raw_mask",
    "head_mask",  # whole-head matte (OLAT; the paper's align_mask)
    "face_mask",  # face region in the paper's align_mask_face convention (scan, OLAT)
)
OPTIONAL_KINDS = ("face_mask",)  # file kinds added within schema 1: older manifests lack their columns
READ_KINDS = ("image", "albedo", "mask", "image_exr", "albedo_exr")  # what a consumer reads of a row
NEEDED_KINDS = ("image", "albedo", "mask")  # a row without one of these cannot be consumed
COLOURS = ("linear", "srgb")

_FIELDS: list[tuple[str, pa.DataType]] = [
    ("sample_id", pa.string()),
    ("plan_index", pa.int64()),
    ("source", pa.string()),
    ("source_index", pa.int8()),
    ("subject", pa.string()),
    ("view", pa.string()),
    ("pitch_deg", pa.float64()),
    ("yaw_deg", pa.float64()),
    ("split", pa.string()),
    ("hdri_id", pa.string()),
    ("hdri_class", pa.string()),
    ("env_to_world", pa.list_(pa.float64(), 9)),
    ("exposure", pa.float64()),
    ("renderer", pa.string()),
    ("spp", pa.int32()),
    ("seed", pa.int64()),
    ("resolution_px", pa.int32()),
    ("alignment", pa.list_(pa.float64(), 9)),
    ("landmarks", pa.list_(pa.float64())),
]
for _name in FILE_NAMES:
    _FIELDS += [(f"{_name}_path", pa.string()), (f"{_name}_sha256", pa.string())]
SCHEMA = pa.schema(_FIELDS)
REQUIRED = ("sample_id", "source", "subject", "split", "hdri_id", "env_to_world", "exposure", "image_path", "albedo_path")


@dataclass(frozen=True)
class ManifestSource:
    """One manifest to read, with optional overrides of the ``source``/``source_index`` of all its rows.

    ``path`` is a ``manifest.parquet`` file or the dataset folder holding it. Overriding lets, e.g., a
    second analytic set stand in for the OLAT source; ``source_index`` defaults to the index of ``source``.
    """

    path: str
    source: str | None = None
    source_index: int | None = None


@dataclass(frozen=True)
class PairRecord:
    """What a consumer keeps of one manifest row: absolute file paths and their sha256 (plain data, picklable)."""

    sample_id: str
    source: str
    source_index: int
    split: str
    subject: str
    manifest: str
    files: tuple[tuple[str, str, str | None], ...]  # (kind, absolute path, sha256) for image, albedo, mask, *_exr

    def file(self, kind: str) -> tuple[str, str | None] | None:
        for k, path, sha in self.files:
            if k == kind:
                return path, sha
        return None


def manifest_file(path: str | Path) -> Path:
    """``path`` itself when it is a file, else ``path/manifest.parquet``."""
    p = Path(path)
    return p / MANIFEST_NAME if p.is_dir() else p


def read_pair_records(spec: str | Path | ManifestSource) -> list[PairRecord]:
    """The rows of one pairs manifest as :class:`PairRecord` (paths checked to stay inside its root)."""
    if not isinstance(spec, ManifestSource):
        spec = ManifestSource(str(spec))
    mpath = manifest_file(spec.path)
    table = read_table(mpath, kind=MANIFEST_KIND, max_schema_version=SCHEMA_VERSION)
    root = mpath.parent
    needed = ("sample_id", "source", "split", *(f"{k}_path" for k in NEEDED_KINDS))
    missing = [c for c in needed if c not in table.column_names]
    if missing:
        raise ManifestError(f"{mpath}: missing column(s) {missing}; regenerate it with `datagen pairs`")
    if spec.source_index is not None:
        override_index: int | None = int(spec.source_index)
    elif spec.source is not None:
        if spec.source not in SOURCE_INDEX:
            raise ManifestError(f"{mpath}: unknown source {spec.source!r}; give source_index explicitly")
        override_index = SOURCE_INDEX[spec.source]
    else:
        override_index = None
    records = []
    for row in table.to_pylist():
        files = []
        for kind in READ_KINDS:
            rel = row.get(f"{kind}_path")
            if rel:
                files.append((kind, str(resolve_inside(root, rel)), row.get(f"{kind}_sha256")))
            elif kind in NEEDED_KINDS:
                raise ManifestError(f"{mpath}: sample {row['sample_id']} has no {kind} file; regenerate the sample")
        source = spec.source if spec.source is not None else row["source"]
        if override_index is not None:
            index = override_index
        elif row.get("source_index") is not None:
            index = int(row["source_index"])
        else:
            index = SOURCE_INDEX[source]
        records.append(
            PairRecord(
                sample_id=row["sample_id"],
                source=source,
                source_index=index,
                split=row["split"],
                subject=row.get("subject") or "",
                manifest=str(mpath),
                files=tuple(files),
            )
        )
    return records


PathCheck = Callable[[PairRecord, str], Path]


def record_path(record: PairRecord, kind: str) -> Path:
    """The absolute path of ``kind`` of ``record`` (no hash check)."""
    entry = record.file(kind)
    if entry is None:
        raise ManifestError(f"sample {record.sample_id} of {record.manifest} has no {kind} file")
    return Path(entry[0])


def read_colour(record: PairRecord, kind: str, colour: str = "linear", *, prefer_exr: bool = True,
                path_of: PathCheck = record_path) -> np.ndarray:
    """``image`` or ``albedo`` of ``record`` as (H, W, 3) float32.

    ``colour="linear"``: the ``<kind>_exr`` file when the row has one and ``prefer_exr``, else the sRGB PNG
    decoded; ``colour="srgb"``: the PNG's sRGB-encoded values. ``path_of`` resolves (and may hash-check) a file.
    """
    from manifests.imageio import read_exr, read_png, srgb_decode

    if colour not in COLOURS:
        raise ValueError(f"colour must be one of {COLOURS}, got {colour!r}")
    if colour == "linear" and prefer_exr and record.file(f"{kind}_exr") is not None:
        return read_exr(path_of(record, f"{kind}_exr"))
    path = path_of(record, kind)
    img = read_png(path)
    if img.ndim != 3 or img.shape[2] != 3:
        raise ManifestError(f"{path}: expected an RGB image, got shape {img.shape}")
    return srgb_decode(img) if colour == "linear" else img


def read_mask(record: PairRecord, *, path_of: PathCheck = record_path) -> np.ndarray:
    """The mask of ``record`` as (H, W) float32 in [0, 1]; a 3-channel mask must be grey."""
    from manifests.imageio import read_png

    path = path_of(record, "mask")
    m = read_png(path)
    if m.ndim == 3:
        if not np.allclose(m, m[..., :1]):
            raise ManifestError(f"{path}: a mask must be single-channel (or grey), got {m.shape[2]} differing channels")
        m = m[..., 0]
    return np.asarray(m, dtype=np.float32)
