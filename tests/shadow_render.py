"""A tiny ray-traced scene for validating the frequency score: a sphere hovering over a plane.

Irradiance at plane points is integrated over every map pixel with exact ray–sphere
visibility, i.e. a (noise-free) render of the diffuse plane's radiance up to albedo/π.
"""

from __future__ import annotations

import numpy as np

from hdri import sphere


def rotation_taking(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Proper rotation R with R @ a = b (unit vectors)."""
    a = a / np.linalg.norm(a)
    b = b / np.linalg.norm(b)
    v = np.cross(a, b)
    c = float(a @ b)
    if np.linalg.norm(v) < 1e-12:
        return np.eye(3) if c > 0 else np.diag([1.0, -1.0, -1.0]) if abs(a[0]) > 0.9 else np.diag([-1.0, 1.0, -1.0])
    k = np.array([[0, -v[2], v[1]], [v[2], 0, -v[0]], [-v[1], v[0], 0]])
    return np.eye(3) + k + k @ k * (1.0 / (1.0 + c))


def shadow_contrast(image: np.ndarray, radius: float = 1.0, height: float = 4.0, grid: int = 25) -> float:
    """1 − (darkest plane irradiance)/(unoccluded irradiance), with the map's brightest
    irradiance direction turned to the plane normal (+Y) so the shadow falls on the grid."""
    img = sphere.downsample_equirect(np.asarray(image, np.float64), 4)
    lum = sphere.luminance(img)
    h, w = lum.shape
    dirs = sphere.pixel_directions(h, w).reshape(-1, 3)
    power = (lum * sphere.pixel_solid_angles(h, w)[:, None]).reshape(-1)
    # brightest irradiance direction over a coarse set of normals
    normals = sphere.pixel_directions(32, 64).reshape(-1, 3)
    e = np.clip(normals @ dirs.T, 0, None) @ power
    r = rotation_taking(normals[int(np.argmax(e))], np.array([0.0, 1.0, 0.0]))
    world = dirs @ r.T
    up = world[:, 1] > 0
    world, power = world[up], power[up]
    cos_power = world[:, 1] * power
    e_open = float(cos_power.sum())
    centre = np.array([0.0, height, 0.0])
    span = 3.0 * radius
    xs = np.linspace(-span, span, grid)
    darkest = e_open
    for x in xs:
        pts = np.stack([np.full(grid, x), np.zeros(grid), xs], axis=1)  # (G, 3)
        oc = centre[None, :] - pts  # point → centre
        b = oc @ world.T  # (G, D) projection of centre on ray
        d2 = (oc**2).sum(axis=1)[:, None] - b**2
        blocked = (b > 0) & (d2 < radius**2)
        e_pts = e_open - blocked.astype(np.float64) @ cos_power
        darkest = min(darkest, float(e_pts.min()))
    return 1.0 - darkest / e_open
