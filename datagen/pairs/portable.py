"""Portable run configurations: inputs by content digest, never by absolute path.

The configuration that a pair run hashes (manifest metadata ``opendelight.config_hash``, ``plan.json``)
names its inputs by what they hold, so two shards run from different mount points, or from two copies of
the inputs, share one hash and merge. Names (for the card and for people) are kept apart from it: relative
paths as given, absolute ones by their last component (the digest beside says which input it was).

Digests:
- HDRI library: the sha256 of its ``hdri.parquet`` (which holds every map's sha256, split and class);
- scan folder: the sha256 of the sorted (relative path, file sha256) list of every file in it;
- OLAT root / light folder: the sha256 of the light-pattern JSON files and of the sorted (relative path, size)
  listing of every other file (frames are not re-hashed: captures are terabytes; sizes catch a truncated copy).
"""

from __future__ import annotations

import functools
import json
import os
from pathlib import Path
from typing import Any

from manifests import sha256_bytes, sha256_file

LIGHT_FILES = ("light_pattern_metadata.json", "light_pattern_per_frame.json")
# context keys that name input folders, and how each is digested
INPUT_KEYS = {"hdri_library": "library", "scans": "tree", "olat_root": "listing", "lights": "listing"}


def display_name(path: str | os.PathLike[str]) -> str:
    """A path as given when relative, else its last component: never an absolute path, and independent of
    where OUT lies, so a finished run that is copied or re-mounted keeps the same card (its digest, beside
    the name, says which input it was)."""
    p = Path(path)
    return p.as_posix() if not p.is_absolute() else p.name


def _files(folder: Path) -> list[Path]:
    return sorted(p for p in folder.rglob("*") if p.is_file() and not any(part.startswith(".") for part in p.relative_to(folder).parts))


@functools.lru_cache(maxsize=256)
def folder_digest(path: str, how: str) -> str:
    """Content digest of an input folder (module docstring); cached per process."""
    folder = Path(path)
    if how == "library":
        return sha256_file(folder / "hdri.parquet")
    entries = []
    for f in _files(folder):
        rel = f.relative_to(folder).as_posix()
        if how == "tree" or f.name in LIGHT_FILES:
            entries.append([rel, sha256_file(f)])
        else:
            entries.append([rel, f.stat().st_size])
    return sha256_bytes(json.dumps(entries, separators=(",", ":")).encode())


def portable_config(plan_json: dict[str, Any], context: dict[str, Any], out_dir: str | os.PathLike[str]) -> tuple[dict[str, Any], dict[str, Any]]:
    """``(config, sources)``: the hashed configuration with every input folder replaced by its digest, and the
    inputs' names and digests for the card. ``plan_json`` is ``PlanConfig.to_json()``."""
    inputs: dict[str, Any] = {}
    names: dict[str, Any] = {}
    for key, how in INPUT_KEYS.items():
        value = context.get(key)
        if value is None:
            continue
        if isinstance(value, dict):
            inputs[key] = {k: folder_digest(str(v), how) for k, v in sorted(value.items())}
            names[key] = {k: {"name": display_name(v), "sha256": inputs[key][k]} for k, v in sorted(value.items())}
        else:
            inputs[key] = folder_digest(str(value), how)
            names[key] = {"name": display_name(value), "sha256": inputs[key]}
    plan = {**plan_json, "hdri_library": folder_digest(str(plan_json["hdri_library"]), "library")}
    rest = {k: v for k, v in sorted(context.items()) if k not in INPUT_KEYS}
    return {"plan": plan, "context": rest, "inputs": inputs}, names
