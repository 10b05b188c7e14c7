"""Batched OLAT relighting: ``relit_k = exposure_k · Σ_i w_{k,i} ⊙ OLAT_i`` in linear RGB.

One matrix product per colour channel: ``(K, N) @ (N, P)`` for K environments/rotations, N lights and
P pixels, with torch (CPU by default; CUDA when asked for and present). Outputs are preallocated
``(3, K, P)`` float32, channel-planar so that every product writes a contiguous block (a strided
``(K, 3, P)`` output runs ~2x slower with MKL); :func:`to_images` gives ``(K, H, W, 3)``. Memory is bounded by
the batch size K (the caller's output) and, on CUDA, by pixel chunks of the stack sent to the device. On
CPU the product is not chunked by default (MKL blocks internally; explicit chunks measured slower).

Diffuse-albedo proxy (:func:`albedo_proxy`): the stack relit under a constant unit environment (L = 1 in
every direction, i.e. uniform lighting), divided by the radiance a unit-albedo Lambertian surface would
reflect under that same rig lighting, ``E_rig(n)/π`` with ``E_rig(n) = Σ_i Ω_i max(0, n·l_i)`` (``Ω_i``
the lights' unit-environment weights = cell solid angles). For a Lambertian subject with albedo ρ and
normal n this returns ρ exactly; without a normal map a reference normal (default +Z, the frontal
direction) is used for every pixel, which is exact where the surface faces it and biased (by
``E_rig(n)/E_rig(n_ref)``) elsewhere. It is an albedo (unitless), not a radiance.
"""

from __future__ import annotations

import logging
import math

import numpy as np

from datagen.olat.reader import OlatStack
from datagen.olat.weights import cell_solid_angles, light_weights

log = logging.getLogger(__name__)

DEFAULT_CUDA_PIXEL_CHUNK = 1 << 18
# Pixel tile of half-precision stacks: an (N, tile) float32 workspace per sgemm (173 MB for 331 lights). Small,
# L2-sized tiles were fastest on a quiet machine (0.91x the float32 product at 4096 px) but collapse when the
# cores are shared (0.09x at load 10: one thread barrier per tile); 131072 px measured 0.42x there.
CPU_TILE_PX = 1 << 17
STREAM_GROUP = 32  # frames per accumulation step of :func:`relight_stream`


def memory_bytes(n_lights: int, pixels: int, outputs: int, mode: str, group: int = STREAM_GROUP) -> int:
    """Memory a relight holds (stack storage + outputs + workspace), in bytes, by ``mode``:

    ``float32``: 12·N·P + 12·K·P; ``float16``: 6·N·P + 12·K·P + 4·N·T; ``stream`` (frames decoded once into groups
    of G, accumulated): 12·G·P + 12·K·P + one decoded frame (≈ 24·P: codes, linear float32 and its downsampled
    copy). P pixels, K outputs, T = CPU_TILE_PX.
    """
    n, p, k, t = int(n_lights), int(pixels), int(outputs), CPU_TILE_PX
    if mode == "float32":
        return 12 * n * p + 12 * k * p
    if mode == "float16":
        return 6 * n * p + 12 * k * p + 4 * n * t
    if mode == "stream":
        return 12 * group * p + 12 * k * p + 24 * p
    raise ValueError(f"unknown relight memory mode {mode!r}")


def pick_device(device: str = "cpu"):
    """``cpu``, ``cuda`` or ``auto`` (CUDA when available) → ``torch.device``."""
    import torch

    if device == "auto":
        return torch.device("cuda" if torch.cuda.is_available() else "cpu")
    if device.startswith("cuda") and not torch.cuda.is_available():
        raise ValueError("--device cuda asked for but torch sees no CUDA device; use --device cpu")
    return torch.device(device)


class Relighter:
    """Holds one decoded stack (planar ``(3, N, P)`` float32) and relights it for batches of weights."""

    def __init__(self, stack: OlatStack, device: str = "cpu", pixel_chunk: int | None = None) -> None:
        import torch

        self.stack = stack
        self.device = pick_device(device)
        p = int(stack.planes.shape[2])
        half = stack.planes.dtype == np.float16
        if stack.planes.dtype not in (np.float32, np.float16):
            raise ValueError(f"stack planes must be float32 or float16, got {stack.planes.dtype}")
        default = (CPU_TILE_PX if half else p) if self.device.type == "cpu" else DEFAULT_CUDA_PIXEL_CHUNK
        self.pixel_chunk = max(1, int(pixel_chunk or default))
        self._planes = torch.from_numpy(stack.planes)  # zero-copy on CPU
        self._half = half
        self._resident = None
        if self.device.type != "cpu":
            need = stack.planes.nbytes
            free = torch.cuda.mem_get_info(self.device)[0]
            if need < 0.5 * free:
                self._resident = self._planes.to(self.device)

    @property
    def n_pixels(self) -> int:
        return int(self.stack.planes.shape[2])

    def relight(
        self,
        weights: np.ndarray,
        exposure: float | np.ndarray = 1.0,
        out: np.ndarray | None = None,
    ) -> np.ndarray:
        """``weights`` ``(K, N, 3)`` (radiance·sr), ``exposure`` scalar or ``(K,)`` → ``(3, K, P)`` float32."""
        import torch

        w = np.asarray(weights, dtype=np.float64)
        if w.ndim == 2:
            w = w[None]
        k, n, c = w.shape
        if n != self.stack.n_lights or c != 3:
            raise ValueError(f"weights must be (K, {self.stack.n_lights}, 3), got {w.shape}")
        w = w * np.broadcast_to(np.asarray(exposure, dtype=np.float64), (k,))[:, None, None]
        w = np.where(self.stack.valid[None, :, None], w, 0.0)
        p = self.n_pixels
        if out is None:
            out = np.empty((3, k, p), dtype=np.float32)
        elif out.shape != (3, k, p) or out.dtype != np.float32 or not out.flags.c_contiguous:
            raise ValueError(f"out must be a C-contiguous float32 array of shape {(3, k, p)}")
        out_t = torch.from_numpy(out)
        wt = torch.from_numpy(np.ascontiguousarray(w.transpose(2, 0, 1), dtype=np.float32))  # (3, K, N)
        if self.device.type == "cpu":
            if self._half:  # half-precision storage: each tile is widened into a float32 workspace, then one sgemm
                ws = torch.empty((n, self.pixel_chunk), dtype=torch.float32)
                for ch in range(3):
                    for s in range(0, p, self.pixel_chunk):
                        e = min(p, s + self.pixel_chunk)
                        w_ = ws[:, : e - s]
                        w_.copy_(self._planes[ch, :, s:e])
                        torch.mm(wt[ch], w_, out=out_t[ch, :, s:e])
                return out
            for s in range(0, p, self.pixel_chunk):
                e = min(p, s + self.pixel_chunk)
                for ch in range(3):
                    torch.mm(wt[ch], self._planes[ch, :, s:e], out=out_t[ch, :, s:e])
            return out
        wd = wt.to(self.device)
        for s in range(0, p, self.pixel_chunk):
            e = min(p, s + self.pixel_chunk)
            for ch in range(3):
                src = self._resident[ch, :, s:e] if self._resident is not None else self._planes[ch, :, s:e].to(self.device)
                out_t[ch, :, s:e].copy_(wd[ch] @ src.float())
        return out


def relight_stream(
    frames,
    n_lights: int,
    pixels: int,
    weights: np.ndarray,
    exposure: float | np.ndarray = 1.0,
    valid: np.ndarray | None = None,
    group: int = STREAM_GROUP,
) -> np.ndarray:
    """Out-of-core relighting: ``frames`` yields ``(light index, image (H, W, 3) float32)`` once each (e.g.
    :meth:`OlatCapture.iter_olat`); nothing but ``group`` frames and the outputs is held.

    Per group of G frames, ``out[c] += W[c][:, group] @ F[c, group]`` (one sgemm with accumulation per channel):
    the same sum as :meth:`Relighter.relight`, in the memory bound of :func:`memory_bytes` (``stream``) instead
    of the whole stack. Returns ``(3, K, P)`` float32.
    """
    import torch

    w = np.asarray(weights, dtype=np.float64)
    w = w[None] if w.ndim == 2 else w
    k, n, c = w.shape
    if n != n_lights or c != 3:
        raise ValueError(f"weights must be (K, {n_lights}, 3), got {w.shape}")
    w = w * np.broadcast_to(np.asarray(exposure, dtype=np.float64), (k,))[:, None, None]
    if valid is not None:
        w = np.where(np.asarray(valid, bool)[None, :, None], w, 0.0)
    wt = torch.from_numpy(np.ascontiguousarray(w.transpose(2, 0, 1), dtype=np.float32))  # (3, K, N)
    out = np.zeros((3, k, pixels), dtype=np.float32)
    out_t = torch.from_numpy(out)
    buf = np.empty((3, group, pixels), dtype=np.float32)
    buf_t = torch.from_numpy(buf)
    lights: list[int] = []

    def flush() -> None:
        g = len(lights)
        if g:
            idx = torch.as_tensor(lights, dtype=torch.long)
            for ch in range(3):
                out_t[ch].addmm_(wt[ch][:, idx].contiguous(), buf_t[ch, :g])
            lights.clear()

    for li, img in frames:
        a = np.asarray(img, dtype=np.float32).reshape(-1, 3)
        if a.shape[0] != pixels:
            raise ValueError(f"frame of light {li} has {a.shape[0]} pixels, expected {pixels}")
        buf[:, len(lights)] = a.T
        lights.append(int(li))
        if len(lights) == group:
            flush()
    flush()
    return out


def to_images(planar: np.ndarray, height: int, width: int) -> np.ndarray:
    """``(3, K, H*W)`` → ``(K, H, W, 3)`` float32."""
    k = planar.shape[1]
    return np.ascontiguousarray(planar.reshape(3, k, height, width).transpose(1, 2, 3, 0))


def relight_images(stack: OlatStack, weights: np.ndarray, exposure: float | np.ndarray = 1.0, device: str = "cpu") -> np.ndarray:
    """Convenience: relit images ``(K, H, W, 3)`` float32."""
    return to_images(Relighter(stack, device).relight(weights, exposure), stack.height, stack.width)


def rig_lambertian_irradiance(normals: np.ndarray, light_dirs: np.ndarray, unit_weights: np.ndarray) -> np.ndarray:
    """``E_rig(n) = Σ_i Ω_i max(0, n·l_i)`` for ``normals`` ``(..., 3)`` → ``(...)`` float64."""
    n = np.asarray(normals, dtype=np.float64)
    cos = np.clip(n.reshape(-1, 3) @ np.asarray(light_dirs, dtype=np.float64).T, 0.0, None)
    return (cos @ np.asarray(unit_weights, dtype=np.float64)).reshape(n.shape[:-1])


def uniform_weights(light_dirs: np.ndarray, valid: np.ndarray, *, basis: str = "nearest",
                    cell_map: np.ndarray | None = None, map_height: int = 512) -> np.ndarray:
    """Weights of the constant unit environment, ``(N,)``: each light's cell solid angle (sr)."""
    if cell_map is not None:
        h, w = np.asarray(cell_map).shape
        return light_weights(np.ones((h, w, 1)), light_dirs, cell_map=cell_map, valid=valid)[:, 0]
    return cell_solid_angles(map_height, 2 * map_height, light_dirs, basis=basis, valid=valid)


def albedo_from_uniform(uniform: np.ndarray, light_dirs: np.ndarray, omega: np.ndarray, *,
                        normals: np.ndarray | None = None,
                        reference_normal: tuple[float, float, float] = (0.0, 0.0, 1.0)) -> np.ndarray:
    """The proxy from the stack relit under the unit environment ``uniform`` ``(H, W, 3)`` (weights ``omega``)."""
    h, w = uniform.shape[:2]
    if normals is None:
        ref = np.asarray(reference_normal, dtype=np.float64)
        denom = np.full((h, w), rig_lambertian_irradiance(ref / np.linalg.norm(ref), light_dirs, omega))
    else:
        denom = rig_lambertian_irradiance(normals, light_dirs, omega)
    denom = denom / math.pi
    with np.errstate(divide="ignore", invalid="ignore"):
        albedo = np.where(denom[..., None] > 1e-12, uniform / denom[..., None], 0.0)
    return albedo.astype(np.float32)


def albedo_proxy(
    stack: OlatStack,
    light_dirs: np.ndarray,
    *,
    normals: np.ndarray | None = None,
    reference_normal: tuple[float, float, float] = (0.0, 0.0, 1.0),
    basis: str = "nearest",
    cell_map: np.ndarray | None = None,
    map_height: int = 512,
    device: str = "cpu",
) -> np.ndarray:
    """Diffuse-albedo proxy ``(H, W, 3)`` float32 (see the module docstring for the definition).

    ``normals``: optional world normals ``(H, W, 3)``; else ``reference_normal`` for every pixel. The unit
    environment uses the same cells as the relighting (``basis`` or a given ``cell_map``, at its own size).
    """
    omega = uniform_weights(light_dirs, stack.valid, basis=basis, cell_map=cell_map, map_height=map_height)
    weights = np.repeat(omega[None, :, None], 3, axis=2)
    uniform = relight_images(stack, weights, 1.0, device)[0]
    return albedo_from_uniform(uniform, light_dirs, omega, normals=normals, reference_normal=reference_normal)
