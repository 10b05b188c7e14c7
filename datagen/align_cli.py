"""`datagen align IMAGE... --out DIR`: FFHQ-style alignment of real photos (landmark detector + warp)."""

from __future__ import annotations

import argparse
import json
import logging
from pathlib import Path

import numpy as np

from manifests.cli_types import float_range, int_range, out_dir

log = logging.getLogger(__name__)

ALIGNMENT_SCHEMA = "opendelight.alignment/1"

EPILOG = """\
examples:
  datagen align photo.jpg --out aligned/                 # aligned/photo.png + aligned/alignment.json
  datagen align shots/*.png --out aligned/ --size 1024 --border-scale 1.0   # plain FFHQ crop
  datagen align shots/*.png --out aligned/ --masks       # also aligned/<name>_mask.png (landmark skin mask)
                                                         # and aligned/<name>_face_mask.png (the paper's face region)

alignment.json holds, per image, the 68 iBUG landmarks (raw and aligned, continuous pixel coordinates: the
top-left pixel's centre is (0.5, 0.5)), the 3x3 matrix raw -> aligned, the crop quad and the detector; warp a
prediction back with datagen.align.unalign_image(pred, Alignment.from_json(rec["alignment"])).
Images without a face are listed under "skipped" and do not stop the run. See docs/alignment.md.
The folder is written whole (staged beside it, then swapped in; an earlier alignment there is replaced, a
folder holding other files is refused) and by one run at a time (lock .DIR.lock beside it).
"""


def register(sub: argparse._SubParsersAction) -> None:
    from datagen.align import DEFAULT_BORDER_SCALE, DEFAULT_SIZE_PX
    from datagen.landmarks import available_detectors

    p = sub.add_parser(
        "align",
        help="detect landmarks and FFHQ-align photos",
        description="Detect 68 face landmarks and warp each photo to an S x S FFHQ-style crop.",
        epilog=EPILOG,
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    p.add_argument("images", nargs="+", type=Path, metavar="IMAGE", help="PNG/JPEG photos (sRGB)")
    p.add_argument("--out", required=True, type=out_dir, help="output folder")
    p.add_argument("--border-scale", type=float_range(0.1, 4.0), default=DEFAULT_BORDER_SCALE,
                   help=f"crop size factor in [0.1, 4]; 1.0 is FFHQ, the paper uses {DEFAULT_BORDER_SCALE} (default)")
    p.add_argument("--size", type=int_range(8, 8192), default=DEFAULT_SIZE_PX,
                   help=f"output side, 8-8192 px (default {DEFAULT_SIZE_PX})")
    p.add_argument("--detector", default="mediapipe", choices=available_detectors(), help="landmark detector")
    p.add_argument("--masks", action="store_true",
                   help="also write each aligned image's landmark skin mask (<name>_mask.png) and its face-region "
                        "mask in the paper's align_mask_face convention (<name>_face_mask.png)")
    p.add_argument("--bits", type=int, choices=(8, 16), default=8, help="PNG bit depth of the aligned images")
    p.set_defaults(func=_cmd_align)


def _output_names(paths: list[Path]) -> list[str]:
    """Unique output stems: the file stem, suffixed _2, _3 ... on collisions (order of the arguments)."""
    used: set[str] = set()
    names = []
    for p in paths:
        stem = p.stem or "image"
        name, n = stem, 1
        while name in used:  # also skips a suffixed name that another input already has (a.png, x/a.png, a_2.png)
            n += 1
            name = f"{stem}_{n}"
        used.add(name)
        names.append(name)
    return names


def align_files(
    images: list[Path],
    out_dir: Path,
    *,
    size_px: int,
    border_scale: float,
    detector_name: str = "mediapipe",
    masks: bool = False,
    bits: int = 8,
    progress: bool = True,
) -> dict:
    """Align each image, write PNGs and ``out_dir/alignment.json``; returns the JSON record."""
    from datagen import align as al
    from datagen.face_masks import skin_mask
    from datagen.landmarks import get_detector
    from datagen.paper_masks import PersonSegmenter, paper_face_mask
    from manifests import atomic_write, sha256_file
    from manifests.imageio import ImageReadError, read_png, write_png
    from manifests.progress import tqdm

    if not 0.1 <= border_scale <= 4.0:
        raise ValueError(f"--border-scale {border_scale} is outside [0.1, 4]")
    if size_px < 8:
        raise ValueError(f"--size {size_px} is too small (>= 8)")
    out_dir.mkdir(parents=True, exist_ok=True)
    records, skipped = [], []
    det = get_detector(detector_name)
    segmenter = PersonSegmenter() if masks else None
    try:
        names = _output_names(images)
        for path, name in tqdm(list(zip(images, names, strict=True)), desc="align", unit="img", disable=not progress):
            try:
                img = read_png(path)
            except ImageReadError as exc:
                skipped.append({"source": str(path), "reason": f"unreadable: {exc}"})
                log.warning("%s: skipped (unreadable image)", path)
                continue
            faces = det.detect(img)
            if not faces:
                skipped.append({"source": str(path), "reason": "no face found"})
                log.warning("%s: skipped (no face found)", path)
                continue
            lm = faces[0]
            a = al.compute_alignment(lm, img.shape[:2], size_px=size_px, border_scale=border_scale)
            aligned = np.clip(al.align_image(img, a), 0.0, 1.0)
            if aligned.ndim == 2:
                aligned = np.repeat(aligned[..., None], 3, axis=2)
            out_png = out_dir / f"{name}.png"
            digest = write_png(out_png, aligned, srgb=False, bits=bits)  # values are already sRGB-encoded
            lm_aligned = al.transform_points(a.raw_to_aligned, lm)
            rec = {
                "source": str(path),
                "source_sha256": sha256_file(path),
                "image": out_png.name,
                "image_sha256": digest,
                "faces_found": len(faces),
                "landmarks_px": np.round(lm, 4).tolist(),
                "landmarks_aligned_px": np.round(lm_aligned, 4).tolist(),
                "alignment": a.to_json(),
            }
            if masks:
                m = skin_mask(lm_aligned, (size_px, size_px))
                out_mask = out_dir / f"{name}_mask.png"
                rec["mask"] = out_mask.name
                rec["mask_sha256"] = write_png(out_mask, m, srgb=False, bits=8)
                face = paper_face_mask(aligned, lm_aligned, matte=segmenter.matte(aligned))
                out_face = out_dir / f"{name}_face_mask.png"
                rec["face_mask"] = out_face.name
                rec["face_mask_sha256"] = write_png(out_face, face, srgb=False, bits=8)
            records.append(rec)
    finally:
        if segmenter is not None:
            segmenter.close()
        close = getattr(det, "close", None)
        if callable(close):
            close()
    doc = {
        "schema": ALIGNMENT_SCHEMA,
        "detector": {"name": det.name, "version": str(getattr(det, "version", ""))},
        "size_px": int(size_px),
        "border_scale": float(border_scale),
        "pixel_convention": "continuous; pixel (0,0) centre at (0.5,0.5); raw_to_aligned maps raw to aligned",
        "images": records,
        "skipped": skipped,
    }
    atomic_write(out_dir / "alignment.json", json.dumps(doc, indent=1) + "\n")
    return doc


def _cmd_align(args: argparse.Namespace) -> int:
    missing = [str(p) for p in args.images if not p.is_file()]
    if missing:
        raise FileNotFoundError(f"no such image: {', '.join(missing)}")
    from manifests.writers import staged_output

    with staged_output(args.out, "alignment.json") as stage:  # written whole, one writer per --out
        doc = align_files(
            list(args.images), stage, size_px=args.size, border_scale=args.border_scale,
            detector_name=args.detector, masks=args.masks, bits=args.bits,
        )
    for s in doc["skipped"]:
        print(f"skipped {s['source']}: {s['reason']}")
    print(f"aligned {len(doc['images'])} of {len(args.images)} images -> {args.out / 'alignment.json'}")
    return 0 if doc["images"] else 1
