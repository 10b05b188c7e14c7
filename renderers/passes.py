"""The backend contract: what every renderer returns (:class:`RenderPasses`) and the helpers each uses to
fill it the same way (normal normalisation, the shadow pass's key-light direction).

A backend is a module with ``render(scene, scan, env, shadow_light_dir=None) -> RenderPasses`` (exposure not
applied; ``renderers.outputs.render_passes`` applies it identically for all) and ``VERSION``-like metadata in
the passes; it is named in :mod:`renderers.registry`.
"""

from __future__ import annotations

import hashlib
import logging
from collections import OrderedDict
from dataclasses import dataclass

import numpy as np

from renderers.scene import RenderSpec, Scene

log = logging.getLogger(__name__)

# Samples per pixel of the first-hit passes (albedo, mask, alpha, normal, shadow mask): the training targets. They
# are box-filtered averages of a bounded function of the first hit (a texture lookup, the coverage, a 0/1
# visibility), so they need no path-tracing spp: 16 stratified samples (Mitsuba ldsampler, Cycles Sobol-Burley) put
# each pixel's coverage within a few percent at the silhouette and are exact inside. Measured with
# `datagen consistency --builtin` (docs/rendering.md): every Blender <-> Mitsuba threshold is kept.
AUX_SPP = 16


def aux_spp(render: RenderSpec) -> int:
    """Samples per pixel of the first-hit passes (the targets) of a render with the settings ``render``.

    The targets' quality is that of a pair, not the beauty's spp: :data:`AUX_SPP` for every render whose beauty
    is meant at pair quality, i.e. a denoised one (``render.denoise != "none"``, whatever its spp: issue 21,
    the equal-quality denoised spp is 4-16) and a raw one at ``spp >= AUX_SPP``. Only a raw beauty below
    :data:`AUX_SPP` spp (a preview, a test at a tiny spp) renders its targets at its own spp, never more than
    the beauty (issue 13: at 64 spp they had cost 1.8 s of a 4.7 s pair). So a denoised render's targets equal,
    sample for sample at the same seed, those of any raw render at >= AUX_SPP spp (tests/test_denoise.py)."""
    if render.denoise != "none":
        return AUX_SPP
    return max(1, min(int(render.spp), AUX_SPP))


@dataclass(frozen=True)
class RenderPasses:
    """One render: ``image``/``albedo``/``normal`` (H, W, 3) float32, ``mask``/``alpha`` (H, W) float32.

    ``shadow`` (H, W) float32 in [0, 1] and ``shadow_light_dir`` (3,) float64 (the world-space unit
    direction toward the key light it was computed for) are present only when the scene asks for the
    shadow pass (``render.shadow_pass``), else None.
    """

    image: np.ndarray
    albedo: np.ndarray
    mask: np.ndarray
    alpha: np.ndarray
    normal: np.ndarray
    renderer: str
    renderer_version: str
    shadow: np.ndarray | None = None
    shadow_light_dir: np.ndarray | None = None


def normalise_normals(normal_sum: np.ndarray, alpha: np.ndarray) -> np.ndarray:
    """Pixel-averaged normals → unit vectors where covered (alpha > 0), zero elsewhere."""
    n = np.asarray(normal_sum, np.float32)
    length = np.linalg.norm(n, axis=-1, keepdims=True)
    ok = (np.asarray(alpha)[..., None] > 1e-6) & (length > 1e-6)
    return np.where(ok, n / np.maximum(length, 1e-12), 0.0).astype(np.float32)


# The map-frame key light of every map seen in this process (issue 21: 0.58 CPU-s of hdri.frequency.key_light on a
# 512 x 1024 map, once per render before), keyed by the map's content (a digest of its float32 pixels, shape
# included): a new or changed map misses, the same pixels hit whatever array holds them. The rotation is applied
# after the lookup (a 3 x 3 product), so every rotation of one map shares its entry. At most KEY_LIGHT_CACHE_SIZE
# maps (least recently used dropped).
KEY_LIGHT_CACHE_SIZE = 32
_KEY_LIGHTS: OrderedDict[tuple, tuple[np.ndarray, float]] = OrderedDict()


def map_key_light(env: np.ndarray) -> tuple[np.ndarray, float]:
    """``hdri.frequency.key_light(env)`` (map frame, unit (3,); score), computed once per map content in this
    process (:data:`KEY_LIGHT_CACHE_SIZE` maps): the same values as the uncached call, a copy each time."""
    img = np.ascontiguousarray(env, np.float32)
    key = (img.shape, hashlib.blake2b(img.data, digest_size=16).hexdigest())
    hit = _KEY_LIGHTS.get(key)
    if hit is None:
        from hdri.frequency import key_light

        d_map, score = key_light(img)
        hit = (np.array(d_map, np.float64), float(score))
        _KEY_LIGHTS[key] = hit
        while len(_KEY_LIGHTS) > KEY_LIGHT_CACHE_SIZE:
            _KEY_LIGHTS.popitem(last=False)
    else:
        _KEY_LIGHTS.move_to_end(key)
    return hit[0].copy(), hit[1]


def shadow_light_world(scene: Scene, env: np.ndarray | None) -> np.ndarray:
    """World-space unit direction (3,) toward the key light: ``env_to_world @ d_map``.

    ``d_map`` is ``environment.key_light_dir`` when the scene gives it, else ``hdri.frequency.key_light(env)``
    (the brightest compact light of the map, as in the HDRI library's ``key_light_dir`` column), computed once
    per map in a process (:func:`map_key_light`).
    """
    e = scene.environment
    if e.key_light_dir is not None:
        d_map = np.asarray(e.key_light_dir, np.float64)
    else:
        if env is None:
            raise ValueError("the shadow pass needs the environment map (or environment.key_light_dir in the scene)")
        d_map, score = map_key_light(env)
        if score <= 0.0:
            log.warning("%s: the map has no light; the shadow pass uses the map's +Y as key light", e.hdri)
    d = e.env_to_world_array @ np.asarray(d_map, np.float64)
    return d / np.linalg.norm(d)
