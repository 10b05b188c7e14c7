"""Idempotent, resumable, sharded production of pair samples (one job of :mod:`datagen.jobs` per sample).

Every item is produced in ``OUT/.staging/<sample_id>.<host>.<pid>.<start>/`` and published by renaming the whole folder to
``OUT/samples/<sample_id>/`` once its ``record.json`` is written (:func:`datagen.jobs.publish_staged`): a
sample folder either exists complete or not at all, whatever kills the run (SIGKILL included). Rerunning the
same command skips published samples and redoes the rest; a failing item is recorded in
``OUT/failures/<sample_id>.json`` and the run goes on.

Grouped sources (:data:`GROUPED_SOURCES`; OLAT: items of one subject-camera share a decoded stack, an
alignment, an albedo and a mask) are dispatched as runs of consecutive items of one group: with at least
as many groups as workers whole groups go to one worker each (:func:`group_lanes`; on Ray one task per
group, :func:`group_tasks`: each stack decoded once per run), else every group is split over the workers
(:func:`group_calls`); the source's ``produce_group`` computes them one after another and hands back one
writer per item, and each item is published on a small thread pool (:data:`PUBLISH_THREADS`) while the next
one is computed, so PNG encoding and hashing overlap compute. Every item is still published on its own (a
kill loses only the items in flight) and its bytes do not depend on the grouping.
"""

from __future__ import annotations

import importlib
import json
import logging
import math
from collections.abc import Callable, Sequence
from concurrent.futures import FIRST_COMPLETED, Future, ThreadPoolExecutor, wait
from pathlib import Path
from typing import Any

from datagen.jobs import JobConfig, JobResult, Lanes, Status, publish_staged, run_jobs
from datagen.pairs.plan import WorkItem
from manifests import atomic_write, canonical_json, sha256_file

log = logging.getLogger(__name__)

SOURCE_FUNCTIONS = {
    "analytic": "datagen.pairs.sources.analytic:produce",
    "scan": "datagen.pairs.sources.scan:produce",
    "olat": "datagen.pairs.sources.olat:produce",
}
# Sources whose module also has ``group_key(item) -> str`` and ``produce_group(items, context, shared)``, an
# iterator of ``(position, write)`` with ``write(stage) -> dict`` (what ``produce`` returns).
GROUPED_SOURCES = {"olat": "datagen.pairs.sources.olat"}
GROUP_MAX_ITEMS = 32  # items per grouped call (fewer when the workers would otherwise idle)
PUBLISH_THREADS = 2  # per worker: encode, hash and publish finished items while the next is computed
SAMPLES_DIR = "samples"
SHARED_DIR = "shared"
RECORD_NAME = "record.json"


def shared_dir(stage: Path) -> Path:
    """``OUT/shared/``: deterministic per-subject precomputations of a run (e.g. an OLAT
    subject-camera's alignment), written atomically; safe to delete, recomputed on demand."""
    return Path(stage).parent.parent / SHARED_DIR


def shard_items(items: Sequence[WorkItem], run: JobConfig) -> list[WorkItem]:
    """The items of this shard: plan index modulo the shard count."""
    return run.mine(items, index=lambda _, item: item.index)


def sample_dir(out_dir: Path, sample_id: str) -> Path:
    return out_dir / SAMPLES_DIR / sample_id


def is_done(out_dir: Path, sample_id: str) -> bool:
    return sample_complete(sample_dir(out_dir, sample_id))


def sample_complete(folder: Path) -> bool:
    """Whether a published sample folder is intact enough to skip on a resume: its record reads as a record
    and every file it lists is there with the size it was published with (a damaged one is produced again; a
    ``stat`` per file, no reading: hashes are `manifest verify`'s job). Records without sizes (written before
    they were recorded) are checked for presence only."""
    from stat import S_ISREG

    try:
        record = json.loads((Path(folder) / RECORD_NAME).read_text(encoding="utf-8"))
        files = record["files"]
        if not isinstance(files, dict):
            return False
        for f in files.values():
            st = (Path(folder) / Path(f["path"]).name).stat()  # one stat: a missing file raises (not done)
            if not S_ISREG(st.st_mode) or ("size_bytes" in f and st.st_size != int(f["size_bytes"])):
                return False
        return True
    except (OSError, UnicodeDecodeError, ValueError, KeyError, TypeError):
        return False


def read_record(out_dir: Path, sample_id: str) -> dict[str, Any]:
    return json.loads((sample_dir(out_dir, sample_id) / RECORD_NAME).read_text())


def _source_function(source: str) -> Callable[[WorkItem, dict, Path], dict]:
    try:
        module_name, func = SOURCE_FUNCTIONS[source].split(":")
    except KeyError as exc:
        raise ValueError(f"unknown source {source!r}; known: {sorted(SOURCE_FUNCTIONS)}") from exc
    return getattr(importlib.import_module(module_name), func)


def _publish(item: WorkItem, out: Path, write: Callable[[Path], dict]) -> Status:
    """Publish one sample whose files ``write(stage)`` puts into its staging folder."""

    def produce(stage: Path) -> None:
        produced = write(stage)
        files = {
            name: {"path": f"{SAMPLES_DIR}/{item.sample_id}/{fname}", "sha256": sha256_file(stage / fname),
                   "size_bytes": (stage / fname).stat().st_size}  # what a resume checks without reading the file
            for name, fname in sorted(produced.pop("files").items())
        }
        record = {"item": item.to_json(), "files": files, **produced}
        atomic_write(stage / RECORD_NAME, canonical_json(record) + "\n")

    return publish_staged(out, item.sample_id, sample_dir(out, item.sample_id), RECORD_NAME, produce,
                          key_field="sample_id", complete=sample_complete)


def produce_item(item_json: dict[str, Any], context: dict[str, Any], out_dir: str) -> Status:
    """Produce one sample (in any process). Returns ``(sample_id, status, message)``."""
    item = WorkItem.from_json(item_json)
    return _publish(item, Path(out_dir), lambda stage: _source_function(item.source)(item, context, stage))


def produce_group(items_json: list[dict[str, Any]], context: dict[str, Any], out_dir: str) -> list[Status]:
    """Produce items of one group of a grouped source (in any process); one status per item, in order.

    An error of the group as a whole (e.g. its stack cannot be read) is recorded as the failure of every item
    it left unproduced."""
    items = [WorkItem.from_json(j) for j in items_json]
    out = Path(out_dir)
    statuses: dict[int, Status] = {}
    todo = []
    for k, item in enumerate(items):
        if is_done(out, item.sample_id):
            statuses[k] = (item.sample_id, "skipped", "")
        else:
            todo.append(k)
    module = importlib.import_module(GROUPED_SOURCES[items[0].source])
    pending: dict[int, Future] = {}
    error: Exception | None = None
    with ThreadPoolExecutor(max_workers=PUBLISH_THREADS, thread_name_prefix="publish") as pool:
        try:
            for pos, write in module.produce_group([items[k] for k in todo], context, out / SHARED_DIR):
                k = todo[pos]
                pending[k] = pool.submit(_publish, items[k], out, write)
                running = [f for f in pending.values() if not f.done()]
                if len(running) > 2 * PUBLISH_THREADS:  # bound the finished-but-unwritten images held in memory
                    wait(running, return_when=FIRST_COMPLETED)
        except Exception as exc:  # noqa: BLE001 - recorded below as the failure of the items left
            error = exc
        statuses.update({k: f.result() for k, f in pending.items()})

    def fail(_stage: Path) -> dict:
        raise error  # publish_staged records it (with its traceback) as this item's failure

    for k in todo:
        if k not in statuses:
            statuses[k] = _publish(items[k], out, fail)
    return [statuses[k] for k in range(len(items))]


def _group_runs(todo: list[tuple[str, tuple]]) -> list[tuple[str, list[tuple[str, tuple]]]]:
    """Runs of consecutive jobs (plan order) of one group, with their group key."""
    runs: list[tuple[str, list[tuple[str, tuple]]]] = []
    for job in todo:
        item_json = job[1][0]
        module = importlib.import_module(GROUPED_SOURCES[item_json["source"]])
        key = module.group_key(WorkItem.from_json(item_json))
        if runs and runs[-1][0] == key:
            runs[-1][1].append(job)
        else:
            runs.append((key, [job]))
    return runs


def _chunks(jobs: list[tuple[str, tuple]], n_calls: int) -> list[tuple]:
    """``n_calls`` calls of consecutive jobs, sizes differing by at most one."""
    calls, start = [], 0
    for k in range(n_calls):
        stop = start + len(jobs) // n_calls + (1 if k < len(jobs) % n_calls else 0)
        chunk = jobs[start:stop]
        start = stop
        _, context, out = chunk[0][1]
        calls.append(([args[0] for _, args in chunk], context, out))
    return calls


def _groups(todo: list[tuple[str, tuple]]) -> dict[str, list[tuple[str, tuple]]]:
    """Every group's jobs (plan order), groups in the order they first appear."""
    groups: dict[str, list[tuple[str, tuple]]] = {}
    for key, jobs in _group_runs(todo):
        groups.setdefault(key, []).extend(jobs)
    return groups


def _largest_first(groups: dict[str, list]) -> list[str]:
    return sorted(groups, key=lambda g: -len(groups[g]))  # stable: ties keep plan order


def group_lanes(todo: list[tuple[str, tuple]], workers: int) -> Lanes | None:
    """Group affinity: with at least as many groups as workers (and more than one worker), whole groups go to
    one worker each — ``workers`` lanes, groups dealt largest first to the lane with the fewest items (plan
    order within a lane), each group in calls of at most :data:`GROUP_MAX_ITEMS` — so every stack is decoded
    once per run. None when groups are fewer than workers (then :func:`group_calls` splits them)."""
    groups = _groups(todo)
    if workers < 2 or len(groups) < workers:
        return None
    lanes: list[list[str]] = [[] for _ in range(workers)]
    load = [0] * workers
    for key in _largest_first(groups):
        k = min(range(workers), key=lambda j: load[j])
        lanes[k].append(key)
        load[k] += len(groups[key])
    order = {key: n for n, key in enumerate(groups)}
    return Lanes(tuple(tuple(c for key in sorted(lane, key=order.get)
                             for c in _chunks(groups[key], math.ceil(len(groups[key]) / GROUP_MAX_ITEMS)))
                       for lane in lanes if lane))


def group_tasks(todo: list[tuple[str, tuple]], workers: int) -> list[tuple] | None:
    """Group affinity on Ray, where no call can be pinned to a process: with at least as many groups as
    workers, one call per whole group (largest first, so the last to start are the shortest), so every stack
    is decoded once per run whichever worker Ray gives the task. A retried task (its node lost) skips the items
    its first attempt published. None when groups are fewer than workers (then :func:`group_calls` splits them)."""
    groups = _groups(todo)
    if len(groups) < max(1, workers):
        return None
    return [_chunks(groups[key], 1)[0] for key in _largest_first(groups)]


NEXT_GROUP_KEY = "prefetch_next"  # a grouped call's context: the first item of the next group of its process


def next_group_hints(calls: Sequence[tuple]) -> list[tuple]:
    """``calls`` (``produce_group``'s argument tuples, in the order one process runs them), each with its context
    holding, under :data:`NEXT_GROUP_KEY`, the first item of the next call of another group, where there is one:
    a source may start preparing that group (the OLAT source decodes its stack in the background). The items and
    what they produce do not change."""
    out: list[tuple] = []
    ahead: dict | None = None  # an item of the nearest later call of another group than this call's
    later_key, later_item = None, None  # the group and first item of the call after this one
    for items, context, dest in reversed(list(calls)):
        module = importlib.import_module(GROUPED_SOURCES[items[0]["source"]])
        key = module.group_key(WorkItem.from_json(items[0]))
        if key != later_key:
            ahead, later_key = later_item, key
        later_item = items[0]
        out.append((items, context if ahead is None else {**context, NEXT_GROUP_KEY: ahead}, dest))
    return out[::-1]


def group_batches(run: JobConfig) -> Callable[[list[tuple[str, tuple]]], Lanes | list[tuple]]:
    """How :func:`run_items` groups a grouped source's jobs into calls: whole groups per worker when there are
    enough of them (lanes of a process pool; whole-group tasks on Ray), else every group split over the workers.
    Where the order of one process's calls is known (a lane; one worker) each call names the next group
    (:func:`next_group_hints`)."""
    if run.executor == "ray":
        return lambda todo: group_tasks(todo, run.workers) or group_calls(todo, run.workers)

    def batches(todo: list[tuple[str, tuple]]) -> Lanes | list[tuple]:
        lanes = group_lanes(todo, run.workers)
        if lanes is not None:
            return Lanes(tuple(tuple(next_group_hints(lane)) for lane in lanes.lanes))
        calls = group_calls(todo, run.workers)
        return next_group_hints(calls) if run.workers == 1 else calls

    return batches


def group_calls(todo: list[tuple[str, tuple]], workers: int) -> list[tuple]:
    """Runs of consecutive items (plan order) of one group, at most :data:`GROUP_MAX_ITEMS` long and short
    enough that every worker gets a share of a group: ``produce_group``'s argument tuples."""
    calls = []
    for _, jobs in _group_runs(todo):
        # a multiple of the workers in equal calls of at most GROUP_MAX_ITEMS: every worker gets the same share
        n_calls = min(len(jobs), max(1, workers) * math.ceil(len(jobs) / (max(1, workers) * GROUP_MAX_ITEMS)))
        calls += _chunks(jobs, n_calls)
    return calls


def run_items(items: Sequence[WorkItem], out_dir: str | Path, context: dict[str, Any], run: JobConfig) -> JobResult:
    """Produce every item of this shard that is not yet published (grouped sources in runs of one group)."""
    out = Path(out_dir)
    jobs = [(i.sample_id, (i.to_json(), context, str(out))) for i in shard_items(items, run)]
    grouped = bool(items) and all(i.source in GROUPED_SOURCES for i in items)
    if grouped:
        return run_jobs(produce_group, jobs, out, run, done=lambda sid: is_done(out, sid), desc="pairs", unit="item",
                        batch=group_batches(run))
    return run_jobs(produce_item, jobs, out, run, done=lambda sid: is_done(out, sid), desc="pairs", unit="item")
