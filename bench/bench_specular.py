"""The specular stage (``specular.fit_specular``, ``--specular estimate``) iterated on dumped inputs.

A 2200 x 3208 / 2 build takes 10–25 min on the 2-core machine; ``bench/bench_normal_detail.py dump`` runs its
stages once (release.open_capture … release.estimate_specular, at ``--texture-size``, i.e. the analysis fusion
every release size uses) and pickles what the later stages read; ``run`` fits the specular map again on that
(``release.estimate_specular`` on the pickled fusion and light fit, then ``release.settle_albedo_light`` as a
build does: the albedo's light and the k_s scale follow each configuration) for each configuration given
(``SpecularConfig`` fields as JSON, and ``"light_jobs": {...}`` with ``LightJobs`` fields, e.g.
``'{"resolve_diffuse": true, "light_jobs": {"albedo": "lambertian"}}'``: ``auto`` refuses ``resolve_diffuse``) and scores it against the fixture's truth like ``truth.map_errors`` on the
analysis texels (covered skin in the truth's and the release's masks): k_s median relative error after the
diffuse albedo's luminance scale and raw, the roughness, the correlation with the true k_s; and on the truth's
covered skin outside the release's skin mask (the forehead, temples, jaw line and sides the relit face holds,
``truth.outer_specular_errors``) the same two errors and the median ratio estimate / truth.

    python -m nersemble_scan.cli synth --out FIX --subjects 1 --height 1604 --texture-size 1024 --spp 16 \\
        --lightings sunrise
    python bench/bench_normal_detail.py dump FIX DUMP.pkl --texture-size 1024
    python bench/bench_specular.py DUMP.pkl FIX '{}' '{"by_region": false, "roughness_vertex": false}'

The dump is a developer's cache of in-memory objects (a pickle, for iterations on one machine): load only a dump
you made yourself, never one from elsewhere; the toolkit itself never unpickles anything.
Figures: docs/nersemble_scan.md, "Specular estimation", "At larger sizes".
"""

from __future__ import annotations

import argparse
import json
import pickle
import time
from dataclasses import replace
from pathlib import Path

import numpy as np


def run(dump_path: Path, fixture: Path, configs: list[dict]) -> None:
    from hdri.sphere import luminance
    from manifests.imageio import read_exr, read_png
    from nersemble_scan import release as R
    from nersemble_scan.maps import resample_signed as resample
    from nersemble_scan.raycast import Raycaster
    from renderers.scan import load_scan

    with dump_path.open("rb") as f:
        st = pickle.load(f)
    mesh = st["mesh"]
    geo = R.SubjectGeometry(st["path"], mesh, st["src_pos"], Raycaster(mesh.vertices_m, mesh.faces))
    fv = R.FusedViews(st["views"], st["fused"], "none", st["skin_uv"], st["skin_m"])
    lf_fit, s = st.get("lf_fit", st["lf"]), st["fused"].surface  # an older dump's "lf" was not settled
    def build_config(kw: dict) -> R.BuildConfig:  # "light_jobs": {LightJobs fields}; the rest SpecularConfig fields
        kw = dict(kw)
        jobs = R.LightJobs(**kw.pop("light_jobs")) if "light_jobs" in kw else R.LightJobs()
        return R.BuildConfig(texture_size_px=st["texture_size_px"], light_jobs=jobs,
                             specular_config=replace(R.SpecularConfig(), **kw))

    cfgs = [build_config(kw) for kw in configs]  # every configuration checked (BuildConfig's refusals) first
    gt_dir = fixture / "ground_truth" / f"{st['pid']:03d}"
    truth = load_scan(gt_dir / "scan")
    n = s.size_px
    ks_t = (resample(truth.specular_albedo, n).mean(axis=2) * truth.material.specular_f0)[s.rows, s.cols]
    gt_albedo = resample(read_exr(gt_dir / "diffuse_albedo.exr"), n)[s.rows, s.cols]
    true_skin = st["fused"].covered[s.rows, s.cols] & (resample(read_png(gt_dir / "skin_mask.png"), n)[s.rows, s.cols] > 0.5)
    mask = true_skin & (st["skin_m"] > 0.5)
    outer = true_skin & (st["skin_m"] <= 0.5)  # the truth's covered skin outside the release's skin mask
    for kw, cfg in zip(configs, cfgs, strict=True):
        t = time.perf_counter()
        spec = R.estimate_specular(fv, geo, st["frame"], lf_fit, cfg)
        wall = time.perf_counter() - t  # the specular fit alone (settling may run a whole env fit)
        lf, spec = R.settle_albedo_light(fv, geo, st["frame"], lf_fit, spec, cfg)  # as convert_subject
        k_scale = float(np.median(luminance(gt_albedo[mask]) / np.maximum(luminance(lf.albedo_m[mask]), 1e-4)))
        k = spec.fit.k_s.astype(np.float64)
        rel = np.abs(k_scale * k - ks_t)[mask] / ks_t[mask]
        raw = np.abs(k - ks_t)[mask] / ks_t[mask]
        out_rel = np.abs(k_scale * k - ks_t)[outer] / ks_t[outer]
        out_raw = np.abs(k - ks_t)[outer] / ks_t[outer]
        outside = (f"outside the skin mask ({int(outer.sum())} texels) {np.median(out_rel):.3f} / "
                   f"{np.median(out_raw):.3f} raw, ratio {np.median(k[outer] / ks_t[outer]):.3f}" if outer.any()
                   else "no texels outside the skin mask")
        print(f"{json.dumps(kw)}: k_s error {np.median(rel):.3f} after the albedo scale ({k_scale:.3f}), "
              f"{np.median(raw):.3f} raw; roughness {spec.fit.roughness:.3f} (truth "
              f"{truth.material.specular_roughness:.2f}); albedo light "
              f"{lf.light.get('albedo_light', {}).get('chosen', cfg.light_jobs.albedo)}; correlation {np.corrcoef(k[mask], ks_t[mask])[0, 1]:.2f}; "
              f"{outside}; {wall:.0f} s", flush=True)  # fmt: skip


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("dump", type=Path, help="made by bench/bench_normal_detail.py dump")
    ap.add_argument("fixture", type=Path)
    ap.add_argument("configs", nargs="*", default=["{}"], help="SpecularConfig fields as JSON, one fit each")
    args = ap.parse_args()
    run(args.dump, args.fixture, [json.loads(c) for c in args.configs])


if __name__ == "__main__":
    main()
