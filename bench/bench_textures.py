"""Large textures: load memory and render cost of a scan with 1K maps and with 8K maps (same mesh).

The synthetic head's 1024² maps are upsampled (bilinear; normals renormalised) to ``--big`` (default 8192) and
written as 16-bit PNG and as float EXR. Each scan is then measured in a fresh process:
- ``load``: seconds and peak RSS of ``renderers.scan.load_scan`` (the maps decoded to float32), against the
  float32 bytes of the maps it holds (the stated bound is the ratio printed, see below);
- ``render``: seconds of the first pair (material textures built, backend textures uploaded) and of the next
  pairs (``--renders``, the steady state of a worker), Mitsuba, ``--size`` px, ``--spp``, shadow pass on.
Prints figures and the 8K / 1K ratios measured in this run; asserts nothing. The issue's goal: the 8K scan
costs at most 10 % more per pair.

Run: .venv/bin/python bench/bench_textures.py [--big 8192] [--size 256] [--spp 16] [--renders 3] [--load-only]
"""

from __future__ import annotations

import argparse
import json
import subprocess
import sys
import tempfile
from pathlib import Path

import numpy as np

CHILD = r"""
import json, sys, time
from pathlib import Path
import numpy as np
folder, size, spp, renders = sys.argv[1], int(sys.argv[2]), int(sys.argv[3]), int(sys.argv[4])
def peak_mb():  # VmHWM: the peak of this process image (ru_maxrss would carry the parent's over exec)
    with open("/proc/self/status") as fh:
        return next(int(line.split()[1]) for line in fh if line.startswith("VmHWM")) / 1024.0
from renderers.scan import load_scan
base = peak_mb()
t0 = time.perf_counter()
scan = load_scan(folder)
load_s = time.perf_counter() - t0
load_peak = peak_mb()  # before the renderers are imported: the load's own peak
from renderers.outputs import render_passes
from hdri.library import builtin_hdri_dir, load_map
from renderers.camera import framed_camera
from renderers.scene import EnvironmentSpec, RenderSpec, Scene
maps_mb = sum(a.nbytes for a in (scan.diffuse_albedo, scan.specular_albedo, scan.normal_map, scan.skin_mask)) / 2**20
hdri = builtin_hdri_dir() / "studio.exr"
env = load_map(hdri)
scene = Scene(scan=folder, camera=framed_camera(scan.vertices_m, size, size, 10.0, 20.0),
              environment=EnvironmentSpec(hdri=hdri), render=RenderSpec(spp=spp, max_bounces=3, shadow_pass=True))
times = []
for k in range(renders + 1 if renders >= 0 else 0):  # renders < 0: loads only
    t = time.perf_counter()
    render_passes(scene, "mitsuba", scan, env)
    times.append(time.perf_counter() - t)
print(json.dumps({"texture_px": int(scan.diffuse_albedo.shape[0]), "load_s": load_s, "baseline_mb": base,
                  "load_peak_mb": load_peak, "maps_mb": maps_mb, "first_render_s": times[0] if times else float("nan"),
                  "steady_render_s": float(np.median(times[1:])) if len(times) > 1 else float("nan"),
                  "peak_mb": peak_mb()}))
"""


def write_big(small: Path, folder: Path, size: int, fmt: str) -> Path:
    """``small``'s scan with every map upsampled (bilinear; normals renormalised) to ``size``², written one map at a
    time (16-bit PNG or float EXR; the mask stays a PNG) so that this process holds one large map at once."""
    import shutil

    import cv2

    from manifests.imageio import write_exr, write_png
    from renderers.scan import load_scan

    scan = load_scan(small)
    folder.mkdir(parents=True)
    for name in ("mesh.obj", "scan.json"):
        shutil.copyfile(small / name, folder / name)

    def up(a: np.ndarray) -> np.ndarray:
        return cv2.resize(np.asarray(a, np.float32), (size, size), interpolation=cv2.INTER_LINEAR)

    def put(stem: str, img: np.ndarray, srgb: bool) -> None:
        if fmt == "exr":
            write_exr(folder / f"{stem}.exr", img)
        else:
            write_png(folder / f"{stem}.png", img, srgb=srgb, bits=16)

    put("diffuse_albedo", np.clip(up(scan.diffuse_albedo), 0, 1), srgb=True)
    put("specular_albedo", up(scan.specular_albedo), srgb=False)
    normal = up(scan.normal_map)
    normal /= np.maximum(np.linalg.norm(normal, axis=-1, keepdims=True), 1e-6)
    put("normal", normal if fmt == "exr" else 0.5 * normal + 0.5, srgb=False)
    del normal
    write_png(folder / "skin_mask.png", np.clip(up(scan.skin_mask), 0, 1), srgb=False, bits=16)
    return folder


def measure(folder: Path, args) -> dict:
    out = subprocess.run([sys.executable, "-c", CHILD, str(folder), str(args.size), str(args.spp), str(-1 if args.load_only else args.renders)],
                         capture_output=True, text=True, check=True)  # fmt: skip
    return json.loads(out.stdout.strip().splitlines()[-1])


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--big", type=int, default=8192, help="size of the large maps (default 8192)")
    ap.add_argument("--size", type=int, default=256, help="render size in px (default 256)")
    ap.add_argument("--spp", type=int, default=16)
    ap.add_argument("--renders", type=int, default=3, help="renders after the first (steady state)")
    ap.add_argument("--load-only", action="store_true", help="measure the loads only (the 8K render needs > 10 GB)")
    args = ap.parse_args()
    from renderers.scan import write_scan
    from renderers.synth_scan import synth_head

    with tempfile.TemporaryDirectory() as tmp:
        small = write_scan(synth_head(0, texture_size_px=1024), Path(tmp) / "head_1k", texture_format="png", png_bits=16)
        folders = {"1K png16": small}
        label = f"{args.big // 1024}K"
        folders[f"{label} png16"] = write_big(small, Path(tmp) / "head_big_png", args.big, "png")
        folders[f"{label} exr"] = write_big(small, Path(tmp) / "head_big_exr", args.big, "exr")
        results = {}
        for name, folder in folders.items():
            r = measure(folder, args)
            results[name] = r
            print(f"{name:>10}: load {r['load_s']:6.2f} s, load peak RSS {r['load_peak_mb']:7.0f} MB "
                  f"({r['load_peak_mb'] / r['maps_mb']:.2f}x the {r['maps_mb']:.0f} MB of float32 maps; "
                  f"{r['load_peak_mb'] - r['baseline_mb']:.0f} MB above the {r['baseline_mb']:.0f} MB start); "
                  f"first pair {r['first_render_s']:6.2f} s, next pairs {r['steady_render_s']:6.2f} s, "
                  f"peak RSS {r['peak_mb']:7.0f} MB")
        base = results["1K png16"]
        for name, r in results.items():
            if name.startswith("1K") or args.load_only:
                continue
            print(f"{name} / 1K: first pair x{r['first_render_s'] / base['first_render_s']:.2f}, "
                  f"next pairs x{r['steady_render_s'] / base['steady_render_s']:.2f} (goal <= 1.10), "
                  f"peak RSS x{r['peak_mb'] / base['peak_mb']:.2f}")


if __name__ == "__main__":
    main()
