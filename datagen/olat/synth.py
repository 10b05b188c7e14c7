"""Synthetic OLAT subjects: an analytic Lambertian sphere (closed form) and a Mitsuba-rendered scene.

Analytic: an orthographic view (from +Z) of a unit Lambertian sphere with a spatially varying albedo ρ;
light i is a directional light of unit irradiance from ``l_i``, so ``OLAT_i = ρ/π · max(0, n·l_i)``.

Mitsuba: a textured diffuse sphere (radius 0.1 m, at the origin) with a smaller textured sphere beside it
that casts shadows (or, with ``SynthConfig.scan``, a scan folder's mesh with its diffuse albedo, diffuse only), seen by N perspective cameras on an arc around +Z (OpenCV convention in the outputs),
lit by one ``directional`` emitter of unit irradiance per rig light, ``direct`` integrator. The same scene
can be lit by all rig lights at once with irradiances ``w_i`` or by an ``envmap`` (for the physics tests).
"""

from __future__ import annotations

import functools
import json
import logging
import math
from dataclasses import asdict, dataclass
from pathlib import Path

import numpy as np

from datagen.olat.reader import default_frame_schedule, frame_file_name, write_light_files
from datagen.olat.rig import LightRig, fibonacci_dome
from manifests import atomic_write
from manifests.imageio import write_exr

log = logging.getLogger(__name__)


# --------------------------------------------------------------------------- analytic sphere


@dataclass(frozen=True)
class AnalyticSphere:
    """Closed-form OLAT stack ``images`` ``(N, H, W, 3)`` float32 with ``normals``/``albedo`` ``(H, W, 3)``, ``mask``."""

    images: np.ndarray
    normals: np.ndarray
    albedo: np.ndarray
    mask: np.ndarray


def sphere_albedo(normals: np.ndarray) -> np.ndarray:
    """A smooth, spatially varying RGB albedo in [0.15, 0.85] as a function of the normal, ``(..., 3)``."""
    n = np.asarray(normals, dtype=np.float64)
    base = np.stack([np.sin(3.0 * n[..., 0] + 1.0), np.sin(4.0 * n[..., 1] + 2.0), np.cos(5.0 * n[..., 0] * n[..., 1])], -1)
    return 0.5 + 0.35 * base


def analytic_sphere_normals(resolution_px: int) -> tuple[np.ndarray, np.ndarray]:
    """World normals ``(R, R, 3)`` (zero outside) and mask ``(R, R)`` of a unit sphere seen orthographically from +Z."""
    c = (np.arange(resolution_px) + 0.5) / resolution_px * 2.0 - 1.0
    x, y = np.meshgrid(c, -c)  # row 0 at the top: +Y up
    r2 = x * x + y * y
    mask = r2 < 1.0
    z = np.sqrt(np.clip(1.0 - r2, 0.0, None))
    n = np.stack([x, y, z], -1) * mask[..., None]
    return n, mask


def analytic_sphere_olat(light_dirs: np.ndarray, resolution_px: int = 32) -> AnalyticSphere:
    """OLAT stack of the Lambertian sphere in closed form (float64 math, stored float32)."""
    n, mask = analytic_sphere_normals(resolution_px)
    albedo = sphere_albedo(n) * mask[..., None]
    cos = np.clip(np.einsum("hwc,nc->nhw", n, np.asarray(light_dirs, dtype=np.float64)), 0.0, None)
    images = (albedo[None] / math.pi) * cos[..., None]
    return AnalyticSphere(images.astype(np.float32), n, albedo.astype(np.float32), mask)


# --------------------------------------------------------------------------- Mitsuba scene


@dataclass(frozen=True)
class SynthConfig:
    cameras: int = 3
    resolution_px: int = 48
    seed: int = 0
    spp: int = 16
    n_lights: int = 331
    camera_distance_m: float = 0.6
    camera_arc_deg: float = 60.0
    fov_deg: float = 26.0
    scan: str | None = None  # a scan folder (renderers.scan.load_scan): rendered diffuse-only instead of the spheres
    height_px: int | None = None  # image height (default: resolution_px, square); portrait releases use more


@dataclass(frozen=True)
class SynthCamera:
    """OpenCV camera: ``K`` (3x3, px), ``world_to_camera`` (4x4), plus the Mitsuba sensor ``to_world``."""

    name: str
    K: np.ndarray
    world_to_camera: np.ndarray
    width_px: int
    height_px: int


@functools.lru_cache(maxsize=2)
def _load_scan(folder: str):
    from renderers.scan import load_scan

    return load_scan(folder)


def _target(cfg: SynthConfig) -> np.ndarray:
    """What the cameras look at: the origin (spheres) or the scan's bounding-box centre."""
    if cfg.scan is None:
        return np.zeros(3)
    v = _load_scan(cfg.scan).vertices_m
    return (v.min(axis=0) + v.max(axis=0)) / 2


def synth_cameras(cfg: SynthConfig) -> list[SynthCamera]:
    """``cfg.cameras`` cameras on a horizontal arc around +Z, looking at the subject (+Y up)."""
    out = []
    n = cfg.cameras
    target = _target(cfg)
    for k in range(n):
        yaw = 0.0 if n == 1 else math.radians(-cfg.camera_arc_deg / 2 + cfg.camera_arc_deg * k / (n - 1))
        pos = target + cfg.camera_distance_m * np.array([math.sin(yaw), 0.05, math.cos(yaw)])
        fwd = (target - pos) / np.linalg.norm(target - pos)
        right = np.cross(fwd, [0.0, 1.0, 0.0])
        right /= np.linalg.norm(right)
        down = np.cross(fwd, right)
        rot = np.stack([right, down, fwd])  # rows: camera axes in world (OpenCV x right, y down, z forward)
        w2c = np.eye(4)
        w2c[:3, :3] = rot
        w2c[:3, 3] = -rot @ pos
        r = cfg.resolution_px
        h = cfg.height_px or r
        f = (r / 2) / math.tan(math.radians(cfg.fov_deg) / 2)
        K = np.array([[f, 0, r / 2], [0, f, h / 2], [0, 0, 1.0]])
        out.append(SynthCamera(f"Cam{k:02d}", K, w2c, r, h))
    return out


def _textures(seed: int) -> tuple[np.ndarray, np.ndarray]:
    """Two seeded albedo textures (lat-long over the sphere UVs), ``(64, 128, 3)`` float32 in [0.1, 0.9]."""
    rng = np.random.default_rng(np.random.SeedSequence([seed, 4, 2]))
    v, u = np.meshgrid(np.linspace(0, 1, 64), np.linspace(0, 1, 128), indexing="ij")
    tex = []
    for _ in range(2):
        acc = np.zeros((64, 128, 3))
        for _ in range(6):
            fu, fv = rng.integers(1, 6, size=2)
            ph = rng.uniform(0, 2 * math.pi, size=3)
            amp = rng.uniform(0.05, 0.15, size=3)
            acc += amp * np.sin(2 * math.pi * (fu * u[..., None] + fv * v[..., None]) + ph)
        base = rng.uniform(0.35, 0.65, size=3)
        tex.append(np.clip(base + acc, 0.1, 0.9).astype(np.float32))
    return tex[0], tex[1]


def _sensor(mi, cam: SynthCamera, spp: int, seed_offset: int = 0) -> dict:
    c2w = np.linalg.inv(cam.world_to_camera)
    # Mitsuba's camera looks along +Z with +Y up and +X to the left: OpenCV axes times diag(-1, -1, 1).
    to_world = c2w @ np.diag([-1.0, -1.0, 1.0, 1.0])
    fov = math.degrees(2 * math.atan((cam.width_px / 2) / cam.K[0, 0]))
    return {
        "type": "perspective",
        "fov": fov,
        "fov_axis": "x",
        "to_world": mi.ScalarTransform4f(to_world.tolist()),
        "film": {"type": "hdrfilm", "width": cam.width_px, "height": cam.height_px, "rfilter": {"type": "box"},
                 "pixel_format": "rgba"},
        "sampler": {"type": "independent", "sample_count": spp},
    }


def _directional(mi, light_dir: np.ndarray, irradiance: np.ndarray, sampling_weight: float = 1.0) -> dict:
    # A directional emitter emits along to_world·(0,0,1): toward -l (from the light to the subject).
    return {
        "type": "directional",
        "direction": (-np.asarray(light_dir, dtype=np.float64)).tolist(),
        "irradiance": {"type": "rgb", "value": np.asarray(irradiance, dtype=np.float64).tolist()},
        "sampling_weight": float(sampling_weight),
    }


def _subject(mi, cfg: SynthConfig) -> dict:
    if cfg.scan is not None:
        from renderers.mitsuba_backend import build_mesh

        scan = _load_scan(cfg.scan)
        tex = np.ascontiguousarray(scan.diffuse_albedo, dtype=np.float32)
        bsdf = {"type": "twosided", "bsdf": {"type": "diffuse", "reflectance": {
            "type": "bitmap", "data": mi.TensorXf(tex), "raw": True, "filter_type": "bilinear", "wrap_mode": "clamp"}}}
        return {"head": build_mesh(mi, scan, bsdf)}
    tex_a, tex_b = _textures(cfg.seed)
    return {
        "head": {"type": "sphere", "radius": 0.1, "center": [0.0, 0.0, 0.0],
                 "bsdf": {"type": "diffuse", "reflectance": {"type": "bitmap", "bitmap": mi.Bitmap(tex_a), "raw": True}}},
        "side": {"type": "sphere", "radius": 0.04, "center": [0.085, 0.07, 0.07],
                 "bsdf": {"type": "diffuse", "reflectance": {"type": "bitmap", "bitmap": mi.Bitmap(tex_b), "raw": True}}},
    }


def scene_dict(mi, cfg: SynthConfig, cam: SynthCamera, emitters: dict, integrator: dict | None = None) -> dict:
    d = {
        "type": "scene",
        "integrator": integrator or {"type": "direct", "bsdf_samples": 0, "emitter_samples": 1},
        "sensor": _sensor(mi, cam, cfg.spp),
    }
    d.update(_subject(mi, cfg))
    d.update(emitters)
    return d


def _render_rgb(mi, scene, spp: int | None = None, seed: int = 0) -> np.ndarray:
    img = np.array(mi.render(scene, seed=seed, spp=spp or 0), dtype=np.float32)
    return np.ascontiguousarray(img[..., :3])


def render_olat(
    cfg: SynthConfig, cam: SynthCamera, light_dirs: np.ndarray, progress: bool = False, render_seed: int | None = None
) -> np.ndarray:
    """One render per light (unit irradiance, same sampler seed for every light) → ``(N, H, W, 3)`` float32.

    ``render_seed`` (default ``cfg.seed``) changes only the Monte Carlo samples, not the scene.
    """
    from manifests.progress import tqdm
    from renderers.mitsuba_variant import mitsuba

    mi = mitsuba()
    scene = mi.load_dict(scene_dict(mi, cfg, cam, {"light": _directional(mi, light_dirs[0], np.ones(3))}))
    params = mi.traverse(scene)
    out = np.empty((len(light_dirs), cam.height_px, cam.width_px, 3), dtype=np.float32)
    for i, ld in enumerate(tqdm(light_dirs, desc=f"OLAT {cam.name}", disable=not progress, unit="light")):
        params["light.to_world"] = mi.Transform4f().look_at(origin=[0, 0, 0], target=(-ld).tolist(), up=_up_for(ld))
        params.update()
        out[i] = _render_rgb(mi, scene, cfg.spp, seed=cfg.seed if render_seed is None else render_seed)
    return out


def _up_for(d: np.ndarray) -> list[float]:
    return [1.0, 0.0, 0.0] if abs(d[1]) > 0.9 else [0.0, 1.0, 0.0]


def render_rig_weighted(
    cfg: SynthConfig, cam: SynthCamera, light_dirs: np.ndarray, weights: np.ndarray, spp: int, seed: int = 0
) -> np.ndarray:
    """The scene lit by every rig light at once, light i with irradiance ``weights[i]`` (RGB) → ``(H, W, 3)``.

    Emitter sampling is proportional to each light's luminance weight (less Monte Carlo noise).
    """
    from renderers.mitsuba_variant import mitsuba

    mi = mitsuba()
    w = np.asarray(weights, dtype=np.float64)
    lum = w @ np.array([0.2126, 0.7152, 0.0722])
    emitters = {
        f"light{i:03d}": _directional(mi, light_dirs[i], w[i], max(float(lum[i]), 1e-9 * float(lum.max())))
        for i in range(len(light_dirs))
        if np.any(w[i] > 0)
    }
    scene = mi.load_dict(scene_dict(mi, cfg, cam, emitters))
    return _render_rgb(mi, scene, spp, seed)


def render_envmap(
    cfg: SynthConfig, cam: SynthCamera, env: np.ndarray, spp: int, env_to_world: np.ndarray | None = None, seed: int = 0
) -> np.ndarray:
    """The scene lit by the continuous equirect map ``env`` (Mitsuba ``envmap``; identity = our convention)."""
    from renderers.mitsuba_variant import mitsuba

    mi = mitsuba()
    to_world = np.eye(4)
    if env_to_world is not None:
        to_world[:3, :3] = env_to_world
    emitter = {"type": "envmap", "bitmap": mi.Bitmap(np.ascontiguousarray(env, dtype=np.float32)),
               "to_world": mi.ScalarTransform4f(to_world.tolist())}
    integrator = {"type": "direct", "bsdf_samples": 1, "emitter_samples": 1}
    scene = mi.load_dict(scene_dict(mi, cfg, cam, {"env": emitter}, integrator))
    return _render_rgb(mi, scene, spp, seed)


def render_ground_truth(cfg: SynthConfig, cam: SynthCamera) -> dict[str, np.ndarray]:
    """Per camera: ``albedo`` ``(H, W, 3)``, world ``normal`` ``(H, W, 3)`` and coverage ``mask`` ``(H, W)``."""
    from renderers.mitsuba_variant import mitsuba

    mi = mitsuba()
    integ = {"type": "aov", "aovs": "alb:albedo,nn:sh_normal", "inner": {"type": "direct"}}  # inner: alpha
    scene = mi.load_dict(scene_dict(mi, cfg, cam, {}, integ))
    img = np.array(mi.render(scene, seed=cfg.seed, spp=max(cfg.spp, 16)), dtype=np.float32)
    # Channels: R, G, B, A, alb.R/G/B, nn.X/Y/Z.
    mask = img[..., 3]
    albedo = img[..., 4:7]
    normal = img[..., 7:10]
    norm = np.linalg.norm(normal, axis=-1, keepdims=True)
    normal = np.where(norm > 1e-6, normal / np.maximum(norm, 1e-6), 0.0)
    return {"albedo": albedo, "normal": normal.astype(np.float32), "mask": mask}


def write_synth_subject(out_root: str | Path, cfg: SynthConfig, progress: bool = True) -> dict:
    """Render and write a synthetic subject in the FaceOLAT layout; returns the summary (also ``synth.json``).

    ``ROOT/light_pattern_per_frame.json``, ``ROOT/light_pattern_metadata.json`` (our own Fibonacci dome),
    ``ROOT/CamXX/<id>/<id>.<frame+1:06d>.exr`` for every frame (full-lit frames = all lights at unit
    irradiance), ``ROOT/groundtruth/CamXX/<id>/{albedo,normal}.exr`` and ``mask.exr``,
    ``ROOT/calibration/cameras/000.xml`` (Metashape XML of the cameras).
    """
    from datagen.olat.calibration import write_metashape_xml

    root = Path(out_root)
    positions = fibonacci_dome(cfg.n_lights)
    rig = LightRig.from_positions(positions)
    schedule = default_frame_schedule(cfg.n_lights, seed=cfg.seed)
    files = write_light_files(root, positions, schedule)
    capture_id = f"synth{cfg.seed:04d}" if cfg.scan is None else _load_scan(cfg.scan).scan_id
    cams = synth_cameras(cfg)
    for cam in cams:
        stack = render_olat(cfg, cam, rig.directions_world, progress=progress)
        full = stack.sum(axis=0)
        folder = root / cam.name / capture_id
        for frame, lid in enumerate(schedule):
            img = full if lid == 0 else stack[lid - 1]
            path = folder / frame_file_name(capture_id, frame)
            files[path.relative_to(root).as_posix()] = write_exr(path, img)
        gt = render_ground_truth(cfg, cam)
        gdir = root / "groundtruth" / cam.name / capture_id
        for name, arr in gt.items():
            files[f"groundtruth/{cam.name}/{capture_id}/{name}.exr"] = write_exr(gdir / f"{name}.exr", arr)
    files["calibration/cameras/000.xml"] = write_metashape_xml(root / "calibration" / "cameras" / "000.xml", cams)
    summary = {"config": asdict(cfg), "capture_id": capture_id, "cameras": [c.name for c in cams],
               "rig": rig.to_json(), "files": files}
    atomic_write(root / "synth.json", json.dumps(summary, indent=1, sort_keys=True))
    return summary
