"""The specular stage (``specular.fit_specular``, ``--specular estimate``) iterated on dumped inputs.

A 2200 x 3208 / 2 build takes 10–25 min on the 2-core machine; ``dump`` runs its stages up to the light fit once
(release.open_capture … release.fit_light, at ``--texture-size``, i.e. the analysis fusion every release size uses)
and pickles what the specular stage reads; ``run`` fits the specular map on that for each configuration given
(``SpecularConfig`` fields as JSON) and scores it against the fixture's truth like ``truth.map_errors`` on the
analysis texels (covered skin in the truth's and the release's masks): k_s median relative error after the
diffuse albedo's luminance scale and raw, the roughness, the correlation with the true k_s.

    python -m nersemble_scan.cli synth --out FIX --subjects 1 --height 1604 --texture-size 1024 --spp 16 \\
        --lightings sunrise
    python bench/bench_specular.py dump FIX DUMP.pkl --texture-size 1024
    python bench/bench_specular.py run DUMP.pkl FIX '{}' '{"by_region": false, "roughness_vertex": false}'

The dump is this script's own cache of in-memory objects (a pickle, for a developer's iterations on one machine):
load only a dump you made yourself, never one from elsewhere; the toolkit itself never unpickles anything.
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


def dump(fixture: Path, out: Path, texture_size: int) -> None:
    from nersemble_scan import release as R
    from nersemble_scan.fusion import View
    from nersemble_scan.select import SelectionConfig, select_subjects

    cfg = R.BuildConfig(texture_size_px=texture_size, landmark_detector=None, specular="estimate", normals="flat")
    sel = next(r for r in select_subjects(fixture, SelectionConfig(), None) if r.selected)
    t = time.perf_counter()
    cap = R.open_capture(fixture, sel, cfg.min_views)
    geo = R.load_geometry(fixture / "geometry", sel.pid, cfg.clean)
    lms = R.find_landmarks(geo, cap, sel.pid, cfg.landmark_detector)
    frame = R.scan_frame(geo, lms, cap.cams)
    fv = R.fuse_views(cap, geo, lms, sel, cfg)
    lf = R.fit_light(fv, geo, frame, cfg)
    views = [View(v.serial, np.zeros((1, 1, 3), np.float32), v.K, v.world_to_camera) for v in fv.views]
    state = {"pid": sel.pid, "mesh": geo.mesh, "path": geo.path, "src_pos": geo.src_pos, "frame": frame,
             "fused": fv.fused, "skin_uv": fv.skin_uv, "skin_m": fv.skin_m, "views": views, "lf": lf,
             "texture_size_px": texture_size}  # fmt: skip
    tmp = out.with_name(out.name + ".tmp")
    with tmp.open("wb") as f:
        pickle.dump(state, f, protocol=pickle.HIGHEST_PROTOCOL)
    tmp.replace(out)
    print(f"dumped {out} ({out.stat().st_size / 1e6:.0f} MB) after {time.perf_counter() - t:.0f} s")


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
    lf, s = st["lf"], st["fused"].surface
    gt_dir = fixture / "ground_truth" / f"{st['pid']:03d}"
    truth = load_scan(gt_dir / "scan")
    n = s.size_px
    ks_t = (resample(truth.specular_albedo, n).mean(axis=2) * truth.material.specular_f0)[s.rows, s.cols]
    gt_albedo = resample(read_exr(gt_dir / "diffuse_albedo.exr"), n)[s.rows, s.cols]
    mask = (st["fused"].covered[s.rows, s.cols] & (st["skin_m"] > 0.5)
            & (resample(read_png(gt_dir / "skin_mask.png"), n)[s.rows, s.cols] > 0.5))  # fmt: skip
    k_scale = float(np.median(luminance(gt_albedo[mask]) / np.maximum(luminance(lf.albedo_m[mask]), 1e-4)))
    for kw in configs:
        cfg = R.BuildConfig(texture_size_px=st["texture_size_px"], specular_config=replace(R.SpecularConfig(), **kw))
        t = time.perf_counter()
        spec = R.estimate_specular(fv, geo, st["frame"], lf, cfg)
        wall = time.perf_counter() - t
        k = spec.fit.k_s.astype(np.float64)
        rel = np.abs(k_scale * k - ks_t)[mask] / ks_t[mask]
        raw = np.abs(k - ks_t)[mask] / ks_t[mask]
        print(f"{json.dumps(kw)}: k_s error {np.median(rel):.3f} after the albedo scale ({k_scale:.3f}), "
              f"{np.median(raw):.3f} raw; roughness {spec.fit.roughness:.3f} (truth "
              f"{truth.material.specular_roughness:.2f}); correlation {np.corrcoef(k[mask], ks_t[mask])[0, 1]:.2f}; "
              f"{wall:.0f} s", flush=True)  # fmt: skip


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    sub = ap.add_subparsers(dest="cmd", required=True)
    d = sub.add_parser("dump")
    d.add_argument("fixture", type=Path)
    d.add_argument("out", type=Path)
    d.add_argument("--texture-size", type=int, default=1024)
    r = sub.add_parser("run")
    r.add_argument("dump", type=Path)
    r.add_argument("fixture", type=Path)
    r.add_argument("configs", nargs="*", default=["{}"])
    args = ap.parse_args()
    if args.cmd == "dump":
        dump(args.fixture, args.out, args.texture_size)
    else:
        run(args.dump, args.fixture, [json.loads(c) for c in args.configs])


if __name__ == "__main__":
    main()
