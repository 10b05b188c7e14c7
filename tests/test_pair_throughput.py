"""What the throughput work of issue 13 must not change: the one-render first-hit passes equal the former
formulations sample for sample (Mitsuba: ``aov``/``path`` + area emitter; Cycles: one emission render per
pass); per-scan caches return the same objects for the same scan and new ones for changed content; grouped
OLAT calls cover every item once, in plan order."""

from __future__ import annotations

import dataclasses
import functools
import gc
import json
import os

import numpy as np
import pytest

from renderers.camera import framed_camera
from renderers.material import _PER_OBJECT, material_textures
from renderers.synth_scan import synth_head


@pytest.mark.mitsuba
def test_first_hit_integrator_equals_the_aov_path_formulation():
    """The first-hit integrator (one intersection, textures read at the hit) against the formulation it
    replaced, written out independently here: Mitsuba's ``aov`` integrator (``albedo``, ``sh_normal``) around
    ``path`` with ``max_depth = 1`` and the mesh as an area emitter of the skin-mask texture. Same sensor,
    sampler and seed, so the same camera samples: the passes must agree to float precision."""
    import renderers.mitsuba_backend as mb
    from renderers.passes import aux_spp
    from renderers.scene import EnvironmentSpec, RenderSpec, Scene

    mi = mb.mitsuba()
    scan = synth_head(3, texture_size_px=64, resolution=32)
    camera = framed_camera(scan.vertices_m, 48, 48, 10.0, -25.0)
    scene = Scene(scan=".", camera=camera, environment=EnvironmentSpec("unused.exr", np.eye(3), 1.0),
                  render=RenderSpec(spp=64, seed=7, max_bounces=2))
    new = mb.render_first_hit(scene, scan, None)

    tex = mb.scan_textures(mi, material_textures(scan))
    spp = aux_spp(scene.render)
    old_scene = mi.load_dict({
        "type": "scene",
        "integrator": {"type": "aov", "aovs": "albedo:albedo,nn:sh_normal",
                       "integrator": {"type": "path", "max_depth": 1, "hide_emitters": False}},
        "sensor": mb.sensor_dict(camera, spp),
        "scan": mb.build_mesh(mi, scan, {"type": "twosided", "bsdf": {"type": "diffuse", "reflectance": tex["diffuse"]}},
                              emitter={"type": "area", "radiance": tex["mask"]}),
    })  # fmt: skip
    mi.render(old_scene, seed=scene.render.seed + 1, spp=spp)
    old = mb._channels(old_scene.sensors()[0].film())
    assert new["A"].mean() > 0.2  # the head covers the frame
    np.testing.assert_allclose(new["A"], old["A"], atol=2e-5, err_msg="A")
    # The back-face convention (docs/rendering.md) decides the side by the geometric normal, the old emitter by
    # the shading frame: they disagree only for the odd silhouette sample, so at most a few pixels differ, and
    # each by at most one camera sample's share (1 / spp of a value in [0, 1]; 2 / spp for normals in [-1, 1]).
    for name in ("R", "albedo.R", "albedo.G", "albedo.B", "nn.X", "nn.Y", "nn.Z"):
        diff = np.abs(new[name] - old[name])
        assert (diff > 2e-5).mean() < 0.005, name
        assert diff.max() <= (2.0 if name.startswith("nn") else 1.0) / spp + 2e-5, name



def _emission_render(ba, bl_scene, data, tmp, name, colour, spp, seed):
    """The former Cycles formulation of one first-hit pass, written out here: a render of its own whose material
    is ``Emission(colour(tree, geometry))`` of strength 1, black world, transparent film, 0 bounces, read
    back from the Combined pass (RGBA)."""
    mat = ba.new_material(f"old_{name}")
    tree = mat.node_tree
    geo = ba.new_node(tree, "ShaderNodeNewGeometry")
    emit = ba.new_node(tree, "ShaderNodeEmission")
    emit.inputs["Strength"].default_value = 1.0
    ba.link(tree, colour(tree, geo), emit.inputs["Color"])
    ba.link(tree, emit.outputs["Emission"], ba.material_output(tree).inputs["Surface"])
    ba.disable_emission_sampling(mat)
    data["mesh"].materials[0] = mat
    ba.configure_cycles(bl_scene, bl_scene.render.resolution_x, bl_scene.render.resolution_y, spp, seed, 1)
    ba.set_transparent_film(bl_scene, True)
    bl_scene.world = data["black_world"]
    path = tmp / f"old_{name}.exr"
    ba.configure_exr_output(bl_scene, path)
    ba.render_still()
    return ba.read_rgba_exr(path)


@pytest.mark.blender
@pytest.mark.slow
def test_cycles_aux_render_equals_one_emission_render_per_pass(tmp_path):
    """The one auxiliary Cycles render (colour AOVs for albedo, mask and normal, Combined alpha for coverage) of
    an open head (back faces seen through the neck and mouth) against the formulation it replaced: one emission
    render per pass of the same back-face convention (docs/rendering.md), from the backend's node helpers:
    texture · (1 − Backfacing) (``front_only``) for albedo and mask, ``0.5 n + 0.5`` of Normal (front) or True
    Normal (back) (``front_or_true_normal``) decoded as ``2 c − alpha``. Same spp and seed, so the same camera
    samples: the passes must agree to float precision."""
    import bpy

    import renderers.blender_adapter as ba
    import renderers.blender_backend as bb
    from renderers.passes import aux_spp, normalise_normals
    from renderers.scene import EnvironmentSpec, RenderSpec, Scene

    scan = synth_head(3, texture_size_px=64, resolution=32, open_neck=True, open_mouth=True)
    camera = framed_camera(scan.vertices_m, 48, 48, -35.0, -25.0)  # from below: the neck opening is in view
    scene = Scene(scan=".", camera=camera, environment=EnvironmentSpec("unused.exr", np.eye(3), 1.0),
                  render=RenderSpec(spp=64, seed=7, max_bounces=2))
    env = np.full((8, 16, 3), 0.5, np.float32)
    new = bb.render(scene, scan, env)

    spp = aux_spp(scene.render)
    data = bb.build_scene(scene, scan, env)
    bl_scene = bpy.context.scene
    ba.configure_cycles(bl_scene, camera.width, camera.height, spp, scene.render.seed, 1)
    images = {img.name: img for img in bpy.data.images}

    def texture(image_name):
        return lambda tree, geo: bb.front_only(tree, geo, ba.image_texture(tree, images[image_name]).outputs["Color"])

    def encoded_normal(tree, geo):
        enc = ba.new_node(tree, "ShaderNodeVectorMath", operation="MULTIPLY_ADD")
        ba.link(tree, bb.front_or_true_normal(tree, geo, geo.outputs["Normal"]), enc.inputs[0])
        enc.inputs[1].default_value = (0.5, 0.5, 0.5)
        enc.inputs[2].default_value = (0.5, 0.5, 0.5)
        return enc.outputs["Vector"]

    try:
        old = {name: _emission_render(ba, bl_scene, data, tmp_path, name, colour, spp, scene.render.seed)
               for name, colour in (("albedo", texture("diffuse")), ("mask", texture("mask")),
                                    ("normal", encoded_normal))}  # fmt: skip
    finally:
        ba.purge_all()
    alpha = np.clip(old["albedo"][..., 3], 0.0, 1.0)
    normal = normalise_normals((2.0 * old["normal"][..., :3] - old["normal"][..., 3:4]) @ bb.WORLD_TO_BLENDER, alpha)
    assert 0.2 < alpha.mean() < 0.9 and new.mask.max() > 0.5
    back = (alpha > 0.99) & (old["albedo"][..., :3].max(axis=-1) < 1e-6)  # only the inside seen: the holes
    assert back.sum() >= 3, "the view must see back faces"
    np.testing.assert_array_equal(new.alpha, alpha)
    np.testing.assert_allclose(new.albedo, old["albedo"][..., :3], atol=1e-6)
    np.testing.assert_allclose(new.mask, old["mask"][..., 0], atol=1e-6)
    np.testing.assert_allclose(new.normal, normal, atol=1e-5)


def test_material_textures_once_per_scan_object_and_new_for_new_content():
    scan = synth_head(1, texture_size_px=32, resolution=24)
    first = material_textures(scan)
    assert material_textures(scan) is first
    brighter = dataclasses.replace(scan, diffuse_albedo=np.clip(scan.diffuse_albedo * 0.5, 0, 1))
    other = material_textures(brighter)
    assert other is not first
    np.testing.assert_allclose(other.diffuse, 0.5 * first.diffuse, atol=1e-6)
    key = (id(brighter), "material_textures")
    assert key in _PER_OBJECT
    del brighter, other
    gc.collect()
    assert key not in _PER_OBJECT  # freed with its scan (other tests' entries may be freed too)


def test_scan_source_reloads_a_scan_whose_files_changed(tmp_path):
    from datagen.pairs.sources.scan import _scan
    from renderers.scan import write_scan

    folder = tmp_path / "head"
    write_scan(synth_head(2, texture_size_px=32, resolution=24), folder)
    a = _scan(str(folder))
    assert _scan(str(folder)) is a
    meta = folder / "scan.json"
    data = json.loads(meta.read_text())
    data["licence"] = "CC0 (edited)"
    meta.write_text(json.dumps(data))
    st = meta.stat()
    os.utime(meta, ns=(st.st_atime_ns, st.st_mtime_ns + 10**9))
    b = _scan(str(folder))
    assert b is not a and b.licence == "CC0 (edited)"


def test_group_calls_cover_every_item_once_in_plan_order_balanced_over_workers():
    from datagen.pairs.engine import GROUP_MAX_ITEMS, group_calls

    def job(k: int, view: str) -> tuple[str, tuple]:
        item = {"index": k, "sample_id": f"olat-s-{view}-{k:03d}", "source": "olat", "subject": "s", "view": view,
                "pitch_deg": 0.0, "yaw_deg": 0.0, "hdri": {}, "renderer": "linear", "spp": 0, "seed": k,
                "split": "train", "resolution_px": 64}  # fmt: skip
        return item["sample_id"], (item, {"ctx": 1}, "/out")

    todo = [job(k, "Cam00") for k in range(70)] + [job(70 + k, "Cam01") for k in range(5)]
    for workers in (1, 2, 3):
        calls = group_calls(todo, workers)
        flat = [item["sample_id"] for items, _, _ in calls for item in items]
        assert flat == [sid for sid, _ in todo]
        assert all(len({i["view"] for i in items}) == 1 for items, _, _ in calls)  # one subject-camera per call
        assert all(len(items) <= GROUP_MAX_ITEMS for items, _, _ in calls)
        cam0 = [len(items) for items, _, _ in calls if items[0]["view"] == "Cam00"]
        assert len(cam0) % workers == 0 and max(cam0) - min(cam0) <= 1  # equal shares for every worker
    assert [len(items) for items, _, _ in group_calls(todo[:3], 4)] == [1, 1, 1]  # never an empty call


# A grouped source for the engine test below: the closed-form source, grouped by subject, that can be made
# to break after some items of each group.
FAIL_AFTER: dict[str, int | None] = {"after": None}


def group_key(item) -> str:
    return item.subject


def produce_group(items, context, shared):
    from datagen.pairs.sources import analytic

    for pos, item in enumerate(items):
        if FAIL_AFTER["after"] is not None and pos >= FAIL_AFTER["after"]:
            raise RuntimeError("the group broke")
        yield pos, functools.partial(analytic.produce, item, context)


def test_grouped_engine_path_publishes_the_same_samples_and_records_a_broken_group(builtin_library, tmp_path,
                                                                                  monkeypatch):
    import datagen.pairs.engine as engine
    from datagen.jobs import JobConfig
    from datagen.pairs.plan import PlanConfig, Subject, build_plan, scan_view_name
    from datagen.pairs.run import generate
    from manifests import read_table

    views = tuple((scan_view_name(p, y), float(p), float(y)) for p in (-20, 20) for y in (-40, 0, 40))
    subjects = [Subject(f"sphere{k:03d}", views) for k in range(2)]
    cfg = PlanConfig(source="analytic", hdri_library=str(builtin_library), per_view=1, renderer="closed-form", spp=0,
                     resolution_px=24)  # fmt: skip
    ctx = {"hdri_library": str(builtin_library)}
    quiet = JobConfig(progress=False)
    plain = generate(subjects, cfg, ctx, tmp_path / "plain", quiet)

    monkeypatch.setitem(engine.GROUPED_SOURCES, "analytic", __name__)
    monkeypatch.setattr(engine, "GROUP_MAX_ITEMS", 4)  # groups of 6 items: two calls each
    grouped = generate(subjects, cfg, ctx, tmp_path / "grouped", quiet)
    assert grouped.result.produced == len(build_plan(subjects, cfg)) == 12
    assert read_table(plain.manifest).to_pylist() == read_table(grouped.manifest).to_pylist()

    monkeypatch.setitem(FAIL_AFTER, "after", 2)  # every call produces two items, then breaks
    broken = generate(subjects, cfg, ctx, tmp_path / "broken", quiet)
    assert broken.result.produced == 8 and len(broken.result.failed) == 4  # four calls of three items: the third of each fails
    failure = json.loads((tmp_path / "broken" / "failures" / f"{broken.result.failed[0]}.json").read_text())
    assert "the group broke" in failure["error"] and "produce_group" in failure["traceback"]
    monkeypatch.setitem(FAIL_AFTER, "after", None)
    again = generate(subjects, cfg, ctx, tmp_path / "broken", quiet)
    assert again.result.produced == 4 and not again.result.failed
    assert read_table(again.manifest).to_pylist() == read_table(plain.manifest).to_pylist()
