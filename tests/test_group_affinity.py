"""Group affinity (issue 21, deliverable 6): with at least as many OLAT subject-cameras as workers, whole
groups go to one worker each and that worker runs all their calls (each stack decoded once per run); with
fewer groups than workers they are split as before; a worker drops one group's stacks before the next."""

from __future__ import annotations

from collections import defaultdict

from datagen.jobs import JobConfig, Lanes, dispatch
from datagen.pairs.engine import GROUP_MAX_ITEMS, group_calls, group_lanes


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
