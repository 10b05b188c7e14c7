"""Scores of a built scan against the synthetic fixture's ground truth (``nersemble-scan synth``), for tests and
``bench/bench_nersemble.py``.

Albedo: sRGB PSNR after ``datagen.metrics``' 6-parameter colour fit over the covered texels that are skin in the
ground truth and in the release's mask (``psnr_skin_db``) and over all covered texels (``psnr_covered_db``); the
spread (std / mean) of the estimated / true albedo luminance ratio on those skin texels (``ratio_spread``); the
fraction of covered texels at or above 1 in some channel (``clipped_frac``). Light (``env`` fits): the angle between
the fitted key light and the true sun (``hdri.frequency.sun_direction`` of the map, ``sun_error_deg``, scan frame)
and the sun share of the frontal irradiance (``envfit.sun_share``, cone of 20° about the true sun), for maps with a
sun (frequency class ``high``: ``sunrise``, ``studio``) of the fitted light and of the true environment
resampled to the same grid (``sun_share_est`` / ``sun_share_true``). Other maps (:func:`map_errors`, fixtures that
keep ``ground_truth/<pid>/scan``): k_s = map × F0 median relative error (``specular_rel_err``; ``..._scaled`` after
the diffuse albedo's luminance scale, which the light fit leaves open and k_s shares), the normal map's
median angular error (``normal_err_deg``), the roughness (``roughness_est`` / ``roughness_true``), all on those skin
texels (the release's skin mask: the inner face); k_s also on the truth's covered skin outside that mask
(:func:`outer_specular_errors`: ``specular_rel_err_outer``, ``specular_ratio_outer``), which the relighting score's
face region holds too.

Relighting (:func:`relight_score`, issue 20): the release scan and the ground-truth head (moved into the scan
frame) rendered with the toolkit's Mitsuba backend and shared material under held-out maps (``courtyard``,
``sunset``, ``studio``; key light turned 45° to the side, exposed for a frontal irradiance of 0.8π) from held-out
views (35° above, 70° to the side, 40° below; 1 m, the rig's field), same sampler seed for both (correlated
noise), compared on the face (the truth's skin mask where both cover the pixel fully) by sRGB PSNR after the
6-parameter colour fit. :func:`with_maps` swaps true maps into the release to measure what each map buys.
"""

from __future__ import annotations

import json
import math
from dataclasses import dataclass, replace
from pathlib import Path

import numpy as np

from datagen.metrics import evaluate
from hdri.frequency import frequency_class, frequency_score, key_light, sun_direction
from hdri.library import builtin_hdri_dir, load_map
from hdri.sampler import frontal_exposure
from hdri.sphere import luminance, resample_equirect, rotation_y
from manifests.imageio import read_exr, read_png, srgb_encode
from nersemble_scan.envfit import sun_share
from nersemble_scan.maps import resample_signed as resample
from renderers.camera import orbit_camera
from renderers.scan import Scan, load_scan
from renderers.scene import CameraSpec, EnvironmentSpec, RenderSpec, Scene


def score_scan(scan_dir: str | Path, fixture_root: str | Path, pid: int, normal_band_px: tuple[float, ...] = (),
               ) -> dict[str, float]:
    """Scores of one built scan folder against ground truth (module docstring); ``normal_band_px``: see
    :func:`map_errors`."""
    d, gt_dir = Path(scan_dir), Path(fixture_root) / "ground_truth" / f"{int(pid):03d}"
    scan = load_scan(d)
    record = json.loads((d / "nersemble_scan.json").read_text())
    est = scan.diffuse_albedo
    size = est.shape[0]  # truth at the release's texture size (the fixture's may differ)
    gt = resample(read_exr(gt_dir / "diffuse_albedo.exr"), size)
    skin = resample(read_png(gt_dir / "skin_mask.png"), size) > 0.5
    cov = read_png(d / "coverage.png") > 0
    mask = skin & cov & (scan.skin_mask > 0.5)
    out = {
        "psnr_skin_db": evaluate(srgb_encode(np.clip(est, 0, 1)), srgb_encode(gt), mask, with_lpips=False).psnr_db,
        "psnr_covered_db": evaluate(srgb_encode(np.clip(est, 0, 1)), srgb_encode(gt), cov, with_lpips=False).psnr_db,
        "skin_texels": int(mask.sum()),
        "clipped_frac": float(np.any(est[cov] >= 1.0, axis=1).mean()),
    }
    ratio = luminance(est[mask]) / np.maximum(luminance(gt[mask]), 1e-4)
    out["ratio_spread"] = float(ratio.std() / ratio.mean())
    if (gt_dir / "scan").is_dir():  # fixtures since issue 20: every map
        k_scale = float(np.median(luminance(gt[mask]) / np.maximum(luminance(est[mask]), 1e-4)))
        truth = load_scan(gt_dir / "scan")
        out.update(map_errors(scan, truth, mask, k_scale, normal_band_px))
        out.update(outer_specular_errors(scan, truth, skin & cov & (scan.skin_mask <= 0.5), k_scale))
    lighting = json.loads((gt_dir / "lighting.json").read_text())["sequences"][record["sequence"]]
    light_path = d / "light_env.exr"
    env = (load_map(builtin_hdri_dir() / f"{lighting['hdri']}.exr") * lighting["exposure"]
           if lighting["type"] == "hdri" else None)
    if env is not None and light_path.is_file() and frequency_class(frequency_score(env)) == "high":
        rot = np.asarray(record["geometry"]["world_to_scan"])[:3, :3]
        true_key = rot @ np.asarray(lighting["env_to_world"]) @ sun_direction(env)
        est_key = np.asarray(record["light"]["key_light_scan"])
        out["sun_error_deg"] = math.degrees(math.acos(float(np.clip(est_key @ true_key, -1.0, 1.0))))
        light = read_exr(light_path)
        truth = resample_equirect(env, light.shape[0], light.shape[1], rot @ np.asarray(lighting["env_to_world"]))
        out["sun_share_est"] = sun_share(light, true_key)
        out["sun_share_true"] = sun_share(truth, true_key)
    return out


# --------------------------------------------------------------------------- relighting under held-out light and views

HELD_OUT_LIGHTS = ("courtyard", "sunset", "studio")  # bundled HDRIs; the fixture's sequences use uniform and sunrise
HELD_OUT_VIEWS_DEG = ((35.0, 0.0), (0.0, 70.0), (-40.0, 0.0))  # (pitch, yaw): above, to the side, below; none of the 16
HELD_OUT_KEY_AZIMUTH_DEG = 45.0  # each map's key light is turned 45° to the subject's left of the face
RELIGHT_DISTANCE_M = 1.0


@dataclass(frozen=True)
class RelightConfig:
    """Held-out renders: images ``height_px`` high (NeRSemble aspect), the rig's field, ``spp`` samples (Mitsuba,
    the shared material, ``max_bounces`` scattering events), the lights and views above."""

    height_px: int = 192
    spp: int = 64
    max_bounces: int = 2
    lights: tuple[str, ...] = HELD_OUT_LIGHTS
    views_deg: tuple[tuple[float, float], ...] = HELD_OUT_VIEWS_DEG
    seed: int = 7


def truth_in_scan_frame(scan_dir: str | Path, fixture_root: str | Path, pid: int) -> Scan:
    """The fixture's ground-truth head (``ground_truth/<pid>/scan``, head frame, every map as rendered) moved into
    the release scan's frame (``world_to_scan`` of the release record after the fixture's ``head_to_world``)."""
    d, gt_dir = Path(scan_dir), Path(fixture_root) / "ground_truth" / f"{int(pid):03d}"
    record = json.loads((d / "nersemble_scan.json").read_text())
    lighting = json.loads((gt_dir / "lighting.json").read_text())
    m = np.asarray(record["geometry"]["world_to_scan"]) @ np.asarray(lighting["head_to_world"])
    truth = load_scan(gt_dir / "scan")
    rot, t = m[:3, :3], m[:3, 3]
    lm = None if truth.landmarks68_m is None else truth.landmarks68_m @ rot.T + t
    return replace(truth, vertices_m=truth.vertices_m @ rot.T + t, vertex_normals=truth.vertex_normals @ rot.T,
                   landmarks68_m=lm)


def with_maps(scan: Scan, donor: Scan, which: tuple[str, ...]) -> Scan:
    """``scan`` with the maps named in ``which`` (``diffuse``, ``specular``, ``normal``) taken from ``donor`` (same UV
    layout; resampled to ``scan``'s size); ``specular`` brings the donor's roughness and F0 with it."""
    size = scan.diffuse_albedo.shape[0]
    out = scan
    if "diffuse" in which:
        out = replace(out, diffuse_albedo=resample(donor.diffuse_albedo, size))
    if "specular" in which:
        out = replace(out, specular_albedo=resample(donor.specular_albedo, size), material=replace(
            out.material, specular_roughness=donor.material.specular_roughness,
            specular_f0=donor.material.specular_f0))
    if "normal" in which:
        n = resample(donor.normal_map, size)
        out = replace(out, normal_map=(n / np.maximum(np.linalg.norm(n, axis=-1, keepdims=True), 1e-8)))
    return out


def held_out_scene(scan_dir: Path, light: str, view_deg: tuple[float, float], centre_m: np.ndarray,
                   cfg: RelightConfig) -> tuple[Scene, np.ndarray]:
    """A renderer scene (scan frame) for one held-out light and view, and the exposed map to render it with."""
    from nersemble_scan.synth import VERTICAL_FIELD_M, image_size

    env_path = builtin_hdri_dir() / f"{light}.exr"
    env = load_map(env_path)
    key = key_light(env)[0]
    e2w = rotation_y(math.radians(HELD_OUT_KEY_AZIMUTH_DEG) - math.atan2(key[0], key[2]))
    exposure = frontal_exposure(env, e2w)
    w, h = image_size(cfg.height_px)
    f = h * RELIGHT_DISTANCE_M / VERTICAL_FIELD_M
    k = ((f, 0.0, w / 2.0), (0.0, f, h / 2.0), (0.0, 0.0, 1.0))
    w2c = orbit_camera(centre_m, RELIGHT_DISTANCE_M, *view_deg)
    scene = Scene(scan=scan_dir, camera=CameraSpec(width=w, height=h, K=k, world_to_camera=w2c.tolist()),
                  environment=EnvironmentSpec(hdri=env_path, env_to_world=e2w.tolist(), exposure=exposure),
                  render=RenderSpec(spp=cfg.spp, seed=cfg.seed, max_bounces=cfg.max_bounces))
    return scene, (env * exposure).astype(np.float32)


def relight_images(scan: Scan, truth: Scan, scan_dir: Path, cfg: RelightConfig) -> list[dict]:
    """Per (light, view): the estimate's and the truth's renders (linear), the face region (the truth's skin mask
    where both are fully covered)."""
    from renderers.mitsuba_backend import render_beauty, render_first_hit

    centre = 0.5 * (truth.vertices_m.min(0) + truth.vertices_m.max(0))
    out = []
    for light in cfg.lights:
        for view in cfg.views_deg:
            scene, env = held_out_scene(scan_dir, light, view, centre, cfg)
            est, ref = render_beauty(scene, scan, env), render_beauty(scene, truth, env)
            aux_t, aux_e = render_first_hit(scene, truth, None), render_first_hit(scene, scan, None)
            face = (aux_t["R"] > 0.5) & (aux_t["A"] > 0.999) & (aux_e["A"] > 0.999)
            out.append({"light": light, "view": view, "estimate": est, "truth": ref, "face": face})
    return out


def image_psnr_db(estimate: np.ndarray, truth: np.ndarray, face: np.ndarray) -> float:
    """sRGB PSNR on the face region after the 6-parameter colour fit (``datagen.metrics.evaluate``)."""
    enc = [srgb_encode(np.clip(x, 0.0, 1.0)) for x in (estimate, truth)]
    return evaluate(enc[0], enc[1], face, with_lpips=False).psnr_db


def normal_angle_deg(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """(H, W) angle in degrees between two (H, W, 3) normal maps (normalised here)."""
    cos = (a * b).sum(-1) / np.maximum(np.linalg.norm(a, axis=-1) * np.linalg.norm(b, axis=-1), 1e-8)
    return np.degrees(np.arccos(np.clip(cos, -1.0, 1.0)))


def lowpass_normals(normal_map: np.ndarray, sigma_px: float) -> np.ndarray:
    """A normal map low-passed to a band: a Gaussian of ``sigma_px`` texels on its vectors, renormalised (u wraps
    as in the fixture's layout; rows clamp)."""
    from scipy.ndimage import gaussian_filter

    if sigma_px <= 0:
        return np.asarray(normal_map, np.float32)
    m = np.stack([gaussian_filter(np.asarray(normal_map[..., c], np.float64), sigma_px, mode=("nearest", "wrap"))
                  for c in range(3)], -1)
    return (m / np.maximum(np.linalg.norm(m, axis=-1, keepdims=True), 1e-12)).astype(np.float32)


def map_errors(scan: Scan, truth: Scan, mask_uv: np.ndarray, k_scale: float = 1.0,
               normal_band_px: tuple[float, ...] = ()) -> dict[str, float]:
    """Each map against truth on the texels of ``mask_uv`` (the release's texture size): specular k_s (map × F0)
    median relative error, normal map median angular error (tangent space, degrees); albedo PSNR is
    :func:`score_scan`'s. ``k_scale``: the estimate's light/albedo scale (truth / estimate luminance of the diffuse
    albedo; the light fit fixes the scale only up to ``white_level``, and k_s shares it) for
    ``specular_rel_err_scaled``. ``normal_band_px``: for each σ (texels of the release's texture) both maps are
    low-passed by :func:`lowpass_normals` first — the band a capture resolves — giving ``normal_err_deg_lp<σ>``
    and the flat map's ``normal_flat_err_deg_lp<σ>`` in the same band."""
    size = mask_uv.shape[0]
    ks_t = resample(truth.specular_albedo, size).mean(axis=2) * truth.material.specular_f0
    ks_e = resample(scan.specular_albedo, size).mean(axis=2) * scan.material.specular_f0
    n_t, n_e = resample(truth.normal_map, size), resample(scan.normal_map, size)
    rel = np.abs(ks_e - ks_t)[mask_uv] / np.maximum(ks_t[mask_uv], 1e-6)
    rel_scaled = np.abs(k_scale * ks_e - ks_t)[mask_uv] / np.maximum(ks_t[mask_uv], 1e-6)
    out = {"specular_rel_err": float(np.median(rel)), "specular_rel_err_scaled": float(np.median(rel_scaled)),
           "normal_err_deg": float(np.median(normal_angle_deg(n_t, n_e)[mask_uv])),
           "roughness_est": float(scan.material.specular_roughness),
           "roughness_true": float(truth.material.specular_roughness)}
    flat = np.zeros_like(n_t)
    flat[..., 2] = 1.0
    for sigma in normal_band_px:
        lt = lowpass_normals(n_t, sigma)
        out[f"normal_err_deg_lp{sigma:g}"] = float(np.median(normal_angle_deg(lt, lowpass_normals(n_e, sigma))[mask_uv]))
        out[f"normal_flat_err_deg_lp{sigma:g}"] = float(np.median(normal_angle_deg(lt, flat)[mask_uv]))
    return out


def outer_specular_errors(scan: Scan, truth: Scan, outer_uv: np.ndarray, k_scale: float = 1.0) -> dict[str, float]:
    """k_s (map × F0) against truth on ``outer_uv``: the truth's covered skin outside the release's skin mask (the
    landmark mask is the inner face; the forehead above the brows, the temples, the jaw line and the head's sides are
    skin the relighting score's face region holds, :func:`relight_score`, but :func:`map_errors` does not score).
    ``specular_rel_err_outer`` (median relative error, ``..._scaled`` after ``k_scale``), ``specular_ratio_outer``
    (median estimate / truth: below 1 the release's lobe is too weak there) and ``outer_texels``; NaN without such
    texels."""
    size = outer_uv.shape[0]
    ks_t = (resample(truth.specular_albedo, size).mean(axis=2) * truth.material.specular_f0)[outer_uv]
    ks_e = (resample(scan.specular_albedo, size).mean(axis=2) * scan.material.specular_f0)[outer_uv]
    if not len(ks_t):
        return {"specular_rel_err_outer": math.nan, "specular_rel_err_outer_scaled": math.nan,
                "specular_ratio_outer": math.nan, "outer_texels": 0}
    den = np.maximum(ks_t, 1e-6)
    return {"specular_rel_err_outer": float(np.median(np.abs(ks_e - ks_t) / den)),
            "specular_rel_err_outer_scaled": float(np.median(np.abs(k_scale * ks_e - ks_t) / den)),
            "specular_ratio_outer": float(np.median(ks_e / den)), "outer_texels": int(len(ks_t))}


def relight_score(scan_dir: str | Path, fixture_root: str | Path, pid: int, cfg: RelightConfig | None = None,
                  scan: Scan | None = None) -> dict:
    """The relighting score of a built scan (or of ``scan``, e.g. the release with some true maps swapped in):
    image PSNR on the face per held-out (light, view) and their mean / min, plus :func:`map_errors` on the skin
    texels the release covers and :func:`outer_specular_errors` on the truth's covered skin outside the release's
    skin mask."""
    cfg = cfg or RelightConfig()
    d = Path(scan_dir)
    est = scan if scan is not None else load_scan(d)
    truth = truth_in_scan_frame(d, fixture_root, pid)
    rows = relight_images(est, truth, d, cfg)
    per = {f"{r['light']}@{r['view'][0]:+.0f}/{r['view'][1]:+.0f}": image_psnr_db(r["estimate"], r["truth"], r["face"])
           for r in rows}
    gt_dir = Path(fixture_root) / "ground_truth" / f"{int(pid):03d}"
    cov = read_png(d / "coverage.png") > 0
    skin = resample(read_png(gt_dir / "skin_mask.png"), cov.shape[0]) > 0.5
    out = {"image_psnr_db": per, "image_psnr_mean_db": float(np.mean(list(per.values()))),
           "image_psnr_min_db": float(np.min(list(per.values())))}
    est_skin = resample(est.skin_mask, cov.shape[0]) > 0.5
    out.update(map_errors(est, truth, skin & cov & est_skin))
    out.update(outer_specular_errors(est, truth, skin & cov & ~est_skin))
    return out


# --------------------------------------------------------------------------- effective resolution of a texture


@dataclass(frozen=True)
class ResolutionScore:
    """Radially averaged spectra of an estimated texture against the truth over square patches (:func:`resolution`):
    per frequency band (``band_edges`` in cycles per texel, ``centres`` the bands' mean frequency) the truth's power
    ``p_true``, the estimate's ``p_est``, the transfer gain ``gain = Re P_est,true / P_true`` (the share of the true
    detail the estimate holds, in phase: 1 = all of it, 0 = none; noise does not raise it), the coherence
    ``|P_est,true|² / (P_est P_true)`` and ``patches`` used; ``cutoff`` the first frequency (cycles per texel,
    interpolated) where the gain falls below one half (NaN when it never does)."""

    band_edges: np.ndarray
    centres: np.ndarray
    p_true: np.ndarray
    p_est: np.ndarray
    gain: np.ndarray
    coherence: np.ndarray
    patches: int
    cutoff: float


def _patch_corners(mask: np.ndarray, patch: int) -> list[tuple[int, int]]:
    """Top-left corners of non-overlapping ``patch``² squares lying entirely inside ``mask``."""
    inside = np.cumsum(np.cumsum(np.pad(mask.astype(np.int64), ((1, 0), (1, 0))), 0), 1)
    out = []
    for r in range(0, mask.shape[0] - patch + 1, patch):
        for c in range(0, mask.shape[1] - patch + 1, patch):
            if inside[r + patch, c + patch] - inside[r, c + patch] - inside[r + patch, c] + inside[r, c] == patch**2:
                out.append((r, c))
    return out


def resolution(estimate: np.ndarray, truth: np.ndarray, mask: np.ndarray, patch_px: int = 128,
               band_edges: np.ndarray | None = None) -> ResolutionScore:
    """How much of the truth's texture detail an estimate holds, by frequency: over every ``patch_px``² square
    entirely inside ``mask``, the relative luminance contrast of each map (luminance / its patch mean − 1, a plane
    removed: the light fit's scale and shading gradients are not detail) under a Hann window, 2D FFT, power and
    cross spectra averaged over patches and over rings of radius f (cycles per texel; ``band_edges`` default 16
    bands up to 0.5). ``gain`` below 1 at f: the estimate is blurred there (an upsampled texture: ≈ 0 beyond the
    Nyquist frequency of the size it was fused at)."""
    est, gt = np.asarray(estimate, np.float64), np.asarray(truth, np.float64)
    if est.ndim == 3:
        est, gt = luminance(est), luminance(gt)
    edges = np.linspace(0.0, 0.5, 17) if band_edges is None else np.asarray(band_edges, np.float64)
    n = int(patch_px)
    f = np.fft.fftfreq(n)
    radius = np.hypot(f[:, None], f[None, :])
    which = np.digitize(radius, edges) - 1
    nb = len(edges) - 1
    win = np.outer(np.hanning(n), np.hanning(n))
    yy, xx = np.mgrid[0:n, 0:n] / n - 0.5
    plane = np.c_[np.ones(n * n), yy.ravel(), xx.ravel()]
    p_tt, p_ee, p_et, count = np.zeros(nb), np.zeros(nb), np.zeros(nb, complex), np.zeros(nb)
    corners = _patch_corners(np.asarray(mask, bool), n)
    for r, c in corners:
        spectra = []
        for img in (est, gt):
            p = img[r:r + n, c:c + n]
            p = p / max(float(p.mean()), 1e-9) - 1.0
            p = p - (plane @ np.linalg.lstsq(plane, p.ravel(), rcond=None)[0]).reshape(n, n)
            spectra.append(np.fft.fft2(p * win))
        fe, ft = spectra
        for b in range(nb):
            sel = which == b
            p_tt[b] += np.sum(np.abs(ft[sel]) ** 2)
            p_ee[b] += np.sum(np.abs(fe[sel]) ** 2)
            p_et[b] += np.sum(fe[sel] * np.conj(ft[sel]))
            count[b] += sel.sum()
    with np.errstate(invalid="ignore", divide="ignore"):
        gain = p_et.real / p_tt
        coherence = np.abs(p_et) ** 2 / (p_ee * p_tt)
        p_true, p_est = p_tt / count, p_ee / count
    centres = 0.5 * (edges[:-1] + edges[1:])
    cutoff = math.nan
    below = np.flatnonzero(gain < 0.5)
    if len(below) and len(corners):
        b = int(below[0])
        if b == 0:
            cutoff = float(centres[0])
        else:  # linear interpolation between the last band above one half and the first below
            g0, g1 = gain[b - 1], gain[b]
            cutoff = float(centres[b - 1] + (g0 - 0.5) / (g0 - g1) * (centres[b] - centres[b - 1]))
    return ResolutionScore(edges, centres, p_true, p_est, gain, coherence, len(corners), cutoff)
