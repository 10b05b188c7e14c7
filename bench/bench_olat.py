"""OLAT relighting throughput vs the BLAS roofline, and the official 256-rotation workload.

Prints: relit images/s at 1024x540 with 331 lights (CPU, --threads), the same-shape plain matrix product
(torch.mm into contiguous outputs, measured in this process: the roofline), their ratio, and the official
workload (one subject-camera, 256 rotations) with decoding excluded and included. Decoding writes a
synthetic 331-frame float32 EXR stack (ZIP) to a temp dir and reads it back with the toolkit's reader.

    python bench/bench_olat.py                 # full run (~2-3 min on 2 cores, ~5 GB RAM, ~1.5 GB temp disk)
    python bench/bench_olat.py --no-decode     # skip the EXR round trip
"""

from __future__ import annotations

import argparse
import math
import tempfile
import time
from pathlib import Path

import numpy as np


def _best(fn, repeats: int) -> float:
    times = []
    for _ in range(repeats):
        t = time.perf_counter()
        fn()
        times.append(time.perf_counter() - t)
    return min(times)


def _synthetic_frame(rng, h: int, w: int, light: np.ndarray, albedo: np.ndarray, normals: np.ndarray) -> np.ndarray:
    cos = np.clip(normals @ light, 0.0, None)[..., None]
    img = albedo * cos / math.pi
    img += rng.normal(0.0, 0.002, size=img.shape).astype(np.float32)  # sensor-like noise (realistic ZIP size)
    return np.clip(img, 0.0, None).astype(np.float32)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--width", type=int, default=1024)
    ap.add_argument("--height", type=int, default=540)
    ap.add_argument("--lights", type=int, default=331)
    ap.add_argument("--rotations", type=int, default=256)
    ap.add_argument("--batch", type=int, default=32, help="rotations per matrix product")
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--no-decode", action="store_true")
    args = ap.parse_args()

    import torch

    from datagen.olat.reader import (
        OlatStack,
        default_frame_schedule,
        frame_file_name,
        load_stack,
        open_capture,
        write_light_files,
    )
    from datagen.olat.relight import Relighter
    from datagen.olat.rig import LightRig, fibonacci_dome
    from datagen.olat.weights import light_weights, light_weights_batch
    from hdri.library import builtin_hdri_dir, load_map
    from hdri.sphere import rotation_y

    torch.set_num_threads(args.threads)
    h, w, n, k = args.height, args.width, args.lights, args.batch
    p = h * w
    rng = np.random.default_rng(np.random.SeedSequence([0, 4, 9]))
    print(f"OLAT bench: {w}x{h} px, {n} lights, batch {k}, {args.threads} threads, torch {torch.__version__}")

    planes = rng.random((3, n, p), dtype=np.float32)
    stack = OlatStack(planes, np.ones(n, bool), h, w)
    rig = LightRig.from_positions(fibonacci_dome(n))
    env = load_map(builtin_hdri_dir() / "sunset.exr").astype(np.float64)

    # --- weights for the official workload (512x1024 map, exact nearest cells)
    rots = np.stack([rotation_y(2 * math.pi * i / args.rotations) for i in range(args.rotations)])
    light_weights(env, rig.directions_world, rots[1])  # builds the cached look-up table once per rig
    t = time.perf_counter()
    weights = light_weights_batch(env, rig.directions_world, rots)
    t_weights = time.perf_counter() - t

    # --- roofline: the plain BLAS product of the same shape into contiguous outputs
    wt = torch.from_numpy(np.ascontiguousarray(weights[:k].transpose(2, 0, 1), dtype=np.float32))
    pl = torch.from_numpy(planes)
    ref_out = torch.empty((3, k, p), dtype=torch.float32)

    def roofline() -> None:
        for c in range(3):
            torch.mm(wt[c], pl[c], out=ref_out[c])

    relighter = Relighter(stack)
    out = np.empty((3, k, p), dtype=np.float32)

    def ours() -> None:
        relighter.relight(weights[:k], 1.0, out=out)

    roofline()
    ours()  # warm-up
    t_mm = _best(roofline, args.repeats)
    t_ours = _best(ours, args.repeats)
    t_mm2 = _best(roofline, args.repeats)  # shared machine: re-measure the roofline after ours
    t_mm = min(t_mm, t_mm2)
    flops = 2.0 * 3 * k * n * p
    np.testing.assert_allclose(out[1], ref_out[1].numpy(), rtol=1e-5, atol=1e-5)
    print(f"roofline torch.mm: {t_mm * 1e3:8.1f} ms per {k} images = {k / t_mm:7.1f} img/s ({flops / t_mm / 1e9:.0f} GFLOP/s)")
    print(f"Relighter.relight: {t_ours * 1e3:8.1f} ms per {k} images = {k / t_ours:7.1f} img/s "
          f"(ratio to roofline {t_ours / t_mm:.3f}x; goal <= 1.5x)")

    # --- official workload: 256 rotations, decoded stack
    t = time.perf_counter()
    for s in range(0, args.rotations, k):
        batch = weights[s : s + k]
        relighter.relight(batch, 1.0, out=out if len(batch) == k else None)
    t_relight = time.perf_counter() - t
    print(f"workload ({args.rotations} rotations): weights {t_weights:.2f} s ({t_weights / args.rotations * 1e3:.1f} ms "
          f"each), relight {t_relight:.2f} s -> {t_weights + t_relight:.2f} s once decoded (goal < 30 s)")
    planes = pl = stack = relighter = None  # free the 2 GB stack before decoding another

    if args.no_decode:
        return
    with tempfile.TemporaryDirectory(prefix="bench_olat_") as tmp:
        from manifests.imageio import write_exr

        root = Path(tmp)
        sched = default_frame_schedule(n, seed=0)
        write_light_files(root, rig.positions_mm, sched)
        yy, xx = np.meshgrid(np.linspace(1, -1, h), np.linspace(-w / h, w / h, w), indexing="ij")
        r2 = np.clip(xx**2 + yy**2, 0, 1)
        normals = np.stack([xx, yy, np.sqrt(1 - r2)], -1) * (r2 < 1)[..., None]
        albedo = (0.4 + 0.3 * np.sin(8 * xx)[..., None] * np.array([1.0, 0.8, 0.6])).astype(np.float32)
        full = np.full((h, w, 3), 0.5, np.float32)
        t = time.perf_counter()
        for f, lid in enumerate(sched):
            img = full if lid == 0 else _synthetic_frame(rng, h, w, rig.directions_world[lid - 1], albedo, normals)
            write_exr(root / "Cam00" / "S001" / frame_file_name("S001", f), img)
        t_write = time.perf_counter() - t
        size = sum(f.stat().st_size for f in (root / "Cam00" / "S001").iterdir())
        t = time.perf_counter()
        decoded = load_stack(open_capture(root, "Cam00", "S001"), progress=False)
        t_decode = time.perf_counter() - t
        assert decoded.planes.shape == (3, n, p)
    print(f"decode: {n} EXR frames ({size / 2**20:.0f} MiB float32 ZIP; written in {t_write:.1f} s) read in "
          f"{t_decode:.2f} s ({t_decode / n * 1e3:.1f} ms/frame)")
    print(f"workload with decode: {t_decode + t_weights + t_relight:.2f} s")


if __name__ == "__main__":
    main()
