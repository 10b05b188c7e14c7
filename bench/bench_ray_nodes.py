"""Ray scaling on one machine: the same pair plan on a `ray.cluster_utils.Cluster` of 1 raylet x 1 CPU, then
of 2 raylets x 1 CPU (issue 21: goal >= 1.7x pairs/min with 2 nodes). Rates over the middle 80 % of publish
times and over the whole run; the ratio is the figure (on a machine shared with other work it measures their
load too: run it on an idle machine with >= 2 free cores).

    PYTHONPATH=$PWD .venv/bin/python bench/bench_ray_nodes.py --subjects 24 --resolution 128 --local

--local adds the same plan without Ray, 1 then 2 processes: if those do not give about 2x at that moment, the
machine has no second free core and the Ray ratio measures the other work's load, not Ray (docs/scale.md).
"""

from __future__ import annotations

import argparse
import os
import shutil
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]


def middle_rate(out: Path) -> float:
    t = np.sort([p.stat().st_mtime_ns * 1e-9 for p in out.glob("samples/*/record.json")])
    lo, hi = int(0.1 * len(t)), int(0.9 * len(t)) - 1
    return 60.0 * (hi - lo) / float(t[hi] - t[lo]) if hi > lo else float("nan")


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--subjects", type=int, default=4, help="analytic subjects (6 views each)")
    ap.add_argument("--resolution", type=int, default=128)
    ap.add_argument("--local", action="store_true", help="also the same plan without Ray (--executor local, 1 then "
                    "2 processes, 1 thread each): the machine's own 2-process ceiling")
    args = ap.parse_args()
    from ray.cluster_utils import Cluster

    work = Path(tempfile.mkdtemp(prefix="bench_ray_nodes_"))
    env = {**os.environ, "PYTHONPATH": os.pathsep.join([str(ROOT), os.environ.get("PYTHONPATH", "")])}
    os.environ["PYTHONPATH"] = env["PYTHONPATH"]  # the raylets' workers import this checkout
    datagen = [sys.executable, "-m", "datagen.cli", "-q"]
    subprocess.run([*datagen, "hdri", "index", "--builtin", "--out", str(work / "lib")], env=env, check=True,
                   capture_output=True)
    rates = {}
    for nodes in (1, 2):
        cluster = Cluster(initialize_head=True, head_node_args={"num_cpus": 1, "include_dashboard": False})
        try:
            for _ in range(nodes - 1):
                cluster.add_node(num_cpus=1)
            cluster.wait_for_nodes()
            out = work / f"out{nodes}"
            cmd = [*datagen, "pairs", "analytic", "--hdri", str(work / "lib"), "--out", str(out), "--subjects",
                   str(args.subjects), "--per-view", "1", "--resolution", str(args.resolution), "--no-progress",
                   "--executor", "ray", "--ray-address", cluster.address, "--workers", str(nodes)]  # fmt: skip
            start = time.perf_counter()
            subprocess.run(cmd, env=env, check=True, capture_output=True)
            wall = time.perf_counter() - start
        finally:
            cluster.shutdown()
        n = len(list(out.glob("samples/*/record.json")))
        rates[nodes] = (middle_rate(out), 60.0 * n / wall)
        print(f"  {nodes} node(s) x 1 CPU: {rates[nodes][0]:7.1f} pairs/min (middle 80 %), "
              f"{rates[nodes][1]:7.1f} pairs/min whole run ({n} pairs)", flush=True)
    print(f"  2 nodes / 1 node: {rates[2][0] / rates[1][0]:.2f}x (middle 80 %), {rates[2][1] / rates[1][1]:.2f}x whole run;"
          f" load average {os.getloadavg()[0]:.1f}", flush=True)
    if args.local:
        one_thread = {**env, **{v: "1" for v in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS")}}
        for workers in (1, 2):
            out = work / f"local{workers}"
            cmd = [*datagen, "pairs", "analytic", "--hdri", str(work / "lib"), "--out", str(out), "--subjects",
                   str(args.subjects), "--per-view", "1", "--resolution", str(args.resolution), "--no-progress",
                   "--workers", str(workers)]  # fmt: skip
            start = time.perf_counter()
            subprocess.run(cmd, env=one_thread, check=True, capture_output=True)
            wall = time.perf_counter() - start
            n = len(list(out.glob("samples/*/record.json")))
            rates[f"local{workers}"] = (middle_rate(out), 60.0 * n / wall)
            print(f"  local, {workers} process(es): {rates[f'local{workers}'][0]:7.1f} pairs/min (middle 80 %), "
                  f"{rates[f'local{workers}'][1]:7.1f} pairs/min whole run ({n} pairs)", flush=True)
        print(f"  local 2 / 1: {rates['local2'][0] / rates['local1'][0]:.2f}x (middle 80 %), "
              f"{rates['local2'][1] / rates['local1'][1]:.2f}x whole run; load average {os.getloadavg()[0]:.1f}")
    shutil.rmtree(work, ignore_errors=True)


if __name__ == "__main__":
    main()
