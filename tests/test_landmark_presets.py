"""The FLAME topology preset (datagen.landmark_presets_flame, registered in datagen.scan_landmarks.PRESETS).

FLAME's model files are licensed and stay out of the repository, so the meshes here are synthesised: 5023
vertices and 9976 triangles of which only the 67 landmark triangles are FLAME's (the preset's fingerprint), the
landmark vertices placed at a procedural head's designed landmarks (renderers.synth_scan, a plausible face), the
other triangles random. Such a mesh must get exactly the sourced ids; the same vertices with the landmark
triangles wired otherwise (5023 vertices, 9976 triangles, a plausible face at the ids) must not.
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from datagen import landmark_presets_flame as flame
from datagen import landmark_presets_ict as ict
from datagen import scan_landmarks as sl
from renderers.mesh import area_weighted_normals
from renderers.scan import Scan, load_scan, write_scan
from renderers.synth_scan import synth_head

IDS = np.asarray(flame.FLAME_LANDMARKS68, np.int64)
TRIANGLES = np.asarray(flame.FLAME_LANDMARK_TRIANGLES, np.int64)


@pytest.fixture(scope="module")
def designed_m() -> np.ndarray:
    """A plausible face: the designed 68 landmarks of a small procedural head (our frame, metres)."""
    return np.asarray(synth_head(0, texture_size_px=16, resolution=32).landmarks68_m, np.float64)


def _flame_like(designed_m: np.ndarray, seed: int = 0, rewire: bool = False) -> tuple[np.ndarray, np.ndarray]:
    """(vertices (5023, 3), triangles (9976, 3)): each landmark vertex at its designed point, its triangle's
    other corners 1 mm around it, every other vertex inside the head, filler triangles (a strip, then random)
    among those. ``rewire``: the landmark triangles' other corners shuffled between the triangles (same
    vertices, counts and landmark positions; not FLAME's structure)."""
    rng = np.random.default_rng(seed)
    n = flame.FLAME_VERTEX_COUNT
    v = designed_m.mean(axis=0) - np.array([0.0, 0.0, 0.05]) + rng.uniform(-0.03, 0.03, (n, 3))
    for k, tri in enumerate(TRIANGLES):
        v[tri] = designed_m[k] + rng.normal(0.0, 0.001, (3, 3))
    v[IDS] = designed_m
    tris = np.unique(np.sort(TRIANGLES, axis=1), axis=0)  # 67: landmarks 54 and 64 share a triangle
    if rewire:
        free = ~np.isin(tris, IDS)
        tris[free] = rng.permutation(tris[free])
    rest = rng.permutation(np.setdiff1d(np.arange(n), TRIANGLES))
    strip = rest[np.arange(len(rest) - 2)[:, None] + np.arange(3)]  # uses every other vertex
    m, k = flame.FLAME_TRIANGLE_COUNT - len(tris) - len(strip), len(rest)
    step = rng.integers(1, k // 2, (m, 2))  # three distinct positions along ``rest`` per triangle
    extra = rest[(rng.integers(0, k, m)[:, None] + np.concatenate([np.zeros((m, 1), np.int64), step.cumsum(1)], 1)) % k]
    filler = np.concatenate([strip, extra])
    return v, np.concatenate([tris, filler])


def _scan(v: np.ndarray, f: np.ndarray, src: np.ndarray | None = None) -> Scan:
    grey = np.full((8, 8, 3), 0.5, np.float32)
    flat = np.zeros((8, 8, 3), np.float32)
    flat[..., 2] = 1.0
    return Scan(
        scan_id="flame-like",
        root=Path("."),
        vertices_m=v,
        faces=f,
        uvs=np.full((len(v), 2), 0.5),
        vertex_normals=area_weighted_normals(v, f),
        diffuse_albedo=grey,
        specular_albedo=grey,
        normal_map=flat,
        skin_mask=np.ones((8, 8), np.float32),
        source_vertex_ids=src,
    )


def _seam_split(v: np.ndarray, f: np.ndarray, dup: np.ndarray, rng: np.random.Generator) -> Scan:
    """The mesh split at UV seams as a loader does: vertices re-ordered, the ``dup`` vertices duplicated and each
    copy used by some of their triangles, source ids back to the ``v`` list."""
    src = np.concatenate([np.arange(len(v)), dup])[rng.permutation(len(v) + len(dup))]
    first, last = np.empty(len(v), np.int64), np.empty(len(v), np.int64)
    first[src[::-1]] = np.arange(len(src))[::-1]
    last[src] = np.arange(len(src))
    split = first[f]
    seam = np.flatnonzero(np.isin(f, dup).any(axis=1))[::2]
    split[seam] = last[f[seam]]
    assert not np.array_equal(split[seam], first[f[seam]])
    return _scan(v[src], split, src)


def test_sourced_numbers_hang_together():
    """Each landmark id is a corner of its sourced triangle, the ids are distinct vertices of FLAME's list, one
    triangle index always names the same corners, and the registered preset carries these numbers."""
    assert len(IDS) == len(flame.FLAME_LANDMARK_FACE_IDS) == len(TRIANGLES) == 68
    assert np.all(np.any(TRIANGLES == IDS[:, None], axis=1))
    assert len(set(IDS.tolist())) == 68 and 0 <= IDS.min() and IDS.max() < flame.FLAME_VERTEX_COUNT
    assert max(flame.FLAME_LANDMARK_FACE_IDS) < flame.FLAME_TRIANGLE_COUNT
    # one triangle index, one triangle: the face ids and the corner triples agree with each other
    by_face: dict[int, tuple[int, int, int]] = {}
    for fid, tri in zip(flame.FLAME_LANDMARK_FACE_IDS, flame.FLAME_LANDMARK_TRIANGLES, strict=True):
        assert by_face.setdefault(fid, tri) == tri
    preset = next(p for p in sl.PRESETS if p.name == "flame")
    assert preset.landmarks68 == flame.FLAME_LANDMARKS68 and preset.vertex_counts is None  # any count above the ids


def test_flame_topology_gets_exactly_the_sourced_ids(designed_m):
    v, f = _flame_like(designed_m)
    hit = sl.preset_landmarks(_scan(v, f))
    assert hit is not None and hit[0].name == "flame"
    assert hit[1].tolist() == list(flame.FLAME_LANDMARKS68)
    found = sl.from_preset(_scan(v, f), hit[1])
    assert np.allclose(found.positions_m, designed_m)  # the designed face, at the preset's ids
    # exporters that re-sort triangles or rotate their corners keep the topology
    rng = np.random.default_rng(1)
    g = np.roll(f[rng.permutation(len(f))], 1, axis=1)
    assert sl.preset_landmarks(_scan(v, g)) is not None
    hit = sl.preset_landmarks(_seam_split(v, f, IDS[:20], rng))  # split at UV seams: the same answer
    assert hit is not None and hit[1].tolist() == list(flame.FLAME_LANDMARKS68)


def test_5023_vertices_with_another_structure_is_not_flame(designed_m):
    v, f = _flame_like(designed_m, rewire=True)
    assert flame.flame_topology_problem(f, len(v)) is not None
    assert sl.plausible_face(v[IDS]) is None  # the ids alone would pass: the structure decides
    assert sl.preset_landmarks(_scan(v, f)) is None
    v, f = _flame_like(designed_m)
    assert "1 of FLAME's 67" in flame.flame_topology_problem(f[1:], len(v))  # a landmark triangle gone
    assert sl.preset_landmarks(_scan(v, f[1:])) is None
    # FLAME's structure but not a face toward +Z: refused by the plausibility check, detection takes over
    assert sl.preset_landmarks(_scan(v * np.array([1.0, -1.0, -1.0]), f)) is None


def test_flame_scan_folder_is_annotated_from_the_preset(designed_m, tmp_path: Path):
    from datagen.scan_landmarks_cli import annotate

    v, f = _flame_like(designed_m, seed=2)
    folder = write_scan(_scan(v, f, np.arange(len(v))), tmp_path / "flame")  # source ids: keep the v order
    summary = annotate(folder)  # no renders: the preset gives the landmarks
    assert summary["preset"] == "flame"
    data = json.loads((folder / "scan.json").read_text())
    assert data["landmarks68"] == list(flame.FLAME_LANDMARKS68)
    assert "landmarks68_surface" not in data
    back = load_scan(folder)
    assert np.allclose(back.landmarks68_m, designed_m, atol=1e-6) and np.all(back.landmarks68_confidence == 1.0)
    assert back.landmarks68_vertex_ids.tolist() == list(flame.FLAME_LANDMARKS68)


def test_cut_down_flame_keeps_the_preset_and_renumbered_flame_does_not(designed_m):
    """DECA's head_template without the eyeballs keeps FLAME's ids 0-3930 and their faces (3931 vertices, fewer
    triangles); appended vertices and triangles (teeth) keep them too: the preset still applies. The same mesh with
    its vertices renumbered holds the same shapes but not FLAME's triangles: no preset."""
    v, f = _flame_like(designed_m, seed=3)
    keep = 3931
    cut = f[np.all(f < keep, axis=1)]
    assert len(cut) < flame.FLAME_TRIANGLE_COUNT and int(cut.max()) < keep  # faces on the dropped vertices gone
    hit = sl.preset_landmarks(_scan(v[:keep], cut))
    assert hit is not None and hit[0].name == "flame" and hit[1].tolist() == list(flame.FLAME_LANDMARKS68)
    n = len(v)
    teeth_v = np.concatenate([v, v[:40] + np.array([0.0, 0.0, -0.01])])
    teeth_f = np.concatenate([f, n + np.arange(38)[:, None] + np.arange(3)])
    hit = sl.preset_landmarks(_scan(teeth_v, teeth_f))
    assert hit is not None and hit[0].name == "flame"
    perm = np.random.default_rng(4).permutation(keep)  # new index of each old vertex
    renumbered_v = np.empty_like(v[:keep])
    renumbered_v[perm] = v[:keep]
    renumbered_f = perm[cut]
    assert flame.flame_topology_problem(renumbered_f, keep) is not None
    assert sl.preset_landmarks(_scan(renumbered_v, renumbered_f)) is None


def _wrapping_triangle(key: int, n: int) -> np.ndarray | None:
    """Sorted corners (x <= y <= z < n) whose base-n key wraps (int64) onto ``key``, or None for this n."""
    for wraps in (1, 2, 3):
        x, rest = divmod(key + wraps * 2**64, n * n)
        y, z = divmod(rest, n)
        if x <= y <= z < n:
            return np.array([x, y, z], np.int64)
    return None


def test_a_mesh_of_millions_of_vertices_cannot_pass_for_flame_by_a_wrapped_key(designed_m):
    """The fingerprint keyed each triangle in base max(#vertices, 5023): above ~2.1 M vertices the key overflowed
    int64, and a triangle far from FLAME's ids could stand in for a missing landmark triangle."""
    v, f = _flame_like(designed_m, seed=5)
    gone = np.sort(np.asarray(flame.FLAME_LANDMARK_TRIANGLES[0], np.int64))
    rest = f[~np.all(np.sort(f, axis=1) == gone, axis=1)]
    assert len(rest) == len(f) - 1 and "1 of FLAME's 67" in flame.flame_topology_problem(rest, len(v))
    key = int((gone[0] * 5023 + gone[1]) * 5023 + gone[2])
    for n in range(2_650_000, 4_000_000, 997):  # the old base was the vertex count: find one that wraps onto it
        old_key = int((gone[0] * n + gone[1]) * n + gone[2])
        spoof = _wrapping_triangle(old_key, n)
        if spoof is not None:
            break
    assert spoof is not None and key != old_key
    x, y, z = (int(c) for c in spoof)
    assert ((x * n + y) * n + z + 2**63) % 2**64 - 2**63 == old_key  # int64's wrap: the old fingerprint's collision
    assert "1 of FLAME's 67" in flame.flame_topology_problem(np.concatenate([rest, spoof[None]]), n)
    assert flame.flame_topology_problem(np.concatenate([f, spoof[None]]), n) is None  # extra vertices: still FLAME


def test_a_scan_of_another_topology_is_no_info_line(designed_m, caplog):
    import logging

    v, f = _flame_like(designed_m, rewire=True)
    with caplog.at_level(logging.DEBUG, logger="datagen.scan_landmarks"):
        assert sl.preset_landmarks(_scan(v, f)) is None
    said = [r for r in caplog.records if "not this topology" in r.getMessage()]
    assert said and all(r.levelno == logging.DEBUG for r in said)


# --------------------------------------------------------------------------- ICT-FaceKit (datagen.landmark_presets_ict)
# ICT-FaceKit's mesh is MIT but ~2.5 MB and not fetched at test time: the meshes below carry only its fingerprint
# (the 272 quads around the 68 landmark ids, triangulated) with synthetic positions, the rest a random strip.

ICT_IDS = np.asarray(ict.ICT_LANDMARKS68, np.int64)
ICT_QUADS = np.asarray(ict.ICT_LANDMARK_QUADS, np.int64)


def _ict_like(
    designed_m: np.ndarray, n_vertices: int, seed: int = 0, rewire: bool = False
) -> tuple[np.ndarray, np.ndarray]:
    """(vertices (n, 3), triangles): each landmark vertex at its designed point, the other corners of its quads
    1 mm around it, every other vertex inside the head; each quad split on a random diagonal, then a strip over
    the other vertices, triangles shuffled and their corners rotated. ``rewire``: the quads' non-landmark
    corners shuffled between the quads (same vertices, count and landmark positions; not ICT's structure)."""
    rng = np.random.default_rng(seed)
    v = designed_m.mean(axis=0) - np.array([0.0, 0.0, 0.05]) + rng.uniform(-0.03, 0.03, (n_vertices, 3))
    quads = ICT_QUADS.copy()
    for k, i in enumerate(ICT_IDS):
        around = np.unique(quads[np.any(quads == i, axis=1)])
        v[around] = designed_m[k] + rng.normal(0.0, 0.001, (len(around), 3))
    v[ICT_IDS] = designed_m
    if rewire:
        free = ~np.isin(quads, ICT_IDS)
        quads[free] = rng.permutation(quads[free])
    diag = rng.integers(0, 2, len(quads)).astype(bool)  # split on a-c or on b-d
    tris = np.concatenate([np.where(diag[:, None], quads[:, [0, 1, 2]], quads[:, [0, 1, 3]]),
                           np.where(diag[:, None], quads[:, [0, 2, 3]], quads[:, [1, 2, 3]])])  # fmt: skip
    rest = rng.permutation(np.setdiff1d(np.arange(n_vertices), quads))
    strip = rest[np.arange(len(rest) - 2)[:, None] + np.arange(3)]
    f = np.concatenate([tris, strip])
    return v, np.roll(f[rng.permutation(len(f))], int(rng.integers(0, 3)), axis=1)


def test_ict_sourced_numbers_hang_together():
    """68 distinct ids; each landmark is an interior corner of its four quads, which close around it (each edge
    out of it in two of them, once each way: one consistently oriented fan); no two landmarks share a quad;
    every corner lies in the narrow face area (ids < 6706), so all three variants carry the fingerprint; the
    registered preset carries these numbers and no vertex count."""
    table = ict._ICT_TABLE
    assert len(ICT_IDS) == 68 == len(set(ICT_IDS.tolist())) and len(ICT_QUADS) == 68 * 4
    for i, quads in table:
        q = np.asarray(quads, np.int64)
        assert q.shape == (4, 4) and np.all(np.count_nonzero(q == i, axis=1) == 1)
        out, back = [], []
        for quad in q.tolist():
            k = quad.index(i)
            out.append(quad[(k + 1) % 4])  # directed edge i -> next corner
            back.append(quad[(k - 1) % 4])  # directed edge previous corner -> i
        assert sorted(out) == sorted(back) and len(set(out)) == 4  # each neighbour once each way: a closed fan
    assert int(ICT_QUADS.max()) < ict.ICT_VERTEX_COUNTS["narrow face area"]
    preset = next(p for p in sl.PRESETS if p.name == "ict-facekit")
    assert preset.landmarks68 == ict.ICT_LANDMARKS68 and preset.vertex_counts is None
    assert preset.topology_check is ict.ict_topology_problem


@pytest.mark.parametrize("variant", ["full", "face area", "narrow face area"])
def test_ict_variants_get_exactly_the_ids(designed_m, variant):
    v, f = _ict_like(designed_m, ict.ICT_VERTEX_COUNTS[variant], seed=len(variant))
    assert ict.ict_topology_problem(f, len(v)) is None
    hit = sl.preset_landmarks(_scan(v, f))
    assert hit is not None and hit[0].name == "ict-facekit" and hit[1].tolist() == list(ict.ICT_LANDMARKS68)
    assert np.allclose(sl.from_preset(_scan(v, f), hit[1]).positions_m, designed_m)
    assert flame.flame_topology_problem(f, len(v)) is not None  # and it is not FLAME
    split = _seam_split(v, f, ICT_IDS[::3], np.random.default_rng(11))  # split at UV seams: the same answer
    hit = sl.preset_landmarks(split)
    assert hit is not None and hit[0].name == "ict-facekit" and hit[1].tolist() == list(ict.ICT_LANDMARKS68)


def test_ict_with_an_extra_part_keeps_the_preset(designed_m):
    """A face-area mesh with a part appended (vertices and triangles after ICT's, e.g. a cap or a prop) has a
    count of no variant: the old count rule missed it, the fingerprint keeps it."""
    v, f = _ict_like(designed_m, ict.ICT_VERTEX_COUNTS["face area"], seed=6)
    n, extra = len(v), 300
    part_v = np.concatenate([v, v[:extra] + np.array([0.0, 0.1, 0.0])])
    part_f = np.concatenate([f, n + np.arange(extra - 2)[:, None] + np.arange(3)])
    assert len(part_v) not in ict.ICT_VERTEX_COUNTS.values()
    hit = sl.preset_landmarks(_scan(part_v, part_f))
    assert hit is not None and hit[0].name == "ict-facekit" and hit[1].tolist() == list(ict.ICT_LANDMARKS68)


def test_renumbered_ict_is_refused(designed_m):
    """The same mesh with its vertices renumbered: all of them (the landmarks move away from the ids), or all
    but the landmark vertices (a plausible face stays at the ids, only the numbering of their neighbours
    changes): not ICT's quads, no preset."""
    v, f = _ict_like(designed_m, ict.ICT_VERTEX_COUNTS["face area"], seed=7)
    rng = np.random.default_rng(8)
    others = np.setdiff1d(np.arange(len(v)), ICT_IDS)
    keep_ids = np.arange(len(v))  # landmark ids kept, every other vertex renumbered
    keep_ids[others] = others[rng.permutation(len(others))]
    for perm in (rng.permutation(len(v)), keep_ids):  # new index of each old vertex
        w = np.empty_like(v)
        w[perm] = v
        assert "272 of ICT-FaceKit's 272" in ict.ict_topology_problem(perm[f], len(v))
        assert sl.preset_landmarks(_scan(w, perm[f])) is None
    assert sl.plausible_face(w[ICT_IDS]) is None  # the last one's ids alone would pass: the numbering decides


@pytest.mark.parametrize("variant", ["full", "face area", "narrow face area"])
def test_ict_counts_with_another_structure_are_not_ict(designed_m, variant):
    """ICT's vertex count and a plausible face at ICT's ids (what the old count rule took), other quads: no."""
    v, f = _ict_like(designed_m, ict.ICT_VERTEX_COUNTS[variant], seed=9, rewire=True)
    assert len(v) == ict.ICT_VERTEX_COUNTS[variant] and sl.plausible_face(v[ICT_IDS]) is None
    assert ict.ict_topology_problem(f, len(v)) is not None
    assert sl.preset_landmarks(_scan(v, f)) is None


def test_one_ict_quad_gone_or_split_otherwise_is_not_ict(designed_m):
    v, f = _ict_like(designed_m, ict.ICT_VERTEX_COUNTS["narrow face area"], seed=10)
    a, b, c, d = (int(x) for x in ICT_QUADS[5])
    in_quad = np.all(np.isin(f, [a, b, c, d]), axis=1)
    assert np.count_nonzero(in_quad) == 2
    assert "1 of ICT-FaceKit's 272" in ict.ict_topology_problem(f[~in_quad], len(v))
    # the quad's two triangles on different diagonals (one of each split) do not make it
    odd = np.concatenate([f[~in_quad], [[a, b, c], [b, c, d]]])
    assert "1 of ICT-FaceKit's 272" in ict.ict_topology_problem(odd, len(v))
    assert sl.preset_landmarks(_scan(v, odd)) is None


def test_ict_scan_folder_is_annotated_from_the_preset(designed_m, tmp_path: Path):
    from datagen.scan_landmarks_cli import annotate

    v, f = _ict_like(designed_m, ict.ICT_VERTEX_COUNTS["narrow face area"], seed=12)
    folder = write_scan(_scan(v, f, np.arange(len(v))), tmp_path / "ict")
    assert annotate(folder)["preset"] == "ict-facekit"  # no renders: the preset gives the landmarks
    back = load_scan(folder)
    assert back.landmarks68_vertex_ids.tolist() == list(ict.ICT_LANDMARKS68)
    assert np.allclose(back.landmarks68_m, designed_m, atol=1e-6)


def test_an_ict_mesh_in_a_paper_layout_folder_gets_the_ict_preset(designed_m, monkeypatch):
    """ICT-FaceKit comes before the paper's release in ``PRESETS``, and that order is meant: ICT is recognised by a
    fingerprint of the mesh itself (the 272 quads around its landmarks), the paper's preset only by the folder's
    layout and a large enough vertex count (no topology check), so a mesh that carries ICT's fingerprint is ICT's
    in whatever folder it sits, and the paper's ids into it would be arbitrary vertices. The mesh here is made so
    that both presets' landmarks form a plausible face (the paper's ids placed at the designed points too): with
    the order reversed the paper's preset takes it, so the order alone decides."""
    paper = next(p for p in sl.PRESETS if p.name == "opendelight-release")
    v, f = _ict_like(designed_m, ict.ICT_VERTEX_COUNTS["narrow face area"], seed=13)
    v[np.asarray(paper.landmarks68, np.int64)] = designed_m
    v[ICT_IDS] = designed_m
    hit = sl.preset_landmarks(_scan(v, f), layout="paper")
    assert hit is not None and hit[0].name == "ict-facekit" and hit[1].tolist() == list(ict.ICT_LANDMARKS68)
    monkeypatch.setattr(sl, "PRESETS", tuple(reversed(sl.PRESETS)))
    hit = sl.preset_landmarks(_scan(v, f), layout="paper")
    assert hit is not None and hit[0].name == "opendelight-release"  # both fit: the order is what decides


def test_ict_module_carries_the_mit_notice():
    """ICT-FaceKit's MIT licence asks that its copyright and permission notice be included with substantial portions:
    the module that cites its numbers carries the copyright line, the grant, its condition and the disclaimer."""
    text = " ".join(ict.__doc__.split())
    for part in (
        "Copyright (c) 2020 USC Institute for Creative Technologies",
        "Permission is hereby granted, free of charge, to any person obtaining a copy of this software and associated "
        'documentation files (the "Software"), to deal in the Software without restriction, including without '
        "limitation the rights to use, copy, modify, merge, publish, distribute, sublicense, and/or sell copies of "
        "the Software, and to permit persons to whom the Software is furnished to do so, subject to the following "
        "conditions:",
        "The above copyright notice and this permission notice shall be included in all copies or substantial "
        "portions of the Software.",
        'THE SOFTWARE IS PROVIDED "AS IS", WITHOUT WARRANTY OF ANY KIND, EXPRESS OR IMPLIED, INCLUDING BUT NOT '
        "LIMITED TO THE WARRANTIES OF MERCHANTABILITY, FITNESS FOR A PARTICULAR PURPOSE AND NONINFRINGEMENT. IN NO "
        "EVENT SHALL THE AUTHORS OR COPYRIGHT HOLDERS BE LIABLE FOR ANY CLAIM, DAMAGES OR OTHER LIABILITY, WHETHER "
        "IN AN ACTION OF CONTRACT, TORT OR OTHERWISE, ARISING FROM, OUT OF OR IN CONNECTION WITH THE SOFTWARE OR "
        "THE USE OR OTHER DEALINGS IN THE SOFTWARE.",
    ):
        assert part in text, part
