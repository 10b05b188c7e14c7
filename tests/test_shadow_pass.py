"""The shadow-mask pass against an independent ray-traced expectation, between backends, and end to end.

Scene: a UV sphere (radius 8 cm) hovering 12 cm above a 60 cm square floor, seen from above and in
front, lit by a directional key light. The expectation is computed here in numpy from the camera rays:
an analytic sphere and plane, 8x8 sub-pixel rays per pixel (the box filter), a point counts as lit when
its normal faces the light and its shadow ray misses the sphere (docs/rendering.md, "Shadow mask").
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from datagen.consistency import THRESHOLDS, compare_renders, failures, soft_iou, uv_sphere_scan
from hdri import sphere
from hdri.frequency import key_light
from manifests.imageio import read_png
from renderers.camera import intrinsics, look_at
from renderers.outputs import render_passes
from renderers.passes import RenderPasses
from renderers.scan import Scan
from renderers.scene import (
    CameraSpec,
    EnvironmentSpec,
    RenderSpec,
    Scene,
    SceneError,
    load_scene,
    scene_from_dict,
    scene_to_dict,
    write_scene,
)

BACKENDS = [pytest.param("mitsuba", marks=pytest.mark.mitsuba), pytest.param("blender", marks=pytest.mark.blender)]
CENTRE_M = np.array([0.0, 0.12, 0.0])
RADIUS_M = 0.08
FLOOR_HALF_M = 0.3
SIZE_PX = 64
SPP = 64
# Key light in the map frame: pixel (row 9, column 6) of a 32x64 map, about 53 deg above the horizon
# toward -Z (+X a little), so the cast shadow falls toward the camera, in view.
MAP_HW = (32, 64)
KEY_PIXEL = (9, 6)


def key_map_direction() -> np.ndarray:
    return sphere.pixel_directions(*MAP_HW)[KEY_PIXEL]


def sphere_on_floor() -> Scan:
    """The UV sphere plus a two-triangle floor (y = 0, normal +Y) as one scan."""
    sph = uv_sphere_scan(radius_m=RADIUS_M, segments=64, rings=32, center_m=tuple(CENTRE_M))
    h = FLOOR_HALF_M
    quad = np.array([[-h, 0, h], [h, 0, h], [h, 0, -h], [-h, 0, -h]], float)
    faces = np.array([[0, 1, 2], [0, 2, 3]]) + len(sph.vertices_m)  # counter-clockwise seen from +Y
    return Scan(**{**sph.__dict__, "vertices_m": np.concatenate([sph.vertices_m, quad]),
                   "faces": np.concatenate([sph.faces, faces]), "uvs": np.concatenate([sph.uvs, np.full((4, 2), 0.5)]),
                   "vertex_normals": np.concatenate([sph.vertex_normals, np.tile([0.0, 1.0, 0.0], (4, 1))])})


CAMERA = CameraSpec(SIZE_PX, SIZE_PX, intrinsics(SIZE_PX, SIZE_PX, 48.0), look_at((0.0, 0.55, 0.42), (0.0, 0.02, 0.05)))


def scene_for(env_to_world=np.eye(3), key_light_dir=None, spp=SPP, hdri=Path("synthetic.exr"), scan=Path(".")) -> Scene:
    return Scene(scan=scan, camera=CAMERA, environment=EnvironmentSpec(hdri, env_to_world, 1.0, key_light_dir),
                 render=RenderSpec(spp=spp, seed=0, max_bounces=1, shadow_pass=True))


def key_env() -> np.ndarray:
    """A dim uniform sky with one bright pixel at KEY_PIXEL (its key light by construction)."""
    env = np.full((*MAP_HW, 3), 1e-3, np.float32)
    env[KEY_PIXEL] = 500.0
    return env


def _sphere_t(o: np.ndarray, d: np.ndarray) -> np.ndarray:
    """Nearest positive hit distance along unit rays (..., 3) from o (..., 3), inf on a miss."""
    oc = o - CENTRE_M
    b = np.sum(oc * d, -1)
    disc = b * b - (np.sum(oc * oc, -1) - RADIUS_M**2)
    root = np.sqrt(np.maximum(disc, 0.0))
    t0, t1 = -b - root, -b + root
    t = np.where(t0 > 1e-9, t0, t1)
    return np.where((disc > 0) & (t > 1e-9), t, np.inf)


def expected_shadow(light_world: np.ndarray, sub: int = 8) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Ray-traced (lit fraction, coverage, floor-only pixels) (H, W) for the analytic sphere and floor."""
    light = np.asarray(light_world, np.float64) / np.linalg.norm(light_world)
    k, c2w = CAMERA.K_array, CAMERA.camera_to_world_array
    o = c2w[:3, 3]
    lit = np.zeros((SIZE_PX, SIZE_PX))
    cover = np.zeros((SIZE_PX, SIZE_PX))
    floor_hits = np.zeros((SIZE_PX, SIZE_PX))
    ys, xs = np.mgrid[0:SIZE_PX, 0:SIZE_PX].astype(np.float64)
    for a in (np.arange(sub) + 0.5) / sub:
        for b in (np.arange(sub) + 0.5) / sub:
            d = np.stack([(xs + a - k[0, 2]) / k[0, 0], (ys + b - k[1, 2]) / k[1, 1], np.ones_like(xs)], -1)
            d = d @ c2w[:3, :3].T
            d /= np.linalg.norm(d, axis=-1, keepdims=True)
            t_s = _sphere_t(np.broadcast_to(o, d.shape), d)
            t_f = np.where(d[..., 1] < 0, -o[1] / np.where(d[..., 1] < 0, d[..., 1], -1.0), np.inf)
            p_f = o + t_f[..., None] * d
            on_floor = np.isfinite(t_f) & (np.abs(p_f[..., 0]) <= FLOOR_HALF_M) & (np.abs(p_f[..., 2]) <= FLOOR_HALF_M)
            t_f = np.where(on_floor, t_f, np.inf)
            hit_sphere = t_s < t_f
            hit = np.isfinite(np.minimum(t_s, t_f))
            p = o + np.where(hit, np.minimum(t_s, t_f), 0.0)[..., None] * d
            n = np.where(hit_sphere[..., None], (p - CENTRE_M) / RADIUS_M, [0.0, 1.0, 0.0])
            facing = hit & (n @ light > 0)
            blocked = np.isfinite(_sphere_t(p + 1e-7 * n, np.broadcast_to(light, p.shape)))
            lit += facing & ~blocked
            cover += hit
            floor_hits += hit & ~hit_sphere
    n2 = sub * sub
    return lit / n2, cover / n2, floor_hits == n2


def cast_shadow_centroid(shadow: np.ndarray, cover: np.ndarray, floor_only: np.ndarray) -> np.ndarray:
    """(x, y) pixel centroid of the shadow on the floor (covered but not lit), pixel centres at +0.5."""
    w = np.clip(cover - shadow, 0.0, 1.0) * floor_only
    ys, xs = np.mgrid[0 : shadow.shape[0], 0 : shadow.shape[1]] + 0.5
    return np.array([np.sum(w * xs), np.sum(w * ys)]) / np.sum(w)


_RENDERS: dict[tuple, RenderPasses] = {}


def rendered(renderer: str, rotation: str = "identity", spp: int = SPP) -> RenderPasses:
    """Cached renders of the sphere-on-floor scene under key_env(), key light found from the map."""
    key = (renderer, rotation, spp)
    if key not in _RENDERS:
        _RENDERS[key] = render_passes(scene_for(ROTATIONS[rotation], spp=spp), renderer, scan=sphere_on_floor(),
                                      env=key_env())
    return _RENDERS[key]


ROTATIONS = {"identity": np.eye(3), "yaw": sphere.rotation_y(0.7)}


# --------------------------------------------------------------------------- scene fields (no rendering)


def test_scene_fields_round_trip_and_validate(tmp_path):
    scene = scene_for(key_light_dir=(0.0, 2.0, 0.0), hdri=tmp_path / "m.exr", scan=tmp_path / "scan")
    assert scene.environment.key_light_dir == (0.0, 1.0, 0.0)  # normalised
    write_scene(scene, tmp_path / "s.json")
    data = json.loads((tmp_path / "s.json").read_text())
    assert data["render"]["shadow_pass"] is True and data["environment"]["key_light_dir"] == [0.0, 1.0, 0.0]
    back = load_scene(tmp_path / "s.json")
    assert back.render == scene.render and back.environment.key_light_dir == scene.environment.key_light_dir
    assert scene_to_dict(back, tmp_path) == data
    plain = scene_to_dict(Scene(scan=Path("s"), camera=CAMERA, environment=EnvironmentSpec(Path("m.exr"))))
    assert "key_light_dir" not in plain["environment"] and plain["render"]["shadow_pass"] is False
    assert scene_from_dict({**plain, "environment": {**plain["environment"], "key_light_dir": None}}).environment \
        .key_light_dir is None
    for section, key, value in [("environment", "key_light_dir", [0, 0, 0]), ("environment", "key_light_dir", [1, 0]),
                                ("environment", "key_light_dir", "up"), ("render", "shadow_pass", 1),
                                ("render", "shadow_pass", "yes"), ("render", "shadow_mask", True)]:
        bad = json.loads(json.dumps(plain))
        bad[section][key] = value
        with pytest.raises(SceneError, match=key):
            scene_from_dict(bad, source="bad.json")


def test_shadow_iou_joins_the_consistency_figures():
    mask = np.zeros((8, 8), np.float32)
    mask[2:6, 2:6] = 1.0
    img = np.zeros((8, 8, 3), np.float32)

    def passes(shadow):
        return RenderPasses(image=img, albedo=img, mask=mask, alpha=mask, normal=img, renderer="t",
                            renderer_version="0", shadow=shadow)

    a, b = mask.copy(), mask.copy()
    b[2:6, 2] = 0.0  # a quarter of the lit area disagrees
    fig = compare_renders(passes(a), passes(b))
    assert np.isclose(fig["shadow"]["iou"], 12 / 16)
    assert any("shadow" in f for f in failures(fig)) and "shadow" not in compare_renders(passes(None), passes(b))
    assert not any("shadow" in f for f in failures(compare_renders(passes(a), passes(a.copy()))))
    assert THRESHOLDS["shadow_iou"] == 0.98


# --------------------------------------------------------------------------- renders


def test_key_light_of_the_test_map_is_its_bright_pixel():
    d, score = key_light(key_env())
    assert np.allclose(d, key_map_direction(), atol=1e-9) and score > 0.9


def test_key_light_is_computed_once_per_map_and_equals_the_uncached_one(monkeypatch):
    import renderers.passes as passes
    from hdri import frequency

    calls = []

    def counted(image, *args, **kwargs):
        calls.append(image.shape)
        return key_light(image, *args, **kwargs)

    monkeypatch.setattr(passes, "_KEY_LIGHTS", type(passes._KEY_LIGHTS)())  # an empty cache: this test's own
    monkeypatch.setattr(frequency, "key_light", counted)
    first = key_env()
    moved = np.full_like(first, 1e-3)
    moved[MAP_HW[0] - 1 - KEY_PIXEL[0], MAP_HW[1] // 3] = 500.0  # another map: its key light elsewhere
    rotations = [np.eye(3), sphere.rotation_y(0.7), sphere.yaw_tilt_rotation(-1.1, 0.3)]
    for env in (first, moved, first.copy(), moved.copy()):  # the same pixels in a new array hit the cache
        for rot in rotations:
            got = passes.shadow_light_world(scene_for(env_to_world=rot), env)
            d_map, _ = key_light(env)  # uncached, computed here
            want = rot @ d_map
            assert np.array_equal(got, want / np.linalg.norm(want))
    assert calls == [first.shape, moved.shape]  # once per map, whatever its rotation
    assert not np.allclose(key_light(first)[0], key_light(moved)[0])  # the test could tell the maps apart
    first[0, 0] = 7.0  # changed pixels: a new key, recomputed (the dim pixel does not move the key light)
    passes.shadow_light_world(scene_for(), first)
    assert len(calls) == 3


@pytest.mark.parametrize("renderer", BACKENDS)
def test_shadow_mask_matches_a_ray_traced_expectation(renderer):
    p = rendered(renderer)
    light = key_map_direction()
    assert np.allclose(p.shadow_light_dir, light, atol=1e-9)  # env_to_world = I, key light from the map
    lit, cover, floor_only = expected_shadow(light)
    assert p.shadow.shape == (SIZE_PX, SIZE_PX) and p.shadow.dtype == np.float32
    assert p.shadow.min() >= 0.0 and p.shadow.max() <= 1.0 and np.all(p.shadow <= p.alpha + 1e-4)
    dark = np.clip(cover - lit, 0, 1)
    assert dark.sum() > 150 and (dark * floor_only).sum() > 60  # a sizeable cast shadow is in view
    assert soft_iou(p.shadow, lit) >= 0.97
    assert soft_iou(np.clip(p.alpha - p.shadow, 0, 1), dark) >= 0.97
    got = cast_shadow_centroid(p.shadow, p.alpha, floor_only)
    assert np.linalg.norm(got - cast_shadow_centroid(lit, cover, floor_only)) < 1.0
    # The test can fail: the light mirrored in x moves the shadow's centroid by several pixels.
    mirrored = expected_shadow(light * [-1.0, 1.0, 1.0])
    assert np.linalg.norm(got - cast_shadow_centroid(mirrored[0], mirrored[1], floor_only)) > 3.0


@pytest.mark.blender
@pytest.mark.mitsuba
def test_backends_agree_on_the_shadow_mask():
    a, b = rendered("blender"), rendered("mitsuba")
    assert soft_iou(a.shadow, b.shadow) >= 0.98
    assert soft_iou(np.clip(a.alpha - a.shadow, 0, 1), np.clip(b.alpha - b.shadow, 0, 1)) >= THRESHOLDS["shadow_iou"]


@pytest.mark.parametrize("renderer", BACKENDS)
def test_rotating_the_environment_moves_the_shadow_with_the_key_light(renderer):
    _, cover, floor_only = expected_shadow(key_map_direction())
    centroids = {}
    for rotation, rot in ROTATIONS.items():
        p = rendered(renderer, rotation)
        light = rot @ key_map_direction()
        assert np.allclose(p.shadow_light_dir, light, atol=1e-9)
        lit_r, cover_r, floor_r = expected_shadow(light)
        centroids[rotation] = cast_shadow_centroid(p.shadow, p.alpha, floor_r)
        assert np.linalg.norm(centroids[rotation] - cast_shadow_centroid(lit_r, cover_r, floor_r)) < 1.0
        assert soft_iou(np.clip(p.alpha - p.shadow, 0, 1), np.clip(cover_r - lit_r, 0, 1)) >= 0.97
    assert np.linalg.norm(centroids["yaw"] - centroids["identity"]) > 5.0


@pytest.mark.mitsuba
def test_render_cli_writes_the_shadow_mask_when_asked(tmp_path):
    """`datagen render` writes shadow.png (16-bit plain values) equal to the library's pass; an explicit
    key_light_dir overrides the map's key light (here the map's is straight up: no cast shadow on the floor)."""
    from datagen.cli import main
    from manifests.imageio import write_exr
    from renderers.scan import load_scan, write_scan

    write_scan(sphere_on_floor(), tmp_path / "scan", texture_format="exr")
    env = np.full((*MAP_HW, 3), 1e-3, np.float32)
    env[0] = 50.0  # the brightest light is the zenith
    write_exr(tmp_path / "env.exr", env)
    light = key_map_direction()
    scene = scene_for(key_light_dir=tuple(light), spp=16, hdri=tmp_path / "env.exr", scan=tmp_path / "scan")
    write_scene(scene, tmp_path / "s.json")
    assert main(["render", str(tmp_path / "s.json"), "--renderer", "mitsuba", "--out", str(tmp_path / "out")]) == 0
    shadow = read_png(tmp_path / "out" / "shadow.png")
    direct = render_passes(scene, "mitsuba", scan=load_scan(tmp_path / "scan"), env=env)
    assert np.allclose(shadow, direct.shadow, atol=1 / 65535)
    lit, cover, floor_only = expected_shadow(light)
    assert soft_iou(np.clip(direct.alpha - shadow, 0, 1), np.clip(cover - lit, 0, 1)) >= 0.95  # 16 spp
    record = json.loads((tmp_path / "out" / "render.json").read_text())
    assert "shadow.png" in record["files"] and np.allclose(record["shadow_light_dir_world"], light)
    # Without the option: no shadow.png, no shadow pass.
    off = Scene(scan=scene.scan, camera=CAMERA, environment=scene.environment, render=RenderSpec(spp=4, max_bounces=1))
    write_scene(off, tmp_path / "off.json")
    assert main(["render", str(tmp_path / "off.json"), "--renderer", "mitsuba", "--out", str(tmp_path / "o2")]) == 0
    assert not (tmp_path / "o2" / "shadow.png").exists()
    assert "shadow.png" not in json.loads((tmp_path / "o2" / "render.json").read_text())["files"]
