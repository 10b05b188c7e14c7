"""Physics of OLAT relighting against Mitsuba renders of the same synthetic subject.

- layout: `datagen olat synth` writes a FaceOLAT-layout subject the reader loads (full-lit = Σ OLAT).
- linearity: relit under an HDRI == a direct render lit by all rig lights with irradiances w_i (within MC noise).
- discretisation: relit vs a direct render under the continuous HDRI, per frequency class (grows with frequency).
- albedo proxy vs the rendered ground-truth albedo.
"""

from __future__ import annotations

import argparse
import json
import math

import numpy as np
import pytest

from datagen.olat import cli
from datagen.olat.calibration import load_metashape_xml
from datagen.olat.reader import OlatStack, load_stack, open_capture
from datagen.olat.relight import albedo_proxy, relight_images
from datagen.olat.rig import LightRig
from datagen.olat.synth import SynthConfig, render_envmap, render_olat, render_rig_weighted, synth_cameras
from datagen.olat.weights import light_weights
from hdri.library import builtin_hdri_dir, load_map
from hdri.sphere import yaw_tilt_rotation
from manifests.imageio import read_exr

pytestmark = [pytest.mark.mitsuba, pytest.mark.slow]

CFG = SynthConfig(cameras=2, resolution_px=32, spp=256, seed=0)
CLASSES = {"high": ("studio", "sunrise"), "med": ("city", "forest", "interior", "night"), "low": ("courtyard", "sunset")}


@pytest.fixture(scope="module")
def subject(tmp_path_factory):
    root = tmp_path_factory.mktemp("olat_synth")
    p = argparse.ArgumentParser()
    cli.register(p.add_subparsers())
    args = p.parse_args(["olat", "synth", "--out", str(root), "--cameras", str(CFG.cameras), "--resolution",
                         str(CFG.resolution_px), "--spp", str(CFG.spp), "--seed", str(CFG.seed)])
    assert args.func(args) == 0
    cap = open_capture(root, "Cam01", "synth")
    stack = load_stack(cap, progress=False)
    rig = LightRig.from_positions(cap.lights.positions_mm)
    gdir = root / "groundtruth" / "Cam01" / cap.capture_id
    gt = {k: read_exr(gdir / f"{k}.exr") for k in ("albedo", "normal", "mask")}
    # A second OLAT stack of the same camera with other Monte Carlo samples: the relit images' own noise.
    other = OlatStack.from_images(render_olat(CFG, synth_cameras(CFG)[1], rig.directions_world, render_seed=77))
    return root, cap, stack, rig, gt, other


def test_synth_layout(subject):
    root, cap, stack, rig, gt, other = subject
    summary = json.loads((root / "synth.json").read_text())
    assert summary["cameras"] == ["Cam00", "Cam01"] and stack.valid.all()
    olat_sum = stack.planes.sum(axis=1).reshape(3, 32, 32).transpose(1, 2, 0)
    for full in cap.full_lit():
        np.testing.assert_allclose(full, olat_sum, rtol=1e-5, atol=1e-6)
    assert len(cap.full_lit()) == int((cap.lights.frame_light == 0).sum()) >= 2
    m = gt["mask"] > 0.99
    assert 0.2 < m.mean() < 0.9 and gt["albedo"][m].min() >= 0.09 and gt["albedo"][m].max() <= 0.91
    # Cameras: the Metashape XML round-trips, and the world origin (sphere centre) projects to the mask centre.
    cams = load_metashape_xml(root / "calibration" / "cameras" / "000.xml")
    ref = synth_cameras(CFG)[1]
    np.testing.assert_allclose(cams["Cam01"].world_to_camera, ref.world_to_camera, atol=1e-12)
    x = ref.K @ ref.world_to_camera[:3, 3]
    ys, xs = np.nonzero(gt["mask"] > 0.5)
    assert abs(x[0] / x[2] - (xs.mean() + 0.5)) < 3.0 and abs(x[1] / x[2] - (ys.mean() + 0.5)) < 3.0
    # Lit side: the light most aligned with the camera direction lights the visible surface most.
    cam_dir = -ref.world_to_camera[2, :3]
    lum = stack.planes.sum(axis=(0, 2))
    assert lum[np.argmax(rig.directions_world @ cam_dir)] > np.percentile(lum, 90)


def test_linearity_against_direct_render(subject):
    """Σ w_i OLAT_i equals one render with every rig light on at irradiance w_i (same `direct` integrator)."""
    root, cap, stack, rig, gt, other = subject
    env = load_map(builtin_hdri_dir() / "sunset.exr").astype(np.float64)
    r = yaw_tilt_rotation(1.3, 0.2)
    w = light_weights(env, rig.directions_world, r)
    relit = relight_images(stack, w)[0]
    relit_b = relight_images(other, w)[0]
    cam = synth_cameras(CFG)[1]
    d0 = render_rig_weighted(CFG, cam, rig.directions_world, w, spp=4096, seed=11)
    d1 = render_rig_weighted(CFG, cam, rig.directions_world, w, spp=4096, seed=12)
    m = gt["mask"] > 0.99
    mu = d0[m].mean()

    def ms(a):
        return float((a[m] ** 2).mean()) / mu**2

    # Independent noises: E(relit - d)^2 = var_relit + var_direct, each estimated from its own pair of seeds.
    observed = ms(relit - d0)
    expected = ms(relit - relit_b) / 2 + ms(d0 - d1) / 2
    bias = abs(relit[m].mean() - d0[m].mean()) / mu
    print(f"\nlinearity: relative RMS |relit - direct| {math.sqrt(observed):.4f}, expected from MC noise alone "
          f"{math.sqrt(expected):.4f}, image-mean bias {bias:.5f}")
    assert 0.75 < observed / expected < 1.33
    assert bias < 0.003


def test_discretisation_error_by_frequency_class(subject):
    """Relit (331 lights) vs the continuous map; noise of the reference removed in quadrature."""
    root, cap, stack, rig, gt, other = subject
    cam = synth_cameras(CFG)[1]
    m = gt["mask"] > 0.99
    errors = {}
    for cls, names in CLASSES.items():
        for name in names:
            env = load_map(builtin_hdri_dir() / f"{name}.exr").astype(np.float64)
            w = light_weights(env, rig.directions_world)
            relit, relit_b = relight_images(stack, w)[0], relight_images(other, w)[0]
            e0 = render_envmap(CFG, cam, env, spp=4096, seed=1)
            e1 = render_envmap(CFG, cam, env, spp=4096, seed=2)
            mu = e0[m].mean()
            err2 = ((relit - e0)[m] ** 2).mean() / mu**2
            noise2 = (((e1 - e0)[m] ** 2).mean() + ((relit - relit_b)[m] ** 2).mean()) / 2 / mu**2
            errors[name] = (cls, math.sqrt(max(err2 - noise2, 0.0)), math.sqrt(noise2))
    by_class = {c: float(np.mean([e[1] for e in errors.values() if e[0] == c])) for c in CLASSES}
    print("\ndiscretisation (relative RMS, reference noise removed):")
    for name, (cls, disc, noise) in errors.items():
        print(f"  {cls:4s} {name:9s} {disc:.4f} (MC noise removed: {noise:.4f})")
    print("  class means:", {k: round(v, 4) for k, v in by_class.items()})
    assert by_class["high"] > by_class["med"] and by_class["high"] > by_class["low"]
    assert by_class["high"] < 0.15  # 331 lights are a fair discretisation even of a studio


def test_albedo_proxy_against_ground_truth(subject):
    root, cap, stack, rig, gt, other = subject
    m = gt["mask"] > 0.99
    proxy = albedo_proxy(stack, rig.directions_world, normals=gt["normal"], map_height=128)
    ratio = proxy[m] / gt["albedo"][m]
    med = np.median(ratio)
    print(f"\nalbedo proxy / ground truth: median {med:.4f}, 10-90% {np.percentile(ratio, [10, 90]).round(4).tolist()}")
    assert abs(med - 1.0) < 0.03
    # occlusion by the side sphere only ever darkens (uniform-light ambient occlusion), never brightens much
    assert np.percentile(ratio, 99) < 1.08


def test_synth_from_scan(tmp_path):
    """`datagen olat synth --scan`: a procedural head scan (renderers.synth_scan) rendered diffuse-only."""
    try:
        from renderers.synth_scan import write_synth_heads

        folder = write_synth_heads(tmp_path / "scans", 0, texture_size_px=64, resolution=24)[0]
    except (ImportError, NotImplementedError) as exc:
        pytest.skip(f"renderers.synth_scan not available: {exc}")
    p = argparse.ArgumentParser()
    cli.register(p.add_subparsers())
    args = p.parse_args(["olat", "synth", "--out", str(tmp_path / "root"), "--cameras", "1", "--resolution", "24",
                         "--scan", str(folder)])
    assert args.func(args) == 0
    cap = open_capture(tmp_path / "root", "Cam00", "synth_head_0000")
    stack = load_stack(cap, progress=False)
    gdir = tmp_path / "root" / "groundtruth" / "Cam00" / cap.capture_id
    gt = {k: read_exr(gdir / f"{k}.exr") for k in ("albedo", "normal", "mask")}
    m = gt["mask"] > 0.99
    assert m.mean() > 0.1
    np.testing.assert_allclose(cap.full_lit()[0], stack.planes.sum(axis=1).reshape(3, 24, 24).transpose(1, 2, 0),
                               rtol=1e-5, atol=1e-6)
    rig = LightRig.from_positions(cap.lights.positions_mm)
    proxy = albedo_proxy(stack, rig.directions_world, normals=gt["normal"], map_height=128)
    assert abs(np.median(proxy[m] / gt["albedo"][m]) - 1.0) < 0.03
