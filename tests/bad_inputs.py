"""Shared machinery of the bad-input corpus (tests/test_bad_inputs*.py).

A case is a command line with placeholders (``{out}``, ``{lib}``, ...) filled from a :class:`World` of tiny
inputs, all made by the toolkit's own commands as a user would make them; each is run in-process through the
console script's ``main`` and must end with the expected exit status, exactly one ``ERROR`` line on stderr
naming the file or option, no traceback, and the output folder in the expected state.
"""

from __future__ import annotations

import hashlib
import json
import shlex
from dataclasses import dataclass, field
from pathlib import Path
from typing import Callable

import numpy as np
import pytest

W2C_FRONTAL = [[1, 0, 0, 0], [0, -1, 0, 0], [0, 0, -1, 1.2], [0, 0, 0, 1]]  # camera at +Z, looking toward -Z


@dataclass(frozen=True)
class Case:
    """One bad input. ``argv`` is a template; ``names`` must all appear in the ERROR line (templates too)."""

    id: str
    argv: str
    status: int = 2
    names: tuple[str, ...] = ()
    out: str = "absent"  # "absent": never created; "unchanged": same files and bytes; "unchanged:<file>": that file
    script: str = "datagen"
    setup: Callable[[World], None] | None = field(default=None, compare=False)
    strict: bool = True  # stderr holds nothing but the ERROR line
    stdout_names: tuple[str, ...] = ()  # must appear on stdout (e.g. the problems `manifest verify` lists)


def snapshot(path: Path) -> dict[str, str] | None:
    """Relative path → sha256 of every file below ``path`` (a file: itself); None when it does not exist."""
    if not path.exists():
        return None
    if path.is_file():
        return {".": hashlib.sha256(path.read_bytes()).hexdigest()}
    return {p.relative_to(path).as_posix(): hashlib.sha256(p.read_bytes()).hexdigest() if p.is_file() else "dir"
            for p in sorted(path.rglob("*"))}


class World:
    """Tiny inputs for the corpus, each made on first use by the real commands and shared by a module."""

    def __init__(self, root: Path) -> None:
        self.root = root
        self._made: dict[str, Path] = {}
        self.tmp = root  # replaced per case

    def run(self, argv: list[str]) -> int:
        from datagen.cli import main

        return main(["-q", *argv])

    def _once(self, key: str, make: Callable[[Path], None]) -> Path:
        if key not in self._made:
            path = self.root / key
            make(path)
            self._made[key] = path
        return self._made[key]

    @property
    def maps(self) -> Path:
        """Three small equirect maps written as EXR files (a sky, a sun, an overcast)."""

        def make(folder: Path) -> None:
            from manifests.imageio import write_exr

            folder.mkdir(parents=True)
            h, w = 32, 64
            v = (np.arange(h)[:, None] + 0.5) / h
            u = (np.arange(w)[None, :] + 0.5) / w
            sky = np.broadcast_to((0.4 + 0.6 * (1 - v))[..., None] * np.array([0.6, 0.8, 1.0]), (h, w, 3))
            write_exr(folder / "sky.exr", np.ascontiguousarray(sky, np.float32))
            sun = np.full((h, w, 3), 0.05, np.float32)
            sun[8:10, 30:32] = 400.0
            write_exr(folder / "sun.exr", sun)
            grey = 0.3 + 0.1 * np.sin(2 * np.pi * u) * np.ones((h, 1))
            write_exr(folder / "grey.exr", np.repeat(grey[..., None], 3, axis=2).astype(np.float32))

        return self._once("maps", make)

    @property
    def lib(self) -> Path:
        maps = self.maps
        return self._once("lib", lambda p: _ok(self.run(["hdri", "index", str(maps), "--out", str(p), "--eval-count", "1"])))

    @property
    def hdri(self) -> Path:
        return self.lib / "maps" / "sky.exr"

    @property
    def scans(self) -> Path:
        return self._once("scans", lambda p: _ok(self.run(
            ["scan", "synth", "--out", str(p), "--seed", "0", "--texture-size", "16", "--resolution", "24"])))

    @property
    def scan(self) -> Path:
        return self.scans / "synth_head_0000"

    def scene_dict(self) -> dict:
        return {
            "scan": str(self.scan),
            "camera": {"width": 16, "height": 16, "K": [[20, 0, 8], [0, 20, 8], [0, 0, 1]], "world_to_camera": W2C_FRONTAL},
            "environment": {"hdri": str(self.hdri), "env_to_world": [[1, 0, 0], [0, 1, 0], [0, 0, 1]], "exposure": 1.0},
            "render": {"spp": 1, "seed": 0, "max_bounces": 2},
        }

    @property
    def scene(self) -> Path:
        return self._once("scene.json", lambda p: p.write_text(json.dumps(self.scene_dict())))

    @property
    def olat(self) -> Path:
        """A synthetic FaceOLAT subject (one camera, 8 px) from ``datagen olat synth``."""
        return self._once("olat", lambda p: _ok(self.run(
            ["olat", "synth", "--out", str(p), "--cameras", "1", "--resolution", "8", "--spp", "1"])))

    @property
    def photo(self) -> Path:
        def make(p: Path) -> None:
            from manifests.imageio import write_png

            write_png(p, np.full((32, 32, 3), 0.5, np.float32), srgb=False)

        return self._once("photo.png", make)

    @property
    def pairs(self) -> Path:
        """A finished tiny analytic pair run (6 samples at 16 px)."""
        return self._once("pairs", lambda p: _ok(self.run(self.analytic_argv(p))))

    def analytic_argv(self, out: Path, *extra: str) -> list[str]:
        return ["pairs", "analytic", "--hdri", str(self.lib), "--out", str(out), "--subjects", "1",
                "--per-view", "1", "--resolution", "16", "--no-progress", *extra]

    @property
    def shards(self) -> Path:
        """The same tiny analytic plan run as two shards into one folder (not merged)."""

        def make(p: Path) -> None:
            for i in range(2):
                _ok(self.run(self.analytic_argv(p, "--shard", f"{i}/2")))

        return self._once("shards", make)

    @property
    def preds(self) -> Path:
        def make(p: Path) -> None:
            p.mkdir()

        return self._once("preds", make)

    def fill(self, template: str) -> list[str]:
        return [part.format_map(_Lazy(self)) for part in shlex.split(template)]

    def fill_one(self, template: str) -> str:
        return template.format_map(_Lazy(self))


class _Lazy(dict):
    def __init__(self, world: World) -> None:
        super().__init__()
        self.world = world

    def __missing__(self, key: str) -> str:
        if key == "out":
            return str(self.world.tmp / "out")
        if key == "tmp":
            return str(self.world.tmp)
        return str(getattr(self.world, key))


@pytest.fixture(scope="session", name="world")
def world_fixture(tmp_path_factory) -> World:
    """One :class:`World` for the whole corpus (its inputs are made once, on first use); test modules import it."""
    return World(tmp_path_factory.mktemp("world"))


def _ok(status: int) -> None:
    assert status == 0, f"fixture command failed with status {status}"


def run_case(world: World, case: Case, capsys) -> tuple[int, str, str]:
    """Run one case; asserts the shared contract and returns (status, stdout, the ERROR line or '')."""
    from datagen.cli import main as datagen_main
    from nersemble_scan.cli import main as nersemble_main

    if case.setup is not None:
        case.setup(world)
    argv = world.fill(case.argv)  # makes the inputs the case needs before the snapshot
    out = world.tmp / "out"
    before = snapshot(out)
    capsys.readouterr()
    main = datagen_main if case.script == "datagen" else nersemble_main
    status = main(["-q", *argv])
    stdout, stderr = capsys.readouterr()
    assert "Traceback" not in stderr and "Traceback" not in stdout, stderr
    lines = [ln for ln in stderr.splitlines() if ln.strip()]
    errors = [ln for ln in lines if ln.startswith("ERROR ")]
    assert status == case.status, f"exit {status}, expected {case.status}; stderr: {stderr}"
    line = ""
    if case.status in (2, 3, 130):
        assert len(errors) == 1, f"expected one ERROR line, got: {stderr!r}"
        line = errors[0]
        if case.strict:
            assert lines == errors, f"stderr holds more than the ERROR line: {stderr!r}"
        assert line.count("(") >= 1 and line.rstrip().endswith(")"), f"no fix given: {line}"
        for name in case.names:
            assert world.fill_one(name) in line, f"{world.fill_one(name)!r} not named in {line!r}"
    for name in case.stdout_names:
        assert world.fill_one(name) in stdout, f"{world.fill_one(name)!r} not in stdout {stdout!r}"
    if case.out == "absent":
        assert not out.exists(), f"{out} was created"
    elif case.out == "unchanged":
        assert snapshot(out) == before, f"{out} changed"
    elif case.out.startswith("unchanged:"):
        rel = case.out.split(":", 1)[1]
        assert (snapshot(out) or {}).get(rel) == (before or {}).get(rel) is not None, f"{out / rel} changed"
    return status, stdout, line
