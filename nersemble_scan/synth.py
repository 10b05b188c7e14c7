"""Synthetic NeRSemble capture in the official v2 or v1 layout, with ground truth (docs/nersemble_scan.md).

``write_fixture(ROOT, SynthConfig(...))`` writes participants 001..N (head k = ``synth_head(seed + k)``):

- v2 (``layout="v2"``): ``<pid>/calibration/camera_params.json`` (``world_2_cam`` per serial, one shared full-frame
  ``intrinsics`` for 2200 x 3208), ``<pid>/calibration/color_calibration.json`` (per camera a Cheung 2004 CCM with
  ``ccm_terms`` terms, fitted with colour-science to undo that camera's colour response), one sequence per lighting
  ``<pid>/sequences/<SEQ>/images/cam_<serial>.mp4`` (H.264, yuv420p, written with PyAV) and
  ``<pid>/sequences/BACKGROUND/image_<serial>.jpg``; ``metadata_sequences.csv`` (``ID``, ``wears_glasses``, one
  column per official sequence, ``x`` where written) and ``metadata_participants.csv`` (``ID``, ``gender``, ``age``).
- v1 (``layout="v1"``): ``<pid>/camera_params.json``, ``<pid>/sequences/<SEQ>/frame_00000/images-2x/cam_<serial>.png``
  and ``<pid>/annotations/<SEQ>/color_correction/<serial>.npy`` (4x4 affine applied to sRGB values).
- both: ``ROOT/geometry/<pid>.obj`` (world frame) + ``<pid>.landmarks.json``; ``ROOT/ground_truth/<pid>/``
  ``diffuse_albedo.exr``, ``specular_albedo.exr``, ``normal.exr``, ``scan/`` (the head as rendered), ``skin_mask.png``, ``lighting.json`` (per sequence: the lighting, ``env_to_world``
  (world frame), exposure, the key-light direction in the world; ``head_to_world`` (4x4)).

Lightings (``lightings``): ``"uniform"`` (constant white environment, radiance 0.8) or the name of a bundled HDRI
(``sunrise``, ``courtyard``, ...); sequence i gets lighting i, in the order of :data:`LIGHTING_SEQUENCES`. An HDRI
is turned about +Y so that its key light comes from 35–65° to one side of the face (side chosen per subject) and
exposed for a frontal irradiance of 0.8·π.

The rig is like the real one: two rows of 8 portrait cameras ``distance_m`` (1 m) from the head, the upper row
near eye level (pitch +3°, yaw −75°…75°), the lower row about 30° below looking up (pitch −30°, yaw −65°…65°),
one shared K (vertical field 0.36 m at 1 m), images H x W with the NeRSemble aspect 2200:3208 (even sizes).
The head and rig sit in a world frame whose origin is away from the head and rotated (a per-subject rigid
``head_to_world``: translation 0.3–0.6 m, rotation 20–40° about a random axis). Camera colour response: per camera
a 3x3 matrix near identity (gains ±8 %, cross-talk ±3 %) applied to the linear render before encoding; the
calibration undoes it. ``missing_views`` leaves cameras out of a subject (a partial download).

Material (``material``): ``"skin"`` (default) renders with the toolkit's shared material (renderers/material.py, the
renderers' own Mitsuba BSDF): the head's diffuse albedo, its spatially varying specular map (T-zone higher, cheeks
lower, lips/brows/nostrils low) × ``specular_f0`` as k_s of one GGX lobe of roughness ``specular_roughness``, and its
tangent-space normal map (pores, fine bumps, lip lines, wrinkles); ``subsurface_blur_px`` > 0 lets the diffuse half see the
normal map blurred (:func:`blurred_normal_map`, the "separate diffuse normals" stand-in for subsurface scattering).
F0 defaults to 0.08, not skin's 0.028 at normal incidence: the shared material has no Fresnel growth toward
grazing and measured faces (oily T-zone) show highlights of that strength (the issue's outside capture: k_s 0.08,
α 0.35). ``"lambertian"`` is the fixture before issue 20 (one-sided diffuse, no highlights). Ground truth keeps every
map: ``ground_truth/<pid>/scan/`` is the head as rendered (a scan folder, head frame, EXR maps; the subsurface blur
is not representable there), plus ``specular_albedo.exr`` and ``normal.exr`` next to ``diffuse_albedo.exr``, and
``lighting.json["material"]`` (type, roughness, F0, blur).

Renders: Mitsuba ``path`` integrator (max depth 3: direct light and two bounces), box filter, exactly ``spp`` samples
per pixel (:func:`sampler_spp`: the renderers' ``sampler_dict``, Mitsuba's low-discrepancy ``ldsampler`` at 4, 16,
64, 256, ..., ``multijitter`` or ``independent`` at other counts; until issue 21 every count was rounded up to a
power of 4, so ``spp=1`` rendered 4 and ``spp=32`` 64). Its noise stands in for a camera's: at the default 64 spp
the per-pixel relative noise under ``sunrise`` is ≈ 1 % on lit skin and ≈ 5 % in the sky-lit shadow (the
independent sampler at 32 spp, used before: 7 % and 17 %, far noisier than a real capture).
"""

from __future__ import annotations

import csv
import io
import json
import logging
import math
from dataclasses import dataclass, replace
from pathlib import Path

import numpy as np

from hdri.frequency import key_light
from hdri.library import builtin_hdri_dir, load_map
from hdri.sampler import frontal_exposure
from hdri.sphere import rotation_y
from manifests import atomic_path, atomic_write
from manifests.imageio import srgb_encode, write_exr, write_png
from nersemble_scan.reader import FULL_HEIGHT_PX, FULL_WIDTH_PX, SERIALS
from renderers.camera import orbit_camera
from renderers.exchange.obj import write_obj
from renderers.mitsuba_backend import rendered_spp, sampler_dict
from renderers.mitsuba_variant import mitsuba
from renderers.scan import Scan, obj_arrays, write_scan
from renderers.synth_scan import synth_head

log = logging.getLogger(__name__)

# official sequence names (nersemble-data constants), the order the fixture's lightings fill them
LIGHTING_SEQUENCES = ("EXP-1-head", "EXP-2-eyes", "EXP-3-cheeks+nose", "EXP-4-lips", "EXP-5-mouth", "FREE")
OFFICIAL_SEQUENCES = ("BACKGROUND", "GLASSES", "EXP-1-head", "EXP-2-eyes", "EXP-3-cheeks+nose", "EXP-4-lips",
                      "EXP-5-mouth", "EXP-6-tongue-1", "EXP-7-tongue-2", "EXP-8-jaw-1", "EXP-9-jaw-2", "HAIR", "FREE",
                      "EMO-1-shout+laugh", "EMO-2-surprise+fear", "EMO-3-angry+sad", "EMO-4-disgust+happy")
UPPER_PITCH_DEG, LOWER_PITCH_DEG = 3.0, -30.0
UPPER_YAWS_DEG = tuple(float(y) for y in np.linspace(-75.0, 75.0, 8))
LOWER_YAWS_DEG = tuple(float(y) for y in np.linspace(-65.0, 65.0, 8))
VERTICAL_FIELD_M = 0.36
UNIFORM_RADIANCE = 0.8  # white Lambertian under it: radiance 0.8 (the toolkit's exposure target)
KEY_AZIMUTH_DEG = (35.0, 65.0)
SALT = 0x4E52


@dataclass(frozen=True)
class SynthConfig:
    subjects: int = 2
    seed: int = 0
    layout: str = "v2"  # "v2" (mp4 + calibration/) or "v1" (PNG frames, camera_params.json at the root)
    image_height_px: int = 192
    texture_size_px: int = 256
    mesh_resolution: int = 96
    lightings: tuple[str, ...] = ("uniform", "sunrise")
    spp: int = 64  # rendered exactly (sampler_spp); 4, 16, 64, 256 take the low-discrepancy sampler
    distance_m: float = 1.0
    ccm_terms: int = 7
    video_crf: int = 8
    missing_views: tuple[int, ...] = ()  # per subject (index 0 = participant 001): cameras left out
    material: str = "skin"  # "skin" (the head's specular map, GGX lobe, normal map) or "lambertian" (diffuse only)
    specular_roughness: float = 0.35  # GGX roughness r of the skin lobe (alpha = r**2)
    specular_f0: float = 0.08  # k_s = specular map x F0 (renderers/material.py); 0.08: see the module docstring
    subsurface_blur_px: float = 0.0  # skin: the diffuse term sees the normal map blurred by this sigma (texels)


MATERIALS = ("skin", "lambertian")


def sampler_spp(spp: int) -> int:
    """Samples per pixel the fixture's renders take for a request of ``spp``: exactly ``spp``, by the renderers'
    ``sampler_dict`` (low-discrepancy where Mitsuba keeps the count, read back by ``kept_sample_count``; the
    sensors' sampler). Until issue 21 it was the next power of 4 (``ldsampler`` alone: 1 rendered 4, 32 rendered
    64)."""
    return int(sampler_dict(spp)["sample_count"])


def image_size(height_px: int) -> tuple[int, int]:
    """(W, H) with the NeRSemble aspect 2200:3208, both even (H.264 4:2:0 needs even sizes)."""
    h = max(2, 2 * round(height_px / 2))
    return max(2, 2 * round(h * FULL_WIDTH_PX / FULL_HEIGHT_PX / 2)), h


def rig(height_px: int, distance_m: float = 1.0, centre_m=(0.0, 0.0, 0.0)) -> list[tuple[str, np.ndarray, np.ndarray]]:
    """The 16 cameras in the head frame: (serial, K for the W x H render, world_to_camera 4x4); upper row first."""
    w, h = image_size(height_px)
    f = h * distance_m / VERTICAL_FIELD_M
    k = np.array([[f, 0.0, w / 2.0], [0.0, f, h / 2.0], [0.0, 0.0, 1.0]])
    views = [(UPPER_PITCH_DEG, y) for y in UPPER_YAWS_DEG] + [(LOWER_PITCH_DEG, y) for y in LOWER_YAWS_DEG]
    return [(s, k, orbit_camera(centre_m, distance_m, p, y)) for s, (p, y) in zip(SERIALS, views, strict=True)]


def full_frame_K(k: np.ndarray, width: int, height: int) -> np.ndarray:
    """The K of a W x H render expressed for the full 2200 x 3208 frame (what camera_params.json stores)."""
    return np.diag([FULL_WIDTH_PX / width, FULL_HEIGHT_PX / height, 1.0]) @ k


def random_rotation(rng: np.random.Generator, min_deg: float, max_deg: float) -> np.ndarray:
    axis = rng.normal(size=3)
    axis /= np.linalg.norm(axis)
    a = math.radians(float(rng.uniform(min_deg, max_deg)))
    kx = np.array([[0, -axis[2], axis[1]], [axis[2], 0, -axis[0]], [-axis[1], axis[0], 0]])
    return np.eye(3) + math.sin(a) * kx + (1 - math.cos(a)) * kx @ kx


def head_to_world(rng: np.random.Generator) -> np.ndarray:
    """A rigid 4x4: the world origin 0.3–0.6 m from the head, axes turned 20–40° (the head is not at the origin)."""
    out = np.eye(4)
    out[:3, :3] = random_rotation(rng, 20.0, 40.0)
    t = rng.normal(size=3)
    out[:3, 3] = t / np.linalg.norm(t) * rng.uniform(0.3, 0.6)
    return out


def camera_response(rng: np.random.Generator) -> np.ndarray:
    """A camera's 3x3 linear colour response near identity (gains ±8 %, cross-talk ±3 %)."""
    m = np.diag(rng.uniform(0.92, 1.08, 3))
    m += (1 - np.eye(3)) * rng.uniform(-0.03, 0.03, (3, 3))
    return m


def fit_ccm(response: np.ndarray, terms: int, rng: np.random.Generator) -> np.ndarray:
    """The Cheung 2004 CCM (3, terms) that maps this camera's linear RGB back to the truth, fitted by colour-science
    on 96 random chart colours (exact up to rounding: the response is linear and every expansion holds R, G, B)."""
    from colour.characterisation import matrix_colour_correction_Cheung2004

    chart = rng.uniform(0.02, 0.9, (96, 3))
    return np.asarray(matrix_colour_correction_Cheung2004(chart @ response.T, chart, terms), np.float64)


def v1_affine(rng: np.random.Generator) -> np.ndarray:
    """A v1 colour correction: 4x4 with ``img @ A[:3, :3] + A[:3, 3]`` on sRGB values near identity."""
    a = np.eye(4)
    a[:3, :3] = np.diag(rng.uniform(0.94, 1.06, 3)) + (1 - np.eye(3)) * rng.uniform(-0.02, 0.02, (3, 3))
    a[:3, 3] = rng.uniform(-0.01, 0.01, 3)
    return a


def _sensor(mi, k: np.ndarray, w2c: np.ndarray, w: int, h: int, sampler: dict) -> dict:
    """The Mitsuba sensor of an OpenCV camera (``k``, ``w2c``) with ``sampler`` (a ``sampler_dict``: made once per
    :func:`render_rig`, whose independent-sampler warning would repeat per camera)."""
    c2w = np.linalg.inv(w2c) @ np.diag([-1.0, -1.0, 1.0, 1.0])  # OpenCV -> Mitsuba camera axes
    return {
        "type": "perspective", "fov": math.degrees(2.0 * math.atan(0.5 * w / k[0, 0])), "fov_axis": "x",
        "principal_point_offset_x": (0.5 * w - k[0, 2]) / w, "principal_point_offset_y": (0.5 * h - k[1, 2]) / h,
        "near_clip": 1e-3, "far_clip": 1e3, "to_world": mi.ScalarTransform4f(c2w.tolist()),
        "film": {"type": "hdrfilm", "width": w, "height": h, "rfilter": {"type": "box"}, "pixel_format": "rgb"},
        "sampler": dict(sampler),
    }


def lambertian_bsdf(mi, scan: Scan) -> dict:
    """The Lambertian fixture's BSDF: one-sided diffuse with the head's albedo (no specular, no normal map)."""
    tex = {"type": "bitmap", "data": mi.TensorXf(np.ascontiguousarray(scan.diffuse_albedo, np.float32)), "raw": True,
           "filter_type": "bilinear", "wrap_mode": "clamp"}
    return {"type": "diffuse", "reflectance": tex}


def blurred_normal_map(normal_map: np.ndarray, sigma_px: float) -> np.ndarray:
    """The tangent-space map low-passed (Gaussian, ``sigma_px`` texels, u wraps) and renormalised: what the diffuse
    term of subsurface-scattering skin sees (light diffuses under the surface, so pores and fine wrinkles shade
    the diffuse term less than the specular one; the "separate diffuse normals" approximation)."""
    from scipy.ndimage import gaussian_filter

    n = gaussian_filter(np.asarray(normal_map, np.float64), (sigma_px, sigma_px, 0.0), mode=("nearest", "wrap",
                                                                                              "nearest"))
    return (n / np.maximum(np.linalg.norm(n, axis=-1, keepdims=True), 1e-8)).astype(np.float32)


def skin_bsdf(mi, scan: Scan, subsurface_blur_px: float = 0.0) -> dict:
    """The renderers' shared material (renderers/material.py: diffuse + GGX lobe with the scan's specular map,
    roughness and normal map), so the fixture is rendered with exactly what a scan relit by the toolkit shows.
    With ``subsurface_blur_px`` > 0 the diffuse half of the same blend sees :func:`blurred_normal_map` instead."""
    from renderers.material import material_textures
    from renderers.mitsuba_backend import scan_textures, shared_bsdf

    tex = material_textures(scan)
    if subsurface_blur_px <= 0 or tex.normal_encoded is None:
        return shared_bsdf(mi, tex)
    t = scan_textures(mi, tex)
    blurred = blurred_normal_map(2.0 * tex.normal_encoded - 1.0, subsurface_blur_px)
    diffuse_n = mi.load_dict({"type": "bitmap", "data": mi.TensorXf(np.ascontiguousarray(0.5 * blurred + 0.5)),
                              "raw": True, "filter_type": "bilinear", "wrap_mode": "clamp"})
    return {"type": "twosided", "bsdf": {
        "type": "blendbsdf", "weight": 0.5,
        "diffuse": {"type": "normalmap", "normalmap": diffuse_n,
                    "bsdf": {"type": "diffuse", "reflectance": t["diffuse2"]}},
        "specular": {"type": "normalmap", "normalmap": t["normal"],
                     "bsdf": {"type": "roughconductor", "material": "none", "distribution": "ggx",
                              "alpha": tex.alpha, "specular_reflectance": t["specular2"]}}}}


def _mesh(mi, scan: Scan, bsdf: dict):
    import drjit as dr

    props = mi.Properties()
    props["bsdf"] = mi.load_dict(bsdf)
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
               seed: int, material: str = "lambertian", subsurface_blur_px: float = 0.0) -> list[np.ndarray]:
    """Linear renders (H, W, 3) float32 of the scan (``material`` "lambertian": diffuse only; "skin": the shared
    material, :func:`skin_bsdf`); ``env`` None = uniform environment."""
    mi = mitsuba()
    bsdf = skin_bsdf(mi, scan, subsurface_blur_px) if material == "skin" else lambertian_bsdf(mi, scan)
    d: dict = {"type": "scene", "integrator": {"type": "path", "max_depth": 3}, "head": _mesh(mi, scan, bsdf)}
    if env is None:
        d["env"] = {"type": "constant", "radiance": {"type": "rgb", "value": [radiance_scale] * 3}}
    else:
        e2w = np.eye(4)
        e2w[:3, :3] = env_to_world
        d["env"] = {"type": "envmap", "bitmap": mi.Bitmap(np.ascontiguousarray(env * radiance_scale, np.float32)),
                    "to_world": mi.ScalarTransform4f(e2w.tolist())}
    sampler = sampler_dict(spp)  # once: its warning (an independent count) once per rig, not per camera
    for i, (_, k, w2c) in enumerate(cameras):
        d[f"cam{i:02d}"] = _sensor(mi, k, w2c, width, height, sampler)
    scene = mi.load_dict(d)
    spp = rendered_spp(scene, int(sampler["sample_count"]))  # what its sampler takes: the spp asked, or an error
    out = []
    for i in range(len(cameras)):
        img = mi.render(scene, sensor=i, spp=spp, seed=int(seed) * 97 + i)
        out.append(np.array(img, dtype=np.float32)[..., :3])
    return out


def write_mp4(path: Path, frames: list[np.ndarray], crf: int = 8) -> None:
    """uint8 RGB frames (H, W, 3) → H.264 yuv420p mp4 (PyAV), written to a temporary name and renamed."""
    import av

    with atomic_path(path) as tmp:
        with av.open(str(tmp), "w", format="mp4") as out:
            st = out.add_stream("libx264", rate=24)
            st.width, st.height, st.pix_fmt = frames[0].shape[1], frames[0].shape[0], "yuv420p"
            st.options = {"crf": str(int(crf)), "preset": "medium"}
            for f in frames:
                for pkt in st.encode(av.VideoFrame.from_ndarray(np.ascontiguousarray(f), format="rgb24")):
                    out.mux(pkt)
            for pkt in st.encode():
                out.mux(pkt)


def write_jpg(path: Path, rgb8: np.ndarray) -> None:
    import cv2

    ok, buf = cv2.imencode(".jpg", np.ascontiguousarray(rgb8[..., ::-1]), [cv2.IMWRITE_JPEG_QUALITY, 92])
    if not ok:
        raise OSError(f"{path}: JPEG encoding failed")
    atomic_write(path, buf.tobytes())


def _csv(rows: list[dict[str, str]]) -> str:
    buf = io.StringIO()
    writer = csv.DictWriter(buf, fieldnames=list(rows[0]), lineterminator="\n")
    writer.writeheader()
    writer.writerows(rows)
    return buf.getvalue()


def _env_rotation(env: np.ndarray, rng: np.random.Generator) -> np.ndarray:
    """env_to_head about +Y that puts the map's key light 35–65° to a random side of the face (+Z)."""
    key = key_light(env)[0]
    az_key = math.atan2(key[0], key[2])  # azimuth of the key light in the map frame (0 = +Z, +90° = +X)
    side = 1.0 if rng.uniform() < 0.5 else -1.0
    target = side * math.radians(float(rng.uniform(*KEY_AZIMUTH_DEG)))
    return rotation_y(target - az_key)


def _to8(linear: np.ndarray) -> np.ndarray:
    return np.round(np.clip(srgb_encode(np.clip(linear, 0.0, 1.0)), 0.0, 1.0) * 255.0).astype(np.uint8)


def truth_scan(head: Scan, cfg: SynthConfig) -> Scan:
    """The head as the fixture renders it: ``skin`` keeps its specular and normal maps with the config's roughness
    and F0; ``lambertian`` has a zero specular map and a flat normal map (what a diffuse-only render shows)."""
    if cfg.material == "skin":
        return replace(head, material=replace(head.material, specular_roughness=float(cfg.specular_roughness),
                                              specular_f0=float(cfg.specular_f0)))
    flat = np.zeros_like(head.normal_map)
    flat[..., 2] = 1.0
    return replace(head, specular_albedo=np.zeros_like(head.specular_albedo), normal_map=flat)


def write_fixture(out: str | Path, config: SynthConfig | None = None) -> list[int]:
    """Write the synthetic capture (module docstring); returns the participant ids."""
    from manifests.progress import tqdm

    cfg = config or SynthConfig()
    if cfg.layout not in ("v1", "v2"):
        raise ValueError(f"layout must be v1 or v2, got {cfg.layout!r}")
    if len(cfg.lightings) > len(LIGHTING_SEQUENCES) or not cfg.lightings:
        raise ValueError(f"give 1..{len(LIGHTING_SEQUENCES)} lightings")
    if cfg.material not in MATERIALS:
        raise ValueError(f"material must be one of {MATERIALS}, got {cfg.material!r}")
    root = Path(out)
    w, h = image_size(cfg.image_height_px)
    envs = {n: load_map(builtin_hdri_dir() / f"{n}.exr") for n in cfg.lightings if n != "uniform"}
    seqs = dict(zip(LIGHTING_SEQUENCES, cfg.lightings, strict=False))
    pids = list(range(1, cfg.subjects + 1))
    meta_rows, people = [], []
    for pid in tqdm(pids, desc="synth subjects", unit="subject", disable=len(pids) < 2):
        rng = np.random.default_rng(np.random.SeedSequence([cfg.seed, pid, SALT]))
        scan = truth_scan(synth_head(cfg.seed + pid - 1, cfg.texture_size_px, cfg.mesh_resolution), cfg)
        centre = 0.5 * (scan.vertices_m.min(0) + scan.vertices_m.max(0))
        cams = rig(h, cfg.distance_m, centre)  # head frame
        h2w = head_to_world(rng)
        w2h = np.linalg.inv(h2w)
        n_missing = cfg.missing_views[pid - 1] if pid - 1 < len(cfg.missing_views) else 0
        written = [s for s, _, _ in cams][: len(cams) - n_missing]
        pdir = root / f"{pid:03d}"
        params = {"world_2_cam": {s: (m @ w2h).tolist() for s, _, m in cams},
                  "intrinsics": full_frame_K(cams[0][1], w, h).tolist()}
        responses = {s: camera_response(rng) for s, _, _ in cams}  # both layouts draw the same numbers
        affines = {s: v1_affine(rng) for s, _, _ in cams}
        chart_rng = np.random.default_rng(np.random.SeedSequence([cfg.seed, pid, SALT, 1]))
        if cfg.layout == "v2":
            atomic_write(pdir / "calibration" / "camera_params.json", json.dumps(params, indent=1) + "\n")
            ccms = {s: fit_ccm(responses[s], cfg.ccm_terms, chart_rng).tolist() for s, _, _ in cams}
            atomic_write(pdir / "calibration" / "color_calibration.json", json.dumps(ccms) + "\n")
            for s in written:
                write_jpg(pdir / "sequences" / "BACKGROUND" / f"image_{s}.jpg", np.full((h, w, 3), 40, np.uint8))
        else:
            atomic_write(pdir / "camera_params.json", json.dumps(params, indent=1) + "\n")
        lighting: dict = {"head_to_world": h2w.tolist(), "layout": cfg.layout, "sequences": {},
                          "material": {"type": cfg.material, "specular_roughness": scan.material.specular_roughness,
                                       "specular_f0": scan.material.specular_f0,
                                       "subsurface_blur_px": cfg.subsurface_blur_px if cfg.material == "skin" else 0.0}}
        for k, (seq, kind) in enumerate(seqs.items()):
            if kind == "uniform":
                images = render_rig(scan, cams, w, h, None, None, UNIFORM_RADIANCE, cfg.spp, pid * 10 + k,
                                    cfg.material, cfg.subsurface_blur_px)
                lighting["sequences"][seq] = {"type": "uniform", "radiance": UNIFORM_RADIANCE}
            else:
                e2h = _env_rotation(envs[kind], rng)
                exposure = frontal_exposure(envs[kind], e2h)
                images = render_rig(scan, cams, w, h, envs[kind], e2h, exposure, cfg.spp, pid * 10 + k,
                                    cfg.material, cfg.subsurface_blur_px)
                lighting["sequences"][seq] = {
                    "type": "hdri", "hdri": kind, "exposure": exposure, "env_to_world": (h2w[:3, :3] @ e2h).tolist(),
                    "key_light_world": (h2w[:3, :3] @ e2h @ key_light(envs[kind])[0]).tolist()}
            sdir = pdir / "sequences" / seq
            for (serial, _, _), img in zip(cams, images, strict=True):
                if serial not in written:
                    continue
                if cfg.layout == "v2":
                    write_mp4(sdir / "images" / f"cam_{serial}.mp4", [_to8(img @ responses[serial].T)], cfg.video_crf)
                else:
                    a = affines[serial]
                    raw = (srgb_encode(np.clip(img, 0.0, 1.0)) - a[:3, 3]) @ np.linalg.inv(a[:3, :3])
                    write_png(sdir / "frame_00000" / "images-2x" / f"cam_{serial}.png", np.clip(raw, 0.0, 1.0),
                              srgb=False)
                    buf = io.BytesIO()
                    np.save(buf, a, allow_pickle=False)
                    atomic_write(pdir / "annotations" / seq / "color_correction" / f"{serial}.npy", buf.getvalue())
        positions, texcoords, face_v, face_vt, lm = obj_arrays(scan)
        write_obj(root / "geometry" / f"{pid:03d}.obj", positions @ h2w[:3, :3].T + h2w[:3, 3], texcoords, face_v,
                  face_vt, header=f"synthetic NeRSemble head {pid:03d} (world frame)")
        atomic_write(root / "geometry" / f"{pid:03d}.landmarks.json", json.dumps([int(i) for i in lm]) + "\n")
        gt = root / "ground_truth" / f"{pid:03d}"
        write_exr(gt / "diffuse_albedo.exr", scan.diffuse_albedo)
        write_exr(gt / "specular_albedo.exr", scan.specular_albedo)
        write_exr(gt / "normal.exr", scan.normal_map)
        write_scan(scan, gt / "scan", texture_format="exr")
        write_png(gt / "skin_mask.png", scan.skin_mask, srgb=False)
        atomic_write(gt / "lighting.json", json.dumps(lighting, indent=1) + "\n")
        row = {"ID": str(pid), "wears_glasses": ""}
        row.update({s: ("x" if s in seqs or (s == "BACKGROUND" and cfg.layout == "v2") else "")
                    for s in OFFICIAL_SEQUENCES})
        meta_rows.append(row)
        people.append({"ID": str(pid), "gender": "synthetic", "age": str(20 + 5 * (pid % 8))})
    atomic_write(root / "metadata_sequences.csv", _csv(meta_rows))
    atomic_write(root / "metadata_participants.csv", _csv(people))
    return pids
