"""Import cost of a user-form scan with large maps: wall time and peak memory of ``datagen scan import``.

The synthetic head (1024² maps, upsampled bilinearly to ``--size``, normals renormalised) is written in user form
by ``tests/user_scans.write_user_obj`` (Head.obj + Head.mtl in millimetres, Z up, face toward −Y, JPEG diffuse
and specular, 16-bit PNG normal map). The import then runs in a fresh process (``import_scan`` with
``--up +z --front -y``: read, decode, normal-map checks, write the scan folder), measured for seconds and peak
RSS (VmHWM), printed against the float32 bytes of the three maps the scan holds; ``--split`` measures reading +
decoding + building and ``write_scan`` apart in another fresh process. Asserts nothing.

Run: .venv/bin/python bench/bench_import.py [--size 8192] [--split] [--keep DIR]
"""

from __future__ import annotations

import argparse
import json
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]

CHILD = r"""
import json, sys, time
def peak_mb():  # VmHWM: the peak of this process image
    with open("/proc/self/status") as fh:
        return next(int(line.split()[1]) for line in fh if line.startswith("VmHWM")) / 1024.0
import colour.models  # imported before the baseline: its import is not the importer's cost
from renderers.scan_import import ImportOptions, import_scan
base = peak_mb()
t0 = time.perf_counter()
folder = import_scan(sys.argv[1], sys.argv[2], ImportOptions(up="+z", front="-y"))
import_s, import_peak = time.perf_counter() - t0, peak_mb()
print(json.dumps({"import_s": import_s, "baseline_mb": base, "peak_mb": import_peak, "folder": str(folder)}))
"""

SPLIT = r"""
import json, sys, time
def peak_mb():
    with open("/proc/self/status") as fh:
        return next(int(line.split()[1]) for line in fh if line.startswith("VmHWM")) / 1024.0
import colour.models
from renderers.scan_import import ImportOptions, build_scan, read_source
from renderers.scan import write_scan
base = peak_mb()
t0 = time.perf_counter()
scan = build_scan(read_source(sys.argv[1]), ImportOptions(up="+z", front="-y"))
build_s, build_peak = time.perf_counter() - t0, peak_mb()
t0 = time.perf_counter()
write_scan(scan, sys.argv[2])
print(json.dumps({"build_s": build_s, "build_peak_mb": build_peak, "write_s": time.perf_counter() - t0,
                  "write_peak_mb": peak_mb(), "baseline_mb": base}))
"""


def big_head(size: int):
    import cv2

    from renderers.synth_scan import synth_head

    head = synth_head(0, texture_size_px=1024)

    def up(img: np.ndarray) -> np.ndarray:
        return cv2.resize(np.asarray(img, np.float32), (size, size), interpolation=cv2.INTER_LINEAR)

    n = up(head.normal_map)
    n /= np.maximum(np.linalg.norm(n, axis=2, keepdims=True), 1e-6)
    return type(head)(**{**head.__dict__, "diffuse_albedo": up(head.diffuse_albedo),
                         "specular_albedo": up(head.specular_albedo), "normal_map": n,
                         "skin_mask": up(head.skin_mask)})


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--size", type=int, default=8192, help="map size in texels (default 8192)")
    ap.add_argument("--split", action="store_true", help="also measure read+build and write_scan apart")
    ap.add_argument("--keep", type=Path, help="write into this folder and keep it (default: a temporary one)")
    args = ap.parse_args()
    sys.path.insert(0, str(ROOT / "tests"))
    from user_scans import write_user_obj

    with tempfile.TemporaryDirectory() as tmp:
        work = args.keep or Path(tmp)
        t0 = time.perf_counter()
        head = big_head(args.size)
        src = write_user_obj(head, work / "user", jpeg_quality=95)
        write_s = time.perf_counter() - t0
        del head
        inputs_mb = sum(f.stat().st_size for f in src.parent.iterdir()) / 2**20
        out = subprocess.run([sys.executable, "-c", CHILD, str(src), str(work / "imported")], check=True,
                             capture_output=True, text=True, cwd=ROOT)
        res = json.loads(out.stdout.strip().splitlines()[-1])
        split = None
        if args.split:
            out = subprocess.run([sys.executable, "-c", SPLIT, str(src), str(work / "split")], check=True,
                                 capture_output=True, text=True, cwd=ROOT)
            split = json.loads(out.stdout.strip().splitlines()[-1])
        maps_mb = 3 * args.size * args.size * 3 * 4 / 2**20
        written_mb = sum(f.stat().st_size for f in Path(res["folder"]).iterdir()) / 2**20
        print(f"maps {args.size}x{args.size}: user-form files {inputs_mb:.0f} MB (written in {write_s:.0f} s), "
              f"scan folder {written_mb:.0f} MB")
        print(f"import: {res['import_s']:.1f} s, peak RSS {res['peak_mb']:.0f} MB "
              f"(baseline {res['baseline_mb']:.0f} MB; the scan's three float32 maps {maps_mb:.0f} MB; "
              f"peak / maps = {(res['peak_mb'] - res['baseline_mb']) / maps_mb:.2f}x)")
        if split:
            print(f"split: read + decode + build {split['build_s']:.1f} s, peak {split['build_peak_mb']:.0f} MB; "
                  f"write_scan {split['write_s']:.1f} s, peak {split['write_peak_mb']:.0f} MB "
                  f"(baseline {split['baseline_mb']:.0f} MB)")
    return 0


if __name__ == "__main__":
    sys.exit(main())
