"""The normal-detail stage (``--normals estimate``, nersemble_scan/normal_detail.py) iterated on dumped inputs.

A 2200 x 3208 / 2 build takes 10–12 min on the 2-core machine; the normal stage is a few minutes of it. ``dump``
runs a build's stages up to the specular fit once (release.open_capture … release.estimate_specular) and pickles
what the normal stage reads (the fused views' samples, the light fit, the specular fit with the light its lobe was
computed with, the mesh, the cameras); ``inputs`` computes the stage's rows from that (the ray tests: the diffuse
irradiance gradient, the views' lobe and its gradient in the normal) and saves them; ``run`` solves on the saved
rows for each configuration given and scores the map against the fixture's truth like ``truth.map_errors``
(median angular error on covered skin after low-passing both maps by σ texels, against the flat map's; "wrinkles":
the skin texels where the truth, low-passed at σ 3, tilts more than 1°).

    python -m nersemble_scan.cli synth --out FIX --subjects 1 --height 1604 --texture-size 1024 --spp 16 \\
        --lightings sunrise
    python bench/bench_normal_detail.py dump FIX DUMP.pkl --texture-size 1024
    python bench/bench_normal_detail.py inputs DUMP.pkl ROWS.npz
    python bench/bench_normal_detail.py run DUMP.pkl ROWS.npz FIX '{}' '{"specular_weight": 0}'

The dump is this script's own cache of in-memory objects (a pickle, for a developer's iterations on one machine):
load only a dump you made yourself, never one from elsewhere; the toolkit itself never unpickles anything.

Each ``run`` line prints the configuration, the skin / wrinkle errors per band (estimate and flat), and the time
and peak RSS of the solve. Figures: docs/nersemble_scan.md, "Normal detail".
"""

from __future__ import annotations

import argparse
import json
import pickle
import resource
import time
from dataclasses import replace
from pathlib import Path

import numpy as np


def _peak_mb() -> float:
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0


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
    lf_fit = R.fit_light(fv, geo, frame, cfg)
    spec = R.estimate_specular(fv, geo, frame, lf_fit, cfg)
    lf, spec = R.settle_albedo_light(fv, geo, frame, lf_fit, spec, cfg)  # as convert_subject: the albedo's light
    views = [View(v.serial, np.zeros((1, 1, 3), np.float32), v.K, v.world_to_camera) for v in fv.views]
    state = {
        "pid": sel.pid,
        "mesh": geo.mesh,
        "path": geo.path,
        "src_pos": geo.src_pos,
        "frame": frame,
        "fused": fv.fused,
        "skin_uv": fv.skin_uv,
        "skin_m": fv.skin_m,
        "views": views,
        "lf": lf,  # settled (LightJobs "auto"): the light and albedo the release's later stages read
        "lf_fit": lf_fit,  # before the auto rule (bench_specular.py settles it again for each configuration)
        "spec": spec,
        "texture_size_px": texture_size,
    }
    tmp = out.with_name(out.name + ".tmp")
    with tmp.open("wb") as f:
        pickle.dump(state, f, protocol=pickle.HIGHEST_PROTOCOL)
    tmp.replace(out)
    print(
        f"dumped {out} ({out.stat().st_size / 1e6:.0f} MB) after {time.perf_counter() - t:.0f} s; "
        f"peak {_peak_mb():.0f} MB"
    )


def _load(path: Path):
    from nersemble_scan import release as R
    from nersemble_scan.raycast import Raycaster

    with path.open("rb") as f:
        st = pickle.load(f)
    mesh = st["mesh"]
    geo = R.SubjectGeometry(st["path"], mesh, st["src_pos"], Raycaster(mesh.vertices_m, mesh.faces))
    fv = R.FusedViews(st["views"], st["fused"], "none", st["skin_uv"], st["skin_m"])
    return st, geo, fv


def inputs(dump_path: Path, out: Path, config: dict) -> None:
    from nersemble_scan import release as R
    from nersemble_scan.normal_detail import NormalDetailConfig

    st, geo, fv = _load(dump_path)
    cfg = R.BuildConfig(
        texture_size_px=st["texture_size_px"], normals="estimate", normal_config=replace(NormalDetailConfig(), **config)
    )
    lf = st["lf"]
    t = time.perf_counter()
    rows = R.normal_inputs(fv, geo, st["frame"], lf.efit, lf.env_cfg, st["spec"], cfg)
    wall = time.perf_counter() - t
    tmp = out.with_name(out.name + ".tmp.npz")
    np.savez(tmp, **rows.to_arrays())
    tmp.replace(out)
    print(f"rows {out}: {wall:.0f} s, peak {_peak_mb():.0f} MB")


def run(dump_path: Path, rows_path: Path, fixture: Path, configs: list[dict]) -> None:
    from nersemble_scan.normal_detail import NormalDetailConfig, NormalInputs
    from nersemble_scan.truth import lowpass_normals, normal_angle_deg, resample
    from renderers.scan import load_scan

    with dump_path.open("rb") as f:
        st = pickle.load(f)
    fused, skin_uv = st["fused"], st["skin_uv"]
    rows = NormalInputs.from_arrays(dict(np.load(rows_path)))
    n = rows.domain.shape[0]
    gt = Path(fixture) / "ground_truth" / f"{int(st['pid']):03d}"
    from manifests.imageio import read_png

    truth = resample(load_scan(gt / "scan").normal_map, n)
    mask = (resample(read_png(gt / "skin_mask.png"), n) > 0.5) & fused.covered & (skin_uv > 0.5)
    flat = np.zeros_like(truth)
    flat[..., 2] = 1.0
    bands = (0.0, 1.0, 2.0, 3.0)
    tl = {b: lowpass_normals(truth, b) if b > 0 else truth for b in bands}
    wr = mask & (normal_angle_deg(tl[3.0], flat) > 1.0)

    def line(nm):
        out = []
        for b in bands:
            e = lowpass_normals(nm, b) if b > 0 else nm
            a = normal_angle_deg(tl[b], e)
            out.append(f"σ{b:g} {np.median(a[mask]):.3f}/{np.median(a[wr]):.3f}")
        return " ".join(out)

    print(f"skin texels {int(mask.sum())}, wrinkles {int(wr.sum())}, domain {int(rows.domain.sum())}")
    print(f"flat: {line(flat)}  (skin / wrinkles median °)")
    for kw in configs:
        cfg = replace(NormalDetailConfig(), **kw)
        t = time.perf_counter()
        est = rows.estimate(cfg)
        wall = time.perf_counter() - t
        a1 = np.median(normal_angle_deg(tl[1.0], lowpass_normals(est.normal_map, 1.0))[mask])
        gain = 1.0 - a1 / np.median(normal_angle_deg(tl[1.0], flat)[mask])
        print(
            f"{json.dumps(kw)}: {line(est.normal_map)}  σ1 skin {-100 * gain:+.1f} % vs flat; {wall:.0f} s, "
            f"peak {_peak_mb():.0f} MB",
            flush=True,
        )


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    sub = ap.add_subparsers(dest="cmd", required=True)
    d = sub.add_parser("dump")
    d.add_argument("fixture", type=Path)
    d.add_argument("out", type=Path)
    d.add_argument("--texture-size", type=int, default=1024)
    i = sub.add_parser("inputs")
    i.add_argument("dump", type=Path)
    i.add_argument("out", type=Path)
    i.add_argument("--config", default="{}", help="NormalDetailConfig fields (JSON) that change the rows")
    r = sub.add_parser("run")
    r.add_argument("dump", type=Path)
    r.add_argument("rows", type=Path)
    r.add_argument("fixture", type=Path)
    r.add_argument("configs", nargs="*", default=["{}"], help="NormalDetailConfig fields (JSON), one solve each")
    a = ap.parse_args()
    import logging

    logging.basicConfig(level=logging.INFO, format="%(asctime)s %(name)s %(message)s")
    if a.cmd == "dump":
        dump(a.fixture, a.out, a.texture_size)
    elif a.cmd == "inputs":
        inputs(a.dump, a.out, json.loads(a.config))
    else:
        run(a.dump, a.rows, a.fixture, [json.loads(c) for c in a.configs])


if __name__ == "__main__":
    main()
