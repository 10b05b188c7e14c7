"""A damaged image is reported once, by our own error: OpenCV's log lines (`[ERROR:0@…] global loadsave.cpp …`,
`[ WARN:0@…] … read_chunk …`) no longer reach stderr beside it (`hdri index -q` of a folder of bad maps printed
one of them before its warnings and its one ERROR line)."""

from __future__ import annotations

import re
import threading
from pathlib import Path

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


class _FakeCv2:
    """OpenCV's process-wide log level and an imread that holds until told: two readers overlap for sure."""

    IMREAD_UNCHANGED = -1

    def __init__(self, level: int) -> None:
        self.level = level
        self.seen: dict[str, int] = {}
        self.entered = {"a": threading.Event(), "b": threading.Event()}
        self.go = {"a": threading.Event(), "b": threading.Event()}

    def setLogLevel(self, level: int) -> int:  # noqa: N802 - OpenCV's name
        previous, self.level = self.level, level
        return previous

    def imread(self, path: str, flags: int):
        name = Path(path).name
        self.entered[name].set()
        assert self.go[name].wait(10)
        self.seen[name] = self.level  # the level while this one reads
        return None


def test_overlapping_reads_stay_silent_and_restore_the_level_from_before():
    """Thread a silences (level 3 -> 0), b starts while a reads, a ends first: restoring a's own 'previous'
    made b read at level 3 (its errors on stderr again); then b restored its 'previous', 0, for good."""
    from manifests import imageio

    cv2 = _FakeCv2(level=3)
    a = threading.Thread(target=imageio._imread, args=(cv2, Path("a")))
    b = threading.Thread(target=imageio._imread, args=(cv2, Path("b")))
    a.start()
    assert cv2.entered["a"].wait(10)
    b.start()
    assert cv2.entered["b"].wait(10)  # both inside imread at once: the reads are not serialised
    cv2.go["a"].set()
    a.join(10)
    cv2.go["b"].set()
    b.join(10)
    assert cv2.seen == {"a": 0, "b": 0}  # each read silent
    assert cv2.level == 3  # and the level from before the first is back
