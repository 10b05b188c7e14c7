"""Per-view delighter plug-ins: turn one camera image into an albedo-like image before fusion.

- ``none``: the image as it is (for captures under uniform light, or when the SH fit does all the delighting).
- ``folder``: predictions computed elsewhere (e.g. by the paper's released model), read from
  ``DIR/<pid:03d>/cam_<serial>.{exr,png}`` in the raw camera frame (PNG = sRGB), or from aligned crops
  ``DIR/<pid:03d>/cam_<serial>_aligned.{exr,png}`` plus ``cam_<serial>_alignment.json`` (a ``datagen.align``
  alignment record), warped back with the stored matrix; pixels outside the crop get mask 0.
- ``torchscript``: a user-given TorchScript file (``torch.jit.load``) run on FFHQ-aligned crops (aligned with the
  mesh landmarks projected into the view): input (1, 3, S, S) float32 sRGB in [0, 1], output the same shape,
  sRGB albedo. **Trust caveat**: a TorchScript file is code; load only models from sources you trust. Nothing
  is ever downloaded: the path must exist locally.

A delighter returns ``(image (H, W, 3) linear float32, mask (H, W) in [0, 1] or None)``; the mask (where the
prediction is valid) lowers the fusion weight outside it.
"""

from __future__ import annotations

import json
import logging
from dataclasses import dataclass
from pathlib import Path
from typing import Protocol

import numpy as np

from datagen.align import Alignment, align_image, compute_alignment, unalign_image
from manifests.imageio import read_exr, read_png, srgb_decode, srgb_encode

log = logging.getLogger(__name__)

DELIGHTERS = ("none", "folder", "torchscript")


@dataclass(frozen=True)
class ViewContext:
    """What a delighter may know about a view: participant, serial, and the 68 landmarks projected into it
    (``landmarks_px`` (68, 2) continuous pixel coordinates, or None when the mesh has none)."""

    pid: int
    serial: str
    landmarks_px: np.ndarray | None = None


class Delighter(Protocol):
    name: str

    def __call__(self, image: np.ndarray, ctx: ViewContext) -> tuple[np.ndarray, np.ndarray | None]: ...


class NoneDelighter:
    name = "none"

    def __call__(self, image: np.ndarray, ctx: ViewContext) -> tuple[np.ndarray, np.ndarray | None]:
        return image, None


def _read_colour(path: Path) -> np.ndarray:
    if path.suffix.lower() == ".exr":
        return read_exr(path)[..., :3]
    img = read_png(path)
    return srgb_decode(np.repeat(img[..., None], 3, 2) if img.ndim == 2 else img[..., :3]).astype(np.float32)


class FolderDelighter:
    name = "folder"

    def __init__(self, folder: str | Path) -> None:
        self.folder = Path(folder)
        if not self.folder.is_dir():
            raise FileNotFoundError(f"{self.folder}: delighter folder not found (expected <pid:03d>/cam_<serial>.png)")

    def __call__(self, image: np.ndarray, ctx: ViewContext) -> tuple[np.ndarray, np.ndarray | None]:
        d = self.folder / f"{ctx.pid:03d}"
        h, w = image.shape[:2]
        for ext in (".exr", ".png"):
            raw = d / f"cam_{ctx.serial}{ext}"
            if raw.is_file():
                pred = _read_colour(raw)
                if pred.shape[:2] != (h, w):
                    raise ValueError(f"{raw}: prediction is {pred.shape[:2]}, the camera image is {(h, w)}")
                return pred, None
            aligned = d / f"cam_{ctx.serial}_aligned{ext}"
            if aligned.is_file():
                rec = d / f"cam_{ctx.serial}_alignment.json"
                if not rec.is_file():
                    raise FileNotFoundError(f"{rec}: missing; aligned predictions need their alignment record")
                al = Alignment.from_json(json.loads(rec.read_text()))
                if tuple(al.raw_shape_px) != (h, w):
                    raise ValueError(f"{rec}: alignment is for {al.raw_shape_px}, the camera image is {(h, w)}")
                pred = _read_colour(aligned)
                back = unalign_image(pred, al)
                mask = unalign_image(np.ones(pred.shape[:2], np.float32), al)
                return np.clip(back, 0.0, None).astype(np.float32), np.clip(mask, 0.0, 1.0)
        raise FileNotFoundError(f"{d}: no prediction cam_{ctx.serial}.{{exr,png}} or cam_{ctx.serial}_aligned.*")


class TorchScriptDelighter:
    name = "torchscript"

    def __init__(self, model_path: str | Path, size_px: int = 512) -> None:
        import torch

        p = Path(model_path)
        if not p.is_file():
            raise FileNotFoundError(f"{p}: TorchScript model not found (weights are never downloaded)")
        log.warning("loading TorchScript model %s: it is executable code, use only files you trust", p)
        self.model = torch.jit.load(str(p), map_location="cpu").eval()
        self.size_px = int(size_px)

    def __call__(self, image: np.ndarray, ctx: ViewContext) -> tuple[np.ndarray, np.ndarray | None]:
        import torch

        if ctx.landmarks_px is None:
            raise ValueError(f"camera {ctx.serial}: the torchscript delighter needs landmarks (geometry landmarks.json)")
        al = compute_alignment(ctx.landmarks_px, image.shape[:2], self.size_px)
        crop = np.clip(srgb_encode(np.clip(align_image(image, al), 0.0, 1.0)), 0.0, 1.0).astype(np.float32)
        with torch.no_grad():
            out = self.model(torch.from_numpy(crop.transpose(2, 0, 1)[None].copy()))
        pred = srgb_decode(np.clip(out[0].numpy().transpose(1, 2, 0), 0.0, 1.0)).astype(np.float32)
        back = unalign_image(pred, al)
        mask = unalign_image(np.ones(pred.shape[:2], np.float32), al)
        return np.clip(back, 0.0, None).astype(np.float32), np.clip(mask, 0.0, 1.0)


def make_delighter(name: str, path: str | Path | None = None) -> Delighter:
    """``none`` | ``folder`` (``path`` = predictions folder) | ``torchscript`` (``path`` = model file)."""
    if name == "none":
        return NoneDelighter()
    if name in ("folder", "torchscript") and path is None:
        raise ValueError(f"delighter {name!r} needs --delighter-path")
    if name == "folder":
        return FolderDelighter(path)
    if name == "torchscript":
        return TorchScriptDelighter(path)
    raise ValueError(f"unknown delighter {name!r}; choose one of {DELIGHTERS}")
