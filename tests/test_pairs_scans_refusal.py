"""`datagen pairs scans` refuses a scan without landmarks68 when the scans are listed: exit 2, one line naming
its scan.json and the fix, before any plan or render (it used to fail each of that scan's items in produce)."""

from __future__ import annotations

import json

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
