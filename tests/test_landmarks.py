"""Landmark detector interface, the 468 -> 68 table and the MediaPipe detector on a real portrait."""

from __future__ import annotations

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
