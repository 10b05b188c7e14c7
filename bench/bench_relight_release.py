"""Score one built NeRSemble-Scan release against the synthetic fixture it was built from (issue 20's figures).

The scores are ``truth.score_scan``: the albedo on skin, the k_s error raw and after the albedo's scale, the
roughness, and the normal error per low-pass band. The relighting is ``truth.relight_score``: courtyard, sunset and
studio from the three held-out views, with mean and minimum over the nine images. The same release is then relit
with the default specular map, roughness, F0 and a flat normal map (``maps.default_specular``,
``maps.geometry_normal_map``, ``MaterialParams()``; what ``--specular none --normals flat`` writes beside the same
albedo). The gain is the difference between the two, and it is what the estimated maps buy.

    nersemble-scan synth --out FIX --subjects 1 --height 1604 --texture-size 1024 --spp 16 --lightings sunrise
    nersemble-scan -q build --nersemble FIX --geometry FIX/geometry --out REL --texture-size 1024 --detector none
    python bench/bench_relight_release.py REL/nersemble_001 FIX --bands 0 1 2 3

On a 4096² release, σ 4 texels is the σ 1 of 1024² (``--bands 0 1 2 3 4 8``). Figures: docs/nersemble_scan.md,
"Issue 20's figures on main".
"""

from __future__ import annotations

import argparse
import json
import time
from dataclasses import replace
from pathlib import Path


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("scan", type=Path, help="a built scan folder, REL/nersemble_<pid>")
    ap.add_argument("fixture", type=Path, help="the synthetic fixture it was built from (holds ground_truth/)")
    ap.add_argument("--pid", type=int, default=1, help="participant id in the fixture (default 1)")
    ap.add_argument("--bands", type=float, nargs="*", default=[0.0, 1.0, 2.0, 3.0],
                    help="normal-error low-pass sigmas in texels of the release's grid (default 0 1 2 3)")
    ap.add_argument("--height", type=int, default=400, help="held-out render height in pixels (default 400)")
    ap.add_argument("--spp", type=int, default=16, help="samples per pixel of the held-out renders (default 16)")
    args = ap.parse_args()

    from nersemble_scan.maps import default_specular, geometry_normal_map
    from nersemble_scan.truth import RelightConfig, relight_score, score_scan
    from renderers.scan import MaterialParams, load_scan

    t = time.perf_counter()
    sc = score_scan(args.scan, args.fixture, args.pid, tuple(args.bands))
    print(json.dumps(sc, indent=1, default=float))
    print(f"# maps scored in {time.perf_counter() - t:.0f} s", flush=True)
    cfg = RelightConfig(height_px=args.height, spp=args.spp)
    est = load_scan(args.scan)
    n = est.diffuse_albedo.shape[0]
    dflt = replace(est, specular_albedo=default_specular(n), normal_map=geometry_normal_map(n),
                   material=MaterialParams())
    out = {}
    for name, scan in (("release", est), ("default maps", dflt)):
        t = time.perf_counter()
        r = relight_score(args.scan, args.fixture, args.pid, cfg, scan=scan)
        out[name] = r
        per = " ".join(f"{k} {v:.2f}" for k, v in r["image_psnr_db"].items())
        print(f"relit {name:12} mean {r['image_psnr_mean_db']:.2f} min {r['image_psnr_min_db']:.2f} dB "
              f"({time.perf_counter() - t:.0f} s): {per}", flush=True)
    a, b = out["release"], out["default maps"]
    print(f"gain mean {a['image_psnr_mean_db'] - b['image_psnr_mean_db']:+.2f} dB "
          f"(min {a['image_psnr_min_db'] - b['image_psnr_min_db']:+.2f})")


if __name__ == "__main__":
    main()
