"""The pair engine on the closed-form source: determinism, splits, kill-and-resume, Ray,
shards, failures, verify and the paper's layout."""

from __future__ import annotations

import json
import math
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

from datagen.jobs import JobConfig
from datagen.pairs.manifest import merge, verify
from datagen.pairs.plan import PlanConfig, Subject, build_plan, scan_view_name
from datagen.pairs.run import generate
from hdri import sphere
from hdri.library import load_library, load_map
from manifests import read_table
from manifests.imageio import read_png, srgb_decode

VIEWS = tuple((scan_view_name(p, y), float(p), float(y)) for p in (-20, 20) for y in (-40, 0, 40))


def _subjects(n: int) -> list[Subject]:
    return [Subject(f"sphere{k:03d}", VIEWS) for k in range(n)]


def _cfg(lib: Path, **kw) -> PlanConfig:
    base = dict(source="analytic", hdri_library=str(lib), per_view=1, renderer="closed-form", spp=0, resolution_px=32)
    base.update(kw)
    return PlanConfig(**base)


def _run(lib: Path, out: Path, n_subjects: int = 3, run: JobConfig = JobConfig(progress=False), **kw):
    return generate(_subjects(n_subjects), _cfg(lib, **kw), {"hdri_library": str(lib)}, out, run, layout="opendelight")


def test_same_seed_gives_identical_manifest_and_plan_differs_with_seed(builtin_library, tmp_path):
    a = _run(builtin_library, tmp_path / "a")
    _run(builtin_library, tmp_path / "b")
    assert (tmp_path / "a" / "manifest.parquet").read_bytes() == (tmp_path / "b" / "manifest.parquet").read_bytes()
    c = build_plan(_subjects(3), _cfg(builtin_library, seed=1))
    assert [i.hdri for i in c] != [i.hdri for i in a.items]
    assert verify(tmp_path / "a") == []


def test_no_split_leakage(builtin_library, tmp_path):
    items = build_plan(_subjects(12), _cfg(builtin_library, per_view=2))
    hdri_split = {e.hdri_id: e.split for e in load_library(builtin_library)}
    subject_splits: dict[str, set[str]] = {}
    for it in items:
        subject_splits.setdefault(it.subject, set()).add(it.split)
        assert hdri_split[it.hdri["hdri_id"]] == it.split  # an eval HDRI never lights a train sample
    assert all(len(s) == 1 for s in subject_splits.values())
    assert {"train", "eval"} <= {it.split for it in items}


def test_closed_form_pixels_match_the_irradiance_integral(builtin_library, tmp_path):
    out = _run(builtin_library, tmp_path / "o", n_subjects=1, resolution_px=48)
    item = out.items[0]
    rec = json.loads((tmp_path / "o" / "samples" / item.sample_id / "record.json").read_text())
    img = srgb_decode(read_png(tmp_path / "o" / rec["files"]["image"]["path"]))
    alb = srgb_decode(read_png(tmp_path / "o" / rec["files"]["albedo"]["path"]))
    # the centre pixel of a frontal view: normal = view direction
    c = 24
    n = 48
    x = (c + 0.5) / n * 2.2 - 1.1
    y = -x
    nz = math.sqrt(1 - x * x - y * y)
    view_rot = sphere.rotation_y(math.radians(item.yaw_deg)) @ sphere.rotation_x(-math.radians(item.pitch_deg))
    normal = view_rot @ np.array([x, y, nz])
    e2w = np.asarray(item.hdri["env_to_world"]).reshape(3, 3)
    path = {e.hdri_id: e.path for e in load_library(builtin_library)}[item.hdri["hdri_id"]]
    irr = sphere.irradiance_direct(load_map(path), normal[None], e2w)[0]
    expected = alb[c, c] / math.pi * irr * item.hdri["exposure"]
    np.testing.assert_allclose(img[c, c], np.clip(expected, 0, 1), rtol=0.04, atol=0.01)


def test_shards_merge_to_the_single_run(builtin_library, tmp_path):
    _run(builtin_library, tmp_path / "single")
    for i in range(3):
        _run(builtin_library, tmp_path / "sharded", run=JobConfig(shard_index=i, shard_count=3, progress=False))
    shards = sorted(p.name for p in (tmp_path / "sharded").glob("manifest.shard-*.parquet"))
    assert len(shards) == 3
    merge(tmp_path / "sharded", shards)
    a = read_table(tmp_path / "single" / "manifest.parquet").to_pylist()
    b = read_table(tmp_path / "sharded" / "manifest.parquet").to_pylist()
    assert a == b


def test_a_shard_of_another_count_into_a_folder_of_shards_is_refused_by_name(builtin_library, tmp_path):
    """Shard 1/2 into a folder holding shard manifests of 3 (a SLURM rerun whose task count is not the shard
    count, or a plain --shard slip) would leave -of-002 beside -of-003 for the merge: refused, nothing written."""
    out = tmp_path / "sharded"
    _run(builtin_library, out, run=JobConfig(shard_index=0, shard_count=3, progress=False))
    before = sorted(p.name for p in out.rglob("*"))
    with pytest.raises(ValueError, match=r"shard manifests of 3 shards .*shard 1 of 2 .*--shard I/3, I in 0\.\.2.*new OUT"):
        _run(builtin_library, out, run=JobConfig(shard_index=1, shard_count=2, progress=False))
    with pytest.raises(ValueError, match=r"--shard I/3, I in 0\.\.2"):  # never an impossible "--shard 5/3"
        _run(builtin_library, out, run=JobConfig(shard_index=5, shard_count=8, progress=False))
    assert sorted(p.name for p in out.rglob("*")) == before
    _run(builtin_library, out, run=JobConfig(shard_index=1, shard_count=3, progress=False))  # the same count runs
    assert len(list(out.glob("manifest.shard-*-of-003.parquet"))) == 2


def test_a_denoised_run_published_before_the_targets_spp_rule_is_refused_not_mixed(builtin_library, tmp_path,
                                                                                    monkeypatch):
    """A denoised render's targets moved from the beauty's spp to 16 (renderers.passes.aux_spp): a denoised run
    begun under the old rule (here: its digest without the rule) resumed by this code would keep its 4-spp
    targets beside new 16-spp ones. It is refused, naming the rule; a raw run's digest is unchanged."""
    import datagen.pairs.run as run
    from renderers.passes import AUX_SPP

    def pairs(out, denoise="oidn", spp=4):
        return generate(_subjects(2), _cfg(builtin_library, spp=spp),
                        {"hdri_library": str(builtin_library), "denoise": denoise}, out, JobConfig(progress=False))

    with monkeypatch.context() as m:
        m.setattr(run, "rule_options", lambda plan_config, context: {})  # the code before the rule
        pairs(tmp_path / "old")
        pairs(tmp_path / "raw", denoise="none")
    with pytest.raises(ValueError, match=rf"different plan.*targets' spp of a denoised render.*None -> {AUX_SPP}"):
        pairs(tmp_path / "old")
    pairs(tmp_path / "raw", denoise="none")  # resumes: a raw render's targets did not change
    fresh = json.loads(pairs(tmp_path / "new").manifest.with_name("plan.json").read_text())
    assert fresh["config"]["context"]["targets_spp"] == AUX_SPP
    pairs(tmp_path / "new")  # and a run begun with the rule resumes


def test_failures_are_recorded_and_do_not_stop_the_run(builtin_library, tmp_path, monkeypatch):
    from datagen.pairs.sources import analytic

    original = analytic.produce

    def flaky(item, context, stage):
        if item.view == VIEWS[1][0]:
            raise RuntimeError("synthetic failure")
        return original(item, context, stage)

    monkeypatch.setattr(analytic, "produce", flaky)
    out = _run(builtin_library, tmp_path / "f", n_subjects=2)
    assert len(out.result.failed) == 2 and out.result.produced == len(out.items) - 2
    failure = json.loads((tmp_path / "f" / "failures" / f"{out.result.failed[0]}.json").read_text())
    assert "synthetic failure" in failure["error"]
    monkeypatch.setattr(analytic, "produce", original)
    again = _run(builtin_library, tmp_path / "f", n_subjects=2)  # the rerun retries only the failed ones
    assert again.result.produced == 2 and not again.result.failed
    assert not list((tmp_path / "f" / "failures").glob("*.json"))


def test_max_failures_stops_early(builtin_library, tmp_path, monkeypatch):
    from datagen.pairs.sources import analytic

    monkeypatch.setattr(analytic, "produce", lambda *a: (_ for _ in ()).throw(RuntimeError("always")))
    out = _run(builtin_library, tmp_path / "m", run=JobConfig(max_failures=2, progress=False))
    assert out.result.stopped_early and len(out.result.failed) == 3


def test_verify_catches_a_modified_file(builtin_library, tmp_path):
    _run(builtin_library, tmp_path / "v", n_subjects=1)
    rows = read_table(tmp_path / "v" / "manifest.parquet").to_pylist()
    victim = tmp_path / "v" / rows[2]["albedo_path"]
    data = bytearray(victim.read_bytes())
    data[-20] ^= 0xFF
    victim.write_bytes(bytes(data))
    problems = verify(tmp_path / "v")
    assert rows[2]["albedo_path"] in problems[0]
    # ... and, where the layout export hard-links it, its copy in opendelight/ (the same bytes): nothing else.
    assert len(problems) <= 2 and all("does not match" in p for p in problems)
    assert len(problems) == 1 or problems[1].startswith("opendelight/")


def test_opendelight_layout(builtin_library, tmp_path):
    out = _run(builtin_library, tmp_path / "l", n_subjects=3)
    layout = tmp_path / "l" / "opendelight"
    for it in out.items:
        split = "val" if it.split == "eval" else "train"
        assert (layout / split / it.subject / "align_image").is_dir()
    per_subject = {}
    for it in out.items:
        per_subject[it.subject] = per_subject.get(it.subject, 0) + 1
    for subject, count in per_subject.items():
        split = "val" if out.items[[i.subject for i in out.items].index(subject)].split == "eval" else "train"
        names = sorted(p.name for p in (layout / split / subject / "align_image").iterdir())
        assert names == [f"{k:05d}.png" for k in range(count)]
        # the layout's files are the manifest's files
        first = next(i for i in out.items if i.subject == subject)
        src = tmp_path / "l" / "samples" / first.sample_id / "albedo.png"
        assert (layout / split / subject / "align_diffuse" / "00000.png").read_bytes() == src.read_bytes()


@pytest.mark.slow
def test_ray_on_a_local_instance_gives_the_same_manifest(builtin_library, tmp_path):
    pytest.importorskip("ray")
    _run(builtin_library, tmp_path / "local", n_subjects=2)
    _run(builtin_library, tmp_path / "ray", n_subjects=2, run=JobConfig(executor="ray", workers=2, progress=False))
    assert (tmp_path / "local" / "manifest.parquet").read_bytes() == (tmp_path / "ray" / "manifest.parquet").read_bytes()


@pytest.mark.slow
def test_sigkill_then_resume_finishes_with_nothing_lost_or_duplicated(builtin_library, tmp_path):
    out = tmp_path / "killed"
    cmd = [
        sys.executable, "-m", "datagen.cli", "-q", "pairs", "analytic", "--hdri", str(builtin_library),
        "--out", str(out), "--subjects", "4", "--per-view", "2", "--resolution", "48", "--workers", "2", "--no-progress",
    ]  # fmt: skip
    proc = subprocess.Popen(cmd, start_new_session=True, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    deadline = time.monotonic() + 120
    while time.monotonic() < deadline:
        done = list((out / "samples").glob("*/record.json")) if (out / "samples").is_dir() else []
        if len(done) >= 5:
            break
        if proc.poll() is not None:
            pytest.fail("the run finished before it could be killed; make it longer")
        time.sleep(0.05)
    os.killpg(proc.pid, signal.SIGKILL)
    proc.wait()
    planned = 4 * len(VIEWS) * 2
    partial = list((out / "samples").iterdir())
    assert 0 < len(partial) < planned
    assert all((d / "record.json").is_file() for d in partial)  # no half-written sample is visible
    assert subprocess.run(cmd, capture_output=True).returncode == 0
    rows = read_table(out / "manifest.parquet").to_pylist()
    assert len(rows) == planned and len({r["sample_id"] for r in rows}) == planned
    assert sorted(p.name for p in (out / "samples").iterdir()) == sorted(r["sample_id"] for r in rows)
    assert verify(out) == []
    # and it equals an uninterrupted run
    clean = tmp_path / "clean"
    cmd_clean = [c if c != str(out) else str(clean) for c in cmd]
    assert subprocess.run(cmd_clean, capture_output=True).returncode == 0
    assert (clean / "manifest.parquet").read_bytes() == (out / "manifest.parquet").read_bytes()


def test_a_different_plan_is_refused_in_the_same_folder(builtin_library, tmp_path):
    _run(builtin_library, tmp_path / "p", n_subjects=1)
    with pytest.raises(ValueError, match="different plan"):
        _run(builtin_library, tmp_path / "p", n_subjects=1, seed=1)
    again = _run(builtin_library, tmp_path / "p", n_subjects=1)  # the same plan resumes (nothing to do)
    assert again.result.produced == 0 and again.result.skipped == len(again.items)


def test_merge_refuses_an_incomplete_set_of_shards(builtin_library, tmp_path):
    from datagen.cli import main as datagen_main

    _run(builtin_library, tmp_path / "s", run=JobConfig(shard_index=0, shard_count=3, progress=False))
    assert datagen_main(["-q", "manifest", "merge", str(tmp_path / "s")]) == 2
    assert not (tmp_path / "s" / "manifest.parquet").exists()


def test_subject_draws_use_the_whole_id():
    from datagen.pairs.sources.scan_cli import scan_subjects

    a, b = scan_subjects(["synth_head_0000", "synth_head_0001"], 6, seed=0)
    assert a.views != b.views  # ids sharing a long prefix still get their own views
