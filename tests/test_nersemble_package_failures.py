"""`nersemble-scan package` on a release with failed participants: exit 1 naming each on stderr (as the build
does), unless --allow-failures; the card lists them either way. Failed = a damaged download (selection.parquet
``failed``) or a selected subject whose conversion failed (``failures/<scan_id>.json``, no published scan)."""

from __future__ import annotations

import json
import shutil

import pytest

from nersemble_scan.cli import main

pytestmark = [pytest.mark.mitsuba]


def _stderr_lines(capsys) -> list[str]:
    return [ln for ln in capsys.readouterr().err.splitlines() if ln.strip()]


def test_package_exits_1_naming_failed_participants_unless_allowed(tmp_path, capsys):
    from nersemble_scan import reader
    from nersemble_scan.synth import SynthConfig, write_fixture

    root = tmp_path / "nersemble"
    # one lighting: the build reads EXP-1-head only (the default second, sunrise, cost half the test's CPU time)
    tiny = SynthConfig(
        subjects=3, image_height_px=48, texture_size_px=32, mesh_resolution=24, spp=1, lightings=("uniform",)
    )
    write_fixture(root, tiny)
    pids = reader.list_participants(root)
    params = reader.camera_params_path(root, pids[0])
    intact = params.read_text()
    params.write_text(intact[:40])  # a truncated download
    rel = tmp_path / "release"
    assert (
        main(
            [
                "-q",
                "build",
                "--nersemble",
                str(root),
                "--geometry",
                str(root / "geometry"),
                "--out",
                str(rel),
                "--sequence",
                "EXP-1-head",
                "--texture-size",
                "32",
                "--light-fit",
                "none",
                "--detector",
                "none",
                "--min-views",
                "2",
                "--shard",
                "0/1",
            ]
        )
        == 1
    )
    damaged, ok, lost = (f"nersemble_{p:03d}" for p in pids)
    # a selected subject whose conversion failed: no published folder, its failure record (as run_jobs writes it)
    shutil.move(rel / lost, tmp_path / lost)
    record = rel / "failures" / f"{lost}.json"
    record.write_text(json.dumps({"scan_id": lost, "error": f"RuntimeError: boom in {rel}/.staging/{lost}.4242\nmore"}))
    (rel / "failures" / f"{ok}.json").write_text(json.dumps({"scan_id": ok, "error": "stale"}))  # published since
    capsys.readouterr()

    assert main(["-q", "package", str(rel), "--nersemble", str(root)]) == 1
    err = _stderr_lines(capsys)
    assert err[0].startswith(f"nersemble-scan: scan {damaged} failed: unreadable") and "camera_params.json" in err[0]
    assert err[1] == f"nersemble-scan: scan {lost} failed: RuntimeError: boom in {rel}/.staging/{lost}.4242"
    assert len(err) == 3 and "2 participant(s) failed" in err[2] and "--allow-failures" in err[2], err
    card = (rel / "README.md").read_text()
    assert f"{pids[0]:03d}: unreadable" in card and f"\n  - {lost}: RuntimeError\n" in card and ok not in card
    assert ".staging" not in card and "boom" not in card  # the card names the type only, not the run's message
    first = {name: (rel / name).read_bytes() for name in ("README.md", "checksums.sha256", "manifest.parquet")}

    # the same failure from another run (another staging pid), and a killed writer's temporary beside it: the
    # packaging's bytes do not change, and the temporary is no record
    record.write_text(json.dumps({"scan_id": lost, "error": f"RuntimeError: boom in {rel}/.staging/{lost}.777"}))
    (rel / "failures" / f".{ok}.host.1.2-abc.tmp.json").write_text("{")
    assert main(["-q", "package", str(rel), "--nersemble", str(root), "--allow-failures"]) == 0
    err = _stderr_lines(capsys)
    assert len(err) == 2 and damaged in err[0] and lost in err[1] and ".777" in err[1]  # still named, exit 0
    assert {name: (rel / name).read_bytes() for name in first} == first

    shutil.move(tmp_path / lost, rel / lost)  # the subject converted after all (a rerun published it)
    record.unlink()
    params.write_text(intact)  # the download repaired, but not rebuilt
    shutil.rmtree(rel / "failures")
    assert main(["-q", "package", str(rel), "--nersemble", str(root)]) == 1  # selection.parquet still says failed
    assert [damaged in ln for ln in _stderr_lines(capsys)] == [True, False]


def test_failure_records_without_a_selection_are_the_scan_ids_not_temporaries(tmp_path):
    from nersemble_scan.release import release_failures

    failures = tmp_path / "failures"
    failures.mkdir()
    (failures / "nersemble_007.json").write_text(json.dumps({"scan_id": "nersemble_007", "error": "ValueError: x"}))
    (failures / ".nersemble_008.host.12.34-q1w2.tmp.json").write_text("{")  # a killed atomic_write's leftover
    (tmp_path / "nersemble_009").mkdir()  # published since: its old record does not count
    (tmp_path / "nersemble_009" / "nersemble_scan.json").write_text("{}")
    (failures / "nersemble_009.json").write_text(json.dumps({"scan_id": "nersemble_009", "error": "stale"}))
    assert release_failures(tmp_path) == {"nersemble_007": "ValueError: x"}
