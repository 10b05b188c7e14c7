"""OLAT relighting throughput vs the BLAS roofline, the official 256-rotation workload, memory bounds at 4K,
and the accuracy of FaceOLAT's AVIF release.

Prints: relit images/s at 1024x540 with 331 lights (CPU, --threads), the same-shape plain matrix product
(torch.mm into contiguous outputs, measured in this process: the roofline), the ratio of each storage mode
(float32; float16 with the native float16 GEMM and with tiles widened to float32; spill, the float16 stack in a
tile-major file read back per tile; streaming) to it, measured in interleaved rounds (best of each), and the
official workload (one subject-camera, 256
rotations) with decoding excluded and included. Decoding writes a synthetic 331-frame float32 EXR stack (ZIP)
to a temp dir and reads it back with the toolkit's reader. The memory of each storage mode at the release's
2160x4096 is printed from relight.memory_bytes (the formula the CLI uses).

    python bench/bench_olat.py                 # full run (~3-4 min on 2 cores, ~6 GB RAM, ~1.5 GB temp disk)
    python bench/bench_olat.py --no-decode     # skip the EXR round trip
    python bench/bench_olat.py --avif-accuracy # + 8/10/12-bit AVIF release vs linear truth under sunrise.exr
    python bench/bench_olat.py --full-4k       # only: a spilled relight of a 2160x4096 AVIF capture, peak RSS, ratio
                                               #   (~6 min on 2 cores: 331 AVIF decodes at 4K; 18 GB temp disk)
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
    ap.add_argument("--avif-accuracy", action="store_true", help="AVIF release accuracy vs linear truth")
    ap.add_argument("--full-4k", action="store_true", help="spilled relight of a synthetic 2160x4096 AVIF capture")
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
    from datagen.olat.relight import Relighter, SpilledStack, cpu_has_native_half, memory_bytes, relight_stream
    from datagen.olat.rig import LightRig, fibonacci_dome
    from datagen.olat.weights import light_weights, light_weights_batch
    from hdri.library import builtin_hdri_dir, load_map
    from hdri.sphere import rotation_y

    torch.set_num_threads(args.threads)
    h, w, n, k = args.height, args.width, args.lights, args.batch
    p = h * w
    rng = np.random.default_rng(np.random.SeedSequence([0, 4, 9]))
    print(f"OLAT bench: {w}x{h} px, {n} lights, batch {k}, {args.threads} threads, torch {torch.__version__}")

    rig = LightRig.from_positions(fibonacci_dome(n))
    if args.full_4k:  # alone in its process, so that the peak RSS is its own
        _full_4k(rig, n)
        return
    planes = rng.random((3, n, p), dtype=np.float32)
    stack = OlatStack(planes, np.ones(n, bool), h, w)
    env = load_map(builtin_hdri_dir() / "sunset.exr").astype(np.float64)

    # --- weights for the official workload (512x1024 map, exact nearest cells)
    rots = np.stack([rotation_y(2 * math.pi * i / args.rotations) for i in range(args.rotations)])
    light_weights(env, rig.directions_world, rots[1])  # builds the cached look-up table once per rig
    t = time.perf_counter()
    weights = light_weights_batch(env, rig.directions_world, rots)
    t_weights = time.perf_counter() - t
    # The per-rotation path (what every rotation cost before the column shifts), on 8 other yaws, same run.
    t = time.perf_counter()
    for i in range(8):
        light_weights(env, rig.directions_world, rotation_y(2 * math.pi * (i + 0.37) / 8))
    t_per_rotation = (time.perf_counter() - t) / 8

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

    half_kernels = ["native", "widen"] if cpu_has_native_half() else ["widen"]
    planes16 = planes.astype(np.float16)
    halves = {kern: Relighter(OlatStack(planes16, np.ones(n, bool), h, w), half_kernel=kern) for kern in half_kernels}
    outs16 = {kern: np.empty_like(out) for kern in half_kernels}
    frames = [np.ascontiguousarray(planes[:, i].T) for i in range(n)]  # as a decoder hands them over, (P, 3)
    spill_tmp = tempfile.TemporaryDirectory(prefix="bench_spill_")
    t = time.perf_counter()
    spilled = SpilledStack(iter(enumerate(frames)), n, p, spill_tmp.name)
    t_spill_build = time.perf_counter() - t
    timed = {"roofline": roofline, "float32": ours,
             **{f"float16 {kern}": (lambda r=r, o=outs16[kern]: r.relight(weights[:k], 1.0, out=o))
                for kern, r in halves.items()},
             "spill": lambda: spilled.relight(weights[:k])}
    for fn in timed.values():
        fn()  # warm-up
    # Interleaved rounds, best of each: on a shared machine the load changes between measurements, not within one.
    best = {name: math.inf for name in timed}
    for _ in range(args.repeats + 1):
        for name, fn in timed.items():
            t = time.perf_counter()
            fn()
            best[name] = min(best[name], time.perf_counter() - t)
    t_mm = best["roofline"]
    flops = 2.0 * 3 * k * n * p
    np.testing.assert_allclose(out[1], ref_out[1].numpy(), rtol=1e-5, atol=1e-5)
    print(f"roofline torch.mm: {t_mm * 1e3:8.1f} ms per {k} images = {k / t_mm:7.1f} img/s ({flops / t_mm / 1e9:.0f} GFLOP/s)")
    print(f"Relighter.relight: {best['float32'] * 1e3:8.1f} ms per {k} images = {k / best['float32']:7.1f} img/s "
          f"(ratio to roofline {best['float32'] / t_mm:.3f}x; goal <= 1.5x)")
    tol = 3e-3 * float(ref_out[1].max())
    for kern in half_kernels:
        np.testing.assert_allclose(outs16[kern][1], ref_out[1].numpy(), rtol=3e-3, atol=tol)
        print(f"float16 stack, {kern:6s} kernel: {best[f'float16 {kern}'] * 1e3:8.1f} ms = "
              f"{t_mm / best[f'float16 {kern}']:.3f}x the roofline's throughput (goal >= 0.5x)")
    np.testing.assert_allclose(spilled.relight(weights[:k])[1], ref_out[1].numpy(), rtol=3e-3, atol=tol)
    print(f"spill ({spilled.half_kernel} kernel, tiles from the page cache): {best['spill'] * 1e3:8.1f} ms = "
          f"{t_mm / best['spill']:.3f}x the roofline's throughput (goal >= 0.5x; the file written in "
          f"{t_spill_build:.1f} s from {n} frames)")
    spilled.close()
    spill_tmp.cleanup()
    halves = outs16 = planes16 = spilled = None
    t = time.perf_counter()
    streamed = relight_stream(iter(enumerate(frames)), n, p, weights[:k])
    t_stream = time.perf_counter() - t
    frames = None
    np.testing.assert_allclose(streamed[1], ref_out[1].numpy(), rtol=1e-4, atol=1e-4 * float(ref_out[1].max()))
    print(f"stream (groups of 32 frames):  {t_stream * 1e3:8.1f} ms = {t_mm / t_stream:.3f}x the roofline's throughput "
          f"(includes handing over {n} frames; one pass, not interleaved)")
    px4k = 2160 * 4096
    for ds in (1, 2, 4):
        pp = px4k // (ds * ds)
        cells = ", ".join(f"{m} {memory_bytes(n, pp, 16, m) / 2**30:.1f}" for m in ("float32", "float16", "spill", "stream"))
        print(f"memory at 2160x4096 / {ds} ({pp / 1e6:.2f} Mpx), {n} lights, 16 outputs (GiB): {cells}")

    # --- official workload: 256 rotations, decoded stack
    t = time.perf_counter()
    for s in range(0, args.rotations, k):
        batch = weights[s : s + k]
        relighter.relight(batch, 1.0, out=out if len(batch) == k else None)
    t_relight = time.perf_counter() - t
    print(f"weights per rotation: {t_weights / args.rotations * 1e3:.1f} ms as column shifts, {t_per_rotation * 1e3:.1f} ms "
          f"on the per-rotation path ({t_per_rotation * args.rotations / t_weights:.1f}x)")
    print(f"workload ({args.rotations} rotations): weights {t_weights:.2f} s ({t_weights / args.rotations * 1e3:.1f} ms "
          f"each), relight {t_relight:.2f} s -> {t_weights + t_relight:.2f} s once decoded (goal < 3 s)")
    planes = pl = stack = relighter = None  # free the 2 GB stack before decoding another

    if args.avif_accuracy:
        _avif_accuracy()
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


def _avif_accuracy() -> None:
    """An analytic Lambertian sphere (portrait frame, 331 lights) written in the released form at 8/10/12 bits,
    read back with default options; relit under 8 rotations of sunrise.exr vs the same weights on the linear truth."""
    from datagen.olat.reader import ReadOptions, default_frame_schedule, load_stack, open_capture
    from datagen.olat.release import ReleaseConfig, portrait, release_size, write_release
    from datagen.olat.relight import relight_images
    from datagen.olat.rig import LightRig, fibonacci_dome
    from datagen.olat.synth import analytic_sphere_olat
    from datagen.olat.weights import light_weights_batch
    from hdri.library import builtin_hdri_dir, load_map
    from hdri.sphere import rotation_y

    pos = fibonacci_dome(331)
    rig = LightRig.from_positions(pos)
    width = 64
    truth = portrait(analytic_sphere_olat(rig.directions_world, width).images, release_size(width)[1])
    env = load_map(builtin_hdri_dir() / "sunrise.exr").astype(np.float64)
    rots = np.stack([rotation_y(2 * math.pi * i / 8) for i in range(8)])
    w = light_weights_batch(env, rig.directions_world, rots)
    sched = default_frame_schedule(331, seed=1)

    def err(a, b):
        a, b = a.ravel().astype(np.float64), b.ravel().astype(np.float64)
        s = a @ b / (a @ a)
        return float(np.linalg.norm(s * a - b) / np.linalg.norm(b))

    def shadow_err(a, b):
        """Median per-pixel relative error where the truth is lit but below 10% of its maximum (shadow side)."""
        a, b = a.astype(np.float64).mean(-1), b.astype(np.float64).mean(-1)
        s = float((a * b).sum() / (a * a).sum())
        sel = (b > 1e-3 * b.max()) & (b < 0.1 * b.max())
        return float(np.median(np.abs(s * a[sel] - b[sel]) / b[sel]))

    print(f"AVIF release accuracy: analytic sphere {width}x{release_size(width)[1]}, 331 lights, sunrise.exr x 8 yaws; "
          "relative RMS after one global scale")
    with tempfile.TemporaryDirectory(prefix="bench_avif_") as tmp:
        for bits in (8, 10, 12):
            root = Path(tmp) / str(bits)
            summary = write_release(root, {"Cam06": truth}, "ID20001", pos, sched, ReleaseConfig(bit_depth=bits))
            gt = relight_images(load_stack_truth(truth, summary["linear_scale"]), w)
            cap = open_capture(root, "Cam06", "ID20001")
            ours = relight_images(load_stack(cap, progress=False), w)
            line = (f"  {bits:2d}-bit: default read (gamma 2.2) vs linear truth {err(ours, gt):.4f} "
                    f"(shadow side, median per pixel: {shadow_err(ours, gt):.4f})")
            if bits == 8:
                for label, opts in (("no curve (linear)", ReadOptions(transfer="linear")),
                                    ("sRGB curve", ReadOptions(transfer="srgb")),
                                    ("wrong offset (file = frame)", ReadOptions(frame_offset=0))):
                    st = load_stack(open_capture(root, "Cam06", "ID20001", read=opts), progress=False)
                    line += f"; {label} {err(relight_images(st, w), gt):.4f}"
            print(line)


def load_stack_truth(truth: np.ndarray, scale: float):
    from datagen.olat.reader import OlatStack

    return OlatStack.from_images(truth * np.float32(scale))


def _full_4k(rig, n: int, outputs: int = 32) -> None:
    """A 2160x4096 AVIF capture in the released form whose files are hard links to two encoded frames (a bright
    full-lit one and a dim OLAT one: 350 files, 331 distinct decodes, two encodes), relit with ``--storage spill``:
    the float16 stack written once to a tile-major file, then ``outputs`` images per pass read back tile by tile.
    Prints the peak RSS of all that, the relight time against the float32 product of the same shape (timed on a
    1/16 pixel slice after the peak was taken, times 16: the product's cost is linear in the pixels), and checks
    the result: every OLAT frame is the same dim image, so relit_k = (Σ_i w_k,i) · dim."""
    import os
    import resource

    import torch

    from datagen.olat.codec import encode_avif, encode_transfer, quantize
    from datagen.olat.reader import default_frame_schedule, open_capture, read_frame_image, write_light_files
    from datagen.olat.relight import SpilledStack, memory_bytes, spill_bytes

    h, w = 4096, 2160
    p = h * w
    rng = np.random.default_rng(1)
    yy, xx = np.mgrid[0:h, 0:w]
    base = 0.5 + 0.4 * np.stack([np.sin(xx / 97.0), np.cos(yy / 131.0), np.sin((xx + yy) / 173.0)], -1)
    with tempfile.TemporaryDirectory(prefix="bench_4k_") as tmp:
        root = Path(tmp)
        sched = default_frame_schedule(n, seed=0)
        write_light_files(root, rig.positions_mm, sched)
        folder = root / "Cam06" / "ID20001"
        folder.mkdir(parents=True)
        t = time.perf_counter()
        dim = encode_avif(quantize(encode_transfer(0.02 * base + rng.normal(0, 1e-3, base.shape), "gamma2.2"), 8))
        bright = encode_avif(quantize(encode_transfer(0.6 * base, "gamma2.2"), 8))
        (root / "dim.avif").write_bytes(dim)
        (root / "bright.avif").write_bytes(bright)
        t_enc = time.perf_counter() - t
        base = xx = yy = None
        for k, lid in enumerate(list(sched) + [0]):  # 350 files, extra full-lit frame at the end
            os.link(root / ("bright.avif" if lid == 0 else "dim.avif"), folder / f"ID20001.{k + 1:06d}.avif")
        cap = open_capture(root, "Cam06", "ID20001")
        weights = np.random.default_rng(2).random((outputs, n, 3)) / n
        rss0 = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss * 1024
        t = time.perf_counter()
        with SpilledStack(cap.iter_olat(), n, p, root / "spill", progress=True) as sp:
            t_build = time.perf_counter() - t
            times = []
            out = None
            for _ in range(2):
                out = None  # one output batch alive at a time, as in the CLI
                t = time.perf_counter()
                out = sp.relight(weights)
                times.append(time.perf_counter() - t)
            kernel = sp.half_kernel
        rss1 = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss * 1024
        dim_lin = read_frame_image(root / "dim.avif", cap.frame_reading).reshape(-1, 3)
    px = np.random.default_rng(3).integers(0, p, 4096)
    expect = weights.sum(axis=1)[:, :, None] * dim_lin[px].T[None]  # (K, 3, px)
    got = out[:, :, px].transpose(1, 0, 2)
    rel = float(np.abs(got - expect).max() / expect.max())
    out = None
    sl = p // 16
    planes = torch.rand((3, n, sl))
    wt = torch.from_numpy(np.ascontiguousarray(weights.transpose(2, 0, 1), dtype=np.float32))
    ref = torch.empty((3, outputs, sl))
    t_mm = math.inf
    for _ in range(3):
        t = time.perf_counter()
        for c in range(3):
            torch.mm(wt[c], planes[c], out=ref[c])
        t_mm = min(t_mm, time.perf_counter() - t)
    t_mm *= p / sl
    t_best = min(times)
    print(f"full 4K: {w}x{h}, {n} lights, {outputs} outputs per pass, --storage spill ({kernel} kernel): spill file "
          f"{spill_bytes(n, p) / 2**30:.1f} GiB written in {t_build:.0f} s ({t_build / n * 1e3:.0f} ms/frame incl. AVIF "
          f"decode; 2 frames encoded in {t_enc:.0f} s); relight {times[0]:.1f} s then {times[1]:.1f} s; float32 product "
          f"of that shape {t_mm:.1f} s (1/16 slice x 16) -> {t_mm / t_best:.3f}x the roofline's throughput (goal >= 0.5x); "
          f"peak RSS {rss1 / 2**30:.2f} GiB (before: {rss0 / 2**30:.2f}; goal <= 8 GB); formula "
          f"{memory_bytes(n, p, outputs, 'spill') / 2**30:.2f} GiB; max error vs (sum w) * dim {rel:.2e} of the max; "
          f"offset detected {cap.frame_offset}")


if __name__ == "__main__":
    main()
