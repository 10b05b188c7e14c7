"""CPU per pair of Ray's own processes and the driver against the workers' (issue 21): one `datagen pairs
analytic` plan on a `ray.cluster_utils.Cluster` of --nodes raylets x 1 CPU, the CPU time of every process of
the cluster and the driver read from /proc over the steady window (20 % to 80 % of the pairs published).
Per-task costs (scheduling, result round trips) show in the raylets', the GCS's and the driver's ms per pair.

    PYTHONPATH=$PWD .venv/bin/python bench/bench_ray_overhead.py --nodes 2 --subjects 24 --resolution 64
"""

from __future__ import annotations

import argparse
import collections
import os
import subprocess
import sys
import tempfile
import threading
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
TICK = os.sysconf("SC_CLK_TCK")
DAEMONS = ("raylet", "gcs_server", "dashboard_agent", "runtime_env", "log_monitor", "monitor.py", "dashboard.py")


def processes() -> dict[int, tuple[int, float]]:
    """pid -> (parent pid, CPU seconds) of every process."""
    out = {}
    for d in os.listdir("/proc"):
        if d.isdigit():
            try:
                stat = Path(f"/proc/{d}/stat").read_text()
            except OSError:
                continue
            rest = stat[stat.rindex(")") + 2 :].split()
            out[int(d)] = (int(rest[1]), (int(rest[11]) + int(rest[12])) / TICK)
    return out


def kind(pid: int) -> str:
    try:
        cmd = Path(f"/proc/{pid}/cmdline").read_text().replace("\0", " ")
        name = Path(f"/proc/{pid}/comm").read_text().strip()
    except OSError:
        return "?"
    if "datagen.cli" in cmd:
        return "driver"
    if name == "raylet":  # its command line names the worker command too
        return "raylet"
    if name.startswith(("ray::Dashboard", "ray::RuntimeEnv")):
        return "agents"
    if name.startswith("ray::") or "default_worker" in cmd:  # a worker before and after it renames itself
        return "workers"
    return next((d for d in DAEMONS if d in cmd or d in name), name)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--nodes", type=int, default=2)
    ap.add_argument("--subjects", type=int, default=24, help="analytic subjects (6 views each)")
    ap.add_argument("--resolution", type=int, default=64)
    args = ap.parse_args()
    from ray.cluster_utils import Cluster

    os.environ["PYTHONPATH"] = os.pathsep.join([str(ROOT), os.environ.get("PYTHONPATH", "")])
    work = Path(tempfile.mkdtemp(prefix="bench_ray_overhead_"))
    datagen = [sys.executable, "-m", "datagen.cli", "-q"]
    subprocess.run([*datagen, "hdri", "index", "--builtin", "--out", str(work / "lib")], check=True,
                   capture_output=True)  # fmt: skip
    seen: dict[int, tuple[str, float]] = {}
    stop = threading.Event()

    def sample() -> None:  # the CPU time of every descendant of this process, twice a second
        me = os.getpid()
        while not stop.is_set():
            ps = processes()
            mine, grew = {me}, True
            while grew:
                new = {pid for pid, (parent, _) in ps.items() if parent in mine} - mine
                mine |= new
                grew = bool(new)
            for pid in mine - {me}:
                seen[pid] = (seen[pid][0] if pid in seen else kind(pid), ps[pid][1])
            time.sleep(0.5)

    sampler = threading.Thread(target=sample, daemon=True)
    sampler.start()
    cluster = Cluster(initialize_head=True, head_node_args={"num_cpus": 1, "include_dashboard": False})
    out = work / "out"
    try:
        for _ in range(args.nodes - 1):
            cluster.add_node(num_cpus=1)
        cluster.wait_for_nodes()
        cmd = [*datagen, "pairs", "analytic", "--hdri", str(work / "lib"), "--out", str(out), "--subjects",
               str(args.subjects), "--per-view", "1", "--resolution", str(args.resolution), "--no-progress",
               "--executor", "ray", "--ray-address", cluster.address, "--workers", str(args.nodes)]  # fmt: skip
        driver = subprocess.Popen(cmd, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
        total, snaps = 6 * args.subjects, []
        for share in (0.2, 0.8):
            while (n := len(list(out.glob("samples/*/record.json")))) < share * total and driver.poll() is None:
                time.sleep(0.2)
            snaps.append((time.perf_counter(), n, dict(seen)))
        driver.wait()
    finally:
        stop.set()
        sampler.join()
        cluster.shutdown()
    (t0, n0, first), (t1, n1, last) = snaps
    cpu: collections.Counter = collections.Counter()
    for pid, (name, seconds) in last.items():
        cpu[name] += seconds - (first[pid][1] if pid in first else 0.0)
    pairs, wall = n1 - n0, t1 - t0
    print(f"{args.nodes} node(s): {pairs} pairs in the steady window, {wall:.1f} s ({60 * pairs / wall:.1f} "
          f"pairs/min); load average {os.getloadavg()[0]:.1f}")
    for name, seconds in cpu.most_common():
        print(f"  {name:16s} {seconds:7.2f} CPU-s {100 * seconds / wall:6.1f} % of a core {1000 * seconds / pairs:7.1f} ms/pair")
    others = sum(s for name, s in cpu.items() if name != "workers")
    print(f"  Ray and driver: {100 * others / max(cpu['workers'], 1e-9):.1f} % of the workers' CPU")


if __name__ == "__main__":
    main()
