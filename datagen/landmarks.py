"""68-point iBUG face landmarks behind a small detector interface (MediaPipe face mesh by default).

A detector is anything with a ``name`` and ``detect(image) -> list[np.ndarray]``: one (68, 2) float64 array
per face, **largest face first**, in continuous pixel coordinates (docs/conventions.md: the top-left pixel's
centre is (0.5, 0.5)).  ``image`` is (H, W, 3) sRGB, uint8 or float in [0, 1] (grey (H, W) and RGBA are
accepted).  Detectors are registered by name (``register_detector``) so another one (e.g. FAN) can be
plugged in without touching callers: ``get_detector("mediapipe")``.

MediaPipe: the legacy ``mediapipe.solutions.face_mesh`` graph (BlazeFace short-range detector + 468-point
face mesh) whose .tflite models ship inside the ``mediapipe==0.10.21`` wheel, so nothing is downloaded at
run time.  0.10.21 is the newest release that still has it (0.10.30+ removed ``mediapipe.python``).  The
graph is driven through ``SolutionBase`` without ``calculator_params``: mediapipe's option-editing code uses
``FieldDescriptor.label``, removed in protobuf 7 (the install keeps protobuf 4.25, as mediapipe's ``protobuf<5``
asks and plain ``ray`` accepts, see pyproject.toml; so a later protobuf does not break the detector); the
graph's built-in thresholds (0.5) are used.  See docs/alignment.md for the 468 -> 68 table.
"""

from __future__ import annotations

import contextlib
import importlib
import inspect
import logging
import os
import re
import select
import sys
import tempfile
import threading
import time
from collections.abc import Callable
from types import FrameType, ModuleType, TracebackType
from typing import Protocol, Self, runtime_checkable

import numpy as np

log = logging.getLogger(__name__)

# MediaPipe face-mesh vertex for each iBUG-68 point.  This is the table in common use for mapping the mesh to
# the dlib/iBUG layout (it appears e.g. in ByteDance's LatentSync 1.5, Apache-2.0, and many face-mesh tools);
# each entry is the mesh vertex closest to the iBUG definition on MediaPipe's canonical face model.  Image-left
# comes first, as in iBUG: mesh vertex 33 is the outer corner of the image-left eye (iBUG 36), 61 / 291 are the
# mouth corners (iBUG 48 / 54).  Checked by tests/test_landmarks.py (topology on a real portrait).  The outer brow
# points (70 / 300) and the lower lip's points next to the corners (321 / 91) follow the published table of
# PeizhiYan/Mediapipe_2_Dlib_Landmarks (MIT); see docs/alignment.md for how they were checked.
MEDIAPIPE_TO_IBUG68: tuple[int, ...] = (
    # 0-16 jaw contour, image-left ear level to image-right ear level via the chin (152 = iBUG 8)
    162, 234, 93, 58, 172, 136, 149, 148, 152, 377, 378, 365, 397, 288, 323, 454, 389,
    # 17-21 image-left brow (outer -> inner), 22-26 image-right brow (inner -> outer)
    70, 63, 105, 66, 107,
    336, 296, 334, 293, 300,
    # 27-30 nose bridge (top -> tip), 31-35 lower nose (image-left alar -> image-right alar)
    168, 197, 5, 4,
    75, 97, 2, 326, 305,
    # 36-41 image-left eye (outer corner, upper lid x2, inner corner, lower lid x2)
    33, 160, 158, 133, 153, 144,
    # 42-47 image-right eye (inner corner, upper lid x2, outer corner, lower lid x2)
    362, 385, 387, 263, 373, 380,
    # 48-59 outer lip (left corner, upper lip to right corner, lower lip back)
    61, 39, 37, 0, 267, 269, 291, 321, 314, 17, 84, 91,
    # 60-67 inner lip
    78, 82, 13, 312, 308, 317, 14, 87,
)  # fmt: skip
assert len(MEDIAPIPE_TO_IBUG68) == 68


@runtime_checkable
class LandmarkDetector(Protocol):
    """What the alignment code needs from a detector."""

    name: str

    def detect(self, image: np.ndarray) -> list[np.ndarray]:
        """(68, 2) float64 continuous pixel coordinates per face, largest face first; [] when none."""
        ...


def to_uint8_rgb(image: np.ndarray) -> np.ndarray:
    """(H, W, 3) uint8 sRGB from uint8/uint16/float [0, 1] input, grey or RGBA."""
    a = np.asarray(image)
    if a.ndim == 2:
        a = np.repeat(a[..., None], 3, axis=2)
    if a.ndim != 3 or a.shape[2] not in (1, 3, 4):
        raise ValueError(f"expected an (H, W), (H, W, 3) or (H, W, 4) image, got shape {a.shape}")
    if a.shape[2] == 1:
        a = np.repeat(a, 3, axis=2)
    a = a[..., :3]
    if a.dtype == np.uint8:
        return np.ascontiguousarray(a)
    if a.dtype == np.uint16:
        return np.ascontiguousarray((a.astype(np.float64) / 257.0 + 0.5).astype(np.uint8))
    if np.issubdtype(a.dtype, np.floating):
        if not np.all(np.isfinite(a)):
            raise ValueError("image contains NaN or inf")
        return np.ascontiguousarray((np.clip(a, 0.0, 1.0) * 255.0 + 0.5).astype(np.uint8))
    raise ValueError(f"unsupported image dtype {a.dtype}")


def mesh_to_ibug68(mesh_px: np.ndarray) -> np.ndarray:
    """(468+, 2) face-mesh points -> (68, 2) iBUG points."""
    m = np.asarray(mesh_px, np.float64)
    if m.ndim != 2 or m.shape[0] < 468 or m.shape[1] < 2:
        raise ValueError(f"expected (>=468, 2) mesh points, got {m.shape}")
    return m[list(MEDIAPIPE_TO_IBUG68), :2].copy()


def _face_area(lm: np.ndarray) -> float:
    span = lm.max(0) - lm.min(0)
    return float(span[0] * span[1])


def _flush_c_stdio() -> None:
    try:
        import ctypes

        ctypes.CDLL(None).fflush(None)
    except Exception:  # pragma: no cover - non-glibc platforms
        pass


def _flush_python_stderr() -> None:
    try:
        sys.stderr.flush()
    except Exception:  # pragma: no cover - no stderr (a daemon), or closed
        pass


# What MediaPipe 0.10.21's native code writes on fd 2 (measured, docs/alignment.md): absl/glog info and warning
# lines from two of its C++ sources (each model's feedback-manager warning, the face mesh's first-face warning),
# absl's note before its first one, TFLite's delegate line. Captured lines like these are logged at DEBUG; every
# other byte written on fd 2 meanwhile (error lines, MediaPipe's too; other libraries' lines; another thread's
# logging records, warnings, progress bars) is written back to fd 2 when the capture ends.
_NATIVE_CHATTER = re.compile(
    rb"[IW]\d{4} \d\d:\d\d:\d+\.\d+ +\d+ (?:inference_feedback_manager|landmark_projection_calculator)\.cc:\d+\] .*"
    rb"|WARNING: All log messages before absl::InitializeLog\(\) is called are written to STDERR"
    rb"|INFO: Created TensorFlow Lite XNNPACK delegate for CPU\."
)


def _split_captured(data: bytes) -> tuple[bytes, list[str]]:
    """Bytes captured from fd 2 -> (the bytes to write back, in order; the native chatter lines). A line that ends
    with a chatter line (another thread's partial line, a progress bar's update, written just before it) keeps its
    start: only the chatter is taken out."""
    kept: list[bytes] = []
    chatter: list[str] = []
    for line in data.splitlines(keepends=True):
        body = line.rstrip(b"\r\n")
        found = _NATIVE_CHATTER.search(body)
        while found is not None and found.end() != len(body):  # a chatter-like run inside the line: look further
            found = _NATIVE_CHATTER.search(body, found.start() + 1)
        if found is None:
            kept.append(line)
        else:
            kept.append(body[: found.start()])
            chatter.append(found.group().decode("utf-8", "replace"))
    return b"".join(kept), chatter


_WRITE_BACK_WAIT_S = 10.0  # how long the write-back waits for a non-blocking fd 2 that is full (a slow reader)


def _write_fd2(data: bytes) -> None:
    """``data`` written to fd 2, all of it: a non-blocking fd 2 that is full is waited for (up to
    :data:`_WRITE_BACK_WAIT_S` in all), then what is left is dropped with a warning."""
    view = memoryview(data)
    deadline = None
    while view:
        try:
            view = view[os.write(2, view) :]
        except BlockingIOError:
            now = time.monotonic()
            deadline = now + _WRITE_BACK_WAIT_S if deadline is None else deadline
            if now >= deadline:
                log.warning("stderr took no more in %.0f s: %d bytes captured from it dropped", _WRITE_BACK_WAIT_S,
                            len(view))  # fmt: skip
                return
            select.select([], [2], [], deadline - now)
        except OSError:  # pragma: no cover - fd 2 closed
            return


_STDERR_LOCK = threading.RLock()  # fd 2 is process-wide: one redirection at a time (re-entrant: nested on a thread)


@contextlib.contextmanager
def _quiet_stderr():
    """Keep MediaPipe's native chatter off stderr: fd 2 goes to a temp file meanwhile; on the way out, the chatter
    (:data:`_NATIVE_CHATTER`) is logged at DEBUG and everything else captured is written back to fd 2 (fd 2 is
    process-wide: what other threads wrote on it meanwhile, logging records, warnings, progress bars, is not lost;
    it comes after the window, in its own order). Held under a module lock: detectors may be opened or closed on
    other threads, and two overlapping redirections would restore fd 2 to the other's temp file."""
    with _STDERR_LOCK:
        _flush_python_stderr()
        try:
            fd = os.dup(2)
        except OSError:  # pragma: no cover
            yield
            return
        with tempfile.TemporaryFile(mode="w+b") as tmp:
            os.dup2(tmp.fileno(), 2)
            try:
                yield
            finally:
                _flush_python_stderr()
                _flush_c_stdio()
                os.dup2(fd, 2)
                os.close(fd)
                tmp.seek(0)
                others, chatter = _split_captured(tmp.read())
                _write_fd2(others)
                if chatter:
                    log.debug("mediapipe stderr: %s", "\n".join(chatter))


class MediaPipeGraph:
    """One legacy MediaPipe solution graph (``SolutionBase``: the face mesh here, the selfie segmentation in
    datagen/paper_masks.py), built and warmed up with C-level stderr captured (:func:`_quiet_stderr`). Use as a
    context manager or call ``close``; closed also when collected. ``what`` names it in the closed error. Safe to
    share between threads: its calls (and ``close``) run one at a time, under a lock of its own.

    What MediaPipe 0.10.21 prints on fd 2 (measured, docs/alignment.md): nothing while it is imported, built (its
    threads load the models after the build returns, and log then) or closed; TFLite's and absl's lines once per
    process and a ``Feedback manager`` warning per model while each graph loads its models, which the warm-up
    waits for; one ``landmark_projection_calculator`` warning per process at the face mesh's first face; nothing
    on later frames. So fd 2 is captured from the build to the end of the warm-up, and around a frame only where
    asked (``_process(quiet=True)``: the face mesh until its first face); the import stays captured
    (:func:`import_off_stack`: once per process). Only those lines are taken out of what is captured
    (:data:`_NATIVE_CHATTER`, logged at DEBUG); anything else is written back to stderr, the ``MessageFactory
    ... GetPrototype`` traceback that mediapipe's import printed with another protobuf (docs/alignment.md) too."""

    what = "graph"

    def __init__(self, binary_graph_path: str, side_inputs: dict[str, object], outputs: list[str]) -> None:
        from mediapipe.python.solution_base import SolutionBase

        self._graph = None
        # One call at a time on this graph: MediaPipe's graph is not thread-safe (two frames at once fail with
        # "Packet timestamp mismatch", then crash the process). Taken before _STDERR_LOCK, never after it.
        self._lock = threading.Lock()
        with self._lock, _quiet_stderr():
            self._graph = SolutionBase(binary_graph_path=binary_graph_path, side_inputs=side_inputs, outputs=outputs)
            # Warm up inside the same redirect: the graph's threads log (glog/TFLite) while loading the models.
            self._graph.process({"image": np.zeros((64, 64, 3), np.uint8)})

    def _process(self, image: np.ndarray, quiet: bool = False) -> tuple[np.ndarray, object]:
        """``image`` as 8-bit RGB (:func:`to_uint8_rgb`) and the graph's outputs on it; fd 2 captured if ``quiet``.
        Calls from several threads run one at a time (the graph's lock, then fd 2's)."""
        rgb = to_uint8_rgb(image)
        with self._lock:
            if self._graph is None:
                raise RuntimeError(f"{self.what} is closed")
            with _quiet_stderr() if quiet else contextlib.nullcontext():
                return rgb, self._graph.process({"image": rgb})

    def close(self) -> None:
        """Close the graph (waits for a call in progress on another thread); closing again does nothing."""
        with self._lock:
            if self._graph is not None:
                self._graph.close()
                self._graph = None

    def __del__(self) -> None:
        try:
            if getattr(self, "_graph", None) is not None:  # built (a failed __init__ may have no lock)
                self.close()
        except Exception:  # pragma: no cover - interpreter shutdown
            pass

    def __enter__(self) -> Self:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


_FACE_SEEN = threading.Event()  # a face mesh of this process has found a face (and printed its one warning then)


def _import_face_mesh() -> tuple[object, object]:
    """``mediapipe`` and its legacy face-mesh module, imported off the caller's stack (:func:`import_off_stack`),
    so that ``MediaPipeDetector()`` built directly keeps no frame of its caller either."""
    try:
        mediapipe = import_off_stack("mediapipe")
        face_mesh = import_off_stack("mediapipe.python.solutions.face_mesh")
    except ImportError as exc:
        raise ImportError(
            "the MediaPipe detector needs mediapipe 0.10.21 (the last release with the legacy face mesh "
            "and its bundled model): pip install --no-deps mediapipe==0.10.21  (see docs/alignment.md)"
        ) from exc
    return mediapipe, face_mesh


class MediaPipeDetector(MediaPipeGraph):
    """MediaPipe face mesh (static-image mode) mapped to iBUG 68. Use as a context manager or call ``close``."""

    name = "mediapipe"
    what = "detector"

    def __init__(self, max_faces: int = 4) -> None:
        if max_faces < 1:
            raise ValueError(f"max_faces must be >= 1, got {max_faces}")
        mediapipe, face_mesh = _import_face_mesh()
        self.version = getattr(mediapipe, "__version__", "unknown")
        super().__init__(
            face_mesh._BINARYPB_FILE_PATH,
            {"num_faces": int(max_faces), "with_attention": False, "use_prev_landmarks": False},
            ["multi_face_landmarks"],
        )

    def detect(self, image: np.ndarray) -> list[np.ndarray]:
        # MediaPipe warns once per process at the face mesh's first face: frames are captured until one has a face.
        rgb, res = self._process(image, quiet=not _FACE_SEEN.is_set())
        if res.multi_face_landmarks:
            _FACE_SEEN.set()
        h, w = rgb.shape[:2]
        faces = []
        for face in res.multi_face_landmarks or []:
            # MediaPipe normalises by the image size with 0 at the left/top edge: continuous coordinates.
            mesh = np.array([[p.x * w, p.y * h] for p in face.landmark], np.float64)
            faces.append(mesh_to_ibug68(mesh))
        faces.sort(key=_face_area, reverse=True)
        return faces


_REGISTRY: dict[str, Callable[..., LandmarkDetector]] = {}
_IMPORTS: dict[str, Callable[[], object]] = {}  # a detector's module imports, run off the caller's stack first


_NOTE_PREFIX = "raised on thread "


_SUSPENDABLE = inspect.CO_GENERATOR | inspect.CO_COROUTINE | inspect.CO_ASYNC_GENERATOR


def _this_raise(tb: TracebackType) -> int:
    """How many entries of ``tb`` its latest raise made: an exception raised again keeps the traceback of its last
    raise (another thread's, :func:`on_fresh_thread` raising it on its caller's) after the new frames; those entries
    are not called from the one before (a generator's or coroutine's frame, whose caller is not kept, is counted).
    "Called from" looks along the whole chain of callers: an ``import`` statement's traceback leaves out
    importlib's frames, so an imported module's frame is called from the importing one only through them."""
    n = 1
    while tb.tb_next is not None:
        frame = tb.tb_next.tb_frame
        if not _called_from(frame, tb.tb_frame) and not frame.f_code.co_flags & _SUSPENDABLE:
            break
        n, tb = n + 1, tb.tb_next
    return n


def _called_from(frame: FrameType, caller: FrameType) -> bool:
    """Whether ``caller`` is on ``frame``'s chain of callers."""
    f = frame.f_back
    while f is not None:
        if f is caller:
            return True
        f = f.f_back
    return False


def _cut_tracebacks(exc: BaseException) -> BaseException:
    """``exc`` and every exception it chains (each ``__cause__`` and ``__context__``, and the ``exceptions`` of an
    ``ExceptionGroup``) without their tracebacks, which hold the frames they passed through; each keeps its
    formatted traceback (its latest raise's frames, :func:`_this_raise`) as a note. An exception raised again (a
    module that keeps one and raises it on every try) keeps one such note, its latest: a note identical to the new one is dropped, a different one (an
    :func:`on_fresh_thread` inside another: the inner thread's frames, where the error came from) is kept."""
    import traceback

    seen: set[int] = set()
    stack: list[BaseException] = [exc]
    while stack:
        e = stack.pop()
        if id(e) in seen:
            continue
        seen.add(id(e))
        if e.__traceback__ is not None:
            note = (_NOTE_PREFIX + threading.current_thread().name + ":\n"
                    + "".join(traceback.format_tb(e.__traceback__, _this_raise(e.__traceback__))).rstrip())  # fmt: skip
            notes = getattr(e, "__notes__", None)
            if notes:  # the same note again only (raised again); a nested thread's note says where it came from
                notes[:] = [n for n in notes if n != note]
            e.add_note(note)
            e.with_traceback(None)
        stack.extend(x for x in (e.__cause__, e.__context__) if x is not None)
        if isinstance(e, BaseExceptionGroup):
            stack.extend(e.exceptions)
    return exc


def _importing() -> bool:
    """Whether this thread is running a module's import (an importlib bootstrap frame is on its stack): a fresh
    thread that imports the same module would wait for the import lock this thread holds while it joins."""
    f = sys._getframe(1)
    while f is not None:
        if f.f_code.co_filename.startswith("<frozen importlib._bootstrap"):
            return True
        f = f.f_back
    return False


def on_fresh_thread(fn: Callable[[], object], what: str = "fresh") -> object:
    """``fn()`` run on a new thread of its own (a daemon, joined): what it returns, or its exception raised here
    without the frames it passed through (:func:`_cut_tracebacks`). A module that keeps an exception from its
    import (MediaPipe's ``tasks/python/audio/core/audio_record.py`` keeps sounddevice's ``ImportError``) keeps
    the traceback's frames and, through each frame's caller, every frame on the stack at the time, with their
    locals, for the life of the process: imported on the caller's stack, a caller's 8K texture or decoded OLAT
    stack stays alive (docs/scale.md, "A leak found on the way"). A new thread's stack holds none of the
    caller's frames. A daemon: an interrupted join (Ctrl-C, SIGTERM) waits up to 30 s more for it (so that its
    ``finally`` blocks, :func:`_quiet_stderr`'s restoring fd 2, run) and is raised; the shutdown does not wait.

    Called while this thread runs a module's import (``fn`` called at import time), ``fn`` runs here, on the
    caller's stack: a fresh thread that imported a module being imported here would wait for its lock while this
    thread waits for the thread (a hang); the caller's frames are then not cut off."""
    if _importing():
        log.debug("%s: called during an import, run on the caller's thread", what)
        return fn()
    result: list[object] = []
    failure: list[BaseException] = []

    done = threading.Event()

    def run() -> None:
        try:
            result.append(fn())
        except BaseException as exc:  # raised on the caller's thread, cut of this thread's frames
            failure.append(_cut_tracebacks(exc))
        finally:
            done.set()

    thread = threading.Thread(target=run, name=f"{what}-thread", daemon=True)
    thread.start()
    try:
        done.wait()  # not thread.join(): an interrupted join (Python 3.11) marks the thread stopped, and never waits
    except BaseException:  # Ctrl-C: let the thread's finally blocks run (fd 2 restored) before it propagates
        done.wait(timeout=30.0)
        raise
    thread.join()
    if failure:
        exc = failure.pop()
        raise exc
    return result.pop()


def import_off_stack(module: str) -> ModuleType:
    """``importlib.import_module(module)`` under :func:`_quiet_stderr` on a fresh thread (:func:`on_fresh_thread`),
    for code that imports mediapipe outside :func:`get_detector` (``paper_masks.PersonSegmenter``)."""

    def load() -> ModuleType:
        with _quiet_stderr():
            return importlib.import_module(module)

    return on_fresh_thread(load, f"import-{module}")  # type: ignore[return-value]


_first_done: set[str] = set()  # names whose first build (or imports) ran on a fresh thread in this process
_first_locks: dict[str, threading.Lock] = {}
_first_locks_guard = threading.Lock()


def register_detector(
    name: str, factory: Callable[..., LandmarkDetector], imports: Callable[[], object] | None = None
) -> None:
    """Make ``get_detector(name)`` build a detector with ``factory(**kwargs)``. ``imports`` (optional): the
    factory's module imports, run on a fresh thread by the first ``get_detector(name)`` of a process instead of
    the first build (:func:`get_detector`). Pass ``imports`` if an import the factory runs keeps an exception
    (as MediaPipe's does): without it, the kept traceback holds the first build's frames on the fresh thread and,
    among their locals, the detector being built, which then stays alive (never closed) for the process."""
    if not name or not name.replace("-", "").replace("_", "").isalnum():
        raise ValueError(f"bad detector name {name!r}")
    _REGISTRY[name] = factory
    if imports is None:
        _IMPORTS.pop(name, None)
    else:
        _IMPORTS[name] = imports
    _first_done.discard(name)  # a new factory's first build runs off the stack again


def available_detectors() -> tuple[str, ...]:
    return tuple(sorted(_REGISTRY))


def get_detector(name: str = "mediapipe", **kwargs) -> LandmarkDetector:
    """Build the registered detector ``name``. The first build per name in a process runs on a fresh thread
    (:func:`on_fresh_thread`), so that a module import which keeps an exception keeps none of the caller's
    frames (MediaPipe's does: every caller's arrays would stay alive); where the detector was registered with
    ``imports``, only those run there and the detector is built here. Thread-safe: concurrent first calls
    for one name wait for the first; an import or build that fails is raised here, without its frames, and
    tried again by the next call."""
    if name not in _REGISTRY:
        raise ValueError(f"unknown landmark detector {name!r}; available: {', '.join(available_detectors())}")
    factory, imports = _REGISTRY[name], _IMPORTS.get(name)
    det = None
    if name not in _first_done:
        with _first_locks_guard:
            lock = _first_locks.setdefault(name, threading.Lock())
        with lock:
            if name not in _first_done:
                built = on_fresh_thread(imports if imports is not None else lambda: factory(**kwargs),
                                        f"first-{name}-detector")  # fmt: skip
                det = None if imports is not None else built
                _first_done.add(name)
    if det is None:
        det = factory(**kwargs)
    if not isinstance(det, LandmarkDetector):
        raise TypeError(f"detector factory {name!r} returned {type(det).__name__}, which lacks name/detect")
    return det


register_detector("mediapipe", MediaPipeDetector, imports=_import_face_mesh)
