"""render.denoise ("oidn"): validated, opt-in, the beauty only, and it really removes noise.

- The scene field: default "none", unknown values refused by name, written to JSON only when on (scenes without
  a denoiser keep their bytes).
- OIDN on the CPU (renderers.denoise.oidn_cpu), on a synthetic image whose clean value is known: the noise
  goes, and a sharp albedo edge that the guide shows survives (the high band is not blurred away).
- Both backends on a procedural head at 64 x 64 px: at 4 spp the denoised beauty is much closer to an
  independent 256-spp render (another seed) than the raw one, without a bias of the skin's mean radiance; the
  albedo, mask, alpha, normal and shadow passes are identical with denoising on and off at the same seed.
"""

from __future__ import annotations

import dataclasses
import json
from pathlib import Path

import numpy as np
import pytest

from renderers.scene import EnvironmentSpec, RenderSpec, Scene, SceneError, scene_from_dict, scene_to_dict

BACKENDS = [pytest.param("mitsuba", marks=pytest.mark.mitsuba), pytest.param("blender", marks=pytest.mark.blender)]


def _scene_dict(**render) -> dict:
    return {"scan": "scan", "camera": {"width": 8, "height": 8, "K": [[8, 0, 4], [0, 8, 4], [0, 0, 1]],
                                       "world_to_camera": np.eye(4).tolist()},
            "environment": {"hdri": "map.exr"}, "render": render}


def test_denoise_field_default_round_trip_and_refusals():
    default = scene_from_dict(_scene_dict(spp=4))
    assert default.render.denoise == "none"
    assert "denoise" not in scene_to_dict(default)["render"]  # off: the JSON (and any hash of it) is unchanged
    on = scene_from_dict(_scene_dict(spp=4, denoise="oidn"))
    assert on.render.denoise == "oidn"
    again = scene_from_dict(json.loads(json.dumps(scene_to_dict(on))))
    assert again.render == on.render
    for bad in ("OIDN", "optix", "", None, True, 1):
        with pytest.raises(SceneError, match="render.denoise must be one of"):
            scene_from_dict(_scene_dict(denoise=bad))


@pytest.mark.mitsuba
def test_oidn_removes_noise_and_keeps_a_guided_albedo_edge():
    from renderers.denoise import oidn_cpu

    rng = np.random.default_rng(0)
    h = w = 64
    yy, xx = np.mgrid[0:h, 0:w] / h
    checker = (((np.arange(w) // 8)[None, :] + (np.arange(h) // 8)[:, None]) % 2).astype(np.float32)
    albedo = np.stack([0.2 + 0.6 * checker] * 3, axis=-1).astype(np.float32)  # 8-px squares, contrast 4
    shading = (0.6 + 0.4 * np.cos(2.0 * xx) * np.cos(1.5 * yy))[..., None].astype(np.float32)
    clean = albedo * shading
    # unbiased, 35 % relative noise shared by the channels (a path tracer's sample weights)
    noisy = (clean * rng.gamma(8.0, 1.0 / 8.0, (h, w, 1))).astype(np.float32)
    normal = np.zeros_like(clean)
    normal[..., 2] = 1.0
    out = oidn_cpu(noisy, albedo, normal)
    assert out.shape == clean.shape and out.dtype == np.float32

    def psnr(a):
        return 10 * np.log10(float(clean.max()) ** 2 / np.mean((a - clean) ** 2))

    assert psnr(out) > psnr(noisy) + 10.0
    # the checker's contrast (mean of bright squares over dark ones) is kept, not averaged toward 1
    ratio_clean = clean[checker > 0].mean() / clean[checker == 0].mean()
    ratio_out = out[checker > 0].mean() / out[checker == 0].mean()
    assert abs(ratio_out / ratio_clean - 1.0) < 0.05


def _head_scene(spp: int, seed: int, denoise: str) -> tuple[Scene, object, np.ndarray]:
    from hdri.library import builtin_hdri_dir, load_map
    from hdri.sampler import frontal_exposure
    from renderers.camera import framed_camera
    from renderers.synth_scan import synth_head

    scan = synth_head(0, texture_size_px=256)
    hdri = builtin_hdri_dir() / "studio.exr"
    env = load_map(hdri)
    cam = framed_camera(scan.vertices_m, 64, 64, 5.0, 20.0)
    scene = Scene(scan=Path("."), camera=cam,
                  environment=EnvironmentSpec(hdri, np.eye(3), frontal_exposure(env, np.eye(3))),
                  render=RenderSpec(spp=spp, seed=seed, max_bounces=3, shadow_pass=True, denoise=denoise))
    return scene, scan, env


@pytest.mark.slow
@pytest.mark.parametrize("renderer", BACKENDS)
def test_denoised_beauty_is_closer_to_the_reference_and_targets_stay_exact(renderer):
    from renderers.outputs import render_passes

    scene, scan, env = _head_scene(4, 3, "oidn")
    raw = render_passes(dataclasses.replace(scene, render=dataclasses.replace(scene.render, denoise="none")),
                        renderer, scan=scan, env=env)
    den = render_passes(scene, renderer, scan=scan, env=env)
    ref = render_passes(dataclasses.replace(scene, render=dataclasses.replace(scene.render, spp=256, seed=11,
                                                                              denoise="none")),
                        renderer, scan=scan, env=env)
    for name in ("albedo", "mask", "alpha", "normal", "shadow"):
        assert np.array_equal(getattr(raw, name), getattr(den, name)), name
    skin = ref.mask > 0.5
    assert skin.sum() > 500
    peak = float(ref.image[skin].max())

    def psnr(p):
        return 10 * np.log10(peak**2 / np.mean((p.image[skin] - ref.image[skin]) ** 2))

    gain = psnr(den) - psnr(raw)
    assert gain > 6.0, (psnr(raw), psnr(den))
    bias = den.image[skin].mean() / ref.image[skin].mean() - 1.0
    assert abs(bias) < 0.03, bias


@pytest.mark.mitsuba
def test_pairs_scans_denoise_changes_the_image_only(builtin_library, tmp_path):
    from datagen.cli import main as datagen_main
    from manifests import read_table

    assert datagen_main(["-q", "scan", "synth", "--out", str(tmp_path / "scans"), "--count", "1", "--seed", "3",
                         "--texture-size", "64", "--resolution", "32"]) == 0
    runs = {}
    for name, extra in (("raw", []), ("oidn", ["--denoise", "oidn"])):
        args = ["-q", "pairs", "scans", "--scans", str(tmp_path / "scans"), "--hdri", str(builtin_library), "--out",
                str(tmp_path / name), "--per-scan", "1", "--resolution", "32", "--spp", "4", "--no-progress",
                "--eval-subject-fraction", "0", *extra]  # fmt: skip
        assert datagen_main(args) == 0
        (row,) = read_table(tmp_path / name / "manifest.parquet").to_pylist()
        runs[name] = row
    for key in ("albedo_path", "mask_path", "normal_path", "shadow_mask_path"):
        a, b = (tmp_path / n / runs[n][key] for n in ("raw", "oidn"))
        assert a.read_bytes() == b.read_bytes(), key
    a, b = (tmp_path / n / runs[n]["image_path"] for n in ("raw", "oidn"))
    assert a.read_bytes() != b.read_bytes()
