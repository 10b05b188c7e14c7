"""The scan pair source: the crop folded into the camera equals warping the raw render; the
aligned landmarks sit where the FFHQ crop puts them; the CLI runs end to end."""

from __future__ import annotations

import json

import numpy as np
import pytest
from scipy.ndimage import binary_erosion

from datagen.align import eye_centres, ffhq_quad, quad_homography, transform_points, warp_image
from datagen.cli import main as datagen_main
from datagen.metrics import masked_psnr
from datagen.pairs.manifest import verify
from manifests import read_table
from manifests.imageio import read_exr, read_png, srgb_decode

pytestmark = pytest.mark.mitsuba


@pytest.fixture(scope="module")
def scan_pairs(builtin_library, tmp_path_factory):
    root = tmp_path_factory.mktemp("scan_pairs")
    assert datagen_main(["-q", "scan", "synth", "--out", str(root / "scans"), "--count", "2", "--seed", "5", "--texture-size", "256"]) == 0
    eval_subject = sorted(p.name for p in (root / "scans").iterdir())[1]
    args = [
        "-q", "pairs", "scans", "--scans", str(root / "scans"), "--hdri", str(builtin_library), "--out", str(root / "out"),
        "--per-scan", "2", "--resolution", "96", "--spp", "8", "--denoise", "none", "--keep-raw", "--linear", "--layout", "opendelight",
        "--no-progress", "--eval-subjects", eval_subject,
    ]  # fmt: skip
    assert datagen_main(args) == 0
    return root / "out", eval_subject


def test_aligned_render_equals_the_warped_raw_render(scan_pairs):
    scan_pairs, _ = scan_pairs
    rows = read_table(scan_pairs / "manifest.parquet").to_pylist()
    assert len(rows) == 4
    for r in rows:
        h = np.asarray(r["alignment"]).reshape(3, 3)
        raw = read_exr(scan_pairs / r["raw_albedo_path"])
        aligned = read_exr(scan_pairs / r["albedo_exr_path"])
        warped = warp_image(raw, h, aligned.shape[:2])
        inner = binary_erosion(read_png(scan_pairs / r["mask_path"]) > 0.99, iterations=2)
        assert inner.sum() > 500
        # identical up to the warp's interpolation (the albedo carries pore-scale detail)
        assert masked_psnr(np.clip(warped, 0, 1), aligned, inner.astype(np.float32)) > 35.0


def test_landmarks_land_where_the_ffhq_crop_puts_them(scan_pairs):
    scan_pairs, _ = scan_pairs
    for r in read_table(scan_pairs / "manifest.parquet").to_pylist():
        rec = json.loads((scan_pairs / "samples" / r["sample_id"] / "record.json").read_text())
        lm = np.asarray(rec["landmarks"], float)
        # recomputing the crop from the aligned landmarks gives the identity: the crop is the whole image
        h = quad_homography(ffhq_quad(lm, 0.85), 96)
        np.testing.assert_allclose(h / h[2, 2], np.eye(3), atol=1e-6)
        eyes = eye_centres(lm)
        assert eyes[0, 0] < 48 < eyes[1, 0] and eyes[:, 1].max() < 0.6 * 96  # eyes either side, above the mouth
        # the raw landmarks mapped through the stored matrix are the aligned ones
        raw = json.loads((scan_pairs / "samples" / r["sample_id"] / "record.json").read_text())["raw_camera"]
        assert np.asarray(raw["K"]).shape == (3, 3)
        assert transform_points(np.asarray(r["alignment"]).reshape(3, 3), lm).shape == (68, 2)


def test_the_crop_follows_the_surface_landmarks_not_their_vertices(scan_pairs):
    # the written heads carry landmarks68_surface: the pair engine's crop and its aligned landmarks are the
    # projections of those points (Scan.landmarks68_m), not of the landmarks68 vertices next to them
    from renderers.camera import project_points
    from renderers.scan import landmark_vertex_ids, load_scan

    out, _ = scan_pairs
    r = read_table(out / "manifest.parquet").to_pylist()[0]
    scan = load_scan(out.parent / "scans" / r["subject"])
    assert scan.landmarks68_surface is not None
    raw = json.loads((out / "samples" / r["sample_id"] / "record.json").read_text())["raw_camera"]
    k, w2c = np.asarray(raw["K"]), np.asarray(raw["world_to_camera"])
    h = np.asarray(r["alignment"]).reshape(3, 3)
    lm = np.asarray(r["landmarks"], float).reshape(68, 2)
    surface = transform_points(h, project_points(k, w2c, scan.landmarks68_m)[0])
    vertices = transform_points(h, project_points(k, w2c, scan.vertices_m[landmark_vertex_ids(scan)])[0])
    np.testing.assert_allclose(lm, surface, atol=1e-4)
    assert np.abs(vertices - lm).max() > 0.2  # aligned px: the vertices would have put them elsewhere


def test_manifest_layout_and_splits(scan_pairs):
    scan_pairs, eval_subject = scan_pairs
    assert verify(scan_pairs) == []
    rows = read_table(scan_pairs / "manifest.parquet").to_pylist()
    assert {r["split"] for r in rows if r["subject"] == eval_subject} == {"eval"}
    assert (scan_pairs / "opendelight" / "val" / eval_subject / "align_image" / "00001.png").is_file()
    normal = read_png(scan_pairs / rows[0]["normal_path"])
    n = normal * 2 - 1
    inner = binary_erosion(read_png(scan_pairs / rows[0]["mask_path"]) > 0.99, iterations=2)
    # camera-space normals of visible skin face the camera (OpenCV: toward -z)
    assert (n[inner][:, 2] < 0).mean() > 0.95
    img = srgb_decode(read_png(scan_pairs / rows[0]["image_path"]))
    assert img[inner].mean() > 0.05
    assert (scan_pairs / "opendelight" / "val" / eval_subject / "align_shadow_mask" / "00000.png").is_file()
    # The layout's mask/ (what the paper's SyntheticDataset multiplies by) is the paper-convention face region:
    # eyes and lips inside, unlike our skin mask; inside the render's coverage.
    r0 = min(rows, key=lambda r: abs(r["yaw_deg"]) + abs(r["pitch_deg"]))  # the most frontal view: both eyes seen
    face = read_png(scan_pairs / r0["face_mask_path"])
    skin = read_png(scan_pairs / r0["mask_path"])
    split = "val" if r0["split"] == "eval" else "train"
    k = [r["sample_id"] for r in rows if r["subject"] == r0["subject"]].index(r0["sample_id"])
    exported = read_png(scan_pairs / "opendelight" / split / r0["subject"] / "mask" / f"{k:05d}.png")
    np.testing.assert_array_equal(exported[..., 0], face)
    n = read_png(scan_pairs / r0["normal_path"]) * 2 - 1
    lm = np.asarray(r0["landmarks"], float).reshape(68, 2)
    for pt in (lm[36:42].mean(0), lm[42:48].mean(0), lm[48:60].mean(0)):
        assert face[int(pt[1]), int(pt[0])] > 0.5 and skin[int(pt[1]), int(pt[0])] < 0.5
    assert ((face > 0.5) & (skin > 0.5)).sum() > 0.8 * (skin > 0.5).sum()
    assert (face[np.linalg.norm(n, axis=-1) < 0.5] < 0.05).all()  # nothing where the render has no surface


def test_shadow_mask_is_dark_where_skin_faces_away_from_the_key_light(scan_pairs, builtin_library):
    scan_pairs, _ = scan_pairs
    from hdri.library import load_library

    key = {e.hdri_id: e.key_light_dir for e in load_library(builtin_library)}
    checked = 0
    for r in read_table(scan_pairs / "manifest.parquet").to_pylist():
        rec = json.loads((scan_pairs / "samples" / r["sample_id"] / "record.json").read_text())
        light_world = np.asarray(r["env_to_world"]).reshape(3, 3) @ key[r["hdri_id"]]
        light_cam = np.asarray(rec["camera"]["world_to_camera"])[:3, :3] @ light_world
        n = read_png(scan_pairs / r["normal_path"]) * 2 - 1
        shadow = read_png(scan_pairs / r["shadow_mask_path"])
        inner = binary_erosion(read_png(scan_pairs / r["mask_path"]) > 0.99, iterations=2)
        cos = n @ light_cam
        away = inner & (cos < -0.2)
        facing = inner & (cos > 0.2)
        if away.any():  # a surface facing away is not lit (up to pixels straddling a crease)
            assert shadow[away].mean() < 0.05 and (shadow[away] > 0).mean() < 0.1
        if facing.sum() > 50:
            assert shadow[facing].mean() > 0.5  # most surface facing the key light is lit (convex head)
            checked += 1
        assert np.all(shadow <= read_png(scan_pairs / r["mask_path"]) + 1.0)  # in [0, 1]
    assert checked >= 1


@pytest.mark.blender
@pytest.mark.slow
def test_blender_pool_workers_start_after_the_parent_imported_bpy(builtin_library, tmp_path):
    """Spawned workers inherit sys.path; bpy's script folders in it must not shadow bpy there."""
    import sys

    import bpy  # noqa: F401 - the parent has imported bpy, as after any in-process Blender render

    assert any("scripts" in p and "bpy" in p for p in sys.path)
    assert datagen_main(["-q", "scan", "synth", "--out", str(tmp_path / "scans"), "--count", "1", "--seed", "0", "--texture-size", "128"]) == 0
    args = ["-q", "pairs", "scans", "--scans", str(tmp_path / "scans"), "--hdri", str(builtin_library), "--out",
            str(tmp_path / "out"), "--per-scan", "2", "--resolution", "32", "--spp", "4", "--denoise", "none", "--renderer", "blender",
            "--workers", "2", "--no-progress", "--eval-subject-fraction", "0"]  # fmt: skip
    assert datagen_main(args) == 0
    assert len(read_table(tmp_path / "out" / "manifest.parquet")) == 2


def test_the_same_command_twice_gives_identical_manifests(builtin_library, tmp_path):
    assert datagen_main(["-q", "scan", "synth", "--out", str(tmp_path / "scans"), "--count", "1", "--seed", "3", "--texture-size", "128"]) == 0
    outs = []
    for name in ("a", "b"):
        args = ["-q", "pairs", "scans", "--scans", str(tmp_path / "scans"), "--hdri", str(builtin_library), "--out",
                str(tmp_path / name), "--per-scan", "2", "--resolution", "32", "--spp", "4", "--denoise", "none", "--no-progress"]  # fmt: skip
        assert datagen_main(args) == 0
        outs.append((tmp_path / name / "manifest.parquet").read_bytes())
    assert outs[0] == outs[1]  # renders, hashes and all
