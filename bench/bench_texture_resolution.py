"""Effective resolution of built diffuse albedo maps against the fixture's truth (issue 20, item 5): the radially
averaged power and cross spectra of estimate and truth over square patches of covered skin
(:func:`nersemble_scan.truth.resolution`), per frequency band the gain (the share of the true detail the estimate
holds, in phase) and the coherence, and the frequency where the gain falls below one half, in cycles per texel and
per mm on the skin. Maps smaller than the truth are upsampled bicubically to it first (what ``--map-size`` does).

    python bench/bench_texture_resolution.py --fixture FIX --scan REL4096/nersemble_001 --scan REL1024/nersemble_001

``--proxy 1024`` adds the first scan's map area-averaged to 1024² and upsampled back (a stand-in for a 1024² fusion
when none was built; labelled as such). The texel size on the skin is the median over the skin's triangles of
sqrt(surface area / UV area) / N; the views' own limit is printed beside it (pixel footprint on the head from the
rig's 0.36 m field over the image height at 1 m).
"""

from __future__ import annotations

import argparse
import json
import math
from pathlib import Path

import cv2
import numpy as np

from manifests.imageio import read_exr, read_png
from nersemble_scan.geometry import load_subject_mesh
from nersemble_scan.maps import resample_signed
from nersemble_scan.synth import VERTICAL_FIELD_M
from nersemble_scan.truth import resolution


def texel_mm(mesh_path: Path, skin: np.ndarray) -> float:
    """Median texel side on the skin in mm: per triangle sqrt(3D area / UV area) / N, over triangles whose UV centroid
    is in ``skin`` (N x N)."""
    mesh = load_subject_mesh(mesh_path, clean="never")
    v, f, uv = mesh.vertices_m, mesh.faces, mesh.uvs
    a3 = 0.5 * np.linalg.norm(np.cross(v[f[:, 1]] - v[f[:, 0]], v[f[:, 2]] - v[f[:, 0]]), axis=1)
    e1, e2 = uv[f[:, 1]] - uv[f[:, 0]], uv[f[:, 2]] - uv[f[:, 0]]
    auv = 0.5 * np.abs(e1[:, 0] * e2[:, 1] - e1[:, 1] * e2[:, 0])
    n = skin.shape[0]
    c = uv[f].mean(axis=1)
    rows = np.clip(((1.0 - c[:, 1]) * n).astype(int), 0, n - 1)
    cols = np.clip((c[:, 0] * n).astype(int), 0, n - 1)
    ok = skin[rows, cols] & (auv > 0)
    return float(np.median(np.sqrt(a3[ok] / auv[ok])) / n * 1000.0)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--fixture", required=True, help="nersemble-scan synth folder (ground_truth/<pid>/...)")
    ap.add_argument("--pid", type=int, default=1)
    ap.add_argument(
        "--scan", action="append", required=True, help="built scan folder (repeat); the first sets the mask"
    )
    ap.add_argument(
        "--extra", action="append", help="an albedo EXR to score too (repeat), e.g. analysis_albedo_1024.exr"
    )
    ap.add_argument("--proxy", type=int, default=0, help="also the first scan area-averaged to this size and back")
    ap.add_argument("--patch", type=int, default=128, help="patch side in texels of the truth's size")
    ap.add_argument("--bands", type=int, default=16)
    ap.add_argument("--image-height", type=int, default=3208, help="the fixture's image height (synth --height)")
    ap.add_argument("--json", help="write the figures here")
    args = ap.parse_args()

    gt_dir = Path(args.fixture) / "ground_truth" / f"{args.pid:03d}"
    truth = read_exr(gt_dir / "diffuse_albedo.exr")
    n = truth.shape[0]
    skin = read_png(gt_dir / "skin_mask.png") > 0.5
    first = Path(args.scan[0])
    cov = resample_signed(read_png(first / "coverage.png"), n) >= 2.0 / 16.0  # at least two inlier views
    mask = cv2.erode((skin & cov).astype(np.uint8), np.ones((9, 9), np.uint8)) > 0
    mm = texel_mm(Path(args.fixture) / "geometry" / f"{args.pid:03d}.obj", skin)
    record = json.loads((first / "nersemble_scan.json").read_text())
    image_h = args.image_height
    maps = {}
    for s in args.scan:
        est = read_exr(Path(s) / "diffuse_albedo.exr")
        rec = json.loads((Path(s) / "nersemble_scan.json").read_text())
        label = f"{Path(s).parent.name}: fused {rec['texture_size_px']}², map {est.shape[0]}²"
        if est.shape[0] != n:
            est = np.maximum(cv2.resize(est, (n, n), interpolation=cv2.INTER_CUBIC), 0.0)
            label += f" -> bicubic {n}²"
        maps[label] = est
    for e in args.extra or ():
        est = read_exr(e)
        label = f"{Path(e).name}: {est.shape[0]}²"
        if est.shape[0] != n:
            est = np.maximum(cv2.resize(est, (n, n), interpolation=cv2.INTER_CUBIC), 0.0)
            label += f" -> bicubic {n}²"
        maps[label] = est
    if args.proxy:
        small = cv2.resize(maps[next(iter(maps))], (args.proxy, args.proxy), interpolation=cv2.INTER_AREA)
        maps[f"proxy: first map area-averaged to {args.proxy}² -> bicubic {n}²"] = np.maximum(
            cv2.resize(small, (n, n), interpolation=cv2.INTER_CUBIC), 0.0
        )
    edges = np.linspace(0.0, 0.5, args.bands + 1)
    scores = {k: resolution(v, truth, mask, args.patch, edges) for k, v in maps.items()}
    print(
        f"truth {n}², texel on the skin {mm:.4f} mm (Nyquist {0.5 / mm:.2f} cycles/mm); release record texture "
        f"{record['texture_size_px']}², analysis {record.get('analysis_size_px', record['texture_size_px'])}²"
    )
    if image_h:
        px_mm = VERTICAL_FIELD_M / float(image_h) * 1000.0
        print(f"views: {image_h} px high, {px_mm:.4f} mm per pixel on the head (Nyquist {0.5 / px_mm:.2f} cycles/mm)")
    print(
        f"patches of {args.patch}² texels inside covered skin (eroded 4 texels): {next(iter(scores.values())).patches}"
    )
    names = list(scores)
    for i, k in enumerate(names):
        print(f"  [{i}] {k}")
    head = "band c/texel  c/mm    P_true     " + "  ".join(f"[{i}] gain  coh " for i in range(len(names)))
    print(head)
    first_s = scores[names[0]]
    for b in range(len(edges) - 1):
        row = f"{edges[b]:.3f}-{edges[b + 1]:.3f} {first_s.centres[b] / mm:6.2f} {first_s.p_true[b]:10.3e}  "
        row += "  ".join(f"{scores[k].gain[b]:9.3f} {scores[k].coherence[b]:4.2f}" for k in names)
        print(row)
    for i, k in enumerate(names):
        c = scores[k].cutoff
        print(f"[{i}] gain < 0.5 from {c:.3f} cycles/texel = {c / mm:.2f} cycles/mm" if math.isfinite(c)
              else f"[{i}] gain never below 0.5")  # fmt: skip
    if args.json:
        out = {"texel_mm": mm, "truth_px": n, "patches": first_s.patches, "bands_cycles_per_texel": edges.tolist(),
               "maps": {k: {"gain": v.gain.tolist(), "coherence": v.coherence.tolist(), "p_true": v.p_true.tolist(),
                            "p_est": v.p_est.tolist(), "cutoff_cycles_per_texel": v.cutoff,
                            "cutoff_cycles_per_mm": v.cutoff / mm} for k, v in scores.items()}}  # fmt: skip
        Path(args.json).write_text(json.dumps(out, indent=1))


if __name__ == "__main__":
    main()
