"""Procedural synthetic heads: determinism, head shape, anatomy of the landmarks, maps and the skin mask."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from renderers.mesh import sample_texture, vertex_tangents
from renderers.scan import landmark_vertex_ids, load_scan
from renderers.synth_scan import BROW_HALF_HEIGHT_M, synth_head, write_synth_heads

TEX = 128  # small textures keep the tests fast; geometry is independent of the texture size


@pytest.fixture(scope="module")
def head():
    return synth_head(0, texture_size_px=TEX)


@pytest.fixture(scope="module")
def heads():
    return [synth_head(s, texture_size_px=TEX) for s in (1, 2, 3)]


def test_deterministic_per_seed_and_different_across_seeds(head, heads) -> None:
    again = synth_head(0, texture_size_px=TEX)
    np.testing.assert_array_equal(again.vertices_m, head.vertices_m)
    np.testing.assert_array_equal(again.diffuse_albedo, head.diffuse_albedo)
    np.testing.assert_array_equal(again.normal_map, head.normal_map)
    np.testing.assert_array_equal(again.landmarks68_vertex_ids, head.landmarks68_vertex_ids)
    for other in heads:
        assert other.vertices_m.shape == head.vertices_m.shape  # same topology ...
        assert np.max(np.abs(other.vertices_m - head.vertices_m)) > 1e-3  # ... different shape (> 1 mm)
        assert np.max(np.abs(other.diffuse_albedo.mean((0, 1)) - head.diffuse_albedo.mean((0, 1)))) > 1e-3


def test_head_shaped_not_a_sphere(head, heads) -> None:
    for s in [head, *heads]:
        v = s.vertices_m
        size = v.max(0) - v.min(0)
        assert 0.13 < size[0] < 0.19 and 0.20 < size[1] < 0.27  # ~16 cm wide, ~23 cm tall
        assert size[1] / size[0] > 1.25  # taller than wide
        assert np.linalg.norm(v.mean(0)) < 0.03  # centred near the origin
        r = np.linalg.norm(v - v.mean(0), axis=1)
        assert r.std() / r.mean() > 0.08  # far from constant radius
        assert v[:, 2].max() > -v[:, 2].min() + 0.01  # the nose makes the front stick out further than the back
        assert 10_000 <= s.faces.shape[0] <= 40_000


def test_watertight_and_outward_normals(head) -> None:
    # every edge of the source-vertex mesh is shared by exactly two faces (closed surface)
    f = head.source_vertex_ids[head.faces]
    edges = np.sort(np.concatenate([f[:, [0, 1]], f[:, [1, 2]], f[:, [2, 0]]]), axis=1)
    _, counts = np.unique(edges, axis=0, return_counts=True)
    assert np.all(counts == 2)
    v = head.vertices_m
    c = v.mean(0)
    assert np.mean(np.sum(head.vertex_normals * (v - c), axis=1)) > 0
    # geometric face normals agree with the winding: signed volume is positive (divergence theorem)
    p0, p1, p2 = v[head.faces[:, 0]], v[head.faces[:, 1]], v[head.faces[:, 2]]
    volume = np.sum(np.einsum("ij,ij->i", p0, np.cross(p1, p2))) / 6.0
    box = np.prod(v.max(0) - v.min(0))
    assert 0.3 * box < volume < 0.7 * box  # an ellipsoid fills π/6 ≈ 0.52 of its box


def test_landmark_anatomy(head, heads) -> None:
    for s in [head, *heads]:
        lm = s.landmarks68_m
        assert lm.shape == (68, 3)
        assert int(np.argmax(lm[:, 2])) == 30  # nose tip is the most forward landmark
        assert lm[30, 2] == pytest.approx(s.vertices_m[:, 2].max())  # ... and the most +Z point of the mesh
        eyes_y = lm[36:48, 1].mean()
        assert eyes_y > lm[30, 1] > lm[48:68, 1].mean() > lm[8, 1]  # eyes above nose above mouth above chin
        assert lm[17:27, 1].mean() > eyes_y  # brows above eyes
        # iBUG 0-16 and 36 are on the subject's right (−x), mirrored by 16 and 45
        assert lm[36, 0] < 0 < lm[45, 0] and lm[0, 0] < 0 < lm[16, 0]
        # mirrored targets; z on the triangles, whose diagonals are not mirror images: within 0.3 mm
        for a, b in ((36, 45), (39, 42), (0, 16), (48, 54), (17, 26), (31, 35)):
            np.testing.assert_allclose(lm[a, :2] * [-1, 1], lm[b, :2], atol=1e-9)
            assert abs(lm[a, 2] - lm[b, 2]) < 3e-4
        assert abs(lm[8, 0]) < 1e-9 and abs(lm[27, 0]) < 1e-9  # chin and bridge on the midline
        assert np.all(np.diff(lm[27:31, 1]) < 0)  # nose bridge runs down to the tip
        ids = landmark_vertex_ids(s)
        assert np.all(s.vertex_normals[ids, 2] > 0.0)  # all face a frontal camera
        # distinct vertices, except that a closed mouth's inner lips meet (61/67, 62/66, 63/65 may coincide)
        assert len(set(ids[:65].tolist())) == 65
        assert set(ids[65:].tolist()) - set(ids[61:64].tolist()) <= set(ids[65:].tolist()) - set(ids[:65].tolist())


def test_skin_mask_excludes_lips_eyes_and_brows(head, heads) -> None:
    for s in [head, *heads]:
        ids = landmark_vertex_ids(s)
        m = sample_texture(s.skin_mask, s.uvs[ids])
        assert np.all(m[36:48] < 0.05), m[36:48]  # eyes
        assert np.all(m[48:68] < 0.05), m[48:68]  # lips
        assert np.all(m[17:27] < 0.05), m[17:27]  # brows
        assert np.all(m[0:17] > 0.95), m[0:17]  # jaw line is skin
        cheek = 0.5 * (s.landmarks68_m[2] + s.landmarks68_m[31])  # between jaw and nose base
        near = np.argmin(np.linalg.norm(s.vertices_m - cheek, axis=1) + 1.0 * (s.vertices_m[:, 2] < 0))
        assert sample_texture(s.skin_mask, s.uvs[near : near + 1])[0] > 0.95


def _frontal_uvs(s, xy: np.ndarray) -> np.ndarray:
    """UVs of the front surface at (x, y) (where a ray along −Z meets it)."""
    from renderers.scan import SurfacePoints
    from renderers.synth_scan import frontal_surface

    fid, w = frontal_surface(s.vertices_m, s.faces, np.asarray(xy, np.float64))
    assert np.all(fid >= 0)
    return SurfacePoints(fid, w).interpolate(s.uvs, s.faces)


def test_maps_are_plausible(head) -> None:
    d, sp, n = head.diffuse_albedo, head.specular_albedo, head.normal_map
    lm_uv = head.landmarks68_surface.interpolate(head.uvs, head.faces)  # the texture at the landmarks themselves
    skin = sample_texture(d, lm_uv[0:17]).mean(0)
    lips = sample_texture(d, lm_uv[[50, 52, 57]]).mean(0)
    # brow landmarks lie on the band's upper contour (iBUG): sample the band half its height below them
    brow = sample_texture(d, _frontal_uvs(head, head.landmarks68_m[[19, 24], :2] - [0.0, BROW_HALF_HEIGHT_M])).mean(0)
    assert skin[0] > skin[1] > skin[2] > 0.02 and skin[0] < 0.7  # skin-like: red > green > blue, not white
    assert lips[0] / lips[1] > 1.15 * skin[0] / skin[1]  # lips are redder than skin
    assert brow.mean() < 0.6 * skin.mean()  # brows are dark
    assert np.all(d >= 0) and np.all(d <= 1) and np.all(sp >= 0) and np.all(sp <= 1)
    assert sample_texture(sp, lm_uv[[50, 57]]).mean() < sample_texture(sp, lm_uv[[29]]).mean()
    # normal map: unit length, mostly up, with pore-scale detail (non-zero tilt on the skin)
    np.testing.assert_allclose(np.linalg.norm(n, axis=2), 1.0, atol=1e-5)
    assert n[..., 2].min() > 0.5
    tilt = np.degrees(np.arccos(np.clip(n[..., 2], -1, 1)))
    assert tilt.mean() > 0.3
    # the spatial detail is high-frequency: neighbouring texels differ more than a blurred map would
    assert np.std(np.diff(n[..., 0], axis=1)) > 1e-3
    # albedo has low-frequency variation over the face as well
    face = d[TEX // 4 : 3 * TEX // 4, 3 * TEX // 8 : 5 * TEX // 8, 1]
    assert face.std() / face.mean() > 0.02


def test_normal_map_is_consistent_with_tangent_frame(head) -> None:
    # the tangent frame the backends use (T along +u, B = N × T along +v) is right-handed and outward
    t = vertex_tangents(head.vertices_m, head.faces, head.uvs, head.vertex_normals)
    ids = landmark_vertex_ids(head)
    b = np.cross(head.vertex_normals[ids], t[ids])
    assert np.all(t[ids, 0] > 0.3)  # +u runs toward +x on the face
    assert np.all(np.delete(b[:, 1], 8) > 0.3)  # +v runs up (less so where the jaw and nose base face down) ...
    assert b[8, 1] > 0.2  # ... and least on the chin (8), which faces down by about 70°
    assert np.all(np.einsum("ij,ij->i", np.cross(t[ids], b), head.vertex_normals[ids]) > 0.99)  # right-handed


def test_written_head_loads_back(tmp_path: Path, head) -> None:
    (folder,) = write_synth_heads(tmp_path, seed=0, count=1, texture_size_px=TEX)
    s = load_scan(folder)
    np.testing.assert_allclose(s.vertices_m, head.vertices_m, atol=1e-8)
    np.testing.assert_array_equal(s.faces, head.faces)
    np.testing.assert_array_equal(s.landmarks68_vertex_ids, head.landmarks68_vertex_ids)
    np.testing.assert_allclose(s.vertex_normals, head.vertex_normals, atol=1e-6)
    np.testing.assert_allclose(s.skin_mask, head.skin_mask, atol=0.51 / 255)
    assert s.scan_id == "synth_head_0000" and s.licence == "CC0-1.0"


def test_paper_layout_of_a_head_loads_upright(tmp_path: Path, head) -> None:
    from renderers.exchange.obj import read_obj
    from renderers.scan import write_paper_layout

    write_paper_layout(head, tmp_path / "paper", units_per_metre=1000.0)  # millimetres, rotated 180° about x
    stored = read_obj(tmp_path / "paper" / "final_hack_aligned.obj").positions
    assert stored[:, 2].min() < -100.0 and stored[:, 1].max() < -stored[:, 1].min() + 20  # stored face-down, mm
    s = load_scan(tmp_path / "paper")
    np.testing.assert_allclose(s.vertices_m, head.vertices_m, atol=1e-8)
    assert int(np.argmax(s.vertices_m[:, 2])) in set(np.flatnonzero(s.source_vertex_ids == s.landmarks68_vertex_ids[30]))
    assert s.landmarks68_m[36:48, 1].mean() > s.landmarks68_m[48:68, 1].mean()  # eyes above mouth: +Y is up


def test_cli_writes_consecutive_seeds(tmp_path: Path, heads) -> None:
    import argparse

    from renderers import scan_cli

    parser = argparse.ArgumentParser(prog="datagen")
    scan_cli.register(parser.add_subparsers())
    args = parser.parse_args(["scan", "synth", "--out", str(tmp_path), "--seed", "1", "--count", "2",
                              "--texture-size", str(TEX)])
    assert args.func(args) == 0
    assert sorted(p.name for p in tmp_path.iterdir()) == ["synth_head_0001", "synth_head_0002"]
    second = load_scan(tmp_path / "synth_head_0002")
    np.testing.assert_allclose(second.vertices_m, heads[1].vertices_m, atol=1e-8)  # = synth_head(2)
    args = parser.parse_args(["scan", "check", str(tmp_path / "synth_head_0001")])
    assert args.func(args) == 0


def test_landmarks_are_the_targets_on_the_triangles_not_snapped(head) -> None:
    from renderers.synth_scan import head_params, landmark_targets, landmarks_on_surface

    p = head_params(0)
    lm, sp, ids = head.landmarks68_m, head.landmarks68_surface, landmark_vertex_ids(head)
    assert sp is not None
    # every landmark but the nose tip (a vertex by definition) is its designed (x, y) target, on its triangle
    targets = landmark_targets(p)
    others = np.r_[0:30, 31:68]
    np.testing.assert_allclose(lm[others, :2], targets[others], atol=1e-12)
    tri = head.vertices_m[head.faces[sp.face_ids]]
    normal = np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0])
    assert np.all(normal[:, 2] > 0)  # front-facing triangles
    assert np.all(np.abs(np.einsum("nk,nk->n", lm - tri[:, 0], normal)) < 1e-12)  # in the triangle's plane
    np.testing.assert_allclose(lm[30], head.vertices_m[ids[30]])
    # the vertex the target lies closest to among its triangle's corners; the snapping was up to about a vertex
    # spacing, which is what the sub-vertex points remove (their z agrees with a linear interpolation of the
    # front vertices to 0.2 mm)
    d_corners = np.linalg.norm(tri - lm[:, None], axis=2)
    np.testing.assert_allclose(np.linalg.norm(head.vertices_m[ids] - lm, axis=1), d_corners.min(axis=1))
    e = np.linalg.norm(head.vertices_m[ids] - lm, axis=1) * 1000.0
    assert e[17:].max() < 3.0 and e[17:].mean() > 0.2
    z = landmarks_on_surface(p, head.vertices_m, lm[30])[:, 2]
    assert np.abs(z - lm[:, 2]).max() < 2e-4


def test_feature_relief_puts_the_painted_features_into_the_geometry(head) -> None:
    """``relief="features"``: the same designed landmarks and maps on a finer mesh whose surface holds the painted
    features' edges; the default relief is unchanged. Checked on the analytic relief (renderers.synth_scan
    face_relief, independent of the mesh) along the designed landmarks' own lines."""
    from renderers.synth_scan import FEATURE_RESOLUTION, face_relief, head_params, landmark_targets

    relief = synth_head(0, texture_size_px=TEX, relief="features")
    assert relief.scan_id == head.scan_id + "_relief" and len(relief.faces) > 2 * len(head.faces)
    assert f"resolution {FEATURE_RESOLUTION}" in relief.source
    np.testing.assert_array_equal(relief.diffuse_albedo, head.diffuse_albedo)
    np.testing.assert_allclose(relief.landmarks68_m[17:30, :2], head.landmarks68_m[17:30, :2], atol=1e-12)
    with pytest.raises(ValueError, match="relief must be one of"):
        synth_head(0, texture_size_px=TEX, relief="bumpy")
    p = head_params(0)
    t = landmark_targets(p)

    def added(x: np.ndarray, y: np.ndarray) -> np.ndarray:
        return face_relief(x, y, p, "features") - face_relief(x, y, p)

    up = np.array([0.0, 1.0])
    mm = 0.001
    # the mouth slit on the inner-lip line (60-67): over 2 mm deeper there than 2 mm above and below it
    inner = t[60:68]
    for pt in inner[np.abs(inner[:, 0]) < 0.7 * p.mouth_half_width_m]:
        z = [added(*(pt + k * 2 * mm * up)[:, None]) for k in (-1, 0, 1)]
        assert z[1] < min(z[0], z[2]) - 0.002
    # the vermilion border (upper outer lip 49-53, lower 55-59: the lips stand out) and the lid margins (eyes
    # 37-38, 43-44 upper, 40-41, 46-47 lower: the lids stand out of the fissure) are steps of most of the designed
    # height between 1.5 mm on either side of the landmark's contour ("toward" = the side of the mouth / eye centre)
    for ids, toward, raised_inside, step in ((range(49, 54), -1, True, 0.0012), (range(55, 60), 1, True, 0.0012),
                                             ((37, 38, 43, 44), -1, False, 0.0015), ((40, 41, 46, 47), 1, False, 0.0015)):
        for i in ids:
            inside, outside = t[i] + toward * 1.5 * mm * up, t[i] - toward * 1.5 * mm * up
            rise = added(*inside[:, None]) - added(*outside[:, None])
            assert (rise if raised_inside else -rise) > 0.6 * step, (i, rise)
