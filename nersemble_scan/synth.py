"""Synthetic NeRSemble fixture: procedural heads rendered from a 16-camera rig into the v2/v1 layout.

``write_fixture(ROOT, subjects=N)`` writes, for participants 001..N (head k = ``synth_head(seed + k)``):

- ``ROOT/<pid>/calibration/camera_params.json`` (v2: ``world_2_cam`` per serial, one shared full-frame
  ``intrinsics``), ``ROOT/<pid>/calibration/color_calibration.json`` (identity matrices);
- ``ROOT/<pid>/sequences/SYN-UNIFORM`` (uniform white environment) and ``SYN-HDRI`` (a bundled HDRI, low-frequency
  ``courtyard`` by default, turned by a per-subject yaw, exposure normalised to a frontal irradiance of 0.8·π):
  ``timesteps/frame_00000/images/cam_<serial>.png`` (8-bit sRGB);
- ``ROOT/geometry/<pid>.obj`` (the head with its UVs, world frame = scan frame) and ``<pid>.landmarks.json``;
- ``ROOT/ground_truth/<pid>/diffuse_albedo.exr``, ``skin_mask.png``, ``lighting.json`` (per sequence: the
  radiance SH (9x3, exposure applied), ``env_to_world``, exposure);
- ``ROOT/metadata_sequences.csv`` (``participant_id``, ``wears_glasses`` = 0, ``gender`` = synthetic).

Renders: Mitsuba ``path`` integrator (max depth 3: direct light and two bounces), Lambertian BSDF with the head's
diffuse albedo (no specular, no normal map), box filter. The rig: 16 cameras at ``distance_m`` (1 m) on a
frontal arc of yaw −84°…84° (≈ 170°), pitch alternating −8° / +10°, looking at the head centre; image size
H x round(H·2200/3208) (the NeRSemble aspect), vertical field covering 0.36 m at 1 m.
"""

from __future__ import annotations

import csv
import io
import json
import logging
import math
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from hdri.library import builtin_hdri_dir, load_map
from hdri.sampler import frontal_exposure
from hdri.sphere import project_sh9, rotation_y
from manifests import atomic_write
from manifests.imageio import write_exr, write_png
from nersemble_scan.reader import FULL_HEIGHT_PX, FULL_WIDTH_PX, SERIALS
from renderers.camera import orbit_camera
from renderers.exchange.obj import write_obj
from renderers.mitsuba_variant import mitsuba
from renderers.scan import Scan, obj_arrays
from renderers.synth_scan import synth_head

log = logging.getLogger(__name__)

SEQUENCES = {"uniform": "SYN-UNIFORM", "hdri": "SYN-HDRI"}
RIG_YAWS_DEG = tuple(float(y) for y in np.linspace(-84.0, 84.0, 16))
RIG_PITCHES_DEG = tuple(-8.0 if i % 2 == 0 else 10.0 for i in range(16))
VERTICAL_FIELD_M = 0.36
UNIFORM_RADIANCE = 0.8  # white Lambertian under it: radiance 0.8 (the toolkit's exposure target)
SALT = 0x4E52


@dataclass(frozen=True)
class SynthConfig:
    subjects: int = 2
    seed: int = 0
    image_height_px: int = 192
    texture_size_px: int = 256
    mesh_resolution: int = 96
    hdri: str = "courtyard"
    spp: int = 32
    distance_m: float = 1.0
    lightings: tuple[str, ...] = ("uniform", "hdri")


def image_size(height_px: int) -> tuple[int, int]:
    """(W, H) with the NeRSemble aspect 2200:3208."""
    return max(1, int(round(height_px * FULL_WIDTH_PX / FULL_HEIGHT_PX))), int(height_px)


def rig(height_px: int, distance_m: float = 1.0, centre_m=(0.0, 0.0, 0.0)) -> list[tuple[str, np.ndarray, np.ndarray]]:
    """The 16 cameras: (serial, K for the W x H render, world_to_camera 4x4). Serials are ordered by yaw."""
    w, h = image_size(height_px)
    f = h * distance_m / VERTICAL_FIELD_M
    k = np.array([[f, 0.0, w / 2.0], [0.0, f, h / 2.0], [0.0, 0.0, 1.0]])
    return [(s, k, orbit_camera(centre_m, distance_m, p, y))
            for s, p, y in zip(SERIALS, RIG_PITCHES_DEG, RIG_YAWS_DEG, strict=True)]


def full_frame_K(k: np.ndarray, width: int, height: int) -> np.ndarray:
    """The K of a W x H render expressed for the full 2200 x 3208 frame (what camera_params.json stores)."""
    return np.diag([FULL_WIDTH_PX / width, FULL_HEIGHT_PX / height, 1.0]) @ k


def _sensor(mi, k: np.ndarray, w2c: np.ndarray, w: int, h: int, spp: int) -> dict:
    c2w = np.linalg.inv(w2c) @ np.diag([-1.0, -1.0, 1.0, 1.0])  # OpenCV -> Mitsuba camera axes
    return {
        "type": "perspective", "fov": math.degrees(2.0 * math.atan(0.5 * w / k[0, 0])), "fov_axis": "x",
        "principal_point_offset_x": (0.5 * w - k[0, 2]) / w, "principal_point_offset_y": (0.5 * h - k[1, 2]) / h,
        "near_clip": 1e-3, "far_clip": 1e3, "to_world": mi.ScalarTransform4f(c2w.tolist()),
        "film": {"type": "hdrfilm", "width": w, "height": h, "rfilter": {"type": "box"}, "pixel_format": "rgb"},
        "sampler": {"type": "independent", "sample_count": int(spp)},
    }


def _mesh(mi, scan: Scan):
    import drjit as dr

    tex = {"type": "bitmap", "data": mi.TensorXf(np.ascontiguousarray(scan.diffuse_albedo, np.float32)), "raw": True,
           "filter_type": "bilinear", "wrap_mode": "clamp"}
    props = mi.Properties()
    props["bsdf"] = mi.load_dict({"type": "diffuse", "reflectance": tex})
    v = np.asarray(scan.vertices_m, np.float32)
    mesh = mi.Mesh("head", len(v), len(scan.faces), props=props, has_vertex_normals=True, has_vertex_texcoords=True)
    params = mi.traverse(mesh)
    uv = np.asarray(scan.uvs, np.float32).copy()
    uv[:, 1] = 1.0 - uv[:, 1]  # Mitsuba bitmap row 0 is at v = 0
    params["vertex_positions"] = dr.ravel(mi.TensorXf(v))
    params["faces"] = dr.ravel(mi.TensorXu(np.asarray(scan.faces, np.uint32)))
    params["vertex_normals"] = dr.ravel(mi.TensorXf(np.asarray(scan.vertex_normals, np.float32)))
    params["vertex_texcoords"] = dr.ravel(mi.TensorXf(uv))
    params.update()
    return mesh


def render_rig(scan: Scan, cameras: list[tuple[str, np.ndarray, np.ndarray]], width: int, height: int,
               env: np.ndarray | None, env_to_world: np.ndarray | None, radiance_scale: float, spp: int,
               seed: int) -> list[np.ndarray]:
    """Linear renders (H, W, 3) float32 of a diffuse-only scan; ``env`` None = uniform environment."""
    mi = mitsuba()
    d: dict = {"type": "scene", "integrator": {"type": "path", "max_depth": 3}, "head": _mesh(mi, scan)}
    if env is None:
        d["env"] = {"type": "constant", "radiance": {"type": "rgb", "value": [radiance_scale] * 3}}
    else:
        e2w = np.eye(4)
        e2w[:3, :3] = env_to_world
        d["env"] = {"type": "envmap", "bitmap": mi.Bitmap(np.ascontiguousarray(env * radiance_scale, np.float32)),
                    "to_world": mi.ScalarTransform4f(e2w.tolist())}
    for i, (_, k, w2c) in enumerate(cameras):
        d[f"cam{i:02d}"] = _sensor(mi, k, w2c, width, height, spp)
    scene = mi.load_dict(d)
    out = []
    for i in range(len(cameras)):
        img = mi.render(scene, sensor=i, spp=int(spp), seed=int(seed) * 97 + i)
        out.append(np.array(img, dtype=np.float32)[..., :3])
    return out


def _csv(rows: list[dict[str, str]]) -> str:
    buf = io.StringIO()
    writer = csv.DictWriter(buf, fieldnames=list(rows[0]), lineterminator="\n")
    writer.writeheader()
    writer.writerows(rows)
    return buf.getvalue()


def write_fixture(out: str | Path, config: SynthConfig | None = None) -> list[int]:
    """Write the synthetic capture (module docstring); returns the participant ids."""
    from tqdm import tqdm

    cfg = config or SynthConfig()
    root = Path(out)
    w, h = image_size(cfg.image_height_px)
    env = load_map(builtin_hdri_dir() / f"{cfg.hdri}.exr") if "hdri" in cfg.lightings else None
    pids = list(range(1, cfg.subjects + 1))
    meta_rows = []
    for pid in tqdm(pids, desc="synth subjects", unit="subject", disable=len(pids) < 2):
        rng = np.random.default_rng(np.random.SeedSequence([cfg.seed, pid, SALT]))
        scan = synth_head(cfg.seed + pid - 1, cfg.texture_size_px, cfg.mesh_resolution)
        centre = 0.5 * (scan.vertices_m.min(0) + scan.vertices_m.max(0))
        cams = rig(h, cfg.distance_m, centre)
        pdir = root / f"{pid:03d}"
        params = {"world_2_cam": {s: m.tolist() for s, _, m in cams},
                  "intrinsics": full_frame_K(cams[0][1], w, h).tolist()}
        atomic_write(pdir / "calibration" / "camera_params.json", json.dumps(params, indent=1) + "\n")
        atomic_write(pdir / "calibration" / "color_calibration.json",
                     json.dumps({s: np.eye(3).tolist() for s, _, _ in cams}) + "\n")
        lighting = {}
        for kind in cfg.lightings:
            if kind == "uniform":
                images = render_rig(scan, cams, w, h, None, None, UNIFORM_RADIANCE, cfg.spp, pid)
                sh = np.zeros((9, 3))
                sh[0] = UNIFORM_RADIANCE * 4.0 * math.pi * 0.282095
                lighting[SEQUENCES[kind]] = {"type": "uniform", "radiance": UNIFORM_RADIANCE, "sh9": sh.tolist()}
            elif kind == "hdri":
                e2w = rotation_y(math.radians(float(rng.uniform(-60.0, 60.0))))
                exposure = frontal_exposure(env, e2w)
                images = render_rig(scan, cams, w, h, env, e2w, exposure, cfg.spp, pid + 1000)
                lighting[SEQUENCES[kind]] = {"type": "hdri", "hdri": cfg.hdri, "env_to_world": e2w.tolist(),
                                             "exposure": exposure, "sh9": (project_sh9(env, e2w) * exposure).tolist()}
            else:
                raise ValueError(f"unknown lighting {kind!r}; use uniform or hdri")
            frame_dir = pdir / "sequences" / SEQUENCES[kind] / "timesteps" / "frame_00000" / "images"
            for (serial, _, _), img in zip(cams, images, strict=True):
                write_png(frame_dir / f"cam_{serial}.png", np.clip(img, 0.0, 1.0), srgb=True)
        positions, texcoords, face_v, face_vt, lm = obj_arrays(scan)
        write_obj(root / "geometry" / f"{pid:03d}.obj", positions, texcoords, face_v, face_vt,
                  header=f"synthetic NeRSemble head {pid:03d}")
        atomic_write(root / "geometry" / f"{pid:03d}.landmarks.json", json.dumps([int(i) for i in lm]) + "\n")
        gt = root / "ground_truth" / f"{pid:03d}"
        write_exr(gt / "diffuse_albedo.exr", scan.diffuse_albedo)
        write_png(gt / "skin_mask.png", scan.skin_mask, srgb=False)
        atomic_write(gt / "lighting.json", json.dumps(lighting, indent=1) + "\n")
        meta_rows.append({"participant_id": str(pid), "wears_glasses": "0", "gender": "synthetic"})
    atomic_write(root / "metadata_sequences.csv", _csv(meta_rows))
    return pids
