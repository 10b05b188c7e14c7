"""`datagen scan import`: scans in user form (tests/user_scans.py, an independent writer) → scan folders.

Ground truth is the procedural head the user-form files were written from: its vertices (after the detected unit
scale and the given axes), its maps, and its albedo render from a fixed camera (Mitsuba). Also a textured OBJ
nobody here wrote (pymeshlab's bunny), the integrability test of normal maps against a known flip, and the bad
inputs a user meets, each refused in one line naming the file and the fix.
"""

from __future__ import annotations

import hashlib
import json
import shutil
from pathlib import Path

import cv2
import numpy as np
import pytest
from user_scans import obj_lists, srgb_encode_8, write_user_glb, write_user_obj, write_user_ply

from datagen.cli import main as datagen_main
from manifests.imageio import srgb_decode
from renderers.exchange import ScanFormatError
from renderers.mesh import sample_texture
from renderers.scan import load_scan
from renderers.scan_import import ImportOptions, import_scan, normal_green_correlation
from renderers.synth_scan import synth_head


@pytest.fixture(scope="module")
def head():
    return synth_head(0, texture_size_px=256)


@pytest.fixture(scope="module")
def small():
    return synth_head(1, texture_size_px=128, resolution=48)


@pytest.fixture(scope="module")
def user_obj(head, tmp_path_factory) -> Path:
    return write_user_obj(head, tmp_path_factory.mktemp("user") / "Head")


@pytest.fixture(scope="module")
def imported(user_obj, tmp_path_factory) -> Path:
    return import_scan(user_obj, tmp_path_factory.mktemp("imp"), ImportOptions(up="+z", front="-y"))


def _sha(path: Path) -> str:
    return hashlib.sha256(path.read_bytes()).hexdigest()


def test_obj_in_user_form_round_trips_geometry_maps_and_record(head, user_obj, imported):
    scan = load_scan(imported)
    pos0, fv0, ft0 = obj_lists(head)
    pos1, fv1, ft1 = obj_lists(scan)
    # same OBJ v order; millimetres detected, Z-up/−Y-front undone: equal to the writer's 6 decimals in mm
    assert pos1.shape == pos0.shape and np.abs(pos1 - pos0).max() < 1e-6
    assert np.array_equal(np.sort(fv1, axis=1), np.sort(fv0, axis=1)) or np.array_equal(fv1, fv0)
    # diffuse through 8-bit sRGB JPEG, specular plain JPEG, normal 16-bit PNG
    assert np.abs(scan.diffuse_albedo - head.diffuse_albedo).mean() < 0.006
    assert np.abs(scan.specular_albedo - np.clip(head.specular_albedo, 0, 1)).mean() < 0.006
    assert np.abs(scan.normal_map - head.normal_map).max() < 1e-4
    src = json.loads((imported / "scan.json").read_text())["source"]
    assert src["units"]["unit"] == "mm" and src["units"]["scale_to_m"] == pytest.approx(1e-3)
    m = np.array(src["transform"]["matrix"])
    p_user = np.c_[np.loadtxt([ln[2:] for ln in user_obj.read_text().splitlines() if ln.startswith("v ")]),
                   np.ones(len(pos0))]
    assert np.abs((p_user @ m.T)[:, :3] - pos0).max() < 1e-6  # the recorded matrix is the one applied
    files = {f["path"]: f["sha256"] for f in src["files"]}
    folder = user_obj.parent
    for name in ("Head.obj", "Head.mtl", "Head_Diffuse.jpg", "Head_Spec.jpg", "Head_Normal.png"):
        assert files[name] == _sha(folder / name)
    conv = src["maps"]
    assert "sRGB-decoded" in conv["diffuse"]["conversions"][0]
    assert "plain values" in conv["specular"]["conversions"][0] and "plain values" in conv["normal"]["conversions"][0]
    assert any("OpenGL green" in c for c in conv["normal"]["conversions"])
    assert any("vn" in n for n in src["notes"])


def test_import_is_deterministic_and_guesses_the_user_axes(user_obj, imported, tmp_path):
    again = import_scan(user_obj, tmp_path)  # no --up/--front: the geometric guess
    for f in imported.iterdir():
        if f.name != "scan.json":
            assert _sha(f) == _sha(again / f.name), f.name
    src = json.loads((again / "scan.json").read_text())["source"]
    assert (src["orientation"]["up"], src["orientation"]["front"]) == ("+z", "-y")
    assert src["orientation"]["method"].startswith("geometric guess")


@pytest.mark.parametrize(("units_per_metre", "unit"), [(1.0, "m"), (100.0, "cm"), (1000.0, "mm")])
def test_units_detected_from_the_head_size(small, tmp_path, units_per_metre, unit):
    head = small
    src = write_user_obj(head, tmp_path / "u", units_per_metre=units_per_metre, up="+y", front="+z")
    scan = load_scan(import_scan(src, tmp_path / "o"))
    assert scan.source["units"]["unit"] == unit
    assert np.abs(obj_lists(scan)[0] - obj_lists(head)[0]).max() < 2e-6
    other = "cm" if unit == "mm" else "mm"
    forced = load_scan(import_scan(src, tmp_path / "f", ImportOptions(units=other)))  # --units overrides
    ratio = units_per_metre / {"cm": 100.0, "mm": 1000.0}[other]
    assert np.ptp(forced.vertices_m[:, 1]) == pytest.approx(np.ptp(head.vertices_m[:, 1]) * ratio, rel=1e-5)
    with pytest.raises(ScanFormatError, match="--units"):  # a unit that makes it larger than the format allows
        import_scan(src, tmp_path / "g", ImportOptions(units="m")) if unit != "m" else (_ for _ in ()).throw(
            ScanFormatError("--units"))


def test_directx_green_is_detected_and_flipped(head, small, tmp_path):
    assert normal_green_correlation(head.normal_map) > 0.5  # a height-field normal map is integrable
    flipped = head.normal_map * np.array([1, -1, 1], np.float32)
    assert normal_green_correlation(flipped) < -0.5
    src = write_user_obj(small, tmp_path / "dx", directx_green=True)
    scan = load_scan(import_scan(src, tmp_path / "o", ImportOptions(up="+z", front="-y")))
    assert np.abs(scan.normal_map - small.normal_map).max() < 1e-4
    assert any("DirectX green detected" in c for c in scan.source["maps"]["normal"]["conversions"])


def test_two_materials_on_one_layout_are_merged(small, tmp_path):
    one = load_scan(import_scan(write_user_obj(small, tmp_path / "one"), tmp_path / "o1",
                                ImportOptions(up="+z", front="-y")))
    src = write_user_obj(small, tmp_path / "two", materials=2)
    scan = load_scan(import_scan(src, tmp_path / "o2", ImportOptions(up="+z", front="-y")))
    assert scan.source["maps"]["diffuse"]["files"] == ["Head_0_Diffuse.jpg", "Head_1_Diffuse.jpg"]
    # each material's file is black outside its own half: the merged map is the whole texture again
    assert np.abs(scan.diffuse_albedo - one.diffuse_albedo).mean() < 2e-3
    at_v = np.abs(sample_texture(scan.diffuse_albedo, scan.uvs) - sample_texture(small.diffuse_albedo, small.uvs))
    assert np.percentile(at_v, 99) < 0.03
    assert np.abs(scan.normal_map - small.normal_map).mean() < 1e-3



def test_directx_green_of_merged_materials_is_detected_on_the_layout(tmp_path):
    """Two materials written DirectX: the green test of the merged map looks at the texels the UV layout covers
    only. Over the whole map the black fill outside each material's half (−1 once decoded) decides instead:
    +0.22 on this 384² head (read as OpenGL, the map kept DirectX), −0.14 on the 512² seed-0 head; on the
    layout −0.68 / −0.67, as for one material."""
    head = synth_head(1, texture_size_px=384, resolution=48)
    opts = ImportOptions(up="+z", front="-y")
    gl = load_scan(import_scan(write_user_obj(head, tmp_path / "gl", materials=2), tmp_path / "o1", opts))
    dx = load_scan(import_scan(write_user_obj(head, tmp_path / "dx", materials=2, directx_green=True),
                               tmp_path / "o2", opts))
    assert any("DirectX green detected" in c for c in dx.source["maps"]["normal"]["conversions"])
    assert any("OpenGL green (" in c for c in gl.source["maps"]["normal"]["conversions"])
    assert np.abs(dx.normal_map - gl.normal_map).mean() < 1e-4  # flipped back: the OpenGL merge's map


def test_green_test_reads_only_the_normal_mapped_materials(tmp_path):
    """Materials without a normal map hold the flat default in the merged map (no relief, a step at each border):
    the green test looks at the normal-mapped faces only and reads the correlation of the map alone. Here 32 bands
    in u alternate a DirectX-mapped material with one without a normal map: over the whole layout the borders
    pull the correlation toward 0 (−0.62 vs −0.67 on this head); on the mapped faces it is that of the map."""
    import dataclasses

    from renderers.scan_import import check_normal_map, layout_texels, merge_maps, normal_map_layout, read_source

    head = synth_head(1, texture_size_px=384, resolution=48)
    src = read_source(write_user_obj(head, tmp_path / "dx", directx_green=True))
    mapped = src.materials[0]
    flat = dataclasses.replace(mapped, name="no normal map",
                               maps={k: v for k, v in mapped.maps.items() if k != "normal"})
    bands = np.floor(src.texcoords[src.face_vt[:, 0], 0] * 32).astype(int) % 2
    striped = dataclasses.replace(src, materials=(mapped, flat), face_material=bands)
    merged = merge_maps(striped, "normal")[0]
    n = merged.shape[0]
    texcoords, face_vt = normal_map_layout(striped)
    assert np.array_equal(face_vt, src.face_vt[bands == 0])
    alone = normal_green_correlation(head.normal_map * np.array([1, -1, 1], np.float32),
                                     valid=layout_texels(texcoords, face_vt, n, n))  # the file's own relief there
    on_mapped = normal_green_correlation(merged, valid=layout_texels(texcoords, face_vt, n, n))
    on_all = normal_green_correlation(merged, valid=layout_texels(src.texcoords, src.face_vt, n, n))
    assert abs(on_mapped - alone) < 0.005 < abs(on_all - alone)
    _, notes = check_normal_map(merged.copy(), "striped", "auto", layout=normal_map_layout(striped))
    assert notes == [f"DirectX green detected (integrability correlation {on_mapped:.2f}): green flipped to OpenGL"]


def test_green_test_on_a_tiny_layout_falls_back_to_the_whole_map(small):
    """A layout covering fewer than MIN_GREEN_TEXELS texels of the map (here one triangle over a few texels) is
    too few for the correlation: the test runs over the whole map and says so (it used to read 0 from < 2
    stencils: "undetermined", a DirectX map kept unflipped)."""
    from renderers.scan_import import MIN_GREEN_TEXELS, check_normal_map

    dx = small.normal_map * np.array([1, -1, 1], np.float32)
    n = dx.shape[0]
    uv = np.array([[0.3, 0.3], [0.3 + 4 / n, 0.3], [0.3, 0.3 + 4 / n]])  # 4 texels on a side: ~1 after erosion
    out, notes = check_normal_map(dx.copy(), "tiny layout", "auto", layout=(uv, np.array([[0, 1, 2]])))
    assert f"(< {MIN_GREEN_TEXELS}): green tested over the whole map" in notes[0]
    assert notes[1].startswith("DirectX green detected") and np.abs(out - small.normal_map).max() < 1e-6


def test_glb_round_trip(head, tmp_path):
    src = write_user_glb(head, tmp_path / "Head.glb", roughness=0.6)
    scan = load_scan(import_scan(src, tmp_path / "o"))
    assert scan.source["orientation"]["up"] == "+y" and scan.source["units"]["unit"] == "m"
    key = lambda s: np.lexsort(np.c_[np.round(s.vertices_m, 6), np.round(s.uvs, 6)].T)  # noqa: E731
    a, b = key(scan), key(head)
    assert np.abs(scan.vertices_m[a] - head.vertices_m[b]).max() < 1e-6
    assert np.abs(scan.uvs[a] - head.uvs[b]).max() < 1e-6  # glTF's v = 0 at the top, undone
    assert np.abs(sample_texture(scan.diffuse_albedo, scan.uvs)[a]
                  - sample_texture(head.diffuse_albedo, head.uvs)[b]).max() < 0.01
    assert scan.material.specular_roughness == pytest.approx(round(0.6 * 255) / 255, abs=1e-6)
    assert np.abs(scan.normal_map - head.normal_map).max() < 0.01  # 8-bit PNG


def test_dense_vertex_colour_ply_keeps_the_surface_and_samples_the_map(tmp_path):
    """The test writer's ``spacing_mm``: the head subdivided (the surface unchanged: same area, every new vertex on
    an old triangle) until the face's median edge is at most the spacing, colours the map sampled at the UVs."""
    import trimesh
    from user_scans import face_box, median_edge_m, world_to_user

    from renderers.mesh import closest_surface_points

    head = synth_head(3, texture_size_px=128, resolution=48)
    coarse = median_edge_m(head.vertices_m, head.faces, face_box(head)) * 1000.0
    spacing = coarse / 3.0  # two rounds of halving
    mesh = trimesh.load(write_user_ply(head, tmp_path / "Dense.ply", spacing_mm=spacing), process=False)
    pos = np.asarray(mesh.vertices, np.float64)
    box = np.sort(world_to_user(face_box(head), "+z", "-y") * 1000.0, axis=0)
    assert spacing / 2.0 < median_edge_m(pos, mesh.faces, box) <= spacing
    assert len(mesh.faces) == 16 * len(head.faces)
    turn = world_to_user(np.eye(3), "+z", "-y")  # rows: the world axes in the user frame (orthonormal)
    back = (pos / 1000.0) @ turn.T  # user mm -> world m
    area = lambda v, f: 0.5 * np.linalg.norm(np.cross(v[f[:, 1]] - v[f[:, 0]], v[f[:, 2]] - v[f[:, 0]]), axis=1).sum()  # noqa: E731
    assert area(back, np.asarray(mesh.faces)) == pytest.approx(area(head.vertices_m, head.faces), rel=1e-5)
    _, _, near = closest_surface_points(head.vertices_m, head.faces, back[::97])
    assert np.linalg.norm(near - back[::97], axis=1).max() < 1e-6  # on the old triangles (float32 mm: ~1e-8 m)
    # colours: the original vertices keep the map's colour at their UV (8-bit sRGB)
    want = srgb_encode_8(sample_texture(head.diffuse_albedo, head.uvs))
    got = np.asarray(mesh.visual.vertex_colors)[:, :3]
    key = {tuple(np.round(p, 4)): i for i, p in enumerate(back)}
    ids = [key.get(tuple(np.round(p, 4))) for p in head.vertices_m]
    hit = np.array([i is not None for i in ids])
    assert hit.mean() > 0.99
    diff = np.abs(got[[i for i in ids if i is not None]].astype(int) - want[hit].astype(int))
    assert np.median(diff) <= 1 and np.percentile(diff, 95) <= 8  # seam vertices take one side's UV
    # the new vertices: the map at the UV of the point of the original head they lie on (its triangle and
    # barycentric weights found independently of the writer's subdivision)
    new = np.setdiff1d(np.arange(len(back)), [i for i in ids if i is not None])[::5]  # every 5th: fast
    assert 5 * len(new) > 10 * len(head.vertices_m)
    fid, bary, _ = closest_surface_points(head.vertices_m, head.faces, back[new])
    uv_new = np.einsum("nk,nkj->nj", bary, np.asarray(head.uvs)[np.asarray(head.faces)[fid]])
    want_new = srgb_encode_8(sample_texture(head.diffuse_albedo, uv_new)).astype(int)
    diff_new = np.abs(got[new].astype(int) - want_new)
    assert np.median(diff_new) <= 1 and np.percentile(diff_new, 95) <= 8, (np.median(diff_new),
                                                                         np.percentile(diff_new, 95))


def test_features_only_ply_is_dense_at_the_features_and_unchanged_elsewhere(tmp_path):
    """``write_user_ply(features_only=True)``: the median edge is at most the spacing in each feature box (brows and
    eyes, nose, lips), the rest of the head keeps its own triangles, and the file is smaller than face_only's."""
    import trimesh
    from user_scans import face_box, feature_boxes, median_edge_m, world_to_user

    head = synth_head(3, texture_size_px=64, resolution=48)
    spacing = median_edge_m(head.vertices_m, head.faces, face_box(head)) * 1000.0 / 3.0  # two rounds of halving
    feat = trimesh.load(write_user_ply(head, tmp_path / "F.ply", spacing_mm=spacing, features_only=True), process=False)
    face = trimesh.load(write_user_ply(head, tmp_path / "A.ply", spacing_mm=spacing, face_only=True), process=False)
    pos = np.asarray(feat.vertices, np.float64)
    for box in feature_boxes(head):
        user_box = np.sort(world_to_user(box, "+z", "-y") * 1000.0, axis=0)
        assert median_edge_m(pos, feat.faces, user_box) <= spacing
    back_z = float(np.asarray(head.landmarks68_m)[:, 2].min()) - 0.05  # well behind the face: not subdivided
    back = np.array([[-1.0, -1.0, -1.0], [1.0, 1.0, back_z]])
    user_back = np.sort(world_to_user(back, "+z", "-y") * 1000.0, axis=0)
    want = median_edge_m(head.vertices_m, head.faces, back) * 1000.0
    assert median_edge_m(pos, feat.faces, user_back) == pytest.approx(want, rel=1e-4)
    assert len(head.faces) < len(feat.faces) < len(face.faces)
    with pytest.raises(ValueError, match="not both"):
        write_user_ply(head, tmp_path / "X.ply", spacing_mm=spacing, face_only=True, features_only=True)


def test_vertex_colour_ply_is_unwrapped_and_baked(tmp_path):
    small = synth_head(3, texture_size_px=128, resolution=48)
    src = write_user_ply(small, tmp_path / "Head.ply")
    scan = load_scan(import_scan(src, tmp_path / "o", ImportOptions(up="+z", front="-y", bake_px=512)))
    pos0, pos1 = obj_lists(small)[0], obj_lists(scan)[0]
    assert np.abs(pos1 - pos0).max() < 1e-6  # PLY vertex order kept as the OBJ v list
    # the bake, sampled at each vertex, gives back that vertex's colour (decoded from the PLY's 8 bits)
    data = src.read_bytes()
    body = data[data.index(b"end_header\n") + 11:]
    verts = np.frombuffer(body[: 15 * len(pos0)], np.dtype([("p", "<f4", 3), ("c", "u1", 3)]))
    want = srgb_decode(verts["c"].astype(np.float32) / 255.0)
    got = sample_texture(scan.diffuse_albedo, scan.uvs)
    err = np.abs(got - want[scan.source_vertex_ids])
    assert np.median(err) < 0.01 and np.percentile(err, 95) < 0.05
    assert "xatlas" in " ".join(scan.source["notes"])


def _bunny() -> Path:
    import pymeshlab

    return Path(pymeshlab.__file__).parent / "tests" / "sample_meshes" / "bunny10k_textured.obj"


def test_textured_bunny_nobody_here_wrote_round_trips(tmp_path):
    src = _bunny()
    folder = tmp_path / "bunny"
    shutil.copytree(src.parent, folder, ignore=shutil.ignore_patterns("*.ply", "*.pts", "rangemaps", "airplane*"))
    scan = load_scan(import_scan(folder / src.name, tmp_path / "o"))
    tex = cv2.imread(str(folder / "TextureDouble_A.png"), cv2.IMREAD_UNCHANGED)[..., 2::-1]
    want_img = srgb_decode(tex.astype(np.float32) / 255.0)
    # the bunny's own UVs and v list (read independently of the importer)
    lines = (folder / src.name).read_text().splitlines()
    vts = np.array([[float(x) for x in ln.split()[1:3]] for ln in lines if ln.startswith("vt")])
    n_v = sum(ln.startswith("v ") for ln in lines)
    assert obj_lists(scan)[0].shape[0] == n_v
    # every split vertex: its UV is one of the file's vt, and the texture there is unchanged (8-bit round trip)
    got = sample_texture(scan.diffuse_albedo, scan.uvs)
    want = sample_texture(want_img, scan.uvs)
    assert np.abs(got - want).max() < 0.01
    assert np.isin(np.round(scan.uvs, 5).view("f8,f8"), np.round(vts, 5).view("f8,f8")).all()
    assert scan.source["units"]["unit"] in ("cm", "mm", "m")


# --------------------------------------------------------------------------- albedo renders (Mitsuba)


def _albedo(scan) -> np.ndarray:
    from renderers.camera import intrinsics, look_at
    from renderers.outputs import render_passes
    from renderers.scene import CameraSpec, EnvironmentSpec, RenderSpec, Scene

    cam = CameraSpec(128, 128, intrinsics(128, 128, 30.0), look_at((0.1, 0.03, 0.55), (0.0, 0.0, 0.0)))
    scene = Scene(scan=Path("."), camera=cam, environment=EnvironmentSpec(Path("synthetic.exr"), np.eye(3), 1.0),
                  render=RenderSpec(spp=1, seed=0, max_bounces=1))
    return render_passes(scene, "mitsuba", scan=scan, env=np.full((16, 32, 3), 0.5, np.float32)).albedo


def _psnr(a: np.ndarray, b: np.ndarray) -> float:
    return float(10 * np.log10(1.0 / np.mean((a - b) ** 2)))


@pytest.mark.mitsuba
def test_albedo_renders_of_imported_scans_match_the_original(head, small, imported, tmp_path):
    ref = _albedo(head)
    assert ref.max() > 0.2 and (ref.sum(axis=2) > 0).mean() > 0.2
    obj_db = _psnr(_albedo(load_scan(imported)), ref)
    glb_db = _psnr(_albedo(load_scan(import_scan(write_user_glb(head, tmp_path / "H.glb"), tmp_path / "g"))), ref)
    ply_scan = load_scan(import_scan(write_user_ply(small, tmp_path / "H.ply"), tmp_path / "p",
                                     ImportOptions(up="+z", front="-y", bake_px=512)))
    ply_db = _psnr(_albedo(ply_scan), _albedo(small))  # the low-resolution head: xatlas is slow on 27k triangles
    print(f"albedo PSNR vs the original: OBJ+MTL {obj_db:.1f} dB, GLB {glb_db:.1f} dB, vertex-colour PLY {ply_db:.1f} dB")
    assert obj_db >= 40.0 and glb_db >= 40.0
    assert ply_db >= 25.0  # colours only at the ~3.5k vertices, then baked: lower by construction


# --------------------------------------------------------------------------- bad inputs


def _run_cli(capsys, argv: list[str]) -> tuple[int, str]:
    capsys.readouterr()
    status = datagen_main(["-q", *argv])
    err = capsys.readouterr().err
    lines = [ln for ln in err.splitlines() if ln.strip()]
    return status, lines[-1] if lines else ""


def _quad_obj(folder: Path, uv_scale: float = 1.0, two_materials_same_uv: bool = False) -> Path:
    folder.mkdir(parents=True, exist_ok=True)
    cv2.imwrite(str(folder / "a.png"), np.full((8, 8, 3), 128, np.uint8))
    cv2.imwrite(str(folder / "b.png"), np.full((8, 8, 3), 64, np.uint8))
    (folder / "q.mtl").write_text("newmtl A\nmap_Kd a.png\nnewmtl B\nmap_Kd b.png\n")
    s = uv_scale
    body = ["mtllib q.mtl", "v -100 -120 0", "v 100 -120 0", "v 100 120 0", "v -100 120 0",
            "v -100 -120 -50", "v 100 -120 -50", "v 100 120 -50", "v -100 120 -50",
            "vt 0 0", f"vt {s} 0", f"vt {s} {s}", f"vt 0 {s}", "usemtl A", "f 1/1 2/2 3/3 4/4"]
    body += ["usemtl B" if two_materials_same_uv else "", "f 8/1 7/2 6/3 5/4"]
    path = folder / "q.obj"
    path.write_text("\n".join(body) + "\n")
    return path


def test_bad_inputs_are_refused_in_one_line(head, user_obj, tmp_path, capsys):
    def copy(name: str) -> Path:
        d = tmp_path / name
        shutil.copytree(user_obj.parent, d)
        return d

    cases = []
    d = copy("missing")
    (d / "Head_Spec.jpg").unlink()
    cases.append((d / "Head.obj", ["Head.mtl", "Head_Spec.jpg", "not found"]))
    d = copy("case")
    (d / "Head_Diffuse.jpg").rename(d / "head_diffuse.JPG")
    cases.append((d / "Head.obj", ["Head.mtl", "head_diffuse.JPG", "letter case"]))
    d = copy("option")
    mtl = (d / "Head.mtl").read_text().replace("map_Kd Head_Diffuse.jpg", "map_Kd -halo 2 Head_Diffuse.jpg")
    (d / "Head.mtl").write_text(mtl)
    cases.append((d / "Head.obj", ["Head.mtl", "-halo", "remove it"]))
    d = copy("objspace")
    n = (head.vertex_normals * 0.5 + 0.5)  # object-space: the geometry's normals painted into the map
    from renderers.uv_raster import bake_vertex_attribute, rasterize_uv

    tri, bary = rasterize_uv(head.uvs, head.faces, 256)
    obj_space = np.round(bake_vertex_attribute(n, head.faces, tri, bary) * 65535).astype(np.uint16)
    cv2.imwrite(str(d / "Head_Normal.png"), obj_space[..., ::-1])
    cases.append((d / "Head.obj", ["Head_Normal.png", "object-space", "tangent-space"]))
    cases.append((_quad_obj(tmp_path / "udim", uv_scale=2.0), ["q.obj", "UDIM", "0-1"]))
    cases.append((_quad_obj(tmp_path / "overlap", two_materials_same_uv=True), ["q.obj", "overlap", "'A'", "'B'"]))
    for src, names in cases:
        out = tmp_path / f"out_{src.parent.name}"
        status, line = _run_cli(capsys, ["scan", "import", str(src), "--out", str(out)])
        assert status == 2, (src, line)
        assert line.startswith("ERROR ") and line.rstrip().endswith(")"), line
        for name in names:
            assert name in line, (name, line)
        assert not out.exists() or not any(p.name == src.stem for p in out.iterdir())


def test_cli_axes_and_check_report(user_obj, tmp_path, capsys):
    status, _ = _run_cli(capsys, ["scan", "import", str(user_obj), "--out", str(tmp_path), "--up", "+z",
                                  "--front", "-y", "--landmarks", "none"])  # "-y" is a value, not an option
    assert status == 0
    assert load_scan(tmp_path / "Head").source["orientation"]["method"] == "given (--up/--front)"
    capsys.readouterr()
    assert datagen_main(["-q", "scan", "check", str(tmp_path / "Head")]) == 0
    out = capsys.readouterr().out
    assert "units mm" in out and "up +z front -y" in out and "landmarks=no" in out
    assert "map diffuse: Head_Diffuse.jpg: 8-bit, sRGB-decoded" in out and "mask_coverage=1.000" in out
    assert "note: no skin mask in the source" in out  # the import record's notes (and the landmark step's head pose)
    (tmp_path / "Head" / "face_mask.png").write_bytes(b"\x89PNG\r\n\x1a\n truncated")  # damaged optional file
    assert datagen_main(["-q", "scan", "check", str(tmp_path / "Head")]) == 0  # warned, not failed: the folder loads
    out = capsys.readouterr().out
    assert "warning:" in out and "face_mask.png: not a readable" in out
    assert f"delete {tmp_path / 'Head' / 'face_mask.png'}" in out  # the harmless fix; the rewrite only with its cost
    assert "only for a scan without hand-made" in out and "rewrites landmarks68 and skin_mask.png" in out
    status, line = _run_cli(capsys, ["scan", "import", str(user_obj), str(user_obj), "--out", str(tmp_path / "y")])
    assert status == 2 and "same scan id 'Head'" in line and not (tmp_path / "y" / "Head").exists()
    with pytest.raises(ScanFormatError, match="perpendicular"):
        import_scan(user_obj, tmp_path / "x", ImportOptions(up="+z", front="-z"))


# --------------------------------------------------------------------------- texture formats, MTL statements


@pytest.fixture(scope="module")
def tiny():
    return synth_head(2, texture_size_px=64, resolution=24)


def test_texture_formats_and_their_colour_handling(tiny, tmp_path):
    import tifffile
    from user_scans import srgb_encode

    from manifests.imageio import write_exr

    src = write_user_obj(tiny, tmp_path / "u")
    lin = np.asarray(tiny.diffuse_albedo, np.float64)
    enc = srgb_encode(lin)
    files = {  # name → (writer, tolerance on the decoded linear diffuse)
        "d8.png": (lambda p: cv2.imwrite(str(p), np.round(enc * 255).astype(np.uint8)[..., ::-1]), 0.005),
        "d16.png": (lambda p: cv2.imwrite(str(p), np.round(enc * 65535).astype(np.uint16)[..., ::-1]), 1e-4),
        "d8.tif": (lambda p: tifffile.imwrite(p, np.round(enc * 255).astype(np.uint8), photometric="rgb"), 0.005),
        "d16.tif": (lambda p: tifffile.imwrite(p, np.round(enc * 65535).astype(np.uint16), photometric="rgb"), 1e-4),
        "d32.tif": (lambda p: tifffile.imwrite(p, np.round(enc * 4294967295.0).astype(np.uint32), photometric="rgb"), 1e-6),
        "df.tif": (lambda p: tifffile.imwrite(p, lin.astype(np.float32), photometric="rgb"), 1e-6),  # float: linear as stored
        "d.exr": (lambda p: write_exr(p, lin.astype(np.float32)), 1e-6),
    }
    mtl = (src.parent / "Head.mtl").read_text()
    for name, (write, tol) in files.items():
        write(src.parent / name)
        (src.parent / "Head.mtl").write_text(mtl.replace("map_Kd Head_Diffuse.jpg", f"map_Kd {name}"))
        scan = load_scan(import_scan(src, tmp_path / name.replace(".", "_"), ImportOptions(
            up="+z", front="-y", texture_format="exr")))
        err = np.abs(scan.diffuse_albedo - lin).max()
        assert err < tol, (name, err)
        handling = scan.source["maps"]["diffuse"]["conversions"][0]
        assert ("linear as stored" in handling) == (name in ("df.tif", "d.exr")), (name, handling)


def test_mtl_statements_paths_and_constants(tiny, tmp_path):
    src = write_user_obj(tiny, tmp_path / "u")
    mtl = src.parent / "Head.mtl"
    mtl.write_text("newmtl Head\nKd 0.8 0.8 0.8\nPr 0.42\nmap_Kd C:\\Users\\scan\\exports\\Head_Diffuse.jpg\n"
                   "map_Ks -clamp on .\\Head_Spec.jpg\nnorm -bm 0.5 Head_Normal.png\n")
    scan = load_scan(import_scan(src, tmp_path / "a", ImportOptions(up="+z", front="-y")))
    assert scan.material.specular_roughness == pytest.approx(0.42)
    assert scan.material.normal_strength == pytest.approx(0.5)
    record = json.dumps(scan.source)
    assert "used Head_Diffuse.jpg beside the MTL" in record and "-clamp on ignored" in record
    assert np.abs(scan.diffuse_albedo - tiny.diffuse_albedo).mean() < 0.006
    cv2.imwrite(str(src.parent / "rough.png"), np.full((16, 16), 77, np.uint8))
    mtl.write_text("newmtl Head\nKd 0.2 0.3 0.4\nmap_Pr rough.png\n")
    scan = load_scan(import_scan(src, tmp_path / "b", ImportOptions(up="+z", front="-y", texture_format="exr")))
    assert np.allclose(scan.diffuse_albedo, [0.2, 0.3, 0.4], atol=1e-6)  # Kd: linear constant
    assert scan.material.specular_roughness == pytest.approx(77 / 255, abs=1e-6)  # plain values, not decoded


def test_orientation_finder_plugs_in_after_the_guess(tiny, tmp_path):
    src = write_user_obj(tiny, tmp_path / "u", up="+y", front="+z", units_per_metre=1.0)
    turn = np.array([[-1.0, 0, 0], [0, 1, 0], [0, 0, -1]])  # a finder that says: it looks the other way
    seen = {}

    def finder(scan, guess):
        seen["guess"], seen["size"] = guess, np.ptp(scan.vertices_m, axis=0)
        return turn

    scan = load_scan(import_scan(src, tmp_path / "o", orient=finder))
    assert np.allclose(seen["guess"], np.eye(3)) and seen["size"].max() < 0.3  # metres, after the guess
    assert np.abs(obj_lists(scan)[0] - obj_lists(tiny)[0] @ turn.T).max() < 1e-6
    m = np.array(scan.source["transform"]["matrix"])
    assert np.allclose(m[:3, :3], turn) and scan.source["orientation"]["method"].startswith("face finder (on top of: geo")


def test_vertex_colour_obj_without_uvs(tiny, tmp_path):
    from user_scans import srgb_encode, world_to_user

    pos = obj_lists(tiny)[0]
    colour = np.clip(0.2 + 2.0 * (pos - pos.min(axis=0)), 0, 1)  # a smooth linear gradient over the head
    user = world_to_user(pos, "+z", "-y") * 1000.0
    lines = [f"v {x:.5f} {y:.5f} {z:.5f} {r:.5f} {g:.5f} {b:.5f}" for (x, y, z), (r, g, b) in
             zip(user, srgb_encode(colour), strict=True)]
    lines += [f"f {a + 1} {b + 1} {c + 1}" for a, b, c in obj_lists(tiny)[1]]
    (tmp_path / "vc.obj").write_text("\n".join(lines) + "\n")
    scan = load_scan(import_scan(tmp_path / "vc.obj", tmp_path / "o", ImportOptions(bake_px=256)))
    assert scan.source["format"] == "obj-vertex-colour"
    assert np.abs(obj_lists(scan)[0] - pos).max() < 1e-6  # the geometric guess finds Z up, −Y front here too
    got = sample_texture(scan.diffuse_albedo, scan.uvs)
    assert np.percentile(np.abs(got - colour[scan.source_vertex_ids]), 95) < 0.01


@pytest.mark.parametrize("suffix", [".obj", ".ply"])
def test_geometry_only_mesh_is_unwrapped_without_maps(tiny, tmp_path, suffix):
    """A range scan (vertices and triangles, no UVs, no colours) imports: unwrapped by xatlas, the geometry kept,
    the maps the format's defaults (uniform grey diffuse, flat normals); its landmarks come from shaded renders (tests/test_scan_landmarks.py)."""
    import trimesh
    from user_scans import world_to_user

    from renderers.uv_raster import rasterize_uv

    pos, face_v, _ = obj_lists(tiny)
    src = tmp_path / f"range{suffix}"
    user = world_to_user(pos, "+z", "-y") * 1000.0  # millimetres, Z up, face toward −Y
    trimesh.Trimesh(user, face_v, process=False).export(src)  # v and f only (no vt, no colours), by trimesh
    scan = load_scan(import_scan(src, tmp_path / "o", ImportOptions(up="+z", front="-y", bake_px=256)))
    assert scan.source["format"] == f"{suffix[1:]}-geometry"
    assert np.abs(obj_lists(scan)[0] - pos).max() < 1e-6 and len(scan.faces) == len(face_v)
    # a UV layout of its own: every triangle has UV area, the charts do not overlap (rasterised coverage = area)
    uv_tri = scan.uvs[scan.faces]
    uv_area = 0.5 * np.abs(np.cross(uv_tri[:, 1] - uv_tri[:, 0], uv_tri[:, 2] - uv_tri[:, 0]))
    assert uv_area.min() > 0 and np.all((scan.uvs >= 0) & (scan.uvs <= 1))
    covered = float(np.mean(rasterize_uv(scan.uvs, scan.faces, 512)[0] >= 0))
    assert covered == pytest.approx(float(uv_area.sum()), rel=0.05)
    assert np.ptp(scan.diffuse_albedo) == 0.0  # uniform grey: the landmark step's geometry-only case
    assert np.allclose(scan.normal_map, [0.0, 0.0, 1.0], atol=1e-4)
    assert any("geometry only" in n for n in scan.source["notes"])


def _face_colour_ply(tiny, path: Path, writer: str) -> np.ndarray:
    """A PLY of ``tiny`` (mm, Z up, −Y front) with one 8-bit sRGB colour per face, a smooth function of the face's
    centroid; written by trimesh, or by hand as a scanning tool writes it (``property uchar red`` on the face
    element, ASCII). Returns the colours (F, 3) uint8 in the file's face order."""
    import trimesh
    from user_scans import world_to_user

    pos, face_v, _ = obj_lists(tiny)
    centroid = pos[face_v].mean(axis=1)
    rgb = srgb_encode_8(np.clip(0.1 + 2.5 * (centroid - pos.min(axis=0)), 0, 1))
    user = world_to_user(pos, "+z", "-y") * 1000.0
    if writer == "trimesh":
        fc = np.c_[rgb, np.full(len(rgb), 255, np.uint8)]
        trimesh.Trimesh(user, face_v, face_colors=fc, process=False).export(path)
        assert trimesh.load(path, process=False).visual.kind == "face"
    else:
        lines = ["ply", "format ascii 1.0", "comment written like a scanner's export", f"element vertex {len(user)}",
                 "property float x", "property float y", "property float z", f"element face {len(face_v)}",
                 "property list uchar int vertex_indices", "property uchar red", "property uchar green",
                 "property uchar blue", "end_header"]
        lines += [f"{x:.6f} {y:.6f} {z:.6f}" for x, y, z in user]
        lines += [f"3 {a} {b} {c} {r} {g} {bl}" for (a, b, c), (r, g, bl) in zip(face_v, rgb, strict=True)]
        path.write_text("\n".join(lines) + "\n")
    return rgb


@pytest.mark.parametrize("writer", ["trimesh", "by hand"])
def test_face_colour_ply_is_baked_per_face(tiny, tmp_path, writer):
    """Face colours (``visual.kind == "face"``) are baked, each face's colour over its texels — not dropped as a
    geometry-only scan (grey, with a note saying there are no colours)."""
    rgb = _face_colour_ply(tiny, tmp_path / "faces.ply", writer)
    scan = load_scan(import_scan(tmp_path / "faces.ply", tmp_path / "o",
                                 ImportOptions(up="+z", front="-y", bake_px=256)))
    assert scan.source["format"] == "ply-face-colour"
    pos, face_v, _ = obj_lists(scan)
    assert np.abs(pos - obj_lists(tiny)[0]).max() < 1e-6 and len(face_v) == len(rgb)
    want = srgb_decode(rgb.astype(np.float32) / 255.0)  # the file's faces, in order (xatlas keeps it)
    got = sample_texture(scan.diffuse_albedo, scan.uvs[scan.faces].mean(axis=1))  # at each triangle's UV centroid
    err = np.abs(got - want)
    assert np.median(err) < 0.005 and np.percentile(err, 95) < 0.02
    assert any("face colours" in n for n in scan.source["notes"])
    assert not any("no colours" in n for n in scan.source["notes"])


def _face_key(scan) -> np.ndarray:
    """Each face's centroid (µm, rounded) and its diffuse colour at its UV centroid, faces sorted by centroid."""
    pos, face_v, face_vt = obj_lists(scan)
    centroid = np.round(pos[face_v].mean(axis=1) * 1e6)
    colour = sample_texture(scan.diffuse_albedo, np.asarray(scan.uvs)[face_vt].mean(axis=1))
    order = np.lexsort(centroid.T[::-1])
    return np.c_[centroid[order], colour[order]]


def test_uv_texture_ply_is_read_as_a_textured_mesh_or_refused(tiny, tmp_path):
    """A PLY with per-vertex UVs and ``comment TextureFile`` is a textured mesh: its UVs and its texture, not a new
    xatlas layout with grey albedo. Without a texture it names (trimesh writes none), or naming a missing file,
    it is refused with the fix."""
    import trimesh
    from user_scans import world_to_user

    user = world_to_user(np.asarray(tiny.vertices_m), "+z", "-y") * 1000.0  # seam-split: one UV per vertex
    uvs = np.asarray(tiny.uvs)
    cv2.imwrite(str(tmp_path / "skin.png"), srgb_encode_8(tiny.diffuse_albedo)[..., ::-1])

    def write(name: str, comment: str | None) -> Path:
        lines = ["ply", "format ascii 1.0"] + ([f"comment TextureFile {comment}"] if comment else [])
        lines += [f"element vertex {len(user)}", "property float x", "property float y", "property float z",
                  "property float texture_u", "property float texture_v", f"element face {len(tiny.faces)}",
                  "property list uchar int vertex_indices", "end_header"]
        lines += [f"{x:.6f} {y:.6f} {z:.6f} {u:.7f} {v:.7f}" for (x, y, z), (u, v) in zip(user, uvs, strict=True)]
        lines += [f"3 {a} {b} {c}" for a, b, c in np.asarray(tiny.faces)]
        (tmp_path / name).write_text("\n".join(lines) + "\n")
        return tmp_path / name

    scan = load_scan(import_scan(write("tex.ply", "skin.png"), tmp_path / "o", ImportOptions(up="+z", front="-y")))
    assert scan.source["format"] == "ply-texture"
    assert "skin.png" in {f["path"] for f in scan.source["files"]}
    assert scan.diffuse_albedo.shape == tiny.diffuse_albedo.shape
    assert np.abs(scan.diffuse_albedo - tiny.diffuse_albedo).mean() < 0.006  # through 8-bit sRGB PNG
    a, b = _face_key(scan), _face_key(tiny)  # the same faces, each coloured through its own UVs
    assert a.shape == b.shape and np.abs(a[:, :3] - b[:, :3]).max() <= 1.0
    assert np.percentile(np.abs(a[:, 3:] - b[:, 3:]), 95) < 0.02
    for name, comment, words in (("none.ply", None, "names no texture.*export OBJ\\+MTL or GLB"),
                                 ("gone.ply", "gone.png", "'gone.png' not found.*fix the path in the PLY header")):
        with pytest.raises(ScanFormatError, match=words):
            import_scan(write(name, comment), tmp_path / name, ImportOptions(up="+z", front="-y"))
    mesh = trimesh.Trimesh(user, np.asarray(tiny.faces), process=False,
                           visual=trimesh.visual.TextureVisuals(uv=uvs))
    mesh.export(tmp_path / "by_trimesh.ply")  # UVs as s/t, no TextureFile
    with pytest.raises(ScanFormatError, match="names no texture"):
        import_scan(tmp_path / "by_trimesh.ply", tmp_path / "t", ImportOptions(up="+z", front="-y"))


def test_gltf_with_external_files_and_forced_green(tiny, tmp_path, capsys):
    import trimesh

    glb = write_user_glb(tiny, tmp_path / "g" / "Head.glb")
    files = trimesh.load(str(glb), force="scene").export(file_type="gltf")  # {name: bytes}: .gltf, .bin, images
    folder = tmp_path / "external"
    folder.mkdir()
    for name, data in files.items():
        (folder / name).write_bytes(data)
    gltf = next(folder.glob("*.gltf"))
    scan = load_scan(import_scan(gltf, tmp_path / "o"))
    listed = {f["path"]: f["sha256"] for f in scan.source["files"]}
    assert set(listed) == set(files) and all(listed[n] == _sha(folder / n) for n in files)
    a, b = (np.unique(np.round(x.vertices_m, 6), axis=0) for x in (scan, tiny))
    assert a.shape == b.shape and np.abs(a - b).max() < 2e-6
    status, _ = _run_cli(capsys, ["scan", "import", str(glb), "--out", str(tmp_path / "dx"), "--normal-green",
                                  "directx"])
    assert status == 0
    forced = load_scan(tmp_path / "dx" / "Head")
    assert "green convention directx (given)" in " ".join(forced.source["maps"]["normal"]["conversions"])
    flipped = np.array(tiny.normal_map) * np.array([1, -1, 1], np.float32)  # the given convention is obeyed
    assert np.abs(forced.normal_map - flipped).max() < 0.01


def test_object_space_normal_map_converted_from_the_geometry(small, tmp_path):
    from renderers.uv_raster import bake_vertex_attribute, rasterize_uv

    src = write_user_obj(small, tmp_path / "u")
    # the mesh's own normals, in the user frame (Z up, −Y front), painted as an object-space map: in tangent
    # space they are the unperturbed normal (0, 0, 1) everywhere
    from user_scans import world_to_user

    n_user = world_to_user(small.vertex_normals, "+z", "-y")
    tri, bary = rasterize_uv(small.uvs, small.faces, 128)
    painted = bake_vertex_attribute(n_user, small.faces, tri, bary)
    painted /= np.maximum(np.linalg.norm(painted, axis=2, keepdims=True), 1e-6)
    cv2.imwrite(str(src.parent / "Head_Normal.png"), np.round((painted * 0.5 + 0.5) * 65535).astype(np.uint16)[..., ::-1])
    with pytest.raises(ScanFormatError, match="--normal-space object"):
        import_scan(src, tmp_path / "refused", ImportOptions(up="+z", front="-y"))
    scan = load_scan(import_scan(src, tmp_path / "o", ImportOptions(up="+z", front="-y", normal_space="object")))
    inner = cv2.erode((tri >= 0).astype(np.uint8), np.ones((5, 5), np.uint8)).astype(bool)
    z = scan.normal_map[..., 2][inner]
    assert np.median(z) > 0.9999 and np.percentile(z, 1) > 0.995  # within ~6° everywhere, ~0.8° typically
    assert "converted to tangent space" in " ".join(scan.source["maps"]["normal"]["conversions"])
    # a constant direction painted (the face's +Z, i.e. the user's −Y): the tangent-space z is then N·d per texel
    d_user = world_to_user(np.array([0.0, 0.0, 1.0]), "+z", "-y")
    const = np.broadcast_to(d_user.astype(np.float32), painted.shape)
    cv2.imwrite(str(src.parent / "Head_Normal.png"), np.round((const * 0.5 + 0.5) * 65535).astype(np.uint16)[..., ::-1])
    scan = load_scan(import_scan(src, tmp_path / "c", ImportOptions(up="+z", front="-y", normal_space="object")))
    n_dot_d = painted @ d_user  # N·d, N the geometric normals painted above
    got = scan.normal_map[..., 2][inner]
    assert np.ptp(n_dot_d[inner]) > 1.5 and np.abs(got - n_dot_d[inner]).max() < 0.02


def test_scan_json_source_record_is_validated(imported, tmp_path):
    folder = tmp_path / "s"
    shutil.copytree(imported, folder)
    meta = json.loads((folder / "scan.json").read_text())
    assert load_scan(folder).source == meta["source"]  # the record loads back as written
    for bad, match in (({"bogus": 1}, "unknown source key"), ({"files": [{"path": "a"}]}, r"source.files\[0\]"),
                       ({"transform": {"matrix": [[1, 0, 0]]}}, "4x4"), ({"notes": "x"}, "must be a list"), ("", "")):
        (folder / "scan.json").write_text(json.dumps({**meta, "source": {**meta["source"], **bad}}
                                                     if isinstance(bad, dict) else {**meta, "source": bad}))
        with pytest.raises(ScanFormatError, match=match or "non-empty"):
            load_scan(folder)
    # a key of a newer toolkit (as landmarks68_spread_mm is to checkouts before it): refused, naming the way out
    (folder / "scan.json").write_text(json.dumps({**meta, "landmarks68_from_the_future": [0.0] * 68}))
    with pytest.raises(ScanFormatError, match=r"unknown key.*no format version.*update this checkout.*delete the key"):
        load_scan(folder)


def _flat_patch(side_m: float, n: int = 9):
    """A flat square patch in the toolkit frame (facing +Z), UVs spanning the whole tile, plain maps."""
    from renderers.scan import Scan

    g = np.linspace(0.0, 1.0, n)
    u, v = np.meshgrid(g, g)
    uvs = np.stack([u.ravel(), v.ravel()], axis=1)
    verts = np.stack([(u.ravel() - 0.5) * side_m, (v.ravel() - 0.5) * side_m, np.zeros(n * n)], axis=1)
    i = np.arange(n * n).reshape(n, n)
    a, b, c, d = i[:-1, :-1].ravel(), i[:-1, 1:].ravel(), i[1:, 1:].ravel(), i[1:, :-1].ravel()
    faces = np.concatenate([np.stack([a, b, c], 1), np.stack([a, c, d], 1)])
    flat = np.zeros((16, 16, 3), np.float32)
    flat[..., 2] = 1.0
    normals = np.tile([0.0, 0.0, 1.0], (n * n, 1))
    return Scan(scan_id="patch", root=Path("."), vertices_m=verts, faces=faces, uvs=uvs, vertex_normals=normals,
                diffuse_albedo=np.full((16, 16, 3), 0.5, np.float32), specular_albedo=np.ones((16, 16, 3), np.float32),
                normal_map=flat, skin_mask=np.ones((16, 16), np.float32))


def test_bump_height_map_becomes_tangent_normals_of_the_analytic_gradient(tmp_path):
    """A 16-bit grey bump map (``bump -bm``) on a 0.2 m patch written in millimetres: the imported normal map
    equals n ∝ (−∂h/∂x, −∂h/∂y, 1) of the analytic height h = -bm · value mm, x = 0.2 m · u, y = 0.2 m · v."""
    side_m, size, k, amp, bm = 0.2, 256, 3, 0.4, 6.0
    rows, cols = np.mgrid[0:size, 0:size]
    u, v = (cols + 0.5) / size, 1.0 - (rows + 0.5) / size  # texel centres (row 0 = top = v 1)
    w = 2 * np.pi * k
    value = 0.5 + amp * np.sin(w * u) * np.cos(w * v)
    src = write_user_obj(_flat_patch(side_m), tmp_path / "u", height=value, bump_multiplier=bm)
    assert "bump -bm 6 Head_Height.png" in (src.parent / "Head.mtl").read_text()
    scan = load_scan(import_scan(src, tmp_path / "imp", ImportOptions(up="+z", front="-y")))
    m_per_value = bm * 1e-3  # -bm is in the file's units (mm)
    dh_dx = m_per_value * amp * w * np.cos(w * u) * np.cos(w * v) / side_m
    dh_dy = -m_per_value * amp * w * np.sin(w * u) * np.sin(w * v) / side_m
    truth = np.stack([-dh_dx, -dh_dy, np.ones_like(dh_dx)], axis=2)
    truth /= np.linalg.norm(truth, axis=2, keepdims=True)
    got = np.asarray(scan.normal_map, np.float64)
    angle = np.degrees(np.arccos(np.clip((got * truth).sum(axis=2), -1, 1)))
    inner = angle[1:-1, 1:-1]  # the map's border uses one-sided differences
    assert np.degrees(np.arccos(truth[..., 2].min())) > 10  # the relief is steep enough to tell scales apart
    assert inner.max() < 0.25, inner.max()
    assert angle.max() < 2.0, angle.max()
    rec = scan.source["maps"]["normal"]
    assert rec["files"] == ["Head_Height.png"]
    text = " ".join(rec["conversions"])
    assert "bump (height) map converted" in text and "-bm 6" in text and "0.78125 mm" in text  # 200 mm / 256
    assert scan.material.normal_strength == 1.0  # -bm is spent on the heights


def _uv_ply(tiny, path: Path, comments: tuple[str, ...] = (), texnumber: tuple[int, ...] = (),
            colours: np.ndarray | None = None) -> Path:
    """An ASCII PLY of ``tiny`` in user form with per-vertex UVs, the given header comments, optionally a face
    ``texnumber`` (the given pages, cycled over the faces) and vertex colours (8-bit, or float 0-1 if float)."""
    from user_scans import world_to_user

    user = world_to_user(np.asarray(tiny.vertices_m), "+z", "-y") * 1000.0
    uvs = np.asarray(tiny.uvs)
    lines = ["ply", "format ascii 1.0"] + [f"comment {c}" for c in comments]
    lines += [f"element vertex {len(user)}", "property float x", "property float y", "property float z",
              "property float texture_u", "property float texture_v"]
    kind = "float" if colours is not None and colours.dtype.kind == "f" else "uchar"  # float: 0-1
    lines += [f"property {kind} {c}" for c in ("red", "green", "blue")] if colours is not None else []
    lines += [f"element face {len(tiny.faces)}", "property list uchar int vertex_indices"]
    lines += ["property int texnumber"] if texnumber else []
    lines += ["end_header"]
    rgb = colours if colours is not None else np.zeros((len(user), 0), int)
    lines += [" ".join([f"{x:.6f} {y:.6f} {z:.6f} {u:.7f} {v:.7f}", *map(str, c)])
              for (x, y, z), (u, v), c in zip(user, uvs, rgb, strict=True)]
    lines += [f"3 {a} {b} {c}" + (f" {texnumber[i % len(texnumber)]}" if texnumber else "")
              for i, (a, b, c) in enumerate(np.asarray(tiny.faces))]
    path.write_text("\n".join(lines) + "\n")
    return path


def test_uv_ply_with_texture_pages_is_refused_by_name(tiny, tmp_path):
    """Metashape-style PLYs list one ``TextureFile`` per page and give each face a ``texnumber``: reading the first
    page for every face would colour the others wrongly, silently, so either is refused naming what is there."""
    for name in ("p0.png", "p1.png"):
        cv2.imwrite(str(tmp_path / name), srgb_encode_8(tiny.diffuse_albedo)[..., ::-1])
    opts = ImportOptions(up="+z", front="-y")
    two = _uv_ply(tiny, tmp_path / "two.ply", ("TextureFile p0.png", "TextureFile p1.png"))
    with pytest.raises(ScanFormatError, match=r"2 textures \(p0.png, p1.png\).*export OBJ\+MTL or GLB"):
        import_scan(two, tmp_path / "o2", opts)
    paged = _uv_ply(tiny, tmp_path / "paged.ply", ("TextureFile p0.png",), texnumber=(0, 1))
    with pytest.raises(ScanFormatError, match=r"texnumber \(pages 0, 1 for 1 texture"):
        import_scan(paged, tmp_path / "o3", opts)
    beyond = _uv_ply(tiny, tmp_path / "beyond.ply", ("TextureFile p0.png",), texnumber=(1,))
    with pytest.raises(ScanFormatError, match=r"texnumber \(pages 1 for 1 texture"):
        import_scan(beyond, tmp_path / "o4", opts)
    zero = _uv_ply(tiny, tmp_path / "zero.ply", ("TextureFile p0.png",), texnumber=(0,))  # always written, all 0
    assert load_scan(import_scan(zero, tmp_path / "o5", opts)).source["format"] == "ply-texture"
    one = _uv_ply(tiny, tmp_path / "one.ply", ("TextureFile p0.png",))  # the same file with one page is read
    assert load_scan(import_scan(one, tmp_path / "o1", opts)).source["format"] == "ply-texture"


def test_uv_ply_texture_is_found_as_an_mtl_texture_is(tiny, tmp_path):
    """The header's name is resolved like an MTL's: a Windows absolute path that is not here falls back to the file
    of that name beside the PLY (noted); a name differing only in letter case is refused naming the other."""
    cv2.imwrite(str(tmp_path / "a.png"), srgb_encode_8(tiny.diffuse_albedo)[..., ::-1])
    opts = ImportOptions(up="+z", front="-y")
    win = _uv_ply(tiny, tmp_path / "win.ply", ("TextureFile C:\\scans\\a.png",))
    scan = load_scan(import_scan(win, tmp_path / "o1", opts))
    assert scan.source["format"] == "ply-texture" and "a.png" in {f["path"] for f in scan.source["files"]}
    assert np.abs(scan.diffuse_albedo - tiny.diffuse_albedo).mean() < 0.006
    assert any("beside the PLY" in n for n in scan.source["notes"])
    case = _uv_ply(tiny, tmp_path / "case.ply", ("TextureFile A.PNG",))
    with pytest.raises(ScanFormatError, match="'a.png' exists.*letter case.*in the PLY header"):
        import_scan(case, tmp_path / "o2", opts)


def test_uv_ply_with_vertex_colours_and_no_texture_bakes_the_colours(tiny, tmp_path):
    """UVs and vertex colours but no ``TextureFile``: the colours are the surface's, so they are baked (the UVs
    ignored, noted), each vertex's colour read back from the bake at its new UV; without colours it is refused."""
    rgb = srgb_encode_8(sample_texture(tiny.diffuse_albedo, tiny.uvs)).astype(int)  # smooth: the bake can hold it
    want = srgb_decode(rgb.astype(np.float32) / 255.0)
    for name, stored in (("coloured.ply", rgb), ("float.ply", rgb / 255.0)):  # float colours (0-1) read alike
        src = _uv_ply(tiny, tmp_path / name, colours=stored)
        scan = load_scan(import_scan(src, tmp_path / name[:-4], ImportOptions(up="+z", front="-y", bake_px=256)))
        assert scan.source["format"] == "ply-vertex-colour"
        assert any("UVs are ignored" in n for n in scan.source["notes"])
        got = sample_texture(scan.diffuse_albedo, scan.uvs)
        err = np.abs(got - want[scan.source_vertex_ids])
        assert np.median(err) < 0.01 and np.percentile(err, 95) < 0.05, name
    with pytest.raises(ScanFormatError, match="names no texture.*no vertex colours"):
        import_scan(_uv_ply(tiny, tmp_path / "bare.ply"), tmp_path / "b", ImportOptions(up="+z", front="-y"))
