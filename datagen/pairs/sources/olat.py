"""OLAT source: relight a subject-camera's OLAT stack under the item's HDRI sample and align it.

As in the paper's layout, one subject-camera has one alignment and one albedo: landmarks are
detected once on its uniform-lit image (the stack relit under a constant environment, i.e. the
albedo proxy up to the rig's irradiance), and that warp serves every relit image and the albedo.
The result is cached under ``OUT/shared/olat/`` (deterministic, atomic), so parallel workers agree.
The skin mask is the landmark mask of ``datagen.face_masks`` (face minus eyes, brows, lips, nostrils)
intersected with a foreground matte of the uniform-lit image (light stages have dark backgrounds).
"""

from __future__ import annotations

import functools
import json
from pathlib import Path

import numpy as np

from datagen.align import DEFAULT_BORDER_SCALE, Alignment, align_image, transform_points
from datagen.imageio import read_exr, write_exr, write_png
from datagen.pairs.engine import shared_dir
from datagen.pairs.plan import WorkItem, resolve_hdri_path
from hdri.library import load_map
from manifests import atomic_write, config_hash

MATTE_FRACTION = 0.05


@functools.lru_cache(maxsize=1)  # one stack per worker process at a time
def _stack(root: str, camera: str, subject: str, lights: str | None, bad: tuple[int, ...], downsample: int,
           read: str = "{}"):
    from datagen.olat.reader import ReadOptions, load_stack, open_capture
    from datagen.olat.relight import Relighter
    from datagen.olat.rig import LightRig

    capture = open_capture(root, camera, subject, lights, ReadOptions.from_json(json.loads(read)), list(bad))
    stack = load_stack(capture, list(bad), downsample, progress=False)
    rig = LightRig.from_positions(capture.lights.positions_mm)
    _capture_records[(root, camera, subject)] = capture.record()
    return stack, rig, Relighter(stack)


_capture_records: dict[tuple[str, str, str], dict] = {}  # how each capture was read (file offset, curve, ...)


@functools.lru_cache(maxsize=16)
def _env(library: str, hdri_id: str) -> np.ndarray:
    return load_map(resolve_hdri_path(library, hdri_id)).astype(np.float64)


def _stack_for(item: WorkItem, context: dict):
    return _stack(
        context["olat_root"], item.view, item.subject, context.get("lights"),
        tuple(context.get("bad_frames", ())), int(context.get("downsample", 1)),
        json.dumps(context.get("read") or {}, sort_keys=True),
    )  # fmt: skip


def foreground_matte(uniform_lit: np.ndarray, fraction: float = MATTE_FRACTION) -> np.ndarray:
    """Light-stage captures have a dark background: foreground = uniform-lit luminance above
    ``fraction`` of its 95th percentile. Trims the landmark mask where it overhangs the silhouette."""
    lum = np.asarray(uniform_lit, np.float32).mean(axis=-1)
    ref = float(np.percentile(lum, 95))
    return (lum > fraction * ref).astype(np.float32) if ref > 0 else np.ones_like(lum)


def subject_camera_alignment(item: WorkItem, context: dict, stage: Path) -> dict:
    """Alignment, landmarks, aligned albedo and mask of a subject-camera (computed once, cached)."""
    key = config_hash(
        [item.resolution_px, context.get("detector", "mediapipe"), context.get("border_scale", DEFAULT_BORDER_SCALE),
         context.get("downsample", 1), context.get("bad_frames", []), context.get("lights"), context.get("albedo_normal"),
         context.get("read")]
    )[:12]  # fmt: skip
    folder = shared_dir(stage) / "olat" / f"{item.subject}_{item.view}_{key}"
    record_path = folder / "alignment.json"
    if record_path.is_file():
        record = json.loads(record_path.read_text())
        record["albedo"] = read_exr(folder / "albedo.exr")
        record["mask"] = read_exr(folder / "mask.exr")
        return record
    from datagen.align import detect_and_align
    from datagen.face_masks import skin_mask
    from datagen.imageio import srgb_encode
    from datagen.landmarks import get_detector
    from datagen.olat.relight import albedo_proxy
    from datagen.preview import preview_exposure

    stack, rig, _ = _stack_for(item, context)
    albedo_raw = albedo_proxy(stack, rig.directions_world, reference_normal=tuple(context.get("albedo_normal", (0, 0, 1))))
    uniform_lit = srgb_encode(preview_exposure(albedo_raw, 95.0, 0.9))
    detector_name = context.get("detector", "mediapipe")
    found = detect_and_align(uniform_lit, get_detector(detector_name), item.resolution_px, float(context.get("border_scale", DEFAULT_BORDER_SCALE)))
    if found is None:
        raise ValueError(f"no face found by {detector_name} on the uniform-lit image of {item.subject}/{item.view}")
    alignment, raw_lm = found
    aligned_lm = transform_points(alignment.raw_to_aligned, raw_lm)
    albedo = np.clip(align_image(albedo_raw, alignment), 0.0, None)
    mask = skin_mask(aligned_lm, (item.resolution_px, item.resolution_px), matte=foreground_matte(albedo))
    write_exr(folder / "albedo.exr", albedo)
    write_exr(folder / "mask.exr", mask)
    record = {
        "alignment": alignment.to_json(),
        "landmarks_raw": raw_lm.tolist(),
        "landmarks": aligned_lm.tolist(),
        "detector": detector_name,
    }
    atomic_write(record_path, json.dumps(record, indent=1, sort_keys=True))
    return {**record, "albedo": albedo, "mask": mask}


def produce(item: WorkItem, context: dict, stage: Path) -> dict:
    from datagen.olat.relight import to_images
    from datagen.olat.weights import light_weights_batch

    stack, rig, relighter = _stack_for(item, context)
    pre = subject_camera_alignment(item, context, stage)
    alignment = Alignment.from_json(pre["alignment"])
    env_to_world = np.asarray(item.hdri["env_to_world"], np.float64).reshape(1, 3, 3)
    weights = light_weights_batch(
        _env(context["hdri_library"], item.hdri["hdri_id"]), rig.directions_world, env_to_world,
        basis=context.get("basis", "nearest"), valid=stack.valid,
    )  # fmt: skip
    relit = to_images(relighter.relight(weights, float(item.hdri["exposure"])), stack.height, stack.width)[0]
    image = np.clip(align_image(relit, alignment), 0.0, None)
    files = {"image": "image.png", "albedo": "albedo.png", "mask": "mask.png"}
    write_png(stage / "image.png", image, srgb=True)
    write_png(stage / "albedo.png", np.clip(pre["albedo"], 0.0, 1.0), srgb=True)
    write_png(stage / "mask.png", pre["mask"], srgb=False)
    if context.get("linear"):
        write_exr(stage / "image.exr", image)
        write_exr(stage / "albedo.exr", pre["albedo"])
        files.update(image_exr="image.exr", albedo_exr="albedo.exr")
    if context.get("keep_raw"):
        write_exr(stage / "raw_image.exr", relit)
        files["raw_image"] = "raw_image.exr"
    return {
        "files": files,
        "alignment": np.asarray(pre["alignment"]["raw_to_aligned"]).reshape(-1).tolist(),
        "landmarks": pre["landmarks"],
        "detector": pre["detector"],
        "light_weights": np.asarray(weights[0]).tolist(),  # (N lights, 3) radiance·sr, before exposure
        "olat_capture": _capture_records.get((context["olat_root"], item.view, item.subject)),
    }
