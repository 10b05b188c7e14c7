"""A resumed release build refuses published subjects built under other options (issue 20's ksmap20)."""

from __future__ import annotations

import json
import math
from dataclasses import replace

import pytest

from nersemble_scan.release import (
    RECORD_NAME,
    BuildConfig,
    ResumeMismatch,
    build_release,
    check_resume,
    config_differences,
    config_record,
)
from nersemble_scan.select import SelectionConfig
from nersemble_scan.specular import SpecularConfig


def _publish(rel, sid: str, config: dict) -> None:
    """A published subject as a resume sees it: its folder with the record (the build skips it as done)."""
    (rel / sid).mkdir(parents=True)
    (rel / sid / RECORD_NAME).write_text(json.dumps({"scan_id": sid, "config": config}))


def test_resume_names_the_subject_and_the_option_it_was_built_with(tmp_path):
    covered = BuildConfig(texture_size_px=64)
    skin = replace(covered, specular_config=replace(SpecularConfig(), refine_spread_region="skin"))
    _publish(tmp_path, "nersemble_001", config_record(covered))
    _publish(tmp_path, "nersemble_002", config_record(skin))
    check_resume(tmp_path, ["nersemble_001", "nersemble_003"], covered)  # same options, or not built: fine
    with pytest.raises(ResumeMismatch) as exc:
        check_resume(tmp_path, ["nersemble_001", "nersemble_002"], covered)
    msg = str(exc.value)
    assert "\n" not in msg and "nersemble_001" not in msg
    assert "nersemble_002 was built with specular.refine_spread_region 'skin' (this build: 'covered')" in msg
    # a record of a version that had no such option (the behaviour was "skin" then): refused, named
    older = config_record(covered)
    del older["specular"]["refine_spread_region"]
    _publish(tmp_path, "nersemble_004", older)
    with pytest.raises(ResumeMismatch, match="nersemble_004 was built with specular.refine_spread_region not recorded"):
        check_resume(tmp_path, ["nersemble_004"], covered)
    # a subject built without the specular stage, resumed with it
    _publish(tmp_path, "nersemble_005", config_record(replace(covered, specular="none")))
    with pytest.raises(ResumeMismatch, match=r"nersemble_005 was built with light_jobs\.specular not recorded.*; specular\.\S+ not recorded"):
        check_resume(tmp_path, ["nersemble_005"], covered)
    (tmp_path / "nersemble_006").mkdir()
    (tmp_path / "nersemble_006" / RECORD_NAME).write_text("{not json")
    with pytest.raises(ResumeMismatch, match="nersemble_006's record"):
        check_resume(tmp_path, ["nersemble_006"], covered)


@pytest.mark.mitsuba
def test_build_release_refuses_to_resume_over_a_subject_built_with_other_options(tmp_path):
    """Through ``build_release``: a subject published under ``refine_spread_region="skin"`` is refused before
    anything is converted (before: skipped as done, the release silently mixing the two); under the same options
    it is skipped."""
    from nersemble_scan.synth import SynthConfig, write_fixture

    root = tmp_path / "fix"
    write_fixture(root, SynthConfig(subjects=1, image_height_px=32, texture_size_px=64, spp=1, lightings=("sunrise",)))
    rel = tmp_path / "rel"
    cfg = BuildConfig(texture_size_px=64, landmark_detector=None)
    skin = replace(cfg, specular_config=replace(SpecularConfig(), refine_spread_region="skin"))
    _publish(rel, "nersemble_001", config_record(skin))
    with pytest.raises(ResumeMismatch, match="nersemble_001 was built with specular.refine_spread_region 'skin'"):
        build_release(root, root / "geometry", rel, cfg, SelectionConfig(), progress=False, package=False)
    res = build_release(root, root / "geometry", rel, skin, SelectionConfig(), progress=False, package=False)
    assert res.skipped == 1 and res.produced == 0


def test_resume_compares_the_build_options_that_were_not_recorded_before(tmp_path):
    """review17: the light fit, texture format, sizes, prefilter, delighter and landmark detector were not in the
    record's config, so a rerun with any of them changed skipped the published subjects as done."""
    base = BuildConfig(texture_size_px=64)
    _publish(tmp_path, "nersemble_001", config_record(base))
    for kw in (
        dict(light_fit="sh"),
        dict(texture_format="png"),
        dict(output_size_px=128),
        dict(analysis_size_px=32),
        dict(analysis_prefilter=False),
        dict(delighter="folder"),
        dict(delighter_path="/x"),
        dict(landmark_detector=None),
    ):
        (name,) = kw
        with pytest.raises(ResumeMismatch, match=f"nersemble_001 was built with {name} "):
            check_resume(tmp_path, ["nersemble_001"], replace(base, **kw))


def test_an_older_record_compares_on_the_top_level_fields_it_holds(tmp_path):
    """An older record's config lacks the light fit, delighter, sizes and texture format, but its top-level fields
    hold what it was built with: compared as those effective values (a changed one is named), not as "not
    recorded"."""
    from nersemble_scan.release import config_differences, recorded_config

    cfg = BuildConfig(texture_size_px=64, analysis_size_px=32)
    config = config_record(cfg)
    for key in ("light_fit", "delighter", "output_size_px", "analysis_size_px", "texture_format"):
        del config[key]
    record = {
        "scan_id": "nersemble_001",
        "config": config,
        "light": {"model": "env"},
        "delighter": "none",
        "map_size_px": 64,
        "analysis_size_px": 32,
        "files": {"diffuse_albedo.exr": "0"},
    }
    assert config_differences(*recorded_config(record, cfg)) == []
    record["light"]["model"] = "sh"
    diffs = config_differences(*recorded_config(record, cfg))
    assert diffs[0] == "light_fit 'sh' (this build: 'env')"
    # the normals mode the sh build gave (auto is flat without the env fit; its normal_detail options then left out)
    assert diffs[1] == "normals 'flat' (this build: 'auto')"
    # and the options of the env fit's stages, which an sh build does not run (its record's are not compared)
    assert len(diffs) > 2 and all(d.startswith(("light_jobs.", "specular.")) and " not recorded " in d
                                  for d in diffs[2:])  # fmt: skip


def test_resume_treats_a_nan_option_as_the_same_option(tmp_path):
    """review17: NaN != NaN, so a build with any NaN option refused to resume over its own subjects."""
    cfg = BuildConfig(texture_size_px=64, specular_config=replace(SpecularConfig(), regional_robust_c=math.nan))
    _publish(tmp_path, "nersemble_001", config_record(cfg))
    check_resume(tmp_path, ["nersemble_001"], cfg)


def test_resume_refuses_a_subject_published_from_another_sequence_or_frame(tmp_path):
    cfg = BuildConfig(texture_size_px=64)
    (tmp_path / "nersemble_001").mkdir()
    record = {"scan_id": "nersemble_001", "sequence": "EXP-1", "frame": 10, "config": config_record(cfg)}
    (tmp_path / "nersemble_001" / RECORD_NAME).write_text(json.dumps(record))
    check_resume(tmp_path, ["nersemble_001"], cfg, {"nersemble_001": ("EXP-1", 10)})
    with pytest.raises(ResumeMismatch, match="nersemble_001 was built with sequence/frame 'EXP-1' 10 .*'EXP-1' 20"):
        check_resume(tmp_path, ["nersemble_001"], cfg, {"nersemble_001": ("EXP-1", 20)})


def test_a_refused_resume_leaves_the_selection_as_it_was(tmp_path, monkeypatch):
    """review17: the selection was written before the resume check, so a refused rerun had already replaced
    selection.parquet."""
    import nersemble_scan.release as R
    from nersemble_scan.select import Selection

    cfg = BuildConfig(texture_size_px=64)
    skin = replace(cfg, specular_config=replace(SpecularConfig(), refine_spread_region="skin"))
    _publish(tmp_path, "nersemble_001", config_record(skin))
    (tmp_path / R.SELECTION_NAME).write_bytes(b"the earlier selection")
    rows = [Selection(pid=1, selected=True, reason="ok", sequence="EXP-1", frame=0)]
    monkeypatch.setattr(R, "select_subjects", lambda *a, **k: rows)
    with pytest.raises(ResumeMismatch, match="nersemble_001"):
        build_release(tmp_path / "src", tmp_path / "geo", tmp_path, cfg, SelectionConfig(), progress=False)
    assert (tmp_path / R.SELECTION_NAME).read_bytes() == b"the earlier selection"


def test_packaging_refuses_subjects_built_with_different_options(tmp_path):
    """Two shards run with different options each resume fine on their own; packaging names both subjects."""
    from nersemble_scan.release import package_release

    cfg = BuildConfig(texture_size_px=64)
    _publish(tmp_path, "nersemble_001", config_record(cfg))
    _publish(tmp_path, "nersemble_002", config_record(replace(cfg, light_fit="sh")))
    with pytest.raises(ValueError, match="nersemble_002 was built with light_fit 'sh' \\(nersemble_001: 'env'\\)"):
        package_release(tmp_path)


def test_resume_compares_option_values_not_their_json_text(tmp_path):
    """review19: values compared as JSON text made ``1`` (a release built through the API with an int) differ from
    ``1.0`` (the CLI's float) and ``True`` from ``1``; they are the same option value, NaN inside a list too, while
    another value is still refused."""
    cfg = BuildConfig(texture_size_px=64, white_level=1.0, analysis_prefilter=True)
    record = config_record(cfg)
    record["white_level"], record["analysis_prefilter"] = 1, 1
    _publish(tmp_path, "nersemble_001", record)
    check_resume(tmp_path, ["nersemble_001"], cfg)
    assert config_differences({"x": [1.0, math.nan]}, {"x": [1, math.nan]}) == []
    assert config_differences({**record, "white_level": 2}, config_record(cfg)) == ["white_level 2 (this build: 1.0)"]


def test_light_jobs_the_build_ignores_are_not_recorded_or_compared():
    """review19: the light jobs are read by the env fit only (the specular job's by the specular stage only); a
    build with ``--light-fit sh|none`` (or ``--specular none``) given other jobs ran the same stages as one without,
    so its record does not hold them and a resume without them is not refused; with the env fit they still are."""
    from nersemble_scan.release import LightJobs

    refl, lamb = LightJobs.every("reflection"), LightJobs("auto", "lambertian")
    for fit in ("sh", "none"):
        assert "light_jobs" not in config_record(BuildConfig(light_fit=fit, light_jobs=refl))
        assert config_differences(config_record(BuildConfig(light_fit=fit, light_jobs=refl)),
                                  config_record(BuildConfig(light_fit=fit))) == []  # fmt: skip
    no_spec = BuildConfig(specular="none", light_jobs=lamb)
    assert config_differences(config_record(no_spec), config_record(replace(no_spec, light_jobs=LightJobs()))) == []
    assert config_differences(config_record(BuildConfig(light_jobs=lamb)), config_record(BuildConfig())) == [
        "light_jobs.specular 'lambertian' (this build: 'reflection')"]


def test_options_of_stages_the_build_skips_are_not_recorded_or_compared():
    """tidy20: the specular stage runs only on the env fit (``estimate_specular`` writes the default map without
    one) and ``auto_share`` is read only by the auto albedo light, yet both were recorded whenever set, so an option
    the build ignored refused a resume; where the stage runs they still are compared."""
    from nersemble_scan.release import LightJobs

    other_spec = SpecularConfig(refine_spread_region="skin")
    for fit in ("sh", "none"):
        cfg = BuildConfig(light_fit=fit)
        assert cfg.specular == "estimate" and "specular" not in config_record(cfg)
        assert config_differences(config_record(replace(cfg, specular_config=other_spec)), config_record(cfg)) == []
    lamb = BuildConfig(light_jobs=LightJobs("lambertian", "reflection", 0.5))
    assert "auto_share" not in config_record(lamb)["light_jobs"]
    assert config_differences(config_record(lamb), config_record(replace(lamb, light_jobs=LightJobs("lambertian")))) == []
    # the stages that run: still compared
    env = BuildConfig()
    assert config_differences(config_record(replace(env, specular_config=other_spec)), config_record(env)) == [
        "specular.refine_spread_region 'skin' (this build: 'covered')"]
    assert config_differences(config_record(replace(env, light_jobs=LightJobs(auto_share=0.5))), config_record(env)) == [
        "light_jobs.auto_share 0.5 (this build: 0.3)"]


def test_a_record_holding_options_of_stages_its_build_skipped_resumes(tmp_path):
    """tidy20: a subject built before the skipped stages' options were dropped from the record (``specular`` with
    ``--light-fit sh|none``, ``auto_share`` with another albedo light, the light jobs without the env fit or the
    specular stage: light20's record) holds them; its own options say the stage did not run, so they are ignored,
    not read as options this build does not set. A record whose stage ran is still refused."""
    from dataclasses import asdict

    from nersemble_scan.release import LightJobs

    sh = BuildConfig(texture_size_px=64, light_fit="sh")
    old = config_record(sh)
    old["specular"] = asdict(SpecularConfig(refine_spread_region="skin"))
    old["light_jobs"] = asdict(LightJobs())  # light20 recorded them with any light fit
    _publish(tmp_path, "nersemble_001", old)
    check_resume(tmp_path, ["nersemble_001"], sh)
    lamb = BuildConfig(texture_size_px=64, specular="none", light_jobs=LightJobs("lambertian"))
    old = config_record(lamb)
    old["light_jobs"] = asdict(replace(lamb.light_jobs, auto_share=0.5))  # light20: the specular job's too
    _publish(tmp_path, "nersemble_002", old)
    check_resume(tmp_path, ["nersemble_002"], lamb)
    # an older record's light fit from its top-level fields (not in its config): ignored as well
    del old["light_fit"], old["light_jobs"]
    old["specular"] = asdict(SpecularConfig())
    (tmp_path / "nersemble_003").mkdir()
    (tmp_path / "nersemble_003" / RECORD_NAME).write_text(json.dumps({"scan_id": "nersemble_003", "config": old,
                                                                      "light": {"model": "none"}}))
    check_resume(tmp_path, ["nersemble_003"], replace(lamb, light_fit="none"))
    # the env fit ran the specular stage and the auto rule: their options are this build's to compare
    env = BuildConfig(texture_size_px=64)
    _publish(tmp_path, "nersemble_004", config_record(replace(env, light_jobs=LightJobs(auto_share=0.5))))
    with pytest.raises(ResumeMismatch, match=r"nersemble_004 was built with light_jobs\.auto_share 0\.5 \(this build: 0\.3\) — "):
        check_resume(tmp_path, ["nersemble_004"], env)
    _publish(tmp_path, "nersemble_005", config_record(env))
    with pytest.raises(ResumeMismatch, match=r"nersemble_005 was built with light_fit 'env' .*; light_jobs\.albedo 'auto' \(this build: not set\)"):
        check_resume(tmp_path, ["nersemble_005"], replace(env, light_fit="sh"))
