"""`nersemble-scan synth` writes the official v1 and v2 layouts with a realistic rig; the readers take both back."""

from __future__ import annotations

import json
import math

import numpy as np
import pytest

from nersemble_scan import reader
from nersemble_scan.geometry import face_frame, load_subject_mesh
from nersemble_scan.release import facing_serial
from nersemble_scan.select import SelectionConfig, select_subjects
from nersemble_scan.synth import SynthConfig, write_fixture
from renderers.camera import project_points

pytestmark = [pytest.mark.mitsuba]

TINY = dict(subjects=1, image_height_px=64, texture_size_px=32, mesh_resolution=40, spp=4, lightings=("sunrise",),
            missing_views=(2,))


@pytest.fixture(scope="module")
def fixtures(tmp_path_factory):
    out = {}
    for layout in ("v2", "v1"):
        root = tmp_path_factory.mktemp(f"syn_{layout}")
        write_fixture(root, SynthConfig(layout=layout, **TINY))
        out[layout] = root
    return out


def test_official_files_and_partial_download(fixtures):
    v2, v1 = fixtures["v2"], fixtures["v1"]
    assert (v2 / "001" / "calibration" / "camera_params.json").is_file()
    assert (v2 / "001" / "sequences" / "EXP-1-head" / "images" / "cam_222200036.mp4").is_file()
    assert (v2 / "001" / "sequences" / "BACKGROUND" / "image_222200036.jpg").is_file()
    assert (v1 / "001" / "camera_params.json").is_file()
    assert (v1 / "001" / "sequences" / "EXP-1-head" / "frame_00000" / "images-2x" / "cam_222200036.png").is_file()
    assert (v1 / "001" / "annotations" / "EXP-1-head" / "color_correction" / "222200036.npy").is_file()
    ccm = json.loads((v2 / "001" / "calibration" / "color_calibration.json").read_text())
    assert np.asarray(ccm["222200036"]).shape == (3, 7)
    assert [reader.participant_layout(v2, 1), reader.participant_layout(v1, 1)] == ["v2", "v1"]
    for root in (v2, v1):
        row = select_subjects(root, SelectionConfig())[0]
        assert row.selected and row.sequence == "EXP-1-head"  # BACKGROUND is never chosen
        assert len(row.available_serials()) == 14 and len(row.views_missing.split(",")) == 2


def test_v1_and_v2_read_back_the_same_linear_image(fixtures):
    """Both layouts hold the same render under different camera colour responses and codecs (v2: response matrix,
    H.264 4:2:0, Cheung CCM in linear RGB; v1: sRGB affine, PNG): after each official correction they agree."""
    cams2 = reader.read_cameras(fixtures["v2"], 1, "EXP-1-head")
    cams1 = reader.read_cameras(fixtures["v1"], 1, "EXP-1-head")
    s2 = reader.open_sequence(fixtures["v2"], 1, "EXP-1-head")
    s1 = reader.open_sequence(fixtures["v1"], 1, "EXP-1-head")
    for serial in ("222200037", "222200046"):
        a, b = reader.read_frame(s2, 0, cams2[serial]), reader.read_frame(s1, 0, cams1[serial])
        assert np.allclose(cams2[serial].world_to_camera, cams1[serial].world_to_camera)
        raw = reader.srgb_decode(reader.decode_video_frame(reader.frame_path(s2, 0, serial), 0) / 255.0)
        lit = b.mean(-1) > 0.05
        # channel means (codec noise averages out), relative to their mean: PyAV's RGB -> yuv420p -> RGB round trip
        # darkens every channel by about 2 codes (~3 % linear), the same in all channels
        ratio, ratio_raw = a[lit].mean(0) / b[lit].mean(0), raw[lit].mean(0) / b[lit].mean(0)
        err, err_raw = np.abs(ratio / ratio.mean() - 1).max(), np.abs(ratio_raw / ratio_raw.mean() - 1).max()
        assert err < 0.012 and err < 0.5 * err_raw  # the corrections undo the (different) camera responses
        assert abs(ratio.mean() - 1) < 0.04
        assert np.abs(a - b)[lit].mean() < 0.02  # per pixel: H.264 4:2:0 at 44 px wide vs 8-bit PNG


def test_rig_geometry_and_landmark_face_frame(fixtures):
    root = fixtures["v2"]
    truth = json.loads((root / "ground_truth" / "001" / "lighting.json").read_text())
    h2w = np.asarray(truth["head_to_world"])
    mesh = load_subject_mesh(root / "geometry" / "001.obj")
    lm = np.zeros((int(mesh.source_vertex_ids.max()) + 1, 3))
    lm[mesh.source_vertex_ids] = mesh.vertices_m
    lm = lm[mesh.landmarks68]
    w2s = face_frame(lm, mesh.vertices_m)
    centre = -w2s[:3, :3].T @ w2s[:3, 3]
    assert np.linalg.norm(centre) > 0.25  # the world origin is away from the head
    r = w2s[:3, :3] @ h2w[:3, :3]  # head frame -> scan frame: the face frame undoes the world's rotation
    assert math.degrees(math.acos(np.clip(r[0, 0], -1, 1))) < 2.0  # eye to eye = the head's +X
    tilt = math.degrees(math.acos(np.clip(r[2, 2], -1, 1)))
    # mouth-to-eyes up: tilted a little by the face's profile (mouth ahead of the eyes): 10.3° from the head's
    # designed landmarks, and the vertex ids of this 40-row mesh (the corners nearest them) move it by about 1°
    assert tilt < 12.0
    cams = reader.read_cameras(root, 1)
    pitches = {}
    for s, c in cams.items():
        d = h2w[:3, :3].T @ (c.centre_m - centre)  # in the head's own frame
        pitches[s] = math.degrees(math.asin(d[1] / np.linalg.norm(d)))
        assert 0.9 < np.linalg.norm(d) < 1.1  # about 1 m away
        xy, z = project_points(c.K_for(132, 192), c.world_to_camera, lm)
        assert np.all(z > 0) and np.all((xy >= 0) & (xy < [132, 192]))  # every camera frames the face
    upper = [p for s, p in pitches.items() if s in reader.SERIALS[:8]]
    lower = [p for s, p in pitches.items() if s in reader.SERIALS[8:]]
    assert max(abs(p - np.median(upper)) for p in upper) < 1.0 and np.median(upper) > np.median(lower) + 25.0
    frontal = facing_serial(cams, centre, w2s[2, :3])
    assert frontal in (reader.SERIALS[3], reader.SERIALS[4])  # the two middle cameras of the upper row


def test_skin_fixture_specular_lobe_obeys_the_furnace_bound():
    """``material="skin"`` renders the head's GGX lobe: under a constant environment of radiance L the diffuse term
    leaves ρL whatever the normals (so the skin render minus the Lambertian render is the specular term alone), and
    a lobe without Fresnel growth reflects at most k_s·L and, at roughness 0.35 seen near normal incidence, most of
    it (directional albedo of GGX + Smith at α = 0.12 is > 0.8 up to 60°). The T-zone (higher map) is brighter."""
    from dataclasses import replace

    from nersemble_scan.synth import UNIFORM_RADIANCE, image_size, render_rig, rig, truth_scan
    from renderers.synth_scan import synth_head

    cfg = SynthConfig(material="skin", specular_f0=0.08)
    head = truth_scan(synth_head(0, 64, 48), cfg)
    const = replace(head, specular_albedo=np.ones_like(head.specular_albedo))  # k_s = 0.08 everywhere
    w, h = image_size(64)
    centre = 0.5 * (head.vertices_m.min(0) + head.vertices_m.max(0))
    cams = [rig(h, 1.0, centre)[3]]  # a near-frontal upper camera
    skin, lamb = (render_rig(const, cams, w, h, None, None, UNIFORM_RADIANCE, 64, 1, m)[0]
                  for m in ("skin", "lambertian"))
    spec = (skin - lamb).mean(axis=2) / UNIFORM_RADIANCE
    face = lamb.mean(axis=2) > 0.05 * UNIFORM_RADIANCE
    centre_px = np.zeros_like(face)
    centre_px[h // 4: 3 * h // 4, w // 4: 3 * w // 4] = True  # the face, seen head-on
    vals = spec[face & centre_px]
    assert 0.8 * 0.08 < float(np.median(vals)) <= 0.08 * 1.02
    assert 0.8 * 0.08 < float(vals.mean()) <= 0.08 * 1.02
    truth_img = render_rig(head, cams, w, h, None, None, UNIFORM_RADIANCE, 64, 1, "skin")[0]
    ratio = float(np.median(((truth_img - lamb).mean(axis=2) / UNIFORM_RADIANCE)[face & centre_px])) / 0.08
    assert 0.6 < ratio < 1.0  # the map (0.6–1.0 on the face) scales the lobe


@pytest.mark.parametrize("args", [["--roughness", "0"], ["--roughness", "nan"], ["--specular-f0", "-0.1"],
                                  ["--subsurface-blur", "-1"], ["--material", "velvet"]])
def test_synth_material_options_are_checked(args, tmp_path, capsys):
    """A bad material option is refused while the command line is read: one ERROR line naming it, exit 2, nothing
    written."""
    from nersemble_scan.cli import main

    out = tmp_path / "fx"
    assert main(["synth", "--out", str(out), *args]) == 2
    err = capsys.readouterr().err
    assert args[0] in err and "ERROR" in err and not out.exists()


def test_synth_renders_exactly_the_spp_asked():
    """Issue 21: the fixture's sensors took ``ldsampler`` at ``spp`` rounded up to a power of 4, so ``spp=1`` rendered
    4 samples and 32 rendered 64. Read back from the loaded sensor's sampler, and seen in the pixels: a 1-spp render
    is not the 4-spp one (it was, bit for bit) and is further from a 256-spp reference (Monte Carlo noise ∝ 1/√spp)."""
    from dataclasses import replace

    from nersemble_scan.synth import UNIFORM_RADIANCE, _sensor, image_size, render_rig, rig, sampler_spp, truth_scan
    from renderers.mitsuba_backend import sampler_dict
    from renderers.mitsuba_variant import mitsuba
    from renderers.synth_scan import synth_head

    mi = mitsuba()
    _, k, w2c = rig(32)[3]
    for spp in (1, 2, 8, 32, 64):
        sensor = mi.load_dict(_sensor(mi, k, w2c, 16, 24, sampler_dict(spp)))
        assert int(sensor.sampler().sample_count()) == spp == sampler_spp(spp)
    head = truth_scan(synth_head(0, 32, 24), replace(SynthConfig(), texture_size_px=32, mesh_resolution=24))
    w, h = image_size(32)
    cams = [rig(h, 1.0, 0.5 * (head.vertices_m.min(0) + head.vertices_m.max(0)))[3]]
    one, four, ref = (render_rig(head, cams, w, h, None, None, UNIFORM_RADIANCE, spp, 1)[0] for spp in (1, 4, 256))
    assert not np.array_equal(one, four)
    err = [float(np.mean((img - ref) ** 2)) for img in (one, four)]
    assert err[0] > 2.0 * err[1]  # 4x the samples: ~1/4 the variance (1.5x for ldsampler's stratification alone)


def test_render_rig_warns_once_for_a_count_no_stratified_sampler_keeps(caplog):
    """review18 of edge21: ``render_rig`` made a ``sampler_dict`` per camera and one more for its read-back, so a count
    only the independent sampler keeps (5) logged its warning once per camera plus once (17 times for the fixture's
    16 cameras); now once per rig, and every camera still renders (the count read back is the one asked)."""
    import logging
    from dataclasses import replace

    from nersemble_scan.synth import UNIFORM_RADIANCE, image_size, render_rig, rig, truth_scan
    from renderers.synth_scan import synth_head

    head = truth_scan(synth_head(0, 16, 24), replace(SynthConfig(), texture_size_px=16, mesh_resolution=24))
    w, h = image_size(16)
    cams = rig(h, 1.0, 0.5 * (head.vertices_m.min(0) + head.vertices_m.max(0)))[:3]
    with caplog.at_level(logging.WARNING, logger="renderers.mitsuba_backend"):
        images = render_rig(head, cams, w, h, None, None, UNIFORM_RADIANCE, 5, 1)
    warned = [r for r in caplog.records if "no stratified Mitsuba sampler keeps" in r.getMessage()]
    assert len(warned) == 1, [r.getMessage() for r in warned]
    assert len(images) == 3 and all(np.isfinite(img).all() and img.max() > 0 for img in images)
