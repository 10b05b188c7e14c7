"""Light rig and HDRI → light weights: energy, exactness, equivariance, parity with the official cells."""

from __future__ import annotations

import itertools
import json
import math
from pathlib import Path

import numpy as np
import pytest

from datagen.olat import weights as W
from datagen.olat.rig import LightRig, fibonacci_dome, fit_sphere_center
from hdri.sphere import irradiance_direct, pixel_directions, pixel_solid_angles, rotation_y, yaw_tilt_rotation

FIXTURES = Path(__file__).resolve().parents[1].parent / "shared" / "fixtures" / "faceolat"


def _real_positions() -> np.ndarray:
    f = FIXTURES / "light_pattern_metadata.json"
    if not f.is_file():
        pytest.skip(f"real FaceOLAT light files not found in {FIXTURES}")
    return np.asarray(json.loads(f.read_text())["light_positions"], dtype=np.float64)


def _env(h=64, seed=0):
    rng = np.random.default_rng(np.random.SeedSequence([seed, 99]))
    return rng.gamma(0.5, 1.0, size=(h, 2 * h, 3))


def test_sphere_fit_and_directions():
    rng = np.random.default_rng(np.random.SeedSequence([1, 2]))
    d = rng.normal(size=(50, 3))
    d /= np.linalg.norm(d, axis=1, keepdims=True)
    c, r = fit_sphere_center(d * 1234.0 + [10.0, -20.0, 30.0])
    np.testing.assert_allclose(c, [10, -20, 30], atol=1e-8)
    assert r == pytest.approx(1234.0, rel=1e-12)
    rig = LightRig.from_positions(_real_positions())
    dist = np.linalg.norm(rig.positions_mm - rig.center_mm, axis=1)
    assert dist.std() < 0.01 * dist.mean()  # the real rig is a sphere (residual ~3 mm of 1707 mm)
    np.testing.assert_allclose(np.linalg.norm(rig.directions_world, axis=1), 1.0)
    flipped = LightRig.from_positions(rig.positions_mm, rig_to_world=np.diag([-1.0, 1, 1]))
    np.testing.assert_allclose(flipped.directions_world[:, 0], -rig.directions_world[:, 0])


def test_constant_environment_energy_and_cell_areas():
    dirs = LightRig.from_positions(_real_positions()).directions_world
    h, w = 128, 256
    omega = pixel_solid_angles(h, w)
    for basis in W.BASES:
        wt = W.light_weights(np.ones((h, w, 3)), dirs, basis=basis)
        assert wt.sum(axis=0) == pytest.approx(np.full(3, omega.sum() * w), rel=1e-12)
        assert abs(omega.sum() * w - 4 * math.pi) < 4 * math.pi * 1e-4
    # nearest: each weight is the solid angle of that light's Voronoi cell (independent brute force)
    cells = W.nearest_light_bruteforce(pixel_directions(h, w).reshape(-1, 3), dirs)
    expect = np.bincount(cells, weights=np.repeat(omega, w), minlength=len(dirs))
    np.testing.assert_allclose(W.cell_solid_angles(h, w, dirs), expect, rtol=1e-12, atol=1e-15)


def test_fast_cells_equal_bruteforce_under_rotation():
    dirs = LightRig.from_positions(_real_positions()).directions_world
    cases = [yaw_tilt_rotation(0.3, 0.2, -0.1), yaw_tilt_rotation(2.1, -0.4, 0.3), rotation_y(1.234), rotation_y(-2.9)]
    for k, r in enumerate(cases):  # the last two take the pure-yaw path (no per-pixel trigonometry)
        for h in (256, 90):
            fast = W.cell_index(h, 2 * h, dirs, r)
            brute = W.nearest_light_bruteforce(pixel_directions(h, 2 * h).reshape(-1, 3) @ r.T, dirs)
            assert np.array_equal(fast.ravel(), brute), (k, h)


def test_cube_table_cells_equal_bruteforce_on_face_edges_and_corners():
    """The general path's cube-map table (no trigonometry) against the float64 argmax, on random directions and on
    the directions where a face, its cells or its neighbour's meet (|x| = |y|, cube corners, cell edges)."""
    dirs = W._unit(LightRig.from_positions(_real_positions()).directions_world)
    rng = np.random.default_rng(np.random.SeedSequence([21, 6]))
    d = rng.normal(size=(60000, 3))
    edge = rng.normal(size=(20000, 3))
    edge[:, 1] = np.abs(edge[:, 0]) * np.sign(edge[:, 1])  # on the x/y face edge
    corner = np.array(list(itertools.product((-1.0, 1.0), repeat=3)))
    u = np.repeat(np.linspace(-1.0, 1.0, W.CUBE_FACE + 1), 8)  # on cell edges of the +z face
    cell_edge = np.stack([u, rng.uniform(-1, 1, u.size), np.ones_like(u)], axis=1)
    d = np.concatenate([d, edge, corner, cell_edge])
    d /= np.linalg.norm(d, axis=1, keepdims=True)
    assert np.array_equal(W.nearest_light(d, dirs), W.nearest_light_bruteforce(d, dirs))


def test_a_re_test_over_fewer_candidates_gives_the_same_dot_product_bits():
    """``_lut_lookup`` re-tests a pixel against its cell's contenders only: ``einsum`` over the first k candidates
    gives each dot product the bits it has over all of them (so the first maximum is the same)."""
    rng = np.random.default_rng(np.random.SeedSequence([21, 7]))
    d = rng.normal(size=(5000, 3))
    ld = W._unit(rng.normal(size=(50, 3)))
    cand = rng.integers(0, 50, size=(5000, W.LUT_CANDIDATES))
    full = np.einsum("uj,ukj->uk", d, ld[cand])
    for k in range(1, W.LUT_CANDIDATES):
        assert np.array_equal(np.einsum("uj,ukj->uk", d, ld[cand[:, :k]]), full[:, :k]), k


def test_rotation_equivariance():
    """Rotating the env by R (env_to_world) equals rotating the light directions by R^T."""
    dirs = fibonacci_dome(120)
    dirs = (dirs - dirs.mean(0)) / np.linalg.norm(dirs - dirs.mean(0), axis=1, keepdims=True)
    env = _env(64)
    r = yaw_tilt_rotation(0.7, 0.3, 0.2)
    for basis in W.BASES:
        a = W.light_weights(env, dirs, r, basis=basis)
        b = W.light_weights(env, dirs @ r, None, basis=basis)  # rows: R^T l_i
        np.testing.assert_allclose(a, b, rtol=1e-9, atol=1e-12)
        c = W.light_weights(env, dirs, None, basis=basis)
        assert not np.allclose(a, c, rtol=1e-3)  # the rotation does matter


def test_bad_lights_keep_energy():
    dirs = fibonacci_dome(80)
    dirs = (dirs - [600, 1550, 540]) / 1700.0
    valid = np.ones(80, bool)
    valid[[3, 40]] = False
    env = _env(32, seed=3)
    for basis in W.BASES:
        full = W.light_weights(env, dirs, basis=basis)
        part = W.light_weights(env, dirs, basis=basis, valid=valid)
        assert np.all(part[~valid] == 0)
        np.testing.assert_allclose(part.sum(0), full.sum(0), rtol=1e-12)
        if basis == "nearest":  # a removed light's cell only ever goes to other lights
            assert np.all(part[valid] >= full[valid] - 1e-15)
            assert np.any(part[valid] > full[valid] + 1e-6)


def _official():
    from manifests.imageio import read_exr

    f = FIXTURES / "voronoi_indices.exr"
    if not f.is_file():
        pytest.skip(f"official cell map not found in {FIXTURES}")
    return read_exr(f)


def test_official_cell_map_parity_and_agreement():
    """Given cell map → exactly the official sinθ-weighted cell sums; our nearest cells vs the official ones."""
    cm = _official()
    h, w = cm.shape
    pos = _real_positions()
    env = _env(h // 2, seed=5).repeat(2, axis=0).repeat(2, axis=1)  # (512, 1024, 3)
    wt = W.light_weights(env, LightRig.from_positions(pos).directions_world, cell_map=cm)
    # the official script: per cell, the sum of L·sinθ over its pixels (our weights add the constant dθ·dφ)
    theta = (np.arange(h) + 0.5) / h * math.pi
    idx = cm.astype(np.int64).ravel()
    official = np.stack([np.bincount(idx, (env[..., c] * np.sin(theta)[:, None]).ravel(), 331) for c in range(3)], 1)
    np.testing.assert_allclose(wt, official * (math.pi / h) * (2 * math.pi / w), rtol=1e-10)
    # Orientation: among the 48 signed axis permutations, which maps the rig frame onto the official lat-long?
    ch, cw = 64, 128
    small = cm[h // ch // 2 :: h // ch, w // cw // 2 :: w // cw]  # nearest-pixel subsample
    small_dirs = pixel_directions(ch, cw).reshape(-1, 3)
    scores = {}
    for perm in itertools.permutations(range(3)):
        for signs in itertools.product((1.0, -1.0), repeat=3):
            m = np.zeros((3, 3))
            m[np.arange(3), perm] = signs
            d = LightRig.from_positions(pos, rig_to_world=m).directions_world
            cells = W.nearest_light_bruteforce(small_dirs, d).reshape(ch, cw)
            scores[(perm, signs)] = W.cell_agreement(cells, small)
    best = max(scores, key=scores.get)
    assert best == ((0, 1, 2), (-1.0, 1.0, 1.0))  # x mirrored: the official map's longitude runs the other way
    ranked = sorted(scores.values())
    assert ranked[-1] > 0.6 > 0.1 > ranked[-2]
    # Full resolution, mirrored x: sphere-fit centre vs a centre fitted to the official cells.
    m = np.diag([-1.0, 1.0, 1.0])
    ours = W.cell_index(h, w, LightRig.from_positions(pos, rig_to_world=m).directions_world)
    agree_fit = W.cell_agreement(ours, cm)
    centre = W.fit_centre_to_cells(pos, cm, m)
    agree_cells = W.cell_agreement(W.cell_index(h, w, LightRig.from_positions(pos, centre, m).directions_world), cm)
    print(f"\nofficial cell parity (solid-angle fraction, same light): sphere-fit centre {agree_fit:.4f}, "
          f"cell-fitted centre {agree_cells:.4f} (centre {np.round(centre, 1).tolist()} mm)")
    assert 0.6 < agree_fit < agree_cells
    assert agree_cells > 0.85


def test_smooth_basis_is_continuous_and_closer_than_nearest():
    """A small bright spot moving in yaw: nearest weights jump between cells, the smooth basis does not."""
    from datagen.olat.synth import analytic_sphere_normals

    dirs = LightRig.from_positions(fibonacci_dome()).directions_world
    n, mask = analytic_sphere_normals(16)
    normals = n[mask]
    d = pixel_directions(128, 256)
    spot = np.array([0.0, math.sin(0.35), math.cos(0.35)])
    env = np.exp((d @ spot - 1.0) / 0.0015)[..., None]
    res = {}
    for basis in W.BASES:
        vals, errs = [], []
        for a in np.radians(np.arange(0.0, 20.0, 0.5)):
            r = rotation_y(a)
            w = W.light_weights(env, dirs, r, basis=basis)[:, 0]
            e = np.clip(normals @ dirs.T, 0, None) @ w
            truth = irradiance_direct(env, normals, r, max_height=128)[:, 0]
            vals.append(e)
            errs.append(np.abs(e - truth).mean() / truth.mean())
        vals = np.asarray(vals)
        res[basis] = (np.abs(np.diff(vals, axis=0)).max() / vals.mean(), float(np.mean(errs)))
    print(f"\nmax step per 0.5° / mean error: nearest {res['nearest']}, smooth {res['smooth']}")
    assert res["smooth"][0] < 0.5 * res["nearest"][0]
    assert res["smooth"][1] < res["nearest"][1]


def test_given_cell_map_follows_rotation():
    """A given cell map is looked up at each pixel's world direction: with our own cells it reproduces them."""
    dirs = LightRig.from_positions(fibonacci_dome()).directions_world
    own = W.cell_index(256, 512, dirs)
    r = yaw_tilt_rotation(0.8, 0.3)
    via_map = W.cell_map_index(own.astype(np.float32), 128, 256, r)
    direct = W.cell_index(128, 256, dirs, r)
    assert W.cell_agreement(via_map, direct) > 0.97  # differs only within a map pixel of cell boundaries
    assert np.array_equal(W.cell_map_index(own, 256, 512), own)  # identity, same size: used as is
    with pytest.raises(ValueError, match="integer light indices"):
        W.cell_map_index(own + 0.5, 256, 512)


def test_yaw_batches_are_column_shifts_and_equal_the_general_path():
    """Yaw rotations by whole map columns take the prefix-sum path; it must equal the per-rotation cells
    (independent LUT + exact re-test path) for nearest cells, a given cell map and bad lights alike."""
    dirs = fibonacci_dome(90)
    dirs = (dirs - [600, 1550, 540]) / 1700.0
    env = _env(48, seed=5)
    w = env.shape[1]
    rots = np.stack([rotation_y(2 * math.pi * k / 24) for k in range(24)] + [rotation_y(0.123)])  # last: not a shift
    assert W._yaw_column_shift(rots[5], w) == 20 and W._yaw_column_shift(rots[-1], w) is None
    valid = np.ones(90, bool)
    valid[[7, 50]] = False
    cell_map = W.cell_index(48, w, dirs, yaw_tilt_rotation(0.4, 0.2, 0.1))  # some other given cell map
    for kwargs in ({}, {"valid": valid}, {"cell_map": cell_map}):
        batch = W.light_weights_batch(env, dirs, rots, **kwargs)
        for k in (0, 1, 5, 17, 23, 24):
            ref = W.light_weights(env, dirs, rots[k], **kwargs)
            np.testing.assert_allclose(batch[k], ref, rtol=1e-9, atol=1e-12)
        assert not np.allclose(batch[1], batch[2], rtol=1e-3)


def test_cell_agreement_and_centroids_equal_the_hand_written_solid_angle_sums():
    """``cell_agreement`` and ``cell_centroid_directions`` through ``hdri.sphere.pixel_radiance_sr`` equal the sums
    they wrote by hand before (radiance x the row's solid angle), and are what they claim: agreement 1 for equal
    maps, the agreeing share of 4 pi for a half-changed one, and the centroid of a whole-sphere cell at the origin."""
    h, w = 48, 96
    rng = np.random.default_rng(np.random.SeedSequence([21, 4]))
    dirs = W._unit(rng.normal(size=(40, 3)))
    a = W.cell_index(h, w, dirs)
    b = np.where(rng.random((h, w)) < 0.3, rng.integers(0, 40, (h, w)), a)
    omega = pixel_solid_angles(h, w)[:, None]
    old = float(((a == b) * omega).sum() / (omega.sum() * w))
    assert W.cell_agreement(a, b) == pytest.approx(old, rel=1e-13, abs=0)
    assert W.cell_agreement(a, a) == pytest.approx(1.0, rel=1e-13)
    top = np.arange(h)[:, None] < h // 2  # the northern hemisphere differs: agreement is the southern share
    assert W.cell_agreement(a, np.where(top, -1, a)) == pytest.approx(0.5, abs=1e-12)
    d = pixel_directions(h, w).reshape(-1, 3) * np.repeat(pixel_solid_angles(h, w), w)[:, None]
    acc = np.stack([np.bincount(a.ravel(), d[:, k], 40) for k in range(3)], axis=1)
    np.testing.assert_array_equal(W.cell_centroid_directions(a, 40), W._unit(acc))
    cos = np.einsum("nk,nk->n", W.cell_centroid_directions(a, 40), dirs)
    assert cos.min() > 0.9  # each cell's centroid lies near its light


def test_exact_ties_go_to_the_lowest_light_index_as_in_the_brute_force():
    """A symmetric rig whose dot products tie exactly in float64: the cube's 8 corners (entries ±1 over one norm),
    at directions on its mirror planes (a zero component: the corners that differ in its sign tie, d·l the same
    bits), seen through rotations with entries 0 and ±1 (the cube's symmetries: they permute and flip components
    exactly). The brute force's argmax takes the lowest of the tied lights; so must the table's re-test. In this
    order the corner on a plane's + side comes later, and it wins at the centre of the cell the plane's directions
    fall in (a zero component is on a cell edge, looked up on its + side): the table's first candidate."""
    ld = W._unit(np.array(list(itertools.product((-1.0, 1.0), repeat=3))))
    rng = np.random.default_rng(np.random.SeedSequence([21, 8]))
    d = rng.normal(size=(3000, 3))
    d[np.arange(2000), rng.integers(0, 3, 2000)] = 0.0  # on a coordinate plane: two corners tie
    d[2000:2500, :2] = 0.0  # on an axis: four corners tie
    d /= np.linalg.norm(d, axis=1, keepdims=True)
    symmetries = [np.eye(3), np.eye(3)[[2, 0, 1]], np.diag([1.0, -1.0, -1.0]) @ np.eye(3)[[1, 0, 2]]]
    tied = 0
    for r in symmetries:
        world = d @ r.T
        dots = world @ ld.T
        tied += int(((dots == dots.max(axis=1, keepdims=True)).sum(axis=1) > 1).sum())
        assert np.array_equal(W.nearest_light(world, ld), W.nearest_light_bruteforce(world, ld))
    assert tied == 3 * 2500  # every direction on a plane or an axis is a tie (corners differ there in its sign)


def test_a_rig_of_fewer_lights_than_the_tables_candidate_slots_gets_exact_cells():
    """Fewer lights than ``LUT_CANDIDATES`` (a small rig, or a rig with most lights bad): the tables are built
    (taking the top 8 of 6 lights failed) and the cells equal the brute force's."""
    rng = np.random.default_rng(np.random.SeedSequence([21, 10]))
    d = W._unit(rng.normal(size=(20000, 3)))
    octahedron = np.concatenate([np.eye(3), -np.eye(3)])
    assert np.array_equal(W.nearest_light(d, octahedron), W.nearest_light_bruteforce(d, octahedron))
    dirs = fibonacci_dome(60)
    valid = np.zeros(60, bool)
    valid[[3, 17, 30, 44, 59]] = True
    cells = W.cell_index(32, 64, dirs, valid=valid)  # the pure-yaw path's equirect table, over the 5 valid lights
    nearest_valid = W.nearest_light_bruteforce(pixel_directions(32, 64).reshape(-1, 3), W._unit(dirs[valid]))
    brute = np.flatnonzero(valid)[nearest_valid]
    assert np.array_equal(cells.ravel(), brute)
