"""render.denoise ("oidn", "oidn-demodulated"): validated, opt-in, the beauty only, and it really removes noise.

- The scene field: default "none", unknown values refused by name, written to JSON only when on (scenes without
  a denoiser keep their bytes).
- OIDN on the CPU (renderers.denoise.oidn_cpu), on a synthetic image whose clean value is known: the noise
  goes, and a sharp albedo edge that the guide shows survives (the high band is not blurred away).
- "oidn-demodulated": dividing by a shading model and multiplying back is exact (an identity denoiser returns the
  image; a perfectly smoothing one returns the model's albedo checker with its exact contrast, OIDN within 1 %);
  the model is physical (a constant map gives albedo x radiance; the GGX highlight of one light conserves energy
  and peaks at the mirror direction).
- Both backends and both denoisers on a procedural head at 64 x 64 px: at 4 spp the denoised beauty is much closer to an
  independent 256-spp render (another seed) than the raw one, without a bias of the skin's mean radiance.
- The targets do not depend on the denoiser (renderers.passes.aux_spp): a denoised render at 4 spp has the albedo,
  mask, alpha, normal and shadow passes of a raw render at 16 or 64 spp with the same seed, value for value (both
  render them at AUX_SPP = 16), not those of a raw 4-spp render (its targets at 4 spp, a preview's).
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
    for method in ("oidn", "oidn-demodulated"):
        on = scene_from_dict(_scene_dict(spp=4, denoise=method))
        assert on.render.denoise == method
        again = scene_from_dict(json.loads(json.dumps(scene_to_dict(on))))
        assert again.render == on.render
    for bad in ("OIDN", "optix", "", None, True, 1):
        with pytest.raises(SceneError, match="render.denoise must be one of"):
            scene_from_dict(_scene_dict(denoise=bad))


def _checker_image(seed: int = 0, shape: float = 8.0):
    """(checker, albedo, smooth shading, clean = albedo x shading, noisy, +z normals), 64 x 64 px: 8-px albedo
    squares of contrast 4; unbiased relative noise 1/sqrt(``shape``) shared by the channels."""
    rng = np.random.default_rng(seed)
    h = w = 64
    yy, xx = np.mgrid[0:h, 0:w] / h
    checker = (((np.arange(w) // 8)[None, :] + (np.arange(h) // 8)[:, None]) % 2).astype(np.float32)
    albedo = np.stack([0.2 + 0.6 * checker] * 3, axis=-1).astype(np.float32)
    shading = (0.6 + 0.4 * np.cos(2.0 * xx) * np.cos(1.5 * yy))[..., None].astype(np.float32)
    clean = albedo * shading
    noisy = (clean * rng.gamma(shape, 1.0 / shape, (h, w, 1))).astype(np.float32)
    normal = np.zeros_like(clean)
    normal[..., 2] = 1.0
    return checker, albedo, shading, clean, noisy, normal


def _contrast(image: np.ndarray, checker: np.ndarray) -> float:
    return float(image[checker > 0].mean() / image[checker == 0].mean())


@pytest.mark.mitsuba
def test_oidn_removes_noise_and_keeps_a_guided_albedo_edge():
    from renderers.denoise import oidn_cpu

    checker, albedo, _, clean, noisy, normal = _checker_image()  # 35 % noise: a path tracer's sample weights
    out = oidn_cpu(noisy, albedo, normal)
    assert out.shape == clean.shape and out.dtype == np.float32

    def psnr(a):
        return 10 * np.log10(float(clean.max()) ** 2 / np.mean((a - clean) ** 2))

    assert psnr(out) > psnr(noisy) + 10.0
    # the checker's contrast (mean of bright squares over dark ones) is kept, not averaged toward 1
    ratio_clean = clean[checker > 0].mean() / clean[checker == 0].mean()
    ratio_out = out[checker > 0].mean() / out[checker == 0].mean()
    assert abs(ratio_out / ratio_clean - 1.0) < 0.05


def test_demodulation_is_undone_exactly_and_keeps_the_albedo_checker():
    from renderers.denoise import CROP_MARGIN_PX, demodulated

    checker, albedo, shading, clean, noisy, normal = _checker_image(1)
    # a model that knows the albedo but not the shading (a ramp instead of the cosine bumps)
    model = (albedo * np.linspace(0.5, 1.0, 64, dtype=np.float32)[None, :, None]).astype(np.float32)
    coverage = np.ones(noisy.shape[:2], np.float32)
    same = demodulated(noisy, model, coverage, normal, lambda x, guide, n: x)
    np.testing.assert_allclose(same, noisy, rtol=1e-6)  # the division is undone exactly
    # a denoiser that smooths the ratio completely keeps the model's albedo detail exactly: with constant shading
    # the checker's contrast comes out as the albedo's, 4, however noisy the input
    flat = (albedo * np.random.default_rng(2).gamma(2.0, 0.5, (64, 64, 1))).astype(np.float32)
    smooth = demodulated(flat, model, coverage, normal, lambda x, guide, n: np.full_like(x, x.mean(axis=(0, 1))))
    assert _contrast(smooth / model * albedo, checker) == pytest.approx(4.0, rel=1e-6)
    assert _contrast(smooth, checker) == pytest.approx(_contrast(model, checker), rel=1e-6)
    # nothing covered: the image is denoised as it is
    assert demodulated(noisy, model, np.zeros_like(coverage), normal, lambda x, guide, n: x * 0 + 1).max() == 1
    # a small covered square: only its box (+ margin) is denoised, the background beyond stays as rendered
    small = np.zeros_like(coverage)
    small[40:44, 40:44] = 1.0
    out = demodulated(noisy, model, small, normal, lambda x, guide, n: np.zeros_like(x) + 7.0 * (n[..., 2:] > 0))
    box = np.zeros(coverage.shape, bool)
    box[40 - CROP_MARGIN_PX : 44 + CROP_MARGIN_PX, 40 - CROP_MARGIN_PX : 44 + CROP_MARGIN_PX] = True
    np.testing.assert_array_equal(out[~box], noisy[~box])
    assert np.all(out[box] != noisy[box])


@pytest.mark.mitsuba
def test_oidn_demodulated_keeps_the_checker_contrast_and_removes_noise():
    from renderers.denoise import denoise_demodulated

    checker, albedo, shading, clean, noisy, normal = _checker_image(3)
    model = (albedo * np.linspace(0.5, 1.0, 64, dtype=np.float32)[None, :, None]).astype(np.float32)
    out = denoise_demodulated(noisy, model, np.ones(noisy.shape[:2], np.float32), normal)

    def psnr(a):
        return 10 * np.log10(float(clean.max()) ** 2 / np.mean((a - clean) ** 2))

    assert psnr(out) > psnr(noisy) + 10.0
    assert abs(_contrast(out, checker) / _contrast(clean, checker) - 1.0) < 0.01  # "oidn": < 5 %


def test_shading_model_is_physical():
    from hdri.sphere import pixel_directions, pixel_solid_angles
    from renderers.denoise import HIGHLIGHT_ROWS, shading_model

    rng = np.random.default_rng(0)
    n = rng.normal(size=(300, 1, 3))
    n /= np.linalg.norm(n, axis=-1, keepdims=True)
    albedo = rng.uniform(0.1, 0.9, n.shape)
    zero = np.zeros_like(n)
    # a constant map of radiance L: irradiance pi L from every normal, the diffuse model albedo x L
    model = shading_model(albedo, zero, n, n, np.full((32, 64, 3), 2.0), np.eye(3), 0.12)
    np.testing.assert_allclose(model, 2.0 * albedo, rtol=2e-3)
    # one light of power phi along l (one pixel of a map at the highlight's resolution): the GGX lobe alone
    h = HIGHLIGHT_ROWS
    env = np.zeros((h, 2 * h, 3))
    env[h // 3, 20] = 500.0
    l_dir = pixel_directions(h, 2 * h)[h // 3, 20]
    phi = 500.0 * pixel_solid_angles(h, 2 * h)[h // 3]
    up = np.cross(l_dir, [0.0, 0.0, 1.0])
    up /= np.linalg.norm(up)
    normal = np.cos(0.5) * l_dir + np.sin(0.5) * up  # the light 0.5 rad off the normal
    bitangent = np.cos(0.5) * up - np.sin(0.5) * l_dir
    tangent = np.cross(normal, bitangent)
    # view directions over the normal's hemisphere (midpoint grid in cos theta and phi): sum of highlight x cos
    # x d omega = phi cos(theta_l) x the lobe's directional albedo, <= 1 (single scattering, no Fresnel)
    mu = (np.arange(200) + 0.5) / 200
    az = (np.arange(400) + 0.5) / 400 * 2 * np.pi
    mm, aa = np.meshgrid(mu, az, indexing="ij")
    st = np.sqrt(1 - mm**2)
    view = mm[..., None] * normal + (st * np.cos(aa))[..., None] * bitangent + (st * np.sin(aa))[..., None] * tangent
    ks = np.ones(view.shape)
    spec = shading_model(np.zeros_like(view), ks, np.broadcast_to(normal, view.shape).copy(), view, env, np.eye(3),
                         0.12)[..., 0]
    energy = float(np.sum(spec * mm) * (1 / 200) * (2 * np.pi / 400))
    assert 0.9 < energy / (phi * np.cos(0.5)) <= 1.0
    mirror = 2 * np.cos(0.5) * normal - l_dir
    peak = view.reshape(-1, 3)[np.argmax(spec)]
    assert float(peak @ mirror) > np.cos(np.radians(2.0))


def _head_scene(spp: int, seed: int, denoise: str, size_px: int = 64) -> tuple[Scene, object, np.ndarray]:
    from hdri.library import builtin_hdri_dir, load_map
    from hdri.sampler import frontal_exposure
    from renderers.camera import framed_camera
    from renderers.synth_scan import synth_head

    scan = synth_head(0, texture_size_px=256)
    hdri = builtin_hdri_dir() / "studio.exr"
    env = load_map(hdri)
    cam = framed_camera(scan.vertices_m, size_px, size_px, 5.0, 20.0)
    scene = Scene(scan=Path("."), camera=cam,
                  environment=EnvironmentSpec(hdri, np.eye(3), frontal_exposure(env, np.eye(3))),
                  render=RenderSpec(spp=spp, seed=seed, max_bounces=3, shadow_pass=True, denoise=denoise))
    return scene, scan, env


TARGETS = ("albedo", "mask", "alpha", "normal", "shadow")


@pytest.mark.parametrize("method", ["oidn", "oidn-demodulated"])
@pytest.mark.parametrize("renderer", BACKENDS)
def test_denoised_targets_are_those_of_a_raw_render_at_pair_quality(renderer, method):
    """A denoised 4-spp render's targets against raw renders of the same scene and seed: equal to those at 16 and
    64 spp (all at AUX_SPP), different from those at 4 spp (a raw preview's targets take its spp). Before issue 21
    the denoised render's targets took its 4 spp, so the first comparison failed."""
    from renderers.outputs import render_passes
    from renderers.passes import AUX_SPP

    scene, scan, env = _head_scene(4, 5, method, size_px=32)
    den = render_passes(scene, renderer, scan=scan, env=env)
    assert den.alpha.mean() > 0.2 and den.shadow is not None

    def raw(spp: int):
        return render_passes(dataclasses.replace(scene, render=dataclasses.replace(scene.render, spp=spp,
                                                                                   denoise="none")),
                             renderer, scan=scan, env=env)

    for spp in (AUX_SPP, 64):
        ref = raw(spp)
        assert not np.array_equal(ref.image, den.image)
        for name in TARGETS:
            assert np.array_equal(getattr(ref, name), getattr(den, name)), (spp, name)
    preview = raw(4)  # its coverage has 4 samples a pixel: silhouette pixels differ
    assert not np.array_equal(preview.alpha, den.alpha)


@pytest.mark.slow
@pytest.mark.parametrize("method", ["oidn", "oidn-demodulated"])
@pytest.mark.parametrize("renderer", BACKENDS)
def test_denoised_beauty_is_closer_to_the_reference(renderer, method):
    from renderers.outputs import render_passes

    scene, scan, env = _head_scene(4, 3, method)
    raw = render_passes(dataclasses.replace(scene, render=dataclasses.replace(scene.render, denoise="none")),
                        renderer, scan=scan, env=env)
    den = render_passes(scene, renderer, scan=scan, env=env)
    ref = render_passes(dataclasses.replace(scene, render=dataclasses.replace(scene.render, spp=256, seed=11,
                                                                              denoise="none")),
                        renderer, scan=scan, env=env)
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
def test_pairs_scans_denoise_changes_the_image_only_and_is_the_default(builtin_library, tmp_path, capsys):
    """`datagen pairs scans --denoise none` without --spp (the raw default, 64 spp; its targets at
    min(64, 16) = 16 spp, the pair quality of renderers.passes.aux_spp) against "oidn" at 4 spp and the default
    command (no --denoise, no --spp: "oidn-demodulated" at 16 spp): the target files are byte-identical, the
    image is not. The default is recorded in plan.json (the resume digest) and the manifest's config; a raw run
    records no denoise key (runs made before the default changed keep their digest) and resumes under its own
    command, and each folder refuses the other's command by name."""
    from datagen.cli import main as datagen_main
    from datagen.pairs.sources.scan_cli import DENOISED_SPP, RAW_SPP
    from manifests import read_table, read_table_metadata

    assert datagen_main(["-q", "scan", "synth", "--out", str(tmp_path / "scans"), "--count", "1", "--seed", "3",
                         "--texture-size", "64", "--resolution", "32"]) == 0

    def pairs(name: str, *extra: str) -> int:
        return datagen_main(["-q", "pairs", "scans", "--scans", str(tmp_path / "scans"), "--hdri", str(builtin_library),
                             "--out", str(tmp_path / name), "--per-scan", "1", "--resolution", "32", "--no-progress",
                             "--eval-subject-fraction", "0", *extra])  # fmt: skip

    runs = {}
    for name, extra in (("raw", ["--denoise", "none"]), ("oidn", ["--spp", "4", "--denoise", "oidn"]),
                        ("default", [])):
        assert pairs(name, *extra) == 0
        (row,) = read_table(tmp_path / name / "manifest.parquet").to_pylist()
        runs[name] = row
    for method in ("oidn", "default"):
        for key in ("albedo_path", "mask_path", "normal_path", "shadow_mask_path"):
            a, b = (tmp_path / n / runs[n][key] for n in ("raw", method))
            assert a.read_bytes() == b.read_bytes(), key
        a, b = (tmp_path / n / runs[n]["image_path"] for n in ("raw", method))
        assert a.read_bytes() != b.read_bytes()
    for name, spp, denoise in (("default", DENOISED_SPP, "oidn-demodulated"), ("raw", RAW_SPP, None)):
        config = json.loads((tmp_path / name / "plan.json").read_text())["config"]
        assert config["plan"]["spp"] == spp and config["context"].get("denoise") == denoise, name
        assert read_table_metadata(tmp_path / name / "manifest.parquet")["config"] == config, name
    capsys.readouterr()
    assert pairs("default", "--denoise", "none") == 2
    err = capsys.readouterr().err
    assert f"--spp {DENOISED_SPP} -> {RAW_SPP}" in err and "--denoise 'oidn-demodulated' -> 'none'" in err, err
    assert pairs("raw") == 2  # an old raw run under the new default command
    err = capsys.readouterr().err
    assert f"differs in --spp {RAW_SPP} -> {DENOISED_SPP}; --denoise 'none' -> 'oidn-demodulated'" in err, err
    for name, extra in (("default", []), ("raw", ["--denoise", "none"])):
        assert pairs(name, *extra) == 0, name  # resumes (finished: nothing rendered)


def _thread_count_image() -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(image, albedo, normal) 256 x 128 px: 16 x 8 autoexposure bins, enough for OIDN's reduction over them to be
    split between threads (at 1, 2 and 3 threads it gave three exposures in the last bits without a given scale)."""
    rng = np.random.default_rng(1)
    yy, xx = np.mgrid[0:256, 0:128] / 64
    clean = (0.5 + 0.4 * np.sin(9 * xx) * np.cos(7 * yy))[..., None] * np.array([1.0, 0.8, 0.6])
    image = (0.3 * clean * rng.gamma(4.0, 0.25, (256, 128, 1))).astype(np.float32)
    albedo = np.repeat(((xx * 16).astype(int) % 2 * 0.5 + 0.2)[..., None], 3, axis=-1).astype(np.float32)
    normal = np.zeros_like(image)
    normal[..., 2] = 1.0
    return image, albedo, normal


def test_oidn_input_scale_is_oidns_exposure_formula():
    from renderers.denoise import oidn_input_scale

    # a constant luminance L: every bin's mean is L, the exposure 0.18 / L (whatever the bins' sizes)
    grey = np.full((50, 37, 3), 3.0, np.float32)
    assert oidn_input_scale(grey) == pytest.approx(0.18 / 3.0, rel=1e-12)
    # two halves of luminance a and b, cut on the bins' edges: the geometric mean of the bins, 0.18 / sqrt(a b)
    halves = np.full((32, 64, 3), 2.0, np.float32)
    halves[:, 32:] = 8.0
    assert oidn_input_scale(halves) == pytest.approx(0.18 / 4.0, rel=1e-12)
    # black bins do not count; an image without light gets 1
    halves[:, 32:] = 0.0
    assert oidn_input_scale(halves) == pytest.approx(0.18 / 2.0, rel=1e-12)
    assert oidn_input_scale(np.zeros((20, 20, 3), np.float32)) == 1.0


def test_oidn_input_scale_splits_bins_as_oidn_and_takes_rgba():
    """A height that is no multiple of 16: 17 rows make ceil(17 / 16) = 2 bins, which OIDN bounds at i H / n
    (rows 0-7 and 8-16), not every 16 rows (0-15 and 16). Rows 0-7 of luminance 1 and 8-16 of 4: OIDN's bins are
    1 and 4, 0.18 / sqrt(1 x 4) = 0.09; cut every 16 rows they would be 2.5 and 4, 0.18 / sqrt(10) = 0.0569. A
    fourth channel (alpha) is not light and does not count."""
    from renderers.denoise import oidn_input_scale

    image = np.ones((17, 16, 3), np.float32)
    image[8:] = 4.0
    assert oidn_input_scale(image) == pytest.approx(0.18 / 2.0, rel=1e-9)
    assert oidn_input_scale(image) != pytest.approx(0.18 / np.sqrt(10.0), rel=1e-3)
    rgba = np.concatenate([image, np.linspace(0.0, 50.0, 17 * 16).reshape(17, 16, 1)], axis=-1).astype(np.float32)
    assert oidn_input_scale(rgba) == oidn_input_scale(image)


@pytest.mark.mitsuba
def test_oidn_gives_the_same_bits_at_any_thread_count():
    """mitsuba-oidn's OIDN (on Dr.Jit's pool, not oneTBB) computes its HDR exposure as a parallel float reduction
    whose order follows the thread count: left to it, this image denoised at 1, 2 and 3 threads gave three
    results. With the exposure given
    (renderers.denoise.oidn_input_scale) the result is the same bits at 1, 2 and 3 threads and again at 1, and is
    OIDN's own result to float rounding (the same exposure: a factor of 2 in it moved pixels of this image at
    37x its radiance by 9-18 %)."""
    import drjit as dr
    import mitsuba_oidn

    from renderers.denoise import oidn_cpu
    from renderers.mitsuba_variant import mitsuba

    mitsuba()
    image, albedo, normal = _thread_count_image()
    before = dr.thread_count()
    try:
        outs = []
        for threads in (1, 2, 3, 1):
            dr.set_thread_count(threads)
            outs.append(oidn_cpu(image, albedo, normal))
        dr.set_thread_count(2)
        own = mitsuba_oidn.denoise(image, albedo, normal, hdr=True, clean_aux=True, quality=mitsuba_oidn.Quality.High)
    finally:
        dr.set_thread_count(before)
    for out in outs[1:]:
        assert out.tobytes() == outs[0].tobytes()
    np.testing.assert_allclose(outs[0], own, rtol=1e-4, atol=1e-4 * float(own.mean()))


@pytest.mark.mitsuba
def test_denoised_render_is_the_same_at_1_and_2_threads():
    """The whole Mitsuba render with "oidn-demodulated" (the beauty, its targets) at 1 and 2 threads: the same
    bytes. At 160 px the covered box is large enough for OIDN's exposure to be split between threads (before the
    exposure was given, the 2-thread beauty differed from the 1-thread one; at 128 px it did not)."""
    import drjit as dr

    from renderers.outputs import render_passes

    scene, scan, env = _head_scene(4, 5, "oidn-demodulated", size_px=160)
    before = dr.thread_count()
    try:
        renders = []
        for threads in (1, 2):
            dr.set_thread_count(threads)
            renders.append(render_passes(scene, "mitsuba", scan=scan, env=env))
    finally:
        dr.set_thread_count(before)
    one, two = renders
    for name in ("image", *TARGETS):
        assert getattr(one, name).tobytes() == getattr(two, name).tobytes(), name



def test_dry_run_estimate_ranks_denoised_and_raw_pairs_as_measured():
    """`pairs scans --dry-run`'s seconds a pair against the CPU-s of render_passes measured at 512²
    (docs/rendering.md, "Denoising" (d) and "Cycles at 512²"): Mitsuba's default, denoised at 16 spp (5.04
    CPU-s), is 1.75x cheaper than the raw default at 64 spp (8.84); Cycles denoised at 16 spp (15.7 CPU-s) is
    8.2x cheaper than raw at 256 spp (128.2). The estimate ranks them so and within 15 % of those ratios; at 256²
    (other measurements: Mitsuba raw 256 spp 8.26 vs denoised 16 spp 1.49, Cycles 29.89 vs 5.44) it ranks
    them too. The fixed part of a denoised pair shrinks with the pixels: 4x at half the size."""
    from datagen.pairs.sources.scan_cli import seconds_per_pair

    def ratio(res, renderer, raw_spp):
        return seconds_per_pair(res, raw_spp, renderer, "none") / seconds_per_pair(res, 16, renderer, "oidn-demodulated")

    assert ratio(512, "mitsuba", 64) == pytest.approx(8.84 / 5.04, rel=0.15)
    assert ratio(512, "blender", 256) == pytest.approx(128.2 / 15.7, rel=0.15)
    assert ratio(256, "mitsuba", 256) > 1.0 and ratio(256, "blender", 256) > 1.0
    for renderer in ("mitsuba", "blender"):
        fixed = [seconds_per_pair(r, 16, renderer, "oidn") - seconds_per_pair(r, 16, renderer, "none")
                 for r in (256, 512)]
        assert fixed[0] > 0.0 and fixed[1] == pytest.approx(4 * fixed[0], rel=1e-12)
