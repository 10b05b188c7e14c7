"""Cross-host-safe staging (manifests.writers, datagen.jobs): writers on different hosts (simulated by
OPENDELIGHT_HOST) never remove each other's live staging; a dead writer on this host is removed at once (a
recycled pid too); another host's writer only once its lease expired; two attempts of one job publish once."""

from __future__ import annotations

import os
import subprocess
import sys
import textwrap
import time
from pathlib import Path

from datagen.jobs import STAGING_DIR, clear_stale_staging, remove_stale_temps
from manifests import atomic_write
from manifests.writers import Heartbeat, Writer, current_writer, host_name, process_start, writer_alive

ROOT = Path(__file__).parents[1]


def _dead_pid() -> tuple[int, int]:
    """A pid of this host that ran and ended, and the start time it had."""
    proc = subprocess.Popen([sys.executable, "-c", "import time; time.sleep(0.3)"])
    start = process_start(proc.pid)
    proc.wait()
    return proc.pid, start or 0


def _age(path: Path, seconds: float) -> None:
    t = time.time() - seconds
    os.utime(path, (t, t))


def test_host_names_split_cleanly_and_stay_distinct():
    assert host_name("node-1.cluster") != host_name("node_1.cluster")  # cleaned names keep a hash
    assert host_name("node7") == "node7"
    for raw in ("a.b-c", "x" * 80, ""):
        name = host_name(raw)
        assert name and Writer.parse(f"{name}.12.34") == Writer(name, 12, 34)
    assert Writer.parse("12") is None and Writer.parse("h.x.1") is None


def test_same_host_liveness_pid_and_start_time(tmp_path):
    me = current_writer()
    assert me.start == process_start(os.getpid()) and me.start > 0
    parent = os.getppid()
    start = process_start(parent)
    assert writer_alive(Writer(me.host, parent, start), tmp_path)
    assert not writer_alive(Writer(me.host, parent, start + 1), tmp_path)  # a recycled pid: its writer is dead
    pid, pstart = _dead_pid()
    assert not writer_alive(Writer(me.host, pid, pstart), tmp_path)


def test_other_hosts_staging_is_kept_until_its_lease_expires(tmp_path, monkeypatch):
    monkeypatch.setenv("OPENDELIGHT_HOST", "nodeA")
    staging = tmp_path / STAGING_DIR
    pid, start = _dead_pid()  # a pid dead *here* means nothing for another host's writer
    other = staging / f"k1.nodeB.{pid}.{start}"
    mine_dead = staging / f"k1.nodeA.{pid}.{start}"
    old_style = staging / f"k1.{pid}"
    unrelated = staging / f"k9.nodeA.{pid}.{start}"
    for d in (other, mine_dead, old_style, unrelated):
        d.mkdir(parents=True)
    removed = clear_stale_staging(tmp_path, {"k1"})
    assert sorted(p.name for p in removed) == sorted([mine_dead.name, old_style.name])
    assert other.is_dir() and unrelated.is_dir()
    _age(other, 500)
    assert clear_stale_staging(tmp_path, {"k1"}, lease_s=600) == [] and other.is_dir()
    _age(other, 700)
    assert clear_stale_staging(tmp_path, {"k1"}, lease_s=600) == [other]
    assert unrelated.is_dir()


def test_stale_temporaries_by_the_same_rule(tmp_path, monkeypatch):
    monkeypatch.setenv("OPENDELIGHT_HOST", "nodeA")
    pid, start = _dead_pid()
    names = {
        "dead_here": f".plan.nodeA.{pid}.{start}-x1.tmp.json",
        "other_fresh": f".plan.nodeB.{pid}.{start}-x2.tmp.json",
        "other_old": f".plan.nodeB.{pid}.{start}-x3.tmp.json",
        "old_style_dead": f".plan.{pid}-x4.tmp.json",
        "unknown": ".plan.nowriter.tmp.json",
    }
    for n in names.values():
        (tmp_path / n).write_text("")
    _age(tmp_path / names["other_old"], 3600)
    removed = {p.name for p in remove_stale_temps(tmp_path, ["plan.json"])}
    assert removed == {names["dead_here"], names["other_old"], names["old_style_dead"]}
    atomic_write(tmp_path / "plan.json", "{}")  # and the new temporaries carry the tag the rule reads
    assert (tmp_path / "plan.json").read_text() == "{}"


def test_heartbeat_renews_a_held_lease(tmp_path):
    beat = Heartbeat(renew_s=0.05)
    path = tmp_path / "stage"
    path.mkdir()
    _age(path, 3600)
    with beat.hold(path):
        deadline = time.monotonic() + 10
        while time.time() - path.stat().st_mtime > 60:
            assert time.monotonic() < deadline, "the heartbeat never renewed the lease"
            time.sleep(0.05)
    assert not beat.holds(path)


_ATTEMPT = textwrap.dedent(
    """
    import sys, time
    from pathlib import Path
    from datagen.jobs import JobConfig, publish_staged, run_jobs

    out, name = Path(sys.argv[1]), sys.argv[2]
    go = out / "go"

    def produce(stage):
        if name == "slow":  # hold the staging open until the other host's attempt has published
            (out / "slow_staged").write_text("")
            deadline = time.monotonic() + 60
            while not go.exists() and time.monotonic() < deadline:
                time.sleep(0.02)
        (stage / "data.txt").write_text(name)
        (stage / "done.json").write_text("{}")

    def job(key):
        return publish_staged(out, key, out / "items" / key, "done.json", produce)

    res = run_jobs(job, [("k0", ("k0",))], out, JobConfig(progress=False), done=lambda k: False, desc="t", unit="job")
    print(res.produced, res.skipped, len(res.failed))
    """
)


def test_two_hosts_attempting_one_job_publish_it_once_and_keep_each_others_staging(tmp_path):
    """Host B stages job k0 and holds it; host A (the job retried elsewhere) runs the same key: A must not
    remove B's live staging, publishes; B then finishes, finds k0 published and reports it skipped."""
    out = tmp_path / "out"
    out.mkdir()
    script = tmp_path / "attempt.py"
    script.write_text(_ATTEMPT)
    env = {**os.environ, "PYTHONPATH": str(ROOT)}
    slow = subprocess.Popen([sys.executable, str(script), str(out), "slow"], env={**env, "OPENDELIGHT_HOST": "nodeB"},
                            stdout=subprocess.PIPE, text=True)
    deadline = time.monotonic() + 60
    while not (out / "slow_staged").exists():
        assert time.monotonic() < deadline and slow.poll() is None, "host B never staged"
        time.sleep(0.02)
    fast = subprocess.run([sys.executable, str(script), str(out), "fast"], env={**env, "OPENDELIGHT_HOST": "nodeA"},
                          capture_output=True, text=True, timeout=120)
    assert fast.stdout.split() == ["1", "0", "0"], fast.stderr
    staged = [p.name for p in (out / STAGING_DIR).iterdir() if not p.name.startswith(".")]
    assert len(staged) == 1 and ".nodeB." in staged[0]  # B's live staging survived A's run (start and end)
    (out / "go").write_text("")
    b_out, _ = slow.communicate(timeout=120)
    assert slow.returncode == 0 and b_out.split() == ["0", "1", "0"]  # B: skipped, not a failure
    assert (out / "items" / "k0" / "data.txt").read_text() == "fast"
    assert not any((out / STAGING_DIR).iterdir())
