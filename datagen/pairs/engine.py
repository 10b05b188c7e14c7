"""Idempotent, resumable, sharded production of pair samples (one job of :mod:`datagen.jobs` per sample).

Every item is produced in ``OUT/.staging/<sample_id>.<pid>/`` and published by renaming the whole folder to
``OUT/samples/<sample_id>/`` once its ``record.json`` is written (:func:`datagen.jobs.publish_staged`): a
sample folder either exists complete or not at all, whatever kills the run (SIGKILL included). Rerunning the
same command skips published samples and redoes the rest; a failing item is recorded in
``OUT/failures/<sample_id>.json`` and the run goes on.
"""

from __future__ import annotations

import importlib
import json
import logging
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Any

from datagen.jobs import JobConfig, JobResult, Status, publish_staged, run_jobs
from datagen.pairs.plan import WorkItem
from manifests import atomic_write, canonical_json, sha256_file

log = logging.getLogger(__name__)

SOURCE_FUNCTIONS = {
    "analytic": "datagen.pairs.sources.analytic:produce",
    "scan": "datagen.pairs.sources.scan:produce",
    "olat": "datagen.pairs.sources.olat:produce",
}
SAMPLES_DIR = "samples"
RECORD_NAME = "record.json"


def shared_dir(stage: Path) -> Path:
    """``OUT/shared/``: deterministic per-subject precomputations of a run (e.g. an OLAT
    subject-camera's alignment), written atomically; safe to delete, recomputed on demand."""
    return Path(stage).parent.parent / "shared"


def shard_items(items: Sequence[WorkItem], run: JobConfig) -> list[WorkItem]:
    """The items of this shard: plan index modulo the shard count."""
    return run.mine(items, index=lambda _, item: item.index)


def sample_dir(out_dir: Path, sample_id: str) -> Path:
    return out_dir / SAMPLES_DIR / sample_id


def is_done(out_dir: Path, sample_id: str) -> bool:
    return (sample_dir(out_dir, sample_id) / RECORD_NAME).is_file()


def read_record(out_dir: Path, sample_id: str) -> dict[str, Any]:
    return json.loads((sample_dir(out_dir, sample_id) / RECORD_NAME).read_text())


def _source_function(source: str) -> Callable[[WorkItem, dict, Path], dict]:
    try:
        module_name, func = SOURCE_FUNCTIONS[source].split(":")
    except KeyError as exc:
        raise ValueError(f"unknown source {source!r}; known: {sorted(SOURCE_FUNCTIONS)}") from exc
    return getattr(importlib.import_module(module_name), func)


def produce_item(item_json: dict[str, Any], context: dict[str, Any], out_dir: str) -> Status:
    """Produce one sample (in any process). Returns ``(sample_id, status, message)``."""
    item = WorkItem.from_json(item_json)
    out = Path(out_dir)

    def produce(stage: Path) -> None:
        produced = _source_function(item.source)(item, context, stage)
        files = {
            name: {"path": f"{SAMPLES_DIR}/{item.sample_id}/{fname}", "sha256": sha256_file(stage / fname)}
            for name, fname in sorted(produced.pop("files").items())
        }
        record = {"item": item.to_json(), "files": files, **produced}
        atomic_write(stage / RECORD_NAME, canonical_json(record) + "\n")

    return publish_staged(out, item.sample_id, sample_dir(out, item.sample_id), RECORD_NAME, produce,
                          key_field="sample_id")


def run_items(items: Sequence[WorkItem], out_dir: str | Path, context: dict[str, Any], run: JobConfig) -> JobResult:
    """Produce every item of this shard that is not yet published."""
    out = Path(out_dir)
    jobs = [(i.sample_id, (i.to_json(), context, str(out))) for i in shard_items(items, run)]
    return run_jobs(produce_item, jobs, out, run, done=lambda sid: is_done(out, sid), desc="pairs", unit="item")
