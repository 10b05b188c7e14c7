"""Denoising of the beauty pass (``render.denoise = "oidn"`` or ``"oidn-demodulated"``; docs/rendering.md,
"Denoising").

Only the beauty image is ever denoised. The albedo, mask, alpha, normal and shadow passes are the training
targets and guides and stay exactly what the first-hit render returned, at ``renderers.passes.AUX_SPP`` samples
whatever the beauty's spp (``renderers.passes.aux_spp``): a denoised render's are those of a raw render at
>= 16 spp with the same seed, array for array (tests/test_denoise.py).

- ``"oidn"`` with Cycles: Cycles denoises inside its render (its built-in Intel Open Image Denoise, albedo +
  normal guides from the beauty's own samples, ``renderers.blender_adapter.set_denoising``); nothing here is
  used for it. ``"oidn-demodulated"`` with Cycles uses :func:`demodulated_beauty` below, as Mitsuba does.
- Mitsuba: :func:`denoise_beauty` runs OIDN's ``RT`` filter (HDR, clean guides, high quality) on the CPU
  through ``mitsuba-oidn`` (bindings from the Mitsuba project's organisation; its OIDN runs on Dr.Jit's thread
  pool, so the renderer's thread cap also caps the denoiser), guided by the first-hit pass's albedo and its
  normal-mapped shading normal.
  With a CUDA variant of Mitsuba (``cuda_*``) it uses OptiX instead (``mi.OptixDenoiser``, normals in the
  sensor frame); that branch cannot run on the CPU-only machines this toolkit is tested on.
- ``"oidn-demodulated"`` (:func:`denoise_demodulated`): the same denoiser on the *ratio* of the beauty to a
  noise-free shading model of the first-hit passes (:func:`shading_model`: albedo x unshadowed irradiance at
  the normal-mapped normal + specular albedo x unshadowed GGX highlight from the map's brightest pixels), then
  multiplied back by that model. The model carries the high band (albedo pores, normal-map pores, their
  specular sparkle) exactly; the denoiser only sees visibility and inter-reflection, which are smooth. With an
  identity denoiser the result is the raw beauty again (the division is undone exactly).
"""

from __future__ import annotations

import logging

import numpy as np

from renderers.material import ggx_d, smith_g1

log = logging.getLogger(__name__)

DEMODULATED = "oidn-demodulated"
# Shading model of "oidn-demodulated" (measured, synthetic head 128 px, studio, 64 spp, skin PSNR against 1024
# spp: albedo-only demodulation 41.5 dB, the diffuse model alone 41.9, + the specular of the 64 brightest pixels
# of the 64-row map 45.0, of 256 pixels 45.0, a split-sum prefiltered specular table instead 43.6):
IRRADIANCE_ROWS = 32  # the map reduced to 32 rows (energy preserving) for the irradiance table ...
IRRADIANCE_TABLE_ROWS = 32  # ... tabulated over a 32 x 64 grid of normals, looked up bilinearly
HIGHLIGHT_ROWS = 64  # the map reduced to 64 rows (2.8 deg pixels) ...
HIGHLIGHT_PIXELS = 64  # ... and its brightest pixels (by radiance x solid angle) for the specular term
# The pixel-averaged normal is shorter than 1 where the normal map varies inside the pixel; the highlight there is
# the average over those normals, wider than the lobe at their mean. Toksvig's correction, with the per-axis slope
# variance 1 - |n| and alpha^2 = 2 sigma^2 (Beckmann's slopes): alpha_eff^2 = alpha^2 + 2 (1 - |n|) / |n|.
# Measured (same head, 128 px, 16 / 64 spp): 41.1 / 44.9 dB without it (high band kept 1.07 / 1.03: the model's
# pores too sharp), 42.8 / 45.8 dB with it (kept 1.01 / 1.01); factor 1: 42.2 / 45.7, factor 4: 42.9 / 45.6.
TOKSVIG = 2.0
# OIDN's filter quality for the ratio (whose detail the model holds): "High" as for "oidn"; "Fast" costs a third
# (256 px: 0.17 against 0.59 CPU-s) and lost 0.9 dB at 16 spp, 1.0 dB at 64 spp (256 px, against 1024 spp).
DEMODULATED_QUALITY = "High"
CROP_MARGIN_PX = 16  # the denoised box: the covered pixels' bounding box widened by this much

OIDN_PACKAGE = "mitsuba-oidn>=0.1.2,<0.2"
# The first-hit guides are box-filtered texture lookups and normals, not Monte Carlo estimates: OIDN's "clean
# aux" mode. Measured (synthetic head, 128 px, studio, against 4096 spp, skin PSNR): 31.9 / 36.5 / 41.1 dB at
# 4 / 16 / 64 spp with it, 31.7 / 35.5 / 39.5 dB with OIDN's prefilter of the guides (clean_aux off).
CLEAN_AUX = True


# OIDN's HDR mode scales its input by an exposure taken from the image itself (``inputScale`` unset: its
# "autoexposure", 0.18 over the geometric mean of the mean luminance of ~16 x 16-px bins), a parallel sum of
# float32 log-luminances. Upstream OIDN sums them with oneTBB's ``parallel_deterministic_reduce`` (since v2.0.0,
# commit f669610: the same bits at any thread count). The copy bundled in mitsuba-oidn runs on Dr.Jit's
# nanothread pool instead of oneTBB (its README), and its stand-in for that reduce cuts the bins into
# min(bins, 16 x threads) blocks (devices/cpu/tasking.h of mitsuba-renderer/oidn, read at 267312d): the grouping
# of the float32 sums follows the thread count, so the same image denoised at 1 and 2 threads differed in the
# last bits of the scale and then in every pixel (measured, OIDN 2.5 of mitsuba-oidn 0.1.2: 256 x 128 px and
# larger differed between 1, 2 and 3 threads; 64 px, 16 bins, a bin a block at any thread count, did not; the
# same thread count gave the same bits run after run). :func:`oidn_input_scale` computes that exposure in NumPy
# (float64, fixed order) and passes it, after which the output is the same at every thread count
# (tests/test_denoise.py). Constants of OIDN's autoexposure (core/autoexposure.h, core/color.isph):
AUTOEXPOSURE_BIN_PX = 16
AUTOEXPOSURE_KEY = 0.18
AUTOEXPOSURE_EPS = 1e-8
LUMINANCE_RGB = (0.212671, 0.715160, 0.072169)


def oidn_input_scale(image: np.ndarray) -> float:
    """OIDN's HDR exposure of ``image`` ((H, W, 3) linear radiance, >= 0; of an (H, W, 4) image its RGB, as
    OIDN ignores a fourth channel), computed in a fixed order: the
    image cut into ``ceil(H / 16) x ceil(W / 16)`` bins (bin ``i`` spans rows ``i H // n`` to ``(i + 1) H // n``),
    each bin's mean luminance ``L``, and ``0.18 / 2^mean(log2 L)`` over the bins with ``L > 1e-8`` (1 when
    none). The value OIDN computes itself, up to its float32 rounding, but the same bits at any thread count."""
    img = np.asarray(image, np.float64)[..., :3]
    h, w = img.shape[:2]
    lum = np.clip(np.nan_to_num(img, nan=0.0), 0.0, float(np.finfo(np.float32).max)) @ np.asarray(LUMINANCE_RGB)
    rows = np.arange(-(-h // AUTOEXPOSURE_BIN_PX) + 1) * h // -(-h // AUTOEXPOSURE_BIN_PX)
    cols = np.arange(-(-w // AUTOEXPOSURE_BIN_PX) + 1) * w // -(-w // AUTOEXPOSURE_BIN_PX)
    sums = np.add.reduceat(np.add.reduceat(lum, rows[:-1], axis=0), cols[:-1], axis=1)
    mean = sums / np.outer(np.diff(rows), np.diff(cols))
    lit = mean[mean > AUTOEXPOSURE_EPS]
    if lit.size == 0:
        return 1.0
    return float(AUTOEXPOSURE_KEY / np.exp2(np.mean(np.log2(lit))))


_CPU_DEVICES: list = []  # the one OIDN CPU device of this process, made on first use


def _cpu_device(mitsuba_oidn):
    """OIDN's CPU device, named: ``mitsuba_oidn.denoise`` without a device picks "the fastest physical device",
    which on a machine with an NVIDIA GPU is OIDN's CUDA device (other kernels, other bits than a CPU node's)."""
    if not _CPU_DEVICES:
        _CPU_DEVICES.append(mitsuba_oidn.Device(mitsuba_oidn.DeviceType.CPU))
    return _CPU_DEVICES[0]


def _guides(albedo: np.ndarray, normal: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """OIDN's guide conventions: albedo in [0, 1], normal in [-1, 1] (zero where nothing is hit)."""
    a = np.ascontiguousarray(np.clip(albedo, 0.0, 1.0), np.float32)
    n = np.ascontiguousarray(np.clip(normal, -1.0, 1.0), np.float32)
    return a, n


def oidn_cpu(image: np.ndarray, albedo: np.ndarray, normal: np.ndarray, clean_aux: bool = CLEAN_AUX,
             quality: str = "High") -> np.ndarray:
    """(H, W, 3) float32: ``image`` (linear HDR radiance) denoised by OIDN on the CPU with albedo + normal guides.

    The guides are taken as noise-free (``clean_aux``, :data:`CLEAN_AUX`): the first-hit passes carry no path
    tracing noise, only each pixel's box-filtered coverage and texture detail at ``renderers.passes.AUX_SPP``
    samples (``renderers.passes.aux_spp`` of a denoised render). The HDR exposure is given
    (:func:`oidn_input_scale`), not left to OIDN, so the result does not depend on the thread count, and the
    device is OIDN's CPU device also where a GPU is present (:func:`_cpu_device`).
    """
    try:
        import mitsuba_oidn
    except ImportError as exc:
        raise RuntimeError(f"render.denoise 'oidn' needs the OIDN binding: pip install '{OIDN_PACKAGE}'") from exc
    color = np.ascontiguousarray(np.maximum(np.nan_to_num(image, nan=0.0, posinf=0.0), 0.0), np.float32)
    a, n = _guides(albedo, normal)
    out = mitsuba_oidn.denoise(color, a, n, hdr=True, clean_aux=bool(clean_aux),
                               quality=getattr(mitsuba_oidn.Quality, quality), input_scale=oidn_input_scale(color),
                               device=_cpu_device(mitsuba_oidn))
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
                   world_to_sensor: np.ndarray | None = None, quality: str = "High") -> np.ndarray:
    """The beauty ``image`` denoised with the albedo + world-space normal guides: OptiX when ``mi`` (the mitsuba
    module) runs a CUDA variant and ``world_to_sensor`` is given, else OIDN on the CPU at ``quality``."""
    if mi is not None and world_to_sensor is not None and mi.variant().startswith("cuda"):
        log.debug("denoising with OptiX (%s)", mi.variant())
        return optix_cuda(mi, image, albedo, normal, world_to_sensor)
    return oidn_cpu(image, albedo, normal, quality=quality)


def view_directions(camera) -> np.ndarray:
    """(H, W, 3) float64: world-space unit vectors from each pixel centre's surface point toward the camera
    (``camera``: :class:`renderers.scene.CameraSpec`, OpenCV pinhole): the reversed rays of
    :func:`renderers.camera.pixel_rays`."""
    from renderers.camera import pixel_rays

    w, h = int(camera.width), int(camera.height)
    xs, ys = np.meshgrid(np.arange(w) + 0.5, np.arange(h) + 0.5)
    _, d = pixel_rays(camera.K_array, camera.world_to_camera_array, np.stack([xs, ys], axis=-1))
    return -d.reshape(h, w, 3)


def ggx_highlight(normal: np.ndarray, view: np.ndarray, dirs: np.ndarray, power: np.ndarray,
                  alpha_ggx: float | np.ndarray, chunk: int = 4096) -> np.ndarray:
    """(P, C): ``sum_j power_j D(h_j) G(l_j, v) / (4 n.v)`` over the lights ``dirs`` (M, 3), unshadowed, at
    unit ``normal`` and ``view`` (P, 3): the single-scattering GGX lobe of renderers/material.py without its
    ``k_s`` (``f cos = k_s D G / (4 n.v)``), 0 where ``n.l <= 0``. ``alpha_ggx``: one value or one per pixel (P,).

    Its D and G1 are the lobe's (:func:`~renderers.material.ggx_d`, :func:`~renderers.material.smith_g1`); it is
    not ``n.l · ggx_lobe``: the lobe clips its 1/cos_i at 1e-4, here n.l cancels 1/n.l exactly, which differs
    where 0 < n.l < 1e-4 (by a few 1e-5 relative in the sum)."""
    a2_all = np.broadcast_to(np.asarray(alpha_ggx, np.float64) ** 2, (normal.shape[0],))[:, None]
    out = np.zeros((normal.shape[0], power.shape[1]))
    for s in range(0, normal.shape[0], chunk):
        n, v, a2 = normal[s : s + chunk], view[s : s + chunk], a2_all[s : s + chunk]
        nv = np.maximum(np.sum(n * v, axis=-1), 1e-4)[:, None]
        nl = n @ dirs.T
        half_len = np.sqrt(np.maximum(2.0 + 2.0 * (v @ dirs.T), 1e-12))  # |l + v|
        nh = (nl + nv) / half_len
        g = smith_g1(nl, a2) * smith_g1(nv, a2)  # nl <= 0: masked below
        out[s : s + chunk] = np.where(nl > 0.0, ggx_d(nh, a2) * g / (4.0 * nv), 0.0) @ power  # no 1/max(nl, 1e-4)
    return out


def shading_model(albedo: np.ndarray, specular: np.ndarray, normal: np.ndarray, view: np.ndarray, env: np.ndarray,
                  env_to_world: np.ndarray, alpha_ggx: float, normal_length: np.ndarray | None = None
                  ) -> np.ndarray:
    """(H, W, 3) float32: a noise-free, unshadowed model of the beauty at every pixel (the denominator of
    ``"oidn-demodulated"``): ``albedo · E(n) / π + specular · highlight(n, v)`` with ``E`` the map's irradiance
    at the (normal-mapped) shading ``normal`` (tabulated over :data:`IRRADIANCE_TABLE_ROWS` rows of normals from
    the map reduced to :data:`IRRADIANCE_ROWS` rows) and ``highlight`` the GGX lobe (:func:`ggx_highlight`) of
    the :data:`HIGHLIGHT_PIXELS` brightest pixels of the map reduced to :data:`HIGHLIGHT_ROWS` rows, its lobe
    widened by :data:`TOKSVIG` where ``normal_length`` (the pixel-averaged normal's length, (H, W)) is < 1. No
    visibility, no inter-reflection: those stay in the ratio that the denoiser sees. Radiance without exposure,
    the map placed by ``env_to_world``; 0 where ``normal`` is 0 (nothing hit)."""
    from hdri.sphere import (
        direction_to_uv,
        irradiance_direct,
        map_samples,
        pixel_directions,
        reduce_equirect,
        sample_bilinear,
    )

    shape = normal.shape
    env = reduce_equirect(np.asarray(env, np.float64), HIGHLIGHT_ROWS)  # once; the irradiance rows from it
    n = np.asarray(normal, np.float64).reshape(-1, 3)
    hit = np.sum(n * n, axis=-1) > 0.5  # only there: the background costs nothing
    n = n[hit]
    v = np.asarray(view, np.float64).reshape(-1, 3)[hit]
    rows = IRRADIANCE_TABLE_ROWS
    grid = pixel_directions(rows, 2 * rows)  # a world-frame table over normals
    table = irradiance_direct(env, grid, env_to_world, IRRADIANCE_ROWS) / np.pi
    irradiance = sample_bilinear(table, *direction_to_uv(n))
    dirs, power = map_samples(env, env_to_world, HIGHLIGHT_ROWS)
    top = np.argsort(-power.sum(axis=1), kind="stable")[:HIGHLIGHT_PIXELS]
    alpha = float(alpha_ggx)
    if normal_length is not None:
        ell = np.clip(np.asarray(normal_length, np.float64).reshape(-1)[hit], 1e-3, 1.0)
        alpha = np.sqrt(alpha**2 + TOKSVIG * (1.0 - ell) / ell)
    highlight = ggx_highlight(n, v, dirs[top], power[top], alpha)
    model = np.zeros((hit.size, 3))
    model[hit] = (np.asarray(albedo, np.float64).reshape(-1, 3)[hit] * irradiance
                  + np.asarray(specular, np.float64).reshape(-1, 3)[hit] * highlight)
    return model.reshape(shape).astype(np.float32)


def demodulated(image: np.ndarray, model: np.ndarray, coverage: np.ndarray, normal: np.ndarray, denoise) -> np.ndarray:
    """``denoise(ratio, guide, normal) · F`` with ``ratio = image / F``: ``F`` is the shading ``model`` where the surface
    covers the pixel (floored at 1e-3 of its median there, so that unlit pixels do not blow noise up), blended
    by ``coverage`` with that median for the background (whose ratio is then the radiance on the skin's
    scale); ``guide`` is the coverage as OIDN's albedo (the model already holds the albedo's detail). An
    identity ``denoise`` returns ``image`` up to float rounding. Only the bounding box of the covered pixels,
    widened by :data:`CROP_MARGIN_PX`, is denoised: farther out the pixel is the map seen directly (no surface,
    no path-tracing noise but the pixel's own footprint) and stays as rendered. Without covered pixels:
    ``denoise(image, None, normal)``."""
    image = np.asarray(image, np.float32)
    cov = np.clip(np.asarray(coverage, np.float32), 0.0, 1.0)[..., None]
    covered = (cov[..., 0] > 0.5) & np.all(model > 0.0, axis=-1)
    if not covered.any():
        return denoise(image, None, normal)
    rows, cols = np.nonzero(cov[..., 0] > 0.0)
    m = CROP_MARGIN_PX
    box = (slice(max(rows.min() - m, 0), rows.max() + m + 1), slice(max(cols.min() - m, 0), cols.max() + m + 1))
    cov, model = cov[box], model[box]
    scale = np.median(model[covered[box]], axis=0).astype(np.float32)
    factor = cov * np.maximum(model, np.float32(1e-3) * scale) + (1.0 - cov) * scale
    ratio = np.ascontiguousarray(image[box] / factor, np.float32)
    guide = np.ascontiguousarray(np.repeat(cov, 3, axis=-1), np.float32)
    out = image.copy()
    out[box] = denoise(ratio, guide, np.ascontiguousarray(np.asarray(normal, np.float32)[box])) * factor
    return out


def denoise_demodulated(image: np.ndarray, model: np.ndarray, coverage: np.ndarray, normal: np.ndarray, *,
                        mi=None, world_to_sensor: np.ndarray | None = None) -> np.ndarray:
    """``render.denoise = "oidn-demodulated"``: :func:`demodulated` with :func:`denoise_beauty` (OIDN on the
    CPU, OptiX with a CUDA Mitsuba) guided by the coverage and the normal-mapped ``normal``."""

    def run(x: np.ndarray, guide: np.ndarray | None, n: np.ndarray) -> np.ndarray:
        albedo = np.ones_like(x) if guide is None else guide
        return denoise_beauty(x, albedo, n, mi=mi, world_to_sensor=world_to_sensor, quality=DEMODULATED_QUALITY)

    return demodulated(image, model, coverage, normal, run)


def demodulated_beauty(image: np.ndarray, albedo: np.ndarray, specular: np.ndarray, guide_normal_sum: np.ndarray,
                       alpha: np.ndarray, scene, env: np.ndarray, alpha_ggx: float, *, mi=None,
                       world_to_sensor: np.ndarray | None = None) -> np.ndarray:
    """Both backends' ``"oidn-demodulated"`` step: the beauty ``image`` (radiance without exposure) denoised
    through :func:`shading_model` of the first-hit ``albedo``, ``specular`` (k_s) and pixel-averaged
    normal-mapped normal ``guide_normal_sum`` (world frame, coverage-weighted as rendered; its length gives the
    Toksvig widening), coverage ``alpha``, for the camera and map placement of ``scene``."""
    from renderers.passes import normalise_normals

    normal = normalise_normals(guide_normal_sum, alpha)
    length = np.linalg.norm(np.asarray(guide_normal_sum, np.float64), axis=-1) / np.maximum(alpha, 1e-6)
    model = shading_model(albedo, specular, normal, view_directions(scene.camera), env,
                          scene.environment.env_to_world_array, alpha_ggx, normal_length=length)
    return denoise_demodulated(image, model, alpha, normal, mi=mi, world_to_sensor=world_to_sensor)
