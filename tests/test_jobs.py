"""The one job runner (datagen.jobs): staged publish, failure records, shard selection, and concurrent shards
writing into one output folder without deleting each other's work."""

from __future__ import annotations

import json
import os
import subprocess
import sys
import textwrap
import time
from pathlib import Path

import pytest

from datagen.jobs import STAGING_DIR, JobConfig, clear_stale_staging, publish_staged, run_jobs
from manifests.cli_types import parse_shard

MARKER = "done.json"


def _write(stage: Path, text: str) -> None:
    (stage / "data.txt").write_text(text)
    (stage / MARKER).write_text("{}")


def test_publish_is_whole_or_nothing_and_failures_are_recorded_then_cleared(tmp_path):
    out = tmp_path / "out"
    final = out / "items" / "a"

    def broken(stage: Path) -> None:
        (stage / "data.txt").write_text("half")
        raise RuntimeError("disk on fire")

    key, state, msg = publish_staged(out, "a", final, MARKER, broken, key_field="item")
    assert (key, state) == ("a", "failed") and "disk on fire" in msg
    assert not final.exists()  # nothing half-written is visible
    assert not any((out / STAGING_DIR).iterdir())  # and its staging is gone
    record = json.loads((out / "failures" / "a.json").read_text())
    assert record["item"] == "a" and "disk on fire" in record["error"]

    assert publish_staged(out, "a", final, MARKER, lambda s: _write(s, "ok"))[1] == "produced"
    assert (final / "data.txt").read_text() == "ok"
    assert not (out / "failures" / "a.json").exists()  # success clears the failure record
    assert publish_staged(out, "a", final, MARKER, lambda s: _write(s, "again"))[1] == "skipped"
    assert (final / "data.txt").read_text() == "ok"


def test_a_job_without_its_marker_is_a_failure_not_a_publish(tmp_path):
    out = tmp_path / "out"
    state = publish_staged(out, "b", out / "b", MARKER, lambda s: (s / "data.txt").write_text("x"))[1]
    assert state == "failed" and not (out / "b").exists()


def test_incomplete_final_folder_is_replaced(tmp_path):
    out = tmp_path / "out"
    (out / "c").mkdir(parents=True)
    (out / "c" / "stale.txt").write_text("from an older interrupted layout")
    assert publish_staged(out, "c", out / "c", MARKER, lambda s: _write(s, "new"))[1] == "produced"
    assert sorted(p.name for p in (out / "c").iterdir()) == ["data.txt", MARKER]


def test_stale_staging_of_other_keys_is_kept(tmp_path):
    staging = tmp_path / STAGING_DIR
    for name in ("mine.123", "mine.456", "theirs.789"):
        (staging / name).mkdir(parents=True)
    clear_stale_staging(tmp_path, {"mine"})
    assert sorted(p.name for p in staging.iterdir()) == ["theirs.789"]


def test_shards_partition_the_jobs():
    jobs = list(range(10))
    parts = [JobConfig(shard_index=i, shard_count=3).mine(jobs) for i in range(3)]
    assert sorted(x for p in parts for x in p) == jobs
    assert all(set(a).isdisjoint(b) for a in parts for b in parts if a is not b)
    assert parse_shard("2/5") == (2, 5)
    for bad in ("5/5", "x/2", "1", "-1/3"):
        with pytest.raises(ValueError, match="--shard"):
            parse_shard(bad)


def test_run_jobs_counts_and_stops_after_the_failure_budget(tmp_path):
    def job(key: str):
        return key, ("failed" if key.startswith("bad") else "produced"), "boom"

    keys = [f"bad{i}" for i in range(4)] + ["good"]
    res = run_jobs(job, [(k, (k,)) for k in keys], tmp_path, JobConfig(max_failures=2, progress=False),
                   done=lambda k: False, desc="t", unit="job")
    assert res.stopped_early and res.failed == ["bad0", "bad1", "bad2"] and res.produced == 0


_SHARD_SCRIPT = textwrap.dedent(
    """
    import sys, time
    from pathlib import Path
    from datagen.jobs import JobConfig, publish_staged, run_jobs

    out, shard = Path(sys.argv[1]), int(sys.argv[2])
    go = out / "go"

    def produce(stage, key):
        if shard == 0:  # hold the staging folder open until shard 1 has started and produced its job
            deadline = time.monotonic() + 60
            while not go.exists() and time.monotonic() < deadline:
                time.sleep(0.02)
        (stage / "data.txt").write_text(key)
        (stage / "done.json").write_text("{}")
        if shard == 1:
            go.write_text("")

    def job(key):
        return publish_staged(out, key, out / "items" / key, "done.json", lambda s: produce(s, key))

    cfg = JobConfig(shard_index=shard, shard_count=2, progress=False)
    jobs = cfg.mine([(f"k{i}", (f"k{i}",)) for i in range(2)])
    res = run_jobs(job, jobs, out, cfg, done=lambda k: (out / "items" / k / "done.json").is_file(), desc="t", unit="job")
    sys.exit(1 if res.failed or res.produced != len(jobs) else 0)
    """
)


def test_two_shards_into_one_folder_at_once_keep_each_others_work(tmp_path):
    """Shard 1 starts while shard 0 holds its staging folder open; neither may delete the other's work."""
    out = tmp_path / "out"
    out.mkdir()
    script = tmp_path / "shard.py"
    script.write_text(_SHARD_SCRIPT)
    env = {**os.environ, "PYTHONPATH": os.pathsep.join([str(Path(__file__).parents[1]), os.environ.get("PYTHONPATH", "")])}
    first = subprocess.Popen([sys.executable, str(script), str(out), "0"], env=env)
    deadline = time.monotonic() + 60
    while not ((out / STAGING_DIR).is_dir() and any((out / STAGING_DIR).iterdir())):
        assert time.monotonic() < deadline and first.poll() is None, "shard 0 never staged its job"
        time.sleep(0.02)
    second = subprocess.run([sys.executable, str(script), str(out), "1"], env=env, timeout=120)
    assert second.returncode == 0
    assert first.wait(timeout=120) == 0
    assert sorted(p.name for p in (out / "items").iterdir()) == ["k0", "k1"]
    assert [(out / "items" / k / "data.txt").read_text() for k in ("k0", "k1")] == ["k0", "k1"]
    assert not any((out / STAGING_DIR).iterdir())


@pytest.mark.mitsuba
@pytest.mark.slow
def test_two_nersemble_shard_builds_of_one_release_at_once(tmp_path):
    """`nersemble-scan build --shard 0/2` and `1/2` into one release at the same time, then package: both
    subjects are there and the release verifies."""
    from nersemble_scan.release import verify_release
    from nersemble_scan.synth import SynthConfig, write_fixture

    root = tmp_path / "nersemble"
    write_fixture(root, SynthConfig(subjects=2, image_height_px=96, texture_size_px=64, mesh_resolution=48, spp=4))
    rel = tmp_path / "release"
    base = [sys.executable, "-m", "nersemble_scan.cli", "-q", "build", "--nersemble", str(root), "--geometry",
            str(root / "geometry"), "--out", str(rel), "--sequence", "EXP-1-head", "--texture-size", "64",
            "--light-fit", "none", "--detector", "none"]  # fmt: skip
    env = {**os.environ, "PYTHONPATH": os.pathsep.join([str(Path(__file__).parents[1]), os.environ.get("PYTHONPATH", "")])}
    procs = [subprocess.Popen(base + ["--shard", f"{i}/2"], env=env) for i in range(2)]
    assert [p.wait(timeout=600) for p in procs] == [0, 0]
    pkg = [sys.executable, "-m", "nersemble_scan.cli", "-q", "package", str(rel), "--nersemble", str(root)]
    assert subprocess.run(pkg, env=env, timeout=300).returncode == 0
    assert sorted(p.name for p in rel.glob("nersemble_*")) == ["nersemble_001", "nersemble_002"]
    assert verify_release(rel) == []


def test_the_card_and_the_ray_identity_read_one_toolkit_version(monkeypatch):
    """From a checkout or with --ray-ship-code no opendelight-datagen metadata is installed: the card listed
    "not installed" while the Ray identity check named the source's version. Both read the source's now."""
    import importlib.metadata
    import tomllib

    import datagen.jobs as jobs
    from datagen.pairs.manifest import toolkit_versions

    real = importlib.metadata.version

    def no_toolkit(name):
        if name == "opendelight-datagen":
            raise importlib.metadata.PackageNotFoundError(name)
        return real(name)

    monkeypatch.setattr(importlib.metadata, "version", no_toolkit)
    monkeypatch.setattr(jobs, "_IDENTITY", {})  # computed afresh
    project = tomllib.loads((Path(__file__).resolve().parents[1] / "pyproject.toml").read_text())["project"]
    card = toolkit_versions()["opendelight-datagen"]
    assert card == jobs.code_identity()["version"] == project["version"]  # the number the wheel is built with
    assert toolkit_versions()["numpy"] == real("numpy")  # the dependencies' stay the installed ones


def test_capping_threads_caps_opencvs_pool():
    """OpenCV's own thread pool ignores OMP_NUM_THREADS: a capped worker must cap it too, in a process that has
    already imported cv2 (set directly) and in one that imports it after the cap (read from the environment)."""
    import cv2
    from ray_jobs import openblas_threads, thread_caps_kept

    from datagen.jobs import THREAD_VARS, _cap_threads

    before = ({v: os.environ.get(v) for v in THREAD_VARS}, openblas_threads(), cv2.getNumThreads())
    with thread_caps_kept():  # this process's caps as they were before, whatever they were
        _cap_threads(1)
        assert cv2.getNumThreads() == 1
        assert openblas_threads() in (None, 1)  # the cap reaches this process's OpenBLAS too
    assert ({v: os.environ.get(v) for v in THREAD_VARS}, openblas_threads(), cv2.getNumThreads()) == before
    code = "from datagen.jobs import _cap_threads; _cap_threads(1); import cv2; print(cv2.getNumThreads())"
    env = {k: v for k, v in os.environ.items() if k not in ("OMP_NUM_THREADS", "OPENCV_FOR_THREADS_NUM")}
    env["PYTHONPATH"] = os.pathsep.join(p for p in (str(Path(__file__).parents[1]), env.get("PYTHONPATH")) if p)
    out = subprocess.run([sys.executable, "-c", code], env=env, capture_output=True, text=True, check=True)
    assert out.stdout.strip() == "1", out.stderr


def test_worker_cores_are_distinct_while_they_last_then_wrap():
    from datagen.jobs import worker_cores

    allowed = [5, 1, 3, 7]
    assert [worker_cores(k, 1, allowed) for k in range(5)] == [(1,), (3,), (5,), (7,), (1,)]
    assert [worker_cores(k, 2, allowed) for k in range(3)] == [(1, 3), (5, 7), (1, 3)]
    assert worker_cores(0, 9, allowed) == (1, 3, 5, 7)  # never more cores than there are


@pytest.mark.skipif(len(os.sched_getaffinity(0)) < 2, reason="needs two cores to give each worker its own")
def test_cpus_per_worker_confines_every_thread_of_each_worker_to_its_own_core(tmp_path):
    """--cpus-per-worker 1: each lane's process (and a single worker, run in a process of its own) runs every
    thread, BLAS's included, on one core of its own, with OpenBLAS capped to one thread; without it a single
    worker runs here, unconfined."""
    from ray_jobs import confinement

    from datagen.jobs import Lanes, dispatch

    seen: dict[str, list[dict]] = {}

    def account(statuses) -> bool:
        for _, _, msg in statuses:
            tag, info = msg.split(" ", 1)
            seen.setdefault(tag, []).append(json.loads(info))
        return False

    lanes = Lanes(tuple(tuple(([f"{lane}-{c}"], f"lane{lane}") for c in range(2)) for lane in range(2)))
    assert dispatch(confinement, lanes, JobConfig(workers=2, cpus_per_worker=1, progress=False), account) is False
    cores = {tag: {tuple(map(tuple, i["cores"])) for i in infos} for tag, infos in seen.items()}
    assert all(len(c) == 1 and len(next(iter(c))) == 1 for c in cores.values()), cores  # one core, every thread
    assert cores["lane0"] != cores["lane1"]  # each its own
    assert all(i["blas"] in (None, 1) for infos in seen.values() for i in infos)
    seen.clear()
    # a pool without lanes: the workers draw their slots; each call waits until both workers are in one, so both
    # serve calls (else the first to start could serve all four and the check below would see one worker)
    calls = [([f"c{k}"], "pool", str(tmp_path), 2) for k in range(4)]
    assert dispatch(confinement, calls, JobConfig(workers=2, cpus_per_worker=1, progress=False), account) is False
    by_pid = {i["pid"]: tuple(map(tuple, i["cores"])) for i in seen["pool"]}
    assert len(by_pid) == 2, by_pid
    assert all(len(c) == 1 and len(c[0]) == 1 for c in by_pid.values()), by_pid
    assert len(set(by_pid.values())) == 2  # no two workers on one core
    seen.clear()
    assert dispatch(confinement, [(["a"], "one")], JobConfig(workers=1, cpus_per_worker=1, progress=False), account) is False
    assert seen["one"][0]["pid"] != os.getpid() and len(seen["one"][0]["cores"][0]) == 1
    seen.clear()
    assert dispatch(confinement, [(["a"], "here")], JobConfig(workers=1, progress=False), account) is False
    assert seen["here"][0]["pid"] == os.getpid()


def test_cpus_per_worker_is_for_the_local_pool():
    with pytest.raises(ValueError, match="cpus-per-worker"):
        JobConfig(executor="ray", cpus_per_worker=1)
    for bad in (0, 1.5, True, "2"):  # a whole number of cores: no fraction, no bool standing in for 1
        with pytest.raises(ValueError, match="cpus_per_worker"):
            JobConfig(cpus_per_worker=bad)
    assert JobConfig(cpus_per_worker=3).cpus_per_worker == 3


def test_pool_threads_and_confinement_read_this_processs_cores(monkeypatch, caplog):
    """Unconfined workers share the cores this process may use (a taskset or cpuset), not the machine's; a
    confined run that leaves some of them free says that another run on this host would take the same cores."""
    import datagen.jobs as jobs

    monkeypatch.setattr(os, "sched_getaffinity", lambda pid: {2, 5})  # a cpuset of 2 cores on a bigger machine
    monkeypatch.setattr(os, "cpu_count", lambda: 64)
    assert jobs._pool_threads(JobConfig(workers=2), 2) == 1
    assert jobs._pool_threads(JobConfig(workers=1), 1) == 2
    with caplog.at_level("WARNING", logger="datagen.jobs"):
        assert jobs._allowed_cores(JobConfig(workers=2, cpus_per_worker=1), 2) == (2, 5)
        assert not caplog.records  # the mask is used whole: nothing to say
        jobs._allowed_cores(JobConfig(workers=1, cpus_per_worker=1), 1)
    assert "cores [2] of the 2" in caplog.text and "taskset" in caplog.text
