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


def _run(argv: list[str]) -> tuple[int, bool]:
    """run_cli with a parser of -q and one command that records whether the bars were off during it."""
    import argparse

    from datagen.errors import configure_logging, run_cli

    seen = {}

    def build() -> argparse.ArgumentParser:
        p = argparse.ArgumentParser()
        p.add_argument("-q", "--quiet", action="store_true")
        p.set_defaults(func=lambda args: seen.setdefault("quiet", progress.quiet()) and 0)
        return p

    return run_cli("t", build, argv, configure_logging), seen["quiet"]


def test_q_holds_for_its_run_only_and_a_run_without_it_keeps_an_inherited_switch(monkeypatch):
    monkeypatch.delenv(progress.QUIET_ENV, raising=False)
    assert _run(["-q"]) == (0, True)
    assert progress.QUIET_ENV not in os.environ  # put back: the next in-process command shows its bars
    assert _run([]) == (0, False)
    monkeypatch.setenv(progress.QUIET_ENV, "1")  # e.g. a batch job's environment
    assert _run([]) == (0, True)
    assert os.environ.get(progress.QUIET_ENV) == "1"  # not wiped by a command without -q
    assert _run(["-q"]) == (0, True) and os.environ.get(progress.QUIET_ENV) == "1"


def test_q_does_not_leak_its_log_level_into_the_next_in_process_run(monkeypatch):
    """basicConfig sets no level once the root logger has a handler (pytest's, or an earlier run's): -q used to
    leave the root at WARNING for every later command of the process, and a run without it did not set INFO."""
    import argparse
    import logging

    from datagen.errors import configure_logging, run_cli

    monkeypatch.delenv(progress.QUIET_ENV, raising=False)
    root = logging.getLogger()
    assert root.handlers  # the case where basicConfig is a no-op
    seen: list[int] = []

    def build() -> argparse.ArgumentParser:
        p = argparse.ArgumentParser()
        p.add_argument("-q", "--quiet", action="store_true")
        p.set_defaults(func=lambda args: seen.append(logging.getLogger().getEffectiveLevel()) or 0)
        return p

    saved = root.level
    root.setLevel(logging.ERROR)  # a level neither run would choose
    try:
        assert run_cli("t", build, ["-q"], configure_logging) == 0
        assert root.level == logging.ERROR  # put back when the run ended
        assert run_cli("t", build, [], configure_logging) == 0
        assert seen == [logging.WARNING, logging.INFO] and root.level == logging.ERROR
    finally:
        root.setLevel(saved)


def test_ray_workers_get_the_switch_through_the_runtime_env(monkeypatch):
    from datagen.jobs import JobConfig, ray_init_kwargs

    monkeypatch.delenv(progress.QUIET_ENV, raising=False)
    for cfg in (JobConfig(executor="ray", ray_address="ray://head:10001"), JobConfig(executor="ray")):
        assert progress.QUIET_ENV not in ray_init_kwargs(cfg).get("runtime_env", {}).get("env_vars", {})
        with progress.restored_quiet():
            progress.set_quiet(True)
            assert ray_init_kwargs(cfg)["runtime_env"]["env_vars"][progress.QUIET_ENV] == "1"
    assert progress.QUIET_ENV not in os.environ


def test_no_module_but_manifests_progress_imports_tqdm():
    """docs/architecture.md: every bar is manifests.progress.tqdm, or -q would miss it."""
    import re

    pattern = re.compile(r"^\s*(import tqdm|from tqdm[\s.])", re.MULTILINE)
    packages = ("manifests", "hdri", "renderers", "datagen", "nersemble_scan")
    files = [p for pkg in packages for p in (ROOT / pkg).rglob("*.py")]
    assert len(files) > 50 and (ROOT / "manifests" / "progress.py") in files
    direct = sorted(str(p.relative_to(ROOT)) for p in files if pattern.search(p.read_text(encoding="utf-8")))
    assert direct == ["manifests/progress.py"], direct
