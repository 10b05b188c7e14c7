"""Lighting-frequency score: how concentrated an environment's light is.

No published recipe exists, so the score is designed to predict what a portrait
dataset cares about, shadow hardness. A cast shadow is as deep as the share of the
light that the occluder blocks; an occluder the size of a head seen from the cheek
covers about 1% of the sphere. The score is therefore

    frequency_score = (power in the brightest 1% of solid angle) / (total power),

with power ``∫ Y(ω) dω`` of Rec.709 luminance. It is 0.01 for a uniform sky and
approaches 1 for a lone sun. It is computed on the map box-reduced to at most
``ANALYSIS_HEIGHT`` rows, which makes it nearly resolution independent (a sun keeps
its energy under solid-angle weighted box filtering).

Classes follow fixed thresholds (documented in the library card):
``low < LOW_MED <= med < MED_HIGH <= high``. ``tests/test_frequency_shadows.py``
validates the score by rendering cast shadows under every bundled map.
"""

from __future__ import annotations

import numpy as np

from hdri.sphere import downsample_equirect, luminance, pixel_solid_angles

TOP_SOLID_ANGLE_FRACTION = 0.01
ANALYSIS_HEIGHT = 256
LOW_MED_THRESHOLD = 0.25
MED_HIGH_THRESHOLD = 0.5
CLASSES = ("low", "med", "high")


def analysis_map(image: np.ndarray, max_height: int = ANALYSIS_HEIGHT) -> np.ndarray:
    """Box-reduce a map by powers of two until it has at most ``max_height`` rows."""
    img = np.asarray(image, dtype=np.float64)
    h, w = img.shape[:2]
    factor = 1
    while h // factor > max_height and h % (2 * factor) == 0 and w % (2 * factor) == 0:
        factor *= 2
    return downsample_equirect(img, factor)


def frequency_score(image: np.ndarray, top_fraction: float = TOP_SOLID_ANGLE_FRACTION) -> float:
    """Share of luminous power in the brightest ``top_fraction`` of the sphere (see module doc)."""
    img = analysis_map(image)
    lum = luminance(img) if img.ndim == 3 else img
    h, w = lum.shape
    omega = np.broadcast_to(pixel_solid_angles(h, w)[:, None], (h, w)).ravel()
    flat = lum.ravel()
    total = float((flat * omega).sum())
    if total <= 0.0:
        return 0.0
    order = np.argsort(-flat, kind="stable")
    cum_omega = np.cumsum(omega[order])
    budget = top_fraction * cum_omega[-1]
    n_full = int(np.searchsorted(cum_omega, budget, side="right"))
    power = float((flat[order[:n_full]] * omega[order[:n_full]]).sum())
    if n_full < flat.size:  # the partial pixel at the boundary
        rest = budget - (cum_omega[n_full - 1] if n_full else 0.0)
        power += float(flat[order[n_full]]) * rest
    return power / total


def frequency_class(score: float, low_med: float = LOW_MED_THRESHOLD, med_high: float = MED_HIGH_THRESHOLD) -> str:
    """Map a score to ``low``/``med``/``high``."""
    if score >= med_high:
        return "high"
    if score >= low_med:
        return "med"
    return "low"
