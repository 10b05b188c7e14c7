"""Where the time of one OLAT subject-camera goes (issue 21, deliverable 6): the group's fixed cost (capture
open, stack decode, uniform-lit albedo, landmarks, masks, the warp into the aligned frame) against its
per-pair cost (weights, relight, PNG encoding and publishing), for ``datagen pairs olat`` with one worker.

Each stage is timed by wrapping the library function that does it (summed over calls, on every thread:
the PNG encoding and publishing run on the engine's publishing threads, overlapped with compute). The
"first pair" line is the wall time from the start of the group's call to its first computed pair, the
per-pair line the rest of the group's wall time divided by its other pairs. Runs the group twice in one
process with a fresh output (``--repeat``), reporting the last, so imports and per-process caches (the
light look-up table, MediaPipe) are not counted as the group's cost.

    PYTHONPATH=$PWD .venv/bin/python bench/bench_olat_group_stages.py --olat OLAT_DIR --per-view 48 --resolution 128

(OLAT_DIR: ``datagen olat synth --cameras 1 --scan SCAN ...``; a face is needed for the alignment.)
"""

from __future__ import annotations

import argparse
import functools
import importlib
import shutil
import sys
import tempfile
import threading
import time
from collections import defaultdict
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from bench_group_affinity import hdri_library  # noqa: E402 - bench/ is this script's folder

from datagen.cli import main as datagen  # noqa: E402

# (label, module, attribute): wrapped where it is looked up (modules that import a name at their top get theirs)
STAGES = (
    ("open capture (offset detection)", "datagen.olat.reader", "open_capture"),
    ("decode stack", "datagen.olat.reader", "load_stack"),
    ("  of which: read EXR/AVIF files", "datagen.olat.reader", "decode_frame"),
    ("  of which: read EXR/AVIF files", "datagen.olat.reader", "read_exr_planes"),
    ("  of which: linearize", "datagen.olat.reader.FrameReading", "linearize"),
    ("uniform-lit albedo", "datagen.olat.relight", "albedo_proxy"),
    ("landmarks + alignment", "datagen.align", "detect_and_align"),
    ("masks (skin, face, matte)", "datagen.face_masks", "skin_mask"),
    ("masks (skin, face, matte)", "datagen.paper_masks", "paper_face_mask"),
    ("warp stack into aligned frame", "datagen.pairs.sources.olat", "_aligned_stack"),
    ("weights (per HDRI batch)", "datagen.olat.weights", "light_weights_batch"),
    ("relight (matrix products)", "datagen.pairs.sources.olat", "_relight_rows"),
    ("to images", "datagen.olat.relight", "to_images"),
    ("encode + publish (threads)", "datagen.pairs.engine", "_publish"),
)

_lock = threading.Lock()
totals: dict[str, float] = defaultdict(float)
cpu: dict[str, float] = defaultdict(float)  # process CPU seconds while the stage ran (all threads)
calls: dict[str, int] = defaultdict(int)
marks: list[float] = []  # wall time of every pair the source yields, and of each group call's start


def _resolve(path: str):
    try:
        return importlib.import_module(path), None
    except ModuleNotFoundError:
        mod, _, cls = path.rpartition(".")
        return getattr(importlib.import_module(mod), cls), cls


def _timed(label: str, func):
    if getattr(func, "cache_clear", None) is not None:  # an lru_cache: time the computation, keep the cache
        inner = func.__wrapped__

        @functools.wraps(inner)
        def compute(*a, **k):
            return _account(label, inner, a, k)

        cached = functools.lru_cache(maxsize=func.cache_info().maxsize)(compute)
        return cached

    @functools.wraps(func)
    def wrapper(*a, **k):
        return _account(label, func, a, k)

    return wrapper


def _account(label, func, a, k):
    t0, c0 = time.perf_counter(), time.process_time()
    try:
        return func(*a, **k)
    finally:
        with _lock:
            totals[label] += time.perf_counter() - t0
            cpu[label] += time.process_time() - c0
            calls[label] += 1


def install() -> None:
    for label, mod, attr in STAGES:
        owner, _ = _resolve(mod)
        if hasattr(owner, attr):
            setattr(owner, attr, _timed(label, getattr(owner, attr)))
    olat = importlib.import_module("datagen.pairs.sources.olat")
    produce_group = olat.produce_group

    def marked(items, context, shared):
        marks.append(("start", time.perf_counter(), time.process_time()))
        for out in produce_group(items, context, shared):
            marks.append(("pair", time.perf_counter(), time.process_time()))
            yield out

    olat.produce_group = marked


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--olat", type=Path, required=True)
    ap.add_argument("--hdri", type=Path, default=None, help="HDRI library (default: the builtin maps, indexed)")
    ap.add_argument("--camera", default="Cam00")
    ap.add_argument("--per-view", type=int, default=48)
    ap.add_argument("--resolution", type=int, default=128)
    ap.add_argument("--repeat", type=int, default=2, help="runs in this process; the last is reported")
    args = ap.parse_args()
    work = Path(tempfile.mkdtemp(prefix="bench_stages_"))
    lib = hdri_library(args.hdri, work)
    install()
    olat = importlib.import_module("datagen.pairs.sources.olat")
    weights = importlib.import_module("datagen.olat.weights")
    for _ in range(args.repeat):
        totals.clear(), cpu.clear(), calls.clear(), marks.clear()
        olat._hold_only(("nothing",))  # release what the last run cached: every run decodes its stack
        weights._CELLS.clear(), weights._BARY.clear()  # per-rotation cells: every run computes its own
        out = work / "out"
        shutil.rmtree(out, ignore_errors=True)
        t0 = time.perf_counter()
        status = datagen(["-q", "pairs", "olat", "--olat", str(args.olat), "--hdri", str(lib), "--per-view",
                          str(args.per_view), "--resolution", str(args.resolution), "--eval-subject-fraction", "0",
                          "--cameras", args.camera, "--out", str(out), "--workers", "1", "--no-progress"])  # fmt: skip
        wall = time.perf_counter() - t0
        if status != 0:
            raise SystemExit(f"pairs olat failed with status {status}")
    starts = [(t, c) for kind, t, c in marks if kind == "start"]
    pairs = [(t, c) for kind, t, c in marks if kind == "pair"]
    first = [pairs[0][i] - starts[0][i] for i in (0, 1)]
    per_pair = [(pairs[-1][i] - pairs[0][i]) / max(1, len(pairs) - 1) for i in (0, 1)]
    print(f"{args.camera}: {len(pairs)} pairs at {args.resolution}^2 (last of {args.repeat} runs, {wall:.1f} s wall)")
    print(f"  {'stage':<36} {'wall s':>8} {'CPU s':>8} {'calls':>6}")
    seen = set()
    for label, _, _ in STAGES:
        if label in seen or label not in totals:
            continue
        seen.add(label)
        print(f"  {label:<36} {totals[label]:8.2f} {cpu[label]:8.2f} {calls[label]:6d}")
    print("  (CPU s: the process's, all threads, while the stage ran: publishing threads overlap the per-pair stages)")
    print(f"  group start -> first pair (fixed cost)  wall {first[0]:6.2f} s   CPU {first[1]:6.2f} s")
    print(
        f"  per further pair (steady state)         wall {per_pair[0]:6.3f} s   CPU {per_pair[1]:6.3f} s  "
        f"({60 / per_pair[0]:.0f} pairs/min wall)"
    )
    bound = 1.6 * args.per_view / 9
    print(
        f"  fixed cost in pairs: wall {first[0] / per_pair[0]:.0f}, CPU {first[1] / per_pair[1]:.0f}  (1-worker "
        f"multi-camera within 10 % of one camera over the middle 80 % needs <= 1.6 n / 9 = {bound:.0f} at n = "
        f"{args.per_view} pairs per camera)"
    )
    shutil.rmtree(work, ignore_errors=True)


if __name__ == "__main__":
    main()
