"""`datagen eval`: score albedo predictions against a pair manifest with the paper's metric.

Each prediction ``PRED_DIR/<sample_id>.png`` (sRGB-encoded, 8 or 16 bit) or ``PRED_DIR/<sample_id>.exr``
(linear) is compared with the sample's ground-truth albedo inside its mask by ``datagen.metrics.evaluate``
(6-parameter per-channel fit in the mask, then PSNR / SSIM, LPIPS when its weights are local). Comparison
space: sRGB values by default (as the paper, which compares the PNGs of its layout); ``--space linear``
compares linear values (the ground truth's EXR when the manifest has one).

A missing prediction is reported and counted (``--strict``: exit 1); an unreadable or wrongly sized one is
an error naming the file and the expected size (exit 1). The JSON report holds every per-sample value.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import logging
from pathlib import Path
from typing import Any

import numpy as np

from manifests.cli_types import out_file
from manifests.pairs import PairRecord, manifest_file, read_colour, read_mask, read_pair_records

log = logging.getLogger(__name__)

SPACES = ("srgb", "linear")
PRED_SUFFIXES = (".png", ".exr")

EPILOG = """\
prediction files (one per evaluated sample, flat in PRED_DIR):
  PRED_DIR/<sample_id>.png   sRGB-encoded RGB PNG, 8 or 16 bit (alpha ignored)
  PRED_DIR/<sample_id>.exr   linear Rec.709 RGB EXR
  same size as the manifest's albedo; <sample_id> is the manifest's sample_id column
  (`datagen manifest stats DIR` summarises a manifest; the ids are also the folder names under DIR/samples/)

examples:
  datagen eval preds/ --manifest pairs_test                       # eval split, table on screen
  datagen eval preds/ --manifest pairs_test/manifest.parquet --out report.json --strict
  datagen eval preds/ --manifest pairs_test --split all --space linear --no-lpips

The metric (datagen/metrics.py): per image and channel, scale and bias fitted by least squares inside the
mask (mask > 0.5) map the prediction onto the ground truth; then PSNR and SSIM inside the mask and LPIPS
(AlexNet) when the `lpips` package and its weights are installed locally (nothing is downloaded).
"""


def load_eval_samples(manifest: str | Path, split: str) -> tuple[Path, list[PairRecord]]:
    """The rows of ``manifest`` (a file or its folder) in ``split`` (``train``/``eval``/``all``)."""
    mpath = manifest_file(manifest)
    return mpath, [r for r in read_pair_records(mpath) if split == "all" or r.split == split]


def read_ground_truth(sample: PairRecord, space: str) -> tuple[np.ndarray, np.ndarray]:
    """(albedo (H, W, 3) in ``space``, mask (H, W)) of one sample."""
    return read_colour(sample, "albedo", space), read_mask(sample)


class PredictionError(ValueError):
    """A prediction file that cannot be scored; the message names the file and the fix."""


def read_prediction(path: Path, space: str, expected_hw: tuple[int, int]) -> np.ndarray:
    """A prediction file in ``space`` as (H, W, 3) float; raises :class:`PredictionError` with the reason."""
    from manifests.imageio import ImageReadError, read_exr, read_png, srgb_decode, srgb_encode

    try:
        if path.suffix == ".exr":
            img = read_exr(path)
            linear = True
        else:
            img = read_png(path)
            linear = False
    except ImageReadError as exc:
        raise PredictionError(str(exc)) from exc
    if img.ndim != 3 or img.shape[2] != 3:
        raise PredictionError(f"{path}: expected an RGB image, got shape {img.shape}; write 3-channel predictions")
    h, w = expected_hw
    if img.shape[:2] != (h, w):
        raise PredictionError(
            f"{path}: size {img.shape[1]}x{img.shape[0]} (WxH) but the ground truth is {w}x{h}; "
            "write predictions at the manifest's resolution (aligned space)"
        )
    if not np.all(np.isfinite(img)):
        raise PredictionError(f"{path}: contains NaN or inf")
    if space == "srgb" and linear:
        return srgb_encode(img)
    if space == "linear" and not linear:
        return srgb_decode(img)
    return img


def find_prediction(pred_dir: Path, sample_id: str) -> Path | None:
    """``PRED_DIR/<sample_id>.png`` or ``.exr``; both present is an error (ambiguous)."""
    found = [pred_dir / f"{sample_id}{s}" for s in PRED_SUFFIXES if (pred_dir / f"{sample_id}{s}").is_file()]
    if len(found) > 1:
        raise PredictionError(f"{found[0]} and {found[1]} both exist; keep one prediction per sample")
    return found[0] if found else None


def evaluate_predictions(
    pred_dir: str | Path,
    manifest: str | Path,
    *,
    split: str = "eval",
    space: str = "srgb",
    with_lpips: bool = True,
    progress: bool = False,
) -> dict[str, Any]:
    """Score every prediction of ``split``; returns the report (summary per source and overall, per sample)."""
    from datagen.metrics import evaluate, lpips_status, summarize
    from manifests.progress import tqdm

    if space not in SPACES:
        raise ValueError(f"space must be one of {SPACES}, got {space!r}")
    pdir = Path(pred_dir)
    if not pdir.is_dir():
        raise FileNotFoundError(f"{pdir}: prediction folder not found")
    mpath, samples = load_eval_samples(manifest, split)
    if not samples:
        raise ValueError(f"{mpath}: no samples in split {split!r}; pick another with --split (train, eval, all)")
    per_sample: list[dict[str, Any]] = []
    missing: list[str] = []
    errors: list[dict[str, str]] = []
    results: dict[str, list] = {}
    lpips_ok, lpips_note = lpips_status() if with_lpips else (False, "LPIPS not requested (--no-lpips)")
    for s in tqdm(samples, desc="eval", unit="img", disable=not progress):
        try:
            pred_path = find_prediction(pdir, s.sample_id)
            if pred_path is None:
                missing.append(s.sample_id)
                continue
            gt, mask = read_ground_truth(s, space)
            pred = read_prediction(pred_path, space, gt.shape[:2])
            res = evaluate(pred, gt, mask, with_lpips=lpips_ok)
            if not lpips_ok:
                res = dataclasses.replace(res, lpips_note=lpips_note)
        except (PredictionError, ValueError) as exc:
            errors.append({"sample_id": s.sample_id, "error": str(exc)})
            continue
        results.setdefault(s.source, []).append(res)
        per_sample.append({"sample_id": s.sample_id, "source": s.source, "prediction": pred_path.name, **res.to_json()})
    known = {s.sample_id for s in samples}
    unmatched = sorted(
        p.name for p in pdir.iterdir() if p.suffix in PRED_SUFFIXES and p.is_file() and p.stem not in known
    )
    summary: dict[str, Any] = {}
    for source in sorted(results):
        summary[source] = summarize(results[source])
    everything = [r for rs in results.values() for r in rs]
    if everything:
        summary["all"] = summarize(everything)
    counts = _counts_by_source(samples, missing, errors)
    for source, c in counts.items():
        summary.setdefault(source, {}).update(c)
    report = {
        "manifest": str(mpath),
        "pred_dir": str(pdir),
        "split": split,
        "space": space,
        "samples_in_split": len(samples),
        "evaluated": len(everything),
        "missing": missing,
        "errors": errors,
        "unmatched_predictions": unmatched,
        "lpips_note": "" if lpips_ok else lpips_note,
        "summary": summary,
        "samples": per_sample,
    }
    return report


def _counts_by_source(samples: list[PairRecord], missing: list[str], errors: list[dict[str, str]]) -> dict[str, dict]:
    """Per source (and ``all``): samples in the split, missing, errors."""
    source_of = {s.sample_id: s.source for s in samples}
    out: dict[str, dict] = {}
    for key in sorted(set(source_of.values())) + ["all"]:
        def keep(sid: str, key: str = key) -> bool:
            return key == "all" or source_of[sid] == key

        out[key] = {
            "in_split": sum(1 for sid in source_of if keep(sid)),
            "missing_count": sum(1 for sid in missing if keep(sid)),
            "error_count": sum(1 for e in errors if keep(e["sample_id"])),
        }
    return out


def format_table(report: dict[str, Any]) -> str:
    """The per-source table (and the mean over all) as text."""

    def num(v: Any, fmt: str) -> str:
        return "-" if v is None else format(v, fmt)

    lines = [f"{'source':<10} {'images':>6} {'missing':>7} {'errors':>6} {'PSNR dB':>8} {'SSIM':>7} {'LPIPS':>7}"]
    for source, s in report["summary"].items():
        if source == "all":
            continue
        lines.append(_row(source, s, num))
    lines.append(_row("mean", report["summary"]["all"], num))
    return "\n".join(lines)


def _row(name: str, s: dict[str, Any], num) -> str:
    psnr = num(s.get("psnr_db_mean"), ".2f")
    if s.get("psnr_inf_count"):  # identical images: PSNR is +inf, kept out of the mean
        psnr = "inf" if s.get("psnr_db_mean") is None else f"{psnr} (+{s['psnr_inf_count']} inf)"
    return (
        f"{name:<10} {s.get('images', 0):>6} {s['missing_count']:>7} {s['error_count']:>6} {psnr:>8} "
        f"{num(s.get('ssim_mean'), '.4f'):>7} {num(s.get('lpips_mean'), '.4f'):>7}"
    )


def _cmd_eval(args: argparse.Namespace) -> int:
    from manifests import atomic_write

    report = evaluate_predictions(
        args.pred_dir,
        args.manifest,
        split=args.split,
        space=args.space,
        with_lpips=not args.no_lpips,
        progress=not args.no_progress,
    )
    print(
        f"{report['evaluated']} of {report['samples_in_split']} {args.split} samples evaluated "
        f"({args.space} values, fit + mask metric of datagen/metrics.py)"
    )
    print(format_table(report))
    if report["lpips_note"]:
        print(report["lpips_note"])
    for sid in report["missing"][:10]:
        print(f"missing prediction: {Path(args.pred_dir) / sid}.png (or .exr)")
    if len(report["missing"]) > 10:
        print(f"... and {len(report['missing']) - 10} more missing")
    for e in report["errors"]:
        print(f"error: {e['error']}")
    if report["unmatched_predictions"]:
        print(
            f"{len(report['unmatched_predictions'])} file(s) in {args.pred_dir} match no {args.split} sample "
            f"(e.g. {report['unmatched_predictions'][0]})"
        )
    if args.out is not None:
        atomic_write(args.out, json.dumps(report, indent=2, sort_keys=True, allow_nan=False) + "\n")
        print(f"report {args.out}")
    if report["errors"]:
        return 1
    if args.strict and report["missing"]:
        print(f"--strict: {len(report['missing'])} prediction(s) missing")
        return 1
    return 0


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser(
        "eval",
        help="score albedo predictions against a pair manifest (the paper's masked, colour-fitted metric)",
        description="Score albedo predictions in PRED_DIR against the ground truth of a pair manifest.",
        epilog=EPILOG,
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    p.add_argument("pred_dir", type=Path, metavar="PRED_DIR", help="folder of <sample_id>.png / <sample_id>.exr")
    p.add_argument("--manifest", required=True, type=Path, help="manifest.parquet, or the dataset folder holding it")
    p.add_argument("--split", choices=["eval", "train", "all"], default="eval", help="rows to score (default eval)")
    p.add_argument("--space", choices=SPACES, default="srgb",
                   help="compare sRGB values (default, as the paper) or linear values")
    p.add_argument("--out", type=out_file, default=None, help="write the JSON report (per-sample values) to this file")
    p.add_argument("--strict", action="store_true", help="exit 1 when any prediction is missing")
    p.add_argument("--no-lpips", action="store_true", help="skip LPIPS even when its weights are available")
    p.add_argument("--no-progress", action="store_true", help="no progress bar")
    p.set_defaults(func=_cmd_eval)

