"""Batched relighting: analytic Lambertian sphere, albedo proxy, the relight command end to end."""

from __future__ import annotations

import argparse
import json
import math

import numpy as np
import pytest

from datagen.olat import cli
from datagen.olat.reader import OlatStack, default_frame_schedule, frame_file_name, write_light_files
from datagen.olat.relight import (
    Relighter,
    SpilledStack,
    albedo_proxy,
    cpu_has_native_half,
    half_weights,
    relight_images,
    to_images,
)
from datagen.olat.rig import LightRig, fibonacci_dome
from datagen.olat.synth import analytic_sphere_olat
from datagen.olat.weights import light_weights
from hdri.library import builtin_hdri_dir, load_map
from hdri.sphere import irradiance_direct, rotation_y, yaw_tilt_rotation
from manifests.imageio import read_exr, read_png, srgb_decode, write_exr


@pytest.fixture(scope="module")
def rig() -> LightRig:
    return LightRig.from_positions(fibonacci_dome())


@pytest.fixture(scope="module")
def sphere(rig):
    return analytic_sphere_olat(rig.directions_world, 32)


def _map(name: str) -> np.ndarray:
    return load_map(builtin_hdri_dir() / f"{name}.exr").astype(np.float64)


def test_analytic_sphere_relit_matches_closed_form(rig, sphere):
    """relit = albedo/π · Σ_i w_i max(0, n·l_i), batched over rotations with per-image exposure (float precision)."""
    env = _map("courtyard")
    rots = np.stack([yaw_tilt_rotation(0.9 * k, 0.1 * k) for k in range(4)])
    exposure = np.array([1.0, 0.5, 2.0, 0.25])
    w = np.stack([light_weights(env, rig.directions_world, r) for r in rots])  # (K, N, 3)
    stack = OlatStack.from_images(sphere.images)
    relit = to_images(Relighter(stack).relight(w, exposure), 32, 32)
    cos = np.clip(sphere.normals.reshape(-1, 3) @ rig.directions_world.T, 0, None)  # (P, N)
    for k in range(4):
        closed = (sphere.albedo.reshape(-1, 3) / math.pi) * (cos @ w[k]) * exposure[k]
        np.testing.assert_allclose(relit[k].reshape(-1, 3), closed, rtol=2e-5, atol=1e-7 * closed.max())
    # and the physics: close to the true irradiance of the continuous map (low-frequency map)
    m = sphere.mask.ravel()
    truth = sphere.albedo.reshape(-1, 3)[m] / math.pi * irradiance_direct(env, sphere.normals.reshape(-1, 3)[m], rots[0])
    err = np.abs(relit[0].reshape(-1, 3)[m] - truth).mean() / truth.mean()
    assert err < 0.03, err


def test_pixel_chunks_and_out_buffer(rig, sphere):
    stack = OlatStack.from_images(sphere.images)
    w = np.random.default_rng(np.random.SeedSequence([7])).random((3, rig.n_lights, 3))
    out = np.full((3, 3, 32 * 32), np.nan, dtype=np.float32)  # (channel, image, pixel)
    r = Relighter(stack, pixel_chunk=100)
    got = r.relight(w, out=out)
    assert got is out and np.isfinite(out).all()
    ref = np.einsum("knc,nhwc->khwc", w, sphere.images.astype(np.float64))
    np.testing.assert_allclose(to_images(out, 32, 32), ref, rtol=1e-4, atol=1e-6)
    with pytest.raises(ValueError, match="weights must be"):
        r.relight(w[:, :5])


HALF_KERNELS = ["widen"] + (["native"] if cpu_has_native_half() else [])


@pytest.mark.parametrize("kernel", HALF_KERNELS)
@pytest.mark.parametrize("gain", [1.0, 1e-9, 1e7])
def test_half_precision_products_match_float64(rig, sphere, kernel, gain):
    """A float16 stack relit with either kernel equals the float64 sum of its own (rounded) frames within float16's
    11 significant bits, also for weights far below float16's normal range (1e-9: scaled up) and for outputs far
    above its maximum 65504 (1e7: scaled down), where an unscaled float16 product would flush to 0 or overflow."""
    images = sphere.images.astype(np.float16)
    stack = OlatStack.from_images(images.astype(np.float32))
    stack = OlatStack(stack.planes.astype(np.float16), stack.valid, stack.height, stack.width)
    w = np.random.default_rng(np.random.SeedSequence([11])).random((4, rig.n_lights, 3)) ** 4 * (0.05 * gain)
    got = to_images(Relighter(stack, pixel_chunk=300, half_kernel=kernel).relight(w), 32, 32)
    ref = np.einsum("knc,nhwc->khwc", w, images.astype(np.float64))
    assert np.isfinite(got).all()
    np.testing.assert_allclose(got, ref, rtol=2e-3, atol=2e-3 * ref.max())
    lit = ref > 0.05 * ref.max()
    assert np.median(np.abs(got[lit] - ref[lit]) / ref[lit]) < 2e-3


def test_half_weights_scales_are_exact_powers_of_two():
    import torch

    w = torch.tensor([[[1e-9, 2e-9], [0.5, 0.25]]] * 3, dtype=torch.float32)  # (3, K=2, N=2)
    w16, inv = half_weights(w, np.ones((3, 2)))
    assert inv is not None and torch.all(inv[:, 1] == 1)  # row 2 needs no scale
    e = torch.log2(inv[:, 0])
    assert torch.all(e == torch.round(e)) and torch.all(e < -20)  # row 1 scaled up: its largest weight to [1, 2)
    assert torch.all((w16.float()[:, 0].amax(dim=1) >= 1) & (w16.float()[:, 0].amax(dim=1) < 2))
    assert torch.all(w16.float()[:, 0] * inv[:, 0] > 0)
    w16b, inv_b = half_weights(w[:, 1:], np.ones((3, 2)))
    assert inv_b is None and torch.equal(w16b.float(), w[:, 1:])  # 0.5 and 0.25 are exact in float16


@pytest.mark.parametrize("kernel", HALF_KERNELS)
def test_spilled_stack_matches_the_in_memory_float16_stack(tmp_path, rig, sphere, kernel):
    """Frames written once to the tile-major file and read back per tile (tiles not page-aligned, a missing light)
    give what the in-memory float16 stack gives; nothing is left in the spill folder, before or after close."""
    images = sphere.images
    n = rig.n_lights
    missing = 17
    frames = ((i, images[i]) for i in range(n) if i != missing)
    w = np.random.default_rng(np.random.SeedSequence([12])).random((5, n, 3)) * 0.01
    valid = np.ones(n, bool)
    valid[missing] = False
    mem = OlatStack.from_images(images, valid)
    mem = OlatStack(mem.planes.astype(np.float16), valid, 32, 32)
    ref = Relighter(mem, pixel_chunk=100, half_kernel=kernel).relight(w, 0.5)
    with SpilledStack(frames, n, 32 * 32, tmp_path, tile_px=100, half_kernel=kernel) as sp:
        assert list(tmp_path.iterdir()) == []
        assert sp.valid.tolist() == valid.tolist()
        got = sp.relight(w, 0.5)
        again = sp.relight(w, 0.5)
    assert list(tmp_path.iterdir()) == []
    np.testing.assert_array_equal(got, again)
    np.testing.assert_allclose(got, ref, rtol=1e-6, atol=1e-7 * ref.max())
    exact = np.einsum("knc,nhwc->khwc", np.where(valid[None, :, None], w, 0) * 0.5, images.astype(np.float64))
    np.testing.assert_allclose(to_images(got, 32, 32), exact, rtol=3e-3, atol=3e-3 * exact.max())
    with pytest.raises(ValueError, match="closed"):
        sp.relight(w)


def test_spill_refuses_a_full_disk_naming_the_folder(tmp_path, monkeypatch):
    import shutil

    monkeypatch.setattr(shutil, "disk_usage", lambda _p: shutil._ntuple_diskusage(10, 10, 1000))
    with pytest.raises(ValueError, match=r"--spill-dir .* needs"):
        SpilledStack(iter(()), 331, 2160 * 4096, tmp_path)


@pytest.mark.skipif(not __import__("torch").cuda.is_available(), reason="no CUDA device")
def test_cuda_matches_cpu(rig, sphere):
    stack = OlatStack.from_images(sphere.images)
    w = np.random.default_rng(np.random.SeedSequence([8])).random((5, rig.n_lights, 3))
    a = Relighter(stack).relight(w)
    b = Relighter(stack, device="cuda", pixel_chunk=200).relight(w)
    np.testing.assert_allclose(a, b, rtol=1e-4, atol=1e-6)


def test_albedo_proxy_is_an_albedo(rig, sphere):
    stack = OlatStack.from_images(sphere.images)
    m = sphere.mask
    exact = albedo_proxy(stack, rig.directions_world, normals=sphere.normals, map_height=128)
    np.testing.assert_allclose(exact[m], sphere.albedo[m], rtol=1e-5, atol=1e-6)
    # With only a reference normal (+Z) the proxy is exact where the surface faces +Z, biased elsewhere.
    ref = albedo_proxy(stack, rig.directions_world, map_height=128)
    centre = np.unravel_index(np.argmax(sphere.normals[..., 2]), m.shape)
    np.testing.assert_allclose(ref[centre], sphere.albedo[centre], rtol=2e-3)
    # Exposure-free: the unit environment is a fixed reference, not the HDRI.
    scaled = albedo_proxy(OlatStack.from_images(sphere.images * 3.0), rig.directions_world, normals=sphere.normals,
                          map_height=128)
    np.testing.assert_allclose(scaled[m], 3.0 * sphere.albedo[m], rtol=1e-5, atol=1e-6)


def _parser():
    p = argparse.ArgumentParser()
    sub = p.add_subparsers()
    cli.register(sub)
    return p


def test_relight_command_end_to_end(tmp_path, rig, sphere):
    """Analytic stack written in the FaceOLAT layout → `datagen olat relight` → the same as relighting in memory."""
    root = tmp_path / "olat"
    sched = default_frame_schedule(rig.n_lights, seed=1)
    write_light_files(root, rig.positions_mm, sched)
    full = sphere.images.sum(axis=0)
    for f, lid in enumerate(sched):
        write_exr(root / "Cam00" / "S7" / frame_file_name("S7", f), full if lid == 0 else sphere.images[lid - 1])
    hdri = builtin_hdri_dir() / "sunset.exr"
    bad = int(np.flatnonzero(sched == 100)[0])
    args = _parser().parse_args(["olat", "relight", "--olat", str(root), "--subject", "S7", "--camera", "Cam00",
                                 "--hdri", str(hdri), "--rotations", "2", "--exposure", "0.7",
                                 "--bad-frames", str(bad), "--out", str(tmp_path / "out")])
    assert args.func(args) == 0
    doc = json.loads((tmp_path / "out" / "weights.json").read_text())
    assert len(doc["images"]) == 2 and not doc["rig"]["valid_lights"][99]
    env = _map("sunset")
    valid = np.ones(rig.n_lights, bool)
    valid[99] = False
    for k, r in enumerate([np.eye(3), rotation_y(math.pi)]):
        entry = doc["images"][k]
        np.testing.assert_allclose(entry["env_to_world"], r, atol=1e-12)
        w = np.asarray(entry["weights"])
        np.testing.assert_allclose(w, light_weights(env, rig.directions_world, r, valid=valid), rtol=1e-12)
        assert entry["exposure"] == 0.7 and w.shape == (rig.n_lights, 3) and np.all(w[99] == 0)
        img = read_exr(tmp_path / "out" / entry["exr_path"])
        stack = OlatStack.from_images(sphere.images, valid)
        np.testing.assert_allclose(img, relight_images(stack, w, 0.7)[0], rtol=1e-6, atol=1e-7)
        png = srgb_decode(read_png(tmp_path / "out" / entry["png_path"]))
        assert np.abs(png - np.clip(img, 0, 1)).max() < 0.02
    albedo = read_exr(tmp_path / "out" / "albedo.exr")
    centre = np.unravel_index(np.argmax(sphere.normals[..., 2]), sphere.mask.shape)
    np.testing.assert_allclose(albedo[centre], sphere.albedo[centre], rtol=5e-3)
    assert doc["storage"]["mode"] == "float32"
    # Half-precision storage and streaming (frames decoded once per pass, 1 output per pass under a tiny memory
    # bound) give the same images and albedo.
    # A spilled stack (float16 file, read back per tile) under the same memory bound as float16: the same images.
    kernels = [["--max-memory-gb", "0.0001", "--half-kernel", "widen"]]  # one output per pass, as many passes
    kernels += [["--half-kernel", "native"]] if cpu_has_native_half() else []  # one pass with both
    for mode, rtol, extra in (("float16", 2e-3, []), ("stream", 1e-5, ["--max-memory-gb", "0.0001"]),
                              *(("spill", 2e-3, ["--spill-dir", str(tmp_path / "scratch"), *kern]) for kern in kernels)):
        a2 = _parser().parse_args(["olat", "relight", "--olat", str(root), "--subject", "S7", "--camera", "Cam00",
                                   "--hdri", str(hdri), "--rotations", "2", "--exposure", "0.7", "--bad-frames",
                                   str(bad), "--out", str(tmp_path / mode), "--storage", mode, *extra])
        assert a2.func(a2) == 0
        d2 = json.loads((tmp_path / mode / "weights.json").read_text())
        assert d2["storage"]["mode"] == mode and len(d2["images"]) == 2
        assert mode == "float16" or d2["storage"]["batch"] == (1 if "0.0001" in extra else 2)
        if mode == "spill":
            assert d2["storage"]["half_kernel"] == extra[-1]
            assert list((tmp_path / "scratch").iterdir()) == []  # the spill file was unlinked when opened
        for k in range(2):
            ref = read_exr(tmp_path / "out" / f"relit_{k:04d}.exr")
            np.testing.assert_allclose(read_exr(tmp_path / mode / f"relit_{k:04d}.exr"), ref, rtol=rtol, atol=rtol * ref.max())
        np.testing.assert_allclose(read_exr(tmp_path / mode / "albedo.exr"), albedo, rtol=rtol, atol=rtol)


def test_rotation_arguments():
    rots = cli.parse_rotations(4, None)
    np.testing.assert_allclose(rots[1], rotation_y(math.pi / 2))
    one = cli.parse_rotations(None, "[[1,0,0],[0,1,0],[0,0,1]]")
    assert one.shape == (1, 3, 3)
    with pytest.raises(ValueError, match="proper rotation"):
        cli.parse_rotations(None, "[[2,0,0],[0,1,0],[0,0,1]]")
