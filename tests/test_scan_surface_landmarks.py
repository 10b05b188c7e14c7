"""scan.json ``landmarks68_surface`` (docs/scan_format.md): landmarks as points on the OBJ's triangles, below the
vertex spacing. Round trip (bytes and values), validation (one line naming the file and key), invariance under
the transforms a mesh goes through (the paper layout's rotation and millimetres; any rotation and scale), and
the mesh's closest point that puts combined landmarks back on the surface."""

from __future__ import annotations

import dataclasses
import json
from pathlib import Path

import numpy as np
import pytest

from renderers.mesh import closest_surface_points
from renderers.scan import (
    ScanFormatError,
    SurfacePoints,
    landmark_vertex_ids,
    load_scan,
    nearest_corners,
    validate_scan,
    without_landmarks,
    write_paper_layout,
    write_scan,
)
from renderers.synth_scan import synth_head


@pytest.fixture(scope="module")
def head():
    """A small procedural head: its landmarks68_surface are its designed landmarks on the triangles."""
    return synth_head(0, texture_size_px=16, resolution=40)


@pytest.fixture(scope="module")
def written(head, tmp_path_factory) -> Path:
    """The head's scan folder as write_scan writes it (the scan.json under test)."""
    folder = tmp_path_factory.mktemp("s") / "head"
    return write_scan(head, folder)


def test_round_trip_keeps_the_points_below_the_vertex_spacing(head, written, tmp_path) -> None:
    sp = head.landmarks68_surface
    assert sp is not None
    back = load_scan(written)
    np.testing.assert_array_equal(back.landmarks68_surface.face_ids, sp.face_ids)
    np.testing.assert_allclose(back.landmarks68_surface.weights, sp.weights, atol=2e-9)
    np.testing.assert_array_equal(back.landmarks68_vertex_ids, head.landmarks68_vertex_ids)
    np.testing.assert_allclose(back.landmarks68_m, head.landmarks68_m, atol=1e-8)
    # the points are not the vertices: the snapping this removes is about a vertex spacing here
    snapped_mm = np.linalg.norm(back.vertices_m[landmark_vertex_ids(back)] - back.landmarks68_m, axis=1) * 1000.0
    assert snapped_mm[17:].mean() > 0.3
    # byte-determinism: the same scan writes the same scan.json, and so does a write of what was loaded
    text = (written / "scan.json").read_bytes()
    assert write_scan(head, tmp_path / "again").joinpath("scan.json").read_bytes() == text
    assert write_scan(back, tmp_path / "loaded").joinpath("scan.json").read_bytes() == text
    entry = json.loads(text)["landmarks68_surface"][0]
    assert isinstance(entry[0], int) and all(round(w, 9) == w for w in entry[1:])


def test_vertex_ids_are_the_nearest_triangle_corners(head) -> None:
    sp = head.landmarks68_surface
    corners = head.vertices_m[head.faces[sp.face_ids]]
    d = np.linalg.norm(corners - head.landmarks68_m[:, None], axis=2)
    ids = landmark_vertex_ids(head)
    np.testing.assert_allclose(np.linalg.norm(head.vertices_m[ids] - head.landmarks68_m, axis=1), d.min(axis=1))
    np.testing.assert_array_equal(nearest_corners(head.vertices_m, head.faces, sp), ids)


def _edit(folder: Path, tmp_path: Path, name: str, change) -> Path:
    out = tmp_path / name
    out.mkdir()
    for f in folder.iterdir():
        (out / f.name).write_bytes(f.read_bytes())
    data = json.loads((out / "scan.json").read_text())
    change(data)
    (out / "scan.json").write_text(json.dumps(data))
    return out


def _set(i: int, k: int, value):
    def change(data: dict) -> None:
        data["landmarks68_surface"][i][k] = value

    return change


CASES = {
    "no vertex ids": (lambda d: d.pop("landmarks68"), "'landmarks68_surface' without 'landmarks68'"),
    "67 entries": (lambda d: d["landmarks68_surface"].pop(), "must be a list of 68 [triangle index, w1, w2]"),
    "two numbers": (lambda d: d["landmarks68_surface"][3].pop(), "must be a list of 68 [triangle index, w1, w2]"),
    "float triangle": (_set(5, 0, 1.0), "must be a list of 68"),
    "bool weight": (_set(5, 1, True), "must be a list of 68"),
    "triangle outside": (_set(7, 0, 10**7), "landmarks68_surface[7] triangle 10000000 is outside the"),
    "negative weight": (_set(9, 1, -0.25), "landmarks68_surface[9] weights -0.25"),
    "weights above 1": (
        lambda d: d["landmarks68_surface"].__setitem__(11, [d["landmarks68_surface"][11][0], 0.7, 0.6]),
        "landmarks68_surface[11] weights 0.7, 0.6 must be in [0, 1] with w1 + w2 <= 1",
    ),
    "id not a corner": (lambda d: d["landmarks68"].__setitem__(13, d["landmarks68"][40]), "landmarks68[13] = "),
    "unknown key": (
        lambda d: d.__setitem__("landmarks68_barycentric", []),
        "unknown key(s) ['landmarks68_barycentric']",
    ),
}


@pytest.mark.parametrize("case", sorted(CASES))
def test_malformed_surface_is_refused_in_one_line_naming_file_and_key(written, tmp_path, case) -> None:
    change, message = CASES[case]
    folder = _edit(written, tmp_path, "bad", change)
    with pytest.raises(ScanFormatError) as err:
        load_scan(folder)
    text = str(err.value)
    assert text.startswith(str((folder / "scan.json").resolve())) and message in text and "\n" not in text


def test_weights_rounded_over_one_are_accepted(written, tmp_path) -> None:
    def change(data: dict) -> None:  # 0.5 + 0.5000000004: a sum that rounding may leave just above 1
        data["landmarks68_surface"][20][1:] = [0.5, 0.5000000004]

    back = load_scan(_edit(written, tmp_path, "round", change))
    w = back.landmarks68_surface.weights[20]
    assert np.all(w >= 0) and abs(w.sum() - 1.0) < 1e-15


def test_paper_layout_rotation_and_millimetres_keep_the_points(head, tmp_path) -> None:
    # the loader turns and scales the paper layout's vertices; the stored barycentrics follow them, positions
    # written in the file's frame would not
    back = load_scan(write_paper_layout(head, tmp_path / "paper", units_per_metre=1000.0))
    np.testing.assert_array_equal(back.landmarks68_surface.face_ids, head.landmarks68_surface.face_ids)
    np.testing.assert_allclose(back.landmarks68_m, head.landmarks68_m, atol=1e-8)


def test_points_follow_any_rotation_and_scale(head) -> None:
    rng = np.random.default_rng(np.random.SeedSequence([19]))
    q, _ = np.linalg.qr(rng.normal(size=(3, 3)))
    m = q * (np.sign(np.linalg.det(q)) * 25.4)  # a proper rotation, inches
    t = rng.normal(size=3)
    moved = head.landmarks68_surface.interpolate(head.vertices_m @ m.T + t, head.faces)
    np.testing.assert_allclose(moved, head.landmarks68_m @ m.T + t, atol=1e-12)


def test_in_memory_scan_must_agree_with_its_surface_points(head, tmp_path) -> None:
    stale = dataclasses.replace(head, vertices_m=head.vertices_m * 1.01)  # moved, landmarks68_m left behind
    with pytest.raises(ValueError, match="landmarks68_m must be the landmarks68_surface points"):
        write_scan(stale, tmp_path / "stale")
    with pytest.raises(ValueError, match="needs landmarks68_vertex_ids"):
        validate_scan(dataclasses.replace(head, landmarks68_m=None, landmarks68_vertex_ids=None))
    bare = without_landmarks(head)
    validate_scan(bare)
    back = load_scan(write_scan(bare, tmp_path / "bare"))
    assert back.landmarks68_m is None and back.landmarks68_surface is None
    assert "landmarks68_surface" not in json.loads((tmp_path / "bare" / "scan.json").read_text())


def test_closest_surface_points_against_a_dense_sampling(head) -> None:
    # points off the surface by up to 3 mm: the closest point found is at least as close as any of a dense
    # barycentric sampling of every triangle, and its triangle and weights reproduce it
    rng = np.random.default_rng(np.random.SeedSequence([5]))
    q = head.landmarks68_m + rng.normal(scale=0.0015, size=(68, 3))
    fid, w, pts = closest_surface_points(head.vertices_m, head.faces, q)
    np.testing.assert_allclose(SurfacePoints(fid, w).interpolate(head.vertices_m, head.faces), pts, atol=1e-12)
    assert np.all((w >= 0) & (w <= 1)) and np.allclose(w.sum(axis=1), 1.0)
    g = np.linspace(0.0, 1.0, 7)
    a, b = np.meshgrid(g, g)
    keep = a + b <= 1.0
    bary = np.c_[1.0 - a[keep] - b[keep], a[keep], b[keep]]
    samples = np.einsum("sk,fkc->fsc", bary, head.vertices_m[head.faces]).reshape(-1, 3)
    from scipy.spatial import cKDTree

    dense, _ = cKDTree(samples).query(q)
    assert np.all(np.linalg.norm(pts - q, axis=1) <= dense + 1e-12)
    # a point on the surface is its own closest point
    _, _, same = closest_surface_points(head.vertices_m, head.faces, head.landmarks68_m)
    np.testing.assert_allclose(same, head.landmarks68_m, atol=1e-12)


def test_scan_check_names_the_landmark_record(head, written, tmp_path, capsys) -> None:
    import argparse

    from renderers import scan_cli

    parser = argparse.ArgumentParser(prog="datagen")
    scan_cli.register(parser.add_subparsers())
    vertex_only = _edit(written, tmp_path, "ids", lambda d: d.pop("landmarks68_surface"))
    bare = write_scan(without_landmarks(head), tmp_path / "bare")
    for folder, kind in ((written, "surface"), (vertex_only, "vertices"), (bare, "no")):
        capsys.readouterr()
        args = parser.parse_args(["scan", "check", str(folder)])
        assert args.func(args) == 0
        assert f" landmarks={kind} " in capsys.readouterr().out
