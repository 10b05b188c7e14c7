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


@pytest.mark.slow
@pytest.mark.skipif(shutil.which("bash") is None, reason="needs bash")
def test_the_sbatch_array_script_shards_merge_and_verify(world: World, tmp_path):
    out = tmp_path / "out"
    n = 3
    env = {**os.environ, "PYTHONPATH": str(ROOT), "OUT": str(out), "HDRI": str(world.lib), "SOURCE": "analytic",
           "PAIR_ARGS": "--subjects 1 --per-view 1 --resolution 16", "DATAGEN": f"{sys.executable} -m datagen.cli",
           "SLURM_ARRAY_TASK_COUNT": str(n), "SLURM_CPUS_PER_TASK": "1", "SLURM_ARRAY_JOB_ID": "42"}
    for i in range(n):  # the array tasks (SLURM would run them at once, on any nodes)
        done = subprocess.run(["bash", str(SCRIPT)], env={**env, "SLURM_ARRAY_TASK_ID": str(i)}, capture_output=True,
                              text=True, timeout=300)
        assert done.returncode == 0, done.stderr
    shards = sorted(p.name for p in out.glob("manifest.shard-*.parquet"))
    assert shards == [f"manifest.shard-{i:03d}-of-{n:03d}.parquet" for i in range(n)]
    merge = subprocess.run(["bash", str(SCRIPT)], env={**env, "STEP": "merge"}, capture_output=True, text=True,
                           timeout=300)
    assert merge.returncode == 0, merge.stdout + merge.stderr
    assert "ok" in merge.stdout
    merged = pq.read_table(out / "manifest.parquet").to_pylist()
    whole = pq.read_table(world.pairs / "manifest.parquet").to_pylist()  # the same options, unsharded
    assert [r["sample_id"] for r in merged] == [r["sample_id"] for r in whole]
    assert [r["image_sha256"] for r in merged] == [r["image_sha256"] for r in whole]


def test_the_script_refuses_to_run_outside_an_array(tmp_path):
    env = {k: v for k, v in os.environ.items() if not k.startswith("SLURM_")}
    done = subprocess.run(["bash", str(SCRIPT)], env={**env, "OUT": str(tmp_path), "HDRI": str(tmp_path)},
                          capture_output=True, text=True, timeout=60)
    assert done.returncode != 0 and "array job" in done.stderr
