"""Mitsuba 3 backend: translates a :class:`~renderers.scene.Scene` into Mitsuba renders (two, three with shadows).

1. Beauty: ``path`` integrator (``max_depth = max_bounces + 1``), ``envmap`` with
   ``to_world = env_to_world`` (Mitsuba's equirect with identity ``to_world`` *is* the toolkit's
   convention), the shared material (renderers/material.py) as
   ``twosided(normalmap(blendbsdf(0.5, diffuse(2 rho), roughconductor(none, ggx, r^2, 2 k_s))))``.
2. Auxiliary: no lights; the mesh is a (one-sided) area emitter whose radiance is the skin-mask texture
   with a ``diffuse`` BSDF of the albedo texture; a Python ``SamplingIntegrator`` (:func:`aux_integrator`)
   returns per camera sample the mask, the albedo and the normal at the first hit, 0 / 0 / the flipped
   geometric normal on back faces (docs/rendering.md, "Back faces"). Same film, box filter and sampler, so
   albedo/mask/alpha are box-filtered texture lookups like Cycles' emission passes.
3. Shadow mask (only with ``render.shadow_pass``): no lights, a Python ``SamplingIntegrator``
   (:class:`ShadowMaskIntegrator`) whose every camera sample returns exactly 1 when the first hit's
   geometric and shading normals face the key light ``l`` (0 on back faces) and a shadow ray toward ``l`` (origin lifted by only ``SHADOW_RAY_OFFSET_REL``) escapes the scene, else 0.
   The box-filtered film average is the lit fraction of the pixel, with no division and so no noise at
   the terminator (docs/rendering.md).

The world stays +Y up; cameras are OpenCV (Mitsuba's camera frame is x left, y up, z forward, hence
the diag(-1, -1, 1) flip). Textures are bound as raw float bitmaps (no colour conversion), bilinear,
clamped at the border; mesh texcoords are (u, 1 - v) because Mitsuba's bitmap row 0 is at v = 0.
"""

from __future__ import annotations

import logging
import math

import numpy as np

from renderers.material import MaterialTextures, material_textures
from renderers.mitsuba_variant import mitsuba
from renderers.passes import RenderPasses, normalise_normals
from renderers.scan import Scan
from renderers.scene import CameraSpec, Scene

log = logging.getLogger(__name__)

OPENCV_TO_MITSUBA_CAMERA = np.diag([-1.0, -1.0, 1.0, 1.0])


def sampler_dict(spp: int) -> dict:
    """A low-discrepancy sampler that keeps exactly ``spp`` samples (like Cycles' Sobol-Burley).

    ``ldsampler`` for powers of four (it rounds anything else up to one), ``multijitter`` for other
    perfect squares (both ~6 dB less noise than ``independent`` at 64 spp on a head); ``independent``
    otherwise, since the stratified samplers would round the count up and break equal-spp comparisons.
    Prefer spp = 16, 64, 256, 1024.
    """
    n = int(spp)
    root = math.isqrt(n)
    if root * root == n and n & (n - 1) == 0:
        return {"type": "ldsampler", "sample_count": n}
    if root * root == n:
        return {"type": "multijitter", "sample_count": n}
    log.warning("spp=%d is not a perfect square: Mitsuba uses its independent sampler (noisier than Cycles' "
                "Sobol-Burley at equal spp); prefer 16, 64, 256", n)
    return {"type": "independent", "sample_count": n}


def sensor_dict(camera: CameraSpec, spp: int) -> dict:
    """Mitsuba ``perspective`` sensor for an OpenCV camera (square pixels only)."""
    mi = mitsuba()
    k = camera.K_array
    w, h = int(camera.width), int(camera.height)
    if not math.isclose(k[0, 0], k[1, 1], rel_tol=1e-6):
        raise ValueError(f"Mitsuba backend needs square pixels (fx == fy), got fx={k[0, 0]}, fy={k[1, 1]}")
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


def shared_bsdf(mi, tex: MaterialTextures) -> dict:
    """The material of renderers/material.py as a Mitsuba BSDF dict."""
    inner = {
        "type": "blendbsdf",
        "weight": 0.5,
        "diffuse": {"type": "diffuse", "reflectance": _bitmap(mi, 2.0 * tex.diffuse)},
        "specular": {"type": "roughconductor", "material": "none", "distribution": "ggx", "alpha": tex.alpha,
                     "specular_reflectance": _bitmap(mi, 2.0 * tex.specular)},
    }
    if tex.normal_encoded is not None:
        inner = {"type": "normalmap", "normalmap": _bitmap(mi, tex.normal_encoded), "bsdf": inner}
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


_shadow_integrator_class = None
SHADOW_RAY_OFFSET_REL = 1e-6  # shadow-ray origin offset, relative to 1 + max|p| (Mitsuba's own: ~1e-4)


def shadow_mask_integrator(mi, light_dir_world: np.ndarray):
    """A :class:`mi.SamplingIntegrator` returning V(l)·[n_g·l > 0]·[n_s·l > 0] per camera sample (docs above)."""
    global _shadow_integrator_class
    import drjit as dr

    if _shadow_integrator_class is None or _shadow_integrator_class.variant != mi.variant():

        class ShadowMaskIntegrator(mi.SamplingIntegrator):
            variant = mi.variant()

            def __init__(self, props, light_dir):
                super().__init__(props)
                self.light = mi.ScalarVector3f([float(x) for x in light_dir])

            def sample(self, scene, sampler, ray, medium=None, active=True):
                si = scene.ray_intersect(mi.Ray3f(ray), active)
                valid = si.is_valid()
                light = mi.Vector3f(self.light)
                if dr.is_jit_v(light):
                    dr.make_opaque(light)  # a kernel parameter, not a literal: no recompilation per direction
                back = dr.dot(si.n, ray.d) > 0.0  # a back face: 0 by the back-face convention (docs/rendering.md)
                facing = valid & ~back & (dr.dot(si.n, light) > 0.0) & (dr.dot(si.sh_frame.n, light) > 0.0)
                # si.spawn_ray would lift the origin by ~1e-4 (1 + max|p|), i.e. 0.1 mm on a head: enough to see
                # over an occluder in a contact crease (lips, eyelids) that Cycles, which starts shadow rays at
                # the point and skips the own triangle, reports. A few float32 ulps along the geometric normal
                # (toward the light, since n_g·l > 0) avoid self-hits on the own triangle.
                p = si.p
                scale = 1.0 + dr.maximum(dr.maximum(dr.abs(p.x), dr.abs(p.y)), dr.abs(p.z))
                origin = p + si.n * (SHADOW_RAY_OFFSET_REL * scale)
                occluded = scene.ray_test(mi.Ray3f(origin, light), facing)
                lit = facing & ~occluded
                return mi.Spectrum(dr.select(lit, 1.0, 0.0)), valid, []

            def aov_names(self):
                return []

            def to_string(self):
                return f"ShadowMaskIntegrator[light={self.light}]"

        _shadow_integrator_class = ShadowMaskIntegrator
    return _shadow_integrator_class(mi.Properties(), np.asarray(light_dir_world, np.float64))


_aux_integrator_class = None
AUX_AOVS = ("albedo.R", "albedo.G", "albedo.B", "nn.X", "nn.Y", "nn.Z")


def aux_integrator(mi):
    """The auxiliary pass: per camera sample, the skin mask (the mesh's area emitter) as the colour and the
    albedo (its diffuse BSDF's reflectance) and normal as AOVs, with the back-face convention of
    docs/rendering.md: where the camera ray hits a back face the sample counts for coverage (alpha) but its
    albedo and mask are 0 and its normal is the geometric normal flipped toward the camera."""
    global _aux_integrator_class
    import drjit as dr

    if _aux_integrator_class is None or _aux_integrator_class.variant != mi.variant():

        class AuxIntegrator(mi.SamplingIntegrator):
            variant = mi.variant()

            def sample(self, scene, sampler, ray, medium=None, active=True):
                si = scene.ray_intersect(mi.Ray3f(ray), active)
                valid = si.is_valid()
                front = valid & (dr.dot(si.n, ray.d) < 0.0)
                albedo = si.bsdf(ray).eval_diffuse_reflectance(si, front)
                # the emitter's own one-sidedness tests the *shading* frame; the convention tests the geometric
                # normal (as Cycles' Backfacing does): look the texture up as if seen head-on
                lookup = mi.SurfaceInteraction3f(si)
                lookup.wi = mi.Vector3f(0.0, 0.0, 1.0)
                mask = si.emitter(scene).eval(lookup, front)
                normal = dr.select(front, si.sh_frame.n, -si.n)
                zero = mi.Float(0.0)
                aovs = [dr.select(front, albedo.x, zero), dr.select(front, albedo.y, zero), dr.select(front, albedo.z, zero),
                        dr.select(valid, normal.x, zero), dr.select(valid, normal.y, zero), dr.select(valid, normal.z, zero)]
                return dr.select(front, mask, mi.Spectrum(0.0)), valid, aovs

            def aov_names(self):
                return list(AUX_AOVS)

            def to_string(self):
                return "AuxIntegrator[]"

        _aux_integrator_class = AuxIntegrator
    return _aux_integrator_class(mi.Properties())


def render_shadow_mask(scene: Scene, scan: Scan, light_dir_world: np.ndarray) -> np.ndarray:
    """(H, W) float32 shadow mask: box-filtered lit fraction for the world direction ``light_dir_world``."""
    mi = mitsuba()
    r = scene.render
    tex = material_textures(scan)
    shadow_scene = mi.load_dict({
        "type": "scene",
        "sensor": sensor_dict(scene.camera, r.spp),
        "scan": build_mesh(mi, scan, {"type": "twosided", "bsdf": {"type": "diffuse",
                                                                    "reflectance": _bitmap(mi, tex.diffuse)}}),
    })
    integrator = shadow_mask_integrator(mi, light_dir_world)
    mi.render(shadow_scene, integrator=integrator, seed=int(r.seed) + 1, spp=int(r.spp))  # aux samples
    ch = _channels(shadow_scene.sensors()[0].film())
    del shadow_scene
    return np.clip(ch["R"], 0.0, 1.0).astype(np.float32)


def render(scene: Scene, scan: Scan, env: np.ndarray, shadow_light_dir: np.ndarray | None = None) -> RenderPasses:
    """Render all passes (radiance without exposure; the caller applies it).

    With ``render.shadow_pass`` the shadow mask is rendered for ``shadow_light_dir`` (world, unit; computed
    from the scene and map by :func:`renderers.outputs.shadow_light_world` when None).
    """
    r = scene.render
    if r.subsurface_mm > 0:
        raise ValueError("render.subsurface_mm > 0 is a Blender-only option; set it to 0 for Mitsuba")
    mi = mitsuba()
    tex = material_textures(scan)
    e2w = np.eye(4)
    e2w[:3, :3] = scene.environment.env_to_world_array
    sensor = sensor_dict(scene.camera, r.spp)

    beauty = mi.load_dict({
        "type": "scene",
        "integrator": {"type": "path", "max_depth": int(r.max_bounces) + 1, "hide_emitters": False},
        "sensor": sensor,
        "env": {"type": "envmap", "bitmap": mi.Bitmap(np.ascontiguousarray(env, np.float32)),
                "to_world": mi.ScalarTransform4f(e2w.tolist())},
        "scan": build_mesh(mi, scan, shared_bsdf(mi, tex)),
    })
    mi.render(beauty, seed=int(r.seed), spp=int(r.spp))
    ch = _channels(beauty.sensors()[0].film())
    image = _stack(ch, ("R", "G", "B"))
    del beauty

    aux = mi.load_dict({
        "type": "scene",
        "sensor": sensor_dict(scene.camera, r.spp),
        "scan": build_mesh(mi, scan, {"type": "twosided", "bsdf": {"type": "diffuse",
                                                                    "reflectance": _bitmap(mi, tex.diffuse)}},
                           emitter={"type": "area", "radiance": _bitmap(mi, tex.skin_mask)}),
    })
    mi.render(aux, integrator=aux_integrator(mi), seed=int(r.seed) + 1, spp=int(r.spp))
    ch = _channels(aux.sensors()[0].film())
    del aux
    alpha = ch["A"].astype(np.float32)
    shadow = None
    if r.shadow_pass:
        from renderers.passes import shadow_light_world

        if shadow_light_dir is None:
            shadow_light_dir = shadow_light_world(scene, env)
        shadow = render_shadow_mask(scene, scan, shadow_light_dir)
    return RenderPasses(
        image=image,
        albedo=_stack(ch, ("albedo.R", "albedo.G", "albedo.B")),
        mask=ch["R"].astype(np.float32),
        alpha=np.clip(alpha, 0.0, 1.0),
        normal=normalise_normals(_stack(ch, ("nn.X", "nn.Y", "nn.Z")), alpha),
        renderer="mitsuba",
        renderer_version=f"{mi.__version__} ({mi.variant()})",
        shadow=shadow,
        shadow_light_dir=None if shadow is None else np.asarray(shadow_light_dir, np.float64),
    )
