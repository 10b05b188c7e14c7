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
        done = subprocess.run(
            ["bash", str(SCRIPT)],
            env={**env, "SLURM_ARRAY_TASK_ID": str(i)},
            capture_output=True,
            text=True,
            timeout=300,
        )
        assert done.returncode == 0, done.stderr
    shards = sorted(p.name for p in out.glob("manifest.shard-*.parquet"))
    assert shards == [f"manifest.shard-{i:03d}-of-{n:03d}.parquet" for i in range(n)]
    merge = subprocess.run(
        ["bash", str(SCRIPT)], env={**env, "STEP": "merge"}, capture_output=True, text=True, timeout=300
    )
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
    env = {k: v for k, v in os.environ.items() if not k.startswith("SLURM_")}
    env.update(
        OUT=str(tmp_path),
        HDRI=str(tmp_path),
        NERSEMBLE=str(tmp_path),
        GEOMETRY=str(tmp_path),
        RELEASE=str(tmp_path / "release"),
        DATAGEN="false",
        NERSEMBLE_SCAN="false",  # never reached
        SLURM_ARRAY_TASK_ID="16",
        SLURM_ARRAY_TASK_COUNT="16",
        SLURM_ARRAY_TASK_MIN="1",
    )
    done = subprocess.run(["bash", str(script)], env=env, capture_output=True, text=True, timeout=60)
    assert done.returncode == 2, done.stderr
    assert done.stderr.startswith("ERROR SLURM_ARRAY_TASK_ID 16: shard ids run 0..15") and "--array=0-15" in done.stderr
    assert not (tmp_path / "release").exists()


@pytest.mark.mitsuba
@pytest.mark.slow
@pytest.mark.skipif(shutil.which("bash") is None, reason="needs bash")
def test_the_nersemble_array_script_builds_shards_then_packages_and_verifies(tmp_path):
    """docs/slurm/nersemble.sbatch as SLURM runs it: two array tasks build one participant each into the shared
    release, the dependent step packages it (manifest, card, checksums) and verifies it."""
    import pyarrow.parquet as pq

    from nersemble_scan.synth import SynthConfig, write_fixture

    root = tmp_path / "nersemble"
    write_fixture(root, SynthConfig(subjects=2, image_height_px=48, texture_size_px=32, mesh_resolution=24, spp=1))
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
        done = subprocess.run(
            ["bash", str(NERSEMBLE_SCRIPT)],
            env={**env, "SLURM_ARRAY_TASK_ID": str(i)},
            capture_output=True,
            text=True,
            timeout=600,
        )
        assert done.returncode == 0, done.stderr
    assert not (release / "manifest.parquet").exists()  # the shards leave the packaging to the dependent step
    package = subprocess.run(
        ["bash", str(NERSEMBLE_SCRIPT)], env={**env, "STEP": "package"}, capture_output=True, text=True, timeout=600
    )
    assert package.returncode == 0, package.stdout + package.stderr
    assert "OK" in package.stdout
    scans = sorted(p.name for p in release.iterdir() if p.is_dir() and p.name.startswith("nersemble_"))
    assert scans == ["nersemble_001", "nersemble_002"]  # one from each array task
    assert len(pq.read_table(release / "manifest.parquet")) == 2
