"""68-point iBUG face landmarks behind a small detector interface (MediaPipe face mesh by default).

A detector is anything with a ``name`` and ``detect(image) -> list[np.ndarray]``: one (68, 2) float64 array
per face, **largest face first**, in continuous pixel coordinates (docs/conventions.md: the top-left pixel's
centre is (0.5, 0.5)).  ``image`` is (H, W, 3) sRGB, uint8 or float in [0, 1] (grey (H, W) and RGBA are
accepted).  Detectors are registered by name (``register_detector``) so another one (e.g. FAN) can be
plugged in without touching callers: ``get_detector("mediapipe")``.

MediaPipe: the legacy ``mediapipe.solutions.face_mesh`` graph (BlazeFace short-range detector + 468-point
face mesh) whose .tflite models ship inside the ``mediapipe==0.10.21`` wheel, so nothing is downloaded at
run time.  0.10.21 is the newest release that still has it (0.10.30+ removed ``mediapipe.python``).  The
graph is driven through ``SolutionBase`` without ``calculator_params`` because mediapipe's option-editing
code uses protobuf APIs removed in protobuf >= 5 (this environment has protobuf 7 for Ray); the graph's
built-in thresholds (0.5) are used.  See docs/alignment.md for the 468 -> 68 table.
"""

from __future__ import annotations

import contextlib
import logging
import os
import tempfile
import threading
from collections.abc import Callable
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


_STDERR_LOCK = threading.RLock()  # fd 2 is process-wide: one redirection at a time (re-entrant: nested on a thread)


@contextlib.contextmanager
def _quiet_stderr():
    """Silence C-level stderr (mediapipe prints a harmless protobuf traceback and glog lines at import/init).
    Held under a module lock: detectors may be opened or closed on other threads, and two overlapping redirections
    would restore fd 2 to the other's temp file."""
    with _STDERR_LOCK:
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
                _flush_c_stdio()
                os.dup2(fd, 2)
                os.close(fd)
                tmp.seek(0)
                text = tmp.read().decode("utf-8", "replace").strip()
                if text:
                    log.debug("mediapipe stderr: %s", text)


class MediaPipeGraph:
    """One legacy MediaPipe solution graph (``SolutionBase``: the face mesh here, the selfie segmentation in
    datagen/paper_masks.py), built and warmed up with C-level stderr captured (:func:`_quiet_stderr`). Use as a
    context manager or call ``close``; closed also when collected. ``what`` names it in the closed error."""

    what = "graph"

    def __init__(self, binary_graph_path: str, side_inputs: dict[str, object], outputs: list[str]) -> None:
        from mediapipe.python.solution_base import SolutionBase

        self._graph = None
        with _quiet_stderr():
            self._graph = SolutionBase(binary_graph_path=binary_graph_path, side_inputs=side_inputs, outputs=outputs)
            # Warm up inside the same redirect: the graph's threads log (glog/TFLite) while loading the models.
            self._graph.process({"image": np.zeros((64, 64, 3), np.uint8)})

    def _process(self, image: np.ndarray) -> tuple[np.ndarray, object]:
        """``image`` as 8-bit RGB (:func:`to_uint8_rgb`) and the graph's outputs on it."""
        if self._graph is None:
            raise RuntimeError(f"{self.what} is closed")
        rgb = to_uint8_rgb(image)
        with _quiet_stderr():  # glog warnings on the first frames
            return rgb, self._graph.process({"image": rgb})

    def close(self) -> None:
        if self._graph is not None:
            with _quiet_stderr():
                self._graph.close()
            self._graph = None

    def __del__(self) -> None:
        try:
            self.close()
        except Exception:  # pragma: no cover - interpreter shutdown
            pass

    def __enter__(self) -> Self:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


class MediaPipeDetector(MediaPipeGraph):
    """MediaPipe face mesh (static-image mode) mapped to iBUG 68. Use as a context manager or call ``close``."""

    name = "mediapipe"
    what = "detector"

    def __init__(self, max_faces: int = 4) -> None:
        if max_faces < 1:
            raise ValueError(f"max_faces must be >= 1, got {max_faces}")
        try:
            with _quiet_stderr():
                import mediapipe  # noqa: F401
                from mediapipe.python.solutions import face_mesh
        except ImportError as exc:
            raise ImportError(
                "the MediaPipe detector needs mediapipe 0.10.21 (the last release with the legacy face mesh "
                "and its bundled model): pip install --no-deps mediapipe==0.10.21  (see docs/alignment.md)"
            ) from exc
        self.version = getattr(mediapipe, "__version__", "unknown")
        super().__init__(
            face_mesh._BINARYPB_FILE_PATH,
            {"num_faces": int(max_faces), "with_attention": False, "use_prev_landmarks": False},
            ["multi_face_landmarks"],
        )

    def detect(self, image: np.ndarray) -> list[np.ndarray]:
        rgb, res = self._process(image)
        h, w = rgb.shape[:2]
        faces = []
        for face in res.multi_face_landmarks or []:
            # MediaPipe normalises by the image size with 0 at the left/top edge: continuous coordinates.
            mesh = np.array([[p.x * w, p.y * h] for p in face.landmark], np.float64)
            faces.append(mesh_to_ibug68(mesh))
        faces.sort(key=_face_area, reverse=True)
        return faces


_REGISTRY: dict[str, Callable[..., LandmarkDetector]] = {}


def register_detector(name: str, factory: Callable[..., LandmarkDetector]) -> None:
    """Make ``get_detector(name)`` build a detector with ``factory(**kwargs)``."""
    if not name or not name.replace("-", "").replace("_", "").isalnum():
        raise ValueError(f"bad detector name {name!r}")
    _REGISTRY[name] = factory


def available_detectors() -> tuple[str, ...]:
    return tuple(sorted(_REGISTRY))


def get_detector(name: str = "mediapipe", **kwargs) -> LandmarkDetector:
    """Build the registered detector ``name``."""
    if name not in _REGISTRY:
        raise ValueError(f"unknown landmark detector {name!r}; available: {', '.join(available_detectors())}")
    det = _REGISTRY[name](**kwargs)
    if not isinstance(det, LandmarkDetector):
        raise TypeError(f"detector factory {name!r} returned {type(det).__name__}, which lacks name/detect")
    return det


register_detector("mediapipe", MediaPipeDetector)
