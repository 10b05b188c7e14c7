"""Every Blender-version quirk in one place (bpy 5.0; written to tolerate 4.2+ where cheap).

The backend (renderers/blender_backend.py) only calls the functions here for anything whose name,
socket or enum differs between Blender versions: render settings, AOVs, the multilayer EXR output,
node creation and socket names, custom normals, images and purging.

Known Cycles behaviours the backend lives with (tested in tests/test_render_backends.py):
- bpy 5.0 as a module writes only the Combined pass to the render's own output file, even to a multilayer
  EXR (no AOVs, no Normal pass, one view layer), although the render result holds every enabled pass: the
  compositor's File Output node writes them (one single-layer EXR per pass, :func:`write_aovs_to`).
- The Environment Texture wraps vertically: within half a texel of each pole the bilinear lookup mixes
  the top and bottom rows (0.2 deg caps for a 1024x512 map; negligible as lighting, visible only when
  the camera looks straight at a pole).
- Custom normals follow the face winding: scans must be wound counter-clockwise seen from outside.
"""

from __future__ import annotations

import contextlib
import logging
from pathlib import Path

import numpy as np

log = logging.getLogger(__name__)

# Socket names by node, as in bpy 5.0 (unchanged since 4.0 for these nodes).
GLOSSY_COLOR, GLOSSY_ROUGHNESS, GLOSSY_NORMAL = "Color", "Roughness", "Normal"
DIFFUSE_COLOR, DIFFUSE_NORMAL = "Color", "Normal"
NORMALMAP_COLOR, NORMALMAP_STRENGTH = "Color", "Strength"
GLOSSY_GGX = "GGX"  # single-scattering GGX (not MULTI_GGX): what Mitsuba's roughconductor computes


def bpy_module():
    import bpy

    return bpy


def version_string() -> str:
    return bpy_module().app.version_string


def reset_factory() -> None:
    """Empty factory state (no startup file, no add-ons); called once per process."""
    bpy = bpy_module()
    bpy.ops.wm.read_factory_settings(use_empty=True)
    with contextlib.suppress(AttributeError):
        bpy.context.preferences.filepaths.use_scripts_auto_execute = False  # .blend files never run scripts


def configure_cycles(scene, width: int, height: int, spp: int, seed: int, max_bounces: int, device: str = "CPU") -> None:
    """Deterministic, unbiased Cycles: fixed seed, explicit bounces, no clamping/denoise/adaptive/filter-glossy.

    ``max_bounces`` is the toolkit's count of scattering events (1 = direct light only); Cycles counts
    bounces after the first hit, hence ``max_bounces - 1``.
    """
    scene.render.engine = "CYCLES"
    scene.render.resolution_x = int(width)
    scene.render.resolution_y = int(height)
    scene.render.resolution_percentage = 100
    threads = worker_threads()
    if threads:  # a pool worker gets its share of the cores (datagen.pairs.engine)
        scene.render.threads_mode = "FIXED"
        scene.render.threads = threads
    scene.render.pixel_aspect_x = 1.0
    scene.render.pixel_aspect_y = 1.0
    scene.render.film_transparent = False
    scene.render.use_persistent_data = False
    c = scene.cycles
    c.device = device
    c.samples = int(spp)
    c.use_adaptive_sampling = False
    c.use_denoising = False
    c.seed = int(seed)
    c.use_animated_seed = False
    bounces = max(int(max_bounces) - 1, 0)
    c.max_bounces = bounces
    c.diffuse_bounces = bounces
    c.glossy_bounces = bounces
    c.transmission_bounces = bounces
    c.volume_bounces = 0
    c.transparent_max_bounces = 8
    c.sample_clamp_direct = 0.0
    c.sample_clamp_indirect = 0.0
    c.blur_glossy = 0.0
    c.caustics_reflective = True
    c.caustics_refractive = True
    c.light_sampling_threshold = 0.0
    c.pixel_filter_type = "BOX"
    c.filter_width = 1.0
    c.film_exposure = 1.0
    with contextlib.suppress(AttributeError):
        c.use_guiding = False
    with contextlib.suppress(AttributeError):
        c.use_auto_tile = False
    set_standard_view(scene)


def set_denoising(scene, on: bool, device: str = "CPU") -> None:
    """Cycles' built-in Intel Open Image Denoise on the next render's Combined pass (``render.denoise``):
    ``use_denoising``, ``denoiser = 'OPENIMAGEDENOISE'``, guides ``'RGB_ALBEDO_NORMAL'`` (Cycles' denoising
    albedo and normal from the same render's samples), prefilter ``'ACCURATE'``, quality ``'HIGH'``, on the GPU
    only when Cycles renders there. ``on=False`` is :func:`configure_cycles`' unbiased default. The view layer's
    own switch (``view_layer.cycles.use_denoising``) is set too."""
    c = scene.cycles
    c.use_denoising = bool(on)
    if not on:
        return
    c.denoiser = "OPENIMAGEDENOISE"
    c.denoising_input_passes = "RGB_ALBEDO_NORMAL"
    c.denoising_prefilter = "ACCURATE"
    with contextlib.suppress(AttributeError, TypeError):  # 4.1+
        c.denoising_quality = "HIGH"
    with contextlib.suppress(AttributeError, TypeError):  # 4.1+
        c.denoising_use_gpu = device == "GPU"
    for layer in scene.view_layers:
        with contextlib.suppress(AttributeError):
            layer.cycles.use_denoising = True


def set_standard_view(scene) -> None:
    """Standard view transform, no look, exposure 0, gamma 1 (EXR data is linear regardless)."""
    vs = scene.view_settings
    try:
        vs.view_transform = "Standard"
    except TypeError:
        # bpy without colour-management data offers only "NONE"; EXR passes are scene-linear either way.
        log.debug("view transform 'Standard' unavailable (%s); EXR output is linear regardless", vs.view_transform)
    with contextlib.suppress(TypeError):
        vs.look = "None"
    vs.exposure = 0.0
    vs.gamma = 1.0


def configure_exr_output(scene, path: Path) -> None:
    """Single-layer float EXR of the Combined pass (RGBA, ZIP).

    bpy 5.0 as a module writes only the Combined pass of the active view layer here, even to a multilayer
    EXR (AOVs, Normal and further view layers were missing in our tests); other passes go through the
    compositor (:func:`write_aovs_to`). ``media_type`` is new in 5.0.
    """
    ims = scene.render.image_settings
    if hasattr(ims, "media_type"):
        ims.media_type = "IMAGE"
    ims.file_format = "OPEN_EXR"
    ims.color_mode = "RGBA"
    ims.color_depth = "32"
    ims.exr_codec = "ZIP"
    scene.render.filepath = str(path)
    scene.render.use_file_extension = False


def set_color_aovs(scene, names: tuple[str, ...]) -> None:
    """Exactly these colour shader AOVs on the active view layer (none with ``()``); a render allocates and
    writes a film pass for each, filled by ``AOV Output`` nodes (:func:`aov_output`) at camera-ray hits."""
    layer = scene.view_layers[0]
    for aov in list(layer.aovs):
        layer.aovs.remove(aov)
    for name in names:
        aov = layer.aovs.add()
        aov.name = name
        aov.type = "COLOR"


def aov_output(tree, name: str, colour_socket) -> None:
    """Write ``colour_socket`` into the colour AOV ``name``: the pixel value is the box-filtered average over
    the camera samples, 0 for samples that hit nothing (premultiplied by coverage, like an emission render
    on a transparent film); signed values are kept."""
    node = new_node(tree, "ShaderNodeOutputAOV", aov_name=name)
    link(tree, colour_socket, node.inputs["Color"])


def write_aovs_to(scene, directory: Path, names: tuple[str, ...]) -> dict[str, Path]:
    """A compositor (bpy 5.0: ``scene.compositing_node_group``) whose File Output node writes each colour AOV
    ``names`` of the next render as a float RGBA EXR into ``directory``; returns the file of each. The
    render's own output stays the Combined pass (:func:`configure_exr_output`). The node group is a datablock,
    so :func:`purge_all` removes it (and the scene's reference) with everything else."""
    bpy = bpy_module()
    tree = bpy.data.node_groups.new("aov_files", "CompositorNodeTree")
    layers = new_node(tree, "CompositorNodeRLayers", scene=scene)
    files = new_node(tree, "CompositorNodeOutputFile", directory=str(directory), file_name="aov_")
    fmt = files.format
    with contextlib.suppress(AttributeError, TypeError):
        fmt.media_type = "IMAGE"
    fmt.file_format = "OPEN_EXR"
    fmt.color_mode = "RGBA"
    fmt.color_depth = "32"
    fmt.exr_codec = "ZIP"
    for name in names:
        files.file_output_items.new("RGBA", name)
        link(tree, layers.outputs[name], files.inputs[name])
    scene.compositing_node_group = tree
    scene.render.use_compositing = True
    return {name: Path(directory) / f"aov_{name}" for name in names}


def set_transparent_film(scene, transparent: bool) -> None:
    scene.render.film_transparent = bool(transparent)


def disable_emission_sampling(material) -> None:
    """An emission-only pass must not turn the mesh into a light (light-tree build, self-lighting)."""
    with contextlib.suppress(AttributeError, TypeError):
        material.cycles.emission_sampling = "NONE"


@contextlib.contextmanager
def _quiet_stdout():
    """Silence Blender's C-level stdout ("Saved: ..." per render) while rendering; stderr stays."""
    import os
    import sys

    sys.stdout.flush()
    try:
        fd = sys.stdout.fileno()
    except (AttributeError, OSError, ValueError):  # e.g. pytest capture without a real fd
        yield
        return
    saved = os.dup(fd)
    try:
        with open(os.devnull, "w") as null:
            os.dup2(null.fileno(), fd)
            yield
    finally:
        sys.stdout.flush()
        os.dup2(saved, fd)
        os.close(saved)


def render_still() -> None:
    with _quiet_stdout():
        bpy_module().ops.render.render(write_still=True)


def cycles_device() -> str:
    """``"CPU"`` unless ``OPENDELIGHT_CYCLES_DEVICE=GPU`` and a GPU backend exists (then ``"GPU"``).

    GPU use is opt-in: CPU and GPU renders differ at the noise level, and the toolkit's figures are CPU.
    Untested on GPU machines in this version.
    """
    import os

    if os.environ.get("OPENDELIGHT_CYCLES_DEVICE", "CPU").upper() != "GPU":
        return "CPU"
    bpy = bpy_module()
    prefs = bpy.context.preferences.addons["cycles"].preferences
    for backend in ("OPTIX", "CUDA", "HIP", "ONEAPI", "METAL"):
        try:
            prefs.compute_device_type = backend
        except TypeError:
            continue
        prefs.get_devices()
        gpus = [d for d in prefs.devices if d.type == backend]
        if gpus:
            for d in prefs.devices:
                d.use = d.type == backend
            log.info("Cycles on %s (%s)", backend, ", ".join(d.name for d in gpus))
            return "GPU"
    log.warning("OPENDELIGHT_CYCLES_DEVICE=GPU but no GPU backend found; rendering on the CPU")
    return "CPU"


def read_rgba_exr(path: Path) -> np.ndarray:
    """(H, W, 4) float32 RGBA of a single-layer EXR written by :func:`configure_exr_output`."""
    import OpenEXR

    with OpenEXR.File(str(path), separate_channels=True) as f:
        chans = {name: np.asarray(ch.pixels, np.float32) for name, ch in f.channels().items()}
    return np.stack([chans[c] for c in "RGBA"], axis=-1)


def new_node(tree, idname: str, **props):
    node = tree.nodes.new(idname)
    for key, value in props.items():
        setattr(node, key, value)
    return node


def link(tree, out_socket, in_socket) -> None:
    tree.links.new(out_socket, in_socket)


def new_material(name: str):
    bpy = bpy_module()
    mat = bpy.data.materials.new(name)
    if mat.node_tree is None:  # pragma: no cover - Blender < 5 creates the tree only with use_nodes
        mat.use_nodes = True
    mat.node_tree.nodes.clear()
    return mat


def new_world(name: str):
    bpy = bpy_module()
    world = bpy.data.worlds.new(name)
    if world.node_tree is None:  # pragma: no cover
        world.use_nodes = True
    world.node_tree.nodes.clear()
    return world


def material_output(tree):
    return new_node(tree, "ShaderNodeOutputMaterial", target="CYCLES")


def world_output(tree):
    return new_node(tree, "ShaderNodeOutputWorld", target="CYCLES")


def float_image(name: str, pixels_top_down: np.ndarray):
    """A float, non-colour (no conversion) packed image from (H, W, C) data with row 0 at the top."""
    bpy = bpy_module()
    arr = np.asarray(pixels_top_down, np.float32)
    if arr.ndim == 2:
        arr = arr[..., None]
    h, w, c = arr.shape
    rgba = np.ones((h, w, 4), np.float32)
    rgba[..., :3] = arr[..., :3] if c >= 3 else np.repeat(arr[..., :1], 3, axis=2)
    img = bpy.data.images.new(name, width=w, height=h, alpha=True, float_buffer=True, is_data=True)
    img.colorspace_settings.is_data = True
    with contextlib.suppress(TypeError):
        img.colorspace_settings.name = "Non-Color"
    img.pixels.foreach_set(np.ascontiguousarray(rgba[::-1]).ravel())  # Blender stores the bottom row first
    img.pack()
    return img


def image_texture(tree, image, extension: str = "EXTEND", interpolation: str = "Linear"):
    """Bilinear, border-clamped texture lookup (Mitsuba: bilinear + clamp)."""
    return new_node(tree, "ShaderNodeTexImage", image=image, extension=extension, interpolation=interpolation)


def environment_texture(tree, image):
    return new_node(tree, "ShaderNodeTexEnvironment", image=image, interpolation="Linear", projection="EQUIRECTANGULAR")


def glossy_node(tree, roughness: float):
    node = new_node(tree, "ShaderNodeBsdfGlossy", distribution=GLOSSY_GGX)
    node.inputs[GLOSSY_ROUGHNESS].default_value = float(roughness)
    return node


def subsurface_node(tree, scale_m: float, radius_ratios):
    """Random-walk subsurface scattering (Cycles); colour input ``"Color"``, output ``"BSDF"``."""
    node = new_node(tree, "ShaderNodeSubsurfaceScattering", falloff="RANDOM_WALK")
    node.inputs["Scale"].default_value = float(scale_m)
    node.inputs["Radius"].default_value = tuple(float(x) for x in radius_ratios)
    node.inputs["IOR"].default_value = 1.4
    return node


def sun_light(name: str, direction_b: np.ndarray, strength: float):
    """A delta sun (angle 0) shining *from* ``direction_b`` (Blender frame, unit), casting shadows.

    Cycles' sun strength is the irradiance (W/m²) on a surface facing it; a sun emits along its local -Z,
    so the object's +Z axis is set to ``direction_b``. Not linked to any collection (the caller links it).
    """
    from mathutils import Matrix

    bpy = bpy_module()
    light = bpy.data.lights.new(name, type="SUN")
    light.energy = float(strength)
    light.angle = 0.0
    light.color = (1.0, 1.0, 1.0)
    with contextlib.suppress(AttributeError):
        light.use_shadow = True  # 4.0+: Cycles' "cast shadow" (was light.cycles.cast_shadow)
    with contextlib.suppress(AttributeError):
        light.cycles.cast_shadow = True
    z = np.asarray(direction_b, np.float64) / np.linalg.norm(direction_b)
    helper = np.array([1.0, 0.0, 0.0]) if abs(z[0]) < 0.9 else np.array([0.0, 1.0, 0.0])
    x = np.cross(helper, z)
    x /= np.linalg.norm(x)
    y = np.cross(z, x)
    m = np.eye(4)
    m[:3, 0], m[:3, 1], m[:3, 2] = x, y, z
    obj = bpy.data.objects.new(name, light)
    obj.matrix_world = Matrix([[float(v) for v in row] for row in m])
    return obj


def plain_shadow_rays(obj) -> None:
    """Shadow rays start at the shading point itself: no shadow-terminator offsets (Mitsuba has none)."""
    for attr in ("shadow_terminator_geometry_offset", "shadow_terminator_shading_offset",
                 "shadow_terminator_normal_offset"):
        with contextlib.suppress(AttributeError):
            setattr(obj, attr, 0.0)


def set_mesh(mesh, vertices: np.ndarray, faces: np.ndarray, uvs: np.ndarray, normals: np.ndarray) -> None:
    """Fill a mesh from arrays (Blender frame): positions, triangles, per-vertex UVs and custom normals."""
    v = np.asarray(vertices, np.float32)
    f = np.asarray(faces, np.int32)
    mesh.vertices.add(len(v))
    mesh.vertices.foreach_set("co", v.ravel())
    mesh.loops.add(f.size)
    mesh.loops.foreach_set("vertex_index", f.ravel())
    mesh.polygons.add(len(f))
    mesh.polygons.foreach_set("loop_start", np.arange(0, f.size, 3, dtype=np.int32))
    if "loop_total" in mesh.polygons[0].bl_rna.properties and not mesh.polygons[0].bl_rna.properties["loop_total"].is_readonly:
        mesh.polygons.foreach_set("loop_total", np.full(len(f), 3, np.int32))
    mesh.polygons.foreach_set("use_smooth", np.ones(len(f), bool))
    uv_layer = mesh.uv_layers.new(name="UVMap")
    uv_layer.data.foreach_set("uv", np.asarray(uvs, np.float32)[f.ravel()].ravel())
    mesh.update(calc_edges=True)
    mesh.validate(clean_customdata=False)
    mesh.normals_split_custom_set_from_vertices(np.asarray(normals, np.float32).tolist())
    mesh.update()


def purge_all() -> None:
    """Remove every datablock this module created and purge orphans (bpy leaks otherwise)."""
    bpy = bpy_module()
    for collection in (bpy.data.objects, bpy.data.meshes, bpy.data.materials, bpy.data.images, bpy.data.cameras,
                       bpy.data.lights, bpy.data.worlds, bpy.data.node_groups, bpy.data.textures):
        for block in list(collection):
            if block.name == "Render Result":
                continue
            with contextlib.suppress(ReferenceError, RuntimeError):
                collection.remove(block, do_unlink=True)
    with contextlib.suppress(RuntimeError, TypeError):
        bpy.data.orphans_purge(do_local_ids=True, do_linked_ids=True, do_recursive=True)


def worker_threads() -> int | None:
    """Threads this process may use, when a worker pool set ``OPENDELIGHT_THREADS``; else None (all cores)."""
    import os

    value = os.environ.get("OPENDELIGHT_THREADS")
    return int(value) if value else None
