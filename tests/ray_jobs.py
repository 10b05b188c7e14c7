"""Cheap jobs for the Ray cluster tests (importable by Ray workers: tests/ is on their PYTHONPATH)."""

from __future__ import annotations

import contextlib
import json
import os
import time
from collections.abc import Iterator
from pathlib import Path

from datagen.jobs import THREAD_VARS, _cap_loaded_openblas, loaded_numpy_openblas, publish_staged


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


def openblas_threads() -> int | None:
    """The thread count of numpy's OpenBLAS in this process (None where numpy's wheel ships none)."""
    import numpy  # noqa: F401  (loads its OpenBLAS)

    libs = loaded_numpy_openblas()
    return libs[0].openblas_get_num_threads64_() if libs else None


@contextlib.contextmanager
def thread_caps_kept() -> Iterator[None]:
    """Restore this process's thread caps (the variables ``datagen.jobs._cap_threads`` sets, OpenBLAS's thread
    count, OpenCV's where cv2 is loaded) to what they were before: a test that caps in-process (``ray_task``,
    ``_cap_threads``) must not leave the rest of the pytest process on one BLAS thread."""
    import sys

    env = {var: os.environ.get(var) for var in THREAD_VARS}
    blas = openblas_threads()
    cv2 = sys.modules.get("cv2")
    cv2_threads = cv2.getNumThreads() if cv2 is not None else None
    try:
        yield
    finally:
        for var, value in env.items():
            if value is None:
                os.environ.pop(var, None)
            else:
                os.environ[var] = value
        if blas is not None:
            _cap_loaded_openblas(blas)
        if cv2_threads is not None:
            cv2.setNumThreads(cv2_threads)


def confinement(items: list, tag: str, barrier: str | None = None, parties: int = 0):
    """One status per item, its message what the process that ran the call may use: its pid, the cores of every
    one of its threads (those BLAS started at import included) and OpenBLAS's thread count. With ``barrier`` (a
    folder) the call first waits (up to 60 s) until ``parties`` processes have entered it: every worker of a pool
    then serves a call (else the first to start might serve them all)."""
    import numpy as np

    if barrier is not None:
        Path(barrier, str(os.getpid())).touch()
        deadline = time.monotonic() + 60
        while len(os.listdir(barrier)) < parties:
            if time.monotonic() > deadline:
                raise TimeoutError(f"{len(os.listdir(barrier))} of {parties} workers reached the barrier")
            time.sleep(0.02)
    a = np.ones((64, 64), np.float32)
    assert float((a @ a)[0, 0]) == 64.0  # BLAS has run here
    cores = {tid: sorted(os.sched_getaffinity(int(tid))) for tid in os.listdir("/proc/self/task")}
    msg = json.dumps({"pid": os.getpid(), "cores": sorted(set(map(tuple, cores.values()))), "blas": openblas_threads()})
    return [(str(i), "produced", f"{tag} {msg}") for i in items]


def whoami(items: list, tag: str):
    """One status per item, its message the pid of the process that ran the call."""
    return [(str(i), "produced", f"{tag} {os.getpid()}") for i in items]


# A grouped pair source for the engine on Ray (``datagen.pairs.engine.GROUPED_SOURCES["held"]``): each process
# "decodes" a group's stack when it first meets the group (a marker file per decode), and every item's file
# says which process made it. Registered in every Ray worker by ``register_held_source`` (a setup hook).

HELD_SOURCE = "held"
_held_group: list[str] = []  # "shared folder|group" this process holds


def register_held_source() -> None:
    from datagen.pairs import engine

    engine.GROUPED_SOURCES[HELD_SOURCE] = __name__


def group_key(item) -> str:
    return f"{item.subject}/{item.view}"


def produce_group(items, context: dict, shared: Path):
    key = group_key(items[0])
    # a new stack for this process: "decode" it (one marker per decode). Keyed by the run's shared folder too: Ray
    # reuses worker processes across runs on one cluster, and a process that held this group in an earlier run
    # must decode it again in this one (the test then saw a group published with no decode of it)
    held = f"{shared}|{key}"
    if _held_group != [held]:
        _held_group[:] = [held]
        decodes = Path(shared) / "decodes"
        decodes.mkdir(parents=True, exist_ok=True)
        (decodes / f"{key.replace('/', '_')}.{os.getpid()}.{time.monotonic_ns()}").write_text("")
    for pos, item in enumerate(items):
        time.sleep(float(context["delay_s"]))

        def write(stage: Path, item=item) -> dict:
            (stage / "data.json").write_text(json.dumps({"sample_id": item.sample_id, "group": key, "pid": os.getpid()}))
            return {"files": {"data": "data.json"}}

        yield pos, write
