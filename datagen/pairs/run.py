"""One pair-generation run: plan → execution → manifest, card, contact sheet, layout."""

from __future__ import annotations

import json
import logging
import re
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Sequence

from datagen.jobs import JobConfig, JobResult, remove_stale_temps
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
from manifests import (
    atomic_write,
    canonical_json,
    config_hash,
    read_table,
    read_table_metadata,
    sha256_bytes,
    sha256_file,
)
from manifests.pairs import MANIFEST_KIND, MANIFEST_NAME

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


SHARD_MANIFEST = re.compile(r"manifest\.shard-(\d+)-of-(\d+)\.parquet")


def check_shard_count(out: Path, run: JobConfig) -> None:
    """A shard of N into a folder that already holds shard manifests of another count is refused: the merge
    would meet shards of both counts (e.g. a SLURM rerun of some shards whose task count is not the shard
    count), and the items of shard I/N are not those of I/M. Whole runs (one manifest) are not affected."""
    if run.shard_count == 1 or not out.is_dir():
        return
    found = [(p.name, int(m.group(2))) for p in sorted(out.glob("manifest.shard-*-of-*.parquet"))
             if (m := SHARD_MANIFEST.fullmatch(p.name))]
    other = sorted({n for _, n in found} - {run.shard_count})
    if other:
        example = next(name for name, n in found if n == other[0])
        raise ValueError(
            f"{out}: holds the shard manifests of {' and '.join(map(str, other))} shards (e.g. {example}); this "
            f"run would write shard {run.shard_index} of {run.shard_count} (rerun with --shard I/{other[0]}, I in "
            f"0..{other[0] - 1}, the count of the shards published, or use a new OUT)"
        )


# Context keys that say where the inputs are, not what is made: moving a dataset's inputs to another mount
# point does not change the plan. Every other context key is an option that changes the outputs.
LOCATION_KEYS = frozenset({"hdri_library", "scans", "olat_root", "lights"})
OPTION_NAMES = {"resolution_px": "--resolution", "hdri_library": "--hdri", "sampler": "the HDRI sampler settings",
                "light_files_sha256": "the light files (--lights)",
                "targets_spp": "the targets' spp of a denoised render (renderers.passes.aux_spp)"}
# Options a run records only when not at their default, shown in a refusal by that default (a value the CLI
# takes) where a run lacks them; the digest keeps them absent. A raw scan run records no "denoise"
# (datagen.pairs.sources.scan_cli), so "--denoise 'none' -> 'oidn-demodulated'", not "None -> ...".
ABSENT_OPTION_VALUES = {"denoise": "none"}


def rule_options(plan_config: PlanConfig, context: dict[str, Any]) -> dict[str, Any]:
    """What the outputs depend on that no option states, for the resume digest: a denoised render's targets
    (albedo, mask, normal, shadow) are rendered at ``renderers.passes.aux_spp`` samples, not the beauty's
    (16 since it changed from the beauty's spp): ``targets_spp`` when it differs from ``--spp``. A denoised run
    published under another rule is then refused by name, not resumed into a mix of targets; a raw run's
    targets (``min(spp, 16)``) did not change and its digest stays what it was."""
    denoise = str(context.get("denoise", ABSENT_OPTION_VALUES["denoise"]))
    if denoise == "none":
        return {}
    from renderers.passes import aux_spp
    from renderers.scene import RenderSpec

    spp = aux_spp(RenderSpec(spp=max(1, int(plan_config.spp)), denoise=denoise))
    return {} if spp == plan_config.spp else {"targets_spp": spp}


SINGLE_RUN_FILES = (mf.MANIFEST_NAME, mf.CARD_NAME, mf.SHEET_NAME, mf.CHECKSUMS_NAME)
def output_options(context: dict[str, Any]) -> dict[str, Any]:
    """The options of ``context`` that change what is written (everything but input locations)."""
    return {k: v for k, v in sorted(context.items()) if k not in LOCATION_KEYS}


def run_digest(items: Sequence[WorkItem], context: dict[str, Any]) -> str:
    """What a resume must match: every planned item and every output-changing option."""
    return sha256_bytes(canonical_json({"items": plan_digest(items), "options": output_options(context)}).encode())


def option_name(key: str) -> str:
    return OPTION_NAMES.get(key, "--" + key.replace("_", "-"))


def plan_differences(old: dict[str, Any], config: dict[str, Any], items: Sequence[WorkItem]) -> list[str]:
    """What differs between an earlier run's plan.json and this command, named by option."""
    diffs = []
    old_plan, new_plan = old["config"].get("plan") or {}, config["plan"]
    for key in sorted(set(old_plan) | set(new_plan)):
        if key != "hdri_library" and old_plan.get(key) != new_plan.get(key):
            diffs.append(f"{option_name(key)} {old_plan.get(key)!r} -> {new_plan.get(key)!r}")
    old_opts = output_options(old["config"].get("context") or {})
    new_opts = output_options(config["context"])
    for key in sorted(set(old_opts) | set(new_opts)):
        if old_opts.get(key) != new_opts.get(key):
            was, now = (opts.get(key, ABSENT_OPTION_VALUES.get(key)) for opts in (old_opts, new_opts))
            diffs.append(f"{option_name(key)} {was!r} -> {now!r}")
    old_inputs, new_inputs = old["config"].get("inputs") or {}, config.get("inputs") or {}
    for key in sorted(set(old_inputs) | set(new_inputs)):
        if old_inputs.get(key) != new_inputs.get(key):
            diffs.append(f"the content of {option_name(key)} (its digest changed)")
    if not diffs:
        old_ids = [i.get("sample_id") for i in old["items"] if isinstance(i, dict)]
        new_ids = [i.sample_id for i in items]
        gone, added = sorted(set(old_ids) - set(new_ids)), sorted(set(new_ids) - set(old_ids))
        if gone or added:
            diffs.append(f"the inputs: {len(gone)} planned samples gone (e.g. {gone[:2]}), {len(added)} new (e.g. {added[:2]})")
        else:
            diffs.append("the planned samples (the inputs, e.g. the HDRI library's maps, changed)")
    return diffs


def check_same_plan(out: Path, config: dict[str, Any], items: Sequence[WorkItem]) -> None:
    """Resuming is only sound for the same plan: published samples are found by id, and an id does not carry
    the seed, resolution, HDRI draw or the output options. A folder made by another plan is refused, not
    mixed, and the message names the options that differ."""
    old = mf.read_plan_file(out)
    if old is None or old["config"].get("plan_digest") == config["plan_digest"]:
        return
    raise ValueError(
        f"{out}: holds a run of a different plan; it differs in {'; '.join(plan_differences(old, config, items))}; "
        f"rerun with the earlier options, use a new --out, or delete {out} to start over"
    )


def _finished_and_unchanged(out: Path, name: str, config: dict[str, Any], n_mine: int, result: JobResult,
                            layout: str | None) -> bool:
    """A rerun of a finished run: nothing was produced or failed, and the manifest (and for a whole run the
    card and contact sheet, by ``checksums.sha256``) already are what this run would write. Then nothing is
    rewritten, so a finished dataset can be re-checked in a read-only folder."""
    if result.produced or result.failed or layout is not None:
        return False
    path = out / name
    try:
        if read_table_metadata(path)["config_hash"] != config_hash(config):
            return False
        if read_table(path, kind=MANIFEST_KIND).num_rows != n_mine:
            return False
        if name == MANIFEST_NAME:
            listed = mf.read_checksums(out)
            return all(f in listed and sha256_file(out / f) == listed[f] for f in SINGLE_RUN_FILES[:3])
    except (OSError, ValueError):
        return False
    return True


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
    items = build_plan(subjects, plan_config)
    if not items:
        raise ValueError("the plan is empty (no subjects or views); check the inputs and --per-view")
    # Inputs by content digest, never by absolute path (portable); plan, options and inputs in the resume digest.
    config, sources = portable_config(plan_config.to_json(), {**context, **rule_options(plan_config, context)}, out)
    config["plan_digest"] = run_digest(items, {**config["context"], "inputs": config["inputs"], "plan": config["plan"]})
    check_same_plan(out, config, items)
    check_shard_count(out, run)
    warning = empty_split_warning(items)
    if warning:
        log.warning("%s", warning)
    out.mkdir(parents=True, exist_ok=True)
    remove_stale_temps(out, [mf.PLAN_NAME, manifest_name(run)] + (list(SINGLE_RUN_FILES) if run.shard_count == 1 else []))
    plan_doc = {"config": config, "sources": sources, "items": [i.to_json() for i in items],
                "licences": sorted(set(licences))}
    plan_text = json.dumps(plan_doc, indent=1, sort_keys=True)
    plan_file = out / "plan.json"
    if not (plan_file.is_file() and plan_file.read_text(encoding="utf-8") == plan_text):  # a finished run is not rewritten
        atomic_write(plan_file, plan_text)
    result = run_items(items, out, context, run)
    mine = shard_items(items, run)
    name = manifest_name(run)
    if _finished_and_unchanged(out, name, config, len(mine), result, layout):
        log.info("%s is complete and unchanged; nothing rewritten", out)
        return PairsOutcome(items, result, out / name, out)
    # Shards share the plan's config (and hash) so that their manifests merge; the shard is in the name.
    manifest_path = mf.write_manifest(out, mine, config, name)
    if run.shard_count == 1:
        mf.write_card(out, manifest_path, config, licences, result.failed, warnings=[warning] if warning else [], sources=sources)
        if result.produced + result.skipped > 0:
            mf.write_pairs_contact_sheet(out, manifest_path)
        else:  # no stale sheet of an earlier run
            (out / mf.SHEET_NAME).unlink(missing_ok=True)
        if layout == "opendelight":
            from datagen.pairs.layout import export_opendelight

            export_opendelight(out, name)
        mf.write_checksums(out, [*SINGLE_RUN_FILES[:3], mf.LAYOUT_CHECKSUMS])  # the export's list, when there is one
    log.info("%s", canonical_json(plan_statistics(items)))
    return PairsOutcome(items, result, manifest_path, out)
