"""Scene JSON round trip and validation; camera helpers against closed forms (no rendering)."""

from __future__ import annotations

import json
import math

import numpy as np
import pytest

from hdri.sphere import yaw_tilt_rotation
from renderers import camera as cam
from renderers.scene import (
    CameraSpec,
    EnvironmentSpec,
    RenderSpec,
    Scene,
    SceneError,
    load_scene,
    scene_to_dict,
    write_scene,
)


def _scene(tmp_path, **render) -> Scene:
    k = cam.intrinsics(96, 64, 30.0)
    w2c = cam.orbit_camera((0.0, 0.02, 0.0), 0.7, 10.0, -20.0)
    return Scene(
        scan=tmp_path / "scans" / "head",
        camera=CameraSpec(96, 64, k, w2c),
        environment=EnvironmentSpec(tmp_path / "maps" / "sky.exr", yaw_tilt_rotation(0.3, 0.1), 1.7),
        render=RenderSpec(**render),
    )


def test_round_trip_with_relative_paths(tmp_path):
    scene = _scene(tmp_path, spp=16, seed=3, max_bounces=2)
    path = tmp_path / "scenes" / "a.json"
    write_scene(scene, path)
    data = json.loads(path.read_text())
    assert data["scan"] == "../scans/head" and data["environment"]["hdri"] == "../maps/sky.exr"
    back = load_scene(path)
    assert back.scan.resolve() == scene.scan.resolve()
    assert back.environment.hdri.resolve() == scene.environment.hdri.resolve()
    assert back.camera == scene.camera and back.render == scene.render
    assert back.environment.env_to_world == scene.environment.env_to_world
    assert back.environment.exposure == scene.environment.exposure
    assert scene_to_dict(back, path.parent) == data


def test_relative_paths_resolve_against_the_json_folder(tmp_path):
    scene = _scene(tmp_path)
    data = scene_to_dict(scene)
    data["scan"] = "scan_here"
    data["environment"]["hdri"] = "../env.hdr"
    del data["render"]  # optional: defaults apply
    sub = tmp_path / "deep" / "er"
    sub.mkdir(parents=True)
    (sub / "s.json").write_text(json.dumps(data))
    back = load_scene(sub / "s.json")
    assert back.scan == sub / "scan_here"
    assert back.environment.hdri.resolve() == (tmp_path / "deep" / "env.hdr").resolve()
    assert back.render == RenderSpec()


@pytest.mark.parametrize(
    ("section", "key"), [(None, "lights"), ("camera", "fov"), ("environment", "scale"), ("render", "denoise")]
)
def test_unknown_keys_are_rejected_with_file_and_key(tmp_path, section, key):
    data = scene_to_dict(_scene(tmp_path))
    (data if section is None else data[section])[key] = 1
    path = tmp_path / "bad.json"
    path.write_text(json.dumps(data))
    with pytest.raises(SceneError) as err:
        load_scene(path)
    assert key in str(err.value) and str(path) in str(err.value)


@pytest.mark.parametrize(
    "mutate",
    [
        lambda d: d["camera"].__setitem__("K", [[100, 5, 10], [0, 100, 10], [0, 0, 1]]),  # skew
        lambda d: d["camera"]["world_to_camera"][0].__setitem__(0, 2.0),  # not rigid
        lambda d: d["environment"].__setitem__("env_to_world", [[1, 0, 0], [0, 1, 0], [0, 0, -1]]),  # reflection
        lambda d: d["environment"].__setitem__("exposure", 0.0),
        lambda d: d["render"].__setitem__("spp", 0),
        lambda d: d["render"].__setitem__("spp", 1.5),
        lambda d: d["render"].__setitem__("pixel_filter", "gaussian"),
        lambda d: d.pop("camera"),
        lambda d: d.__setitem__("scan", 3),
    ],
)
def test_invalid_values_are_rejected(tmp_path, mutate):
    data = scene_to_dict(_scene(tmp_path))
    mutate(data)
    path = tmp_path / "bad.json"
    path.write_text(json.dumps(data))
    with pytest.raises(SceneError):
        load_scene(path)


def test_look_at_is_an_opencv_camera():
    m = cam.look_at((0.0, 0.0, 2.0), (0.0, 0.0, 0.0))
    k = cam.intrinsics(100, 80, 40.0)
    xy, z = cam.project_points(k, m, np.array([[0, 0, 0], [0.1, 0, 0], [0, 0.1, 0]], float))
    assert np.allclose(xy[0], [50.0, 40.0]) and np.allclose(z, 2.0)
    assert xy[1, 0] > 50.0 and math.isclose(xy[1, 1], 40.0)  # world +X appears to the right
    assert xy[2, 1] < 40.0  # world +Y (up) appears toward the top row
    assert np.allclose(xy[1, 0] - 50.0, k[0, 0] * 0.1 / 2.0)  # pinhole closed form


def test_backends_refuse_non_square_pixels_by_name():
    """Both backends take one focal length: fx != fy is refused (naming the backend) before any renderer loads;
    fx == fy to 1e-6 relative passes with ``K`` as given."""
    from renderers.blender_backend import camera_params

    k = np.asarray(cam.intrinsics(96, 64, 30.0), float)
    w2c = cam.orbit_camera((0.0, 0.0, 0.0), 0.7, 0.0, 0.0)
    np.testing.assert_array_equal(CameraSpec(96, 64, k, w2c).square_pixel_K("Mitsuba"), k)
    near = k.copy()
    near[1, 1] *= 1 + 1e-7
    assert camera_params(CameraSpec(96, 64, near, w2c))["lens"] > 0
    wide = k.copy()
    wide[1, 1] *= 1.01
    for name in ("Mitsuba", "Blender"):
        with pytest.raises(ValueError, match=f"{name} backend needs square pixels"):
            CameraSpec(96, 64, wide, w2c).square_pixel_K(name)
    with pytest.raises(ValueError, match="Blender backend needs square pixels"):
        camera_params(CameraSpec(96, 64, wide, w2c))


@pytest.mark.mitsuba
def test_mitsuba_sensor_refuses_non_square_pixels():
    from renderers.mitsuba_backend import sensor_dict

    k = np.asarray(cam.intrinsics(96, 64, 30.0), float)
    k[1, 1] *= 1.01
    with pytest.raises(ValueError, match="Mitsuba backend needs square pixels"):
        sensor_dict(CameraSpec(96, 64, k, cam.orbit_camera((0.0, 0.0, 0.0), 0.7, 0.0, 0.0)), 4)


def test_orbit_views_look_at_the_centre_from_the_stated_side():
    centre = np.array([0.01, 0.05, -0.02])
    for pitch, yaw in cam.view_grid():
        m = cam.orbit_camera(centre, 0.8, pitch, yaw)
        spec = CameraSpec(64, 64, cam.intrinsics(64, 64, 20.0), m)
        offset = spec.position_m - centre
        assert np.isclose(np.linalg.norm(offset), 0.8)
        assert np.isclose(math.degrees(math.asin(offset[1] / 0.8)), pitch)
        assert np.isclose(math.degrees(math.atan2(offset[0], offset[2])), yaw)
        xy, _ = cam.project_points(spec.K_array, m, centre[None])
        assert np.allclose(xy[0], [32.0, 32.0])
    grid = cam.view_grid()
    assert len(grid) == 84 and grid[0] == (-35.0, -60.0) and grid[-1] == (35.0, 60.0)


def test_framing_fills_the_requested_fraction():
    rng = np.random.default_rng(np.random.SeedSequence([7]))
    pts = rng.normal(size=(500, 3)) * [0.08, 0.11, 0.1] + [0.0, 0.03, 0.0]
    for pitch, yaw in [(0.0, 0.0), (25.0, -40.0), (-35.0, 60.0)]:
        spec = cam.framed_camera(pts, 128, 96, pitch, yaw, fov_x_deg=25.0, fill=0.8)
        xy, z = cam.project_points(spec.K_array, spec.world_to_camera_array, pts)
        assert np.all(z > 0)
        reach = max(np.max(np.abs(xy[:, 0] - 64.0)) / 64.0, np.max(np.abs(xy[:, 1] - 48.0)) / 48.0)
        assert np.isclose(reach, 0.8, atol=1e-9)
