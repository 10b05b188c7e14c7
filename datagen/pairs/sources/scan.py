"""Scan source: render a scan under the item's HDRI sample directly in the aligned frame.

A raw camera frames the whole head on the item's (pitch, yaw) view; the scan's 68 landmark
vertices projected by it are the ground-truth landmarks (no detector) and define the FFHQ crop
(``datagen.align``). The crop is a similarity of the image plane, so instead of rendering the
raw view and resampling it, the crop is folded into the camera (:func:`aligned_camera`) and the
aligned image, albedo, mask and normals are rendered at the output size: no interpolation blur,
no black borders where the crop leaves the raw frame, exact anti-aliased targets. The stored
``alignment`` is the raw → aligned matrix of the raw camera, as for photos.
``normal`` is the camera-space shading normal encoded 0.5·n + 0.5; ``shadow_mask`` is the backends'
shadow pass (1 where the HDRI's key light reaches the surface unoccluded; docs/rendering.md).
``face_mask`` is the face region in the paper's ``align_mask_face`` convention
(:func:`datagen.paper_masks.paper_face_mask` of the rendered albedo, sRGB-encoded, with the projected
landmarks and the render's coverage as the matte: hairline, ears, eyes/brows/lips inside).
"""

from __future__ import annotations

import functools
from dataclasses import replace
from pathlib import Path
from typing import Any

import numpy as np

from datagen.align import DEFAULT_BORDER_SCALE, compute_alignment
from datagen.pairs.plan import WorkItem, resolve_hdri
from hdri.library import load_map
from manifests.imageio import write_exr, write_png


def _scan(path: str):
    """The scan at ``path``, loaded once per worker process while its files are unchanged: the cache key
    is the path plus each file's name, size and modification time, so an edited scan is reloaded. One
    :class:`Scan` object per content also keeps the backends' per-scan texture caches
    (``renderers.material.per_object``) warm across the pairs of that scan."""
    root = Path(path)
    content = tuple(sorted((p.name, p.stat().st_size, p.stat().st_mtime_ns) for p in root.iterdir() if p.is_file()))
    return _load_scan(str(root.resolve()), content)


@functools.lru_cache(maxsize=8)
def _load_scan(path: str, content: tuple) -> object:
    from renderers.scan import load_scan

    return load_scan(path)


@functools.lru_cache(maxsize=16)
def _env(library: str, hdri_id: str) -> tuple[str, np.ndarray, list[float]]:
    entry = resolve_hdri(library, hdri_id)
    return str(entry.path), load_map(entry.path), [float(x) for x in entry.key_light_dir]


def check_scans_at_start(scans: dict[str, str]) -> dict[str, dict[str, Any]]:
    """Refuse, before any work is planned, a listed scan (scan_id → folder) that :func:`renderers.scan.load_scan`
    would reject or that has no ``landmarks68`` (the pairs' alignment and ground-truth landmarks are its landmarks
    projected); returns each scan.json's fields, scan_id → fields, for the other start-up lines (licences).
    ``ScanFormatError``/``InputError`` names the file and the fix. Reads each scan.json and OBJ only
    (:func:`renderers.scan.read_scan_json`, :func:`renderers.scan.check_scan_mesh`: no maps, no seam split), so a
    run over many scans starts without loading them."""
    from manifests.cli_types import InputError
    from renderers.scan import JSON_NAME, check_scan_mesh, read_scan_json

    metas = {}
    for sid, path in scans.items():
        metas[sid] = meta = read_scan_json(path)
        if meta.get("landmarks68") is None:
            raise InputError(str(Path(path) / JSON_NAME), "has no landmarks68; the pairs' alignment needs them",
                             f"run `datagen scan landmarks {path}`, or write landmarks68 into it by hand")
    for sid, path in scans.items():  # the OBJs after every scan.json: the cheap refusals first
        check_scan_mesh(path, metas[sid])
    return metas


def raw_camera(scan, resolution_px: int, pitch_deg: float, yaw_deg: float):
    """The raw render's camera: the head framed on the (pitch, yaw) view of the paper's grid."""
    from renderers.camera import framed_camera

    return framed_camera(scan.vertices_m, resolution_px, resolution_px, pitch_deg, yaw_deg, fill=0.95)


def aligned_camera(camera, raw_to_aligned: np.ndarray, size_px: int):
    """The camera whose image is the raw camera's image warped by the similarity ``raw_to_aligned``.

    With ``H·K = K'·Rz`` (``K'`` square-pixel intrinsics, ``Rz`` a rotation about the optical axis),
    the aligned camera has intrinsics ``K'`` and ``world_to_camera' = Rz·world_to_camera``.
    """
    from renderers.scene import CameraSpec

    h = np.asarray(raw_to_aligned, np.float64) / raw_to_aligned[2, 2]
    a, b = 0.5 * (h[0, 0] + h[1, 1]), 0.5 * (h[1, 0] - h[0, 1])
    scale = float(np.hypot(a, b))
    if np.abs(h[2, :2]).max() > 1e-9 or abs(h[0, 0] - h[1, 1]) > 1e-6 * scale or abs(h[1, 0] + h[0, 1]) > 1e-6 * scale:
        raise ValueError("the alignment is not a similarity of the image plane; cannot fold it into the camera")
    k = camera.K_array
    m = h @ k
    k_new = np.array([[scale * k[0, 0], 0.0, m[0, 2]], [0.0, scale * k[1, 1], m[1, 2]], [0.0, 0.0, 1.0]])
    rz = np.eye(4)
    rz[:2, :2] = np.array([[a, -b], [b, a]]) / scale
    return CameraSpec(width=size_px, height=size_px, K=k_new.tolist(), world_to_camera=(rz @ camera.world_to_camera_array).tolist())


def camera_space_normals(normal_world: np.ndarray, world_to_camera: np.ndarray) -> np.ndarray:
    """World-space unit normals (H, W, 3) → OpenCV camera space (zero stays zero)."""
    r = np.asarray(world_to_camera, np.float64)[:3, :3]
    return (normal_world.astype(np.float64) @ r.T).astype(np.float32)


def produce(item: WorkItem, context: dict, stage: Path) -> dict:
    from datagen.paper_masks import paper_face_mask
    from manifests.imageio import srgb_encode
    from renderers.camera import project_points
    from renderers.outputs import landmarks_2d, render_passes
    from renderers.scene import EnvironmentSpec, RenderSpec, Scene

    scan_path = context["scans"][item.subject]
    scan = _scan(scan_path)
    if scan.landmarks68_m is None:
        raise ValueError(f"scan {scan_path} has no landmarks68 in scan.json (edited since the plan was made?); "
                         f"run `datagen scan landmarks {scan_path}`")
    hdri_path, env, key_light_dir = _env(context["hdri_library"], item.hdri["hdri_id"])
    raw_px = int(context.get("raw_resolution") or item.resolution_px)
    camera = raw_camera(scan, raw_px, item.pitch_deg, item.yaw_deg)
    scene = Scene(
        scan=str(scan_path),
        camera=camera,
        environment=EnvironmentSpec(
            hdri=hdri_path,
            env_to_world=np.asarray(item.hdri["env_to_world"], float).reshape(3, 3).tolist(),
            exposure=float(item.hdri["exposure"]),
            key_light_dir=key_light_dir,
        ),
        render=RenderSpec(
            spp=item.spp, seed=item.seed % (2**31), max_bounces=int(context.get("max_bounces", 4)), shadow_pass=True,
            denoise=str(context.get("denoise", "none")),
        ),
    )
    # The raw landmarks only place the crop: a projection, no visibility test (that runs once, below, for the
    # aligned camera, whose centre is the raw camera's).
    raw_lm, _ = project_points(camera.K_array, camera.world_to_camera_array, np.asarray(scan.landmarks68_m, np.float64))
    alignment = compute_alignment(
        raw_lm, (raw_px, raw_px), item.resolution_px, float(context.get("border_scale", DEFAULT_BORDER_SCALE))
    )
    aligned = aligned_camera(camera, alignment.raw_to_aligned, item.resolution_px)
    passes = render_passes(replace(scene, camera=aligned), item.renderer, scan, env)
    lms = landmarks_2d(aligned, scan)
    n_cam = camera_space_normals(passes.normal, aligned.world_to_camera_array)
    covered = np.linalg.norm(n_cam, axis=-1, keepdims=True) > 1e-6
    files = {"image": "image.png", "albedo": "albedo.png", "mask": "mask.png", "normal": "normal.png",
             "shadow_mask": "shadow_mask.png", "face_mask": "face_mask.png"}
    write_png(stage / "shadow_mask.png", passes.shadow, srgb=False)
    write_png(stage / "image.png", np.clip(passes.image, 0.0, None), srgb=True)
    write_png(stage / "albedo.png", np.clip(passes.albedo, 0.0, 1.0), srgb=True)
    write_png(stage / "mask.png", passes.mask, srgb=False)
    write_png(stage / "normal.png", np.where(covered, 0.5 * n_cam + 0.5, 0.0), srgb=False)
    aligned_lm, _ = project_points(aligned.K_array, aligned.world_to_camera_array, np.asarray(scan.landmarks68_m, np.float64))
    face = paper_face_mask(srgb_encode(np.clip(passes.albedo, 0.0, 1.0)), aligned_lm, matte=covered[..., 0].astype(np.float32))
    write_png(stage / "face_mask.png", face, srgb=False)
    if context.get("linear"):
        write_exr(stage / "image.exr", passes.image)
        write_exr(stage / "albedo.exr", passes.albedo)
        files.update(image_exr="image.exr", albedo_exr="albedo.exr")
    if context.get("keep_raw"):
        raw = render_passes(replace(scene, render=replace(scene.render, shadow_pass=False)), item.renderer, scan, env)
        write_exr(stage / "raw_image.exr", raw.image)
        write_exr(stage / "raw_albedo.exr", raw.albedo)
        write_png(stage / "raw_mask.png", raw.mask, srgb=False)
        files.update(raw_image="raw_image.exr", raw_albedo="raw_albedo.exr", raw_mask="raw_mask.png")
    return {
        "files": files,
        "alignment": alignment.raw_to_aligned.reshape(-1).tolist(),
        "landmarks": lms["points_px"],
        "landmarks_visible": lms["visible"],
        "camera": {"K": aligned.K_array.tolist(), "world_to_camera": aligned.world_to_camera_array.tolist()},
        "raw_camera": {"K": camera.K_array.tolist(), "world_to_camera": camera.world_to_camera_array.tolist()},
        "renderer_version": passes.renderer_version,
        "scan_licence": scan.licence,
    }
