"""One pair-generation run: plan → execution → manifest, card, contact sheet, layout."""

from __future__ import annotations

import json
import logging
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Sequence

from datagen.pairs import manifest as mf
from datagen.pairs.engine import RunConfig, RunResult, run_items
from datagen.pairs.plan import PlanConfig, Subject, WorkItem, build_plan, plan_digest, plan_statistics
from manifests import atomic_write, canonical_json

log = logging.getLogger(__name__)


@dataclass
class PairsOutcome:
    items: list[WorkItem]
    result: RunResult
    manifest: Path | None
    out_dir: Path


def manifest_name(run: RunConfig) -> str:
    if run.shard_count == 1:
        return mf.MANIFEST_NAME
    return f"manifest.shard-{run.shard_index:03d}-of-{run.shard_count:03d}.parquet"


def generate(
    subjects: Sequence[Subject],
    plan_config: PlanConfig,
    context: dict[str, Any],
    out_dir: str | Path,
    run: RunConfig = RunConfig(),
    layout: str | None = None,
    licences: Sequence[str] = (),
) -> PairsOutcome:
    """Plan and produce a pair set; rerunning the same call resumes and finishes it."""
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    items = build_plan(subjects, plan_config)
    config = {"plan": plan_config.to_json(), "context": context, "plan_digest": plan_digest(items)}
    atomic_write(out / "plan.json", json.dumps({"config": config, "items": [i.to_json() for i in items]}, indent=1, sort_keys=True))
    result = run_items(items, out, context, run)
    mine = [i for i in items if i.index % run.shard_count == run.shard_index]
    name = manifest_name(run)
    # Shards share the plan's config (and hash) so that their manifests merge; the shard is in the name.
    manifest_path = mf.write_manifest(out, mine, config, name)
    if run.shard_count == 1:
        mf.write_card(out, manifest_path, config, licences, result.failed)
        if result.produced + result.skipped > 0:
            mf.write_pairs_contact_sheet(out, manifest_path)
        if layout == "opendelight":
            from datagen.pairs.layout import export_opendelight

            export_opendelight(out, name)
    log.info("%s", canonical_json(plan_statistics(items)))
    return PairsOutcome(items, result, manifest_path, out)
