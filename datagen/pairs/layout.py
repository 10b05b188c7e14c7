"""Export a pair run in the paper's training layout so its public loaders read it unchanged.

Synthetic scans: ``{root}/{train|val}/{scan_id}/align_image/%05d.png``, ``align_diffuse/%05d.png``,
``mask/%05d.png`` (+ ``align_normal``, ``align_shadow_mask`` when produced).
FaceOLAT: ``{root}/{train|val}/align_image/{sub}/{CamXX}/{000..}.png``, ``align_diffuse/{sub}_{CamXX}.png``,
``align_mask_face/{sub}_{CamXX}.png`` (one albedo and mask per subject-camera: its warp is shared).
Files are hard links to the samples (copies across file systems).
"""

from __future__ import annotations

from collections import defaultdict
from pathlib import Path

from manifests import link_or_copy, read_table, resolve_inside

LAYOUT_DIR = "opendelight"
SPLIT_NAMES = {"train": "train", "eval": "val"}
SCAN_FOLDERS = {"image": "align_image", "albedo": "align_diffuse", "mask": "mask", "normal": "align_normal", "shadow_mask": "align_shadow_mask"}


def export_opendelight(out_dir: str | Path, manifest_name: str = "manifest.parquet") -> Path:
    """Write ``OUT/opendelight/`` from the manifest; returns that folder."""
    root = Path(out_dir)
    rows = read_table(root / manifest_name, kind="pairs").to_pylist()
    layout = root / LAYOUT_DIR
    counters: dict[tuple, int] = defaultdict(int)
    for r in rows:
        split = SPLIT_NAMES[r["split"]]
        if r["source"] == "olat":
            key = ("olat", r["subject"], r["view"])
            k = counters[key]
            counters[key] += 1
            link_or_copy(resolve_inside(root, r["image_path"]), layout / split / "align_image" / r["subject"] / r["view"] / f"{k:03d}.png")
            if k == 0:
                stem = f"{r['subject']}_{r['view']}.png"
                link_or_copy(resolve_inside(root, r["albedo_path"]), layout / split / "align_diffuse" / stem)
                link_or_copy(resolve_inside(root, r["mask_path"]), layout / split / "align_mask_face" / stem)
        else:
            key = ("scan", r["subject"])
            k = counters[key]
            counters[key] += 1
            for kind, folder in SCAN_FOLDERS.items():
                rel = r.get(f"{kind}_path")
                if rel:
                    link_or_copy(resolve_inside(root, rel), layout / split / r["subject"] / folder / f"{k:05d}.png")
    return layout
