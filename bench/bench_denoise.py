"""Denoising as a throughput lever (issue 21, item 4): equal-quality spp and CPU-seconds, both backends.

For each backend, the procedural head (``renderers.synth_scan.synth_head(0)``) under a builtin HDRI, framed like
``bench/bench_render.py``, all passes of a scan pair (shadow pass on, its key light given as the HDRI library's
``key_light_dir`` column gives it to ``datagen pairs scans``: not recomputed per render, which cost 0.6 CPU-s a
render on a 512 x 1024 map before and is no part of a pair's cost), 3 bounces:

1. a reference at ``--ref-spp`` (default 4096; another seed than every other render); with ``--ref-chunks N`` the
   mean of N independent renders of ref-spp/N spp (seeds 1000, 1001, ...; the same variance as one render of
   ref-spp, give or take stratification), which adds (a) the crossing against the first 1, 2, 4, ... chunks
   alone, i.e. against references of ref-spp/N, 2 ref-spp/N, ... spp (does the answer depend on the
   reference?), and (b) PSNRs with the reference's own noise taken out: its variance is estimated from the
   chunks' spread (per pixel, the sample variance over the chunks divided by their count) and subtracted from
   every MSE (the renders measured have other seeds, so their noise is independent of it);
2. the raw (``render.denoise = "none"``) beauty at ``--raw-spp`` (default 256): its PSNR against the reference on
   the skin region (skin mask > 0.5, eroded by 3 px so that silhouette pixels do not count; peak = the
   reference's maximum there);
3. per denoiser of ``--methods`` (default ``oidn,oidn-demodulated``, compared in the same run), a sweep of
   denoised renders at 4, 8, 16, ... spp (Mitsuba: 4, 8, 9, 16, 25, 36, 64, 144, 256, counts its stratified
   samplers keep): the smallest spp whose PSNR reaches the raw one (and the spp interpolated in log2 spp between the sweep's
   neighbours);
4. the high band (pores, the texture's finest detail): ``hp(x) = x − GaussianBlur_σ=2px(x)``; per render the
   high-pass PSNR (hp(render) against hp(reference)), the fraction of the reference's high band that the render
   reproduces, ``kept = <hp(render), hp(ref)> / <hp(ref), hp(ref)>`` (noise is uncorrelated with the reference
   and averages out of it; a blurred render has kept < 1; the raw render's kept is below 1 only by the
   reference's own residual noise), and the high-band power ratio ``|hp(render)|² / |hp(ref)|²``;
5. with ``--curve``: raw renders at the swept spp too, and for each the denoised spp of equal PSNR (the saving
   at lower quality targets than ``--raw-spp``);
6. CPU-seconds (user + system, this process and its children, ``os.times``) of one pair at ``--raw-spp`` raw and
   at the equal-quality spp denoised, each timed ``--repeat`` more times after the sweep (warm: kernels compiled,
   caches filled; the least kept), and their ratio. Goal: >= 4x fewer CPU-seconds at equal PSNR with the high band kept.
   "Per pair" is one whole ``renderers.outputs.render_passes`` call: the beauty render, the first-hit render of
   the targets (at ``renderers.passes.aux_spp``: 16 spp for every denoised render, so the denoised pair pays the
   same targets as the raw one), the denoiser (shading model, OIDN) and the exposure. It leaves out what
   ``datagen pairs scans`` adds per pair whatever the spp (docs/scale.md, "Scan pairs": landmark visibility,
   PNG encoding, hashes, the record) and the once-per-scan texture build and map load; those lower the ratio
   of whole pairs (docs/rendering.md, "Denoising").

The measured renders (raw, sweep, reference chunks; not the timings) are rendered before the reference, and with
``--cache DIR`` kept there: a run stopped in a late reference chunk is rerun with fewer chunks (or more) and
renders only what is missing. The cache is keyed by the renderer and the scene, not by the code: use a new
folder after changing the renderers.

Prints figures and ratios only; no assertion. On this 2-core machine shared with other jobs, scale down:
  PYTHONPATH=. .venv/bin/python bench/bench_denoise.py --size 256 --backends mitsuba
  PYTHONPATH=. .venv/bin/python bench/bench_denoise.py --size 256 --ref-spp 2048 --backends blender
Full size: PYTHONPATH=. .venv/bin/python bench/bench_denoise.py   (512 px, 4096 spp reference: Mitsuba's alone
535 CPU-s, Cycles' about 2,100), e.g. in chunks, kept:
  ... bench/bench_denoise.py --size 512 --ref-chunks 4 --cache /tmp/denoise-cache --backends blender
      --methods oidn-demodulated --sweep 4,8,16,32
The sweep only needs to bracket the crossing (docs/rendering.md: 9-16 spp at 256², 4-9 at 512²), e.g.
  ... bench/bench_denoise.py --size 512 --backends mitsuba --methods oidn-demodulated --sweep 4,8,9,16,25,36,64
  ... bench/bench_denoise.py --size 512 --ref-spp 2048 --backends blender --methods oidn-demodulated
      --sweep 4,8,16,32,64
  ... bench/bench_denoise.py --size 256 --backends mitsuba --methods oidn-demodulated --hdri sunrise   (a sunny map)
"""

from __future__ import annotations

import argparse
import dataclasses
import hashlib
import logging
import math
import os
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
from bench_render import scene_for  # noqa: E402

from hdri.frequency import key_light  # noqa: E402
from hdri.library import builtin_hdri_dir, load_map  # noqa: E402
from renderers import denoise as dn  # noqa: E402
from renderers.outputs import render_passes  # noqa: E402
from renderers.synth_scan import synth_head  # noqa: E402

HIGH_PASS_SIGMA_PX = 2.0
# Mitsuba renders exactly spp samples with a stratified sampler only where ``ldsampler`` (4, 16, 64, 256) or
# ``multijitter`` (k*k, k*(k+1), k*(k+2): 1, 2, 3, 6, 8, 9, 12, ...) keeps the count
# (renderers.mitsuba_backend.sampler_dict); others (5, 32, 128) take its independent sampler, noisier than the
# stratified counts below them, which would garble the sweep. 9, 25, 36 and 144 are squares (multijitter), 8 = 2 x 4
# (multijitter): every count of the Blender sweep that a stratified Mitsuba sampler keeps is in the Mitsuba one, so
# the two backends are compared at the same counts (8: Cycles' 512² crossing; Mitsuba's lies between 4 and 9).
DEFAULT_SWEEP = {"mitsuba": [4, 8, 9, 16, 25, 36, 64, 144, 256], "blender": [4, 8, 16, 32, 64, 128, 256]}
LABELS = {"oidn-demodulated": "demod"}  # the table's first column is 9 characters wide


def cpu_seconds() -> float:
    t = os.times()
    return t.user + t.system + t.children_user + t.children_system


def high_pass(image: np.ndarray) -> np.ndarray:
    from scipy.ndimage import gaussian_filter

    return image - gaussian_filter(image, (HIGH_PASS_SIGMA_PX, HIGH_PASS_SIGMA_PX, 0))


class Metrics:
    """PSNR and high-band figures of renders against one reference, on the eroded skin region."""

    def __init__(self, ref) -> None:
        from scipy.ndimage import binary_erosion

        self.region = binary_erosion(ref.mask > 0.5, iterations=3)
        self.ref = ref.image[self.region].astype(np.float64)
        self.ref_hp = high_pass(ref.image)[self.region].astype(np.float64)
        self.peak = float(self.ref.max())

    def __call__(self, image: np.ndarray) -> dict[str, float]:
        x = image[self.region].astype(np.float64)
        hp = high_pass(image)[self.region].astype(np.float64)
        ref_power = float(np.sum(self.ref_hp**2))
        return {
            "psnr": 10 * math.log10(self.peak**2 / float(np.mean((x - self.ref) ** 2))),
            "hp_psnr": 10 * math.log10(self.peak**2 / float(np.mean((hp - self.ref_hp) ** 2))),
            "kept": float(np.sum(hp * self.ref_hp)) / ref_power,
            "hp_power": float(np.sum(hp**2)) / ref_power,
        }

    def corrected_psnr(self, image: np.ndarray, ref_variance: float) -> float:
        """PSNR against the noise-free image the reference estimates: the reference's own noise variance (its
        chunks' spread) taken out of the MSE; the render's noise is independent of it (other seeds)."""
        x = image[self.region].astype(np.float64)
        mse = float(np.mean((x - self.ref) ** 2)) - ref_variance
        return 10 * math.log10(self.peak**2 / mse) if mse > 0 else float("inf")


def equal_quality_spp(sweep: list[tuple[int, float]], target: float) -> tuple[int | None, float | None]:
    """(smallest swept spp whose PSNR >= target, spp interpolated in log2 spp), None when never reached."""
    prev = None
    for spp, psnr in sweep:
        if psnr >= target:
            if prev is None:
                return spp, float(spp)
            (s0, p0) = prev
            f = (target - p0) / (psnr - p0) if psnr > p0 else 1.0
            return spp, float(2 ** (math.log2(s0) + f * (math.log2(spp) - math.log2(s0))))
        prev = (spp, psnr)
    return None, None


class RenderCache:
    """Renders kept on disk by (backend, scene): a rerun, or a run with more reference chunks, renders only what
    is missing. Keyed by a hash of the renderer and ``repr(scene)`` (size, spp, seed, denoiser, map, key light);
    not by the code: use a fresh ``--cache`` folder after changing the renderers."""

    def __init__(self, folder: Path | None) -> None:
        self.folder = folder
        if folder is not None:
            folder.mkdir(parents=True, exist_ok=True)

    def path(self, renderer: str, scene) -> Path | None:
        if self.folder is None:
            return None
        key = hashlib.sha256(f"{renderer}\n{scene!r}".encode()).hexdigest()[:20]
        return (
            self.folder / f"{renderer}-{scene.render.spp}spp-seed{scene.render.seed}-{scene.render.denoise}-{key}.npz"
        )

    def load(self, renderer: str, scene):
        path = self.path(renderer, scene)
        if path is None or not path.exists():
            return None
        with np.load(path) as z:
            return CachedRender(z["image"], z["mask"]), float(z["cpu_s"]), float(z["wall_s"])

    def store(self, renderer: str, scene, passes, cpu_s: float, wall_s: float) -> None:
        path = self.path(renderer, scene)
        if path is None:
            return
        tmp = path.with_name(f".{path.name}.{os.getpid()}.tmp.npz")
        np.savez(tmp, image=passes.image, mask=passes.mask, cpu_s=cpu_s, wall_s=wall_s)
        os.replace(tmp, path)


@dataclasses.dataclass(frozen=True)
class CachedRender:
    image: np.ndarray
    mask: np.ndarray


def reference_levels(chunks: int) -> list[int]:
    """How many of the reference's chunks each reference level averages: 1, 2, 4, ... up to all of them."""
    levels = [1]
    while levels[-1] * 2 <= chunks:
        levels.append(levels[-1] * 2)
    if levels[-1] != chunks:
        levels.append(chunks)
    return levels


def reference_noise_variance(chunk_images: list[np.ndarray], region: np.ndarray) -> float:
    """Variance of the chunks' mean on ``region`` (per pixel and channel, averaged), from their spread: the
    sample variance between independent chunks over their count. What a noisy reference adds to every MSE."""
    stack = np.stack([c[region].astype(np.float64) for c in chunk_images])
    return float(np.mean(np.var(stack, axis=0, ddof=1)) / len(chunk_images))


def bench_backend(renderer: str, args, scan, env, base, cache: RenderCache) -> None:
    def scene_at(spp: int, seed: int, denoise: str):
        return dataclasses.replace(base, render=dataclasses.replace(base.render, spp=spp, seed=seed, denoise=denoise))

    def render(spp: int, seed: int, denoise: str):
        c0, w0 = cpu_seconds(), time.perf_counter()
        passes = render_passes(scene_at(spp, seed, denoise), renderer, scan=scan, env=env)
        return passes, cpu_seconds() - c0, time.perf_counter() - w0

    def render_kept(spp: int, seed: int, denoise: str):
        """A render whose pixels are measured (not timed again): from the cache when there."""
        scene = scene_at(spp, seed, denoise)
        got = cache.load(renderer, scene)
        if got is not None:
            return got
        passes, c, w = render(spp, seed, denoise)
        cache.store(renderer, scene, passes, c, w)
        return passes, c, w

    chunks = args.ref_chunks
    if args.ref_spp % chunks:
        raise SystemExit(f"--ref-spp {args.ref_spp} is not a multiple of --ref-chunks {chunks}")
    chunk_spp = args.ref_spp // chunks
    if renderer == "mitsuba":
        from renderers import mitsuba_backend as mb

        if mb.sampler_dict(chunk_spp)["type"] == "independent":
            print(
                f"warning: no stratified Mitsuba sampler keeps the reference's {chunk_spp} spp per render: its "
                "reference then uses the independent sampler (noisier); prefer 1024 or 4096"
            )
    print(
        f"\n== {renderer}: {args.size} px, reference {args.ref_spp} spp ({chunks} x {chunk_spp} spp), raw "
        f"{args.raw_spp} spp, {args.hdri}",
        flush=True,
    )
    # the measured renders first, then the reference: a run stopped in a late reference chunk leaves them all in
    # the --cache, and a rerun with fewer chunks renders nothing again
    spps = args.sweep or DEFAULT_SWEEP[renderer]
    raw, c_raw, _ = render_kept(args.raw_spp, 1, "none")
    denoised = {(method, spp): render_kept(spp, 1, method) for method in args.methods for spp in spps}
    ref_chunks, c_ref, w_ref = [], 0.0, 0.0
    for i in range(chunks):  # seeds 1000, 1001, ...: none of them used by the renders measured
        passes, c, w = render_kept(chunk_spp, 1000 + i, "none")
        ref_chunks.append(passes)
        c_ref, w_ref = c_ref + c, w_ref + w
        print(f"reference chunk {i + 1}/{chunks} ({chunk_spp} spp, seed {1000 + i}): {c:.1f} CPU-s", flush=True)
    # the mask is the first-hit render's (16 spp whatever the beauty's spp): the same for every chunk of one seed
    ref = CachedRender(
        np.mean([r.image for r in ref_chunks], axis=0, dtype=np.float64).astype(np.float32), ref_chunks[0].mask
    )
    metric = Metrics(ref)
    print(f"reference: {c_ref:.1f} CPU-s ({w_ref:.1f} s wall); region {int(metric.region.sum())} px", flush=True)
    m_raw = metric(raw.image)
    row = "{:>9} {:>6} {:>8} {:>9} {:>6} {:>8} {:>8}"
    print(row.format("render", "spp", "PSNR", "hp PSNR", "kept", "hp pow", "CPU-s"))
    print(
        row.format(
            "raw",
            args.raw_spp,
            f"{m_raw['psnr']:.2f}",
            f"{m_raw['hp_psnr']:.2f}",
            f"{m_raw['kept']:.3f}",
            f"{m_raw['hp_power']:.3f}",
            f"{c_raw:.1f}",
        ),
        flush=True,
    )
    results, images = {}, {}
    for method in args.methods:
        sweep, figures = [], {}
        for spp in spps:
            den, c_den, _ = denoised[method, spp]
            images[method, spp] = den.image
            m = metric(den.image)
            figures[spp] = m
            sweep.append((spp, m["psnr"]))
            print(
                row.format(
                    LABELS.get(method, method),
                    spp,
                    f"{m['psnr']:.2f}",
                    f"{m['hp_psnr']:.2f}",
                    f"{m['kept']:.3f}",
                    f"{m['hp_power']:.3f}",
                    f"{c_den:.1f}",
                ),
                flush=True,
            )
        results[method] = (sweep, figures)
    if chunks > 1:  # does the answer depend on the reference? the same renders against 1, 2, 4, ... chunks
        print(
            f"{renderer}: the crossing against references of fewer samples (the first k chunks averaged), and "
            "PSNR with the reference's own noise taken out (MSE minus the variance of the reference's mean, "
            "estimated from its chunks' spread)"
        )
        for k in reference_levels(chunks):
            sub = [r.image for r in ref_chunks[:k]]
            m_k = Metrics(CachedRender(np.mean(sub, axis=0, dtype=np.float64).astype(np.float32), ref_chunks[0].mask))
            var = reference_noise_variance([r.image for r in ref_chunks[:k]], m_k.region) if k > 1 else float("nan")
            raw_k = m_k(raw.image)
            line = f"  reference {k * chunk_spp:>5} spp: raw {args.raw_spp} spp {raw_k['psnr']:.2f} dB" + (
                f" ({m_k.corrected_psnr(raw.image, var):.2f} noise-corrected)" if k > 1 else ""
            )
            for method in results:
                sweep_k = [(spp, m_k(images[method, spp])["psnr"]) for spp in spps]
                spp_k, interp_k = equal_quality_spp(sweep_k, raw_k["psnr"])
                kept = f", kept {m_k(images[method, spp_k])['kept']:.3f}" if spp_k is not None else ""
                line += f"; {method} equal at {spp_k} spp (interpolated {interp_k and round(interp_k, 1)}){kept}"
                if k > 1:
                    corr = [(spp, m_k.corrected_psnr(images[method, spp], var)) for spp in spps]
                    spp_c, interp_c = equal_quality_spp(corr, m_k.corrected_psnr(raw.image, var))
                    line += (
                        f" [noise-corrected: {spp_c} spp, interpolated {interp_c and round(interp_c, 1)}; "
                        + ", ".join(f"{spp}: {p:.2f}" for spp, p in corr)
                        + " dB]"
                    )
            print(line, flush=True)
    if args.curve:  # the same question at lower quality targets: raw renders at the swept spp too
        print(f"{renderer}: equal-quality curve (raw spp -> raw PSNR -> denoised spp reaching it, interpolated)")
        for spp in spps:
            raw_s, c_s, _ = render_kept(spp, 1, "none")
            target = metric(raw_s.image)["psnr"]
            for method, (sweep, _) in results.items():
                _, interp = equal_quality_spp(sweep, target)
                if interp is None:
                    reach = "not reached"
                elif sweep[0][1] >= target:  # already at the sweep's lowest spp: a bound only
                    reach = f"<= {sweep[0][0]} spp (>= {spp / sweep[0][0]:.1f}x fewer)"
                else:
                    reach = f"{interp:.1f} spp ({spp / interp:.1f}x fewer)"
                print(f"  raw {spp:>4} spp {target:6.2f} dB ({c_s:.1f} CPU-s) -> {method} {reach}", flush=True)
    equal = {}
    for method, (sweep, _) in results.items():
        spp_eq, spp_interp = equal_quality_spp(sweep, m_raw["psnr"])
        if spp_eq is None:
            print(
                f"{renderer} {method}: no swept spp reaches the raw {args.raw_spp}-spp PSNR {m_raw['psnr']:.2f} dB "
                "when denoised; ratio not defined (extend --sweep)"
            )
        else:
            equal[method] = (spp_eq, spp_interp)
    # warm timings of the renders compared (kernels compiled and caches filled by the sweep), alternated, the
    # least of --repeat each (other jobs on the machine only ever add time)
    timings: dict[str, list] = {"none": [], **{m: [] for m in equal}}
    for _ in range(args.repeat):
        timings["none"].append(render(args.raw_spp, 1, "none")[1:])
        for method, (spp_eq, _) in equal.items():
            timings[method].append(render(spp_eq, 1, method)[1:])
    c_raw_warm, w_raw_warm = min(timings["none"])
    print(
        f"{renderer}: raw {args.raw_spp} spp: {m_raw['psnr']:.2f} dB, CPU-s per pair (warm) {c_raw_warm:.2f} "
        f"({w_raw_warm:.2f} s wall)"
    )
    for method, (spp_eq, spp_interp) in equal.items():
        c_den_warm, w_den_warm = min(timings[method])
        m_eq = results[method][1][spp_eq]
        print(
            f"{renderer} {method}: reaches the raw {args.raw_spp}-spp PSNR ({m_raw['psnr']:.2f} dB) at {spp_eq} spp "
            f"({m_eq['psnr']:.2f} dB; interpolated {spp_interp:.0f} spp): {args.raw_spp / spp_eq:.1f}x fewer samples"
        )
        print(
            f"{renderer} {method}: high band at equal PSNR: kept {m_eq['kept']:.3f} (raw {m_raw['kept']:.3f}), "
            f"hp PSNR {m_eq['hp_psnr']:.2f} dB (raw {m_raw['hp_psnr']:.2f}), power {m_eq['hp_power']:.3f} "
            f"(raw {m_raw['hp_power']:.3f})"
        )
        print(
            f"{renderer} {method}: CPU-seconds per pair (warm): raw {args.raw_spp} spp {c_raw_warm:.2f}, denoised "
            f"{spp_eq} spp {c_den_warm:.2f} ({w_den_warm:.2f} s wall): ratio {c_raw_warm / c_den_warm:.2f}x "
            f"(goal >= 4x)",
            flush=True,
        )


def main(argv: list[str] | None = None) -> None:
    p = argparse.ArgumentParser(
        description=__doc__.split("\n\n")[0],
        epilog="example: PYTHONPATH=. .venv/bin/python bench/bench_denoise.py --size 256 "
        "--ref-spp 2048 --backends mitsuba",
    )
    p.add_argument("--size", type=int, default=512, help="image width = height, px (default 512)")
    p.add_argument("--ref-spp", type=int, default=4096, help="reference spp (default 4096)")
    p.add_argument(
        "--ref-chunks",
        type=int,
        default=1,
        help="render the reference as this many independent renders of ref-spp/N spp (seeds 1000, ...) "
        "and average them: also prints the crossing against the first 1, 2, 4, ... chunks and a "
        "PSNR with the reference's noise (the chunks' spread) taken out (default 1)",
    )
    p.add_argument(
        "--cache",
        type=Path,
        default=None,
        help="folder keeping the measured renders (reference chunks, raw, sweep) between runs; a rerun "
        "or a larger --ref-chunks renders only what is missing (timings are always re-run)",
    )
    p.add_argument("--raw-spp", type=int, default=256, help="spp of the raw renders to equal (default 256)")
    p.add_argument(
        "--sweep",
        type=lambda s: [int(x) for x in s.split(",")],
        default=None,
        help="denoised spp, comma separated, ascending (default: Cycles "
        + ",".join(map(str, DEFAULT_SWEEP["blender"]))
        + "; Mitsuba "
        + ",".join(map(str, DEFAULT_SWEEP["mitsuba"]))
        + ", counts its stratified samplers keep)",
    )
    p.add_argument("--backends", default="mitsuba,blender", help="comma separated (default mitsuba,blender)")
    p.add_argument(
        "--curve",
        action="store_true",
        help="also render raw at the swept spp: the denoised spp of equal PSNR at each quality level",
    )
    p.add_argument("--repeat", type=int, default=2, help="warm timings of the two compared renders (default 2)")
    p.add_argument(
        "--methods",
        type=lambda s: s.split(","),
        default=["oidn", "oidn-demodulated"],
        help="render.denoise values compared, comma separated (default oidn,oidn-demodulated)",
    )
    p.add_argument(
        "--demod-quality",
        choices=["High", "Balanced", "Fast"],
        default=None,
        help="OIDN filter quality of oidn-demodulated (default renderers.denoise.DEMODULATED_QUALITY)",
    )
    p.add_argument("--hdri", default="studio", help="builtin HDRI name (default studio: high frequency)")
    args = p.parse_args(argv)
    logging.basicConfig(level=logging.WARNING)
    if args.demod_quality:
        dn.DEMODULATED_QUALITY = args.demod_quality
    print(f"oidn-demodulated: OIDN quality {dn.DEMODULATED_QUALITY}")
    # spp no stratified Mitsuba sampler keeps (5, 32, 128) take its independent sampler (noisier): sampler_dict's
    # warning would repeat per render; the reference's is printed once (bench_backend), a --sweep's is the user's choice
    logging.getLogger("renderers.mitsuba_backend").setLevel(logging.ERROR)
    scan = synth_head(0)
    hdri = builtin_hdri_dir() / f"{args.hdri}.exr"
    env = load_map(hdri)
    base = scene_for(scan, args.size, 16, hdri)
    base = dataclasses.replace(
        base,
        render=dataclasses.replace(base.render, shadow_pass=True),  # a scan pair's passes
        environment=dataclasses.replace(base.environment, key_light_dir=tuple(key_light(env)[0].tolist())),
    )
    for renderer in args.backends.split(","):
        bench_backend(renderer, args, scan, env, base, RenderCache(args.cache))


if __name__ == "__main__":
    main()
