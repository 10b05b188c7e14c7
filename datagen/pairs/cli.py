"""`datagen pairs ...` and `datagen manifest ...`."""

from __future__ import annotations

import argparse
import json
import logging
from pathlib import Path

from manifests.cli_types import fraction, int_range, nonneg_int, out_dir, positive_int, shard

log = logging.getLogger(__name__)

PAIRS_EPILOG = """\
examples:
  datagen pairs analytic --hdri lib --out pairs_test --subjects 4 --workers 2
  datagen pairs analytic --hdri lib --out big --shard 0/8        # one job of a job array
  datagen manifest merge big && datagen manifest verify big

Rerunning the same command resumes a killed run: published samples are kept, the rest is redone.
"""


def add_run_arguments(p: argparse.ArgumentParser) -> None:
    """Options shared by every `datagen pairs` source."""
    p.add_argument("--hdri", required=True, type=Path, help="HDRI library folder (datagen hdri index)")
    p.add_argument("--out", required=True, type=out_dir, help="output dataset folder (new, or a run to resume)")
    p.add_argument("--seed", type=int_range(0, 2**63 - 1), default=0, help="seed (>= 0) of every random choice (default 0)")
    p.add_argument("--resolution", type=int_range(16, 8192), default=512, help="output size, 16-8192 px (default 512)")
    p.add_argument("--eval-subject-fraction", type=fraction, default=0.2,
                   help="share of subjects held out, in [0, 1] (default 0.2)")
    p.add_argument("--eval-subjects", nargs="*", default=None, help="explicit eval subjects (overrides the fraction)")
    p.add_argument("--workers", type=positive_int, default=1, help="parallel worker processes, >= 1 (default 1)")
    p.add_argument("--executor", choices=["local", "ray"], default="local", help="local process pool or Ray")
    p.add_argument("--ray-address", default=None, help="Ray cluster address (default: start a local Ray)")
    p.add_argument("--shard", type=shard, default=(0, 1), metavar="I/N",
                   help="produce only items with index %% N == I, 0 <= I < N (default 0/1)")
    p.add_argument("--max-failures", type=nonneg_int, default=10, help="stop after more failed items than this, >= 0 (default 10)")
    p.add_argument("--layout", choices=["opendelight"], default=None, help="also export the paper's training layout")
    p.add_argument("--linear", action="store_true", help="also write linear EXR image and albedo")
    p.add_argument("--dry-run", action="store_true", help="print the plan's statistics and exit")
    p.add_argument("--no-progress", action="store_true", help="no progress bar")


def plan_config_from(args: argparse.Namespace, source: str, renderer: str, spp: int):
    """The plan of a `datagen pairs SOURCE` command from the options every source shares."""
    from datagen.pairs.plan import PlanConfig

    return PlanConfig(
        source=source,
        hdri_library=str(args.hdri),
        seed=args.seed,
        per_view=args.per_view,
        renderer=renderer,
        spp=spp,
        resolution_px=args.resolution,
        eval_subject_fraction=args.eval_subject_fraction,
        eval_subjects=tuple(args.eval_subjects) if args.eval_subjects is not None else None,
    )


def run_config_from(args: argparse.Namespace):
    from datagen.pairs.engine import RunConfig

    i, n = args.shard
    return RunConfig(
        workers=args.workers,
        executor=args.executor,
        ray_address=args.ray_address,
        shard_index=i,
        shard_count=n,
        max_failures=args.max_failures,
        progress=not args.no_progress,
    )


def execute(args: argparse.Namespace, subjects, plan_config, context: dict, licences=(), seconds_per_item: float | None = None) -> int:
    """Dry-run or run a planned source; prints a summary; exit status 1 when items failed."""
    from datagen.pairs.plan import build_plan, plan_statistics
    from datagen.pairs.run import generate

    if args.dry_run:
        items = build_plan(subjects, plan_config)
        print(json.dumps(plan_statistics(items, seconds_per_item), indent=2))
        return 0
    outcome = generate(subjects, plan_config, context, args.out, run_config_from(args), args.layout, licences)
    r = outcome.result
    rate = r.produced / r.seconds if r.seconds > 0 else 0.0
    print(
        f"{r.produced} produced, {r.skipped} already done, {len(r.failed)} failed of {r.planned} "
        f"in {r.seconds:.1f} s ({rate:.2f} items/s)"
    )
    print(f"manifest {outcome.manifest}")
    if r.failed:
        print(f"failed items are recorded in {args.out / 'failures'}; rerun the same command to retry them")
    return 1 if r.failed else 0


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
    from datagen.pairs.sources import olat_cli, scan_cli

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
    st = msub.add_parser("stats", help="print a summary of a manifest")
    st.add_argument("dir", type=Path, help="the dataset folder (holding manifest.parquet)")
    st.set_defaults(func=_cmd_stats)


def _cmd_analytic(args: argparse.Namespace) -> int:
    from datagen.pairs.plan import Subject, scan_view_name

    views = tuple((scan_view_name(p, y), float(p), float(y)) for p in (-20, 20) for y in (-40, 0, 40))
    subjects = [Subject(f"sphere{k:03d}", views) for k in range(args.subjects)]
    cfg = plan_config_from(args, "analytic", renderer="closed-form", spp=0)
    context = {"hdri_library": str(args.hdri), "linear": bool(args.linear)}
    return execute(args, subjects, cfg, context, licences=_library_licences(args.hdri), seconds_per_item=0.1)


def _library_licences(lib: Path) -> list[str]:
    from manifests import read_table

    return sorted(set(read_table(lib / "hdri.parquet").column("licence").to_pylist()))


def _cmd_verify(args: argparse.Namespace) -> int:
    from datagen.pairs.manifest import verify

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


def _cmd_stats(args: argparse.Namespace) -> int:
    from datagen.pairs.manifest import stats

    print(json.dumps(stats(args.dir), indent=2))
    return 0
