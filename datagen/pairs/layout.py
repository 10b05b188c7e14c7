"""Export a pair run in the paper's training layout so its public loaders read it unchanged.

Synthetic scans (the paper's ``SyntheticDataset``: ``{split}/*/align_image/*.png``, the other kinds by
replacing ``align_image`` in the path): ``{root}/{train|val}/{scan_id}/align_image/%05d.png``,
``align_diffuse/%05d.png``, ``mask/%05d.png`` (+ ``align_normal``, ``align_shadow_mask`` when produced); ``mask/``
is what that loader multiplies by, so it gets the face region in the paper's ``align_mask_face`` convention
(``face_mask``, :mod:`datagen.paper_masks`), or the skin mask for pairs that have none (analytic spheres, runs
made before it existed). ``align_mask_face/%05d.png`` holds the face region too, under the folder name the
FaceOLAT side uses, so both sources carry it in the same folder; only pairs that have a ``face_mask`` get it
(no skin mask stands in for it there).
FaceOLAT (``FaceOLATDataset``: ``{split}/align_image/*/*/*.png``, sub and camera from the two parent folders):
``{root}/{train|val}/align_image/{sub}/{CamXX}/{000..}.png``, ``align_diffuse/{sub}_{CamXX}.png``,
``align_mask_face/{sub}_{CamXX}.png`` (``face_mask``, the paper's face-region convention; the skin mask where a
pair has none), ``align_mask/{sub}_{CamXX}.png`` (whole-head matte);
one albedo and mask per subject-camera: its warp is shared.

Every file is an 8-bit PNG of mode RGB, as in the paper's files (its loaders multiply images by masks and
batch them with ``default_collate``, so a 1-channel mask does not stack with a 3-channel one): colour files
are hard links to the samples (copies across file systems); masks, stored grey in the samples, are written
as RGB with three equal channels. ``opendelight/checksums.sha256`` lists every exported file (``sha256sum -c``
format, paths relative to ``opendelight/``) and is itself listed in ``OUT/checksums.sha256``; ``datagen manifest
verify`` checks both (a missing, modified or stray exported file is a problem). An export replaces the files of
an earlier one. Docs: docs/consumers.md.
"""

from __future__ import annotations

from collections import defaultdict
from pathlib import Path

import numpy as np

from datagen.pairs.manifest import LAYOUT_DIR, layout_files, write_checksums
from manifests import link_or_copy, read_table, resolve_inside
from manifests.imageio import read_png, write_png

SPLIT_NAMES = {"train": "train", "eval": "val"}
# folder <- the first file kind of the row that it has (the face region before our skin mask)
SCAN_FOLDERS = {"align_image": ("image",), "align_diffuse": ("albedo",), "mask": ("face_mask", "mask"),
                "align_mask_face": ("face_mask",), "align_normal": ("normal",), "align_shadow_mask": ("shadow_mask",)}
OLAT_SHARED = {"align_diffuse": ("albedo",), "align_mask_face": ("face_mask", "mask"), "align_mask": ("head_mask",)}
MASK_KINDS = frozenset({"mask", "shadow_mask", "head_mask", "face_mask"})


def _first(row: dict, kinds: tuple[str, ...]) -> tuple[str, str] | None:
    return next(((k, row[f"{k}_path"]) for k in kinds if row.get(f"{k}_path")), None)


def _publish(root: Path, rel: str, kind: str, target: Path, written: set[Path]) -> None:
    written.add(target)
    source = resolve_inside(root, rel)
    if kind not in MASK_KINDS:
        link_or_copy(source, target)
        return
    grey = read_png(source)
    if grey.ndim == 3:
        grey = grey[..., 0]
    write_png(target, np.repeat(grey[..., None], 3, axis=2), srgb=False)  # 8-bit, exact: same 8-bit values


def export_opendelight(out_dir: str | Path, manifest_name: str = "manifest.parquet") -> Path:
    """Write ``OUT/opendelight/`` from the manifest; returns that folder."""
    root = Path(out_dir)
    rows = read_table(root / manifest_name, kind="pairs").to_pylist()
    layout = root / LAYOUT_DIR
    counters: dict[tuple, int] = defaultdict(int)
    written: set[Path] = set()
    for r in rows:
        split = SPLIT_NAMES[r["split"]]
        if r["source"] == "olat":
            key = ("olat", r["subject"], r["view"])
            k = counters[key]
            counters[key] += 1
            _publish(root, r["image_path"], "image", layout / split / "align_image" / r["subject"] / r["view"] / f"{k:03d}.png",
                     written)
            if k == 0:
                stem = f"{r['subject']}_{r['view']}.png"
                for folder, kinds in OLAT_SHARED.items():
                    if found := _first(r, kinds):
                        _publish(root, found[1], found[0], layout / split / folder / stem, written)
        else:
            key = ("scan", r["subject"])
            k = counters[key]
            counters[key] += 1
            for folder, kinds in SCAN_FOLDERS.items():
                if found := _first(r, kinds):
                    _publish(root, found[1], found[0], layout / split / r["subject"] / folder / f"{k:05d}.png", written)
    names = {t.relative_to(layout).as_posix() for t in written}
    for stale in set(layout_files(root)) - names:  # files of an earlier export that this one did not write
        (layout / stale).unlink()
    layout.mkdir(parents=True, exist_ok=True)
    write_checksums(layout, sorted(names))
    return layout
