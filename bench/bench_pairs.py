"""Pair throughput at steady state, every figure a ratio or rate measured in this one run.

1. Scan pairs, per renderer: the marginal seconds per pair of ``datagen pairs scans`` (1 worker, in this
   process) — each item's whole production and publication (``engine.produce_item``: passes, landmarks, PNGs,
   hashes, record, rename), items after the first, so start-up (imports, JIT, the first scan load) is not
   counted — against the bare beauty render of the *same scene* (the backend's ``render_beauty`` with the
   sample's aligned camera, HDRI, spp, seed and bounces), timed right after each item so that the machine's
   load hits both alike. Goal (issue 13): pair / beauty <= 1.3. Printed as ratios of the means over those
   items, of wall-clock seconds and of this process's CPU seconds (all its threads; ``time.process_time``):
   on a shared machine other jobs stretch wall time by chance, CPU time much less, so the CPU ratio is the
   steadier figure under load; but it weighs a pair's single-threaded work (landmark test, PNG encoding)
   at 1/threads of the multi-threaded renders, so it reads low: the goal is stated in wall time. Both
   ratios again over the *steady* items, those of the same scan as the item before: the first item of a
   scan pays its per-scan costs (the scan load, once per scan per worker in ``sources.scan._scan``, and the
   per-scan texture caches; in the Blender run, after the Mitsuba run of the same process, these caches are
   already warm), which all views of a scan share (up to 84 on the paper's grid) but only
   ``--scan-pairs / 2`` share here, so the all-items figure over-weights them.
2. OLAT pairs from one subject-camera at ``--resolution`` from ``--raw-resolution`` frames: steady-state
   pairs/min, i.e. the publish-time spread over the pairs after the first and before the last ``--trim``
   (start-up: stack decode, alignment, the warp of the stack into the aligned frame), with 1 and 2 workers,
   and with one item per call (``GROUP_MAX_ITEMS = 1``: the cost without grouping) for comparison.
   Goals: >= 600 pairs/min with 1 worker; 2 workers >= 1.6x 1 worker.

Prints figures only; asserts nothing. The machine's load changes the absolute figures (say so when quoting
them); the ratios are measured back to back. Run:
    .venv/bin/python bench/bench_pairs.py [--scan-pairs 6] [--olat-pairs 96] [--spp 64] [--resolution 512]
        [--raw-resolution 1024] [--olat DIR] [--skip-blender] [--skip-scans] [--skip-olat] [--repeat 1]
"""

from __future__ import annotations

import argparse
import json
import shutil
import tempfile
import time
from pathlib import Path

import numpy as np

from datagen.cli import main as datagen


def _run(argv: list[str]) -> float:
    start = time.perf_counter()
    status = datagen(["-q", *argv, "--no-progress"])
    if status != 0:
        raise SystemExit(f"datagen {' '.join(argv)} failed with status {status}")
    return time.perf_counter() - start


def publish_times(out: Path) -> np.ndarray:
    """Sorted publish times (s) of the samples of a pair run: each ``record.json`` is written last."""
    return np.sort([p.stat().st_mtime_ns * 1e-9 for p in out.glob("samples/*/record.json")])


def steady_seconds_per_pair(out: Path, trim: int = 0) -> float:
    """Marginal seconds per pair: publish-time spread over the pairs between the first and last ``trim``."""
    t = publish_times(out)
    t = t[trim : len(t) - trim] if trim else t
    if len(t) < 2:
        raise SystemExit(f"{out}: too few pairs for a steady-state figure ({len(t)} after trimming {trim})")
    return float(t[-1] - t[0]) / (len(t) - 1)


def bare_beauty_seconds(out: Path, item: dict, context: dict, renderer: str) -> float:
    """Seconds of the backend's beauty render alone for the scene of one published scan sample."""
    from datagen.pairs.sources import scan as scan_source
    from renderers.registry import get_backend
    from renderers.scene import CameraSpec, EnvironmentSpec, RenderSpec, Scene

    rec = json.loads((out / "samples" / item["sample_id"] / "record.json").read_text())
    scan_path = context["scans"][item["subject"]]
    scan = scan_source._scan(scan_path)
    hdri_path, env, key_light = scan_source._env(context["hdri_library"], item["hdri"]["hdri_id"])
    size = int(item["resolution_px"])
    scene = Scene(
        scan=scan_path,
        camera=CameraSpec(width=size, height=size, K=rec["camera"]["K"], world_to_camera=rec["camera"]["world_to_camera"]),
        environment=EnvironmentSpec(hdri=hdri_path, env_to_world=np.asarray(item["hdri"]["env_to_world"]).reshape(3, 3).tolist(),
                                    exposure=float(item["hdri"]["exposure"]), key_light_dir=key_light),
        render=RenderSpec(spp=int(item["spp"]), seed=int(item["seed"]) % (2**31), max_bounces=int(context.get("max_bounces", 4))),
    )  # fmt: skip
    start = time.perf_counter()
    get_backend(renderer).render_beauty(scene, scan, np.asarray(env, np.float32))
    return time.perf_counter() - start


def _ratio(pair: list[float], bare: list[float]) -> float:
    return float(np.mean(pair) / np.mean(bare)) if pair else float("nan")


def bench_scans(root: Path, args: argparse.Namespace) -> None:
    import datagen.pairs.engine as engine

    renderers = ["mitsuba"] + ([] if args.skip_blender else ["blender"])
    per_scan = max(2, args.scan_pairs // 2)
    print(f"scan pairs: {args.resolution}^2, {args.spp} spp, 2 scans x {per_scan} views, 1 worker; per item after "
          "the first: the pair's production, then the bare beauty of its scene; ratios of means, wall-clock "
          "and CPU seconds; steady = items of the scan of the item before")
    print(f"  {'renderer':<8} {'pairs':>5} {'pair (marginal)':>16} {'bare beauty':>12} {'pair / beauty':>14} "
          f"{'CPU ratio':>10} {'steady: wall':>13} {'CPU':>6}")
    produce_item = engine.produce_item
    for renderer in renderers:
        for rep in range(args.repeat):
            out = root / f"scan_{renderer}_{rep}"
            shutil.rmtree(out, ignore_errors=True)
            rows: list[tuple[float, float, float, float, bool]] = []  # pair wall, bare wall, pair CPU, bare CPU, new scan
            subjects: list[str] = []

            def timed(item_json, context, out_dir, _rows=rows, _subjects=subjects, _renderer=renderer):
                start, cpu = time.perf_counter(), time.process_time()
                status = produce_item(item_json, context, out_dir)
                pair, pair_cpu = time.perf_counter() - start, time.process_time() - cpu
                cpu = time.process_time()
                bare = bare_beauty_seconds(Path(out_dir), item_json, context, _renderer)
                new_scan = not _subjects or _subjects[-1] != item_json["subject"]
                _subjects.append(item_json["subject"])
                _rows.append((pair, bare, pair_cpu, time.process_time() - cpu, new_scan))
                return status

            engine.produce_item = timed
            try:
                _run(["pairs", "scans", "--scans", str(root / "scans"), "--hdri", str(root / "lib"), "--out", str(out),
                      "--per-scan", str(per_scan), "--renderer", renderer, "--spp", str(args.spp), "--denoise", "none",
                      "--resolution", str(args.resolution), "--eval-subject-fraction", "0", "--workers", "1"])  # fmt: skip
            finally:
                engine.produce_item = produce_item
            pair_s, bare_s, pair_cpu, bare_cpu, first = (list(col) for col in zip(*rows[1:], strict=True))
            steady = [i for i, new in enumerate(first) if not new]

            def pick(values: list[float], _steady=steady) -> list[float]:
                return [values[i] for i in _steady]

            ratios = " ".join(f"{p / b:.2f}{'*' if new else ''}" for p, b, new in zip(pair_s, bare_s, first, strict=True))
            print(f"  {renderer:<8} {len(pair_s):>5} {np.mean(pair_s):14.2f} s {np.mean(bare_s):10.2f} s "
                  f"{_ratio(pair_s, bare_s):13.2f}x {_ratio(pair_cpu, bare_cpu):9.2f}x "
                  f"{_ratio(pick(pair_s), pick(bare_s)):12.2f}x {_ratio(pick(pair_cpu), pick(bare_cpu)):5.2f}x"
                  f"   (per pair, wall: {ratios}; * first of its scan)", flush=True)


def bench_olat(root: Path, olat: Path, args: argparse.Namespace) -> None:
    import datagen.pairs.engine as engine

    common = ["pairs", "olat", "--olat", str(olat), "--hdri", str(root / "lib"), "--per-view", str(args.olat_pairs),
              "--resolution", str(args.resolution), "--eval-subject-fraction", "0"]  # fmt: skip
    print(f"OLAT pairs: {args.olat_pairs} pairs of one subject-camera, {args.resolution}^2 from "
          f"{args.raw_resolution}^2 raw frames; steady state = publish-time spread after the first and before "
          f"the last {args.trim} pairs")
    print(f"  {'configuration':<28} {'steady':>12} {'whole run':>12}")
    for rep in range(args.repeat):
        rates = {}
        for name, workers, group in (("1 worker", 1, None), ("2 workers", 2, None), ("1 worker, ungrouped", 1, 1)):
            out = root / f"olat_{workers}_{group}_{rep}"
            shutil.rmtree(out, ignore_errors=True)
            saved = engine.GROUP_MAX_ITEMS
            if group is not None:
                engine.GROUP_MAX_ITEMS = group
            try:
                wall = _run([*common, "--out", str(out), "--workers", str(workers)])
            finally:
                engine.GROUP_MAX_ITEMS = saved
            rates[name] = 60.0 / steady_seconds_per_pair(out, args.trim)
            print(f"  {name:<28} {rates[name]:7.0f}/min {60 * args.olat_pairs / wall:7.0f}/min", flush=True)
        print(f"  2 workers / 1 worker: {rates['2 workers'] / rates['1 worker']:.2f}x; grouped / ungrouped: "
              f"{rates['1 worker'] / rates['1 worker, ungrouped']:.2f}x")


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--scan-pairs", type=int, default=6, help="scan pairs per renderer (default 6)")
    ap.add_argument("--olat-pairs", type=int, default=96, help="OLAT pairs per configuration (default 96)")
    ap.add_argument("--resolution", type=int, default=512)
    ap.add_argument("--raw-resolution", type=int, default=1024, help="OLAT frame size when synthesising (default 1024)")
    ap.add_argument("--spp", type=int, default=64)
    ap.add_argument("--trim", type=int, default=4, help="OLAT pairs left out at each end of the steady window")
    ap.add_argument("--olat", type=Path, help="an existing FaceOLAT-layout subject (skips the synthesis, minutes at 1024^2)")
    ap.add_argument("--repeat", type=int, default=1)
    ap.add_argument("--skip-blender", action="store_true")
    ap.add_argument("--skip-scans", action="store_true")
    ap.add_argument("--skip-olat", action="store_true")
    args = ap.parse_args()
    with tempfile.TemporaryDirectory() as tmp:
        root = Path(tmp)
        datagen(["-q", "hdri", "index", "--builtin", "--out", str(root / "lib")])
        datagen(["-q", "scan", "synth", "--out", str(root / "scans"), "--count", "2", "--seed", "0"])
        if not args.skip_scans:
            bench_scans(root, args)
        if not args.skip_olat:
            olat = args.olat
            if olat is None:
                olat = root / "olat"
                datagen(["-q", "olat", "synth", "--out", str(olat), "--cameras", "1", "--resolution",
                         str(args.raw_resolution), "--spp", "1", "--scan", str(root / "scans" / "synth_head_0000")])  # fmt: skip
            bench_olat(root, olat, args)


if __name__ == "__main__":
    main()
