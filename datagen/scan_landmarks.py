"""Landmarks, orientation and UV masks of a scan found from its own renders (issue 19, items 2 and 3).

A scan without ``landmarks68`` (or one whose up axis and facing are unknown) is rendered from a few views
around the front with our own renderer (``renderers.registry``, Mitsuba by default) under uniform light;
each view's image is the albedo pass (what uniform light shows of a Lambertian surface) times a soft
top-front shading from the view's normal pass, on black. The shading, with a cavity term for geometry-only
scans (constant albedo, no texture; :func:`geometry_only`), lets the detector find a face on the shaded
geometry alone.

Pipeline (:func:`find_landmarks`):

1. *Coarse*: views that frame the whole mesh find the face at all; no face in any of them refuses the
   scan (:class:`NoFaceError`, one line: ``no face found in N views of FOLDER``).
2. *Fine*: views framed on the coarse landmarks (``fill`` of the image), at the yaws/pitches of
   :class:`LandmarkOptions`. Each view's 68 detected points are lifted onto the mesh by ray casting
   (:func:`lift_points`; :func:`cast_rays` is vectorised Möller–Trumbore against the triangles whose projected
   bounding box holds the pixel; a ray through a hole lands on its rim).
   Before lifting, on textured scans each view's points are refined on its render (:func:`refine_views`,
   ``datagen.landmark_refine``: lips, eyes and brows put on their colour regions' contours as iBUG 300-W
   defines them; a landmark refined in at least ``MIN_REFINED_VIEWS`` views is taken from those views only);
   on geometry-only scans each view's points are lifted and refined on the geometry instead
   (:func:`refine_views_on_geometry`, :func:`refine_features`: eyes, mouth and brows on their relief, where the
   geometry holds them).
3. *Combine* per landmark over views: inner landmarks (17–67) from every view that hits the mesh; jaw
   contour points (0–16, a silhouette in most views) only from views where the hit lies on the point's own
   side of the face (the subject's right for 0–7, left for 9–16, of the face's own mid-plane: :func:`mid_plane`,
   the mean face fitted to the combined inner landmarks) and the surface there faces the camera
   or is the silhouette, so a contour point that the nose hides is not counted. Outlier views are dropped
   by median + MAD in 3D (distance to the coordinate-wise median above ``MAD_K`` · 1.4826 · MAD, at least
   ``MIN_OUTLIER_MM``); the inliers' mean (inner landmarks weighted by cos(normal, ray) ** ``WEIGHT_POWER``)
   is put on the surface (:func:`snap_to_surface`: the mesh's closest point, a triangle and barycentric
   weights, so nothing is lost to the vertex spacing), after :func:`refine_eyelids` spaced the lid points
   along the face's x between the eye corners, :func:`refine_nose` put iBUG 30 on the pronasale,
   27 at the eyes' height and 28 / 29 evenly on the bridge, and :func:`refine_lower_nose` put 31–35 on the
   nose's lower outline from the surface's curvature (33 the subnasale, 31 / 35 the alar base; :func:`front_field`).
4. *Face frame*: the head's pose in the scan's frame is estimated from the combined landmarks
   (:func:`datagen.head_pose.head_pose`, a robust similarity fit to a published mean face); a head more than
   ``LandmarkOptions.repose_deg`` off (user scans sit pitched, turned or rolled by 10-15 degrees after the
   importer's axis-aligned turn) gets steps 2-3 again on the scan turned upright by that pose, framed on the
   first pass's landmarks, so the views around the front, the nose refinement's "most forward" and the
   brow / lip refinement's image axes are the face's; its result is turned back into the scan's frame
   (a jaw contour point that the first pass found in no view, as for a rolled head, may come from the second).
5. Result (:class:`FoundLandmarks`): the surface points (scan.json ``landmarks68_surface``) and their nearest
   triangle corners as OBJ ``v`` indices (``source_vertex_ids``, scan.json ``landmarks68``), positions,
   per-landmark confidence in [0, 1] = (inlier views / fine views) · exp(−(spread / ``SPREAD_SCALE_MM``)²)
   and the cross-view spread (RMS distance of the inliers to their mean, mm). A face that is not plausible
   in 3D (:func:`plausible_face`: eye distance ``EYE_DISTANCE_MM``, sides, mouth below, nose in front) is
   refused too, and so are landmarks the views disagree on (:func:`reliability_problem`: the inner landmarks'
   median spread above ``RELIABLE_INNER_SPREAD_MM``, as on a geometry-only scan's renders, and on such a scan the
   outer lip's above ``renderers.scan.LIP_RELIABLE_SPREAD_MM``;
   :class:`UnreliableLandmarksError`), unless ``LandmarkOptions.reliable_only`` is False.

Topology presets (:data:`PRESETS`, :func:`preset_landmarks`) replace detection for known meshes (ICT-FaceKit,
the paper's release, FLAME). Orientation (:func:`find_orientation`) tries the 24 axis-aligned rotations and keeps
the one whose frontal view shows an upright, frontal face that also holds in 3D. UV masks (:func:`uv_masks`) back-project landmark-based image masks
from the fine views into UV space, visibility-aware (a texel votes in a view only where it is the first
surface along the camera ray and faces the camera), weighted by the cosine to the camera.
Geometry helpers (:func:`rasterize`, :func:`cast_rays`) are pure numpy.
"""

from __future__ import annotations

import dataclasses
import itertools
import logging
import math
from collections.abc import Callable, Sequence
from dataclasses import dataclass

import numpy as np

from datagen.face_masks import face_region_mask, skin_mask
from datagen.head_pose import HeadPose, head_pose
from datagen.landmark_presets_flame import FLAME_CITATION, FLAME_LANDMARKS68, flame_topology_problem
from datagen.landmark_presets_ict import ICT_CITATION, ICT_LANDMARKS68, ict_topology_problem
from datagen.landmark_refine import refine_landmarks
from datagen.landmarks import LandmarkDetector, get_detector
from manifests.cli_types import InputError
from manifests.imageio import srgb_encode
from renderers.camera import framed_camera, pixel_rays, project_points, view_direction
from renderers.mesh import closest_surface_points
from renderers.registry import get_backend
from renderers.scan import (
    INNER_LANDMARKS,
    RELIABLE_INNER_SPREAD_MM,
    Scan,
    SurfacePoints,
    geometry_only,
    inner_spread_problem,
    nearest_corners,
)
from renderers.scene import CameraSpec, EnvironmentSpec, RenderSpec, Scene

log = logging.getLogger(__name__)

JAW = np.arange(0, 17)
INNER = INNER_LANDMARKS
JAW_RIGHT = np.arange(0, 8)  # the subject's right (-x)
JAW_LEFT = np.arange(9, 17)  # the subject's left (+x)
MAD_K = 3.0
MIN_OUTLIER_MM = 2.0  # never drop a view closer than this to the median
SPREAD_SCALE_MM = 4.0  # confidence falls to 1/e at this cross-view spread
EYE_DISTANCE_MM = (40.0, 95.0)  # plausible distance between the eye centres of a head (adults ~ 60-65)
UPRIGHT_MAX_DEG = 30.0  # find_orientation: the eyes-above-mouth direction within this of image-up
ORIENTATION_ACCEPT = 0.9  # find_orientation: a candidate scoring this (and passing the 3D checks) ends the search
FRONTAL_MAX = 0.5  # find_orientation: |nose tip - eye midpoint| / eye distance across the image (see docs)
PROXY_TEXTURE_PX = 512  # textures are downsampled to at most this for the detection renders


class NoFaceError(InputError):
    """The detector found no (plausible) face on the scan's renders; the scan is refused, never mis-aligned."""


def stored_spread_mm(found: FoundLandmarks) -> np.ndarray:
    """``found.spread_mm`` as ``landmarks68_spread_mm`` stores it: NaN where fewer than 2 views counted (one view's
    spread is 0, and the reliability rule leaves such landmarks out), so ``scan check`` applies the same rule to the
    stored spread; a preset's zeros (no views, ``views_with_face`` 0) are kept."""
    spread = np.asarray(found.spread_mm, np.float64)
    if found.views_with_face == 0:
        return spread
    return np.where(np.asarray(found.views_used) >= 2, spread, np.nan)


def unreliable_fix(geometry_only_scan: bool) -> str:
    """The fix named with an :class:`UnreliableLandmarksError`, worded from what the scan is: a geometry-only
    scan's shaded renders are the known cause; a textured (real) scan may simply not fit the bound, which was
    calibrated on procedural heads (``--max-landmark-spread-mm`` raises it)."""
    if geometry_only_scan:
        return ("a geometry-only scan's shaded renders do not show the face well enough; export the scan with its "
                "texture or vertex colours, or write landmarks68 into scan.json")
    return ("the textured scan's views disagree on the face; write landmarks68 into scan.json, or, if the bound "
            "(calibrated on procedural heads) does not fit this scan, raise --max-landmark-spread-mm")


class UnreliableLandmarksError(NoFaceError):
    """A face was found but its landmarks are not reliable (:func:`reliability_problem`): refused rather than
    written; ``found`` holds them (for a caller that reports them)."""

    def __init__(self, where: str, what: str, fix: str, found: FoundLandmarks) -> None:
        super().__init__(where, what, fix)
        self.found = found


@dataclass(frozen=True)
class LandmarkOptions:
    """Renders and combination. Views are (pitch, yaw) in degrees (renderers.camera's convention)."""

    size_px: int = 256
    fine_views: tuple[tuple[float, float], ...] = ((0.0, 0.0), (0.0, -20.0), (0.0, 20.0), (12.0, 0.0), (-10.0, 0.0))
    coarse_views: tuple[tuple[float, float], ...] = ((0.0, 0.0), (0.0, -30.0), (0.0, 30.0))
    fill: float = 0.75  # fine views: the coarse landmarks reach this fraction of the half image
    spp: int = 4  # first-hit passes are box-filtered texture lookups; 4 samples suffice for detection
    renderer: str = "mitsuba"
    detector: str = "mediapipe"
    min_views: int = 2  # fine views with a face needed
    refine: bool = True  # put the lips', eyes' and brows' points on their colour regions (datagen.landmark_refine)
    repose_deg: float = 5.0  # a head posed further off than this (datagen.head_pose) gets a second pass in its frame
    reliable_only: bool = True  # refuse landmarks that fail reliability_problem (False: return them; benches)
    max_inner_spread_mm: float = RELIABLE_INNER_SPREAD_MM  # reliability_problem's bound (--max-landmark-spread-mm)

    def __post_init__(self) -> None:
        if not 64 <= int(self.size_px) <= 4096:
            raise ValueError(f"size_px must be in [64, 4096], got {self.size_px}")
        if not 0.1 < float(self.fill) <= 1.0:
            raise ValueError(f"fill must be in (0.1, 1], got {self.fill}")
        if not self.fine_views or not self.coarse_views:
            raise ValueError("fine_views and coarse_views must not be empty")
        if not float(self.repose_deg) >= 0.0:
            raise ValueError(f"repose_deg must be >= 0 (inf: never a second pass), got {self.repose_deg}")
        if not float(self.max_inner_spread_mm) > 0.0:
            raise ValueError(f"max_inner_spread_mm must be > 0, got {self.max_inner_spread_mm}")
        if not 1 <= int(self.min_views) <= len(self.fine_views):
            raise ValueError(f"min_views must be in [1, {len(self.fine_views)}], got {self.min_views}")
        if self.reliable_only and int(self.min_views) < 2:  # one face view: the rule refuses what it admits
            raise ValueError(f"min_views must be >= 2 with reliable_only (the reliability rule counts landmarks "
                             f"seen in 2 or more views), got {self.min_views}; or set reliable_only=False")


@dataclass(frozen=True)
class ViewRender:
    """One detection render: ``image`` (H, W, 3) sRGB-encoded in [0, 1], ``alpha`` (H, W), world ``normal``."""

    pitch_deg: float
    yaw_deg: float
    camera: CameraSpec
    image: np.ndarray
    alpha: np.ndarray
    normal: np.ndarray


@dataclass(frozen=True)
class FoundLandmarks:
    """What :func:`find_landmarks` returns.

    - ``source_vertex_ids`` (68,) int64: indices into the OBJ ``v`` list (scan.json ``landmarks68``): the
      corners of the ``surface`` triangles nearest the points (the landmark vertices themselves for a preset)
    - ``vertex_ids`` (68,) int64: the same vertices as indices into ``scan.vertices_m`` (split vertices)
    - ``surface``: the landmarks on the mesh's triangles (scan.json ``landmarks68_surface``), None for a preset
    - ``positions_m`` (68, 3): the landmarks as ``Scan.landmarks68_m`` will hold them (the surface points, a
      preset's vertices); ``combined_m`` (68, 3): the combined views' points before they were put on the surface
    - ``confidence`` (68,) in [0, 1]; ``spread_mm`` (68,): RMS distance of the inlier views to their mean
    - ``views_used`` (68,) int: inlier views per landmark; ``views_with_face``: fine views where a face was found
    - ``views``: the fine renders and ``detections`` their (68, 2) points as combined (refined on textured
      scans; NaN where a view does not count for a landmark; None where no face), for the masks; their cameras
      and normals in the scan's frame (after a second pass their ``pitch_deg`` / ``yaw_deg`` are the face's)
    - ``head_pose``: the pose estimated from the first pass's landmarks (:func:`datagen.head_pose.head_pose`;
      None for a preset or too few points); ``passes``: 2 when the views were set up again in the face's frame
    """

    source_vertex_ids: np.ndarray
    vertex_ids: np.ndarray
    positions_m: np.ndarray
    combined_m: np.ndarray
    confidence: np.ndarray
    spread_mm: np.ndarray
    views_used: np.ndarray
    views_with_face: int
    views: tuple[ViewRender, ...] = ()
    detections: tuple[np.ndarray | None, ...] = ()
    surface: SurfacePoints | None = None
    head_pose: HeadPose | None = None
    passes: int = 1


# --------------------------------------------------------------------------- geometry (pure numpy)


def rasterize(tri_xy: np.ndarray, height: int, width: int, tri_depth: np.ndarray | None = None,
              max_batch: int = 2_000_000) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Which triangle covers each pixel centre: ``(face_id (H, W) int64, -1 where none; bary (H, W, 3);
    depth (H, W), inf where none)``.

    ``tri_xy`` (F, 3, 2) continuous pixel coordinates (pixel (i, j)'s centre at (i + 0.5, j + 0.5)).
    With ``tri_depth`` (F, 3) (camera depth, > 0) the nearest triangle wins (perspective-correct: 1/z
    interpolated) and ``bary`` are screen-space weights; without, any covering triangle (UV layouts do not
    overlap). Triangles are processed in batches of similar bounding-box size.
    """
    t = np.asarray(tri_xy, np.float64)
    n_px = int(height) * int(width)
    face_id = np.full(n_px, -1, np.int64)
    bary = np.zeros((n_px, 3))
    depth = np.full(n_px, np.inf)
    if t.size == 0:
        return face_id.reshape(height, width), bary.reshape(height, width, 3), depth.reshape(height, width)
    lo, hi = t.min(axis=1), t.max(axis=1)
    x0 = np.maximum(np.ceil(lo[:, 0] - 0.5), 0).astype(np.int64)
    x1 = np.minimum(np.floor(hi[:, 0] - 0.5), width - 1).astype(np.int64)
    y0 = np.maximum(np.ceil(lo[:, 1] - 0.5), 0).astype(np.int64)
    y1 = np.minimum(np.floor(hi[:, 1] - 0.5), height - 1).astype(np.int64)
    bw, bh = x1 - x0 + 1, y1 - y0 + 1
    keep = np.flatnonzero((bw > 0) & (bh > 0))
    if tri_depth is not None:
        keep = keep[np.all(np.asarray(tri_depth)[keep] > 0, axis=1)]
    order = keep[np.argsort(bw[keep] * bh[keep], kind="stable")]
    pix_all, face_all, bary_all, z_all = [], [], [], []
    start = 0
    while start < len(order):
        n = 1  # double the batch while its padded candidate grid stays under max_batch pixels
        while start + 2 * n <= len(order):
            cand = order[start : start + 2 * n]
            if int(bw[cand].max()) * int(bh[cand].max()) * 2 * n > max_batch:
                break
            n *= 2
        stop = start + n
        idx = order[start:stop]
        start = stop
        mw, mh = int(bw[idx].max()), int(bh[idx].max())
        ox, oy = np.meshgrid(np.arange(mw), np.arange(mh))
        ox, oy = ox.ravel(), oy.ravel()
        ix = x0[idx, None] + ox[None]
        iy = y0[idx, None] + oy[None]
        ok = (ox[None] < bw[idx, None]) & (oy[None] < bh[idx, None])
        px, py = ix + 0.5, iy + 0.5
        a, b, c = t[idx, 0], t[idx, 1], t[idx, 2]
        den = (b[:, 0] - a[:, 0]) * (c[:, 1] - a[:, 1]) - (b[:, 1] - a[:, 1]) * (c[:, 0] - a[:, 0])
        good = np.abs(den) > 1e-12
        inv = np.where(good, 1.0 / np.where(good, den, 1.0), 0.0)[:, None]
        l1 = ((px - a[:, 0, None]) * (c[:, 1, None] - a[:, 1, None]) - (py - a[:, 1, None]) * (c[:, 0, None] - a[:, 0, None])) * inv
        l2 = ((b[:, 0, None] - a[:, 0, None]) * (py - a[:, 1, None]) - (b[:, 1, None] - a[:, 1, None]) * (px - a[:, 0, None])) * inv
        l0 = 1.0 - l1 - l2
        eps = -1e-9
        ok &= good[:, None] & (l0 >= eps) & (l1 >= eps) & (l2 >= eps)
        fi, ki = np.nonzero(ok)
        if fi.size == 0:
            continue
        w = np.stack([l0[fi, ki], l1[fi, ki], l2[fi, ki]], axis=1)
        pix_all.append(iy[fi, ki] * width + ix[fi, ki])
        face_all.append(idx[fi])
        bary_all.append(w)
        if tri_depth is not None:
            inv_z = (w / np.asarray(tri_depth, np.float64)[idx[fi]]).sum(axis=1)
            z_all.append(1.0 / inv_z)
        else:
            z_all.append(np.zeros(fi.size))
    if not pix_all:
        return face_id.reshape(height, width), bary.reshape(height, width, 3), depth.reshape(height, width)
    pix, fac = np.concatenate(pix_all), np.concatenate(face_all)
    bar, zz = np.concatenate(bary_all), np.concatenate(z_all)
    sel = np.lexsort((zz, pix))  # by pixel, nearest first
    first = np.ones(sel.size, bool)
    first[1:] = pix[sel][1:] != pix[sel][:-1]
    sel = sel[first]
    face_id[pix[sel]] = fac[sel]
    bary[pix[sel]] = bar[sel]
    depth[pix[sel]] = zz[sel] if tri_depth is not None else 0.0
    return face_id.reshape(height, width), bary.reshape(height, width, 3), depth.reshape(height, width)


def cast_rays(camera: CameraSpec, px: np.ndarray, vertices: np.ndarray, faces: np.ndarray
              ) -> tuple[np.ndarray, np.ndarray]:
    """First hits of the camera rays through continuous pixel coordinates ``px`` (N, 2).

    Returns ``(points (N, 3), face ids (N,))``: NaN / -1 where a ray misses. Möller–Trumbore against only the
    triangles whose projected bounding box contains the pixel (all vertices in front of the camera).
    """
    k, m = camera.K_array, camera.world_to_camera_array
    v = np.asarray(vertices, np.float64)
    f = np.asarray(faces, np.int64)
    xy, z = project_points(k, m, v)
    txy = xy[f]
    front = np.all(z[f] > 1e-6, axis=1)
    lo, hi = txy.min(axis=1), txy.max(axis=1)
    p = np.asarray(px, np.float64).reshape(-1, 2)
    origins, dirs = pixel_rays(k, m, p)
    points = np.full((len(p), 3), np.nan)
    ids = np.full(len(p), -1, np.int64)
    for i, (x, y) in enumerate(p):
        if not np.all(np.isfinite((x, y))):
            continue
        cand = np.flatnonzero(front & (lo[:, 0] <= x) & (hi[:, 0] >= x) & (lo[:, 1] <= y) & (hi[:, 1] >= y))
        if cand.size == 0:
            continue
        tri = v[f[cand]]
        v0, e1, e2 = tri[:, 0], tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0]
        d, o = dirs[i], origins[i]
        pv = np.cross(d, e2)
        det = np.einsum("fk,fk->f", e1, pv)
        good = np.abs(det) > 1e-18
        inv = np.where(good, 1.0 / np.where(good, det, 1.0), 0.0)
        s = o - v0
        u = np.einsum("fk,fk->f", s, pv) * inv
        q = np.cross(s, e1)
        w = (q @ d) * inv
        t = np.einsum("fk,fk->f", e2, q) * inv
        hit = good & (u >= -1e-9) & (w >= -1e-9) & (u + w <= 1 + 1e-9) & (t > 1e-6)
        if not hit.any():
            continue
        j = np.flatnonzero(hit)[np.argmin(t[hit])]
        points[i] = o + t[j] * d
        ids[i] = cand[j]
    return points, ids


def face_normals(vertices: np.ndarray, faces: np.ndarray) -> np.ndarray:
    """Unit geometric normals (F, 3) of counter-clockwise triangles."""
    v = np.asarray(vertices, np.float64)
    f = np.asarray(faces, np.int64)
    n = np.cross(v[f[:, 1]] - v[f[:, 0]], v[f[:, 2]] - v[f[:, 0]])
    return n / np.maximum(np.linalg.norm(n, axis=1, keepdims=True), 1e-30)


def axis_rotations() -> list[np.ndarray]:
    """The 24 proper rotations that map coordinate axes onto signed coordinate axes (identity first)."""
    out = []
    for perm in itertools.permutations(range(3)):
        for signs in itertools.product((1.0, -1.0), repeat=3):
            r = np.zeros((3, 3))
            r[np.arange(3), perm] = signs
            if np.linalg.det(r) > 0:
                out.append(r)
    out.sort(key=lambda r: (not np.allclose(r, np.eye(3)), -np.trace(r)))
    return out


# --------------------------------------------------------------------------- renders


def render_proxy(scan: Scan) -> Scan:
    """The scan as the detection renders need it: diffuse downsampled to at most ``PROXY_TEXTURE_PX``, no
    specular, flat normal map (geometry and UVs unchanged). One object, so textures are uploaded once."""
    import cv2

    diffuse = np.asarray(scan.diffuse_albedo, np.float32)
    if diffuse.shape[0] > PROXY_TEXTURE_PX:
        diffuse = cv2.resize(diffuse, (PROXY_TEXTURE_PX, PROXY_TEXTURE_PX), interpolation=cv2.INTER_AREA)
    flat = np.zeros((16, 16, 3), np.float32)
    flat[..., 2] = 1.0
    return dataclasses.replace(scan, diffuse_albedo=diffuse, specular_albedo=np.zeros((16, 16, 3), np.float32),
                               normal_map=flat, skin_mask=np.ones((16, 16), np.float32))


def _uniform_env() -> np.ndarray:
    return np.ones((16, 32, 3), np.float32)


# Detection light: toward the camera plus this much +Y (a soft top-front key); textured / geometry-only scans.
LIGHT_UP = 0.8
LIGHT_UP_GEOMETRY = 0.6
# Geometry-only scans: darkening per unit of image-space normal divergence (per pixel) brings out the lip line,
# mouth corners and eye sockets (measured on the procedural heads, seeds 0-3: inner mean 8.3 mm with it,
# 11.6 mm without); textured scans do better without (5.0 vs 5.3 mm), their albedo shows the features.
CAVITY_GAIN = 6.0


def cavity(normal: np.ndarray, alpha: np.ndarray, world_to_camera: np.ndarray, gain: float = CAVITY_GAIN) -> np.ndarray:
    """(H, W) factor in [0.2, 1.5]: 1 + ``gain`` · div(n) of the camera-frame normals in image axes
    (negative in creases: the lip line, mouth corners, eye sockets, nostrils; positive on ridges), blurred by
    1 px and 1 outside the eroded coverage (the silhouette's jump is not a crease)."""
    import cv2

    n = np.asarray(normal, np.float32) @ np.asarray(world_to_camera, np.float32)[:3, :3].T
    div = np.gradient(n[..., 0], axis=1) + np.gradient(n[..., 1], axis=0)
    inside = cv2.erode((np.asarray(alpha) > 0.5).astype(np.uint8), np.ones((5, 5), np.uint8)) > 0
    div = cv2.GaussianBlur(np.where(inside, div, 0.0).astype(np.float32), (0, 0), 1.0)
    return np.clip(1.0 + gain * div, 0.2, 1.5)


def shade_view(albedo: np.ndarray, normal: np.ndarray, alpha: np.ndarray, light_dir: np.ndarray,
               world_to_camera: np.ndarray, cavity_gain: float = 0.0) -> np.ndarray:
    """The detection image: albedo (uniform light, linear) × (0.35 + 0.65 max(0, n·l)) × :func:`cavity`
    (with ``cavity_gain``; 0 = none),
    normalised so the 99th percentile of the covered pixels is 0.9, sRGB-encoded, black background.
    (H, W, 3) in [0, 1]. The shading and the cavity term carry the geometry when the albedo is constant."""
    a = np.asarray(alpha, np.float32)
    shade = 0.35 + 0.65 * np.clip(np.asarray(normal, np.float32) @ np.asarray(light_dir, np.float32), 0.0, 1.0)
    if cavity_gain:
        shade = shade * cavity(normal, alpha, world_to_camera, cavity_gain)
    img = np.asarray(albedo, np.float32) * shade[..., None] * a[..., None]
    covered = img[a > 0.5]
    top = float(np.percentile(covered, 99)) if covered.size else 1.0
    img = img * (0.9 / max(top, 1e-6))
    return np.clip(srgb_encode(np.clip(img, 0.0, 1.0)), 0.0, 1.0).astype(np.float32)


def render_view(proxy: Scan, camera: CameraSpec, pitch_deg: float, yaw_deg: float, options: LandmarkOptions,
                geometry: bool | None = None) -> ViewRender:
    """One detection render with the registered backend under a uniform white environment; ``geometry``
    (default: :func:`geometry_only` of the proxy) selects the geometry-only shading."""
    geometry = geometry_only(proxy) if geometry is None else geometry
    backend = get_backend(options.renderer)
    scene = Scene(scan=proxy.root, camera=camera, environment=EnvironmentSpec(hdri="uniform.exr"),
                  render=RenderSpec(spp=int(options.spp), seed=0, max_bounces=1))
    passes = backend.render(scene, proxy, _uniform_env())
    light = view_direction(pitch_deg, yaw_deg) + np.array([0.0, LIGHT_UP_GEOMETRY if geometry else LIGHT_UP, 0.0])
    light /= np.linalg.norm(light)
    image = shade_view(passes.albedo, passes.normal, passes.alpha, light, camera.world_to_camera_array,
                       CAVITY_GAIN if geometry else 0.0)
    return ViewRender(float(pitch_deg), float(yaw_deg), camera, image, passes.alpha, passes.normal)


MIN_REFINED_VIEWS = 2  # refine_views: a landmark refined in this many views is taken from those views only


def refine_views(views: Sequence[ViewRender], detections: Sequence[np.ndarray | None]) -> list[np.ndarray | None]:
    """Each view's detection refined on its render (:func:`datagen.landmark_refine.refine_landmarks`). A
    landmark refined in at least ``MIN_REFINED_VIEWS`` views is NaN (not counted) in the views where its
    feature's evidence was unclear or the move too large: there the detector itself is off (MediaPipe on a
    yawed view squeezes the mouth to one side), so its unrefined point would only pull the mean."""
    out, moved = [], []
    for view, det in zip(views, detections, strict=True):
        if det is None:
            out.append(None)
            moved.append(np.zeros(68, bool))
            continue
        pts, m = refine_landmarks(view.image, det, view.alpha)
        out.append(pts)
        moved.append(m)
    count = np.sum(moved, axis=0)
    for pts, m in zip(out, moved, strict=True):
        if pts is not None:
            pts[(~m) & (count >= MIN_REFINED_VIEWS)] = np.nan
    return out


def refine_views_on_geometry(scan: Scan, views: Sequence[ViewRender], detections: Sequence[np.ndarray | None]
                             ) -> list[np.ndarray | None]:
    """Geometry-only scans: each view's detection lifted onto the mesh (:func:`lift_points`), its mouth and
    brows put on the geometry's features (:func:`refine_features`) and projected back into the view, so the
    views' spread (:func:`reliability_problem`) is that of the refined points, as on a textured scan after
    :func:`refine_views`. A view whose points miss the mesh keeps its detection."""
    out: list[np.ndarray | None] = []
    for view, det in zip(views, detections, strict=True):
        if det is None:
            out.append(None)
            continue
        hits, _, _ = lift_points(view.camera, det, scan)
        refined = refine_features(scan, hits)
        moved = np.any(refined != hits, axis=1) & np.all(np.isfinite(refined), axis=1)
        xy, _ = project_points(view.camera.K_array, view.camera.world_to_camera_array, refined)
        pts = np.asarray(det, np.float64).copy()
        pts[moved] = xy[moved]
        out.append(pts)
    return out


def _detect(det: LandmarkDetector, view: ViewRender) -> np.ndarray | None:
    faces = det.detect(view.image)
    return faces[0] if faces else None


# --------------------------------------------------------------------------- combination


def robust_mean(points: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Mean of the inliers of ``points`` (N, 3) after median + MAD outlier rejection; returns (mean, inlier mask)."""
    p = np.asarray(points, np.float64)
    med = np.median(p, axis=0)
    dist = np.linalg.norm(p - med, axis=1)
    mad = float(np.median(np.abs(dist - np.median(dist))))
    limit = max(float(np.median(dist)) + MAD_K * 1.4826 * mad, MIN_OUTLIER_MM / 1000.0)
    inl = dist <= limit
    return p[inl].mean(axis=0), inl


def _jaw_ok(i: int, hit: np.ndarray, normal: np.ndarray, cam_pos: np.ndarray, side: Callable[[np.ndarray], float]
            ) -> bool:
    """A jaw point counts from a view when its hit lies on its own side of the face (``side(hit)``: the signed
    distance to the face's mid-plane, + toward the subject's left) and the surface faces the camera (or is the
    silhouette: a grazing hit there is what the 2D contour means)."""
    if i in JAW_RIGHT and side(hit) > 0.0:
        return False
    if i in JAW_LEFT and side(hit) < 0.0:
        return False
    to_cam = cam_pos - hit
    cos = float(normal @ to_cam) / max(float(np.linalg.norm(to_cam)), 1e-12)
    return cos > -0.05  # facing or grazing; a back-facing hit is another surface


def mid_plane(inner_m: np.ndarray, nose_hits_m: np.ndarray) -> Callable[[np.ndarray], float]:
    """The face's mid-plane as a signed distance (m, + toward the subject's left): the plane x = 0 of the mean
    face fitted to the combined inner landmarks (:func:`datagen.head_pose.head_pose`; 68 rows, NaN where not
    combined), so a head turned or rolled in the scan's frame is split along its own symmetry plane. Without a
    pose (too few landmarks) the plane x = median x of ``nose_hits_m`` (the nose bridge and tip's hits)."""
    pose = head_pose(inner_m)
    if pose is not None:
        normal = np.asarray(pose.rotation, np.float64)[:, 0]
        origin = np.asarray(pose.translation_m, np.float64)
        return lambda p: float((np.asarray(p, np.float64) - origin) @ normal)
    nose = nose_hits_m[np.all(np.isfinite(nose_hits_m), axis=1)]
    mid_x = float(np.median(nose[:, 0])) if len(nose) else 0.0
    return lambda p: float(np.asarray(p, np.float64)[0] - mid_x)


# Inner landmarks: a view's point is weighted by cos(surface normal, ray to the camera) ** this (a 2D error on
# a surface seen at a grazing angle moves the lifted point most); measured on the procedural heads, seeds 0-3:
# inner mean 4.75 mm with 3, 5.04 mm unweighted. Jaw points stay unweighted (their contour is a silhouette).
WEIGHT_POWER = 3.0
RIM_MM = 4.0  # a ray through a hole takes the nearest front-facing vertex this close to it


def lift_points(camera: CameraSpec, px: np.ndarray, scan: Scan, fnorm: np.ndarray | None = None
                ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Surface points (N, 3), their normals (N, 3) and whether each is a direct hit (N,) for pixel
    coordinates ``px`` (N, 2); NaN where none.

    Direct: the first hit of the camera ray is a front face. Otherwise (the ray misses, or its first hit is a
    back face because it went through a hole: an open mouth, a cut neck) the point is the vertex nearest to
    the ray (perpendicular distance at most ``RIM_MM``, else NaN) that faces the camera or grazes it: the rim
    of the hole or the silhouette. :func:`combine_views` uses such points only for a landmark that no view
    hits directly.
    """
    v = np.asarray(scan.vertices_m, np.float64)
    fn = face_normals(v, scan.faces) if fnorm is None else fnorm
    hits, fids = cast_rays(camera, px, v, scan.faces)
    cam = camera.position_m
    normals = np.where(fids[:, None] >= 0, fn[np.maximum(fids, 0)], np.nan)
    direct = (fids >= 0) & (np.einsum("nk,nk->n", np.nan_to_num(normals), cam - np.nan_to_num(hits)) > 0)
    redo = np.flatnonzero(~direct)
    if redo.size:
        used = np.unique(np.asarray(scan.faces, np.int64))
        vn = np.asarray(scan.vertex_normals, np.float64)[used]
        rel = v[used] - cam
        dist = np.linalg.norm(rel, axis=1)
        facing = np.einsum("vk,vk->v", vn, -rel) / np.maximum(dist, 1e-12) > -0.05
        _, dirs = pixel_rays(camera.K_array, camera.world_to_camera_array, np.asarray(px, np.float64)[redo])
        for j, d in zip(redo, dirs, strict=True):
            hits[j], normals[j] = np.nan, np.nan
            if not np.all(np.isfinite(d)):
                continue
            t = rel @ d
            ok = facing & (t > 0)
            if not ok.any():
                continue
            perp = np.linalg.norm(rel[ok] - t[ok, None] * d, axis=1)
            k = np.flatnonzero(ok)[np.argmin(perp)]
            if float(perp.min()) * 1000.0 <= RIM_MM:
                hits[j], normals[j] = v[used[k]], vn[k]
    return hits, normals, direct


def combine_views(scan: Scan, views: Sequence[ViewRender], detections: Sequence[np.ndarray | None]
                  ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(combined positions (68, 3) NaN where no view counts, spread_mm (68,), inlier views (68,))."""
    fnorm = face_normals(scan.vertices_m, scan.faces)
    lifted = []
    for view, det in zip(views, detections, strict=True):
        if det is None:
            continue
        lifted.append((view, *lift_points(view.camera, det, scan, fnorm)))
    combined = np.full((68, 3), np.nan)
    spread = np.full(68, np.nan)
    used = np.zeros(68, np.int64)
    if not lifted:
        return combined, spread, used
    side = None  # the face's mid-plane (mid_plane), from the inner landmarks combined first
    for i in (*INNER, *JAW):
        if i == JAW[0]:
            side = mid_plane(combined, np.concatenate([h[27:31] for _, h, _, _ in lifted]))
        cands: dict[bool, list[np.ndarray]] = {True: [], False: []}
        wts: dict[bool, list[float]] = {True: [], False: []}
        for view, hits, normals, direct in lifted:
            if not np.all(np.isfinite(hits[i])):
                continue
            if i in JAW and not _jaw_ok(i, hits[i], normals[i], view.camera.position_m, side):
                continue
            cands[bool(direct[i])].append(hits[i])
            to_cam = view.camera.position_m - hits[i]
            wts[bool(direct[i])].append(max(float(normals[i] @ to_cam) / float(np.linalg.norm(to_cam)), 0.05))
        key = bool(cands[True])
        pts = cands[key]  # rim / silhouette points only where no view hits directly
        if not pts:
            continue
        mean, inl = robust_mean(np.array(pts))
        w = np.array(wts[key])[inl] ** (0.0 if i in JAW else WEIGHT_POWER)
        mean = (np.array(pts)[inl] * w[:, None]).sum(0) / w.sum()
        combined[i] = mean
        inliers = np.array(pts)[inl]
        spread[i] = float(np.sqrt(np.mean(np.sum((inliers - mean) ** 2, axis=1)))) * 1000.0
        used[i] = int(inl.sum())
    return combined, spread, used


# refine_eyelids: per eye, (corner, lid point, lid point, corner) of the upper and the lower lid (iBUG 300-W)
EYELIDS = ((36, 37, 38, 39), (36, 41, 40, 39), (42, 43, 44, 45), (42, 47, 46, 45))
EYELID_MAX_MOVE_EYES = 0.05  # a lid point is moved along its lid by at most this (inter-ocular distances)


def refine_eyelids(points_m: np.ndarray) -> np.ndarray:
    """The lid points 37/38, 41/40 (43/44, 47/46) at a third and two thirds of the way from corner to corner
    along the face's x (:func:`face_frame`), as the 300-W markup spaces them, moved along their lid: the lid
    through the corners and both lid points (a parabola in x, least squares, for y and z in the face's frame)
    is followed by the difference of its values. Each view spaced them evenly in its image, where the lid's
    depth (it bulges 2-3 mm in front of the corners) foreshortens the spacing differently per view: 1-3 px
    off the designed points on the yawed and pitched fine views of the procedural heads. A move beyond
    ``EYELID_MAX_MOVE_EYES`` or a missing point keeps the points as they are."""
    p = np.asarray(points_m, np.float64).copy()
    r = face_frame(p)
    if r is None or not np.all(np.isfinite(p[36:48])):
        return p
    eyes = float(np.linalg.norm(p[36:42].mean(0) - p[42:48].mean(0)))
    q = p @ r.T
    out = q.copy()
    for lid in EYELIDS:
        pts = q[list(lid)]
        x0, x1 = pts[0, 0], pts[3, 0]
        if abs(x1 - x0) <= 0.0:
            continue
        fit_y = np.polyfit(pts[:, 0], pts[:, 1], 2)
        fit_z = np.polyfit(pts[:, 0], pts[:, 2], 2)
        for k, i in ((1, lid[1]), (2, lid[2])):
            xt = x0 + (x1 - x0) * k / 3.0
            xi = q[i, 0]
            if abs(xt - xi) > EYELID_MAX_MOVE_EYES * eyes:
                continue
            out[i] = q[i] + [xt - xi, np.polyval(fit_y, xt) - np.polyval(fit_y, xi),
                             np.polyval(fit_z, xt) - np.polyval(fit_z, xi)]
    return out @ r


def refine_geometry(scan: Scan, points_m: np.ndarray, features: bool = False) -> np.ndarray:
    """The combined points refined on the geometry, in order: (with ``features``, for geometry-only scans:
    :func:`refine_features`, the mouth and brows on their relief), :func:`refine_eyelids`, :func:`refine_nose`
    (27 uses the eyes), :func:`refine_lower_nose`."""
    p = refine_features(scan, points_m) if features else points_m
    return refine_lower_nose(scan, refine_nose(scan, refine_eyelids(p)))


NOSE_TIP_RADIUS_MM = 8.0  # refine_nose: the pronasale is searched this close to the combined iBUG 30
RIDGE_XY_MM = 2.0  # refine_nose: a ridge point is the frontmost surface within this (x, y) distance
# refine_nose: iBUG 27 this many eye distances above the eye centres' midpoint. The 300-W markup's mean shape (dlib's
# 68-point mean face, e.g. in faceswap's aligner) has 27 at y 0.2034 and the eye centres (36-41, 42-47) at y 0.2160,
# 0.5293 apart: 0.024. MediaPipe's vertex 168 (the table's 27) sits on the nasion, higher: 2-5 mm on our heads.
BRIDGE_TOP_EYES = 0.024


def refine_nose(scan: Scan, points_m: np.ndarray) -> np.ndarray:
    """The nose bridge on the geometry (our frame, face toward +Z): iBUG 30 at the pronasale, the most
    forward (+Z) vertex within ``NOSE_TIP_RADIUS_MM`` of the combined point; 27 at its combined x but at the
    height of the eye centres (36–41, 42–47) plus ``BRIDGE_TOP_EYES`` eye distances, where the 300-W markup
    puts it (the detector's own point is the nasion); and 28 / 29 evenly spaced between 27 and 30 (the 300-W
    markup spaces the bridge points evenly), each on the frontmost surface at its (x, y). Points with no
    surface there keep their combined position."""
    p = np.asarray(points_m, np.float64).copy()
    if not np.all(np.isfinite(p[27:31])):
        return p
    v = np.asarray(scan.vertices_m, np.float64)
    used = np.unique(np.asarray(scan.faces, np.int64))
    front = used[np.asarray(scan.vertex_normals, np.float64)[used, 2] > 0.3]
    near = front[np.linalg.norm(v[front] - p[30], axis=1) <= NOSE_TIP_RADIUS_MM / 1000.0]
    if near.size:
        p[30] = v[near[np.argmax(v[near, 2])]]
    if np.all(np.isfinite(p[36:48])):  # 27 at the eyes' height, as the 300-W markup has it (BRIDGE_TOP_EYES)
        right, left = p[36:42].mean(0), p[42:48].mean(0)
        y27 = 0.5 * (right[1] + left[1]) + BRIDGE_TOP_EYES * float(np.linalg.norm(left - right))
        cand = front[np.linalg.norm(v[front, :2] - [p[27, 0], y27], axis=1) <= RIDGE_XY_MM / 1000.0]
        if cand.size:
            p[27] = np.array([p[27, 0], y27, v[cand[np.argmax(v[cand, 2])], 2]])
    for k, i in ((1, 28), (2, 29)):
        target = p[27] + (p[30] - p[27]) * k / 3.0
        cand = front[np.linalg.norm(v[front, :2] - target[:2], axis=1) <= RIDGE_XY_MM / 1000.0]
        if cand.size:
            top = cand[np.argmax(v[cand, 2])]
            p[i] = np.array([target[0], target[1], v[top, 2]])
    return p


@dataclass(frozen=True)
class FrontField:
    """The frontmost surface of a scan over a window of our frame's (x, y) plane (face toward +Z), seen along
    −Z: pixel (row, col) lies at (``xs[col]``, ``ys[row]``), rows downward in y. ``height_m`` (H, W) is z of the
    surface (NaN where none); ``laplacian`` and ``hyy`` (1/m) are ∇²z and ∂²z/∂y² of the surface smoothed
    (from the interpolated vertex normals' slopes): > 0 in creases, < 0 on bumps."""

    xs: np.ndarray
    ys: np.ndarray
    height_m: np.ndarray
    laplacian: np.ndarray
    hyy: np.ndarray
    slope_y: np.ndarray | None = None  # ∂z/∂y of the smoothed surface (NaN outside)
    slope_x: np.ndarray | None = None  # ∂z/∂x of the smoothed surface (NaN outside)
    edge_px: float = 0.0  # the median edge of the triangles over the window, in pixels (a per-vertex error's scale)

    @property
    def grain_box_px(self) -> int:
        """The box of :func:`grain_level` for this field: ``GRAIN_BOX_PX``, or ``GRAIN_BOX_EDGES`` mesh edges where
        that is wider (odd): a per-vertex error varies over the mesh's own edges, and on a coarse mesh a 9-pixel
        box passes most of it (it moves the search all the same)."""
        return max(GRAIN_BOX_PX, 2 * int(round(GRAIN_BOX_EDGES * self.edge_px / 2.0)) + 1)

    def pixel(self, x_m: float, y_m: float) -> tuple[int, int]:
        """(row, col) of the pixel nearest to (x, y)."""
        return int(np.argmin(np.abs(self.ys - y_m))), int(np.argmin(np.abs(self.xs - x_m)))

    def point(self, row: int, col: int) -> np.ndarray:
        """(3,) surface point of a pixel (NaN where no surface)."""
        return np.array([self.xs[col], self.ys[row], self.height_m[row, col]])


def front_field(
    scan: Scan, x_range_m: tuple[float, float], y_range_m: tuple[float, float], step_m: float, sigma_m: float
) -> FrontField:
    """:class:`FrontField` of ``scan`` on a grid of ``step_m`` over the window, the slopes smoothed by a Gaussian
    of ``sigma_m`` (normalised over the covered pixels) before differentiating. The front-facing triangles are
    rasterised orthographically (:func:`rasterize`, nearest to +Z wins); heights and vertex normals are
    interpolated with the barycentric weights (pure numpy + OpenCV)."""
    import cv2

    v = np.asarray(scan.vertices_m, np.float64)
    f = np.asarray(scan.faces, np.int64)
    f = f[face_normals(v, f)[:, 2] > 0.0]
    x0, x1 = float(x_range_m[0]), float(x_range_m[1])
    y0, y1 = float(y_range_m[0]), float(y_range_m[1])
    w = max(int(math.ceil((x1 - x0) / step_m)), 3)
    h = max(int(math.ceil((y1 - y0) / step_m)), 3)
    px = np.stack([(v[:, 0] - x0) / step_m, (y1 - v[:, 1]) / step_m], axis=1)
    depth = float(v[:, 2].max()) + 10.0 - v[:, 2]  # far behind: 1/z interpolation is then linear to 1e-6
    fid, bary, _ = rasterize(px[f], h, w, tri_depth=depth[f])
    tri_px = px[f]
    over = np.all(tri_px.max(axis=1) >= 0, axis=1) & (tri_px[:, :, 0].min(axis=1) <= w) & (tri_px[:, :, 1].min(axis=1) <= h)
    edges = np.linalg.norm(tri_px[over] - np.roll(tri_px[over], 1, axis=1), axis=2)
    edge_px = float(np.median(edges)) if edges.size else 0.0
    ok = fid >= 0
    tri = f[np.maximum(fid, 0)]
    z = np.where(ok, np.einsum("hwk,hwk->hw", bary, v[tri, 2]), np.nan)
    n = np.einsum("hwk,hwkc->hwc", bary, np.asarray(scan.vertex_normals, np.float64)[tri])
    nz = np.maximum(n[..., 2], 0.05)
    okf = ok.astype(np.float32)
    sig = max(float(sigma_m) / step_m, 0.5)
    weight = cv2.GaussianBlur(okf, (0, 0), sig)

    def smooth(a: np.ndarray) -> np.ndarray:
        return cv2.GaussianBlur(np.where(ok, a, 0.0).astype(np.float32), (0, 0), sig) / np.maximum(weight, 1e-6)

    gx = smooth(-n[..., 0] / nz)  # dz/dx
    gy = smooth(-n[..., 1] / nz)  # dz/dy (y up; rows run down)
    hyy = -np.gradient(gy, axis=0) / step_m
    lap = np.gradient(gx, axis=1) / step_m + hyy
    inside = ok & (weight > 0.5)
    xs = x0 + (np.arange(w) + 0.5) * step_m
    ys = y1 - (np.arange(h) + 0.5) * step_m
    return FrontField(xs, ys, z, np.where(inside, lap, np.nan), np.where(inside, hyy, np.nan),
                      np.where(inside, gy, np.nan), np.where(inside, gx, np.nan), edge_px)


# refine_features (geometry-only scans; window, grid and smoothing in inter-ocular distances)
FEATURE_FIELD_STEP_EYES = 1.0 / 256.0  # 0.25 mm at 64 mm
FEATURE_FIELD_SIGMA_EYES = 1.0 / 96.0  # smoothing of the slopes (0.7 mm)
BROAD_SIGMA_EYES = 1.0 / 16.0  # _brow_features: the slope at this smoothing (4 mm) is the background's
LIP_REACH_EYES = 0.25  # _mouth_features: the vermilion border is searched this far above / below the slit
BROW_END_LEVEL = 0.4  # _brow_features: a brow ends where its upper contour's fall drops below this of the middle's
# ...and at its inner end (21 / 22) below this: past the inner end the trace runs on along the brow ridge's own fall
# toward the glabella. Re-read with each brow's inner end at this level (brow19b; relief seeds 0-9, default mesh, the
# designed points + 1.5 mm, the trace's least fall / the start's from the start on): the designed inner end reads
# 0.64-0.78 of the middle's, the trace 2 mm past it 0.22-0.41 and 5 mm past 0.21-0.38 (both brows alike; the outer
# ends at BROW_END_LEVEL 0.40-0.59, 2 mm past 0.04-0.18: seed 4's 17 reads 0.399, so that trace stops a pixel short).
# At 0.4 the inner end of relief seed 0's right brow ran 6 mm on in the user-form run (to 0.081 against a level of
# 0.080; issue 19, seeds19), or not, as the eye distance moved by 1 mm. Calibrated on the procedural heads only
# (margins 0.5 / 0.41 = 1.22 and 0.64 / 0.5 = 1.28; 0.55 cost the clean designed-point detections of
# tests/test_scan_landmarks.py -k clean_relief their gain).
BROW_INNER_END_LEVEL = 0.5
# Evidence that a feature is in the geometry (below it, refine_features keeps the detection): the mouth slit's
# curvature (1/m; a crease of radius <= 2.5 mm), the brow's and lids' detail slope, the eye corners' detail slope.
# The procedural heads' smooth relief (no such features) reaches 264-362 /m, 0.07-0.135, 0.07-0.114 and 0.10-0.15;
# their feature relief 446-595 /m, 0.19-0.26, 0.20-0.30 and 0.38-0.46 (seeds 0-5, at the designed points).
SLIT_MIN_CURVATURE = 400.0
# The slit's depth (issue 19, mouth19; slit_depth_m): the curvature above is per pixel of a field smoothed by 0.7 mm,
# so it grows as the mesh gets finer (a smooth head's lip junction, seeds 0-4: 253-368 /m on the 1.9 mm default mesh,
# 350-390 on a 2 mm one, 426-577 on 1.5 mm, 602-790 on 1.1 mm, 766-987 on 0.7 mm) and the floor passes smooth lips from
# 1.5 mm edges down. The groove's two-sided depth (bottom within 1.5 mm of the curvature peak, walls within 5 mm) is
# the geometry itself: smooth heads 1.07-2.25 mm on 0.7-1.5 mm meshes (seeds 0-5), the relief heads' 3 mm slit
# 3.3-5.1 mm there. A mesh coarser than SLIT_DEPTH_MAX_EDGE_M does not resolve it (relief seed 2 on its 2 mm default
# mesh: 1.98 mm, as deep as a smooth lip junction; smooth heads there <= 1.15): the curvature floor alone judges
# such a mesh, as it was calibrated on them. See docs/scan_format.md "Noisy scans".
SLIT_MIN_DEPTH_M = 0.0027
SLIT_BOTTOM_EYES = 1.5 / 64.0
SLIT_WALL_EYES = 5.0 / 64.0
SLIT_DEPTH_MAX_EDGE_M = 0.0018
MIN_DETAIL_SLOPE = 0.16
MIN_CORNER_SLOPE = 0.25
SLIT_END_LEVEL = 0.2  # the mouth slit ends (48 / 54) where its ∂²z/∂y² falls below this fraction of the centre's
FEATURE_MAX_MOVE_EYES = 0.4  # a refined point further than this from the combined one keeps the latter
# Per group, tighter (issue 19, review of noisy scans): a move beyond these keeps the point where it was. Measured
# on the clean relief heads (seeds 0-1; per view, detections with 2.5 mm error; the brows' 14 mm against a
# 15.3-15.8 mm limit, about 9 % headroom): see docs/scan_format.md.
FEATURE_MAX_MOVE_EYES_BY_GROUP = ((np.arange(17, 27), 0.25), (np.arange(36, 48), 0.15))
# Evidence relative to the window's own noise floor: a feature counts only if its peak also exceeds NOISE_K times
# the window's robust noise level (1.4826 MAD of the same quantity over the window's pixels); the brows' peak is
# that of the fall averaged over the columns within BROW_EVIDENCE_EYES of the middle point (a brow is a line, a
# noise spike is not), the eye corners' and lids' over EYE_EVIDENCE_PX pixels across.
NOISE_K = 2.0
BROW_EVIDENCE_EYES = 0.08
# Each feature's peak must also stand clear of the scan's grain in the very field the search reads (after its 0.7 mm
# smoothing; grain_level, the MAD of what a box of GRAIN_BOX_PX = 2.25 mm, or GRAIN_BOX_EDGES mesh edges where wider,
# removes): peak > *_MIN_SNR x grain, and peak - GRAIN_DISCOUNT_K x grain above the absolute floor above. Calibrated
# (issue 19, noise19) on relief / smooth heads on a 0.7 mm mesh with sigma 0.1-0.3 mm of noise along the normals
# (docs/scan_format.md "Noisy scans"): the ratio falls as 1/sigma; the floors sit where the search without them
# goes wrong (brows from 0.2 mm: ratio 10.6-15.3 at 0.2, 18.2-24 at 0.1) or where smooth heads' noise peaks stop
# (eye corners <= 10.1, lids <= 6.3, vermilion, slit), so 0.1 mm scans are refined and 0.3 mm ones right or left.
GRAIN_BOX_PX = 9
GRAIN_BOX_EDGES = 2.0
# Off-mesh pixels (NaN) are left out of the grain (grain19): a pixel is measured where GRAIN_MIN_COVER of its box is on
# the mesh, and at least GRAIN_MIN_BOXES boxes' worth of pixels (16 * box_px**2: 1296 at 9 px, 3600 at a widened
# 15 px) must be (the MAD of a 0.7 mm-smoothed white noise over 16 boxes scatters by 10 %, over 4 by 20 %); else the
# grain is unmeasurable and the feature refused. The count scales with the box's area because a box is widened where
# the error varies over wider mesh edges (review14; 40 seeds: noise smoothed 4.7 px, box 15 px, 1296 px scatter
# 18.5 %, 3600 px 10.0 %; smoothed 2.8 px, box 9 px, 1296 px 10.8 %).
GRAIN_MIN_COVER = 0.5
GRAIN_MIN_BOXES = 16
BROW_MIN_SNR = 16.0
# ...at the GRAIN_BOX_PX box; a box widened to GRAIN_BOX_EDGES mesh edges also removes the clean relief's own shape
# (a box's residual grows as its width squared), so the floor falls as sqrt(GRAIN_BOX_PX / box) (brow19, issue 19):
# the 128-144-row relief head (box 15-19 px) reaches 15.6-19.4 clean, <= 8.3 at 0.2-0.3 mm of noise; floor 11-12.4.
# The slit (grain19): 60 was set on grains that counted the mouth window's off-mesh corners (below the jaw, ~20 % of
# it on the 0.7 mm face) as zeros; measured on the mesh only, the ratios fall 10-30 %: relief 0.1 mm 63.8-74.9 (seeds
# 0-5, one detection each), smooth 0.1-0.3 <= 41.3, relief 0.2 <= 41.5; 50 sits between (margins 1.28 / 1.21).
MOUTH_MIN_SNR = 50.0
EYE_CORNER_MIN_SNR = 12.0
LID_MIN_SNR = 8.0
LIP_MIN_SNR = 8.0
GRAIN_DISCOUNT_K = 2.0
BROW_NOISE_K = 1.5  # the averaged profile's noise is lower than the pixels' (whose MAD the brow's band inflates)
EYE_EVIDENCE_PX = 2
# _brow_features: a brow under MIN_DETAIL_SLOPE is still refined when the other brow clears it and its own start's fall
# reaches this of the other's (the floor tells a head with brows from one without; one brow in the geometry answers
# that). Relief seeds 1 / 7 (brow19, issue 19): partners 0.159-0.186 against 0.095-0.11 (cleared brows 0.19-0.22).
BROW_PARTNER_LEVEL = 0.5
BROW_LENGTH_TOLERANCE = 0.25  # _brow_features: a traced brow this fraction longer / shorter than detected is noise
# _brow_features: a brow whose fall is narrow is a band's edge, not the brow ridge's own shape (brow19b, issue 19):
# the averaged profile's width at half its peak, relief heads (seeds 0-9, designed points + 1.5 mm) 3.9-5.3 mm on the
# 144-row default mesh, 4.2-5.8 on 128 rows, 5.4-7.0 on 96 (it widens with the mesh's edges); the smooth heads' brow
# ridge 8.0-9.0 mm at every one of them (its shape, not the mesh's). In eye distances (the heads' 60-68 mm): relief
# <= 0.087 on 128-144 rows (0.090-0.107 on 96), smooth >= 0.126 (>= 0.117 on seeds 4 / 9 with the detections 4 mm
# high). A brow this narrow (BROW_MAX_WIDTH_EYES; margins 1.21 / 1.11) needs only BROW_NARROW_MIN_SLOPE instead of
# MIN_DETAIL_SLOPE, which a coarse mesh's blunted band misses: relief seed 7 on 128 rows 0.167 (0.151 less 2 grains),
# on 96 rows 0.114-0.126 (0.093-0.105), where the smooth heads' ridge reaches 0.142 (so no slope floor alone tells
# them apart there; seed 3 0.136-0.143 on 96 rows).
BROW_MAX_WIDTH_EYES = 0.105
BROW_NARROW_MIN_SLOPE = 0.08
MOUTH, BROWS = np.arange(48, 68), np.arange(17, 27)
UPPER_LIP, LOWER_LIP = np.arange(49, 54), np.arange(55, 60)


def refine_features(scan: Scan, points_m: np.ndarray) -> np.ndarray:
    """The mouth (48–67) and brows (17–26) put on the geometry's features, for geometry-only scans (no colour
    regions; on their shaded renders the detector puts the mouth 5–20 mm off). In the face's frame
    (:func:`face_frame`), on the frontmost surface (:func:`front_field`):

    - the mouth slit: of the creases (local maxima of ∂²z/∂y² in the columns around the mouth's centre) below
      the detected subnasale 33 and upper lip 51 that show a slit's evidence, the one nearest the detected inner lip
      (:func:`_slit_row`; not the sharpest: the nose's base can be sharper), traced outward column by column
      (:func:`_trace_crease`); the corners 48 / 54 where its ∂²z/∂y² falls below ``SLIT_END_LEVEL`` of the
      centre's; the inner lip 60–67 on it, at the groove's bottom (its lowest surface within ``SLIT_BOTTOM_EYES``);
    - the outer lip's vermilion border: in each point's column, the steepest rise toward the lips (most
      negative ∂z/∂y above the slit for 49–53, most positive below it for 55–59);
    - the brows' upper contour (17–26): in each point's column, the steepest fall of the raised brow (most
      negative ∂z/∂y) within 0.12 inter-ocular distances of its combined height.

    The x of each upper / inner mouth point is its combined x mapped by the combined corners → found corners;
    the lower lip 55–59 is spaced evenly from corner to corner. A point with
    no evidence or one moving more than ``FEATURE_MAX_MOVE_EYES`` keeps its combined position; so does a feature
    the geometry does not hold (no crease with a slit's evidence: on a fine mesh sharper than
    ``SLIT_MIN_CURVATURE`` and deeper than ``SLIT_MIN_DEPTH_M``, on a coarser one sharp enough or deep enough alone
    (:func:`_slit_row`); a detail slope below
    ``MIN_DETAIL_SLOPE`` / ``MIN_CORNER_SLOPE``, a narrow brow ``BROW_NARROW_MIN_SLOPE``: a smooth scan keeps its
    detections, which the reliability rule
    then judges) or not clear of the scan's grain in the field the search reads (:func:`_clear_of_grain`,
    :func:`grain_level`: ``BROW_MIN_SNR``, ``MOUTH_MIN_SNR``, ``LIP_MIN_SNR``, ``EYE_CORNER_MIN_SNR``,
    ``LID_MIN_SNR``; :func:`noise_level`, ``NOISE_K``: a feature drowned in noise is left unrefined rather than put
    on a false contour, on which every view would agree). The brows and eyes move at most
    ``FEATURE_MAX_MOVE_EYES_BY_GROUP``. Needs 30 and 17–67 finite."""
    def search(turned: Scan, q: np.ndarray, eyes: float) -> dict[int, np.ndarray]:
        return {**_mouth_features(turned, q, eyes), **_brow_features(turned, q, eyes), **_eye_features(turned, q, eyes)}

    limits = np.full(68, FEATURE_MAX_MOVE_EYES)
    for ids, limit in FEATURE_MAX_MOVE_EYES_BY_GROUP:
        limits[ids] = np.minimum(limits[ids], limit)
    return _refine_in_face_frame(scan, points_m, [30, *range(17, 68)], search, limits)


def _refine_in_face_frame(scan: Scan, points_m: np.ndarray, needed: Sequence[int],
                          search: Callable[[Scan, np.ndarray, float], dict[int, np.ndarray]],
                          max_move_eyes: float | np.ndarray) -> np.ndarray:
    """``points_m`` with the points ``search`` finds on the scan turned into the face's frame (:func:`face_frame`;
    called with the turned scan, the points in that frame and the eye distance) turned back; a point moving more
    than ``max_move_eyes`` eye distances (a number, or one per landmark) keeps its place, and all do unless the
    ``needed`` points are finite."""
    p = np.asarray(points_m, np.float64).copy()
    if not np.all(np.isfinite(p[list(needed)])):
        return p
    r = face_frame(p)
    eyes = float(np.linalg.norm(p[36:42].mean(0) - p[42:48].mean(0)))
    if r is None or eyes <= 0:
        return p
    q = p @ r.T
    limit = np.broadcast_to(np.asarray(max_move_eyes, np.float64), (68,))
    for i, found in search(rotate_scan(scan, r), q, eyes).items():
        if np.all(np.isfinite(found)) and float(np.linalg.norm(found[:2] - q[i, :2])) <= limit[i] * eyes:
            p[i] = found @ r
    return p


def noise_level(values: np.ndarray) -> float:
    """Robust noise level of ``values`` (1.4826 × the median absolute deviation over the finite ones; 0 if none)."""
    v = np.asarray(values, np.float64)
    v = v[np.isfinite(v)]
    if v.size == 0:
        return 0.0
    return 1.4826 * float(np.median(np.abs(v - np.median(v))))


def grain_level(values: np.ndarray, box_px: int = GRAIN_BOX_PX) -> float:
    """The scan's own noise in ``values`` (a field, NaN off the mesh): :func:`noise_level` of what a ``box_px`` box
    filter removes. A feature as broad as a brow's band or a lid's step passes the filter; a noisy mesh's grain
    (white noise along the normals of a 0.1-0.3 mm MVS / structured-light scan) does not. Off-mesh pixels count
    for nothing: the box mean is over the box's on-mesh pixels, and only pixels on the mesh whose box is at least
    ``GRAIN_MIN_COVER`` on it are measured (filled with zeros, a window 60 % off the mesh read a grain of 0). With
    fewer such pixels than ``GRAIN_MIN_BOXES`` boxes hold (``16 * box_px**2``) the grain is not measurable: ``inf``,
    and :func:`_clear_of_grain` refuses the feature. On a field with no NaN it is the plain box residual's (the box mean's divisor is 1)."""
    import cv2

    v = np.asarray(values, np.float32)
    on = np.isfinite(v)
    box = (int(box_px), int(box_px))
    cover = cv2.blur(on.astype(np.float32), box)  # exactly 1 where the whole box is on the mesh
    mean = cv2.blur(np.where(on, v, 0.0).astype(np.float32), box) / np.maximum(cover, 1e-6)
    use = on & (cover >= GRAIN_MIN_COVER)
    if int(use.sum()) < GRAIN_MIN_BOXES * int(box_px) ** 2:
        return math.inf
    return noise_level((v - mean)[use])


def _clear_of_grain(what: str, peak: float, grain: float, min_snr: float, floor: float = 0.0) -> bool:
    """Whether a feature's ``peak`` stands ``min_snr`` times above the ``grain`` (:func:`grain_level`) of the field
    the search reads, and, less ``GRAIN_DISCOUNT_K`` grains (what the grain alone can add to a peak searched for),
    still above the feature's absolute ``floor``. The ratio is logged (debug): the noise floors' calibration."""
    snr = float(peak) / float(grain) if grain > 0 else math.inf
    log.debug("evidence %s: peak %.4g grain %.4g snr %.2f min %.1f", what, peak, grain, snr, min_snr)
    return snr > min_snr and float(peak) - GRAIN_DISCOUNT_K * float(grain) > floor


def _column_extreme(values: np.ndarray, rows: np.ndarray, col: int, sign: float, floor: float = 0.0) -> int | None:
    """The row of ``rows`` where ``sign`` · values[:, col] is largest (and > ``floor``), or None."""
    if rows.size == 0:
        return None
    v = sign * values[rows, col]
    if not np.any(np.isfinite(v)) or np.nanmax(v) <= floor:
        return None
    return int(rows[int(np.nanargmax(v))])


def _half_width(values: np.ndarray, row: int) -> float:
    """Width (pixels) of the run of the 1D ``values`` around ``row`` that stays above half ``values[row]``, its ends
    interpolated linearly; a run reaching an end of ``values`` is counted to that end."""
    v = np.nan_to_num(np.asarray(values, np.float64), nan=-np.inf)
    half = 0.5 * v[row]
    lo = row
    while lo > 0 and v[lo - 1] > half:
        lo -= 1
    hi = row
    while hi < v.size - 1 and v[hi + 1] > half:
        hi += 1
    left = lo - (v[lo] - half) / (v[lo] - v[lo - 1]) if lo > 0 and np.isfinite(v[lo - 1]) else float(lo)
    right = hi + (v[hi] - half) / (v[hi] - v[hi + 1]) if hi < v.size - 1 and np.isfinite(v[hi + 1]) else float(hi)
    return float(right - left)


def slit_depth_m(field: FrontField, cols: np.ndarray, row: int, eyes: float) -> float:
    """Depth (m) of a horizontal groove near ``row``, both walls counted: on the surface's height profile (averaged
    over ``cols``), the bottom is the lowest point within ``SLIT_BOTTOM_EYES`` of ``row``, each wall the highest
    point within ``SLIT_WALL_EYES`` above / below the bottom, and the depth the lower wall's height over the
    bottom (a one-sided step, a slope or a bump gives <= 0). Measured on the heights at a fixed physical scale, so
    the same geometry gives the same depth on any mesh that resolves it. A hole in the profile near ``row`` (an
    open mouth) counts as infinitely deep."""
    cells = field.height_m[:, cols]
    count = np.sum(np.isfinite(cells), axis=1)
    z = np.where(count > 0, np.nansum(cells, axis=1) / np.maximum(count, 1), np.nan)
    step = float(abs(field.ys[0] - field.ys[1])) if field.ys.size > 1 else 1.0
    near = max(1, int(round(SLIT_BOTTOM_EYES * eyes / step)))
    wall = max(1, int(round(SLIT_WALL_EYES * eyes / step)))
    seg = z[max(row - near, 0) : row + near + 1]
    if seg.size == 0 or not np.all(np.isfinite(seg)):
        return math.inf if seg.size else 0.0
    bottom = max(row - near, 0) + int(np.argmin(seg))
    above, below = z[max(bottom - wall, 0) : bottom], z[bottom + 1 : bottom + wall + 1]
    if not (np.any(np.isfinite(above)) and np.any(np.isfinite(below))):
        return 0.0
    return float(min(np.nanmax(above), np.nanmax(below)) - z[bottom])


def _slit_row(field: FrontField, profile: np.ndarray, centre: np.ndarray, detected_y_m: float, subnasale_y_m: float,
              eyes: float, fine: bool, upper_lip_y_m: float = math.inf) -> int | None:
    """The mouth slit's row in ``profile`` (the ∂²z/∂y² of ``field``'s ``centre`` columns), or None: of the
    profile's creases (its local maxima) below the detected subnasale (``subnasale_y_m``, iBUG 33) and below the
    detected upper lip's vermilion border (``upper_lip_y_m``, iBUG 51) that show a slit's evidence, the one nearest
    the detected inner lip's height ``detected_y_m``. Evidence: a crease sharper than ``SLIT_MIN_CURVATURE`` and clear of the field's grain
    (``MOUTH_MIN_SNR``), on a mesh that resolves the slit's depth (``fine``: ``SLIT_DEPTH_MAX_EDGE_M``) also deeper than
    ``SLIT_MIN_DEPTH_M`` (:func:`slit_depth_m`: on a fine mesh a smooth lip junction passes the curvature); on a
    coarser mesh either the curvature or the depth (with the grain ratio): a coarse mesh makes a groove
    shallower, never deeper, and blunts a slit's curvature (relief seed 8 on its 2.2 mm mesh: 384-399 /m, 3.3 mm
    deep).

    Below 33 and nearest, not the sharpest (issue 19, seeds19): the window also holds the nose's base, where the
    steep columella meets the lip, a crease of 270-460 /m on the relief heads' default meshes (their slits 394-590),
    and in the yawed views of relief seed 8 it was the sharpest: the mouth went onto it, 22-24 mm off, in both.
    The detections' inner lip is up to 15 mm high on those heads' renders (seeds 0-8, five views each; 33 within
    -3 / +7 mm), the nose's base 16-31 mm above the slit.

    Below 51 (issue 19, mouth19): on a 128-row mesh (2.2 mm edges) the slit is blunted under both floors (relief
    seed 2: 274-296 /m, 1.6-1.7 mm deep) while the hollow between the nose's base and the upper lip's bulge reads
    3.0-3.3 mm deep, 4-6 mm above the detected 51 in every view: the mouth went onto it, all views agreeing, the
    lower lip 10.5 mm off and accepted. The detections' 51 lies 4.2-22 mm above the slit (relief seeds 0-9, default
    mesh, five views each): the slit is never above it."""
    grain = grain_level(field.hyy, field.grain_box_px)
    p = np.where(np.isfinite(profile), profile, -np.inf)
    left, right = np.concatenate([[-np.inf], p[:-1]]), np.concatenate([p[1:], [-np.inf]])
    below = (field.ys < subnasale_y_m) & (field.ys < upper_lip_y_m)
    peaks = np.flatnonzero((p > 0) & (p >= left) & (p >= right) & below)
    target = int(np.argmin(np.abs(field.ys - detected_y_m)))
    for row in sorted(peaks.tolist(), key=lambda r: abs(r - target)):
        peak = float(profile[row])
        sharp = peak > SLIT_MIN_CURVATURE and _clear_of_grain("mouth", peak, grain, MOUTH_MIN_SNR, SLIT_MIN_CURVATURE)
        if sharp and not fine:
            return row
        if fine and not sharp:
            continue
        depth = slit_depth_m(field, centre, row, eyes)
        log.debug("slit depth %.3g mm (min %.3g) at curvature %.4g /m", 1000 * depth, 1000 * SLIT_MIN_DEPTH_M, peak)
        if sharp and depth > SLIT_MIN_DEPTH_M:
            return row
        # the depth alone (a coarse mesh), measured: a hole next to the row (an open mouth) is no such evidence
        if math.isfinite(depth) and depth > SLIT_MIN_DEPTH_M and _clear_of_grain("mouth", peak, grain, MOUTH_MIN_SNR):
            return row
    return None


def _mouth_features(scan: Scan, q: np.ndarray, eyes: float) -> dict[int, np.ndarray]:
    """:func:`refine_features`' mouth search in the face's frame: {landmark: surface point}."""
    left, right = q[48], q[54]
    mid, half = 0.5 * (left[0] + right[0]), 0.5 * abs(right[0] - left[0])
    top = q[30, 1] - 0.1 * eyes
    bottom = min(q[57, 1], q[51, 1]) - 0.45 * eyes
    if not top > bottom or half <= 0:
        return {}
    step = FEATURE_FIELD_STEP_EYES * eyes
    window = ((mid - half - 0.35 * eyes, mid + half + 0.35 * eyes), (bottom, top))
    field = front_field(scan, *window, step, FEATURE_FIELD_SIGMA_EYES * eyes)
    broad = front_field(scan, *window, step, BROAD_SIGMA_EYES * eyes)  # the lips' and chin's own slope
    centre = np.flatnonzero(np.abs(field.xs - mid) <= 0.06 * eyes)
    if centre.size:  # the mean of each row's finite values (NaN where none: an open mouth's hole)
        cells = field.hyy[:, centre]
        count = np.sum(np.isfinite(cells), axis=1)
        profile = np.where(count > 0, np.nansum(cells, axis=1) / np.maximum(count, 1), np.nan)
    else:
        profile = np.array([np.nan])
    fine = field.edge_px * step <= SLIT_DEPTH_MAX_EDGE_M  # a mesh fine enough to show the slit's depth
    row0 = _slit_row(field, profile, centre, 0.5 * (q[62, 1] + q[66, 1]), q[33, 1], eyes, fine, q[51, 1])
    if row0 is None:
        return {}  # no crease that is a closed mouth's slit (or a noisy scan's): the detection is kept
    col0 = field.pixel(mid, 0.0)[1]
    level = SLIT_END_LEVEL * float(field.hyy[row0, col0])
    if not level > 0:
        return {}
    slit = {col0: row0}
    ends = {}
    for direction in (-1, 1):
        row, col = row0, col0
        while 0 < col < field.xs.size - 1:
            nxt = _trace_crease(field.hyy, row, col, col + direction)
            if nxt is None or not field.hyy[nxt, col + direction] > level:
                break
            col, row = col + direction, nxt
            slit[col] = row
        ends[direction] = (row, col)
    new = {48: field.point(*ends[-1]), 54: field.point(*ends[1])}
    span_old = right[0] - left[0]
    span_new = new[54][0] - new[48][0]
    if not span_new > 0.5 * span_old:
        return {}
    slope = field.slope_y - broad.slope_y
    grain_lip = grain_level(slope, field.grain_box_px)
    for i in range(49, 68):
        if i == 54:
            continue
        if i in LOWER_LIP:  # evenly spaced from corner to corner, as iBUG (and datagen.landmark_refine) spaces them
            x = new[54][0] - (i - 54) / 6.0 * span_new
        else:
            x = new[48][0] + (q[i, 0] - left[0]) / span_old * span_new
        col = field.pixel(x, 0.0)[1]
        srow = slit.get(col)
        if srow is None:
            continue
        # the inner lip at the groove's bottom (the lowest surface near the crease, as slit_depth_m reads it): on a
        # 128-row mesh the crease's peak sits ~1.3 mm up the upper wall, the inner lip 3-4 mm in front (mouth19)
        if i >= 60:
            near = max(1, int(round(SLIT_BOTTOM_EYES * eyes / step)))
            z = field.height_m[max(srow - near, 0) : srow + near + 1, col]
            if z.size and np.all(np.isfinite(z)):
                srow = max(srow - near, 0) + int(np.argmin(z))
            new[i] = field.point(srow, col)
            continue
        margin = max(1, int(round(0.02 * eyes / step)))  # past the slit's own walls
        if i in UPPER_LIP:
            rows = np.arange(max(srow - int(round(LIP_REACH_EYES * eyes / step)), 0), max(srow - margin, 0))
            row = _column_extreme(slope, rows, col, -1.0)
        else:
            rows = np.arange(srow + margin, min(srow + int(round(LIP_REACH_EYES * eyes / step)), field.ys.size))
            row = _column_extreme(slope, rows, col, 1.0)
        sign = -1.0 if i in UPPER_LIP else 1.0
        if row is not None and _clear_of_grain(f"vermilion {i}", sign * float(slope[row, col]), grain_lip,
                                               LIP_MIN_SNR, MIN_DETAIL_SLOPE):
            new[i] = field.point(row, col)
    return new


EYE_REACH_EYES = 0.12  # _eye_features: the lid margins are searched this far from the eye's centre (y)
# _eye_features: where both corners are found, each lid point's margin is searched at its 300-W place between them
# (37 / 41 a third of the way from 36 toward 39, 38 / 40 two thirds; alike 43-47), as refine_eyelids spaces them. On a
# geometry-only scan's shaded renders the detector's lid points sit up to 5 mm along the lid from it (issue 19,
# seeds19: relief seed 3's 44 4.3-5.3 mm toward the outer corner in all five views), past refine_eyelids' bound, and
# the margin found in the detected column was that wrong place's (44: 5.9 mm off).
LID_FRACTION = {1: 1.0 / 3.0, 2: 2.0 / 3.0, 4: 2.0 / 3.0, 5: 1.0 / 3.0}  # by offset in the eye's six points


def _eye_features(scan: Scan, q: np.ndarray, eyes: float) -> dict[int, np.ndarray]:
    """:func:`refine_features`' eye search in the face's frame: {landmark: surface point}. The lid margins stand
    in front of the eyeball: on each eye's row through its centre (the mean of its six points) the corners are
    the steepest rises outward (∂z/∂x less that of the surface smoothed by ``BROAD_SIGMA_EYES``) on either side;
    in each lid point's column the upper / lower margin is the steepest rise above / below the centre, the column
    at the point's 300-W place between the corners where both were found (``LID_FRACTION``; else its own)."""
    import cv2

    new: dict[int, np.ndarray] = {}
    step = FEATURE_FIELD_STEP_EYES * eyes
    for ids in (np.arange(36, 42), np.arange(42, 48)):
        e = q[ids]
        c = e.mean(0)
        window = ((c[0] - 0.4 * eyes, c[0] + 0.4 * eyes), (c[1] - EYE_REACH_EYES * eyes, c[1] + EYE_REACH_EYES * eyes))
        field = front_field(scan, *window, step, FEATURE_FIELD_SIGMA_EYES * eyes)
        broad = front_field(scan, *window, step, BROAD_SIGMA_EYES * eyes)
        sx = np.nan_to_num(field.slope_x - broad.slope_x, nan=0.0)
        sy = np.nan_to_num(field.slope_y - broad.slope_y, nan=0.0)
        floor_x = max(MIN_CORNER_SLOPE, NOISE_K * noise_level(field.slope_x - broad.slope_x))
        floor_y = max(MIN_DETAIL_SLOPE, NOISE_K * noise_level(field.slope_y - broad.slope_y))
        grain_x = grain_level(field.slope_x - broad.slope_x, field.grain_box_px)
        grain_y = grain_level(field.slope_y - broad.slope_y, field.grain_box_px)
        k = 2 * EYE_EVIDENCE_PX + 1  # averaged across the edge's run: a corner's rows, a lid's columns
        sx_avg = cv2.blur(sx.astype(np.float32), (1, k))
        sy_avg = cv2.blur(sy.astype(np.float32), (k, 1))
        row, col = field.pixel(c[0], c[1])
        left, right = (ids[0], ids[3]) if e[0, 0] < e[3, 0] else (ids[3], ids[0])  # corners at -x / +x
        cols = np.arange(field.xs.size)
        for i, sel, sign in ((left, cols < col, -1.0), (right, cols > col, 1.0)):
            v = np.where(sel, sign * sx[row], -np.inf)
            j = int(np.argmax(v))
            if (v[j] > MIN_CORNER_SLOPE and sign * sx_avg[row, j] > floor_x
                    and _clear_of_grain(f"eye_corner {int(i)}", v[j], grain_x, EYE_CORNER_MIN_SNR, MIN_CORNER_SLOPE)):
                new[int(i)] = field.point(row, j)
        above = np.flatnonzero(field.ys > c[1])
        below = np.flatnonzero(field.ys < c[1])
        first, last = int(ids[0]), int(ids[3])  # the corners 36 / 39 (42 / 45)
        for off, rows, sign in ((1, above, 1.0), (2, above, 1.0), (4, below, -1.0), (5, below, -1.0)):
            i = int(ids[off])
            x = q[i, 0]
            if first in new and last in new:  # the lid point's own column: the 300-W spacing between the corners
                x = new[first][0] + LID_FRACTION[off] * (new[last][0] - new[first][0])
            ci = field.pixel(x, q[i, 1])[1]
            found = _column_extreme(sy, rows, ci, sign, MIN_DETAIL_SLOPE)
            if (found is not None and sign * sy_avg[found, ci] > floor_y
                    and _clear_of_grain(f"lid {i}", sign * sy[found, ci], grain_y, LID_MIN_SNR, MIN_DETAIL_SLOPE)):
                new[i] = field.point(found, ci)
    return new


def _trace_ends(values: np.ndarray, row: int, col: int, levels: dict[int, float], reach_px: int = 2
                ) -> tuple[dict[int, int], dict[int, tuple[int, int]]]:
    """Follow a line of large ``values`` (the row of the largest within ``reach_px`` per column) from pixel
    (row, col) both ways while it stays above ``levels[direction]`` (toward -x: -1, +x: +1): ({column: row},
    {-1 / +1: (row, col) of each end})."""
    line = {col: row}
    ends = {}
    for direction in (-1, 1):
        r, c = row, col
        level = levels[direction]
        while 0 < c < values.shape[1] - 1:
            lo = max(r - reach_px, 0)
            window = values[lo : r + reach_px + 1, c + direction]
            if not np.any(np.isfinite(window)) or not np.nanmax(window) > level:
                break
            c, r = c + direction, lo + int(np.nanargmax(window))
            line[c] = r
        ends[direction] = (r, c)
    return line, ends


def _brow_features(scan: Scan, q: np.ndarray, eyes: float) -> dict[int, np.ndarray]:
    """:func:`refine_features`' brow search in the face's frame: {landmark: surface point}. Per brow, the upper
    contour (steepest fall, most negative ∂z/∂y less that of the surface smoothed by ``BROAD_SIGMA_EYES``, within
    0.12 inter-ocular distances of the middle point 19 / 24; its row the peak of the fall averaged over the columns
    within ``BROW_EVIDENCE_EYES``, above ``BROW_NOISE_K`` × :func:`noise_level`, and the start's fall above
    ``BROW_MIN_SNR`` × :func:`grain_level`, and above ``MIN_DETAIL_SLOPE``, or ``BROW_NARROW_MIN_SLOPE`` where the
    profile's peak is at most ``BROW_MAX_WIDTH_EYES`` wide at half height (a band's edge that a coarse mesh blunts;
    the brow ridge's own shape is broader); a brow under the floor is searched again above
    ``BROW_PARTNER_LEVEL`` of the other brow's start where that one was refined) is traced both ways while its
    fall stays above ``BROW_END_LEVEL`` of the middle's (toward the inner end ``BROW_INNER_END_LEVEL``); its ends
    are the brow's ends (17 / 21, 22 / 26) and the five points are spaced evenly in x between them (as the 300-W
    markup), unless the traced length is off the detected one by more than ``BROW_LENGTH_TOLERANCE``."""
    b = q[BROWS]
    reach = 0.12 * eyes
    step = FEATURE_FIELD_STEP_EYES * eyes
    window = ((b[:, 0].min() - 0.15 * eyes, b[:, 0].max() + 0.15 * eyes), (b[:, 1].min() - reach, b[:, 1].max() + reach))
    field = front_field(scan, *window, step, FEATURE_FIELD_SIGMA_EYES * eyes)
    broad = front_field(scan, *window, step, BROAD_SIGMA_EYES * eyes)  # the forehead's and brow ridge's own slope
    fall_raw = broad.slope_y - field.slope_y
    noise = noise_level(fall_raw)
    fall = np.nan_to_num(fall_raw, nan=0.0)
    grain = grain_level(fall_raw, field.grain_box_px)
    min_snr = BROW_MIN_SNR * math.sqrt(GRAIN_BOX_PX / field.grain_box_px)
    def one_brow(ids: np.ndarray, floor: float) -> tuple[dict[int, np.ndarray], float]:
        """One brow's points and its start's fall (empty, 0 where not refined), its evidence above ``floor``."""
        row, col = field.pixel(q[ids[2], 0], q[ids[2], 1])
        rows = np.flatnonzero(np.abs(field.ys - q[ids[2], 1]) <= reach)
        near = np.flatnonzero(np.abs(field.xs - q[ids[2], 0]) <= BROW_EVIDENCE_EYES * eyes)
        profile = fall[:, near].mean(axis=1, keepdims=True) if near.size else fall[:, col : col + 1]
        # the brow's edge in the averaged profile, above the absolute and the noise floor; then its row in the column
        edge = _column_extreme(profile, rows, 0, 1.0, max(min(floor, BROW_NARROW_MIN_SLOPE), BROW_NOISE_K * noise))
        if edge is None:
            return {}, 0.0
        width_m = _half_width(profile[:, 0], edge) * step
        if width_m <= BROW_MAX_WIDTH_EYES * eyes:  # a band's edge: a coarse mesh may blunt it under the floor
            floor = min(floor, BROW_NARROW_MIN_SLOPE)
        elif not profile[edge, 0] > floor:
            return {}, 0.0
        log.debug("brow %d: fall %.4g, %.3g mm wide at half height, floor %.3g", int(ids[2]), profile[edge, 0],
                  1000 * width_m, floor)
        start = _column_extreme(fall, rows[np.abs(rows - edge) <= EYE_EVIDENCE_PX], col, 1.0, floor)
        if start is None or not _clear_of_grain(f"brow {int(ids[2])}", fall[start, col], grain, min_snr,
                                                floor):  # a noisy scan's brow: not refined
            return {}, 0.0
        inner, outer = (ids[4], ids[0]) if int(ids[0]) == 17 else (ids[0], ids[4])  # 21 / 22 inner, 17 / 26 outer
        inward = 1 if q[inner, 0] > q[outer, 0] else -1  # toward the inner end
        levels = {inward: BROW_INNER_END_LEVEL * float(fall[start, col]), -inward: BROW_END_LEVEL * float(fall[start, col])}
        line, ends = _trace_ends(fall, start, col, levels)
        (_, c0), (_, c1) = ends[-1], ends[1]
        detected = abs(q[ids[4], 0] - q[ids[0], 0]) / step
        log.debug("brow %d: traced %d px (x %.4g to %.4g m), detected %.0f px", int(ids[2]), c1 - c0, field.xs[c0],
                  field.xs[c1], detected)
        if c1 - c0 < 0.2 * eyes / step:
            return {}, 0.0
        if abs((c1 - c0) - detected) > BROW_LENGTH_TOLERANCE * detected:  # a noise dip or spike ended the trace
            return {}, 0.0
        outer_first = q[ids[0], 0] < q[ids[4], 0]  # the right brow runs outer -> inner along +x
        cols = np.linspace(c0, c1, 5) if outer_first else np.linspace(c0, c1, 5)[::-1]
        points = {int(i): field.point(line[c], c) for i, c in zip(ids, np.round(cols).astype(int), strict=True)
                  if c in line}
        return points, float(fall[start, col])

    pair = (np.arange(17, 22), np.arange(22, 27))
    found = [one_brow(ids, MIN_DETAIL_SLOPE) for ids in pair]
    for k in (0, 1):  # one brow in the geometry: its partner needs only to match it (BROW_PARTNER_LEVEL)
        if not found[k][0] and found[1 - k][0]:
            found[k] = one_brow(pair[k], BROW_PARTNER_LEVEL * found[1 - k][1])
            log.debug("brow %d: refined as the partner of %d: %s", int(pair[k][2]), int(pair[1 - k][2]),
                      bool(found[k][0]))
    return {**found[0][0], **found[1][0]}


# refine_lower_nose (window, grid and smoothing in inter-ocular distances of the combined eye centres)
NOSE_FIELD_STEP_EYES = 1.0 / 256.0  # grid step (0.25 mm at 64 mm)
NOSE_FIELD_SIGMA_EYES = 1.0 / 64.0  # smoothing of the slopes (1 mm): above the facets of a ~2 mm mesh
ALA_LEVEL = 0.35  # the nose's convex region: Laplacian below this fraction of the tip's (most convex) value
ALA_ANGLE_DEG = 60.0  # 31 / 35: the region's extreme toward this direction below the horizontal, outward
# The region's pixels are those below ALA_LEVEL, but whether they hold to the tip is judged at this lower level
# (hysteresis: the component of the pixels below ALA_LINK_LEVEL that holds the tip): each ala's lower outer lobe is
# a tail of the region 1-2 mm wide whose Laplacian sits near the level (the designed 31 / 35 at 0.30-0.41 of the
# tip's), and a scan's grain cuts it off (issue 19, nose19: relief seed 9 on the 0.7 mm face with 0.2 mm of noise
# lost its left lobe and put 35 on the wing's upper corner, 5 mm off; a closing of 0.75 mm rejoined it for one
# detection and not for another, the tip's level 4 % apart). Linked at 0.2-0.3 it is found (1.2 mm); clean heads'
# regions have no such gaps: unchanged (default mesh seeds 0-9, smooth and relief).
ALA_LINK_LEVEL = 0.25
# ...but only through pixels this close to the tip's own component below ALA_LEVEL (the lobe's gap): linked anywhere,
# the region took in grain blobs beside the ala (mend19, review18: smooth seed 1, 0.7 mm face, 0.2 mm of noise, 35
# 16.2 mm out from the tip against the designed 13.5, 3.6 mm off). 0.5-1.5 mm (/ 64 eyes) rejoin relief seed 9's lobe
# and keep smooth seed 1's 35 on its ala (2.4 mm off); 2 mm and more reach its blob; 1 mm is the middle.
ALA_LINK_REACH_EYES = 1.0 / 64.0
LOWER_NOSE_MAX_MOVE_EYES = 0.15  # a refined point further than this from the combined one keeps the latter
# ...measured for 31 / 32 / 34 / 35 also after the subnasale's own move (when 33 is refined): the detector misplaces the
# lower nose as a whole (relief seed 3 on the 0.7 mm mesh, nose19: 31-35 all 10-17 mm high, 33 refined 7.3 mm down),
# and 35, found right 9.3 mm from its detection against a bound of 9.0 mm, was refused (kept 12.35 mm off); judged
# against the detections moved by 33's move, 31-35 are 2.1-6.9 mm away. Where 33 alone was misdetected its move says
# nothing of the others' (mend19: default seed 1, 33 detected 7.3 mm high, the alae found 1.1 / 1.0 mm off were
# refused and kept 3.65 mm off): each may also lie within the bound of its own detection. At most twice the bound.
# Noise floors (grain ratios as for refine_features, a fixed 9-pixel box): 33's concavity, and the tip's convexity
# that seeds the alae 31 / 35 (32 / 34 follow them). At 0.3 mm of noise the tip reaches >= 22 on a 0.7 mm mesh and
# >= 23 on the default one (relief seeds 0-3: 23.1-34.9; refined, right); at 0.8 mm (0.7 mm mesh) <= 17 and 1 mm (default) <= 18, where it moved
# 31 / 35 up to 10-14 mm off.
SUBNASALE_MIN_SNR = 10.0
# 33 is searched above this fraction of the way from the upper lip (51) to the tip (30): the vermilion's own step is a
# crease too, at the lip's top, and on a fine mesh it can be the sharpest of the column (issue 19, mouth19: relief
# seed 1 on a 0.7 mm mesh put 33 at 0.07 of the way, 9 mm off, and seed 4 at 0.14 with a floor of 0.2). The heads'
# subnasale lies at 0.33-0.68 (seeds 0-5; seed 4 the lowest, 4.8 mm above 51): thin margins, 1.2 mm to seed 4's
# subnasale, 1.6 mm to its lip crease, against a detector's 1.5 mm.
SUBNASALE_MIN_FRACTION = 0.25
# 32 / 34: the crease traced from 33 must end within this of the chord 33 - 31 / 35 (the heads' designed points lie
# 0.011-0.013 eye distances below it, seeds 0-9); relief seed 1 on a 0.7 mm mesh traced 34 down the philtrum onto
# the lip, 0.076 below (5.7 mm off; 8.5 mm with 0.1 mm of noise). Beyond it the detection is kept.
LOWER_OUTLINE_TOL_EYES = 0.05
NOSE_TIP_MIN_SNR = 20.0


def refine_lower_nose(scan: Scan, points_m: np.ndarray) -> np.ndarray:
    """The lower nose 31–35 on the geometry (our frame, face toward +Z), from the frontmost surface's
    curvature (:func:`front_field`, a window around the nose):

    - 33 (subnasale): on the nose tip's column, between the tip (30) and the upper lip (51) but above
      ``SUBNASALE_MIN_FRACTION`` of the way from the lip (clear of the vermilion's step), the most concave point of
      the vertical profile (largest ∂²z/∂y²): where the columella meets the lip;
    - 31 / 35 (alar base): the nose's convex region (Laplacian below ``ALA_LEVEL`` of the tip's, the
      component holding the tip) reaches down and outward over the alae; its extreme toward
      ``ALA_ANGLE_DEG`` below the horizontal on each side is the lowest, outer point of the ala's outline;
    - 32 / 34: on the nose's lower outline, the crease traced from 33 outward (:func:`_trace_crease`), half
      way across to 31 / 35, if it ends within ``LOWER_OUTLINE_TOL_EYES`` of the chord 33 – 31 / 35.

    All of it in the face's frame (:func:`face_frame`: x along the eyes, so a head turned or tilted about the
    view axis in the scan's frame is seen square). Each point is put on the frontmost surface at its (x, y); a
    point with no evidence (no concave row, no convex region, no surface) or one that would move more than
    ``LOWER_NOSE_MAX_MOVE_EYES`` keeps its combined position; 31, 32, 34 and 35 may move that far from the combined
    position or from it moved by 33's move (the detector misplaces the lower nose as a whole, or 33 alone;
    :func:`_lower_nose`), and 32 / 34 are traced only toward an ala kept. The convex region holds to the tip
    through pixels below ``ALA_LINK_LEVEL`` of its value within ``ALA_LINK_REACH_EYES`` of the tip's component (a
    scan's grain cutting an ala's lobe off leaves it linked; grain beside the ala stays out). Needs 30, 33, 51 and
    the eyes (36–47) finite."""
    limits = np.full(68, LOWER_NOSE_MAX_MOVE_EYES)
    limits[[31, 32, 34, 35]] *= 2.0  # the bound after 33's move (_lower_nose) plus 33's own
    return _refine_in_face_frame(scan, points_m, [30, 33, 51, *range(36, 48)], _lower_nose, limits)


def face_frame(points_m: np.ndarray) -> np.ndarray | None:
    """Rotation (3, 3; rows x̂, ŷ, ẑ, apply as ``points @ R.T``) into the face's frame: x̂ from the right to the
    left eye centre (36–41 → 42–47), ŷ the scan's +Y made orthogonal to it, ẑ = x̂ × ŷ (toward the front).
    None when the eyes are not finite or lie along +Y."""
    p = np.asarray(points_m, np.float64)
    x = p[42:48].mean(0) - p[36:42].mean(0)
    if not np.all(np.isfinite(x)) or np.linalg.norm(x) <= 0:
        return None
    x = x / np.linalg.norm(x)
    y = np.array([0.0, 1.0, 0.0]) - x[1] * x
    if np.linalg.norm(y) < 0.5:
        return None
    y /= np.linalg.norm(y)
    return np.stack([x, y, np.cross(x, y)])


def _lower_nose(scan: Scan, p: np.ndarray, eyes: float) -> dict[int, np.ndarray]:
    """:func:`refine_lower_nose`'s search in the face's frame: {landmark: surface point} where evidence was found.
    31, 32, 34 and 35 are left out where they lie more than ``LOWER_NOSE_MAX_MOVE_EYES`` both from their points in
    ``p`` and from those moved as 33 moves (33 within that bound; :func:`_within_after_subnasale`)."""
    import cv2

    tip, lip = p[30], p[51]
    if lip[1] >= tip[1]:
        return {}
    field = front_field(
        scan,
        (tip[0] - 0.45 * eyes, tip[0] + 0.45 * eyes),
        (lip[1] - 0.05 * eyes, tip[1] + 0.15 * eyes),
        NOSE_FIELD_STEP_EYES * eyes,
        NOSE_FIELD_SIGMA_EYES * eyes,
    )
    new: dict[int, np.ndarray] = {}
    row_tip, col_tip = field.pixel(tip[0], tip[1])
    rows = np.flatnonzero((field.ys < tip[1]) & (field.ys > lip[1] + SUBNASALE_MIN_FRACTION * (tip[1] - lip[1])))
    column = field.hyy[rows, col_tip]
    # judged at the fixed 9-pixel box: this field's 1 mm smoothing already spans a coarse mesh's facets
    grain_hyy = grain_level(field.hyy)
    grain_lap = grain_level(field.laplacian)
    if (rows.size and np.any(np.isfinite(column)) and np.nanmax(column) > 0
            and _clear_of_grain("subnasale 33", float(np.nanmax(column)), grain_hyy, SUBNASALE_MIN_SNR)):
        new[33] = field.point(int(rows[int(np.nanargmax(column))]), col_tip)
    r = max(1, int(round(0.04 * eyes / (NOSE_FIELD_STEP_EYES * eyes))))
    patch = field.laplacian[max(row_tip - r, 0) : row_tip + r + 1, max(col_tip - r, 0) : col_tip + r + 1]
    if (np.any(np.isfinite(patch)) and np.nanmin(patch) < 0
            and _clear_of_grain("nose tip", -float(np.nanmin(patch)), grain_lap, NOSE_TIP_MIN_SNR)):
        dr, dc = np.unravel_index(int(np.nanargmin(patch)), patch.shape)
        seed_px = (max(row_tip - r, 0) + int(dr), max(col_tip - r, 0) + int(dc))
        lap = np.nan_to_num(field.laplacian, nan=0.0)
        region = lap < ALA_LEVEL * float(np.nanmin(patch))
        _, labels = cv2.connectedComponents(region.astype(np.uint8), connectivity=8)
        core = (labels == labels[seed_px]).astype(np.uint8)
        reach = max(1, int(round(ALA_LINK_REACH_EYES / NOSE_FIELD_STEP_EYES)))
        near = cv2.dilate(core, cv2.getStructuringElement(cv2.MORPH_ELLIPSE, (2 * reach + 1, 2 * reach + 1))) > 0
        link = region | (near & (lap < ALA_LINK_LEVEL * float(np.nanmin(patch))))
        _, labels = cv2.connectedComponents(link.astype(np.uint8), connectivity=8)
        rr, cc = np.nonzero((labels == labels[seed_px]) & region)
        a = math.radians(ALA_ANGLE_DEG)
        for i, side in ((31, -1.0), (35, 1.0)):
            out = side * (field.xs[cc] - tip[0])
            sel = (out > 0) & (field.ys[rr] < tip[1])
            if sel.any():
                k = int(np.argmax(np.where(sel, out * math.cos(a) - field.ys[rr] * math.sin(a), -np.inf)))
                new[i] = field.point(int(rr[k]), int(cc[k]))
    limit_m = LOWER_NOSE_MAX_MOVE_EYES * eyes
    new = _within_after_subnasale(new, p, limit_m)  # 32 / 34 are traced toward the alae kept, not those refused
    if 33 in new:
        r33, c33 = field.pixel(new[33][0], new[33][1])
        for i, j in ((32, 31), (34, 35)):
            if j in new:  # along the nose's lower outline (the crease traced from 33) half way to 31 / 35
                mid = 0.5 * (new[33] + new[j])
                row = _trace_crease(field.hyy, r33, c33, field.pixel(mid[0], mid[1])[1])
                if row is not None and abs(field.ys[row] - mid[1]) <= LOWER_OUTLINE_TOL_EYES * eyes:
                    new[i] = field.point(row, field.pixel(mid[0], mid[1])[1])
    return _within_after_subnasale(new, p, limit_m)


def _within_after_subnasale(new: dict[int, np.ndarray], p: np.ndarray, limit_m: float) -> dict[int, np.ndarray]:
    """``new`` less the points 31 / 32 / 34 / 35 further than ``limit_m`` (x, y) both from their points in ``p`` and
    from those points moved by 33's move (``new[33] - p[33]``, when 33 is in ``new`` within ``limit_m``; else by
    nothing): the detector misplaces the lower nose as a whole, or 33 alone (then its move says nothing of the
    others')."""
    shift = np.zeros(2)
    if 33 in new and float(np.linalg.norm(new[33][:2] - p[33, :2])) <= limit_m:
        shift = new[33][:2] - p[33, :2]

    def near(i: int, x: np.ndarray) -> bool:
        return min(float(np.linalg.norm(x[:2] - p[i, :2] - s)) for s in (shift, np.zeros(2))) <= limit_m

    return {i: x for i, x in new.items() if i not in (31, 32, 34, 35) or near(i, x)}


def _trace_crease(hyy: np.ndarray, row: int, col: int, to_col: int, reach_px: int = 2) -> int | None:
    """Follow a crease (the row of largest ``hyy``) from pixel (row, col) column by column to ``to_col``, moving
    at most ``reach_px`` rows per column; the row reached, or None where the crease fades (``hyy`` <= 0)."""
    step = 1 if to_col >= col else -1
    for c in range(col + step, to_col + step, step):
        lo = max(row - reach_px, 0)
        window = hyy[lo : row + reach_px + 1, c]
        if not np.any(np.isfinite(window)) or np.nanmax(window) <= 0:
            return None
        row = lo + int(np.nanargmax(window))
    return row


def snap_to_surface(scan: Scan, points_m: np.ndarray) -> SurfacePoints:
    """The mesh's closest point to each point (N, 3) as a triangle of ``scan.faces`` and barycentric weights
    (:func:`renderers.mesh.closest_surface_points`): a combined point (a mean of surface points from several
    views, a little off the surface) put back on it without the vertex spacing's loss."""
    fid, w, _ = closest_surface_points(scan.vertices_m, scan.faces, points_m)
    return SurfacePoints(fid, w)


def snap_to_vertices(scan: Scan, points_m: np.ndarray) -> np.ndarray:
    """Index into ``scan.vertices_m`` of the nearest vertex used by a face, for each point (N, 3)."""
    from scipy.spatial import cKDTree

    used = np.unique(np.asarray(scan.faces, np.int64))
    tree = cKDTree(np.asarray(scan.vertices_m, np.float64)[used])
    _, j = tree.query(np.asarray(points_m, np.float64))
    return used[np.asarray(j, np.int64)]


# --------------------------------------------------------------------------- topology presets


@dataclass(frozen=True)
class TopologyPreset:
    """68 iBUG landmark vertex ids of a known mesh topology (0-based OBJ ``v`` indices), and how to recognise it.

    A preset applies when the scan's layout is ``layout`` (None: any) and its OBJ has one of ``vertex_counts``
    vertices (None: any count above the largest id) and ``topology_check(faces_v, n_v)`` (the OBJ-level triangles,
    the ``v`` count) returns None (None: no check); :func:`preset_landmarks` then checks that the landmarks
    it gives form a plausible face in our frame before using them.
    """

    name: str
    citation: str
    landmarks68: tuple[int, ...]
    vertex_counts: tuple[int, ...] | None = None
    layout: str | None = None
    topology_check: Callable[[np.ndarray, int], str | None] | None = None

    def __post_init__(self) -> None:
        if len(self.landmarks68) != 68:
            raise ValueError(f"preset {self.name}: needs 68 landmark ids, got {len(self.landmarks68)}")


PRESETS: tuple[TopologyPreset, ...] = (
    TopologyPreset(  # ICT-FaceKit: full, face-area, narrow, parts appended; sources in datagen.landmark_presets_ict
        name="ict-facekit", citation=ICT_CITATION, landmarks68=ICT_LANDMARKS68,
        vertex_counts=None,  # recognised by the quads around its landmarks, not by 26719 / 9409 / 6706 vertices
        topology_check=ict_topology_problem,
    ),
    TopologyPreset(
        name="opendelight-release",
        # The paper's code, synthetic/align_render.py LDM_INDEX (yxuhan/OpenDelight): the vertices of
        # final_hack_aligned.obj (as trimesh loads it with process=False) that it projects to align its renders.
        citation="https://github.com/yxuhan/OpenDelight synthetic/align_render.py LDM_INDEX",
        landmarks68=(
            2053, 1593, 1727, 729, 940, 839, 1421, 824, 1492, 3068, 2926, 3085, 3186, 2970, 3967, 3822, 4277,
            460, 835, 534, 2170, 2146, 4365, 4384, 2768, 2754, 2697,
            1553, 4537, 4798, 4782, 97, 2217, 1673, 4424, 2347,
            1573, 1288, 1201, 1141, 1068, 1469,
            4163, 3376, 3541, 3802, 3306, 3322,
            5182, 5229, 2222, 5399, 4429, 5758, 5743, 5887, 5964, 5481, 5448, 5365,
            5179, 5250, 5325, 5778, 5732, 5943, 5480, 5426,
        ),  # fmt: skip
        layout="paper",
    ),
    TopologyPreset(  # FLAME and variants that keep its vertex ids: sources in datagen.landmark_presets_flame
        name="flame", citation=FLAME_CITATION, landmarks68=FLAME_LANDMARKS68,
        vertex_counts=None,  # any count above the largest id: cut-down (no eyeballs) or extended (teeth) meshes
        topology_check=flame_topology_problem,
    ),
)


def plausible_face(points_m: np.ndarray) -> str | None:
    """None when 68 landmark positions (our frame) look like an upright face toward +Z, else the reason."""
    p = np.asarray(points_m, np.float64)
    right_eye, left_eye = p[36:42].mean(0), p[42:48].mean(0)
    eye_mm = float(np.linalg.norm(left_eye - right_eye)) * 1000.0
    if not EYE_DISTANCE_MM[0] <= eye_mm <= EYE_DISTANCE_MM[1]:
        return f"the eyes are {eye_mm:.1f} mm apart (a head: {EYE_DISTANCE_MM[0]:g}-{EYE_DISTANCE_MM[1]:g} mm)"
    if left_eye[0] <= right_eye[0]:
        return "the subject's right eye (36-41) is not on -x"
    mouth = 0.5 * (p[48] + p[54])
    if mouth[1] >= min(right_eye[1], left_eye[1]):
        return "the mouth is not below the eyes (+Y up)"
    if p[30, 2] <= 0.5 * (right_eye[2] + left_eye[2]):
        return "the nose tip is not in front of the eyes (face toward +Z)"
    return None


NOSE_RADIUS_EYES = 1.2  # nose_is_foremost: search radius around the eyes' midpoint, in eye distances
NOSE_GAP_EYES = 0.35  # nose_is_foremost: largest distance of iBUG 30 from the foremost vertex, in eye distances


def nose_is_foremost(points_m: np.ndarray, vertices_m: np.ndarray) -> bool:
    """Whether iBUG 30 (the nose tip) lies at the most forward (+Z) vertex of the mesh near the eyes (within
    ``NOSE_GAP_EYES`` eye distances of it; vertices within ``NOSE_RADIUS_EYES`` eye distances of the eyes'
    midpoint). An upright face hallucinated on an upside-down one (its brows read as a mouth) fails: the
    real nose tip is then above the detected eyes, far from the detected one."""
    p = np.asarray(points_m, np.float64)
    eyes = np.stack([p[36:42].mean(0), p[42:48].mean(0)])
    d = float(np.linalg.norm(eyes[1] - eyes[0]))
    v = np.asarray(vertices_m, np.float64)
    near = v[np.linalg.norm(v - eyes.mean(0), axis=1) <= NOSE_RADIUS_EYES * d]
    if not np.all(np.isfinite(p[30])) or near.size == 0 or d <= 0:
        return False
    tip = near[np.argmax(near[:, 2])]
    return float(np.linalg.norm(tip - p[30])) <= NOSE_GAP_EYES * d


def obj_vertex_count(scan: Scan) -> int:
    """The length of the scan's OBJ ``v`` list as far as its faces use it: the largest ``source_vertex_ids`` + 1
    (``split_seams`` drops vertices no face uses, so unused ones at the end of the list are not counted); the
    number of vertices when there are no source ids (an in-memory scan)."""
    if scan.source_vertex_ids is None:
        return int(np.asarray(scan.vertices_m).shape[0])
    return int(np.asarray(scan.source_vertex_ids).max()) + 1


def preset_landmarks(scan: Scan, layout: str | None = None) -> tuple[TopologyPreset, np.ndarray] | None:
    """The first preset whose topology matches ``scan`` and whose landmarks form a plausible face:
    (preset, OBJ ``v`` ids (68,)); None when none does (then detect). ``layout`` is the scan folder's
    (``renderers.scan.detect_layout``), needed for layout-bound presets."""
    n = obj_vertex_count(scan)
    src = None if scan.source_vertex_ids is None else np.asarray(scan.source_vertex_ids, np.int64)
    faces_v = None  # the OBJ-level triangles, made once and only for a preset with a topology check
    for preset in PRESETS:
        ids = np.asarray(preset.landmarks68, np.int64)
        if preset.layout is not None and preset.layout != layout:
            continue
        if (preset.vertex_counts is not None and n not in preset.vertex_counts) or int(ids.max()) >= n:
            continue
        if preset.topology_check is not None:
            if faces_v is None:
                faces_v = np.asarray(scan.faces, np.int64) if src is None else src[np.asarray(scan.faces, np.int64)]
            if (why := preset.topology_check(faces_v, n)) is not None:
                log.debug("preset %s: not this topology (%s)", preset.name, why)  # every non-FLAME scan: no news
                continue
        if src is None:
            split = ids
        else:
            first = np.full(n, -1, np.int64)
            first[src[::-1]] = np.arange(src.size)[::-1]
            split = first[ids]
            if np.any(split < 0):
                log.info("preset %s: a landmark vertex is unused by the faces; not this topology", preset.name)
                continue
        reason = plausible_face(np.asarray(scan.vertices_m, np.float64)[split])
        if reason is not None:
            log.info("preset %s: its landmarks are not a plausible face (%s); detecting instead", preset.name, reason)
            continue
        return preset, ids
    return None


# --------------------------------------------------------------------------- public API


def _framing_points(scan: Scan) -> np.ndarray:
    v = np.asarray(scan.vertices_m, np.float64)
    used = np.unique(np.asarray(scan.faces, np.int64))
    return v[used]


def _where(scan: Scan, where: str | None) -> str:
    return where or str(scan.root)


def fine_views(scan: Scan, face_points_m: np.ndarray, options: LandmarkOptions | None = None,
               proxy: Scan | None = None) -> list[ViewRender]:
    """The renders of ``options.fine_views``, framed on ``face_points_m`` (e.g. coarse or preset landmarks)."""
    opt = options or LandmarkOptions()
    proxy = render_proxy(scan) if proxy is None else proxy
    pts = np.asarray(face_points_m, np.float64)
    centre = (pts.min(axis=0) + pts.max(axis=0)) / 2.0
    size = int(opt.size_px)
    out = []
    for pitch, yaw in opt.fine_views:
        cam = framed_camera(pts, size, size, pitch, yaw, fill=opt.fill, center_m=centre)
        out.append(render_view(proxy, cam, pitch, yaw, opt))
    return out


def from_preset(scan: Scan, source_ids: np.ndarray, options: LandmarkOptions | None = None,
                with_views: bool = False) -> FoundLandmarks:
    """A :class:`FoundLandmarks` for landmarks given by a topology preset (confidence 1, spread 0); with
    ``with_views`` the fine views are rendered too (for :func:`uv_masks`)."""
    src = np.asarray(source_ids, np.int64)
    sv = None if scan.source_vertex_ids is None else np.asarray(scan.source_vertex_ids, np.int64)
    if sv is None:
        vid = src
    else:
        first = np.full(int(max(sv.max(), src.max())) + 1, -1, np.int64)
        first[sv[::-1]] = np.arange(sv.size)[::-1]
        vid = first[src]
    pos = np.asarray(scan.vertices_m, np.float64)[vid].copy()
    views = tuple(fine_views(scan, pos, options)) if with_views else ()
    return FoundLandmarks(source_vertex_ids=src, vertex_ids=vid, positions_m=pos, combined_m=pos.copy(),
                          confidence=np.ones(68), spread_mm=np.zeros(68), views_used=np.zeros(68, np.int64),
                          views_with_face=0, views=views, detections=(None,) * len(views))


def find_landmarks(scan: Scan, options: LandmarkOptions | None = None, detector: LandmarkDetector | None = None,
                   where: str | None = None) -> FoundLandmarks:
    """The 68 iBUG landmarks of ``scan`` (our frame: +Y up, face toward +Z) found on its renders.

    A first pass sets the fine views up in the scan's frame; when the head pose estimated from its landmarks
    (:func:`datagen.head_pose.head_pose`) is more than ``options.repose_deg`` off, a second pass renders,
    detects, combines and refines in the face's frame (the scan turned upright by the pose, the result turned
    back) and its landmarks are returned. Raises :class:`NoFaceError` (``where`` names the scan, default its
    folder) when no view shows a face, when fewer than ``options.min_views`` fine views do, or when the face
    found is implausible for a head.
    """
    opt = options or LandmarkOptions()
    det = detector if detector is not None else get_detector(opt.detector)
    proxy = render_proxy(scan)
    size = int(opt.size_px)
    pts = _framing_points(scan)
    coarse = None
    tried = 0
    for pitch, yaw in opt.coarse_views:
        cam = framed_camera(pts, size, size, pitch, yaw, fill=0.9)
        view = render_view(proxy, cam, pitch, yaw, opt)
        tried += 1
        found = _detect(det, view)
        if found is None:
            continue
        hits, _, _ = lift_points(cam, found, scan)
        if np.sum(np.all(np.isfinite(hits), axis=1)) >= 34:
            coarse = hits[np.all(np.isfinite(hits), axis=1)]
            break
    if coarse is None:
        raise NoFaceError(_where(scan, where), f"no face found in {tried} views of the scan",
                          "landmarks need a human face toward +Z, +Y up; check the orientation or give landmarks68")
    first = _fine_pass(scan, proxy, coarse, opt, det, where)
    pose = head_pose(first.combined_m)
    if pose is not None and pose.angle_deg > float(opt.repose_deg):
        r = pose.rotation.T  # scan frame -> face frame (points @ r.T)
        log.info("%s: head pose %s (%.1f deg off); second pass in the face's frame", _where(scan, where),
                 pose.describe(), pose.angle_deg)
        frame_pts = first.combined_m[np.all(np.isfinite(first.combined_m), axis=1)] @ r.T
        try:
            second = _fine_pass(rotate_scan(scan, r), rotate_scan(proxy, r), frame_pts, opt, det, where)
        except NoFaceError as exc:  # the first pass found a face: keep it rather than refuse
            log.warning("%s: second pass in the face's frame failed (%s); first pass kept", _where(scan, where), exc)
        else:
            if np.all(np.isfinite(second.combined_m)) or not np.all(np.isfinite(first.combined_m)):
                _require_all(second.combined_m, scan, where)
                return _reliable(dataclasses.replace(_turned_back(second, scan, r), head_pose=pose, passes=2),
                                 opt, scan, where)
            log.warning("%s: second pass in the face's frame misses landmarks; first pass kept", _where(scan, where))
    _require_all(first.combined_m, scan, where)
    return _reliable(dataclasses.replace(first, head_pose=pose), opt, scan, where)


def reliability_problem(found: FoundLandmarks, max_spread_mm: float = RELIABLE_INNER_SPREAD_MM,
                        geometry_only_scan: bool = False) -> str | None:
    """Why ``found`` is not reliable enough to align images with, or None: the median cross-view spread of the
    inner landmarks (17-67) above ``max_spread_mm`` (default ``RELIABLE_INNER_SPREAD_MM``; the views disagree: the
    face is mis-read, as on the shaded renders of a geometry-only scan), over the landmarks with 2 or more views
    used (``combine_views`` gives a landmark only one view hits spread 0), too few of them failing as well
    (``renderers.scan.inner_spread_problem``, which `scan check` applies to a stored spread). On a
    ``geometry_only_scan`` the outer lip's (48-59) median spread must also stay within
    ``renderers.scan.LIP_RELIABLE_SPREAD_MM`` (scaled by ``max_spread_mm / RELIABLE_INNER_SPREAD_MM``): a mouth
    the views disagree on is mis-read even where the rest of the face is not. A preset (no views used, spread 0)
    always passes."""
    used = np.asarray(found.views_used)
    if not used.any():  # given by a topology preset, not found
        return None
    return inner_spread_problem(found.spread_mm, max_spread_mm, counted=used >= 2,
                                geometry_only_scan=geometry_only_scan)


def _reliable(found: FoundLandmarks, opt: LandmarkOptions, scan: Scan, where: str | None) -> FoundLandmarks:
    """``found``, or :class:`UnreliableLandmarksError` when ``opt.reliable_only`` and it fails the rule."""
    reason = reliability_problem(found, opt.max_inner_spread_mm, geometry_only(scan)) if opt.reliable_only else None
    if reason is not None:
        raise UnreliableLandmarksError(_where(scan, where), reason, unreliable_fix(geometry_only(scan)), found)
    return found


def _require_all(combined_m: np.ndarray, scan: Scan, where: str | None, ids: np.ndarray | None = None) -> None:
    """Refuse the scan when a landmark of ``ids`` (default all 68) hit the mesh in no view."""
    ids = np.arange(len(combined_m)) if ids is None else np.asarray(ids)
    missing = ids[~np.all(np.isfinite(np.asarray(combined_m)[ids]), axis=1)]
    if missing.size:
        raise NoFaceError(_where(scan, where), f"landmarks {missing.tolist()[:8]} hit the mesh in no view",
                          "the face is not a closed surface there; give landmarks68")


def _fine_pass(scan: Scan, proxy: Scan, face_points_m: np.ndarray, opt: LandmarkOptions, det: LandmarkDetector,
               where: str | None) -> FoundLandmarks:
    """Fine views framed on ``face_points_m``, detected, refined, combined, checked and snapped, in the scan's
    frame. The inner landmarks must all hit the mesh; a jaw contour point that hits it in no view (none where
    it lies on its own side of the face's mid-plane and faces the camera) is NaN in ``combined_m`` (its
    ``vertex_ids`` entry -1): :func:`find_landmarks` refuses it unless a second pass finds it."""
    views = fine_views(scan, face_points_m, opt, proxy)
    detections = [_detect(det, view) for view in views]
    if opt.refine and not geometry_only(proxy):  # colour regions need a texture
        detections = refine_views(views, detections)
    elif opt.refine:  # geometry only: the mouth and brows on their relief, each view on its own
        detections = refine_views_on_geometry(scan, views, detections)
    n_face = sum(d is not None for d in detections)
    if n_face < opt.min_views:
        raise NoFaceError(_where(scan, where), f"no face found in {len(views) - n_face} of {len(views)} close views "
                          f"(need {opt.min_views})", "check the scan's orientation or give landmarks68")
    combined, spread, used = combine_views(scan, views, detections)
    _require_all(combined, scan, where, INNER)
    reason = plausible_face(combined)
    if reason is None:
        combined = refine_geometry(scan, combined, features=opt.refine and geometry_only(proxy))
    if reason is not None:
        raise NoFaceError(_where(scan, where), f"no face found: {reason}", "the scan must be in metres, +Y up, "
                          "face toward +Z; check the units and orientation or give landmarks68")
    # a pass that misses a jaw point is never returned (find_landmarks refuses it unless a second pass finds the
    # point): only its combined points are used, so it gets no surface points, vertex ids (-1) or positions (NaN)
    surface = snap_to_surface(scan, combined) if np.all(np.isfinite(combined)) else None
    if surface is not None:
        vid = nearest_corners(scan.vertices_m, scan.faces, surface)
        positions = surface.interpolate(scan.vertices_m, scan.faces)
        src = vid if scan.source_vertex_ids is None else np.asarray(scan.source_vertex_ids, np.int64)[vid]
    else:
        vid = src = np.full(68, -1, np.int64)
        positions = np.full((68, 3), np.nan)
    conf = (used / float(len(views))) * np.exp(-((np.nan_to_num(spread, nan=np.inf) / SPREAD_SCALE_MM) ** 2))
    return FoundLandmarks(
        source_vertex_ids=np.asarray(src, np.int64),
        vertex_ids=vid,
        positions_m=positions,
        combined_m=combined,
        confidence=np.clip(conf, 0.0, 1.0),
        spread_mm=spread,
        views_used=used,
        views_with_face=int(n_face),
        views=tuple(views),
        detections=tuple(detections),
        surface=surface,
    )


def _turned_back(found: FoundLandmarks, scan: Scan, rotation: np.ndarray) -> FoundLandmarks:
    """``found`` of ``scan`` turned by ``rotation`` (points @ rotation.T) expressed in ``scan``'s own frame:
    positions turned back, the views' cameras and normals too (a camera of the turned scene sees the unturned
    scene through world_to_camera @ [rotation 0; 0 1]); vertex ids, images and detections are unchanged."""
    r = np.asarray(rotation, np.float64)
    turn = np.eye(4)
    turn[:3, :3] = r
    views = tuple(
        dataclasses.replace(v, camera=dataclasses.replace(v.camera, world_to_camera=v.camera.world_to_camera_array @ turn),
                            normal=np.asarray(v.normal) @ r)
        for v in found.views
    )
    if found.surface is not None:  # barycentric: the same triangles and weights in either frame
        pos = found.surface.interpolate(scan.vertices_m, scan.faces)
    else:  # vertex ids only (a FoundLandmarks built by hand)
        pos = np.where(found.vertex_ids[:, None] >= 0, np.asarray(scan.vertices_m, np.float64)[found.vertex_ids], np.nan)
    return dataclasses.replace(found, positions_m=pos, combined_m=found.combined_m @ r, views=views)


def rotate_scan(scan: Scan, rotation: np.ndarray) -> Scan:
    """``scan`` with its vertices, normals and landmark positions rotated by ``rotation`` (3x3) about the origin
    (surface landmarks, barycentric, need no change)."""
    r = np.asarray(rotation, np.float64)
    lm = None if scan.landmarks68_m is None else np.asarray(scan.landmarks68_m) @ r.T
    return dataclasses.replace(scan, vertices_m=np.asarray(scan.vertices_m) @ r.T,
                               vertex_normals=np.asarray(scan.vertex_normals) @ r.T, landmarks68_m=lm)


def upright_frontal_score(landmarks_px: np.ndarray) -> float | None:
    """How upright and frontal a detected face is in its image, in (0, 1]; None when it is neither.

    Upright: the mouth-to-eyes direction within ``UPRIGHT_MAX_DEG`` of image-up; frontal: the nose tip
    (iBUG 30) within ``FRONTAL_MAX`` eye distances of the eyes' midpoint across the face, and the image-left
    eye on the image left (a face seen from behind through the mesh would be mirrored).
    """
    lm = np.asarray(landmarks_px, np.float64)
    le, re = lm[36:42].mean(0), lm[42:48].mean(0)
    mouth = 0.5 * (lm[48] + lm[54])
    up = 0.5 * (le + re) - mouth
    eye = re - le
    d = float(np.linalg.norm(eye))
    if d < 1e-6 or np.linalg.norm(up) < 1e-6:
        return None
    roll = math.degrees(math.atan2(up[0], -up[1]))
    if abs(roll) > UPRIGHT_MAX_DEG or eye[0] <= 0:
        return None
    across = abs(float((lm[30] - 0.5 * (le + re)) @ (eye / d))) / d
    if across > FRONTAL_MAX:
        return None
    return float(math.cos(math.radians(roll)) * (1.0 - across))


def find_orientation(scan: Scan, options: LandmarkOptions | None = None, detector: LandmarkDetector | None = None,
                     where: str | None = None, size_px: int = 224) -> np.ndarray:
    """The rotation (3x3, proper, axis-aligned) that turns ``scan`` into our frame (+Y up, face toward +Z).

    Tries the 24 axis-aligned rotations (identity first): each rotated mesh is rendered from the frontal
    camera (on +Z, +Y up) and scored by :func:`upright_frontal_score`; a candidate counts only when its
    detected landmarks, lifted onto the mesh, form a plausible face (:func:`plausible_face`) whose nose tip
    is the foremost point (:func:`nose_is_foremost`). The best-scoring rotation wins (a score of ``ORIENTATION_ACCEPT``
    stops the search early). Apply it as ``vertices @ R.T`` (:func:`rotate_scan`).
    Raises :class:`NoFaceError` when no candidate shows an upright, frontal face.
    """
    opt = options or LandmarkOptions()
    det = detector if detector is not None else get_detector(opt.detector)
    base = render_proxy(scan)
    best, best_score = None, -1.0
    tried = 0
    for r in axis_rotations():
        cand = rotate_scan(base, r)
        cam = framed_camera(_framing_points(cand), size_px, size_px, 0.0, 0.0, fill=0.9)
        tried += 1
        found = _detect(det, render_view(cand, cam, 0.0, 0.0, opt))
        score = None if found is None else upright_frontal_score(found)
        if score is not None:  # the face must hold in 3D too: plausible, its nose tip the foremost point
            pts, _, _ = lift_points(cam, found, cand)
            inner = pts[INNER]
            if not np.all(np.isfinite(inner)) or plausible_face(pts) is not None or not nose_is_foremost(pts, cand.vertices_m):
                score = None
        log.debug("orientation candidate %s: score %s", r.tolist(), score)
        if score is not None and score > best_score:
            best, best_score = r, score
            if score >= ORIENTATION_ACCEPT:
                break
    if best is None:
        raise NoFaceError(_where(scan, where), f"no face found in {tried} views of the scan (24 axis-aligned "
                          "orientations)", "give the up axis and facing by hand (--up/--front)")
    return best.copy()


# --------------------------------------------------------------------------- UV masks


MaskFunction = Callable[[np.ndarray, tuple[int, int]], np.ndarray]


@dataclass(frozen=True)
class TexelSurface:
    """Surface point of each texel of an N×N UV map: ``valid`` (N, N) bool, ``points_m``, ``normals`` (N, N, 3)."""

    valid: np.ndarray
    points_m: np.ndarray
    normals: np.ndarray


def texel_surface(scan: Scan, size_px: int) -> TexelSurface:
    """Rasterise the UV layout (docs/scan_format.md: texel row = (1 − v)·N) into per-texel 3D points and normals."""
    uv = np.asarray(scan.uvs, np.float64)
    f = np.asarray(scan.faces, np.int64)
    n = int(size_px)
    tri = np.stack([uv[f][..., 0] * n, (1.0 - uv[f][..., 1]) * n], axis=-1)
    fid, bary, _ = rasterize(tri, n, n)
    valid = fid >= 0
    fi = np.maximum(fid, 0)
    v = np.asarray(scan.vertices_m, np.float64)
    pts = np.einsum("hwk,hwkc->hwc", bary, v[f[fi]])
    nrm = np.einsum("hwk,hwkc->hwc", bary, np.asarray(scan.vertex_normals, np.float64)[f[fi]])
    nrm /= np.maximum(np.linalg.norm(nrm, axis=-1, keepdims=True), 1e-12)
    return TexelSurface(valid, np.where(valid[..., None], pts, 0.0), np.where(valid[..., None], nrm, 0.0))


def view_depth(scan: Scan, camera: CameraSpec) -> np.ndarray:
    """(H, W) camera depth (m) of the first surface at each pixel centre, inf where none (z-buffer)."""
    xy, z = project_points(camera.K_array, camera.world_to_camera_array, scan.vertices_m)
    f = np.asarray(scan.faces, np.int64)
    _, _, depth = rasterize(xy[f], int(camera.height), int(camera.width), tri_depth=z[f])
    return depth


def backproject(surface: TexelSurface, scan: Scan, cameras: Sequence[CameraSpec],
                image_masks: Sequence[Sequence[np.ndarray]], depth_tol_m: float = 0.002,
                min_cos: float = 0.15) -> tuple[list[np.ndarray], np.ndarray]:
    """Image masks → UV: for each set of masks (one (H, W) per camera), the texels' cosine-weighted mean over
    the views where the texel is visible (its depth within ``depth_tol_m`` of the view's z-buffer at its
    pixel, facing the camera with cos > ``min_cos``). Returns (one (N, N) float32 map per set, weight sum)."""
    pts = surface.points_m[surface.valid]
    nrm = surface.normals[surface.valid]
    n_sets = len(image_masks)
    acc = [np.zeros(len(pts)) for _ in range(n_sets)]
    wsum = np.zeros(len(pts))
    for ci, cam in enumerate(cameras):
        depth = view_depth(scan, cam)
        xy, z = project_points(cam.K_array, cam.world_to_camera_array, pts)
        h, w = depth.shape
        ix = np.floor(xy[:, 0]).astype(np.int64)
        iy = np.floor(xy[:, 1]).astype(np.int64)
        inside = (ix >= 0) & (ix < w) & (iy >= 0) & (iy < h) & (z > 0)
        ixc, iyc = np.clip(ix, 0, w - 1), np.clip(iy, 0, h - 1)
        # the nearest surface among the pixel and its 4-neighbours (lenient at silhouettes and edges)
        near = depth[iyc, ixc]
        for dx, dy in ((1, 0), (-1, 0), (0, 1), (0, -1)):
            near = np.minimum(near, np.where(np.isfinite(depth[np.clip(iyc + dy, 0, h - 1), np.clip(ixc + dx, 0, w - 1)]),
                                             depth[np.clip(iyc + dy, 0, h - 1), np.clip(ixc + dx, 0, w - 1)], near))
        to_cam = cam.position_m - pts
        cos = np.einsum("nk,nk->n", nrm, to_cam) / np.maximum(np.linalg.norm(to_cam, axis=1), 1e-12)
        vis = inside & (z <= near + depth_tol_m) & (cos > min_cos)
        wt = np.where(vis, cos, 0.0)
        wsum += wt
        for si in range(n_sets):
            m = np.asarray(image_masks[si][ci], np.float64)
            acc[si] += wt * m[iyc, ixc]
    out = []
    for si in range(n_sets):
        full = np.zeros(surface.valid.shape, np.float32)
        full[surface.valid] = np.where(wsum > 0, acc[si] / np.maximum(wsum, 1e-12), 0.0)
        out.append(full)
    weights = np.zeros(surface.valid.shape, np.float32)
    weights[surface.valid] = wsum
    return out, weights


def uv_masks(scan: Scan, found: FoundLandmarks, size_px: int | None = None,
             face_mask_fn: MaskFunction = face_region_mask) -> tuple[np.ndarray, np.ndarray]:
    """(skin mask, face mask), (N, N) float32 in [0, 1] in UV space, back-projected from the fine views.

    In each view the image masks are computed from the combined 3D landmarks projected into it (consistent
    across views): the skin mask by ``datagen.face_masks.skin_mask`` (our convention), the face mask by
    ``face_mask_fn(landmarks_px, (H, W))`` (default ``face_region_mask``; the paper-convention function plugs
    in here), both intersected with the view's coverage. ``size_px`` defaults to the diffuse map's size,
    clipped to [256, 1024].
    """
    n = int(size_px) if size_px is not None else int(np.clip(scan.diffuse_albedo.shape[0], 256, 1024))
    surface = texel_surface(scan, n)
    cams, skins, faces = [], [], []
    for view in found.views:
        cam = view.camera
        lm2d, _ = project_points(cam.K_array, cam.world_to_camera_array, found.combined_m)
        shape = (int(cam.height), int(cam.width))
        cover = np.asarray(view.alpha, np.float32)
        cams.append(cam)
        skins.append(skin_mask(lm2d, shape, matte=cover))
        faces.append(np.minimum(np.asarray(face_mask_fn(lm2d, shape), np.float32), cover))
    (skin_uv, face_uv), _ = backproject(surface, scan, cams, [skins, faces])
    return np.clip(skin_uv, 0.0, 1.0), np.clip(face_uv, 0.0, 1.0)

