"""The dataset manifest of a pair run: one row per sample, plus card and contact sheet.

Rows follow plan order; every file column pair ``<name>_path``/``<name>_sha256`` is
relative to the dataset root (the folder holding the manifest). ``verify`` re-hashes
every file; ``merge`` joins shard manifests of one plan.
"""

from __future__ import annotations

import importlib.metadata
import json
import logging
import re
from collections import Counter
from pathlib import Path
from typing import Any, Sequence

import numpy as np
import pyarrow as pa

from datagen.jobs import toolkit_version
from datagen.pairs.engine import RECORD_NAME, SAMPLES_DIR, is_done, read_record
from datagen.pairs.plan import WorkItem
from manifests import (
    ManifestError,
    atomic_write,
    config_hash,
    read_table,
    read_table_metadata,
    resolve_inside,
    sha256_file,
    write_table,
)
from manifests.pairs import (
    FILE_NAMES,
    MANIFEST_KIND,
    MANIFEST_NAME,
    OPTIONAL_KINDS,
    REQUIRED,
    SCHEMA,
    SCHEMA_VERSION,
    SOURCE_INDEX,
)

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


def _record(out_dir: Path, sample_id: str) -> dict[str, Any]:
    try:
        return read_record(out_dir, sample_id)
    except (UnicodeDecodeError, json.JSONDecodeError) as exc:
        raise ManifestError(f"{out_dir / SAMPLES_DIR / sample_id / RECORD_NAME}: damaged ({exc}); delete the sample "
                            "folder and rerun the same command to redo it") from None


def write_manifest(out_dir: Path, items: Sequence[WorkItem], config: dict[str, Any], name: str = MANIFEST_NAME) -> Path:
    """Write the manifest of every published item of ``items`` (plan order)."""
    rows = [row_of(_record(out_dir, i.sample_id)) for i in items if is_done(out_dir, i.sample_id)]
    path = out_dir / name
    write_table(path, rows, kind=MANIFEST_KIND, schema_version=SCHEMA_VERSION, config=config, schema=SCHEMA)
    return path


def toolkit_versions() -> dict[str, str]:
    """The versions a card lists: the toolkit's from its source (:func:`datagen.jobs.toolkit_version`, as the Ray
    identity check reads it: a checkout or shipped code has no installed metadata), the dependencies' installed."""
    versions = {"opendelight-datagen": toolkit_version()}
    for dist in ("bpy", "mitsuba", "torch", "numpy"):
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


PLAN_NAME = "plan.json"
CHECKSUMS_NAME = "checksums.sha256"  # sha256sum -c format: the manifest, its card and its contact sheet
CARD_NAME = "README.md"
LAYOUT_DIR = "opendelight"  # `--layout opendelight` export (datagen.pairs.layout), with its own checksum list
LAYOUT_CHECKSUMS = f"{LAYOUT_DIR}/{CHECKSUMS_NAME}"  # listed in OUT/checksums.sha256 when the layout exists
SHEET_NAME = "contact_sheet.png"
REQUIRED_PATHS = tuple(f"{k}_path" for k in ("image", "albedo", "mask"))
_SHARD_RE = re.compile(r"manifest\.shard-(\d+)-of-(\d+)\.parquet")


def read_plan_file(out_dir: str | Path) -> dict[str, Any] | None:
    """``OUT/plan.json`` of a run (None when there is none); a damaged one is a :class:`ManifestError` naming it."""
    out = Path(out_dir)
    path = out / PLAN_NAME
    if not path.exists():
        return None
    try:
        doc = json.loads(path.read_text(encoding="utf-8"))
    except (UnicodeDecodeError, json.JSONDecodeError) as exc:
        raise ManifestError(f"{path}: truncated or not JSON ({exc}); delete {out} (or the file) to start over") from None
    if (not isinstance(doc, dict) or not isinstance(doc.get("config"), dict) or not isinstance(doc.get("items"), list)
            or not all(isinstance(i, dict) and isinstance(i.get("sample_id"), str) and isinstance(i.get("index"), int)
                       for i in doc["items"])):
        raise ManifestError(f"{path}: not a plan (expected an object with 'config' and a list of 'items'); "
                            f"delete {out} to start over")
    return doc


def write_checksums(out_dir: Path, names: Sequence[str]) -> Path:
    """``OUT/checksums.sha256`` over ``names`` (those that exist; POSIX paths relative to ``out_dir``), in
    ``sha256sum -c`` format."""
    lines = [f"{sha256_file(out_dir / n)}  {n}" for n in sorted(names) if (out_dir / n).is_file()]
    path = out_dir / CHECKSUMS_NAME
    atomic_write(path, "\n".join(lines) + "\n")
    return path


def read_checksums(out_dir: Path) -> dict[str, str]:
    path = out_dir / CHECKSUMS_NAME
    found = {}
    for n, line in enumerate(path.read_text(encoding="utf-8").splitlines(), 1):
        sha, sep, name = line.partition("  ")
        if not sep or len(sha) != 64:
            raise ManifestError(f"{path}: line {n} is not '<sha256>  <file>'; rerun the same command to rewrite it")
        found[name] = sha
    return found


def _planned_for(plan: dict[str, Any], name: str) -> list[dict[str, Any]]:
    """The plan's items that manifest ``name`` should hold (a shard's share for a shard manifest)."""
    m = _SHARD_RE.fullmatch(name)
    if not m:
        return list(plan["items"])
    i, n = int(m.group(1)), int(m.group(2))
    return [it for it in plan["items"] if it["index"] % n == i]


def verify(out_dir: str | Path, name: str = MANIFEST_NAME) -> list[str]:
    """Check a pair set; returns the problems found (empty: it is whole and untouched).

    - the manifest's schema, and no nulls in the required columns and paths;
    - against ``plan.json``: every planned sample has exactly one row, no row is unplanned, rows match the plan;
    - every referenced file exists and matches its sha256; each sample folder holds exactly the files of its
      ``record.json`` (stray files are reported) and agrees with its row; no sample folder lacks a row;
    - the card, contact sheet and manifest match ``checksums.sha256`` (the complete, unsharded manifest);
    - the ``opendelight/`` layout export, when there is one: its ``opendelight/checksums.sha256`` is listed in
      ``checksums.sha256`` and matches, and lists exactly the export's files (none missing, modified or stray).
    """
    root = Path(out_dir)
    path = root / name
    table = read_table(path, kind=MANIFEST_KIND, max_schema_version=SCHEMA_VERSION)
    problems = [f"{name}: missing column {c}" for c in REQUIRED if c not in table.column_names]
    optional = {f"{k}_{suffix}" for k in OPTIONAL_KINDS for suffix in ("path", "sha256")}
    missing_schema = [f.name for f in SCHEMA if f.name not in table.column_names and f.name not in optional]
    problems += [f"{name}: missing column {c}" for c in missing_schema if c not in REQUIRED]
    if problems:
        return problems
    rows = table.to_pylist()
    ids = [r["sample_id"] for r in rows]
    for sid, n in sorted(Counter(ids).items()):
        if n > 1:
            problems.append(f"{sid}: {n} rows in {name} (a sample must appear exactly once)")
    for r in rows:
        for col in (*REQUIRED, *REQUIRED_PATHS):
            if r.get(col) is None:
                problems.append(f"{r.get('sample_id')}: {col} is null")
    plan = read_plan_file(root)
    if plan is None:
        problems.append(f"{PLAN_NAME}: missing; the manifest cannot be checked against its plan")
    else:
        planned = {it["sample_id"]: it for it in _planned_for(plan, name)}
        have = set(ids)
        for sid in sorted(set(planned) - have):
            problems.append(f"{sid}: planned in {PLAN_NAME} but has no row in {name}")
        for sid in sorted(have - set(planned)):
            problems.append(f"{sid}: has a row in {name} but is not in {PLAN_NAME}")
        for r in rows:
            it = planned.get(r["sample_id"])
            if it is not None and (r.get("plan_index") != it["index"] or r.get("hdri_id") != it["hdri"]["hdri_id"]):
                problems.append(f"{r['sample_id']}: row disagrees with {PLAN_NAME} (plan_index or hdri_id)")
        if metadata_digest(path) != plan["config"].get("plan_digest"):
            problems.append(f"{name}: made by another plan than {PLAN_NAME} (plan digests differ)")
    for r in rows:
        problems += _check_row_files(root, r)
    problems += _check_sample_folders(root, set(ids), name)
    if name == MANIFEST_NAME:
        problems += _check_checksums(root)
        problems += _check_layout(root)
    return problems


def metadata_digest(manifest_path: Path) -> str | None:
    config = read_table_metadata(manifest_path)["config"]
    return config.get("plan_digest") if isinstance(config, dict) else None


def _check_row_files(root: Path, r: dict[str, Any]) -> list[str]:
    problems = []
    sid = r["sample_id"]
    for kind in FILE_NAMES:
        rel = r.get(f"{kind}_path")
        if not rel:
            continue
        full = resolve_inside(root, rel)
        if not full.is_file():
            problems.append(f"{sid}: {rel} is missing")
        elif r.get(f"{kind}_sha256") is None:
            problems.append(f"{sid}: {kind}_sha256 is null")
        elif sha256_file(full) != r[f"{kind}_sha256"]:
            problems.append(f"{sid}: {rel} does not match its sha256 (modified or corrupt)")
    return problems


def _check_sample_folders(root: Path, ids: set[str], name: str) -> list[str]:
    """Each sample folder of the manifest holds exactly its record's files; no published folder lacks a row."""
    problems = []
    samples = root / SAMPLES_DIR
    folders = {p.name for p in samples.iterdir() if p.is_dir()} if samples.is_dir() else set()
    shard = _SHARD_RE.fullmatch(name)
    if not shard:  # a shard manifest holds a share of the folders
        for sid in sorted(folders - ids):
            problems.append(f"{SAMPLES_DIR}/{sid}: a sample folder without a row in {name}")
    for sid in sorted(ids & folders):
        folder = samples / sid
        try:
            record = read_record(root, sid)
            listed = {Path(f["path"]).name for f in record["files"].values()} | {RECORD_NAME}
        except (OSError, ValueError, KeyError, TypeError) as exc:
            problems.append(f"{SAMPLES_DIR}/{sid}/{RECORD_NAME}: unreadable ({exc})")
            continue
        for stray in sorted(p.name for p in folder.iterdir() if p.name not in listed):
            problems.append(f"{SAMPLES_DIR}/{sid}/{stray}: a stray file (not in its {RECORD_NAME})")
    for sid in sorted(ids - folders):
        problems.append(f"{SAMPLES_DIR}/{sid}: the sample folder is missing")
    return problems


def _check_checksums(root: Path) -> list[str]:
    if not (root / CHECKSUMS_NAME).is_file():
        return [f"{CHECKSUMS_NAME}: missing; rerun the same command (or `datagen manifest merge`) to write it"]
    problems = []
    listed = read_checksums(root)
    for fname in (MANIFEST_NAME, CARD_NAME, SHEET_NAME, LAYOUT_CHECKSUMS):
        if fname not in listed:
            if (root / fname).is_file():
                problems.append(f"{fname}: not listed in {CHECKSUMS_NAME}")
            continue
        if not (root / fname).is_file():
            problems.append(f"{fname}: missing (listed in {CHECKSUMS_NAME})")
        elif sha256_file(root / fname) != listed[fname]:
            problems.append(f"{fname}: does not match {CHECKSUMS_NAME} (modified or corrupt)")
    return problems


def layout_files(out_dir: str | Path) -> list[str]:
    """Every file of the ``opendelight/`` export except its checksum list, POSIX paths relative to it."""
    layout = Path(out_dir) / LAYOUT_DIR
    found = (p.relative_to(layout).as_posix() for p in layout.rglob("*") if p.is_file())
    return sorted(rel for rel in found if rel != CHECKSUMS_NAME)


def _check_layout(root: Path) -> list[str]:
    """The layout export against its own list (a missing layout with a listed list is reported by
    :func:`_check_checksums`)."""
    layout = root / LAYOUT_DIR
    if not layout.is_dir():
        return []
    if not (layout / CHECKSUMS_NAME).is_file():
        return [f"{LAYOUT_CHECKSUMS}: missing; rerun the same command (with --layout opendelight) to rewrite the export"]
    problems = []
    listed = read_checksums(layout)
    present = set(layout_files(root))
    for rel, sha in sorted(listed.items()):
        if rel not in present:
            problems.append(f"{LAYOUT_DIR}/{rel}: missing (listed in {LAYOUT_CHECKSUMS})")
        elif sha256_file(layout / rel) != sha:
            problems.append(f"{LAYOUT_DIR}/{rel}: does not match {LAYOUT_CHECKSUMS} (modified or corrupt)")
    for rel in sorted(present - set(listed)):
        problems.append(f"{LAYOUT_DIR}/{rel}: a stray file (not in {LAYOUT_CHECKSUMS})")
    return problems


def shard_manifests(out_dir: str | Path) -> list[str]:
    """The shard manifests in ``out_dir`` of one shard count, all present; refuses anything else."""
    root = Path(out_dir)
    names = sorted(p.name for p in root.glob("manifest.shard-*.parquet"))
    found = {n: _SHARD_RE.fullmatch(n) for n in names}
    odd = [n for n, m in found.items() if not m]
    if odd:
        raise ManifestError(f"{root / odd[0]}: not a shard manifest name (manifest.shard-III-of-NNN.parquet); remove it")
    counts = sorted({int(m.group(2)) for m in found.values() if m})
    if not counts:
        raise ManifestError(f"{root}: no shard manifests (manifest.shard-*.parquet) to merge; run the shards first")
    if len(counts) != 1:
        raise ManifestError(f"{root}: shard manifests of {len(counts)} different shard counts {counts}; "
                            "merge one run at a time (remove the others)")
    total = counts[0]
    have = {int(m.group(1)) for m in found.values() if m}
    missing = sorted(set(range(total)) - have)
    if missing:
        raise ManifestError(f"{root}: shards {missing} of {total} are missing; run them (--shard I/{total}) first")
    return names


def merge(out_dir: str | Path, shard_names: Sequence[str], name: str = MANIFEST_NAME) -> Path:
    """Join the shard manifests of one plan into ``name``; refuses foreign or overlapping shards and a set that
    misses planned samples, naming the shard and the sample ids."""
    root = Path(out_dir)
    if not shard_names:
        raise ManifestError(f"{root}: no shard manifests to merge")
    plan = read_plan_file(root)
    if plan is None:
        raise ManifestError(f"{root / PLAN_NAME}: missing; merge needs the plan the shards were made from")
    digest = plan["config"].get("plan_digest")
    metas = {s: read_table_metadata(root / s) for s in shard_names}
    tampered = [s for s, m in metas.items() if config_hash(m["config"]) != m["config_hash"]]
    if tampered:
        raise ManifestError(f"{root / tampered[0]}: its stored config hash disagrees with its config (edited or "
                            f"corrupt metadata; {len(tampered)} such shard(s)); rerun that shard to rewrite it")
    foreign = [s for s, m in metas.items() if not isinstance(m["config"], dict) or m["config"].get("plan_digest") != digest]
    if foreign:
        raise ManifestError(f"{root / foreign[0]}: made by another plan than {PLAN_NAME} (plan digests differ; "
                            f"{len(foreign)} such shard(s)); remove it or rerun that shard with the same options")
    tables = {s: read_table(root / s, kind=MANIFEST_KIND, max_schema_version=SCHEMA_VERSION) for s in shard_names}
    owner: dict[str, str] = {}
    for s, t in tables.items():
        m = _SHARD_RE.fullmatch(s)
        mine = {it["sample_id"] for it in _planned_for(plan, s)} if m else None
        for sid in t.column("sample_id").to_pylist():
            if sid in owner:
                raise ManifestError(f"{root / s}: overlaps {owner[sid]} (sample {sid} is in both); "
                                    "remove the shard that does not belong to this run")
            if mine is not None and sid not in mine:
                raise ManifestError(f"{root / s}: holds sample {sid}, which belongs to another shard; "
                                    "rerun that shard with the same --shard I/N")
            owner[sid] = s
    planned = [it["sample_id"] for it in plan["items"]]
    lacking = [sid for sid in planned if sid not in owner]
    if lacking:
        raise ManifestError(
            f"{root}: the shards miss {len(lacking)} planned sample(s) (e.g. {lacking[:3]}); rerun their shards "
            "(failed items are retried) before merging"
        )
    merged = pa.concat_tables(list(tables.values())).sort_by("plan_index")
    path = root / name
    config = next(iter(metas.values()))["config"]
    write_table(path, merged, kind=MANIFEST_KIND, schema_version=SCHEMA_VERSION, config=config, schema=SCHEMA)
    write_card(root, path, config, plan.get("licences", []), [])
    write_pairs_contact_sheet(root, path)
    write_checksums(root, (MANIFEST_NAME, CARD_NAME, SHEET_NAME, LAYOUT_CHECKSUMS))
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
