"""Blender Cycles backend (bpy 5.0 as a module): translates a :class:`~renderers.scene.Scene`.

Two Cycles renders of the same scene and camera (issue 13: one render per auxiliary pass paid Cycles' fixed
scene sync three more times):

1. ``image``: the shared material (renderers/material.py) ``Add(Diffuse(rho), Glossy GGX(r, k_s))`` with
   an optional tangent-space Normal Map node, under the environment (visible as background), at
   ``render.spp``; read from the Combined pass.
2. the auxiliary render, at ``renderers.passes.aux_spp(render)`` samples (the same count and seed as
   Mitsuba's first-hit pass): black world, transparent film, direct light only, one material
   (:func:`_aux_material`) whose colour AOVs (``AUX_AOVS``, written by the compositor's File Output node:
   the render's own file holds only Combined, see renderers/blender_adapter.py) are the first-hit lookups,
   box-filtered over each pixel and 0 where nothing is hit:

   - ``albedo``, ``mask``: the albedo and skin-mask textures;
   - ``normal``: the interpolated vertex normal (signed; AOVs are not clamped);
   - ``alpha``: the Combined alpha, i.e. the coverage;
   - ``shadow`` (only with ``render.shadow_pass``): the Combined colour, from one delta sun along the key
     light ``l`` with strength π and a Diffuse BSDF (shading normal N, no normal map) whose colour is
     ``[Ng·l > 0]·[N·l > 0] / max(N·l, 1e-4)``: each camera sample then contributes exactly V(l) (shadow
     ray) times the facing test instead of cos·V, so the box-filtered pixel is the lit fraction with no
     division of renders and no terminator noise (docs/rendering.md, "Shadow mask"). Shadow-terminator
     offsets are off for this render, so shadow rays start at the surface as in Mitsuba. Without the
     shadow pass no sun is linked and the surface is an unlit diffuse one (a zero-strength emission would
     be dropped by Cycles and leave the surface transparent: alpha 0, and AOVs of the surfaces behind).

   Back faces (docs/rendering.md): albedo, mask and shadow are gated by ``1 − Backfacing``; the normal
   there is ``True Normal``, which Cycles flips toward the camera. The values equal those of the former
   one-emission-render-per-pass formulation sample for sample (tests/test_pair_throughput.py).

With ``render.denoise = "oidn"`` the beauty render runs Cycles' built-in Intel Open Image Denoise (albedo +
normal guides, ``renderers.blender_adapter.set_denoising``); the auxiliary render never does (and, as for any
denoised render, takes 16 spp whatever the beauty's: ``renderers.passes.aux_spp``). With ``"oidn-demodulated"``
Cycles does not denoise: the auxiliary render also writes the normal-mapped shading normal
and the specular albedo (``GUIDE_AOVS``), and the beauty is denoised afterwards as Mitsuba's, divided by the
shading model of renderers/denoise.py (OIDN on the CPU through ``mitsuba-oidn``).

The material textures come from the per-scan cache of ``renderers.material.material_textures``.

Frames: Blender is Z-up; world→Blender is x_b = x, y_b = −z, z_b = y (``WORLD_TO_BLENDER``).
Blender's equirect lookup is u = 0.5 − atan2(y_b, x_b)/2π, v from z_b (tested against the
convention); the world shader feeds the Environment Texture with ``env_lookup_matrix(R)`` applied to
the ray direction (three dot products, no Euler angles), which reproduces the toolkit's mapping with
``env_to_world = R``. Version quirks live in renderers/blender_adapter.py.

Memory: every render starts and ends by removing all datablocks and purging orphans, so one process
can render many scenes (bench/bench_render.py measures the growth).
"""

from __future__ import annotations

import logging
import math
import tempfile
from pathlib import Path

import numpy as np

from renderers import blender_adapter as ba
from renderers.denoise import DEMODULATED
from renderers.material import material_textures
from renderers.passes import RenderPasses, aux_spp, normalise_normals
from renderers.scan import Scan
from renderers.scene import CameraSpec, Scene

log = logging.getLogger(__name__)

WORLD_TO_BLENDER = np.array([[1.0, 0.0, 0.0], [0.0, 0.0, -1.0], [0.0, 1.0, 0.0]])
# Maps a direction in the Blender frame of the *map* to the vector whose Blender equirect lookup equals
# the toolkit's lookup of the same map direction: Rz(+90 deg).
BLENDER_ENV_LOOKUP = np.array([[0.0, -1.0, 0.0], [1.0, 0.0, 0.0], [0.0, 0.0, 1.0]])
OPENCV_TO_BLENDER_CAMERA = np.diag([1.0, -1.0, -1.0, 1.0])
SENSOR_MM = 36.0

_initialised = False


_device = "CPU"


def _ensure_init() -> None:
    global _initialised, _device
    if not _initialised:
        ba.reset_factory()
        _device = ba.cycles_device()
        _initialised = True


def env_lookup_matrix(env_to_world: np.ndarray) -> np.ndarray:
    """3x3 matrix applied to the Blender-frame ray direction before Blender's equirect lookup."""
    c = WORLD_TO_BLENDER
    return BLENDER_ENV_LOOKUP @ c @ np.asarray(env_to_world, np.float64).T @ c.T


def camera_params(camera: CameraSpec) -> dict:
    """Blender camera data and object matrix for an OpenCV camera (square pixels only)."""
    k = camera.square_pixel_K("Blender")
    w, h = int(camera.width), int(camera.height)
    big = max(w, h)
    if w >= h:
        fit, lens = "HORIZONTAL", k[0, 0] * SENSOR_MM / w
    else:
        fit, lens = "VERTICAL", k[1, 1] * SENSOR_MM / h
    c4 = np.eye(4)
    c4[:3, :3] = WORLD_TO_BLENDER
    return {
        "sensor_fit": fit,
        "sensor_width": SENSOR_MM,
        "sensor_height": SENSOR_MM,
        "lens": float(lens),
        "shift_x": float((0.5 * w - k[0, 2]) / big),
        "shift_y": float((k[1, 2] - 0.5 * h) / big),
        "matrix_world": c4 @ camera.camera_to_world_array @ OPENCV_TO_BLENDER_CAMERA,
    }


SSS_RADIUS_RATIOS = (1.0, 0.2, 0.1)  # skin-like R, G, B mean free paths relative to render.subsurface_mm


def _normal_map(tree, images):
    """The tangent-space Normal Map node on the scan's normal texture (``images["normal"]``): its ``Normal``
    output, the shading normal of the beauty and of the demodulation guide."""
    t_nmap = ba.image_texture(tree, images["normal"])
    nmap = ba.new_node(tree, "ShaderNodeNormalMap", space="TANGENT", uv_map="UVMap")
    nmap.inputs[ba.NORMALMAP_STRENGTH].default_value = 1.0  # strength is baked into the texture
    ba.link(tree, t_nmap.outputs["Color"], nmap.inputs[ba.NORMALMAP_COLOR])
    return nmap.outputs["Normal"]


def _beauty_material(tree, tex, images, subsurface_mm: float = 0.0) -> None:
    out = ba.material_output(tree)
    t_diffuse = ba.image_texture(tree, images["diffuse"])
    t_spec = ba.image_texture(tree, images["specular"])
    if subsurface_mm > 0:  # production option, not part of the shared model (Mitsuba has no equivalent)
        diffuse = ba.subsurface_node(tree, subsurface_mm * 1e-3, SSS_RADIUS_RATIOS)
    else:
        diffuse = ba.new_node(tree, "ShaderNodeBsdfDiffuse")
        diffuse.inputs["Roughness"].default_value = 0.0  # pure Lambert (Oren-Nayar off)
    glossy = ba.glossy_node(tree, tex.roughness)
    ba.link(tree, t_diffuse.outputs["Color"], diffuse.inputs[ba.DIFFUSE_COLOR])
    ba.link(tree, t_spec.outputs["Color"], glossy.inputs[ba.GLOSSY_COLOR])
    if "normal" in images:
        mapped = _normal_map(tree, images)
        ba.link(tree, mapped, diffuse.inputs[ba.DIFFUSE_NORMAL])
        ba.link(tree, mapped, glossy.inputs[ba.GLOSSY_NORMAL])
    add = ba.new_node(tree, "ShaderNodeAddShader")
    ba.link(tree, diffuse.outputs[0], add.inputs[0])  # "BSDF" (Diffuse) or "BSSRDF" (Subsurface)
    ba.link(tree, glossy.outputs["BSDF"], add.inputs[1])
    ba.link(tree, add.outputs["Shader"], out.inputs["Surface"])


def front_only(tree, geo, value_socket):
    """``value · (1 − Backfacing)``: the back-face convention's 0 for albedo, mask and shadow (Cycles' emission
    is two-sided; docs/rendering.md, "Back faces")."""
    front = ba.new_node(tree, "ShaderNodeMath", operation="SUBTRACT")
    front.inputs[0].default_value = 1.0
    ba.link(tree, geo.outputs["Backfacing"], front.inputs[1])
    mul = ba.new_node(tree, "ShaderNodeVectorMath", operation="SCALE")
    ba.link(tree, value_socket, mul.inputs[0])
    ba.link(tree, front.outputs["Value"], mul.inputs["Scale"])
    return mul.outputs["Vector"]


def front_or_true_normal(tree, geo, normal_socket):
    """``normal_socket`` on front faces, ``True Normal`` on back faces (Cycles flips both ``Normal`` and ``True
    Normal`` of a back face toward the viewer): the back-face convention of the normal AOVs."""
    back = ba.new_node(tree, "ShaderNodeVectorMath", operation="SCALE")
    ba.link(tree, geo.outputs["True Normal"], back.inputs[0])
    ba.link(tree, geo.outputs["Backfacing"], back.inputs["Scale"])
    pick = ba.new_node(tree, "ShaderNodeVectorMath", operation="ADD")
    ba.link(tree, front_only(tree, geo, normal_socket), pick.inputs[0])
    ba.link(tree, back.outputs["Vector"], pick.inputs[1])
    return pick.outputs["Vector"]


AUX_AOVS = ("albedo", "mask", "normal")  # colour AOVs of the auxiliary render
# and, only with render.denoise = "oidn-demodulated", the shading model's inputs: the shading normal *with* the
# normal map (the denoiser's guide; never a target) and the specular albedo k_s
GUIDE_AOVS = ("guide_normal", "ks")


def _first_hit_aovs(tree, geo, images) -> None:
    """The colour AOVs of the auxiliary render, by the back-face convention: the albedo and skin-mask textures
    (0 on back faces) and the interpolated vertex normal, on back faces the geometric normal (Cycles flips both
    ``Normal`` and ``True Normal`` of a back face toward the viewer)."""
    for name in ("albedo", "mask"):
        tex = ba.image_texture(tree, images["diffuse" if name == "albedo" else "mask"])
        ba.aov_output(tree, name, front_only(tree, geo, tex.outputs["Color"]))
    ba.aov_output(tree, "normal", front_or_true_normal(tree, geo, geo.outputs["Normal"]))


def _guide_aovs(tree, geo, images) -> None:
    """:data:`GUIDE_AOVS`: the Normal Map node's normal (the plain shading normal for a flat map) on front faces,
    ``True Normal`` on back faces, and the specular texture (0 on back faces)."""
    shading = _normal_map(tree, images) if "normal" in images else geo.outputs["Normal"]
    ba.aov_output(tree, "guide_normal", front_or_true_normal(tree, geo, shading))
    t_spec = ba.image_texture(tree, images["specular"])
    ba.aov_output(tree, "ks", front_only(tree, geo, t_spec.outputs["Color"]))


SHADOW_COS_FLOOR = 1e-4  # 1/cos is capped here; a sample with N·l below it contributes N·l / 1e-4 < 1


def _shadow_surface(tree, geo, light_b: np.ndarray):
    """Diffuse BSDF with colour [Ng·l > 0]·[N·l > 0] / max(N·l, floor): a sun of strength π then gives V·[facing]."""
    l_vec = tuple(float(x) for x in light_b)
    dots = {}
    for socket in ("Normal", "True Normal"):
        dot = ba.new_node(tree, "ShaderNodeVectorMath", operation="DOT_PRODUCT")
        ba.link(tree, geo.outputs[socket], dot.inputs[0])
        dot.inputs[1].default_value = l_vec
        dots[socket] = dot.outputs["Value"]
    gates = []
    for socket in ("Normal", "True Normal"):
        gt = ba.new_node(tree, "ShaderNodeMath", operation="GREATER_THAN")
        ba.link(tree, dots[socket], gt.inputs[0])
        gt.inputs[1].default_value = 0.0
        gates.append(gt.outputs["Value"])
    front = ba.new_node(tree, "ShaderNodeMath", operation="SUBTRACT")  # 0 on back faces (docs/rendering.md)
    front.inputs[0].default_value = 1.0
    ba.link(tree, geo.outputs["Backfacing"], front.inputs[1])
    both = ba.new_node(tree, "ShaderNodeMath", operation="MULTIPLY")
    ba.link(tree, gates[0], both.inputs[0])
    ba.link(tree, gates[1], both.inputs[1])
    gate = ba.new_node(tree, "ShaderNodeMath", operation="MULTIPLY")
    ba.link(tree, both.outputs["Value"], gate.inputs[0])
    ba.link(tree, front.outputs["Value"], gate.inputs[1])
    floor = ba.new_node(tree, "ShaderNodeMath", operation="MAXIMUM")
    ba.link(tree, dots["Normal"], floor.inputs[0])
    floor.inputs[1].default_value = SHADOW_COS_FLOOR
    div = ba.new_node(tree, "ShaderNodeMath", operation="DIVIDE")
    ba.link(tree, gate.outputs["Value"], div.inputs[0])
    ba.link(tree, floor.outputs["Value"], div.inputs[1])
    diffuse = ba.new_node(tree, "ShaderNodeBsdfDiffuse")
    diffuse.inputs["Roughness"].default_value = 0.0
    ba.link(tree, div.outputs["Value"], diffuse.inputs[ba.DIFFUSE_COLOR])
    return diffuse.outputs["BSDF"]


def _aux_material(tree, images, light_b: np.ndarray | None, guide: bool = False) -> None:
    """The auxiliary render's material: the first-hit AOVs (:func:`_first_hit_aovs`) and, as its Combined
    colour, the shadow surface for the sun along ``light_b`` (Blender frame), or without the shadow pass an
    unlit diffuse surface (black). On a transparent film the Combined alpha is the coverage either way. With
    ``guide`` also :data:`GUIDE_AOVS`."""
    out = ba.material_output(tree)
    geo = ba.new_node(tree, "ShaderNodeNewGeometry")
    _first_hit_aovs(tree, geo, images)
    if guide:
        _guide_aovs(tree, geo, images)
    if light_b is None:  # unlit (no sun, black world), opaque: a zero emission would be dropped as transparent
        surface = ba.new_node(tree, "ShaderNodeBsdfDiffuse").outputs["BSDF"]
    else:
        surface = _shadow_surface(tree, geo, light_b)
    ba.link(tree, surface, out.inputs["Surface"])


def _build_world(tree, env_image, lookup: np.ndarray) -> None:
    out = ba.world_output(tree)
    coord = ba.new_node(tree, "ShaderNodeTexCoord")
    comb = ba.new_node(tree, "ShaderNodeCombineXYZ")
    for row, axis in zip(lookup, ("X", "Y", "Z"), strict=True):
        dot = ba.new_node(tree, "ShaderNodeVectorMath", operation="DOT_PRODUCT")
        ba.link(tree, coord.outputs["Generated"], dot.inputs[0])
        dot.inputs[1].default_value = tuple(float(x) for x in row)
        ba.link(tree, dot.outputs["Value"], comb.inputs[axis])
    env = ba.environment_texture(tree, env_image)
    ba.link(tree, comb.outputs["Vector"], env.inputs["Vector"])
    bg = ba.new_node(tree, "ShaderNodeBackground")
    bg.inputs["Strength"].default_value = 1.0
    ba.link(tree, env.outputs["Color"], bg.inputs["Color"])
    ba.link(tree, bg.outputs["Background"], out.inputs["Surface"])


def _black_world(tree) -> None:
    out = ba.world_output(tree)
    bg = ba.new_node(tree, "ShaderNodeBackground")
    bg.inputs["Color"].default_value = (0.0, 0.0, 0.0, 1.0)
    bg.inputs["Strength"].default_value = 0.0
    ba.link(tree, bg.outputs["Background"], out.inputs["Surface"])


def build_scene(scene: Scene, scan: Scan, env: np.ndarray, aux: bool = True,
                shadow_light_dir: np.ndarray | None = None) -> dict:
    """Create the Blender data for one scene in the (emptied) current scene; returns its datablocks.

    With ``aux`` also the auxiliary render's material (:func:`_aux_material`) and the black world; with
    ``shadow_light_dir`` (world, unit) its shadow surface and the sun (not yet linked).
    """
    import bpy

    ba.purge_all()
    bl_scene = bpy.context.scene
    tex = material_textures(scan)
    images = {"diffuse": ba.float_image("diffuse", tex.diffuse), "specular": ba.float_image("specular", tex.specular)}
    if tex.normal_encoded is not None:
        images["normal"] = ba.float_image("normal", tex.normal_encoded)

    materials = {"image": ba.new_material("image")}
    _beauty_material(materials["image"].node_tree, tex, images, scene.render.subsurface_mm)
    sun = black = None
    if aux:
        images["mask"] = ba.float_image("mask", tex.skin_mask)
        light_b = None if shadow_light_dir is None else WORLD_TO_BLENDER @ np.asarray(shadow_light_dir, np.float64)
        materials["aux"] = ba.new_material("aux")
        _aux_material(materials["aux"].node_tree, images, light_b, guide=scene.render.denoise == DEMODULATED)
        ba.disable_emission_sampling(materials["aux"])
        if light_b is not None:
            sun = ba.sun_light("key_light", light_b, math.pi)
        black = ba.new_world("black")
        _black_world(black.node_tree)

    mesh = bpy.data.meshes.new("scan")
    c = WORLD_TO_BLENDER
    ba.set_mesh(mesh, np.asarray(scan.vertices_m) @ c.T, scan.faces, scan.uvs, np.asarray(scan.vertex_normals) @ c.T)
    mesh.materials.append(materials["image"])
    obj = bpy.data.objects.new("scan", mesh)
    bl_scene.collection.objects.link(obj)

    cam_data = bpy.data.cameras.new("camera")
    params = camera_params(scene.camera)
    for key in ("sensor_fit", "sensor_width", "sensor_height", "lens", "shift_x", "shift_y"):
        setattr(cam_data, key, params[key])
    cam_data.clip_start = 1e-3
    cam_data.clip_end = 1e4
    cam = bpy.data.objects.new("camera", cam_data)
    cam.matrix_world = _to_matrix(params["matrix_world"])
    bl_scene.collection.objects.link(cam)
    bl_scene.camera = cam

    env_world = ba.new_world("env")
    _build_world(env_world.node_tree, ba.float_image("environment", env), env_lookup_matrix(scene.environment.env_to_world))
    return {"mesh": mesh, "materials": materials, "env_world": env_world, "black_world": black, "object": obj,
            "sun": sun}


def _to_matrix(m: np.ndarray):
    from mathutils import Matrix

    return Matrix([[float(x) for x in row] for row in m])


def render_beauty(scene: Scene, scan: Scan, env: np.ndarray) -> np.ndarray:
    """(H, W, 3) float32 radiance of the beauty pass alone (no exposure): the baseline of
    ``bench/bench_pairs.py``; builds and renders nothing of the auxiliary render."""
    return render(scene, scan, env, aux=False).image


def render(scene: Scene, scan: Scan, env: np.ndarray, shadow_light_dir: np.ndarray | None = None,
           aux: bool = True) -> RenderPasses:
    """Render all passes (radiance without exposure; the caller applies it): the beauty, then the auxiliary
    render (albedo, mask, normal as AOVs, coverage as its alpha, the shadow mask as its colour).

    With ``render.shadow_pass`` the shadow mask is rendered for ``shadow_light_dir`` (world, unit; computed
    from the scene and map by :func:`renderers.outputs.shadow_light_world` when None). ``aux=False`` (for
    :func:`render_beauty`) renders the beauty only; the other arrays are then zero.
    """
    import bpy

    _ensure_init()
    if aux and scene.render.shadow_pass and shadow_light_dir is None:
        from renderers.passes import shadow_light_world

        shadow_light_dir = shadow_light_world(scene, env)
    if not (aux and scene.render.shadow_pass):
        shadow_light_dir = None
    data = build_scene(scene, scan, env, aux, shadow_light_dir)
    bl_scene = bpy.context.scene
    r = scene.render
    w, h = scene.camera.width, scene.camera.height
    blank = np.zeros((h, w, 4), np.float32)
    out: dict[str, np.ndarray] = {}
    try:
        with tempfile.TemporaryDirectory(prefix="datagen_cycles_") as tmp:
            ba.configure_cycles(bl_scene, w, h, r.spp, r.seed, r.max_bounces, device=_device)
            if r.denoise == "oidn":  # the beauty only: the auxiliary render below is configured without it
                ba.set_denoising(bl_scene, True, device=_device)
            bl_scene.world = data["env_world"]
            path = Path(tmp) / "image.exr"
            ba.configure_exr_output(bl_scene, path)
            ba.render_still()
            out["image"] = ba.read_rgba_exr(path)
            if aux:  # last, so that the sun never lights the beauty
                ba.configure_cycles(bl_scene, w, h, aux_spp(r), r.seed, 1, device=_device)
                ba.set_transparent_film(bl_scene, True)
                bl_scene.world = data["black_world"]
                data["mesh"].materials[0] = data["materials"]["aux"]
                if data["sun"] is not None:
                    ba.plain_shadow_rays(data["object"])
                    bl_scene.collection.objects.link(data["sun"])
                path = Path(tmp) / "aux.exr"
                ba.configure_exr_output(bl_scene, path)
                names = AUX_AOVS + (GUIDE_AOVS if r.denoise == DEMODULATED else ())
                ba.set_color_aovs(bl_scene, names)
                files = ba.write_aovs_to(bl_scene, Path(tmp), names)
                ba.render_still()
                out["aux"] = ba.read_rgba_exr(path)
                out.update({name: ba.read_rgba_exr(file) for name, file in files.items()})
    finally:
        ba.set_color_aovs(bl_scene, ())
        ba.purge_all()
    for name in ("aux", *AUX_AOVS):
        out.setdefault(name, blank)
    alpha = np.clip(out["aux"][..., 3], 0.0, 1.0)
    image = out["image"][..., :3].astype(np.float32)
    albedo = out["albedo"][..., :3].astype(np.float32)
    if aux and r.denoise == DEMODULATED:  # the beauty only, after both renders; the targets stay as rendered
        from renderers.denoise import demodulated_beauty

        image = demodulated_beauty(image, albedo, out["ks"][..., :3], out["guide_normal"][..., :3] @ WORLD_TO_BLENDER,
                                   alpha, scene, env, material_textures(scan).alpha)
    return RenderPasses(
        image=image,
        albedo=albedo,
        mask=out["mask"][..., 0].astype(np.float32),
        alpha=alpha.astype(np.float32),
        normal=normalise_normals(out["normal"][..., :3] @ WORLD_TO_BLENDER, alpha),  # n = C^T n_b for row vectors
        renderer="blender",
        renderer_version=f"{ba.version_string()} (Cycles {bl_scene.cycles.device})",
        shadow=None if shadow_light_dir is None else np.clip(out["aux"][..., 0], 0.0, 1.0).astype(np.float32),
        shadow_light_dir=None if shadow_light_dir is None else np.asarray(shadow_light_dir, np.float64),
    )
