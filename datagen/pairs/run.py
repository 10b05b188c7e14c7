"""One pair-generation run: plan → execution → manifest, card, contact sheet, layout."""

from __future__ import annotations

import json
import logging
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Sequence

from datagen.jobs import JobConfig, JobResult
from datagen.pairs import manifest as mf
from datagen.pairs.engine import run_items, shard_items
from datagen.pairs.plan import (
    PlanConfig,
    Subject,
    WorkItem,
    build_plan,
    empty_split_warning,
    plan_digest,
    plan_statistics,
)
from datagen.pairs.portable import portable_config
from manifests import atomic_write, canonical_json

log = logging.getLogger(__name__)


@dataclass
class PairsOutcome:
    items: list[WorkItem]
    result: JobResult
    manifest: Path | None
    out_dir: Path


def manifest_name(run: JobConfig) -> str:
    if run.shard_count == 1:
        return mf.MANIFEST_NAME
    return f"manifest.shard-{run.shard_index:03d}-of-{run.shard_count:03d}.parquet"


def check_same_plan(out: Path, digest: str) -> None:
    """Resuming is only sound for the same plan: published samples are found by id, and an id does not
    carry the seed, resolution or HDRI draw. A folder made by another plan is refused, not mixed."""
    previous = out / "plan.json"
    if not previous.is_file():
        return
    old = json.loads(previous.read_text()).get("config", {}).get("plan_digest")
    if old != digest:
        raise ValueError(
            f"{out} holds a run of a different plan (plan.json digest {str(old)[:12]}, this command "
            f"{digest[:12]}); use a new --out, or delete {out} to start over"
        )


def generate(
    subjects: Sequence[Subject],
    plan_config: PlanConfig,
    context: dict[str, Any],
    out_dir: str | Path,
    run: JobConfig = JobConfig(),
    layout: str | None = None,
    licences: Sequence[str] = (),
) -> PairsOutcome:
    """Plan and produce a pair set; rerunning the same call resumes and finishes it."""
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    items = build_plan(subjects, plan_config)
    config, sources = portable_config(plan_config.to_json(), context, out)
    config["plan_digest"] = plan_digest(items)
    check_same_plan(out, config["plan_digest"])
    warning = empty_split_warning(items)
    if warning:
        log.warning("%s", warning)
    plan_record = {"config": config, "sources": sources, "items": [i.to_json() for i in items]}
    atomic_write(out / "plan.json", json.dumps(plan_record, indent=1, sort_keys=True))
    result = run_items(items, out, context, run)
    mine = shard_items(items, run)
    name = manifest_name(run)
    # Shards share the plan's config (and hash) so that their manifests merge; the shard is in the name.
    manifest_path = mf.write_manifest(out, mine, config, name)
    if run.shard_count == 1:
        mf.write_card(out, manifest_path, config, licences, result.failed, warnings=[warning] if warning else [], sources=sources)
        if result.produced + result.skipped > 0:
            mf.write_pairs_contact_sheet(out, manifest_path)
        if layout == "opendelight":
            from datagen.pairs.layout import export_opendelight

            export_opendelight(out, name)
    log.info("%s", canonical_json(plan_statistics(items)))
    return PairsOutcome(items, result, manifest_path, out)
