"""Back faces, one convention in both backends (docs/rendering.md, "Back faces"): a sphere with its top cap cut
away, seen from above so that camera rays enter the hole and hit the inside. Against an analytic ray trace of
the ideal open sphere (8x8 rays per pixel): alpha = any hit, mask and albedo = front hits only, shadow 0 on the
inside, normal = the geometric normal flipped toward the camera where only the inside is seen."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from datagen.consistency import soft_iou, uv_sphere_scan
from manifests.imageio import write_exr

RADIUS = 0.1
RINGS = 48
CAP_Y = RADIUS * float(np.cos(np.pi * 20 / RINGS))  # the height of ring 20: faces above it are removed, so the
# rim of the mesh is exactly the analytic rim (a 96-gon at this height)
SIZE = 64
SUB = 8


def open_sphere(tmp_path):
    from renderers.scan import write_scan

    scan = uv_sphere_scan(radius_m=RADIUS, segments=96, rings=RINGS, albedo=(0.6, 0.5, 0.4), texture_px=8)
    centroid_y = scan.vertices_m[scan.faces].mean(axis=1)[:, 1]
    faces = scan.faces[centroid_y < CAP_Y]
    used = np.unique(faces)
    remap = np.full(len(scan.vertices_m), -1, np.int64)
    remap[used] = np.arange(len(used))
    scan = dataclasses.replace(scan, vertices_m=scan.vertices_m[used], uvs=scan.uvs[used], vertex_normals=scan.vertex_normals[used],
                               faces=remap[faces], scan_id="open_sphere")  # fmt: skip
    return write_scan(scan, tmp_path / "open_sphere", texture_format="exr")


def analytic(camera) -> dict[str, np.ndarray]:
    """Per pixel: fraction of rays hitting anything, the outside (front), and the mean flipped normal of the
    rays that hit only the inside (back)."""
    k, w2c = camera.K_array, camera.world_to_camera_array
    c2w = np.linalg.inv(w2c)
    offs = (np.arange(SUB) + 0.5) / SUB
    xs = (np.arange(SIZE)[:, None] + offs[None, :]).reshape(-1)
    u, v = np.meshgrid(xs, xs)  # u: column, v: row (continuous pixel coordinates)
    d_cam = np.stack([(u - k[0, 2]) / k[0, 0], (v - k[1, 2]) / k[1, 1], np.ones_like(u)], axis=-1)
    d = d_cam @ c2w[:3, :3].T
    d /= np.linalg.norm(d, axis=-1, keepdims=True)
    o = c2w[:3, 3]
    b = d @ o
    disc = b**2 - (o @ o - RADIUS**2)
    hit_sphere = disc > 0
    sq = np.sqrt(np.clip(disc, 0, None))
    p1 = o + (-b - sq)[..., None] * d
    p2 = o + (-b + sq)[..., None] * d
    front = hit_sphere & (p1[..., 1] < CAP_Y)
    back = hit_sphere & ~front & (p2[..., 1] < CAP_Y)
    n_back = -p2 / RADIUS  # the inside seen from outside: the outward normal flipped toward the camera

    def pool(a):
        return a.reshape(SIZE, SUB, SIZE, SUB, *a.shape[2:]).mean(axis=(1, 3))

    return {"alpha": pool((front | back).astype(float)), "front": pool(front.astype(float)),
            "back": pool(back.astype(float)), "n_back": pool(np.where(back[..., None], n_back, 0.0))}  # fmt: skip


@pytest.fixture(scope="module")
def open_scene(tmp_path_factory):
    from renderers.camera import framed_camera
    from renderers.scan import load_scan
    from renderers.scene import EnvironmentSpec, RenderSpec, Scene

    tmp = tmp_path_factory.mktemp("back_faces")
    folder = open_sphere(tmp)
    scan = load_scan(folder)
    env = np.full((32, 64, 3), 0.5, np.float32)
    env[4:6, 30:34] = 400.0  # a small bright light high above: the shadow pass's key light
    write_exr(tmp / "env.exr", env)
    camera = framed_camera(scan.vertices_m, SIZE, SIZE, pitch_deg=50.0, yaw_deg=20.0, fill=0.8)
    scene = Scene(scan=folder, camera=camera, environment=EnvironmentSpec(hdri=tmp / "env.exr"),
                  render=RenderSpec(spp=64, max_bounces=2, shadow_pass=True))  # fmt: skip
    return scene, scan, env, analytic(camera)


@pytest.mark.parametrize("backend", [pytest.param("mitsuba", marks=pytest.mark.mitsuba), pytest.param("blender", marks=pytest.mark.blender)])
def test_back_face_convention(open_scene, backend):
    from renderers.outputs import render_passes

    scene, scan, env, truth = open_scene
    assert truth["back"].sum() > 0.1 * truth["alpha"].sum()  # the inside is well in view
    p = render_passes(scene, backend, scan, env)
    assert soft_iou(p.alpha, truth["alpha"]) > 0.98
    assert soft_iou(p.mask, truth["front"]) > 0.98  # the inside is not skin
    np.testing.assert_allclose(p.albedo[..., 0], 0.6 * p.mask, atol=2e-3)  # albedo only where the outside is seen
    inside = truth["back"] > 0.999
    # a lit sample is a front sample: shadow <= mask (the skin texture is 1), up to one sample of 64 where the
    # two passes' samples differ; the inside itself holds (almost) nothing
    assert (p.shadow <= p.mask + 1.0 / 64 + 1e-6).all()
    assert p.shadow[inside].mean() < 0.01 and p.mask[inside].mean() < 0.01 and np.abs(p.albedo[inside]).mean() < 0.01
    n_true = truth["n_back"][inside] / np.linalg.norm(truth["n_back"][inside], axis=-1, keepdims=True)
    cos = (p.normal[inside] * n_true).sum(-1)
    assert np.percentile(cos, 5) > 0.99  # the flipped geometric normal (facets: within ~8 degrees)
    assert np.all(np.isfinite(p.image)) and p.image[inside].mean() > 0  # the inside is lit through the hole


def _boundary_edges(scan) -> np.ndarray:
    """Edges (in welded vertex ids: seams are split in UV only) used by exactly one triangle."""
    f = np.asarray(scan.source_vertex_ids)[scan.faces]
    e = np.sort(np.concatenate([f[:, [0, 1]], f[:, [1, 2]], f[:, [2, 0]]]), axis=1)
    uniq, counts = np.unique(e, axis=0, return_counts=True)
    return uniq[counts == 1]


def test_open_heads_are_open_where_real_scans_are(tmp_path):
    from datagen.cli import main as datagen_main
    from renderers.scan import load_scan
    from renderers.synth_scan import head_params, synth_head

    closed = synth_head(4, texture_size_px=16)
    assert len(_boundary_edges(closed)) == 0  # a closed surface: every edge has two triangles
    p = head_params(4)
    for neck, mouth in ((True, False), (False, True)):
        scan = synth_head(4, texture_size_px=16, open_neck=neck, open_mouth=mouth)
        edges = _boundary_edges(scan)
        assert len(edges) > 10 and scan.scan_id == "synth_head_0004_open"
        rim = np.asarray(scan.vertices_m)[[int(np.nonzero(scan.source_vertex_ids == v)[0][0]) for v in np.unique(edges)]]
        if neck:  # the rim is the lowest part of the head
            assert rim[:, 1].max() < scan.vertices_m[:, 1].min() + 0.35 * np.ptp(scan.vertices_m[:, 1])
        else:  # the rim is the mouth: on the front, at the mouth's height, between the corners
            assert rim[:, 2].min() > 0 and np.abs(rim[:, 1] - p.mouth_y_m).max() < 0.006
            assert np.abs(rim[:, 0]).max() < 1.1 * p.mouth_half_width_m
        assert scan.landmarks68_m is not None and scan.landmarks68_m.shape == (68, 3)
    assert datagen_main(["-q", "scan", "synth", "--out", str(tmp_path), "--open-neck", "--open-mouth", "--texture-size", "16"]) == 0
    assert len(_boundary_edges(load_scan(tmp_path / "synth_head_0000_open"))) > 20
