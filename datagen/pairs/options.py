"""The options every `datagen pairs SOURCE` command shares, and running a planned source from them."""

from __future__ import annotations

import argparse
import json
from pathlib import Path

from manifests.cli_types import float_range, fraction, int_range, nonneg_int, out_dir, positive_int, shard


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
    p.add_argument("--cpus-per-worker", type=positive_int, default=None,
                   help="local: confine each worker process to this many cores, its threads capped to match "
                        "(also one worker, then in a process of its own; default: cores / workers threads, not confined). "
                        "Cores are taken from the lowest one this process may use: concurrent runs on one host each "
                        "need their own cpuset (taskset -c, SLURM), else they share those cores")
    p.add_argument("--ray-address", default=None, help="Ray cluster address (default: start a local Ray)")
    p.add_argument("--cpus-per-task", type=float_range(0, 1024, lo_open=True), default=1.0,
                   help="Ray: CPUs each task asks for, in (0, 1024]; renderer threads are capped to it (default 1)")
    p.add_argument("--gpus-per-task", type=float_range(0, 64), default=0.0,
                   help="Ray: GPUs each task asks for, in [0, 64] (default 0)")
    p.add_argument("--memory-per-task-gb", type=float_range(0, 4096, lo_open=True), default=None,
                   help="Ray: memory each task reserves in GB, in (0, 4096] (default: none reserved)")
    p.add_argument("--ray-ship-code", action="store_true",
                   help="Ray: ship this checkout's packages to every worker (runtime_env); without it every node "
                        "must have the same version installed (checked: a mismatch stops the run)")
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
    from datagen.jobs import JobConfig

    i, n = args.shard
    return JobConfig(
        workers=args.workers,
        executor=args.executor,
        ray_address=args.ray_address,
        cpus_per_task=args.cpus_per_task,
        cpus_per_worker=args.cpus_per_worker,
        gpus_per_task=args.gpus_per_task,
        memory_per_task_gb=args.memory_per_task_gb,
        ray_ship_code=args.ray_ship_code,
        shard_index=i,
        shard_count=n,
        max_failures=args.max_failures,
        progress=not args.no_progress,
    )


def execute(args: argparse.Namespace, subjects, plan_config, context: dict, licences=(), seconds_per_item: float | None = None) -> int:
    """Dry-run or run a planned source; prints a summary; exit status 1 when items failed."""
    from datagen.pairs.plan import build_plan, plan_statistics
    from datagen.pairs.run import generate

    if plan_config.eval_subjects is not None:
        unknown = sorted(set(plan_config.eval_subjects) - {s.subject_id for s in subjects})
        if unknown:
            raise ValueError(f"--eval-subjects: {unknown} are not subjects of this run; "
                             f"choose among {sorted(s.subject_id for s in subjects)[:10]}")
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


def library_licences(lib: Path) -> list[str]:
    from manifests import read_table

    return sorted(set(read_table(lib / "hdri.parquet").column("licence").to_pylist()))
