"""Head pose from 3D landmarks (datagen.head_pose) and landmarks of a head posed off its scan's axes (issue 19).

Ground truth: rotations applied by the test (the fit must give them back), MediaPipe's canonical face posed
exactly, the procedural heads' designed landmarks (renderers.synth_scan), withheld from the search.
"""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest
from test_scan_landmarks import detector  # noqa: F401 (the module's MediaPipe detector fixture)

from datagen import scan_landmarks as sl
from datagen.head_pose import CANONICAL_MM, HeadPose, head_pose, rotation_xyz
from renderers.camera import framed_camera, project_points
from renderers.synth_scan import synth_head


def _angle_deg(a: np.ndarray, b: np.ndarray) -> float:
    return float(np.degrees(np.arccos(np.clip((np.trace(a.T @ b) - 1.0) / 2.0, -1.0, 1.0))))


def test_pose_angles_mean_what_they_say():
    up = np.array([0.0, 1.0, 0.0])
    front = np.array([0.0, 0.0, 1.0])
    assert (rotation_xyz(pitch_deg=10.0) @ front)[1] > 0.17  # looking up: the face's normal gains +Y
    assert (rotation_xyz(yaw_deg=10.0) @ front)[0] > 0.17  # turned toward +x
    assert (rotation_xyz(roll_deg=10.0) @ up)[0] < -0.17  # the face's up tilts toward -x
    rng = np.random.default_rng(0)
    for angles in rng.uniform(-30.0, 30.0, (20, 3)):
        r = rotation_xyz(*angles)
        pose = HeadPose(rotation=r, scale=1.0, translation_m=np.zeros(3), residual_mm=0.0, inliers=41)
        assert np.allclose((pose.pitch_deg, pose.yaw_deg, pose.roll_deg), angles, atol=1e-9)
        assert abs(pose.angle_deg - np.degrees(np.arccos((np.trace(r) - 1) / 2))) < 1e-9


def test_mean_face_posed_exactly_is_recovered_and_one_bad_landmark_does_not_tilt_it():
    rng = np.random.default_rng(1)
    canon = np.full((68, 3), np.nan)
    canon[27:68] = CANONICAL_MM / 1000.0
    for angles in rng.uniform(-15.0, 15.0, (5, 3)):
        r, scale, t = rotation_xyz(*angles), rng.uniform(0.8, 1.2), rng.uniform(-0.1, 0.1, 3)
        posed = scale * canon @ r.T + t
        pose = head_pose(posed)
        assert _angle_deg(pose.rotation, r) < 1e-4 and abs(pose.scale - scale) < 1e-9 and pose.residual_mm < 1e-6
        bad = posed.copy()
        bad[33] += r @ [0.0, 0.012, 0.0]  # the subnasale found 12 mm up
        bad[57] += r @ [0.0, 0.0, -0.008]  # the lower lip 8 mm deep
        worse = head_pose(bad)
        assert worse.inliers <= 39 and _angle_deg(worse.rotation, r) < 0.2
    assert head_pose(np.full((68, 3), np.nan)) is None


def test_pose_of_posed_heads_follows_the_applied_rotation():
    # the procedural heads' own landmarks: whatever their pose against the mean face, posing the head by R
    # changes the estimate by R (a rigid fit commutes with a rotation of its target)
    rng = np.random.default_rng(2)
    for seed in (0, 1, 2, 3):
        truth = synth_head(seed, texture_size_px=16, resolution=32).landmarks68_m
        rest = head_pose(truth)
        assert rest.angle_deg < 5.0  # upright heads: within a few degrees of the mean face's upright
        for angles in rng.uniform(-15.0, 15.0, (3, 3)):
            r = rotation_xyz(*angles)
            assert _angle_deg(head_pose(truth @ r.T).rotation, r @ rest.rotation) < 1e-4


def test_views_turned_back_see_the_unturned_scan_where_the_turned_one_was():
    head = synth_head(0, texture_size_px=16, resolution=32)
    r = rotation_xyz(8.0, -6.0, 5.0)
    turned = sl.rotate_scan(head, r)
    cam = framed_camera(turned.landmarks68_m, 64, 64, 10.0, -20.0)
    view = sl.ViewRender(
        10.0, -20.0, cam, np.zeros((64, 64, 3)), np.ones((64, 64)), np.tile([0.0, 0.0, 1.0], (64, 64, 1))
    )
    ids = np.arange(68, dtype=np.int64)
    found = sl.FoundLandmarks(
        ids,
        ids,
        turned.vertices_m[ids],
        turned.vertices_m[ids],
        np.ones(68),
        np.zeros(68),
        np.ones(68, np.int64),
        1,
        views=(view,),
        detections=(None,),
    )
    back = sl._turned_back(found, head, r)
    a, za = project_points(cam.K_array, cam.world_to_camera_array, turned.vertices_m)
    b, zb = project_points(back.views[0].camera.K_array, back.views[0].camera.world_to_camera_array, head.vertices_m)
    assert np.allclose(a, b, atol=1e-6) and np.allclose(za, zb, atol=1e-9)
    assert np.allclose(back.combined_m, head.vertices_m[ids]) and np.array_equal(back.positions_m, head.vertices_m[ids])
    assert np.allclose(back.views[0].normal[0, 0], r.T @ [0.0, 0.0, 1.0])


# Measured (bench/bench_landmark_accuracy.py --tilt 10, docs/scan_format.md): this head turned 10 degrees toward +x
# in its scan's frame, inner 17-67 max 10.3 mm in the scan's axes (the first pass alone), 3.7 mm after the second
# pass in the face's frame; untilted 3.7 mm.
@pytest.mark.mitsuba
@pytest.mark.slow
def test_landmarks_of_a_head_turned_in_its_scan_frame(detector):  # noqa: F811 (the imported fixture)
    head = sl.rotate_scan(synth_head(0), rotation_xyz(yaw_deg=10.0))
    scan = dataclasses.replace(head, landmarks68_m=None, landmarks68_vertex_ids=None)
    found = sl.find_landmarks(scan, detector=detector)
    e = np.linalg.norm(found.positions_m - head.landmarks68_m, axis=1)[17:] * 1000.0
    print(f"turned 10 deg: inner mean {e.mean():.2f} max {e.max():.2f} mm; estimated {found.head_pose.describe()}")
    assert found.passes == 2 and abs(found.head_pose.yaw_deg - 10.0) < 3.0
    assert e.mean() <= 2.0 and e.max() <= 5.0
    assert np.array_equal(np.asarray(scan.source_vertex_ids)[found.vertex_ids], found.source_vertex_ids)
    # the views come back in the scan's frame: the landmarks projected through them land on their detections
    view, det2d = found.views[0], found.detections[0]
    xy, _ = project_points(view.camera.K_array, view.camera.world_to_camera_array, found.combined_m)
    ok = np.all(np.isfinite(det2d), axis=1) & (np.arange(68) >= 17)
    assert np.median(np.linalg.norm(xy[ok] - det2d[ok], axis=1)) < 3.0


# Measured (bench/bench_landmark_accuracy.py --tilt 15 --orientation): seeds 0-3 posed +-15 degrees about x, y and z
# and written in a Z-up, -Y-facing user form are all turned back by find_orientation; with the frontal bound at 0.3
# eye distances (before) this head turned 15 degrees was refused (nose tip 0.34 eye distances across).
@pytest.mark.mitsuba
@pytest.mark.slow
def test_orientation_of_a_head_turned_15_degrees_in_user_axes(detector):  # noqa: F811 (the imported fixture)
    to_ours = np.array([[1.0, 0.0, 0.0], [0.0, 0.0, 1.0], [0.0, -1.0, 0.0]])  # Z up, face toward -Y
    head = sl.rotate_scan(synth_head(0), rotation_xyz(yaw_deg=15.0))
    assert np.array_equal(sl.find_orientation(sl.rotate_scan(head, to_ours.T), detector=detector), to_ours)


def test_a_landmark_in_no_view_is_named_in_the_refusal():
    combined = np.zeros((68, 3))
    combined[[5, 20]] = np.nan
    with pytest.raises(sl.NoFaceError, match=r"landmarks \[20\] hit the mesh in no view"):
        sl._require_all(combined, None, "scan", sl.INNER)  # the inner landmarks only (the jaw may come later)
    with pytest.raises(sl.NoFaceError, match=r"landmarks \[5, 20\]"):
        sl._require_all(combined, None, "scan")
