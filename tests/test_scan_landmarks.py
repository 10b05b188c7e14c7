"""Landmarks, orientation and UV masks found from a scan's own renders (datagen.scan_landmarks, issue 19).

Ground truth: the procedural heads' designed landmarks (renderers.synth_scan; on their triangles, not snapped to
vertices: ``landmarks68_surface``), withheld from the search; compared with the found points on the surface;
their true UV skin masks; analytic geometry for the rasteriser and the ray caster; the textured bunny of
the pymeshlab wheel (a mesh nobody here wrote) as a non-face. Renders are cached per module.
"""

from __future__ import annotations

import dataclasses
import json
import shutil
from pathlib import Path

import numpy as np
import pytest

from datagen import scan_landmarks as sl
from datagen.landmark_presets_ict import ICT_LANDMARK_QUADS
from renderers.scan import Scan, landmark_vertex_ids, load_scan, write_scan
from renderers.synth_scan import synth_head

INNER, JAW = sl.INNER, sl.JAW
# Measured (docs/scan_format.md "Landmarks found from renders"; MediaPipe detections refined on the renders,
# datagen.landmark_refine, and on the geometry, refine_nose / refine_lower_nose; found points on the surface vs the
# designed points, landmarks68_surface): inner 17-67 mean 1.14 / 1.08 mm, max 3.35 / 3.16 mm (seeds 0, 1; seeds 0-9
# in the bench: docs/scan_format.md). The goals (mean <= 2 mm, max <= 5 mm) are asserted.
INNER_MEAN_MM, INNER_MAX_MM = 2.0, 5.0
GROUP_MEAN_MM = {
    "brows": (range(17, 27), 3.0),
    "lower nose": (range(31, 36), 3.5),
    "eyes": (range(36, 48), 2.5),
    "outer lip": (range(48, 60), 1.5),
    "inner lip": (range(60, 68), 2.5),
}  # measured 1.37/1.13, 2.80/1.72, 0.19/0.50, 1.00/1.09, 1.58/1.52 mm (seeds 0/1)
OPEN_INNER_MEAN_MM, OPEN_INNER_LIPS_MM = 3.0, 6.5  # open neck and mouth (CLI): measured 1.76 and 4.76 mm
GEOMETRY_INNER_MEAN_MM = 17.0  # per head (measured 12.1 and 6.1 mm on seeds 0 and 1; no colour refinement there)
GEOMETRY_MEAN_OF_HEADS_MM = 12.0


def _withheld(scan):
    from renderers.scan import without_landmarks

    return without_landmarks(scan)


def _errors_mm(found: sl.FoundLandmarks, truth_m: np.ndarray) -> np.ndarray:
    return np.linalg.norm(found.positions_m - truth_m, axis=1) * 1000.0


@pytest.fixture(scope="module")
def detector():
    pytest.importorskip("mediapipe.python.solutions.face_mesh", reason="needs mediapipe 0.10.21 (legacy face mesh)")
    pytest.importorskip("mitsuba")
    from datagen.landmarks import get_detector

    det = get_detector("mediapipe")
    yield det
    det.close()


@pytest.fixture(scope="module")
def heads():
    return {seed: synth_head(seed) for seed in (0, 1)}


@pytest.fixture(scope="module")
def found(heads, detector):
    return {seed: sl.find_landmarks(_withheld(scan), detector=detector) for seed, scan in heads.items()}


# --------------------------------------------------------------------------- pure geometry


def test_rasterize_covers_the_triangle_area_and_keeps_the_nearest():
    # a right triangle with legs 40 px covers ~800 pixel centres; a second, nearer one over half of it wins there
    tri = np.array([[[5.0, 5.0], [45.0, 5.0], [5.0, 45.0]]])
    fid, bary, _ = sl.rasterize(tri, 50, 50)
    assert abs(int((fid == 0).sum()) - 800) <= 45
    assert np.allclose(bary[fid == 0].sum(axis=1), 1.0)
    near = np.array([[5.0, 5.0], [25.0, 5.0], [5.0, 25.0]])
    two = np.stack([tri[0], near])
    fid2, _, depth = sl.rasterize(two, 50, 50, tri_depth=np.array([[2.0] * 3, [1.0] * 3]))
    assert np.all(fid2[10, 10] == 1) and fid2[30, 10] == 0
    assert depth[10, 10] == pytest.approx(1.0) and depth[30, 10] == pytest.approx(2.0)
    assert np.isinf(depth[48, 48])


def test_cast_rays_hits_a_sphere_where_the_formula_says():
    from renderers.camera import framed_camera

    # an icosphere-like UV sphere of radius 0.1 m: first hits agree with the analytic ray-sphere intersection
    # to within the tessellation's sagitta
    n = 48
    th, ph = np.meshgrid(np.linspace(0, np.pi, n), np.linspace(0, 2 * np.pi, 2 * n, endpoint=False), indexing="ij")
    v = 0.1 * np.stack([np.sin(th) * np.cos(ph), np.cos(th), np.sin(th) * np.sin(ph)], -1).reshape(-1, 3)
    faces = []
    for i in range(n - 1):
        for j in range(2 * n):
            a, b = i * 2 * n + j, i * 2 * n + (j + 1) % (2 * n)
            c, d = a + 2 * n, b + 2 * n
            faces += [[a, c, b], [b, c, d]]
    f = np.array(faces)
    cam = framed_camera(v, 100, 100, 10.0, 25.0, fill=0.8)
    px = np.array([[50.0, 50.0], [40.0, 62.0], [70.0, 45.0], [1.0, 1.0]])
    hits, ids = sl.cast_rays(cam, px, v, f)
    from renderers.camera import pixel_rays

    o, d = pixel_rays(cam.K_array, cam.world_to_camera_array, px)
    b = np.einsum("nk,nk->n", o, d)
    disc = b**2 - (np.einsum("nk,nk->n", o, o) - 0.01)
    t = -b - np.sqrt(np.maximum(disc, 0))
    exact = o + t[:, None] * d
    assert ids[3] == -1 and np.all(np.isnan(hits[3]))
    assert np.all(ids[:3] >= 0)
    assert np.max(np.linalg.norm(hits[:3] - exact[:3], axis=1)) < 0.6e-3


def test_axis_rotations_are_the_24_proper_ones_and_robust_mean_drops_an_outlier():
    rots = sl.axis_rotations()
    assert len(rots) == 24 and np.allclose(rots[0], np.eye(3))
    assert len({tuple(r.ravel()) for r in rots}) == 24
    assert all(np.allclose(r @ r.T, np.eye(3)) and np.isclose(np.linalg.det(r), 1.0) for r in rots)
    rng = np.random.default_rng(3)
    pts = rng.normal(0.0, 0.0005, (6, 3))
    pts[2] += 0.02
    mean, inl = sl.robust_mean(pts)
    assert not inl[2] and inl.sum() == 5
    assert np.allclose(mean, np.delete(pts, 2, axis=0).mean(0))


def test_face_checks_reject_an_upside_down_reading():
    scan = synth_head(3, texture_size_px=32, resolution=64)
    lm = scan.landmarks68_m
    assert sl.plausible_face(lm) is None and sl.nose_is_foremost(lm, scan.vertices_m)
    # what MediaPipe read on a head turned upside down (found in the bench): its eyes, with the brows below
    # them taken for the mouth and the nose put between; plausible in 2D and 3D, but the foremost point near
    # the eyes is the real nose tip above them
    turn = np.diag([-1.0, -1.0, 1.0])  # 180 degrees about the view axis
    mesh, real = scan.vertices_m @ turn.T, lm @ turn.T
    fake = np.empty_like(real)
    fake[:] = real[17:27].mean(0)  # jaw, mouth: at the brows
    fake[36:42], fake[42:48] = real[42:48], real[36:42]  # labelled by image side: 36-41 on -x
    mid = 0.5 * (real[36:48].mean(0) + real[17:27].mean(0))
    near = mesh[np.linalg.norm(mesh[:, :2] - mid[:2], axis=1) < 0.002]
    fake[27:36] = near[np.argmax(near[:, 2])]  # the frontal ray's hit between the eyes and the brows
    assert sl.plausible_face(fake) is None
    assert not sl.nose_is_foremost(fake, mesh)
    wrong_side = lm.copy()
    wrong_side[[*range(36, 48)]] = lm[[*range(42, 48), *range(36, 42)]]  # eyes swapped: a mirrored reading
    assert "right eye" in sl.plausible_face(wrong_side)
    assert "apart" in sl.plausible_face(lm * 3.0)  # a head in the wrong units


def test_front_field_curvature_of_a_gaussian_bump_matches_the_formula():
    # z = A exp(-r²/2s²) meshed at 0.5 mm with its analytic normals; the field smooths the slopes by a Gaussian
    # of sigma, so its Laplacian is that of the bump convolved: B exp(-r²/2S²), S² = s² + sigma², B = A s²/S²,
    # ∇²z = B exp(-r²/2S²) (r²/S⁴ - 2/S²)
    from types import SimpleNamespace

    a, s, sigma = 5e-3, 4e-3, 1e-3
    g = np.arange(-20e-3, 20.001e-3, 0.5e-3)
    xx, yy = np.meshgrid(g, g)
    z = a * np.exp(-(xx**2 + yy**2) / (2 * s**2))
    verts = np.stack([xx, yy, z], -1).reshape(-1, 3)
    n = np.stack([xx / s**2 * z, yy / s**2 * z, np.ones_like(z)], -1).reshape(-1, 3)  # (-dz/dx, -dz/dy, 1)
    k = len(g)
    i, j = np.meshgrid(np.arange(k - 1), np.arange(k - 1), indexing="ij")
    v00, v01, v10, v11 = i * k + j, i * k + j + 1, (i + 1) * k + j, (i + 1) * k + j + 1
    faces = np.concatenate([np.stack([v00, v01, v11], -1).reshape(-1, 3), np.stack([v00, v11, v10], -1).reshape(-1, 3)])
    mesh = SimpleNamespace(vertices_m=verts, faces=faces, vertex_normals=n / np.linalg.norm(n, axis=1, keepdims=True))
    field = sl.front_field(mesh, (-10e-3, 10e-3), (-10e-3, 10e-3), 0.1e-3, sigma)
    big_s2 = s**2 + sigma**2
    b = a * s**2 / big_s2
    for r in (0.0, 2e-3, 4e-3, 6e-3):
        row, col = field.pixel(r, 0.0)
        x = field.xs[col]
        want = b * np.exp(-(x**2) / (2 * big_s2)) * (x**2 / big_s2**2 - 2 / big_s2)
        assert abs(field.laplacian[row, col] - want) <= 0.03 * abs(b * 2 / big_s2), (r, field.laplacian[row, col], want)
        assert abs(field.height_m[row, col] - a * np.exp(-(x**2) / (2 * s**2))) < 2e-5
    row, col = field.pixel(0.0, 0.0)
    assert abs(field.hyy[row, col] - 0.5 * field.laplacian[row, col]) < 0.02 * abs(field.laplacian[row, col])


def _with_normal_noise(scan, sigma_mm: float, seed: int):
    """``scan`` with white noise of ``sigma_mm`` along its vertex normals (one draw per source vertex, so seam copies
    move together) and its normals recomputed: the grain of an MVS / structured-light range scan (0.1-0.3 mm)."""
    from renderers.mesh import seam_continuous_normals

    src = np.asarray(scan.source_vertex_ids, np.int64)
    offset_m = np.random.default_rng([seed, 19]).standard_normal(int(src.max()) + 1)[src] * sigma_mm / 1000.0
    v = scan.vertices_m + offset_m[:, None] * scan.vertex_normals
    return dataclasses.replace(scan, vertices_m=v, vertex_normals=seam_continuous_normals(v, scan.faces, src))


def test_grain_level_sees_white_noise_and_not_a_broad_feature():
    # a smooth step (a brow band's edge, 2 mm wide at 0.25 mm pixels) has next to no grain; white noise of sigma s
    # keeps (1 - 1/81) of its variance through "value less its 9x9 box mean": grain = s sqrt(1 - 2/81 + 1/81)
    rows = np.arange(200)[:, None] * np.ones((1, 200))
    step = 0.2 / (1.0 + np.exp(-(rows - 100.0) / 2.0))
    noise = np.random.default_rng(3).standard_normal((200, 200)) * 0.01
    assert sl.grain_level(step) < 0.002
    assert abs(sl.grain_level(noise) - 0.01 * np.sqrt(1 - 1 / 81)) < 0.0005
    assert abs(sl.noise_level(noise) - 0.01) < 0.0005


@pytest.mark.parametrize("relief", ["features", "smooth"])
def test_feature_refinement_on_a_noisy_scan_is_right_or_left_undone(relief):
    """Issue 19, review of the geometry-only refinement: with 0.2 / 0.3 mm of noise along the normals, the brows'
    search found false contours 10-28 mm off, and every view refined on the same geometry agreed on them (the
    spread rule cannot see it). Per view (the designed points plus a detector-like error: 1.5 mm shared by the
    views, 0.5 mm each) refine_features, combined, then refine_geometry(features=True), as the geometry-only
    path runs. Either the result meets the goals on the points the refinement moved (each within 5 mm, the inner
    mean within 2 mm) or the refinement left them where the detector put them."""
    head = synth_head(0, texture_size_px=16, relief=relief)
    truth = head.landmarks68_m
    for sigma_mm in (0.2, 0.3):
        scan = _with_normal_noise(head, sigma_mm, 0)
        rng = np.random.default_rng([0, 7])
        bias = rng.standard_normal((68, 2)) * 1.5 / np.sqrt(2) / 1000.0
        raw, refined = [], []
        for _ in range(3):
            p = truth.copy()
            p[:, :2] += bias + rng.standard_normal((68, 2)) * 0.5 / 1000.0
            raw.append(p)
            refined.append(sl.refine_features(scan, p))
        raw, refined = np.array(raw), np.array(refined)
        combined_raw = raw.mean(0)
        final = sl.refine_geometry(scan, refined.mean(0), features=True)
        unrefined = sl.refine_geometry(scan, combined_raw, features=False)
        moved = np.any(refined != raw, axis=(0, 2)) | np.any(sl.refine_features(scan, refined.mean(0)) != refined.mean(0), axis=1)
        err = np.linalg.norm(final - truth, axis=1) * 1000.0
        inner = np.zeros(68, bool)
        inner[17:68] = True
        worst = int(np.argmax(np.where(moved & inner, err, -1.0)))
        assert not (moved & inner).any() or err[worst] <= 5.0, (relief, sigma_mm, worst, err[worst])
        # the refinement does not pull the inner mean past the goal (the unmoved points: as without it)
        err_unrefined = np.linalg.norm(unrefined - truth, axis=1) * 1000.0
        assert err[inner].mean() <= max(2.0, err_unrefined[inner].mean()), (relief, sigma_mm, err[inner].mean())


def _refined_per_view(scan, truth: np.ndarray, n_views: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The geometry-only path on detector-like views (the designed points plus 1.5 mm shared by the views and 0.5 mm
    each): per view refine_features, combined, refine_geometry(features=True). (moved (68,) in any view, inner
    17-67 errors in mm after, and without the feature refinement)."""
    rng = np.random.default_rng([0, 7])
    bias = rng.standard_normal((68, 2)) * 1.5 / np.sqrt(2) / 1000.0
    raw = []
    for _ in range(n_views):
        p = truth.copy()
        p[:, :2] += bias + rng.standard_normal((68, 2)) * 0.5 / 1000.0
        raw.append(p)
    refined = np.array([sl.refine_features(scan, p) for p in raw])
    moved = np.any(refined != np.array(raw), axis=(0, 2))
    final = sl.refine_geometry(scan, refined.mean(0), features=True)
    unrefined = sl.refine_geometry(scan, np.array(raw).mean(0), features=False)
    err = np.linalg.norm(final - truth, axis=1)[17:68] * 1000.0
    return moved, err, np.linalg.norm(unrefined - truth, axis=1)[17:68] * 1000.0


def test_feature_refinement_still_runs_on_a_clean_relief_scan():
    """The other side of the noisy-scan test (which passes when nothing is refined): on the clean relief head the
    same per-view detections are refined (brows, mouth and eye corners move) and the inner mean error falls."""
    head = synth_head(0, texture_size_px=16, relief="features")
    moved, err, err_unrefined = _refined_per_view(head, head.landmarks68_m, 3)
    for group in (range(17, 27), range(48, 68), (36, 39, 42, 45)):
        assert moved[list(group)].any(), list(group)
    assert err.mean() < err_unrefined.mean(), (err.mean(), err_unrefined.mean())


def _fine_face(seed: int, relief: str):
    """A procedural head on a mesh of 0.7 mm edges on the face (400 rows), its faces cut to the front of the head
    (what the searches' windows see; the rest only costs time): a range scan's resolution."""
    head = synth_head(seed, texture_size_px=16, relief=relief, resolution=400)
    lm, c = head.landmarks68_m, head.vertices_m[head.faces].mean(axis=1)
    keep = (c[:, 2] > lm[30, 2] - 0.09) & (np.abs(c[:, 0] - lm[30, 0]) < 0.085) & (c[:, 1] > lm[8, 1] - 0.03)
    return dataclasses.replace(head, faces=head.faces[keep & (c[:, 1] < lm[19, 1] + 0.05)])


def test_feature_refinement_runs_on_a_fine_scan_with_range_scan_noise():
    """Issue 19, the noise floors recalibrated: a fine relief scan (0.7 mm mesh) with 0.1 mm of noise along the
    normals, the low end of a real range scan's, is still refined (brows, mouth and eye corners move) and the inner
    mean error falls; the floors before refused its brows and eye corners (their grain ratios 17-24 and 29-43
    against floors of 35 and 40)."""
    head = _fine_face(0, "features")
    moved, err, err_unrefined = _refined_per_view(_with_normal_noise(head, 0.1, 0), head.landmarks68_m, 2)
    for group in (range(17, 27), range(48, 68), (36, 39, 42, 45)):
        assert moved[list(group)].any(), list(group)
    assert err.mean() < err_unrefined.mean() and err.max() <= 5.0, (err.mean(), err_unrefined.mean(), err.max())


def _detected(truth: np.ndarray, seed: int) -> np.ndarray:
    """The designed points with a detector-like error (1.5 mm rms in x / y)."""
    p = truth.copy()
    p[:, :2] += np.random.default_rng([seed, 7]).standard_normal((68, 2)) * 1.5 / np.sqrt(2) / 1000.0
    return p


def test_mouth_is_refined_where_the_slit_is_deep_on_any_mesh():
    """Issue 19 (mouth19): the slit's curvature floor was set on the 1.9 mm default mesh; on a 0.7 mm mesh a smooth
    head's lip junction passes it (966 /m against 400) and its mouth was "refined" 6-7 mm off. The slit must also
    be a groove of SLIT_MIN_DEPTH_M both sides (slit_depth_m; the smooth heads' lip junction 1.1-2.3 mm deep, the
    relief heads' slit 3.3-5.1 mm): the smooth head keeps its detected mouth on the fine mesh and the default one,
    the relief head's mouth is still refined on the fine mesh and its error falls (judged against the designed
    points)."""
    mouth = list(range(48, 68))
    for head in (_fine_face(0, "smooth"), synth_head(0, texture_size_px=16)):
        det = _detected(head.landmarks68_m, 0)
        assert np.array_equal(sl.refine_features(head, det)[mouth], det[mouth])
    head = _fine_face(1, "features")
    det = _detected(head.landmarks68_m, 1)
    out = sl.refine_features(head, det)
    moved = np.any(out[mouth] != det[mouth], axis=1)
    err_in, err = (np.linalg.norm(x[mouth] - head.landmarks68_m[mouth], axis=1) * 1000.0 for x in (det, out))
    assert moved.all() and err.mean() < err_in.mean(), (np.round(err_in, 1), np.round(err, 1))  # 1.44 -> 1.35 mm
    # the subnasale on the columella, not on the vermilion's step above 51 (was 9.1 mm off), and 32 / 34 on the
    # nose's lower outline, not traced down the philtrum (34: 5.7 mm off)
    nose = sl.refine_lower_nose(head, out)
    err_nose_in, err_nose = (np.linalg.norm(x[31:36] - head.landmarks68_m[31:36], axis=1) * 1000.0 for x in (out, nose))
    assert err_nose.max() <= max(err_nose_in.max(), 3.5), (np.round(err_nose_in, 1), np.round(err_nose, 1))


def test_lid_points_and_a_blunt_slit_are_found_where_the_300w_markup_puts_them():
    """Issue 19 (seeds19), geometry-only relief heads on their default mesh: the detector's upper-lid point 44 sat
    4-5 mm along the lid toward the outer corner in every view of seed 3, and its lid margin was searched in that
    column (5.9 mm off, past refine_eyelids' bound); now in the 300-W column between the corners found on the
    geometry. Seed 8's slit reads 394 /m there, under SLIT_MIN_CURVATURE, but is 3.3 mm deep (a coarse mesh only
    blunts a groove): refined, where it was kept (4 mm high) before. Judged against the designed points."""
    head = synth_head(3, texture_size_px=16, relief="features")
    det = _detected(head.landmarks68_m, 3)
    det[44, 0] += 0.0045  # along the lid, as the shaded renders' detections put it
    out = sl.refine_eyelids(sl.refine_features(head, det))
    e_in, e = (np.linalg.norm(x[44] - head.landmarks68_m[44]) * 1000.0 for x in (det, out))
    assert e <= 2.0 and e < 0.5 * e_in, (e_in, e)
    head = synth_head(8, texture_size_px=16, relief="features")
    mouth = list(range(48, 68))
    det = _detected(head.landmarks68_m, 8)
    det[mouth, 1] += 0.004
    out = sl.refine_features(head, det)
    err_in, err = (np.linalg.norm(x[mouth] - head.landmarks68_m[mouth], axis=1) * 1000.0 for x in (det, out))
    assert np.any(out[mouth] != det[mouth], axis=1).all() and err.mean() < 0.5 * err_in.mean(), (err_in, err)


def test_lower_nose_is_left_alone_where_the_scans_grain_drowns_it():
    """refine_lower_nose's noise floor: with 0.3 mm of noise along the normals the lower nose is still refined and
    its error falls; with 1 mm (the nose tip's convexity below NOSE_TIP_MIN_SNR grains) the alae 31 / 35 and
    32 / 34 keep the detections (before: moved onto the noise)."""
    head = synth_head(0, texture_size_px=32)
    truth = head.landmarks68_m
    det = truth.copy()
    det[31, 0] += 0.0045
    det[35, 0] -= 0.0045
    det[31:36, 1] += 0.003
    e_in = np.linalg.norm(det[31:36] - truth[31:36], axis=1) * 1000.0
    for sigma_mm in (0.3, 1.0):
        scan = _with_normal_noise(head, sigma_mm, 0)
        out = sl.refine_lower_nose(scan, det)
        e = np.linalg.norm(out[31:36] - truth[31:36], axis=1) * 1000.0
        if sigma_mm < 1.0:
            assert e.mean() < 0.8 * e_in.mean(), (sigma_mm, np.round(e, 2))
        else:
            assert np.array_equal(out[[31, 32, 34, 35]], det[[31, 32, 34, 35]]), np.round(e, 2)
            assert e.mean() <= e_in.mean() + 0.5, np.round(e, 2)


def test_lower_nose_and_bridge_top_are_put_back_on_the_heads_anatomy():
    # the procedural heads' designed landmarks (300-W markup on their anatomy) as the truth; the input is the truth
    # moved as the detector's convention moves it (31 / 35 medially, the lower nose up, 27 onto the nasion); the
    # second head is turned 10 degrees in the scan's frame (the lower nose is searched in the face's frame)
    c, s = np.cos(np.radians(10.0)), np.sin(np.radians(10.0))
    for seed, turn in ((0, np.eye(3)), (1, np.eye(3)), (0, np.array([[c, 0.0, s], [0.0, 1.0, 0.0], [-s, 0.0, c]]))):
        head = sl.rotate_scan(synth_head(seed, texture_size_px=32), turn)
        truth = head.landmarks68_m
        eyes = float(np.linalg.norm(truth[36:42].mean(0) - truth[42:48].mean(0)))
        det = truth.copy()
        det[31] += turn @ [0.0045, 0.0, 0.0]
        det[35] -= turn @ [0.0045, 0.0, 0.0]
        det[31:36, 1] += 0.003
        det[27, 1] += 0.005
        out = sl.refine_lower_nose(head, sl.refine_nose(head, det))
        e_in = np.linalg.norm(det - truth, axis=1) * 1000.0
        e = np.linalg.norm(out - truth, axis=1) * 1000.0
        # measured against the designed points on the triangles (landmarks68_surface): 31-35 mean 2.8 / 1.6 mm from
        # 4.0 mm in (seeds 0, 1; the steep underside of the nose turns 1-2 mm in y into as much in z)
        assert e[31:36].max() <= 3.5 and e[31:36].mean() < 0.8 * e_in[31:36].mean(), (seed, np.round(e[27:36], 2))
        assert e[27] <= 2.5 and e[27] < 0.5 * e_in[27], (seed, e[27])
        assert np.array_equal(out[[*range(0, 27), *range(36, 68)]], det[[*range(0, 27), *range(36, 68)]])
        # a point further than the move bound from what the geometry says keeps its input
        far = det.copy()
        far[31, 0] += 0.3 * eyes
        assert np.array_equal(sl.refine_lower_nose(head, far)[31], far[31])


def test_jaw_sides_follow_the_faces_mid_plane_on_a_turned_head():
    # a head turned 30 degrees toward +x in the scan's frame: its nose sits further toward +x than its chin, so the
    # scan's plane x = the nose's x (the rule before mid_plane) puts jaw points 9 and 10 (the subject's left of the
    # chin) on the right side and drops them in every view. The "detections" are the truth projected into views
    # around the face's front, so every point lifts onto its designed position: each jaw point must be combined
    # there, from views on its own side of the face's mid-plane.
    from datagen.head_pose import rotation_xyz
    from renderers.camera import framed_camera, project_points

    turn = rotation_xyz(yaw_deg=30.0)
    head = sl.rotate_scan(synth_head(0, texture_size_px=32), turn)
    truth = head.landmarks68_m
    nose_x = float(np.median(truth[27:31, 0]))
    assert truth[9, 0] < nose_x and truth[10, 0] < nose_x  # the old rule's wrong side (left points on -x of it)
    views, dets = [], []
    for pitch, yaw in ((0.0, 30.0), (0.0, 10.0), (0.0, 50.0), (12.0, 30.0), (-10.0, 30.0)):
        cam = framed_camera(truth, 256, 256, pitch, yaw, fill=0.75)
        px, _ = project_points(cam.K_array, cam.world_to_camera_array, truth)
        blank = np.zeros((256, 256, 3), np.float32)
        views.append(sl.ViewRender(pitch, yaw, cam, blank, np.ones((256, 256), np.float32), blank))
        dets.append(px)
    side = sl.mid_plane(np.where(np.arange(68)[:, None] >= 17, truth, np.nan), truth[27:31])
    assert all(side(truth[i]) < 0 for i in sl.JAW_RIGHT) and all(side(truth[i]) > 0 for i in sl.JAW_LEFT)
    combined, _, used = sl.combine_views(head, views, dets)
    e = np.linalg.norm(combined - truth, axis=1) * 1000.0
    assert np.all(used[JAW] >= 1) and e[JAW].max() < 0.5, np.round(e[JAW], 2)


def test_scan_json_confidence_is_validated_and_round_trips(tmp_path: Path):
    scan = synth_head(0, texture_size_px=32, resolution=32)
    conf = np.linspace(0.0, 1.0, 68)
    out = write_scan(dataclasses.replace(scan, landmarks68_confidence=conf), tmp_path / "s")
    back = load_scan(out)
    assert np.allclose(back.landmarks68_confidence, conf)
    data = json.loads((out / "scan.json").read_text())
    for bad in ([0.5] * 67, [1.5] + [0.5] * 67, ["x"] * 68):
        (out / "scan.json").write_text(json.dumps({**data, "landmarks68_confidence": bad}))
        with pytest.raises(ValueError, match="landmarks68_confidence"):
            load_scan(out)
    (out / "scan.json").write_text(json.dumps({k: v for k, v in data.items() if k != "landmarks68"}))
    with pytest.raises(ValueError, match="without 'landmarks68'"):
        load_scan(out)


def test_scan_json_spread_is_validated_and_round_trips(tmp_path: Path):
    """``landmarks68_spread_mm``: 68 numbers >= 0, null where fewer than 2 views counted (NaN in memory), written to 3
    decimals; malformed lists are refused naming the key."""
    scan = synth_head(0, texture_size_px=32, resolution=32)
    spread = np.linspace(0.0, 6.8, 68)
    spread[5] = np.nan
    out = write_scan(dataclasses.replace(scan, landmarks68_spread_mm=spread), tmp_path / "s")
    data = json.loads((out / "scan.json").read_text())
    assert data["landmarks68_spread_mm"][5] is None and data["landmarks68_spread_mm"][67] == 6.8
    back = load_scan(out).landmarks68_spread_mm
    assert np.isnan(back[5]) and np.allclose(np.delete(back, 5), np.delete(np.round(spread, 3), 5))
    for bad in ([0.5] * 67, [-0.1] + [0.5] * 67, [True] * 68, ["x"] * 68):
        (out / "scan.json").write_text(json.dumps({**data, "landmarks68_spread_mm": bad}))
        with pytest.raises(ValueError, match="'landmarks68_spread_mm' must be a list of 68 numbers >= 0"):
            load_scan(out)
    (out / "scan.json").write_text(json.dumps({k: v for k, v in data.items() if k not in ("landmarks68",
                                                                                        "landmarks68_surface")}))
    with pytest.raises(ValueError, match="'landmarks68_spread_mm' without 'landmarks68'"):
        load_scan(out)


# --------------------------------------------------------------------------- found from renders


@pytest.mark.mitsuba
@pytest.mark.slow
def test_landmarks_of_textured_heads(heads, found):
    for seed, scan in heads.items():
        e = _errors_mm(found[seed], scan.landmarks68_m)
        print(f"seed {seed}: inner mean {e[INNER].mean():.2f} max {e[INNER].max():.2f} mm, jaw mean "
              f"{e[JAW].mean():.2f} max {e[JAW].max():.2f} mm, spread median {np.median(found[seed].spread_mm):.1f} mm")
        print("   " + ", ".join(f"{g} {e[list(r)].mean():.2f}" for g, (r, _) in GROUP_MEAN_MM.items()))
        assert e[INNER].mean() <= INNER_MEAN_MM and e[INNER].max() <= INNER_MAX_MM
        for r, bound in GROUP_MEAN_MM.values():
            assert e[list(r)].mean() <= bound
        f = found[seed]
        # the ids are OBJ v indices of the nearest corners of the surface points' triangles, the positions the
        # surface points; confidence falls with the spread
        assert np.array_equal(np.asarray(scan.source_vertex_ids)[f.vertex_ids], f.source_vertex_ids)
        assert np.all(np.any(scan.faces[f.surface.face_ids] == f.vertex_ids[:, None], axis=1))
        assert np.allclose(f.surface.interpolate(scan.vertices_m, scan.faces), f.positions_m)
        assert np.all((f.confidence >= 0) & (f.confidence <= 1))
        lo, hi = f.spread_mm <= np.median(f.spread_mm), f.spread_mm > np.median(f.spread_mm)
        assert f.confidence[lo].mean() > f.confidence[hi].mean()


@pytest.mark.mitsuba
@pytest.mark.slow
def test_landmarks_of_geometry_only_heads_are_refused_as_unreliable(heads, found, detector):
    """Geometry-only heads (grey) still show a face on the shaded renders, but its landmarks are too far off to
    align with: the reliability rule (the views' disagreement, which the scan itself shows) refuses them and
    accepts the same heads textured. The refusal is checked against the truth: what it refuses misses the goals."""
    means = []
    for seed, scan in heads.items():
        grey = dataclasses.replace(_withheld(scan), diffuse_albedo=np.full((16, 16, 3), 0.5, np.float32))
        assert sl.geometry_only(grey) and not sl.geometry_only(scan)
        with pytest.raises(sl.UnreliableLandmarksError, match="landmarks not reliable") as refused:
            sl.find_landmarks(grey, detector=detector)
        f = refused.value.found
        e = _errors_mm(f, scan.landmarks68_m)
        print(f"geometry only, seed {seed}: inner mean {e[INNER].mean():.2f} max {e[INNER].max():.2f} mm, "
              f"jaw mean {e[JAW].mean():.2f} mm; inner spread median {np.median(f.spread_mm[INNER]):.2f} mm "
              f"(textured {np.median(found[seed].spread_mm[INNER]):.2f} mm)")
        assert e[INNER].mean() > INNER_MEAN_MM or e[INNER].max() > INNER_MAX_MM  # refused for a reason
        assert sl.reliability_problem(found[seed]) is None  # the textured head passes (goals met: see above)
        assert f.views_with_face >= 2
        assert e[INNER].mean() <= GEOMETRY_INNER_MEAN_MM
        assert np.median(e[36:48]) <= 8.0  # the eye sockets are found on the shaded geometry alone
        means.append(e[INNER].mean())
    assert np.mean(means) <= GEOMETRY_MEAN_OF_HEADS_MM


@pytest.mark.mitsuba
@pytest.mark.slow
def test_orientation_is_recovered_from_the_face(detector):
    scan = synth_head(2)
    to_ours = np.array([[1.0, 0, 0], [0, 0, 1], [0, -1, 0]])  # a Z-up scan facing -Y, as DCC tools export
    source = sl.rotate_scan(scan, to_ours.T)
    assert np.array_equal(sl.find_orientation(source, detector=detector), to_ours)


@pytest.mark.mitsuba
@pytest.mark.slow
def test_uv_skin_mask_matches_the_heads_true_mask(heads, found):
    scan = heads[0]
    skin, face = sl.uv_masks(_withheld(scan), found[0], size_px=256)
    import cv2

    from datagen.face_masks import iou

    truth = cv2.resize(scan.skin_mask, (256, 256), interpolation=cv2.INTER_AREA)
    region = face > 0.5
    inside = iou(skin[region], truth[region])
    print(f"UV skin mask IoU with the true mask inside the face region {inside:.3f}, whole map {iou(skin, truth):.3f}")
    assert inside >= 0.8
    assert np.all(skin <= face + 1e-6)  # skin lies inside the face region
    # nothing on the back of the head votes: texels whose surface faces away from every view stay 0
    back = sl.texel_surface(scan, 256)
    behind = back.valid & (back.normals[..., 2] < -0.5)
    assert behind.any() and float(skin[behind].max()) == 0.0


@pytest.mark.mitsuba
@pytest.mark.slow
def test_cli_annotates_and_refuses_the_bunny(tmp_path: Path, detector, capsys):
    from datagen.cli import main
    from datagen.scan_landmarks_cli import annotate
    from renderers.exchange.obj import read_obj, write_obj

    # an open head (cut neck, open mouth, like real scans) without landmarks: annotated in place, every other
    # scan.json key kept; the inner lips, whose rays go through the mouth slit, land on the lips' rim
    truth = synth_head(1, texture_size_px=256, open_neck=True, open_mouth=True)
    folder = write_scan(_withheld(truth), tmp_path / "head")
    summary = annotate(folder, masks=True, detector=detector)
    back = load_scan(folder)
    assert back.landmarks68_vertex_ids is not None and back.landmarks68_confidence is not None
    # written as points on the triangles (landmarks68_surface), the vertex ids their nearest corners
    assert back.landmarks68_surface is not None
    corners = back.vertices_m[back.faces[back.landmarks68_surface.face_ids]]
    near = np.linalg.norm(corners - back.landmarks68_m[:, None], axis=2).min(axis=1)
    assert np.allclose(np.linalg.norm(back.vertices_m[landmark_vertex_ids(back)] - back.landmarks68_m, axis=1), near)
    e = np.linalg.norm(back.landmarks68_m - truth.landmarks68_m, axis=1) * 1000.0
    with capsys.disabled():
        print(f"open head: inner mean {e[INNER].mean():.2f} mm, inner lips 60-67 mean {e[60:].mean():.2f} mm")
    assert e[INNER].mean() <= OPEN_INNER_MEAN_MM and e[60:].mean() <= OPEN_INNER_LIPS_MM
    assert summary["masks"] == ["face_mask.png"]  # skin_mask.png existed and was kept
    assert json.loads((folder / "scan.json").read_text())["licence"] == "CC0-1.0"
    # the bunny: refused in one line, scan.json untouched
    pkg = pytest.importorskip("pymeshlab")
    src = Path(pkg.__file__).parent / "tests" / "sample_meshes"
    obj = read_obj(src / "bunny10k_textured.obj")
    bunny = tmp_path / "bunny"
    bunny.mkdir()
    write_obj(bunny / "mesh.obj", obj.positions * 0.01, obj.texcoords, obj.face_v, obj.face_vt)  # cm -> m
    shutil.copy(src / "TextureDouble_A.png", bunny / "diffuse_albedo.png")
    capsys.readouterr()
    assert main(["scan", "landmarks", str(bunny)]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and err[0].startswith(f"ERROR {bunny}: no face found in 3 views")
    assert not (bunny / "scan.json").exists()


def _as_topology(scan, ids: tuple[int, ...], n_vertices: int):
    """``scan`` re-indexed so that its designed landmarks sit at ``ids`` of an ``n_vertices``-long vertex list
    (extra vertices on small triangles inside the head), source ids = the list itself."""
    v, f, uv, nrm = scan.vertices_m, scan.faces, scan.uvs, scan.vertex_normals
    lm = np.array(landmark_vertex_ids(scan), np.int64)
    n_extra = n_vertices - len(v)
    assert n_extra >= 3 + 68
    extra_v = np.random.default_rng(1).uniform(-0.01, 0.01, (n_extra, 3))  # a strip of triangles inside the head
    allv = np.concatenate([v, extra_v])
    # a closed mouth's inner lips may share a vertex; a topology has one per landmark: copy it onto an extra one
    seen: set[int] = set()
    for k, i in enumerate(lm.tolist()):
        if i in seen:
            lm[k] = n_vertices - 1 - k
            allv[lm[k]] = v[i]
        seen.add(int(lm[k]))
    strip = len(v) + np.arange(n_extra - 2)[:, None] + np.arange(3)[None]
    allf = np.concatenate([f, strip])
    order = np.full(n_vertices, -1, np.int64)  # new index -> old index
    order[list(ids)] = lm
    rest = np.setdiff1d(np.arange(n_vertices), lm)
    order[order < 0] = rest
    new_of_old = np.empty(n_vertices, np.int64)
    new_of_old[order] = np.arange(n_vertices)
    pad = lambda a, fill: np.concatenate([a, np.full((n_extra, a.shape[1]), fill)])[order]  # noqa: E731
    return dataclasses.replace(scan, vertices_m=allv[order], faces=new_of_old[allf], uvs=pad(uv, 0.5),
                               vertex_normals=pad(nrm, 0.0), source_vertex_ids=np.arange(n_vertices),
                               landmarks68_m=None, landmarks68_vertex_ids=None, landmarks68_surface=None)


def test_topology_preset_gives_the_published_ids_and_checks_the_face():
    ict = next(p for p in sl.PRESETS if p.name == "ict-facekit")
    scan = synth_head(0, texture_size_px=32, resolution=64)
    n = next(c for c in (6706, 9409, 26719) if c >= len(scan.vertices_m) + 3 + 68)  # ICT-FaceKit's variants
    quads = np.asarray(ICT_LANDMARK_QUADS, np.int64)  # its fingerprint, fan-triangulated onto the mesh

    def with_quads(s: Scan) -> Scan:
        return dataclasses.replace(s, faces=np.concatenate([s.faces, quads[:, :3], quads[:, [0, 2, 3]]]))

    head = with_quads(_as_topology(scan, ict.landmarks68, n))
    hit = sl.preset_landmarks(head)
    assert hit is not None and hit[0].name == "ict-facekit"
    f = sl.from_preset(head, hit[1])
    assert np.allclose(f.positions_m, scan.vertices_m[landmark_vertex_ids(scan)])  # the designed vertices, exactly
    # same topology, but the published ids land on another face's vertices: refused, detection takes over
    shuffled = with_quads(_as_topology(scan, tuple(np.random.default_rng(0).permutation(ict.landmarks68)), n))
    assert sl.preset_landmarks(shuffled) is None
    # the paper's preset only for the paper's layout
    assert all(p.layout != "toolkit" for p in sl.PRESETS)
    assert sl.preset_landmarks(scan) is None  # 64-row synthetic head: no known topology


def test_paper_layout_gets_the_release_preset(tmp_path: Path):
    from datagen.scan_landmarks_cli import annotate
    from renderers.exchange.obj import read_obj
    from renderers.scan import write_paper_layout

    paper = next(p for p in sl.PRESETS if p.name == "opendelight-release")
    scan = synth_head(1, texture_size_px=32, resolution=48)
    head = _as_topology(scan, paper.landmarks68, max(max(paper.landmarks68) + 1, len(scan.vertices_m) + 3 + 68))
    folder = write_paper_layout(head, tmp_path / "paper", units_per_metre=1000.0)
    # earlier surface landmarks (each at a corner of a triangle of its vertex) must not outlive the preset's ids
    faces = read_obj(folder / "final_hack_aligned.obj").face_v
    stale = [[int(np.argwhere(faces == i)[0, 0]), 0.0, 0.0] for i in paper.landmarks68]
    stale_ids = [int(faces[t, 0]) for t, _, _ in stale]
    data = json.loads((folder / "scan.json").read_text())
    (folder / "scan.json").write_text(json.dumps({**data, "landmarks68": stale_ids, "landmarks68_surface": stale}))
    assert load_scan(folder).landmarks68_surface is not None
    summary = annotate(folder)  # no renders: the preset gives the landmarks
    assert "landmarks68_surface" not in json.loads((folder / "scan.json").read_text())
    assert summary["preset"] == "opendelight-release"
    back = load_scan(folder)
    assert list(back.landmarks68_vertex_ids) == list(paper.landmarks68)
    assert np.allclose(back.landmarks68_m, scan.vertices_m[landmark_vertex_ids(scan)], atol=1e-6)
    assert back.landmarks68_surface is None  # a preset gives vertex ids only
    assert np.all(back.landmarks68_confidence == 1.0)


def test_reliable_only_needs_two_views():
    """The reliability rule counts landmarks seen in 2 or more views, so one face view admits only scans it refuses:
    ``min_views`` 1 is refused with ``reliable_only`` and allowed without it."""
    with pytest.raises(ValueError, match="min_views must be >= 2 with reliable_only"):
        sl.LandmarkOptions(min_views=1)
    assert sl.LandmarkOptions(min_views=1, reliable_only=False).min_views == 1


def test_stored_spread_carries_the_two_view_rule():
    """``landmarks68_spread_mm`` is written null where fewer than 2 views counted, so the rule on the stored spread
    (what ``scan check`` has) agrees with the search's rule (which has the view counts); a preset keeps its zeros."""
    from renderers.scan import inner_spread_problem

    rng = np.random.default_rng(0)
    spread = rng.uniform(0.5, 1.0, 68)
    used = np.full(68, 3, np.int64)
    used[17:47] = 1  # 30 inner landmarks seen once: spread 0 there, as the search leaves it
    spread[used == 1] = 0.0
    spread[47:] = 3.0  # the 21 counted inner landmarks disagree
    zeros = np.zeros((68, 3))
    found = sl.FoundLandmarks(source_vertex_ids=np.arange(68), vertex_ids=np.arange(68), positions_m=zeros,
                              combined_m=zeros, confidence=np.ones(68), spread_mm=spread, views_used=used,
                              views_with_face=5)
    stored = sl.stored_spread_mm(found)
    assert np.isnan(stored[used < 2]).all() and np.array_equal(stored[used >= 2], spread[used >= 2])
    searched = inner_spread_problem(spread, counted=used >= 2)
    assert searched is not None and inner_spread_problem(stored) == searched
    assert inner_spread_problem(spread) is None  # the zeros of single views would have hidden it
    preset = dataclasses.replace(found, spread_mm=np.zeros(68), views_used=np.zeros(68, np.int64), views_with_face=0)
    assert np.array_equal(sl.stored_spread_mm(preset), np.zeros(68))


def test_a_brow_under_the_floor_is_refined_when_its_partner_clears_it():
    """Issue 19 (brow19), geometry-only relief heads on their default mesh: seed 7's right brow reads 0.16-0.17 at
    its upper contour, at MIN_DETAIL_SLOPE, so it was never refined and a detection 4 mm high stayed (6.9 mm in the
    user-form run) while the left brow, well above the floor, was. One brow in the geometry says the face has brows
    (the floor is what tells a relief head from a smooth one): the other is refined when its evidence reaches
    BROW_PARTNER_LEVEL of its partner's. Judged against the designed points; the smooth head keeps its brows."""
    brows = list(range(17, 27))
    for relief in ("features", "smooth"):
        head = synth_head(7, texture_size_px=16, relief=relief)
        det = _detected(head.landmarks68_m, 7)
        det[17:22, 1] += 0.004  # the right brow high, as the shaded renders' detections put it
        out = sl.refine_features(head, det)
        if relief == "smooth":
            assert np.array_equal(out[brows], det[brows])
            continue
        err_in, err = (np.linalg.norm(x[17:22] - head.landmarks68_m[17:22], axis=1) * 1000.0 for x in (det, out))
        assert err.max() <= 2.0 and err.mean() < 0.5 * err_in.mean(), (np.round(err_in, 1), np.round(err, 1))


def test_lower_nose_detected_as_a_whole_too_high_is_refined():
    """Issue 19 (nose19): the detector misplaces the lower nose as a whole (relief seed 3 on the 0.7 mm mesh: 31-35
    all 10-17 mm high); the alae found on the geometry lay further from their detections than
    LOWER_NOSE_MAX_MOVE_EYES and were refused (35 kept 12 mm off; here 32 / 34 kept 8.2 mm off); measured after the
    subnasale's own move they are refined."""
    head = synth_head(0, texture_size_px=16)
    truth = head.landmarks68_m
    eyes = float(np.linalg.norm(truth[36:42].mean(0) - truth[42:48].mean(0)))
    det = truth.copy()
    det[31:36, 1] += 0.13 * eyes  # the whole lower nose high (33 still within the bound)
    det[31, 0] += 0.1 * eyes  # and the alae medially: 0.16 eyes from the designed points
    det[35, 0] -= 0.1 * eyes
    out = sl.refine_lower_nose(head, sl.refine_nose(head, det))
    e_in, e = (np.linalg.norm(x[31:36] - truth[31:36], axis=1) * 1000.0 for x in (det, out))
    assert np.all(np.linalg.norm(det[[31, 35], :2] - truth[[31, 35], :2], axis=1) > sl.LOWER_NOSE_MAX_MOVE_EYES * eyes)
    assert e.max() <= 4.0 and np.all(e < 0.5 * e_in), (np.round(e_in, 2), np.round(e, 2))
    # a point moved far on its own (not with 33) still keeps its input
    far = det.copy()
    far[35, 0] += 0.3 * eyes
    assert np.array_equal(sl.refine_lower_nose(head, sl.refine_nose(head, far))[35], far[35])


def test_lower_nose_with_the_subnasale_alone_misdetected_is_refined():
    """Issue 19 (mend19, review18): the alae's move bound measured only after 33's move refused right alae where 33
    alone was misdetected (default seed 1: 33 detected 7.3 mm high, the alae a little low; found 1.1 / 1.0 mm off,
    refused, kept 3.65 mm off). Each may also lie within the bound of its own detection: refined, error halved;
    judged against the designed points."""
    for seed, high_eyes in ((1, 0.12), (2, 0.10)):
        head = synth_head(seed, texture_size_px=16)
        truth = head.landmarks68_m
        eyes = float(np.linalg.norm(truth[36:42].mean(0) - truth[42:48].mean(0)))
        det = truth.copy()
        det[33, 1] += high_eyes * eyes  # the subnasale alone high (within the bound)
        det[[31, 35], 1] -= 0.06 * eyes  # the alae a little low: 0.16-0.18 eyes from 33's move
        out = sl.refine_lower_nose(head, det)
        e_in, e = (np.linalg.norm(x[[31, 33, 35]] - truth[[31, 33, 35]], axis=1) * 1000.0 for x in (det, out))
        # seed 1: alae 3.65 -> 1.1 / 1.0 mm, seed 2: 3.68 -> 2.2 / 1.8 mm (33: 7.3 -> 1.9, 6.1 -> 3.1 mm)
        assert e[[0, 2]].max() <= 2.5 and np.all(e < 0.65 * e_in), (seed, np.round(e_in, 2), np.round(e, 2))


def test_lower_outline_is_traced_only_toward_an_ala_kept():
    """review18 (nit): 32 / 34 lie half way from 33 to 31 / 35 on the nose's lower outline; they were traced toward
    the alae found even where the move bound then refused the ala (its detection kept), so 34 moved toward a point
    the refinement did not accept. Now an ala refused leaves its side's outline point at its detection too, and the
    other side is refined as before."""
    head = synth_head(0, texture_size_px=16)
    truth = head.landmarks68_m
    eyes = float(np.linalg.norm(truth[36:42].mean(0) - truth[42:48].mean(0)))
    det = truth.copy()
    det[31:36, 1] += 0.03 * eyes
    det[35, 0] += 0.3 * eyes  # far past the bound: 35 refused
    out = sl.refine_lower_nose(head, sl.refine_nose(head, det))
    assert np.array_equal(out[[34, 35]], det[[34, 35]])
    assert np.all(out[[31, 32, 33]] != det[[31, 32, 33]])


def test_ala_cut_off_by_a_scans_grain_is_rejoined():
    """Issue 19 (nose19): relief seed 9 on the 0.7 mm mesh with 0.2 mm of noise along the normals: the grain cuts the
    left ala's lower lobe (a tail of the convex region 1-2 mm wide, near ALA_LEVEL) off the region, and 35 went onto
    the wing's upper corner, 4.8 mm off (the held-out noise check's worst point); linked to the tip at
    ALA_LINK_LEVEL, the lobe is part of the region again. Judged against the designed points."""
    head = _fine_face(9, "features")
    truth = head.landmarks68_m
    scan = _with_normal_noise(head, 0.2, 9)
    det = sl.refine_nose(scan, _detected(truth, 9))
    out = sl.refine_lower_nose(scan, det)
    e = np.linalg.norm(out[31:36] - truth[31:36], axis=1) * 1000.0
    assert np.all(out[[31, 35]] != det[[31, 35]]) and e[[0, 4]].max() <= 3.0, np.round(e, 2)


def test_a_narrow_brow_on_a_coarse_mesh_is_refined_under_the_slope_floor():
    """Issue 19 (brow19b): on a 128-row mesh (2 mm edges) the brow band's edge is blunted: relief seed 7's brows read
    0.167 at their upper contour, 0.151 less the grain discount, under MIN_DETAIL_SLOPE on both sides, so neither was
    refined (the partner rule needs one that clears it) and the user-form run's brows stayed 6-7 mm off (inner max
    7.43 mm). The band's edge is narrow (its fall 4.2 mm wide at half height there) where the smooth head's brow ridge
    is broad (8.4 mm; 8.0-9.0 on every mesh and seed measured): a narrow brow needs only BROW_NARROW_MIN_SLOPE. Judged
    against the designed points; the smooth head whose ridge reads highest (seed 4: 0.14, above the narrow floor, 9.0
    mm wide) keeps its brows on the same mesh."""
    brows = list(range(17, 27))
    for relief, seed in (("features", 7), ("smooth", 4)):
        head = synth_head(seed, texture_size_px=16, relief=relief, resolution=128)
        det = _detected(head.landmarks68_m, seed)
        det[brows, 1] += 0.004  # both brows high, as the shaded renders' detections put them
        out = sl.refine_features(head, det)
        if relief == "smooth":
            assert np.array_equal(out[brows], det[brows])
            continue
        err_in, err = (np.linalg.norm(x[brows] - head.landmarks68_m[brows], axis=1) * 1000.0 for x in (det, out))
        assert np.any(out[brows] != det[brows], axis=1).all()
        assert err.max() <= 2.5 and err.mean() < 0.5 * err_in.mean(), (np.round(err_in, 1), np.round(err, 1))


def test_the_slit_is_searched_below_the_detected_upper_lip_on_a_coarse_mesh():
    """Issue 19 (mouth19): on a 128-row mesh (2.2 mm edges) relief seed 2's slit is blunted under both evidence floors
    (274-296 /m, 1.6-1.7 mm deep) while the hollow between the nose's base and the upper lip's bulge reads 3.0-3.3 mm
    deep: nearest a detected inner lip 4 mm high, the search took that hollow, 12 mm above the slit, in every view
    (the lower lip 10.5 mm off, the views agreeing). It lies above the detected upper lip 51, which the slit never
    does: the mouth keeps a detection no worse than it was (judged against the designed points)."""
    head = synth_head(2, texture_size_px=16, relief="features", resolution=128)
    mouth = list(range(48, 68))
    det = _detected(head.landmarks68_m, 2)
    det[[48, 54, *range(55, 68)], 1] += 0.004  # the inner / lower lip high, 51 not: the renders' detections (0.4-2.4 mm low)
    out = sl.refine_features(head, det)
    err_in, err = (np.linalg.norm(x[mouth] - head.landmarks68_m[mouth], axis=1) * 1000.0 for x in (det, out))
    assert err.max() <= err_in.max() + 0.5 and err.mean() <= err_in.mean() + 0.5, (np.round(err_in, 1), np.round(err, 1))


def test_a_geometry_only_scan_whose_views_disagree_on_the_mouth_is_refused():
    """Issue 19 (mouth19): the inner median can pass while the views disagree on the mouth (relief seed 2 on 128
    rows: inner median 1.10-1.16 mm, the outer lip's 1.64-2.70, its lower lip 7.7-10.5 mm off). On a geometry-only
    scan the outer lip's median spread has its own bound, scaled with the rule's; a textured scan is judged as
    before, and a mouth the views agree on passes."""
    from renderers.scan import LIP_RELIABLE_SPREAD_MM

    bound = sl.RELIABLE_INNER_SPREAD_MM
    ids = np.arange(68, dtype=np.int64)

    def found(lip_mm: float) -> sl.FoundLandmarks:
        spread = np.full(68, 0.3 * bound)
        spread[48:60] = lip_mm
        return sl.FoundLandmarks(source_vertex_ids=ids, vertex_ids=ids, positions_m=np.zeros((68, 3)),
                                 combined_m=np.zeros((68, 3)), confidence=np.full(68, 0.5), spread_mm=spread,
                                 views_used=np.full(68, 3), views_with_face=5)

    split = found(1.5 * LIP_RELIABLE_SPREAD_MM)
    assert np.median(split.spread_mm[17:68]) <= bound  # the inner median alone passes it
    assert "disagree on the mouth" in sl.reliability_problem(split, geometry_only_scan=True)
    assert sl.reliability_problem(split) is None  # textured: as before
    assert sl.reliability_problem(split, 2.0 * bound, geometry_only_scan=True) is None  # the bound scales
    assert sl.reliability_problem(found(0.5 * LIP_RELIABLE_SPREAD_MM), geometry_only_scan=True) is None


def test_the_inner_lip_is_put_at_the_slits_bottom_on_a_coarse_mesh():
    """Issue 19 (mouth19): on a 128-row mesh the crease's peak (∂²z/∂y² of the 0.7 mm-smoothed field) sits about 1.3
    mm above the groove's bottom, up its steep upper wall, so the inner lip 60-67 landed 3-4 mm in front of the slit
    (relief seeds 1 / 9 in the user-form run: 63 5.6 / 5.1 mm off, accepted). The inner lip is the slit's bottom:
    the lowest surface within SLIT_BOTTOM_EYES of the crease, in each point's column, as slit_depth_m reads it.
    Judged against the designed points (before: mean 2.81, max 3.59 mm)."""
    head = synth_head(9, texture_size_px=16, relief="features", resolution=128)
    det = head.landmarks68_m.copy()
    det[:, :2] += np.random.default_rng([9, 0]).standard_normal((68, 2)) * 1.5 / np.sqrt(2) / 1000.0
    det[[48, 54, *range(55, 68)], 1] += 0.003  # the inner / lower lip high, as the shaded renders' detections put it
    out = sl.refine_features(head, det)
    err = np.linalg.norm(out[60:68] - head.landmarks68_m[60:68], axis=1) * 1000.0
    assert np.any(out[60:68] != det[60:68], axis=1).all()
    assert err.mean() <= 1.5 and err.max() <= 2.5, np.round(err, 1)


def test_ala_link_does_not_reach_the_grain_beside_the_nose():
    """review18 of nose19: linked at ALA_LINK_LEVEL anywhere, the convex region took in grain blobs beside the ala
    (smooth seed 1 on the 0.7 mm mesh, 0.2 mm of noise: 35 went 16.2 mm out from the tip, the designed point
    13.5 mm, 3.6 mm off); the link is now sought only within ALA_LINK_REACH_EYES of the region holding the tip (the
    lobe's gap): 35 lies 13.3 mm out (2.4 mm off). Judged against the designed points, across the face (x)."""
    head = _fine_face(1, "smooth")
    truth = head.landmarks68_m
    scan = _with_normal_noise(head, 0.2, 1)
    det = sl.refine_nose(scan, _detected(truth, 1))
    out = sl.refine_lower_nose(scan, det)
    assert not np.array_equal(out[35], det[35])
    assert abs(out[35, 0] - truth[35, 0]) * 1000.0 <= 1.0, np.round((out[31:36] - truth[31:36]) * 1000.0, 2)
