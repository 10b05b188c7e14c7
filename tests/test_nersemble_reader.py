"""NeRSemble reader (v2 video layout, v1 extracted frames, calibration) and subject/frame selection."""

from __future__ import annotations

import json

import numpy as np
import pytest

from manifests.imageio import srgb_decode, write_png
from nersemble_scan import reader
from nersemble_scan.select import SelectionConfig, eye_openness, mouth_openness, neutral_frame, select_subjects
from renderers.camera import orbit_camera, project_points


def _calib(pdir, serials, per_serial=False, colour=None):
    k = np.array([[5000.0, 0, 1100], [0, 5000.0, 1604], [0, 0, 1]])
    w2c = {s: orbit_camera((0, 0, 0), 1.0, 0.0, 20.0 * i).tolist() for i, s in enumerate(serials)}
    intr = {s: k.tolist() for s in serials} if per_serial else k.tolist()
    (pdir / "calibration").mkdir(parents=True)
    (pdir / "calibration" / "camera_params.json").write_text(json.dumps({"world_2_cam": w2c, "intrinsics": intr}))
    if colour is not None:
        (pdir / "calibration" / "color_calibration.json").write_text(json.dumps({s: colour for s in serials}))
    return k


def _write_mp4(path, frames):
    import av

    path.parent.mkdir(parents=True, exist_ok=True)
    with av.open(str(path), "w") as out:
        st = out.add_stream("libx264", rate=10)
        st.width, st.height, st.pix_fmt = frames[0].shape[1], frames[0].shape[0], "yuv444p"
        st.options = {"qp": "0"}  # lossless, so decoded values can be compared exactly
        for f in frames:
            for pkt in st.encode(av.VideoFrame.from_ndarray(f, format="rgb24")):
                out.mux(pkt)
        for pkt in st.encode():
            out.mux(pkt)


def test_v2_video_layout_with_colour_calibration(tmp_path):
    serials = list(reader.SERIALS[:2])
    colour = [[0.5, 0, 0], [0, 1.0, 0], [0, 0, 2.0]]
    _calib(tmp_path / "017", serials, per_serial=True, colour=colour)
    rng = np.random.default_rng(0)
    frames = [rng.integers(0, 256, (48, 32, 3), dtype=np.uint8) for _ in range(3)]
    for s in serials:
        _write_mp4(tmp_path / "017" / "sequences" / "EXP-1-head" / "images" / f"cam_{s}.mp4", frames)
    assert reader.list_participants(tmp_path) == [17]
    cams = reader.read_cameras(tmp_path, 17)
    src = reader.open_sequence(tmp_path, 17, "EXP-1-head")
    assert src.layout == "video" and src.serials() == sorted(serials)
    assert reader.count_video_frames(reader.frame_path(src, 0, serials[0])) == 3
    img = reader.read_frame(src, 2, cams[serials[1]])
    scale = np.array([0.5, 1.0, 2.0])
    expected = srgb_decode(frames[2].astype(np.float32) / 255.0)
    assert img.shape == (48, 32, 3)
    err = np.abs(img / scale - expected)  # the colour matrix is applied in linear space
    assert err.max() < 0.025 and err.mean() < 0.003  # lossless codec up to RGB<->YUV rounding (~1-2 codes)
    with pytest.raises(reader.NersembleError, match="no frame 5"):
        reader.read_frame(src, 5, cams[serials[0]])
    bad = tmp_path / "017" / "sequences" / "EXP-1-head" / "images" / f"cam_{serials[0]}.mp4"
    bad.write_bytes(b"not a video at all" * 10)
    with pytest.raises(reader.NersembleError, match="unreadable video"):
        reader.read_frame(src, 0, cams[serials[0]])


def test_v1_frames_layout_scales_intrinsics(tmp_path):
    serials = list(reader.SERIALS[:3])
    k = _calib(tmp_path / "005", serials)
    w, h = 550, 802  # images-4x: 2200/4 x 3208/4
    img = np.full((h, w, 3), 0.25, np.float32)
    for t in (0, 3):
        for s in serials:
            write_png(tmp_path / "005" / "sequences" / "FREE" / "timesteps" / f"frame_{t:05d}" / "images-4x" /
                      f"cam_{s}.png", img, srgb=False)
    src = reader.open_sequence(tmp_path, 5, "FREE")
    assert src.layout == "frames" and src.frames == (0, 3)
    cam = reader.read_cameras(tmp_path, 5)[serials[1]]
    got = reader.read_frame(src, 3, cam)
    assert np.allclose(got, srgb_decode(np.float32(64 / 255)), atol=1e-6)  # 0.25 -> 8-bit 64, decoded
    # a world point projects at a quarter of its full-frame pixel position (continuous coordinates)
    p = np.array([[0.03, -0.02, 0.05]])
    full = project_points(k, cam.world_to_camera, p)[0]
    quarter = project_points(cam.K_for(w, h), cam.world_to_camera, p)[0]
    assert np.allclose(quarter, full / 4.0, atol=1e-9)


def _face(mouth_gap: float, eye_h: float) -> np.ndarray:
    lm = np.zeros((68, 2))
    for o, cx in ((36, -30.0), (42, 30.0)):
        lm[o:o + 6] = [[cx - 10, 0], [cx - 3, -eye_h], [cx + 3, -eye_h], [cx + 10, 0], [cx + 3, eye_h], [cx - 3, eye_h]]
    lm[48], lm[54] = [-20, 50], [20, 50]
    for a, b, x in ((61, 67, -6), (62, 66, 0), (63, 65, 6)):
        lm[a], lm[b] = [x, 50 - mouth_gap / 2], [x, 50 + mouth_gap / 2]
    return lm


def test_neutral_frame_criterion():
    assert mouth_openness(_face(8.0, 3.0)) == pytest.approx(0.2)
    assert eye_openness(_face(0.0, 3.0)) == pytest.approx(0.3)
    frames = [_face(10.0, 3.0), _face(0.0, 0.2), None, _face(1.0, 3.0), _face(0.0, 6.0), _face(0.2, 3.1)]
    # frame 1 blinks and frame 4 has wide eyes (both with the mouth fully closed), frame 0 an open mouth:
    # the neutral frame has a closed mouth and the usual eye opening (median 0.3)
    idx, score = neutral_frame(frames)
    assert idx == 5
    assert score == pytest.approx(0.2 / 40 + 0.01)


def test_selection_excludes_accessories_and_honours_lists(tmp_path):
    serials = list(reader.SERIALS[:2])
    for pid in (1, 2, 3, 4):
        _calib(tmp_path / f"{pid:03d}", serials)
        for seq in ("EMO-1", "EXP-1-head"):
            for s in serials:
                write_png(tmp_path / f"{pid:03d}" / "sequences" / seq / "frame_00000" / "images" / f"cam_{s}.png",
                          np.zeros((8, 6, 3)), srgb=True)
    (tmp_path / "metadata_sequences.csv").write_text(
        "participant_id,wears_glasses,wears_hat,gender\n1,0,0,f\n2,1,0,m\n3,0,yes,f\n4,0,0,m\n")
    rows = {r.pid: r for r in select_subjects(tmp_path, SelectionConfig(exclude=(4,), min_views=2))}
    assert [p for p, r in rows.items() if r.selected] == [1]
    assert "wears_glasses" in rows[2].reason and "wears_hat" in rows[3].reason and "list" in rows[4].reason
    assert rows[1].sequence == "EXP-1-head" and rows[1].frame == 0  # preferred sequence, single frame
    rows = {r.pid: r for r in select_subjects(tmp_path, SelectionConfig(include=(2, 4), sequence="EMO-1",
                                                                         min_views=2))}
    assert sorted(p for p, r in rows.items() if r.selected) == [2, 4]
    assert rows[2].sequence == "EMO-1" and rows[1].reason == "not in the include list"


def test_v2_cheung_colour_calibration_any_term_count(tmp_path):
    """A 7- and a 10-term Cheung 2004 CCM as colour-science fits them: the reader applies them in linear RGB exactly as
    colour-science's own colour_correction_Cheung2004 does."""
    from colour.characterisation import colour_correction_Cheung2004, matrix_colour_correction_Cheung2004

    serials = list(reader.SERIALS[:2])
    rng = np.random.default_rng(1)
    chart_true = rng.uniform(0.02, 0.9, (60, 3))
    chart_cam = np.clip(chart_true @ np.array([[1.05, 0.03, 0], [0.02, 0.93, 0.01], [0, 0.04, 1.1]]).T ** 1.05, 0, 1)
    ccms = {s: matrix_colour_correction_Cheung2004(chart_cam, chart_true, t) for s, t in zip(serials, (7, 10), strict=True)}
    _calib(tmp_path / "021", serials)
    (tmp_path / "021" / "calibration" / "color_calibration.json").write_text(
        json.dumps({s: m.tolist() for s, m in ccms.items()}))
    frame = rng.integers(0, 256, (16, 12, 3), dtype=np.uint8)
    for s in serials:
        _write_mp4(tmp_path / "021" / "sequences" / "EXP-1-head" / "images" / f"cam_{s}.mp4", [frame])
    cams = reader.read_cameras(tmp_path, 21)
    src = reader.open_sequence(tmp_path, 21, "EXP-1-head")
    for s, t in zip(serials, (7, 10), strict=True):
        got = reader.read_frame(src, 0, cams[s])
        decoded = srgb_decode(reader.decode_video_frame(reader.frame_path(src, 0, s), 0).astype(np.float32) / 255.0)
        want = colour_correction_Cheung2004(decoded.reshape(-1, 3), chart_cam, chart_true, t).reshape(decoded.shape)
        assert cams[s].colour.matrix.shape == (3, t)
        assert np.allclose(got, want, atol=1e-5)
    (tmp_path / "021" / "calibration" / "color_calibration.json").write_text(json.dumps({serials[0]: np.eye(3, 6).tolist()}))
    with pytest.raises(reader.NersembleError, match="Cheung 2004 matrix"):
        reader.read_cameras(tmp_path, 21)  # 6 terms is no Cheung 2004 expansion


def test_v1_official_layout_with_srgb_colour_correction(tmp_path):
    """v1: camera_params.json at the participant root, frame_<t>/images-2x/, annotations/<SEQ>/color_correction/<serial>.npy
    applied to sRGB values as img @ A[:3, :3] + A[:3, 3] (clipped), half-resolution K."""
    serials = list(reader.SERIALS[:2])
    pdir = tmp_path / "018"
    k = np.array([[8000.0, 0, 1100], [0, 8000.0, 1604], [0, 0, 1]])
    pdir.mkdir()
    (pdir / "camera_params.json").write_text(json.dumps(
        {"world_2_cam": {s: orbit_camera((0.1, 0, 0), 1.0, 0.0, 10.0 * i).tolist() for i, s in enumerate(serials)},
         "intrinsics": k.tolist()}))
    rng = np.random.default_rng(2)
    img = rng.uniform(0, 1, (1604 // 20, 1100 // 20, 3))
    a = np.eye(4)
    a[:3, :3] = [[0.9, 0.05, 0], [0.02, 1.1, 0.0], [0, 0.03, 0.95]]
    a[:3, 3] = [0.02, -0.01, 0.0]
    for s in serials:
        write_png(pdir / "sequences" / "EMO-1-shout+laugh" / "frame_00000" / "images-2x" / f"cam_{s}.png", img, srgb=False)
    cc = pdir / "annotations" / "EMO-1-shout+laugh" / "color_correction"
    cc.mkdir(parents=True)
    np.save(cc / f"{serials[0]}.npy", a)
    assert reader.list_participants(tmp_path) == [18] and reader.participant_layout(tmp_path, 18) == "v1"
    cams = reader.read_cameras(tmp_path, 18, "EMO-1-shout+laugh")
    assert cams[serials[1]].colour is None  # no file: no correction
    src = reader.open_sequence(tmp_path, 18, "EMO-1-shout+laugh")
    got = reader.read_frame(src, 0, cams[serials[0]])
    q = np.round(img * 255) / 255
    want = srgb_decode(np.clip(q @ a[:3, :3] + a[:3, 3], 0, 1))
    assert np.allclose(got, want, atol=1e-5)
    assert np.allclose(reader.read_frame(src, 0, cams[serials[1]]), srgb_decode(q), atol=1e-5)
    kk = cams[serials[0]].K_for(img.shape[1], img.shape[0])
    assert np.allclose(kk[0, 0], 8000.0 * img.shape[1] / 2200) and np.allclose(kk[1, 2], 1604.0 * img.shape[0] / 3208)
    np.save(cc / f"{serials[1]}.npy", np.array([{"a": 1}], dtype=object), allow_pickle=True)
    with pytest.raises(reader.NersembleError, match="cannot read colour correction"):
        reader.read_cameras(tmp_path, 18, "EMO-1-shout+laugh")  # never unpickled


def _v2_participant(root, pid, sequences, serials, n_present=None):
    _calib(root / f"{pid:03d}", serials)
    frame = np.full((16, 12, 3), 128, np.uint8)
    for seq in sequences:
        d = root / f"{pid:03d}" / "sequences" / seq
        if seq == "BACKGROUND":
            for s in serials:
                d.mkdir(parents=True, exist_ok=True)
                (d / f"image_{s}.jpg").write_bytes(b"jpg")
            continue
        for s in serials[: n_present]:
            _write_mp4(d / "images" / f"cam_{s}.mp4", [frame])


def test_sequence_from_metadata_marks_never_background(tmp_path):
    serials = list(reader.SERIALS[:2])
    _v2_participant(tmp_path, 1, ["BACKGROUND", "EMO-1-shout+laugh"], serials)
    _v2_participant(tmp_path, 2, ["BACKGROUND", "EXP-1-head", "SEN-01-cramp_small_danger"], serials)
    _v2_participant(tmp_path, 3, ["BACKGROUND", "GLASSES"], serials)
    (tmp_path / "metadata_sequences.csv").write_text(
        "ID,wears_glasses,BACKGROUND,GLASSES,EXP-1-head,EMO-1-shout+laugh,SEN-01-cramp_small_danger\n"
        "1,,x,,,x,\n2,,x,,,,m\n3,,x,x,,,\n")
    (tmp_path / "metadata_participants.csv").write_text("ID,gender,age\n1,f,20-25\n2,m,30-35\n")
    rows = {r.pid: r for r in select_subjects(tmp_path, SelectionConfig(min_views=2))}
    assert rows[1].selected and rows[1].sequence == "EMO-1-shout+laugh"
    assert rows[2].selected and rows[2].sequence == "SEN-01-cramp_small_danger"  # EXP-1-head on disk, not marked
    assert not rows[3].selected
    assert "BACKGROUND" in rows[3].reason and "GLASSES" in rows[3].reason and "no usable face sequence" in rows[3].reason
    assert reader.read_participants(tmp_path)[2] == {"gender": "m", "age": "30-35"}


def test_partial_download_keeps_the_subject_above_min_views(tmp_path):
    serials = list(reader.SERIALS)
    _v2_participant(tmp_path, 5, ["EXP-2-eyes"], serials, n_present=14)
    row = select_subjects(tmp_path, SelectionConfig())[0]
    assert row.selected and row.sequence == "EXP-2-eyes"
    assert row.available_serials() == serials[:14] and row.views_missing.split(",") == serials[14:]
    row = select_subjects(tmp_path, SelectionConfig(min_views=15))[0]
    assert not row.selected and "14 camera(s)" in row.reason and "min views" not in row.frame_reason


def test_empty_build_fails_and_empty_release_does_not_verify(tmp_path, capsys):
    from nersemble_scan.cli import main

    serials = list(reader.SERIALS[:4])
    _v2_participant(tmp_path / "root", 7, ["EXP-1-head"], serials)  # 4 views < min 8
    rc = main(["-q", "build", "--nersemble", str(tmp_path / "root"), "--geometry", str(tmp_path), "--out",
               str(tmp_path / "rel"), "--detector", "none"])
    err = capsys.readouterr().err
    assert rc != 0 and "no subject to convert" in err and "007" in err
    assert main(["verify", str(tmp_path / "rel")]) == 1
