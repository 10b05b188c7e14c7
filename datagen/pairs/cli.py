"""`datagen pairs ...` and `datagen manifest ...`."""

from __future__ import annotations

import argparse
import json
import logging
from pathlib import Path

from datagen.pairs.options import add_run_arguments, execute, library_licences, plan_config_from
from datagen.pairs.sources import olat_cli, scan_cli
from manifests.cli_types import int_range

log = logging.getLogger(__name__)

PAIRS_EPILOG = """\
examples:
  datagen pairs analytic --hdri lib --out pairs_test --subjects 4 --workers 2
  datagen pairs analytic --hdri lib --out big --shard 0/8        # one job of a job array
  datagen manifest merge big && datagen manifest verify big

Rerunning the same command resumes a killed run: published samples are kept, the rest is redone.
"""


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("pairs", help="generate aligned training pairs", description="Generate training pairs.")
    psub = p.add_subparsers(dest="pairs_source", metavar="SOURCE", required=True)
    ana = psub.add_parser(
        "analytic",
        help="engine self-test: textured Lambertian spheres rendered in closed form",
        epilog=PAIRS_EPILOG,
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    add_run_arguments(ana)
    ana.add_argument("--subjects", type=int_range(1, 100000), default=4, help="number of sphere subjects, >= 1 (default 4)")
    ana.add_argument("--per-view", type=int_range(1, 1000), default=2, help="HDRI samples per view, 1-1000 (default 2)")
    ana.set_defaults(func=_cmd_analytic)
    scan_cli.register(psub)
    olat_cli.register(psub)

    m = sub.add_parser("manifest", help="verify, merge and summarise pair manifests")
    msub = m.add_subparsers(dest="manifest_command", metavar="ACTION", required=True)
    v = msub.add_parser(
        "verify", help="check a pair set against its plan, records and hashes (exit 1 on any problem)",
        description="Checks DIR/manifest.parquet: schema, no nulls in required columns; every sample of "
                    "plan.json exactly once; every file's sha256; each sample folder holds exactly the files of "
                    "its record.json (stray files are problems); card, contact sheet and manifest against "
                    "checksums.sha256. Prints one line per problem; exit 1 when there is any.")
    v.add_argument("dir", type=Path, help="the dataset folder (holding manifest.parquet and plan.json)")
    v.set_defaults(func=_cmd_verify)
    mg = msub.add_parser(
        "merge", help="join the shard manifests in DIR into DIR/manifest.parquet",
        description="Joins DIR/manifest.shard-*-of-N.parquet into DIR/manifest.parquet and writes the card, contact "
                    "sheet and checksums.sha256. Refuses (exit 2) a missing shard, a shard of another plan, "
                    "overlapping shards and a set that misses planned samples (rerun their shards first).")
    mg.add_argument("dir", type=Path, help="the dataset folder the shards ran into")
    mg.set_defaults(func=_cmd_merge)
    ex = msub.add_parser(
        "export", help="write the manifest's samples as streaming shards (WebDataset tar files)",
        epilog="example:\n  datagen manifest export pairs_s --format webdataset --shard-size 1000   # pairs_s/webdataset/train-000000.tar ...",
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )  # fmt: skip
    ex.add_argument("dir", type=Path)
    ex.add_argument("--format", choices=["webdataset"], default="webdataset", help="shard format (default webdataset)")
    ex.add_argument("--shard-size", type=int, default=1000, help="samples per tar (default 1000)")
    ex.add_argument("--out", type=Path, default=None, help="folder of the shards (default DIR/webdataset)")
    ex.set_defaults(func=_cmd_export)
    st = msub.add_parser("stats", help="print a summary of a manifest")
    st.add_argument("dir", type=Path, help="the dataset folder (holding manifest.parquet)")
    st.set_defaults(func=_cmd_stats)


def _cmd_analytic(args: argparse.Namespace) -> int:
    from datagen.pairs.plan import Subject, scan_view_name

    views = tuple((scan_view_name(p, y), float(p), float(y)) for p in (-20, 20) for y in (-40, 0, 40))
    subjects = [Subject(f"sphere{k:03d}", views) for k in range(args.subjects)]
    cfg = plan_config_from(args, "analytic", renderer="closed-form", spp=0)
    context = {"hdri_library": str(args.hdri), "linear": bool(args.linear)}
    return execute(args, subjects, cfg, context, licences=library_licences(args.hdri), seconds_per_item=0.1)


def _cmd_verify(args: argparse.Namespace) -> int:
    from datagen.pairs.manifest import MANIFEST_NAME, verify

    if not (args.dir / MANIFEST_NAME).is_file() and any(args.dir.glob("manifest.shard-*.parquet")):
        raise ValueError(f"{args.dir / MANIFEST_NAME}: missing, the folder holds shard manifests; "
                         f"run `datagen manifest merge {args.dir}` first")
    problems = verify(args.dir)
    for p in problems:
        print(p)
    print("ok" if not problems else f"{len(problems)} problem(s)")
    return 1 if problems else 0


def _cmd_merge(args: argparse.Namespace) -> int:
    from datagen.pairs.manifest import merge, shard_manifests

    shards = shard_manifests(args.dir)
    path = merge(args.dir, shards)
    print(f"merged {len(shards)} shards into {path} (card, contact sheet and checksums.sha256 beside it)")
    return 0


def _cmd_export(args: argparse.Namespace) -> int:
    from manifests.webdataset import export_webdataset

    out = args.out if args.out is not None else args.dir / "webdataset"
    index = export_webdataset(args.dir, out, args.shard_size)
    print(f"{index['samples']} samples in {len(index['shards'])} shards under {out} (index {out / 'shards.json'})")
    return 0


def _cmd_stats(args: argparse.Namespace) -> int:
    from datagen.pairs.manifest import stats

    print(json.dumps(stats(args.dir), indent=2))
    return 0
