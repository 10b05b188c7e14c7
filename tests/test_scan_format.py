"""Scan format: OBJ parsing, seam split, round trips in both layouts, defaults, malformed folders."""

from __future__ import annotations

import json
import logging
import math
from pathlib import Path

import numpy as np
import pytest

from manifests.imageio import srgb_encode, write_exr, write_png
from renderers.exchange.obj import read_obj, write_obj
from renderers.mesh import sample_texture, surface_and_uv_areas, vertex_tangents
from renderers.scan import (
    MaterialParams,
    Scan,
    ScanFormatError,
    landmark_vertex_ids,
    load_scan,
    write_paper_layout,
    write_scan,
)

RADIUS_M = 0.1
NOSE_M = 0.03


def latlong_sphere(n_lat: int = 12, n_lon: int = 16, bump: bool = False):
    """A UV sphere with a seam at the back (longitude ±π, i.e. −Z), poles at ±Y, u around, v up.

    Returns (positions (N,3), texcoords (T,2), face_v (F,3), face_vt (F,3)) with shared positions across the
    seam (the seam is in the UVs only). ``bump`` pushes the vertex facing +Z out by NOSE_M (a "nose").
    """
    pos = [(0.0, RADIUS_M, 0.0)]  # north pole
    for i in range(1, n_lat):
        theta = math.pi * i / n_lat
        for j in range(n_lon):
            phi = 2 * math.pi * j / n_lon - math.pi  # j = 0 at the back (−Z)
            pos.append((RADIUS_M * math.sin(theta) * math.sin(phi), RADIUS_M * math.cos(theta),
                        RADIUS_M * math.sin(theta) * math.cos(phi)))
    pos.append((0.0, -RADIUS_M, 0.0))
    pos = np.array(pos)
    if bump:
        front = int(np.argmax(pos[:, 2]))
        pos[front] *= (RADIUS_M + NOSE_M) / RADIUS_M
    tex = np.array([(j / n_lon, 1.0 - i / n_lat) for i in range(n_lat + 1) for j in range(n_lon + 1)])

    def vid(i: int, j: int) -> int:
        if i == 0:
            return 0
        if i == n_lat:
            return len(pos) - 1
        return 1 + (i - 1) * n_lon + (j % n_lon)

    def tid(i: int, j: int) -> int:
        return i * (n_lon + 1) + j

    fv, ft = [], []
    for i in range(n_lat):
        for j in range(n_lon):
            quad = [(i, j), (i + 1, j), (i + 1, j + 1), (i, j + 1)]  # counter-clockwise seen from outside
            for tri in ((0, 1, 2), (0, 2, 3)):
                c = [quad[k] for k in tri]
                if len({vid(*x) for x in c}) < 3:
                    continue
                fv.append([vid(*x) for x in c])
                ft.append([tid(*x) for x in c])
    return pos, tex, np.array(fv), np.array(ft)


def make_folder(folder: Path, *, bump: bool = False, landmarks: list[int] | None = None, exr: bool = False,
                size: int = 32) -> dict:
    folder.mkdir(parents=True, exist_ok=True)
    pos, tex, fv, ft = latlong_sphere(bump=bump)
    write_obj(folder / "mesh.obj", pos, tex, fv, ft)
    rng = np.random.default_rng(np.random.SeedSequence([7]))
    diffuse = rng.uniform(0.05, 0.9, (size, size, 3)).astype(np.float32)
    specular = rng.uniform(0.0, 1.0, (size, size, 3)).astype(np.float32)
    n = rng.normal(0, 0.3, (size, size, 3))
    n[..., 2] = 1.0
    normal = (n / np.linalg.norm(n, axis=2, keepdims=True)).astype(np.float32)
    mask = (rng.uniform(size=(size, size)) > 0.5).astype(np.float32)
    if exr:
        write_exr(folder / "diffuse_albedo.exr", diffuse)
        write_exr(folder / "specular_albedo.exr", specular)
        write_exr(folder / "normal.exr", normal)
    else:
        write_png(folder / "diffuse_albedo.png", diffuse, srgb=True)
        write_png(folder / "specular_albedo.png", specular, srgb=False)
        write_png(folder / "normal.png", normal * 0.5 + 0.5, srgb=False, bits=16)
    write_png(folder / "skin_mask.png", mask, srgb=False)
    meta = {"id": "sphere", "licence": "CC0", "source": "test"}
    if landmarks is not None:
        meta["landmarks68"] = landmarks
    (folder / "scan.json").write_text(json.dumps(meta))
    return {"positions": pos, "texcoords": tex, "face_v": fv, "face_vt": ft, "diffuse": diffuse,
            "specular": specular, "normal": normal, "mask": mask}


def seam_landmarks(pos: np.ndarray) -> list[int]:
    """68 distinct vertex ids; the first ones lie on the UV seam (x = 0, z < 0)."""
    seam = np.flatnonzero((np.abs(pos[:, 0]) < 1e-12) & (pos[:, 2] < -1e-9))
    rest = [i for i in range(1, len(pos) - 1) if i not in set(seam)]
    return [int(i) for i in list(seam) + rest[: 68 - len(seam)]]


def test_seam_split_landmarks_and_continuous_normals(tmp_path: Path) -> None:
    pos, *_ = latlong_sphere()
    lm = seam_landmarks(pos)
    raw = make_folder(tmp_path / "s", landmarks=lm)
    scan = load_scan(tmp_path / "s")
    # one vertex per distinct (v, vt) pair: the seam column is duplicated, the poles once per touching vt
    pairs = {(a, b) for a, b in zip(raw["face_v"].ravel(), raw["face_vt"].ravel(), strict=True)}
    assert scan.vertices_m.shape[0] == len(pairs) > len(pos)
    # landmarks come from the ORIGINAL v indices, also for seam vertices
    np.testing.assert_allclose(scan.landmarks68_m, pos[lm], atol=1e-9)
    split_ids = landmark_vertex_ids(scan)
    np.testing.assert_allclose(scan.vertices_m[split_ids], pos[lm], atol=1e-9)
    # every split vertex keeps the UV of its corner and its source position
    np.testing.assert_allclose(scan.vertices_m, pos[scan.source_vertex_ids], atol=1e-9)
    # normals: area-weighted, continuous over seam duplicates, and close to the analytic sphere normal
    radial = scan.vertices_m / np.linalg.norm(scan.vertices_m, axis=1, keepdims=True)
    assert np.min(np.sum(scan.vertex_normals * radial, axis=1)) > 0.99
    for s in np.unique(scan.source_vertex_ids):
        dup = np.flatnonzero(scan.source_vertex_ids == s)
        if dup.size > 1:
            np.testing.assert_allclose(scan.vertex_normals[dup], np.repeat(scan.vertex_normals[dup[:1]],
                                                                           dup.size, 0), atol=1e-12)


@pytest.mark.parametrize("texture_format", ["png", "exr"])
def test_round_trip_preserves_everything(tmp_path: Path, texture_format: str) -> None:
    pos, *_ = latlong_sphere()
    make_folder(tmp_path / "a", landmarks=seam_landmarks(pos), exr=texture_format == "exr")
    a = load_scan(tmp_path / "a")
    a = Scan(**{**a.__dict__, "material": MaterialParams(specular_roughness=0.5, specular_f0=0.03,
                                                         normal_strength=0.7)})
    write_scan(a, tmp_path / "b", texture_format=texture_format)
    b = load_scan(tmp_path / "b")
    np.testing.assert_allclose(b.vertices_m, a.vertices_m, atol=1e-8)
    np.testing.assert_array_equal(b.faces, a.faces)
    np.testing.assert_allclose(b.uvs, a.uvs, atol=1e-8)
    np.testing.assert_allclose(b.vertex_normals, a.vertex_normals, atol=1e-6)
    np.testing.assert_array_equal(b.landmarks68_vertex_ids, a.landmarks68_vertex_ids)
    np.testing.assert_allclose(b.landmarks68_m, a.landmarks68_m, atol=1e-8)
    assert b.material == a.material and b.scan_id == a.scan_id and b.licence == "CC0"
    if texture_format == "exr":
        for name in ("diffuse_albedo", "specular_albedo", "normal_map", "skin_mask"):
            np.testing.assert_array_equal(getattr(b, name), getattr(a, name))
    else:
        # within one quantisation step of the stored encoding
        np.testing.assert_allclose(srgb_encode(b.diffuse_albedo), srgb_encode(a.diffuse_albedo), atol=0.51 / 255)
        np.testing.assert_allclose(b.specular_albedo, a.specular_albedo, atol=0.51 / 255)
        np.testing.assert_allclose(b.normal_map, a.normal_map, atol=2.0 / 65535)
        np.testing.assert_allclose(b.skin_mask, a.skin_mask, atol=0.51 / 255)


def test_exr_maps_load_exactly(tmp_path: Path) -> None:
    raw = make_folder(tmp_path / "e", exr=True)
    scan = load_scan(tmp_path / "e")
    np.testing.assert_array_equal(scan.diffuse_albedo, raw["diffuse"])  # EXR is linear, no decoding
    np.testing.assert_allclose(scan.normal_map, raw["normal"], atol=1e-6)


def test_obj_polygons_negative_indices_and_normals(tmp_path: Path) -> None:
    # a unit square as one quad and a regular pentagon written with v/vt/vn and relative indices
    obj = ["v 0 0 0", "v 1 0 0", "v 1 1 0", "v 0 1 0", "vt 0 0", "vt 1 0", "vt 1 1", "vt 0 1", "vn 0 0 1",
           "f 1/1/1 2/2/1 3/3/1 4/4/1"]
    pent = [(2 + math.cos(2 * math.pi * k / 5), math.sin(2 * math.pi * k / 5), 0.0) for k in range(5)]
    obj += [f"v {x} {y} {z}" for x, y, z in pent] + ["vt 0.5 0.5"]
    obj += ["f " + " ".join(f"{-5 + k}/-1" for k in range(5))]
    (tmp_path / "m.obj").write_text("\n".join(obj) + "\n")
    m = read_obj(tmp_path / "m.obj")
    assert m.face_v.shape == (2 + 3, 3)
    p = m.positions
    area = 0.5 * np.linalg.norm(np.cross(p[m.face_v[:, 1]] - p[m.face_v[:, 0]], p[m.face_v[:, 2]] - p[m.face_v[:, 0]]),
                                axis=1)
    pent_area = 2.5 * math.sin(2 * math.pi / 5)  # closed form for a regular pentagon of circumradius 1
    np.testing.assert_allclose(area.sum(), 1.0 + pent_area, rtol=1e-12)
    assert set(m.face_v[2:].ravel()) == set(range(4, 9)) and set(m.face_vt[2:].ravel()) == {4}


def test_uv_convention_v0_is_bottom_row() -> None:
    img = np.zeros((4, 4, 3), np.float32)
    img[0] = (1, 0, 0)  # top row red
    img[-1] = (0, 0, 1)  # bottom row blue
    out = sample_texture(img, np.array([[0.5, 0.95], [0.5, 0.05]]), wrap=False)
    np.testing.assert_allclose(out[0], (1, 0, 0))
    np.testing.assert_allclose(out[1], (0, 0, 1))


def test_surface_and_uv_areas_of_a_rotated_rectangle() -> None:
    """A 0.2 x 0.3 m rectangle (two triangles, rotated out of every axis plane) mapped onto the UV square's lower
    half: 0.06 m² and 0.5 UV units², whatever the rotation; the (F, 3) corner indices may differ between spaces."""
    rot = np.linalg.qr(np.random.default_rng(7).standard_normal((3, 3)))[0]
    pos = np.array([[0.0, 0.0, 0.0], [0.2, 0.0, 0.0], [0.2, 0.3, 0.0], [0.0, 0.3, 0.0]]) @ rot.T
    uv = np.array([[0.0, 0.0], [1.0, 0.0], [1.0, 0.5], [0.0, 0.5], [9.0, 9.0]])
    face_v = np.array([[0, 1, 2], [0, 2, 3]])
    area_3d, area_uv = surface_and_uv_areas(pos, uv[::-1], face_v, 4 - face_v)  # uv reversed, indices remapped
    assert area_3d == pytest.approx(0.06, rel=1e-12) and area_uv == pytest.approx(0.5, rel=1e-12)


def test_tangents_follow_u_and_bitangent_v(tmp_path: Path) -> None:
    make_folder(tmp_path / "t")
    s = load_scan(tmp_path / "t")
    t = vertex_tangents(s.vertices_m, s.faces, s.uvs, s.vertex_normals)
    assert np.max(np.abs(np.sum(t * s.vertex_normals, axis=1))) < 1e-9
    # away from the poles, +u is increasing longitude (d/dφ of (sinφ, ·, cosφ) = (cosφ, 0, −sinφ)), +v is north
    v = s.vertices_m
    ok = np.abs(v[:, 1]) < 0.8 * RADIUS_M
    phi = np.arctan2(v[ok, 0], v[ok, 2])
    east = np.stack([np.cos(phi), np.zeros_like(phi), -np.sin(phi)], axis=1)
    assert np.min(np.sum(t[ok] * east, axis=1)) > 0.97
    b = np.cross(s.vertex_normals[ok], t[ok])
    assert np.min(b[:, 1]) > 0.2  # bitangent points up (+v) everywhere on the band


@pytest.mark.parametrize("units_per_metre", [1.0, 1000.0])
def test_paper_layout_rotation_and_units(tmp_path: Path, units_per_metre: float, caplog) -> None:
    pos, *_ = latlong_sphere(bump=True)
    nose = int(np.argmax(pos[:, 2]))
    lm = seam_landmarks(pos)
    lm[30] = nose  # iBUG 30 = nose tip
    make_folder(tmp_path / "src", bump=True, landmarks=lm)
    a = load_scan(tmp_path / "src")
    write_paper_layout(a, tmp_path / "paper", units_per_metre=units_per_metre)
    stored = read_obj(tmp_path / "paper" / "final_hack_aligned.obj").positions
    assert stored[nose, 2] == pytest.approx(-(RADIUS_M + NOSE_M) * units_per_metre)  # stored facing −Z
    with caplog.at_level(logging.INFO, logger="renderers.scan"):
        b = load_scan(tmp_path / "paper")
    assert ("millimetres" if units_per_metre > 1 else "metres") in caplog.text
    np.testing.assert_allclose(b.vertices_m, a.vertices_m, atol=1e-8)
    assert int(np.argmax(b.vertices_m[:, 2])) == int(landmark_vertex_ids(b)[30])  # nose tip is most +Z
    assert b.landmarks68_m[30, 2] == pytest.approx(RADIUS_M + NOSE_M)
    assert b.vertices_m[np.argmax(b.vertices_m[:, 1]), 1] == pytest.approx(RADIUS_M)  # +Y up again
    np.testing.assert_allclose(srgb_encode(b.diffuse_albedo), srgb_encode(a.diffuse_albedo), atol=0.51 / 255)
    np.testing.assert_allclose(b.normal_map, a.normal_map, atol=0.01)  # 8-bit PNG in that layout
    np.testing.assert_array_equal(b.skin_mask, a.skin_mask)


def test_missing_maps_get_defaults_and_are_logged(tmp_path: Path, caplog) -> None:
    make_folder(tmp_path / "d")
    for name in ("specular_albedo.png", "normal.png", "skin_mask.png", "scan.json"):
        (tmp_path / "d" / name).unlink()
    with caplog.at_level(logging.INFO, logger="renderers"):
        s = load_scan(tmp_path / "d")
    assert np.all(s.specular_albedo == 1.0)
    assert np.all(s.normal_map == np.array([0, 0, 1], np.float32))
    assert np.all(s.skin_mask == 1.0)
    assert s.scan_id == "d" and s.licence == "unknown" and s.material == MaterialParams()
    for word in ("specular", "normal map", "skin mask", "scan.json"):
        assert word in caplog.text


def _break(folder: Path, how: str) -> str:
    """Damage a good folder; returns the file name the error must mention."""
    obj = folder / "mesh.obj"
    meta = json.loads((folder / "scan.json").read_text())
    if how == "no_mesh":
        obj.unlink()
        return "mesh.obj"
    if how == "no_uvs":
        lines = [ln for ln in obj.read_text().splitlines() if not ln.startswith("vt")]
        obj.write_text("\n".join(" ".join(c.split("/")[0] for c in ln.split()) if ln.startswith("f") else ln
                                 for ln in lines))
        return "mesh.obj"
    if how == "corner_without_uv":
        obj.write_text(obj.read_text() + "f 1//1 2//1 3//1\n")
        return "mesh.obj"
    if how == "mixed_corner_forms":  # slash counts balance out over the line (2 + 0 + 1 = 3 corners × 1)
        obj.write_text(obj.read_text() + "f 1/1/1 2 3/3\n")
        return "mesh.obj"
    if how == "two_corner_face":
        obj.write_text(obj.read_text() + "f 1/1 2/2\n")
        return "mesh.obj"
    if how == "index_out_of_range":
        obj.write_text(obj.read_text() + "f 1/1 2/2 99999/3\n")
        return "mesh.obj"
    if how == "nan_vertex":
        obj.write_text(obj.read_text().replace("\nv ", "\nv nan ", 1))
        return "mesh.obj"
    if how == "millimetres":
        text = obj.read_text().splitlines()
        obj.write_text("\n".join(
            "v " + " ".join(str(float(x) * 1000) for x in ln.split()[1:]) if ln.startswith("v ") else ln
            for ln in text))
        return "mesh.obj"
    if how == "bad_json":
        (folder / "scan.json").write_text("{id: oops")
        return "scan.json"
    if how == "unknown_key":
        (folder / "scan.json").write_text(json.dumps({**meta, "lisence": "CC0"}))
        return "scan.json"
    if how == "landmark_out_of_range":
        (folder / "scan.json").write_text(json.dumps({**meta, "landmarks68": [100000] * 68}))
        return "scan.json"
    if how == "landmark_count":
        (folder / "scan.json").write_text(json.dumps({**meta, "landmarks68": list(range(1, 60))}))
        return "scan.json"
    if how == "bad_material":
        (folder / "scan.json").write_text(json.dumps({**meta, "material": {"specular_roughness": -1}}))
        return "scan.json"
    if how == "non_square_texture":
        write_png(folder / "diffuse_albedo.png", np.zeros((16, 32, 3)), srgb=True)
        return "diffuse_albedo.png"
    if how == "unreadable_texture":
        (folder / "normal.png").write_bytes(b"not a png at all")
        return "normal.png"
    if how == "png_and_exr":
        write_exr(folder / "specular_albedo.exr", np.zeros((8, 8, 3), np.float32))
        return "specular_albedo"
    if how == "nan_exr":
        (folder / "diffuse_albedo.png").unlink()
        write_exr(folder / "diffuse_albedo.exr", np.full((8, 8, 3), np.nan, np.float32))
        return "diffuse_albedo.exr"
    raise AssertionError(how)


BREAKAGES = ["no_mesh", "no_uvs", "corner_without_uv", "mixed_corner_forms", "two_corner_face", "index_out_of_range", "nan_vertex",
             "millimetres", "bad_json", "unknown_key", "landmark_out_of_range", "landmark_count", "bad_material",
             "non_square_texture", "unreadable_texture", "png_and_exr", "nan_exr"]


@pytest.mark.parametrize("how", BREAKAGES)
def test_malformed_folder_names_the_file(tmp_path: Path, how: str) -> None:
    pos, *_ = latlong_sphere()
    make_folder(tmp_path / "bad", landmarks=seam_landmarks(pos))
    load_scan(tmp_path / "bad")  # the folder is good before the damage
    name = _break(tmp_path / "bad", how)
    with pytest.raises(ScanFormatError) as info:
        load_scan(tmp_path / "bad")
    assert name in str(info.value)


def test_landmark_on_unused_vertex_is_rejected(tmp_path: Path) -> None:
    pos, *_ = latlong_sphere()
    make_folder(tmp_path / "u", landmarks=seam_landmarks(pos))
    obj = tmp_path / "u" / "mesh.obj"
    obj.write_text(obj.read_text() + "v 0 0 0\n")  # a loose vertex, the last one
    meta = json.loads((tmp_path / "u" / "scan.json").read_text())
    meta["landmarks68"][5] = len(pos)
    (tmp_path / "u" / "scan.json").write_text(json.dumps(meta))
    with pytest.raises(ScanFormatError, match="no face uses"):
        load_scan(tmp_path / "u")


def test_scan_check_warns_on_stored_landmarks_that_fail_the_reliability_rule(tmp_path: Path, capsys) -> None:
    """Stored landmarks whose spread exceeds the default bound (an earlier checkout, or a looser
    `--max-landmark-spread-mm`): `scan check` says so (a warning, the folder still loads) when the stored inner
    spread's median exceeds the bound; the jaw's spread does not count."""
    from datagen.cli import main as datagen_main
    from renderers.scan import RELIABLE_INNER_SPREAD_MM, inner_spread_problem

    pos, *_ = latlong_sphere()
    lo, hi = 0.5 * RELIABLE_INNER_SPREAD_MM, 2.0 * RELIABLE_INNER_SPREAD_MM
    lines = {}
    for name, inner, jaw in (("bad", hi, lo), ("good", lo, hi)):
        folder = tmp_path / name
        make_folder(folder, landmarks=seam_landmarks(pos))
        meta = json.loads((folder / "scan.json").read_text())
        spread = [jaw] * 17 + [inner] * 51
        spread[20] = None  # no view counted: left out of the median
        meta["landmarks68_spread_mm"] = spread
        (folder / "scan.json").write_text(json.dumps(meta))
        assert (inner_spread_problem(load_scan(folder).landmarks68_spread_mm) is None) == (name == "good")
        capsys.readouterr()
        assert datagen_main(["-q", "scan", "check", str(folder)]) == 0
        lines[name] = [ln for ln in capsys.readouterr().out.splitlines() if "warning:" in ln]
    assert len(lines["bad"]) == 1 and f"disagree by {hi:.1f} mm" in lines["bad"][0]
    assert "write landmarks68 by hand and delete landmarks68_spread_mm" in lines["bad"][0] and lines["good"] == []
    assert "exceeds the default bound" in lines["bad"][0] and "before the search refused" not in lines["bad"][0]


def test_scan_check_applies_the_lip_bound_to_a_stored_geometry_only_scan(tmp_path: Path, capsys) -> None:
    """Issue 19 (tidy19): `scan landmarks` refuses a geometry-only scan whose views disagree on the outer lip 48-59
    (``LIP_RELIABLE_SPREAD_MM``) though the inner median passes; `scan check` judges the stored spread the same
    way. The same record on a textured scan is judged by the inner median alone, as the search judges it."""
    from datagen import scan_landmarks as sl
    from datagen.cli import main as datagen_main
    from renderers.scan import LIP_RELIABLE_SPREAD_MM, RELIABLE_INNER_SPREAD_MM, geometry_only, inner_spread_problem

    pos, *_ = latlong_sphere()
    spread = [0.2] * 68
    spread[48:60] = [1.2] * 12  # above the lip's 0.8 mm, below the inner bound: the inner median is 0.2 mm
    assert 1.2 > LIP_RELIABLE_SPREAD_MM and np.median(spread[17:]) < RELIABLE_INNER_SPREAD_MM
    lines = {}
    for name in ("geometry", "textured"):
        folder = tmp_path / name
        make_folder(folder, landmarks=seam_landmarks(pos))
        if name == "geometry":  # as a geometry-only import stores it: no diffuse map, the format's grey 0.5
            (folder / "diffuse_albedo.png").unlink()
        meta = json.loads((folder / "scan.json").read_text())
        meta["landmarks68_spread_mm"] = spread
        (folder / "scan.json").write_text(json.dumps(meta))
        scan = load_scan(folder)
        assert geometry_only(scan) == (name == "geometry")
        problem = inner_spread_problem(scan.landmarks68_spread_mm, geometry_only_scan=geometry_only(scan))
        assert (problem is None) == (name == "textured")
        # the search's verdict on the record it wrote (every landmark in 3 views) is the same
        ids = np.arange(68, dtype=np.int64)
        found = sl.FoundLandmarks(source_vertex_ids=ids, vertex_ids=ids, positions_m=np.zeros((68, 3)),
                                  combined_m=np.zeros((68, 3)), confidence=np.full(68, 0.5),
                                  spread_mm=np.asarray(spread, np.float64), views_used=np.full(68, 3),
                                  views_with_face=5)
        assert sl.reliability_problem(found, geometry_only_scan=sl.geometry_only(scan)) == problem
        capsys.readouterr()
        assert datagen_main(["-q", "scan", "check", str(folder)]) == 0
        lines[name] = [ln for ln in capsys.readouterr().out.splitlines() if "warning:" in ln]
    assert len(lines["geometry"]) == 1 and "disagree on the mouth by 1.2 mm" in lines["geometry"][0]
    assert lines["textured"] == []
