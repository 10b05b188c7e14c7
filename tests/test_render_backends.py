"""Both backends on tiny scenes, each checked against an independent computation.

- the environment seen directly matches the equirect convention and ``env_to_world`` (pure math lookup);
- the albedo pass of a textured quad equals the texture at the ray/plane hit of each pixel centre
  (UV convention, texture row order, camera intrinsics with an off-centre principal point);
- tangent-space normal mapping (tangent +u, green = +v) shades like a Lambertian surface with the
  mapped normal, against the irradiance integrated from the map;
- mask, alpha, normal passes, exposure, landmarks and the output folder.
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from datagen.consistency import uv_sphere_scan
from hdri import sphere
from manifests.imageio import read_exr, read_png
from renderers.camera import intrinsics, look_at, project_points
from renderers.outputs import render_passes, render_to_folder
from renderers.scan import MaterialParams, Scan
from renderers.scene import CameraSpec, EnvironmentSpec, RenderSpec, Scene

BACKENDS = [pytest.param("mitsuba", marks=pytest.mark.mitsuba), pytest.param("blender", marks=pytest.mark.blender)]
HALF_M = 0.1


def quad_scan(tex_px: int = 16, normal_ts=(0.0, 0.0, 1.0), albedo=None, mask=None) -> Scan:
    """A 0.2 m square in the z = 0 plane facing +Z; u along +X, v along +Y (OBJ convention)."""
    v = np.array([[-HALF_M, -HALF_M, 0], [HALF_M, -HALF_M, 0], [HALF_M, HALF_M, 0], [-HALF_M, HALF_M, 0]], float)
    uv = np.array([[0, 0], [1, 0], [1, 1], [0, 1]], float)
    c = (np.arange(tex_px) + 0.5) / tex_px
    if albedo is None:  # R = u, G = v at texel centres (row 0 = top = v near 1), B constant
        albedo = np.zeros((tex_px, tex_px, 3), np.float32)
        albedo[..., 0] = c[None, :]
        albedo[..., 1] = c[::-1, None]
        albedo[..., 2] = 0.25
    n = np.asarray(normal_ts, np.float32)
    return Scan(
        scan_id="quad", root=Path("."), vertices_m=v, faces=np.array([[0, 1, 2], [0, 2, 3]]), uvs=uv,
        vertex_normals=np.tile([0.0, 0.0, 1.0], (4, 1)), diffuse_albedo=albedo,
        specular_albedo=np.zeros((tex_px, tex_px, 3), np.float32),
        normal_map=np.broadcast_to(n / np.linalg.norm(n), (tex_px, tex_px, 3)).copy(),
        skin_mask=np.ones((tex_px, tex_px), np.float32) if mask is None else mask, material=MaterialParams(),
    )


def scene_for(camera: CameraSpec, env_to_world=np.eye(3), spp=16, exposure=1.0, bounces=1) -> Scene:
    return Scene(scan=Path("."), camera=camera, environment=EnvironmentSpec(Path("synthetic.exr"), env_to_world,
                                                                            exposure),
                 render=RenderSpec(spp=spp, seed=1, max_bounces=bounces))


def pixel_rays(camera: CameraSpec, offset=(0.5, 0.5)) -> tuple[np.ndarray, np.ndarray]:
    """World-space ray directions through a point of each pixel (H, W, 3) (default its centre) and the origin."""
    k = camera.K_array
    ys, xs = np.mgrid[0 : camera.height, 0 : camera.width].astype(np.float64)
    xs, ys = xs + offset[0], ys + offset[1]
    d = np.stack([(xs - k[0, 2]) / k[0, 0], (ys - k[1, 2]) / k[1, 1], np.ones_like(xs)], -1)
    d /= np.linalg.norm(d, axis=-1, keepdims=True)
    c2w = camera.camera_to_world_array
    return d @ c2w[:3, :3].T, c2w[:3, 3]


def smooth_env(h: int = 64) -> np.ndarray:
    """A smooth, asymmetric map: every channel a different linear function of the map direction."""
    d = sphere.pixel_directions(h, 2 * h)
    return np.stack([1.0 + 0.8 * d[..., 0], 1.0 + 0.6 * d[..., 1], 1.0 - 0.7 * d[..., 2] + 0.2 * d[..., 0]],
                    -1).astype(np.float32)


@pytest.mark.parametrize("renderer", BACKENDS)
def test_environment_background_follows_the_convention(renderer):
    env = smooth_env()
    rot = sphere.yaw_tilt_rotation(0.9, 0.5, -0.3)
    # Look away from a tiny sphere behind the camera: every pixel sees the environment.
    camera = CameraSpec(24, 16, intrinsics(24, 16, 100.0), look_at((0, 0, 0), (0.3, 0.5, 1.0)))
    scan = uv_sphere_scan(radius_m=0.01, segments=8, rings=4, center_m=(0.0, 0.0, -1.0))
    img = render_passes(scene_for(camera, rot, spp=16), renderer, scan=scan, env=env).image
    sub = (np.arange(6) + 0.5) / 6  # the box filter's expectation: average over the pixel footprint
    rays = [pixel_rays(camera, (a, b))[0] for a in sub for b in sub]
    expected = np.mean([sphere.sample_direction(env, d, rot) for d in rays], 0)
    # Cycles wraps the image vertically within half a texel of the poles (a Cycles quirk, 0.2 deg caps on a
    # 1024x512 map); pixels whose footprint reaches the first/last texel row are left out.
    v = np.stack([sphere.direction_to_uv(d @ rot)[1] for d in rays])
    away = np.all((v > 1.5 / env.shape[0]) & (v < 1 - 1.5 / env.shape[0]), axis=0)
    assert away.mean() > 0.9
    assert np.max(np.abs(img - expected)[away]) < 0.03  # values 0.2-1.9; a wrong mapping errs by ~0.5
    wrong = sphere.sample_direction(env, pixel_rays(camera)[0], rot.T)
    assert np.max(np.abs(wrong - img)) > 0.2  # the rotation matters


@pytest.mark.parametrize("renderer", BACKENDS)
def test_albedo_mask_alpha_normal_passes_of_a_textured_quad(renderer):
    k = intrinsics(40, 32, 30.0)
    k[0, 2] += 3.5  # off-centre principal point
    k[1, 2] -= 2.0
    camera = CameraSpec(40, 32, k, look_at((0.05, 0.03, 0.6), (0.02, 0.0, 0.0)))
    mask_tex = np.zeros((16, 16), np.float32)
    mask_tex[:, :8] = 1.0  # skin on the u < 0.5 half (world x < 0)
    scan = quad_scan(mask=mask_tex)
    p = render_passes(scene_for(camera, spp=16), renderer, scan=scan, env=smooth_env(16))
    dirs, origin = pixel_rays(camera)
    t = -origin[2] / dirs[..., 2]
    hit = origin + t[..., None] * dirs
    u, v = (hit[..., 0] + HALF_M) / (2 * HALF_M), (hit[..., 1] + HALF_M) / (2 * HALF_M)
    margin = 1.5 / 16  # away from the border and the mask edge (bilinear clamp zone)
    inner = (u > margin) & (u < 1 - margin) & (v > margin) & (v < 1 - margin)
    outer = (u < -0.1) | (u > 1.1) | (v < -0.1) | (v > 1.1)
    assert inner.sum() > 200 and outer.sum() > 50
    assert np.allclose(p.albedo[inner][:, 0], u[inner], atol=0.01)
    assert np.allclose(p.albedo[inner][:, 1], v[inner], atol=0.01)
    assert np.allclose(p.albedo[inner][:, 2], 0.25, atol=1e-3)
    assert np.all(p.alpha[inner] > 0.999) and np.all(p.alpha[outer] == 0) and np.all(p.albedo[outer] == 0)
    skin = inner & (u < 0.5 - margin)
    not_skin = inner & (u > 0.5 + margin)
    assert np.all(p.mask[skin] > 0.999) and np.all(p.mask[not_skin] < 1e-3)
    assert np.allclose(p.normal[inner], [0.0, 0.0, 1.0], atol=1e-3)
    assert np.all(p.normal[outer] == 0)


def front_light_env(h: int = 64) -> np.ndarray:
    """Light only from directions with z > 0.2 (so a tilted normal's lobe never dips below the quad's
    horizon), from the +X side and, weaker, the +Y side: tilting toward +u or +v changes the radiance
    by different amounts (+19 % and +5 %), so swapped or flipped tangent axes fail."""
    d = sphere.pixel_directions(h, 2 * h)
    base = np.clip(d[..., 2] - 0.2, 0.0, None) * (np.clip(d[..., 0], 0, None) ** 2 + 0.5 * np.clip(d[..., 1], 0, None) ** 2)
    return np.repeat(base[..., None], 3, axis=2).astype(np.float32)


@pytest.mark.parametrize("renderer", BACKENDS)
@pytest.mark.parametrize("tilt", ["u", "v"])
def test_tangent_space_normal_map_shades_like_the_mapped_normal(renderer, tilt):
    a = np.radians(25.0)
    n_ts = (np.sin(a), 0.0, np.cos(a)) if tilt == "u" else (0.0, np.sin(a), np.cos(a))
    albedo = np.full((8, 8, 3), 0.5, np.float32)
    scan = quad_scan(tex_px=8, normal_ts=n_ts, albedo=albedo)
    camera = CameraSpec(16, 16, intrinsics(16, 16, 20.0), look_at((0, 0, 0.5), (0, 0, 0)))
    env = front_light_env()
    img = render_passes(scene_for(camera, spp=64), renderer, scan=scan, env=env).image
    n_world = np.array(n_ts)  # quad: tangent +u = +X, bitangent +v = +Y, normal +Z
    expected = 0.5 / np.pi * sphere.irradiance_direct(env, n_world[None])[0]
    flat = 0.5 / np.pi * sphere.irradiance_direct(env, np.array([[0.0, 0.0, 1.0]]))[0]
    assert expected[0] / flat[0] - 1.0 > 0.04  # the tilt is visible in this light
    got = img[4:12, 4:12].reshape(-1, 3).mean(axis=0)
    assert np.allclose(got / expected, 1.0, atol=0.03)


@pytest.mark.parametrize("renderer", BACKENDS)
def test_output_folder_exposure_and_landmarks(renderer, tmp_path):
    scan = uv_sphere_scan(radius_m=0.1, segments=24, rings=12, albedo=(0.5, 0.5, 0.5))
    camera = CameraSpec(32, 32, intrinsics(32, 32, 30.0), look_at((0.0, 0.1, 0.6), (0, 0, 0)))
    to_cam = camera.position_m - scan.vertices_m
    cos = np.einsum("ij,ij->i", scan.vertex_normals, to_cam) / np.linalg.norm(to_cam, axis=1)
    ids = np.flatnonzero(np.abs(cos) > 0.1)[::7][:68]  # no grazing points: facing or clearly turned away
    scan = Scan(**{**scan.__dict__, "landmarks68_m": scan.vertices_m[ids] * 1.0})
    env = smooth_env(16)
    p1 = render_to_folder(scene_for(camera, spp=4, exposure=1.0), renderer, tmp_path / "e1", scan=scan, env=env)
    render_to_folder(scene_for(camera, spp=4, exposure=2.5), renderer, tmp_path / "e2", scan=scan, env=env)
    img1, img2 = read_exr(tmp_path / "e1" / "image.exr"), read_exr(tmp_path / "e2" / "image.exr")
    assert np.allclose(img1, p1.image) and np.allclose(img2, 2.5 * img1, rtol=1e-5)  # same seed, exposure only
    alpha = read_png(tmp_path / "e1" / "alpha.png")
    assert np.allclose(alpha, p1.alpha, atol=1 / 65535) and alpha.max() == 1.0 and alpha.min() == 0.0
    assert read_exr(tmp_path / "e1" / "normal.exr").shape == (32, 32, 3)
    record = json.loads((tmp_path / "e1" / "render.json").read_text())
    assert record["renderer"] == renderer and set(record["files"]) >= {"image.exr", "albedo.exr", "landmarks.json"}
    lm = json.loads((tmp_path / "e1" / "landmarks.json").read_text())
    xy, depth = project_points(camera.K_array, camera.world_to_camera_array, scan.landmarks68_m)
    assert np.allclose(np.array(lm["points_px"], float), xy)
    # A sphere point is visible exactly when it faces the camera (convex, nothing else in the scene).
    facing = cos[ids] > 0
    assert lm["visible"] == [bool(f) for f in facing] and 0 < sum(lm["visible"]) < 68


@pytest.mark.blender
@pytest.mark.mitsuba
def test_subsurface_is_a_blender_only_option():
    """Random-walk SSS (Blender) changes the image but keeps the mean radiance of the Lambertian sphere
    within a few percent (energy conserving, same albedo); Mitsuba refuses the option, never ignores it."""
    scan = uv_sphere_scan(radius_m=0.1, segments=32, rings=16, albedo=(0.7, 0.6, 0.5))
    camera = CameraSpec(24, 24, intrinsics(24, 24, 18.0), look_at((0, 0, 0.9), (0, 0, 0)))
    env = smooth_env(16)
    lambert = scene_for(camera, spp=16, bounces=4)
    sss = Scene(scan=lambert.scan, camera=camera, environment=lambert.environment,
                render=RenderSpec(spp=16, seed=1, max_bounces=4, subsurface_mm=1.0))
    a = render_passes(lambert, "blender", scan=scan, env=env)
    b = render_passes(sss, "blender", scan=scan, env=env)
    inner = a.alpha > 0.999
    ratio = b.image[inner].mean(axis=0) / a.image[inner].mean(axis=0)
    assert np.all(np.abs(ratio - 1.0) < 0.08) and not np.allclose(a.image, b.image)
    assert np.allclose(a.albedo, b.albedo)  # the albedo target is unchanged
    with pytest.raises(ValueError, match="Blender-only"):
        render_passes(sss, "mitsuba", scan=scan, env=env)


@pytest.mark.mitsuba
def test_render_cli_reads_a_scene_json_with_relative_paths(tmp_path):
    """`datagen render` on a JSON whose scan and HDRI paths are relative to the JSON's folder gives the
    the same pixels as rendering that scene through the library with the scan loaded from its folder."""
    from datagen.cli import main
    from manifests.imageio import write_exr
    from renderers.scan import load_scan, write_scan
    from renderers.scene import write_scene

    scan = uv_sphere_scan(radius_m=0.1, segments=16, rings=8, albedo=(0.3, 0.6, 0.2))
    write_scan(scan, tmp_path / "data" / "scan", texture_format="exr")
    env = smooth_env(32)  # 64x32: the smallest map load_map accepts
    write_exr(tmp_path / "data" / "env.exr", env)
    camera = CameraSpec(16, 16, intrinsics(16, 16, 30.0), look_at((0, 0, 0.5), (0, 0, 0)))
    scene = Scene(scan=tmp_path / "data" / "scan", camera=camera,
                  environment=EnvironmentSpec(tmp_path / "data" / "env.exr", sphere.rotation_y(0.5), 1.5),
                  render=RenderSpec(spp=8, seed=2, max_bounces=2))
    write_scene(scene, tmp_path / "scenes" / "s.json")
    assert json.loads((tmp_path / "scenes" / "s.json").read_text())["scan"] == "../data/scan"
    assert main(["render", str(tmp_path / "scenes" / "s.json"), "--renderer", "mitsuba", "--out",
                 str(tmp_path / "out")]) == 0
    direct = render_passes(scene, "mitsuba", scan=load_scan(tmp_path / "data" / "scan"), env=env)
    assert np.allclose(read_exr(tmp_path / "out" / "image.exr"), direct.image, atol=1e-5)
    assert np.allclose(read_exr(tmp_path / "out" / "albedo.exr"), direct.albedo, atol=1e-4)
    assert direct.albedo.max() > 0.5  # the sphere is in view


@pytest.mark.blender
@pytest.mark.mitsuba
def test_specular_lobe_agrees_between_backends():
    """A glossy, dark sphere (k_s = 0.3, rho = 0.05) under a map with a bright sun: the GGX lobe dominates,
    so a wrong alpha mapping (r vs r^2), lobe weight or Fresnel would show as a bias between the renderers."""
    from hdri.library import builtin_hdri_dir, load_map

    path = builtin_hdri_dir() / "sunrise.exr"
    env = load_map(path)
    base = uv_sphere_scan(radius_m=0.1, segments=48, rings=24, albedo=(0.05, 0.05, 0.05), specular=0.3 / 0.028)
    camera = CameraSpec(32, 32, intrinsics(32, 32, 18.0), look_at((0.3, 0.2, 0.8), (0, 0, 0)))
    scene = Scene(scan=Path("."), camera=camera, environment=EnvironmentSpec(path, sphere.rotation_y(2.0), 1.0),
                  render=RenderSpec(spp=64, seed=0, max_bounces=2))
    a = render_passes(scene, "blender", scan=base, env=env)
    b = render_passes(scene, "mitsuba", scan=base, env=env)
    inner = (a.alpha > 0.999) & (b.alpha > 0.999)
    spec_only = Scan(**{**base.__dict__, "diffuse_albedo": np.zeros_like(base.diffuse_albedo)})
    s = render_passes(scene, "mitsuba", scan=spec_only, env=env)
    assert s.image[inner].mean() > 0.5 * b.image[inner].mean()  # the specular lobe carries most of the light
    ratio = a.image[inner].mean(axis=0) / b.image[inner].mean(axis=0)
    assert np.all(np.abs(ratio - 1.0) < 0.03)
