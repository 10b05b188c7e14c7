"""`count_obj_vertices` (the start-up check's vertex count) agrees with `read_obj` on the line forms where the old
byte scan did not (CR-only endings, a form feed before `v`, a comment continued by a backslash), and `read_obj`
keeps the first vertex of a file with a UTF-8 byte-order mark."""

from __future__ import annotations

import json

import numpy as np
import pytest

import renderers.exchange.obj as obj_module
from renderers.exchange.obj import count_obj_vertices, read_obj

_VERTS = ["v 0 0 0", "v 1 0 0", "v 0 1 0", "v 1 1 0"]
_REST = ["vt 0 0", "vt 1 0", "vt 0 1", "vt 1 1", "f 1/1 2/2 3/3", "f 2/2 4/4 3/3"]


def _body(sep: str = "\n") -> str:
    return sep.join(_VERTS + _REST) + sep


CASES = {
    "cr_only": _body("\r"),
    "crlf": _body("\r\n"),
    "form_feed_before_v": _body().replace("v 1 0 0", "\fv 1 0 0"),
    "comment_ending_in_backslash": _body().replace("v 1 0 0", "v 1 0 0\n# a comment \\\nv 7 7 7"),
    "indented_and_tab": _body().replace("v 1 0 0", "  v\t1 0 0"),
    "no_break_space_after_v": _body().replace("v 1 0 0", "v\xa01 0 0"),
    "line_separator": _body().replace("\nv 1 1 0", "\u2028v 1 1 0"),
    "bom": "\ufeff" + _body(),
}


@pytest.mark.parametrize("name", sorted(CASES))
def test_the_count_is_the_number_of_vertices_read_obj_reads(tmp_path, name):
    path = tmp_path / f"{name}.obj"
    path.write_bytes(CASES[name].encode("utf-8"))
    n_read = read_obj(path).positions.shape[0]
    assert count_obj_vertices(path) == n_read


def test_a_byte_order_mark_does_not_hide_the_first_vertex(tmp_path):
    path = tmp_path / "bom.obj"
    path.write_bytes(b"\xef\xbb\xbf" + _body().encode())
    mesh = read_obj(path)
    assert mesh.positions.shape[0] == len(_VERTS)
    np.testing.assert_array_equal(mesh.positions[0], [0.0, 0.0, 0.0])


def test_counting_across_chunk_cuts_and_stopping_early(tmp_path, monkeypatch):
    """Tiny chunks put every cut inside a line, a CRLF or a backslash-newline: the count is unchanged; with
    ``stop_above`` it returns once past it (a lower bound above it), the exact count when the file has fewer."""
    text = "# head \\\nv 9 9 9\r\n" + _body("\r\n") + "v 2 2 2\r" + "# tail \\\r\nv 3 3 3\r\n"
    path = tmp_path / "m.obj"
    path.write_bytes(text.encode())
    exact = read_obj(path).positions.shape[0]
    assert exact == len(_VERTS) + 1  # the two continued comments swallow their v; "v 2 2 2" counts
    for chunk in (1, 2, 3, 5, 7, 64):
        monkeypatch.setattr(obj_module, "_COUNT_CHUNK_CHARS", chunk)
        assert count_obj_vertices(path) == exact, chunk
        assert count_obj_vertices(path, stop_above=exact - 1) == exact
        assert count_obj_vertices(path, stop_above=exact + 10) == exact
        assert count_obj_vertices(path, stop_above=1) >= 2
        if chunk <= 7:  # small reads: it stops before the end (the bound is a lower bound, not the count)
            assert count_obj_vertices(path, stop_above=1) < exact, chunk


def test_the_start_up_check_accepts_a_cr_only_scan_that_loads(tmp_path):
    """The byte scan counted 1 vertex in a CR-only OBJ: `datagen pairs scans` refused ("outside the 1 vertices")
    a scan that load_scan reads."""
    from datagen.pairs.sources.scan import check_scans_at_start
    from renderers.scan import load_scan, write_scan
    from renderers.synth_scan import synth_head

    folder = write_scan(synth_head(0, texture_size_px=16, resolution=24), tmp_path / "head")
    mesh = next(p for p in folder.iterdir() if p.suffix == ".obj")
    mesh.write_bytes(mesh.read_bytes().replace(b"\r\n", b"\n").replace(b"\n", b"\r"))
    assert b"\n" not in mesh.read_bytes()
    n_v = read_obj(mesh).positions.shape[0]
    assert max(json.loads((folder / "scan.json").read_text())["landmarks68"]) > 0
    assert count_obj_vertices(mesh) == n_v
    assert set(check_scans_at_start({"head": str(folder)})) == {"head"}
    assert load_scan(folder).landmarks68_m is not None


def test_random_mixes_of_line_forms_count_what_read_obj_reads(tmp_path, monkeypatch):
    """Seeded mixes of record forms and line endings, read in small chunks: always read_obj's vertex count."""
    lines = [
        "v 1 2 3",
        "  v 1 2 3",
        "\tv\t1 2 3",
        "v\xa01 2 3",
        "\x1fv 1 2 3",
        "# c \\",
        "# c",
        "vt 0 0",
        "vn 0 0 1",
        "",
        "g head",
    ]
    ends = ["\n", "\r\n", "\r", "\f", "\x0b", "\x1c", "\x85", "\u2028"]
    rng = np.random.default_rng(8)
    for k in range(40):
        picks = rng.integers(0, len(lines), 12), rng.integers(0, len(ends), 12)
        text = "".join(lines[i] + ends[j] for i, j in zip(*picks, strict=True)) + _body()
        path = tmp_path / f"mix{k}.obj"
        path.write_bytes(text.encode("utf-8"))
        monkeypatch.setattr(obj_module, "_COUNT_CHUNK_CHARS", int(rng.integers(1, 40)))
        assert count_obj_vertices(path) == read_obj(path).positions.shape[0], repr(text)
