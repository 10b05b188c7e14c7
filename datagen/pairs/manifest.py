"""The dataset manifest of a pair run: one row per sample, plus card and contact sheet.

Rows follow plan order; every file column pair ``<name>_path``/``<name>_sha256`` is
relative to the dataset root (the folder holding the manifest). ``verify`` re-hashes
every file; ``merge`` joins shard manifests of one plan.
"""

from __future__ import annotations

import importlib.metadata
import json
import logging
from collections import Counter
from pathlib import Path
from typing import Any, Sequence

import numpy as np
import pyarrow as pa

from datagen.pairs.engine import is_done, read_record
from datagen.pairs.plan import WorkItem
from manifests import (
    ManifestError,
    atomic_write,
    read_table,
    read_table_metadata,
    resolve_inside,
    sha256_file,
    write_table,
)
from manifests.pairs import FILE_NAMES, MANIFEST_KIND, MANIFEST_NAME, REQUIRED, SCHEMA, SCHEMA_VERSION, SOURCE_INDEX

log = logging.getLogger(__name__)

def row_of(record: dict[str, Any]) -> dict[str, Any]:
    item = record["item"]
    row: dict[str, Any] = {
        "sample_id": item["sample_id"],
        "plan_index": item["index"],
        "source": item["source"],
        "source_index": SOURCE_INDEX[item["source"]],
        "subject": item["subject"],
        "view": item["view"],
        "pitch_deg": item["pitch_deg"],
        "yaw_deg": item["yaw_deg"],
        "split": item["split"],
        "hdri_id": item["hdri"]["hdri_id"],
        "hdri_class": item["hdri"]["hdri_class"],
        "env_to_world": item["hdri"]["env_to_world"],
        "exposure": item["hdri"]["exposure"],
        "renderer": item["renderer"],
        "spp": item["spp"],
        "seed": item["seed"],
        "resolution_px": item["resolution_px"],
        "alignment": record.get("alignment"),
        "landmarks": None if record.get("landmarks") is None else np.asarray(record["landmarks"], float).reshape(-1).tolist(),
    }
    for name in FILE_NAMES:
        f = record["files"].get(name)
        row[f"{name}_path"] = f["path"] if f else None
        row[f"{name}_sha256"] = f["sha256"] if f else None
    unknown = set(record["files"]) - set(FILE_NAMES)
    if unknown:
        raise ManifestError(f"sample {item['sample_id']}: unknown output file kinds {sorted(unknown)}")
    return row


def write_manifest(out_dir: Path, items: Sequence[WorkItem], config: dict[str, Any], name: str = MANIFEST_NAME) -> Path:
    """Write the manifest of every published item of ``items`` (plan order)."""
    rows = [row_of(read_record(out_dir, i.sample_id)) for i in items if is_done(out_dir, i.sample_id)]
    path = out_dir / name
    write_table(path, rows, kind=MANIFEST_KIND, schema_version=SCHEMA_VERSION, config=config, schema=SCHEMA)
    return path


def toolkit_versions() -> dict[str, str]:
    versions = {}
    for dist in ("opendelight-datagen", "bpy", "mitsuba", "torch", "numpy"):
        try:
            versions[dist] = importlib.metadata.version(dist)
        except importlib.metadata.PackageNotFoundError:
            versions[dist] = "not installed"
    return versions


def size_category(n: int) -> str:
    """The Hugging Face dataset-card size category of ``n`` samples."""
    for limit, label in ((1_000, "n<1K"), (10_000, "1K<n<10K"), (100_000, "10K<n<100K"), (1_000_000, "100K<n<1M"), (10_000_000, "1M<n<10M")):
        if n < limit:
            return label
    return "n>10M"


def card_licence(licences: Sequence[str]) -> str:
    """``cc0-1.0`` when every input is CC0, else ``other`` (the card lists each input's licence)."""
    return "cc0-1.0" if licences and all("cc0" in lic.lower() for lic in licences) else "other"


def input_rows(sources: dict[str, Any]) -> list[dict[str, str]]:
    """The inputs of ``datagen.pairs.portable.portable_config``'s names, flat: input, name, sha256."""
    out = []
    for key, value in sorted(sources.items()):
        for sub, v in (value.items() if "sha256" not in value else [(None, value)]):
            out.append({"input": key if sub is None else f"{key}/{sub}", "name": v["name"], "sha256": v["sha256"]})
    return out


def card_header(rows: Sequence[dict[str, Any]], licences: Sequence[str], sources: dict[str, Any]) -> list[str]:
    """The dataset-card YAML header (Hugging Face keys; values written as JSON, which is YAML)."""
    per_split = Counter(r["split"] for r in rows)
    inputs = input_rows(sources)
    fields: dict[str, Any] = {
        "license": card_licence(licences),
        "pretty_name": "OpenDelight training pairs",
        "size_categories": [size_category(len(rows))],
        "task_categories": ["image-to-image"],
        "tags": ["portrait-delighting", "albedo-estimation", "inverse-rendering", "synthetic"],
        "source_datasets": sorted({r["source"] for r in rows}),
        "sources": inputs,
        "dataset_info": {"splits": [{"name": s, "num_examples": per_split.get(s, 0)} for s in ("train", "eval")]},
    }
    return ["---"] + [f"{k}: {json.dumps(v, sort_keys=True)}" for k, v in fields.items()] + ["---", ""]


def split_tables(rows: Sequence[dict[str, Any]]) -> list[str]:
    """One table per split: per source, samples, subjects, HDRIs and HDRI classes."""
    lines: list[str] = []
    for split in ("train", "eval"):
        mine = [r for r in rows if r["split"] == split]
        lines += [f"### {split}", ""]
        if not mine:
            lines += ["No samples.", ""]
            continue
        lines += ["| source | samples | subjects | HDRIs | high | med | low |", "|---|---|---|---|---|---|---|"]
        for source in sorted({r["source"] for r in mine}):
            rs = [r for r in mine if r["source"] == source]
            classes = Counter(r["hdri_class"] for r in rs)
            lines.append(
                f"| {source} | {len(rs)} | {len({r['subject'] for r in rs})} | {len({r['hdri_id'] for r in rs})} | "
                + " | ".join(f"{classes.get(c, 0) / len(rs):.0%}" for c in ("high", "med", "low"))
                + " |"
            )
        lines.append("")
    return lines


def write_card(
    out_dir: Path,
    manifest_path: Path,
    config: dict[str, Any],
    licences: Sequence[str],
    failures: Sequence[str],
    warnings: Sequence[str] = (),
    sources: dict[str, Any] | None = None,
) -> Path:
    """A Markdown dataset card: YAML header, per-split tables, inputs, configuration, versions, licences.
    ``sources`` are the inputs' names and digests (``datagen.pairs.portable``); no absolute path is written."""
    rows = read_table(manifest_path, kind=MANIFEST_KIND).to_pylist()
    lines = card_header(rows, licences, sources or {})
    lines += ["# Training pairs", "", f"{len(rows)} samples; manifest `{manifest_path.name}`.", ""]
    lines += [f"**Warning:** {w}" for w in warnings] + ([""] if warnings else [])
    if failures:
        lines += [f"**{len(failures)} items failed** (see `failures/`): " + ", ".join(sorted(failures)[:20]), ""]
    lines += ["## Splits", ""] + split_tables(rows)
    lines += ["## Inputs", "", "| input | name | sha256 |", "|---|---|---|"]
    lines += [f"| {i['input']} | `{i['name']}` | `{i['sha256'][:16]}` |" for i in input_rows(sources or {})]
    lines += ["", "## Configuration", "", "```json", json.dumps(config, indent=2, sort_keys=True), "```", ""]
    lines += ["## Versions", ""] + [f"- {k}: {v}" for k, v in toolkit_versions().items()] + [""]
    lines += ["## Licences of the inputs", ""] + [f"- {lic}" for lic in sorted(set(licences))] + [""]
    lines += [
        "## Files",
        "",
        "Images are sRGB-encoded PNGs of linear renders (no tone curve); albedo is the exact diffuse albedo; "
        "`mask` is the skin mask times coverage. Conventions: docs/conventions.md of opendelight-datagen.",
        "",
    ]
    path = out_dir / "README.md"
    atomic_write(path, "\n".join(lines))
    return path


def write_pairs_contact_sheet(out_dir: Path, manifest_path: Path, max_samples: int = 12) -> Path:
    """image | albedo | mask triplets of the first samples, labelled."""
    from manifests.imageio import read_png, srgb_decode
    from manifests.preview import write_contact_sheet

    rows = read_table(manifest_path, kind=MANIFEST_KIND).to_pylist()
    step = max(1, len(rows) // max_samples)
    tiles, labels = [], []
    for r in rows[::step][:max_samples]:
        for kind in ("image", "albedo", "mask"):
            img = read_png(resolve_inside(out_dir, r[f"{kind}_path"]))
            lin = srgb_decode(img) if kind != "mask" else img
            if lin.ndim == 2:
                lin = np.repeat(lin[..., None], 3, axis=2)
            tiles.append(_fit(lin, 160))
            labels.append([f"{r['subject']} {kind}", f"{r['hdri_id']} {r['hdri_class']}" if kind == "image" else r["split"]])
    path = out_dir / "contact_sheet.png"
    write_contact_sheet(path, tiles, labels, columns=6, normalise=False)
    return path


def _fit(img: np.ndarray, size: int) -> np.ndarray:
    import cv2

    return cv2.resize(img, (size, size), interpolation=cv2.INTER_AREA)


# --------------------------------------------------------------------------- verify / merge / stats


def verify(out_dir: str | Path, name: str = MANIFEST_NAME) -> list[str]:
    """Re-hash every referenced file and check the schema; returns the problems found."""
    root = Path(out_dir)
    path = root / name
    table = read_table(path, kind=MANIFEST_KIND, max_schema_version=SCHEMA_VERSION)
    problems = [f"missing column {c}" for c in REQUIRED if c not in table.column_names]
    missing_schema = [f.name for f in SCHEMA if f.name not in table.column_names]
    problems += [f"missing column {c}" for c in missing_schema if c not in REQUIRED]
    rows = table.to_pylist()
    ids = [r["sample_id"] for r in rows]
    if len(set(ids)) != len(ids):
        problems.append("duplicate sample ids")
    for r in rows:
        for kind in FILE_NAMES:
            rel = r.get(f"{kind}_path")
            if not rel:
                continue
            full = resolve_inside(root, rel)
            if not full.is_file():
                problems.append(f"{r['sample_id']}: {rel} is missing")
            elif sha256_file(full) != r[f"{kind}_sha256"]:
                problems.append(f"{r['sample_id']}: {rel} does not match its sha256 (modified or corrupt)")
    return problems


def merge(out_dir: str | Path, shard_names: Sequence[str], name: str = MANIFEST_NAME) -> Path:
    """Join shard manifests of one plan (same config hash) into ``name``."""
    root = Path(out_dir)
    if not shard_names:
        raise ManifestError(f"{root}: no shard manifests to merge")
    metas = [read_table_metadata(root / s) for s in shard_names]
    hashes = {m["config_hash"] for m in metas}
    if len(hashes) != 1:
        raise ManifestError("shards come from different configurations (config hashes differ); merge refused")
    tables = [read_table(root / s, kind=MANIFEST_KIND) for s in shard_names]
    merged = pa.concat_tables(tables).sort_by("plan_index")
    ids = merged.column("sample_id").to_pylist()
    if len(set(ids)) != len(ids):
        raise ManifestError("shards overlap: duplicate sample ids")
    path = root / name
    write_table(path, merged, kind=MANIFEST_KIND, schema_version=SCHEMA_VERSION, config=metas[0]["config"], schema=SCHEMA)
    return path


def stats(out_dir: str | Path, name: str = MANIFEST_NAME) -> dict[str, Any]:
    rows = read_table(Path(out_dir) / name, kind=MANIFEST_KIND).to_pylist()
    return {
        "samples": len(rows),
        "per_source_split": {f"{s}/{p}": n for (s, p), n in sorted(Counter((r["source"], r["split"]) for r in rows).items())},
        "per_class": dict(sorted(Counter(r["hdri_class"] for r in rows).items())),
        "subjects": len({(r["source"], r["subject"]) for r in rows}),
        "hdris": len({r["hdri_id"] for r in rows}),
        "renderers": dict(Counter(r["renderer"] for r in rows)),
    }
