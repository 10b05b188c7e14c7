"""One subject's build at a large texture size (issue 20, item 5): wall time and peak RSS after every stage of
``release.convert_subject``, and the analysis-size albedo beside the release for the resolution comparison.

    python bench/bench_large_texture.py --nersemble FIX --out REL --texture-size 4096 [--analysis-size 1024]
        [--specular estimate|none] [--normals auto|estimate|flat] [--fine-low-band on|off]

The build is ``build_release`` as ``nersemble-scan build --texture-size N --analysis-size A --sequence S`` runs it
(landmarks from the geometry); each stage is wrapped to log its wall time and the process's peak RSS so far
(``VmHWM``). With a texture above the analysis size, the analysis fusion's albedo — exactly the diffuse map a
``--texture-size A`` build of the same capture writes (same fusion, light fit and dilation) — is written to
``REL/analysis_albedo_<A>.exr`` (outside the scan folders: ``verify`` is unaffected), so
``bench/bench_texture_resolution.py --scan REL/nersemble_001 --extra REL/analysis_albedo_<A>.exr`` compares the
two without a second build.
"""

from __future__ import annotations

import argparse
import logging
import time
from pathlib import Path

import numpy as np

from manifests.imageio import write_exr
from nersemble_scan import release
from nersemble_scan.fusion import dilate_fill

STAGES = ("open_capture", "load_geometry", "find_landmarks", "scan_frame", "fuse_views", "choose_normals", "fit_light",
          "estimate_specular", "fuse_fine", "assemble_maps", "write_subject")  # fmt: skip


def peak_rss_mb() -> float:
    with open("/proc/self/status") as fh:
        return next(int(line.split()[1]) for line in fh if line.startswith("VmHWM")) / 1024.0


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--nersemble", required=True)
    ap.add_argument("--geometry", help="default: NERSEMBLE/geometry")
    ap.add_argument("--out", required=True)
    ap.add_argument("--texture-size", type=int, default=4096)
    ap.add_argument("--analysis-size", type=int, default=1024)
    ap.add_argument("--sequence", default="EXP-1-head")
    ap.add_argument("--specular", default="estimate", choices=("estimate", "none"))
    ap.add_argument("--normals", default="auto", choices=("auto", "estimate", "flat"),
                    help="BuildConfig.normals (default auto, the build's)")
    ap.add_argument(
        "--fine-low-band",
        default="on",
        choices=("on", "off"),
        help="the texture's low band from the analysis albedo (BuildConfig.fine_low_band; off: its own)",
    )
    args = ap.parse_args()
    logging.basicConfig(level=logging.INFO, format="%(asctime)s %(message)s")
    log = logging.getLogger("bench_large_texture")
    out = Path(args.out)
    times: dict[str, float] = {}

    def wrap(name):
        fn = getattr(release, name)

        def timed(*a, **k):
            t = time.perf_counter()
            res = fn(*a, **k)
            times[name] = time.perf_counter() - t
            log.info("stage %-17s %8.1f s, peak RSS so far %7.0f MB", name, times[name], peak_rss_mb())
            if name == "fit_light" and args.texture_size > args.analysis_size:
                fv = a[0]
                s = fv.fused.surface
                alb = dilate_fill(s.to_image(np.maximum(res.albedo_m, 0.0).astype(np.float32)), fv.fused.covered)
                write_exr(out / f"analysis_albedo_{s.size_px}.exr", alb.astype(np.float32))
            return res

        setattr(release, name, timed)

    out.mkdir(parents=True, exist_ok=True)
    for name in STAGES:
        wrap(name)
    cfg = release.BuildConfig(texture_size_px=args.texture_size, analysis_size_px=args.analysis_size,
                              specular=args.specular, normals=args.normals,
                              fine_low_band=args.fine_low_band == "on")  # fmt: skip
    from nersemble_scan.select import SelectionConfig

    t0 = time.perf_counter()
    res = release.build_release(args.nersemble, args.geometry or Path(args.nersemble) / "geometry", out, cfg,
                                SelectionConfig(sequence=args.sequence, include=(1,)), progress=False)  # fmt: skip
    total = time.perf_counter() - t0
    print(f"texture {args.texture_size}², analysis {min(args.texture_size, args.analysis_size)}²: "
          f"{total:.1f} s, peak RSS {peak_rss_mb():.0f} MB; produced {res.produced}, failed {len(res.failed)}")  # fmt: skip
    print("stages: " + ", ".join(f"{k} {v:.1f} s" for k, v in times.items()))


if __name__ == "__main__":
    main()
