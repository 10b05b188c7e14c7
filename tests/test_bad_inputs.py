"""Bad-input corpus, part 1: option ranges and scene JSON values of every command.

Each case is generated from the tables below; every one must fail while the command line or the scene is
being read, with one ``ERROR <option or file>: ... (fix)`` line, exit status 2 and no output folder.
"""

from __future__ import annotations

import json
from pathlib import Path

import pytest
from bad_inputs import (
    Case,
    World,
    run_case,
    world_fixture,  # noqa: F401 - the shared `world` fixture
)

# (script, command line that is valid except for the option under test) → option → bad values
OPTION_TABLE: dict[tuple[str, str], dict[str, list[str]]] = {
    ("datagen", "hdri index --builtin --out {out}"): {
        "--eval-fraction": ["-0.1", "1.5", "nan", "x"], "--eval-count": ["-1", "1.5"], "--min-width": ["0", "7", "abc"],
    },
    ("datagen", "hdri fetch polyhaven --out {out} --api-url http://127.0.0.1:9 --retries 0 --dry-run"): {
        "--resolution": ["16k"], "--format": ["png"], "--limit": ["-1"], "--workers": ["0", "9"], "--timeout": ["0"],
        "--retries": ["-1"], "--retry-wait": ["-1", "nan"], "--api-url": ["ftp://x", "api.polyhaven.com"],
        "--categories": [","],
    },
    ("datagen", "scan synth --out {out} --seed 0"): {
        "--seed": ["-1", "x", str(2**31)], "--count": ["0", "-3"], "--texture-size": ["15", "1e3"],
        "--resolution": ["23", "0"], "--format": ["tiff"],
    },
    ("datagen", "scan import {tmp}/Head.obj --out {out}"): {
        "--units": ["km"], "--up": ["up", "z"], "--front": ["-w"], "--normal-green": ["blue"],
        "--bake-size": ["63", "x"], "--format": ["tiff"], "--landmarks": ["some"], "--size": ["64"],
    },
    ("datagen", "render {scene} --renderer mitsuba --out {out}"): {"--renderer": ["povray"]},
    ("datagen", "consistency --builtin --out {out}"): {"--spp": ["0", "-1", "x"], "--size": ["0", "15"]},
    ("datagen", "olat synth --out {out}"): {
        "--cameras": ["0", "65"], "--resolution": ["3", "x"], "--seed": ["-1"], "--spp": ["0"],
    },
    ("datagen", "olat relight --olat {tmp}/olat --subject s --camera Cam00 --hdri {tmp}/m.exr --out {out}"): {
        "--rotations": ["0", "-1", "x"], "--exposure": ["0", "-1", "nan", "inf", "x"],
        "--downsample": ["0", "-2", "x", "65"], "--batch": ["0", "-1"], "--device": ["bogus", "gpu", "cuda:x"],
        "--bad-frames": ["1,x", "-1", "1,1", "1;2"], "--basis": ["bogus"],
    },
    ("datagen", "pairs analytic --hdri {lib} --out {out}"): {
        "--seed": ["-1", "x"], "--resolution": ["0", "15", "x"], "--eval-subject-fraction": ["-0.1", "1.1", "nan"],
        "--workers": ["0", "-1"], "--shard": ["3/2", "x", "1/1", "0/0"], "--max-failures": ["-1"],
        "--subjects": ["0"], "--per-view": ["0", "-1", "1001"], "--executor": ["dask"], "--layout": ["bogus"],
    },
    ("datagen", "pairs scans --scans {scans} --hdri {lib} --out {out}"): {
        "--per-scan": ["0", "85"], "--per-view": ["0"], "--spp": ["0", "x"], "--raw-resolution": ["0", "15"],
        "--renderer": ["x"],
    },
    ("datagen", "pairs olat --olat {tmp}/olat --hdri {lib} --out {out}"): {
        "--per-view": ["0"], "--downsample": ["0", "-2"], "--bad-frames": ["1,x"], "--detector": ["bogus"],
    },
    ("datagen", "align {photo} --out {out}"): {"--size": ["0", "7", "x"], "--border-scale": ["0", "5", "nan"], "--bits": ["12"]},
    ("datagen", "eval {preds} --manifest {tmp}/m"): {"--split": ["bogus"], "--space": ["bogus"], "--out": ["{preds}"]},
    ("nersemble-scan", "synth --out {out}"): {
        "--subjects": ["0", "x"], "--height": ["0", "15"], "--texture-size": ["0"], "--spp": ["0"], "--seed": ["-1"],
    },
    ("nersemble-scan", "build --nersemble {tmp}/n --geometry {tmp}/g --out {out}"): {
        "--texture-size": ["0"], "--map-size": ["0"], "--white-level": ["0", "-1", "nan"], "--workers": ["0"],
        "--shard": ["2/2", "x"], "--delighter": ["x"], "--frame": ["-1"], "--subjects": ["1,x"], "--exclude": ["a"],
    },
    ("nersemble-scan", "select --nersemble {tmp}/n --out {out}"): {"--frame": ["-1"], "--subjects": ["x"]},
}

# commands whose --out must be a folder: an existing file there is refused before anything is done
OUT_FOLDER_COMMANDS = [
    "hdri index --builtin --out {out}",
    "scan synth --out {out} --seed 0",
    "scan import {tmp}/Head.obj --out {out}",
    "render {scene} --renderer mitsuba --out {out}",
    "consistency --builtin --out {out}",
    "olat synth --out {out}",
    "olat relight --olat {tmp}/olat --subject s --camera Cam00 --hdri {tmp}/m.exr --out {out}",
    "pairs analytic --hdri {lib} --out {out}",
    "pairs scans --scans {scans} --hdri {lib} --out {out}",
    "pairs olat --olat {tmp}/olat --hdri {lib} --out {out}",
    "align {photo} --out {out}",
    "nersemble-scan:synth --out {out}",
    "nersemble-scan:build --nersemble {tmp}/n --geometry {tmp}/g --out {out}",
]


def _option_cases() -> list[Case]:
    cases = []
    for (script, base), options in OPTION_TABLE.items():
        name = base.split(" --")[0].split(" {")[0]
        for option, values in options.items():
            for value in values:
                cases.append(Case(f"{script}:{name}:{option}={value}", f"{base} {option}={value}", 2, (option,),
                                  script=script))
        if "--out {out}" in base:
            cases.append(Case(f"{script}:{name}:no --out", base.replace(" --out {out}", ""), 2, ("--out",), script=script))
    for base in OUT_FOLDER_COMMANDS:
        script, _, base = base.rpartition(":") if base.startswith("nersemble-scan:") else ("datagen", "", base)
        cases.append(Case(f"out-is-a-file:{script}:{base.split(' ')[0]}:{base.split(' ')[1]}", base, 2, ("--out",),
                          out="unchanged", script=script, setup=lambda w: (w.tmp / "out").write_text("not a folder\n")))
    cases.append(Case("unknown option", "pairs analytic --hdri {lib} --out {out} --frobnicate", 2, ("--frobnicate",)))
    cases.append(Case("unknown command", "frobnicate --out {out}", 2, ("frobnicate",)))
    return cases


# scene JSON: (case id, dotted key, new value (DELETE removes the key), what the message must name)
DELETE = object()
SCENE_MUTATIONS: list[tuple[str, str, object, str]] = [
    ("width float", "camera.width", 128.5, "camera.width"),
    ("width integral float", "camera.width", 16.0, "camera.width"),
    ("width true", "camera.width", True, "camera.width"),
    ("width string", "camera.width", "128", "camera.width"),
    ("width zero", "camera.width", 0, "camera.width"),
    ("width huge", "camera.width", 20000, "camera.width"),
    ("width null", "camera.width", None, "camera.width"),
    ("height float", "camera.height", 1.5, "camera.height"),
    ("height false", "camera.height", False, "camera.height"),
    ("K text", "camera.K", "K", "camera.K"),
    ("K 2x3", "camera.K", [[1, 0, 0], [0, 1, 0]], "camera.K"),
    ("K strings", "camera.K", [["20", 0, 8], [0, 20, 8], [0, 0, 1]], "camera.K"),
    ("K skew", "camera.K", [[20, 3, 8], [0, 20, 8], [0, 0, 1]], "camera.K"),
    ("K negative focal", "camera.K", [[-20, 0, 8], [0, 20, 8], [0, 0, 1]], "camera.K"),
    ("w2c scaled", "camera.world_to_camera", [[2, 0, 0, 0], [0, -1, 0, 0], [0, 0, -1, 1], [0, 0, 0, 1]], "camera.world_to_camera"),
    ("w2c last row", "camera.world_to_camera", [[1, 0, 0, 0], [0, -1, 0, 0], [0, 0, -1, 1], [0, 0, 1, 1]], "camera.world_to_camera"),
    ("w2c 3x3", "camera.world_to_camera", [[1, 0, 0], [0, 1, 0], [0, 0, 1]], "camera.world_to_camera"),
    ("env scaled", "environment.env_to_world", [[2, 0, 0], [0, 1, 0], [0, 0, 1]], "environment.env_to_world"),
    ("env reflection", "environment.env_to_world", [[1, 0, 0], [0, 1, 0], [0, 0, -1]], "environment.env_to_world"),
    ("env shape", "environment.env_to_world", [1, 0, 0], "environment.env_to_world"),
    ("exposure negative", "environment.exposure", -1, "environment.exposure"),
    ("exposure zero", "environment.exposure", 0, "environment.exposure"),
    ("exposure string", "environment.exposure", "1", "environment.exposure"),
    ("exposure true", "environment.exposure", True, "environment.exposure"),
    ("exposure nan", "environment.exposure", float("nan"), "environment.exposure"),
    ("hdri number", "environment.hdri", 5, "environment.hdri"),
    ("hdri missing file", "environment.hdri", "nowhere.exr", "nowhere.exr"),
    ("key light zero", "environment.key_light_dir", [0, 0, 0], "environment.key_light_dir"),
    ("key light text", "environment.key_light_dir", "up", "environment.key_light_dir"),
    ("key light 2d", "environment.key_light_dir", [1, 2], "environment.key_light_dir"),
    ("spp zero", "render.spp", 0, "render.spp"),
    ("spp 2^40", "render.spp", 2**40, "render.spp"),
    ("spp float", "render.spp", 1.5, "render.spp"),
    ("spp string", "render.spp", "64", "render.spp"),
    ("seed 2^40", "render.seed", 2**40, "render.seed"),
    ("seed negative", "render.seed", -1, "render.seed"),
    ("seed true", "render.seed", True, "render.seed"),
    ("max_bounces 1e12", "render.max_bounces", 10**12, "render.max_bounces"),
    ("max_bounces zero", "render.max_bounces", 0, "render.max_bounces"),
    ("pixel filter", "render.pixel_filter", "gauss", "render.pixel_filter"),
    ("pixel filter number", "render.pixel_filter", 3, "render.pixel_filter"),
    ("shadow pass string", "render.shadow_pass", "yes", "render.shadow_pass"),
    ("shadow pass int", "render.shadow_pass", 1, "render.shadow_pass"),
    ("subsurface negative", "render.subsurface_mm", -1, "render.subsurface_mm"),
    ("subsurface string", "render.subsurface_mm", "x", "render.subsurface_mm"),
    ("unknown top key", "lights", [], "lights"),
    ("unknown camera key", "camera.fov", 40, "fov"),
    ("no camera", "camera", DELETE, "camera"),
    ("scan number", "scan", 5, "scan"),
    ("scan missing folder", "scan", "no_such_scan", "no_such_scan"),
]

SCENE_FILES: list[tuple[str, bytes]] = [
    ("not json", b"{\"scan\": "),
    ("empty file", b""),
    ("not utf-8", b"{\"scan\": \"\xff\xfe\"}"),
    ("a list", b"[1, 2, 3]"),
]


def _mutated_scene(world: World, key: str, value: object) -> None:
    scene = world.scene_dict()
    *parents, last = key.split(".")
    node = scene
    for k in parents:
        node = node[k]
    if value is DELETE:
        del node[last]
    else:
        node[last] = value
    (world.tmp / "scene.json").write_text(json.dumps(scene))


def _scene_cases() -> list[Case]:
    cases = []
    for command in ("render {tmp}/scene.json --renderer mitsuba --out {out}", "consistency {tmp}/scene.json --out {out}"):
        verb = command.split(" ")[0]
        for cid, key, value, named in SCENE_MUTATIONS:
            cases.append(Case(f"{verb}:scene:{cid}", command, 2, ("{tmp}/scene.json", named),
                              setup=lambda w, k=key, v=value: _mutated_scene(w, k, v)))
        for cid, data in SCENE_FILES:
            cases.append(Case(f"{verb}:scene file:{cid}", command, 2, ("{tmp}/scene.json",),
                              setup=lambda w, d=data: (w.tmp / "scene.json").write_bytes(d)))
        cases.append(Case(f"{verb}:scene file:missing", command, 2, ("{tmp}/scene.json",)))
    return cases


CASES = _option_cases() + _scene_cases()


@pytest.mark.parametrize("case", CASES, ids=[c.id for c in CASES])
def test_bad_input_is_one_line_and_nothing_written(case: Case, world: World, tmp_path: Path, capsys) -> None:
    world.tmp = tmp_path
    run_case(world, case, capsys)


def test_the_corpus_is_large_and_ids_are_unique() -> None:
    ids = [c.id for c in CASES]
    assert len(ids) == len(set(ids))
    assert len(ids) >= 150


def test_numeric_ranges_are_in_the_help(capsys) -> None:
    from datagen.cli import main

    with pytest.raises(SystemExit):
        main(["olat", "relight", "--help"])
    text = " ".join(capsys.readouterr().out.split())
    for fragment in ("1-64", "> 0", "1-4096", "cpu (default), cuda, cuda:N or auto"):
        assert fragment in text
