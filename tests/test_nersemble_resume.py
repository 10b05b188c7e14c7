"""A resumed release build refuses published subjects built under other options (issue 20's ksmap20)."""

from __future__ import annotations

import json
from dataclasses import replace

import pytest

from nersemble_scan.release import (
    RECORD_NAME,
    BuildConfig,
    ResumeMismatch,
    build_release,
    check_resume,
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
    with pytest.raises(ResumeMismatch, match=r"nersemble_005 was built with specular\.\S+ not recorded"):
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
