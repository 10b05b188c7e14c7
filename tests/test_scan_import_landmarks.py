"""`datagen scan import` end to end with the face-based steps (issue 19): a head in user form (tests/user_scans.py:
millimetres, Z up, face toward −Y, no landmarks, no masks) imported with no --up/--front comes out in our frame
with landmarks68 found from its renders; the textured bunny of the pymeshlab wheel (not a face) is refused, or
imported with --landmarks none.

Ground truth is the procedural head the user-form files were written from (renderers.synth_scan): its vertices,
its designed landmarks (on its triangles, not snapped: ``landmarks68_surface``) and its true UV skin mask; the
alignment figure projects both scans' 3D landmarks (``Scan.landmarks68_m``, the surface points) through
the scan pair source's own raw camera (datagen.pairs.sources.scan.raw_camera) and compares the FFHQ crops that
datagen.align computes from them (no pair is rendered: the crop depends only on the projected landmarks).
"""

from __future__ import annotations

import dataclasses
import json
import shutil
from pathlib import Path

import numpy as np
import pytest
from user_scans import obj_lists, write_user_glb, write_user_obj, write_user_ply

from datagen.cli import main as datagen_main
from renderers.scan import landmark_vertex_ids, load_scan
from renderers.synth_scan import synth_head

INNER, JAW = np.arange(17, 68), np.arange(0, 17)
# The head's maps are 512²: the landmark renders downsample every diffuse map to at most 512² (PROXY_TEXTURE_PX in
# datagen.scan_landmarks), so a user's 2K-8K scan is seen as a 512² one; 256² (2 mm texels) is coarser than any
# of them (docs/scan_format.md "Importing scans" keeps its figures).
TEXTURE_PX = 512
# Measured on this head (seed 0, 512²; found surface points vs the designed points): inner mean 1.14 mm, max
# 3.44 mm (256²: 1.21 / 3.29). The goals (mean <= 2 mm, max <= 5 mm) are asserted (a mis-oriented or
# mis-lifted face is > 15 mm off).
INNER_MEAN_MM, INNER_MAX_MM = 2.0, 5.0
# Measured: the largest corner displacement of the imported scan's FFHQ crop at 512² from the original's, both
# from their landmarks68_surface points (the original's: its designed landmarks), is 0.60 px mean over the 6
# views, max 0.79 px (0.63 / 0.80 before the mouth corners' height was taken at the end found): the issue's 1 px holds and is asserted (at 256² maps 1.43 / 2.27 px, not met there; 1.41 /
# 2.25 px at 256² before the eyes' and lids' refinement of datagen.landmark_refine / refine_eyelids, 3.2 / 3.4 px
# before the mouth corners were put at the lips' blurred edge). At 512² the crop moves 1 px for a 0.5 mm shift of
# the eyes' or mouth's centre or a 0.3 % change of the eye or eye-to-mouth distance (0.2 mm). Vertex ids alone
# cost 5.9 px (printed below). A wrong feature (the mouth 15 mm off) moves the corners by > 40 px.
CROP_MEAN_PX, CROP_MAX_PX = 0.8, 1.0
VIEWS = ((0.0, 0.0), (0.0, -38.18), (0.0, 38.18), (-23.33, -16.36), (23.33, 16.36), (11.67, -60.0))


@pytest.fixture(scope="module")
def detector_ready():
    pytest.importorskip("mediapipe.python.solutions.face_mesh", reason="needs mediapipe 0.10.21 (legacy face mesh)")
    pytest.importorskip("mitsuba")


@pytest.fixture(scope="module")
def head():
    return synth_head(0, texture_size_px=TEXTURE_PX)


@pytest.fixture(scope="module")
def imported(head, detector_ready, tmp_path_factory) -> Path:
    """The user-form head imported by the CLI with every default (no --up/--front, --landmarks auto) and --masks."""
    src = write_user_obj(head, tmp_path_factory.mktemp("user") / "Head")
    out = tmp_path_factory.mktemp("imp")
    assert datagen_main(["-q", "scan", "import", str(src), "--out", str(out), "--masks"]) == 0
    assert sorted(p.name for p in out.iterdir()) == ["Head"]  # published, no staging left behind
    return out / "Head"


@pytest.mark.mitsuba
@pytest.mark.slow
def test_user_form_head_is_oriented_and_landmarked_by_its_face(head, imported, capsys):
    scan = load_scan(imported)
    # orientation recovered from the face: the original head's vertices after the mm scale (writer: 6 decimals)
    pos0, pos1 = obj_lists(head)[0], obj_lists(scan)[0]
    assert pos1.shape == pos0.shape and np.abs(pos1 - pos0).max() < 1e-6
    orient = scan.source["orientation"]
    assert orient["method"].startswith("face finder") and (orient["up"], orient["front"]) == ("+z", "-y")
    # landmarks found and written before publishing, against the head's designed (withheld) landmarks
    e = np.linalg.norm(scan.landmarks68_m - head.landmarks68_m, axis=1) * 1000.0
    with capsys.disabled():
        print(f"\nimported user-form head: inner mean {e[INNER].mean():.2f} mm, max {e[INNER].max():.2f} mm; "
              f"jaw mean {e[JAW].mean():.2f} mm")
    assert e[INNER].mean() <= INNER_MEAN_MM and e[INNER].max() <= INNER_MAX_MM
    conf = np.asarray(scan.landmarks68_confidence)
    assert conf.shape == (68,) and np.all((conf >= 0) & (conf <= 1))
    # --masks: the back-projected UV skin mask agrees with the head's true one inside the face region
    import cv2

    from datagen.face_masks import iou

    face = cv2.imread(str(imported / "face_mask.png"), cv2.IMREAD_UNCHANGED).astype(np.float32) / 255.0
    size = face.shape[0]
    skin = cv2.resize(np.asarray(scan.skin_mask, np.float32), (size, size), interpolation=cv2.INTER_AREA)
    truth = cv2.resize(np.asarray(head.skin_mask, np.float32), (size, size), interpolation=cv2.INTER_AREA)
    region = face > 0.5
    assert region.mean() > 0.02 and iou(skin[region], truth[region]) >= 0.8
    notes = scan.source["notes"]
    assert not any(n.startswith("no skin mask") for n in notes) and any("back-projected" in n for n in notes)
    # scan check: the confidence summary of what scan.json holds
    capsys.readouterr()
    assert datagen_main(["-q", "scan", "check", str(imported)]) == 0
    out = capsys.readouterr().out
    assert f"landmark confidence median {np.median(conf):.2f} min {conf.min():.2f}" in out
    # the cross-view spread is stored beside the confidence, which it bounds: conf = (views used / views) ·
    # exp(−(spread / 4 mm)²) ≤ exp(−(spread / 4 mm)²)
    spread = np.asarray(scan.landmarks68_spread_mm)
    seen = np.isfinite(spread)
    assert spread.shape == (68,) and seen[17:].all() and np.all(spread[seen] >= 0)
    # null where fewer than 2 of the 5 fine views counted: conf <= 1/5 there
    assert np.all(conf[seen] <= np.exp(-((spread[seen] - 1e-3) / 4.0) ** 2) + 1e-4) and np.all(conf[~seen] <= 0.2 + 1e-4)
    assert f"landmark cross-view spread median {np.median(spread[seen]):.2f} mm" in out
    from renderers.uv_raster import rasterize_uv

    covered = rasterize_uv(scan.uvs, scan.faces, 256)[0] >= 0
    face256 = cv2.resize(face, (256, 256), interpolation=cv2.INTER_AREA)
    assert f"face_mask.png: coverage {np.mean(face256[covered] >= 0.5):.3f} of the UV layout" in out


@pytest.mark.mitsuba
@pytest.mark.slow
def test_crops_of_the_imported_scan_align_with_the_originals(head, imported, capsys):
    from datagen.align import compute_alignment, corner_displacement_px
    from datagen.pairs.sources.scan import raw_camera
    from renderers.camera import project_points

    scan = load_scan(imported)
    assert scan.landmarks68_surface is not None and head.landmarks68_surface is not None
    shifts, wrong, vertex_only, old = [], [], [], []
    head_vertices = head.vertices_m[landmark_vertex_ids(head)]  # what landmarks68 alone holds
    scan_vertices = scan.vertices_m[landmark_vertex_ids(scan)]
    for pitch, yaw in VIEWS:
        cam = raw_camera(head, 512, pitch, yaw)
        cam_imported = raw_camera(scan, 512, pitch, yaw)  # framed on the vertices, which are the same
        assert np.allclose(cam.world_to_camera_array, cam_imported.world_to_camera_array, atol=1e-6)

        def crop(points_m: np.ndarray, camera=cam):
            lm, _ = project_points(camera.K_array, camera.world_to_camera_array, points_m)
            return compute_alignment(lm, (512, 512), 512)

        ref = crop(head.landmarks68_m)
        assert corner_displacement_px(ref, crop(head.landmarks68_m)) < 1e-9
        shifts.append(corner_displacement_px(ref, crop(scan.landmarks68_m)))
        moved = np.array(head.landmarks68_m, np.float64)
        moved[48:68] -= [0.0, 0.015, 0.0]  # the mouth 15 mm low: the crop must notice
        wrong.append(corner_displacement_px(ref, crop(moved)))
        vertex_only.append(corner_displacement_px(ref, crop(head_vertices)))
        old.append(corner_displacement_px(crop(head_vertices), crop(scan_vertices)))
    shifts = np.array(shifts)
    with capsys.disabled():
        print(f"\nFFHQ crop 512² of the imported scan vs the original, largest corner displacement over "
              f"{len(VIEWS)} views: mean {shifts.mean():.2f} px, max {shifts.max():.2f} px "
              f"(1 px {'holds' if shifts.max() <= 1.0 else 'does NOT hold'}); vertex ids alone: the original's "
              f"{np.mean(vertex_only):.2f} px from its designed landmarks, imported vs original "
              f"{np.mean(old):.2f} px mean, max {np.max(old):.2f} px")
    assert shifts.mean() <= CROP_MEAN_PX and shifts.max() <= CROP_MAX_PX
    assert min(wrong) > 40.0


@pytest.mark.mitsuba
@pytest.mark.slow
def test_the_same_head_through_glb_meets_the_landmark_and_alignment_goals(head, detector_ready, tmp_path):
    """The issue's figures through glTF too: the same head as a GLB (its own axes and metres; one vertex per
    corner, welded on import) with every default. Measured: inner mean 1.05 mm, max 3.37 mm; crop 0.48 / 0.58 px
    (mean / max over the six views). Through a vertex-colour PLY at the head's own ~3 mm vertex spacing the goals
    are not met (inner 2.00 / 11.43 mm, crop 3.29 / 4.84 px: docs/scan_format.md); at <= 1 mm they are (below)."""
    src = write_user_glb(head, tmp_path / "user" / "Head.glb")
    assert datagen_main(["-q", "scan", "import", str(src), "--out", str(tmp_path / "imp")]) == 0
    scan = load_scan(tmp_path / "imp" / "Head")
    e = np.linalg.norm(scan.landmarks68_m - head.landmarks68_m, axis=1) * 1000.0
    shifts = _crop_shifts(head, scan.landmarks68_m)
    print(f"\nGLB: inner mean {e[INNER].mean():.2f} mm, max {e[INNER].max():.2f} mm; crop 512² mean "
          f"{shifts.mean():.2f} px, max {shifts.max():.2f} px")
    assert e[INNER].mean() <= INNER_MEAN_MM and e[INNER].max() <= INNER_MAX_MM
    assert shifts.mean() <= CROP_MEAN_PX and shifts.max() <= CROP_MAX_PX


# A vertex-colour PLY dense around the features (write_user_ply spacing_mm=1, features_only: the brows and eyes,
# the nose and the lips each boxed and grown by 5 mm, median edge 0.73 mm there, 101k triangles; the rest of the head
# at its own ~3 mm), imported with every default (--bake-size 1024). Measured (seed 0): inner mean 1.24 mm, max
# 3.65 mm; crop 0.65 / 0.89 px. Dense over the whole face box + 20 mm with --bake-size 2048 (188k triangles, 3x
# the CPU time, 1.6x the memory) gave 1.21 / 3.51 mm, 0.71 / 1.09 px; the uniform 0.73 mm PLY 1.24 / 4.11 mm,
# 0.47 / 0.83 px (docs/scan_format.md). The crop max moves 0.9-1.3 px between xatlas layouts of the same density
# (docs/scan_format.md), so it is asserted at 1.25 px max here (a wrong mouth or eye, as on the 3 mm PLY, is 3-5 px).
PLY_CROP_MEAN_PX, PLY_CROP_MAX_PX = 0.8, 1.25


@pytest.mark.mitsuba
@pytest.mark.slow
def test_dense_vertex_colour_ply_meets_the_landmark_goals(head, detector_ready, tmp_path, capsys):
    """The issue's figures through a vertex-colour PLY of the same head at a scanner's density where the inner
    landmarks are (colours at vertices <= 1 mm apart, no UVs: unwrapped with xatlas and baked on import)."""
    src = write_user_ply(head, tmp_path / "user" / "Head.ply", spacing_mm=1.0, features_only=True)
    assert datagen_main(["-q", "scan", "import", str(src), "--out", str(tmp_path / "imp"), "--up", "+z",
                         "--front", "-y"]) == 0
    scan = load_scan(tmp_path / "imp" / "Head")
    assert scan.source["format"] == "ply-vertex-colour"
    e = np.linalg.norm(scan.landmarks68_m - head.landmarks68_m, axis=1) * 1000.0
    shifts = _crop_shifts(head, scan.landmarks68_m)
    with capsys.disabled():
        print(f"\ndense PLY: inner mean {e[INNER].mean():.2f} mm, max {e[INNER].max():.2f} mm; crop 512² mean "
              f"{shifts.mean():.2f} px, max {shifts.max():.2f} px")
    assert e[INNER].mean() <= INNER_MEAN_MM and e[INNER].max() <= INNER_MAX_MM
    assert shifts.mean() <= PLY_CROP_MEAN_PX and shifts.max() <= PLY_CROP_MAX_PX


def _crop_shifts(head, points_m: np.ndarray) -> np.ndarray:
    """Largest corner displacement (px) of the FFHQ crop at 512² from ``points_m`` vs from the head's designed
    landmarks, both projected through the scan pair source's raw camera of the head, per view of VIEWS."""
    from datagen.align import compute_alignment, corner_displacement_px
    from datagen.pairs.sources.scan import raw_camera
    from renderers.camera import project_points

    out = []
    for pitch, yaw in VIEWS:
        cam = raw_camera(head, 512, pitch, yaw)

        def crop(p: np.ndarray, camera=cam):
            return compute_alignment(project_points(camera.K_array, camera.world_to_camera_array, p)[0], (512, 512), 512)

        out.append(corner_displacement_px(crop(head.landmarks68_m), crop(points_m)))
    return np.array(out)


def _bunny(tmp_path: Path) -> Path:
    pkg = pytest.importorskip("pymeshlab")
    src = Path(pkg.__file__).parent / "tests" / "sample_meshes"
    folder = tmp_path / "bunny_src"
    folder.mkdir()
    for name in ("bunny10k_textured.obj", "bunny10k_textured.mtl", "TextureDouble_A.png"):
        shutil.copy(src / name, folder / name)
    return folder / "bunny10k_textured.obj"


def _last_error(capsys) -> list[str]:
    return [ln for ln in capsys.readouterr().err.splitlines() if ln.strip()]


@pytest.mark.mitsuba
@pytest.mark.slow
def test_the_bunny_is_refused_or_imported_without_landmarks(detector_ready, tmp_path, capsys):
    obj = _bunny(tmp_path)
    out = tmp_path / "out"
    capsys.readouterr()
    assert datagen_main(["-q", "scan", "import", str(obj), "--out", str(out)]) == 2
    err = _last_error(capsys)
    assert len(err) == 1 and err[0].startswith(f"ERROR {obj}: no face found") and "--landmarks none" in err[0]
    assert not out.exists() or not any(out.iterdir())  # nothing published, no staging folder left
    # --landmarks none: any mesh imports (geometric axis guess, no landmarks68)
    assert datagen_main(["-q", "scan", "import", str(obj), "--out", str(out), "--landmarks", "none"]) == 0
    folder = out / obj.stem
    data = json.loads((folder / "scan.json").read_text())
    assert "landmarks68" not in data and data["source"]["orientation"]["method"].startswith("geometric guess")
    assert load_scan(folder).landmarks68_m is None
    # ... and `scan landmarks` on it refuses in one line, scan.json untouched
    before = (folder / "scan.json").read_bytes()
    capsys.readouterr()
    assert datagen_main(["-q", "scan", "landmarks", str(folder)]) == 2
    err = _last_error(capsys)
    assert len(err) == 1 and err[0].startswith(f"ERROR {folder}: no face found")
    assert (folder / "scan.json").read_bytes() == before


def test_masks_need_the_landmarks(tmp_path, capsys):
    capsys.readouterr()
    assert datagen_main(["-q", "scan", "import", str(tmp_path / "Head.obj"), "--out", str(tmp_path / "o"),
                         "--landmarks", "none", "--masks"]) == 2
    err = _last_error(capsys)
    assert len(err) == 1 and err[0].startswith("ERROR --masks:")


# What names a scan rather than describes it: its folder, id and import record (the import's staging folder and
# the published one, whose record gained the import's notes); the fine pass reads them only to word a refusal.
_NAMING_FIELDS = ("root", "scan_id", "source")


def _digest(value, h) -> None:
    """Feed ``value`` (arrays, dataclasses but a scan's naming fields, tuples, scalars) into the hash ``h`` by
    content."""
    if isinstance(value, np.ndarray):
        h.update(f"{value.dtype}{value.shape}".encode())
        h.update(np.ascontiguousarray(value).tobytes())
    elif dataclasses.is_dataclass(value):
        h.update(type(value).__name__.encode())
        for field in dataclasses.fields(value):
            if type(value).__name__ == "Scan" and field.name in _NAMING_FIELDS:
                continue
            h.update(field.name.encode())
            _digest(getattr(value, field.name), h)
    elif isinstance(value, (tuple, list)):
        h.update(f"{type(value).__name__}{len(value)}".encode())
        for v in value:
            _digest(v, h)
    elif isinstance(value, dict):
        for k in sorted(value, key=str):
            h.update(str(k).encode())
            _digest(value[k], h)
    else:
        h.update(repr(value).encode())


@pytest.fixture()
def fine_pass_once(monkeypatch):
    """``scan_landmarks._fine_pass`` (the fine views rendered, detected, refined and combined: most of a search)
    run once per identical input: a second search of the same scan (its geometry and maps bit for bit: the
    folder the import wrote, read again) with the same options reuses its result; anything else runs it. Its
    ``where`` only names the scan in a refusal, which the caller (``_reliable``) words again. Returns the
    reuses."""
    import hashlib

    import datagen.scan_landmarks as sl

    real, done, reused = sl._fine_pass, {}, []

    def once(scan, proxy, face_points_m, opt, det, where):
        h = hashlib.sha256()
        _digest((scan, proxy, face_points_m, opt, getattr(det, "name", type(det).__name__)), h)
        key = h.hexdigest()
        if key in done:
            reused.append(key)
        else:
            done[key] = real(scan, proxy, face_points_m, opt, det, where)
        return done[key]

    monkeypatch.setattr(sl, "_fine_pass", once)
    return reused


@pytest.mark.mitsuba
@pytest.mark.slow
def test_geometry_only_head_imports_without_landmarks_and_says_why(
    head, detector_ready, fine_pass_once, tmp_path, capsys
):
    """The same head as a range scan (v and f only, by trimesh): its shaded renders show a face whose landmarks
    are 5-12 mm off (tests/test_scan_landmarks.py); the import keeps the mesh, writes no landmarks68 and says so in
    one line with the fix, and `scan landmarks` refuses it in one line (its fine pass the import's: the same
    scan, read from the folder the import wrote)."""
    import trimesh
    from user_scans import world_to_user

    pos, face_v, _ = obj_lists(head)
    src = tmp_path / "Range.obj"
    trimesh.Trimesh(world_to_user(pos, "+z", "-y") * 1000.0, face_v, process=False).export(src)
    out = tmp_path / "o"
    capsys.readouterr()
    assert datagen_main(["-q", "scan", "import", str(src), "--out", str(out), "--up", "+z", "--front", "-y"]) == 0
    lines = [ln for ln in capsys.readouterr().out.splitlines() if ln.strip()]
    assert len(lines) == 1 and "imported, no landmarks68: landmarks not reliable" in lines[0], lines
    assert "texture" in lines[0] and "landmarks68 into scan.json" in lines[0]  # the fix is named
    scan = load_scan(out / "Range")
    assert scan.landmarks68_vertex_ids is None and scan.landmarks68_surface is None
    assert any(n.startswith("no landmarks68: landmarks not reliable") for n in scan.source["notes"])
    assert datagen_main(["-q", "scan", "landmarks", str(out / "Range")]) == 2
    err = _last_error(capsys)
    assert len(err) == 1 and err[0].startswith(f"ERROR {out / 'Range'}: landmarks not reliable"), err
    assert load_scan(out / "Range").landmarks68_vertex_ids is None  # nothing written
    assert len(fine_pass_once) == 1, fine_pass_once  # `scan landmarks` searched the very scan the import did


RELIEF_ROWS = 136  # the relief head's mesh rows for the geometry-only import (docstring below)


@pytest.mark.mitsuba
@pytest.mark.slow
def test_geometry_only_head_with_feature_relief_gets_landmarks(detector_ready, tmp_path, capsys):
    """A range scan whose geometry carries the face's features (renderers.synth_scan relief "features": eyelid
    margins on the eye ellipse, the vermilion border and the mouth slit, nostrils, a raised brow band), exported
    as v and f lines only (no UVs, no texture: unwrapped by xatlas on import), imports with landmarks68 found on
    its shaded renders (eyes, mouth and brows put on the relief: datagen.scan_landmarks.refine_features), within
    the issue's goals against the designed landmarks and under the reliability rule's spread; the smooth head
    (today's relief) is refused in the test above.

    On RELIEF_ROWS rows, not the generator's 144 (FEATURE_RESOLUTION, 62k triangles): the xatlas unwrap of the
    v + f mesh is most of the test's time and grows faster than the triangle count (about 33 vs 54 CPU-s, loaded).
    Measured at 136 rows (about 55k triangles; brow19, after the noise floors of noise19): inner mean 1.30 mm, max
    3.41 mm (32), spread median 0.60 mm (144 rows: 1.43 / 3.91 mm (40), 0.80 mm). 128 rows (1.40 / 3.48 mm before
    noise19) is now refused (spread 2.4 mm), hence 136. With refine_features disabled it is refused by the
    reliability rule (spread 1.9 mm: the test fails). Fewer rows miss the goals: 112 and 120 rows put a mouth
    corner 43 mm off (inner mean 13-15 mm), 96 rows is refused (both before noise19)."""
    from user_scans import write_user_range_obj

    from renderers.scan import RELIABLE_INNER_SPREAD_MM

    head = synth_head(0, texture_size_px=16, relief="features", resolution=RELIEF_ROWS)
    src = write_user_range_obj(head, tmp_path / "Range.obj")
    out = tmp_path / "o"
    assert datagen_main(["-q", "scan", "import", str(src), "--out", str(out), "--up", "+z", "--front", "-y"]) == 0
    scan = load_scan(out / "Range")
    assert scan.landmarks68_surface is not None
    e = np.linalg.norm(scan.landmarks68_m - head.landmarks68_m, axis=1) * 1000.0
    spread = np.asarray(scan.landmarks68_spread_mm, np.float64)
    with capsys.disabled():
        print(f"\ngeometry-only relief head: inner mean {e[INNER].mean():.2f} mm, max {e[INNER].max():.2f} mm "
              f"(worst {17 + int(np.argmax(e[INNER]))}); inner spread median {np.nanmedian(spread[INNER]):.2f} mm")
    assert e[INNER].mean() <= INNER_MEAN_MM and e[INNER].max() <= INNER_MAX_MM
    assert np.nanmedian(spread[INNER]) <= RELIABLE_INNER_SPREAD_MM


def _spread_found(spread_mm: float, views_used: int = 3):
    """A found-landmarks record whose every landmark has cross-view spread ``spread_mm`` from ``views_used`` views
    (positions: vertices 0-67 of the scan; only the reliability rule reads the spread)."""
    from datagen.scan_landmarks import FoundLandmarks

    ids = np.arange(68, dtype=np.int64)
    return FoundLandmarks(source_vertex_ids=ids, vertex_ids=ids, positions_m=np.zeros((68, 3)),
                          combined_m=np.zeros((68, 3)), confidence=np.full(68, 0.5), spread_mm=np.full(68, spread_mm),
                          views_used=np.full(68, views_used), views_with_face=5)


def test_unreliable_fix_is_worded_from_the_scan_and_the_bound_can_be_raised(tmp_path, capsys, monkeypatch):
    """The refusal blames a geometry-only scan's renders only for a geometry-only scan; a textured scan is told of
    --max-landmark-spread-mm, which `scan import` and `scan landmarks` pass to the rule (here with the views'
    landmarks replaced by a 2 mm spread, the rule itself run). With --masks, the import's line says no masks."""
    import contextlib
    import dataclasses

    import datagen.scan_landmarks as sl
    import datagen.scan_landmarks_cli as slc

    textured = synth_head(1, texture_size_px=64, resolution=24)
    grey = dataclasses.replace(textured, diffuse_albedo=np.full((16, 16, 3), 0.5, np.float32))
    fixes = {}
    for name, scan in (("textured", textured), ("grey", grey)):
        with pytest.raises(sl.UnreliableLandmarksError) as refused:
            sl._reliable(_spread_found(2.0), sl.LandmarkOptions(), scan, name)
        fixes[name] = refused.value.fix
    assert "geometry-only" in fixes["grey"] and "geometry-only" not in fixes["textured"]
    assert "--max-landmark-spread-mm" in fixes["textured"]
    bounds = []

    def fake_find(scan, opt, detector=None, where=None):
        bounds.append(opt.max_inner_spread_mm)
        return sl._reliable(_spread_found(2.0), opt, scan, where)

    monkeypatch.setattr(sl, "find_landmarks", fake_find)
    monkeypatch.setattr(slc, "open_detector", lambda name: contextlib.nullcontext(object()))
    src = write_user_obj(textured, tmp_path / "user" / "Head")
    axes = ["--up", "+z", "--front", "-y"]
    capsys.readouterr()
    assert datagen_main(["-q", "scan", "import", str(src), "--out", str(tmp_path / "a"), *axes, "--masks"]) == 0
    line = capsys.readouterr().out.strip()
    assert "imported, no landmarks68 and no masks" in line and "--max-landmark-spread-mm" in line, line
    assert not (tmp_path / "a" / "Head" / "skin_mask.png").exists()
    from datagen.scan_import_cli import _note_masks

    notes = load_scan(tmp_path / "a" / "Head").source["notes"]
    no_mask = [n for n in notes if n.startswith("no skin mask in the source")]
    assert notes[-1].startswith("no landmarks68: landmarks not reliable") and len(no_mask) == 1
    _note_masks(tmp_path / "a" / "Head", ["skin_mask.png"])  # the other note edit: replaces "no skin mask"
    after = load_scan(tmp_path / "a" / "Head").source["notes"]
    assert after[:-1] == [n for n in notes if n not in no_mask] and "skin_mask.png" in after[-1]
    assert datagen_main(["-q", "scan", "import", str(src), "--out", str(tmp_path / "b"), *axes,
                         "--max-landmark-spread-mm", "2.5"]) == 0
    assert "imported, landmarks68" in capsys.readouterr().out
    assert load_scan(tmp_path / "b" / "Head").landmarks68_vertex_ids is not None
    assert datagen_main(["-q", "scan", "landmarks", str(tmp_path / "a" / "Head"), "--max-landmark-spread-mm",
                         "2.5"]) == 0
    assert load_scan(tmp_path / "a" / "Head").landmarks68_vertex_ids is not None
    assert datagen_main(["-q", "scan", "landmarks", str(tmp_path / "a" / "Head")]) == 2  # the default bound
    assert bounds == [sl.RELIABLE_INNER_SPREAD_MM, 2.5, 2.5, sl.RELIABLE_INNER_SPREAD_MM]


def test_reliability_rule_counts_only_landmarks_seen_in_two_views():
    """``combine_views`` gives a landmark that one view hits spread 0: such landmarks do not count towards the
    inner median (they would pull it towards agreement that no two views showed), and too few counted fail."""
    import datagen.scan_landmarks as sl

    def found(single: int, spreads: list[float]):
        f = _spread_found(0.0)
        spread, used = f.spread_mm.copy(), f.views_used.copy()
        inner = np.arange(17, 68)
        used[inner[:single]], spread[inner[:single]] = 1, 0.0
        spread[inner[single:]] = spreads
        return dataclasses.replace(f, spread_mm=spread, views_used=used)

    bound = sl.RELIABLE_INNER_SPREAD_MM
    mixed = found(20, [0.5 * bound] * 10 + [1.5 * bound] * 21)  # all 51: median 0.5x bound; the 31 counted: 1.5x
    assert np.median(mixed.spread_mm[17:]) <= bound
    assert "disagree by" in sl.reliability_problem(mixed)
    assert sl.reliability_problem(found(20, [0.5 * bound] * 31)) is None
    few = sl.reliability_problem(found(26, [0.5 * bound] * 25))
    assert few is not None and "only 25 of the 51" in few
    preset = dataclasses.replace(_spread_found(0.0), views_used=np.zeros(68, np.int64))
    assert sl.reliability_problem(preset) is None
