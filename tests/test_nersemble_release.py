"""End to end on the synthetic NeRSemble fixture: build, accuracy against ground truth, verify, load."""

from __future__ import annotations

import json
import shutil

import numpy as np
import pytest

from manifests import read_table
from manifests.imageio import read_exr, read_png, srgb_encode
from nersemble_scan.cli import main
from nersemble_scan.release import BuildConfig, build_release, verify_release
from nersemble_scan.select import SelectionConfig
from nersemble_scan.synth import SynthConfig, write_fixture
from nersemble_scan.truth import score_scan
from renderers.exchange.obj import read_obj
from renderers.scan import load_scan

pytestmark = [pytest.mark.mitsuba, pytest.mark.slow]


UNIFORM, SUNRISE, COURTYARD = "EXP-1-head", "EXP-2-eyes", "EXP-3-cheeks+nose"  # lit by the fixture's lightings in order


@pytest.fixture(scope="module")
def fixture_root(tmp_path_factory):
    root = tmp_path_factory.mktemp("nersemble")
    # spp 64: the fixture its figures were set on (it asked for 32, which rendered 64 until issue 21's exact spp)
    write_fixture(root, SynthConfig(subjects=2, image_height_px=192, texture_size_px=256, spp=64, material="lambertian",
                                    lightings=("uniform", "sunrise", "courtyard")))
    return root


@pytest.fixture(scope="module")
def uniform_release(fixture_root, tmp_path_factory):
    out = tmp_path_factory.mktemp("rel_uniform")
    rc = main(["-q", "build", "--nersemble", str(fixture_root), "--geometry", str(fixture_root / "geometry"),
               "--out", str(out), "--sequence", UNIFORM, "--texture-size", "256", "--light-fit", "none"])
    assert rc == 0
    return out


def test_uniform_light_without_delighting(uniform_release, fixture_root):
    assert verify_release(uniform_release) == []
    table = read_table(uniform_release / "manifest.parquet")
    assert table.column("subject").to_pylist() == [1, 2]
    assert table.column("meta_gender").to_pylist() == ["synthetic"] * 2  # from metadata_participants.csv
    for pid in (1, 2):
        scan = load_scan(uniform_release / f"nersemble_{pid:03d}")
        assert scan.landmarks68_vertex_ids is not None and scan.diffuse_albedo.shape == (256, 256, 3)
        assert scan.landmarks68_surface is None  # from the geometry's landmarks.json (vertex ids): kept as such
        record = json.loads((uniform_release / f"nersemble_{pid:03d}" / "nersemble_scan.json").read_text())
        assert "light_jobs" not in record["config"]  # --light-fit none: no light job reads a light (review19)
        assert "specular" not in record["config"]  # no env fit: the default specular map, its options unread (tidy20)
        sc = score_scan(uniform_release / f"nersemble_{pid:03d}", fixture_root, pid)
        print(f"uniform/none subject {pid}: {sc}")
        assert sc["skin_texels"] > 5000
        assert sc["psnr_skin_db"] >= 30.0
        assert sc["ratio_spread"] < 0.08  # uniform light: the fused radiance is the albedo up to one scale


@pytest.mark.parametrize(("sequence", "skin_db"), [(UNIFORM, 40.0), (COURTYARD, 36.0)])
def test_env_fit_under_uniform_and_courtyard_light(fixture_root, tmp_path, sequence, skin_db):
    """The issue's skin figures for the other two lightings at the fixture's 192 px: uniform ≥ 40 dB (the fit must
    not take the skin's low-frequency albedo variation for light), courtyard ≥ 36 dB (a broad sky)."""
    res = build_release(fixture_root, fixture_root / "geometry", tmp_path / "rel",
                        BuildConfig(texture_size_px=256, light_fit="env", specular="none"),  # the light fit's figures
                        SelectionConfig(sequence=sequence, include=(1,)), progress=False)
    assert res.produced == 1
    sc = score_scan(tmp_path / "rel" / "nersemble_001", fixture_root, 1)
    print(f"{sequence}/env: {sc}")
    assert sc["psnr_skin_db"] >= skin_db and sc["ratio_spread"] <= 0.10


def test_directional_light_env_fit_beats_sh(fixture_root, tmp_path):
    """A low sun from one side (sunrise): the visibility-aware fit recovers the albedo, the sun and its share of the
    light; the SH fit (no visibility, order 2) does worse. No fit is not built here: its albedo keeps the sun's
    shading, which the absolute spread bound (≤ 0.10) refuses with a wide margin (measured about 0.67 at 192 px)."""
    sel = SelectionConfig(sequence=SUNRISE, include=(1,))
    scores = {}
    for fit in ("env", "sh"):
        res = build_release(fixture_root, fixture_root / "geometry", tmp_path / fit,
                            BuildConfig(texture_size_px=256, light_fit=fit, specular="none"), sel, progress=False)
        assert res.produced == 1
        scores[fit] = score_scan(tmp_path / fit / "nersemble_001", fixture_root, 1)
        print(f"sunrise/{fit}: {scores[fit]}")
    env = scores["env"]
    assert env["psnr_skin_db"] >= 33.0 and env["psnr_covered_db"] >= 30.0  # the figures at 192 px
    assert env["psnr_skin_db"] > scores["sh"]["psnr_skin_db"]  # low-contrast skin: the spread is the sharper figure
    assert env["ratio_spread"] <= 0.10 and env["ratio_spread"] < 0.5 * scores["sh"]["ratio_spread"]
    assert env["sun_error_deg"] < 10.0
    assert env["sun_share_est"] == pytest.approx(env["sun_share_true"], rel=0.2)
    row = read_table(tmp_path / "env" / "manifest.parquet").to_pylist()[0]
    assert row["light_fit"] == "env" and 0.0 < row["data_residual_rel"] < 0.2
    assert row["views_missing"] == "" and row["n_views"] == 16
    for key in ("skin_at_bounds_frac", "skin_shadow_frac", "quality_flagged", "quality_reasons"):
        assert key in row
    preview = read_png(tmp_path / "env" / "nersemble_001" / "diffuse_albedo_preview.png")
    exr = read_exr(tmp_path / "env" / "nersemble_001" / "diffuse_albedo.exr")  # unclipped; the PNG is a preview
    assert np.allclose(preview, srgb_encode(np.clip(exr, 0, 1)), atol=1 / 255 + 1e-6)
    assert verify_release(tmp_path / "env") == []


def test_texture_above_the_analysis_size_is_fused_at_its_size_and_meets_the_figures(fixture_root, tmp_path):
    """--texture-size above --analysis-size: the light is fitted on the smaller fusion, the albedo fused from the
    views at the texture's size and divided by the irradiance at its own texels (release.fine_albedo); the sunrise
    figures hold (skin ≥ 33 dB, spread ≤ 0.10) and the record says which size did what."""
    res = build_release(fixture_root, fixture_root / "geometry", tmp_path / "rel",
                        BuildConfig(texture_size_px=256, analysis_size_px=128, light_fit="env", specular="none"),
                        SelectionConfig(sequence=SUNRISE, include=(1,)), progress=False)  # fmt: skip
    assert res.produced == 1
    d = tmp_path / "rel" / "nersemble_001"
    record = json.loads((d / "nersemble_scan.json").read_text())
    assert (record["texture_size_px"], record["analysis_size_px"], record["upsampler"]) == (256, 128, "none")
    assert read_exr(d / "diffuse_albedo.exr").shape[:2] == (256, 256)
    assert read_png(d / "coverage.png").shape[:2] == (256, 256)
    sc = score_scan(d, fixture_root, 1)
    print(f"sunrise/env at 256² on a 128² analysis: {sc}")
    assert sc["psnr_skin_db"] >= 33.0 and sc["ratio_spread"] <= 0.10
    assert verify_release(tmp_path / "rel") == []


def test_normal_detail_estimate_is_written_with_confidence_and_flat_off_the_skin(fixture_root, tmp_path):
    """``--normals estimate`` on the Lambertian fixture (true normal map flat): the map is a valid tangent-space
    map, flat with confidence 0 off the release's skin mask, with ``normal_confidence.png`` beside it;
    the false detail albedo texture leaves on the flat truth stays small (median under 1.5° on skin)."""
    rel = tmp_path / "rel"
    rc = main(["-q", "build", "--nersemble", str(fixture_root), "--geometry", str(fixture_root / "geometry"),
               "--out", str(rel), "--sequence", SUNRISE, "--subjects", "1", "--texture-size", "128",
               "--normals", "estimate"])
    assert rc == 0 and verify_release(rel) == []
    d = rel / "nersemble_001"
    scan = load_scan(d)
    conf = read_png(d / "normal_confidence.png")
    assert conf.shape == (128, 128) and conf.max() > 0.5
    assert np.allclose(np.linalg.norm(scan.normal_map, axis=-1), 1.0, atol=1e-3)
    tilt = np.degrees(np.arccos(np.clip(scan.normal_map[..., 2], -1.0, 1.0)))
    off_skin = scan.skin_mask <= 0.5  # the release's own skin mask: the estimate's domain is inside it
    assert tilt[off_skin].max() < 1e-3 and conf[off_skin].max() == 0 and tilt[conf > 0].max() > 0.1
    record = json.loads((d / "nersemble_scan.json").read_text())
    assert record["maps"]["normal"].startswith("estimated") and record["config"]["normals"] == "estimate"
    false_detail = float(np.median(tilt[~off_skin & (conf > 0)]))  # the truth is flat: every tilt is an error
    print(f"sunrise/env/normals estimate: median false tilt on skin {false_detail:.2f}°")
    assert false_detail < 1.5
    sc = score_scan(d, fixture_root, 1)  # a release at 128² against the fixture's 256² truth: resampled, not refused
    print(f"sunrise/env at 128²: skin {sc['psnr_skin_db']:.2f} dB, spread {sc['ratio_spread']:.3f}")
    assert sc["psnr_skin_db"] > 30.0 and sc["ratio_spread"] < 0.15


def test_verify_catches_a_bad_file(uniform_release, tmp_path):
    rel = tmp_path / "rel"
    shutil.copytree(uniform_release, rel)
    assert main(["verify", str(rel)]) == 0
    png = rel / "nersemble_002" / "diffuse_albedo_preview.png"
    data = bytearray(png.read_bytes())
    data[-20] ^= 0xFF
    png.write_bytes(bytes(data))
    problems = verify_release(rel)
    assert any("nersemble_002/diffuse_albedo_preview.png: sha256 differs" in p for p in problems)
    (rel / "nersemble_001" / "stray.txt").write_text("x")
    assert any("stray.txt: not listed" in p for p in verify_release(rel))
    (rel / "nersemble_001" / "mesh.obj").unlink()
    problems = verify_release(rel)
    assert any("nersemble_001: does not load" in p for p in problems)
    assert main(["verify", str(rel)]) == 1


def test_build_is_resumable(uniform_release, fixture_root):
    record = (uniform_release / "nersemble_001" / "nersemble_scan.json").read_bytes()
    res = build_release(fixture_root, fixture_root / "geometry", uniform_release,
                        BuildConfig(texture_size_px=256, light_fit="none"), SelectionConfig(sequence=UNIFORM),
                        progress=False)
    assert res.skipped == 2 and res.produced == 0
    assert (uniform_release / "nersemble_001" / "nersemble_scan.json").read_bytes() == record
    assert verify_release(uniform_release) == []


def test_sharded_build_then_package_matches(nersemble_two, tmp_path):
    """Plumbing, so on conftest's tiny two-participant capture (read-only; 32² textures, no light fit): two shards
    then ``package`` give the release one whole build gives, byte for byte."""
    args = ["-q", "build", "--nersemble", str(nersemble_two), "--geometry", str(nersemble_two / "geometry"),
            "--sequence", UNIFORM, "--texture-size", "32", "--light-fit", "none"]
    whole, rel = tmp_path / "whole", tmp_path / "sharded"
    assert main(args + ["--out", str(whole)]) == 0
    # every build's record holds the landmark detector: the same one, the same bytes
    assert main(args + ["--out", str(rel), "--shard", "1/2"]) == 0
    assert sorted(p.name for p in rel.glob("nersemble_*")) == ["nersemble_002"]
    assert not (rel / "manifest.parquet").exists()  # a shard does not package
    assert main(args + ["--out", str(rel), "--shard", "0/2"]) == 0
    assert main(["-q", "package", str(rel), "--nersemble", str(nersemble_two)]) == 0
    assert verify_release(rel) == []
    a = read_table(rel / "manifest.parquet").to_pylist()
    b = read_table(whole / "manifest.parquet").to_pylist()
    assert len(a) == 2 and [r["files_json"] for r in a] == [r["files_json"] for r in b]  # deterministic: same bytes


def test_landmarks_detected_and_lifted_when_the_mesh_has_none(fixture_root, tmp_path):
    """A stand-in detector sees the head's true landmarks (its designed points on the triangles, not vertices); the
    release keeps the ray hits as ``landmarks68_surface``, which lie closer to the truth than their nearest
    vertices (``landmarks68``), load and write back unchanged, and two builds give the same scan.json bytes."""
    from datagen.landmarks import register_detector, to_uint8_rgb
    from nersemble_scan import reader
    from nersemble_scan.select import frontal_serial
    from renderers.camera import project_points
    from renderers.scan import write_scan

    geom = tmp_path / "geometry"
    geom.mkdir()
    shutil.copy(fixture_root / "geometry" / "001.obj", geom / "001.obj")  # no landmarks.json
    gt_ids = np.array(json.loads((fixture_root / "geometry" / "001.landmarks.json").read_text()))
    cams = reader.read_cameras(fixture_root, 1, UNIFORM)
    src = reader.open_sequence(fixture_root, 1, UNIFORM)
    frames = {s: to_uint8_rgb(np.clip(srgb_encode(np.clip(reader.read_frame(src, 0, c), 0, 1)), 0, 1))
              for s, c in cams.items()}  # what the detector gets
    obj = read_obj(geom / "001.obj")
    positions = obj.positions
    truth = load_scan(fixture_root / "ground_truth" / "001" / "scan").landmarks68_surface  # on the same triangles
    true_m = truth.interpolate(positions, obj.face_v)  # world frame
    used = []

    class Projected:  # a stand-in detector: the true landmarks as seen by the camera the image came from
        name = "projected-truth"

        def detect(self, image):
            serial = min(frames, key=lambda s: np.abs(frames[s].astype(float) - image).mean())
            used.append(serial)
            cam = cams[serial]
            k = cam.K_for(image.shape[1], image.shape[0])
            return [project_points(k, cam.world_to_camera, true_m)[0]]

    register_detector("projected-truth", Projected)
    builds = []
    for name in ("rel", "again"):
        build_release(fixture_root, geom, tmp_path / name, BuildConfig(texture_size_px=64, light_fit="none",
                                                                       landmark_detector="projected-truth"),
                      SelectionConfig(sequence=UNIFORM, include=(1,)), progress=False)
        builds.append(tmp_path / name / "nersemble_001")
    out = builds[0]
    assert verify_release(tmp_path / "rel") == []
    assert (out / "scan.json").read_bytes() == (builds[1] / "scan.json").read_bytes()  # byte-deterministic
    scan = load_scan(out)
    assert scan.landmarks68_surface is not None
    same = scan.landmarks68_vertex_ids == gt_ids
    # inner landmarks (brows, nose, eyes, lips): the hit triangle's nearest vertex is the landmark's; jaw points
    # seen from the upper row (3 deg above) lie under the chin, where the ray meets the visible surface instead
    err_mm = 1000 * np.linalg.norm(positions[scan.landmarks68_vertex_ids] - positions[gt_ids], axis=1)
    print(f"lifted landmarks: {same.sum()}/68 exact, median error {np.median(err_mm):.2f} mm, max {err_mm.max():.1f} mm")
    assert same[17:].sum() >= 48
    assert err_mm.max() < 15.0  # hidden points (under the chin, the nose base) land on the nearest visible surface
    assert np.median(err_mm) < 1.0
    rec = json.loads((out / "nersemble_scan.json").read_text())
    # the surface points (in the scan frame) against the true points moved by the record's world -> scan
    to_scan = np.array(rec["geometry"]["world_to_scan"])
    true_scan = true_m @ to_scan[:3, :3].T + to_scan[:3, 3]
    surf_mm = 1000 * np.linalg.norm(scan.landmarks68_m - true_scan, axis=1)
    snapped = read_obj(out / "mesh.obj").positions[scan.landmarks68_vertex_ids]
    vert_mm = 1000 * np.linalg.norm(snapped - true_scan, axis=1)
    for name, e in (("surface points", surf_mm), ("nearest vertices", vert_mm)):
        print(f"{name}: median {np.median(e):.4f} mm, mean {np.mean(e):.3f}, max {e.max():.2f}; inner 17-67 median "
              f"{np.median(e[17:]):.4f}, max {e[17:].max():.3f}")
    # the inner points are seen: the hits are the true points (float32 rays), far below the vertex spacing, which
    # the nearest vertices are not (about 1 mm off in the median); a hidden jaw point is off either way
    assert np.median(surf_mm[17:]) < 0.01 and surf_mm[17:].max() < 0.5
    assert np.median(vert_mm[17:]) > 0.3  # so the vertex ids alone fail the line above
    assert np.mean(surf_mm) < 0.5 * np.mean(vert_mm)
    assert json.loads((out / "scan.json").read_text())["landmarks68_surface"] is not None
    write_scan(scan, tmp_path / "rewritten")  # read back and written again: the same landmark record
    assert (tmp_path / "rewritten" / "scan.json").read_bytes() == (out / "scan.json").read_bytes()
    assert "lifted" in rec["geometry"]["landmarks"] and "landmarks" in rec["geometry"]["scan_frame"]
    assert used[0] == frontal_serial(cams)  # first the rig's frontal camera, then the one the face looks at
    assert used[-1] in rec["geometry"]["landmarks"]


def test_relighting_score_sees_the_maps(uniform_release, fixture_root):
    """The relighting score (truth.relight_score) renders the release and the true head under a held-out map from a
    held-out view. The release with every true map swapped in is the true head (same mesh, same sampler seed): it
    must agree far beyond the noise, which checks the frames (head → world → scan) and the face region. This
    fixture is Lambertian, so the release's default specular (k_s 0.028) is a visible error under the studio key
    light, and swapping in the true (zero) specular map must buy several dB; its map error is reported as total."""
    from nersemble_scan.truth import RelightConfig, relight_score, truth_in_scan_frame, with_maps

    d = uniform_release / "nersemble_001"
    cfg = RelightConfig(height_px=96, spp=16, lights=("studio",), views_deg=((35.0, 0.0), (0.0, 70.0)))
    est, truth = load_scan(d), truth_in_scan_frame(d, fixture_root, 1)
    same = relight_score(d, fixture_root, 1, cfg, scan=with_maps(est, truth, ("diffuse", "specular", "normal")))
    assert same["image_psnr_min_db"] > 60.0 and same["specular_rel_err"] == 0.0
    default_spec = relight_score(d, fixture_root, 1, cfg, scan=with_maps(est, truth, ("diffuse",)))
    true_spec = relight_score(d, fixture_root, 1, cfg, scan=with_maps(est, truth, ("diffuse", "specular")))
    print(f"relight studio: default specular {default_spec['image_psnr_db']}, true {true_spec['image_psnr_db']}")
    assert true_spec["image_psnr_min_db"] > default_spec["image_psnr_min_db"] + 3.0
    assert default_spec["specular_rel_err"] > 1e3  # k_s 0.028 where the truth has none


def test_analysis_views_are_box_downsampled_by_the_texel_to_pixel_ratio():
    """The analysis fusion's views (release.analysis_view_factor, box_downsample): on a plane of known size the
    factor is floor(texel / pixel) from the layout's texel and the camera's pixel footprint; a box-downsampled
    linear ramp holds at each new pixel centre the ramp's value at the matching continuous coordinate of the
    original (the K' = diag(1/f, 1/f, 1) K convention), and the mean of every block."""
    from types import SimpleNamespace

    from nersemble_scan.release import analysis_view_factor, box_downsample

    side_m, n = 0.2, 100  # texels of 2 mm
    mesh = SimpleNamespace(vertices_m=np.array([[0, 0, 0], [side_m, 0, 0], [side_m, side_m, 0], [0, side_m, 0]], float),
                           faces=np.array([[0, 1, 2], [0, 2, 3]]), uvs=np.array([[0, 0], [1, 0], [1, 1], [0, 1]], float))
    centre = np.array([side_m / 2, side_m / 2, 0.0])
    for focal_px, want in ((1000.0, 2), (2000.0, 4), (400.0, 1)):  # pixel = 1 m / focal: 1 mm, 0.5 mm, 2.5 mm
        k = np.array([[focal_px, 0, 50.0], [0, focal_px, 50.0], [0, 0, 1]])
        cam = SimpleNamespace(centre_m=centre + [0, 0, 1.0], K_for=lambda w, h, k=k: k)
        assert analysis_view_factor(mesh, {"a": cam}, {"a": np.zeros((100, 100, 3))}, n) == want
    y, x = np.mgrid[0:12, 0:9] + 0.5  # pixel centres in continuous coordinates
    ramp = np.stack([0.3 * x + 0.1 * y, 2.0 - 0.05 * x, 0.7 * y], -1).astype(np.float32)
    small = box_downsample(ramp, 3)
    assert small.shape == (4, 3, 3)
    jy, jx = np.mgrid[0:4, 0:3] + 0.5
    xs, ys = 3 * jx, 3 * jy  # the new pixel centres in the original's coordinates
    np.testing.assert_allclose(small, np.stack([0.3 * xs + 0.1 * ys, 2.0 - 0.05 * xs, 0.7 * ys], -1), atol=1e-5)
    assert box_downsample(ramp, 1) is ramp
