"""FaceOLAT reader: real light files, synthetic stacks, calibration."""

from __future__ import annotations

import json
import math
from pathlib import Path

import numpy as np
import pytest

from datagen.olat.calibration import CalibrationError, load_metashape_xml, parse_metashape_xml, write_metashape_xml
from datagen.olat.reader import (
    METADATA_NAME,
    PER_FRAME_NAME,
    OlatLayoutError,
    default_frame_schedule,
    frame_file_name,
    light_files_json,
    load_light_files,
    load_stack,
    open_capture,
    parse_light_files,
    write_light_files,
)
from datagen.olat.rig import fibonacci_dome
from manifests.imageio import write_exr

FIXTURES = Path(__file__).resolve().parents[1].parent / "shared" / "fixtures" / "faceolat"


def _real():
    if not (FIXTURES / PER_FRAME_NAME).is_file():
        pytest.skip(f"real FaceOLAT light files not found in {FIXTURES}")
    return json.loads((FIXTURES / PER_FRAME_NAME).read_text()), json.loads((FIXTURES / METADATA_NAME).read_text())


def test_real_light_files_parse_and_structure_roundtrip():
    per_frame, metadata = _real()
    lf = load_light_files(None, FIXTURES)
    assert lf.positions_mm.shape == (331, 3)
    assert lf.n_frames == len(per_frame) == 349
    full = lf.full_lit_frames()
    assert full[0] == 0 and full[-1] == lf.n_frames - 1 and len(full) + 331 == lf.n_frames
    fol = lf.frame_of_light()
    # frame -> light -> frame is the identity on OLAT frames
    for frame, lid in per_frame:
        if lid:
            assert fol[lid - 1] == frame
    # Our writer reproduces the released files' structure (light_patterns included) from positions + order.
    gen_per_frame, gen_meta = light_files_json(lf.positions_mm, lf.frame_light)
    assert gen_per_frame == per_frame
    assert gen_meta["light_patterns"] == metadata["light_patterns"]


def test_light_file_errors():
    per_frame, metadata = _real()
    with pytest.raises(OlatLayoutError, match=r"light id\(s\) \[\d+\] have no frame"):
        parse_light_files([[f, 0 if lid == 77 else lid] for f, lid in per_frame], metadata)
    with pytest.raises(OlatLayoutError, match="unknown keys"):
        parse_light_files(per_frame, {**metadata, "extra": 1})
    with pytest.raises(OlatLayoutError, match="more than one frame"):
        bad = [list(p) for p in per_frame]
        bad[0][1] = bad[1][1]
        parse_light_files(bad, metadata)
    with pytest.raises(OlatLayoutError, match="light ids must be in"):
        parse_light_files(per_frame + [[349, 400]], metadata)
    with pytest.raises(FileNotFoundError, match="--lights"):
        load_light_files(FIXTURES.parent)


N_SMALL = 12


def _write_layout(root: Path, cameras=("Cam00",), capture_id="S001", size=(6, 8), lights_sub=None):
    """A tiny synthetic capture: OLAT frame of light id k is the constant (k, 10k, 100k); full-lit is 5000
    (far brighter than any OLAT frame, as on the stage)."""
    pos = fibonacci_dome(N_SMALL)
    sched = default_frame_schedule(N_SMALL, full_every=5, seed=3)
    write_light_files(root if lights_sub is None else root / lights_sub, pos, sched)
    h, w = size
    for cam in cameras:
        for f, lid in enumerate(sched):
            val = np.array([lid, 10 * lid, 100 * lid], dtype=np.float32) if lid else np.full(3, 5000.0, np.float32)
            write_exr(root / cam / capture_id / frame_file_name(capture_id, f), np.broadcast_to(val, (h, w, 3)))
    return sched


def test_stack_mapping_numbering_and_bad_frames(tmp_path):
    sched = _write_layout(tmp_path, lights_sub="lights")
    cap = open_capture(tmp_path, "Cam00", "S0")  # unique prefix; light files found in ROOT/lights
    assert cap.capture_id == "S001"
    # file number = frame + 1: .000001 holds frame 0, the full-lit tracking frame
    assert cap.frame_path(0).name == "S001.000001.exr" and sched[0] == 0
    stack = load_stack(cap, progress=False)
    assert stack.planes.shape == (3, N_SMALL, 48)
    ids = np.arange(1, N_SMALL + 1, dtype=np.float32)
    np.testing.assert_array_equal(stack.planes[0, :, 0], ids)
    np.testing.assert_array_equal(stack.planes[2, :, 7], 100 * ids)
    np.testing.assert_array_equal(stack.image(3)[2, 5], [4, 40, 400])
    assert np.all(cap.full_lit()[0] == 5000) and cap.frame_offset == 1
    # bad frames: skipped (even if the file is missing), the light is marked invalid and zero
    bad_frame = int(np.flatnonzero(sched == 5)[0])
    cap.frame_path(bad_frame).unlink()
    with pytest.raises(OlatLayoutError, match=rf"wrong frame count.*{bad_frame + 1}.*light ids \[5\]"):
        load_stack(cap, progress=False)
    s2 = load_stack(cap, bad_frames=[bad_frame], progress=False)
    assert not s2.valid[4] and s2.valid.sum() == N_SMALL - 1 and np.all(s2.planes[:, 4] == 0)


def test_stack_errors_size_count_downsample(tmp_path):
    sched = _write_layout(tmp_path, size=(6, 8))
    cap = open_capture(tmp_path, "Cam00", "S001")
    ds = load_stack(cap, downsample=2, progress=False)
    assert (ds.height, ds.width) == (3, 4)
    f = int(np.flatnonzero(sched == 7)[0])
    write_exr(cap.frame_path(f), np.zeros((6, 9, 3), np.float32))
    with pytest.raises(OlatLayoutError, match=rf"{cap.frame_path(f).name}: mismatched image size 9x6"):
        load_stack(cap, progress=False)
    write_exr(cap.frame_path(f), np.zeros((6, 8, 3), np.float32))
    # A release may hold up to two files outside the pattern (350 files for 349 frames); three is an error.
    for k in range(2):
        write_exr(cap.frame_path(len(sched) + k), np.full((6, 8, 3), 5000.0, np.float32))
    assert load_stack(cap, progress=False).valid.all() and cap.extra_files() == [len(sched) + 1, len(sched) + 2]
    write_exr(cap.frame_path(len(sched) + 2), np.zeros((6, 8, 3), np.float32))
    with pytest.raises(OlatLayoutError, match="light pattern has"):
        load_stack(cap, progress=False)
    with pytest.raises(FileNotFoundError, match="cameras here"):
        open_capture(tmp_path, "Cam09", "S001")


def _look_at_w2c(pos, target=(0, 0, 0)):
    pos = np.asarray(pos, float)
    fwd = np.asarray(target, float) - pos
    fwd /= np.linalg.norm(fwd)
    right = np.cross(fwd, [0, 1, 0])
    right /= np.linalg.norm(right)
    down = np.cross(fwd, right)
    r = np.stack([right, down, fwd])
    m = np.eye(4)
    m[:3, :3] = r
    m[:3, 3] = -r @ pos
    return m


def test_metashape_roundtrip_and_conventions(tmp_path):
    from types import SimpleNamespace

    import cv2

    K = np.array([[500.0, 0.5, 330.0], [0, 498.0, 236.0], [0, 0, 1]])
    cam = SimpleNamespace(name="Cam03", K=K, world_to_camera=_look_at_w2c([0.3, 0.1, 1.2]), width_px=640, height_px=480)
    write_metashape_xml(tmp_path / "c.xml", [cam])
    got = load_metashape_xml(tmp_path / "c.xml")["Cam03"]
    np.testing.assert_allclose(got.K, K, atol=1e-12)
    np.testing.assert_allclose(got.world_to_camera, cam.world_to_camera, atol=1e-12)
    # Hand-written export: offsets from the centre, P1/P2 swap, chunk scale folded into the translation.
    t = np.eye(4)
    t[:3, 3] = [0.0, 0.0, 2.0]  # camera at z=2 (chunk units), looking along +z
    xml = f"""<document version="1.4.0"><chunk><sensors><sensor id="0" type="frame">
      <resolution width="100" height="80"/><calibration type="frame" class="adjusted">
      <resolution width="100" height="80"/><f>200</f><cx>1.5</cx><cy>-2</cy><k1>0.1</k1><k2>0.01</k2>
      <k3>0.001</k3><p1>0.002</p1><p2>0.003</p2><b1>4</b1></calibration></sensor></sensors>
      <cameras><camera id="0" sensor_id="0" label="Cam00"><transform>{' '.join(map(str, t.ravel()))}</transform></camera>
      <camera id="1" sensor_id="0" label="unaligned"/></cameras>
      <transform><rotation>1 0 0 0 1 0 0 0 1</rotation><translation>0 0 0</translation><scale>0.5</scale></transform>
      </chunk></document>"""
    c = parse_metashape_xml(xml)["Cam00"]
    np.testing.assert_allclose(c.K, [[204, 0, 51.5], [0, 200, 38], [0, 0, 1]])
    np.testing.assert_allclose(c.dist, [0.1, 0.01, 0.003, 0.002, 0.001])
    np.testing.assert_allclose(c.world_to_camera[:3, 3], [0, 0, -1.0])  # 2 chunk units * 0.5 scale
    # a world point 1 m in front of the camera projects with OpenCV exactly where the model says
    x = np.array([[0.05, -0.02, 2.0]])
    rvec = cv2.Rodrigues(c.world_to_camera[:3, :3])[0]
    uv = cv2.projectPoints(x, rvec, c.world_to_camera[:3, 3], c.K, c.dist)[0].ravel()
    xn, yn = 0.05, -0.02
    r2 = xn * xn + yn * yn
    radial = 1 + 0.1 * r2 + 0.01 * r2**2 + 0.001 * r2**3
    # Metashape model: x' = x·radial + P1(r²+2x²) + 2 P2 x y (P1=0.002, P2=0.003)
    xd = xn * radial + 0.002 * (r2 + 2 * xn * xn) + 2 * 0.003 * xn * yn
    yd = yn * radial + 0.003 * (r2 + 2 * yn * yn) + 2 * 0.002 * xn * yn
    np.testing.assert_allclose(uv, [51.5 + 204 * xd, 38 + 200 * yd], atol=1e-9)
    assert math.isfinite(uv[0])
    with pytest.raises(CalibrationError, match="no <chunk>"):
        parse_metashape_xml("<foo/>")


@pytest.mark.parametrize("suffix,bits", [(".exr", 32), (".avif", 8), (".avif", 10)])
def test_planar_frame_reading_equals_the_interleaved_reading(tmp_path, suffix, bits):
    """Stacks are decoded channel-major (no interleaved image per frame): the values are those of the
    interleaved reading bit for bit, for every file type, transfer, re-exposure and the colour matrix."""
    from datagen.olat.calibration import ColourCalibration
    from datagen.olat.codec import encode_avif
    from datagen.olat.reader import FrameReading, read_frame_image, read_frame_planes

    rng = np.random.default_rng(bits)
    path = tmp_path / f"f{suffix}"
    if suffix == ".exr":
        write_exr(path, rng.random((5, 7, 3), dtype=np.float32) * 3)
        transfers = ("linear", "gamma2.2", "srgb")
    else:
        dtype = np.uint8 if bits == 8 else np.uint16
        path.write_bytes(encode_avif(rng.integers(0, 1 << bits, (8, 10, 3)).astype(dtype), bits))
        transfers = ("gamma2.2", "srgb")
    colour = ColourCalibration(np.array([[1.1, 0.05, -0.02], [0.0, 0.9, 0.1], [0.03, -0.04, 1.2]]),
                               np.array([0.01, 0.0, 0.02]))
    for transfer in transfers:
        for reading in (FrameReading(transfer, 1.0), FrameReading(transfer, 1.7), FrameReading(transfer, 1.7, colour)):
            planes = read_frame_planes(path, reading)
            assert planes.dtype == np.float32 and planes.flags.c_contiguous
            np.testing.assert_array_equal(planes, np.moveaxis(read_frame_image(path, reading), -1, 0))


def test_a_frame_numbered_stray_outside_the_pattern_is_named_once(tmp_path, caplog):
    """A 331-light capture (349 frames, files 1..349) holding ``synth0000.000999.exr``: the file is never read, and
    one WARNING per folder names it with its count, beside any non-frame name; the release's extra file next to
    the pattern (``.000350``) is expected and not named; a second open of the folder says nothing again."""
    cid = "synth0000"
    sched = default_frame_schedule(331, seed=5)
    write_light_files(tmp_path, fibonacci_dome(331), sched)
    folder = tmp_path / "Cam00" / cid
    for f, lid in enumerate(sched):
        value = 5000.0 if lid == 0 else float(lid)
        write_exr(folder / frame_file_name(cid, f), np.full((2, 2, 3), value, np.float32))
    assert len(sched) == 349
    write_exr(folder / f"{cid}.000350.exr", np.full((2, 2, 3), 5000.0, np.float32))  # the release's 350th file
    write_exr(folder / f"{cid}.000999.exr", np.full((2, 2, 3), -1.0, np.float32))  # the stray
    (folder / "notes.txt").write_text("x")
    with caplog.at_level("WARNING", logger="datagen.olat.reader"):
        cap = open_capture(tmp_path, "Cam00", cid)
        open_capture(tmp_path, "Cam00", cid)
    warned = [r for r in caplog.records if r.levelname == "WARNING"]
    assert len(warned) == 1, [r.getMessage() for r in warned]
    msg = warned[0].getMessage()
    assert f"{cid}.000999.exr" in msg and f"{cid}.000350.exr" not in msg
    assert "2 file(s) not read" in msg and "1 frame file(s) outside the 349-frame light pattern" in msg
    assert "1 file(s) that are not frames of synth0000: notes.txt" in msg
    assert cap.frame_offset == 1 and cap.extra_files() == [350, 999]
    stack = load_stack(cap, progress=False)  # the stray changes nothing read
    assert stack.valid.all() and stack.planes.min() > 0
    np.testing.assert_array_equal(stack.planes[0, :, 0], np.arange(1, 332, dtype=np.float32))


def test_every_8bit_code_looked_up_into_a_stack_view_equals_the_table_entry():
    """``reader._lookup_planes`` (OpenCV's table look-up for 8-bit codes) on synthetic codes, every one of the 256
    in every channel, gives ``lut[codes]`` bit for bit: for both curves' tables and for a table of arbitrary
    float32 values (so a shifted or clamped index cannot pass), into a stack's place (a view with strides between
    channels, nothing written beside it) and into a non-contiguous target."""
    from datagen.olat.codec import code_lut
    from datagen.olat.reader import _lookup_planes

    rng = np.random.default_rng(np.random.SeedSequence([21, 8]))
    codes = np.stack([rng.permutation(np.tile(np.arange(256), 3)).reshape(24, 32) for _ in range(3)], axis=-1)
    codes = codes.astype(np.uint8)
    assert all(np.unique(codes[..., c]).size == 256 for c in range(3))
    tables = [code_lut(8, "gamma2.2"), code_lut(8, "srgb"), rng.standard_normal(256).astype(np.float32)]
    for lut in tables:
        want = np.stack([lut[codes[..., c]] for c in range(3)])
        stack = np.full((3, 4, 24 * 32), np.nan, np.float32)
        dst = stack[:, 2].reshape(3, 24, 32)
        assert np.shares_memory(dst, stack)
        _lookup_planes(lut, codes, dst)
        np.testing.assert_array_equal(dst.view(np.uint32), want.view(np.uint32))
        assert np.isnan(stack[:, [0, 1, 3]]).all()  # nothing written beside the frame's place
        odd = np.zeros((3, 24, 64), np.float32)[:, :, ::2]  # strided rows: looked up, then copied in
        _lookup_planes(lut, codes, odd)
        np.testing.assert_array_equal(odd.view(np.uint32), want.view(np.uint32))


def test_8bit_avif_planes_into_a_stack_view_equal_the_interleaved_reading(tmp_path):
    """The file round trip: an 8-bit AVIF (q100 is not lossless, so not every code survives; the look-up of each
    code is checked above) read channel-major into a stack view and into a strided target equals the interleaved
    reading bit for bit, for both curves and a re-exposure."""
    from datagen.olat.codec import encode_avif
    from datagen.olat.reader import FrameReading, read_frame_image, read_frame_planes

    rng = np.random.default_rng(np.random.SeedSequence([21, 9]))
    codes = np.stack([rng.permutation(np.tile(np.arange(256), 3)).reshape(24, 32) for _ in range(3)], axis=-1)
    path = tmp_path / "f.avif"
    path.write_bytes(encode_avif(codes.astype(np.uint8), 8, quality=100))
    for reading in (FrameReading("gamma2.2", 1.0), FrameReading("srgb", 1.0), FrameReading("gamma2.2", 2.0)):
        want = np.moveaxis(read_frame_image(path, reading), -1, 0)
        stack = np.full((3, 4, 24 * 32), np.nan, np.float32)
        dst = stack[:, 2].reshape(3, 24, 32)
        assert read_frame_planes(path, reading, dst) is dst
        np.testing.assert_array_equal(dst.view(np.uint32), want.view(np.uint32))
        assert np.isnan(stack[:, [0, 1, 3]]).all()
        odd = np.zeros((3, 24, 64), np.float32)[:, :, ::2]
        np.testing.assert_array_equal(read_frame_planes(path, reading, odd).view(np.uint32), want.view(np.uint32))


def test_a_populated_stack_equals_the_zeroed_one(tmp_path, monkeypatch):
    """Large stacks are allocated with their pages mapped at once (``reader.zeroed``): zeros, writable, the mapping
    freed with its last view, and the decoded stack the same bit for bit as with ``np.zeros`` (bad-frame lights stay
    zero)."""
    import mmap
    import weakref

    import datagen.olat.reader as reader

    z = reader.zeroed((3, 5, 7), np.float32)
    assert z.dtype == np.float32 and z.shape == (3, 5, 7) and not z.any()
    sched = _write_layout(tmp_path)
    cap = open_capture(tmp_path, "Cam00", "S001")
    bad = [int(np.flatnonzero(sched == 3)[0])]
    want = load_stack(cap, bad_frames=bad, progress=False)
    monkeypatch.setattr(reader, "POPULATE_MIN_BYTES", 0)
    got = load_stack(cap, bad_frames=bad, progress=False)
    mapping = None
    if hasattr(mmap, "MAP_POPULATE"):
        owner = got.planes
        while isinstance(owner, np.ndarray):
            owner = owner.base
        owner = owner.obj if isinstance(owner, memoryview) else owner
        assert isinstance(owner, mmap.mmap) and got.planes.flags.writeable
        mapping = weakref.ref(owner)
        del owner
    np.testing.assert_array_equal(got.planes.view(np.uint32), want.planes.view(np.uint32))
    np.testing.assert_array_equal(got.valid, want.valid)
    assert not got.planes[:, 2].any()  # light id 3 (index 2) was a bad frame: zero
    if mapping is not None:
        view = got.planes[:, 1]
        del got
        assert mapping() is not None  # a view of the stack keeps its mapping
        del view
        assert mapping() is None  # the last view gone: the mapping is freed (by reference count, no collection)


def test_a_stack_decoded_on_several_threads_equals_the_one_thread_decode(tmp_path):
    """``load_stack(threads=K)`` decodes K frames at once, each into its own light's planes: the stack is the one
    of one thread bit for bit (frames of seeded noise, so a frame in the wrong light's place or a torn write
    would show), bad-frame lights zero in a reused array, and a frame of the wrong size still raises."""
    sched = _write_layout(tmp_path, size=(12, 10))
    cap = open_capture(tmp_path, "Cam00", "S001")
    rng = np.random.default_rng(21)
    for f, lid in enumerate(sched):
        if lid:
            write_exr(cap.frame_path(f), rng.random((12, 10, 3), np.float32) * lid)
    bad = [int(np.flatnonzero(sched == 6)[0])]
    want = load_stack(cap, bad_frames=bad, progress=False, threads=1)
    for li, frame in enumerate(cap.lights.frame_of_light()):  # one thread: each light holds its own frame
        if int(frame) not in bad:
            np.testing.assert_array_equal(want.image(li), cap.read(int(frame)))
    poisoned = np.full_like(want.planes, np.nan)
    got = load_stack(cap, bad_frames=bad, progress=False, threads=4, out=poisoned)
    assert got.planes is poisoned
    np.testing.assert_array_equal(got.planes.view(np.uint32), want.planes.view(np.uint32))
    np.testing.assert_array_equal(got.valid, want.valid)
    assert not got.valid[5] and not got.planes[:, 5].any()
    f = int(np.flatnonzero(sched == 9)[0])
    write_exr(cap.frame_path(f), np.zeros((12, 11, 3), np.float32))
    with pytest.raises(OlatLayoutError, match=rf"{cap.frame_path(f).name}: mismatched image size 11x12"):
        load_stack(cap, progress=False, threads=3)
