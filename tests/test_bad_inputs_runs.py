"""Bad-input corpus, part 2: inputs that are only wrong once read (relight, pair sources), resumes of a different
plan, verify and merge of damaged pair sets, and faults (full disk, unwritable folder, Ctrl-C, a bug)."""

from __future__ import annotations

import errno
import json
import os
import shutil
import subprocess
import sys
from pathlib import Path

import pyarrow as pa
import pyarrow.parquet as pq
import pytest
from bad_inputs import (
    Case,
    World,
    run_case,
    snapshot,
    world_fixture,  # noqa: F401 - the shared `world` fixture
)

RELIGHT = "olat relight --olat {olat} --subject synth0000 --camera Cam00 --hdri {hdri} --out {out}"
ROT_SCALED = "[[2,0,0],[0,1,0],[0,0,1]]"


def _lights(world: World, name: str, text: str) -> None:
    """A copy of the subject's two light files with ``name`` replaced by ``text``."""
    folder = world.tmp / "lights"
    folder.mkdir()
    for f in ("light_pattern_per_frame.json", "light_pattern_metadata.json"):
        shutil.copy(world.olat / f, folder / f)
    (folder / name).write_text(text)


def _copy(src: Path, world: World) -> None:
    shutil.copytree(src, world.tmp / "out")


READ_CASES = [
    Case("relight:albedo normal zero", RELIGHT + " --albedo-normal 0,0,0", names=("--albedo-normal",)),
    Case("relight:albedo normal 2d", RELIGHT + " --albedo-normal 1,2", names=("--albedo-normal",)),
    Case("relight:albedo normal nan", RELIGHT + " --albedo-normal nan,0,1", names=("--albedo-normal",)),
    Case("relight:centre 2d", RELIGHT + " --center 1,2", names=("--center",)),
    Case("relight:rig-to-world scaled", RELIGHT + f" --rig-to-world {ROT_SCALED}", names=("--rig-to-world",)),
    Case("relight:rig-to-world reflection", RELIGHT + " --rig-to-world [[1,0,0],[0,1,0],[0,0,-1]]",
         names=("--rig-to-world",)),
    Case("relight:rig-to-world not json", RELIGHT + " --rig-to-world eye", names=("--rig-to-world",)),
    Case("relight:rig-to-world list", RELIGHT + " --rig-to-world [[[1,0,0],[0,1,0],[0,0,1]],[[1,0,0],[0,1,0],[0,0,1]]]",
         names=("--rig-to-world",)),
    Case("relight:env-to-world scaled", RELIGHT.replace("--hdri", f"--env-to-world {ROT_SCALED} --hdri"),
         names=("--env-to-world",)),
    Case("relight:env-to-world shape", RELIGHT + " --env-to-world [1,2,3]", names=("--env-to-world",)),
    Case("relight:env-to-world strings", RELIGHT + ' --env-to-world [["a"]]', names=("--env-to-world",)),
    Case("relight:bad frame beyond the pattern", RELIGHT + " --bad-frames 99999", names=("--bad-frames",)),
    Case("relight:camera missing", RELIGHT.replace("Cam00", "Cam99"), names=("Cam99",)),
    Case("relight:subject missing", RELIGHT.replace("synth0000", "nobody"), names=("nobody",)),
    Case("relight:hdri missing", RELIGHT.replace("{hdri}", "{tmp}/none.exr"), names=("{tmp}/none.exr",)),
    Case("relight:cell map missing", RELIGHT + " --cell-map {tmp}/cells.exr", names=("{tmp}/cells.exr",)),
    Case("relight:empty per-frame light file", RELIGHT + " --lights {tmp}/lights",
         names=("light_pattern_per_frame.json",), setup=lambda w: _lights(w, "light_pattern_per_frame.json", "")),
    Case("relight:truncated metadata light file", RELIGHT + " --lights {tmp}/lights",
         names=("light_pattern_metadata.json",), setup=lambda w: _lights(w, "light_pattern_metadata.json", '{"light_')),
    Case("relight:empty light list", RELIGHT + " --lights {tmp}/lights", names=("light_pattern_per_frame.json",),
         setup=lambda w: _lights(w, "light_pattern_per_frame.json", "[]")),
    Case("relight:no light positions", RELIGHT + " --lights {tmp}/lights", names=("light_pattern_metadata.json",),
         setup=lambda w: _lights(w, "light_pattern_metadata.json", '{"light_positions": []}')),
    Case("pairs:no library", "pairs analytic --hdri {tmp}/nolib --out {out}", names=("{tmp}/nolib",)),
    Case("pairs:library is not parquet", "pairs analytic --hdri {tmp}/lib --out {out}", names=("hdri.parquet",),
         setup=lambda w: ((w.tmp / "lib").mkdir(), (w.tmp / "lib" / "hdri.parquet").write_text("PAR1 no"))),
    Case("pairs scans:a folder without mesh.obj", "pairs scans --scans {tmp}/scans --hdri {lib} --out {out}",
         names=("{tmp}/scans/notes",),
         setup=lambda w: (shutil.copytree(w.scans, w.tmp / "scans"), (w.tmp / "scans" / "notes").mkdir())),
    Case("pairs scans:no scans folder", "pairs scans --scans {tmp}/none --hdri {lib} --out {out}", names=("{tmp}/none",)),
    Case("pairs olat:no olat root", "pairs olat --olat {tmp}/none --hdri {lib} --out {out}", names=("{tmp}/none",)),
    Case("pairs olat:bad frame beyond the pattern", "pairs olat --olat {olat} --hdri {lib} --out {out} --bad-frames 5000",
         names=("--bad-frames",)),
    Case("pairs:unknown eval subject", "pairs analytic --hdri {lib} --out {out} --eval-subjects sphere000 nobody",
         names=("--eval-subjects", "nobody")),
    Case("pairs olat:unknown subject", "pairs olat --olat {olat} --hdri {lib} --out {out} --subjects synth0000 nobody",
         names=("--subjects", "nobody")),
    Case("pairs olat:camera missing", "pairs olat --olat {olat} --hdri {lib} --out {out} --cameras Cam99",
         names=("Cam99",)),
    Case("hdri:empty folder", "hdri index {tmp}/maps --out {out}", names=("{tmp}/maps",),
         setup=lambda w: (w.tmp / "maps").mkdir()),
    Case("hdri:only bad maps", "hdri index {tmp}/maps --out {out}", names=("{tmp}/maps", "none of the 2"),
         setup=lambda w: ((w.tmp / "maps").mkdir(), (w.tmp / "maps" / "a.exr").write_bytes(b"not an exr"),
                          (w.tmp / "maps" / "b.hdr").write_text("#?RADIANCE\n")),
         strict=False),  # the progress bar of the maps read comes first
    Case("hdri:missing source", "hdri index {tmp}/nothing --out {out}", names=("{tmp}/nothing",)),
    Case("hdri:no source", "hdri index --out {out}", names=("SRC",)),
    Case("scan check:not a scan", "scan check {tmp}", names=("{tmp}",)),
    Case("eval:no manifest", "eval {preds} --manifest {tmp}/nothing", names=("{tmp}/nothing",)),
    Case("eval:no prediction folder", "eval {tmp}/nopreds --manifest {pairs}", names=("{tmp}/nopreds",)),
    Case("align:missing image", "align {tmp}/none.png --out {out}", names=("{tmp}/none.png",)),
    Case("render:folder that is not a render", "render {scene} --renderer mitsuba --out {out}", names=("--out",),
         out="unchanged", setup=lambda w: ((w.tmp / "out").mkdir(), (w.tmp / "out" / "thesis.tex").write_text("x"))),
    Case("hdri show:no library", "hdri show {tmp}/nolib", names=("{tmp}/nolib",)),
    Case("manifest stats:no manifest", "manifest stats {tmp}", names=("{tmp}/manifest.parquet",)),
    Case("nersemble verify:no release", "verify {tmp}/none", names=("{tmp}/none",), script="nersemble-scan"),
    Case("nersemble package:no release", "package {tmp}/none", names=("{tmp}/none",), script="nersemble-scan"),
    Case("nersemble select:no root", "select --nersemble {tmp}/none --out {tmp}/sel.parquet", names=("{tmp}/none",),
         script="nersemble-scan"),
    Case("nersemble build:no root", "build --nersemble {tmp}/none --geometry {tmp} --out {out}", names=("{tmp}/none",),
         script="nersemble-scan"),
    Case("nersemble build:no geometry", "build --nersemble {tmp} --geometry {tmp}/nogeo --out {out}",
         names=("{tmp}/nogeo",), script="nersemble-scan"),
    Case("nersemble:frames json not an object", "select --nersemble {tmp} --out {tmp}/sel.parquet --frames-json {tmp}/f.json",
         names=("{tmp}/f.json",), script="nersemble-scan", setup=lambda w: (w.tmp / "f.json").write_text("[1, 2]")),
]

ANALYTIC = ("pairs analytic --hdri {lib} --out {out} --subjects 1 --per-view 1 --resolution 16 --no-progress")
RESUME_CASES = [
    Case(f"resume:{opt}", f"{ANALYTIC} {extra}", names=(opt,), out="unchanged", setup=lambda w: _copy(w.pairs, w))
    for opt, extra in [("--linear", "--linear"), ("--seed", "--seed 1"), ("--eval-subjects", "--eval-subjects sphere000"),
                       ("--eval-subject-fraction", "--eval-subject-fraction 0.9")]
] + [
    Case("resume:--resolution", ANALYTIC.replace("--resolution 16", "--resolution 32"), names=("--resolution",),
         out="unchanged", setup=lambda w: _copy(w.pairs, w)),
    Case("resume:--per-view", ANALYTIC.replace("--per-view 1", "--per-view 2"), names=("--per-view",),
         out="unchanged", setup=lambda w: _copy(w.pairs, w)),
    Case("resume:plan.json truncated", ANALYTIC, names=("plan.json",), out="unchanged",
         setup=lambda w: (_copy(w.pairs, w), (w.tmp / "out" / "plan.json").write_text('{"config": {'))),
    Case("resume:plan.json a list", ANALYTIC, names=("plan.json",), out="unchanged",
         setup=lambda w: (_copy(w.pairs, w), (w.tmp / "out" / "plan.json").write_text("[1, 2]"))),
    Case("resume:plan.json not utf-8", ANALYTIC, names=("plan.json",), out="unchanged",
         setup=lambda w: (_copy(w.pairs, w), (w.tmp / "out" / "plan.json").write_bytes(b"\xff\xfe{"))),
    # a damaged record.json on resume is produced again (tests/test_leftovers.py), not an error
    # the same command on a finished run: nothing to do, nothing rewritten
    Case("resume:same command", ANALYTIC, status=0, out="unchanged", setup=lambda w: _copy(w.pairs, w)),
]


def _rewrite(path: Path, edit) -> None:
    """Rewrite a manifest with ``edit(rows) -> rows`` and its own metadata (as a hand edit with pyarrow would)."""
    from manifests import read_table_metadata, write_table
    from manifests.pairs import SCHEMA

    meta = read_table_metadata(path)
    rows = edit(pq.read_table(path).to_pylist())
    write_table(path, pa.Table.from_pylist(rows, schema=SCHEMA), kind=meta["kind"],
                schema_version=meta["schema_version"], config=meta["config"])


def _damage(world: World, what) -> None:
    _copy(world.pairs, world)
    what(world.tmp / "out")


def _first_sample(out: Path) -> Path:
    return sorted((out / "samples").iterdir())[0]


VERIFY = "manifest verify {out}"
VERIFY_CASES = [
    Case("verify:row deleted", VERIFY, status=1, out="unchanged", stdout_names=("has no row",),
         setup=lambda w: _damage(w, lambda o: _rewrite(o / "manifest.parquet", lambda r: r[1:]))),
    Case("verify:row duplicated", VERIFY, status=1, out="unchanged", stdout_names=("2 rows",),
         setup=lambda w: _damage(w, lambda o: _rewrite(o / "manifest.parquet", lambda r: r + r[:1]))),
    Case("verify:image_path null", VERIFY, status=1, out="unchanged", stdout_names=("image_path is null",),
         setup=lambda w: _damage(w, lambda o: _rewrite(o / "manifest.parquet",
                                                      lambda r: [{**r[0], "image_path": None}] + r[1:]))),
    Case("verify:mask_path null", VERIFY, status=1, out="unchanged", stdout_names=("mask_path is null",),
         setup=lambda w: _damage(w, lambda o: _rewrite(o / "manifest.parquet",
                                                      lambda r: [{**r[0], "mask_path": None}] + r[1:]))),
    Case("verify:stray file", VERIFY, status=1, out="unchanged", stdout_names=("notes.txt: a stray file",),
         setup=lambda w: _damage(w, lambda o: (_first_sample(o) / "notes.txt").write_text("x"))),
    Case("verify:sample folder deleted", VERIFY, status=1, out="unchanged", stdout_names=("missing",),
         setup=lambda w: _damage(w, lambda o: shutil.rmtree(_first_sample(o)))),
    Case("verify:unlisted sample folder", VERIFY, status=1, out="unchanged", stdout_names=("without a row",),
         setup=lambda w: _damage(w, lambda o: shutil.copytree(_first_sample(o), o / "samples" / "extra"))),
    Case("verify:image modified", VERIFY, status=1, out="unchanged", stdout_names=("does not match its sha256",),
         setup=lambda w: _damage(w, lambda o: (_first_sample(o) / "image.png").write_bytes(b"png?"))),
    Case("verify:card modified", VERIFY, status=1, out="unchanged", stdout_names=("README.md: does not match",),
         setup=lambda w: _damage(w, lambda o: (o / "README.md").write_text("# edited\n"))),
    Case("verify:contact sheet modified", VERIFY, status=1, out="unchanged", stdout_names=("contact_sheet.png",),
         setup=lambda w: _damage(w, lambda o: (o / "contact_sheet.png").write_bytes(b"x"))),
    Case("verify:checksums missing", VERIFY, status=1, out="unchanged", stdout_names=("checksums.sha256",),
         setup=lambda w: _damage(w, lambda o: (o / "checksums.sha256").unlink())),
    Case("verify:plan.json missing", VERIFY, status=1, out="unchanged", stdout_names=("plan.json",),
         setup=lambda w: _damage(w, lambda o: (o / "plan.json").unlink())),
    Case("verify:manifest missing", VERIFY, names=("manifest.parquet",), out="unchanged",
         setup=lambda w: _damage(w, lambda o: (o / "manifest.parquet").unlink())),
    Case("verify:manifest garbage", VERIFY, names=("manifest.parquet",), out="unchanged",
         setup=lambda w: _damage(w, lambda o: (o / "manifest.parquet").write_bytes(b"PAR1garbage"))),
    Case("verify:record.json damaged", VERIFY, status=1, out="unchanged", stdout_names=("record.json: unreadable",),
         setup=lambda w: _damage(w, lambda o: (_first_sample(o) / "record.json").write_text("{"))),
    Case("verify:untouched", VERIFY, status=0, out="unchanged", stdout_names=("ok",), setup=lambda w: _copy(w.pairs, w)),
]

SHARD0, SHARD1 = "manifest.shard-000-of-002.parquet", "manifest.shard-001-of-002.parquet"


def _shards(world: World, what) -> None:
    shutil.copytree(world.shards, world.tmp / "out")
    what(world.tmp / "out")


def _foreign(o: Path) -> None:
    from manifests import read_table_metadata, write_table

    meta = read_table_metadata(o / SHARD1)
    write_table(o / SHARD1, pq.read_table(o / SHARD1), kind="pairs", schema_version=meta["schema_version"],
                config={**meta["config"], "plan_digest": "0" * 64})


def _overlap(o: Path) -> None:
    """Shard 1 also holds the first sample of shard 0."""
    first = pq.read_table(o / SHARD0).to_pylist()[:1]
    _rewrite(o / SHARD1, lambda rows: rows + first)


def _tampered(o: Path) -> None:
    """Shard 1's stored config edited, its stored config hash left as it was."""
    from manifests import canonical_json

    table = pq.read_table(o / SHARD1)
    meta = dict(table.schema.metadata)
    config = json.loads(meta[b"opendelight.config"])
    meta[b"opendelight.config"] = canonical_json({**config, "edited": True}).encode()
    pq.write_table(table.replace_schema_metadata(meta), o / SHARD1)


MERGE = "manifest merge {out}"
MERGE_CASES = [
    Case("merge:a shard missing", MERGE, names=("shards [1] of 2",), out="unchanged",
         setup=lambda w: _shards(w, lambda o: (o / SHARD1).unlink())),
    Case("merge:a shard misses a planned sample", MERGE, names=("{out}", "miss 1 planned"), out="unchanged",
         setup=lambda w: _shards(w, lambda o: _rewrite(o / SHARD1, lambda r: r[1:]))),
    Case("merge:a foreign shard", MERGE, names=(SHARD1,), out="unchanged", setup=lambda w: _shards(w, _foreign)),
    Case("merge:overlapping shards", MERGE, names=(SHARD1, SHARD0), out="unchanged", setup=lambda w: _shards(w, _overlap)),
    Case("merge:shards of two counts", MERGE, names=("different shard counts",), out="unchanged",
         setup=lambda w: _shards(w, lambda o: shutil.copy(o / SHARD0, o / "manifest.shard-000-of-003.parquet"))),
    Case("merge:config hash disagrees", MERGE, names=(SHARD1, "config hash"), out="unchanged",
         setup=lambda w: _shards(w, _tampered)),
    Case("merge:no shards", MERGE, names=("no shard manifests",), out="unchanged",
         setup=lambda w: (w.tmp / "out").mkdir()),
    Case("verify:shards not merged", VERIFY, names=("manifest.parquet", "manifest merge"), out="unchanged",
         setup=lambda w: _shards(w, lambda o: None)),
    Case("merge:no plan", MERGE, names=("plan.json",), out="unchanged",
         setup=lambda w: _shards(w, lambda o: (o / "plan.json").unlink())),
]

CASES = READ_CASES + RESUME_CASES + VERIFY_CASES + MERGE_CASES


@pytest.mark.parametrize("case", CASES, ids=[c.id for c in CASES])
def test_bad_input_is_one_line_and_nothing_written(case: Case, world: World, tmp_path: Path, capsys) -> None:
    world.tmp = tmp_path
    run_case(world, case, capsys)


def test_a_complete_shard_set_merges_and_verifies(world: World, tmp_path: Path, capsys) -> None:
    from datagen.cli import main

    out = tmp_path / "out"
    shutil.copytree(world.shards, out)
    assert main(["-q", "manifest", "merge", str(out)]) == 0
    assert main(["-q", "manifest", "verify", str(out)]) == 0
    single = [r["sample_id"] for r in pq.read_table(world.pairs / "manifest.parquet").to_pylist()]
    merged = [r["sample_id"] for r in pq.read_table(out / "manifest.parquet").to_pylist()]
    assert merged == single


def test_resume_names_every_option_that_differs(world: World, tmp_path: Path, capsys) -> None:
    from datagen.cli import main

    shutil.copytree(world.pairs, tmp_path / "out")
    argv = world.analytic_argv(tmp_path / "out", "--linear", "--seed", "3")
    capsys.readouterr()
    assert main(["-q", *argv]) == 2
    line = capsys.readouterr().err.strip()
    assert "--linear False -> True" in line and "--seed 0 -> 3" in line and "--resolution" not in line


# --------------------------------------------------------------------------- faults


def _raise(exc: BaseException):
    def f(*_a, **_k):
        raise exc

    return f


FAULTS = [
    ("disk full writing plan.json", "datagen.pairs.run.atomic_write",
     lambda w: OSError(errno.ENOSPC, "No space left on device", str(w.tmp / "out" / "plan.json")), 2,
     ("plan.json", "disk is full")),
    ("unwritable output folder", "datagen.pairs.run.atomic_write",
     lambda w: PermissionError(errno.EACCES, "Permission denied", str(w.tmp / "out" / "plan.json")), 2,
     ("plan.json", "Permission denied")),
    ("read-only file system", "datagen.pairs.run.run_items",
     lambda w: OSError(errno.EROFS, "Read-only file system", str(w.tmp / "out" / "samples")), 2, ("samples", "read-only")),
    ("ctrl-c", "datagen.pairs.run.run_items", lambda w: KeyboardInterrupt(), 130, ("interrupted", "rerun")),
    ("a bug", "datagen.pairs.run.run_items", lambda w: RuntimeError("boom"), 3, ("RuntimeError: boom", "-v")),
]


@pytest.mark.parametrize("fault", FAULTS, ids=[f[0] for f in FAULTS])
def test_a_fault_is_one_line_with_its_status(fault, world: World, tmp_path: Path, capsys, monkeypatch) -> None:
    _, target, make, status, names = fault
    world.tmp = tmp_path
    argv = world.analytic_argv(tmp_path / "out")  # the library is made before the fault is armed
    capsys.readouterr()
    monkeypatch.setattr(target, _raise(make(world)))
    from datagen.cli import main

    assert main(["-q", *argv]) == status
    err = capsys.readouterr().err
    lines = [ln for ln in err.splitlines() if ln.strip()]
    assert len(lines) == 1 and lines[0].startswith("ERROR ") and "Traceback" not in err, err
    for n in names:
        assert n in lines[0]
    assert not (tmp_path / "out" / "samples").exists()


def test_verbose_shows_the_traceback_and_the_line(world: World, tmp_path: Path, capsys, monkeypatch) -> None:
    argv = world.analytic_argv(tmp_path / "out")
    capsys.readouterr()
    monkeypatch.setattr("datagen.pairs.run.run_items", _raise(RuntimeError("boom")))
    from datagen.cli import main

    assert main([*argv, "-v"]) == 3  # -v is accepted after the command too
    err = capsys.readouterr().err
    assert "Traceback" in err and err.strip().splitlines()[-1].startswith("ERROR ")


@pytest.mark.skipif(os.geteuid() == 0, reason="root writes into read-only folders")
def test_a_read_only_output_folder_is_refused_before_work(world: World, tmp_path: Path, capsys) -> None:
    from datagen.cli import main

    ro = tmp_path / "ro"
    ro.mkdir()
    ro.chmod(0o500)
    try:
        assert main(["-q", *world.analytic_argv(ro / "out")]) == 2
        assert "--out" in capsys.readouterr().err
        assert not (ro / "out").exists()
    finally:
        ro.chmod(0o700)


def test_stale_temporaries_of_a_killed_run_are_removed(world: World, tmp_path: Path, capsys) -> None:
    from datagen.cli import main

    out = tmp_path / "out"
    shutil.copytree(world.pairs, out)
    dead = subprocess.run([sys.executable, "-c", "import os; print(os.getpid())"], capture_output=True, text=True)
    killed = out / f".manifest.{int(dead.stdout)}-k1ll3d.tmp.parquet"  # its writer is gone
    live = out / f".plan.{os.getppid()}-l1v3.tmp.json"  # a concurrent writer that still runs
    unknown = out / ".README.abc.tmp.md"  # no pid in the name: its writer cannot be told, it is kept
    for f in (killed, live, unknown):
        f.write_bytes(b"half a file")
    assert main(["-q", *world.analytic_argv(out)]) == 0
    assert not killed.exists()
    assert live.exists() and unknown.exists()
    assert main(["-q", "manifest", "verify", str(out)]) == 0


def test_a_finished_run_rerun_rewrites_nothing(world: World, tmp_path: Path) -> None:
    from datagen.cli import main

    out = tmp_path / "out"
    shutil.copytree(world.pairs, out)
    mtime = (out / "plan.json").stat().st_mtime_ns
    before = snapshot(out)
    assert main(["-q", *world.analytic_argv(out)]) == 0
    assert snapshot(out) == before and (out / "plan.json").stat().st_mtime_ns == mtime


def test_eval_report_path_that_is_a_folder(world: World, tmp_path: Path, capsys) -> None:
    from datagen.cli import main

    (tmp_path / "report").mkdir()
    argv = ["-q", "eval", str(world.preds), "--manifest", str(world.pairs), "--out", str(tmp_path / "report")]
    capsys.readouterr()
    assert main(argv) == 2
    err = capsys.readouterr().err
    assert err.startswith("ERROR --out:") and list((tmp_path / "report").iterdir()) == []


def test_a_json_plan_of_the_wrong_shape_names_the_file(world: World, tmp_path: Path, capsys) -> None:
    from datagen.pairs.manifest import read_plan_file
    from manifests import ManifestError

    (tmp_path / "plan.json").write_text(json.dumps({"config": {}, "items": [{"sample_id": 3}]}))
    with pytest.raises(ManifestError, match="plan.json"):
        read_plan_file(tmp_path)


def test_a_full_disk_while_recording_failures_still_ends_cleanly(world: World, tmp_path: Path, capsys,
                                                                  monkeypatch) -> None:
    """Items fail, and the disk is too full for their failure records: the run reports them and exits 1."""
    import datagen.jobs as jobs
    import datagen.pairs.sources.analytic as analytic

    argv = world.analytic_argv(tmp_path / "out", "--max-failures", "100")
    capsys.readouterr()
    real_write = jobs.atomic_write

    def full_disk(path, data):
        if jobs.FAILURES_DIR in Path(path).parts:
            raise OSError(errno.ENOSPC, "No space left on device", str(path))
        return real_write(path, data)

    monkeypatch.setattr(analytic, "produce", _raise(RuntimeError("render crashed")))
    monkeypatch.setattr(jobs, "atomic_write", full_disk)
    from datagen.cli import main

    assert main(["-q", *argv]) == 1
    captured = capsys.readouterr()
    assert "Traceback" not in captured.err and "6 failed of 6" in captured.out
    assert not (tmp_path / "out" / "samples").exists() and not list((tmp_path / "out" / ".staging").iterdir())


# Options of the scan and OLAT sources, as their commands put them in the run's context: changing one on a
# resume must be refused by name (checked on a cheap analytic plan: the check is the same for every source).
SOURCE_OPTIONS = [
    ("keep_raw", False, True, "--keep-raw"),
    ("raw_resolution", None, 768, "--raw-resolution"),
    ("linear", False, True, "--linear"),
    ("bad_frames", [], [17], "--bad-frames"),
    ("downsample", 1, 2, "--downsample"),
    ("basis", "nearest", "smooth", "--basis"),
    ("detector", "mediapipe", "dlib", "--detector"),
    ("light_files_sha256", {"a.json": "0" * 64}, {"a.json": "1" * 64}, "--lights"),
]


@pytest.fixture(scope="module")
def analytic_with_options(world: World, tmp_path_factory):
    from datagen.jobs import JobConfig
    from datagen.pairs.plan import PlanConfig, Subject
    from datagen.pairs.run import generate

    out = tmp_path_factory.mktemp("options") / "run"
    subject = [Subject("sphere000", (("front", 0.0, 0.0),))]
    plan = PlanConfig(source="analytic", hdri_library=str(world.lib), resolution_px=16)
    context = {"hdri_library": str(world.lib), **{k: old for k, old, _, _ in SOURCE_OPTIONS}}
    generate(subject, plan, context, out, JobConfig(progress=False))
    return out, subject, plan, context


@pytest.mark.parametrize("key,old,new,option", SOURCE_OPTIONS, ids=[o[0] for o in SOURCE_OPTIONS])
def test_a_resume_with_another_output_option_is_refused_by_name(analytic_with_options, tmp_path, key, old, new,
                                                                 option) -> None:
    from datagen.jobs import JobConfig
    from datagen.pairs.run import generate

    src, subject, plan, context = analytic_with_options
    out = tmp_path / "run"
    shutil.copytree(src, out)
    before = snapshot(out)
    with pytest.raises(ValueError, match="different plan") as info:
        generate(subject, plan, {**context, key: new}, out, JobConfig(progress=False))
    assert option in str(info.value) and str(out) in str(info.value)
    assert snapshot(out) == before
    shutil.copytree(context["hdri_library"], src.parent / "elsewhere", dirs_exist_ok=True)
    moved = {**context, "hdri_library": str(src.parent / "elsewhere")}  # a location is not an option
    assert generate(subject, plan, moved, out, JobConfig(progress=False)).result.produced == 0
