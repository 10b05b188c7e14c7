"""Deterministic HDRI sampling: (seed, index) → (map, class, env_to_world, exposure).

Each draw uses its own generator ``default_rng(SeedSequence([seed, index]))``, so a
sample depends only on the library, the config, the seed and its index: shards and
resumed runs draw exactly what a single run would.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from pathlib import Path
from typing import Mapping, Sequence

import numpy as np

from hdri import sphere
from hdri.library import HdriEntry

DEFAULT_CLASS_WEIGHTS = {"high": 5.0, "med": 3.0, "low": 1.0}  # the paper's high:med:low ratio
# A white Lambertian surface facing +Z then renders with radiance 0.8 (docs/conventions.md).
DEFAULT_TARGET_IRRADIANCE = 0.8 * math.pi


def frontal_exposure(env: np.ndarray, env_to_world: np.ndarray, target: float = DEFAULT_TARGET_IRRADIANCE) -> float:
    """Exposure that brings the luminance of the irradiance on a +Z-facing surface to ``target``
    (docs/conventions.md, "Environment rotation and exposure"); the irradiance is integrated directly."""
    e = sphere.irradiance_direct(env, np.array([[0.0, 0.0, 1.0]]), env_to_world)[0]
    return float(target / max(float(sphere.luminance(e)), 1e-12))


@dataclass(frozen=True)
class SamplerConfig:
    """How HDRIs are drawn. Angles in degrees; exposure jitter is a multiplicative range."""

    class_weights: Mapping[str, float] = field(default_factory=lambda: dict(DEFAULT_CLASS_WEIGHTS))
    yaw_range_deg: tuple[float, float] = (-180.0, 180.0)
    tilt_max_deg: float = 10.0
    target_irradiance: float | None = DEFAULT_TARGET_IRRADIANCE
    exposure_jitter: tuple[float, float] = (0.7, 1.4)
    split: str | None = "train"

    def __post_init__(self) -> None:
        unknown = set(self.class_weights) - set(DEFAULT_CLASS_WEIGHTS)
        if unknown:
            raise ValueError(f"unknown frequency class(es) {sorted(unknown)}; use high, med, low")
        if any(w < 0 for w in self.class_weights.values()) or sum(self.class_weights.values()) <= 0:
            raise ValueError("class weights must be non-negative with a positive sum")
        lo, hi = self.exposure_jitter
        if not 0 < lo <= hi:
            raise ValueError("exposure_jitter must satisfy 0 < low <= high")
        if self.tilt_max_deg < 0 or self.yaw_range_deg[0] > self.yaw_range_deg[1]:
            raise ValueError("invalid rotation ranges")


@dataclass(frozen=True)
class HdriSample:
    """One draw. ``exposure`` multiplies the map's radiance; ``frontal_irradiance`` is before exposure."""

    index: int
    hdri_id: str
    path: Path
    frequency_class: str
    env_to_world: np.ndarray  # (3, 3) float64
    yaw_deg: float
    tilt_x_deg: float
    tilt_z_deg: float
    exposure: float
    frontal_irradiance: float  # luminance of E(+Z), W/m^2-like map units

    def to_record(self) -> dict:
        return {
            "hdri_index": self.index,
            "hdri_id": self.hdri_id,
            "hdri_class": self.frequency_class,
            "env_to_world": [float(x) for x in self.env_to_world.reshape(-1)],
            "yaw_deg": self.yaw_deg,
            "tilt_x_deg": self.tilt_x_deg,
            "tilt_z_deg": self.tilt_z_deg,
            "exposure": self.exposure,
            "frontal_irradiance": self.frontal_irradiance,
        }


class HdriSampler:
    """Draw HDRIs from a library with class ratios, rotations and exposure normalisation."""

    def __init__(self, entries: Sequence[HdriEntry], seed: int, config: SamplerConfig = SamplerConfig()):
        self.seed = int(seed)
        self.config = config
        pool = [e for e in entries if config.split is None or e.split == config.split]
        if not pool:
            raise ValueError(f"the HDRI library has no maps in split {config.split!r}")
        by_class: dict[str, list[HdriEntry]] = {}
        for e in sorted(pool, key=lambda e: e.hdri_id):
            by_class.setdefault(e.frequency_class, []).append(e)
        self.classes = [c for c in ("high", "med", "low") if by_class.get(c) and config.class_weights.get(c, 0) > 0]
        if not self.classes:
            raise ValueError("no frequency class with a positive weight has maps in this split")
        w = np.array([config.class_weights[c] for c in self.classes], np.float64)
        self.class_probabilities = w / w.sum()
        self.by_class = by_class

    def sample(self, index: int) -> HdriSample:
        cfg = self.config
        rng = np.random.default_rng(np.random.SeedSequence([self.seed, int(index)]))
        cls = self.classes[int(rng.choice(len(self.classes), p=self.class_probabilities))]
        members = self.by_class[cls]
        entry = members[int(rng.integers(len(members)))]
        yaw = float(rng.uniform(*cfg.yaw_range_deg))
        # A tilt direction uniform in azimuth with magnitude up to tilt_max_deg.
        tilt = cfg.tilt_max_deg * math.sqrt(float(rng.uniform()))
        tilt_dir = float(rng.uniform(0.0, 2.0 * math.pi))
        tilt_x, tilt_z = tilt * math.cos(tilt_dir), tilt * math.sin(tilt_dir)
        r = sphere.yaw_tilt_rotation(math.radians(yaw), math.radians(tilt_x), math.radians(tilt_z))
        frontal = float(sphere.luminance(entry.frontal_irradiance(r)))
        jitter = math.exp(float(rng.uniform(math.log(cfg.exposure_jitter[0]), math.log(cfg.exposure_jitter[1]))))
        if cfg.target_irradiance is None:
            exposure = jitter
        else:
            exposure = cfg.target_irradiance / max(frontal, 1e-12) * jitter
        return HdriSample(index, entry.hdri_id, entry.path, cls, r, yaw, tilt_x, tilt_z, exposure, frontal)
