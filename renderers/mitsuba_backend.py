"""Mitsuba 3 backend: translates a :class:`~renderers.scene.Scene` into two Mitsuba renders.

1. Beauty: ``path`` integrator (``max_depth = max_bounces + 1``), ``envmap`` with
   ``to_world = env_to_world`` (Mitsuba's equirect with identity ``to_world`` *is* the toolkit's
   convention), the shared material (renderers/material.py) as
   ``twosided(normalmap(blendbsdf(0.5, diffuse(2 rho), roughconductor(none, ggx, r^2, 2 k_s))))``.
2. Auxiliary (first-hit) passes in one render: no lights, a Python ``SamplingIntegrator``
   (:func:`first_hit_integrator`) that intersects each camera ray once and returns the skin-mask texture
   (film RGB), the coverage (alpha), the albedo texture and the normal (AOVs) at the hit, with the back-face
   convention of docs/rendering.md ("Back faces"): where the ray hits a back face (geometric normal facing
   away from the camera) the sample counts for coverage but its mask and albedo are 0 and its normal is the
   geometric normal flipped toward the camera. Same film and box filter as the beauty, so albedo/mask/alpha
   are box-filtered texture lookups like Cycles' passes. Rendered at ``renderers.passes.aux_spp(render)``
   samples: first-hit lookups need no path-tracing spp. (Until issue 13 this was an ``aov`` integrator around
   ``path`` with ``max_depth = 1`` and the mesh as an area emitter of the mask, plus a separate shadow render
   at the full spp: the same values, 1.8 s more per pair.)
3. Shadow mask (only with ``render.shadow_pass``), in the same render as 2 (AOV ``shadow.Y``): each camera
   sample contributes exactly 1 when the first hit is a front face whose geometric and shading normals face
   the key light ``l`` and a shadow ray toward ``l`` (origin lifted by only ``SHADOW_RAY_OFFSET_REL``)
   escapes the scene, else 0 (0 on back faces). The box-filtered film average is the lit fraction of the
   pixel, with no division and so no noise at the terminator (docs/rendering.md); its samples are those of
   ``alpha``.
4. Denoising (only with ``render.denoise`` ``"oidn"`` or ``"oidn-demodulated"``): the beauty is denoised by Intel
   Open Image Denoise on the CPU (OptiX with a CUDA variant), guided by the albedo of 2 and the normal-mapped
   shading normal (extra AOVs of 2 only then, :data:`GUIDE_AOVS`, with the specular albedo for the demodulated
   mode's shading model; renderers/denoise.py); the passes of 2 and 3 are never denoised.

The world stays +Y up; cameras are OpenCV (Mitsuba's camera frame is x left, y up, z forward, hence
the diag(-1, -1, 1) flip). Textures are bound as raw float bitmaps (no colour conversion), bilinear,
clamped at the border; mesh texcoords are (u, 1 - v) because Mitsuba's bitmap row 0 is at v = 0.
The bitmap textures are loaded once per scan object and variant (:func:`scan_textures`) and shared by
the beauty and first-hit scenes of every render of that scan.
"""

from __future__ import annotations

import functools
import logging
import math
import threading

import numpy as np

from renderers.material import MaterialTextures, material_textures, per_object
from renderers.mitsuba_variant import mitsuba
from renderers.passes import RenderPasses, aux_spp, normalise_normals
from renderers.scan import Scan
from renderers.scene import CameraSpec, Scene

log = logging.getLogger(__name__)

OPENCV_TO_MITSUBA_CAMERA = np.diag([-1.0, -1.0, 1.0, 1.0])


# Mitsuba's stratified samplers, best first (both ~6 dB less noise than ``independent`` at 64 spp on a head). Each
# keeps only some sample counts and rounds the others up, with a warning (Mitsuba 3.9, read back from the loaded
# sampler: ``ldsampler`` keeps 4, 16, 64, 256, ..., so 1 becomes 4; ``multijitter`` keeps k*k, k*(k+1) and k*(k+2),
# 1, 2, 3, 6, 8, 9, 12, 15, 16, ..., and rounds 32 up to 35). ``independent`` keeps every count.
STRATIFIED_SAMPLERS = ("ldsampler", "multijitter")
_PROBE_LOCK = threading.Lock()  # kept_sample_count's save / silence / probe / restore of the process's log level


@functools.cache
def kept_sample_count(sampler_type: str, spp: int, variant: str) -> int:
    """The samples per pixel Mitsuba's ``sampler_type`` really takes when asked for ``spp`` (``variant``: the one in
    use, a cache key only). Read back from the loaded sampler, so it holds for the installed Mitsuba whatever its
    rounding rule; Mitsuba's "rounded up" warning for this probe is silenced (the log level is the process's, so
    another thread's Mitsuba warning in these microseconds is too). One probe at a time (:data:`_PROBE_LOCK`):
    overlapping probes on two threads would save each other's Error level and one would restore it for good."""
    mi = mitsuba()
    with _PROBE_LOCK:
        level = mi.log_level()
        mi.set_log_level(mi.LogLevel.Error)
        try:
            return int(mi.load_dict({"type": sampler_type, "sample_count": int(spp)}).sample_count())
        finally:
            mi.set_log_level(level)


def sampler_dict(spp: int) -> dict:
    """A sampler that takes exactly ``spp`` samples per pixel, low-discrepancy where Mitsuba allows it (like Cycles'
    Sobol-Burley): the first of :data:`STRATIFIED_SAMPLERS` that keeps the count (:func:`kept_sample_count`),
    ``independent`` otherwise (noisier at equal spp; a stratified sampler would round the count up and break
    equal-spp comparisons and the spp the records claim). Prefer spp = 16, 64, 256, 1024 (``ldsampler``).
    Until issue 21 spp 1 took ``ldsampler``, which renders 4 samples."""
    n = int(spp)
    if n < 1:
        raise ValueError(f"spp must be >= 1, got {n}")
    mi = mitsuba()
    for sampler_type in STRATIFIED_SAMPLERS:
        if kept_sample_count(sampler_type, n, mi.variant()) == n:
            return {"type": sampler_type, "sample_count": n}
    log.warning(
        "spp=%d: no stratified Mitsuba sampler keeps this count, so Mitsuba uses its independent sampler "
        "(noisier than Cycles' Sobol-Burley at equal spp); prefer 16, 64, 256",
        n,
    )
    return {"type": "independent", "sample_count": n}


def rendered_spp(loaded_scene, requested: int) -> int:
    """The samples per pixel the sensor of ``loaded_scene`` takes (its sampler's count: read after ``mi.render`` by
    this module's passes, before it by ``nersemble_scan.synth.render_rig``; the same count for the samplers of
    :func:`sampler_dict`), which must be ``requested``: a render whose records would claim another count than its
    pixels hold is an error."""
    n = int(loaded_scene.sensors()[0].sampler().sample_count())
    if n != int(requested):
        raise RuntimeError(
            f"Mitsuba rendered {n} samples per pixel for a requested {int(requested)} "
            f"(renderers.mitsuba_backend.sampler_dict)"
        )
    return n


def sensor_dict(camera: CameraSpec, spp: int) -> dict:
    """Mitsuba ``perspective`` sensor for an OpenCV camera (square pixels only)."""
    mi = mitsuba()
    k = camera.square_pixel_K("Mitsuba")
    w, h = int(camera.width), int(camera.height)
    fov_x = math.degrees(2.0 * math.atan(0.5 * w / k[0, 0]))
    to_world = camera.camera_to_world_array @ OPENCV_TO_MITSUBA_CAMERA
    return {
        "type": "perspective",
        "fov": fov_x,
        "fov_axis": "x",
        # Measured: a positive offset moves the principal point toward -x / -y (left / up).
        "principal_point_offset_x": (0.5 * w - k[0, 2]) / w,
        "principal_point_offset_y": (0.5 * h - k[1, 2]) / h,
        "near_clip": 1e-3,
        "far_clip": 1e4,
        "to_world": mi.ScalarTransform4f(to_world.tolist()),
        "film": {"type": "hdrfilm", "width": w, "height": h, "rfilter": {"type": "box"}, "pixel_format": "rgba",
                 "component_format": "float32"},
        "sampler": sampler_dict(spp),
    }


def _bitmap(mi, data: np.ndarray) -> dict:
    arr = np.ascontiguousarray(np.asarray(data, np.float32))
    if arr.ndim == 2:
        arr = np.repeat(arr[..., None], 3, axis=2)
    return {"type": "bitmap", "data": mi.TensorXf(arr), "raw": True, "filter_type": "bilinear", "wrap_mode": "clamp"}


def scan_textures(mi, tex: MaterialTextures) -> dict:
    """The material's bitmaps as loaded Mitsuba textures, built once per :class:`MaterialTextures` (so once
    per scan object) and variant: ``diffuse``, ``mask`` (aux and shadow passes), ``diffuse2``, ``specular2``
    (the beauty's blendbsdf halves, doubled) and ``normal`` (None for a flat map)."""

    def make() -> dict:
        return {
            "diffuse": mi.load_dict(_bitmap(mi, tex.diffuse)),
            "mask": mi.load_dict(_bitmap(mi, tex.skin_mask)),
            "diffuse2": mi.load_dict(_bitmap(mi, 2.0 * tex.diffuse)),
            "specular2": mi.load_dict(_bitmap(mi, 2.0 * tex.specular)),
            "normal": None if tex.normal_encoded is None else mi.load_dict(_bitmap(mi, tex.normal_encoded)),
        }

    return per_object(tex, f"mitsuba_textures:{mi.variant()}", make)


def shared_bsdf(mi, tex: MaterialTextures) -> dict:
    """The material of renderers/material.py as a Mitsuba BSDF dict."""
    t = scan_textures(mi, tex)
    inner = {
        "type": "blendbsdf",
        "weight": 0.5,
        "diffuse": {"type": "diffuse", "reflectance": t["diffuse2"]},
        "specular": {"type": "roughconductor", "material": "none", "distribution": "ggx", "alpha": tex.alpha,
                     "specular_reflectance": t["specular2"]},
    }
    if t["normal"] is not None:
        inner = {"type": "normalmap", "normalmap": t["normal"], "bsdf": inner}
    return {"type": "twosided", "bsdf": inner}


def build_mesh(mi, scan: Scan, bsdf: dict, emitter: dict | None = None):
    """A Mitsuba mesh from the scan's arrays (world frame as is)."""
    import drjit as dr

    props = mi.Properties()
    props["bsdf"] = mi.load_dict(bsdf)
    if emitter is not None:
        props["emitter"] = mi.load_dict(emitter)
    v = np.asarray(scan.vertices_m, np.float32)
    f = np.asarray(scan.faces, np.uint32)
    mesh = mi.Mesh(scan.scan_id or "scan", len(v), len(f), props=props, has_vertex_normals=True,
                   has_vertex_texcoords=True)
    params = mi.traverse(mesh)
    uv = np.asarray(scan.uvs, np.float32).copy()
    uv[:, 1] = 1.0 - uv[:, 1]
    params["vertex_positions"] = dr.ravel(mi.TensorXf(v))
    params["faces"] = dr.ravel(mi.TensorXu(f))
    params["vertex_normals"] = dr.ravel(mi.TensorXf(np.asarray(scan.vertex_normals, np.float32)))
    params["vertex_texcoords"] = dr.ravel(mi.TensorXf(uv))
    params.update()
    return mesh


def _channels(film) -> dict[str, np.ndarray]:
    bmp = film.bitmap()
    names = [f.name for f in bmp.struct_()]
    arr = np.array(bmp, copy=True)
    return {n: arr[..., i] for i, n in enumerate(names)}


def _stack(ch: dict[str, np.ndarray], names: tuple[str, ...]) -> np.ndarray:
    return np.stack([ch[n] for n in names], axis=-1).astype(np.float32)


SHADOW_RAY_OFFSET_REL = 1e-6  # shadow-ray origin offset, relative to 1 + max|p| (Mitsuba's own: ~1e-4)
AUX_AOVS = ("albedo.R", "albedo.G", "albedo.B", "nn.X", "nn.Y", "nn.Z", "shadow.Y")
# Only with render.denoise: the denoiser's normal guide, the shading normal *with* the normal map (pores live in
# the normal map; a guide without them lets the denoiser blur them away). Never a target: ``normal`` stays ``nn``.
GUIDE_AOVS = ("gn.X", "gn.Y", "gn.Z", "ks.R", "ks.G", "ks.B")  # ks: the specular albedo k_s (demodulation)
_first_hit_integrator_class = None


def first_hit_integrator(mi, albedo_texture, mask_texture, light_dir_world: np.ndarray | None,
                         guide: bool = False, normal_texture=None, specular2_texture=None):
    """One :class:`mi.SamplingIntegrator` for every first-hit pass (issue 13: one intersection per camera
    sample instead of an ``aov``/``path`` render plus a separate shadow render).

    Per camera sample: RGB = the skin-mask texture at the hit (front side of the shading frame only, as the
    area emitter it replaces), alpha = hit, AOVs ``albedo.*`` = the albedo texture at the hit (what the
    ``aov`` integrator's ``albedo`` of a diffuse BSDF returns), ``nn.*`` = the shading normal, ``shadow.Y`` =
    V(l)·[n_g·l > 0]·[n_s·l > 0] for the key light ``l`` (0 without ``light_dir_world``): both normals flipped
    toward the camera on back faces, a shadow ray toward ``l`` from the point lifted by only
    ``SHADOW_RAY_OFFSET_REL`` (docs above). With ``guide`` also :data:`GUIDE_AOVS`: the shading normal perturbed
    by ``normal_texture`` (encoded 0.5 n + 0.5, tangent space of the shading frame, as Mitsuba's ``normalmap``
    BSDF; the plain shading normal when None), and half of ``specular2_texture`` (the beauty's doubled k_s; 0
    when None), for the denoiser.
    """
    global _first_hit_integrator_class
    import drjit as dr

    if _first_hit_integrator_class is None or _first_hit_integrator_class.variant != mi.variant():

        class FirstHitIntegrator(mi.SamplingIntegrator):
            variant = mi.variant()

            def __init__(self, props, albedo, mask, light_dir, guide=False, normal_map=None, specular2=None):
                super().__init__(props)
                self.albedo, self.mask = albedo, mask
                self.light = None if light_dir is None else mi.ScalarVector3f([float(x) for x in light_dir])
                self.guide, self.normal_map, self.specular2 = bool(guide), normal_map, specular2

            def sample(self, scene, sampler, ray, medium=None, active=True):
                si = scene.ray_intersect(mi.Ray3f(ray), active)
                valid = si.is_valid()
                zero = mi.Float(0.0)
                # back faces by the geometric normal, as Cycles' Backfacing (docs/rendering.md, "Back faces")
                back = dr.dot(si.n, ray.d) > 0.0
                front = valid & ~back
                mask = dr.select(front, self.mask.eval_1(si, front), zero)
                albedo = dr.select(front, self.albedo.eval(si, front), mi.Color3f(0.0))
                n = dr.select(front, si.sh_frame.n, dr.select(valid, -si.n, mi.Vector3f(0.0)))
                lit = zero
                if self.light is not None:
                    light = mi.Vector3f(self.light)
                    if dr.is_jit_v(light):
                        dr.make_opaque(light)  # a kernel parameter, not a literal: no recompilation per direction
                    facing = front & (dr.dot(si.n, light) > 0.0) & (dr.dot(si.sh_frame.n, light) > 0.0)
                    # si.spawn_ray would lift the origin by ~1e-4 (1 + max|p|), i.e. 0.1 mm on a head: enough to see
                    # over an occluder in a contact crease (lips, eyelids) that Cycles, which starts shadow rays at
                    # the point and skips the own triangle, reports. A few float32 ulps along the geometric normal
                    # (toward the light, since n_g·l > 0) avoid self-hits on the own triangle.
                    p = si.p
                    scale = 1.0 + dr.maximum(dr.maximum(dr.abs(p.x), dr.abs(p.y)), dr.abs(p.z))
                    origin = p + si.n * (SHADOW_RAY_OFFSET_REL * scale)
                    occluded = scene.ray_test(mi.Ray3f(origin, light), facing)
                    lit = dr.select(facing & ~occluded, 1.0, 0.0)
                aovs = [albedo.x, albedo.y, albedo.z, n.x, n.y, n.z, lit]
                if self.guide:
                    g = n
                    if self.normal_map is not None:  # as Mitsuba's normalmap BSDF: 2 t - 1 in the shading frame
                        local = dr.normalize(2.0 * mi.Vector3f(self.normal_map.eval(si, front)) - 1.0)
                        g = dr.select(front, dr.normalize(si.sh_frame.to_world(local)), n)
                    ks = mi.Color3f(0.0)
                    if self.specular2 is not None:
                        ks = dr.select(front, 0.5 * self.specular2.eval(si, front), mi.Color3f(0.0))
                    aovs += [g.x, g.y, g.z, ks.x, ks.y, ks.z]
                return mi.Spectrum(mask), valid, aovs

            def aov_names(self):
                return list(AUX_AOVS) + (list(GUIDE_AOVS) if self.guide else [])

            def to_string(self):
                return f"FirstHitIntegrator[light={self.light}]"

        _first_hit_integrator_class = FirstHitIntegrator
    light = None if light_dir_world is None else np.asarray(light_dir_world, np.float64)
    return _first_hit_integrator_class(mi.Properties(), albedo_texture, mask_texture, light, guide, normal_texture,
                                       specular2_texture)


def render_first_hit(scene: Scene, scan: Scan, light_dir_world: np.ndarray | None) -> dict[str, np.ndarray]:
    """The auxiliary passes in one render at ``aux_spp`` samples and seed ``render.seed + 1``: film channels
    ``R`` (mask), ``A`` (coverage) and :data:`AUX_AOVS` (the shadow channel only with ``light_dir_world``), and
    with ``render.denoise`` the denoiser's normal guide :data:`GUIDE_AOVS`."""
    mi = mitsuba()
    r = scene.render
    spp = aux_spp(r)
    tex = scan_textures(mi, material_textures(scan))
    aux_scene = mi.load_dict({
        "type": "scene",
        "sensor": sensor_dict(scene.camera, spp),
        "scan": build_mesh(mi, scan, {"type": "diffuse"}),  # the integrator reads the textures itself
    })
    guide = r.denoise != "none"
    integrator = first_hit_integrator(mi, tex["diffuse"], tex["mask"], light_dir_world, guide=guide,
                                      normal_texture=tex["normal"] if guide else None,
                                      specular2_texture=tex["specular2"] if guide else None)
    mi.render(aux_scene, integrator=integrator, seed=int(r.seed) + 1, spp=spp)
    rendered_spp(aux_scene, spp)
    ch = _channels(aux_scene.sensors()[0].film())
    del aux_scene
    return ch


def render_beauty(scene: Scene, scan: Scan, env: np.ndarray) -> np.ndarray:
    """(H, W, 3) float32 radiance of the beauty pass alone (no exposure): what every other pass is compared
    with in ``bench/bench_pairs.py``."""
    r = scene.render
    if r.subsurface_mm > 0:
        raise ValueError("render.subsurface_mm > 0 is a Blender-only option; set it to 0 for Mitsuba")
    mi = mitsuba()
    e2w = np.eye(4)
    e2w[:3, :3] = scene.environment.env_to_world_array
    beauty = mi.load_dict({
        "type": "scene",
        "integrator": {"type": "path", "max_depth": int(r.max_bounces) + 1, "hide_emitters": False},
        "sensor": sensor_dict(scene.camera, r.spp),
        "env": {"type": "envmap", "bitmap": mi.Bitmap(np.ascontiguousarray(env, np.float32)),
                "to_world": mi.ScalarTransform4f(e2w.tolist())},
        "scan": build_mesh(mi, scan, shared_bsdf(mi, material_textures(scan))),
    })
    mi.render(beauty, seed=int(r.seed), spp=int(r.spp))
    rendered_spp(beauty, r.spp)
    image = _stack(_channels(beauty.sensors()[0].film()), ("R", "G", "B"))
    del beauty
    return image


def render(scene: Scene, scan: Scan, env: np.ndarray, shadow_light_dir: np.ndarray | None = None) -> RenderPasses:
    """Render all passes (radiance without exposure; the caller applies it).

    With ``render.shadow_pass`` the shadow mask is rendered for ``shadow_light_dir`` (world, unit; computed
    from the scene and map by :func:`renderers.outputs.shadow_light_world` when None).
    """
    r = scene.render
    mi = mitsuba()
    image = render_beauty(scene, scan, env)
    shadow = None
    if r.shadow_pass and shadow_light_dir is None:
        from renderers.passes import shadow_light_world

        shadow_light_dir = shadow_light_world(scene, env)
    ch = render_first_hit(scene, scan, shadow_light_dir if r.shadow_pass else None)
    alpha = ch["A"].astype(np.float32)
    if r.shadow_pass:
        shadow = np.clip(ch["shadow.Y"], 0.0, 1.0).astype(np.float32)
    albedo = _stack(ch, ("albedo.R", "albedo.G", "albedo.B"))
    normal = normalise_normals(_stack(ch, ("nn.X", "nn.Y", "nn.Z")), alpha)
    if r.denoise != "none":  # the beauty only; the first-hit passes are its guides and stay exact
        from renderers import denoise as dn

        world_to_sensor = np.linalg.inv(OPENCV_TO_MITSUBA_CAMERA) @ scene.camera.world_to_camera_array
        if r.denoise == dn.DEMODULATED:
            image = dn.demodulated_beauty(image, albedo, _stack(ch, GUIDE_AOVS[3:]), _stack(ch, GUIDE_AOVS[:3]), alpha,
                                          scene, env, material_textures(scan).alpha, mi=mi,
                                          world_to_sensor=world_to_sensor)
        else:
            guide_normal = normalise_normals(_stack(ch, GUIDE_AOVS[:3]), alpha)
            image = dn.denoise_beauty(image, albedo, guide_normal, mi=mi, world_to_sensor=world_to_sensor)
    return RenderPasses(
        image=image,
        albedo=albedo,
        mask=ch["R"].astype(np.float32),
        alpha=np.clip(alpha, 0.0, 1.0),
        normal=normal,
        renderer="mitsuba",
        renderer_version=f"{mi.__version__} ({mi.variant()})",
        shadow=shadow,
        shadow_light_dir=None if shadow is None else np.asarray(shadow_light_dir, np.float64),
    )
