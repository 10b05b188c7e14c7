"""The one job runner: staged publish, resume, failure records, progress and dispatch.

Used by the pair engine (``datagen.pairs.engine``: one job = one sample) and by ``nersemble-scan build``
(one job = one subject). A job has a key (its id) and a final folder. It is produced in
``OUT/.staging/<key>.<host>.<pid>.<start>/`` and published by renaming the whole folder into place once its
marker (a record file, written last) is there: a final folder either exists complete or not at all, whatever
kills the run (SIGKILL included). Rerunning skips published jobs and redoes the rest; a failing job is
recorded in ``OUT/failures/<key>.json`` (removed once it succeeds) and the run goes on.

Staging folders are per process and per key, ``OUT/.staging/<key>.<host>.<pid>.<start>/`` (the writer tag of
``manifests.writers``), and a run clears only the staging of *its own* keys whose writer is dead: on this
host a pid that no longer runs (or was recycled: another start time), on another host a lease (the folder's
mtime, renewed by a heartbeat while the job runs) older than ``manifests.writers.LEASE_S``. So concurrent
shards, and nodes of a cluster writing into one shared OUT, never delete each other's live work. Two
attempts of one job (a task retried on another node while the first still ran) both stage; the first rename
publishes, the second finds the published marker and reports "skipped": a job is published exactly once.

Execution (:func:`dispatch`): in-process (1 worker without ``cpus_per_worker``), a spawned process pool (cores
shared out; with ``cpus_per_worker`` each worker confined to cores of its own, one worker included), or Ray.
"""

from __future__ import annotations

import contextlib
import json
import logging
import math
import os
import shutil
import time
import traceback
from collections.abc import Callable, Sequence
from concurrent.futures import FIRST_COMPLETED, ProcessPoolExecutor, wait
from dataclasses import dataclass, field
from multiprocessing import get_context
from pathlib import Path
from typing import Any, TypeVar

from manifests import atomic_write
from manifests.writers import HEARTBEAT, LEASE_S, Writer, current_writer, fs_now, writer_alive, writer_tag

log = logging.getLogger(__name__)

STAGING_DIR = ".staging"
FAILURES_DIR = "failures"
EXECUTORS = ("local", "ray")

T = TypeVar("T")
Status = tuple[str, str, str]  # (key, "produced" | "skipped" | "failed", message)


@dataclass(frozen=True)
class JobConfig:
    """How jobs run: workers, executor, the shard of the job list this process owns, failure budget."""

    workers: int = 1
    executor: str = "local"  # "local" (process pool; in-process when workers == 1) or "ray"
    ray_address: str | None = None
    shard_index: int = 0
    shard_count: int = 1
    max_failures: int | None = 10  # stop after more failures than this; None: never stop
    progress: bool = True
    # Ray only: what each task asks of its node (renderer and BLAS threads are capped to cpus_per_task), and
    # whether the driver's own code is shipped to the workers (runtime_env py_modules; else installed on every node)
    cpus_per_task: float = 1.0
    gpus_per_task: float = 0.0
    memory_per_task_gb: float | None = None
    ray_ship_code: bool = False
    # Local only: each worker process confined to this many cores (its own ones while they last,
    # :func:`worker_cores`) and its threads capped to match; one worker then runs in a pool of one process too (an
    # in-process run's BLAS threads are started before any cap). None: cores / workers threads, not confined.
    cpus_per_worker: int | None = None

    def __post_init__(self) -> None:
        if self.executor not in EXECUTORS:
            raise ValueError(f"unknown executor {self.executor!r}; use local or ray")
        if not self.cpus_per_task > 0 or self.gpus_per_task < 0 or (self.memory_per_task_gb is not None
                                                                   and not self.memory_per_task_gb > 0):
            raise ValueError("--cpus-per-task must be > 0, --gpus-per-task >= 0, --memory-per-task-gb > 0")
        if not (0 <= self.shard_index < self.shard_count):
            raise ValueError(f"--shard {self.shard_index}/{self.shard_count}: need 0 <= I < N")
        if self.workers < 1:
            raise ValueError("--workers must be >= 1")
        per = self.cpus_per_worker
        if per is not None and (isinstance(per, bool) or not isinstance(per, int) or per < 1):
            raise ValueError(f"cpus_per_worker (--cpus-per-worker) must be a whole number >= 1, not {per!r}")
        if self.cpus_per_worker is not None and self.executor != "local":
            raise ValueError("--cpus-per-worker needs the local executor (Ray: --cpus-per-task)")

    def mine(self, jobs: Sequence[T], index: Callable[[int, T], int] = lambda k, _: k) -> list[T]:
        """The jobs of this shard: those whose ``index(position, job) % shard_count == shard_index``."""
        return [j for k, j in enumerate(jobs) if index(k, j) % self.shard_count == self.shard_index]


@dataclass
class JobResult:
    planned: int
    produced: int = 0
    skipped: int = 0
    failed: list[str] = field(default_factory=list)
    stopped_early: bool = False
    seconds: float = 0.0


@dataclass(frozen=True)
class Lanes:
    """Calls in lanes: each lane's calls run one after another in one worker process of its own (the pool
    gets one process per lane), e.g. every call of a lane shares state a worker caches (an OLAT stack)."""

    lanes: tuple[tuple[tuple, ...], ...]

    def flat(self) -> list[tuple]:
        return [c for lane in self.lanes for c in lane]


def stage_name(key: str) -> str:
    """This process's staging folder name for ``key``: ``<key>.<host>.<pid>.<start>`` (``manifests.writers``)."""
    return f"{key}.{writer_tag()}"


def _stage_owner(name: str, keys: set[str]) -> tuple[str, Writer | None] | None:
    """(key, writer) of a staging folder name of one of ``keys``; writer None for the old ``<key>.<pid>``
    names (before names carried host and start time); None when the folder is not one of ``keys``."""
    parts = name.rsplit(".", 3)
    if len(parts) == 4 and parts[0] in keys:
        writer = Writer.parse(".".join(parts[1:]))
        if writer is not None:
            return parts[0], writer
    key, _, pid = name.rpartition(".")
    if key in keys and pid.isdigit():
        return key, None
    return None


def clear_stale_staging(out: Path, keys: set[str], lease_s: float = LEASE_S) -> list[Path]:
    """Remove the staging folders of *these* keys whose writer is dead (``manifests.writers.writer_alive``:
    on this host a pid that no longer runs or was recycled; on another host a lease older than ``lease_s``).
    Other shards' keys and live writers' folders, on any host, are kept; old-style ``<key>.<pid>`` folders
    of these keys are removed, as the rule before host-tagged names did. Returns what it removed."""
    staging = Path(out) / STAGING_DIR
    if not staging.is_dir():
        return []
    now = fs_now(staging)
    removed = []
    for entry in staging.iterdir():
        owner = _stage_owner(entry.name, keys)
        if owner is None or (owner[1] is not None and writer_alive(owner[1], entry, lease_s, now)):
            continue
        shutil.rmtree(entry, ignore_errors=True)
        removed.append(entry)
    if removed:
        log.info("removed %d staging folder(s) of dead writers in %s", len(removed), staging)
    return removed


def _temp_writer(tmp: Path, stem: str) -> Writer | int | None:
    """The writer of ``tmp`` (``.<stem>.<tag>-<random>.tmp<suffix>``): a Writer, a bare pid for the names
    before tags (``.<stem>.<pid>-<random>...``), None when the name carries neither."""
    head = tmp.name[len(stem) + 2:].split("-", 1)[0]
    if head.isdigit():
        return int(head)
    return Writer.parse(head)


def remove_stale_temps(folder: Path, names: Sequence[str], lease_s: float = LEASE_S) -> list[Path]:
    """Remove the temporaries (as ``manifests.atomic_path`` names them) of the files ``names`` in ``folder``
    whose writer is dead (the rule of :func:`clear_stale_staging`; a temporary's lease is its mtime). A live
    run's temporaries, on any host, are kept; so are names without a writer (their writer is unknown). Old
    names with a bare pid are judged as before: that pid on this host."""
    removed = []
    now = fs_now(Path(folder))  # the local clock when the folder cannot be written
    me = current_writer()
    for n in names:
        stem, suffix = Path(n).stem, Path(n).suffix
        for tmp in Path(folder).glob(f".{stem}.*.tmp{suffix}"):
            writer = _temp_writer(tmp, stem)
            if writer is None:
                continue
            if isinstance(writer, int):
                writer = Writer(me.host, writer, 0)
            if writer_alive(writer, tmp, lease_s, now):
                continue
            with contextlib.suppress(FileNotFoundError):
                tmp.unlink()
                removed.append(tmp)
    if removed:
        log.info("removed %d temporary file(s) of a killed run in %s", len(removed), folder)
    return removed


def failure_path(out: Path, key: str) -> Path:
    return Path(out) / FAILURES_DIR / f"{key}.json"


def publish_staged(out: Path, key: str, final: Path, marker: str, produce: Callable[[Path], None],
                   key_field: str = "key", complete: Callable[[Path], bool] | None = None) -> Status:
    """Produce one job in its staging folder and publish it by rename; never raises for the job's own errors.

    ``produce(stage)`` writes every file of the job into ``stage`` with ``marker`` (the completion record)
    last. A final folder without its marker (an older, interrupted layout) is replaced, and so is one that
    ``complete(final)`` (default: the marker is a file) finds damaged: a resume re-checks what it skips. Returns
    ``(key, status, message)``; a failure is recorded in ``OUT/failures/<key>.json`` as
    ``{key_field: key, "error": ..., "traceback": ...}``.
    """
    out, final = Path(out), Path(final)
    is_complete = complete or (lambda folder: (folder / marker).is_file())
    if is_complete(final):
        return key, "skipped", ""
    stage = out / STAGING_DIR / stage_name(key)  # this process's own: nobody else writes it
    shutil.rmtree(stage, ignore_errors=True)
    stage.mkdir(parents=True)
    try:
        with HEARTBEAT.hold(stage):  # its lease, for runs on other hosts that meet it
            produce(stage)
        if not (stage / marker).is_file():
            raise RuntimeError(f"job {key} wrote no {marker}")
        final.parent.mkdir(parents=True, exist_ok=True)
        if final.exists() and not is_complete(final):
            shutil.rmtree(final)  # an incomplete folder, or one whose record is damaged
        try:
            os.rename(stage, final)  # atomic publish of the complete folder
        except OSError:
            if is_complete(final):  # another worker published it first
                shutil.rmtree(stage, ignore_errors=True)
                return key, "skipped", ""
            raise
        with contextlib.suppress(FileNotFoundError):
            failure_path(out, key).unlink()
        return key, "produced", ""
    except Exception as exc:  # noqa: BLE001 - any job failure is recorded, the run goes on
        shutil.rmtree(stage, ignore_errors=True)
        if is_complete(final):  # another attempt (a retry elsewhere) published it meanwhile
            return key, "skipped", ""
        message = f"{type(exc).__name__}: {exc}"
        try:
            atomic_write(failure_path(out, key),
                         json.dumps({key_field: key, "error": message, "traceback": traceback.format_exc()}, indent=2))
        except OSError as record_exc:  # e.g. a full disk: the failure is still reported, the run still ends cleanly
            message += f" (and its failure record could not be written: {record_exc})"
        return key, "failed", message
    except BaseException:  # Ctrl-C, SystemExit: nothing half-made stays behind
        shutil.rmtree(stage, ignore_errors=True)
        raise


def run_jobs(func: Callable[..., Status | list[Status]], jobs: Sequence[tuple[str, tuple]], out: Path,
             cfg: JobConfig, *, done: Callable[[str], bool], desc: str, unit: str,
             batch: Callable[[list[tuple[str, tuple]]], list[tuple]] | None = None) -> JobResult:
    """Run ``func(*args)`` for every ``(key, args)`` of ``jobs`` (already this shard's) not yet ``done(key)``.

    ``func`` returns a :data:`Status` (normally through :func:`publish_staged`). Clears the stale staging of
    these keys first and again at the end (what workers killed during the run left; another host's only once
    its lease expired), shows one progress bar, stops after more than ``cfg.max_failures`` failures.

    ``batch`` (optional) groups the jobs still to do into calls that each produce several jobs (the pair
    engine's items of one OLAT subject-camera share a decoded stack): ``batch(todo)`` returns the argument
    tuples of those calls (or :class:`Lanes` of them, each lane pinned to one worker process), and
    ``func(*args)`` then returns one :data:`Status` per job it produced.
    """
    from manifests.progress import tqdm

    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    clear_stale_staging(out, {key for key, _ in jobs})
    if (out / FAILURES_DIR).is_dir():
        remove_stale_temps(out / FAILURES_DIR, [f"{key}.json" for key, _ in jobs])
    todo = [(key, args) for key, args in jobs if not done(key)]
    result = JobResult(planned=len(jobs), skipped=len(jobs) - len(todo))
    start = time.perf_counter()
    bar = tqdm(total=len(todo), desc=desc, unit=unit, disable=not cfg.progress, smoothing=0.1)

    def account(statuses: Status | list[Status]) -> bool:
        for key, state, message in statuses if isinstance(statuses, list) else [statuses]:
            if state == "produced":
                result.produced += 1
            elif state == "skipped":
                result.skipped += 1
            else:
                result.failed.append(key)
                log.warning("%s %s failed: %s", unit, key, message)
            bar.update(1)
        bar.set_postfix(failed=len(result.failed))
        return cfg.max_failures is not None and len(result.failed) > cfg.max_failures

    calls = [args for _, args in todo] if batch is None else batch(todo)
    try:
        result.stopped_early = dispatch(func, calls, cfg, account)
    finally:
        bar.close()
    _sweep_after_run(out, {key for key, _ in jobs}, done)
    result.seconds = time.perf_counter() - start
    if result.stopped_early:
        log.error("stopped: %d failures exceed --max-failures %s", len(result.failed), cfg.max_failures)
    return result


STAGING_GRACE_S = 10.0  # how long the end of a run waits for this host's orphaned writers to die


def _sweep_after_run(out: Path, keys: set[str], done: Callable[[str], bool]) -> None:
    """A worker killed mid-job (a node lost, its task retried elsewhere) left its staging: remove it once its
    writer is dead. A killed worker of this host may take a moment to die after its task was retried and
    published (Ray ends a lost raylet's workers asynchronously): wait up to ``STAGING_GRACE_S`` for those of
    published keys. Another host's are removed by a later run once their lease expired."""
    deadline = time.monotonic() + STAGING_GRACE_S
    here = current_writer().host
    while True:
        clear_stale_staging(out, keys)
        staging = Path(out) / STAGING_DIR
        left = [o for e in (staging.iterdir() if staging.is_dir() else []) if (o := _stage_owner(e.name, keys))]
        waiting = [k for k, w in left if w is not None and w.host == here and done(k)]
        if not waiting or time.monotonic() > deadline:
            if waiting:
                log.warning("%d staging folder(s) of finished jobs still have a live writer on this host: %s",
                            len(waiting), waiting[:5])
            return
        time.sleep(0.2)


# --------------------------------------------------------------------------- execution


PARENT_POLL_S = 0.25


def _exit_with_parent(parent_pid: int, poll_s: float = PARENT_POLL_S) -> None:
    """End this worker as soon as the process that started it is gone (SIGKILL of the parent alone leaves its
    workers re-parented; they must not go on producing and publishing for a run that no longer exists)."""
    import threading

    def watch() -> None:
        while True:
            if os.getppid() != parent_pid:
                os._exit(1)  # staging of the job in hand is cleared by the next run
            time.sleep(poll_s)

    threading.Thread(target=watch, name="exit-with-parent", daemon=True).start()


def worker_cores(slot: int, per_worker: int, allowed: Sequence[int]) -> tuple[int, ...]:
    """The cores of pool worker ``slot`` (0, 1, ...) with ``per_worker`` each: consecutive ones of ``allowed``
    (sorted), every worker its own while they last, then wrapping around (workers then share cores)."""
    cores = sorted(allowed)
    return tuple(cores[(slot * per_worker + j) % len(cores)] for j in range(min(per_worker, len(cores))))


def _confine(cores: Sequence[int]) -> None:
    """Confine every thread of this process (those already started too: BLAS starts its own at import) to
    ``cores``; threads started later inherit it."""
    for tid in os.listdir("/proc/self/task"):
        with contextlib.suppress(ProcessLookupError):  # a thread that ended meanwhile
            os.sched_setaffinity(int(tid), cores)


def _init_worker(threads: int, parent_pid: int | None = None, slot: Any = None, allowed: Sequence[int] = ()) -> None:
    """Give each pool worker its share of the cores (renderers and BLAS otherwise each start one thread per
    core, and N workers on N cores oversubscribe them N-fold) and tie its life to the parent's. With ``slot``
    (an int, or a shared counter the workers of one pool draw theirs from) it is confined to its ``threads``
    cores of ``allowed`` (:func:`worker_cores`)."""
    if slot is not None:
        if not isinstance(slot, int):
            with slot.get_lock():
                slot.value, slot = slot.value + 1, slot.value
        cores = worker_cores(slot, threads, allowed)
        _confine(cores)
        log.info("worker %d confined to cores %s", os.getpid(), list(cores))
    _cap_threads(threads)
    if parent_pid is not None:
        _exit_with_parent(parent_pid)


def usable_cores() -> tuple[int, ...]:
    """The cores this process may run on (its affinity: a ``taskset`` or a SLURM/cgroup cpuset narrows it), sorted;
    where the platform has no affinity, all of ``os.cpu_count()``."""
    try:
        return tuple(sorted(os.sched_getaffinity(0)))
    except AttributeError:  # not Linux
        return tuple(range(os.cpu_count() or 1))


def _pool_threads(cfg: JobConfig, workers: int) -> int:
    """Threads per pool worker: ``--cpus-per-worker``, else the cores this process may use over the workers."""
    return cfg.cpus_per_worker or max(1, len(usable_cores()) // workers)


def _allowed_cores(cfg: JobConfig, workers: int) -> tuple[int, ...]:
    """The cores this process may run on (workers are confined to their share of them, from the lowest), warning
    when ``workers`` x ``--cpus-per-worker`` exceeds them (workers then share cores), and when it leaves some of them
    free: slots are counted from the lowest core of this process's affinity, not coordinated across processes, so a
    second confined run with the same affinity on this host is confined to the same cores (give each concurrent run
    its own cpuset: ``taskset -c``, a SLURM allocation)."""
    allowed = usable_cores()
    if cfg.cpus_per_worker and workers * cfg.cpus_per_worker > len(allowed):
        log.warning("%d workers x %d cores exceed the %d cores this process may use: workers share cores",
                    workers, cfg.cpus_per_worker, len(allowed))
    elif cfg.cpus_per_worker and workers * cfg.cpus_per_worker < len(allowed):
        log.warning("workers confined to cores %s of the %d this process may use: another confined run on this "
                    "host takes the same cores unless each has its own cpuset (taskset -c, SLURM)",
                    list(allowed[:workers * cfg.cpus_per_worker]), len(allowed))
    return allowed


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


def dispatch(func: Callable[..., Any], calls: Sequence[tuple], cfg: JobConfig, account: Callable[[Any], bool]) -> bool:
    """Run ``func(*args)`` for every tuple of ``calls`` in-process (1 worker without ``cfg.cpus_per_worker``), in a
    spawned process pool (more workers, or confined ones), or on Ray; ``account(result)`` sees each result as it
    arrives and returns True to stop early.
    Returns whether it stopped early. ``func`` must be importable by name (pool and Ray pickle it).

    ``calls`` may be :class:`Lanes`: in the pool each lane then runs in a process of its own, its calls in
    order (Ray and one worker run them in lane order)."""
    if isinstance(calls, Lanes):
        if cfg.executor == "local" and cfg.workers > 1 and len(calls.lanes) > 1:
            return _run_lanes(func, calls, cfg, account)
        calls = calls.flat()
    if cfg.executor == "ray":
        return _run_ray(func, calls, cfg, account)
    if cfg.workers == 1 and cfg.cpus_per_worker is None:
        return any(account(func(*args)) for args in calls)
    return _run_pool(func, calls, cfg, account)


def _run_pool(func, calls, cfg: JobConfig, account) -> bool:
    # spawn: bpy and Mitsuba hold threads and global state that must not be forked.
    context = get_context("spawn")
    threads = _pool_threads(cfg, cfg.workers)
    confine = () if cfg.cpus_per_worker is None else (context.Value("i", 0), _allowed_cores(cfg, cfg.workers))
    with _spawn_safe_sys_path(), ProcessPoolExecutor(
        max_workers=cfg.workers, mp_context=context, initializer=_init_worker,
        initargs=(threads, os.getpid(), *confine),
    ) as pool:
        pending: set = set()
        queue = list(reversed(calls))
        try:
            while queue or pending:
                while queue and len(pending) < 2 * cfg.workers:
                    pending.add(pool.submit(func, *queue.pop()))
                done, pending = wait(pending, return_when=FIRST_COMPLETED)
                for fut in done:
                    if account(fut.result()):
                        for f in pending:
                            f.cancel()
                        return True
        except BaseException:  # Ctrl-C or an error: start nothing more, let the running jobs end
            for f in pending:
                f.cancel()
            raise
    return False


PACKAGES = ("manifests", "hdri", "renderers", "datagen", "nersemble_scan")  # the floors (docs/architecture.md)
DIST_NAME = "opendelight-datagen"
_IDENTITY: dict[str, str] = {}


class CodeMismatch(ValueError):
    """A Ray worker runs other code than the driver (another version, or the same version edited)."""


def toolkit_version() -> str:
    """The opendelight-datagen version of the imported source (``datagen.__version__``): what the code running
    here declares, also from a checkout or as ``--ray-ship-code`` ships it, where no installed metadata exists
    (or an installed wheel's would name other code). The one source for the toolkit's version: the Ray identity
    check and the dataset card both read it."""
    import datagen

    return str(datagen.__version__)


def code_identity() -> dict[str, str]:
    """This process's toolkit: its version and a sha256 over the source of its packages (the same version number
    with edited code differs too). Computed once per process.

    The version is the one the imported source declares (``datagen.__version__``), not the installed
    distribution's metadata: ``--ray-ship-code`` ships the package folders without any ``*.dist-info``, so a node
    that has only the dependencies installed would report "not installed" and be refused, and a checkout on
    ``PYTHONPATH`` in front of an installed wheel would report the wheel's version for code that is not the wheel."""
    if not _IDENTITY:
        import hashlib
        import importlib.util

        version = toolkit_version()
        digest = hashlib.sha256()
        for pkg in PACKAGES:  # each where this process imports it from (--ray-ship-code puts each apart)
            spec = importlib.util.find_spec(pkg)  # locates, does not import
            folder = Path(next(iter(spec.submodule_search_locations))) if spec and spec.submodule_search_locations else None
            for f in sorted(folder.rglob("*.py")) if folder else []:
                digest.update(f"{pkg}/{f.relative_to(folder).as_posix()}".encode() + b"\0" + f.read_bytes() + b"\0")
        root = Path(__file__).resolve().parents[1]
        _IDENTITY.update(version=version, source_sha256=digest.hexdigest(), root=str(root))
    return dict(_IDENTITY)


def _check_identity(expected: dict[str, str]) -> None:
    mine = code_identity()
    if (mine["version"], mine["source_sha256"]) != (expected["version"], expected["source_sha256"]):
        import socket

        raise CodeMismatch(
            f"Ray worker on host {socket.gethostname()}: {DIST_NAME} {mine['version']} (source "
            f"{mine['source_sha256'][:12]}, {mine['root']}) differs from the driver's {expected['version']} (source "
            f"{expected['source_sha256'][:12]}) (install the same code on every node, or pass --ray-ship-code "
            "to ship the driver's; see docs/scale.md)")


THREAD_VARS = ("OPENDELIGHT_THREADS", "OMP_NUM_THREADS", "MKL_NUM_THREADS", "OPENBLAS_NUM_THREADS",
               "OPENCV_FOR_THREADS_NUM")  # what :func:`_cap_threads` sets


def _cap_threads(threads: int) -> None:
    """Renderer, torch, BLAS and OpenCV threads of this process (set before they start; Mitsuba and Cycles read
    ``OPENDELIGHT_THREADS`` when they initialise). OpenCV's own pool (pthreads in opencv-python) ignores
    ``OMP_NUM_THREADS``: it reads ``OPENCV_FOR_THREADS_NUM`` where cv2 is imported later, and is set with
    ``cv2.setNumThreads`` where it is already imported (cv2 is not imported for it: a renderer worker needs none)."""
    import sys

    for var in THREAD_VARS:
        os.environ[var] = str(threads)
    cv2 = sys.modules.get("cv2")
    if cv2 is not None and hasattr(cv2, "setNumThreads"):
        cv2.setNumThreads(threads)
    _cap_loaded_openblas(threads)


def loaded_numpy_openblas() -> list:
    """The OpenBLAS libraries of numpy's wheel (``numpy.libs/libopenblas*``) that this process has loaded, as
    ``ctypes.CDLL`` handles (none where numpy is not imported or ships none)."""
    import ctypes
    import glob
    import sys

    numpy = sys.modules.get("numpy")
    if numpy is None:
        return []
    libs = os.path.join(os.path.dirname(os.path.dirname(numpy.__file__)), "numpy.libs")
    out = []
    for path in sorted(glob.glob(os.path.join(libs, "libopenblas*"))):
        try:
            out.append(ctypes.CDLL(path, mode=os.RTLD_NOLOAD | os.RTLD_LAZY))
        except OSError:  # not loaded by this process
            continue
    return out


def _cap_loaded_openblas(threads: int) -> None:
    """Cap numpy's OpenBLAS where it is already loaded (it reads ``OPENBLAS_NUM_THREADS`` only when it loads, and a
    spawned worker imports numpy with this module, before its initializer runs): its ``openblas_set_num_threads``
    (the 64-bit-integer build's name ends in ``64_``), in the library file numpy's wheel ships
    (:func:`loaded_numpy_openblas`)."""
    for lib in loaded_numpy_openblas():
        for name in ("openblas_set_num_threads64_", "openblas_set_num_threads", "scipy_openblas_set_num_threads64_"):
            if hasattr(lib, name):
                getattr(lib, name)(int(threads))
                break


def _small(result: Any) -> bool:
    """A task's result is a Status or a list of them: keys and messages, never arrays (workers write)."""
    items = result if isinstance(result, list) else [result]
    return all(isinstance(x, tuple) and len(x) == 3 and all(isinstance(v, str) for v in x) for x in items)


def ray_task(func: Callable[..., Any], expected: dict[str, str], threads: int, *args: Any) -> Any:
    """What runs on a Ray worker: check the code is the driver's, cap threads to the task's CPUs, run ``func``
    (which writes its outputs to the shared OUT itself) and return its small result."""
    _check_identity(expected)
    _cap_threads(threads)
    result = func(*args)
    if not _small(result):
        raise TypeError(f"{getattr(func, '__name__', func)} returned {type(result).__name__}, not statuses: "
                        "jobs write their outputs and return only (key, status, message)")
    return result


def ray_chunk(func: Callable[..., Any], expected: dict[str, str], threads: int, calls: Sequence[tuple]) -> list[Any]:
    """Several calls in one Ray task (:func:`ray_task` each, in order): their results, in order."""
    return [ray_task(func, expected, threads, *args) for args in calls]


RAY_TASKS_PER_WORKER = 8  # calls go to Ray in chunks: about this many tasks per worker slot, at least
RAY_MAX_CHUNK = 8  # and at most this many calls per task


def ray_chunks(calls: Sequence[tuple], workers: int) -> list[list[tuple]]:
    """The calls in consecutive chunks, one Ray task each: a task's scheduling and result round trip through the
    driver costs CPU on the driver and the raylets (which share the workers' cores) and leaves the worker idle
    meanwhile, once per task; a chunk pays it once for several calls. At least ``RAY_TASKS_PER_WORKER`` tasks per
    worker slot keep the load balanced (the last chunks end within one chunk of each other); a task retried on
    another node redoes only its chunk's unpublished items (publish_staged skips the published)."""
    size = max(1, min(RAY_MAX_CHUNK, len(calls) // (RAY_TASKS_PER_WORKER * max(1, workers))))
    return [list(calls[k:k + size]) for k in range(0, len(calls), size)]


def ray_init_kwargs(cfg: JobConfig) -> dict[str, Any]:
    """How the driver joins (``--ray-address``) or starts Ray, with the driver's code shipped when asked. Ray's
    own log lines follow this process's level: under ``-q`` (warnings and errors only) its INFO lines ("Started a
    local Ray instance", one "Pushing file package" per shipped package) stay off stderr, and the workers get
    ``OPENDELIGHT_QUIET`` (no progress bars) through the runtime environment. Used only when this process starts or
    joins Ray itself: where Ray is already initialised (a caller's ``ray.init``), none of this, the runtime_env
    included, is applied (:func:`_run_ray` logs a warning when that drops a runtime_env)."""
    from manifests import progress

    kwargs: dict[str, Any] = {"log_to_driver": False, "logging_level": max(logging.INFO, logging.getLogger().level)}
    if cfg.ray_address:
        kwargs["address"] = cfg.ray_address
    else:
        kwargs.update(num_cpus=max(1, math.ceil(cfg.workers * cfg.cpus_per_task)), include_dashboard=False)
    if cfg.ray_ship_code:
        import importlib.util

        folders = [next(iter(importlib.util.find_spec(pkg).submodule_search_locations)) for pkg in PACKAGES]
        kwargs["runtime_env"] = {"py_modules": folders,
                                 "env_vars": {"PYTHONDONTWRITEBYTECODE": "1"}}
    if progress.quiet():  # -q reaches a cluster's workers too (a local Ray's inherit this process's environment)
        env = kwargs.setdefault("runtime_env", {}).setdefault("env_vars", {})
        env[progress.QUIET_ENV] = "1"
    return kwargs


RAY_OPTIONS = {"CPU": "--cpus-per-task", "GPU": "--gpus-per-task", "memory": "--memory-per-task-gb"}


def ray_request(cfg: JobConfig) -> dict[str, float]:
    """What one task asks Ray for, in Ray's resource names and units (memory in bytes)."""
    request = {"CPU": float(cfg.cpus_per_task)}
    if cfg.gpus_per_task:
        request["GPU"] = float(cfg.gpus_per_task)
    if cfg.memory_per_task_gb:
        request["memory"] = float(int(cfg.memory_per_task_gb * 2**30))
    return request


RAY_REMOTE_KEYS = {"CPU": "num_cpus", "GPU": "num_gpus", "memory": "memory"}


def ray_remote_options(request: dict[str, float]) -> dict[str, Any]:
    """``request`` (:func:`ray_request`) as ``ray.remote`` options (memory in whole bytes)."""
    return {RAY_REMOTE_KEYS[k]: int(v) if k == "memory" else v for k, v in request.items()}


def ray_unfit(request: dict[str, float], nodes: Sequence[dict[str, Any]]) -> str | None:
    """Why no alive node of the cluster (``ray.nodes()``) can ever run one task of ``request``, or None when one
    can, naming per node (nodes alike in what is asked counted together) what falls short. Ray queues such a
    task forever without a word to the driver; the run would wait in silence."""
    alive = [n.get("Resources", {}) for n in nodes if n.get("Alive")]
    if any(all(res.get(k, 0.0) >= v for k, v in request.items()) for res in alive):
        return None

    def shown(key: str, value: float) -> str:
        return f"{value / 2**30:.1f} GB" if key == "memory" else f"{value:g}"

    short = [k for k in request if not any(res.get(k, 0.0) >= request[k] for res in alive)] or list(request)
    asked = ", ".join(f"{RAY_OPTIONS[k]} {shown(k, request[k])}" for k in short)
    # alike = alike as shown (Ray's per-node memory differs by a few bytes) and on the same side of each ask
    kinds: dict[tuple, tuple[dict[str, float], int]] = {}
    for res in alive:
        has = {k: res.get(k, 0.0) for k in request}
        kind = tuple((shown(k, has[k]), has[k] >= request[k]) for k in request)
        first, count = kinds.get(kind, (has, 0))
        kinds[kind] = (first, count + 1)
    per_node = []
    for has, count in sorted(kinds.values(), key=lambda hc: -hc[1]):
        met = ", ".join(f"{k} {shown(k, has[k])}" for k in request if has[k] >= request[k])
        lacks = ", ".join(f"{k} {shown(k, has[k])}" for k in request if has[k] < request[k])
        node = f"{count} nodes" if count > 1 else "the node" if met else "1 node"
        per_node.append(f"{node}{' with ' + met if met else ''} {'have' if count > 1 else 'has'} {lacks}")
    return (f"{asked}: no node of the Ray cluster can run one task ({len(alive)} node(s) alive"
            + (": " + "; ".join(per_node) if per_node else "") + ") "
            "(ask for at most what one node has, or start a node that has it first)")


RAY_FIT_GRACE_S = 30.0  # how long a request no alive node can hold waits for nodes still joining
RAY_FIT_POLL_S = 2.0


def ray_wait_fit(request: dict[str, float], nodes: Callable[[], Sequence[dict[str, Any]]],
                 grace_s: float = RAY_FIT_GRACE_S, *, poll_s: float = RAY_FIT_POLL_S,
                 sleep: Callable[[float], None] = time.sleep,
                 clock: Callable[[], float] = time.monotonic) -> str | None:
    """:func:`ray_unfit` of ``nodes()``, asked again every ``poll_s`` for up to ``grace_s`` while it is not None:
    an autoscaling or SLURM-started cluster is still adding nodes when the driver joins. None as soon as a node
    can run one task; else the last reason, saying how long it waited."""
    start = clock()
    deadline = start + grace_s
    unfit = ray_unfit(request, nodes())
    if unfit and grace_s > 0:
        log.warning("no node of the Ray cluster can run one task yet: waiting up to %g s for nodes to join", grace_s)
    while unfit and clock() < deadline:
        sleep(min(poll_s, max(0.0, deadline - clock())))
        unfit = ray_unfit(request, nodes())
    if unfit and grace_s > 0:
        unfit += f" (waited {clock() - start:.0f} s for nodes to join)"
    return unfit


def ray_fit_grace_s(cfg: JobConfig) -> float:
    """How long a request no alive node can hold waits for nodes to join: the grace period when joining a
    cluster (``--ray-address``), none for the local Ray this process starts (no node will ever join it)."""
    return RAY_FIT_GRACE_S if cfg.ray_address else 0.0


def _run_lanes(func, lanes: Lanes, cfg: JobConfig, account) -> bool:
    """One single-process pool per lane (strict affinity: a lane's calls always meet the same process and
    what it caches); the cores are shared out as in :func:`_run_pool`."""
    threads = _pool_threads(cfg, len(lanes.lanes))
    allowed = None if cfg.cpus_per_worker is None else _allowed_cores(cfg, len(lanes.lanes))
    pools = []
    pending: dict = {}
    queues = [list(reversed(lane)) for lane in lanes.lanes]
    try:
        with _spawn_safe_sys_path():  # the processes start with the first submits
            for k, q in enumerate(queues):
                confine = () if allowed is None else (k, allowed)
                pools.append(ProcessPoolExecutor(max_workers=1, mp_context=get_context("spawn"),
                                                 initializer=_init_worker, initargs=(threads, os.getpid(), *confine)))
                if q:
                    pending[pools[k].submit(func, *q.pop())] = k
        while pending:
            done, _ = wait(list(pending), return_when=FIRST_COMPLETED)
            for fut in done:
                k = pending.pop(fut)
                if account(fut.result()):
                    return True
                if queues[k]:
                    pending[pools[k].submit(func, *queues[k].pop())] = k
        return False
    finally:  # Ctrl-C, an error or an early stop: start nothing more, let the running calls end
        for f in pending:
            f.cancel()
        for pool in pools:
            pool.shutdown(wait=True, cancel_futures=True)


@contextlib.contextmanager
def _sigterm_kept():
    """Keep this process's SIGTERM handler across ``ray.init``, which replaces it with its own ``sys.exit`` (the
    driver then aborted, exit 134, with Ray's stack dump, where a preempted run must unwind and exit 143 like a
    local one: datagen.errors)."""
    import signal
    import threading

    main = threading.current_thread() is threading.main_thread()
    previous = signal.getsignal(signal.SIGTERM) if main else None
    try:
        yield
    finally:
        if previous is not None:
            signal.signal(signal.SIGTERM, previous)


def _run_ray(func, calls, cfg: JobConfig, account) -> bool:
    import ray

    started_here = not ray.is_initialized()
    if started_here:
        with _sigterm_kept():
            ray.init(**ray_init_kwargs(cfg))
    elif "runtime_env" in (kwargs := ray_init_kwargs(cfg)):
        log.warning("Ray was already initialised in this process: the runtime_env asked here (%s) is not applied; "
                    "the workers keep that ray.init's (shipped code, -q's OPENDELIGHT_QUIET only if it gave them)",
                    ", ".join(sorted(kwargs["runtime_env"])))
    threads = max(1, int(cfg.cpus_per_task))
    request = ray_request(cfg)
    options = {**ray_remote_options(request), "max_retries": 3}  # retries: a lost node's tasks
    expected = code_identity()
    try:
        unfit = ray_wait_fit(request, ray.nodes, ray_fit_grace_s(cfg))
        if unfit:
            raise ValueError(unfit)
        remote = ray.remote(**options)(ray_chunk)
        pending = [remote.remote(func, expected, threads, chunk) for chunk in ray_chunks(calls, cfg.workers)]
        while pending:
            done, pending = ray.wait(pending, num_returns=1)
            for ref in done:
                try:
                    result = ray.get(ref)
                except CodeMismatch as exc:  # Ray raises the worker's exception as an instance of its class
                    for r in pending:
                        ray.cancel(r)
                    raise CodeMismatch(str(exc).splitlines()[-1].split("CodeMismatch: ")[-1]) from None
                if any(account(r) for r in result):  # stops at the first that asks to
                    for r in pending:
                        ray.cancel(r)
                    return True
        return False
    finally:
        if started_here:
            ray.shutdown()
