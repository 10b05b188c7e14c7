"""The `--layout opendelight` export is verifiable: every exported file is in ``opendelight/checksums.sha256``
(itself in ``checksums.sha256``), and `datagen manifest verify` finds a modified, missing or stray file."""

from __future__ import annotations

import hashlib
import shutil

import pytest

from datagen.cli import main as datagen_main
from datagen.pairs.manifest import verify


@pytest.fixture(scope="module")
def export(builtin_library, tmp_path_factory):
    out = tmp_path_factory.mktemp("layout") / "pairs"
    args = ["-q", "pairs", "analytic", "--hdri", str(builtin_library), "--out", str(out), "--subjects", "2",
            "--per-view", "1", "--resolution", "16", "--no-progress", "--layout", "opendelight"]  # fmt: skip
    assert datagen_main(args) == 0
    return out


def _listed(path) -> dict[str, str]:
    return {name: sha for sha, name in (line.split("  ", 1) for line in path.read_text().splitlines())}


def test_every_exported_file_is_listed_with_its_sha256(export):
    layout = export / "opendelight"
    files = sorted(p.relative_to(layout).as_posix() for p in layout.rglob("*") if p.is_file())
    listed = _listed(layout / "checksums.sha256")
    assert files == sorted([*listed, "checksums.sha256"]) and len(listed) >= 6
    for name, sha in listed.items():  # recomputed here with hashlib, independently of the toolkit
        assert hashlib.sha256((layout / name).read_bytes()).hexdigest() == sha
    top = _listed(export / "checksums.sha256")
    assert top["opendelight/checksums.sha256"] == hashlib.sha256((layout / "checksums.sha256").read_bytes()).hexdigest()
    assert verify(export) == []


def test_verify_finds_tampered_missing_and_stray_exported_files(export, tmp_path):
    work = tmp_path / "copy"
    shutil.copytree(export, work)
    layout = work / "opendelight"
    listed = sorted(_listed(layout / "checksums.sha256"))
    masks = [n for n in listed if "/mask/" in n]
    tampered, removed = masks[0], listed[0] if listed[0] != masks[0] else listed[1]
    data = bytearray((layout / tampered).read_bytes())
    data[-20] ^= 0xFF
    (layout / tampered).write_bytes(bytes(data))
    (layout / removed).unlink()
    (layout / "train" / "extra.png").write_bytes(b"x")
    problems = verify(work)
    assert any(tampered in p and "does not match" in p for p in problems)
    assert any(removed in p and "missing" in p for p in problems)
    assert any("train/extra.png" in p and "stray" in p for p in problems)
    assert datagen_main(["-q", "manifest", "verify", str(work)]) == 1
    # The list itself edited to match: caught by the top-level checksums.sha256.
    (layout / "checksums.sha256").write_text("")
    assert any("opendelight/checksums.sha256" in p and "does not match" in p for p in verify(work))
    shutil.rmtree(layout)
    assert any("opendelight/checksums.sha256: missing" in p for p in verify(work))
