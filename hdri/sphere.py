"""Pure sphere math for equirect environment maps (no I/O).

Convention (docs/conventions.md, "Equirect environment maps"): pixel (row j, column i)
of an ``H x W`` map has centre ``u=(i+0.5)/W``, ``v=(j+0.5)/H``, ``phi=2*pi*u``,
``theta=pi*v`` and direction ``d=(sin(theta)sin(phi), cos(theta), -sin(theta)cos(phi))``:
``u=0.5`` is +Z, ``u=0.25`` is +X, the top row is +Y. Pixel solid angle
``sin(theta)*(pi/H)*(2*pi/W)``. A rotation ``env_to_world`` maps a map direction to a
world direction: ``d_world = R @ d_map``.

All arrays are float64 unless stated; directions are unit vectors in the last axis.
"""

from __future__ import annotations

import math

import numpy as np

from hdri.sampling import bilinear

# Ramamoorthi & Hanrahan (2001): irradiance = sum_l A_l * c_lm * Y_lm(n).
SH_BAND_OF_COEFF = np.array([0, 1, 1, 1, 2, 2, 2, 2, 2])
RH_BAND_FACTORS = np.array([math.pi, 2.0 * math.pi / 3.0, math.pi / 4.0])


def pixel_uv(height: int, width: int) -> tuple[np.ndarray, np.ndarray]:
    """Pixel-centre ``u`` (shape ``(W,)``) and ``v`` (shape ``(H,)``) in [0, 1]."""
    u = (np.arange(width, dtype=np.float64) + 0.5) / width
    v = (np.arange(height, dtype=np.float64) + 0.5) / height
    return u, v


def uv_to_direction(u: np.ndarray, v: np.ndarray) -> np.ndarray:
    """Map coordinates (broadcastable arrays) → unit directions ``(..., 3)``."""
    phi = 2.0 * np.pi * np.asarray(u, dtype=np.float64)
    theta = np.pi * np.asarray(v, dtype=np.float64)
    st = np.sin(theta)
    return np.stack(np.broadcast_arrays(st * np.sin(phi), np.cos(theta), -st * np.cos(phi)), axis=-1)


def direction_to_uv(d: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Unit directions ``(..., 3)`` → ``(u, v)`` in [0, 1); inverse of :func:`uv_to_direction`."""
    d = np.asarray(d, dtype=np.float64)
    x, y, z = d[..., 0], d[..., 1], d[..., 2]
    theta = np.arccos(np.clip(y, -1.0, 1.0))
    phi = np.mod(np.arctan2(x, -z), 2.0 * np.pi)
    return phi / (2.0 * np.pi), theta / np.pi


def pixel_directions(height: int, width: int) -> np.ndarray:
    """Directions of every pixel centre, shape ``(H, W, 3)``."""
    u, v = pixel_uv(height, width)
    return uv_to_direction(u[None, :], v[:, None])


def pixel_solid_angles(height: int, width: int) -> np.ndarray:
    """Solid angle (sr) of each pixel row, shape ``(H,)``; broadcast over columns.

    Uses the convention's ``sin(theta)*(pi/H)*(2*pi/W)`` (sums to 4*pi up to O(1/H^2)).
    """
    _, v = pixel_uv(height, width)
    return np.sin(np.pi * v) * (np.pi / height) * (2.0 * np.pi / width)


def solid_angle_map(height: int, width: int) -> np.ndarray:
    """Per-pixel solid angle, shape ``(H, W)``."""
    return np.broadcast_to(pixel_solid_angles(height, width)[:, None], (height, width)).copy()


# --------------------------------------------------------------------------- rotations


def rotation_x(angle_rad: float) -> np.ndarray:
    c, s = math.cos(angle_rad), math.sin(angle_rad)
    return np.array([[1.0, 0.0, 0.0], [0.0, c, -s], [0.0, s, c]])


def rotation_y(angle_rad: float) -> np.ndarray:
    c, s = math.cos(angle_rad), math.sin(angle_rad)
    return np.array([[c, 0.0, s], [0.0, 1.0, 0.0], [-s, 0.0, c]])


def rotation_z(angle_rad: float) -> np.ndarray:
    c, s = math.cos(angle_rad), math.sin(angle_rad)
    return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])


def yaw_tilt_rotation(yaw_rad: float, tilt_x_rad: float = 0.0, tilt_z_rad: float = 0.0) -> np.ndarray:
    """``env_to_world`` = Rz(tilt_z) @ Rx(tilt_x) @ Ry(yaw): spin about +Y, then tilt the pole."""
    return rotation_z(tilt_z_rad) @ rotation_x(tilt_x_rad) @ rotation_y(yaw_rad)


def check_rotation(matrix: np.ndarray, atol: float = 1e-6) -> np.ndarray:
    """Return ``matrix`` as a float64 3x3 proper rotation or raise ``ValueError``."""
    m = np.asarray(matrix, dtype=np.float64)
    if m.shape != (3, 3):
        raise ValueError(f"env_to_world must be 3x3, got shape {m.shape}")
    if not np.allclose(m @ m.T, np.eye(3), atol=atol) or np.linalg.det(m) < 0:
        raise ValueError("env_to_world must be a proper rotation (orthonormal, det +1)")
    return m


# --------------------------------------------------------------------------- resampling


def sample_bilinear(image: np.ndarray, u: np.ndarray, v: np.ndarray) -> np.ndarray:
    """Bilinear lookup of an equirect ``image`` ``(H, W[, C])`` at ``(u, v)``; wraps in u, clamps in v."""
    h, w = np.shape(image)[:2]
    return bilinear(image, np.asarray(u) * w, np.asarray(v) * h, border_x="wrap", border_y="clamp")


def sample_direction(image: np.ndarray, directions: np.ndarray, env_to_world: np.ndarray | None = None) -> np.ndarray:
    """Radiance arriving from world ``directions`` for a map placed by ``env_to_world``."""
    d = np.asarray(directions, dtype=np.float64)
    if env_to_world is not None:
        d = d @ check_rotation(env_to_world)  # R^T d for row vectors
    u, v = direction_to_uv(d)
    return sample_bilinear(image, u, v)


def downsample_equirect(image: np.ndarray, factor: int) -> np.ndarray:
    """Box-downsample by an integer ``factor``, weighting by solid angle (energy preserving)."""
    img = np.asarray(image, dtype=np.float64)
    if factor == 1:
        return img
    h, w = img.shape[:2]
    if h % factor or w % factor:
        raise ValueError(f"map size {w}x{h} is not divisible by {factor}")
    omega = pixel_solid_angles(h, w)[:, None]
    weights = omega if img.ndim == 2 else omega[..., None]
    shape = (h // factor, factor, w // factor, factor) + img.shape[2:]
    num = (img * weights).reshape(shape).sum(axis=(1, 3))
    den = np.broadcast_to(weights, img.shape).reshape(shape).sum(axis=(1, 3))
    return num / np.maximum(den, 1e-300)


def halving_factor(height: int, width: int, rows: int, *, at_least: bool = False) -> int:
    """The power-of-two box factor that brings a ``height x width`` map to ``rows`` rows, as far as the size
    divides evenly: the smallest factor with at most ``rows`` rows, or (``at_least``) the largest factor that
    still leaves at least ``rows`` rows."""
    factor = 1
    while height % (factor * 2) == 0 and width % (factor * 2) == 0:
        if (height // (factor * 2) < rows) if at_least else (height // factor <= rows):
            break
        factor *= 2
    return factor


def reduce_equirect(image: np.ndarray, max_rows: int) -> np.ndarray:
    """Box-reduce a map (solid-angle weighted) by powers of two until it has at most ``max_rows`` rows."""
    img = np.asarray(image, dtype=np.float64)
    return downsample_equirect(img, halving_factor(img.shape[0], img.shape[1], max_rows))


def resample_equirect(
    image: np.ndarray, height: int, width: int, env_to_world: np.ndarray | None = None
) -> np.ndarray:
    """Resample to ``height x width``; with ``env_to_world`` the result is the map in the world frame.

    Large reductions are box-filtered first (integer factor) so that small suns keep their energy.
    """
    img = np.asarray(image, dtype=np.float64)
    img = downsample_equirect(img, halving_factor(img.shape[0], img.shape[1], height, at_least=True))
    if env_to_world is None and img.shape[:2] == (height, width):
        return img
    dirs = pixel_directions(height, width)
    return sample_direction(img, dirs, env_to_world)


# --------------------------------------------------------------------------- spherical harmonics


def sh9_basis(directions: np.ndarray) -> np.ndarray:
    """The nine real SH basis functions at unit ``directions`` ``(..., 3)`` → ``(..., 9)``.

    Order and constants: 0.282095; 0.488603 y; 0.488603 z; 0.488603 x; 1.092548 xy;
    1.092548 yz; 0.315392 (3z^2-1); 1.092548 xz; 0.546274 (x^2-y^2).
    """
    d = np.asarray(directions, dtype=np.float64)
    x, y, z = d[..., 0], d[..., 1], d[..., 2]
    return np.stack(
        [
            np.full_like(x, 0.282095),
            0.488603 * y,
            0.488603 * z,
            0.488603 * x,
            1.092548 * x * y,
            1.092548 * y * z,
            0.315392 * (3.0 * z * z - 1.0),
            1.092548 * x * z,
            0.546274 * (x * x - y * y),
        ],
        axis=-1,
    )


def project_sh9(image: np.ndarray, env_to_world: np.ndarray | None = None) -> np.ndarray:
    """Radiance SH coefficients ``c_k = ∫ L(ω) Y_k(ω) dω`` in the world frame, shape ``(9, C)``."""
    dirs, weighted = map_samples(image, env_to_world, None)
    return np.einsum("mk,mc->kc", sh9_basis(dirs), weighted)


def sh9_irradiance(coeffs: np.ndarray, normals: np.ndarray) -> np.ndarray:
    """Ramamoorthi–Hanrahan irradiance ``E(n)`` from radiance SH ``(9, C)`` at ``normals`` ``(..., 3)``."""
    c = np.asarray(coeffs, dtype=np.float64)
    factors = RH_BAND_FACTORS[SH_BAND_OF_COEFF][:, None]
    return sh9_basis(normals) @ (c * factors)


def map_samples(
    image: np.ndarray, env_to_world: np.ndarray | None = None, max_height: int | None = 128
) -> tuple[np.ndarray, np.ndarray]:
    """The map as point lights: unit world directions ``(M, 3)`` of its pixels and their radiance x solid angle
    ``(M, C)`` (:func:`pixel_radiance_sr`), after box-reducing it to at most ``max_height`` rows
    (:func:`reduce_equirect`; None: the map's own pixels); the map placed by ``env_to_world`` (identity when
    None)."""
    img = np.asarray(image, dtype=np.float64)
    img = img[..., None] if img.ndim == 2 else img
    if max_height is not None:
        img = reduce_equirect(img, max_height)
    h, w = img.shape[:2]
    dirs = pixel_directions(h, w).reshape(-1, 3)
    if env_to_world is not None:
        dirs = dirs @ check_rotation(env_to_world).T
    return dirs, pixel_radiance_sr(img)


def pixel_radiance_sr(image: np.ndarray) -> np.ndarray:
    """Radiance x solid angle (:func:`pixel_solid_angles`) of every pixel of a map ``(H, W)`` or ``(H, W, C)``:
    ``(H*W, C)`` float64 in row-major pixel order, the map as point lights (no reduction, no directions)."""
    img = np.asarray(image, dtype=np.float64)
    if img.ndim == 2:
        img = img[..., None]
    h, w = img.shape[:2]
    return (img * pixel_solid_angles(h, w)[:, None, None]).reshape(h * w, img.shape[2])


def irradiance_direct(
    image: np.ndarray,
    normals: np.ndarray,
    env_to_world: np.ndarray | None = None,
    max_height: int = 128,
) -> np.ndarray:
    """Irradiance ``E(n) = ∫ L(ω) max(0, n·ω) dω`` by direct summation over map pixels.

    The map is box-reduced to at most ``max_height`` rows first (exact for the cosine
    lobe up to the reduced pixel size). ``normals`` ``(..., 3)`` → ``(..., C)``.
    """
    dirs, radiance = map_samples(image, env_to_world, max_height)
    n = np.asarray(normals, dtype=np.float64)
    flat = n.reshape(-1, 3)
    out = np.empty((flat.shape[0], radiance.shape[1]))
    step = 4096
    for start in range(0, flat.shape[0], step):
        cos = flat[start : start + step] @ dirs.T
        np.maximum(cos, 0.0, out=cos)  # in place: np.clip is several times slower here
        out[start : start + step] = cos @ radiance
    return out.reshape(n.shape[:-1] + (radiance.shape[1],))


def luminance(rgb: np.ndarray) -> np.ndarray:
    """Rec.709 relative luminance of linear RGB ``(..., 3)``."""
    rgb = np.asarray(rgb)
    return rgb[..., 0] * 0.2126 + rgb[..., 1] * 0.7152 + rgb[..., 2] * 0.0722
