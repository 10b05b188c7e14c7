"""Leftovers of issue 21: one writer per output folder (a lock that a dead writer's successor takes over),
`olat relight` and `align` published whole through staging, a resume that re-checks what it skips, a stray
file in an OLAT capture folder named, and NeRSemble participants whose files cannot be read reported as
failures rather than dropped."""

from __future__ import annotations

import json
import os
import shutil
import subprocess
import sys
from pathlib import Path

import pytest
from bad_inputs import World, world_fixture  # noqa: F401 - the shared `world` fixture

from manifests.writers import OutputBusy, OutputLock, process_start, staged_output


def _lock_file(path: Path, host: str, pid: int, start: int) -> None:
    path.write_text(json.dumps({"host": host, "pid": pid, "start": start, "command": "test"}))


def test_a_live_lock_refuses_and_a_dead_or_expired_one_is_taken_over(tmp_path, monkeypatch):
    monkeypatch.setenv("OPENDELIGHT_HOST", "nodeA")
    out = tmp_path / "out"
    lock = OutputLock(out)
    with lock:  # this process holds it: a second writer (here, the same process again) is refused
        with pytest.raises(OutputBusy, match="is writing into this folder"):
            OutputLock(out).acquire()
    assert not lock.path.exists()  # released on exit
    parent = os.getppid()
    _lock_file(lock.path, "nodeA", parent, process_start(parent))  # a live process of this host
    with pytest.raises(OutputBusy, match=f"pid {parent}"):
        OutputLock(out).acquire()
    proc = subprocess.Popen([sys.executable, "-c", "pass"])
    start = process_start(proc.pid) or 1
    proc.wait()
    _lock_file(lock.path, "nodeA", proc.pid, start)  # a dead one of this host: taken over at once
    with OutputLock(out) as mine:
        assert json.loads(mine.path.read_text())["pid"] == os.getpid()
    _lock_file(lock.path, "nodeB", proc.pid, start)  # another host's, fresh: its lease holds
    with pytest.raises(OutputBusy, match="host nodeB"):
        OutputLock(out, lease_s=600).acquire()
    old = lock.path.stat().st_mtime - 700
    os.utime(lock.path, (old, old))  # ... until it expires
    with OutputLock(out, lease_s=600):
        pass
    assert not lock.path.exists()


def test_staged_output_replaces_whole_refuses_foreign_folders_and_restores_after_a_kill(tmp_path):
    out = tmp_path / "out"
    with staged_output(out, "done.json") as stage:
        (stage / "a.txt").write_text("1")
        (stage / "done.json").write_text("{}")
    with pytest.raises(RuntimeError, match="boom"), staged_output(out, "done.json") as stage:
        (stage / "b.txt").write_text("half")
        raise RuntimeError("boom")
    assert sorted(p.name for p in out.iterdir()) == ["a.txt", "done.json"]  # the failed run left nothing
    with staged_output(out, "done.json") as stage:
        (stage / "done.json").write_text("{}")
    assert sorted(p.name for p in out.iterdir()) == ["done.json"]  # replaced whole, not merged
    assert sorted(p.name for p in tmp_path.iterdir()) == ["out"]  # no staging, no lock left
    mine = tmp_path / "mine"
    mine.mkdir()
    (mine / "thesis.tex").write_text("x")
    with pytest.raises(ValueError, match="not an earlier output"), staged_output(mine, "done.json"):
        pass
    assert (mine / "thesis.tex").read_text() == "x"
    # a writer killed between moving the earlier output aside and renaming the new one in: the next run puts it back
    proc = subprocess.Popen([sys.executable, "-c", "pass"])
    start = process_start(proc.pid) or 1
    proc.wait()
    from manifests.writers import host_name

    aside = tmp_path / f".out.old.{host_name()}.{proc.pid}.{start}"
    out.rename(aside)
    with staged_output(out, "done.json") as stage:
        assert out.is_dir() and (out / "done.json").is_file()  # restored before this run writes
        (stage / "done.json").write_text('{"new": 1}')
    assert not aside.exists() and (out / "done.json").read_text() == '{"new": 1}'


RELIGHT = ["olat", "relight", "--subject", "synth0000", "--camera", "Cam00", "--rotations", "2"]


def test_relight_is_published_whole_and_a_second_writer_is_refused(world: World, tmp_path, capsys):
    from datagen.cli import main

    argv = [*RELIGHT, "--olat", str(world.olat), "--hdri", str(world.hdri)]
    out = tmp_path / "relit"
    assert main(["-q", *argv, "--out", str(out)]) == 0
    first = {p.name: p.read_bytes() for p in out.iterdir()}
    assert sorted(first) == ["albedo.exr", "relit_0000.exr", "relit_0000.png", "relit_0001.exr", "relit_0001.png",
                             "weights.json"]
    assert sorted(p.name for p in tmp_path.iterdir()) == ["relit"]  # no staging or lock beside it
    capsys.readouterr()
    with OutputLock(out):  # another relight holds --out
        assert main(["-q", *argv, "--out", str(out)]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and err[0].startswith("ERROR --out") and "is writing into this folder" in err[0]
    assert {p.name: p.read_bytes() for p in out.iterdir()} == first  # untouched
    assert main(["-q", *argv, "--rotations", "1", "--out", str(out)]) == 0  # the lock is gone: replaced whole
    assert sorted(p.name for p in out.iterdir()) == ["albedo.exr", "relit_0000.exr", "relit_0000.png", "weights.json"]
    assert (out / "relit_0000.exr").read_bytes() == first["relit_0000.exr"]  # same rotation 0, same bytes


def test_a_stray_file_in_a_capture_folder_is_named(world: World, tmp_path, caplog):
    from datagen.cli import main

    olat = tmp_path / "olat"
    shutil.copytree(world.olat, olat)
    capture = olat / "Cam00" / "synth0000"
    (capture / "synth0000.000005 (copy).exr").write_bytes((capture / "synth0000.000005.exr").read_bytes())
    (capture / ".DS_Store").write_bytes(b"")  # hidden: not worth a word
    with caplog.at_level("WARNING"):
        assert main(["-q", *RELIGHT, "--olat", str(olat), "--hdri", str(world.hdri), "--out", str(tmp_path / "r")]) == 0
    stray = [r.getMessage() for r in caplog.records if "not read" in r.getMessage()]
    assert len(stray) == 1 and "synth0000.000005 (copy).exr" in stray[0] and ".DS_Store" not in stray[0]


def test_a_resume_reproduces_a_sample_whose_record_is_damaged(world: World, tmp_path):
    from datagen.cli import main

    out = tmp_path / "out"
    shutil.copytree(world.pairs, out)
    samples = sorted((out / "samples").iterdir())
    original = [(s / "record.json").read_bytes() for s in samples[:3]]
    (samples[0] / "record.json").write_text("{")  # unreadable
    (samples[1] / "record.json").write_text("{}")  # JSON, but not a record
    (samples[2] / "image.png").unlink()  # a file the record lists is gone
    assert main(["-q", *world.analytic_argv(out)]) == 0
    assert [(s / "record.json").read_bytes() for s in samples[:3]] == original  # produced again, the same bytes
    assert main(["-q", "manifest", "verify", str(out)]) == 0


def test_a_resume_reproduces_a_sample_whose_file_was_cut_short(world: World, tmp_path):
    """A listed file that is there but shorter than published (a truncated copy, a disk error) is no done sample:
    the resume produces it again (a stat per file, no hashing) instead of trusting it until `manifest verify`."""
    from datagen.cli import main

    out = tmp_path / "out"
    shutil.copytree(world.pairs, out)
    sample = sorted((out / "samples").iterdir())[0]
    image = sample / "image.png"
    original = image.read_bytes()
    image.write_bytes(original[: len(original) // 2])
    assert main(["-q", *world.analytic_argv(out)]) == 0
    assert image.read_bytes() == original  # produced again, the same bytes
    assert main(["-q", "manifest", "verify", str(out)]) == 0


def test_a_resume_checks_old_records_without_sizes_for_presence_only(tmp_path):
    """Records written before sizes were recorded list files without ``size_bytes``: such a file counts at any
    size, but must still be there as a file; a record with sizes is held to them."""
    from datagen.pairs.engine import RECORD_NAME, sample_complete

    def sample(name: str, files: dict) -> Path:
        folder = tmp_path / name
        folder.mkdir()
        (folder / "image.png").write_bytes(b"12345")
        (folder / RECORD_NAME).write_text(json.dumps({"files": files}))
        return folder

    old = sample("old", {"image": {"path": "samples/old/image.png"}})
    assert sample_complete(old)
    (old / "image.png").write_bytes(b"1")  # another size: an old record cannot tell
    assert sample_complete(old)
    (old / "image.png").unlink()
    assert not sample_complete(old)
    (old / "image.png").mkdir()  # a folder where the file was is no file
    assert not sample_complete(old)
    sized = sample("sized", {"image": {"path": "samples/sized/image.png", "size_bytes": 5}})
    assert sample_complete(sized)
    (sized / "image.png").write_bytes(b"1234")
    assert not sample_complete(sized)


def _damaged_copy(src: Path, tmp_path: Path, keep: int = 0) -> tuple[Path, list[int]]:
    """A copy of ``src`` (conftest's shared, read-only ``nersemble_two``) whose first participant's
    camera_params.json is truncated (a broken download)."""
    from nersemble_scan import reader

    root = tmp_path / "nersemble"
    shutil.copytree(src, root)
    pids = reader.list_participants(root)
    params = reader.camera_params_path(root, pids[0])
    params.write_text(params.read_text()[: keep or len(params.read_text()) // 2])
    return root, pids


@pytest.mark.mitsuba
def test_an_unreadable_participant_is_a_failure_not_a_skip(nersemble_two, tmp_path):
    from nersemble_scan import reader
    from nersemble_scan.select import SelectionConfig, select_subjects

    root, pids = _damaged_copy(nersemble_two, tmp_path)
    (root / reader.METADATA_CSV).unlink()  # nobody has a metadata row now
    rows = {r.pid: r for r in select_subjects(root, SelectionConfig(min_views=2))}
    assert rows[pids[0]].failed and not rows[pids[0]].selected and "camera_params.json" in rows[pids[0]].reason
    assert rows[pids[1]].selected and not rows[pids[1]].failed  # no metadata row: taken, not a failure
    assert "no metadata row" in rows[pids[1]].reason


@pytest.mark.mitsuba
@pytest.mark.slow
def test_nersemble_build_names_the_unreadable_participant_exits_1_and_the_card_lists_it(nersemble_two, tmp_path):
    root, pids = _damaged_copy(nersemble_two, tmp_path, keep=40)
    rel = tmp_path / "release"
    cmd = [sys.executable, "-m", "nersemble_scan.cli", "-q", "build", "--nersemble", str(root), "--geometry",
           str(root / "geometry"), "--out", str(rel), "--sequence", "EXP-1-head", "--texture-size", "32",
           "--light-fit", "none", "--detector", "none", "--min-views", "2"]  # fmt: skip
    env = {**os.environ, "PYTHONPATH": str(Path(__file__).parents[1])}
    done = subprocess.run(cmd, env=env, capture_output=True, text=True, timeout=600)
    assert done.returncode == 1, done.stderr
    assert f"{pids[0]:03d}" in done.stderr and "camera_params.json" in done.stderr
    assert (rel / "failures" / f"nersemble_{pids[0]:03d}.json").is_file()
    card = (rel / "README.md").read_text()
    assert "failed" in card and f"{pids[0]:03d}: unreadable" in card
    assert (rel / f"nersemble_{pids[1]:03d}").is_dir()
