"""The paper-scale rehearsal (issue 21, item 5): scan pairs and OLAT pairs on a 2-node local Ray cluster
(`ray.cluster_utils.Cluster`, 2 raylets x 1 CPU), each half run as --shards shards one after another on the
cluster, then `manifest merge`, `manifest verify` and the WebDataset export; a 1-node cluster (1 raylet x 1 CPU)
runs shard 0/--subset of the same plans for the scaling efficiency. Prints pairs/min per node, the efficiency
and the wall time of every stage, and writes them to WORK/rehearsal.json.

Resumable: every finished stage is recorded in WORK/stages.json and skipped when the same command runs again;
a stage cut short resumes itself (the pair runs skip what they published). Run it in the background:

    nohup env PYTHONPATH=$PWD .venv/bin/python bench/rehearsal.py --work /tmp/rehearsal > /tmp/rehearsal.log 2>&1 &

Sizes: the smallest the engines accept for a meaningful pair (32 px, 1 spp Mitsuba; OLAT relit at 32 px from
64 px synthetic captures); `--scan-pairs` = scans x views x HDRI samples (4 x 42 x 6 = 1,008 by default).
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import time
from collections.abc import Callable
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
DATAGEN = [sys.executable, "-m", "datagen.cli", "-q"]


def publish_times(out: Path) -> np.ndarray:
    return np.sort([p.stat().st_mtime_ns * 1e-9 for p in out.glob("samples/*/record.json")])


MIN_WINDOW_S = 5.0  # a middle window shorter than this is a burst of publishes, not a rate


def middle_rate(t: np.ndarray, min_window_s: float = MIN_WINDOW_S) -> float:
    """Pairs/min over the middle 80 % of publish times (start-up and the tail left out); NaN when that window
    spans under ``min_window_s``: pairs that cost milliseconds publish in bursts after a run's fixed start (the
    1-node OLAT run at 32 px: 200 pairs in under a second gave "15,211 pairs/min" and an "efficiency" of 0.07)."""
    lo, hi = int(0.1 * len(t)), int(0.9 * len(t)) - 1
    if hi <= lo or float(t[hi] - t[lo]) < min_window_s:
        return float("nan")
    return 60.0 * (hi - lo) / float(t[hi] - t[lo])


def whole_rate(pairs: int, walls_s: list[float]) -> float | None:
    """Pairs/min over the shards' whole wall time; None (JSON null, like a middle rate with no window) when
    nothing was produced: NaN is no JSON, and json.dumps wrote it into stages.json and rehearsal.json as is."""
    return round(60.0 * pairs / sum(walls_s), 1) if pairs and sum(walls_s) > 0 else None


def efficiency(two_nodes: float, one_node: float) -> float | None:
    """2-node rate / (2 x 1-node rate); None when either rate is no figure (NaN)."""
    if not (np.isfinite(two_nodes) and np.isfinite(one_node)) or one_node <= 0:
        return None
    return round(two_nodes / (2 * one_node), 3)


def shown(value: float | None, width: int, digits: int = 1) -> str:
    return f"{'n/a':>{width}}" if value is None or not np.isfinite(value) else f"{value:{width}.{digits}f}"


class Stages:
    """WORK/stages.json: what finished, with its figures; a finished stage is not run again."""

    def __init__(self, work: Path) -> None:
        self.path = work / "stages.json"
        self.done: dict[str, dict] = json.loads(self.path.read_text()) if self.path.is_file() else {}

    def run(self, name: str, step: Callable[[], dict | None]) -> dict:
        if name in self.done:
            print(f"[{name}] done before: {self.done[name]}", flush=True)
            return self.done[name]
        print(f"[{name}] ...", flush=True)
        start = time.perf_counter()
        figures = step() or {}
        self.done[name] = {"wall_s": round(time.perf_counter() - start, 2), **figures}
        tmp = self.path.with_suffix(".json.tmp")
        tmp.write_text(json.dumps(self.done, indent=2))
        os.replace(tmp, self.path)
        print(f"[{name}] {self.done[name]}", flush=True)
        return self.done[name]


def sh(cmd: list[str]) -> None:
    done = subprocess.run(cmd, capture_output=True, text=True)
    if done.returncode != 0:
        raise SystemExit(f"failed ({done.returncode}): {' '.join(cmd)}\n{done.stdout[-2000:]}\n{done.stderr[-4000:]}")


class cluster:  # noqa: N801 - used as a context manager
    """A local Ray cluster of ``nodes`` raylets x 1 CPU; yields its address."""

    def __init__(self, nodes: int) -> None:
        self.nodes = nodes

    def __enter__(self) -> str:
        from ray.cluster_utils import Cluster

        self.c = Cluster(initialize_head=True, head_node_args={"num_cpus": 1, "include_dashboard": False})
        for _ in range(self.nodes - 1):
            self.c.add_node(num_cpus=1)
        self.c.wait_for_nodes()
        return self.c.address

    def __exit__(self, *exc) -> None:
        self.c.shutdown()


def pair_run(
    kind: str, pair_args: list[str], out: Path, address: str, workers: int, shards: list[tuple[int, int]]
) -> dict:
    """``datagen pairs KIND`` on the cluster, one shard after another; rates over each shard's publish times."""
    walls, middles, n = [], [], 0
    for i, k in shards:
        before = set(publish_times(out)) if out.is_dir() else set()
        start = time.perf_counter()
        sh(
            [
                *DATAGEN,
                "pairs",
                kind,
                *pair_args,
                "--out",
                str(out),
                "--shard",
                f"{i}/{k}",
                "--no-progress",
                "--executor",
                "ray",
                "--ray-address",
                address,
                "--workers",
                str(workers),
            ]
        )
        walls.append(time.perf_counter() - start)
        t = np.array([x for x in publish_times(out) if x not in before])
        n += len(t)
        middles.append((len(t), middle_rate(t)))
    pairs = len(list(out.glob("samples/*/record.json")))
    # middle rate of the shards together: pairs over the summed middle windows (weighted by their pairs)
    weight = sum(c for c, r in middles if np.isfinite(r))
    middle = weight / sum(c / r for c, r in middles if np.isfinite(r)) if weight else float("nan")
    return {
        "pairs": pairs,
        "produced_now": n,
        "shard_wall_s": [round(w, 2) for w in walls],
        "pairs_per_min_middle": round(middle, 1) if np.isfinite(middle) else None,  # None: no window (see middle_rate)
        "pairs_per_min_whole": whole_rate(n, walls),
    }


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--work", type=Path, required=True, help="work folder (reused: the run resumes)")
    ap.add_argument("--scans", type=int, default=4, help="procedural heads")
    ap.add_argument("--views", type=int, default=42, help="views per scan (--per-scan)")
    ap.add_argument("--per-view", type=int, default=6, help="HDRI samples per scan view")
    ap.add_argument(
        "--olat-cameras",
        type=int,
        default=1,
        help="cameras of the OLAT capture (at 64 px mediapipe finds the face only in the frontal Cam00)",
    )
    ap.add_argument("--olat-per-view", type=int, default=1000, help="relit pairs per OLAT subject-camera")
    ap.add_argument("--resolution", type=int, default=32, help="pair size, px")
    ap.add_argument("--spp", type=int, default=1, help="scan render samples per pixel")
    ap.add_argument("--olat-resolution", type=int, default=64, help="synthetic OLAT capture size, px")
    ap.add_argument("--shards", type=int, default=2, help="shards of each half (then manifest merge)")
    ap.add_argument("--subset", type=int, default=4, help="the 1-node run does shard 0/SUBSET of each plan")
    args = ap.parse_args()
    work = args.work.resolve()
    work.mkdir(parents=True, exist_ok=True)
    os.environ["PYTHONPATH"] = os.pathsep.join([str(ROOT), os.environ.get("PYTHONPATH", "")])  # raylets' workers
    stages = Stages(work)
    lib, scans, olat = work / "lib", work / "scans", work / "olat"

    stages.run("hdri_index", lambda: sh([*DATAGEN, "hdri", "index", "--builtin", "--out", str(lib)]))
    stages.run(
        "scan_synth",
        lambda: sh(
            [
                *DATAGEN,
                "scan",
                "synth",
                "--out",
                str(scans),
                "--count",
                str(args.scans),
                "--texture-size",
                "256",
                "--resolution",
                "48",
            ]
        ),
    )
    stages.run(
        "olat_synth",
        lambda: sh(
            [
                *DATAGEN,
                "olat",
                "synth",
                "--out",
                str(olat),
                "--cameras",
                str(args.olat_cameras),
                "--resolution",
                str(args.olat_resolution),
                "--spp",
                "1",
                "--scan",
                str(scans / "synth_head_0000"),
            ]
        ),
    )
    cams = [f"Cam{c:02d}" for c in range(args.olat_cameras)]
    scan_args = [
        "--scans",
        str(scans),
        "--hdri",
        str(lib),
        "--per-scan",
        str(args.views),
        "--per-view",
        str(args.per_view),
        "--resolution",
        str(args.resolution),
        "--spp",
        str(args.spp),
        "--denoise",
        "none",  # raw, as the rehearsal's figures were measured (pairs scans denoises by default since issue 21)
        "--renderer",
        "mitsuba",
    ]
    olat_args = [
        "--olat",
        str(olat),
        "--hdri",
        str(lib),
        "--cameras",
        *cams,
        "--per-view",
        str(args.olat_per_view),
        "--resolution",
        str(args.resolution),
        "--eval-subject-fraction",
        "0",
    ]
    halves = {"scans": scan_args, "olat": olat_args}
    all_shards = [(i, args.shards) for i in range(args.shards)]
    todo2 = [f"{h}_2nodes" for h in halves if f"{h}_2nodes" not in stages.done]
    if todo2:
        with cluster(2) as address:
            for h, a in halves.items():
                stages.run(f"{h}_2nodes", lambda h=h, a=a: pair_run(h, a, work / f"{h}_pairs", address, 2, all_shards))
    todo1 = [f"{h}_1node" for h in halves if f"{h}_1node" not in stages.done]
    if todo1:
        with cluster(1) as address:
            for h, a in halves.items():
                stages.run(
                    f"{h}_1node", lambda h=h, a=a: pair_run(h, a, work / f"{h}_1node", address, 1, [(0, args.subset)])
                )
    for h in halves:
        out = work / f"{h}_pairs"
        stages.run(f"{h}_merge", lambda out=out: sh([*DATAGEN, "manifest", "merge", str(out)]))
        stages.run(f"{h}_verify", lambda out=out: sh([*DATAGEN, "manifest", "verify", str(out)]))

        def export(out: Path = out) -> dict:
            sh([*DATAGEN, "manifest", "export", str(out), "--format", "webdataset", "--shard-size", "250"])
            tars = sorted((out / "webdataset").glob("*.tar"))
            return {"tars": len(tars), "bytes": sum(t.stat().st_size for t in tars)}

        stages.run(f"{h}_export", export)
    report = {"load_average_at_end": os.getloadavg(), "stages": stages.done, "halves": {}}
    print("\nhalf   nodes  pairs  pairs/min (middle 80 %)  per node  pairs/min (whole run)  per node")
    for h in halves:
        two, one = stages.done[f"{h}_2nodes"], stages.done[f"{h}_1node"]
        rates = {
            k: {n: float("nan") if s[k] is None else float(s[k]) for n, s in ((1, one), (2, two))}
            for k in ("pairs_per_min_middle", "pairs_per_min_whole")
        }
        eff_mid = efficiency(rates["pairs_per_min_middle"][2], rates["pairs_per_min_middle"][1])
        eff_whole = efficiency(rates["pairs_per_min_whole"][2], rates["pairs_per_min_whole"][1])
        report["halves"][h] = {"efficiency_middle": eff_mid, "efficiency_whole": eff_whole}
        for nodes, s in ((1, one), (2, two)):
            mid, whole = rates["pairs_per_min_middle"][nodes], rates["pairs_per_min_whole"][nodes]
            print(
                f"{h:6s} {nodes:5d} {s['pairs']:6d} {shown(mid, 24)} {shown(mid / nodes, 9)} {shown(whole, 22)} "
                f"{shown(whole / nodes, 9)}"
            )
        print(
            f"{h:6s} scaling efficiency 2 nodes vs 1: {shown(eff_mid, 0, 2)} (middle 80 %), "
            f"{shown(eff_whole, 0, 2)} (whole run)"
        )
    print("\nstage wall times (s):", {k: v["wall_s"] for k, v in stages.done.items()})
    print(f"load average {os.getloadavg()}")
    (work / "rehearsal.json").write_text(json.dumps(report, indent=2))


if __name__ == "__main__":
    main()
