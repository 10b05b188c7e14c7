"""A light per job (issue 20, light20; docs/nersemble_scan.md, "A light per job"): the diffuse albedo is divided by
the light fitted with the views' reflection modelled where the skin is dark (the release's k_s a large share of its
albedo), else by the Lambertian one; the specular stage starts from the reflection-modelled light."""

from __future__ import annotations

import logging
import math
from dataclasses import replace
from types import SimpleNamespace

import numpy as np
import pytest

from hdri.sphere import luminance
from manifests.cli_types import InputError
from manifests.imageio import read_exr, read_png
from nersemble_scan import release as R
from nersemble_scan.cli import _light_jobs, build_parser
from nersemble_scan.maps import resample_signed
from nersemble_scan.synth import SynthConfig, write_fixture


def test_light_jobs_config_and_cli():
    """The default: the albedo's light by the auto rule, the specular stage on the reflection light; the CLI's
    per-job options and its shorthand give the same ``LightJobs``; an unknown light, an auto specular light or both
    CLI forms at once are refused."""
    assert R.BuildConfig().light_jobs == R.LightJobs("auto", "reflection")
    with pytest.raises(ValueError, match="specular job"):
        R.LightJobs("reflection", "auto")
    with pytest.raises(ValueError, match="albedo job"):
        R.LightJobs("mirror", "lambertian")
    base = ["build", "--nersemble", "n", "--geometry", "g", "--out", "o"]
    parse = build_parser().parse_args
    assert _light_jobs(parse(base)) == R.LightJobs()
    assert _light_jobs(parse([*base, "--light-albedo", "lambertian"])) == R.LightJobs("lambertian", "reflection")
    assert _light_jobs(parse([*base, "--light-specular", "lambertian"])) == R.LightJobs("auto", "lambertian")
    assert _light_jobs(parse([*base, "--light-albedo", "reflection"])) == R.LightJobs.every("reflection")
    assert _light_jobs(parse([*base, "--no-light-reflection"])) == R.LightJobs.every("lambertian")
    with pytest.raises(InputError):
        _light_jobs(parse([*base, "--light-reflection", "--light-albedo", "lambertian"]))


def test_dark_head_albedo_moves_to_the_reflection_light(tmp_path, monkeypatch):
    """The fixture's dark head (seed 1: albedo luminance ≈ 0.07, its lobe as large as the diffuse term where only
    the sky lights it) under the low sun. ``fit_light`` fits the Lambertian light only; the auto rule finds the
    release's k_s a large share of that albedo and refits the albedo's light with the views' reflection modelled
    (the cameras passed), whose albedo follows the true one more closely on skin (ratio spread) than the
    Lambertian fit's, which takes the mirrored sky for sky light and leaves the sun's shading in the albedo. With
    the threshold above the head's share the Lambertian light stays and nothing is refitted. With the specular
    stage on (the default jobs: its light the reflection fit) the stage is handed that fit and its own sun
    transfer, and the auto rule reuses it for the albedo instead of fitting it again."""
    from scan_stages import light_fit_inputs

    root = tmp_path / "fx"
    write_fixture(root, SynthConfig(subjects=1, seed=1, image_height_px=96, texture_size_px=64, mesh_resolution=48,
                                    spp=4, lightings=("sunrise",), material="skin"))  # fmt: skip
    cfg = R.BuildConfig(texture_size_px=64, analysis_size_px=64, landmark_detector=None, specular="none")
    fv, geo, _, frame = light_fit_inputs(root, cfg)
    calls, real = [], R.fit_env_albedo

    def spy(*a, **k):
        calls.append((k["cam_centres"] is not None, real(*a, **k)))
        return calls[-1][1]

    monkeypatch.setattr(R, "fit_env_albedo", spy)
    lf = R.fit_light(fv, geo, frame, cfg)
    assert [c[0] for c in calls] == [False] and lf.light["reflection_modelled"] is False
    spec = R.SpecularResult(None, lf.albedo_m)
    share = R.reflection_share(lf, spec, fv, cfg)
    assert share >= cfg.light_jobs.auto_share  # dark skin: the default k_s is a large share of its albedo
    kept, same = R.settle_albedo_light(fv, geo, frame, lf, spec, replace(cfg, light_jobs=R.LightJobs(
        auto_share=1.01 * share)))  # fmt: skip
    assert len(calls) == 1 and kept.efit is lf.efit and kept.light["albedo_light"]["chosen"] == "lambertian"
    assert same is spec
    settled, spec2 = R.settle_albedo_light(fv, geo, frame, lf, spec, cfg)
    assert [c[0] for c in calls] == [False, True]
    lamb, refl = calls[0][1], calls[1][1]
    assert settled.efit is refl and np.array_equal(settled.albedo_m, refl.albedo) and spec2.albedo_m is settled.albedo_m
    assert settled.light["reflection_modelled"] is True and len(settled.light["specular_k_s_rgb"]) == 3
    assert settled.light["albedo_light"]["chosen"] == "reflection"
    assert settled.light["albedo_light"]["k_s_over_albedo"] == pytest.approx(share)

    s = fv.fused.surface
    gt_dir = root / "ground_truth" / "001"
    truth = resample_signed(read_exr(gt_dir / "diffuse_albedo.exr"), s.size_px)[s.rows, s.cols]
    skin = (resample_signed(read_png(gt_dir / "skin_mask.png"), s.size_px)[s.rows, s.cols] > 0.5) & (fv.skin_m > 0.5)
    skin &= fv.fused.covered[s.rows, s.cols]
    assert skin.sum() > 300

    def spread(albedo: np.ndarray) -> float:
        ratio = luminance(albedo[skin]) / np.maximum(luminance(truth[skin]), 1e-4)
        return float(ratio.std() / ratio.mean())

    s_refl, s_lamb = spread(settled.albedo_m), spread(lamb.albedo)
    print(f"dark head, 96 px: k_s / albedo {share:.3f}; albedo ratio spread on skin {s_lamb:.3f} (Lambertian light) "
          f"-> {s_refl:.3f} (the auto rule's, reflection modelled) over {int(skin.sum())} texels")
    assert s_refl < 0.85 * s_lamb

    # the default jobs with the specular stage on: the Lambertian albedo's light fit hands the specular stage the
    # reflection fit; the auto rule, choosing the reflection light, takes that one (no third fit)
    cfg_e = replace(cfg, specular="estimate")
    both = R._env_light_fit(lamb, "lambertian", refl, "reflection", cfg_e)
    assert both.light["specular_stage"]["reflection_modelled"] is True and both.specular_light is refl
    seen = {}

    class Handed(Exception):
        pass

    def stub(*a, **k):  # what the specular stage is handed; stop before the (slow) fit itself
        seen["efit"], seen["sun_transfer"] = a[6], k["sun_transfer"]
        raise Handed

    monkeypatch.setattr(R, "fit_specular", stub)
    with pytest.raises(Handed):
        R.estimate_specular(fv, geo, frame, both, cfg_e)
    assert seen["efit"] is refl
    if cfg_e.specular_config.normal_offset_m == cfg_e.env.normal_offset_m:  # the light fit's sun rays stand for its own
        assert seen["sun_transfer"] is refl.sun_transfer and refl.sun_transfer is not None
    reused, _ = R.settle_albedo_light(fv, geo, frame, both, R.SpecularResult(None, both.albedo_m), cfg_e)
    assert len(calls) == 2 and reused.efit is refl and reused.specular_light is refl
    assert "specular_stage" not in reused.light


def test_auto_albedo_light_with_a_resolved_diffuse_albedo_is_refused_up_front():
    """The auto rule settles the albedo's light after the specular stage, whose re-solved diffuse albedo
    (``SpecularConfig.resolve_diffuse``) is divided by the Lambertian light: the pairing is refused when the build is
    configured (before any fit), not for dark heads only after their fits ran; a given albedo light, no specular
    stage or no env fit is accepted."""
    resolved = R.SpecularConfig(resolve_diffuse=True)
    with pytest.raises(ValueError, match="resolve_diffuse"):
        R.BuildConfig(specular_config=resolved)
    for ok in (dict(light_jobs=R.LightJobs("lambertian")), dict(light_jobs=R.LightJobs("reflection")),
               dict(specular="none"), dict(light_fit="sh")):  # fmt: skip
        assert R.BuildConfig(specular_config=resolved, **ok).specular_config.resolve_diffuse


def test_auto_share_is_validated_and_a_missing_share_is_warned(monkeypatch, caplog):
    """review19: a NaN threshold chose the Lambertian light for every head and a negative one the reflection light;
    both are refused (and infinity), 0 is a threshold. A share that cannot be measured (no covered texel: NaN)
    keeps the Lambertian light, with a warning instead of silently."""
    for bad in (math.nan, -0.1, math.inf, "0.3", None, True):  # a hand-written config's string too
        with pytest.raises(ValueError, match="auto_share"):
            R.LightJobs(auto_share=bad)
    assert R.LightJobs(auto_share=0.0).auto_share == 0.0
    monkeypatch.setattr(R, "reflection_share", lambda *a: math.nan)
    monkeypatch.setattr(R, "_env_light_fit", lambda efit, kind, *a: kind)
    lf = SimpleNamespace(efit=object(), specular_efit=None, specular_light=None)
    with caplog.at_level(logging.WARNING, logger=R.__name__):
        kind, _ = R.settle_albedo_light(None, None, None, lf, SimpleNamespace(fit=None), R.BuildConfig())
    assert kind == "lambertian" and "no k_s / albedo share" in caplog.text


def test_the_record_says_whether_the_reflection_was_modelled_not_which_light_was_asked():
    """review19: with ``EnvFitConfig(specular=False)`` the reflection light is a Lambertian fit (no k_s estimated);
    the record claimed ``reflection_modelled`` True. It records what the fit did: a fit with its k_s estimated is
    modelled, one without is not (noted where the reflection light was asked)."""
    h = 4
    light = np.ones((h, 2 * h, 3), np.float32)
    plain = R.EnvFit(light, np.full((2, 3), 0.5), np.ones((2, 3)), 0.1, 0.1, 3, "constant")
    modelled = replace(plain, specular_rgb=np.array([0.02, 0.02, 0.02]))
    cfg = R.BuildConfig(env=replace(R.EnvFitConfig(), specular=False), specular="none")
    rec = R._env_light_fit(plain, "reflection", plain, "reflection", cfg).light
    assert rec["reflection_modelled"] is False and "not modelled" in rec["reflection_note"]
    assert rec["specular_stage"]["reflection_modelled"] is False
    rec = R._env_light_fit(modelled, "reflection", plain, "lambertian", R.BuildConfig(specular="none")).light
    assert rec["reflection_modelled"] is True and "reflection_note" not in rec
    assert rec["specular_stage"]["reflection_modelled"] is False
