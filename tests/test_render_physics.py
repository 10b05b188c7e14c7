"""Renders agree with physics: a Lambertian sphere of known albedo under a bundled HDRI.

For a convex sphere nothing is occluded, so the radiance leaving a point with normal n is
albedo / pi * E(n), with E integrated directly from the map (hdri.sphere.irradiance_direct). The normal
of each pixel comes from an independent ray/sphere intersection, not from the renderer.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
from scipy.ndimage import binary_erosion

from datagen.consistency import uv_sphere_scan
from hdri import sphere
from hdri.library import builtin_hdri_dir, load_map
from renderers.camera import intrinsics, look_at
from renderers.outputs import render_passes
from renderers.scene import CameraSpec, EnvironmentSpec, RenderSpec, Scene

ALBEDO = np.array([0.6, 0.5, 0.4])
RADIUS_M = 0.1
SIZE_PX = 48
SPP = {"mitsuba": 256, "blender": 64}  # Cycles' Sobol-Burley is less noisy per sample here; both ~2 s
ROTATIONS = {"identity": np.eye(3), "yaw_tilt": sphere.yaw_tilt_rotation(1.0, 0.4, -0.2)}


@pytest.fixture(scope="module")
def sunset():
    try:
        path = builtin_hdri_dir() / "sunset.exr"  # low-frequency class
    except FileNotFoundError as exc:
        pytest.skip(str(exc))
    return path, load_map(path)


def analytic_normals(camera: CameraSpec) -> tuple[np.ndarray, np.ndarray]:
    """Per-pixel-centre unit normal of the sphere at the origin (H, W, 3) and the hit mask."""
    k = camera.K_array
    ys, xs = np.mgrid[0 : camera.height, 0 : camera.width] + 0.5
    d = np.stack([(xs - k[0, 2]) / k[0, 0], (ys - k[1, 2]) / k[1, 1], np.ones_like(xs)], -1)
    c2w = camera.camera_to_world_array
    d = d @ c2w[:3, :3].T
    d /= np.linalg.norm(d, axis=-1, keepdims=True)
    o = c2w[:3, 3]
    b = d @ o
    disc = b * b - (o @ o - RADIUS_M**2)
    t = -b - np.sqrt(np.maximum(disc, 0.0))
    return (o + t[..., None] * d) / RADIUS_M, disc > 0


@pytest.mark.parametrize("renderer", [pytest.param("mitsuba", marks=pytest.mark.mitsuba),
                                      pytest.param("blender", marks=[pytest.mark.blender, pytest.mark.slow])])
@pytest.mark.parametrize("rotation", sorted(ROTATIONS))
def test_diffuse_sphere_matches_direct_irradiance(renderer, rotation, sunset):
    path, env = sunset
    rot = ROTATIONS[rotation]
    scan = uv_sphere_scan(radius_m=RADIUS_M, albedo=tuple(ALBEDO))
    camera = CameraSpec(SIZE_PX, SIZE_PX, intrinsics(SIZE_PX, SIZE_PX, 18.0), look_at((0.2, 0.3, 0.9), (0, 0, 0)))
    scene = Scene(scan=Path("."), camera=camera, environment=EnvironmentSpec(path, rot, 1.0),
                  render=RenderSpec(spp=SPP[renderer], seed=0, max_bounces=2))
    p = render_passes(scene, renderer, scan=scan, env=env)
    normals, hit = analytic_normals(camera)
    inner = binary_erosion(p.alpha > 0.999, iterations=2) & hit  # away from the silhouette
    assert inner.sum() > 400
    predicted = ALBEDO / np.pi * sphere.irradiance_direct(env, normals[inner], rot)
    got = p.image[inner].astype(np.float64)
    rel = got / predicted - 1.0
    assert np.all(np.abs(got.mean(axis=0) / predicted.mean(axis=0) - 1.0) < 0.01)  # bias
    assert np.all(np.abs(rel).mean(axis=0) < 0.04)  # per-pixel error incl. Monte Carlo noise
    # The lighting really varies over the sphere, and a wrong rotation would be caught.
    wrong = ALBEDO / np.pi * sphere.irradiance_direct(env, normals[inner], rot.T if rotation != "identity"
                                                      else sphere.rotation_y(np.pi / 2))
    assert np.abs(got / wrong - 1.0).mean() > 0.1
    # Side passes of the same render: constant albedo, analytic normals.
    assert np.allclose(p.albedo[inner], ALBEDO, atol=1e-4)
    cos = np.clip(np.sum(p.normal[inner] * normals[inner], axis=-1), -1.0, 1.0)
    assert np.degrees(np.arccos(cos)).max() < 1.0
