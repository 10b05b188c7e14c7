"""Held-out sets by hash rank: exact sizes, no empty side, stability under additions and renames, and a
run that would leave a split empty says so on the console and in its card."""

from __future__ import annotations

import logging

import numpy as np
import pytest

from datagen.jobs import JobConfig
from datagen.pairs.plan import PlanConfig, Subject, build_plan, scan_view_name, subject_splits
from datagen.pairs.run import generate
from manifests.splits import eval_count, hash_key, rank_split

VIEWS = ((scan_view_name(0, 0), 0.0, 0.0),)


@pytest.mark.parametrize("n", range(0, 41))
@pytest.mark.parametrize("fraction", [0.0, 0.01, 0.1, 0.2, 0.25, 0.5, 0.8, 0.99, 1.0])
def test_eval_size_is_round_f_n_never_empty_never_all(n, fraction):
    names = [f"s{k}" for k in range(n)]
    splits = rank_split(names, "salt", fraction=fraction)
    n_eval = sum(v == "eval" for v in splits.values())
    assert n_eval == eval_count(n, fraction)
    if n <= 1 or fraction == 0.0:
        assert n_eval == 0
    else:
        assert 1 <= n_eval <= n - 1
        # exactly round(f·N) wherever that is already inside [1, N-1] (half rounds up)
        want = int(np.floor(fraction * n + 0.5))
        if 1 <= want <= n - 1:
            assert n_eval == want


def test_the_reported_cases():
    # three scans at the default 0.2: one eval scan, not two; one subject: train, no eval
    assert sorted(subject_splits(["a", "b", "c"], 0.2, None).values()).count("eval") == 1
    assert subject_splits(["only"], 0.2, None) == {"only": "train"}


def test_renames_move_nothing_and_additions_move_at_most_as_many():
    rng = np.random.default_rng(0)
    names = [f"subject_{k:03d}" for k in range(30)]
    before = rank_split(names, "salt", fraction=0.2)
    # the key is of the name only: shuffling the input order changes nothing
    assert rank_split(list(rng.permutation(names)), "salt", fraction=0.2) == before
    for added in (1, 3, 7):
        more = names + [f"new_{k}" for k in range(added)]
        after = rank_split(more, "salt", fraction=0.2)
        moved = sum(after[n] != before[n] for n in names)
        assert moved <= added
        # and every eval name that stayed has a lower key than every train name (a prefix of one order)
        keys = {n: hash_key("salt", n) for n in more}
        evals = [keys[n] for n in more if after[n] == "eval"]
        assert len(evals) == eval_count(len(more), 0.2)
        assert max(evals) < min(keys[n] for n in more if after[n] == "train")


def _cfg(lib, **kw):
    base = dict(source="analytic", hdri_library=str(lib), per_view=1, renderer="closed-form", spp=0, resolution_px=16)
    base.update(kw)
    return PlanConfig(**base)


def test_plan_of_three_subjects_has_both_sides(builtin_library):
    items = build_plan([Subject(f"sphere{k}", VIEWS) for k in range(3)], _cfg(builtin_library))
    per_subject = {i.subject: i.split for i in items}
    assert sorted(per_subject.values()) == ["eval", "train", "train"]


def test_one_subject_run_warns_on_console_and_in_card(builtin_library, tmp_path, caplog):
    out = tmp_path / "one"
    with caplog.at_level(logging.WARNING):
        outcome = generate(
            [Subject("sphere0", VIEWS)], _cfg(builtin_library), {"hdri_library": str(builtin_library)}, out,
            JobConfig(progress=False), layout="opendelight",
        )  # fmt: skip
    assert {i.split for i in outcome.items} == {"train"}
    assert any("eval" in r.getMessage() and "empty" in r.getMessage() for r in caplog.records if r.levelno == logging.WARNING)
    card = (out / "README.md").read_text()
    assert "Warning" in card and "eval" in card and "empty" in card
    assert (out / "opendelight" / "train").is_dir() and not (out / "opendelight" / "val").exists()
