"""Scores of a built scan against the synthetic fixture's ground truth (``nersemble-scan synth``), for tests and
``bench/bench_nersemble.py``.

Albedo: sRGB PSNR after ``datagen.metrics``' 6-parameter colour fit over the covered texels that are skin in the
ground truth and in the release's mask (``psnr_skin_db``) and over all covered texels (``psnr_covered_db``); the
spread (std / mean) of the estimated / true albedo luminance ratio on those skin texels (``ratio_spread``); the
fraction of covered texels at or above 1 in some channel (``clipped_frac``). Light (``env`` fits): the angle between
the fitted key light and the true sun (``hdri.frequency.sun_direction`` of the map, ``sun_error_deg``, scan frame)
and the sun share of the frontal irradiance (``envfit.sun_share``, cone of 20° about the true sun), for maps with a
sun (frequency class ``high``: ``sunrise``, ``studio``) of the fitted light and of the true environment
resampled to the same grid (``sun_share_est`` / ``sun_share_true``).
"""

from __future__ import annotations

import json
import math
from pathlib import Path

import numpy as np

from datagen.metrics import evaluate
from hdri.frequency import frequency_class, frequency_score, sun_direction
from hdri.library import builtin_hdri_dir, load_map
from hdri.sphere import luminance, resample_equirect
from manifests.imageio import read_exr, read_png, srgb_encode
from nersemble_scan.envfit import sun_share
from renderers.scan import load_scan


def score_scan(scan_dir: str | Path, fixture_root: str | Path, pid: int) -> dict[str, float]:
    """Scores of one built scan folder against ground truth (module docstring)."""
    d, gt_dir = Path(scan_dir), Path(fixture_root) / "ground_truth" / f"{int(pid):03d}"
    scan = load_scan(d)
    record = json.loads((d / "nersemble_scan.json").read_text())
    gt = read_exr(gt_dir / "diffuse_albedo.exr")
    skin = read_png(gt_dir / "skin_mask.png") > 0.5
    cov = read_png(d / "coverage.png") > 0
    est = scan.diffuse_albedo
    mask = skin & cov & (scan.skin_mask > 0.5)
    out = {
        "psnr_skin_db": evaluate(srgb_encode(np.clip(est, 0, 1)), srgb_encode(gt), mask, with_lpips=False).psnr_db,
        "psnr_covered_db": evaluate(srgb_encode(np.clip(est, 0, 1)), srgb_encode(gt), cov, with_lpips=False).psnr_db,
        "skin_texels": int(mask.sum()),
        "clipped_frac": float(np.any(est[cov] >= 1.0, axis=1).mean()),
    }
    ratio = luminance(est[mask]) / np.maximum(luminance(gt[mask]), 1e-4)
    out["ratio_spread"] = float(ratio.std() / ratio.mean())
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
