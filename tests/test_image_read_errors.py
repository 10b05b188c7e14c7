"""A damaged image is reported once, by our own error: OpenCV's log lines (`[ERROR:0@…] global loadsave.cpp …`,
`[ WARN:0@…] … read_chunk …`) no longer reach stderr beside it (`hdri index -q` of a folder of bad maps printed
one of them before its warnings and its one ERROR line)."""

from __future__ import annotations

import re

import numpy as np
import pytest

from manifests.imageio import ImageReadError, read_hdr, read_png, write_exr


def _bad_files(folder):
    folder.mkdir()
    (folder / "header_only.hdr").write_bytes(b"#?RADIANCE\n")
    (folder / "cut.png").write_bytes(b"\x89PNG\r\n\x1a\n" + b"\xff" * 64)
    return folder


def test_damaged_hdr_and_png_raise_our_error_and_print_nothing(tmp_path, capfd):
    bad = _bad_files(tmp_path / "bad")
    capfd.readouterr()
    with pytest.raises(ImageReadError, match="header_only.hdr: truncated or corrupt"):
        read_hdr(bad / "header_only.hdr")
    with pytest.raises(ImageReadError, match="cut.png: not a readable PNG"):
        read_png(bad / "cut.png")
    assert capfd.readouterr().err == ""  # file-descriptor level: OpenCV writes there, not to sys.stderr


def test_hdri_index_of_bad_maps_prints_only_its_own_lines(tmp_path, capfd):
    from datagen.cli import main

    bad = _bad_files(tmp_path / "bad")
    write_exr(bad / "fine_but_narrow.exr", np.ones((4, 8, 3), np.float32))  # rejected for its width
    capfd.readouterr()
    assert main(["-q", "hdri", "index", str(bad), "--out", str(tmp_path / "lib")]) == 2
    text = re.sub(r"[^\r\n]*?\d+/\d+ \[[^\]]*\]", "", capfd.readouterr().err)  # the progress bar's refreshes
    err = [ln for ln in re.split(r"[\r\n]+", text) if ln.strip()]
    assert err and all(ln.startswith(("WARNING ", "ERROR ")) for ln in err), err
    assert sum(ln.startswith("ERROR ") for ln in err) == 1
