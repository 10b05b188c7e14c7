"""Render cost per backend and Blender's memory growth over many renders.

1. Seconds per 512x512 render of the synthetic head at equal spp in both backends: the beauty image
   alone, and the whole output set (image + albedo + mask/alpha + normal; what `datagen render` makes).
   The Mitsuba/Blender ratio is measured in the same run.
2. RSS growth over N Blender renders of small scenes in one process (every render removes its data and
   purges orphans; the issue's bound is 200 MB for 100 renders).

Prints figures only; no assertion. Run: .venv/bin/python bench/bench_render.py [--spp 64] [--renders 100]
"""

from __future__ import annotations

import argparse
import logging
import math
import time
from pathlib import Path

import numpy as np

from hdri.library import builtin_hdri_dir, load_map
from renderers.camera import framed_camera
from renderers.outputs import render_passes
from renderers.scene import EnvironmentSpec, RenderSpec, Scene
from renderers.synth_scan import synth_head


def rss_mb() -> float:
    """Current resident set size of this process (Linux /proc), MB."""
    with open("/proc/self/statm") as fh:
        pages = int(fh.read().split()[1])
    import os

    return pages * os.sysconf("SC_PAGE_SIZE") / 2**20


def scene_for(scan, size: int, spp: int, hdri: Path, seed: int = 0, yaw: float = 20.0) -> Scene:
    from hdri.sampler import frontal_exposure

    cam = framed_camera(scan.vertices_m, size, size, 5.0, yaw)
    return Scene(scan=Path("."), camera=cam,
                 environment=EnvironmentSpec(hdri, np.eye(3), frontal_exposure(load_map(hdri), np.eye(3))),
                 render=RenderSpec(spp=spp, seed=seed, max_bounces=3))


def time_backend(renderer: str, scene: Scene, scan, env: np.ndarray) -> tuple[float, float]:
    """(seconds for all passes, seconds for the beauty pass alone) of one render_passes call."""
    import drjit as dr

    import renderers.blender_adapter as ba
    import renderers.mitsuba_backend as mb

    mi = mb.mitsuba()
    beauty: list[float] = []
    orig_blender, orig_mitsuba = ba.render_still, mi.render

    def timed_blender() -> None:
        t = time.perf_counter()
        orig_blender()
        beauty.append(time.perf_counter() - t)

    def timed_mitsuba(*a, **k):
        t = time.perf_counter()
        out = orig_mitsuba(*a, **k)
        dr.eval(out)  # llvm variants are lazy: force the render before stopping the clock
        dr.sync_thread()
        beauty.append(time.perf_counter() - t)
        return out

    ba.render_still, mi.render = timed_blender, timed_mitsuba
    try:
        t0 = time.perf_counter()
        render_passes(scene, renderer, scan=scan, env=env)
        total = time.perf_counter() - t0
    finally:
        ba.render_still, mi.render = orig_blender, orig_mitsuba
    return total, beauty[0]


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--spp", type=int, default=64)
    parser.add_argument("--size", type=int, default=512)
    parser.add_argument("--renders", type=int, default=100, help="Blender renders for the memory measurement")
    parser.add_argument("--leak-size", type=int, default=32)
    args = parser.parse_args()
    logging.basicConfig(level=logging.WARNING)

    hdri = builtin_hdri_dir() / "sunset.exr"
    env = load_map(hdri)
    scan = synth_head(0, texture_size_px=1024)
    scene = scene_for(scan, args.size, args.spp, hdri)
    print(f"synthetic head: {len(scan.vertices_m)} vertices, {len(scan.faces)} triangles, 1024^2 textures; "
          f"{args.size}x{args.size}, {args.spp} spp, 3 bounces, sunset")
    results = {}
    for renderer in ("mitsuba", "blender"):
        cold = time_backend(renderer, scene, scan, env)  # first call: JIT compilation / kernel loading
        results[renderer] = time_backend(renderer, scene, scan, env)
        total, beauty = results[renderer]
        print(f"  {renderer:<8} all passes {total:7.2f} s (first call {cold[0]:6.2f} s)   beauty image {beauty:7.2f} s")
    ratio = results["blender"][0] / results["mitsuba"][0]
    print(f"  Blender / Mitsuba (all passes): {ratio:.2f}x; beauty: {results['blender'][1] / results['mitsuba'][1]:.2f}x")
    if args.renders <= 0:
        return

    # Memory: many small, different scenes in one process.
    small = synth_head(1, texture_size_px=256)
    rss = []
    t0 = time.perf_counter()
    for i in range(args.renders):
        s = scene_for(small, args.leak_size, 4, hdri, seed=i, yaw=-60.0 + 120.0 * i / max(args.renders - 1, 1))
        render_passes(s, "blender", scan=small, env=env)
        rss.append(rss_mb())
    dt = time.perf_counter() - t0
    warm = rss[min(9, len(rss) - 1)]
    print(f"Blender memory over {args.renders} renders ({args.leak_size}^2, 4 spp, {dt / args.renders:.2f} s each): "
          f"RSS after 1st {rss[0]:.0f} MB, after 10th {warm:.0f} MB, after last {rss[-1]:.0f} MB; "
          f"growth 1st->last {rss[-1] - rss[0]:+.0f} MB, 10th->last {rss[-1] - warm:+.0f} MB (bound: 200 MB)")
    slope = np.polyfit(np.arange(len(rss)), rss, 1)[0] if len(rss) > 2 else math.nan
    print(f"  trend {slope:+.2f} MB per render")


if __name__ == "__main__":
    main()
