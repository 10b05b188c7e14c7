"""FaceOLAT as released: AVIF frames in gamma 2.2, 350 files with a capture-dependent offset, colour matrix,
re-exposure. A subject is written the way the official pipeline writes it (datagen.olat.release), then read back
by the toolkit with default options and compared against an independent "ideal reading" of the same files
(imagecodecs decode, x ** 2.2, the file numbers the writer used, the same weights) and against the linear truth."""

from __future__ import annotations

import json
import logging
import math
import shutil

import numpy as np
import pytest

from datagen.olat.calibration import load_colour_calibration
from datagen.olat.codec import avif_bit_depth, decode_frame
from datagen.olat.reader import (
    OlatLayoutError,
    ReadOptions,
    default_frame_schedule,
    load_light_files,
    load_stack,
    open_capture,
)
from datagen.olat.release import RELEASE_FILES, ReleaseConfig, portrait, release_size, write_release
from datagen.olat.relight import relight_images
from datagen.olat.rig import LightRig, fibonacci_dome
from datagen.olat.synth import analytic_sphere_olat
from datagen.olat.weights import light_weights_batch
from hdri.library import builtin_hdri_dir, load_map
from hdri.sphere import rotation_y
from manifests.imageio import read_exr

N = 331
N_SMALL = 60  # a smaller rig where the released file count does not matter (faster to write)
WIDTH = 40


def _truth(n):
    """Linear OLAT stack (n, H, W, 3) of an analytic Lambertian sphere in a portrait frame, and the rig."""
    pos = fibonacci_dome(n)
    rig = LightRig.from_positions(pos)
    sphere = analytic_sphere_olat(rig.directions_world, WIDTH)
    _, h = release_size(WIDTH)
    return pos, rig, portrait(sphere.images, h)


@pytest.fixture(scope="module")
def truth():
    return _truth(N)


@pytest.fixture(scope="module")
def small():
    return _truth(N_SMALL)


@pytest.fixture(scope="module")
def release_end(tmp_path_factory, truth):
    """The default release (extra frame at the end, 8-bit, colour-calibrated), written once; copy to modify."""
    root = tmp_path_factory.mktemp("release_end")
    summary, sched = _write(root, truth, extra_frame="end")
    return root, summary, sched


def _copy(release, dst):
    shutil.copytree(release[0], dst)
    return dst


@pytest.fixture(scope="module")
def sunrise():
    return load_map(builtin_hdri_dir() / "sunrise.exr").astype(np.float64)


def _write(root, truth, capture_id="ID20001", **kw):
    pos, _, stack = truth
    n = len(pos)
    sched = default_frame_schedule(n, seed=1, full_every=20 if n == N else 15)
    cfg = ReleaseConfig(**kw)
    summary = write_release(root, {"Cam06": stack}, capture_id, pos, sched, cfg)
    return summary, sched


def _ideal_stack(root, capture_id, sched, offset, exposure):
    """Independent reading: imagecodecs for every depth, code / max ** 2.2, file = frame + offset, x exposure."""
    import imagecodecs

    n = int(max(sched))
    out = None
    for frame, lid in enumerate(sched):
        if lid == 0:
            continue
        arr = imagecodecs.avif_decode((root / "Cam06" / capture_id / f"{capture_id}.{frame + offset:06d}.avif").read_bytes())
        maxv = 255.0 if arr.dtype == np.uint8 else float((1 << avif_bit_depth(root / "Cam06" / capture_id /
                                                                            f"{capture_id}.{frame + offset:06d}.avif")) - 1)
        img = (arr[..., :3].astype(np.float64) / maxv) ** 2.2 * exposure
        if out is None:
            out = np.zeros((n,) + img.shape)
        out[lid - 1] = img
    return out


def _truth_stack(root, capture_id, sched, offset):
    out = None
    for frame, lid in enumerate(sched):
        if lid:
            img = read_exr(root / "groundtruth" / "Cam06" / capture_id / "olat" / f"{capture_id}.{frame + offset:06d}.exr")
            out = np.zeros((int(max(sched)),) + img.shape) if out is None else out
            out[lid - 1] = img
    return out


def _relit(stack_nhw3, weights):
    return np.einsum("kic,ihwc->khwc", weights, stack_nhw3)


def _err_after_scale(a, b):
    """Relative RMS difference of ``a`` against ``b`` after the one global scale that fits ``a`` to ``b`` best."""
    a, b = np.asarray(a, np.float64).ravel(), np.asarray(b, np.float64).ravel()
    s = float(a @ b / (a @ a))
    return float(np.linalg.norm(s * a - b) / np.linalg.norm(b)), s


def _weights(rig, env, k=4):
    rots = np.stack([rotation_y(2 * math.pi * i / k + 0.3) for i in range(k)])
    return light_weights_batch(env, rig.directions_world, rots)


@pytest.mark.parametrize("extra", ["end", "start"])
def test_release_form_and_default_read_equals_ideal_reading(tmp_path, truth, release_end, sunrise, extra):
    if extra == "end":
        root, summary, sched = release_end
    else:
        root = tmp_path
        summary, sched = _write(root, truth, extra_frame=extra)
    tmp_path = root
    folder = tmp_path / "Cam06" / "ID20001"
    files = sorted(folder.iterdir())
    assert [f.name for f in files] == [f"ID20001.{n:06d}.avif" for n in range(1, RELEASE_FILES + 1)]
    first = decode_frame(files[0])
    assert first.shape == release_size(WIDTH)[::-1] and first.shape[0] > first.shape[1]  # portrait
    assert avif_bit_depth(files[0]) == 8 and first.decoder == "pillow"
    assert load_light_files(tmp_path).n_frames == 349 == RELEASE_FILES - 1
    colour = load_colour_calibration(tmp_path / "colorcalib.mat")
    np.testing.assert_allclose(colour.matrix, ReleaseConfig().colour.matrix)

    cap = open_capture(tmp_path, "Cam06", "ID20001")  # all defaults: gamma 2.2 for AVIF, offset detected
    assert cap.frame_offset == summary["frame_offset"] == (1 if extra == "end" else 2)
    assert cap.frame_reading.transfer == "gamma2.2" and cap.extra_files() == ([350] if extra == "end" else [1])
    stack = load_stack(cap, progress=False)
    _, rig, _ = truth
    w = _weights(rig, sunrise)
    ours = relight_images(stack, w)
    ideal = _relit(_ideal_stack(tmp_path, "ID20001", sched, summary["frame_offset"], 1.0), w)
    err, scale = _err_after_scale(ours, ideal)
    assert err < 0.01, err
    assert abs(scale - 1.0) < 0.01  # not even a scale is needed
    # Against the linear truth the 8-bit files lose accuracy, but far less than a wrong reading would.
    gt = _relit(_truth_stack(tmp_path, "ID20001", sched, summary["frame_offset"]), w)
    assert _err_after_scale(ours, gt)[0] < 0.2


def test_wrong_offset_and_missing_curve_are_caught(truth, release_end, sunrise):
    tmp_path, summary, sched = release_end
    _, rig, _ = truth
    w = _weights(rig, sunrise)
    ideal = _relit(_ideal_stack(tmp_path, "ID20001", sched, 1, 1.0), w)
    good = relight_images(load_stack(open_capture(tmp_path, "Cam06", "ID20001"), progress=False), w)
    assert _err_after_scale(good, ideal)[0] < 0.01
    # Forcing the other documented offset (file = frame) shifts every light by one frame: caught.
    wrong = load_stack(open_capture(tmp_path, "Cam06", "ID20001", read=ReadOptions(frame_offset=0)), progress=False)
    err_offset = _err_after_scale(relight_images(wrong, w), ideal)[0]
    assert err_offset > 0.1, err_offset
    # Summing gamma-encoded values (no curve; the official script's default) is not relighting: caught.
    linear = load_stack(open_capture(tmp_path, "Cam06", "ID20001", read=ReadOptions(transfer="linear")), progress=False)
    err_curve = _err_after_scale(relight_images(linear, w), ideal)[0]
    assert err_curve > 0.1, err_curve
    # sRGB instead of 2.2 is closer but still not the release's curve.
    srgb = load_stack(open_capture(tmp_path, "Cam06", "ID20001", read=ReadOptions(transfer="srgb")), progress=False)
    assert err_curve > _err_after_scale(relight_images(srgb, w), ideal)[0] > 0.01


def test_offset_detection_fails_in_one_line_when_nothing_fits(tmp_path, release_end):
    tmp_path = _copy(release_end, tmp_path / "r")
    folder = tmp_path / "Cam06" / "ID20001"
    # A capture whose "full-lit" files are no brighter than the others: replace them all by one OLAT frame.
    olat_file = (folder / "ID20001.000003.avif").read_bytes()
    for f in folder.iterdir():
        f.write_bytes(olat_file)
    with pytest.raises(OlatLayoutError, match=r"no file <-> pattern offset fits.*--frame-offset") as exc:
        open_capture(tmp_path, "Cam06", "ID20001")
    assert "\n" not in str(exc.value)
    # Too few files for any offset
    for f in sorted(folder.iterdir())[100:]:
        f.unlink()
    with pytest.raises(OlatLayoutError, match="cannot hold the 331 OLAT frames"):
        open_capture(tmp_path, "Cam06", "ID20001")


def test_349_files_and_forced_offset(tmp_path, release_end):
    tmp_path = _copy(release_end, tmp_path / "r")
    folder = tmp_path / "Cam06" / "ID20001"
    (folder / "ID20001.000350.avif").unlink()
    cap = open_capture(tmp_path, "Cam06", "ID20001")
    assert cap.frame_offset == 1 and cap.extra_files() == []
    forced = open_capture(tmp_path, "Cam06", "ID20001", read=ReadOptions(frame_offset=1))
    assert forced.frame_offset == 1 and forced.offset_evidence["forced"]
    np.testing.assert_array_equal(load_stack(cap, progress=False).planes, load_stack(forced, progress=False).planes)


def test_reexposure_table_and_colour_matrix(tmp_path, small, sunrise):
    truth = small
    _, rig, _ = truth
    w = _weights(rig, sunrise, k=2)
    # ID20090 is in the official x2 range: its files are half as bright; the default read re-exposes them.
    a, sched = _write(tmp_path / "a", truth, capture_id="ID20090")
    assert a["capture_exposure"] == 2.0
    cap = open_capture(tmp_path / "a", "Cam06", "ID20090")
    assert cap.frame_reading.exposure == 2.0
    gt = _relit(_truth_stack(tmp_path / "a", "ID20090", sched, 1), w)
    relit = relight_images(load_stack(cap, progress=False), w)
    err, scale = _err_after_scale(relit, gt)
    assert abs(scale - 1) < 0.03 and err < 0.2
    once = relight_images(load_stack(open_capture(tmp_path / "a", "Cam06", "ID20090", read=ReadOptions(exposure=1.0)),
                                     progress=False), w)
    np.testing.assert_allclose(_err_after_scale(once, gt)[1], 2.0, rtol=0.03)
    # Without colour calibration (the official --no-color-calibration form) the files hold the camera's raw
    # colours: read with the release's colorcalib.mat they match the truth; without it the colour is off.
    _write(tmp_path / "b", truth, colour_calibrated=False)
    colour = load_colour_calibration(tmp_path / "b" / "colorcalib.mat")
    with_m = relight_images(load_stack(open_capture(tmp_path / "b", "Cam06", "ID20001", read=ReadOptions(colour=colour)),
                                       progress=False), w)
    without = relight_images(load_stack(open_capture(tmp_path / "b", "Cam06", "ID20001"), progress=False), w)
    gt_b = _relit(_truth_stack(tmp_path / "b", "ID20001", sched, 1), w)
    e_with, e_without = _err_after_scale(with_m, gt_b)[0], _err_after_scale(without, gt_b)[0]
    assert e_with < 0.2 and e_without > 1.5 * e_with, (e_with, e_without)


def test_colorcalib_mat_forms(tmp_path):
    """The official text form (np.loadtxt-able 4x4), its 3x4 top, and a binary MATLAB file."""
    from scipy.io import savemat

    text = "1.45 -0.03 0.10 0.0009\n-0.025 1.32 0.09 0.0009\n-0.045 0.021 1.55 0.0008\n0 0 0 1\n"
    (tmp_path / "colorcalib.mat").write_text(text)
    c = load_colour_calibration(tmp_path / "colorcalib.mat")
    ref = np.loadtxt(tmp_path / "colorcalib.mat")
    np.testing.assert_array_equal(c.matrix, ref[:3, :3])
    np.testing.assert_array_equal(c.black, ref[:3, 3])
    rgb = np.array([[0.2, 0.5, 0.1]])
    np.testing.assert_allclose(c.apply(rgb)[0], ref[:3, :3] @ (rgb[0] - ref[:3, 3]), rtol=1e-6)
    np.testing.assert_allclose(c.invert(c.apply(rgb)), rgb, rtol=1e-5)
    savemat(tmp_path / "bin.mat", {"colorcalib": ref})
    np.testing.assert_allclose(load_colour_calibration(tmp_path / "bin.mat").matrix, ref[:3, :3])
    (tmp_path / "bad.mat").write_text("1 0 0\n0 1 0\n")
    with pytest.raises(ValueError, match="4x4 colour matrix"):
        load_colour_calibration(tmp_path / "bad.mat")


def test_high_bit_depth_recovers_the_8bit_loss(tmp_path, small, sunrise):
    """10 and 12-bit AVIF decode at their own depth (imagecodecs; Pillow would give 8 bits) and are closer to
    the linear truth than 8-bit files."""
    truth = small
    _, rig, _ = truth
    w = _weights(rig, sunrise, k=2)
    errs = {}
    for bits in (8, 10, 12):
        root = tmp_path / str(bits)
        _, sched = _write(root, truth, bit_depth=bits)
        f = root / "Cam06" / "ID20001" / "ID20001.000002.avif"
        assert avif_bit_depth(f) == bits
        d = decode_frame(f)
        assert d.bit_depth == bits and d.decoder == ("pillow" if bits == 8 else "imagecodecs")
        assert d.codes.dtype == (np.uint8 if bits == 8 else np.uint16)
        relit = relight_images(load_stack(open_capture(root, "Cam06", "ID20001"), progress=False), w)
        errs[bits] = _err_after_scale(relit, _relit(_truth_stack(root, "ID20001", sched, 1), w))[0]
    assert errs[10] < 0.5 * errs[8] and errs[12] <= errs[10] * 1.05, errs
    (tmp_path / "errs.json").write_text(json.dumps(errs))


def test_exposure_table_rules_and_cli_options(tmp_path):
    """The official rule is sub.startswith("ID2") and 88 <= int(sub[3:]) <= 116 (x2); a table overrides it."""
    import argparse

    from datagen.olat.cli import add_read_arguments, read_options_from
    from datagen.olat.reader import DEFAULT_EXPOSURE_TABLE, capture_exposure, parse_exposure_table

    def official(sub):
        return 2.0 if sub.startswith("ID2") and 88 <= int(sub[3:]) <= 116 else 1.0

    for sub in ("ID20087", "ID20088", "ID20100", "ID20116", "ID20117", "ID30090", "ID20001"):
        assert capture_exposure(sub, DEFAULT_EXPOSURE_TABLE) == official(sub), sub
    table = parse_exposure_table([{"prefix": "ID3", "first": 1, "last": 5, "factor": 1.5}])
    assert capture_exposure("ID30003", table) == 1.5 and capture_exposure("ID20090", table) == 1.0
    with pytest.raises(OlatLayoutError, match="exactly the keys"):
        parse_exposure_table([{"prefix": "ID3", "first": 1}])
    p = argparse.ArgumentParser()
    add_read_arguments(p)
    (tmp_path / "m.mat").write_text("2 0 0 0.01\n0 2 0 0.01\n0 0 2 0.01\n0 0 0 1\n")
    opts = read_options_from(p.parse_args(["--exposure-table", "none", "--transfer", "srgb", "--frame-offset", "0",
                                           "--colour-matrix", str(tmp_path / "m.mat")]))
    assert opts.exposure_table == () and opts.transfer == "srgb" and opts.frame_offset == 0
    np.testing.assert_array_equal(opts.colour.black, [0.01] * 3)
    back = ReadOptions.from_json(json.loads(json.dumps(opts.to_json())))
    np.testing.assert_array_equal(back.colour.matrix, opts.colour.matrix)
    assert (back.transfer, back.exposure_table, back.frame_offset) == ("srgb", (), 0)


def test_real_light_files_and_the_offset_zero_kind_of_capture(tmp_path, sunrise, caplog):
    """The real FaceOLAT light files (shared fixtures), and the other documented kind of capture: full-lit frames
    at file numbers 0, 20, 41, ... (the official relighting script reads pattern frame f from file f), so files
    1..348 hold frames 1..348 and files 349, 350 the next cycle's frames 0 and 1."""
    from pathlib import Path

    fixtures = Path(__file__).resolve().parents[1].parent / "shared" / "fixtures" / "faceolat"
    if not (fixtures / "light_pattern_per_frame.json").is_file():
        pytest.skip(f"real FaceOLAT light files not found in {fixtures}")
    real = load_light_files(None, fixtures)
    rig = LightRig.from_positions(real.positions_mm)
    stack = portrait(analytic_sphere_olat(rig.directions_world, WIDTH).images, release_size(WIDTH)[1])
    cfg = ReleaseConfig(extra_frame="end")
    root = tmp_path / "r"
    write_release(root, {"Cam06": stack}, "ID20001", real.positions_mm, real.frame_light, cfg)
    assert json.loads((root / "light_pattern_per_frame.json").read_text()) == json.loads(
        (fixtures / "light_pattern_per_frame.json").read_text())
    folder = root / "Cam06" / "ID20001"
    assert open_capture(root, "Cam06", "ID20001").frame_offset == 1
    # Re-number into the offset-0 kind: file n <- old file n + 1 (frame n), file 350 <- frame 1 again.
    names = [folder / f"ID20001.{n:06d}.avif" for n in range(1, 351)]
    data = [p.read_bytes() for p in names]
    for n in range(1, 350):
        names[n - 1].write_bytes(data[n])  # old file n + 1 holds frame n
    names[349].write_bytes(data[1])  # frame 1 of the next cycle
    with caplog.at_level("WARNING", logger="datagen.olat.reader"):
        cap = open_capture(root, "Cam06", "ID20001")
    assert cap.frame_offset == 0 and cap.extra_files() == [349, 350]
    # Both extra files are the release's frames next to the pattern: nothing is named as never read.
    assert [r.getMessage() for r in caplog.records if r.levelno >= logging.WARNING] == []
    assert cap.frame_path(int(real.frame_of_light()[0])).name == f"ID20001.{int(real.frame_of_light()[0]):06d}.avif"
    w = _weights(rig, sunrise, k=2)
    ours = relight_images(load_stack(cap, progress=False), w)
    ideal = _relit(_ideal_stack(root, "ID20001", real.frame_light, 0, 1.0), w)
    assert _err_after_scale(ours, ideal)[0] < 0.01
