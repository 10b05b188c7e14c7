"""Cheap jobs for the Ray cluster tests (importable by Ray workers: tests/ is on their PYTHONPATH)."""

from __future__ import annotations

import json
import os
import time
from pathlib import Path

from datagen.jobs import publish_staged


def slow_job(key: str, out: str, delay_s: float):
    """Stage, hold the staging for ``delay_s`` (a node can be lost meanwhile), then publish; the item says which
    process made it."""

    def produce(stage: Path) -> None:
        (stage / "begun").write_text("")
        time.sleep(delay_s)
        (stage / "data.json").write_text(json.dumps({"key": key, "pid": os.getpid()}))
        (stage / "done.json").write_text("{}")

    return publish_staged(Path(out), key, Path(out) / "items" / key, "done.json", produce)


def thread_caps(key: str):
    """What a task sees of its thread caps."""
    caps = {v: os.environ.get(v) for v in ("OPENDELIGHT_THREADS", "OMP_NUM_THREADS", "MKL_NUM_THREADS")}
    return key, "produced", json.dumps(caps)


def whoami(items: list, tag: str):
    """One status per item, its message the pid of the process that ran the call."""
    return [(str(i), "produced", f"{tag} {os.getpid()}") for i in items]
