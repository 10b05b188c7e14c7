"""The OLAT pair source: relit = exposure · Σ w_i · OLAT_i read straight from the frame files,
energy-conserving weights, one alignment and albedo per subject-camera, the paper's layout."""

from __future__ import annotations

import json
import math
import os

import numpy as np
import pytest

from datagen.cli import main as datagen_main
from datagen.pairs.manifest import verify
from hdri import sphere
from hdri.library import load_library, load_map
from manifests import read_table
from manifests.imageio import read_exr, read_png, write_exr

pytestmark = [pytest.mark.mitsuba, pytest.mark.slow]


@pytest.fixture(scope="module")
def olat_pairs(builtin_library, tmp_path_factory):
    root = tmp_path_factory.mktemp("olat_pairs")
    assert datagen_main(["-q", "scan", "synth", "--out", str(root / "scans"), "--count", "1", "--seed", "2", "--texture-size", "256"]) == 0
    scan = next((root / "scans").iterdir())
    assert datagen_main(["-q", "olat", "synth", "--out", str(root / "olat"), "--cameras", "1", "--resolution", "160",
                         "--spp", "4", "--scan", str(scan)]) == 0  # fmt: skip
    args = ["-q", "pairs", "olat", "--olat", str(root / "olat"), "--hdri", str(builtin_library), "--out", str(root / "out"),
            "--per-view", "3", "--resolution", "128", "--keep-raw", "--layout", "opendelight", "--no-progress",
            "--eval-subject-fraction", "0"]  # fmt: skip
    assert datagen_main(args) == 0
    return root


def test_relit_image_is_the_weighted_sum_of_the_frame_files(olat_pairs):
    out = olat_pairs / "out"
    per_frame = json.loads((olat_pairs / "olat" / "light_pattern_per_frame.json").read_text())
    rows = read_table(out / "manifest.parquet").to_pylist()
    assert len(rows) == 3
    r = rows[0]
    rec = json.loads((out / "samples" / r["sample_id"] / "record.json").read_text())
    w = np.asarray(rec["light_weights"])
    cam_dir = next((olat_pairs / "olat").glob("Cam*"))
    capture = next(cam_dir.iterdir())
    expected = None
    for frame, light in per_frame:
        if light == 0:
            continue
        img = read_exr(capture / f"{capture.name}.{frame + 1:06d}.exr").astype(np.float64)
        term = img * w[light - 1]
        expected = term if expected is None else expected + term
    expected *= r["exposure"]
    raw = read_exr(out / rec["files"]["raw_image"]["path"])
    np.testing.assert_allclose(raw, expected, rtol=1e-4, atol=1e-6 * float(expected.max()))


def test_weights_conserve_the_maps_energy(olat_pairs, builtin_library):
    out = olat_pairs / "out"
    paths = {e.hdri_id: e.path for e in load_library(builtin_library)}
    for r in read_table(out / "manifest.parquet").to_pylist():
        rec = json.loads((out / "samples" / r["sample_id"] / "record.json").read_text())
        env = load_map(paths[r["hdri_id"]]).astype(np.float64)
        h, w = env.shape[:2]
        power = (env * sphere.pixel_solid_angles(h, w)[:, None, None]).sum(axis=(0, 1))
        np.testing.assert_allclose(np.asarray(rec["light_weights"]).sum(axis=0), power, rtol=1e-6)


def test_one_alignment_and_albedo_per_subject_camera(olat_pairs):
    out = olat_pairs / "out"
    rows = read_table(out / "manifest.parquet").to_pylist()
    assert len({tuple(r["alignment"]) for r in rows}) == 1
    assert len({r["albedo_sha256"] for r in rows}) == 1 and len({r["mask_sha256"] for r in rows}) == 1
    assert len({r["image_sha256"] for r in rows}) == 3
    lm = np.asarray(rows[0]["landmarks"]).reshape(68, 2)
    eyes = np.stack([lm[36:42].mean(0), lm[42:48].mean(0)])
    mouth = lm[[48, 54]].mean(0)
    assert eyes[:, 1].max() < mouth[1] and eyes[0, 0] < eyes[1, 0]  # an upright face after alignment
    mask = read_png(out / rows[0]["mask_path"])
    assert 0.05 < mask.mean() < 0.8
    # the mask excludes the eyes: sample at the aligned eye centres
    for x, y in eyes:
        assert mask[int(y), int(x)] == 0.0
    assert verify(out) == []


def test_faceolat_training_layout(olat_pairs):
    layout = olat_pairs / "out" / "opendelight" / "train"
    rows = read_table(olat_pairs / "out" / "manifest.parquet").to_pylist()
    sub, cam = rows[0]["subject"], rows[0]["view"]
    assert sorted(p.name for p in (layout / "align_image" / sub / cam).iterdir()) == ["000.png", "001.png", "002.png"]
    assert (layout / "align_diffuse" / f"{sub}_{cam}.png").read_bytes() == (olat_pairs / "out" / rows[0]["albedo_path"]).read_bytes()
    assert math.isfinite(rows[0]["exposure"])
    # align_mask_face holds the paper's face-region convention (face_mask: eyes and lips inside), not our skin mask
    face = read_png(layout / "align_mask_face" / f"{sub}_{cam}.png")[..., 0]
    np.testing.assert_array_equal(face, read_png(olat_pairs / "out" / rows[0]["face_mask_path"]))
    skin = read_png(olat_pairs / "out" / rows[0]["mask_path"])
    lm = np.asarray(rows[0]["landmarks"]).reshape(68, 2)
    for pt in (lm[36:42].mean(0), lm[42:48].mean(0), lm[48:60].mean(0)):
        assert face[int(pt[1]), int(pt[0])] > 0.5 and skin[int(pt[1]), int(pt[0])] < 0.5
    assert ((face > 0.5) & (skin > 0.5)).sum() > 0.6 * (skin > 0.5).sum()


def _soft_widths(mask: np.ndarray) -> list[int]:
    """Per row, for each crossing of 0.5: how many of the 9 pixels around it are strictly between 0 and 1."""
    widths = []
    for row in mask:
        for i in np.nonzero(np.diff((row > 0.5).astype(int)))[0]:
            window = row[max(i - 4, 0) : i + 5]
            widths.append(int(((window > 0.01) & (window < 0.99)).sum()))
    return widths


def test_faceolat_masks_are_soft_rgb_files_like_the_papers(olat_pairs, shared_fixtures):
    from test_paper_layout import png_header

    layout = olat_pairs / "out" / "opendelight" / "train"
    rows = read_table(olat_pairs / "out" / "manifest.parquet").to_pylist()
    stem = f"{rows[0]['subject']}_{rows[0]['view']}.png"
    real = shared_fixtures / "faceolat_example" / "train"
    real_stem = sorted(p.name for p in (real / "align_mask").iterdir())[0]
    for folder in ("align_diffuse", "align_mask", "align_mask_face"):
        assert png_header(layout / folder / stem)[2:] == png_header(real / folder / real_stem)[2:] == (8, 2)
    face = read_png(layout / "align_mask_face" / stem)
    head = read_png(layout / "align_mask" / stem)
    assert face.shape == head.shape == (128, 128, 3)
    assert np.array_equal(face[..., 0], face[..., 2]) and np.array_equal(head[..., 0], head[..., 1])
    face, head = face[..., 0], head[..., 0]
    real_face, real_head = read_png(real / "align_mask_face" / real_stem)[..., 0], read_png(real / "align_mask" / real_stem)[..., 0]
    # the paper's face mask lies inside its whole-head matte, and so does ours; the head matte covers more
    # (ours up to the head matte's soft edge and the dark pupils, which a luminance matte leaves out and the face
    # region keeps in)
    inside = (face <= head + 2 / 255).mean()
    assert (real_face <= real_head + 2 / 255).mean() > 0.999 and inside > 0.99, inside
    assert head.mean() > face.mean() > 0.02 and real_head.mean() > real_face.mean()
    # soft at the silhouette like the paper's: the widest soft crossings (90th percentile, in pixels) are soft, and
    # no wider than the paper's scaled to 128 px plus the two pixels that sampling any Gaussian edge at 128 px
    # leaves soft (the face region has few hard interior crossings: its eyes and lips are inside)
    ours = np.percentile(_soft_widths(face), 90)
    theirs = np.percentile(_soft_widths(real_face), 90)
    assert theirs >= 3 and 1 <= ours <= theirs * 128 / 512 + 2, (ours, theirs)


def test_grouping_does_not_change_the_bytes(olat_pairs, builtin_library, monkeypatch, tmp_path):
    """The fixture ran its three items as one group (one stack decode, one relight of three rows); the same
    command with one item per call (a one-row relight, padded) must give byte-identical files."""
    import datagen.pairs.engine as engine

    monkeypatch.setattr(engine, "GROUP_MAX_ITEMS", 1)
    args = ["-q", "pairs", "olat", "--olat", str(olat_pairs / "olat"), "--hdri", str(builtin_library), "--out",
            str(tmp_path / "single"), "--per-view", "3", "--resolution", "128", "--keep-raw", "--layout",
            "opendelight", "--no-progress", "--eval-subject-fraction", "0"]  # fmt: skip
    assert datagen_main(args) == 0
    grouped = read_table(olat_pairs / "out" / "manifest.parquet").to_pylist()
    single = read_table(tmp_path / "single" / "manifest.parquet").to_pylist()
    keys = [k for k in grouped[0] if k.endswith("_sha256")]
    assert {"image_sha256", "albedo_sha256", "mask_sha256", "raw_image_sha256"} <= set(keys)
    assert [[r[k] for k in keys] for r in grouped] == [[r[k] for k in keys] for r in single]
    # albedo and mask are encoded once per subject-camera and linked into every sample
    out = olat_pairs / "out"
    assert os.path.samefile(out / grouped[0]["albedo_path"], out / grouped[1]["albedo_path"])
    assert os.path.samefile(out / grouped[0]["mask_path"], out / grouped[2]["mask_path"])


def test_relit_in_the_aligned_frame_equals_the_aligned_raw_relight(olat_pairs):
    """Pairs are relit from the stack warped once into the aligned frame; the warp is linear, so the image
    equals the raw relit frame (itself checked against the frame files above) aligned afterwards."""
    from datagen.align import Alignment, align_image
    from manifests.imageio import srgb_encode

    out = olat_pairs / "out"
    for r in read_table(out / "manifest.parquet").to_pylist():
        rec = json.loads((out / "samples" / r["sample_id"] / "record.json").read_text())
        raw = read_exr(out / rec["files"]["raw_image"]["path"])
        shared = next((out / "shared" / "olat").iterdir())
        alignment = Alignment.from_json(json.loads((shared / "alignment.json").read_text())["alignment"])
        expected = np.round(np.clip(srgb_encode(np.clip(align_image(raw, alignment), 0, None)), 0, 1) * 255)
        got = np.round(read_png(out / r["image_path"]) * 255)
        assert got.shape == expected.shape
        assert np.abs(got - expected).max() <= 1  # one 8-bit level: float rounding at a quantisation edge
        assert (got != expected).mean() < 0.01


def test_the_next_stacks_are_decoded_into_the_released_ones_memory(olat_pairs):
    """A worker moving to the next subject-camera decodes its raw stack and warps its aligned stack into the
    memory of the last ones once nothing views them (no page faults, no zeroing): the same values bit for bit as
    into new zeros, whatever the memory held (poisoned with NaN here), bad-frame lights zero; while a view of
    the old stack is alive, its memory is left alone."""
    from datagen.align import Alignment
    from datagen.olat.reader import load_stack, open_capture
    from datagen.pairs.sources import olat as source

    root = str(olat_pairs / "olat")
    shared = next((olat_pairs / "out" / "shared" / "olat").iterdir())
    alignment_json = json.dumps(json.loads((shared / "alignment.json").read_text())["alignment"], sort_keys=True)
    subject = next(p.name for p in (olat_pairs / "olat" / "Cam00").iterdir() if p.is_dir())
    capture = open_capture(root, "Cam00", subject)
    bad = (int(capture.lights.frame_of_light()[2]),)
    args = (root, "Cam00", subject, None, bad, 1)

    def release():
        source._aligned_stack.cache_clear()
        source._stack.cache_clear()

    release()
    source._memory.clear()
    first = source._aligned_stack(args, alignment_json, False)[0]  # new memory for both, the raw released
    want_aligned = first.planes.copy()
    want_raw = load_stack(capture, bad, progress=False).planes  # new zeros
    del first
    release()
    memory = {kind: source._memory[kind].ctypes.data for kind in ("raw", "aligned")}  # no reference kept here
    source._memory["raw"][...] = np.nan
    source._memory["aligned"][...] = np.nan
    raw = source._stack(*args)[0]
    assert raw.planes.ctypes.data == memory["raw"]
    np.testing.assert_array_equal(raw.planes.view(np.uint32), want_raw.view(np.uint32))
    assert not raw.planes[:, 2].any()  # the bad frame's light: zero, not the NaN left in the memory
    del raw
    aligned = source._aligned_stack(args, alignment_json, False)[0]
    assert aligned.planes.ctypes.data == memory["aligned"]
    np.testing.assert_array_equal(aligned.planes.view(np.uint32), want_aligned.view(np.uint32))
    assert not aligned.planes[:, 2].any()
    assert Alignment.from_json(json.loads(alignment_json)).size_px ** 2 == aligned.planes.shape[2]

    held = aligned.planes[:, 0].copy(), aligned.planes[:, 0]  # a view of the old aligned stack stays alive
    del aligned
    release()
    again = source._aligned_stack(args, alignment_json, False)[0]
    assert not np.shares_memory(again.planes, held[1])
    np.testing.assert_array_equal(held[1], held[0])  # left alone
    np.testing.assert_array_equal(again.planes.view(np.uint32), want_aligned.view(np.uint32))
    release()


def test_a_spilled_stack_lets_the_last_in_memory_one_go(olat_pairs, tmp_path):
    """A stack over ``max_memory_gb`` is spilled: the memory kept from an earlier in-memory raw stack is let go
    (else it stays resident beside the spill, what the bound is there to prevent); the aligned one is kept."""
    import weakref

    from datagen.olat.relight import SpilledStack
    from datagen.pairs.sources import olat as source

    root = str(olat_pairs / "olat")
    subject = next(p.name for p in (olat_pairs / "olat" / "Cam00").iterdir() if p.is_dir())
    source._aligned_stack.cache_clear()
    source._stack.cache_clear()
    old_raw, old_aligned = np.zeros(10**6, np.float32), np.zeros(10, np.float32)
    source._memory.update(raw=old_raw, aligned=old_aligned)
    gone = weakref.ref(old_raw)
    del old_raw
    try:
        stack = source._stack(root, "Cam00", subject, None, (), 1, "{}", 1e-6, str(tmp_path))[0]
        assert isinstance(stack, SpilledStack)
        assert "raw" not in source._memory and gone() is None
        assert source._memory["aligned"] is old_aligned
    finally:
        source._stack.cache_clear()
        source._memory.clear()


def test_an_in_process_run_leaves_no_stack_behind(olat_pairs, builtin_library, tmp_path):
    """``datagen pairs olat`` in-process (one worker; ``datagen.cli.main`` from a notebook or a test) lets go of
    its stacks at the end of the run: no cached raw or aligned stack, no memory kept for a next one."""
    from datagen.pairs.sources import olat as source

    args = ["-q", "pairs", "olat", "--olat", str(olat_pairs / "olat"), "--hdri", str(builtin_library), "--out",
            str(tmp_path / "out"), "--per-view", "1", "--resolution", "64", "--no-progress", "--workers", "1",
            "--eval-subject-fraction", "0"]  # fmt: skip
    assert datagen_main(args) == 0
    assert source._memory == {}
    assert source._stack.cache_info().currsize == 0 and source._aligned_stack.cache_info().currsize == 0
    assert source._env.cache_info().currsize == 0  # the HDRI maps of its weights: let go (cache_clear zeroes the counts)


def test_release_stacks_lets_the_hdri_maps_go(monkeypatch):
    """The float64 HDRI maps kept for the weights (``_env``, up to 16) are freed by ``release_stacks``, not kept
    for the life of the process."""
    import weakref

    from datagen.pairs.sources import olat as source

    monkeypatch.setattr(source, "resolve_hdri_path", lambda library, hdri_id: f"{library}/{hdri_id}.exr")
    monkeypatch.setattr(source, "load_map", lambda path: np.full((8, 16, 3), len(path), np.float32))
    source._env.cache_clear()
    env = source._env("lib", "sky")
    assert env.dtype == np.float64 and source._env("lib", "sky") is env  # cached
    gone = weakref.ref(env)
    del env
    source.release_stacks()
    assert gone() is None and source._env.cache_info().currsize == 0


def test_the_next_camera_is_decoded_ahead_into_the_released_memory(olat_pairs, builtin_library, tmp_path, monkeypatch):
    """One worker, two subject-cameras: the second one's raw stack is decoded, aligned and warped (in its own
    memory) on a background thread while the first one's pairs are produced (the engine names the next group,
    ``engine.next_group_hints``), into the first one's released raw memory, so the run allocates one raw stack;
    every file is the same bytes as in a run whose warp ahead failed half-way (nothing of it is used: the switch
    decodes and warps it again), and the first camera's as in the module's run of it alone (nothing decoded ahead)
    (the second camera: the first one's frames mirrored, so a stack in the wrong place would show)."""
    import threading

    import datagen.landmarks as landmarks
    import datagen.olat.reader as reader
    from datagen.pairs.sources import olat as source

    src, root = olat_pairs / "olat", tmp_path / "olat2"
    root.mkdir()
    for entry in src.iterdir():
        (root / entry.name).symlink_to(entry)
    for capture in (p for p in (src / "Cam00").iterdir() if p.is_dir()):
        for frame in capture.glob("*.exr"):
            write_exr(root / "Cam01" / capture.name / frame.name, np.ascontiguousarray(read_exr(frame)[:, ::-1]))
    decodes: list[tuple[str, str, bool]] = []
    warped_ahead: list[str] = []
    detected_on: list[str] = []  # MediaPipe captures fd 2 (process-wide) while it detects: never in the background
    load_stack, warp_in_place, get_detector = reader.load_stack, source._warp_in_place, landmarks.get_detector

    def recorded(capture, *a, **k):
        decodes.append((capture.camera, threading.current_thread().name, k.get("out") is None))
        return load_stack(capture, *a, **k)

    def in_place(stack, alignment):
        warped_ahead.append(threading.current_thread().name)
        return warp_in_place(stack, alignment)

    def detector(*a, **k):
        detected_on.append(threading.current_thread().name)
        return get_detector(*a, **k)

    monkeypatch.setattr(reader, "load_stack", recorded)
    monkeypatch.setattr(source, "_warp_in_place", in_place)
    monkeypatch.setattr(landmarks, "get_detector", detector)

    def run(out):
        args = ["-q", "pairs", "olat", "--olat", str(root), "--hdri", str(builtin_library), "--out", str(out),
                "--per-view", "3", "--resolution", "128", "--no-progress", "--workers", "1",
                "--eval-subject-fraction", "0"]  # fmt: skip
        assert datagen_main(args) == 0
        rows = read_table(out / "manifest.parquet").to_pylist()
        return {r["sample_id"]: {k: v for k, v in r.items() if k.endswith("_sha256")} for r in rows}

    ahead = run(tmp_path / "ahead")
    assert [(cam, name.startswith("olat-prefetch"), new) for cam, name, new in decodes] == [
        ("Cam00", False, True), ("Cam01", True, False)]  # fmt: skip
    assert [name.startswith("olat-prefetch") for name in warped_ahead] == [True]  # aligned and warped ahead too
    assert detected_on == [threading.current_thread().name] * 2  # Cam01's too, asked for by its decode ahead
    assert source._prefetch == {} and source._memory == {}
    assert len(ahead) == 6 and len({row["image_sha256"] for row in ahead.values()}) == 6
    # Cam00 as in a run with nothing decoded ahead: the module's run of Cam00 alone (no next group), same bytes
    alone = {r["sample_id"]: r for r in read_table(olat_pairs / "out" / "manifest.parquet").to_pylist()}
    cam00 = {k: {n: v for n, v in row.items() if v is not None} for k, row in ahead.items() if "-Cam00-" in k}
    assert len(cam00) == 3 and cam00 == {k: {n: alone[k][n] for n in row} for k, row in cam00.items()}
    decodes.clear(), warped_ahead.clear(), detected_on.clear()

    failed_on: list[str] = []

    def fails_midway(stack, alignment):  # a warp that overwrote part of the raw stack, then failed
        failed_on.append(threading.current_thread().name)
        stack.planes[:, : stack.n_lights // 2] = np.nan
        raise RuntimeError("warp failed")

    monkeypatch.setattr(source, "_warp_in_place", fails_midway)
    # Cam01 decoded and warped at the switch (nothing of the failed decode ahead handed over): the same bytes
    assert run(tmp_path / "failed_ahead") == ahead
    assert [name.startswith("olat-prefetch") for name in failed_on] == [True]  # the warp ahead ran, and failed
    assert [(cam, name.startswith("olat-prefetch"), new) for cam, name, new in decodes] == [
        ("Cam00", False, True), ("Cam01", True, False), ("Cam01", False, False)]  # fmt: skip


def test_drop_prefetch_cancels_the_decode_ahead_between_frames(monkeypatch, caplog):
    """``drop_prefetch`` (an early stop, Ctrl-C; another subject-camera next) cancels the background decode: it
    stops at its next frame instead of decoding the whole stack, says at INFO why it waits, and publishes
    nothing (what a cancelled decode read is never handed over)."""
    import logging
    import threading

    from datagen.pairs.sources import olat as source

    n_frames, reached = 400, threading.Event()

    def on_read(reads: list[int]) -> None:
        if len(reads) == 3:
            reached.set()
        threading.Event().wait(0.005)  # a frame's decode

    reads = _fake_olat(monkeypatch, n_frames, on_read)
    result = _start_fake_prefetch(monkeypatch)
    assert reached.wait(30)
    with caplog.at_level(logging.INFO, logger=source.log.name):
        source.drop_prefetch()
    assert len(reads) < n_frames // 2  # stopped between frames, not after the whole stack
    assert result == [] and source._prefetch == {}
    assert any("waiting for the background decode of S1/Cam00" in r.getMessage() for r in caplog.records)
    source.release_stacks()


def test_the_decode_aheads_detection_runs_on_the_pairs_thread(monkeypatch):
    """The decode ahead's face detection (MediaPipe captures fd 2, process-wide, while it detects) is run by the
    thread that serves it, the pairs' thread, and its landmarks go back to the background thread; a cancelled
    decode ahead stops waiting for one."""
    import threading

    import datagen.landmarks as landmarks
    from datagen.pairs.sources import olat as source

    ran_on: list[str] = []
    faces = [np.arange(136, dtype=np.float64).reshape(68, 2)]

    class Detector:
        name = "fake"

        def detect(self, image):
            ran_on.append(threading.current_thread().name)
            return [f + image.mean() for f in faces]

    monkeypatch.setattr(landmarks, "get_detector", lambda name: Detector())
    got: list = []
    image = np.full((8, 8, 3), 2.0)
    thread = threading.Thread(target=lambda: got.append(source._OnPairsThread("fake", source._Cancel()).detect(image)))
    thread.start()
    while thread.is_alive():
        source._serve_detections()
        thread.join(0.01)
    assert ran_on == [threading.current_thread().name]
    np.testing.assert_array_equal(got[0][0], faces[0] + 2.0)

    cancel, failed = source._Cancel(), []

    def cancelled() -> None:
        try:
            source._OnPairsThread("fake", cancel).detect(image)
        except source.PrefetchCancelled as exc:
            failed.append(exc)

    thread = threading.Thread(target=cancelled)
    thread.start()
    cancel.set()
    thread.join(30)
    assert len(failed) == 1 and ran_on == [threading.current_thread().name]  # not detected for it
    source.drop_prefetch()  # lets its unserved request go
    source._serve_detections()
    assert ran_on == [threading.current_thread().name]


def test_a_served_detection_is_done_and_its_error_leaves_no_cycle(monkeypatch):
    """review18 of edge21: a request taken from the queue is always done, also when its decode ahead was cancelled
    before it was served (a cancel event that does not wake it, as a plain Event); and the error a detection raised
    goes back to the decode ahead without a reference cycle (request -> error -> traceback -> the frame holding the
    request, and with it the raw stack it was asked for), so it is freed at once, not at the next gc."""
    import gc
    import threading
    import weakref

    import datagen.landmarks as landmarks
    from datagen.pairs.sources import olat as source

    class NoFace(ValueError):  # a Python subclass: weak references to it can be taken
        pass

    class Failing:
        name = "fake"

        def detect(self, image):
            raise NoFace("no face")

    monkeypatch.setattr(landmarks, "get_detector", lambda name: Failing())
    image = np.zeros((8, 8, 3))
    cancelled = threading.Event()
    cancelled.set()
    request = source._Detection("fake", image, cancelled)
    source._detections.put(request)
    source._serve_detections()
    assert request.done.is_set() and request.faces is None and request.error is None

    caught: list = []

    def ask() -> None:
        try:
            source._OnPairsThread("fake", source._Cancel()).detect(image)
        except NoFace as exc:
            caught.append(weakref.ref(exc))

    gc.disable()
    try:
        thread = threading.Thread(target=ask)
        thread.start()
        while thread.is_alive():
            source._serve_detections()
            thread.join(0.01)
        assert len(caught) == 1 and caught[0]() is None  # freed by its reference count alone
    finally:
        gc.enable()


def test_a_stack_warped_in_its_own_memory_equals_the_warp_into_another(olat_pairs):
    """``_warp_in_place`` (the warp of a stack decoded ahead, into the head of its own memory, planes in memory
    order) gives the aligned stack of ``_aligned_stack`` (into other memory, light by light) bit for bit, a
    bad-frame light zero."""
    from datagen.align import Alignment
    from datagen.olat.reader import open_capture
    from datagen.pairs.sources import olat as source

    root = str(olat_pairs / "olat")
    shared = next((olat_pairs / "out" / "shared" / "olat").iterdir())
    alignment = json.loads((shared / "alignment.json").read_text())["alignment"]
    subject = next(p.name for p in (olat_pairs / "olat" / "Cam00").iterdir() if p.is_dir())
    bad = (int(open_capture(root, "Cam00", subject).lights.frame_of_light()[4]),)
    args = (root, "Cam00", subject, None, bad, 1)
    source.release_stacks()
    want = source._aligned_stack(args, json.dumps(alignment, sort_keys=True), False)[0].planes.copy()
    source.release_stacks()
    stack = source._decode_stack(*args)[0]
    memory = stack.planes.ctypes.data
    got = source._warp_in_place(stack, Alignment.from_json(alignment))
    assert got.ctypes.data == memory and got.shape == want.shape
    np.testing.assert_array_equal(got.view(np.uint32), want.view(np.uint32))
    assert not got[:, 4].any() and want[:, 0].any()
    source.release_stacks()


def _fake_olat(monkeypatch, n_frames: int, on_read=None):
    """``open_capture`` returning an in-memory capture of ``n_frames`` 4x4 frames (frame k's pixels = k); each read
    is appended to the returned list and ``on_read(reads)`` is called after it. The stack arguments for it."""
    import datagen.olat.reader as reader

    reads: list[int] = []
    dirs = np.random.default_rng(0).normal(size=(n_frames, 3))

    class Lights:
        n_lights = n_frames
        positions_mm = 1000.0 * dirs / np.linalg.norm(dirs, axis=1, keepdims=True)

        def frame_of_light(self):
            return np.arange(n_frames)

    class Capture:
        camera, folder, lights = "Cam00", "fake", Lights()

        def check(self, bad):
            pass

        def image_size(self, bad):
            return 4, 4

        def record(self):
            return {}

        def _read(self, frame):
            reads.append(int(frame))
            if on_read is not None:
                on_read(reads)
            return np.full((3, 4, 4), float(frame), np.float32)

        def read_planes(self, frame, downsample=1, out=None):
            planes = self._read(frame)
            if out is None:
                return planes
            out[...] = planes
            return out

        def read(self, frame, downsample=1):
            return np.moveaxis(self._read(frame), 0, -1)

        def iter_olat(self, bad_frames=(), downsample=1):
            for light, frame in enumerate(self.lights.frame_of_light()):
                yield light, self.read(int(frame), downsample)

    monkeypatch.setattr(reader, "open_capture", lambda *a, **k: Capture())
    return reads


def _start_fake_prefetch(monkeypatch) -> list:
    """Start a decode ahead of the capture ``open_capture`` gives (:func:`_fake_olat`), whatever the process holds;
    returns its result list."""
    import types

    from datagen.pairs.sources import olat as source

    args = ("root", "Cam00", "S1", None, (), 1, "{}", 8.0, None)
    monkeypatch.setattr(source, "WorkItem", types.SimpleNamespace(from_json=lambda j: j))
    monkeypatch.setattr(source, "_stack_args", lambda item, context, shared: args)
    monkeypatch.setattr(source, "_raw_memory_free", lambda: True)
    source.release_stacks()
    assert source._prefetch_next({}, {}, None)
    return source._prefetch["result"]


def _prefetch_with_detection(monkeypatch, detect):
    """A decode ahead of a fake 8-frame capture whose alignment asks its detector for the faces (as
    ``subject_camera_alignment`` does, through ``detect_and_align``: no face, a ValueError); ``detect`` is the
    pairs thread's detector. Returns the decode ahead's result list once its detection is queued."""
    import datagen.landmarks as landmarks
    from datagen.align import detect_and_align
    from datagen.pairs.sources import olat as source

    class Detector:
        name = "fake"

        def detect(self, image):
            return detect(image)

    def alignment(item, context, shared, decoded, detector):
        if detect_and_align(np.full((32, 32, 3), 0.5), detector, 32, 1.0) is None:
            raise ValueError("no face found by fake")
        raise AssertionError("not reached: the fake detector finds no face")

    _fake_olat(monkeypatch, 8)
    monkeypatch.setattr(landmarks, "get_detector", lambda name: Detector())
    monkeypatch.setattr(source, "subject_camera_alignment", alignment)
    result = _start_fake_prefetch(monkeypatch)
    for _ in range(3000):  # its detection asked for (30 s at most)
        if source._detections.qsize():
            break
        source._prefetch["done"].wait(0.01)
    assert source._detections.qsize() == 1
    return result


def test_a_ctrl_c_during_a_served_detection_is_logged_as_a_cancel_not_as_no_face(monkeypatch, caplog):
    """Issue 21 leftover: a Ctrl-C while the pairs' thread ran the decode ahead's detection left the request done
    with no faces and no error, so the background thread read it as "no face found" and logged that. Now the
    interrupted request carries a cancel: logged as cancelled, nothing published, the Ctrl-C goes on."""
    import logging

    from datagen.pairs.sources import olat as source

    def interrupted(image):
        raise KeyboardInterrupt

    with caplog.at_level(logging.INFO, logger=source.log.name):
        result = _prefetch_with_detection(monkeypatch, interrupted)
        with pytest.raises(KeyboardInterrupt):
            source._serve_detections()
        source.release_stacks()  # what the Ctrl-C's way out does
    messages = [r.getMessage() for r in caplog.records]
    assert result == [] and source._prefetch == {}
    assert any("cancelled at its alignment" in m and "interrupted" in m for m in messages), messages
    assert not any("no face" in m or "not aligned ahead" in m for m in messages), messages


def test_a_cancelled_detection_is_not_served_and_its_cancel_is_logged_as_one(monkeypatch, caplog):
    """Issue 21 leftover: the background thread looked at its cancel every 50 ms while it waited for its detection,
    so the pairs' thread could still run a cancelled request (seconds of MediaPipe for nothing), and the cancel
    then went through the alignment's generic failure message. Now the cancel wakes the wait at once, a cancelled
    request is skipped, and the cancel is logged as one."""
    import logging

    from datagen.pairs.sources import olat as source

    served: list[int] = []
    with caplog.at_level(logging.INFO, logger=source.log.name):
        result = _prefetch_with_detection(monkeypatch, lambda image: served.append(1) or [])
        source._prefetch["cancel"].set()
        source._serve_detections()  # at once: the request is still in the queue
        assert served == []
        source.release_stacks()
    messages = [r.getMessage() for r in caplog.records]
    assert result == [] and served == []
    assert any("cancelled at its alignment" in m for m in messages), messages
    assert not any("not aligned ahead" in m for m in messages), messages


def _open_files_in(folder) -> list[str]:
    """The files in ``folder`` this process holds open (deleted ones too: an unlinked spill file), from
    /proc/self/fd; the test is skipped where there is none."""
    import os

    if not os.path.isdir("/proc/self/fd"):
        pytest.skip("needs /proc/self/fd")
    held = []
    for fd in os.listdir("/proc/self/fd"):
        try:
            target = os.readlink(f"/proc/self/fd/{fd}")
        except OSError:  # the listing's own fd, closed since
            continue
        if target.startswith(str(folder) + os.sep):
            held.append(target)
    return held


def test_a_spilled_decode_ahead_is_cancelled_between_frames(monkeypatch, tmp_path):
    """Issue 21 leftover: the spill path (a stack over ``max_memory_gb``) read its frames through the capture's
    ``iter_olat``, which the cancel wrapper passed through: a cancelled decode ahead spilled the whole stack. Now
    it stops at the next frame, and its spill file goes with it."""
    import threading

    from datagen.pairs.sources import olat as source

    n_frames, cancel = 64, threading.Event()
    reads = _fake_olat(monkeypatch, n_frames, on_read=lambda reads: cancel.set() if len(reads) == 3 else None)
    with pytest.raises(source.PrefetchCancelled):
        source._decode_stack("root", "Cam00", "S1", None, (), 1, "{}", 1e-9, str(tmp_path), cancel=cancel)
    assert reads == [0, 1, 2]  # the frame being read when it was set, then no other
    assert _open_files_in(tmp_path) == []  # the spill file (unlinked at creation) lives while its fd is open
    cancel.clear()  # the same capture, not cancelled: every frame spilled
    stack = source._decode_stack("root", "Cam00", "S1", None, (), 1, "{}", 1e-9, str(tmp_path), cancel=cancel)[0]
    assert len(reads) == 3 + n_frames and stack.valid.all()
    assert len(_open_files_in(tmp_path)) == 1
    stack.close()
    assert _open_files_in(tmp_path) == []
    source.release_stacks()


def test_the_released_memory_test_is_one_for_the_decode_ahead_and_the_reuse():
    """``_raw_memory_free`` (may a decode ahead start?) and ``_released`` (may the next stack reuse the memory?)
    ask the same question through one helper, calibrated by the same call: memory that nothing views is free to
    both, a live view or another name bound to it keeps it from both (and ``_released`` lets it go then)."""
    from datagen.pairs.sources import olat as source

    shape = (3, 2, 8)

    def kept() -> None:
        source._memory.clear()
        source._keep("raw", np.zeros(3 * 2 * 8, np.float32))  # held by the dict alone

    kept()
    assert source._raw_memory_free()
    got = source._released("raw", shape)
    assert got is not None and got.shape == shape and np.shares_memory(got, source._memory["raw"])
    assert not source._raw_memory_free()  # ``got`` views it now
    del got
    assert source._raw_memory_free()
    for holder in ("view", "name"):
        kept()
        held = source._memory["raw"][:4] if holder == "view" else source._memory["raw"]
        assert not source._raw_memory_free(), holder
        assert source._released("raw", shape) is None and "raw" not in source._memory, holder
        del held
    kept()
    assert source._released("raw", (3, 2, 9)) is None and "raw" not in source._memory  # too small: let go
    source._memory.clear()
