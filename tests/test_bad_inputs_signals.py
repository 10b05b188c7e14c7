"""Bad-input corpus, part 3: signals (real processes) and a render into a used folder."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest
from bad_inputs import (
    World,
    world_fixture,  # noqa: F401 - the shared `world` fixture
)

REPO = Path(__file__).resolve().parents[1]


def _env() -> dict[str, str]:
    return {**os.environ, "PYTHONPATH": os.pathsep.join([str(REPO), os.environ.get("PYTHONPATH", "")])}


def _wait_for_samples(out: Path, proc: subprocess.Popen, n: int = 1, timeout_s: float = 120.0) -> None:
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        if (out / "samples").is_dir() and len(list((out / "samples").glob("*/record.json"))) >= n:
            return
        if proc.poll() is not None:
            pytest.fail(f"the run ended before the signal (status {proc.returncode}): {proc.stderr.read()}")
        time.sleep(0.05)
    pytest.fail("no sample was published in time")


def _analytic(world: World, out: Path, *extra: str) -> list[str]:
    argv = world.analytic_argv(out, *extra)
    argv[argv.index("--subjects") + 1] = "6"
    argv[argv.index("--resolution") + 1] = "32"
    return [sys.executable, "-m", "datagen.cli", "-q", *argv]


SIGNALS = [  # (workers, signal, to the whole process group (as Ctrl-C in a terminal) or the parent alone, status)
    ("1", signal.SIGINT, True, 130, "interrupted"),
    ("2", signal.SIGINT, True, 130, "interrupted"),
    ("2", signal.SIGTERM, False, 143, "terminated"),
]


@pytest.mark.parametrize("workers,signum,group,status,word", SIGNALS,
                         ids=[f"{s[1].name}-{s[0]}-workers" for s in SIGNALS])
def test_a_signal_is_one_line_with_its_status_and_the_run_resumes(world: World, tmp_path: Path, workers: str, signum,
                                                                  group: bool, status: int, word: str) -> None:
    out = tmp_path / "out"
    cmd = _analytic(world, out, "--workers", workers)
    proc = subprocess.Popen(cmd, env=_env(), stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
                            start_new_session=True)
    _wait_for_samples(out, proc)
    if group:
        os.killpg(proc.pid, signum)
    else:
        os.kill(proc.pid, signum)
    _, err = proc.communicate(timeout=120)
    assert proc.returncode == status, err
    lines = [ln for ln in err.splitlines() if ln.strip()]
    assert len(lines) == 1 and lines[0].startswith("ERROR ") and word in lines[0], err
    assert all((d / "record.json").is_file() for d in (out / "samples").iterdir())  # nothing half-published
    resume = list(cmd)
    resume[resume.index("--workers") + 1] = "1"  # the same plan (--workers is not part of it) resumes
    done = subprocess.run(resume, env=_env(), capture_output=True, text=True, timeout=300)
    assert done.returncode == 0, done.stderr
    assert not (out / ".staging").is_dir() or not list((out / ".staging").iterdir())
    assert subprocess.run([sys.executable, "-m", "datagen.cli", "-q", "manifest", "verify", str(out)], env=_env(),
                          capture_output=True).returncode == 0


def _children(pid: int) -> list[int]:
    found = []
    for d in Path("/proc").iterdir():
        if d.name.isdigit():
            try:
                stat = (d / "stat").read_text()
            except OSError:
                continue
            if int(stat.rsplit(")", 1)[1].split()[1]) == pid:
                found.append(int(d.name))
    return found


def _running(pid: int) -> bool:
    """The process exists and is not a zombie."""
    try:
        return (Path("/proc") / str(pid) / "stat").read_text().rsplit(")", 1)[1].split()[0] != "Z"
    except (OSError, IndexError):
        return False


@pytest.mark.skipif(not Path("/proc").is_dir(), reason="needs /proc")
def test_pool_workers_exit_when_their_parent_is_killed(world: World, tmp_path: Path) -> None:
    out = tmp_path / "out"
    proc = subprocess.Popen(_analytic(world, out, "--workers", "2"), env=_env(), stdout=subprocess.DEVNULL,
                            stderr=subprocess.DEVNULL, start_new_session=True)
    _wait_for_samples(out, proc)
    workers = _children(proc.pid)
    assert workers, "no pool workers found"
    os.kill(proc.pid, signal.SIGKILL)  # the parent alone
    proc.wait()
    deadline = time.monotonic() + 30
    alive = workers
    while alive and time.monotonic() < deadline:
        alive = [w for w in alive if _running(w)]
        time.sleep(0.2)
    for w in alive:  # leave nothing behind even when the test fails
        os.kill(w, signal.SIGKILL)
    assert not alive, f"pool workers {alive} outlived their parent"
    published = len(list((out / "samples").iterdir()))
    time.sleep(1.0)
    assert len(list((out / "samples").iterdir())) == published  # nobody publishes for a dead run


@pytest.mark.mitsuba
def test_a_render_into_a_used_folder_replaces_it_wholesale(world: World, tmp_path: Path) -> None:
    from datagen.cli import main

    scene = world.scene_dict()
    scene["render"]["shadow_pass"] = True
    (tmp_path / "a.json").write_text(json.dumps(scene))
    scene["render"]["shadow_pass"] = False
    (tmp_path / "b.json").write_text(json.dumps(scene))
    out = tmp_path / "out"
    assert main(["-q", "render", str(tmp_path / "a.json"), "--renderer", "mitsuba", "--out", str(out)]) == 0
    assert (out / "shadow.png").is_file()
    assert main(["-q", "render", str(tmp_path / "b.json"), "--renderer", "mitsuba", "--out", str(out)]) == 0
    record = json.loads((out / "render.json").read_text())
    assert sorted(p.name for p in out.iterdir()) == sorted([*record["files"], "render.json"])
    assert not (out / "shadow.png").exists()
    assert [p.name for p in tmp_path.iterdir() if p.name.startswith(".")] == []  # no staging left beside it
