"""Group affinity of the OLAT pair engine (issue 21, deliverable 6): multi-camera runs with 1 and 2 workers,
with affinity (whole subject-cameras per worker, ``datagen.pairs.engine.group_lanes``) and without (every
group split over the workers, the engine before this change), and the same engine on one camera.

Rates are pairs/min over the middle 80 % of publish times (each ``record.json`` is written last), and over
the whole run; the ratios are measured back to back in one process, the figures to trust on a shared machine.
Each run also prints its longest pause between publishes inside that window, in seconds and in pair-times of
the same run (with one worker and two cameras it was the camera switch, the second camera's fixed cost), the
figure that does not depend on the load changing between runs, each subject-camera's own rate (its first pair
to its last: with one worker the first camera's pairs share the core with the second camera's decode ahead,
the second's do not), and the camera switch's own pause (the wait for the second camera's first pair: with its
stack prepared ahead it is no longer the longest, the pauses at call starts are); ``--one-worker`` runs only
the 1-worker cases.

    PYTHONPATH=$PWD .venv/bin/python bench/bench_group_affinity.py --olat OLAT_DIR --per-view 64 --resolution 128

(OLAT_DIR: ``datagen olat synth --cameras 2 --scan SCAN ...``; a face is needed for the alignment.)

Every run also prints its CPU (user + system of this process and its workers, sampled every 0.25 s): CPU-s
per pair and cores busy over the middle window and the whole run (the efficiency figure the load changes
least), and for each worker's pairs' thread the shares of the window it ran, waited runnable for a core, and
was blocked (``/proc/PID/schedstat``). ``--cpus-per-worker C`` confines every worker of every configuration to C
cores of its own, its threads capped to C (``datagen pairs --cpus-per-worker``; one worker then runs in a
process of its own too) and prints 2 workers x C / 1 worker x C: the equal-resource comparison. ``--threads``
prints where this process's CPU went by thread role (the in-process one-worker runs: pairs, publish, decode
ahead, native pools); ``--only NAME ...`` runs only the configurations named as printed.

``--avif DIR`` runs the same cases again, in the same process right after the EXR ones, on the released form of
the same frames: 8-bit AVIF at quality 95, gamma 2.2, 350 files with the extra frame at the end, the full-lit
frames re-made as the release makes them (``datagen.olat.release.write_release_capture``), at the EXR frames'
own size (``datagen olat synth --release`` writes portrait frames, 1.9x the pixels of a square one). DIR is
made from OLAT_DIR once (about 0.4 s per 1024^2 frame; every subject of each camera) and reused when its
``avif_copy.json`` names the same source, cameras and capture ids (else rebuilt).
"""

from __future__ import annotations

import argparse
import os
import resource
import shutil
import sys
import tempfile
import threading
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from datagen.cli import main as datagen  # noqa: E402
from manifests.cli_types import positive_int  # noqa: E402


def _publish_times(out: Path) -> tuple[np.ndarray, int, int]:
    t = np.sort([p.stat().st_mtime_ns * 1e-9 for p in out.glob("samples/*/record.json")])
    lo, hi = int(0.1 * len(t)), int(0.9 * len(t)) - 1
    if hi - lo < 2:
        raise SystemExit(f"{out}: too few pairs ({len(t)})")
    return t, lo, hi


def middle_rate(out: Path) -> float:
    """Pairs per minute over the middle 80 % of the publish times."""
    t, lo, hi = _publish_times(out)
    return 60.0 * (hi - lo) / float(t[hi] - t[lo])


def largest_stall(out: Path) -> tuple[float, float]:
    """The longest pause between two publishes inside the middle 80 % (with one worker and 2 cameras: the camera
    switch, i.e. the second camera's fixed cost), in seconds and in pair-times of the same window without it,
    so both at the same load: the goal needs it at most 1.6 n / 9 pair-times."""
    t, lo, hi = _publish_times(out)
    gaps = np.diff(t[lo : hi + 1])
    stall = float(gaps.max())
    pair_s = (float(t[hi] - t[lo]) - stall) / (len(gaps) - 1)
    return stall, stall / pair_s - 1.0


def _publishes(out: Path) -> tuple[np.ndarray, list[str]]:
    """Every publish in time order: its time (s) and its subject-camera. Sample ids end in ``-<view>-<k>``, so
    the group is the id without its last part."""
    paths = sorted(out.glob("samples/*/record.json"), key=lambda p: p.stat().st_mtime_ns)
    return np.array([p.stat().st_mtime_ns * 1e-9 for p in paths]), [p.parent.name.rsplit("-", 1)[0] for p in paths]


def switch_pause(out: Path) -> tuple[float, float] | None:
    """The longest wait for a subject-camera's first pair (its first publish after the last publish before it:
    with one worker, the camera switch), in seconds and in pair-times of the middle window without the longest
    pause (as :func:`largest_stall`); None with one subject-camera."""
    t, groups = _publishes(out)
    firsts = [k for k in range(1, len(groups)) if groups[k] not in groups[:k]]
    if not firsts:
        return None
    pause = max(float(t[k] - t[k - 1]) for k in firsts)
    t_sorted, lo, hi = _publish_times(out)
    gaps = np.diff(t_sorted[lo : hi + 1])
    pair_s = (float(t_sorted[hi] - t_sorted[lo]) - float(gaps.max())) / (len(gaps) - 1)
    return pause, pause / pair_s - 1.0


def group_rates(out: Path) -> list[tuple[str, int, float]]:
    """Each subject-camera's pairs and its pairs/min from its first publish to its last (a run with one camera
    has one; with one worker and two, the first camera's pairs share the core with the second camera's decode
    ahead, the second's do not): ``(group, pairs, rate)`` in the order the groups started."""
    times: dict[str, list[float]] = {}
    for when, group in zip(*_publishes(out), strict=True):
        times.setdefault(group, []).append(float(when))
    return [(g, len(t), 60.0 * (len(t) - 1) / (t[-1] - t[0]) if len(t) > 1 and t[-1] > t[0] else float("nan"))
            for g, t in times.items()]  # fmt: skip


TICK_S = 1.0 / os.sysconf("SC_CLK_TCK")


def _task_cpu_s(stat: Path) -> float:
    """user + system CPU seconds of one ``/proc/.../stat`` (a process or one of its threads); 0 if it is gone."""
    try:
        fields = stat.read_text().rsplit(")", 1)[1].split()
    except (OSError, IndexError):
        return 0.0
    return (int(fields[11]) + int(fields[12])) * TICK_S


def _child_pids() -> list[int]:
    """This process's live children (the pool workers: datagen runs in this process), not multiprocessing's
    resource tracker (started by the first pool, it stays)."""
    pids: list[int] = []
    for entry in os.scandir("/proc/self/task"):
        try:
            pids += [int(pid) for pid in Path(entry.path, "children").read_text().split()]
        except OSError:
            continue
    return [pid for pid in pids if b"resource_tracker" not in _cmdline(pid)]


def _cmdline(pid: int) -> bytes:
    try:
        return Path(f"/proc/{pid}/cmdline").read_bytes()
    except OSError:
        return b""


def _thread_kind(name: str) -> str:
    """A thread name reduced to its role (``publish_0`` -> ``publish``, ``olat-prefetch-S-C`` -> ``olat-prefetch``)."""
    for prefix in ("publish", "olat-prefetch", "olat-decode", "ThreadPoolExecutor", "Thread-"):
        if name.startswith(prefix):
            return prefix
    return name if name != "native" else "native (BLAS, OpenCV, OpenEXR pools)"


class CpuMeter:
    """CPU seconds of this process and its children over a run, sampled every ``period_s`` (wall clock, as the
    publish times are): the total at any time inside the run by interpolation, and this process's CPU by thread
    role (Python threads by name; the others, BLAS, OpenEXR and OpenCV pools, as ``native``; a thread's last
    ``period_s`` before it ends is lost, counted as ``unattributed`` with everything the samples missed).
    The run's total is exact: ``getrusage`` of this process and of its reaped children, less the meter's own
    thread (about 1 % of a core)."""

    def __init__(self, period_s: float = 0.25) -> None:
        self.period_s = period_s
        self.samples: list[tuple[float, float]] = []
        self.meter_s = 0.0  # CPU of the meter's own thread so far
        self.sched: dict[int, list[tuple[float, float, float]]] = {}  # pid: (time, on a core s, runnable s)
        self.threads: dict[int, tuple[str, float]] = {}
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, name="cpu-meter", daemon=True)

    @staticmethod
    def _rusage_s() -> float:
        own, kids = resource.getrusage(resource.RUSAGE_SELF), resource.getrusage(resource.RUSAGE_CHILDREN)
        return own.ru_utime + own.ru_stime + kids.ru_utime + kids.ru_stime

    def _sample(self) -> None:
        names = {t.native_id: t.name for t in threading.enumerate()}
        for entry in os.scandir("/proc/self/task"):
            tid = int(entry.name)
            cpu = _task_cpu_s(Path(entry.path, "stat"))
            name = _thread_kind(names.get(tid, "native"))
            self.threads[tid] = (name, max(cpu, self.threads.get(tid, (name, 0.0))[1]))
        kids = resource.getrusage(resource.RUSAGE_CHILDREN)
        children = _child_pids()
        live = sum(_task_cpu_s(Path(f"/proc/{pid}/stat")) for pid in children)
        now = time.time()
        workers = [pid for pid in children if b"spawn_main" in _cmdline(pid)]  # the pool's (not a helper's)
        for pid in workers or [os.getpid()]:  # the pairs' thread: a worker's main thread, or this one's
            try:
                run_ns, wait_ns, _ = Path(f"/proc/{pid}/task/{pid}/schedstat").read_text().split()
            except (OSError, ValueError):
                continue
            self.sched.setdefault(pid, []).append((now, int(run_ns) * 1e-9, int(wait_ns) * 1e-9))
        own = resource.getrusage(resource.RUSAGE_SELF)
        total = own.ru_utime + own.ru_stime + kids.ru_utime + kids.ru_stime + live - self.meter_s
        self.samples.append((time.time(), total))

    def _run(self) -> None:
        while not self._stop.wait(self.period_s):
            self._sample()
            self.meter_s = time.thread_time()

    def __enter__(self) -> CpuMeter:
        self.start_s = self._rusage_s()
        self.start_threads = {t: c for t, (_, c) in self.threads.items()}
        self._sample()
        self.start_threads = {t: c for t, (_, c) in self.threads.items()}
        self._thread.start()
        return self

    def __exit__(self, *exc: object) -> None:
        self._stop.set()
        self._thread.join()
        self._sample()
        self.total_s = self._rusage_s() - self.start_s - self.meter_s

    def cpu_at(self, t: float) -> float:
        times, cpus = np.array([s[0] for s in self.samples]), np.array([s[1] for s in self.samples])
        return float(np.interp(t, times, cpus))

    def by_role(self) -> dict[str, float]:
        """This process's CPU seconds over the run by thread role, the run's total left over as unattributed."""
        roles: dict[str, float] = {}
        for tid, (name, cpu) in self.threads.items():
            if name != "cpu-meter":
                roles[name] = roles.get(name, 0.0) + cpu - self.start_threads.get(tid, 0.0)
        live_kids = self.total_s - sum(roles.values())
        roles["unattributed (children, ended threads)"] = live_kids
        return roles


def window_sched(out: Path, meter: CpuMeter) -> list[tuple[float, float]]:
    """Per worker (each process's main thread, which computes the pairs) over the middle 80 % of the publish
    times: the shares of the wall time it ran on a core and it waited, runnable, for one (the rest it was
    blocked: a lock, a future, the disk, or on a one-core worker its own other threads on the core). Processes
    whose samples do not span the window, or that never ran in it (an idle child of the pool), are left out."""
    t, lo, hi = _publish_times(out)
    a, b = float(t[lo]), float(t[hi])
    shares = []
    for rows in meter.sched.values():
        times = np.array([r[0] for r in rows])
        if len(rows) < 2 or times[0] > a or times[-1] < b:
            continue
        run = np.interp([a, b], times, [r[1] for r in rows])
        wait = np.interp([a, b], times, [r[2] for r in rows])
        share = (float(run[1] - run[0]) / (b - a), float(wait[1] - wait[0]) / (b - a))
        if share[0] > 0.001:
            shares.append(share)
    return shares


def window_cpu(out: Path, meter: CpuMeter) -> tuple[float, float]:
    """CPU seconds per pair and cores busy (CPU over wall) in the middle 80 % of the publish times."""
    t, lo, hi = _publish_times(out)
    cpu = meter.cpu_at(float(t[hi])) - meter.cpu_at(float(t[lo]))
    return cpu / (hi - lo), cpu / float(t[hi] - t[lo])


def run(common: list[str], out: Path, workers: int, affinity: bool, cpus_per_worker: int | None = None) -> dict:
    """One configuration: rates, pauses and CPU (whole run and the middle window)."""
    import datagen.pairs.engine as engine

    shutil.rmtree(out, ignore_errors=True)
    saved = engine.group_lanes
    if not affinity:
        engine.group_lanes = lambda todo, workers: None  # the engine before: every group split over the workers
    confine = [] if cpus_per_worker is None else ["--cpus-per-worker", str(cpus_per_worker)]
    try:
        with CpuMeter() as meter:
            start = time.perf_counter()
            status = datagen(["-q", *common, "--out", str(out), "--workers", str(workers), "--no-progress", *confine])
            wall = time.perf_counter() - start
    finally:
        engine.group_lanes = saved
    if status != 0:
        raise SystemExit(f"pairs olat failed with status {status}")
    n = len(list(out.glob("samples/*/record.json")))
    cpu_pair, cores = window_cpu(out, meter)
    return {"mid": middle_rate(out), "whole": 60.0 * n / wall, "n": n, "stall": largest_stall(out),
            "cpu_pair": cpu_pair, "cores": cores, "cpu_pair_run": meter.total_s / n, "cores_run": meter.total_s / wall,
            "roles": meter.by_role(), "sched": window_sched(out, meter)}  # fmt: skip


def hdri_library(given: Path | None, work: Path) -> Path:
    """The HDRI library to sample: ``given``, else the builtin maps indexed into ``work/lib``."""
    if given is not None:
        return given
    assert datagen(["-q", "hdri", "index", "--builtin", "--out", str(work / "lib")]) == 0
    return work / "lib"


def source_captures(src: Path, cameras: list[str]) -> dict[str, list[str]]:
    """``{camera: [capture id, ...]}`` of the EXR root ``src``, every subject of each camera, sorted."""
    captures = {cam: sorted(p.name for p in (src / cam).iterdir() if p.is_dir()) for cam in cameras}
    empty = [cam for cam, ids in captures.items() if not ids]
    if empty:
        raise SystemExit(f"{src}: no capture folders under {empty}")
    return captures


def avif_copy(src: Path, dst: Path, cameras: list[str]) -> Path:
    """The 8-bit AVIF release form of the EXR root ``src`` at ``dst`` (same frames, same size; made once): per
    camera and subject the OLAT frames by light index, one linear scale per subject (from its first camera, as
    ``write_release``), then ``write_release_capture``. Light files and calibration copied.

    ``dst/avif_copy.json`` records the source, the cameras and their capture ids and the release settings; a copy
    is reused only when all of them match, else rebuilt (the old copy's own files removed first, by its record)."""
    import json

    from datagen.olat.reader import load_light_files, open_capture
    from datagen.olat.release import ReleaseConfig, release_scale, write_release_capture
    from manifests import atomic_write

    cfg = ReleaseConfig()
    captures = source_captures(src, cameras)
    want = {
        "source": str(src.resolve()),
        "cameras": captures,
        "release": "faceolat-avif",
        "bit_depth": cfg.bit_depth,
        "quality": cfg.quality,
    }
    done = dst / "avif_copy.json"
    if done.is_file():
        try:
            old = json.loads(done.read_text())
        except (OSError, ValueError):
            old = {}
        if all(old.get(k) == v for k, v in want.items()):
            return dst
        print(
            f"{done}: made from {old.get('source')} {old.get('cameras')}, not {want['source']} {captures}: rebuilding",
            flush=True,
        )
        done.unlink()
        made = [dst / rel for rel in old.get("files", {})]  # only what that copy wrote
        for path in made:
            path.unlink(missing_ok=True)
        folders = {d for p in made for d in p.parents if d != dst and dst in d.parents}
        for folder in sorted(folders, key=lambda d: len(d.parts), reverse=True):  # emptied ones, deepest first
            if folder.is_dir() and not any(folder.iterdir()):
                folder.rmdir()
    for cam in cameras:  # a capture folder left in dst would be read as one more subject
        stale = sorted(p.name for p in (dst / cam).glob("*") if p.is_dir() and p.name not in captures[cam])
        if stale:
            raise SystemExit(f"{dst / cam}: capture folders not in {src / cam}: {stale} (not made here; remove them)")
    lights = load_light_files(src)
    dst.mkdir(parents=True, exist_ok=True)
    for name in ("light_pattern_per_frame.json", "light_pattern_metadata.json"):
        shutil.copy2(src / name, dst / name)
    if (src / "calibration").is_dir():
        shutil.copytree(src / "calibration", dst / "calibration", dirs_exist_ok=True)
    scales: dict[str, float] = {}
    files: dict[str, str] = {}
    for cam in cameras:
        for capture_id in captures[cam]:
            cap = open_capture(src, cam, capture_id)
            h, w = cap.image_size()
            olat = np.empty((lights.n_lights, h, w, 3), np.float32)
            for li, frame in enumerate(lights.frame_of_light()):
                olat[li] = cap.read(int(frame))
            if capture_id not in scales:
                scales[capture_id] = release_scale(olat, cfg.olat_peak)
            olat *= np.float32(scales[capture_id])
            files.update(write_release_capture(dst, cam, capture_id, olat, lights.frame_light, cfg, ground_truth=False))
            del olat
    atomic_write(done, json.dumps({**want, "linear_scale": scales, "files": files}, indent=1))
    return dst


def bench_root(label: str, olat: Path, lib: Path, args: argparse.Namespace, work: Path) -> None:
    """Every case of the bench on one OLAT root, printed."""
    base = ["pairs", "olat", "--olat", str(olat), "--hdri", str(lib), "--per-view", str(args.per_view),
            "--resolution", str(args.resolution), "--eval-subject-fraction", "0"]  # fmt: skip
    multi = [*base, "--cameras", *args.cameras]
    single = [*base, "--cameras", args.cameras[0]]
    print(
        f"{label} frames ({olat}): {len(args.cameras)} cameras x {args.per_view} pairs at {args.resolution}^2 "
        f"(single: {args.cameras[0]})"
    )
    confined = "" if args.cpus_per_worker is None else f", every worker confined to {args.cpus_per_worker} core(s)"
    print(f"  (CPU: user + system of the bench and its workers{confined}; per pair and cores busy = CPU / wall)")
    print(f"  {'configuration':<40} {'middle 80%':>12} {'whole run':>12}")
    rates = {}
    for name, argv, workers, affinity in (
        ("multi-camera, 1 worker", multi, 1, True),
        ("multi-camera, 2 workers, no affinity", multi, 2, False),
        ("multi-camera, 2 workers, affinity", multi, 2, True),
        ("one camera, 1 worker", single, 1, True),
        ("one camera, 2 workers", single, 2, True),
    ):
        if (
            (args.skip_split and not affinity)
            or (args.one_worker and workers > 1)
            or (args.only is not None and name not in args.only)
        ):
            rates[name] = (float("nan"), float("nan"))
            continue
        r = run(argv, work / name.replace(" ", "_").replace(",", ""), workers, affinity, args.cpus_per_worker)
        mid, whole, n, (stall_s, stall_pairs) = r["mid"], r["whole"], r["n"], r["stall"]
        rates[name] = (mid, whole)
        switch = switch_pause(work / name.replace(" ", "_").replace(",", ""))
        at_switch = "" if switch is None else f"; camera switch {switch[0]:.1f} s = {switch[1]:.0f} pair-times"
        print(f"  {name:<40} {mid:8.0f}/min {whole:8.0f}/min  ({n} pairs; longest pause in the window "
              f"{stall_s:.1f} s = {stall_pairs:.0f} pair-times{at_switch})", flush=True)  # fmt: skip
        print(f"  {'':<40} {r['cpu_pair']:6.3f} CPU-s {r['cpu_pair_run']:6.3f} CPU-s per pair; cores busy "
              f"{r['cores']:.2f} in the window, {r['cores_run']:.2f} over the run", flush=True)  # fmt: skip
        sched = "; ".join(f"{run:.0%} on a core, {wait:.0%} waiting for one, {1 - run - wait:.0%} blocked"
                          for run, wait in r["sched"])  # fmt: skip
        print(f"  {'':<40} pairs' thread of each worker in the window: {sched}", flush=True)
        per_group = ", ".join(f"{g.rsplit('-', 1)[-1]} {n} at {rate:.0f}/min"
                              for g, n, rate in group_rates(work / name.replace(" ", "_").replace(",", "")))  # fmt: skip
        print(f"  {'':<40} each subject-camera, its first pair to its last: {per_group}", flush=True)
        if args.threads:
            roles = sorted(r["roles"].items(), key=lambda kv: -kv[1])
            print(f"  {'':<40} by thread (CPU-s over the run): "
                  + ", ".join(f"{k} {v:.1f}" for k, v in roles if abs(v) >= 0.05), flush=True)  # fmt: skip
    one = rates["multi-camera, 1 worker"]
    bound = 1.6 * args.per_view / 9
    print(f"  (within 10 % needs the camera switch's pause <= 1.6 n / 9 = {bound:.0f} pair-times, n = {args.per_view})")
    print(
        f"  2 workers / 1 worker, multi-camera: no affinity {rates['multi-camera, 2 workers, no affinity'][0] / one[0]:.2f}x,"
        f" affinity {rates['multi-camera, 2 workers, affinity'][0] / one[0]:.2f}x (whole run: "
        f"{rates['multi-camera, 2 workers, no affinity'][1] / one[1]:.2f}x, "
        f"{rates['multi-camera, 2 workers, affinity'][1] / one[1]:.2f}x)"
    )
    if args.cpus_per_worker is not None:
        c = args.cpus_per_worker
        print(
            f"  equal cores per worker: 2 workers x {c} / 1 worker x {c} core(s), multi-camera with affinity "
            f"{rates['multi-camera, 2 workers, affinity'][0] / one[0]:.2f}x, one camera (split) "
            f"{rates['one camera, 2 workers'][0] / rates['one camera, 1 worker'][0]:.2f}x (middle 80 %)"
        )
    print(
        f"  multi-camera / one camera, 1 worker: {one[0] / rates['one camera, 1 worker'][0]:.2f}x; "
        f"one camera 2 workers / 1 worker: {rates['one camera, 2 workers'][0] / rates['one camera, 1 worker'][0]:.2f}x",
        flush=True,
    )


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--olat", type=Path, required=True, help="FaceOLAT-layout root with >= 2 cameras")
    ap.add_argument("--hdri", type=Path, default=None, help="HDRI library (default: the builtin maps, indexed)")
    ap.add_argument("--per-view", type=int, default=64)
    ap.add_argument("--resolution", type=int, default=128)
    ap.add_argument("--cameras", nargs="+", default=["Cam00", "Cam01"])
    ap.add_argument(
        "--skip-split",
        action="store_true",
        help="skip the 2-worker run without affinity (the engine before group affinity)",
    )
    ap.add_argument(
        "--one-worker",
        action="store_true",
        help="only the 1-worker runs (the multi-camera / one-camera ratio; one stack in memory at a time)",
    )
    ap.add_argument(
        "--avif",
        type=Path,
        default=None,
        help="also run every case on the 8-bit AVIF release form of --olat's frames, made here once",
    )
    ap.add_argument(
        "--cpus-per-worker",
        type=positive_int,
        default=None,
        help="confine every worker of every configuration to this many cores (datagen --cpus-per-worker; one "
        "worker then runs in a process of its own too): the equal-resource comparison",
    )
    ap.add_argument(
        "--threads",
        action="store_true",
        help="also print each run's CPU by thread role (this process's threads: the in-process 1-worker runs)",
    )
    ap.add_argument("--only", nargs="+", default=None, help="run only these configurations (names as printed, quoted)")
    args = ap.parse_args()
    work = Path(tempfile.mkdtemp(prefix="bench_affinity_"))
    lib = hdri_library(args.hdri, work)
    avif = any(args.olat.glob(f"{args.cameras[0]}/*/*.avif"))
    roots = [("AVIF" if avif else "EXR", args.olat)]
    if args.avif is not None:
        roots.append(("AVIF 8-bit", avif_copy(args.olat, args.avif, args.cameras)))
    for label, olat in roots:
        bench_root(label, olat, lib, args, work)
    shutil.rmtree(work, ignore_errors=True)


if __name__ == "__main__":
    main()
