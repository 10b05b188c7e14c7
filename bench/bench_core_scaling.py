"""What two processes on two cores make against one, on kernels that share nothing: the machine's own ceiling
for a "2 workers / 1 worker" figure (issue 21, item 6's >= 1.7x).

Each round runs a kernel in one process pinned to one core (alternating cores 0 and 1 of this process's
affinity), then in two processes at once, each pinned to its own core, and prints the two processes' summed
rate over the lone one's. Rounds are interleaved so that a host whose speed drifts (a shared virtual machine)
moves both sides of a round alike; the median and quartiles over the rounds are the figures.

Kernels (one thread each; ``OPENBLAS_NUM_THREADS=1``):
- ``py``: a pure-interpreter integer loop (no memory traffic beyond L1: the cores' own speed);
- ``sgemm``: a 256 x 256 float32 matrix product, in cache (the cores' vector units);
- ``stream``: a 512 MB float32 copy (main-memory bandwidth).
If ``py`` already stays well below 2x, two workers of any pipeline cannot reach it on this machine: the cores
are not independent (virtual CPUs sharing physical cores, or a host that slows both when both run).

    PYTHONPATH=$PWD .venv/bin/python bench/bench_core_scaling.py --rounds 8 --seconds 4
"""

from __future__ import annotations

import argparse
import os
import subprocess
import sys
import time

import numpy as np

KERNELS = ("py", "sgemm", "stream")


def run_kernel(kind: str, seconds: float) -> float:
    """Iterations per second of ``kind`` over ``seconds`` of wall time (in this process, one thread)."""
    n = 0
    if kind == "py":
        t0 = time.perf_counter()
        while time.perf_counter() - t0 < seconds:
            s = 0
            for i in range(100_000):
                s += i * i
            n += 1
    elif kind == "sgemm":
        a = np.random.default_rng(0).random((256, 256), dtype=np.float32)
        b = a.copy()
        t0 = time.perf_counter()
        while time.perf_counter() - t0 < seconds:
            a @ b
            n += 1
    elif kind == "stream":
        a = np.ones(128 * 2**20, np.float32)
        b = np.empty_like(a)
        t0 = time.perf_counter()
        while time.perf_counter() - t0 < seconds:
            np.copyto(b, a)
            n += 1
    else:
        raise ValueError(f"unknown kernel {kind!r}; choose one of {', '.join(KERNELS)}")
    return n / (time.perf_counter() - t0)


def _child(kind: str, seconds: float, core: int) -> subprocess.Popen:
    env = dict(os.environ, OPENBLAS_NUM_THREADS="1", OMP_NUM_THREADS="1", MKL_NUM_THREADS="1")
    code = (f"import os, sys; os.sched_setaffinity(0, {{{core}}}); sys.path.insert(0, {os.path.dirname(__file__)!r}); "
            f"import bench_core_scaling as b; print(b.run_kernel({kind!r}, {seconds!r}))")
    return subprocess.Popen([sys.executable, "-c", code], env=env, stdout=subprocess.PIPE, text=True)


def _rates(procs: list[subprocess.Popen]) -> list[float]:
    out = []
    for p in procs:
        text, _ = p.communicate()
        if p.returncode:
            raise SystemExit(f"kernel process exited {p.returncode}")
        out.append(float(text.strip().splitlines()[-1]))
    return out


def scaling_rounds(kind: str, rounds: int, seconds: float, cores: tuple[int, int]) -> np.ndarray:
    """``(rounds, 3)``: the lone process's rate, the two processes' summed rate, their ratio."""
    rows = []
    for r in range(rounds):
        (alone,) = _rates([_child(kind, seconds, cores[r % 2])])
        both = sum(_rates([_child(kind, seconds, c) for c in cores]))
        rows.append((alone, both, both / alone))
        print(f"  {kind:6s} round {r + 1}: one {alone:9.2f}/s, two {both:9.2f}/s: {both / alone:.2f}x", flush=True)
    return np.array(rows)


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--kernels", nargs="+", choices=KERNELS, default=list(KERNELS))
    ap.add_argument("--rounds", type=int, default=8, help="interleaved rounds per kernel (default 8)")
    ap.add_argument("--seconds", type=float, default=4.0, help="seconds per run (default 4)")
    args = ap.parse_args(argv)
    cores = sorted(os.sched_getaffinity(0))
    if len(cores) < 2:
        raise SystemExit("needs at least 2 cores in this process's affinity")
    pair = (cores[0], cores[1])
    print(f"cores {pair[0]} and {pair[1]}; load average {os.getloadavg()[0]:.2f} at start")
    for kind in args.kernels:
        rows = scaling_rounds(kind, args.rounds, args.seconds, pair)
        q1, med, q3 = np.percentile(rows[:, 2], [25, 50, 75])
        cv = rows[:, 0].std() / rows[:, 0].mean()
        print(f"{kind}: two / one process {med:.2f}x median (quartiles {q1:.2f}-{q3:.2f}, {args.rounds} rounds); "
              f"the lone rate's spread between rounds {100 * cv:.0f} %")
    print(f"load average {os.getloadavg()[0]:.2f} at end")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
