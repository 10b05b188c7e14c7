"""`datagen hdri fetch|index|show`: download maps from their source, build and inspect an HDRI library."""

from __future__ import annotations

import argparse
import logging
import time
from pathlib import Path

from manifests.cli_types import InputError, float_range, fraction, int_range, nonneg_int, out_dir, positive_float

log = logging.getLogger(__name__)

INDEX_EPILOG = """\
examples:
  datagen hdri index --builtin --out lib              # the 8 CC0 maps Blender ships
  datagen hdri index ~/hdris --out lib --eval-count 100 --licence "CC0 (Poly Haven)"
  datagen hdri index archive/ --out lib --strict      # archive/{high,med,low}/*.exr keeps its classes

writes lib/hdri.parquet, lib/maps/, lib/library.png (contact sheet), lib/README.md (card),
lib/rejected.json. Indexing the same inputs twice gives identical tables.
"""


FETCH_EPILOG = """\
examples:
  datagen hdri fetch polyhaven --out hdris --dry-run       # how many maps and bytes; downloads nothing
  datagen hdri fetch polyhaven --out hdris --resolution 2k  # every Poly Haven HDRI, 2k EXR
  datagen hdri fetch polyhaven --out hdris --categories "outdoor,high contrast" --limit 20 --format hdr
  datagen hdri index hdris --out lib --eval-count 100       # the paper's split: 100 of the 473 maps in eval

Each map goes to OUT/<id>_<res>.<format> through OUT/<id>_<res>.<format>.part: HTTP range resume, size and the
API's MD5 checked, sha256 of what was written recorded, renamed into place. A rerun skips verified files and
resumes partial ones. OUT/polyhaven.parquet lists every verified map (asset_id, name, categories, tags, authors,
licence, date_published, resolution, format, url, md5, sha256, path); `datagen hdri index OUT` carries it into
the library. Polite by default: a User-Agent naming this toolkit and its version (the API's terms), 3
connections, backoff on HTTP 429 (honouring Retry-After, for every connection) and 5xx, a timeout per request.
Every failure is named on one line at the end and the exit status is then 1. The maps are CC0 (polyhaven.com).
"""


def _categories(text: str) -> tuple[str, ...]:
    cats = tuple(c.strip() for c in text.split(",") if c.strip())
    if not cats:
        raise argparse.ArgumentTypeError(f"expected comma-separated categories (e.g. outdoor,high contrast), got {text!r}")
    return cats


def _http_url(text: str) -> str:
    import re

    if not re.fullmatch(r"https?://[^/\s]+(/\S*)?", text or ""):
        raise argparse.ArgumentTypeError(f"expected an http(s) URL (e.g. https://api.polyhaven.com), got {text!r}")
    return text.rstrip("/")


def _register_fetch(hsub: argparse._SubParsersAction) -> None:
    from hdri.polyhaven import DEFAULT_API_URL, FORMATS, RESOLUTIONS

    fetch = hsub.add_parser("fetch", help="download HDRIs from their source (Poly Haven)",
                            description="Download HDRIs from their source.")
    fsub = fetch.add_subparsers(dest="hdri_source", metavar="SOURCE", required=True)
    ph = fsub.add_parser("polyhaven", help="every Poly Haven HDRI (or a filtered subset) through its public API",
                         description="Download Poly Haven HDRIs through its public API, resumable and verified.",
                         epilog=FETCH_EPILOG, formatter_class=argparse.RawDescriptionHelpFormatter)
    ph.add_argument("--out", required=True, type=out_dir, help="folder for the maps and polyhaven.parquet")
    ph.add_argument("--resolution", choices=RESOLUTIONS, default="1k", help="map resolution (default 1k)")
    ph.add_argument("--format", dest="file_format", choices=FORMATS, default="exr", help="file format (default exr)")
    ph.add_argument("--categories", type=_categories, default=(),
                    help="comma-separated Poly Haven categories; only maps in all of them (e.g. outdoor,skies)")
    ph.add_argument("--limit", type=nonneg_int, default=None, help="at most this many maps, the first by id, >= 0")
    ph.add_argument("--dry-run", action="store_true", help="list only: print the number of maps and total bytes")
    ph.add_argument("--workers", type=int_range(1, 8), default=3, help="parallel connections, 1-8 (default 3)")
    ph.add_argument("--timeout", type=positive_float, default=60.0, help="seconds per request, > 0 (default 60)")
    ph.add_argument("--retries", type=int_range(0, 20), default=4, help="retries per request, 0-20 (default 4)")
    ph.add_argument("--retry-wait", type=float_range(0.0, 600.0), default=2.0,
                    help="first backoff in seconds, doubled per retry, in [0, 600] (default 2)")
    ph.add_argument("--api-url", type=_http_url, default=DEFAULT_API_URL,
                    help=f"the API's base URL (default {DEFAULT_API_URL})")
    ph.add_argument("--contact", default=None, help="a URL or e-mail appended to the User-Agent")
    ph.add_argument("--no-progress", action="store_true", help="no progress bar")
    ph.set_defaults(func=_cmd_fetch_polyhaven)


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("hdri", help="fetch, build and inspect HDRI libraries", description="HDRI libraries.")
    hsub = p.add_subparsers(dest="hdri_command", metavar="ACTION", required=True)
    _register_fetch(hsub)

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


def _human_bytes(n: int) -> str:
    size = float(n)
    for unit in ("B", "KiB", "MiB", "GiB"):
        if size < 1024 or unit == "GiB":
            return f"{size:.0f} {unit}" if unit == "B" else f"{size:.1f} {unit}"
        size /= 1024
    return f"{n} B"


def _cmd_fetch_polyhaven(args: argparse.Namespace) -> int:
    import sys

    from hdri.polyhaven import FetchConfig, fetch_polyhaven

    config = FetchConfig(api_url=args.api_url, resolution=args.resolution, file_format=args.file_format,
                         categories=args.categories, limit=args.limit, workers=args.workers, timeout_s=args.timeout,
                         retries=args.retries, retry_wait_s=args.retry_wait, contact=args.contact)
    start = time.perf_counter()
    r = fetch_polyhaven(config, args.out, dry_run=args.dry_run, progress=not args.no_progress)
    seconds = time.perf_counter() - start
    total = sum(f.size_bytes for f in r.files)
    kind = f"{args.resolution} {args.file_format}"
    if args.dry_run:
        present = sum(1 for f in r.files if (args.out / f.filename).is_file()
                      and (args.out / f.filename).stat().st_size == f.size_bytes)
        print(f"{len(r.files)} maps ({kind}) of {r.listed_assets} listed assets: {total} bytes ({_human_bytes(total)});"
              f" {present} already in {args.out} at the listed size (nothing downloaded)")
    else:
        print(f"{len(r.verified)} maps ({kind}) verified of {r.listed_assets} listed assets: {r.downloaded_files} "
              f"downloaded, {r.already_verified} already there; {r.downloaded_bytes} bytes "
              f"({_human_bytes(r.downloaded_bytes)}) received in {seconds:.1f} s")
        if r.table is not None:
            print(f"table {r.table}; next: datagen hdri index {args.out} --out LIB  (maps: Poly Haven, CC0; "
                  "powered by Poly Haven, polyhaven.com)")
    for failure in r.failures:
        print(failure.line(), file=sys.stderr)
    if r.failures:
        print(f"{len(r.failures)} failed (listed above); rerun the same command to retry them", file=sys.stderr)
    return 1 if r.failures else 0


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
    _print_label_agreement(args.dir, args.split)
    return 0


def _print_label_agreement(lib: Path, split: str | None) -> None:
    """Our classes against Poly Haven's lighting labels, for the maps that have them."""
    from hdri.library import TABLE_KIND, TABLE_NAME
    from hdri.polyhaven import agreement_lines, label_agreement
    from manifests import read_table

    rows = read_table(lib / TABLE_NAME, kind=TABLE_KIND).to_pylist()
    rows = [r for r in rows if split is None or r["split"] == split]
    agreement = label_agreement(rows)
    if agreement is None:
        print("no map has Poly Haven labels (fetch with `datagen hdri fetch polyhaven`, then index that folder)")
        return
    print()
    print(f"our automatic classes vs Poly Haven's labels ({agreement['n_maps']} labelled maps):")
    for line in agreement_lines(agreement):
        print(line)
