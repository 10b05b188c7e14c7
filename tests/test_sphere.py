"""Conventions and sphere math against closed forms."""

from __future__ import annotations

import math

import numpy as np
import pytest

from hdri import sphere


def test_named_directions_of_the_convention():
    d = sphere.uv_to_direction(np.array([0.5, 0.25, 0.75, 0.0]), np.array([0.5, 0.5, 0.5, 0.5]))
    np.testing.assert_allclose(d[0], [0, 0, 1], atol=1e-12)  # u=0.5 is +Z
    np.testing.assert_allclose(d[1], [1, 0, 0], atol=1e-12)  # u=0.25 is +X
    np.testing.assert_allclose(d[2], [-1, 0, 0], atol=1e-12)
    np.testing.assert_allclose(d[3], [0, 0, -1], atol=1e-12)
    top = sphere.pixel_directions(64, 128)[0]
    assert np.all(top[:, 1] > 0.99)  # the top row is +Y


@pytest.mark.parametrize("h,w", [(8, 16), (64, 128), (512, 1024)])
def test_solid_angles_sum_to_4pi(h, w):
    total = sphere.pixel_solid_angles(h, w).sum() * w
    assert abs(total - 4 * math.pi) < 4 * math.pi * 2.0 / h**2


def test_one_bright_pixel_comes_out_at_its_direction():
    h, w = 64, 128
    j, i = 20, 77
    img = np.zeros((h, w, 3))
    img[j, i] = 1000.0
    u, v = (i + 0.5) / w, (j + 0.5) / h
    phi, theta = 2 * math.pi * u, math.pi * v
    expected = np.array([math.sin(theta) * math.sin(phi), math.cos(theta), -math.sin(theta) * math.cos(phi)])
    # first-order SH of a delta is proportional to its direction: (c_y, c_z, c_x) / 0.488603
    c = sphere.project_sh9(img)[:, 0]
    got = np.array([c[3], c[1], c[2]])
    np.testing.assert_allclose(got / np.linalg.norm(got), expected, atol=1e-9)
    # and irradiance from it is L·Ω·max(0, n·d)
    omega = sphere.pixel_solid_angles(h, w)[j]
    e = sphere.irradiance_direct(img, expected[None, :])[0, 0]
    assert e == pytest.approx(1000.0 * omega, rel=1e-9)
    # the inverse mapping returns the pixel centre
    uu, vv = sphere.direction_to_uv(expected)
    assert (uu, vv) == pytest.approx((u, v), abs=1e-12)


def test_sh_projection_of_analytic_maps():
    h, w = 256, 512
    dirs = sphere.pixel_directions(h, w)
    basis = sphere.sh9_basis(dirs)
    # constant map: only c0 = 0.282095 * 4π
    c = sphere.project_sh9(np.ones((h, w)))[:, 0]
    assert c[0] == pytest.approx(0.282095 * 4 * math.pi, rel=1e-4)
    assert np.abs(c[1:]).max() < 1e-4
    # each basis function projects onto itself with norm 1 (orthonormality of the table's constants)
    for k in range(9):
        ck = sphere.project_sh9(basis[..., k])[:, 0]
        expected = np.zeros(9)
        expected[k] = 1.0
        np.testing.assert_allclose(ck, expected, atol=2e-4)


def test_rh_irradiance_matches_closed_form_and_direct_sum():
    # L = a + b·z has E(n) = π a + (2π/3) b n_z exactly, and SH order 1 represents it exactly.
    h, w = 128, 256
    a, b = 1.5, 0.75
    img = a + b * sphere.pixel_directions(h, w)[..., 2]
    normals = sphere.pixel_directions(9, 18).reshape(-1, 3)
    closed = math.pi * a + 2 * math.pi / 3 * b * normals[:, 2]
    e_sh = sphere.sh9_irradiance(sphere.project_sh9(img), normals)[:, 0]
    e_direct = sphere.irradiance_direct(img, normals)[:, 0]
    np.testing.assert_allclose(e_sh, closed, rtol=1e-3)
    np.testing.assert_allclose(e_direct, closed, rtol=1e-3)


def test_rotation_of_sh_equals_sh_of_rotated_map():
    rng = np.random.default_rng(np.random.SeedSequence([3]))
    h, w = 128, 256
    dirs = sphere.pixel_directions(h, w)
    lobe = np.array([0.3, 0.5, 0.81])
    lobe /= np.linalg.norm(lobe)
    img = np.exp(8 * (dirs @ lobe - 1))[..., None] * np.array([1.0, 0.6, 0.2]) + 0.05
    r = sphere.yaw_tilt_rotation(*rng.uniform(-1, 1, 3))
    world_map = sphere.resample_equirect(img, h, w, env_to_world=r)
    np.testing.assert_allclose(sphere.project_sh9(img, env_to_world=r), sphere.project_sh9(world_map), atol=2e-3)
    # and the world map really is the map seen through R: world direction R·d sees L(d)
    d = dirs[40, 60]
    assert sphere.sample_direction(world_map, (r @ d)[None])[0] == pytest.approx(img[40, 60], rel=0.05)


def test_downsample_preserves_power():
    rng = np.random.default_rng(np.random.SeedSequence([1]))
    img = rng.gamma(0.3, 2.0, size=(64, 128, 3))
    omega = sphere.pixel_solid_angles(64, 128)[:, None, None]
    small = sphere.downsample_equirect(img, 4)
    omega_s = sphere.pixel_solid_angles(16, 32)[:, None, None]
    # exact up to the convention's midpoint solid angles
    np.testing.assert_allclose((small * omega_s).sum((0, 1)), (img * omega).sum((0, 1)), rtol=2e-3)


def test_check_rotation_rejects_reflections():
    with pytest.raises(ValueError):
        sphere.check_rotation(np.diag([1.0, 1.0, -1.0]))
    with pytest.raises(ValueError):
        sphere.check_rotation(np.eye(4))


def test_halving_factor_matches_its_definition():
    from hdri.sphere import halving_factor

    def powers(h, w):
        f = 1
        while h % f == 0 and w % f == 0:
            yield f
            f *= 2

    for h in (1, 3, 8, 12, 64, 96, 512, 1000, 1024):
        w = 2 * h
        for rows in (1, 2, 5, 16, 64, 100, 2000):
            ok = list(powers(h, w))
            at_most = [f for f in ok if h // f <= rows]
            assert halving_factor(h, w, rows) == (min(at_most) if at_most else max(ok))
            at_least = [f for f in ok if h // f >= rows]
            assert halving_factor(h, w, rows, at_least=True) == (max(at_least) if at_least else 1)
