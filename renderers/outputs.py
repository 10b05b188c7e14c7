"""A render's output folder, identical for both backends, and the render entry point.

``DIR/image.exr`` linear RGB radiance (exposure applied), ``DIR/albedo.exr`` diffuse albedo seen through
the camera (texture lookups, box-filtered over the pixel, 0 where nothing is hit), ``DIR/mask.png`` skin
mask x coverage, ``DIR/alpha.png`` coverage, ``DIR/normal.exr`` world-space shading normals (interpolated
vertex normals before normal mapping, unit length where covered, 0 elsewhere; +Y up),
``DIR/landmarks.json`` (when the scan has landmarks), ``DIR/image.png`` / ``DIR/albedo.png`` sRGB previews,
``DIR/shadow.png`` (only when the scene's ``render.shadow_pass`` is on: the fraction of each pixel whose
surface faces the key light and sees it unoccluded, 16-bit plain values) and ``DIR/render.json``
(renderer, scene, sha256 of every file, the key-light direction of the shadow pass).

Shadow mask (docs/rendering.md, "Shadow mask"): the direct light of an HDRI scene is its key light,
``l = env_to_world @ key_light(map)`` (hdri/frequency.py) unless the scene gives ``key_light_dir``.
``shadow(pixel)`` = box-filtered fraction of the pixel's footprint whose visible surface point has both
its geometric and its shading normal (interpolated vertex normal, no normal map; both flipped toward the
camera on back faces) facing ``l`` and whose shadow ray toward ``l`` escapes the scan's geometry. Each
backend makes every camera sample contribute exactly that 0/1 value (see the backends), so the pass has
no terminator noise.

Landmark positions are pure math from the camera (identical for both backends by construction);
visibility is a ray test against the scan's triangles from the camera centre.
"""

from __future__ import annotations

import dataclasses
import json
import logging
import os
from pathlib import Path
from typing import Any

import numpy as np

from manifests import atomic_write
from manifests.imageio import write_exr, write_png
from renderers.camera import project_points
from renderers.passes import RenderPasses, shadow_light_world
from renderers.registry import get_backend
from renderers.scan import Scan
from renderers.scene import CameraSpec, Scene, SceneError, scene_to_dict

log = logging.getLogger(__name__)

OUTPUT_FILES = ("image.exr", "albedo.exr", "mask.png", "alpha.png", "normal.exr", "image.png", "albedo.png")


# --------------------------------------------------------------------------- landmarks


def rays_blocked(origin: np.ndarray, targets: np.ndarray, vertices: np.ndarray, faces: np.ndarray,
                 rel_eps: float = 1e-3, chunk: int = 4096) -> np.ndarray:
    """For each target (N, 3): does a triangle cross the segment origin→target before ``1 - rel_eps``?

    Möller–Trumbore over all triangles in chunks (pure numpy, ~30 MB per chunk of 4096 faces x 68 rays).
    """
    o = np.asarray(origin, np.float64)
    t_pts = np.asarray(targets, np.float64).reshape(-1, 3)
    d = t_pts - o  # (N, 3); hit parameter t in (0, 1) lies between camera and target
    blocked = np.zeros(len(t_pts), bool)
    v = np.asarray(vertices, np.float64)
    f = np.asarray(faces, np.int64)
    for start in range(0, len(f), chunk):
        tri = v[f[start : start + chunk]]
        v0, e1, e2 = tri[:, 0], tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0]
        p = np.cross(d[:, None, :], e2[None])  # (N, F, 3)
        det = np.einsum("fk,nfk->nf", e1, p)
        ok = np.abs(det) > 1e-14
        inv = np.where(ok, 1.0 / np.where(ok, det, 1.0), 0.0)
        s = o - v0  # (F, 3)
        u = np.einsum("fk,nfk->nf", s, p) * inv
        q = np.cross(s, e1)  # (F, 3)
        w = np.einsum("nk,fk->nf", d, q) * inv
        t = np.einsum("fk,fk->f", e2, q)[None] * inv
        hit = ok & (u >= 0) & (w >= 0) & (u + w <= 1) & (t > 1e-9) & (t < 1.0 - rel_eps)
        blocked |= hit.any(axis=1)
    return blocked


def landmarks_2d(camera: CameraSpec, scan: Scan) -> dict[str, Any] | None:
    """68 projected pixel positions (continuous coordinates, conventions) and per-point visibility."""
    if scan.landmarks68_m is None:
        return None
    pts = np.asarray(scan.landmarks68_m, np.float64)
    xy, depth = project_points(camera.K_array, camera.world_to_camera_array, pts)
    in_front = depth > 1e-6
    inside = in_front & (xy[:, 0] >= 0) & (xy[:, 0] < camera.width) & (xy[:, 1] >= 0) & (xy[:, 1] < camera.height)
    occluded = rays_blocked(camera.position_m, pts, scan.vertices_m, scan.faces)
    visible = inside & ~occluded
    return {
        "convention": "pixel (0,0) centre at (0.5,0.5); x right, y down (docs/conventions.md)",
        "order": "iBUG 68",
        "points_px": [[float(a), float(b)] if f else [None, None] for (a, b), f in zip(xy, in_front, strict=True)],
        "depth_m": [float(z) for z in depth],
        "in_image": [bool(x) for x in inside],
        "visible": [bool(x) for x in visible],
    }


# --------------------------------------------------------------------------- writing


def write_outputs(out_dir: str | os.PathLike[str], passes: RenderPasses, scene: Scene, scan: Scan,
                  extra: dict[str, Any] | None = None) -> dict[str, str]:
    """Write every output file of one render; returns {file name: sha256} (also stored in render.json)."""
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    hashes = {
        "image.exr": write_exr(out / "image.exr", passes.image),
        "albedo.exr": write_exr(out / "albedo.exr", passes.albedo),
        "normal.exr": write_exr(out / "normal.exr", passes.normal),
        "mask.png": write_png(out / "mask.png", passes.mask, srgb=False, bits=16),
        "alpha.png": write_png(out / "alpha.png", passes.alpha, srgb=False, bits=16),
        "image.png": write_png(out / "image.png", passes.image, srgb=True),
        "albedo.png": write_png(out / "albedo.png", passes.albedo, srgb=True),
    }
    shadow_record: dict[str, Any] = {}
    if passes.shadow is not None:
        hashes["shadow.png"] = write_png(out / "shadow.png", np.clip(passes.shadow, 0.0, 1.0), srgb=False, bits=16)
        if passes.shadow_light_dir is not None:
            shadow_record["shadow_light_dir_world"] = [float(x) for x in passes.shadow_light_dir]
    lms = landmarks_2d(scene.camera, scan)
    if lms is not None:
        hashes["landmarks.json"] = atomic_write(out / "landmarks.json", json.dumps(lms, indent=1) + "\n")
    record = {
        "renderer": passes.renderer,
        "renderer_version": passes.renderer_version,
        "scene": scene_to_dict(scene),
        "scan_id": scan.scan_id,
        "files": hashes,
        **shadow_record,
        **(extra or {}),
    }
    atomic_write(out / "render.json", json.dumps(record, indent=2, sort_keys=True) + "\n")
    return hashes


def render_passes(scene: Scene, renderer: str, scan: Scan | None = None, env: np.ndarray | None = None) -> RenderPasses:
    """Render ``scene`` with one backend; exposure is applied here, identically for both."""
    from hdri.library import load_map
    from renderers.scan import load_scan

    backend = get_backend(renderer)
    scan = load_scan(scene.scan) if scan is None else scan
    if env is None:
        try:
            env = load_map(scene.environment.hdri)
        except ValueError as exc:  # the message names the map; say where it came from
            raise SceneError(f"{exc} (environment.hdri of the scene)") from exc
    env = np.asarray(env, np.float32)
    light = shadow_light_world(scene, env) if scene.render.shadow_pass else None
    raw = backend.render(scene, scan, env, shadow_light_dir=light)
    exposure = np.float32(scene.environment.exposure)
    return dataclasses.replace(raw, image=(raw.image * exposure).astype(np.float32))


def render_to_folder(scene: Scene, renderer: str, out_dir: str | os.PathLike[str], scan: Scan | None = None,
                     env: np.ndarray | None = None) -> RenderPasses:
    """Render and write the output folder; returns the passes."""
    from renderers.scan import load_scan

    scan = load_scan(scene.scan) if scan is None else scan
    passes = render_passes(scene, renderer, scan=scan, env=env)
    write_outputs(out_dir, passes, scene, scan)
    return passes
