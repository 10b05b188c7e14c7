"""Ray for real (datagen.jobs on a `ray.cluster_utils.Cluster`: two raylets of 1 CPU on this machine): a node
removed mid-run loses nothing and duplicates nothing, its staging does not stay behind, tasks get their CPU
share as thread caps, and a worker with other code is refused by name."""

from __future__ import annotations

import json
import logging
import os
import subprocess
import sys
import threading
import time
from pathlib import Path

import pytest
from bad_inputs import World, world_fixture  # noqa: F401 - the shared `world` fixture
from ray_jobs import thread_caps_kept

from datagen.jobs import (
    RAY_MAX_CHUNK,
    RAY_TASKS_PER_WORKER,
    STAGING_DIR,
    CodeMismatch,
    JobConfig,
    code_identity,
    dispatch,
    ray_chunk,
    ray_chunks,
    ray_fit_grace_s,
    ray_init_kwargs,
    ray_remote_options,
    ray_request,
    ray_task,
    ray_unfit,
    ray_wait_fit,
    run_jobs,
)

ROOT = Path(__file__).resolve().parents[1]


def test_a_worker_with_other_code_is_refused_by_name():
    mine = code_identity()
    assert len(mine["source_sha256"]) == 64
    with pytest.raises(CodeMismatch, match="Ray worker on host .* differs from the driver's 9.9"):
        ray_task(lambda: None, {**mine, "version": "9.9"}, 1)
    with pytest.raises(CodeMismatch, match="--ray-ship-code"):
        ray_task(lambda: None, {**mine, "source_sha256": "0" * 64}, 1)
    with thread_caps_kept():  # ray_task caps this (the pytest) process's threads: put them back after
        assert ray_task(lambda k: (k, "produced", ""), mine, 1, "a") == ("a", "produced", "")
        with pytest.raises(TypeError, match="not statuses"):
            ray_task(lambda: [1.0] * 3, mine, 1)  # results are statuses, never data


def test_shipped_code_on_a_node_without_the_installed_package_is_accepted(monkeypatch):
    """--ray-ship-code hands Ray the package folders (no *.dist-info): a node with only the dependencies installed
    runs the driver's source and must pass the identity check; the version it reports is the source's own, the
    one the wheel is built with."""
    import importlib.metadata
    import tomllib

    import datagen.jobs as jobs

    driver = code_identity()

    def not_installed(name):
        raise importlib.metadata.PackageNotFoundError(name)

    monkeypatch.setattr(importlib.metadata, "version", not_installed)
    monkeypatch.setattr(jobs, "_IDENTITY", {})  # a fresh worker process: nothing cached
    worker = code_identity()
    assert (worker["version"], worker["source_sha256"]) == (driver["version"], driver["source_sha256"])
    with thread_caps_kept():  # ray_task caps this process's threads
        assert ray_task(lambda k: (k, "produced", ""), driver, 1, "a") == ("a", "produced", "")
    project = tomllib.loads((ROOT / "pyproject.toml").read_text())["project"]
    assert worker["version"] == project["version"]  # the number a mismatch message names is the wheel's


def test_a_task_no_node_can_run_is_named_not_queued():
    """Ray queues a task whose request no node has forever, in silence: the run names the option instead."""
    gib = 2**30
    nodes = [{"Alive": True, "Resources": {"CPU": 4.0, "memory": 6.0 * gib}},
             {"Alive": True, "Resources": {"CPU": 2.0, "GPU": 1.0, "memory": 3.0 * gib}},
             {"Alive": False, "Resources": {"CPU": 64.0, "GPU": 8.0, "memory": 512.0 * gib}}]  # dead: no help

    def unfit(**options):
        return ray_unfit(ray_request(JobConfig(executor="ray", **options)), nodes)

    assert unfit(cpus_per_task=4, memory_per_task_gb=6) is None and unfit(cpus_per_task=2, gpus_per_task=1) is None
    assert unfit(cpus_per_task=0.5, gpus_per_task=0.25) is None  # fractions share a node's units
    assert "--gpus-per-task 2" in unfit(gpus_per_task=2) and "GPU 1" in unfit(gpus_per_task=2)
    assert "--cpus-per-task 8" in unfit(cpus_per_task=8) and "CPU 4" in unfit(cpus_per_task=8)
    assert "--memory-per-task-gb 7.0 GB" in unfit(memory_per_task_gb=7)
    both = unfit(cpus_per_task=4, gpus_per_task=1)  # each fits some node, no node fits both
    assert both is not None and "--cpus-per-task 4" in both and "--gpus-per-task 1" in both
    assert "0 node(s) alive" in ray_unfit({"CPU": 1.0}, nodes[2:])


def test_a_request_split_across_nodes_names_what_each_node_lacks():
    """{CPU 8} and {CPU 2, GPU 1} against 4 CPU + 1 GPU: the most of each (CPU 8, GPU 1) would meet it; each node
    meets only a part, and the message says which part falls short where."""
    nodes = [{"Alive": True, "Resources": {"CPU": 8.0}}, {"Alive": True, "Resources": {"CPU": 2.0, "GPU": 1.0}}]
    why = ray_unfit({"CPU": 4.0, "GPU": 1.0}, nodes)
    assert "the node with CPU 8 has GPU 0" in why and "the node with GPU 1 has CPU 2" in why
    assert "CPU 8, GPU 1" not in why
    alike = ray_unfit({"CPU": 8.0}, [{"Alive": True, "Resources": {"CPU": 4.0}}] * 3)
    assert "3 nodes have CPU 4" in alike  # alike nodes counted together, not listed one by one
    gib = 2**30  # Ray's per-node memory differs by a few bytes: nodes alike as shown are counted together
    near = [{"Alive": True, "Resources": {"CPU": 4.0, "memory": 6.0 * gib + d}} for d in (0.0, 3.0, -5.0, 8192.0)]
    why = ray_unfit({"CPU": 1.0, "memory": 7.0 * gib}, near)
    assert "4 nodes with CPU 4 have memory 6.0 GB" in why and why.count("memory 6.0 GB") == 1


class _Clock:
    """A clock that moves only when slept on: the grace period costs the test no time."""

    def __init__(self) -> None:
        self.now_s = 0.0
        self.sleeps: list[float] = []

    def sleep(self, s: float) -> None:
        self.sleeps.append(s)
        self.now_s += s


def test_a_request_waits_a_grace_period_for_nodes_still_joining():
    small = [{"Alive": True, "Resources": {"CPU": 1.0}}]
    joined = small + [{"Alive": True, "Resources": {"CPU": 8.0}}]
    views = iter([small, small, small, joined])  # the third poll still finds only the head node
    clock = _Clock()
    got = ray_wait_fit({"CPU": 8.0}, lambda: next(views), 30.0, poll_s=2.0, sleep=clock.sleep,
                       clock=lambda: clock.now_s)
    assert got is None and clock.now_s == 6.0  # ran once the node joined, 3 polls later
    clock = _Clock()
    polls: list = []
    got = ray_wait_fit({"CPU": 8.0}, lambda: polls.append(1) or small, 5.0, poll_s=2.0, sleep=clock.sleep,
                       clock=lambda: clock.now_s)
    assert got is not None and got.startswith("--cpus-per-task 8: no node")
    assert clock.now_s == 5.0 and len(polls) == 4  # 0, 2, 4, 5 s: asked until the grace ran out, not longer
    clock = _Clock()
    assert ray_wait_fit({"CPU": 1.0}, lambda: small, 30.0, sleep=clock.sleep, clock=lambda: clock.now_s) is None
    assert clock.sleeps == []  # a request that fits never waits


def test_the_grace_period_is_only_for_joining_a_cluster_and_said_out_loud(caplog):
    """A local Ray (no --ray-address) gets no node later: --gpus-per-task 1 on a CPU-only machine stops at once.
    Joining a cluster waits, with a WARNING (SLURM runs -q) and an error that says how long it waited."""
    small = [{"Alive": True, "Resources": {"CPU": 1.0}}]
    assert ray_fit_grace_s(JobConfig(executor="ray")) == 0.0
    assert ray_fit_grace_s(JobConfig(executor="ray", ray_address="auto")) > 0.0
    clock = _Clock()
    with caplog.at_level(logging.WARNING, logger="datagen.jobs"):
        why = ray_wait_fit({"GPU": 1.0}, lambda: small, ray_fit_grace_s(JobConfig(executor="ray")),
                           sleep=clock.sleep, clock=lambda: clock.now_s)
    assert why.startswith("--gpus-per-task 1: no node") and clock.sleeps == [] and "waited" not in why
    assert not caplog.records  # nothing to wait for, nothing said about waiting
    with caplog.at_level(logging.WARNING, logger="datagen.jobs"):
        why = ray_wait_fit({"GPU": 1.0}, lambda: small, 6.0, poll_s=2.0, sleep=clock.sleep, clock=lambda: clock.now_s)
    assert why.endswith("(waited 6 s for nodes to join)") and clock.now_s == 6.0
    assert [r.levelno for r in caplog.records] == [logging.WARNING] and "6 s" in caplog.records[0].getMessage()


def test_a_local_ray_run_that_no_node_can_hold_stops_without_waiting(monkeypatch):
    """_run_ray itself: a started (here: stand-in) local Ray is never polled for nodes to join."""
    import types

    import datagen.jobs as jobs

    polls: list = []
    fake = types.SimpleNamespace(is_initialized=lambda: True,
                                 nodes=lambda: polls.append(1) or [{"Alive": True, "Resources": {"CPU": 1.0}}])
    monkeypatch.setitem(sys.modules, "ray", fake)
    monkeypatch.setattr(jobs, "RAY_FIT_GRACE_S", 0.2)  # were it used, the run would poll more than once
    with pytest.raises(ValueError, match="--gpus-per-task 1: no node"):
        dispatch(len, [("a",)], JobConfig(executor="ray", gpus_per_task=1, progress=False), lambda r: False)
    assert len(polls) == 1


def test_the_remote_options_are_the_request_checked_against_the_nodes():
    cfg = JobConfig(executor="ray", cpus_per_task=2, gpus_per_task=0.5, memory_per_task_gb=1.5)
    assert ray_remote_options(ray_request(cfg)) == {"num_cpus": 2.0, "num_gpus": 0.5, "memory": 3 * 2**29}
    assert ray_remote_options(ray_request(JobConfig(executor="ray"))) == {"num_cpus": 1.0}  # nothing else reserved


def test_ray_logs_at_info_only_when_this_process_does(monkeypatch):
    import logging

    cfg = JobConfig(executor="ray")
    monkeypatch.setattr(logging.getLogger(), "level", logging.WARNING)  # datagen -q
    assert ray_init_kwargs(cfg)["logging_level"] == logging.WARNING
    monkeypatch.setattr(logging.getLogger(), "level", logging.DEBUG)  # -vv: Ray stays at INFO, not its debug flood
    assert ray_init_kwargs(cfg)["logging_level"] == logging.INFO


@pytest.mark.parametrize(("n_calls", "workers"), [(0, 2), (3, 2), (72, 2), (1008, 2), (1008, 16), (17, 1)])
def test_calls_go_to_ray_in_chunks_that_keep_every_worker_busy(n_calls, workers):
    calls = [(f"k{i}",) for i in range(n_calls)]
    chunks = ray_chunks(calls, workers)
    assert [c for chunk in chunks for c in chunk] == calls  # every call once, in order
    assert all(1 <= len(chunk) <= RAY_MAX_CHUNK for chunk in chunks)
    if len(calls) >= RAY_TASKS_PER_WORKER * workers:  # enough calls: several tasks per worker slot
        assert len(chunks) >= min(RAY_TASKS_PER_WORKER * workers, len(calls) // RAY_MAX_CHUNK)
    else:  # few calls: one per task, so none waits behind another while a worker idles
        assert len(chunks) == len(calls)
    assert all(len(chunk) == len(chunks[0]) for chunk in chunks[:-1])  # equal chunks but the last


def test_a_chunk_returns_each_calls_result_in_order():
    mine = code_identity()
    got = ray_chunk(lambda k: (k, "produced", ""), mine, 1, [("a",), ("b",), ("c",)])
    assert got == [("a", "produced", ""), ("b", "produced", ""), ("c", "produced", "")]
    with pytest.raises(CodeMismatch):  # each call is checked as a task of its own would be
        ray_chunk(lambda k: (k, "produced", ""), {**mine, "version": "9.9"}, 1, [("a",)])


@pytest.fixture(scope="module")
def cluster():
    pytest.importorskip("ray")
    import ray
    from ray.cluster_utils import Cluster

    saved = os.environ.get("PYTHONPATH")
    os.environ["PYTHONPATH"] = os.pathsep.join([str(ROOT), str(ROOT / "tests")] + ([saved] if saved else []))
    c = Cluster(initialize_head=True, head_node_args={"num_cpus": 1, "include_dashboard": False})
    try:
        yield c
    finally:
        if ray.is_initialized():
            ray.shutdown()
        c.shutdown()
        if saved is None:
            os.environ.pop("PYTHONPATH", None)
        else:
            os.environ["PYTHONPATH"] = saved


def _remove_when(cluster, node, ready, removed_at: list, published=None) -> threading.Thread:
    """Remove ``node`` (its raylet and workers killed) once ``ready()``; note when (and, given ``published``,
    how many items were published by then: fewer than planned means the run still had work in hand)."""

    def run() -> None:
        deadline = time.monotonic() + 300
        while not ready() and time.monotonic() < deadline:
            time.sleep(0.05)
        cluster.remove_node(node, allow_graceful=False)
        removed_at.append(time.monotonic())
        if published is not None:
            removed_at.append(published())

    t = threading.Thread(target=run, daemon=True)
    t.start()
    return t


@pytest.mark.slow
@pytest.mark.parametrize("tasks_per_worker", [RAY_TASKS_PER_WORKER, 1])  # 1: two chunks of 4 jobs, one per node
def test_a_node_lost_mid_run_every_job_once_no_staging_left(cluster, tmp_path, monkeypatch, tasks_per_worker):
    import ray
    from ray_jobs import slow_job, thread_caps

    monkeypatch.setattr("datagen.jobs.RAY_TASKS_PER_WORKER", tasks_per_worker)  # the driver chunks the calls
    worker = cluster.add_node(num_cpus=1)
    cluster.wait_for_nodes()
    out = tmp_path / "out"
    keys = [f"k{i:02d}" for i in range(8)]
    cfg = JobConfig(workers=2, executor="ray", ray_address=cluster.address, max_failures=0, progress=False)
    ray.init(address=cluster.address, log_to_driver=False)
    try:
        seen: list = []
        dispatch(thread_caps, [("a",), ("b",)], cfg, lambda r: seen.append(r) or False)
        assert [json.loads(m)["OPENDELIGHT_THREADS"] for _, _, m in seen] == ["1", "1"]  # capped to its 1 CPU
        staging = out / STAGING_DIR

        def both_busy() -> bool:  # both nodes hold a job in their staging: removing one loses work in flight
            return staging.is_dir() and sum(1 for d in staging.iterdir() if (d / "begun").exists()) >= 2

        removed_at: list = []
        remover = _remove_when(cluster, worker, both_busy, removed_at)
        res = run_jobs(slow_job, [(k, (k, str(out), 1.0)) for k in keys], out, cfg,
                       done=lambda k: (out / "items" / k / "done.json").is_file(), desc="t", unit="job")
        ended = time.monotonic()
        remover.join(timeout=60)
    finally:
        ray.shutdown()
    assert removed_at and removed_at[0] < ended  # the worker node was removed during the run, a job in hand
    assert res.planned == 8 and res.produced + res.skipped == 8 and not res.failed  # planned = published
    assert sorted(p.name for p in (out / "items").iterdir()) == keys  # each once
    assert [json.loads((out / "items" / k / "data.json").read_text())["key"] for k in keys] == keys
    assert not any(out.joinpath(STAGING_DIR).iterdir())  # the lost node's staging was removed (its writer is dead)


@pytest.mark.slow
def test_a_request_no_raylet_can_hold_stops_the_run_at_once(cluster, tmp_path, monkeypatch):
    """Every raylet here has 1 CPU: --cpus-per-task 2 used to wait forever without a word."""
    from ray_jobs import thread_caps

    import datagen.jobs as jobs

    monkeypatch.setattr(jobs, "RAY_FIT_GRACE_S", 0.5)  # no raylet joins here: the grace period only costs time
    cfg = JobConfig(workers=1, executor="ray", ray_address=cluster.address, cpus_per_task=2, progress=False)
    raised: list = []

    def run() -> None:
        try:
            dispatch(thread_caps, [("a",)], cfg, lambda r: False)
        except ValueError as exc:
            raised.append(str(exc))

    t = threading.Thread(target=run, daemon=True)
    t.start()
    t.join(timeout=120)
    assert not t.is_alive(), "the run waited for a node that does not exist"
    assert raised and raised[0].startswith("--cpus-per-task 2: no node") and "CPU 1" in raised[0]


@pytest.mark.slow
def test_a_pair_run_on_a_cluster_that_loses_a_node_verifies(cluster, world: World, tmp_path):
    """The real pipeline (`datagen pairs analytic --executor ray --ray-address`), a node removed while samples
    are still to come: the run ends with every planned sample, `manifest verify` OK, nothing in staging."""
    worker = cluster.add_node(num_cpus=1)
    cluster.wait_for_nodes()
    out = tmp_path / "out"
    argv = world.analytic_argv(out, "--executor", "ray", "--ray-address", cluster.address, "--workers", "2")
    argv[argv.index("--subjects") + 1] = "4"  # 24 pairs: most still to come when the first is published
    env = {**os.environ, "PYTHONPATH": os.pathsep.join([str(ROOT), str(ROOT / "tests")])}
    proc = subprocess.Popen([sys.executable, "-m", "datagen.cli", "-q", *argv], env=env, stdout=subprocess.PIPE,
                            stderr=subprocess.PIPE, text=True)
    samples = out / "samples"
    removed_at: list = []
    remover = _remove_when(cluster, worker, lambda: samples.is_dir() and any(samples.iterdir()) or proc.poll() is not None,
                           removed_at, published=lambda: len(list(samples.iterdir())) if samples.is_dir() else 0)
    _, err = proc.communicate(timeout=600)
    remover.join(timeout=60)
    assert proc.returncode == 0, err
    plan = json.loads((out / "plan.json").read_text())
    planned = sorted(it["sample_id"] for it in plan["items"])
    assert removed_at and removed_at[1] < len(planned), "the node went after the run had published everything"
    assert sorted(p.name for p in samples.iterdir()) == planned
    verify = subprocess.run([sys.executable, "-m", "datagen.cli", "-q", "manifest", "verify", str(out)], env=env,
                            capture_output=True, text=True, timeout=300)
    assert verify.returncode == 0, verify.stdout + verify.stderr
    left = sorted(p.name for p in (out / STAGING_DIR).iterdir()) if (out / STAGING_DIR).is_dir() else []
    assert not left, [(n, os.path.exists(f"/proc/{n.split('.')[-2]}"), list((out / STAGING_DIR / n).iterdir())) for n in left]


@pytest.mark.slow
@pytest.mark.parametrize("how", ["SIGKILL", "SIGTERM"])
def test_a_killed_ray_driver_resumes_with_the_same_command(cluster, world: World, tmp_path, how):
    """SIGKILL the driver of a Ray pair run once samples appear, or SIGTERM it (a scheduler's preemption: exit 143
    with one ERROR line, like a local run; ray.init had replaced the handler, so the driver aborted with exit 134
    and Ray's stack dump); the same command then finishes the run: every planned sample once, `manifest verify`
    OK, nothing left in staging."""
    import signal

    cluster.add_node(num_cpus=1)
    cluster.wait_for_nodes()
    out = tmp_path / "out"
    argv = world.analytic_argv(out, "--executor", "ray", "--ray-address", cluster.address, "--workers", "2")
    argv[argv.index("--subjects") + 1] = "3"
    cmd = [sys.executable, "-m", "datagen.cli", "-q", *argv]
    env = {**os.environ, "PYTHONPATH": os.pathsep.join([str(ROOT), str(ROOT / "tests")])}
    proc = subprocess.Popen(cmd, env=env, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True)
    samples = out / "samples"
    deadline = time.monotonic() + 300
    while not (samples.is_dir() and any(samples.iterdir())) and proc.poll() is None:
        assert time.monotonic() < deadline, "no sample appeared"
        time.sleep(0.05)
    proc.send_signal(getattr(signal, how))
    _, err = proc.communicate(timeout=120)
    if how == "SIGTERM":
        errors = [ln for ln in err.splitlines() if ln.startswith("ERROR")]
        assert proc.returncode == 143, err
        assert len(errors) == 1 and "terminated (SIGTERM)" in errors[0] and "SIGTERM received" not in err
    done = subprocess.run(cmd, env=env, capture_output=True, text=True, timeout=600)
    assert done.returncode == 0, done.stderr
    plan = json.loads((out / "plan.json").read_text())
    assert sorted(p.name for p in samples.iterdir()) == sorted(it["sample_id"] for it in plan["items"])
    verify = subprocess.run([sys.executable, "-m", "datagen.cli", "-q", "manifest", "verify", str(out)], env=env,
                            capture_output=True, text=True, timeout=300)
    assert verify.returncode == 0, verify.stdout + verify.stderr
    assert not (out / STAGING_DIR).is_dir() or not any((out / STAGING_DIR).iterdir())
