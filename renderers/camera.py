"""OpenCV camera helpers (pure math): look-at, intrinsics, the paper's view grid, framing, projection.

Conventions (docs/conventions.md): world +Y up, the face looks toward +Z; camera x right, y down,
z forward; ``X_cam = world_to_camera @ [X_world, 1]``; pixel (0, 0)'s centre is at (0.5, 0.5).
A view is (pitch, yaw) in degrees on a sphere around the face: yaw turns the camera about +Y
(positive yaw = camera toward +X, i.e. seeing the face's left cheek), positive pitch raises the
camera above the face (looking down). Yaw 0, pitch 0 is the frontal camera on +Z.
"""

from __future__ import annotations

import math
from typing import Sequence

import numpy as np

from renderers.scene import CameraSpec

# The paper's grid: 7 pitches in [-35, 35] deg x 12 yaws in [-60, 60] deg.
PAPER_PITCHES_DEG = tuple(float(x) for x in np.linspace(-35.0, 35.0, 7))
PAPER_YAWS_DEG = tuple(float(x) for x in np.linspace(-60.0, 60.0, 12))

# Horizontal field of view presets (deg). Full-frame equivalents: 85 mm ~ 23.9 deg, 50 mm ~ 39.6 deg.
FOV_PRESETS_DEG = {
    "tele_135mm": 15.2,
    "portrait_85mm": 23.9,
    "normal_50mm": 39.6,
    "wide_35mm": 54.4,
}
DEFAULT_FOV = "portrait_85mm"


def intrinsics(width: int, height: int, fov_x_deg: float) -> np.ndarray:
    """Square-pixel ``K`` (3x3) with the principal point at the image centre, from the horizontal FOV."""
    if not 0.0 < fov_x_deg < 180.0:
        raise ValueError(f"fov_x_deg must be in (0, 180), got {fov_x_deg}")
    f = 0.5 * width / math.tan(math.radians(fov_x_deg) / 2.0)
    return np.array([[f, 0.0, width / 2.0], [0.0, f, height / 2.0], [0.0, 0.0, 1.0]])


def fov_preset(name: str) -> float:
    try:
        return FOV_PRESETS_DEG[name]
    except KeyError:
        raise ValueError(f"unknown FOV preset {name!r}; choose one of {sorted(FOV_PRESETS_DEG)}") from None


def look_at(eye: Sequence[float], target: Sequence[float], up: Sequence[float] = (0.0, 1.0, 0.0)) -> np.ndarray:
    """OpenCV ``world_to_camera`` (4x4) for a camera at ``eye`` looking at ``target``, image-up along ``up``."""
    eye_v = np.asarray(eye, np.float64)
    fwd = np.asarray(target, np.float64) - eye_v
    norm = np.linalg.norm(fwd)
    if norm == 0:
        raise ValueError("look_at: eye and target coincide")
    z = fwd / norm
    x = np.cross(z, np.asarray(up, np.float64))  # right = forward × up; then y = forward × right points down
    if np.linalg.norm(x) < 1e-9:
        raise ValueError("look_at: up is parallel to the viewing direction")
    x /= np.linalg.norm(x)
    y = np.cross(z, x)
    rot = np.stack([x, y, z])  # rows: camera axes in world coordinates
    out = np.eye(4)
    out[:3, :3] = rot
    out[:3, 3] = -rot @ eye_v
    return out


def view_direction(pitch_deg: float, yaw_deg: float) -> np.ndarray:
    """Unit vector from the face centre toward the camera for a (pitch, yaw) view."""
    p, y = math.radians(pitch_deg), math.radians(yaw_deg)
    return np.array([math.cos(p) * math.sin(y), math.sin(p), math.cos(p) * math.cos(y)])


def orbit_camera(center_m: Sequence[float], distance_m: float, pitch_deg: float, yaw_deg: float) -> np.ndarray:
    """``world_to_camera`` of a camera ``distance_m`` from ``center_m`` on the (pitch, yaw) view, up along +Y."""
    c = np.asarray(center_m, np.float64)
    return look_at(c + distance_m * view_direction(pitch_deg, yaw_deg), c, (0.0, 1.0, 0.0))


def view_grid(
    pitches_deg: Sequence[float] = PAPER_PITCHES_DEG, yaws_deg: Sequence[float] = PAPER_YAWS_DEG
) -> list[tuple[float, float]]:
    """All (pitch, yaw) pairs, pitch-major; the default is the paper's 7 x 12 = 84 views."""
    return [(float(p), float(y)) for p in pitches_deg for y in yaws_deg]


def project_points(K: np.ndarray, world_to_camera: np.ndarray, points_m: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Continuous pixel coordinates ``(N, 2)`` and camera depth ``(N,)`` of world points ``(N, 3)``."""
    pts = np.asarray(points_m, np.float64).reshape(-1, 3)
    m = np.asarray(world_to_camera, np.float64)
    cam = pts @ m[:3, :3].T + m[:3, 3]
    z = cam[:, 2]
    with np.errstate(divide="ignore", invalid="ignore"):
        uvw = cam @ np.asarray(K, np.float64).T
        xy = uvw[:, :2] / uvw[:, 2:3]
    return xy, z


def camera_centre(world_to_camera: np.ndarray) -> np.ndarray:
    """World position ``(3,)`` float64 in metres of an OpenCV camera with ``world_to_camera`` (4x4): ``-Rᵀ t``."""
    m = np.asarray(world_to_camera, np.float64)
    return -m[:3, :3].T @ m[:3, 3]


def pixel_rays(K: np.ndarray, world_to_camera: np.ndarray, px: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Rays through continuous pixel coordinates ``px`` ``(N, 2)`` (pixel (0, 0)'s centre at (0.5, 0.5)).

    Returns ``(origins (N, 3), directions (N, 3))`` float64 in world coordinates: every origin is the camera
    centre (metres), directions are unit vectors. The inverse of :func:`project_points` along the ray.
    """
    m = np.asarray(world_to_camera, np.float64)
    p = np.asarray(px, np.float64).reshape(-1, 2)
    cam = np.c_[p, np.ones(len(p))] @ np.linalg.inv(np.asarray(K, np.float64)).T
    d = cam @ m[:3, :3]  # Rᵀ applied to row vectors
    d /= np.linalg.norm(d, axis=1, keepdims=True)
    return np.broadcast_to(camera_centre(m), d.shape).copy(), d


def framing_distance(
    points_m: np.ndarray, center_m: Sequence[float], K: np.ndarray, width: int, height: int,
    pitch_deg: float, yaw_deg: float, fill: float = 0.9,
) -> float:
    """Smallest camera distance at which every point projects inside ``fill`` of the image (closed form).

    For a point with offsets (a, b) across the image axes and c along the view axis (toward the
    camera), the depth is ``d - c``; it lies inside when ``f |a| / (d - c) <= fill * half_size``.
    """
    if not 0.0 < fill <= 1.0:
        raise ValueError("fill must be in (0, 1]")
    m = orbit_camera(center_m, 1.0, pitch_deg, yaw_deg)
    rel = np.asarray(points_m, np.float64).reshape(-1, 3) - np.asarray(center_m, np.float64)
    cam = rel @ m[:3, :3].T  # rotation only: axes x right, y down, z forward
    k = np.asarray(K, np.float64)
    # Half extents measured from the principal point (the image may be off-centre).
    half_x = fill * min(k[0, 2], width - k[0, 2])
    half_y = fill * min(k[1, 2], height - k[1, 2])
    need_x = k[0, 0] * np.abs(cam[:, 0]) / half_x - cam[:, 2]
    need_y = k[1, 1] * np.abs(cam[:, 1]) / half_y - cam[:, 2]
    near = 1e-3 - cam[:, 2]  # every point at least 1 mm in front of the camera
    return float(np.max(np.concatenate([need_x, need_y, near])))


def framed_camera(
    points_m: np.ndarray, width: int, height: int, pitch_deg: float = 0.0, yaw_deg: float = 0.0,
    fov_x_deg: float | None = None, fill: float = 0.9, center_m: Sequence[float] | None = None,
) -> CameraSpec:
    """A camera on the (pitch, yaw) view that frames ``points_m`` (e.g. the scan's vertices or landmarks).

    ``center_m`` defaults to the centre of the points' bounding box; ``fill`` is the fraction of the
    image half-size the farthest point reaches.
    """
    pts = np.asarray(points_m, np.float64).reshape(-1, 3)
    centre = (pts.min(axis=0) + pts.max(axis=0)) / 2.0 if center_m is None else np.asarray(center_m, np.float64)
    k = intrinsics(width, height, fov_preset(DEFAULT_FOV) if fov_x_deg is None else fov_x_deg)
    dist = framing_distance(pts, centre, k, width, height, pitch_deg, yaw_deg, fill)
    return CameraSpec(width=width, height=height, K=k, world_to_camera=orbit_camera(centre, dist, pitch_deg, yaw_deg))
