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

import functools
import logging
import math
import mmap
import os
import queue
import shutil
import tempfile
import threading
from pathlib import Path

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
# Half-precision products: outputs scaled by a power of two so that |out| <= HALF_OUT_MAX (float16 max 65504) and
# every scaled weight <= HALF_WEIGHT_MAX; the scale is exact, so it costs no rounding.
HALF_OUT_MAX = 2.0**15
HALF_WEIGHT_MAX = 2.0**15
HALF_KERNELS = ("auto", "native", "widen")


@functools.lru_cache(maxsize=1)
def cpu_has_native_half() -> bool:
    """True where the CPU multiplies float16 matrices natively (``avx512_fp16`` or ``amx_fp16`` in /proc/cpuinfo).

    There oneDNN's float16 GEMM (float32 accumulation, float16 result) ran at 80 GFLOP/s against 68 for the float32
    product (2-core Sapphire Rapids, torch 2.13); elsewhere its float16 kernels are emulated, so tiles are widened
    to float32 instead. Read from the CPU flags, not timed, so that the choice (and the bytes) is the same every run.
    """
    try:
        flags = Path("/proc/cpuinfo").read_text(errors="replace")
    except OSError:
        return False
    return any(f in flags.split() for f in ("avx512_fp16", "amx_fp16"))


def resolve_half_kernel(kernel: str = "auto") -> str:
    """``auto`` → ``native`` where :func:`cpu_has_native_half`, else ``widen``; ``native``/``widen`` as given."""
    if kernel not in HALF_KERNELS:
        raise ValueError(f"unknown half-precision kernel {kernel!r}; choose one of {', '.join(HALF_KERNELS)}")
    if kernel == "auto":
        return "native" if cpu_has_native_half() else "widen"
    return kernel


def half_weights(wt, light_max: np.ndarray):
    """Weights ``(3, K, N)`` float32 (torch) and the stack's per-light maxima ``(3, N)`` → float16 weights scaled per
    output row by an exact power of two ``2^e``, and the inverse scales ``(3, K, 1)`` float32, or ``None`` when
    every ``e`` is 0.

    ``e`` is 0 when the row's largest weight is at least 2⁻⁶ and the float16 result cannot pass ``HALF_OUT_MAX``
    (bound ``Σ_i |w_i|·max|F_i|``): then every weight above 1/256 of the largest is a normal float16 number (11
    significant bits) and the smaller ones are off by at most 2⁻²⁵ each. Otherwise ``e`` brings the largest weight
    to [1, 2), lowered as far as the bound needs. Relight weights (radiance·sr of ~4π/331 sr cells) are ~1e-2-10, so
    usually ``e`` = 0 and the result is only widened, not rescaled.
    """
    import torch

    w = wt.double().abs()
    bound = torch.einsum("ckn,cn->ck", w, torch.as_tensor(np.asarray(light_max, np.float64)))
    wmax = w.amax(dim=2)
    tiny = torch.finfo(torch.float64).tiny
    e_max = torch.floor(torch.minimum(torch.log2(HALF_OUT_MAX / bound.clamp_min(tiny)),
                                      torch.log2(HALF_WEIGHT_MAX / wmax.clamp_min(tiny)))).clamp(-60, 60)
    e_fit = torch.minimum(torch.ceil(torch.log2(1.0 / wmax.clamp_min(tiny))).clamp(-60, 60), e_max)
    e = torch.where((wmax >= 2.0**-6) & (e_max >= 0), torch.zeros_like(e_fit), e_fit)
    scale = torch.exp2(e)
    w16 = (wt.double() * scale[..., None]).to(torch.float16)
    if bool((e == 0).all()):
        return w16, None
    return w16, (1.0 / scale).float()[..., None]


def _half_tile_product(w32, w16, inv_scale, tile, out, ws, kernel: str) -> None:
    """``out[c] = W[c] @ tile[c]`` for one pixel tile of a float16 stack: ``tile`` ``(3, N, T)`` float16 (torch),
    ``out`` ``(3, K, T)`` float32 view. ``native``: one float16 GEMM (float32 accumulation) into ``ws`` ``(K, T)``
    float16, then widened into ``out`` (and rescaled, exactly, when ``inv_scale`` is given); ``widen``: the tile
    widened into ``ws`` ``(N, T)`` float32, then one sgemm."""
    import torch

    t = tile.shape[2]
    for ch in range(3):
        w_ = ws[:, :t]
        if kernel == "native":
            torch.mm(w16[ch], tile[ch], out=w_)
            if inv_scale is None:
                out[ch].copy_(w_)
            else:
                out[ch].copy_(w_).mul_(inv_scale[ch])
        else:
            w_.copy_(tile[ch])
            torch.mm(w32[ch], w_, out=out[ch])


def _half_workspace(kernel: str, k: int, n: int, tile_px: int):
    import torch

    if kernel == "native":
        return torch.empty((k, tile_px), dtype=torch.float16)
    return torch.empty((n, tile_px), dtype=torch.float32)


STORAGE_MODES = ("float32", "float16", "spill", "stream")


def memory_bytes(n_lights: int, pixels: int, outputs: int, mode: str, group: int = STREAM_GROUP) -> int:
    """Memory a relight holds (stack storage + outputs + workspace), in bytes, by ``mode``:

    ``float32``: 12·N·P + 12·K·P; ``float16``: 6·N·P + 12·K·P + 4·N·T; ``spill`` (the float16 stack in a tile-major
    file, read back one tile at a time, double-buffered): 12·N·T + 4·N·T + 12·K·P + 30·P (two tile buffers, the
    workspace, the outputs, one decoded frame and its float16 planes while the file is written); ``stream`` (frames
    decoded once per pass into groups of G, accumulated): 12·G·P + 12·K·P + one decoded frame (≈ 24·P: codes,
    linear float32 and its downsampled copy). P pixels, K outputs, T = CPU_TILE_PX. Not counted: the page cache
    (the spill file's pages belong to the OS, which drops them under memory pressure).
    """
    n, p, k, t = int(n_lights), int(pixels), int(outputs), CPU_TILE_PX
    if mode == "float32":
        return 12 * n * p + 12 * k * p
    if mode == "float16":
        return 6 * n * p + 12 * k * p + 4 * n * t
    if mode == "spill":
        return 12 * n * t + 4 * n * t + 12 * k * p + 30 * p
    if mode == "stream":
        return 12 * group * p + 12 * k * p + 24 * p
    raise ValueError(f"unknown relight memory mode {mode!r}; choose one of {', '.join(STORAGE_MODES)}")


def spill_bytes(n_lights: int, pixels: int) -> int:
    """Disk a ``spill`` relight needs for its stack file: 6·N·P bytes (float16, 3 channels)."""
    return 6 * int(n_lights) * int(pixels)


def pick_device(device: str = "cpu"):
    """``cpu``, ``cuda`` or ``auto`` (CUDA when available) → ``torch.device``."""
    import torch

    if device == "auto":
        return torch.device("cuda" if torch.cuda.is_available() else "cpu")
    if device.startswith("cuda") and not torch.cuda.is_available():
        raise ValueError("--device cuda asked for but torch sees no CUDA device; use --device cpu")
    return torch.device(device)


def channel_weights(weights: np.ndarray, exposure: float | np.ndarray, n_lights: int,
                    valid: np.ndarray | None = None) -> np.ndarray:
    """``weights`` ``(K, N, 3)`` or ``(N, 3)`` (radiance·sr) times ``exposure`` (scalar or ``(K,)``), 0 for invalid
    lights → channel-planar ``(3, K, N)`` float32, the left operand of every relight product."""
    w = np.asarray(weights, dtype=np.float64)
    w = w[None] if w.ndim == 2 else w
    k, n, c = w.shape
    if n != n_lights or c != 3:
        raise ValueError(f"weights must be (K, {n_lights}, 3), got {w.shape}")
    w = w * np.broadcast_to(np.asarray(exposure, dtype=np.float64), (k,))[:, None, None]
    if valid is not None:
        w = np.where(np.asarray(valid, bool)[None, :, None], w, 0.0)
    return np.ascontiguousarray(w.transpose(2, 0, 1), dtype=np.float32)


class Relighter:
    """Holds one decoded stack (planar ``(3, N, P)`` float32) and relights it for batches of weights."""

    def __init__(self, stack: OlatStack, device: str = "cpu", pixel_chunk: int | None = None,
                 half_kernel: str = "auto") -> None:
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
        self.half_kernel = resolve_half_kernel(half_kernel) if half else None
        self._light_max = None
        if half and self.device.type == "cpu" and self.half_kernel == "native":
            self._light_max = torch.maximum(self._planes.amax(dim=2), -self._planes.amin(dim=2)).double().numpy()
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

        wt = torch.from_numpy(channel_weights(weights, exposure, self.stack.n_lights, self.stack.valid))  # (3, K, N)
        _, k, n = wt.shape
        p = self.n_pixels
        if out is None:
            out = np.empty((3, k, p), dtype=np.float32)
        elif out.shape != (3, k, p) or out.dtype != np.float32 or not out.flags.c_contiguous:
            raise ValueError(f"out must be a C-contiguous float32 array of shape {(3, k, p)}")
        out_t = torch.from_numpy(out)
        if self.device.type == "cpu":
            if self._half:  # half precision: a float16 GEMM per tile, or tiles widened to float32 (see module doc)
                kern = self.half_kernel
                w16, inv = half_weights(wt, self._light_max) if kern == "native" else (None, None)
                ws = _half_workspace(kern, k, n, self.pixel_chunk)
                for s in range(0, p, self.pixel_chunk):
                    e = min(p, s + self.pixel_chunk)
                    _half_tile_product(wt, w16, inv, self._planes[:, :, s:e], out_t[:, :, s:e], ws, kern)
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


class SpilledStack:
    """A float16 stack in a tile-major file on disk, relit one pixel tile at a time (``--storage spill``).

    Built from a frame iterator (each frame decoded once, e.g. :meth:`OlatCapture.iter_olat`): frame ``i``'s
    float16 planes go to tile ``t`` at ``2·(3·N·s_t + (c·N + i)·T_t)`` bytes, so tile ``t`` is one contiguous
    ``(3, N, T_t)`` block. :meth:`relight` reads tile ``t+1`` on a thread while tile ``t`` is multiplied (the same
    per-tile product as a float16 :class:`Relighter`), so a batch costs one sequential read of 6·N·P bytes beside
    the product; nothing but two tiles, a workspace and the outputs is in memory (:func:`memory_bytes` ``spill``).

    The file is created in ``spill_dir`` and unlinked at once (it lives only as long as the open descriptor), so a
    crash or kill leaves nothing behind; :meth:`close` (or ``with``) frees it. Lights whose frames never come
    (bad frames) stay zero and should get no weight (``valid``).
    """

    def __init__(self, frames, n_lights: int, pixels: int, spill_dir: str | os.PathLike[str], *,
                 tile_px: int = CPU_TILE_PX, half_kernel: str = "auto", progress: bool = False,
                 height: int | None = None, width: int | None = None) -> None:
        import torch

        from manifests.progress import tqdm

        self._fd: int | None = None
        self.n_lights, self.pixels, self.tile_px = int(n_lights), int(pixels), max(1, int(tile_px))
        if height is not None and width is not None and int(height) * int(width) != self.pixels:
            raise ValueError(f"spilled stack: {height}x{width} px is not {self.pixels} pixels")
        self.height, self.width = height, width  # the frame size, for :meth:`image` and :func:`relight_images`
        self.half_kernel = resolve_half_kernel(half_kernel)
        need = spill_bytes(self.n_lights, self.pixels)
        spill_dir = Path(spill_dir)
        spill_dir.mkdir(parents=True, exist_ok=True)
        free = shutil.disk_usage(spill_dir).free
        if need > free:
            raise ValueError(f"--spill-dir {spill_dir}: {free / 2**30:.1f} GiB free, the float16 stack file needs "
                             f"{need / 2**30:.1f} GiB; point --spill-dir at a larger disk, or use --downsample 2 or "
                             f"--storage stream")
        fd, path = tempfile.mkstemp(prefix=".olat-spill-", suffix=".f16", dir=spill_dir)
        os.unlink(path)  # nothing stays on disk after the descriptor closes, even on a crash
        self._fd = fd
        try:
            os.ftruncate(fd, need)  # unwritten (bad-frame) rows read back as zeros
            self.light_max = np.zeros((3, self.n_lights), dtype=np.float64)
            self.valid = np.zeros(self.n_lights, dtype=bool)
            planes = np.empty((3, self.pixels), dtype=np.float16)
            for li, img in tqdm(frames, total=self.n_lights, desc="spill", unit="img", disable=not progress):
                a = np.asarray(img, dtype=np.float32).reshape(-1, 3)
                if a.shape[0] != self.pixels:
                    raise ValueError(f"frame of light {li} has {a.shape[0]} pixels, expected {self.pixels}")
                pt = torch.from_numpy(planes)
                pt.copy_(torch.from_numpy(a).T)
                self.light_max[:, li] = torch.maximum(pt.amax(dim=1), -pt.amin(dim=1)).double().numpy()
                self.valid[li] = True
                for s, e in self._tiles():
                    for ch in range(3):
                        self._pwrite(planes[ch, s:e], self._offset(s, e, ch, li))
        except BaseException:
            self.close()
            raise

    def _tiles(self):
        for s in range(0, self.pixels, self.tile_px):
            yield s, min(self.pixels, s + self.tile_px)

    def _offset(self, s: int, e: int, ch: int = 0, light: int = 0) -> int:
        return 2 * (3 * self.n_lights * s + (ch * self.n_lights + light) * (e - s))

    def _pwrite(self, a: np.ndarray, offset: int) -> None:
        view = memoryview(np.ascontiguousarray(a)).cast("B")
        while len(view):
            done = os.pwrite(self._fd, view, offset)
            view, offset = view[done:], offset + done

    def image(self, light: int) -> np.ndarray:
        """Light ``light``'s frame as stored (float16 rounding), ``(H, W, 3)`` float32: one row of every tile."""
        if self._fd is None:
            raise ValueError("spilled stack is closed")
        if self.height is None or self.width is None:
            raise ValueError("spilled stack: image() needs the frame size (height=, width=)")
        planes = np.empty((3, self.pixels), dtype=np.float16)
        for s, e in self._tiles():
            for ch in range(3):
                view = memoryview(planes[ch, s:e]).cast("B")
                offset = self._offset(s, e, ch, int(light))
                while len(view):
                    got = os.preadv(self._fd, [view], offset)
                    if got <= 0:
                        raise OSError(f"spill file: short read at byte {offset}")
                    view, offset = view[got:], offset + got
        return np.ascontiguousarray(planes.T.reshape(self.height, self.width, 3), dtype=np.float32)

    def relight(self, weights: np.ndarray, exposure: float | np.ndarray = 1.0) -> np.ndarray:
        """``weights`` ``(K, N, 3)``, ``exposure`` scalar or ``(K,)`` → ``(3, K, P)`` float32 (as :meth:`Relighter.relight`)."""
        import torch

        if self._fd is None:
            raise ValueError("spilled stack is closed")
        wt = torch.from_numpy(channel_weights(weights, exposure, self.n_lights, self.valid))  # (3, K, N)
        _, k, n = wt.shape
        kern = self.half_kernel
        w16, inv = half_weights(wt, self.light_max) if kern == "native" else (None, None)
        out = np.empty((3, k, self.pixels), dtype=np.float32)
        out_t = torch.from_numpy(out)
        ws = _half_workspace(kern, k, n, self.tile_px)
        ready: queue.Queue = queue.Queue(maxsize=1)  # one tile mapped ahead of the one being multiplied
        stop = threading.Event()

        def reader() -> None:
            try:
                for s, e in self._tiles():
                    if stop.is_set():
                        return
                    # MAP_POPULATE faults the tile in here (from the page cache, else from disk), off the GEMM threads
                    off = self._offset(s, e)
                    lead = off % mmap.ALLOCATIONGRANULARITY  # mappings start on a page boundary
                    m = mmap.mmap(self._fd, lead + 6 * n * (e - s), prot=mmap.PROT_READ | mmap.PROT_WRITE,
                                  flags=mmap.MAP_SHARED | getattr(mmap, "MAP_POPULATE", 0), offset=off - lead)
                    ready.put((s, e, m, lead))
            except BaseException as exc:  # handed to the consumer, which re-raises it
                ready.put(exc)

        th = threading.Thread(target=reader, name="spill-reader", daemon=True)
        th.start()
        try:
            for _ in self._tiles():
                item = ready.get()
                if isinstance(item, BaseException):
                    raise item
                s, e, m, lead = item
                tile = torch.frombuffer(m, dtype=torch.float16, offset=lead, count=3 * n * (e - s)).view(3, n, e - s)
                _half_tile_product(wt, w16, inv, tile, out_t[:, :, s:e], ws, kern)
                del tile
                m.close()  # unmapped at once: at most two tiles are ever resident
        finally:
            stop.set()
            while th.is_alive():
                try:
                    item = ready.get(timeout=0.1)
                    if isinstance(item, tuple):
                        item[2].close()
                except queue.Empty:
                    pass
            th.join()
        return out

    def close(self) -> None:
        if getattr(self, "_fd", None) is not None:
            os.close(self._fd)
            self._fd = None

    def __enter__(self) -> SpilledStack:
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    def __del__(self) -> None:  # a cache that drops the stack frees its file
        self.close()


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

    wt = torch.from_numpy(channel_weights(weights, exposure, n_lights, valid))  # (3, K, N)
    k = wt.shape[1]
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


def relight_images(stack: OlatStack | SpilledStack, weights: np.ndarray, exposure: float | np.ndarray = 1.0,
                   device: str = "cpu") -> np.ndarray:
    """Convenience: relit images ``(K, H, W, 3)`` float32 (a :class:`SpilledStack` relights itself, on the CPU)."""
    relighter = stack if isinstance(stack, SpilledStack) else Relighter(stack, device)
    return to_images(relighter.relight(weights, exposure), stack.height, stack.width)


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
