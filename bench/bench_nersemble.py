"""NeRSemble-Scan on its synthetic fixture: albedo and light accuracy per layout, lighting and light fit, and the time
and peak memory of one subject's conversion.

For each layout (v2: mp4 + Cheung CCM; v1: PNG frames + sRGB affine) a one-subject fixture is written with
`nersemble-scan synth` (16 views, one sequence per lighting), then each (lighting, light fit) is built in a child
process (`nersemble-scan build --sequence ... --light-fit ...`, landmarks from the geometry) and scored against the
ground truth with `nersemble_scan.truth.score_scan`: sRGB PSNR after the 6-parameter colour fit on covered skin
texels and on all covered texels, the spread of the estimated / true albedo luminance ratio on skin, the sun
direction error and the sun share of the frontal irradiance (fitted vs true), the fraction of covered texels at or
above 1, the quality flag; plus wall time and peak RSS of the build (the child's ru_maxrss). The k_s error is
scored inside the release's skin mask (``ks err/scaled``) and, on a ``#`` line, on the truth's covered skin outside
it (the forehead, temples, jaw line and sides that the relit face holds: ``truth.outer_specular_errors``).

    python bench/bench_nersemble.py                                     # 192 px, texture 256 (~7 min on 2 cores)
    python bench/bench_nersemble.py --fits env                          # the env rows only (~2 min)
    python bench/bench_nersemble.py --layouts v2 --lightings sunrise --fits env --height 1604 --texture-size 1024 \\
        --spp 16                                                        # 2200x3208 / 2 (~1100 x 1604 px)

Issue 20 (skin fixture, the default): ``--relight`` adds the relighting score (truth.relight_score) of each env
build and of the ``--specular none`` release with true maps swapped in:

    python bench/bench_nersemble.py --layouts v2 --lightings sunrise --fits env --specular none estimate --relight

``--light-reflection default off on`` builds each env row on the same fixture with the build's own light per job
(``default``: the specular stage on the reflection-modelled light, the albedo on it only for a dark head, the
auto rule of docs/nersemble_scan.md "A light per job"), every job on
the Lambertian light (``off``: ``build --no-light-reflection``, the ``spec`` column reads ``estimate+lamb``) and
every job on the reflection-modelled one (``on``: ``build --light-reflection``, ``estimate+refl``).

Normal detail (issue 20 item 3; ``--normals flat estimate``, the error also after low-passing both maps by
``--normal-bands`` texels; the default ``auto``, the build's, resolves per subject to one of them from the views'
footprint on the skin, the decision on the ``#   normals`` line):

    python bench/bench_nersemble.py --layouts v2 --lightings sunrise --fits env --specular estimate \\
        --normals flat estimate --height 1604 --texture-size 1024 --spp 16 --normal-bands 1 2 3

The figures these commands give are kept in one place, docs/nersemble_scan.md (not repeated here, where they went
stale): "Figures" (per layout, lighting and light fit at 192 px and at 2200 x 3208 / 2, the other seeds, time and
peak memory), "Relighting score" and "Specular estimation" (``--relight``, ``--specular``, ``--seed``) and
"Normal detail" (``--normals``; the stage alone on dumped inputs: bench/bench_normal_detail.py).
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path

CHILD = ("import resource, sys; from nersemble_scan.cli import main; rc = main(sys.argv[1:]); "
         "print('MAXRSS_KB', resource.getrusage(resource.RUSAGE_SELF).ru_maxrss); sys.exit(rc)")


def _build(root: Path, out: Path, sequence: str, fit: str, texture: int, specular: str = "none",
           normals: str = "auto", reflection: str = "default") -> tuple[float, float]:
    args = ["-q", "build", "--nersemble", str(root), "--geometry", str(root / "geometry"), "--out", str(out),
            "--sequence", sequence, "--light-fit", fit, "--texture-size", str(texture), "--detector", "none",
            "--specular", specular if fit == "env" else "none", "--normals", normals if fit == "env" else "flat"]
    if fit == "env" and reflection != "default":  # every job on one light; default: the build's light per job
        args.append("--light-reflection" if reflection == "on" else "--no-light-reflection")
    t = time.perf_counter()
    res = subprocess.run([sys.executable, "-c", CHILD, *args], capture_output=True, text=True,
                         env=dict(os.environ, PYTHONPATH=os.pathsep.join(sys.path)))
    wall = time.perf_counter() - t
    if res.returncode != 0:
        raise RuntimeError(f"build {sequence}/{fit} failed:\n{res.stderr[-2000:]}")
    rss = next(int(line.split()[1]) for line in res.stdout.splitlines() if line.startswith("MAXRSS_KB"))
    return wall, rss / 1024.0


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--layouts", nargs="+", default=["v2", "v1"], choices=("v2", "v1"))
    ap.add_argument("--lightings", nargs="+", default=["sunrise", "courtyard", "uniform"])
    ap.add_argument("--fits", nargs="+", default=["env", "sh"], choices=("env", "sh", "none"))
    ap.add_argument("--height", type=int, default=192, help="image height in px (3208 / 2 = 1604 for half res)")
    ap.add_argument("--texture-size", type=int, default=256)
    ap.add_argument("--spp", type=int, default=64, help="rendered exactly (low-discrepancy sampler at 4, 16, 64, 256)")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--material", default="skin", choices=("skin", "lambertian"),
                    help="fixture material (skin: specular map, GGX lobe, normal map; lambertian: diffuse only)")
    ap.add_argument("--specular", nargs="+", default=["estimate", "none"], choices=("estimate", "none"),
                    help="build modes for the env fit (the other fits always use none)")
    ap.add_argument("--normals", nargs="+", default=["auto"], choices=("auto", "estimate", "flat"),
                    help="normal-map modes for the env fit (issue 20 item 3; default auto, the build's: estimate or "
                    "flat per subject from the views' footprint; the other fits always use flat)")
    ap.add_argument("--normal-bands", nargs="+", type=float, default=[1.0, 2.0], metavar="SIGMA_PX",
                    help="normal error also after low-passing both maps by these Gaussian sigmas (release texels)")
    ap.add_argument("--light-reflection", nargs="+", default=["default"], choices=("default", "off", "on"),
                    help="the env fit's light per job: the build's default, every job Lambertian (off: build "
                    "--no-light-reflection) and/or every job with the views' reflection modelled (on); one fixture "
                    "serves all")
    ap.add_argument("--relight", action="store_true",
                    help="also the relighting score (truth.relight_score: courtyard, sunset, studio from 3 held-out "
                    "views) of each env build, and of the same release with true maps swapped in")
    ap.add_argument("--out", help="keep the fixtures and releases here (default: a temporary folder)")
    args = ap.parse_args()

    from nersemble_scan.synth import LIGHTING_SEQUENCES, SynthConfig, image_size, write_fixture
    from nersemble_scan.truth import RelightConfig, relight_score, score_scan, truth_in_scan_frame, with_maps
    from renderers.scan import load_scan

    base = Path(args.out) if args.out else Path(tempfile.mkdtemp(prefix="bench_nersemble_"))
    w, h = image_size(args.height)
    print(f"images {w}x{h}, texture {args.texture_size}^2, {args.spp} spp, 16 views; fixtures under {base}")
    header = (f"{'layout':6} {'lighting':10} {'fit':4} {'spec':8} {'skin dB':>8} {'cov dB':>7} {'spread':>7} "
              f"{'sun err':>8} {'sun share':>14} {'>=1':>6} {'ks err/scaled':>13} {'rough':>5} {'flag':>5} {'time s':>7} "
              f"{'peak MB':>8}")
    print(header)
    for layout in args.layouts:
        root = base / f"fixture_{layout}"
        t = time.perf_counter()
        write_fixture(root, SynthConfig(subjects=1, seed=args.seed, layout=layout, image_height_px=args.height,
                                        texture_size_px=max(256, args.texture_size), spp=args.spp,
                                        lightings=tuple(args.lightings), material=args.material))
        print(f"# {layout} fixture written in {time.perf_counter() - t:.1f} s")
        for seq, lighting in zip(LIGHTING_SEQUENCES, args.lightings, strict=False):
            for fit in args.fits:
                modes = [(sp, nm, rf) for sp in (args.specular if fit == "env" else ["none"])
                         for nm in (args.normals if fit == "env" else ["flat"])
                         for rf in (args.light_reflection if fit == "env" else ["default"])]
                for spec, nrm, refl in modes:
                    rel = base / (f"release_{layout}_{lighting}_{fit}_{spec}" + {"estimate": "_normals", "auto": "_nauto"}.get(nrm, "")
                                  + {"on": "_reflection", "off": "_lambertian"}.get(refl, ""))
                    wall, mb = _build(root, rel, seq, fit, args.texture_size, spec, nrm, refl)
                    d = rel / "nersemble_001"
                    sc = score_scan(d, root, 1, tuple(args.normal_bands))
                    q = json.loads((d / "nersemble_scan.json").read_text()).get("quality", {})
                    sun = f"{sc['sun_error_deg']:7.1f}°" if "sun_error_deg" in sc else f"{'-':>8}"
                    share = (f"{sc['sun_share_est']:.3f}/{sc['sun_share_true']:.3f}" if "sun_share_est" in sc
                             else "-")
                    spec_col = spec + {"on": "+refl", "off": "+lamb"}.get(refl, "")
                    print(f"{layout:6} {lighting:10} {fit:4} {spec_col:8} {sc['psnr_skin_db']:8.2f} "
                          f"{sc['psnr_covered_db']:7.2f} {sc['ratio_spread']:7.3f} {sun} {share:>14} "
                          f"{sc['clipped_frac']:6.3f} {sc['specular_rel_err']:.2f}/{sc['specular_rel_err_scaled']:.2f} "
                          f"{sc['roughness_est']:5.2f} "
                          f"{'yes' if q.get('flagged') else 'no':>5} {wall:7.1f} {mb:8.0f}", flush=True)
                    if q.get("flagged"):
                        print(f"#   flagged: {'; '.join(q['reasons'])}")
                    if "specular_rel_err_outer" in sc:  # the truth's covered skin outside the release's skin mask
                        print(f"#   k_s outside the skin mask ({sc['outer_texels']} texels): error "
                              f"{sc['specular_rel_err_outer']:.2f}/{sc['specular_rel_err_outer_scaled']:.2f} "
                              f"(raw/scaled), ratio estimate/truth {sc['specular_ratio_outer']:.2f}", flush=True)
                    bands = " ".join(f"σ {b:g} px {sc[f'normal_err_deg_lp{b:g}']:.3f}° (flat "
                                     f"{sc[f'normal_flat_err_deg_lp{b:g}']:.3f}°)" for b in args.normal_bands)
                    chosen = json.loads((d / "nersemble_scan.json").read_text()).get("normals", {})
                    print(f"#   normals {nrm}: median angular error on skin {sc['normal_err_deg']:.3f}°; "
                          f"low-passed {bands}; {chosen.get('reason', 'no decision recorded')}", flush=True)
                    if args.relight and fit == "env":
                        est, truth = load_scan(d), truth_in_scan_frame(d, root, 1)
                        cfg = RelightConfig(height_px=args.height)
                        for name, which in (("release", ()), ("+ true albedo", ("diffuse",)),
                                            ("+ true specular", ("specular",)),
                                            ("+ true albedo, specular", ("diffuse", "specular")),
                                            ("+ true maps", ("diffuse", "specular", "normal"))):
                            if spec == "none" or not which:
                                t = time.perf_counter()
                                r = relight_score(d, root, 1, cfg, scan=with_maps(est, truth, which))
                                per = " ".join(f"{k} {v:.2f}" for k, v in r["image_psnr_db"].items())
                                print(f"#   relight {name:26} mean {r['image_psnr_mean_db']:6.2f} min "
                                      f"{r['image_psnr_min_db']:6.2f} dB ({time.perf_counter() - t:.0f} s): {per}",
                                      flush=True)

if __name__ == "__main__":
    main()
