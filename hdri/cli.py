"""`datagen hdri index|show`: build and inspect an HDRI library."""

from __future__ import annotations

import argparse
import logging
import time
from pathlib import Path

from manifests.cli_types import InputError, fraction, int_range, nonneg_int, out_dir

log = logging.getLogger(__name__)

INDEX_EPILOG = """\
examples:
  datagen hdri index --builtin --out lib              # the 8 CC0 maps Blender ships
  datagen hdri index ~/hdris --out lib --eval-count 100 --licence "CC0 (Poly Haven)"
  datagen hdri index archive/ --out lib --strict      # archive/{high,med,low}/*.exr keeps its classes

writes lib/hdri.parquet, lib/maps/, lib/library.png (contact sheet), lib/README.md (card),
lib/rejected.json. Indexing the same inputs twice gives identical tables.
"""


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("hdri", help="build and inspect HDRI libraries", description="HDRI libraries.")
    hsub = p.add_subparsers(dest="hdri_command", metavar="ACTION", required=True)

    idx = hsub.add_parser(
        "index",
        help="validate, classify and split equirect maps into a library",
        epilog=INDEX_EPILOG,
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    idx.add_argument("sources", nargs="*", metavar="SRC", help=".exr/.hdr files or folders (searched recursively)")
    idx.add_argument("--out", required=True, type=out_dir, help="library folder to write (new or existing folder)")
    idx.add_argument("--builtin", action="store_true", help="add the eight CC0 Poly Haven maps shipped with bpy")
    g = idx.add_mutually_exclusive_group()
    g.add_argument("--eval-fraction", type=fraction, default=None, help="share of maps in eval, in [0, 1] (default 0.2)")
    g.add_argument("--eval-count", type=nonneg_int, default=None,
                   help="exact number of eval maps, >= 0 (the paper: 100 of 473)")
    idx.add_argument("--min-width", type=int_range(8, 1 << 16), default=64,
                     help="reject maps narrower than this, 8-65536 px (default 64)")
    idx.add_argument("--licence", default=None, help="licence of the maps in SRC, written to the card")
    idx.add_argument("--strict", action="store_true", help="exit with status 2 if any file is rejected")
    idx.set_defaults(func=_cmd_index)

    show = hsub.add_parser("show", help="print a library's table")
    show.add_argument("dir", type=Path, help="library folder (with hdri.parquet)")
    show.add_argument("--split", choices=["train", "eval"], default=None)
    show.set_defaults(func=_cmd_show)


def _cmd_index(args: argparse.Namespace) -> int:
    from hdri.library import IndexConfig, find_hdri_files, index_library

    kwargs: dict = {"min_width_px": args.min_width}
    if args.eval_count is not None:
        kwargs.update(eval_count=args.eval_count, eval_fraction=None)
    elif args.eval_fraction is not None:
        kwargs.update(eval_fraction=args.eval_fraction)
    if args.licence:
        kwargs["licence"] = args.licence
    if not args.sources and not args.builtin:
        raise InputError("SRC", "no maps given", "give at least one .exr/.hdr file or folder, or --builtin")
    for src in args.sources:  # checked before --out is created
        if not Path(src).exists():
            raise FileNotFoundError(2, "no such file or folder", src)
        if Path(src).is_dir() and not find_hdri_files([src]):
            raise ValueError(f"{src}: no .exr or .hdr maps in this folder (searched recursively); "
                             "point SRC at the maps, or pass --builtin")
    start = time.perf_counter()
    result = index_library(args.sources, args.out, IndexConfig(**kwargs), builtin=args.builtin)
    seconds = time.perf_counter() - start
    counts = {c: sum(1 for r in result.rows if r["frequency_class"] == c) for c in ("high", "med", "low")}
    n_eval = sum(1 for r in result.rows if r["split"] == "eval")
    print(
        f"indexed {len(result.rows)} maps in {seconds:.1f} s: high {counts['high']}, med {counts['med']}, "
        f"low {counts['low']}; train {len(result.rows) - n_eval}, eval {n_eval}; rejected {len(result.rejected)}"
    )
    for rej in result.rejected:
        print(f"  rejected {rej['source']}: {rej['reason']}")
    if result.agreement:
        print(f"  score agrees with the given classes on {result.agreement['agreement']:.0%} of {result.agreement['n']}")
    print(f"table {args.out / 'hdri.parquet'}, contact sheet {args.out / 'library.png'}, card {args.out / 'README.md'}")
    return 2 if (args.strict and result.rejected) else 0


def _cmd_show(args: argparse.Namespace) -> int:
    from hdri.library import load_library

    entries = load_library(args.dir)
    if args.split:
        entries = [e for e in entries if e.split == args.split]
    entries.sort(key=lambda e: -e.frequency_score)
    header = f"{'hdri_id':<24} {'class':<5} {'score':>6} {'split':<5} {'size':>10}  sha256"
    print(header)
    print("-" * len(header))
    for e in entries:
        print(
            f"{e.hdri_id:<24} {e.frequency_class:<5} {e.frequency_score:6.3f} {e.split:<5} "
            f"{e.width:>5}x{e.height:<4}  {e.sha256[:12]}"
        )
    print(f"{len(entries)} maps")
    return 0
