"""Progress bars: ``-q`` silences every bar (manifests.progress, set by the console scripts and inherited by the
processes they start); without ``-q`` a bar still goes to stderr when it is not a terminal (tqdm's behaviour)."""

from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

from manifests import progress

ROOT = Path(__file__).parents[1]


def _datagen(args: list[str]) -> subprocess.CompletedProcess:
    env = {**os.environ, "PYTHONPATH": str(ROOT)}
    env.pop(progress.QUIET_ENV, None)
    return subprocess.run(
        [sys.executable, "-m", "datagen.cli", *args], env=env, capture_output=True, text=True, timeout=300
    )


def test_quiet_silences_a_bar_that_a_piped_stderr_shows_otherwise(tmp_path):
    synth = ["scan", "synth", "--count", "2", "--seed", "0", "--texture-size", "16", "--resolution", "24"]
    loud = _datagen([*synth, "--out", str(tmp_path / "a")])
    assert loud.returncode == 0, loud.stderr
    assert "synth heads" in loud.stderr and "2/2" in loud.stderr  # stderr is a pipe: the bar is written anyway
    quiet = _datagen(["-q", *synth, "--out", str(tmp_path / "b")])
    assert quiet.returncode == 0, quiet.stderr
    assert quiet.stderr == ""  # -q: "only warnings and errors", no bar


def test_the_switch_overrides_callers_and_reaches_child_processes(monkeypatch, capsys):
    monkeypatch.delenv(progress.QUIET_ENV, raising=False)
    list(progress.tqdm(range(3), desc="shown", disable=False))
    assert "shown" in capsys.readouterr().err
    progress.set_quiet(True)
    try:
        assert progress.quiet()
        list(progress.tqdm(range(3), desc="hidden", disable=False))
        list(progress.tqdm(range(3), desc="hidden"))
        assert "hidden" not in capsys.readouterr().err
        child = subprocess.run(
            [sys.executable, "-c", "from manifests.progress import tqdm; list(tqdm(range(3), desc='child'))"],
            env={**os.environ, "PYTHONPATH": str(ROOT)},
            capture_output=True,
            text=True,
            timeout=120,
        )
        assert child.returncode == 0 and child.stderr == "", child.stderr
    finally:
        progress.set_quiet(False)
    assert not progress.quiet() and progress.QUIET_ENV not in os.environ
    list(progress.tqdm(range(3), desc="back", disable=True))  # the caller's own choice still counts
    assert "back" not in capsys.readouterr().err
