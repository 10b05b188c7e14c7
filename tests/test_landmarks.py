"""Landmark detector interface, the 468 -> 68 table and the MediaPipe detector on a real portrait."""

from __future__ import annotations

import threading
import time
import weakref

import numpy as np
import pytest

from datagen import landmarks


def test_table_is_68_distinct_mesh_vertices():
    t = landmarks.MEDIAPIPE_TO_IBUG68
    assert len(t) == 68 and len(set(t)) == 68
    assert all(0 <= i < 468 for i in t)


def test_mesh_to_ibug68_picks_rows():
    mesh = np.c_[np.arange(468, dtype=float), -np.arange(468, dtype=float)]
    lm = landmarks.mesh_to_ibug68(mesh)
    np.testing.assert_array_equal(lm[:, 0], landmarks.MEDIAPIPE_TO_IBUG68)
    with pytest.raises(ValueError):
        landmarks.mesh_to_ibug68(np.zeros((100, 2)))


def test_to_uint8_rgb_conversions():
    f = np.linspace(0, 1, 12, dtype=np.float32).reshape(2, 2, 3)
    u = landmarks.to_uint8_rgb(f)
    np.testing.assert_array_equal(u, np.round(f * 255).astype(np.uint8))
    assert landmarks.to_uint8_rgb(np.zeros((4, 5), np.uint8)).shape == (4, 5, 3)
    assert landmarks.to_uint8_rgb(np.zeros((4, 5, 4), np.uint8)).shape == (4, 5, 3)
    np.testing.assert_array_equal(landmarks.to_uint8_rgb(np.full((1, 1, 3), 65535, np.uint16)), 255)
    with pytest.raises(ValueError):
        landmarks.to_uint8_rgb(np.full((2, 2, 3), np.nan, np.float32))


def test_registry_plugs_in_another_detector():
    class Fixed:
        name = "fixed-test"

        def __init__(self, offset: float = 0.0) -> None:
            self.offset = offset

        def detect(self, image):
            return [np.full((68, 2), self.offset)]

    landmarks.register_detector("fixed-test", Fixed)
    try:
        det = landmarks.get_detector("fixed-test", offset=3.0)
        assert isinstance(det, landmarks.LandmarkDetector)
        assert det.detect(np.zeros((4, 4, 3)))[0][0, 0] == 3.0
        assert "fixed-test" in landmarks.available_detectors()
    finally:
        landmarks._REGISTRY.pop("fixed-test", None)
    with pytest.raises(ValueError, match="available"):
        landmarks.get_detector("no-such-detector")


@pytest.fixture(scope="module")
def mp_detector():
    pytest.importorskip("mediapipe.python.solutions.face_mesh", reason="needs mediapipe 0.10.21 (legacy face mesh)")
    det = landmarks.get_detector("mediapipe")
    yield det
    det.close()


def test_mediapipe_astronaut_topology(mp_detector):
    from skimage import data

    img = data.astronaut()
    faces = mp_detector.detect(img)
    assert len(faces) == 1
    lm = faces[0]
    assert lm.shape == (68, 2) and lm.dtype == np.float64
    x, y = lm[:, 0], lm[:, 1]
    # iBUG layout: image-left features first; brows above eyes above nose tip above mouth above chin.
    assert x[36] < x[39] < x[42] < x[45]
    assert x[48] < x[51] < x[54] and x[31] < x[33] < x[35]
    assert x[0] < x[8] < x[16] and y[8] == y[0:17].max()
    assert y[17:27].max() < y[36:48].min()
    assert y[36:48].max() < y[30] < y[51] < y[57] < y[8]
    assert np.all(np.diff(x[17:22]) > 0) and np.all(np.diff(x[22:27]) > 0)
    # Face is where the portrait has it (top-centre of the 512x512 image, roughly 100 px wide).
    assert 150 < x.min() and x.max() < 300 and 60 < y.min() and y.max() < 200


def test_mediapipe_float_input_and_no_face(mp_detector):
    from skimage import data

    img = data.astronaut()
    a = mp_detector.detect(img)[0]
    b = mp_detector.detect(img.astype(np.float32) / 255.0)[0]
    np.testing.assert_allclose(a, b, atol=1e-6)
    # Landmarks scale with the image: a 2x upsampled copy gives 2x coordinates (continuous-coordinate convention).
    import cv2

    big = cv2.resize(img, None, fx=2, fy=2, interpolation=cv2.INTER_CUBIC)
    c = mp_detector.detect(big)[0]
    assert np.median(np.abs(c - 2 * a)) < 2.0
    assert mp_detector.detect(np.full((256, 256, 3), 128, np.uint8)) == []


def test_quiet_stderr_on_two_threads_leaves_fd_2_where_it_was():
    """Two threads silencing stderr at once (detectors closed on other threads): the second enters while the first
    is inside and leaves after it; fd 2 must end where it began (unlocked, the second restored the first's temp file)."""
    import os
    import threading
    import time

    from datagen.landmarks import _quiet_stderr

    before = os.fstat(2).st_ino
    a_in, b_tried = threading.Event(), threading.Event()

    def first():
        with _quiet_stderr():
            a_in.set()
            b_tried.wait(2.0)
            time.sleep(0.02)

    def second():
        a_in.wait(2.0)
        b_tried.set()
        with _quiet_stderr():
            time.sleep(0.1)

    threads = [threading.Thread(target=first), threading.Thread(target=second)]
    for t in threads:
        t.start()
    for t in threads:
        t.join(5.0)
    assert os.fstat(2).st_ino == before


# --- the first build of a detector runs off the caller's stack (MediaPipe's import keeps the caller's frames) ---

_kept: list[BaseException] = []  # what a module keeps from its import (MediaPipe's audio_record: sounddevice's error)


def _keep_an_exception() -> None:
    try:
        raise ImportError("an optional module is absent")
    except ImportError as exc:
        _kept.append(exc)  # its traceback's frame, and through f_back every frame on the stack, stay alive


class _Quiet:
    name = "quiet"

    def detect(self, image):
        return []


@pytest.fixture
def registered():
    """Register test detectors by name (and unregister them, with their first-build mark, afterwards)."""
    names: list[str] = []

    def register(name, factory, imports=None):
        landmarks.register_detector(name, factory, imports=imports)
        names.append(name)

    yield register
    for name in names:
        landmarks._REGISTRY.pop(name, None)
        landmarks._IMPORTS.pop(name, None)
        landmarks._first_done.discard(name)
    _kept.clear()


def _caller_holding_a_big_array(build) -> weakref.ref:
    """A caller (a scan import's 8K texture, an OLAT stack) that builds a detector while it holds an array."""
    big = np.ones(1 << 20, np.float32)
    build()
    return weakref.ref(big)


def test_the_first_build_keeps_no_frame_of_the_caller(registered):
    """A factory whose import keeps an exception keeps every frame on the stack with it; ``get_detector``'s first
    build per name runs on a fresh thread, so the caller's array is freed when it returns. Built directly on the
    caller's stack, the same factory keeps the array (the control: the factory does leak)."""
    built_on: list[threading.Thread] = []

    def leaky() -> _Quiet:
        if not _kept:  # the first import only, as a module's
            _keep_an_exception()
        built_on.append(threading.current_thread())
        return _Quiet()

    registered("leaky-test", leaky)
    gone = _caller_holding_a_big_array(lambda: landmarks.get_detector("leaky-test"))
    assert gone() is None
    assert _kept and _kept[0].__traceback__ is not None  # the factory did keep its exception, frames and all
    assert built_on[0] is not threading.main_thread() and built_on[0].daemon
    assert isinstance(landmarks.get_detector("leaky-test"), _Quiet)
    assert built_on[1] is threading.current_thread()  # later builds: on the caller's thread
    _kept.clear()
    assert _caller_holding_a_big_array(leaky)() is not None  # built directly: the caller's array is kept


def test_imports_run_off_the_stack_and_the_detector_here(registered):
    """A detector registered with ``imports`` (MediaPipe's): the first ``get_detector`` runs only the imports on a
    fresh thread, once per process, and builds the detector on the caller's thread; the caller's array is freed."""
    imported_on: list[threading.Thread] = []
    built_on: list[threading.Thread] = []

    def imports() -> None:
        imported_on.append(threading.current_thread())
        _keep_an_exception()

    def factory() -> _Quiet:
        built_on.append(threading.current_thread())
        return _Quiet()

    registered("imports-test", factory, imports=imports)
    assert _caller_holding_a_big_array(lambda: landmarks.get_detector("imports-test"))() is None
    landmarks.get_detector("imports-test")
    assert len(imported_on) == 1 and imported_on[0] is not threading.current_thread()
    assert built_on == [threading.current_thread()] * 2


def test_a_failed_first_build_is_raised_here_without_its_frames_and_tried_again(registered):
    """The factory's error is raised in the caller, its traceback (and its cause's) cut of the thread's frames
    (which would keep whatever they held) but kept as a note; the next call tries again."""
    calls: list[int] = []

    def factory() -> _Quiet:
        calls.append(1)
        if len(calls) == 1:
            try:
                import no_such_module_for_the_test  # noqa: F401
            except ImportError as exc:
                raise ImportError("the test detector needs no_such_module_for_the_test") from exc
        return _Quiet()

    registered("failing-test", factory)
    with pytest.raises(ImportError, match="needs no_such_module") as info:
        landmarks.get_detector("failing-test")
    frames = []
    tb = info.value.__traceback__
    while tb is not None:
        frames.append(tb.tb_frame.f_code.co_name)
        tb = tb.tb_next
    assert "factory" not in frames and "get_detector" in frames
    assert info.value.__cause__ is not None and info.value.__cause__.__traceback__ is None
    assert any("in factory" in note for note in info.value.__notes__)
    assert isinstance(landmarks.get_detector("failing-test"), _Quiet) and len(calls) == 2


def test_concurrent_first_builds_import_once(registered):
    """Two threads asking for a detector for the first time at once: its imports run once, both get a detector."""
    imported: list[int] = []
    go = threading.Barrier(2)

    def imports() -> None:
        imported.append(1)
        time.sleep(0.1)  # the second caller arrives while the first imports

    registered("concurrent-test", _Quiet, imports=imports)
    got: list[object] = []

    def ask() -> None:
        go.wait(5.0)
        got.append(landmarks.get_detector("concurrent-test"))

    threads = [threading.Thread(target=ask) for _ in range(2)]
    for t in threads:
        t.start()
    for t in threads:
        t.join(5.0)
    assert imported == [1] and len(got) == 2 and all(isinstance(d, _Quiet) for d in got)


_FIRST_MEDIAPIPE_IMPORT = """
import gc, sys, weakref
import numpy as np

def caller():
    big = np.ones(1 << 20, np.float32)
    if sys.argv[1] == "detector":
        from datagen.landmarks import get_detector
        get_detector("mediapipe").close()
    elif sys.argv[1] == "direct":
        from datagen.landmarks import MediaPipeDetector
        MediaPipeDetector().close()
    else:
        from datagen.paper_masks import PersonSegmenter
        PersonSegmenter().close()
    assert "mediapipe" in sys.modules
    return weakref.ref(big)

gone = caller()
gc.collect()
# The leak's precondition: mediapipe's audio_record keeps sounddevice's import error, traceback and all (on a
# machine with PortAudio it keeps none, and "freed" would prove nothing).
audio = sys.modules.get("mediapipe.tasks.python.audio.core.audio_record")
kept = getattr(audio, "sd_error", None)
print("no-kept-exception" if kept is None or kept.__traceback__ is None else "kept-exception")
print("freed" if gone() is None else "kept")
"""


@pytest.mark.parametrize("first", ["detector", "direct", "segmenter"])
def test_mediapipes_first_import_keeps_no_frame_of_the_caller(first):
    """The real leak, in a fresh process (mediapipe's first import): a detector (from ``get_detector`` or built
    directly) or person segmenter built while the caller holds an array leaves the array to be freed when the
    caller returns."""
    pytest.importorskip("mediapipe.python.solutions.face_mesh", reason="needs mediapipe 0.10.21 (legacy face mesh)")
    import os
    import subprocess
    import sys
    from pathlib import Path

    root = str(Path(landmarks.__file__).resolve().parents[1])  # the checkout whose datagen is under test
    env = {**os.environ, "PYTHONPATH": os.pathsep.join([root, os.environ.get("PYTHONPATH", "")])}
    out = subprocess.run([sys.executable, "-c", _FIRST_MEDIAPIPE_IMPORT, first], capture_output=True, text=True,
                         env=env, timeout=120)  # fmt: skip
    assert out.returncode == 0, out.stderr[-2000:]
    if "no-kept-exception" in out.stdout.split():
        pytest.skip("mediapipe keeps no import exception here (sounddevice imports): the leak cannot happen")
    assert out.stdout.split()[-2:] == ["kept-exception", "freed"]


def test_cut_tracebacks_walks_cause_context_and_groups():
    """Every exception chained to the raised one (its cause, its context when it has a cause too, the members of
    an exception group) loses its traceback and keeps it as one note; raised again, it still has one note."""

    def raised(exc: BaseException) -> BaseException:
        try:
            raise exc
        except BaseException as caught:
            return caught

    cause, context = raised(OSError("cause")), raised(KeyError("context"))
    members = [raised(ValueError("a")), raised(TypeError("b"))]
    group = raised(ExceptionGroup("group", members))
    context.__context__ = group
    top = raised(RuntimeError("top"))
    top.__cause__, top.__context__ = cause, context
    landmarks._cut_tracebacks(top)
    chained = [top, cause, context, group, *members]
    assert all(e.__traceback__ is None for e in chained)
    assert all(sum(n.startswith("raised on thread") for n in e.__notes__) == 1 for e in chained)

    kept = ValueError("kept by a module and raised on every try")

    def fn() -> None:
        raise kept

    for _ in range(3):
        with pytest.raises(ValueError, match="kept by a module"):
            landmarks.on_fresh_thread(fn)
    assert sum(n.startswith("raised on thread") for n in kept.__notes__) == 1

    def deep() -> None:
        raise RuntimeError("boom in deep")

    # nested: the inner thread's note (deep's frame, where it came from) stays beside the outer thread's
    with pytest.raises(RuntimeError, match="boom in deep") as info:
        landmarks.on_fresh_thread(lambda: landmarks.on_fresh_thread(deep, "inner"), "outer")
    notes = [n for n in info.value.__notes__ if n.startswith("raised on thread")]
    assert [n.splitlines()[0] for n in notes] == ["raised on thread inner-thread:", "raised on thread outer-thread:"]
    assert "in deep" in notes[0] and "in deep" not in notes[1]


def test_a_failed_import_keeps_the_imported_modules_frames_in_its_note(tmp_path, monkeypatch):
    """An ``import`` statement's traceback leaves out importlib's frames, so the imported module's frame is not
    called directly from the importing one: the note still holds the frames of the module that raised (two modules
    deep here), not only the line that imported it."""
    import sys

    (tmp_path / "outer_mod_lm.py").write_text("import deep_mod_lm  # noqa\n")
    (tmp_path / "deep_mod_lm.py").write_text(
        "def broken():\n    raise RuntimeError('deep module failed')\n\nbroken()\n"
    )
    monkeypatch.syspath_prepend(str(tmp_path))
    for name in ("outer_mod_lm", "deep_mod_lm"):
        monkeypatch.delitem(sys.modules, name, raising=False)

    def load() -> None:
        import outer_mod_lm  # noqa: F401

    with pytest.raises(RuntimeError, match="deep module failed") as info:
        landmarks.on_fresh_thread(load)
    note = next(n for n in info.value.__notes__ if n.startswith("raised on thread"))
    assert "deep_mod_lm.py" in note and "in broken" in note and "outer_mod_lm.py" in note
    for name in ("outer_mod_lm", "deep_mod_lm"):
        sys.modules.pop(name, None)


def _run_python(code: str, cwd, timeout_s: float):
    import os
    import subprocess
    import sys
    from pathlib import Path

    root = str(Path(landmarks.__file__).resolve().parents[1])  # the checkout whose datagen is under test
    env = {**os.environ, "PYTHONPATH": os.pathsep.join([str(cwd), root, os.environ.get("PYTHONPATH", "")])}
    return subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, env=env, cwd=cwd,
                          timeout=timeout_s)  # fmt: skip


_CTRL_C_DURING_THE_FIRST_IMPORT = """
import os, signal, sys, threading, time
from datagen import landmarks

class Quiet:
    name = "quiet"
    def detect(self, image):
        return []

def imports():
    with landmarks._quiet_stderr():  # as mediapipe's import: fd 2 is a temp file meanwhile
        time.sleep(1.0)

landmarks.register_detector("slow", Quiet, imports=imports)
threading.Timer(0.2, lambda: os.kill(os.getpid(), signal.SIGINT)).start()
try:
    landmarks.get_detector("slow")
finally:
    sys.stderr.write("after-the-interrupt\\n")
"""


def test_ctrl_c_during_the_first_import_keeps_stderr(tmp_path):
    """Ctrl-C while ``get_detector`` waits for its fresh thread (which has fd 2 redirected): the interrupt's
    traceback and what follows still reach stderr (the thread restores fd 2 before the interrupt propagates)."""
    out = _run_python(_CTRL_C_DURING_THE_FIRST_IMPORT, tmp_path, 20.0)
    assert out.returncode != 0
    assert "after-the-interrupt" in out.stderr and "KeyboardInterrupt" in out.stderr


def test_a_detector_asked_for_at_import_time_is_built(tmp_path):
    """A module that asks for its own detector at import time (the factory imports that module): built on the
    importing thread, where a fresh thread would wait for the module's import lock held by the joining caller."""
    (tmp_path / "plug_at_import.py").write_text(
        "from datagen import landmarks\n"
        "class D:\n"
        "    name = 'd'\n"
        "    def detect(self, image):\n"
        "        return []\n"
        "def factory():\n"
        "    import plug_at_import\n"
        "    return plug_at_import.D()\n"
        "landmarks.register_detector('plug-at-import', factory)\n"
        "DEFAULT = landmarks.get_detector('plug-at-import')\n"
    )
    out = _run_python("import plug_at_import; print(type(plug_at_import.DEFAULT).__name__)", tmp_path, 20.0)
    assert out.returncode == 0, out.stderr[-2000:]
    assert out.stdout.split() == ["D"]


# --- what other threads write on fd 2 while MediaPipe's chatter is captured is not lost ---

_NATIVE_LINES = (
    b"INFO: Created TensorFlow Lite XNNPACK delegate for CPU.\n"
    b"WARNING: All log messages before absl::InitializeLog() is called are written to STDERR\n"
    b"W0000 00:00:1798123335.029618    6104 inference_feedback_manager.cc:114] Feedback manager requires a model "
    b"with a single signature inference. Disabling support for feedback tensors.\n"
)  # what MediaPipe 0.10.21 printed while a face mesh loaded its models (measured)


def test_what_another_thread_writes_on_fd_2_during_a_capture_reaches_stderr_and_the_chatter_does_not(capfd, caplog):
    """Inside :func:`landmarks._quiet_stderr` (fd 2 is a temp file), another thread's logging record, through a
    handler on fd 2 as a process's ``sys.stderr`` (capfd gives ``sys.stderr`` a file of its own), and a progress
    bar's update reach stderr when the capture ends, in their order; MediaPipe's native lines are logged at DEBUG."""
    import logging
    import os

    stream = open(2, "w", buffering=1, closefd=False)  # fd 2 itself, as sys.stderr outside pytest
    handler = logging.StreamHandler(stream)
    handler.setFormatter(logging.Formatter("%(levelname)s %(name)s: %(message)s"))
    other = logging.getLogger("test.another.thread")
    other.addHandler(handler)
    other.propagate = False

    def write() -> None:
        other.warning("a record of another thread")
        os.write(2, b"\r 50%|#####     | 1/2")

    try:
        with caplog.at_level(logging.DEBUG, logger="datagen.landmarks"), landmarks._quiet_stderr():
            os.write(2, _NATIVE_LINES)
            thread = threading.Thread(target=write)
            thread.start()
            thread.join()
    finally:
        other.removeHandler(handler)
        stream.close()
    err = capfd.readouterr().err
    assert err == "WARNING test.another.thread: a record of another thread\n\r 50%|#####     | 1/2"
    chatter = "\n".join(r.getMessage() for r in caplog.records if r.name == "datagen.landmarks")
    assert "XNNPACK" in chatter and "InitializeLog" in chatter and "Feedback manager" in chatter


_RECORDS_DURING_A_DETECTION = """
import json, logging, os, sys, threading
from skimage import data
from mediapipe.python.solution_base import SolutionBase
from datagen import landmarks

logging.basicConfig(level=logging.INFO, format="%(message)s")  # the root's handler: sys.stderr, fd 2
other = logging.getLogger("other")
chatter = []
debug = logging.Handler(logging.DEBUG)
debug.emit = lambda record: chatter.append(record.getMessage())
logging.getLogger("datagen.landmarks").addHandler(debug)
logging.getLogger("datagen.landmarks").setLevel(logging.DEBUG)
logging.getLogger("datagen.landmarks").propagate = False
stderr_inode = os.fstat(2).st_ino
real = SolutionBase.process
captured = []

def process(self, inputs):  # another thread logs while each frame (the warm-up's included) runs
    captured.append(os.fstat(2).st_ino != stderr_inode)
    n = len(captured)
    thread = threading.Thread(target=other.warning, args=(f"another thread, frame {n}",))
    thread.start()
    thread.join()
    return real(self, inputs)

SolutionBase.process = process
det = landmarks.get_detector("mediapipe")
faces = [len(det.detect(data.astronaut())) for _ in range(2)]
det.close()
other.warning("closed")
print(json.dumps({"faces": faces, "captured": captured, "chatter": chatter}))
"""


def test_a_record_logged_on_another_thread_during_a_detection_reaches_stderr(tmp_path):
    """A fresh process (MediaPipe prints some lines once per process) builds the face mesh, detects the portrait
    twice and closes it while another thread logs during each frame: stderr holds exactly those records, in order,
    and none of MediaPipe's lines (logged at DEBUG: the models' loading, the first face's warning). fd 2 is captured
    for the warm-up and the first face only: a detection after it leaves fd 2 alone."""
    import json

    pytest.importorskip("mediapipe.python.solutions.face_mesh", reason="needs mediapipe 0.10.21 (legacy face mesh)")
    out = _run_python(_RECORDS_DURING_A_DETECTION, tmp_path, 120.0)
    assert out.returncode == 0, out.stderr[-2000:]
    report = json.loads(out.stdout.splitlines()[-1])
    assert report["faces"] == [1, 1]
    assert out.stderr.splitlines() == ["another thread, frame 1", "another thread, frame 2", "another thread, frame 3",
                                       "closed"]  # fmt: skip
    assert report["captured"] == [True, True, False]
    chatter = "\n".join(report["chatter"])
    assert "Feedback manager" in chatter and "landmark_projection_calculator" in chatter


# --- one graph shared by threads: its calls are serialised (MediaPipe's graph is not thread-safe) ---

_SHARED_GRAPH_ON_TWO_THREADS = """
import json, threading
import numpy as np
from skimage import data

face = data.astronaut()
if "{kind}" == "detector":
    from datagen import landmarks
    call = landmarks.get_detector("mediapipe").detect  # one face: later detections leave fd 2 alone
    images = [face, np.zeros_like(face)]
else:
    from datagen.paper_masks import person_segmenter
    call = person_segmenter().matte  # one per process (lru_cache): shared by every caller
    images = [face, np.ascontiguousarray(face[::2, ::2])]
serial = [call(im) for im in images]

def diff(a, b):
    a, b = (a, b) if isinstance(a, list) else ([a], [b])
    if len(a) != len(b) or any(x.shape != y.shape for x, y in zip(a, b)):
        return float("inf")
    return max([float(np.abs(x - y).max()) for x, y in zip(a, b)], default=0.0)

diffs, errors = [], []

def run(i):
    for _ in range({calls}):
        try:
            diffs.append(diff(call(images[i]), serial[i]))
        except Exception as exc:
            errors.append(repr(exc))
            return

threads = [threading.Thread(target=run, args=(i,)) for i in range(2)]
for t in threads:
    t.start()
for t in threads:
    t.join()
print(json.dumps({{"calls": len(diffs), "max_diff": max(diffs), "errors": errors[:3]}}))
"""


@pytest.mark.parametrize("kind", ["detector", "segmenter"])
def test_two_threads_on_one_graph_get_what_serial_calls_get(tmp_path, kind):
    """Two threads calling one face mesh (one with the portrait, one with a blank frame) or the process's person
    segmenter (two image sizes) at once get, call by call, what serial calls on the same images got: MediaPipe's
    graph takes one frame at a time (overlapping calls fail with "Packet timestamp mismatch", then crash the
    process). In a fresh process, so that a crash fails this test instead of ending the run."""
    import json

    pytest.importorskip("mediapipe.python.solutions.face_mesh", reason="needs mediapipe 0.10.21 (legacy face mesh)")
    out = _run_python(_SHARED_GRAPH_ON_TWO_THREADS.format(kind=kind, calls=15), tmp_path, 120.0)
    assert out.returncode == 0, out.stderr[-2000:]
    report = json.loads(out.stdout.splitlines()[-1])
    assert report["errors"] == [] and report["calls"] == 30
    assert report["max_diff"] <= 1e-6


_FEEDBACK_LINE = _NATIVE_LINES.splitlines(keepends=True)[2]  # a measured MediaPipe warning


def _captured(capfd, caplog, *writes: bytes) -> tuple[str, str]:
    """What reaches stderr and what is logged at DEBUG when ``writes`` go to fd 2 inside a capture."""
    import logging
    import os

    with caplog.at_level(logging.DEBUG, logger="datagen.landmarks"), landmarks._quiet_stderr():
        for data in writes:
            os.write(2, data)
    chatter = "\n".join(r.getMessage() for r in caplog.records if r.name == "datagen.landmarks")
    return capfd.readouterr().err, chatter


def test_errors_and_other_libraries_lines_reach_stderr(capfd, caplog):
    """Only MediaPipe's measured info/warning lines are chatter: an error line (MediaPipe's own included) and
    another native library's warning or error line (gRPC's fork handler, absl-formatted) reach stderr."""
    error = (b"E0000 00:00:1798126050.891838   21768 calculator_graph.cc:928] INVALID_ARGUMENT: "
             b"CalculatorGraph::Run() failed\n")  # fmt: skip
    grpc = (b"E0000 00:00:1798126051.000001    4242 fork_posix.cc:75] Other threads are currently calling into "
            b"gRPC, skipping fork() handlers\n")  # fmt: skip
    foreign = b"W0000 00:00:1798126051.000002    4242 some_library.cc:12] a warning of another library\n"
    err, chatter = _captured(capfd, caplog, _NATIVE_LINES, error, grpc, foreign)
    assert err == (error + grpc + foreign).decode()
    assert "XNNPACK" in chatter and "InitializeLog" in chatter and "Feedback manager" in chatter


def test_a_partial_line_of_another_thread_before_the_chatter_reaches_stderr_alone(capfd, caplog):
    """A progress bar's update without its newline, with MediaPipe's warning glued after it on one line: the
    update reaches stderr (as written, \\r first), the warning is logged at DEBUG."""
    err, chatter = _captured(capfd, caplog, b"\r 40%|####", _FEEDBACK_LINE, b"\r 50%|#####")
    assert err == "\r 40%|####\r 50%|#####"
    assert chatter == "mediapipe stderr: " + _FEEDBACK_LINE.decode().rstrip("\n")


def test_the_write_back_waits_for_a_non_blocking_stderr():
    """fd 2 a non-blocking pipe whose reader is slow (more than the pipe holds is written back): every byte
    arrives, in order (a write that would block is retried when the pipe has room, not dropped)."""
    import os

    data = bytes(range(256)) * 4096  # 1 MiB, more than a pipe's buffer
    got = bytearray()
    r, w = os.pipe()
    os.set_blocking(w, False)

    def read() -> None:
        time.sleep(0.2)  # the writer finds the pipe full first
        while chunk := os.read(r, 1 << 16):
            got.extend(chunk)

    saved = os.dup(2)
    reader = threading.Thread(target=read)
    reader.start()
    try:
        os.dup2(w, 2)
        landmarks._write_fd2(data)
    finally:
        os.dup2(saved, 2)
        os.close(saved)
        os.close(w)
        reader.join()
        os.close(r)
    assert len(got) == len(data) and bytes(got) == data
