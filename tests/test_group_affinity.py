"""Group affinity (issue 21, deliverable 6): with at least as many OLAT subject-cameras as workers, whole
groups go to one worker each and that worker runs all their calls (each stack decoded once per run; on Ray
one task per group); with fewer groups than workers they are split as before; a worker drops one group's
stacks before the next."""

from __future__ import annotations

import json
import time
from collections import defaultdict
from pathlib import Path

import pytest
from test_ray_cluster import cluster  # noqa: F401 - the two-raylet cluster fixture

from datagen.jobs import JobConfig, Lanes, dispatch
from datagen.pairs.engine import (
    GROUP_MAX_ITEMS,
    NEXT_GROUP_KEY,
    group_batches,
    group_calls,
    group_lanes,
    group_tasks,
)


def _job(k: int, view: str) -> tuple[str, tuple]:
    item = {"index": k, "sample_id": f"olat-s-{view}-{k:03d}", "source": "olat", "subject": "s", "view": view,
            "pitch_deg": 0.0, "yaw_deg": 0.0, "hdri": {}, "renderer": "linear", "spp": 0, "seed": k,
            "split": "train", "resolution_px": 64}  # fmt: skip
    return item["sample_id"], (item, {"ctx": 1}, "/out")


def test_whole_groups_go_to_one_lane_each_when_there_are_enough_groups():
    sizes = {"Cam00": 70, "Cam01": 40, "Cam02": 40, "Cam03": 5}
    todo, k = [], 0
    for view, n in sizes.items():
        todo += [_job(k + j, view) for j in range(n)]
        k += n
    lanes = group_lanes(todo, 2)
    assert isinstance(lanes, Lanes) and len(lanes.lanes) == 2
    views = [{items[0]["view"] for items, _, _ in lane} for lane in lanes.lanes]
    assert set().union(*views) == set(sizes) and not views[0] & views[1]  # every group in exactly one lane
    assert views == [{"Cam00", "Cam03"}, {"Cam01", "Cam02"}]  # largest first to the emptier lane: 75 vs 80 items
    flat = [item["sample_id"] for items, _, _ in lanes.flat() for item in items]
    assert sorted(flat) == sorted(sid for sid, _ in todo) and len(flat) == len(todo)
    for lane in lanes.lanes:  # plan order inside a lane, calls of one group and at most GROUP_MAX_ITEMS
        ids = [item["index"] for items, _, _ in lane for item in items]
        assert ids == sorted(ids)
        assert all(len({i["view"] for i in items}) == 1 and len(items) <= GROUP_MAX_ITEMS for items, _, _ in lane)
    assert group_lanes(todo, 1) is None  # one worker: nothing to pin
    assert group_lanes(todo[:75], 3) is None  # two groups, three workers: split them instead
    assert len(group_calls(todo[:75], 3)) % 3 == 0


def test_each_call_names_the_next_group_of_its_process():
    """Where one process runs a known sequence of calls (a lane; one worker), each call's context names an item of
    the next call of another group (the OLAT source decodes its stack ahead), the last group's none; the items do
    not change. A pool of workers without lanes (calls go to any worker) and Ray get no names."""
    sizes = {"Cam00": 70, "Cam01": 40, "Cam02": 40, "Cam03": 5}
    todo, k = [], 0
    for view, n in sizes.items():
        todo += [_job(k + j, view) for j in range(n)]
        k += n

    def check(sequence) -> list[str]:
        views = [items[0]["view"] for items, _, _ in sequence]
        for n, (_, context, _) in enumerate(sequence):
            later = [v for v in views[n + 1 :] if v != views[n]]
            named = context.get(NEXT_GROUP_KEY)
            assert (named is None) == (not later) and context["ctx"] == 1
            assert named is None or named["view"] == later[0]
        return views

    one = group_batches(JobConfig(workers=1, progress=False))(todo)
    views = check(one)
    assert [i["sample_id"] for items, _, _ in one for i in items] == [sid for sid, _ in todo]
    assert sum(NEXT_GROUP_KEY in c for _, c, _ in one) == len(one) - sum(v == "Cam03" for v in views)
    lanes = group_batches(JobConfig(workers=2, progress=False))(todo)
    assert isinstance(lanes, Lanes)
    for lane in lanes.lanes:
        check(lane)
    assert lanes.flat() != group_lanes(todo, 2).flat()  # names were added
    assert [items for items, _, _ in lanes.flat()] == [items for items, _, _ in group_lanes(todo, 2).flat()]
    split = group_batches(JobConfig(workers=3, progress=False))(todo[:75])  # two groups, three workers
    assert all(NEXT_GROUP_KEY not in c for _, c, _ in split)
    ray = group_batches(JobConfig(workers=2, executor="ray", progress=False))(todo)
    assert all(NEXT_GROUP_KEY not in c for _, c, _ in ray)


def test_a_lane_always_runs_in_the_same_process():
    from ray_jobs import whoami

    lanes = Lanes(tuple(tuple(([f"{lane}-{c}"], f"lane{lane}") for c in range(3)) for lane in range(2)))
    seen: dict[str, set[str]] = defaultdict(set)

    def account(statuses) -> bool:
        for _, _, msg in statuses:
            tag, pid = msg.split()
            seen[tag].add(pid)
        return False

    assert dispatch(whoami, lanes, JobConfig(workers=2, progress=False), account) is False
    assert sorted(seen) == ["lane0", "lane1"]
    assert all(len(pids) == 1 for pids in seen.values())  # every call of a lane met the same process
    assert seen["lane0"] != seen["lane1"]


def test_on_ray_a_task_is_a_whole_group_when_there_are_enough_groups():
    todo = [_job(k, view) for k, view in enumerate(["Cam00"] * 3 + ["Cam01"] * 70 + ["Cam02"] * 5)]
    calls = group_tasks(todo, 2)
    assert [len(items) for items, _, _ in calls] == [70, 5, 3]  # one call per group, the largest first
    assert [{i["view"] for i in items} for items, _, _ in calls] == [{"Cam01"}, {"Cam02"}, {"Cam00"}]
    assert sorted(i["sample_id"] for items, _, _ in calls for i in items) == sorted(sid for sid, _ in todo)
    assert group_tasks(todo, 4) is None  # three groups, four workers: split them instead
    assert isinstance(group_batches(JobConfig(workers=2))(todo), Lanes)  # the process pool pins lanes instead
    assert group_batches(JobConfig(workers=2, executor="ray"))(todo) == calls
    assert len(group_batches(JobConfig(workers=4, executor="ray"))(todo)) == len(group_calls(todo, 4))


def _held_items(groups: dict[str, int]) -> list:
    from ray_jobs import HELD_SOURCE

    from datagen.pairs.plan import WorkItem

    items, k = [], 0
    for view, n in groups.items():
        for _ in range(n):
            sid, (item, _, _) = _job(k, view)
            items.append(WorkItem.from_json({**item, "source": HELD_SOURCE, "sample_id": f"held-{view}-{k:03d}"}))
            k += 1
    return items


@pytest.fixture()
def held_source(monkeypatch):
    from ray_jobs import HELD_SOURCE

    import datagen.pairs.engine as engine

    monkeypatch.setitem(engine.GROUPED_SOURCES, HELD_SOURCE, "ray_jobs")
    monkeypatch.setattr(engine, "GROUP_MAX_ITEMS", 1)  # the process pool would make a call of every item


def _records(out: Path) -> list[dict]:
    return [json.loads((d / "data.json").read_text()) for d in sorted((out / "samples").iterdir())]


@pytest.mark.slow
def test_on_a_ray_cluster_every_stack_is_decoded_once_and_a_lost_node_loses_nothing(cluster, held_source, tmp_path):  # noqa: F811
    """The engine's grouped path on two 1-CPU raylets (``run_items``, Ray executor): with at least as many groups
    as workers each group is one task, so each stack is decoded once and all of a group's items come from one
    process; with the worker node removed mid-run every item is still published exactly once, nothing is left in
    staging, and only the lost group is decoded again (its retry skips the items already published)."""
    import ray
    from test_ray_cluster import _remove_when

    from datagen.jobs import STAGING_DIR
    from datagen.pairs.engine import run_items

    worker = cluster.add_node(num_cpus=1)
    cluster.wait_for_nodes()
    items = _held_items({"Cam00": 4, "Cam01": 4, "Cam02": 3})
    cfg = JobConfig(workers=2, executor="ray", ray_address=cluster.address, max_failures=0, progress=False)
    ray.init(address=cluster.address, log_to_driver=False,
             runtime_env={"worker_process_setup_hook": "ray_jobs.register_held_source"})
    try:
        out = tmp_path / "kept"
        res = run_items(items, out, {"delay_s": 0.05}, cfg)
        assert res.produced == len(items) and not res.failed
        decodes = sorted(p.name.split(".")[0] for p in (out / "shared" / "decodes").iterdir())
        assert decodes == ["s_Cam00", "s_Cam01", "s_Cam02"]  # each stack decoded once in the whole run
        by_group: dict[str, set[int]] = defaultdict(set)
        for rec in _records(out):
            by_group[rec["group"]].add(rec["pid"])
        assert all(len(pids) == 1 for pids in by_group.values()) and len(by_group) == 3

        out = tmp_path / "lost"
        samples = out / "samples"
        removed_at: list = []  # the worker node goes once it has published an item of the group in its hand
        remover = _remove_when(cluster, worker, lambda: samples.is_dir() and len(list(samples.iterdir())) >= 2, removed_at)
        res = run_items(items, out, {"delay_s": 0.5}, cfg)
        ended = time.monotonic()
        remover.join(timeout=60)
    finally:
        ray.shutdown()
    assert removed_at and removed_at[0] < ended  # removed during the run
    assert res.planned == len(items) and res.produced + res.skipped == len(items) and not res.failed
    assert [r["sample_id"] for r in _records(out)] == sorted(i.sample_id for i in items)  # each exactly once
    assert not any((out / STAGING_DIR).iterdir())
    decodes = [p.name.split(".")[0] for p in (out / "shared" / "decodes").iterdir()]
    assert len(decodes) <= 4 and set(decodes) == {"s_Cam00", "s_Cam01", "s_Cam02"}  # at most the lost group twice
