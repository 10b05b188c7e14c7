"""Geometry cleaning + xatlas UVs, delighter plug-ins (folder with alignment, torchscript), frame choice."""

from __future__ import annotations

import json

import numpy as np
import pytest

from datagen.align import align_image, compute_alignment
from manifests.imageio import srgb_decode, srgb_encode, write_exr, write_png
from nersemble_scan import reader
from nersemble_scan.delight import FolderDelighter, TorchScriptDelighter, ViewContext
from nersemble_scan.geometry import load_subject_mesh
from nersemble_scan.select import SelectionConfig, choose_frame
from renderers.camera import orbit_camera, project_points
from renderers.synth_scan import synth_head


def test_mesh_without_uvs_is_cleaned_and_unwrapped(tmp_path):
    import trimesh

    sphere = trimesh.creation.icosphere(subdivisions=2, radius=0.1)
    v, f = np.asarray(sphere.vertices), np.asarray(sphere.faces)
    speck = np.array([[0.3, 0, 0], [0.301, 0, 0], [0.3, 0.001, 0]])  # a tiny floating component
    dup_v = np.vstack([v, v[:10], speck])  # 10 duplicated vertices, referenced by some faces
    f2 = f.copy()
    f2[:5] = np.where(f2[:5] < 10, f2[:5] + len(v), f2[:5])
    faces = np.vstack([f2, f[:3], [[len(dup_v) - 3, len(dup_v) - 2, len(dup_v) - 1]]])  # 3 duplicate faces + speck
    path = tmp_path / "007.ply"
    trimesh.Trimesh(dup_v, faces, process=False).export(path)
    mesh = load_subject_mesh(path)
    assert "UVs from xatlas" in mesh.notes and any("pymeshlab" in n for n in mesh.notes)
    n_src = int(mesh.source_vertex_ids.max()) + 1
    assert n_src == len(v) and len(mesh.faces) == len(f)  # duplicates merged, speck removed
    assert mesh.uvs.min() >= 0 and mesh.uvs.max() <= 1
    assert np.allclose(np.linalg.norm(mesh.vertices_m, axis=1), 0.1, atol=1e-6)
    # outward normals survive the round trip
    assert np.all(np.sum(mesh.normals * mesh.vertices_m, axis=1) > 0)


def _view_setup():
    head = synth_head(1, texture_size_px=32, resolution=32)
    h, w = 120, 82
    k = np.array([[h / 0.36, 0, w / 2], [0, h / 0.36, h / 2], [0, 0, 1.0]])
    lm = project_points(k, orbit_camera((0, 0, 0), 1.0, 0.0, 0.0), head.landmarks68_m)[0]
    yy, xx = np.mgrid[0:h, 0:w] / float(h)
    img = np.stack([0.2 + 0.5 * xx, 0.1 + 0.6 * yy, 0.4 + 0.2 * np.sin(6 * xx + 3 * yy)], -1).astype(np.float32)
    return img, lm


def test_folder_delighter_warps_aligned_predictions_back(tmp_path):
    img, lm = _view_setup()
    al = compute_alignment(lm, img.shape[:2], 64)
    pred = np.clip(align_image(img, al), 0, 1) * 0.5
    d = tmp_path / "003"
    write_exr(d / "cam_222200036_aligned.exr", pred.astype(np.float32))
    (d / "cam_222200036_alignment.json").write_text(json.dumps(al.to_json()))
    out, mask = FolderDelighter(tmp_path)(img, ViewContext(3, "222200036", lm))
    inside = mask > 0.99
    assert 0.2 < inside.mean() and (mask < 0.01).any()  # the crop covers the face, not the whole frame
    err = np.abs(out[inside] - 0.5 * img[inside])
    assert np.median(err) < 0.005 and np.quantile(err, 0.95) < 0.02  # aligned, halved, warped back with the stored matrix
    with pytest.raises(FileNotFoundError, match="no prediction"):
        FolderDelighter(tmp_path)(img, ViewContext(3, "222200037", lm))


def test_torchscript_delighter_runs_a_local_model(tmp_path):
    import torch

    class Half(torch.nn.Module):
        def forward(self, x: torch.Tensor) -> torch.Tensor:
            return x * 0.5

    path = tmp_path / "model.pt"
    torch.jit.script(Half()).save(str(path))
    img, lm = _view_setup()
    out, mask = TorchScriptDelighter(path, size_px=64)(img, ViewContext(1, "222200036", lm))
    inside = mask > 0.99
    assert inside.mean() > 0.2 and (mask < 0.01).any()
    want = srgb_decode(0.5 * srgb_encode(img))  # the model halves sRGB values
    assert np.median(np.abs(out[inside] - want[inside])) < 0.005
    with pytest.raises(FileNotFoundError, match="never downloaded"):
        TorchScriptDelighter(tmp_path / "missing.pt")


def _face(mouth_gap: float, eye_h: float) -> np.ndarray:
    lm = np.zeros((68, 2))
    for o, cx in ((36, -30.0), (42, 30.0)):
        lm[o:o + 6] = [[cx - 10, 0], [cx - 3, -eye_h], [cx + 3, -eye_h], [cx + 10, 0], [cx + 3, eye_h], [cx - 3, eye_h]]
    lm[48], lm[54] = [-20, 50], [20, 50]
    for a, b, x in ((61, 67, -6), (62, 66, 0), (63, 65, 6)):
        lm[a], lm[b] = [x, 50 - mouth_gap / 2], [x, 50 + mouth_gap / 2]
    return lm


def test_neutral_frame_chosen_from_landmarks(tmp_path):
    serials = list(reader.SERIALS[:2])
    pdir = tmp_path / "009"
    (pdir / "calibration").mkdir(parents=True)
    w2c = {s: orbit_camera((0, 0, 0), 1.0, 0.0, 10.0 * i).tolist() for i, s in enumerate(serials)}
    (pdir / "calibration" / "camera_params.json").write_text(json.dumps(
        {"world_2_cam": w2c, "intrinsics": np.diag([5000.0, 5000.0, 1.0]).tolist()}))
    gaps = {0: 9.0, 10: 0.3, 20: 4.0}  # frame 10 has the closed mouth
    for t, g in gaps.items():
        for s in serials:
            write_png(pdir / "sequences" / "FREE" / f"frame_{t:05d}" / "images" / f"cam_{s}.png",
                      np.full((8, 6, 3), g / 10.0), srgb=False)

    def detector(image):  # a stand-in detector: mouth gap encoded in the image value
        return _face(float(np.round(srgb_encode(image).mean() * 10.0, 1)), 3.0)

    frame, why = choose_frame(tmp_path, 9, "FREE", SelectionConfig(stride=1), detector)  # every available frame
    assert frame == 10 and "neutral criterion" in why
    frame, why = choose_frame(tmp_path, 9, "FREE", SelectionConfig(frames={9: 20}), detector)
    assert (frame, why) == (20, "given per subject")
