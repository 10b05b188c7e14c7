"""Render consistency: the same scenes through both backends, compared pass by pass.

``datagen consistency`` writes ``DIR/report.json`` (per scene and pass: PSNR and mean relative
difference inside the skin mask for ``image`` and ``albedo``, IoU for ``mask`` and ``alpha``, the largest
landmark disagreement in pixels, the shadow-mask IoU when both renders have the shadow pass) and
``DIR/compare.png`` (Blender | Mitsuba | 8x difference per scene).
Subsurface scattering is off in these renders (it exists only in Blender).
"""

from __future__ import annotations

import dataclasses
import json
import logging
import math
import os
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Sequence

import numpy as np

from renderers.scan import MaterialParams, Scan

log = logging.getLogger(__name__)

THRESHOLDS = {"albedo_psnr_db": 40.0, "image_psnr_db": 32.0, "mask_iou": 0.99, "alpha_iou": 0.99,
              "landmark_px": 0.5, "shadow_iou": 0.98}
BUILTIN_HDRIS = ("sunset", "studio")  # one low-frequency, one high-frequency bundled map
BUILTIN_SIZE_PX = 256
BUILTIN_SPP = 256


def uv_sphere_scan(radius_m: float = 0.1, segments: int = 64, rings: int = 32, albedo: Sequence[float] = (0.6, 0.5, 0.4),
                   specular: float = 0.0, center_m: Sequence[float] = (0.0, 0.0, 0.0), texture_px: int = 8,
                   scan_id: str = "uv_sphere") -> Scan:
    """A UV sphere split at its seam, constant textures, poles on ±Y; for physics tests and fallbacks.

    u runs with the azimuth phi (0 at -Z, 0.25 at +X, as the equirect convention), v = 1 at the north pole.
    """
    c = np.asarray(center_m, np.float64)
    u = np.linspace(0.0, 1.0, segments + 1)
    v = np.linspace(1.0, 0.0, rings + 1)
    uu, vv = np.meshgrid(u, v)
    theta = np.pi * (1.0 - vv)
    phi = 2.0 * np.pi * uu
    n = np.stack([np.sin(theta) * np.sin(phi), np.cos(theta), -np.sin(theta) * np.cos(phi)], axis=-1).reshape(-1, 3)
    uvs = np.stack([uu, vv], axis=-1).reshape(-1, 2)
    idx = np.arange((rings + 1) * (segments + 1)).reshape(rings + 1, segments + 1)
    a, b = idx[:-1, :-1].ravel(), idx[:-1, 1:].ravel()
    cc, d = idx[1:, :-1].ravel(), idx[1:, 1:].ravel()
    # Outward-facing (counter-clockwise seen from outside) triangles; drop the degenerate pole ones.
    tris = np.concatenate([np.stack([a, b, cc], 1), np.stack([b, d, cc], 1)])
    pos = c + radius_m * n
    area = np.linalg.norm(np.cross(pos[tris[:, 1]] - pos[tris[:, 0]], pos[tris[:, 2]] - pos[tris[:, 0]]), axis=1)
    tris = tris[area > 1e-14 * radius_m**2]
    used = np.unique(tris)  # the dropped pole triangles leave two vertices unused
    remap = np.full(len(pos), -1, np.int64)
    remap[used] = np.arange(len(used))
    pos, n, uvs, tris = pos[used], n[used], uvs[used], remap[tris]
    t = texture_px
    flat = np.zeros((t, t, 3), np.float32)
    flat[..., 2] = 1.0
    return Scan(
        scan_id=scan_id, root=Path("."), vertices_m=pos, faces=tris.astype(np.int64), uvs=uvs, vertex_normals=n,
        diffuse_albedo=np.broadcast_to(np.asarray(albedo, np.float32), (t, t, 3)).copy(),
        specular_albedo=np.full((t, t, 3), specular, np.float32), normal_map=flat,
        skin_mask=np.ones((t, t), np.float32), material=MaterialParams(),
        licence="CC0 (generated)", source="datagen.consistency.uv_sphere_scan",
    )


# --------------------------------------------------------------------------- metrics (pure)


def psnr_db(a: np.ndarray, b: np.ndarray, region: np.ndarray, peak: float | None = None) -> float:
    """PSNR of ``a`` against the reference ``b`` over ``region`` (H, W) bool; peak = max of ``b`` there unless given.

    The toolkit's one masked PSNR (``datagen.metrics.masked_psnr``) with this peak; NaN for an empty region.
    """
    from datagen.metrics import masked_psnr

    inside = np.asarray(region, bool)
    if not inside.any():
        return float("nan")
    ref_peak = float(np.asarray(b, np.float64)[inside].max()) if peak is None else float(peak)
    return masked_psnr(a, b, inside.astype(np.float32), data_range=ref_peak)


def mean_relative_difference(a: np.ndarray, b: np.ndarray, region: np.ndarray) -> float:
    """|mean(a) - mean(b)| / mean(b) over ``region``, all channels together (a bias measure, noise averages out)."""
    x, y = np.asarray(a, np.float64)[region], np.asarray(b, np.float64)[region]
    return float(abs(x.mean() - y.mean()) / max(abs(y.mean()), 1e-12)) if y.size else float("nan")


def soft_iou(a: np.ndarray, b: np.ndarray) -> float:
    """IoU of soft masks in [0, 1]: sum(min) / sum(max) (equals the usual IoU for binary masks)."""
    x, y = np.asarray(a, np.float64), np.asarray(b, np.float64)
    union = float(np.maximum(x, y).sum())
    return 1.0 if union == 0 else float(np.minimum(x, y).sum() / union)


def compare_region(mask_a: np.ndarray, mask_b: np.ndarray) -> np.ndarray:
    """Pixels inside the skin mask of both renders (mask > 0.5 in each)."""
    return (np.asarray(mask_a) > 0.5) & (np.asarray(mask_b) > 0.5)


def landmark_disagreement_px(lm_a: dict | None, lm_b: dict | None) -> dict[str, Any] | None:
    """Largest distance between the two backends' landmark positions and the visibility agreement."""
    if lm_a is None or lm_b is None:
        return None
    pa = np.array([[np.nan, np.nan] if p[0] is None else p for p in lm_a["points_px"]], np.float64)
    pb = np.array([[np.nan, np.nan] if p[0] is None else p for p in lm_b["points_px"]], np.float64)
    d = np.linalg.norm(pa - pb, axis=1)
    d = d[np.isfinite(d)]
    same_vis = int(sum(x == y for x, y in zip(lm_a["visible"], lm_b["visible"], strict=True)))
    return {"max_px": float(d.max()) if d.size else 0.0, "visibility_agreement": same_vis / len(lm_a["visible"]),
            "visible": int(sum(lm_a["visible"]))}


def compare_renders(blender, mitsuba, lm_blender: dict | None = None, lm_mitsuba: dict | None = None) -> dict[str, Any]:
    """All figures for one scene: Blender is compared against Mitsuba (the reference for PSNR peaks)."""
    region = compare_region(blender.mask, mitsuba.mask)
    out: dict[str, Any] = {"region_px": int(region.sum())}
    out["image"] = {"psnr_db": psnr_db(blender.image, mitsuba.image, region),
                    "mean_rel_diff": mean_relative_difference(blender.image, mitsuba.image, region)}
    out["albedo"] = {"psnr_db": psnr_db(blender.albedo, mitsuba.albedo, region, peak=1.0),
                     "mean_rel_diff": mean_relative_difference(blender.albedo, mitsuba.albedo, region)}
    out["mask"] = {"iou": soft_iou(blender.mask, mitsuba.mask)}
    out["alpha"] = {"iou": soft_iou(blender.alpha, mitsuba.alpha)}
    if getattr(blender, "shadow", None) is not None and getattr(mitsuba, "shadow", None) is not None:
        # iou: the lit fraction; shadowed_iou: the covered-but-not-lit part (stricter: the smaller region)
        out["shadow"] = {"iou": soft_iou(blender.shadow, mitsuba.shadow),
                         "shadowed_iou": soft_iou(np.clip(blender.alpha - blender.shadow, 0.0, 1.0),
                                                  np.clip(mitsuba.alpha - mitsuba.shadow, 0.0, 1.0))}
    lm = landmark_disagreement_px(lm_blender, lm_mitsuba)
    if lm is not None:
        out["landmarks"] = lm
    return out


def failures(figures: dict[str, Any], thresholds: dict[str, float] = THRESHOLDS) -> list[str]:
    """Human-readable list of missed thresholds for one scene's figures (empty = pass)."""
    bad = []
    checks = [("albedo", "psnr_db", "albedo_psnr_db", ">="), ("image", "psnr_db", "image_psnr_db", ">="),
              ("mask", "iou", "mask_iou", ">="), ("alpha", "iou", "alpha_iou", ">=")]
    for pass_name, key, tkey, _ in checks:
        value = figures[pass_name][key]
        if not (value >= thresholds[tkey]):
            bad.append(f"{pass_name} {key} {value:.3f} < {thresholds[tkey]}")
    if "shadow" in figures and "shadow_iou" in thresholds and not (figures["shadow"]["iou"] >= thresholds["shadow_iou"]):
        bad.append(f"shadow iou {figures['shadow']['iou']:.4f} < {thresholds['shadow_iou']}")
    lm = figures.get("landmarks")
    if lm is not None and not (lm["max_px"] <= thresholds["landmark_px"]):
        bad.append(f"landmarks max {lm['max_px']:.3f} px > {thresholds['landmark_px']}")
    return bad


# --------------------------------------------------------------------------- built-in scenes


@dataclass(frozen=True)
class BuiltinConfig:
    size_px: int = BUILTIN_SIZE_PX
    spp: int = BUILTIN_SPP
    max_bounces: int = 3
    seed: int = 0
    head_seed: int = 0
    texture_size_px: int = 512
    hdris: tuple[str, ...] = BUILTIN_HDRIS
    pitch_deg: float = 10.0
    yaw_deg: float = 25.0
    open_head: bool = True  # also an open head (neck and mouth cut open) seen from below: back faces
    open_pitch_deg: float = -35.0
    open_hdri: str = "studio"


def write_builtin_scenes(out_dir: str | os.PathLike[str], config: BuiltinConfig = BuiltinConfig()) -> list[Path]:
    """A synthetic head scan (renderers.synth_scan) and one scene JSON per bundled HDRI, plus an open head seen
    from below (``config.open_head``); returns the JSON paths."""
    from hdri.library import builtin_hdri_dir, load_map
    from hdri.sampler import frontal_exposure
    from hdri.sphere import yaw_tilt_rotation
    from renderers.camera import framed_camera
    from renderers.scan import write_scan
    from renderers.scene import EnvironmentSpec, RenderSpec, Scene, write_scene
    from renderers.synth_scan import synth_head

    out = Path(out_dir).resolve()  # the JSONs hold absolute paths: a relative --out must not be resolved twice
    scan = synth_head(config.head_seed, texture_size_px=config.texture_size_px)
    scan_dir = write_scan(scan, out / "scan", texture_format="exr")
    camera = framed_camera(scan.vertices_m, config.size_px, config.size_px, config.pitch_deg, config.yaw_deg)
    paths = []
    for k, name in enumerate(config.hdris):
        hdri = builtin_hdri_dir() / f"{name}.exr"
        rot = yaw_tilt_rotation(math.radians(40.0 + 70.0 * k))
        scene = Scene(scan=scan_dir, camera=camera,
                      environment=EnvironmentSpec(hdri=hdri, env_to_world=rot,
                                                  exposure=frontal_exposure(load_map(hdri), rot)),
                      render=RenderSpec(spp=config.spp, seed=config.seed, max_bounces=config.max_bounces,
                                        shadow_pass=True))
        path = out / f"scene_{name}.json"
        write_scene(scene, path, relative=False)  # the bundled maps live in the bpy wheel, not beside the JSON
        paths.append(path)
    if config.open_head:
        # real scans are open at the neck and mouth: seen from below, camera rays hit back faces (docs/rendering.md)
        open_scan = synth_head(config.head_seed, texture_size_px=config.texture_size_px, open_neck=True, open_mouth=True)
        open_dir = write_scan(open_scan, out / "scan_open", texture_format="exr")
        hdri = builtin_hdri_dir() / f"{config.open_hdri}.exr"
        rot = yaw_tilt_rotation(math.radians(40.0))
        scene = Scene(scan=open_dir,
                      camera=framed_camera(open_scan.vertices_m, config.size_px, config.size_px, config.open_pitch_deg, config.yaw_deg),
                      environment=EnvironmentSpec(hdri=hdri, env_to_world=rot, exposure=frontal_exposure(load_map(hdri), rot)),
                      render=RenderSpec(spp=config.spp, seed=config.seed, max_bounces=config.max_bounces, shadow_pass=True))
        path = out / f"scene_open_below_{config.open_hdri}.json"
        write_scene(scene, path, relative=False)
        paths.append(path)
    return paths


# --------------------------------------------------------------------------- the check


def _compare_tiles(blender, mitsuba, label: str) -> tuple[list[np.ndarray], list[list[str]]]:
    from manifests.preview import preview_exposure

    scale = float(np.mean(preview_exposure(mitsuba.image)) / max(float(np.mean(mitsuba.image)), 1e-12))
    tiles, labels = [], []
    for pass_name, gain in (("image", scale), ("albedo", 1.0)):
        a, b = getattr(blender, pass_name) * gain, getattr(mitsuba, pass_name) * gain
        tiles += [a, b, np.abs(a - b) * 8.0]
        labels += [[f"{label} {pass_name}", "Blender"], [f"{label} {pass_name}", "Mitsuba"], ["|difference| x8", ""]]
    if getattr(blender, "shadow", None) is not None and getattr(mitsuba, "shadow", None) is not None:
        a, b = (np.repeat(x.shadow[..., None], 3, axis=2) for x in (blender, mitsuba))
        tiles += [a, b, np.abs(a - b)]
        labels += [[f"{label} shadow", "Blender"], [f"{label} shadow", "Mitsuba"], ["|difference|", ""]]
    return tiles, labels


def run_consistency(scene_paths: Sequence[str | os.PathLike[str]], out_dir: str | os.PathLike[str],
                    thresholds: dict[str, float] = THRESHOLDS, progress: bool = True) -> tuple[dict[str, Any], bool]:
    """Render every scene with both backends, write the outputs, ``report.json`` and ``compare.png``."""
    from manifests import atomic_write
    from manifests.preview import write_contact_sheet
    from manifests.progress import tqdm
    from renderers.outputs import landmarks_2d, render_passes, write_outputs
    from renderers.scan import load_scan
    from renderers.scene import load_scene

    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    report: dict[str, Any] = {"thresholds": thresholds, "subsurface": False,
                              "note": "subsurface scattering is off (Blender-only option); "
                                      "image PSNR peak = Mitsuba max in the region, albedo peak = 1; "
                                      "region = skin mask > 0.5 in both renders; IoU of soft masks = sum(min)/sum(max); "
                                      "shadow = lit fraction toward the key light (docs/rendering.md)",
                              "scenes": []}
    tiles: list[np.ndarray] = []
    labels: list[list[str]] = []
    ok = True
    jobs = [(Path(p), r) for p in scene_paths for r in ("blender", "mitsuba")]
    bar = tqdm(total=len(jobs), desc="consistency renders", disable=not progress)
    for path in [Path(p) for p in scene_paths]:
        scene = load_scene(path)
        if scene.render.subsurface_mm > 0:
            log.warning("%s: subsurface scattering is Blender-only; the consistency check renders without it", path)
            scene = dataclasses.replace(scene, render=dataclasses.replace(scene.render, subsurface_mm=0.0))
        scan = load_scan(scene.scan)
        renders, lms = {}, {}
        for renderer in ("blender", "mitsuba"):
            bar.set_postfix_str(f"{path.stem} {renderer}")
            renders[renderer] = render_passes(scene, renderer, scan=scan)
            write_outputs(out / path.stem / renderer, renders[renderer], scene, scan)
            lms[renderer] = landmarks_2d(scene.camera, scan)
            bar.update(1)
        figures = compare_renders(renders["blender"], renders["mitsuba"], lms["blender"], lms["mitsuba"])
        missed = failures(figures, thresholds)
        ok &= not missed
        report["scenes"].append({"scene": path.as_posix(), "name": path.stem, "width": scene.camera.width,
                                 "height": scene.camera.height, "spp": scene.render.spp,
                                 "max_bounces": scene.render.max_bounces, **figures, "failures": missed,
                                 "passed": not missed})
        t, lab = _compare_tiles(renders["blender"], renders["mitsuba"], path.stem)
        tiles += t
        labels += lab
    bar.close()
    report["passed"] = bool(ok)
    atomic_write(out / "report.json", json.dumps(report, indent=2) + "\n")
    write_contact_sheet(out / "compare.png", tiles, labels, columns=3, normalise=False)
    return report, bool(ok)
