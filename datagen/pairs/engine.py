"""Idempotent, resumable, sharded execution of work items.

Every item is produced in ``OUT/.staging/<sample_id>.<pid>/`` and published by renaming
the whole folder to ``OUT/samples/<sample_id>/`` once its ``record.json`` is written: a
sample folder either exists complete or not at all, whatever kills the run (SIGKILL
included). Rerunning the same command skips published samples and redoes the rest; a
failing item is recorded in ``OUT/failures/<sample_id>.json`` and the run goes on.
"""

from __future__ import annotations

import contextlib
import importlib
import json
import logging
import os
import shutil
import time
import traceback
from concurrent.futures import FIRST_COMPLETED, ProcessPoolExecutor, wait
from dataclasses import dataclass, field
from multiprocessing import get_context
from pathlib import Path
from typing import Any, Callable, Sequence

from datagen.pairs.plan import WorkItem
from manifests import atomic_write, canonical_json, sha256_file

log = logging.getLogger(__name__)

SOURCE_FUNCTIONS = {
    "analytic": "datagen.pairs.sources.analytic:produce",
    "scan": "datagen.pairs.sources.scan:produce",
    "olat": "datagen.pairs.sources.olat:produce",
}
SAMPLES_DIR = "samples"
STAGING_DIR = ".staging"
FAILURES_DIR = "failures"
RECORD_NAME = "record.json"


@dataclass(frozen=True)
class RunConfig:
    workers: int = 1
    executor: str = "local"  # "local" (process pool; in-process when workers == 1) or "ray"
    ray_address: str | None = None
    shard_index: int = 0
    shard_count: int = 1
    max_failures: int | None = 10
    progress: bool = True

    def __post_init__(self) -> None:
        if self.executor not in ("local", "ray"):
            raise ValueError(f"unknown executor {self.executor!r}; use local or ray")
        if not (0 <= self.shard_index < self.shard_count):
            raise ValueError(f"--shard {self.shard_index}/{self.shard_count}: need 0 <= I < N")
        if self.workers < 1:
            raise ValueError("--workers must be >= 1")


@dataclass
class RunResult:
    planned: int
    produced: int = 0
    skipped: int = 0
    failed: list[str] = field(default_factory=list)
    stopped_early: bool = False
    seconds: float = 0.0


def _clear_stale_staging(out: Path, sample_ids: set[str]) -> None:
    """Remove staging folders that a killed run of *these* items left; other shards running into the
    same OUT keep theirs."""
    staging = out / STAGING_DIR
    if not staging.is_dir():
        return
    for entry in staging.iterdir():
        if entry.name.rsplit(".", 1)[0] in sample_ids:
            shutil.rmtree(entry, ignore_errors=True)


def shared_dir(stage: Path) -> Path:
    """``OUT/shared/``: deterministic per-subject precomputations of a run (e.g. an OLAT
    subject-camera's alignment), written atomically; safe to delete, recomputed on demand."""
    return Path(stage).parent.parent / "shared"


def shard_items(items: Sequence[WorkItem], shard_index: int, shard_count: int) -> list[WorkItem]:
    return [i for i in items if i.index % shard_count == shard_index]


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


def produce_item(item_json: dict[str, Any], context: dict[str, Any], out_dir: str) -> tuple[str, str, str]:
    """Produce one sample (in any process). Returns ``(sample_id, status, message)``."""
    item = WorkItem.from_json(item_json)
    out = Path(out_dir)
    final = sample_dir(out, item.sample_id)
    if (final / RECORD_NAME).is_file():
        return item.sample_id, "skipped", ""
    stage = out / STAGING_DIR / f"{item.sample_id}.{os.getpid()}"
    if stage.exists():
        shutil.rmtree(stage)
    stage.mkdir(parents=True)
    try:
        produced = _source_function(item.source)(item, context, stage)
        files = {
            name: {"path": f"{SAMPLES_DIR}/{item.sample_id}/{fname}", "sha256": sha256_file(stage / fname)}
            for name, fname in sorted(produced.pop("files").items())
        }
        record = {"item": item.to_json(), "files": files, **produced}
        atomic_write(stage / RECORD_NAME, canonical_json(record) + "\n")
        final.parent.mkdir(parents=True, exist_ok=True)
        try:
            os.rename(stage, final)  # atomic publish of the complete folder
        except OSError:
            if (final / RECORD_NAME).is_file():  # another worker published it first
                shutil.rmtree(stage, ignore_errors=True)
                return item.sample_id, "skipped", ""
            raise
        with contextlib.suppress(FileNotFoundError):
            (out / FAILURES_DIR / f"{item.sample_id}.json").unlink()
        return item.sample_id, "produced", ""
    except Exception as exc:  # noqa: BLE001 - any item failure is recorded, the run goes on
        shutil.rmtree(stage, ignore_errors=True)
        message = f"{type(exc).__name__}: {exc}"
        atomic_write(
            out / FAILURES_DIR / f"{item.sample_id}.json",
            json.dumps({"sample_id": item.sample_id, "error": message, "traceback": traceback.format_exc()}, indent=2),
        )
        return item.sample_id, "failed", message


def run_items(items: Sequence[WorkItem], out_dir: str | Path, context: dict[str, Any], run: RunConfig) -> RunResult:
    """Produce every item of this shard that is not yet published."""
    from tqdm import tqdm

    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    mine = shard_items(items, run.shard_index, run.shard_count)
    _clear_stale_staging(out, {i.sample_id for i in mine})
    result = RunResult(planned=len(mine))
    todo = [i for i in mine if not is_done(out, i.sample_id)]
    result.skipped = len(mine) - len(todo)
    start = time.perf_counter()
    bar = tqdm(total=len(todo), desc="pairs", unit="item", disable=not run.progress, smoothing=0.1)

    def account(status: tuple[str, str, str]) -> bool:
        sample_id, state, message = status
        if state == "produced":
            result.produced += 1
        elif state == "skipped":
            result.skipped += 1
        else:
            result.failed.append(sample_id)
            log.warning("item %s failed: %s", sample_id, message)
        bar.update(1)
        bar.set_postfix(failed=len(result.failed))
        return run.max_failures is not None and len(result.failed) > run.max_failures

    try:
        result.stopped_early = dispatch(produce_item, [(i.to_json(), context, str(out)) for i in todo], run, account)
    finally:
        bar.close()
    result.seconds = time.perf_counter() - start
    if result.stopped_early:
        log.error("stopped: %d failures exceed --max-failures %s", len(result.failed), run.max_failures)
    return result


def _init_worker(threads: int) -> None:
    """Give each pool worker its share of the cores: renderers and BLAS otherwise each start one
    thread per core, and N workers on N cores oversubscribe them N-fold."""
    for var in ("OPENDELIGHT_THREADS", "OMP_NUM_THREADS", "MKL_NUM_THREADS", "OPENBLAS_NUM_THREADS"):
        os.environ[var] = str(threads)


@contextlib.contextmanager
def _spawn_safe_sys_path():
    """Spawned workers start with the parent's ``sys.path``. Once the parent has imported bpy, that
    holds Blender's ``bpy/<version>/scripts/...`` folders, whose pure-Python ``bpy`` package shadows
    the real module in a fresh process (``No module named '_bpy'``). Hide them while workers start;
    bpy adds them again itself wherever it is imported."""
    import sys

    saved = list(sys.path)
    marker = f"{os.sep}bpy{os.sep}"
    sys.path[:] = [p for p in saved if not (marker in p and f"{os.sep}scripts" in p)]
    try:
        yield
    finally:
        sys.path[:] = saved


def dispatch(func: Callable[..., Any], calls: Sequence[tuple], run: RunConfig, account: Callable[[Any], bool]) -> bool:
    """Run ``func(*args)`` for every tuple of ``calls`` in-process (1 worker), in a spawned process pool,
    or on Ray; ``account(result)`` sees each result as it arrives and returns True to stop early.
    Returns whether it stopped early. ``func`` must be importable by name (pool and Ray pickle it).
    The one execution mechanism of the pair engine and of ``nersemble-scan build``."""
    if run.executor == "ray":
        return _run_ray(func, calls, run, account)
    if run.workers == 1:
        return any(account(func(*args)) for args in calls)
    return _run_pool(func, calls, run, account)


def _run_pool(func, calls, run: RunConfig, account) -> bool:
    # spawn: bpy and Mitsuba hold threads and global state that must not be forked.
    threads = max(1, (os.cpu_count() or 1) // run.workers)
    with _spawn_safe_sys_path(), ProcessPoolExecutor(
        max_workers=run.workers, mp_context=get_context("spawn"), initializer=_init_worker, initargs=(threads,)
    ) as pool:
        pending = set()
        queue = list(reversed(calls))
        while queue or pending:
            while queue and len(pending) < 2 * run.workers:
                pending.add(pool.submit(func, *queue.pop()))
            done, pending = wait(pending, return_when=FIRST_COMPLETED)
            for fut in done:
                if account(fut.result()):
                    for f in pending:
                        f.cancel()
                    return True
    return False


def _run_ray(func, calls, run: RunConfig, account) -> bool:
    import ray

    started_here = not ray.is_initialized()
    if started_here:
        if run.ray_address:
            ray.init(address=run.ray_address, log_to_driver=False)
        else:
            ray.init(num_cpus=run.workers, include_dashboard=False, log_to_driver=False)
    try:
        remote = ray.remote(num_cpus=1, max_retries=2)(func)
        pending = [remote.remote(*args) for args in calls]
        while pending:
            done, pending = ray.wait(pending, num_returns=1)
            for ref in done:
                if account(ray.get(ref)):
                    for r in pending:
                        ray.cancel(r)
                    return True
        return False
    finally:
        if started_here:
            ray.shutdown()
