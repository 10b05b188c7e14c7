"""Our `--layout opendelight` export read the way the paper's own training code reads it.

The paper's loaders (OpenDelight, dataset/mix_dataset.py and dataset/detail_enhance_dataset.py) are
reimplemented here from their contract, not from our code: their glob patterns and path derivations,
torchvision's ``ToTensor`` shape rules (channels = the PIL mode's bands, uint8 divided by 255, other modes
left as integers), ``img * mask`` and ``default_collate``. A batch mixing our synthetic export with the
paper's own FaceOLAT files (``../shared/fixtures/faceolat_example``) must stack, and every file must have the
name pattern, size, bit depth and PNG colour type of the paper's.
"""

from __future__ import annotations

import glob
import os
import struct
from pathlib import Path

import numpy as np
import pytest
import torch
from PIL import Image
from torch.utils.data import default_collate

from datagen.cli import main as datagen_main
from manifests import read_table
from manifests.imageio import read_png

pytestmark = pytest.mark.mitsuba

RES = 512  # the paper's size: its SyntheticDataset returns zeros(3, 512, 512) for a missing file


def png_header(path: str | Path) -> tuple[int, int, int, int]:
    """(width, height, bit depth, colour type) from the PNG's IHDR chunk (2 = RGB, 0 = grey, 6 = RGBA)."""
    data = Path(path).read_bytes()[:33]
    assert data[:8] == b"\x89PNG\r\n\x1a\n" and data[12:16] == b"IHDR", f"{path} is not a PNG"
    width, height, depth, colour = struct.unpack(">IIBB", data[16:26])
    return width, height, depth, colour


def to_tensor(path: str) -> torch.Tensor:
    """torchvision.transforms.ToTensor on ``Image.open(path)``: (bands, H, W); uint8 → float / 255."""
    img = Image.open(path)
    dtypes = {"I": np.int32, "I;16": np.int16, "F": np.float32}
    arr = np.array(img, dtypes.get(img.mode, np.uint8), copy=True)
    if img.mode == "1":
        arr = 255 * arr
    t = torch.from_numpy(arr).view(img.size[1], img.size[0], len(img.getbands())).permute(2, 0, 1).contiguous()
    return t.float().div(255) if t.dtype == torch.uint8 else t


def faceolat_items(data_root: str | Path, split: str) -> list[dict]:
    """FaceOLATDataset: ``{split}/align_image/*/*/*.png``; sub and camera from the two parent folders."""
    root = os.path.join(str(data_root), split)
    items = []
    for img_pth in sorted(glob.glob(os.path.join(root, "align_image", "*", "*", "*.png"))):
        cam_id = os.path.basename(os.path.dirname(img_pth))
        sub_id = os.path.basename(os.path.dirname(os.path.dirname(img_pth)))
        mask = to_tensor(os.path.join(root, "align_mask_face", f"{sub_id}_{cam_id}.png"))
        gt = to_tensor(os.path.join(root, "align_diffuse", f"{sub_id}_{cam_id}.png"))
        img = to_tensor(img_pth)
        items.append({"img": img * mask, "gt": gt * mask, "mask": mask, "data_source": 1})
    return items


def synthetic_items(data_root: str | Path, split: str, enhancer: bool = False) -> list[dict]:
    """SyntheticDataset (both of the paper's): ``{split}/*/align_image/*.png``; other kinds by replacing
    ``align_image`` in the path; a missing file is zeros(3, 512, 512)."""

    def load(p: str) -> torch.Tensor:
        return to_tensor(p) if os.path.exists(p) else torch.zeros(3, 512, 512)

    items = []
    for img_pth in sorted(glob.glob(os.path.join(str(data_root), split, "*", "align_image", "*.png"))):
        mask = load(img_pth.replace("align_image", "mask"))
        item = {"img": load(img_pth) * mask, "gt": load(img_pth.replace("align_image", "align_diffuse")) * mask, "mask": mask}
        if enhancer:
            item["shadow_mask"] = (load(img_pth.replace("align_image", "align_shadow_mask")) * mask)[:1]
            item["normal"] = load(img_pth.replace("align_image", "align_normal")) * mask
        else:
            item["data_source"] = 0
        items.append(item)
    return items


@pytest.fixture(scope="module")
def synthetic_export(builtin_library, tmp_path_factory):
    root = tmp_path_factory.mktemp("paper_layout")
    assert datagen_main(["-q", "scan", "synth", "--out", str(root / "scans"), "--count", "2", "--seed", "3", "--texture-size", "128"]) == 0
    args = ["-q", "pairs", "scans", "--scans", str(root / "scans"), "--hdri", str(builtin_library), "--out", str(root / "out"),
            "--per-scan", "1", "--resolution", str(RES), "--spp", "1", "--denoise", "none", "--layout", "opendelight", "--no-progress"]  # fmt: skip
    assert datagen_main(args) == 0
    return root / "out"


def test_synthetic_export_collates_with_the_papers_faceolat_files(synthetic_export, shared_fixtures):
    real_root = shared_fixtures / "faceolat_example"
    ours = synthetic_export / "opendelight"
    for split in ("train", "val"):  # two scans at the default fraction: one each side
        syn = synthetic_items(ours, split)
        real = faceolat_items(real_root, split)
        assert len(syn) == 1 and len(real) == 24
        batch = default_collate([syn[0], real[0], real[-1]])
        assert batch["img"].shape == batch["gt"].shape == batch["mask"].shape == (3, 3, RES, RES)
        assert batch["data_source"].tolist() == [0, 1, 1]
        # the mask is the manifest's grey face-region mask (face_mask: the convention of the paper's align_mask_face)
        # in all three channels, so img * mask keeps its meaning and both sources share one convention
        row = next(r for r in read_table(synthetic_export / "manifest.parquet").to_pylist() if r["split"] == ("eval" if split == "val" else "train"))
        grey = torch.from_numpy(read_png(synthetic_export / row["face_mask_path"]))
        assert torch.equal(batch["mask"][0], grey.expand(3, RES, RES))
        assert 0.05 < float(grey.mean()) < 0.9
        # the same face region under the folder name of the FaceOLAT side (align_mask_face), mask/ unchanged
        faces = sorted((ours / split).glob(f"{row['subject']}/align_mask_face/*.png"))
        assert [f.name for f in faces] == [f.name for f in sorted((ours / split).glob(f"{row['subject']}/mask/*.png"))]
        for f in faces:
            assert f.read_bytes() == (f.parent.parent / "mask" / f.name).read_bytes(), f
            face = torch.from_numpy(read_png(f))
            assert face.shape == (RES, RES, 3) and all(torch.equal(face[..., c], grey) for c in range(3))
    listed = {line.split("  ", 1)[1] for line in (ours / "checksums.sha256").read_text().splitlines()}
    exported = {f.relative_to(ours).as_posix() for f in ours.rglob("*.png")}
    assert exported == listed and any("/align_mask_face/" in n for n in listed)  # the new folder is verifiable
    from datagen.pairs.manifest import verify

    assert verify(synthetic_export) == []
    enh = synthetic_items(ours, "train", enhancer=True)
    batch = default_collate(enh * 2)
    assert batch["shadow_mask"].shape == (2, 1, RES, RES) and batch["normal"].shape == (2, 3, RES, RES)


def test_every_file_has_the_papers_name_size_depth_and_mode(synthetic_export, shared_fixtures):
    real = png_header(next((shared_fixtures / "faceolat_example" / "train" / "align_mask").iterdir()))
    assert real == (512, 512, 8, 2)  # the paper's masks: 8-bit RGB
    for folder in ("align_image", "align_diffuse", "align_mask", "align_mask_face"):
        for f in (shared_fixtures / "faceolat_example").glob(f"*/{folder}/**/*.png"):
            assert png_header(f) == real, f
    files = sorted((synthetic_export / "opendelight").glob("*/*/*/*.png"))
    folders = {f.parent.name for f in files}
    assert folders == {"align_image", "align_diffuse", "mask", "align_mask_face", "align_normal", "align_shadow_mask"}
    for f in files:
        assert png_header(f) == (RES, RES, 8, 2), f
        assert len(f.stem) == 5 and f.stem.isdigit(), f  # the paper's "%05d.png"
