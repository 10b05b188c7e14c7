"""Procedural synthetic head scans: the toolkit's own embedded scans for demos and tests.

A head is one parametric surface ``P(s, t)`` (s ∈ [−1, 1] around the head, s = 0 facing +Z, the seam at the
back; t ∈ [0, 1] from the crown to below the chin): a deformed ellipsoid (wider cranium, tapered jaw) plus
forward displacements on the front for the nose, brow ridge, eye sockets with eyeballs, cheekbones, lips and
chin. The same function is evaluated at mesh vertices and at every texel centre, so textures, the skin mask
and the 68 landmarks all refer to the same designed anatomy. UVs are ``(u, v) = ((s + 1)/2, 1 − t)`` (the face
in the middle of the texture; OBJ convention, v = 0 at the bottom row).

Everything is deterministic from the seed (``SeedSequence([seed, SALT])``). Units: metres, +Y up, face +Z.
"""

from __future__ import annotations

import logging
import math
from dataclasses import dataclass
from pathlib import Path

import numpy as np
from scipy.ndimage import gaussian_filter

from renderers.mesh import seam_continuous_normals, split_seams
from renderers.scan import MaterialParams, Scan, SurfacePoints, landmark_positions, nearest_corners, write_scan

log = logging.getLogger(__name__)

SALT = 0x5C4A  # separates this generator's random stream from other users of the same seed
LONGITUDE_WARP = 1.2  # > 0 concentrates vertices and texels on the face (s ≈ 0)
LATITUDE_WARP = 0.45  # in [0, 1): concentrates rows around the equator (eyes to mouth)
DEFAULT_RESOLUTION = 96  # rows of the latitude grid; columns = 1.5 × rows (≈ 27k triangles)
RELIEFS = ("smooth", "features")  # face_relief's variants: soft bumps only / the painted features in the geometry
FEATURE_RESOLUTION = 144  # rows for relief "features": ~1.4 mm rows on the face (≈ 62k triangles)
LICENCE = "CC0-1.0"


@dataclass(frozen=True)
class HeadParams:
    """Shape and appearance parameters of one synthetic head (metres, linear RGB)."""

    half_width_m: float
    half_height_top_m: float
    half_height_bottom_m: float
    depth_front_m: float
    depth_back_m: float
    jaw_taper: float
    eye_x_m: float
    eye_y_m: float
    eye_half_width_m: float
    eye_half_height_m: float
    brow_y_m: float
    brow_height_m: float
    nose_top_y_m: float
    nose_tip_y_m: float
    nose_protrusion_m: float
    nose_half_width_m: float
    mouth_y_m: float
    mouth_half_width_m: float
    lip_height_m: float
    chin_y_m: float
    chin_forward_m: float
    skin_rgb: tuple[float, float, float]
    lip_rgb: tuple[float, float, float]
    brow_rgb: tuple[float, float, float]
    iris_rgb: tuple[float, float, float]
    redness: float


SKIN_TONES_LINEAR = np.array(  # light → dark, linear Rec.709 diffuse albedo
    [[0.50, 0.33, 0.26], [0.40, 0.25, 0.18], [0.28, 0.16, 0.10], [0.15, 0.08, 0.05], [0.08, 0.045, 0.03]]
)
IRIS_COLOURS = np.array([[0.09, 0.045, 0.02], [0.05, 0.03, 0.015], [0.07, 0.11, 0.16], [0.08, 0.10, 0.05]])


def head_params(seed: int) -> HeadParams:
    """Draw the head's parameters from ``SeedSequence([seed, SALT])``."""
    rng = np.random.default_rng(np.random.SeedSequence([int(seed), SALT]))

    def u(lo: float, hi: float) -> float:
        return float(rng.uniform(lo, hi))

    tone = u(0.0, 1.0) * (len(SKIN_TONES_LINEAR) - 1)
    k = min(int(tone), len(SKIN_TONES_LINEAR) - 2)
    f = tone - k
    skin = np.exp((1 - f) * np.log(SKIN_TONES_LINEAR[k]) + f * np.log(SKIN_TONES_LINEAR[k + 1]))
    skin = skin * np.array([1.0, u(0.95, 1.05), u(0.92, 1.08)])
    lip = skin * np.array([1.05, 0.62, 0.68]) * u(0.8, 0.95)
    brow = np.array([0.030, 0.020, 0.014]) * u(0.5, 1.6)
    iris = IRIS_COLOURS[int(rng.integers(len(IRIS_COLOURS)))] * u(0.8, 1.2)
    nose = u(0.85, 1.2)
    eye_scale = u(0.93, 1.07)
    return HeadParams(
        half_width_m=0.078 * u(0.95, 1.05),
        half_height_top_m=0.118 * u(0.96, 1.04),
        half_height_bottom_m=0.118 * u(0.96, 1.04),
        depth_front_m=0.098 * u(0.96, 1.04),
        depth_back_m=0.106 * u(0.95, 1.05),
        jaw_taper=u(0.12, 0.24),
        eye_x_m=0.032 * eye_scale,
        eye_y_m=0.008 * u(0.8, 1.2),
        eye_half_width_m=0.0125 * u(0.92, 1.08),
        eye_half_height_m=0.0052 * u(0.85, 1.15),
        brow_y_m=0.027 * u(0.92, 1.08),
        brow_height_m=0.006 * u(0.6, 1.4),
        nose_top_y_m=0.006,
        nose_tip_y_m=-0.032 * nose,
        nose_protrusion_m=0.026 * u(0.8, 1.2),
        nose_half_width_m=0.0165 * u(0.85, 1.2),
        mouth_y_m=-0.066 * u(0.95, 1.05),
        mouth_half_width_m=0.024 * u(0.9, 1.1),
        lip_height_m=0.0105 * u(0.8, 1.25),
        chin_y_m=-0.103 * u(0.97, 1.03),
        chin_forward_m=0.010 * u(0.7, 1.3),
        skin_rgb=tuple(float(x) for x in skin),
        lip_rgb=tuple(float(x) for x in lip),
        brow_rgb=tuple(float(x) for x in brow),
        iris_rgb=tuple(float(x) for x in iris),
        redness=u(0.0, 1.0),
    )


# --------------------------------------------------------------------------- geometry (pure)


def _smoothstep(x: np.ndarray) -> np.ndarray:
    x = np.clip(x, 0.0, 1.0)
    return x * x * (3.0 - 2.0 * x)


def _gauss(x: np.ndarray, y: np.ndarray, cx: float, cy: float, sx: float, sy: float) -> np.ndarray:
    return np.exp(-0.5 * (((x - cx) / sx) ** 2 + ((y - cy) / sy) ** 2))


def param_angles(s: np.ndarray, t: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(s, t) → (longitude φ, polar angle θ) with the face-concentrating warps; φ = 0 faces +Z."""
    k = LONGITUDE_WARP
    phi = math.pi * (s + k * s**3) / (1.0 + k)
    theta = math.pi * (t + LATITUDE_WARP * np.sin(2.0 * math.pi * t) / (2.0 * math.pi))
    return phi, theta


def base_surface(s: np.ndarray, t: np.ndarray, p: HeadParams) -> tuple[np.ndarray, np.ndarray]:
    """Ellipsoidal head before facial features: returns (points (..., 3), frontness weight (...))."""
    phi, theta = param_angles(s, t)
    dx, dy, dz = np.sin(theta) * np.sin(phi), np.cos(theta), np.sin(theta) * np.cos(phi)
    a_y = np.where(dy > 0, p.half_height_top_m, p.half_height_bottom_m)
    y = a_y * dy
    jaw = 1.0 - p.jaw_taper * _smoothstep((-y - 0.01) / 0.10)
    x = p.half_width_m * dx * jaw
    a_z = p.depth_back_m + (p.depth_front_m - p.depth_back_m) * _smoothstep((dz + 0.3) / 0.6)
    z = a_z * dz * (1.0 - 0.25 * p.jaw_taper * _smoothstep((-y - 0.03) / 0.08) * (dz < 0))
    front = _smoothstep((dz - 0.15) / 0.5)
    return np.stack([x, y, z], axis=-1), front


def face_relief(x: np.ndarray, y: np.ndarray, p: HeadParams, relief: str = "smooth") -> np.ndarray:
    """Forward (+Z) displacement in metres of the facial features at frontal position (x, y): soft bumps for the
    nose, brow ridge, eye sockets, lips and chin; ``relief="features"`` adds :func:`feature_relief` (the painted
    features' edges in the geometry)."""
    if relief not in RELIEFS:
        raise ValueError(f"relief must be one of {RELIEFS}, got {relief!r}")
    ax = np.abs(x)
    d = np.zeros_like(x)
    # lower face and chin filled forward (an ellipsoid recedes too fast below the nose)
    d += 0.024 * _gauss(x, y, 0.0, -0.075, 0.040, 0.030)
    d += p.chin_forward_m * _gauss(x, y, 0.0, p.chin_y_m + 0.006, 0.016, 0.011)
    # cheekbones and a slightly flatter forehead centre
    d += 0.006 * _gauss(ax, y, 0.046, -0.012, 0.016, 0.016)
    # brow ridge: a band above the eyes over both sides
    d += p.brow_height_m * _gauss(ax, y, 0.028, p.brow_y_m + 0.002, 0.026, 0.008)
    # eye sockets (hollow) with eyeballs (bulge) inside
    d -= 0.011 * _gauss(ax, y, p.eye_x_m, p.eye_y_m, 0.017, 0.011)
    d += 0.0075 * _gauss(ax, y, p.eye_x_m, p.eye_y_m, 0.0085, 0.0075)
    # nose: ridge growing from the bridge to the tip, dropping under the tip; alae beside the base
    span = p.nose_top_y_m - p.nose_tip_y_m
    along = np.clip((p.nose_top_y_m - y) / span, 0.0, None)
    height = p.nose_protrusion_m * (0.18 + 0.82 * np.clip(along, 0, 1) ** 1.4)
    below = np.maximum(p.nose_tip_y_m - y, 0.0)
    height = height * np.exp(-0.5 * (below / 0.0055) ** 2) * _smoothstep((p.nose_top_y_m + 0.02 - y) / 0.02)
    width = 0.0055 + (p.nose_half_width_m * 0.55 - 0.0055) * np.clip(along, 0, 1)
    d += height * np.exp(-0.5 * (x / width) ** 2)
    d += 0.0075 * _gauss(ax, y, p.nose_half_width_m * 0.78, p.nose_tip_y_m - 0.005, 0.0055, 0.006)
    # lips: upper and lower bulges with the mouth line between them
    d += 0.0055 * _gauss(x, y, 0.0, p.mouth_y_m + 0.45 * p.lip_height_m, p.mouth_half_width_m * 0.75, 0.0045)
    d += 0.0060 * _gauss(x, y, 0.0, p.mouth_y_m - 0.5 * p.lip_height_m, p.mouth_half_width_m * 0.7, 0.005)
    window = np.clip(1.0 - (x / (1.05 * p.mouth_half_width_m)) ** 2, 0.0, 1.0)  # the mouth line ends at the corners
    d -= 0.0025 * window * np.exp(-0.5 * ((y - p.mouth_y_m) / 0.0012) ** 2)
    if relief == "features":
        d += feature_relief(x, y, p)
    return d


def _step(x: np.ndarray, width_m: float) -> np.ndarray:
    """0 → 1 across x = 0 (smoothstep over ``width_m``)."""
    return _smoothstep(x / width_m + 0.5)


EYELID_STEP_M = 0.0015  # the lid margins stand this far forward of the eyeball at the fissure
VERMILION_STEP_M = 0.0012  # the lips' vermilion stands this far forward of the skin at its border
MOUTH_SLIT_DEPTH_M = 0.003  # the closed mouth's slit between the lips
VERMILION_EDGE_M = 0.002  # the vermilion border's step is this wide (a gentler crease than the subnasale's)
NOSTRIL_DEPTH_M = 0.003  # the nostrils' pits
ALAR_CREASE_DEPTH_M = 0.0012  # the groove round each wing of the nose
EDGE_M = 0.0012  # width of the features' steps (about one row of the FEATURE_RESOLUTION mesh)


def feature_relief(x: np.ndarray, y: np.ndarray, p: HeadParams) -> np.ndarray:
    """Forward displacement (metres) that puts the *painted* features' edges into the geometry, as a range scan
    holds them, so that the designed landmarks (:func:`landmark_targets`) lie on geometric features: the eyelid
    margins (a step of ``EYELID_STEP_M`` from the eyeball up to the lids exactly on the painted eye ellipse, with a
    narrow fissure there, the lids rounding off outward), the lips' vermilion border (a step of
    ``VERMILION_STEP_M`` on the painted outer contour, :func:`lip_contours`), the mouth slit
    (``MOUTH_SLIT_DEPTH_M`` deep on the inner-lip line, closing at the commissures), the nostrils (pits of
    ``NOSTRIL_DEPTH_M`` on the painted nostrils) with a groove round each wing of the nose, and the brows as a thin
    raised band of hair on the painted band (its upper edge is where 17-26 are). Steps are ``EDGE_M`` wide (the
    vermilion's ``VERMILION_EDGE_M``)."""
    ax = np.abs(x)
    d = np.zeros_like(x)
    # eyes: r = 1 on the painted ellipse; dist ≈ metres outside it (the lid margin's normal distance)
    ew, eh = p.eye_half_width_m, p.eye_half_height_m
    ex, ey = ax - p.eye_x_m, y - p.eye_y_m
    r = np.sqrt((ex / ew) ** 2 + (ey / eh) ** 2)
    grad = np.hypot(ex / ew**2, ey / eh**2) / np.maximum(r, 1e-9)  # |∇r|, >= 1 / ew
    dist = (r - 1.0) / np.maximum(grad, 1.0 / ew)
    lids = EYELID_STEP_M * _step(dist, EDGE_M) * np.exp(-0.5 * (np.maximum(dist, 0.0) / 0.0045) ** 2)
    d += lids - 0.0006 * np.exp(-0.5 * (dist / EDGE_M) ** 2)  # the margins' shadowed fissure
    # lips: vermilion between the painted contours, a white roll outside, the slit on the inner-lip line
    mw, my = p.mouth_half_width_m, p.mouth_y_m
    y_up, y_lo = lip_contours(x, p)
    inside = (ax < mw) * np.minimum(y_up - y, y - y_lo)  # > 0 on the vermilion, metres to its border
    outside = np.where(ax < mw, -inside, np.hypot(ax - mw, y - my))
    d += VERMILION_STEP_M * _step(np.where(ax < mw, inside, -outside), VERMILION_EDGE_M)
    closing = np.clip(1.0 - (x / mw) ** 2, 0.0, 1.0) ** 0.25  # full depth to near the corners, 0 at them
    d -= MOUTH_SLIT_DEPTH_M * closing * np.exp(-0.5 * ((y - my) / (0.7 * EDGE_M)) ** 2)
    # nostrils: pits on the painted ellipses; alar creases: a groove round each wing's outer edge
    nx, ny = 0.35 * p.nose_half_width_m, p.nose_tip_y_m - 0.0078
    d -= NOSTRIL_DEPTH_M * _ellipse_inside(ax, y, nx, ny, 0.0028, 0.0017, 0.0008)
    cx, cy = p.nose_half_width_m * 0.78, p.nose_tip_y_m - 0.005
    ring = np.hypot((ax - cx) / 0.0062, (y - cy) / 0.0062)
    lateral = _step(ax - cx + 0.002, 0.003)
    d -= ALAR_CREASE_DEPTH_M * lateral * np.exp(-0.5 * ((ring - 1.0) / 0.12) ** 2)
    # brows: hair as a 0.7 mm band on the painted band
    band = BROW_HALF_HEIGHT_M - np.abs(y - brow_centre_y(ax, p))
    d += 0.0007 * _step(band, EDGE_M) * _step(ax - BROW_INNER_M, 0.002) * _step(BROW_OUTER_M - ax, 0.002)
    return d


def surface(s: np.ndarray, t: np.ndarray, p: HeadParams, relief: str = "smooth") -> np.ndarray:
    """The head surface P(s, t) in metres, shape (..., 3)."""
    pts, front = base_surface(s, t, p)
    pts[..., 2] += front * face_relief(pts[..., 0], pts[..., 1], p, relief)
    return pts


def grid_mesh(resolution: int, p: HeadParams, relief: str = "smooth",
              ) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """OBJ-level arrays (positions, texcoords, face_v, face_vt): a latitude/longitude grid with single pole
    vertices and the seam (s = ±1) shared in positions but split in texcoords. Faces wind outward."""
    n_lat = int(resolution)
    n_lon = 2 * int(round(0.75 * resolution))  # even, so the grid is mirror-symmetric about x = 0
    s = 2.0 * np.arange(n_lon + 1) / n_lon - 1.0
    t = np.arange(n_lat + 1) / n_lat
    ss, tt = np.meshgrid(s, t)
    grid = surface(ss, tt, p, relief)  # (n_lat+1, n_lon+1, 3)
    ring = grid[1:-1, :-1].reshape(-1, 3)
    positions = np.concatenate([grid[0, :1], ring, grid[-1, :1]])
    texcoords = np.stack([(ss + 1.0) / 2.0, 1.0 - tt], axis=-1).reshape(-1, 2)
    i, j = np.meshgrid(np.arange(n_lat), np.arange(n_lon), indexing="ij")

    def vid(ii: np.ndarray, jj: np.ndarray) -> np.ndarray:
        inner = 1 + (ii - 1) * n_lon + (jj % n_lon)
        return np.where(ii == 0, 0, np.where(ii == n_lat, positions.shape[0] - 1, inner))

    def tid(ii: np.ndarray, jj: np.ndarray) -> np.ndarray:
        return ii * (n_lon + 1) + jj

    # quad corners (i, j), (i+1, j), (i+1, j+1), (i, j+1): counter-clockwise seen from outside
    a, b, c, d = (i, j), (i + 1, j), (i + 1, j + 1), (i, j + 1)
    fv, ft = [], []
    for tri, keep in (((a, b, c), i < n_lat - 1), ((a, c, d), i > 0)):  # drop triangles collapsed at the poles
        fv.append(np.stack([vid(*x)[keep] for x in tri], axis=-1))
        ft.append(np.stack([tid(*x)[keep] for x in tri], axis=-1))
    return positions, texcoords, np.concatenate(fv), np.concatenate(ft)


BROW_HALF_HEIGHT_M = 0.0042  # the painted brow band: |y - brow centre line| below this (its 50 % edge)
BROW_INNER_M, BROW_OUTER_M = 0.013, 0.057  # |x| of the band's inner and outer ends (50 % edges)


def brow_centre_y(ax: np.ndarray | float, p: HeadParams) -> np.ndarray | float:
    """y (m) of the painted brow band's centre line at |x| = ``ax`` (an arch peaking above the eye)."""
    return p.brow_y_m + 0.0055 * (1.0 - ((ax - 0.032) / 0.026) ** 2)


def lip_contours(x: np.ndarray | float, p: HeadParams) -> tuple[np.ndarray, np.ndarray]:
    """(upper, lower) y (m) of the painted lips' outer contour at ``x`` (they meet at the corners x = ±mw)."""
    mw, lh, my = p.mouth_half_width_m, p.lip_height_m, p.mouth_y_m
    x = np.asarray(x, np.float64)
    q = np.sqrt(np.clip(1.0 - (x / mw) ** 2, 0.0, 1.0))
    bow = 1.0 - 0.12 * np.exp(-0.5 * (x / 0.003) ** 2) + 0.06 * np.exp(-0.5 * ((np.abs(x) - 0.22 * mw) / 0.004) ** 2)
    return my + lh * q**0.7 * bow, my - 1.12 * lh * q**0.8


def subnasale_y(p: HeadParams) -> float:
    """y (m) of the subnasale: on the midline below the nose tip, where the columella meets the upper lip,
    taken as the most concave point (largest d²z/dy²) of the designed midline profile z(y) between the tip
    and the mouth."""
    y = np.linspace(p.nose_tip_y_m - 0.002, p.mouth_y_m + p.lip_height_m, 400)
    z = face_relief(np.zeros_like(y), y, p) + p.depth_front_m * np.sqrt(np.clip(1 - (y / p.half_height_bottom_m) ** 2, 0, 1))
    curv = np.gradient(np.gradient(z, y), y)
    return float(y[int(np.argmax(curv))])


def landmark_targets(p: HeadParams) -> np.ndarray:
    """68 designed frontal (x, y) positions in metres, iBUG order (point 0 on the subject's right = −x).

    They follow the iBUG 300-W 68-point markup (Sagonas et al., "300 Faces In-The-Wild Challenge: database
    and results", IVC 2016, its 68-point mark-up figure) on the designed anatomy: the brows 17–21 / 22–26
    along the painted band's UPPER contour from its outer to its inner end (evenly spaced in x); the eye
    points on the eyelid contour (the painted eye ellipse: corners 36/39, 42/45 at its ends, lid points at
    a third and two thirds of its width); the nose bridge 27–30 from between the eyes to the tip (30 is the
    most forward vertex, :func:`pick_landmarks`), the lower nose 31–35 at the subnasale's height (33 =
    :func:`subnasale_y`, 31/35 the alar base beside the nostrils); the outer lip 48–59 on the painted lips'
    contour (:func:`lip_contours`: corners 48/54 at the commissures where the contours meet, 50/52 on the
    cupid's bow peaks), the inner lip 60–67 on the closed mouth's line (upper and lower inner points meet).
    The jaw contour 0–16 is a designed outline of the lower face.
    """
    pts = np.zeros((68, 2))
    # jaw 0–16: from the right temple-level cheek, around the chin, to the left
    y_top = p.eye_y_m - 0.004
    for k in range(17):
        a = math.pi * k / 16
        jaw_half = p.half_width_m * (0.86 - 0.12 * p.jaw_taper)
        pts[k] = (-jaw_half * math.cos(a), y_top - (y_top - (p.chin_y_m - 0.001)) * math.sin(a) ** 1.15)
        pts[k, 0] *= 1.0 - 0.35 * p.jaw_taper * math.sin(a) ** 2
    # brows 17–21 (right, outer → inner), 22–26 (left, inner → outer), on the band's upper contour
    for k in range(5):
        xb = BROW_OUTER_M - (BROW_OUTER_M - BROW_INNER_M) * k / 4
        yb = float(brow_centre_y(xb, p)) + BROW_HALF_HEIGHT_M
        pts[17 + k] = (-xb, yb)
        pts[26 - k] = (xb, yb)
    # nose bridge 27–30 (top → tip), base 31–35 (right → left)
    for k in range(4):
        pts[27 + k] = (0.0, p.eye_y_m - (p.eye_y_m - p.nose_tip_y_m) * k / 3)
    base_y = subnasale_y(p)
    for k in range(5):
        pts[31 + k] = ((k - 2) * p.nose_half_width_m * 0.42, base_y + (0.0015 if abs(k - 2) == 2 else 0.0))
    # eyes: 36–41 right (outer corner, upper lid ×2, inner corner, lower lid ×2), 42–47 left (inner first);
    # the lid points on the ellipse at ±a third of its half width
    ew, eh = p.eye_half_width_m, p.eye_half_height_m
    lid = eh * math.sqrt(1.0 - 1.0 / 9.0)
    ring = [(-ew, 0.0), (-ew / 3, lid), (ew / 3, lid), (ew, 0.0), (ew / 3, -lid), (-ew / 3, -lid)]
    for k, (dx, dy) in enumerate(ring):
        pts[36 + k] = (-p.eye_x_m + dx, p.eye_y_m + dy)
        pts[42 + k] = (p.eye_x_m + dx, p.eye_y_m + dy)
    # lips: outer 48–59 clockwise from the right corner on the painted contour, inner 60–67 on the mouth line
    mw, my = p.mouth_half_width_m, p.mouth_y_m
    upper_x = [-mw, -0.6 * mw, -0.22 * mw, 0.0, 0.22 * mw, 0.6 * mw, mw]
    lower_x = [2 / 3 * mw, 1 / 3 * mw, 0.0, -1 / 3 * mw, -2 / 3 * mw]  # evenly spaced corner to corner
    up, _ = lip_contours(np.array(upper_x), p)
    _, lo = lip_contours(np.array(lower_x), p)
    outer = list(zip(upper_x, up, strict=True)) + list(zip(lower_x, lo, strict=True))
    outer[0], outer[6] = (-mw, my), (mw, my)  # the commissures
    inner = [(-0.8 * mw, my), (-0.3 * mw, my), (0.0, my), (0.3 * mw, my), (0.8 * mw, my),
             (0.3 * mw, my), (0.0, my), (-0.3 * mw, my)]
    for k, (x, y) in enumerate(outer + inner):
        pts[48 + k] = (x, y)
    return pts


def pick_landmarks(positions: np.ndarray, normals: np.ndarray, used: np.ndarray, p: HeadParams) -> np.ndarray:
    """Vertex ids (into ``positions``) nearest in frontal (x, y) to the designed landmarks, among used vertices
    on the front whose normal faces the camera; iBUG 30 (nose tip) is the most forward vertex."""
    ok = used & (positions[:, 2] > 0.02) & (normals[:, 2] > 0.3)
    cand = np.flatnonzero(ok)
    targets = landmark_targets(p)
    d2 = ((positions[cand, None, :2] - targets[None]) ** 2).sum(-1)
    ids = cand[np.argmin(d2, axis=0)]
    front = np.flatnonzero(used)
    ids[30] = front[np.argmax(positions[front, 2])]
    return ids.astype(np.int64)


def frontal_surface(positions: np.ndarray, face_v: np.ndarray, xy: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Where the rays along −Z through the points ``xy`` (N, 2) first meet the front of the mesh: (face ids (N,),
    barycentric weights (N, 3)); face id −1 where the first triangle hit faces away or none is hit (a hole)."""
    v = np.asarray(positions, np.float64)
    f = np.asarray(face_v, np.int64)
    tri = v[f]
    a, b, c = tri[:, 0, :2], tri[:, 1, :2], tri[:, 2, :2]
    den = (b[:, 0] - a[:, 0]) * (c[:, 1] - a[:, 1]) - (b[:, 1] - a[:, 1]) * (c[:, 0] - a[:, 0])
    ok = np.abs(den) > 1e-18
    inv = np.where(ok, 1.0 / np.where(ok, den, 1.0), 0.0)
    lo, hi = tri[:, :, :2].min(axis=1), tri[:, :, :2].max(axis=1)
    ids = np.full(len(xy), -1, np.int64)
    weights = np.zeros((len(xy), 3))
    for i, (x, y) in enumerate(np.asarray(xy, np.float64)):
        cand = np.flatnonzero(ok & (lo[:, 0] <= x) & (hi[:, 0] >= x) & (lo[:, 1] <= y) & (hi[:, 1] >= y))
        w1 = ((x - a[cand, 0]) * (c[cand, 1] - a[cand, 1]) - (y - a[cand, 1]) * (c[cand, 0] - a[cand, 0])) * inv[cand]
        w2 = ((b[cand, 0] - a[cand, 0]) * (y - a[cand, 1]) - (b[cand, 1] - a[cand, 1]) * (x - a[cand, 0])) * inv[cand]
        w = np.c_[1.0 - w1 - w2, w1, w2]
        inside = np.all(w >= -1e-12, axis=1)
        if not inside.any():
            continue
        z = np.einsum("nk,nk->n", w[inside], tri[cand[inside], :, 2])
        j = int(np.argmax(z))
        if den[cand[inside][j]] > 0:  # counter-clockwise seen from +Z: the triangle faces the ray's origin
            ids[i] = cand[inside][j]
            weights[i] = np.clip(w[inside][j], 0.0, 1.0) / np.clip(w[inside][j], 0.0, 1.0).sum()
    return ids, weights


def landmark_surface(p: HeadParams, positions: np.ndarray, face_v: np.ndarray, snapped: np.ndarray) -> SurfacePoints:
    """The designed landmarks as points on the triangles (``landmarks68_surface``): each target of
    :func:`landmark_targets` where the ray along −Z through it meets the front surface (not snapped to a
    vertex); iBUG 30 (the most forward vertex) and any target over a hole (an open mouth's inner lip) at their
    ``snapped`` vertex (:func:`pick_landmarks`), as a corner of one of its triangles with weight 1."""
    fid, w = frontal_surface(positions, face_v, landmark_targets(p))
    f = np.asarray(face_v, np.int64)
    for i in [30, *np.flatnonzero(fid < 0).tolist()]:
        t, k = np.argwhere(f == snapped[i])[0]
        fid[i], w[i] = t, np.eye(3)[k]
    return SurfacePoints(fid.astype(np.int64), w)


def landmarks_on_surface(p: HeadParams, vertices_m: np.ndarray, nose_tip_m: np.ndarray) -> np.ndarray:
    """(68, 3): the designed landmark targets put on the front surface (z interpolated linearly from the
    mesh's front vertices) without snapping them to vertices; iBUG 30 is ``nose_tip_m`` (a vertex by
    definition). An approximation from the vertices alone of the head's own ``landmarks68_m``, which
    :func:`landmark_surface` puts exactly on its triangles."""
    from scipy.interpolate import griddata

    v = np.asarray(vertices_m, np.float64)
    front = v[:, 2] > 0.02
    xy = landmark_targets(p)
    out = np.c_[xy, griddata(v[front, :2], v[front, 2], xy, method="linear")]
    out[30] = nose_tip_m
    return out


# --------------------------------------------------------------------------- textures (pure)


def _noise(rng: np.random.Generator, shape: tuple[int, int], sigma_px: float) -> np.ndarray:
    """Gaussian-filtered white noise, unit standard deviation, wrapping around in u."""
    n = gaussian_filter(rng.standard_normal(shape), sigma_px, mode=("nearest", "wrap"))
    return (n - n.mean()) / max(float(n.std()), 1e-12)


def _ellipse_inside(x: np.ndarray, y: np.ndarray, cx: float, cy: float, ax: float, ay: float, soft_m: float,
                    ) -> np.ndarray:
    """Soft indicator of the ellipse, 1 inside, 0 outside, with an edge ``soft_m`` metres wide."""
    r = np.sqrt(((x - cx) / ax) ** 2 + ((y - cy) / ay) ** 2)
    return _smoothstep((1.0 - r) * min(ax, ay) / soft_m + 0.5)


@dataclass(frozen=True)
class Regions:
    """Soft region masks on the texel grid (H, W) in [0, 1]."""

    lips: np.ndarray
    brows: np.ndarray
    eyes: np.ndarray
    iris: np.ndarray
    pupil: np.ndarray
    nostrils: np.ndarray
    tzone: np.ndarray
    cheeks: np.ndarray
    front: np.ndarray


def lip_region(x: np.ndarray, y: np.ndarray, p: HeadParams, soft_m: float = 0.0008) -> np.ndarray:
    """Soft lip indicator: between an upper contour with a cupid's bow and a fuller lower contour."""
    y_up, y_lo = lip_contours(x, p)
    q = np.sqrt(np.clip(1.0 - (x / p.mouth_half_width_m) ** 2, 0.0, 1.0))
    return _smoothstep((y_up - y) / soft_m + 0.5) * _smoothstep((y - y_lo) / soft_m + 0.5) * (q > 0)


def regions(points: np.ndarray, front: np.ndarray, p: HeadParams) -> Regions:
    """Facial regions from surface points (H, W, 3) of the texel centres."""
    x, y = points[..., 0], points[..., 1]
    on_face = (front > 0.5).astype(np.float64)
    ax = np.abs(x)
    lips = lip_region(x, y, p) * on_face
    brow_y = brow_centre_y(ax, p)
    brows = (_smoothstep((BROW_HALF_HEIGHT_M - np.abs(y - brow_y)) / 0.0018 + 0.5)
             * _smoothstep((ax - 0.010) / 0.006) * _smoothstep((0.060 - ax) / 0.006)) * on_face
    eyes = _ellipse_inside(ax, y, p.eye_x_m, p.eye_y_m, p.eye_half_width_m, p.eye_half_height_m, 0.0008) * on_face
    r_eye = np.hypot(ax - p.eye_x_m, y - p.eye_y_m)
    iris = _smoothstep((0.0058 - r_eye) / 0.0006 + 0.5) * eyes
    pupil = _smoothstep((0.0023 - r_eye) / 0.0004 + 0.5) * eyes
    nostrils = _ellipse_inside(ax, y, 0.35 * p.nose_half_width_m, p.nose_tip_y_m - 0.0078, 0.0028, 0.0017,
                               0.0006) * on_face
    tzone = np.clip(_gauss(x, y, 0.0, p.brow_y_m + 0.03, 0.028, 0.03) + _gauss(x, y, 0.0, -0.012, 0.010, 0.03)
                    + 0.6 * _gauss(x, y, 0.0, p.chin_y_m + 0.01, 0.015, 0.01), 0, 1) * front
    cheeks = _gauss(ax, y, 0.043, -0.03, 0.016, 0.014) * front
    return Regions(lips, brows, eyes, iris, pupil, nostrils, tzone, cheeks, front)


def skin_mask_from_regions(r: Regions, points: np.ndarray, p: HeadParams) -> np.ndarray:
    """1 = skin; 0 on eyes, brows, lips and nostrils, each excluded with a margin of a few millimetres so that
    the landmarks on their contours fall outside the skin."""
    x, y = points[..., 0], points[..., 1]
    ax = np.abs(x)
    on_face = (r.front > 0.5).astype(np.float64)
    eye_out = _ellipse_inside(ax, y, p.eye_x_m, p.eye_y_m, p.eye_half_width_m + 0.004,
                              p.eye_half_height_m + 0.004, 0.001) * on_face
    lip_out = _ellipse_inside(x, y, 0.0, p.mouth_y_m - 0.08 * p.lip_height_m, p.mouth_half_width_m + 0.004,
                              1.07 * p.lip_height_m + 0.0055, 0.001) * on_face  # the lips' full contour inside
    nos_out = _ellipse_inside(ax, y, 0.35 * p.nose_half_width_m, p.nose_tip_y_m - 0.0075, 0.0055, 0.004,
                              0.001) * on_face
    brow_y = brow_centre_y(ax, p)
    brow_out = (_smoothstep((0.0075 - np.abs(y - brow_y)) / 0.001 + 0.5)
                * _smoothstep((ax - 0.006) / 0.002) * _smoothstep((0.066 - ax) / 0.002)) * on_face
    non_skin = np.maximum.reduce([eye_out, lip_out, nos_out, brow_out])
    return np.clip(1.0 - non_skin, 0.0, 1.0).astype(np.float32)


def texture_maps(p: HeadParams, size_px: int, rng: np.random.Generator,
                 ) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """(diffuse (N,N,3) linear, specular scale (N,N,3), tangent-space normals (N,N,3), skin mask (N,N))."""
    n = int(size_px)
    u = (np.arange(n) + 0.5) / n
    v = 1.0 - (np.arange(n) + 0.5) / n  # row 0 at the top = v near 1
    uu, vv = np.meshgrid(u, v)
    s, t = 2.0 * uu - 1.0, 1.0 - vv
    base, front = base_surface(s, t, p)
    points = base.copy()
    points[..., 2] += front * face_relief(base[..., 0], base[..., 1], p)
    r = regions(points, front, p)
    scale = n / 512.0  # noise scales in texels follow the texture size
    blotch = _noise(rng, (n, n), 24 * scale)
    mottle = _noise(rng, (n, n), 5 * scale)
    fine = _noise(rng, (n, n), 0.7 * scale)
    pores = np.clip(_noise(rng, (n, n), 0.8 * scale) - 1.6, 0.0, None)  # sparse dips

    skin = np.asarray(p.skin_rgb)[None, None, :] * np.ones((n, n, 1))
    red_tint = np.array([1.0, 0.88, 0.90])
    redness = np.clip(0.35 * p.redness * (r.cheeks + 0.5 * _gauss(points[..., 0], points[..., 1], 0.0, -0.03, 0.01,
                                                                      0.012)) + 0.06 * blotch, 0.0, 1.0)
    skin = skin * (1.0 + redness[..., None] * (red_tint - 1.0))
    skin = skin * (1.0 + 0.07 * blotch + 0.035 * mottle + 0.025 * fine - 0.10 * pores)[..., None]
    mouth_line = np.exp(-0.5 * ((points[..., 1] - p.mouth_y_m) / 0.0006) ** 2)
    lips = np.asarray(p.lip_rgb) * (1.0 + 0.06 * mottle + 0.03 * fine - 0.55 * mouth_line)[..., None]
    hair_strands = _noise(rng, (n, n), 0.6 * scale)
    brows = np.asarray(p.brow_rgb) * np.clip(1.0 + 0.5 * hair_strands, 0.3, 2.0)[..., None]
    sclera = np.array([0.62, 0.56, 0.52])  # near-white, slightly warm
    eye = sclera + r.iris[..., None] * (np.asarray(p.iris_rgb) - sclera)
    eye = eye + r.pupil[..., None] * (np.array([0.01, 0.01, 0.01]) - eye)
    nostril = np.asarray(p.skin_rgb) * 0.12
    diffuse = skin
    for weight, colour in ((r.lips, lips), (np.clip(r.brows * (0.7 + 0.3 * hair_strands), 0, 1), brows),
                           (r.eyes, eye), (r.nostrils, nostril)):
        diffuse = diffuse + weight[..., None] * (colour - diffuse)
    diffuse = np.clip(diffuse, 0.0, 1.0).astype(np.float32)

    spec = 0.72 + 0.28 * r.tzone - 0.10 * r.cheeks + 0.04 * mottle - 0.15 * pores
    for weight, value in ((r.lips, 0.5), (r.brows, 0.25), (r.nostrils, 0.2), (r.eyes, 1.0)):
        spec = spec + weight * (value - spec)
    spec = np.clip(spec, 0.0, 1.0)
    specular = np.repeat(spec[..., None], 3, axis=2).astype(np.float32)

    relief = pore_height_m(r, fine, pores, rng, scale) + wrinkle_height_m(points, r, p)
    normal = normal_map_from_height(points, relief)
    mask = skin_mask_from_regions(r, points, p)
    return diffuse, specular, normal, mask


def pore_height_m(r: Regions, fine: np.ndarray, pores: np.ndarray, rng: np.random.Generator, scale: float,
                  ) -> np.ndarray:
    """Micro-relief height (N, N) in metres: fine bumps and pore dips on skin, smooth eyes, lip lines."""
    skin_w = np.clip(1.0 - r.eyes - r.lips, 0.0, 1.0)
    vertical = gaussian_filter(rng.standard_normal(fine.shape), (0.4 * scale, 1.5 * scale), mode=("nearest", "wrap"))
    vertical /= max(float(vertical.std()), 1e-12)
    return (skin_w * (1.6e-5 * fine - 3.5e-5 * pores) + r.lips * 1.5e-5 * vertical).astype(np.float64)


def _groove(x: np.ndarray, y: np.ndarray, a: tuple[float, float], b: tuple[float, float], width_m: float,
            depth_m: float, taper: tuple[bool, bool] = (True, True)) -> np.ndarray:
    """Height (metres, ≤ 0) of a straight groove from ``a`` to ``b`` (frontal x, y): a Gaussian cross-section of
    std ``width_m`` and depth ``depth_m``, tapering to zero over the outer quarter of its length at the ends
    ``taper`` names (an untapered end runs 5 % past its point, to overlap the next piece)."""
    ax, ay = a
    dx, dy = b[0] - ax, b[1] - ay
    length = math.hypot(dx, dy)
    along = ((x - ax) * dx + (y - ay) * dy) / length**2  # 0 at a, 1 at b
    across = np.abs((x - ax) * dy - (y - ay) * dx) / length
    ends = (_smoothstep(4.0 * along) if taper[0] else (along >= -0.05)) * (
        _smoothstep(4.0 * (1.0 - along)) if taper[1] else (along <= 1.05))
    return -depth_m * ends * np.exp(-0.5 * (across / width_m) ** 2)


def wrinkle_height_m(points: np.ndarray, r: Regions, p: HeadParams) -> np.ndarray:
    """Wrinkle-scale relief (N, N) in metres on the face (issue 20, item 3): grooves 0.5–1.5 mm wide (Gaussian std)
    and 30–150 µm deep, in the range skin profilometry reports for fine lines and moderate wrinkles of adults —
    four forehead lines, two glabellar lines between the brows, three crow's-feet lines at each outer eye corner,
    a line under each eye and the nasolabial folds (the deepest and widest). The pore-scale height
    (:func:`pore_height_m`) lies below what a 2200 x 3208 / 2 capture resolves; these lie above it. Off the skin
    (eyes, lips) they fade with the skin weight."""
    x, y = points[..., 0], points[..., 1]
    h = np.zeros_like(x)
    for k, scale in enumerate((1.0, 0.85, 0.7, 0.5)):  # forehead: slightly arched, shallower toward the hairline
        yk = p.brow_y_m + 0.013 + 0.0085 * k
        bow = 0.004 * ((x / 0.05) ** 2)
        h += (-70e-6 * scale * _smoothstep((0.048 - np.abs(x)) / 0.012)
              * np.exp(-0.5 * ((y - yk + bow) / 0.0007) ** 2))
    for side in (-1.0, 1.0):
        gx = side * 0.0065  # glabellar ("frown") lines
        h += _groove(x, y, (gx, p.brow_y_m - 0.004), (side * 0.0050, p.brow_y_m + 0.014), 0.0006, 60e-6)
        cx, cy = side * (p.eye_x_m + p.eye_half_width_m + 0.005), p.eye_y_m
        for ang in (-28.0, 0.0, 28.0):  # crow's feet, fanning out from the outer eye corner
            t = math.radians(ang)
            h += _groove(x, y, (cx, cy + 0.002 * math.sin(t)),
                         (cx + side * 0.014 * math.cos(t), cy + 0.014 * math.sin(t)), 0.0005, 45e-6)
        ey = p.eye_y_m - p.eye_half_height_m - 0.006  # under-eye line
        h += _groove(x, y, (side * (p.eye_x_m - 0.012), ey + 0.001), (side * (p.eye_x_m + 0.014), ey - 0.001),
                     0.0006, 30e-6)
        # nasolabial fold: from beside the nose's wing to beside the mouth corner, in two straight pieces
        top = (side * (p.nose_half_width_m + 0.004), p.nose_tip_y_m - 0.002)
        mid = (side * (p.nose_half_width_m + 0.010), 0.5 * (p.nose_tip_y_m + p.mouth_y_m) - 0.002)
        low = (side * (p.mouth_half_width_m + 0.007), p.mouth_y_m - 0.012)
        h += np.minimum(_groove(x, y, top, mid, 0.0015, 150e-6, (True, False)),
                        _groove(x, y, mid, low, 0.0015, 150e-6, (False, True)))
    skin_w = np.clip(1.0 - r.eyes - r.lips, 0.0, 1.0) * r.front
    return (h * skin_w).astype(np.float64)


def normal_map_from_height(points: np.ndarray, height_m: np.ndarray) -> np.ndarray:
    """Tangent-space unit normals (N, N, 3) of a height field on the surface (OpenGL: +x = +u, +y = +v).

    n = normalize(−∂h/∂x_t, −∂h/∂y_t, 1) with derivatives per metre along the surface: the metric per texel is
    |∂P/∂column| and |∂P/∂row| measured on the surface points (clamped near the poles).
    """
    du_m = np.linalg.norm(np.gradient(points, axis=1), axis=-1)
    dv_m = np.linalg.norm(np.gradient(points, axis=0), axis=-1)
    floor = 0.25 * float(np.median(du_m))
    du_m = np.maximum(du_m, floor)
    dv_m = np.maximum(dv_m, floor)
    h_col = (np.roll(height_m, -1, axis=1) - np.roll(height_m, 1, axis=1)) / 2.0  # wraps in u
    h_row = np.gradient(height_m, axis=0)
    gx = h_col / du_m
    gy = -h_row / dv_m  # +v runs toward row 0
    n = np.stack([-gx, -gy, np.ones_like(gx)], axis=-1)
    return (n / np.linalg.norm(n, axis=-1, keepdims=True)).astype(np.float32)


# --------------------------------------------------------------------------- assembly and I/O


NECK_OPEN_FRACTION = 0.12  # of the grid rows, from the bottom pole: the neck cut of an open head
MOUTH_OPEN_HALF_HEIGHT_M = 0.0016  # the slit between the lips of an open mouth


def open_faces(positions: np.ndarray, face_v: np.ndarray, face_vt: np.ndarray, p: HeadParams, resolution: int,
               neck: bool, mouth: bool) -> tuple[np.ndarray, np.ndarray]:
    """Remove the faces of the neck cut (the bottom ``NECK_OPEN_FRACTION`` of the grid rows) and/or of a slit
    between the lips, as real scans are open there; returns the kept (face_v, face_vt)."""
    keep = np.ones(len(face_v), bool)
    if neck:
        # texcoord ids are row * (n_lon + 1) + column (grid_mesh), rows from the crown
        n_lat = int(resolution)
        n_lon1 = 2 * int(round(0.75 * resolution)) + 1
        row = (face_vt // n_lon1).min(axis=1)  # grid row of each face's upper edge
        keep &= row < int(round((1.0 - NECK_OPEN_FRACTION) * n_lat))
    if mouth:
        c = positions[face_v].mean(axis=1)
        slit = (c[:, 2] > 0) & (np.abs(c[:, 0]) < 0.85 * p.mouth_half_width_m) & (np.abs(c[:, 1] - p.mouth_y_m) < MOUTH_OPEN_HALF_HEIGHT_M)
        keep &= ~slit
    return face_v[keep], face_vt[keep]


def synth_head(seed: int, texture_size_px: int = 512, resolution: int | None = None,
               open_neck: bool = False, open_mouth: bool = False, relief: str = "smooth") -> Scan:
    """A procedural head scan for ``seed``: mesh (~27k triangles at the default resolution), maps of
    ``texture_size_px``² texels and 68 landmarks. Pure (no I/O), deterministic from the seed.
    ``open_neck`` / ``open_mouth`` cut the mesh open below the neck / between the lips like real scans
    (id suffix ``_open``); what a camera sees through the holes is the inside: back faces (docs/rendering.md).
    ``relief="features"`` (:func:`feature_relief`; id suffix ``_relief``) carries the painted eyes, lips, nostrils
    and brows in the geometry too, as a range scan would, on a finer mesh (``resolution`` default
    ``FEATURE_RESOLUTION`` instead of ``DEFAULT_RESOLUTION``); the maps are the same as the smooth head's."""
    if relief not in RELIEFS:
        raise ValueError(f"relief must be one of {RELIEFS}, got {relief!r}")
    if resolution is None:
        resolution = FEATURE_RESOLUTION if relief == "features" else DEFAULT_RESOLUTION
    if texture_size_px < 16 or resolution < 24:
        raise ValueError("texture_size_px must be >= 16 and resolution >= 24")
    p = head_params(seed)
    positions, texcoords, face_v, face_vt = grid_mesh(resolution, p, relief)
    face_v, face_vt = open_faces(positions, face_v, face_vt, p, resolution, open_neck, open_mouth)
    vertices, uvs, faces, src = split_seams(positions, texcoords, face_v, face_vt)
    normals = seam_continuous_normals(vertices, faces, src)
    src_normals = np.zeros_like(positions)
    src_normals[src] = normals
    used = np.zeros(positions.shape[0], bool)
    used[src] = True
    surface = landmark_surface(p, positions, face_v, pick_landmarks(positions, src_normals, used, p))
    lm = nearest_corners(positions, face_v, surface)
    rng = np.random.default_rng(np.random.SeedSequence([int(seed), SALT, 1]))
    diffuse, specular, normal_map, mask = texture_maps(p, texture_size_px, rng)
    return Scan(
        scan_id=f"synth_head_{int(seed):04d}" + ("_open" if open_neck or open_mouth else "")
        + ("_relief" if relief == "features" else ""),
        root=Path("."),
        vertices_m=vertices,
        faces=faces,
        uvs=uvs,
        vertex_normals=normals,
        diffuse_albedo=diffuse,
        specular_albedo=specular,
        normal_map=normal_map,
        skin_mask=mask,
        landmarks68_m=landmark_positions(positions, face_v, lm, surface),
        landmarks68_vertex_ids=lm,
        landmarks68_surface=surface,
        material=MaterialParams(),
        licence=LICENCE,
        source=f"opendelight-datagen renderers.synth_scan (seed {int(seed)}, resolution {resolution}"
        + (", open neck" if open_neck else "") + (", open mouth" if open_mouth else "")
        + (", feature relief" if relief == "features" else "") + ")",
        source_vertex_ids=src,
    )


def write_synth_heads(out_dir: str | Path, seed: int, count: int = 1, texture_size_px: int = 512,
                      resolution: int | None = None, texture_format: str = "png",
                      open_neck: bool = False, open_mouth: bool = False, relief: str = "smooth") -> list[Path]:
    """Write heads for seeds ``seed … seed + count − 1`` to ``out_dir/synth_head_SSSS`` (the head's ``scan_id``:
    ``synth_head_SSSS_open`` with ``open_neck`` / ``open_mouth``, ``synth_head_SSSS_relief`` with
    ``relief="features"``); returns the folders (``resolution`` and ``relief`` as :func:`synth_head`).

    A head depends only on its own seed, so ``--seed 3 --count 2`` and ``--seed 4`` share ``synth_head_0004``.
    """
    from manifests.progress import tqdm

    out = Path(out_dir)
    folders = []
    for k in tqdm(range(int(count)), desc="synth heads", unit="head", disable=count < 2):
        scan = synth_head(int(seed) + k, texture_size_px=texture_size_px, resolution=resolution,
                          open_neck=open_neck, open_mouth=open_mouth, relief=relief)
        folders.append(write_scan(scan, out / scan.scan_id, texture_format=texture_format))
        log.info("wrote %s", folders[-1])
    return folders
