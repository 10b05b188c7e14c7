"""docs/slurm/pairs.sbatch, run as SLURM would run it, on this machine: every array task with its SLURM
variables set (one after the other), then the dependent merge step. The shards make one plan, the merge
joins them, `manifest verify` passes, and the merged set equals an unsharded run of the same options."""

from __future__ import annotations

import os
import shutil
import subprocess
import sys
from pathlib import Path

import pyarrow.parquet as pq
import pytest
from bad_inputs import World, world_fixture  # noqa: F401 - the shared `world` fixture

ROOT = Path(__file__).resolve().parents[1]
SCRIPT = ROOT / "docs" / "slurm" / "pairs.sbatch"
NERSEMBLE_SCRIPT = ROOT / "docs" / "slurm" / "nersemble.sbatch"


def _bash(script: Path, env: dict[str, str], timeout: float = 60) -> subprocess.CompletedProcess:
    """Run ``script`` as SLURM would (bash) with exactly ``env``; output captured as text."""
    return subprocess.run(["bash", str(script)], env=env, capture_output=True, text=True, timeout=timeout)


@pytest.mark.slow
@pytest.mark.skipif(shutil.which("bash") is None, reason="needs bash")
def test_the_sbatch_array_script_shards_merge_and_verify(world: World, tmp_path):
    out = tmp_path / "out"
    n = 3
    env = {
        **os.environ,
        "PYTHONPATH": str(ROOT),
        "OUT": str(out),
        "HDRI": str(world.lib),
        "SOURCE": "analytic",
        "PAIR_ARGS": "--subjects 1 --per-view 1 --resolution 16",
        "DATAGEN": f"{sys.executable} -m datagen.cli",
        "SLURM_ARRAY_TASK_COUNT": str(n),
        "SLURM_CPUS_PER_TASK": "1",
        "SLURM_ARRAY_JOB_ID": "42",
    }
    for i in range(n):  # the array tasks (SLURM would run them at once, on any nodes)
        done = _bash(SCRIPT, {**env, "SLURM_ARRAY_TASK_ID": str(i)}, timeout=300)
        assert done.returncode == 0, done.stderr
    shards = sorted(p.name for p in out.glob("manifest.shard-*.parquet"))
    assert shards == [f"manifest.shard-{i:03d}-of-{n:03d}.parquet" for i in range(n)]
    merge = _bash(SCRIPT, {**env, "STEP": "merge"}, timeout=300)
    assert merge.returncode == 0, merge.stdout + merge.stderr
    assert "ok" in merge.stdout
    merged = pq.read_table(out / "manifest.parquet").to_pylist()
    whole = pq.read_table(world.pairs / "manifest.parquet").to_pylist()  # the same options, unsharded
    assert [r["sample_id"] for r in merged] == [r["sample_id"] for r in whole]
    assert [r["image_sha256"] for r in merged] == [r["image_sha256"] for r in whole]


def test_the_script_refuses_to_run_outside_an_array(tmp_path):
    env = {k: v for k, v in os.environ.items() if not k.startswith("SLURM_")}
    done = subprocess.run(
        ["bash", str(SCRIPT)],
        env={**env, "OUT": str(tmp_path), "HDRI": str(tmp_path)},
        capture_output=True,
        text=True,
        timeout=60,
    )
    assert done.returncode != 0 and "array job" in done.stderr


@pytest.mark.parametrize("script", [SCRIPT, NERSEMBLE_SCRIPT], ids=["pairs", "nersemble"])
def test_an_array_id_past_the_shard_count_is_named_before_anything_runs(script, tmp_path):
    """`sbatch --array=1-16` gives ids 1..16 for 16 shards: id 16 is no shard (and shard 0 never runs)."""
    done = _array_task(script, tmp_path, SLURM_ARRAY_TASK_ID="16", SLURM_ARRAY_TASK_COUNT="16",
                       SLURM_ARRAY_TASK_MIN="1")
    assert done.returncode == 2, done.stderr
    assert done.stderr.startswith("ERROR SLURM_ARRAY_TASK_ID 16: shard ids run 0..15") and "--array=0-15" in done.stderr
    assert "RAN" not in done.stdout and not (tmp_path / "release").exists()  # nothing ran


def _array_task(script: Path, tmp_path: Path, **slurm: str) -> subprocess.CompletedProcess:
    """One array task of ``script`` with these SLURM_* / SHARDS variables; the tool it would run is `false`."""
    env = {k: v for k, v in os.environ.items() if not k.startswith("SLURM_") and k != "SHARDS"}
    env.update(
        OUT=str(tmp_path),
        HDRI=str(tmp_path),
        NERSEMBLE=str(tmp_path),
        GEOMETRY=str(tmp_path),
        RELEASE=str(tmp_path / "release"),
        DATAGEN="echo RAN",
        NERSEMBLE_SCAN="echo RAN",
        **slurm,
    )
    return _bash(script, env)


def _array(task: int, ids: list[int]) -> dict[str, str]:
    """SLURM's variables for array task ``task`` of an array with these ids."""
    return {"SLURM_ARRAY_TASK_ID": str(task), "SLURM_ARRAY_TASK_COUNT": str(len(ids)),
            "SLURM_ARRAY_TASK_MIN": str(min(ids)), "SLURM_ARRAY_TASK_MAX": str(max(ids))}


@pytest.mark.parametrize("script", [SCRIPT, NERSEMBLE_SCRIPT], ids=["pairs", "nersemble"])
@pytest.mark.parametrize(("ids", "task"), [([3, 7], 7), ([1, 2, 3], 1), ([0, 2, 4], 2)], ids=["3,7", "1-3", "0-4:2"])
def test_a_partial_array_without_shards_is_refused_not_run_as_a_smaller_plan(script, ids, task, tmp_path):
    """Rerunning some shards of 16 as `sbatch --array=3,7` without SHARDS: the task count (2) is not the shard
    count; run as shard 7/2 (or 1/3 of `--array=1-3`) it would publish a shard of another plan."""
    slurm = _array(task, ids)
    done = _array_task(script, tmp_path, **slurm)
    assert done.returncode == 2, done.stdout + done.stderr
    assert done.stderr.startswith("ERROR ") and "SHARDS" in done.stderr and "RAN" not in done.stdout
    again = _array_task(script, tmp_path, SHARDS="16", **slurm)  # the fix the message names
    assert again.returncode == 0 and "RAN" in again.stdout and f"--shard {task}/16" in again.stdout, again.stderr


@pytest.mark.parametrize("script", [SCRIPT, NERSEMBLE_SCRIPT], ids=["pairs", "nersemble"])
def test_a_whole_array_runs_its_task_count_as_the_shard_count(script, tmp_path):
    done = _array_task(script, tmp_path, **_array(1, [0, 1, 2, 3]))
    assert done.returncode == 0 and "--shard 1/4" in done.stdout, done.stderr


def test_a_rerun_that_looks_like_a_whole_array_meets_the_published_shard_count(tmp_path):
    """`--array=0,1` of 16 without SHARDS is, to SLURM's variables, a whole array of 2: the shard manifests the
    first run published in OUT (-of-016) name the count instead."""
    (tmp_path / "manifest.shard-005-of-016.parquet").write_bytes(b"")
    slurm = _array(1, [0, 1])
    done = _array_task(SCRIPT, tmp_path, **slurm)
    assert done.returncode == 2 and "RAN" not in done.stdout, done.stdout + done.stderr
    assert done.stderr.startswith("ERROR ") and "shards of 16" in done.stderr and "SHARDS=16" in done.stderr
    again = _array_task(SCRIPT, tmp_path, SHARDS="16", **slurm)
    assert again.returncode == 0 and "--shard 1/16" in again.stdout, again.stderr


@pytest.mark.mitsuba
@pytest.mark.slow
@pytest.mark.skipif(shutil.which("bash") is None, reason="needs bash")
def test_the_nersemble_array_script_builds_shards_then_packages_and_verifies(nersemble_two, tmp_path):
    """docs/slurm/nersemble.sbatch as SLURM runs it: two array tasks build one participant each into the shared
    release, the dependent step packages it (manifest, card, checksums) and verifies it. The capture is conftest's
    shared ``nersemble_two``, only read (the release is written outside it)."""
    root = nersemble_two
    release = tmp_path / "release"
    env = {
        **os.environ,
        "PYTHONPATH": str(ROOT),
        "NERSEMBLE": str(root),
        "GEOMETRY": str(root / "geometry"),
        "RELEASE": str(release),
        "NERSEMBLE_SCAN": f"{sys.executable} -m nersemble_scan.cli",
        "BUILD_ARGS": "--sequence EXP-1-head --texture-size 32 --light-fit none --detector none --min-views 2",
        "SLURM_ARRAY_TASK_COUNT": "2",
        "SLURM_CPUS_PER_TASK": "1",
        "SLURM_ARRAY_JOB_ID": "43",
    }
    for i in range(2):
        done = _bash(NERSEMBLE_SCRIPT, {**env, "SLURM_ARRAY_TASK_ID": str(i)}, timeout=600)
        assert done.returncode == 0, done.stderr
    assert not (release / "manifest.parquet").exists()  # the shards leave the packaging to the dependent step
    package = _bash(NERSEMBLE_SCRIPT, {**env, "STEP": "package"}, timeout=600)
    assert package.returncode == 0, package.stdout + package.stderr
    assert "OK" in package.stdout
    scans = sorted(p.name for p in release.iterdir() if p.is_dir() and p.name.startswith("nersemble_"))
    assert scans == ["nersemble_001", "nersemble_002"]  # one from each array task
    assert len(pq.read_table(release / "manifest.parquet")) == 2
