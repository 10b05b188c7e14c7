"""bench/rehearsal.py's figures: a middle-80 % rate is a rate only over a window of real length; pairs that
publish in one burst (milliseconds each, after a run's fixed start) give no rate and no efficiency, not a
meaningless 15,211 pairs/min and an "efficiency" of 0.07."""

from __future__ import annotations

import importlib.util
import json
import math
from pathlib import Path

import numpy as np

SPEC = importlib.util.spec_from_file_location("rehearsal", Path(__file__).parents[1] / "bench" / "rehearsal.py")
rehearsal = importlib.util.module_from_spec(SPEC)
SPEC.loader.exec_module(rehearsal)


def test_a_steady_run_has_its_rate_and_a_burst_has_none():
    steady = np.arange(100) * 0.5  # one pair every 0.5 s: 120 pairs/min
    assert math.isclose(rehearsal.middle_rate(steady), 120.0)
    burst = 30.0 + np.arange(250) * 0.003  # 250 pairs within 0.75 s after a 30 s start
    assert math.isnan(rehearsal.middle_rate(burst))
    assert math.isnan(rehearsal.middle_rate(np.array([1.0, 2.0])))  # too few pairs for a window


def test_efficiency_is_no_figure_when_a_rate_is_none():
    assert rehearsal.efficiency(180.0, 100.0) == 0.9
    assert rehearsal.efficiency(2035.1, float("nan")) is None
    assert rehearsal.efficiency(float("nan"), 100.0) is None
    assert rehearsal.shown(None, 5) == "  n/a" and rehearsal.shown(0.8645, 0, 2) == "0.86"


def test_a_whole_run_rate_of_nothing_produced_is_json_null():
    assert rehearsal.whole_rate(30, [20.0, 10.0]) == 60.0
    assert rehearsal.whole_rate(0, [5.0, 6.0]) is None  # a resumed run that had nothing left to do
    json.loads(json.dumps({"pairs_per_min_whole": rehearsal.whole_rate(0, [5.0])}), parse_constant=_no_constant)


def _no_constant(name: str):
    raise AssertionError(f"{name} is not JSON")
