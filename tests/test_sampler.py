"""The HDRI sampler: determinism, class ratios, rotations, exposure normalisation."""

from __future__ import annotations

import math

import numpy as np
import pytest

from hdri import sphere
from hdri.library import load_library, load_map
from hdri.sampler import HdriSampler, SamplerConfig


@pytest.fixture(scope="module")
def entries(builtin_library):
    return load_library(builtin_library)


def test_same_seed_and_index_give_the_same_sample(entries):
    a = HdriSampler(entries, seed=7).sample(13)
    b = HdriSampler(entries, seed=7).sample(13)
    assert a.to_record() == b.to_record()
    c = HdriSampler(entries, seed=8).sample(13)
    assert c.to_record() != a.to_record()


def test_class_ratios_follow_the_weights(entries):
    sampler = HdriSampler(entries, seed=0, config=SamplerConfig(split=None))
    n = 4000
    counts = {"high": 0, "med": 0, "low": 0}
    for i in range(n):
        counts[sampler.sample(i).frequency_class] += 1
    expected = {"high": 5 / 9, "med": 3 / 9, "low": 1 / 9}
    for cls, p in expected.items():
        sigma = math.sqrt(p * (1 - p) / n)
        assert abs(counts[cls] / n - p) < 4 * sigma, counts


def test_train_split_never_yields_eval_maps(entries):
    sampler = HdriSampler(entries, seed=1)
    eval_ids = {e.hdri_id for e in entries if e.split == "eval"}
    assert eval_ids
    assert not ({sampler.sample(i).hdri_id for i in range(300)} & eval_ids)


def test_rotations_are_proper_and_tilt_is_bounded(entries):
    cfg = SamplerConfig(tilt_max_deg=12.0, yaw_range_deg=(-30.0, 30.0))
    sampler = HdriSampler(entries, seed=2, config=cfg)
    for i in range(200):
        s = sampler.sample(i)
        sphere.check_rotation(s.env_to_world)
        up = s.env_to_world @ np.array([0.0, 1.0, 0.0])
        assert math.degrees(math.acos(np.clip(up[1], -1, 1))) <= 12.0 + 1e-9
        assert -30.0 <= s.yaw_deg <= 30.0


def test_exposure_normalises_the_exact_frontal_irradiance(entries):
    cfg = SamplerConfig(split=None, exposure_jitter=(1.0, 1.0))
    sampler = HdriSampler(entries, seed=3, config=cfg)
    by_id = {e.hdri_id: e for e in entries}
    for i in range(6):
        s = sampler.sample(i)
        img = load_map(by_id[s.hdri_id].path)
        exact = sphere.luminance(sphere.irradiance_direct(img, np.array([[0.0, 0.0, 1.0]]), s.env_to_world)[0])
        # the stored grid interpolates the exact irradiance; after exposure, E(+Z) hits the target
        assert s.exposure * exact == pytest.approx(cfg.target_irradiance, rel=0.03)


def test_jitter_stays_in_range(entries):
    cfg = SamplerConfig(split=None, exposure_jitter=(0.5, 2.0))
    sampler = HdriSampler(entries, seed=4, config=cfg)
    for i in range(100):
        s = sampler.sample(i)
        ratio = s.exposure * s.frontal_irradiance / cfg.target_irradiance
        assert 0.5 - 1e-9 <= ratio <= 2.0 + 1e-9


def test_config_rejects_unknown_classes():
    with pytest.raises(ValueError, match="unknown frequency class"):
        SamplerConfig(class_weights={"ultra": 1.0})
