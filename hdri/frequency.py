"""Lighting-frequency score: how hard are the shadows an environment casts?

No published recipe exists, so the score is designed from the physics of a cast shadow.
An occluder that covers a cone of directions removes exactly the irradiance arriving
through that cone; the shadow is as deep as that share. We take the brightest compact
light of the map, a cone ``C`` covering ``CONE_SOLID_ANGLE_FRACTION`` (1%) of the sphere
(half-angle ≈ 11.5°, about a head seen from a shoulder), and ask how much of the
irradiance on a surface facing it comes through the cone:

    frequency_score = ∫_C L(ω) (c·ω) dω  /  ∫_{c·ω>0} L(ω) (c·ω) dω,
    c = argmax_c ∫_{C(c)} L(ω) (c·ω) dω,

with ``L`` the Rec.709 luminance. It is the depth (1 − shadow/lit) of the darkest
shadow a compact occluder can cast on a surface lit by the key light: about 0.02 for a
uniform sky, 1 for a lone sun in a black sky. Candidate centres are a 32x64 grid of
directions plus the 64 brightest pixels (so a small sun is never missed); the map is
box-reduced to at most ``ANALYSIS_HEIGHT`` rows first (energy preserving, so the score is
nearly resolution independent).

Classes by fixed thresholds: ``low < LOW_MED <= med < MED_HIGH <= high``.
``tests/test_frequency_shadows.py`` validates the score with a ray-traced cast shadow
under every bundled map (a different occluder size and an independently chosen surface).
"""

from __future__ import annotations

import numpy as np

from hdri.sphere import luminance, map_samples, pixel_directions, reduce_equirect

CONE_SOLID_ANGLE_FRACTION = 0.01
ANALYSIS_HEIGHT = 128
CENTRE_GRID_HW = (32, 64)
BRIGHTEST_CENTRES = 64
LOW_MED_THRESHOLD = 0.3
MED_HIGH_THRESHOLD = 0.6
CLASSES = ("low", "med", "high")


def analysis_map(image: np.ndarray, max_height: int = ANALYSIS_HEIGHT) -> np.ndarray:
    """Box-reduce a map by powers of two until it has at most ``max_height`` rows."""
    return reduce_equirect(image, max_height)


def _luminance_samples(image: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Unit map-frame directions ``(M, 3)`` of a map's pixels and their luminance x solid angle ``(M,)``
    (:func:`hdri.sphere.map_samples` of the luminance, at the map's own size)."""
    dirs, power = map_samples(luminance(image) if np.ndim(image) == 3 else image, None, None)
    return dirs, power[:, 0]


def key_light(image: np.ndarray, cone_fraction: float = CONE_SOLID_ANGLE_FRACTION) -> tuple[np.ndarray, float]:
    """The key-light direction ``c`` (map frame, unit (3,)) and the score (see module doc)."""
    dirs, power = _luminance_samples(analysis_map(image))
    if float(power.sum()) <= 0.0:
        return np.array([0.0, 1.0, 0.0]), 0.0
    brightest = dirs[np.argsort(-power, kind="stable")[:BRIGHTEST_CENTRES]]
    centres = np.concatenate([pixel_directions(*CENTRE_GRID_HW).reshape(-1, 3), brightest])
    cos_alpha = 1.0 - 2.0 * cone_fraction  # cap of solid angle 4π·fraction
    best_cone, best_k, best_total = -1.0, 0, 1.0
    for start in range(0, len(centres), 256):
        cos = centres[start : start + 256] @ dirs.T
        cone = np.where(cos >= cos_alpha, cos, 0.0) @ power
        k = int(np.argmax(cone))
        if cone[k] > best_cone:
            best_cone = float(cone[k])
            best_k = start + k
            best_total = float(np.clip(cos[k], 0.0, None) @ power)
    return centres[best_k], (best_cone / best_total if best_total > 0 else 0.0)


def sun_direction(image: np.ndarray, radius_deg: float = 3.0) -> np.ndarray:
    """Unit (3,) map-frame direction of the map's brightest compact source: the power-weighted (luminance × solid
    angle) mean direction of the pixels within ``radius_deg`` of the brightest pixel, at full resolution. Unlike
    :func:`key_light` (the centre of the brightest 11.5° cone, on a reduced map: 1.5° off the sun of the bundled
    ``sunrise``, 9.9° off that of ``sunset``) it is where a sun's shadows point."""
    dirs, power = _luminance_samples(image)
    peak = dirs[int(np.argmax(power))]
    near = dirs @ peak >= np.cos(np.radians(radius_deg))
    c = (dirs[near] * power[near, None]).sum(0)
    n = float(np.linalg.norm(c))
    return c / n if n > 0 else peak


def frequency_score(image: np.ndarray, cone_fraction: float = CONE_SOLID_ANGLE_FRACTION) -> float:
    """Key-light shadow share in [0, 1] (see module doc)."""
    return key_light(image, cone_fraction)[1]


def frequency_class(score: float, low_med: float = LOW_MED_THRESHOLD, med_high: float = MED_HIGH_THRESHOLD) -> str:
    """Map a score to ``low``/``med``/``high``."""
    if score >= med_high:
        return "high"
    if score >= low_med:
        return "med"
    return "low"
