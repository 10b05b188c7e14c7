"""Engine self-test source: a textured Lambertian sphere rendered in closed form.

radiance(pixel) = albedo(pixel) / π · E(n(pixel)) · exposure, with E integrated directly
from the sampled HDRI (``hdri.sphere.irradiance_direct``) under the item's ``env_to_world``.
Exact, renderer-free and fast, it lets the engine (plans, shards, resume, Ray, manifests)
be tested and demonstrated in seconds; it is not a training source.
"""

from __future__ import annotations

import functools
import math
from pathlib import Path

import numpy as np

from datagen.pairs.plan import WorkItem, resolve_hdri_path, stable_seed
from hdri import sphere
from hdri.frequency import analysis_map
from hdri.library import load_map
from manifests.imageio import write_exr, write_png


@functools.lru_cache(maxsize=64)
def _reduced_map(library: str, hdri_id: str) -> np.ndarray:
    return analysis_map(load_map(resolve_hdri_path(library, hdri_id)), 64)


def sphere_albedo(points: np.ndarray, subject: str) -> np.ndarray:
    """A smooth, subject-dependent albedo pattern on the unit sphere, (N,3) → (N,3) linear."""
    rng = np.random.default_rng(np.random.SeedSequence([stable_seed("albedo", subject)]))
    base = rng.uniform(0.25, 0.6, 3)
    freq = rng.uniform(2.0, 5.0, 3)
    pattern = 0.5 + 0.5 * np.sin(freq[None, :] * points + rng.uniform(0, 2 * math.pi, 3)[None, :])
    return np.clip(base[None, :] * (0.7 + 0.6 * pattern), 0.0, 1.0)


def produce(item: WorkItem, context: dict, stage: Path) -> dict:
    n = item.resolution_px
    # orthographic view of the unit sphere from direction (pitch, yaw), +Y up
    yaw, pitch = math.radians(item.yaw_deg), math.radians(item.pitch_deg)
    view_rot = sphere.rotation_y(yaw) @ sphere.rotation_x(-pitch)
    xs = (np.arange(n) + 0.5) / n * 2.2 - 1.1
    x, y = np.meshgrid(xs, -xs)
    r2 = x * x + y * y
    inside = r2 < 1.0
    z = np.sqrt(np.clip(1.0 - r2, 0.0, None))
    normals_cam = np.stack([x, y, z], axis=-1)[inside]
    normals = normals_cam @ view_rot.T
    env = np.asarray(item.hdri["env_to_world"], np.float64).reshape(3, 3)
    irradiance = sphere.irradiance_direct(_reduced_map(context["hdri_library"], item.hdri["hdri_id"]), normals, env)
    albedo_px = sphere_albedo(normals, item.subject)
    image = np.zeros((n, n, 3), np.float32)
    albedo = np.zeros((n, n, 3), np.float32)
    image[inside] = albedo_px / math.pi * irradiance * item.hdri["exposure"]
    albedo[inside] = albedo_px
    mask = inside.astype(np.float32)
    files = {"image": "image.png", "albedo": "albedo.png", "mask": "mask.png"}
    write_png(stage / "image.png", image, srgb=True)
    write_png(stage / "albedo.png", albedo, srgb=True)
    write_png(stage / "mask.png", mask, srgb=False)
    if context.get("linear"):
        write_exr(stage / "image.exr", image)
        write_exr(stage / "albedo.exr", albedo)
        files.update(image_exr="image.exr", albedo_exr="albedo.exr")
    return {"files": files, "alignment": np.eye(3).reshape(-1).tolist(), "landmarks": None}
