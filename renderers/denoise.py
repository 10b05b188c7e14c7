"""Denoising of the beauty pass (``render.denoise = "oidn"``; docs/rendering.md, "Denoising").

Only the beauty image is ever denoised. The albedo, mask, alpha, normal and shadow passes are the training
targets and guides and stay exactly what the first-hit render returned (with denoising on or off, at the same
seed, they are identical: tests/test_denoise.py).

- Cycles denoises inside its render (its built-in Intel Open Image Denoise, albedo + normal guides from the
  beauty's own samples, ``renderers.blender_adapter.set_denoising``); nothing here is used for it.
- Mitsuba: :func:`denoise_beauty` runs OIDN's ``RT`` filter (HDR, clean guides, high quality) on the CPU
  through ``mitsuba-oidn`` (bindings from the Mitsuba project's organisation; its OIDN runs on Dr.Jit's thread
  pool, so the renderer's thread cap also caps the denoiser), guided by the first-hit pass's albedo and its
  normal-mapped shading normal.
  With a CUDA variant of Mitsuba (``cuda_*``) it uses OptiX instead (``mi.OptixDenoiser``, normals in the
  sensor frame); that branch cannot run on the CPU-only machines this toolkit is tested on.
"""

from __future__ import annotations

import logging

import numpy as np

log = logging.getLogger(__name__)

OIDN_PACKAGE = "mitsuba-oidn>=0.1.2,<0.2"
# The first-hit guides are box-filtered texture lookups and normals, not Monte Carlo estimates: OIDN's "clean
# aux" mode. Measured (synthetic head, 128 px, studio, against 4096 spp, skin PSNR): 31.9 / 36.5 / 41.1 dB at
# 4 / 16 / 64 spp with it, 31.7 / 35.5 / 39.5 dB with OIDN's prefilter of the guides (clean_aux off).
CLEAN_AUX = True


def _guides(albedo: np.ndarray, normal: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """OIDN's guide conventions: albedo in [0, 1], normal in [-1, 1] (zero where nothing is hit)."""
    a = np.ascontiguousarray(np.clip(albedo, 0.0, 1.0), np.float32)
    n = np.ascontiguousarray(np.clip(normal, -1.0, 1.0), np.float32)
    return a, n


def oidn_cpu(image: np.ndarray, albedo: np.ndarray, normal: np.ndarray, clean_aux: bool = CLEAN_AUX) -> np.ndarray:
    """(H, W, 3) float32: ``image`` (linear HDR radiance) denoised by OIDN on the CPU with albedo + normal guides.

    The guides are taken as noise-free (``clean_aux``, :data:`CLEAN_AUX`): the first-hit passes carry no path
    tracing noise, only each pixel's box-filtered coverage and texture detail at ``renderers.passes.aux_spp``
    samples.
    """
    try:
        import mitsuba_oidn
    except ImportError as exc:
        raise RuntimeError(f"render.denoise 'oidn' needs the OIDN binding: pip install '{OIDN_PACKAGE}'") from exc
    color = np.ascontiguousarray(np.maximum(np.nan_to_num(image, nan=0.0, posinf=0.0), 0.0), np.float32)
    a, n = _guides(albedo, normal)
    out = mitsuba_oidn.denoise(color, a, n, hdr=True, clean_aux=bool(clean_aux), quality=mitsuba_oidn.Quality.High)
    return np.asarray(out, np.float32).reshape(color.shape)


def optix_cuda(mi, image: np.ndarray, albedo: np.ndarray, normal: np.ndarray, world_to_sensor: np.ndarray) -> np.ndarray:
    """OptiX denoiser of a CUDA Mitsuba variant: normals are turned into the sensor frame by ``world_to_sensor``
    (4x4, world → Mitsuba camera). Untested here (no CUDA device on the toolkit's machines)."""
    h, w = image.shape[:2]
    a, n = _guides(albedo, normal)
    denoiser = mi.OptixDenoiser(input_size=mi.ScalarVector2u(w, h), albedo=True, normals=True, temporal=False)
    out = denoiser(mi.TensorXf(np.ascontiguousarray(image, np.float32)), albedo=mi.TensorXf(a), normals=mi.TensorXf(n),
                   to_sensor=mi.ScalarTransform4f(np.asarray(world_to_sensor, np.float64).tolist()))
    return np.asarray(out, np.float32)[..., :3]


def denoise_beauty(image: np.ndarray, albedo: np.ndarray, normal: np.ndarray, *, mi=None,
                   world_to_sensor: np.ndarray | None = None) -> np.ndarray:
    """The beauty ``image`` denoised with the albedo + world-space normal guides: OptiX when ``mi`` (the mitsuba
    module) runs a CUDA variant and ``world_to_sensor`` is given, else OIDN on the CPU."""
    if mi is not None and world_to_sensor is not None and mi.variant().startswith("cuda"):
        log.debug("denoising with OptiX (%s)", mi.variant())
        return optix_cuda(mi, image, albedo, normal, world_to_sensor)
    return oidn_cpu(image, albedo, normal)
