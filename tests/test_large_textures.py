"""Large maps load within a stated memory bound (docs/scan_format.md): the peak RSS a scan load adds is at most
1.4x the float32 bytes of its maps plus the mesh's own load cost, for 16-bit PNG and for float EXR maps, and the
values are those written (decoded by strips, exactly as a whole)."""

from __future__ import annotations

import json
import shutil
import subprocess
import sys

import numpy as np
import pytest

from manifests.imageio import srgb_decode, srgb_encode, write_exr, write_png

SIZE = 4096
BOUND_FACTOR = 1.4
MESH_ALLOWANCE_MB = 300.0  # parsing the OBJ and building the mesh arrays (about 210 MB for the synthetic head)

CHILD = r"""
import json, sys
import numpy as np
def hwm():
    with open("/proc/self/status") as fh:
        return next(int(l.split()[1]) for l in fh if l.startswith("VmHWM")) / 1024.0
from renderers.scan import load_scan
start = hwm()
scan = load_scan(sys.argv[1])
maps = sum(a.nbytes for a in (scan.diffuse_albedo, scan.specular_albedo, scan.normal_map, scan.skin_mask)) / 2**20
d = scan.diffuse_albedo
print(json.dumps({"added_mb": hwm() - start, "maps_mb": maps, "diffuse_corner": d[:8, :8].tolist(),
                  "diffuse_row": d[SIZE_ROW].tolist(), "normal_norm_err": float(np.abs(np.linalg.norm(scan.normal_map[::64, ::64], axis=-1) - 1).max())}))
""".replace("SIZE_ROW", str(SIZE // 2 + 3))


@pytest.fixture(scope="module")
def big_scans(tmp_path_factory):
    import cv2

    from renderers.scan import write_scan
    from renderers.synth_scan import synth_head

    tmp = tmp_path_factory.mktemp("big_maps")
    head = synth_head(1, texture_size_px=512)
    small = write_scan(head, tmp / "small", texture_format="png", png_bits=16)
    rng = np.random.default_rng(0)
    diffuse = np.clip(cv2.resize(head.diffuse_albedo, (SIZE, SIZE)) + rng.normal(0, 0.01, (SIZE, SIZE, 3)).astype(np.float32), 0, 1)
    out = {}
    for fmt in ("png", "exr"):
        folder = tmp / fmt
        folder.mkdir()
        for name in ("mesh.obj", "scan.json"):
            shutil.copyfile(small / name, folder / name)
        normal = np.zeros((SIZE, SIZE, 3), np.float32)
        normal[..., 2] = 1.0
        if fmt == "png":
            write_png(folder / "diffuse_albedo.png", diffuse, srgb=True, bits=16)
            write_png(folder / "specular_albedo.png", np.full((SIZE, SIZE, 3), 0.5, np.float32), srgb=False, bits=16)
            write_png(folder / "normal.png", 0.5 * normal + 0.5, srgb=False, bits=16)
        else:
            write_exr(folder / "diffuse_albedo.exr", diffuse)
            write_exr(folder / "specular_albedo.exr", np.full((SIZE, SIZE, 3), 0.5, np.float32))
            write_exr(folder / "normal.exr", normal)
        write_png(folder / "skin_mask.png", np.ones((SIZE, SIZE), np.float32), srgb=False, bits=16)
        out[fmt] = folder
    return out, diffuse


@pytest.mark.slow
@pytest.mark.parametrize("fmt", ["png", "exr"])
def test_large_maps_load_within_the_bound_and_exactly(big_scans, fmt):
    folders, diffuse = big_scans
    run = subprocess.run([sys.executable, "-c", CHILD, str(folders[fmt])], capture_output=True, text=True, check=True)
    r = json.loads(run.stdout.strip().splitlines()[-1])
    assert r["maps_mb"] == pytest.approx(SIZE * SIZE * 4 * 10 / 2**20)  # three RGB maps and the mask, float32
    assert r["added_mb"] <= BOUND_FACTOR * r["maps_mb"] + MESH_ALLOWANCE_MB, r
    # the values: EXR exact; 16-bit sRGB PNG within its quantisation, decoded strip by strip like the whole
    want = diffuse if fmt == "exr" else srgb_decode(np.round(srgb_encode(diffuse) * 65535) / 65535)
    tol = 0.0 if fmt == "exr" else 1e-6
    np.testing.assert_allclose(np.asarray(r["diffuse_corner"]), want[:8, :8], atol=tol)
    np.testing.assert_allclose(np.asarray(r["diffuse_row"]), want[SIZE // 2 + 3], atol=tol)
    assert r["normal_norm_err"] < 1e-5


def _whole_map_png(path, image, *, srgb: bool, bits: int) -> None:
    """The encoder as it was before it ran by strips (whole-map float temporaries): the reference bytes."""
    import cv2

    arr = np.asarray(image, dtype=np.float32)
    if srgb:
        arr = srgb_encode(arr)
    arr = np.clip(arr, 0.0, 1.0)
    q = np.round(arr * (255.0 if bits == 8 else 65535.0)).astype(np.uint8 if bits == 8 else np.uint16)
    if q.ndim == 3:
        q = q[..., ::-1]
    assert cv2.imwrite(str(path), np.ascontiguousarray(q))


@pytest.mark.parametrize("shape", [(700, 333, 3), (513, 513), (256, 90, 3)])
@pytest.mark.parametrize("srgb", [True, False])
@pytest.mark.parametrize("bits", [8, 16])
def test_png_encoder_by_strips_writes_the_whole_map_bytes(tmp_path, shape, srgb, bits):
    from renderers.exchange.maps import encode_normal_map

    rng = np.random.default_rng(sum(shape) + 7 * bits + srgb)
    img = rng.uniform(-0.1, 1.1, shape).astype(np.float32)  # values outside [0, 1] exercise the clip
    img[: shape[0] // 3] = np.round(img[: shape[0] // 3] * 255) / 255  # exact quantisation levels and ties
    write_png(tmp_path / "strips.png", img, srgb=srgb, bits=bits)
    _whole_map_png(tmp_path / "whole.png", img, srgb=srgb, bits=bits)
    assert (tmp_path / "strips.png").read_bytes() == (tmp_path / "whole.png").read_bytes()
    if len(shape) == 3 and not srgb:  # a normal map: the 0.5·n + 0.5 encode applied by strips
        n = img * 2.0 - 1.0
        write_png(tmp_path / "n_strips.png", n, srgb=False, bits=bits, encode=encode_normal_map)
        _whole_map_png(tmp_path / "n_whole.png", encode_normal_map(n), srgb=False, bits=bits)
        assert (tmp_path / "n_strips.png").read_bytes() == (tmp_path / "n_whole.png").read_bytes()
