"""How a head sits in its scan's frame, from its 3D landmarks: a similarity fit to a published mean face.

A scan in user form is not posed exactly: after the importer found its up axis and facing (the 24 axis-aligned
turns, ``datagen.scan_landmarks.find_orientation``) the head can still be pitched, turned or tilted by 10–15° in
its own frame. :func:`head_pose` estimates that rotation from iBUG landmarks 27–67 (nose, eyes, lips; not the
jaw contour, a silhouette that moves with the view, nor the brows, whose iBUG markup follows the hair's upper
contour and the mean face's points do not) by a least-squares similarity fit (Umeyama 1991) to the same points
of MediaPipe's canonical face model (:data:`CANONICAL_MM`), then once more without the points whose residual is
an outlier (median + ``OUTLIER_K`` · 1.4826 · MAD): a landmark found a few millimetres off does not tilt the
frame.

The canonical face model is ``mediapipe/modules/face_geometry/data/canonical_face_model.obj`` of
https://github.com/google/mediapipe (Apache-2.0; centimetres, +Y up, face toward +Z, the subject's right on −x, as
our frame); :data:`CANONICAL_MM` holds its vertices at ``datagen.landmarks.MEDIAPIPE_TO_IBUG68[27:68]``, in mm.
On the procedural heads (renderers.synth_scan, seeds 0–9, their designed landmarks) the fit's pitch is −2.8 to
+1.3° (yaw and roll 0: both are symmetric), so "upright" here is the mean face's, within a few degrees of
theirs; ``datagen.scan_landmarks.find_landmarks`` only re-runs its views in the face's frame when the head is
off by more than ``LandmarkOptions.repose_deg``.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from hdri.sphere import rotation_x, rotation_y, rotation_z

POSE_IDS = np.arange(27, 68)
# MediaPipe canonical face model vertices (mm) at iBUG 27-67 (MEDIAPIPE_TO_IBUG68[27:68]): 168 197 5 4 | 75 97 2 326
# 305 | 33 160 158 133 153 144 | 362 385 387 263 373 380 | 61 39 37 0 267 269 291 321 314 17 84 91 | 78 82 13 312
# 308 317 14 87.
CANONICAL_MM = np.array([
    (0.000, 32.710, 52.360), (0.000, 17.284, 63.167), (0.000, 3.657, 72.429), (0.000, -4.632, 75.866),
    (-10.436, -14.650, 56.625), (-5.974, -20.137, 58.665), (0.000, -20.890, 60.583), (5.974, -20.137, 58.665),
    (10.436, -14.650, 56.625), (-44.459, 26.640, 31.734), (-36.701, 29.277, 37.243), (-27.240, 29.618, 38.718),
    (-18.564, 25.852, 37.579), (-27.240, 23.158, 37.772), (-36.701, 23.602, 36.352), (18.564, 25.852, 37.579),
    (27.240, 29.618, 38.718), (36.701, 29.277, 37.243), (44.459, 26.640, 31.734), (36.701, 23.602, 36.352),
    (27.240, 23.158, 37.772), (-24.562, -43.426, 42.839), (-14.316, -35.010, 54.962), (-7.115, -33.294, 58.770),
    (0.000, -34.064, 59.795), (7.115, -33.294, 58.770), (14.316, -35.010, 54.962), (24.562, -43.426, 42.839),
    (18.386, -48.287, 48.237), (6.996, -52.919, 54.483), (0.000, -53.651, 55.354), (-6.996, -52.919, 54.483),
    (-18.386, -48.287, 48.237), (-21.531, -42.763, 40.381), (-5.334, -39.932, 51.382), (0.000, -39.944, 52.195),
    (5.334, -39.932, 51.382), (21.531, -42.763, 40.381), (5.832, -45.180, 53.399), (0.000, -45.424, 54.048),
    (-5.832, -45.180, 53.399),
])  # fmt: skip
OUTLIER_K = 3.0
MIN_POINTS = 12  # fewer finite landmarks than this: no pose


@dataclass(frozen=True)
class HeadPose:
    """``rotation`` (3, 3, proper) turns the mean face's frame into the scan's: scan points ≈ ``scale`` ·
    ``rotation`` @ canonical + ``translation_m``; so ``points @ rotation`` puts a scan's points into the face's
    frame (upright, face toward +Z). ``angle_deg`` is its total angle; ``pitch_deg`` (about x, + turns the
    face toward +Y: looking up), ``yaw_deg`` (about y, + turns the face toward +x) and ``roll_deg`` (about z, +
    turns the face's up toward −x) its angles as ``rotation = Rz(roll) @ Ry(yaw) @ Rx(-pitch)``.
    ``residual_mm`` is the RMS distance of the inliers to the fitted mean face; ``inliers`` how many of the
    41 points were kept."""

    rotation: np.ndarray
    scale: float
    translation_m: np.ndarray
    residual_mm: float
    inliers: int

    @property
    def angle_deg(self) -> float:
        return math.degrees(math.acos(float(np.clip((np.trace(self.rotation) - 1.0) / 2.0, -1.0, 1.0))))

    @property
    def pitch_deg(self) -> float:
        return -math.degrees(math.atan2(self.rotation[2, 1], self.rotation[2, 2]))

    @property
    def yaw_deg(self) -> float:
        return math.degrees(math.asin(float(np.clip(-self.rotation[2, 0], -1.0, 1.0))))

    @property
    def roll_deg(self) -> float:
        return math.degrees(math.atan2(self.rotation[1, 0], self.rotation[0, 0]))

    def describe(self) -> str:
        return f"pitch {self.pitch_deg:+.1f} yaw {self.yaw_deg:+.1f} roll {self.roll_deg:+.1f} deg"


def rotation_xyz(pitch_deg: float = 0.0, yaw_deg: float = 0.0, roll_deg: float = 0.0) -> np.ndarray:
    """``Rz(roll) @ Ry(yaw) @ Rx(-pitch)``: the rotation whose :class:`HeadPose` angles are these (a head posed
    with it looks up by ``pitch_deg``, turns toward +x by ``yaw_deg``, tilts its up toward −x by ``roll_deg``)."""
    return rotation_z(math.radians(roll_deg)) @ rotation_y(math.radians(yaw_deg)) @ rotation_x(math.radians(-pitch_deg))


def similarity_fit(src: np.ndarray, dst: np.ndarray) -> tuple[np.ndarray, float, np.ndarray]:
    """Least-squares ``dst ≈ s · R @ src + t`` (Umeyama 1991; R proper): returns (R, s, t)."""
    a, b = np.asarray(src, np.float64), np.asarray(dst, np.float64)
    ma, mb = a.mean(0), b.mean(0)
    a0, b0 = a - ma, b - mb
    u, sv, vt = np.linalg.svd(b0.T @ a0)
    d = np.diag([1.0, 1.0, float(np.sign(np.linalg.det(u @ vt))) or 1.0])
    r = u @ d @ vt
    s = float((sv * np.diag(d)).sum() / max(float((a0**2).sum()), 1e-30))
    return r, s, mb - s * r @ ma


def head_pose(points_m: np.ndarray) -> HeadPose | None:
    """The pose of the face whose 68 landmarks (scan frame, m) are ``points_m`` (see the module); None when
    fewer than ``MIN_POINTS`` of 27–67 are finite."""
    p = np.asarray(points_m, np.float64)[POSE_IDS]
    canon = CANONICAL_MM / 1000.0
    ok = np.all(np.isfinite(p), axis=1)
    if int(ok.sum()) < MIN_POINTS:
        return None
    r, s, t = similarity_fit(canon[ok], p[ok])
    res = np.linalg.norm(s * canon @ r.T + t - p, axis=1)
    med = float(np.median(res[ok]))
    mad = float(np.median(np.abs(res[ok] - med)))
    keep = ok & (res <= med + OUTLIER_K * 1.4826 * mad)
    if int(keep.sum()) >= MIN_POINTS:
        r, s, t = similarity_fit(canon[keep], p[keep])
        res = np.linalg.norm(s * canon @ r.T + t - p, axis=1)
    else:
        keep = ok
    return HeadPose(
        rotation=r,
        scale=s,
        translation_m=t,
        residual_mm=float(np.sqrt(np.mean(res[keep] ** 2))) * 1000.0,
        inliers=int(keep.sum()),
    )
