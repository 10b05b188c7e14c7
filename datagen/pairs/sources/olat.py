"""OLAT source: relight a subject-camera's OLAT stack under the item's HDRI sample and align it.

As in the paper's layout, one subject-camera has one alignment and one albedo: landmarks are
detected once on its uniform-lit image (the stack relit under a constant environment, i.e. the
albedo proxy up to the rig's irradiance), and that warp serves every relit image and the albedo.
The result is cached under ``OUT/shared/olat/`` (deterministic, atomic), so parallel workers agree.
The skin mask is the landmark mask of ``datagen.face_masks`` (face minus eyes, brows, lips, nostrils)
intersected with a soft foreground matte of the uniform-lit image (light stages have dark backgrounds), so it
is soft at the silhouette and hard inside, like the paper's ``align_mask_face`` files; that matte, feathered
like the paper's, is the whole-head mask ``head_mask`` (the paper's ``align_mask``). ``face_mask`` is the face
region in the paper's ``align_mask_face`` convention (:func:`datagen.paper_masks.paper_face_mask` of the aligned
uniform-lit image, its landmarks and the head matte: hairline, ears, eyes/brows/lips inside); computed once
per subject-camera with the rest.

Items of one subject-camera are produced in groups (:func:`group_key`, :func:`produce_group`; the engine
hands a worker runs of consecutive items of one group): one stack decode, warped once into the aligned frame
(:func:`_aligned_stack`: the warp is linear, so each pair is relit directly at the output size), the
subject-camera's albedo and
mask encoded once as PNGs in ``OUT/shared/olat/`` and hard-linked into each sample, the weights of all
items of one HDRI in one ``light_weights_batch`` call, the relight of up to :data:`RELIGHT_BATCH` items in one
matrix product; each item's PNG encoding runs on the engine's publishing threads while the next item is
computed. The
bytes of every output do not depend on the grouping (``tests/test_pairs_olat.py`` compares a grouped run
with one item per call): a product with a single row goes through BLAS's matrix-vector kernel, whose sums
are ordered differently, so single rows are padded to two.

Where the engine names the next group of the worker's calls (``engine.next_group_hints``: one worker, or a
lane), that subject-camera is prepared on a background thread while this one's pairs are produced
(:func:`_prefetch_next`): decoded into the released raw stack's memory, aligned (its shared files; its face
detection run by the pairs' thread between batches, :class:`_OnPairsThread`, since MediaPipe captures fd 2 for
the whole process while it builds and warms up a graph and until its first face) and warped into the head of that same memory (:func:`_warp_in_place`), so
the camera switch copies 1 GB of warped planes instead of decoding and warping, and the worker still holds one
raw and one aligned stack at most. An early stop cancels it between frames (:func:`drop_prefetch`).
"""

from __future__ import annotations

import functools
import gc
import json
import logging
import queue
import sys
import threading
from collections.abc import Callable, Iterator, Sequence
from pathlib import Path

import numpy as np

from datagen.align import DEFAULT_BORDER_SCALE, Alignment, align_image, plane_warp, transform_points
from datagen.pairs.engine import NEXT_GROUP_KEY, shared_dir
from datagen.pairs.plan import WorkItem, resolve_hdri_path
from hdri.library import load_map
from manifests import atomic_write, config_hash, link_or_copy
from manifests.imageio import read_exr, write_exr, write_png

log = logging.getLogger(__name__)

MATTE_FRACTION = 0.05
RELIGHT_BATCH = 16  # relit images per matrix product; memory 3·K·S·S float32 (50 MB at 512², K = 16)


DEFAULT_MAX_MEMORY_GB = 8.0  # per worker: a raw stack above it is spilled (float16, read back per tile)


@functools.lru_cache(maxsize=1)  # one stack per worker process at a time
def _stack(root: str, camera: str, subject: str, lights: str | None, bad: tuple[int, ...], downsample: int,
           read: str = "{}", max_memory_gb: float = DEFAULT_MAX_MEMORY_GB, spill_dir: str | None = None):
    """The raw stack of a subject-camera, float32 in memory if it fits ``max_memory_gb`` (with a relight batch),
    else a :class:`~datagen.olat.relight.SpilledStack` in ``spill_dir`` (full 2160x4096 release frames: 35 GB as
    float32, ~2.5 GB spilled). Returns ``(stack, rig, relighter)``; a spilled stack is its own relighter. The one
    decoded ahead for these arguments (:func:`_prefetch_next`) when there is one, else decoded here."""
    args = (root, camera, subject, lights, bad, downsample, read, max_memory_gb, spill_dir)
    ahead = _take_prefetched(args)
    return ahead if ahead is not None else _decode_stack(*args)


def _decode_stack(
    root: str,
    camera: str,
    subject: str,
    lights: str | None,
    bad: tuple[int, ...],
    downsample: int,
    read: str = "{}",
    max_memory_gb: float = DEFAULT_MAX_MEMORY_GB,
    spill_dir: str | None = None,
    threads: int | None = None,
    cancel: threading.Event | None = None,
):
    """:func:`_stack`'s decode (``threads``: frames at once, ``load_stack``'s; default the process's share);
    ``cancel`` set stops it between frames (:class:`PrefetchCancelled`)."""
    from datagen.olat.reader import ReadOptions, load_stack, open_capture
    from datagen.olat.relight import Relighter, SpilledStack, memory_bytes
    from datagen.olat.rig import LightRig

    capture = open_capture(root, camera, subject, lights, ReadOptions.from_json(json.loads(read)), list(bad))
    if cancel is not None:
        capture = _Cancellable(capture, cancel)
    rig = LightRig.from_positions(capture.lights.positions_mm)
    h, w = capture.image_size(list(bad))
    h, w = h // downsample, w // downsample
    n = capture.lights.n_lights
    record = capture.record()
    if memory_bytes(n, h * w, RELIGHT_BATCH, "float32") <= max_memory_gb * 2**30 or spill_dir is None:
        memory = _released("raw", (3, n, h * w))  # the last raw stack's memory, once released, or None
        stack = load_stack(capture, list(bad), downsample, progress=False, out=memory, threads=threads)
        if memory is None:
            _keep("raw", stack.planes)
        _capture_records[(root, camera, subject)] = record
        return stack, rig, Relighter(stack)
    _memory.pop("raw", None)  # an earlier in-memory raw stack's: not kept resident beside the spill
    stack = SpilledStack(capture.iter_olat(list(bad), downsample), n, h * w, spill_dir, height=h, width=w)
    _capture_records[(root, camera, subject)] = {**record, "stack_storage": {
        "mode": "spill", "half_kernel": stack.half_kernel, "max_memory_gb": float(max_memory_gb)}}
    return stack, rig, stack


_capture_records: dict[tuple[str, str, str], dict] = {}  # how each capture was read (file offset, curve, ...)

_memory: dict[str, np.ndarray] = {}  # "raw" / "aligned": the flat array under this process's last stack of each kind


def _root(array: np.ndarray) -> np.ndarray:
    """The array whose memory ``array`` views (numpy collapses a view's ``base`` to it)."""
    while isinstance(array.base, np.ndarray):
        array = array.base
    return array


def _references(memory: dict[str, np.ndarray], kind: str) -> int:
    """``sys.getrefcount`` of ``memory[kind]`` as read here (0 when absent): the dict's reference, this frame's and
    the argument's where the interpreter counts it, plus one per live view (its base) or other holder. The one
    test of :func:`_unviewed`, calibrated by the same call (:data:`_UNVIEWED_REFS`), so the count it adds is the
    same in both whatever the interpreter version."""
    spare = memory.get(kind)
    return 0 if spare is None else sys.getrefcount(spare)


_UNVIEWED_REFS = _references({"kind": np.empty(1, np.float32)}, "kind")  # an array held by a dict alone: 3 on 3.11


def _unviewed(kind: str) -> bool:
    """Whether this process keeps ``kind`` stack memory (:data:`_memory`) that nothing else holds or views: no
    view of the old stack alive, no name bound to it. Call it before taking the array into a local (a caller's
    own reference counts as a holder). ``test_the_next_stacks_are_decoded_into_the_released_ones_memory`` checks
    that a held view still keeps the memory from reuse."""
    return kind in _memory and _references(_memory, kind) <= _UNVIEWED_REFS


def _released(kind: str, shape: tuple[int, ...]) -> np.ndarray | None:
    """A float32 ``shape`` view into the memory of this process's last stack of ``kind`` once nothing views it any
    more (the stack was released: its caches cleared, no relighter or image left on it), holding whatever it
    held; else None, and the caller allocates (``reader.zeroed``) and registers it with :func:`_keep`.
    Decoding the next subject-camera into the released stack's pages costs no page faults and no zeroing (a
    4.2 GB raw stack: ~1M faults, several CPU-s of kernel time, and as much again to unmap it), the same
    values (``load_stack`` overwrites every valid light and zeroes the others). The memory stays held between
    groups (the raw stack's once it is warped), so a worker's resident memory is its peak, the raw and the
    aligned stack of one subject-camera, throughout, never more (a kept array too small for the next stack is
    let go before the new one is allocated)."""
    n = int(np.prod(shape))
    if kind not in _memory:
        return None
    # a live view of the old stack adds its base to the references of an unviewed one (_unviewed)
    if not _unviewed(kind) or _memory[kind].size < n:
        del _memory[kind]  # in use, or too small: let it go (freed with its last view), allocate anew
        return None
    spare = _memory[kind]
    log.info("%s stack: into the released one's memory (%.2f GB)", kind, n * 4 / 2**30)
    return spare.reshape(-1)[:n].reshape(shape)


def _keep(kind: str, array: np.ndarray) -> np.ndarray:
    """Register ``array``'s memory as this process's ``kind`` stack memory (:func:`_released`), when it is one
    contiguous float32 allocation viewed whole; returns ``array``."""
    root = _root(array)
    if root.dtype == np.float32 and root.flags.c_contiguous and root.size == array.size:
        _memory[kind] = root
    return array


def _fresh(kind: str, shape: tuple[int, ...]) -> np.ndarray:
    """The released ``kind`` memory as ``shape`` (:func:`_released`, not zeroed), or a new zeroed array kept for
    the next subject-camera."""
    from datagen.olat.reader import zeroed

    got = _released(kind, shape)
    if got is not None:
        return got
    return _keep(kind, zeroed((int(np.prod(shape)),), np.float32).reshape(shape))


@functools.lru_cache(maxsize=16)
def _env(library: str, hdri_id: str) -> np.ndarray:
    """An HDRI map as float64 for the light weights, the last 16 kept (items of one map recur across groups;
    24 B a texel: 48 MB at 2048x1024); let go by :func:`release_stacks`."""
    return load_map(resolve_hdri_path(library, hdri_id)).astype(np.float64)


def _stack_args(item: WorkItem, context: dict, shared: Path | None = None) -> tuple:
    return (context["olat_root"], item.view, item.subject, context.get("lights"),
            tuple(context.get("bad_frames", ())), int(context.get("downsample", 1)),
            json.dumps(context.get("read") or {}, sort_keys=True),
            float(context.get("max_memory_gb", DEFAULT_MAX_MEMORY_GB)),
            None if shared is None else str(shared))  # fmt: skip


def _stack_for(item: WorkItem, context: dict, shared: Path | None = None):
    return _stack(*_stack_args(item, context, shared))


@functools.lru_cache(maxsize=1)  # one aligned stack per worker process at a time
def _aligned_stack(stack_args: tuple, alignment_json: str, keep_full: bool):
    """The stack warped into the aligned frame once (``align_image``'s warp of every plane, bit for bit, by
    one :func:`~datagen.align.plane_warp` prepared for the subject-camera): ``(3, N, S*S)``. The warp is
    linear, so relighting it equals aligning the relit raw image up to float rounding, at (S / raw)² of the
    cost and with no per-pair warp. Unless ``keep_full`` (``--keep-raw`` relights the raw frame too), the
    decoded raw stack is released (4 GB for 331 lights at 1024²)."""
    from datagen.olat.reader import OlatStack
    from datagen.olat.relight import Relighter

    ahead = None if keep_full else _take_prefetched(stack_args, alignment_json)
    if ahead is not None:  # warped ahead in the raw memory: copied into the aligned memory, the raw one freed
        planes = _fresh("aligned", ahead["planes"].shape)
        np.copyto(planes, ahead["planes"])
        aligned = OlatStack(planes, ahead["valid"].copy(), ahead["size"], ahead["size"])
        rig = ahead["rig"]
        del ahead
        return aligned, rig, Relighter(aligned)
    stack, rig, _ = _stack(*stack_args)
    alignment = Alignment.from_json(json.loads(alignment_json))
    size = alignment.size_px
    planes = _fresh("aligned", (3, stack.n_lights, size * size))  # the last aligned stack's memory, or new
    for light in np.flatnonzero(~stack.valid):  # invalid (bad-frame) lights stay zero, as in the raw stack
        planes[:, light] = 0
    if isinstance(stack, OlatStack):  # planar in memory: every plane warped as it lies, by one prepared warp
        raw = stack.planes.reshape(3, stack.n_lights, stack.height, stack.width)
        dst = planes.reshape(3, stack.n_lights, size, size)
        lights = np.flatnonzero(stack.valid)
        plane_warp(alignment).warp([raw[c, i] for i in lights for c in range(3)],
                                   [dst[c, i] for i in lights for c in range(3)])  # fmt: skip
    else:  # a spilled stack: its images one at a time
        for light in np.flatnonzero(stack.valid):
            planes[:, light, :] = align_image(stack.image(int(light)), alignment).reshape(size * size, 3).T
    aligned = OlatStack(planes, stack.valid.copy(), size, size)
    if not keep_full:
        _stack.cache_clear()
    return aligned, rig, Relighter(aligned)


def foreground_matte(
    uniform_lit: np.ndarray, fraction: float = MATTE_FRACTION, feather_px: float = 0.0, fill: bool = True
) -> np.ndarray:
    """Light-stage captures have a dark background: a soft foreground matte that ramps linearly from 0 at
    ``fraction`` to 1 at ``2·fraction`` of the uniform-lit luminance's 95th percentile, its holes (dark pupils,
    nostrils, hair strands: regions below 0.5 fully enclosed by the matte) filled, then feathered by
    ``feather_px`` (and the pockets the blur opens filled again), so it has no holes, like the paper's
    ``align_mask``; ``fill=False`` keeps them. The whole-head mask, and the trim of the landmark mask where it
    overhangs the silhouette."""
    from datagen.face_masks import feather, fill_holes

    lum = np.asarray(uniform_lit, np.float32).mean(axis=-1)
    ref = float(np.percentile(lum, 95))
    if ref <= 0:
        return np.ones_like(lum)
    ramp = np.clip(lum / (fraction * ref) - 1.0, 0.0, 1.0)
    if not fill:
        return feather(ramp, feather_px)
    ramp = fill_holes(ramp)
    return fill_holes(feather(ramp, feather_px)) if feather_px > 0 else ramp


def subject_camera_alignment(item: WorkItem, context: dict, shared: Path, decoded: tuple | None = None,
                             detector: object | None = None) -> dict:  # fmt: skip
    """Alignment, landmarks, aligned albedo and mask of a subject-camera (computed once, cached under the
    run's ``shared`` folder and read once per process); ``decoded``: its ``(stack, rig, ...)`` when the caller
    holds it (a decode ahead, :func:`_prefetch_next`), else :func:`_stack`'s; ``detector``: the one to use
    (the decode ahead's detects on the pairs' thread, :class:`_OnPairsThread`), else ``get_detector``'s."""
    key = config_hash(
        [item.resolution_px, context.get("detector", "mediapipe"), context.get("border_scale", DEFAULT_BORDER_SCALE),
         context.get("downsample", 1), context.get("bad_frames", []), context.get("lights"), context.get("albedo_normal"),
         "soft-masks-v4", context.get("read")] + ([context["max_memory_gb"]] if "max_memory_gb" in context else [])
    )[:12]  # fmt: skip
    folder = Path(shared) / "olat" / f"{item.subject}_{item.view}_{key}"
    record_path = folder / "alignment.json"
    if record_path.is_file():
        return _read_shared(str(folder), record_path.stat().st_mtime_ns)
    from datagen.align import detect_and_align
    from datagen.face_masks import paper_feather_px, skin_mask
    from datagen.landmarks import get_detector
    from datagen.olat.relight import albedo_proxy
    from datagen.paper_masks import paper_face_mask
    from manifests.imageio import srgb_encode
    from manifests.preview import preview_exposure

    detector_name = context.get("detector", "mediapipe")
    stack, rig, _ = decoded if decoded is not None else _stack_for(item, context, shared)
    albedo_raw = albedo_proxy(stack, rig.directions_world, reference_normal=tuple(context.get("albedo_normal", (0, 0, 1))))
    uniform_lit = srgb_encode(preview_exposure(albedo_raw, 95.0, 0.9))
    found = detect_and_align(uniform_lit, detector if detector is not None else get_detector(detector_name),
                             item.resolution_px, float(context.get("border_scale", DEFAULT_BORDER_SCALE)))  # fmt: skip
    if found is None:
        raise ValueError(f"no face found by {detector_name} on the uniform-lit image of {item.subject}/{item.view}")
    alignment, raw_lm = found
    aligned_lm = transform_points(alignment.raw_to_aligned, raw_lm)
    albedo = np.clip(align_image(albedo_raw, alignment), 0.0, None)
    head = foreground_matte(albedo, feather_px=paper_feather_px(item.resolution_px))
    mask = skin_mask(aligned_lm, (item.resolution_px, item.resolution_px), matte=head)
    face = paper_face_mask(align_image(uniform_lit, alignment), aligned_lm, matte=head)
    write_exr(folder / "albedo.exr", albedo)
    write_exr(folder / "mask.exr", mask)
    write_exr(folder / "head_mask.exr", head)
    write_exr(folder / "face_mask.exr", face)
    record = {
        "alignment": alignment.to_json(),
        "landmarks_raw": raw_lm.tolist(),
        "landmarks": aligned_lm.tolist(),
        "detector": detector_name,
    }
    _write_shared_pngs(folder, albedo, mask, head, face)
    atomic_write(record_path, json.dumps(record, indent=1, sort_keys=True))  # last: the folder is complete
    return _read_shared(str(folder), record_path.stat().st_mtime_ns)


SHARED_FILES = {"albedo": "albedo.png", "mask": "mask.png", "head_mask": "head_mask.png", "face_mask": "face_mask.png",
                "albedo_exr": "albedo.exr"}  # fmt: skip
SHARED_MASKS = ("mask", "head_mask", "face_mask")


def _write_shared_pngs(folder: Path, albedo: np.ndarray, mask: np.ndarray, head_mask: np.ndarray,
                       face_mask: np.ndarray) -> None:
    """The per-sample albedo, skin-mask, head-mask and face-mask files, encoded once per subject-camera (linked
    into every sample)."""
    write_png(folder / SHARED_FILES["albedo"], np.clip(albedo, 0.0, 1.0), srgb=True)
    write_png(folder / SHARED_FILES["mask"], mask, srgb=False)
    write_png(folder / SHARED_FILES["head_mask"], head_mask, srgb=False)
    write_png(folder / SHARED_FILES["face_mask"], face_mask, srgb=False)


@functools.lru_cache(maxsize=4)
def _read_shared(folder: str, stamp: int) -> dict:
    """A subject-camera's shared record with its albedo and mask arrays, read once per process (``stamp``:
    the record's modification time, so a recomputed folder is read again). Folders written before the
    shared PNGs existed get them here."""
    base = Path(folder)
    record = json.loads((base / "alignment.json").read_text())
    record["albedo"] = read_exr(base / "albedo.exr")
    record["mask"] = read_exr(base / "mask.exr")
    record["head_mask"] = read_exr(base / "head_mask.exr")
    record["face_mask"] = read_exr(base / "face_mask.exr")
    if not all((base / name).is_file() for name in SHARED_FILES.values()):
        _write_shared_pngs(base, record["albedo"], record["mask"], record["head_mask"], record["face_mask"])
    record["folder"] = folder
    return record


def group_key(item: WorkItem) -> str:
    """Items with the same key share a stack, an alignment, an albedo and a mask: the subject-camera."""
    return f"{item.subject}/{item.view}"


def produce(item: WorkItem, context: dict, stage: Path) -> dict:
    """One sample (a group of one: the same bytes as within any group)."""
    _, write = next(produce_group([item], context, shared_dir(stage)))
    return write(stage)


def _relight_rows(relighter, weights: np.ndarray, exposures: np.ndarray) -> np.ndarray:
    """``relighter.relight`` for K >= 1 rows, padded to at least two so that every row is summed by the same
    BLAS matrix-matrix kernel whatever the batch (a single row would go through matrix-vector, whose float32
    sums differ in the last bits)."""
    k = len(weights)
    if k == 1:
        weights, exposures = np.concatenate([weights, weights]), np.concatenate([exposures, exposures])
    return relighter.relight(weights, exposures)[:, :k]


_held: list[tuple] = []  # the stack arguments of the group whose stacks this process holds

PREFETCH_THREADS = 1  # frames the background decode reads at once: it runs beside the pairs of the current group

_prefetch: dict[str, object] = {}  # "args": stack arguments, "thread": its decode's thread, "result": [what it
# handed over, published once complete], "cancel": set to stop it, "done": set when it returned
_prefetch_lock = threading.Lock()


def _raw_memory_free() -> bool:
    """Whether this process keeps a raw stack's memory that nothing views (:func:`_released`'s test, :func:`_unviewed`)."""
    return _unviewed("raw")


class PrefetchCancelled(Exception):
    """A decode ahead stopped by its ``cancel`` event (:func:`drop_prefetch`), or its detection interrupted on the
    pairs' thread (Ctrl-C while :func:`_serve_detections` ran it)."""


class _Cancel(threading.Event):
    """A decode ahead's ``cancel`` event: setting it also sets the events registered with :meth:`wake` (its
    detection request's ``done``), so a thread waiting for its detection wakes at once instead of polling."""

    def __init__(self) -> None:
        super().__init__()
        self._lock, self._woken = threading.Lock(), []

    def set(self) -> None:
        with self._lock:
            super().set()
            woken, self._woken = self._woken, []
        for event in woken:
            event.set()

    def wake(self, event: threading.Event) -> None:
        """Set ``event`` when this one is set (at once if it already is)."""
        with self._lock:
            if not self.is_set():
                self._woken.append(event)
                return
        event.set()


class _Cancellable:
    """An :class:`~datagen.olat.reader.OlatCapture` whose frame reads raise :class:`PrefetchCancelled` once
    ``cancel`` is set: ``load_stack`` then stops between frames."""

    def __init__(self, capture: object, cancel: threading.Event) -> None:
        self._capture, self._cancel = capture, cancel

    def __getattr__(self, name: str) -> object:
        return getattr(self._capture, name)

    def _check(self) -> None:
        if self._cancel.is_set():
            raise PrefetchCancelled(f"{self._capture.camera}: cancelled")

    def read_planes(self, *args: object, **kwargs: object) -> np.ndarray:
        self._check()
        return self._capture.read_planes(*args, **kwargs)

    def read(self, *args: object, **kwargs: object) -> np.ndarray:
        self._check()
        return self._capture.read(*args, **kwargs)

    def iter_olat(self, *args: object, **kwargs: object) -> Iterator[tuple[int, np.ndarray]]:
        """The capture's ``iter_olat`` (the spill path's reads), checked before each frame is read."""
        frames = self._capture.iter_olat(*args, **kwargs)
        while True:
            self._check()
            try:
                item = next(frames)
            except StopIteration:
                return
            yield item


class _Detection:
    """A face detection the decode ahead asks the pairs' thread for (:func:`_serve_detections`); ``done`` is set
    when it was served, or when its decode ahead's ``cancel`` is."""

    def __init__(self, name: str, image: np.ndarray, cancel: threading.Event) -> None:
        self.name, self.image, self.cancel = name, image, cancel
        self.faces: list[np.ndarray] | None = None
        self.error: BaseException | None = None
        self.done = threading.Event()


_detections: queue.SimpleQueue[_Detection] = queue.SimpleQueue()


class _OnPairsThread:
    """The decode ahead's detector: each ``detect`` is run by the thread that produces the pairs (between its
    batches, or while it waits for the decode; :func:`_serve_detections`), not on the background thread. The
    MediaPipe detector captures fd 2 while it builds and warms up a graph and until its first face
    (``landmarks._quiet_stderr``), which is process-wide: on the background thread that window held back the
    pairs thread's warnings, failures and progress bars (written back after it since issue 21's fd21 change,
    but out of order). The same detector on the same image: the same landmarks."""

    def __init__(self, name: str, cancel: _Cancel) -> None:
        self.name, self._cancel = name, cancel

    def detect(self, image: np.ndarray) -> list[np.ndarray]:
        """The faces, or :class:`PrefetchCancelled` once its ``cancel`` is set (the wait ends then: the request's
        ``done`` is set with it, :class:`_Cancel`) or the detection was interrupted where it ran."""
        request = _Detection(self.name, image, self._cancel)
        self._cancel.wake(request.done)
        if not self._cancel.is_set():
            _detections.put(request)
        request.done.wait()
        if request.error is not None:
            # not kept on the request: its traceback holds the frames that hold the request (and the raw stack)
            error, request.error = request.error, None
            try:
                raise error
            finally:
                del error
        if self._cancel.is_set() or request.faces is None:  # cancelled, served or not: its result is not used
            raise PrefetchCancelled(f"cancelled before its {self.name} detection")
        return request.faces


def _serve_detections() -> None:
    """Run here the detections the decode ahead asked for (:class:`_OnPairsThread`)."""
    from datagen.landmarks import get_detector

    while True:
        request: _Detection | None = None
        try:  # a request taken from the queue is done whatever happens (Ctrl-C included), served or not
            try:
                request = _detections.get_nowait()
            except queue.Empty:
                return
            if request.cancel.is_set():  # its decode ahead was cancelled: its result is not used
                continue
            detector = get_detector(request.name)
            try:
                request.faces = detector.detect(request.image)
            finally:
                close = getattr(detector, "close", None)
                if close is not None:
                    close()
        except Exception as exc:  # noqa: BLE001 - raised on the background thread, which logs it
            if request is None:
                raise
            request.error = exc
        except BaseException:  # Ctrl-C while it detected: the decode ahead stops as cancelled, not as "no face"
            if request is not None:
                request.error = PrefetchCancelled(f"its {request.name} detection was interrupted")
            raise
        finally:
            if request is not None:
                request.done.set()


def _prefetch_next(item_json: dict, context: dict, shared: Path) -> bool:
    """Decode the raw stack of the subject-camera of ``item_json`` (the next one this process will produce, as
    the engine says in ``NEXT_GROUP_KEY``) on a background thread, into the released raw stack's memory, while
    the current group's pairs are produced from its aligned stack: the camera switch then finds it decoded
    (:func:`_stack` takes it) and only warps it. Only when the current raw stack was released and its memory is
    free (``--keep-raw`` keeps it: no prefetch), so the worker holds what it holds at a switch now, one raw and
    one aligned stack (5.2 GB at 1024² → 512²), never a second raw one. The values are those of a decode at the
    switch, bit for bit (the same ``load_stack``). Its ``cancel`` event (set by :func:`drop_prefetch`) is checked
    between frames and between its stages; what it hands over is published once complete, then ``done`` is set.
    Returns whether it started one."""
    item = WorkItem.from_json(item_json)
    args = _stack_args(item, context, shared)
    with _prefetch_lock:
        if _prefetch or (_held and _held[0] == args) or not _raw_memory_free():
            return False
        result: list = []
        cancel, done = _Cancel(), threading.Event()

        def prepare() -> dict | None:
            try:
                decoded = _decode_stack(*args, threads=PREFETCH_THREADS, cancel=cancel)
            except PrefetchCancelled:
                log.info("prefetch of %s/%s cancelled", args[2], args[1])
                return None
            except Exception as exc:  # noqa: BLE001 - the group decodes it again at its switch, and fails there
                log.info("prefetch of %s/%s failed (%s); decoded at the switch instead", args[2], args[1], exc)
                return None
            if cancel.is_set():
                return None
            try:  # its alignment (shared files) from the raw stack
                detector = _OnPairsThread(context.get("detector", "mediapipe"), cancel)
                pre = subject_camera_alignment(item, context, shared, decoded, detector)
                alignment_json = json.dumps(pre["alignment"], sort_keys=True)
            except PrefetchCancelled as exc:  # a cancel (or a Ctrl-C on the pairs' thread), not a failure
                log.info("prefetch of %s/%s cancelled at its alignment (%s)", args[2], args[1], exc)
                return None
            except Exception as exc:  # noqa: BLE001 - the raw stack stays; its group aligns it at the switch
                log.info("prefetch of %s/%s: not aligned ahead (%s)", args[2], args[1], exc)
                return {"raw": decoded}
            if cancel.is_set():
                return None
            try:  # then the warp into the raw stack's own memory
                planes = _warp_in_place(decoded[0], Alignment.from_json(pre["alignment"]))
            except Exception as exc:  # noqa: BLE001 - part of the raw values may be overwritten: nothing handed over
                log.info("prefetch of %s/%s: not warped ahead (%s)", args[2], args[1], exc)
                return None
            if planes is None:
                return {"raw": decoded}
            stack, rig = decoded[0], decoded[1]  # the raw stack's values are gone: only the warped planes go over
            return {"planes": planes, "valid": stack.valid, "size": int(pre["alignment"]["size_px"]), "rig": rig,
                    "alignment": alignment_json}  # fmt: skip

        def decode() -> None:
            try:
                got = prepare()
                if got is not None and not cancel.is_set():
                    result.append(got)  # published complete, or not at all
            finally:
                done.set()

        thread = threading.Thread(target=decode, name=f"olat-prefetch-{args[2]}-{args[1]}", daemon=True)
        _prefetch.update(args=args, thread=thread, result=result, cancel=cancel, done=done)
        thread.start()
    log.info("decoding %s/%s ahead on a background thread", args[2], args[1])
    return True


def _wait_prefetch(why: str) -> tuple | None:
    """Wait for the background decode, if one runs (on its ``done`` event, not a join: a second Ctrl-C interrupts
    the wait; logged at INFO with ``why`` when it has not finished); returns its stack arguments (None without
    one)."""
    done, args = _prefetch.get("done"), _prefetch.get("args")
    if isinstance(done, threading.Event) and not done.is_set():
        log.info("waiting for the background decode of %s/%s: %s", args[2], args[1], why)
        while not done.wait(0.05):
            _serve_detections()  # its detection, asked for while it waits
    return args


def _take_prefetched(args: tuple, alignment_json: str | None = None):
    """What was prepared ahead for ``args`` (waited for), handed over once: without ``alignment_json`` its decoded
    raw stack ``(stack, rig, relighter)`` (:func:`_stack`), with it its aligned planes warped in the raw memory
    (``{"planes", "valid", "size", "rig", ...}``, :func:`_aligned_stack`); None when there is none such for them.
    What was prepared for another subject-camera, or in the other form, is let go (one raw stack at a time)."""
    if not _prefetch:
        return None
    if _prefetch.get("args") != args:
        drop_prefetch()
        return None
    _wait_prefetch("its group is next")
    result = _prefetch.get("result") or [{}]
    if alignment_json is None:
        got = result[0].get("raw")
    else:
        got = result[0] if result[0].get("alignment") == alignment_json else None
    if got is not None or alignment_json is None or "raw" not in result[0]:
        drop_prefetch()  # handed over, or of no use to either
    return got


def _warp_in_place(stack, alignment: Alignment) -> np.ndarray | None:
    """Warp a raw planar stack into the head of its own memory, ``(3, N, S*S)`` (its raw values are lost), the
    same values bit for bit as :func:`_aligned_stack`'s warp into another array: the planes are warped in memory
    order (channel, light), 4 at a time, each group read whole (interleaved) before its results are written, and
    aligned plane k lands before raw plane k's end (S² <= H·W), so no raw plane is written before it is read;
    the bad-frame lights' planes are zeroed last. None when the aligned frame is larger than the raw one, or the
    stack is not one contiguous float32 array."""
    from datagen.olat.reader import OlatStack

    size = alignment.size_px
    n, h, w = stack.n_lights, stack.height, stack.width
    if not isinstance(stack, OlatStack) or size * size > h * w or stack.planes.dtype != np.float32:
        return None
    if not stack.planes.flags.c_contiguous:
        return None
    raw = stack.planes.reshape(3, n, h, w)
    dst = stack.planes.reshape(-1)[: 3 * n * size * size].reshape(3, n, size, size)
    order = [(c, int(i)) for c in range(3) for i in np.flatnonzero(stack.valid)]
    plane_warp(alignment).warp([raw[c, i] for c, i in order], [dst[c, i] for c, i in order])
    for light in np.flatnonzero(~stack.valid):
        dst[:, light] = 0
    return dst.reshape(3, n, size * size)


def drop_prefetch() -> None:
    """Cancel the background decode, if one runs (it stops between frames or stages), wait for it to stop, and
    let its stack go (the run ended before its group, or the next group is another subject-camera)."""
    cancel = _prefetch.get("cancel")
    if isinstance(cancel, threading.Event):
        cancel.set()
    _wait_prefetch("cancelled, it stops at its next frame or stage")
    with _prefetch_lock:
        _prefetch.clear()
        while True:  # a detection it asked for and no longer waits for
            try:
                _detections.get_nowait().done.set()
            except queue.Empty:
                break


def _hold_only(stack_args: tuple) -> None:
    """A worker never holds two decoded stacks at once: moving to another subject-camera releases the cached
    stacks of the last one before the new one is decoded (lru_cache alone would hold both while decoding); the
    new one is then decoded into their memory (:func:`_released`), unless it was decoded ahead into the released
    raw memory (:func:`_prefetch_next`): a stack decoded ahead for another subject-camera is let go first."""
    if _held and _held[0] != stack_args:
        if _prefetch.get("args") not in (None, stack_args):
            drop_prefetch()  # cancelled
        else:
            _wait_prefetch("its group is next")  # done before this group's alignment reads its shared files
        _aligned_stack.cache_clear()
        _stack.cache_clear()
        gc.collect()
    _held[:] = [stack_args]


def release_stacks() -> None:
    """Let go of this process's stacks: the cached raw and aligned ones and the memory kept for the next
    subject-camera (:func:`_released`; 5.2 GB for 331 lights at 1024² → 512²), freed with their last views, and
    the HDRI maps kept for the weights (:func:`_env`, up to 16 float64 maps). ``datagen pairs olat`` calls it at
    the end of the run, so an in-process run (one worker; ``datagen.cli.main`` from a notebook or a test) leaves
    none behind; a pool worker's memory goes with its process. A stack prepared ahead for a group that never ran
    (the run stopped early: Ctrl-C, too many failures) is cancelled, waited for and let go (:func:`drop_prefetch`)."""
    drop_prefetch()
    _aligned_stack.cache_clear()
    _stack.cache_clear()
    _env.cache_clear()
    _memory.clear()
    _held.clear()
    _capture_records.clear()
    gc.collect()


def produce_group(items: Sequence[WorkItem], context: dict, shared: Path) -> Iterator[tuple[int, Callable[[Path], dict]]]:
    """Compute items of one subject-camera (:func:`group_key`) in order; yields ``(position, write)`` per item,
    where ``write(stage)`` encodes its files into ``stage`` and returns what :func:`produce` returns (the engine
    runs the writers on threads while the next items are computed)."""
    from datagen.olat.relight import to_images
    from datagen.olat.weights import light_weights_batch

    keys = {group_key(i) for i in items}
    if len(keys) != 1:
        raise ValueError(f"produce_group needs items of one subject-camera, got {sorted(keys)}")
    keep_raw = bool(context.get("keep_raw"))
    _hold_only(_stack_args(items[0], context, shared))
    pre = subject_camera_alignment(items[0], context, shared)
    aligned, rig, relighter = _aligned_stack(_stack_args(items[0], context, shared),
                                             json.dumps(pre["alignment"], sort_keys=True), keep_raw)  # fmt: skip
    ahead = context.get(NEXT_GROUP_KEY)
    if ahead is not None and not keep_raw:  # the next subject-camera's decode overlaps this one's pairs
        _prefetch_next(ahead, context, shared)
    capture = _capture_records.get((context["olat_root"], items[0].view, items[0].subject))  # how it was read
    raw_stack, _, raw_relighter = _stack_for(items[0], context, shared) if keep_raw else (None, None, None)
    basis = context.get("basis", "nearest")
    weights = np.empty((len(items), aligned.n_lights, 3), np.float64)
    by_hdri: dict[str, list[int]] = {}
    for pos, item in enumerate(items):
        by_hdri.setdefault(item.hdri["hdri_id"], []).append(pos)
    for hdri_id, positions in by_hdri.items():  # one batched weight computation per map
        rotations = np.stack([np.asarray(items[p].hdri["env_to_world"], np.float64).reshape(3, 3) for p in positions])
        weights[positions] = light_weights_batch(
            _env(context["hdri_library"], hdri_id), rig.directions_world, rotations, basis=basis, valid=aligned.valid
        )
    exposures = np.array([float(i.hdri["exposure"]) for i in items], np.float64)
    for start in range(0, len(items), RELIGHT_BATCH):
        _serve_detections()  # the next subject-camera's, when its decode ahead asked for it
        stop = min(len(items), start + RELIGHT_BATCH)
        batch_w, batch_e = weights[start:stop], exposures[start:stop]
        images = to_images(_relight_rows(relighter, batch_w, batch_e), aligned.height, aligned.width)
        raws = None
        if keep_raw:
            raws = to_images(_relight_rows(raw_relighter, batch_w, batch_e), raw_stack.height, raw_stack.width)
        for j, pos in enumerate(range(start, stop)):
            image = np.clip(images[j], 0.0, None)
            raw = None if raws is None else raws[j]
            yield pos, functools.partial(_write_item, image=image, raw=raw, weights=weights[pos], pre=pre, context=context,
                                         capture=capture)


def _write_item(stage: Path, image: np.ndarray, raw: np.ndarray | None, weights: np.ndarray, pre: dict,
                context: dict, capture: dict | None) -> dict:
    shared = Path(pre["folder"])
    files = {"image": "image.png", "albedo": "albedo.png", **{k: SHARED_FILES[k] for k in SHARED_MASKS}}
    write_png(stage / "image.png", image, srgb=True)
    for kind in ("albedo", *SHARED_MASKS):
        link_or_copy(shared / SHARED_FILES[kind], stage / files[kind])
    if context.get("linear"):
        write_exr(stage / "image.exr", image)
        link_or_copy(shared / SHARED_FILES["albedo_exr"], stage / "albedo.exr")
        files.update(image_exr="image.exr", albedo_exr="albedo.exr")
    if raw is not None:
        write_exr(stage / "raw_image.exr", raw)
        files["raw_image"] = "raw_image.exr"
    return {
        "files": files,
        "alignment": np.asarray(pre["alignment"]["raw_to_aligned"]).reshape(-1).tolist(),
        "landmarks": pre["landmarks"],
        "detector": pre["detector"],
        "light_weights": np.asarray(weights).tolist(),  # (N lights, 3) radiance·sr, before exposure
        "olat_capture": capture,
    }
