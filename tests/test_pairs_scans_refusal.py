"""`datagen pairs scans` refuses a scan without landmarks68 when the scans are listed: exit 2, one line naming
its scan.json and the fix, before any plan or render (it used to fail each of that scan's items in produce)."""

from __future__ import annotations

import json

import pytest

from datagen.cli import main as datagen_main


def test_a_scan_without_landmarks_is_refused_before_any_work(builtin_library, tmp_path, capsys):
    scans = tmp_path / "scans"
    assert datagen_main(["-q", "scan", "synth", "--out", str(scans), "--count", "2", "--seed", "5",
                         "--texture-size", "32", "--resolution", "24"]) == 0
    bare = sorted(p for p in scans.iterdir())[1]
    meta = json.loads((bare / "scan.json").read_text())
    assert "landmarks68" in meta
    meta = {k: v for k, v in meta.items() if not k.startswith("landmarks68")}
    (bare / "scan.json").write_text(json.dumps(meta))
    out = tmp_path / "out"
    capsys.readouterr()
    assert datagen_main(["-q", "pairs", "scans", "--scans", str(scans), "--hdri", str(builtin_library), "--out",
                         str(out), "--per-scan", "1", "--resolution", "32", "--spp", "1", "--no-progress"]) == 2
    err = [ln for ln in capsys.readouterr().err.splitlines() if ln.strip()]
    assert len(err) == 1 and err[0].startswith(f"ERROR {bare / 'scan.json'}: has no landmarks68"), err
    assert f"datagen scan landmarks {bare}" in err[0] and "by hand" in err[0]
    assert not out.exists() or not any(out.rglob("*.json"))  # no plan, no record: nothing was started


def test_start_up_checks_read_scan_json_only_not_the_scans(builtin_library, tmp_path, monkeypatch):
    """With more scans than the per-worker scan cache holds (8), the landmark check and the licence lines used to
    load every scan in full twice before the first pair; they read only scan.json now: 0 full loads."""
    import shutil

    import datagen.pairs.options as options
    import renderers.scan as scan_module

    scans = tmp_path / "scans"
    assert datagen_main(["-q", "scan", "synth", "--out", str(scans), "--count", "1", "--seed", "5",
                         "--texture-size", "16", "--resolution", "24"]) == 0
    (first,) = scans.iterdir()
    for k in range(1, 10):  # 10 scans: copies under their own ids and licences
        copy = shutil.copytree(first, scans / f"copy{k}")
        meta = json.loads((copy / "scan.json").read_text())
        (copy / "scan.json").write_text(json.dumps({**meta, "id": copy.name, "licence": f"licence {k}"}))
    loads, seen = [], {}
    real_load = scan_module.load_scan
    monkeypatch.setattr(scan_module, "load_scan", lambda folder: loads.append(folder) or real_load(folder))

    def first_pair(args, subjects, cfg, context, *, licences, seconds_per_item):  # where the first pair would start
        seen.update(loads=len(loads), licences=licences, subjects=len(subjects))
        return 0

    monkeypatch.setattr(options, "execute", first_pair)
    assert datagen_main(["-q", "pairs", "scans", "--scans", str(scans), "--hdri", str(builtin_library), "--out",
                         str(tmp_path / "out"), "--per-scan", "1", "--resolution", "32", "--spp", "1",
                         "--no-progress"]) == 0
    assert seen["subjects"] == 10 and seen["loads"] == 0, seen
    scan_lines = [ln for ln in seen["licences"] if ln.startswith("scan ")]
    assert scan_lines == sorted([f"scan {first.name}: {json.loads((first / 'scan.json').read_text())['licence']}"]
                                + [f"scan copy{k}: licence {k}" for k in range(1, 10)])


@pytest.mark.parametrize("edit", [
    pytest.param(lambda m: m["landmarks68"].__setitem__(0, 10**7), id="landmark-outside-the-mesh"),
    pytest.param(lambda m: m.__setitem__("landmarks68_confidence", [7.0] + [1.0] * 67), id="confidence-7"),
    pytest.param(lambda m: m.__setitem__("material", {"specular_roughness": 0.0}), id="material"),
])
def test_a_scan_the_loader_rejects_is_refused_at_start_up(builtin_library, tmp_path, capsys, monkeypatch, edit):
    """What load_scan refuses in scan.json, also against the mesh, is refused before the plan (exit 2, naming the
    scan.json), without loading any scan in full (no maps, no seam split)."""
    import renderers.scan as scan_module

    scans = tmp_path / "scans"
    assert datagen_main(["-q", "scan", "synth", "--out", str(scans), "--count", "2", "--seed", "5",
                         "--texture-size", "16", "--resolution", "24"]) == 0
    bad = sorted(scans.iterdir())[1]
    meta = json.loads((bad / "scan.json").read_text())
    edit(meta)
    (bad / "scan.json").write_text(json.dumps(meta))
    with pytest.raises(scan_module.ScanFormatError):  # the loader does refuse it
        scan_module.load_scan(bad)
    loads = []
    monkeypatch.setattr(scan_module, "load_scan", lambda folder: loads.append(folder))
    capsys.readouterr()
    assert datagen_main(["-q", "pairs", "scans", "--scans", str(scans), "--hdri", str(builtin_library), "--out",
                         str(tmp_path / "out"), "--per-scan", "1", "--resolution", "32", "--spp", "1",
                         "--no-progress", "--dry-run"]) == 2
    err = [ln for ln in capsys.readouterr().err.splitlines() if ln.strip()]
    assert len(err) == 1 and err[0].startswith(f"ERROR {bad / 'scan.json'}"), err
    assert loads == []
