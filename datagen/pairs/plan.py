"""Plans: the full, deterministic list of work items of a pair-generation run.

Splits are by subject *and* by HDRI: an eval subject only ever meets eval HDRIs and a
train subject only train HDRIs, so nothing of eval leaks into train.
"""

from __future__ import annotations

import hashlib
import json
from collections import Counter
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any, Sequence

from hdri.library import HdriEntry, load_library
from hdri.sampler import HdriSampler, SamplerConfig
from manifests.splits import missing_splits, rank_split

SUBJECT_SPLIT_SALT = "opendelight-subject-split-v1"


@dataclass(frozen=True)
class WorkItem:
    """One sample to produce. JSON-serialisable; ``sample_id`` is unique within a plan."""

    index: int
    sample_id: str
    source: str  # "scan" | "olat" | "analytic"
    subject: str
    view: str  # "p+10_y-030" for scan views, "Cam06" for OLAT cameras
    pitch_deg: float
    yaw_deg: float
    hdri: dict[str, Any]  # HdriSample.to_record()
    renderer: str
    spp: int
    seed: int
    split: str
    resolution_px: int

    def to_json(self) -> dict[str, Any]:
        return asdict(self)

    @staticmethod
    def from_json(data: dict[str, Any]) -> WorkItem:
        return WorkItem(**data)


@dataclass(frozen=True)
class Subject:
    """A subject of a source with its views (scan: pitch/yaw pairs; OLAT: camera names)."""

    subject_id: str
    views: tuple[tuple[str, float, float], ...]  # (view name, pitch_deg, yaw_deg)


@dataclass(frozen=True)
class PlanConfig:
    source: str
    hdri_library: str
    seed: int = 0
    per_view: int = 1
    renderer: str = "mitsuba"
    spp: int = 64
    resolution_px: int = 512
    eval_subject_fraction: float = 0.2
    eval_subjects: tuple[str, ...] | None = None  # explicit list overrides the fraction
    sampler: SamplerConfig = field(default_factory=SamplerConfig)

    def to_json(self) -> dict[str, Any]:
        d = asdict(self)
        d["sampler"] = {k: (list(v) if isinstance(v, tuple) else v) for k, v in asdict(self.sampler).items()}
        return d


def stable_seed(*parts: object) -> int:
    """A 64-bit seed from the full text of ``parts`` (e.g. a run seed and a subject id): every character
    counts, unlike a prefix of the id, so subjects that share a prefix get independent draws."""
    return int(hashlib.sha256(":".join(str(p) for p in parts).encode()).hexdigest()[:16], 16)


def subject_splits(subject_ids: Sequence[str], eval_fraction: float, eval_subjects: Sequence[str] | None) -> dict[str, str]:
    """``eval`` or ``train`` per subject: an explicit list, or the exact-count hash rank of
    ``manifests.splits`` (round(f·N) subjects, at least one when N >= 2 and f > 0, never all, none when N = 1)."""
    if eval_subjects is not None:
        return {s: ("eval" if s in eval_subjects else "train") for s in subject_ids}
    return rank_split(subject_ids, SUBJECT_SPLIT_SALT, fraction=eval_fraction)


def scan_view_name(pitch_deg: float, yaw_deg: float) -> str:
    return f"p{pitch_deg:+03.0f}_y{yaw_deg:+04.0f}"


def build_plan(subjects: Sequence[Subject], config: PlanConfig, entries: Sequence[HdriEntry] | None = None) -> list[WorkItem]:
    """Subjects × views × ``per_view`` HDRI samples, in a stable order."""
    entries = list(entries) if entries is not None else load_library(config.hdri_library)
    samplers: dict[str, HdriSampler] = {}
    for split in ("train", "eval"):
        sampler_cfg = SamplerConfig(**{**asdict(config.sampler), "split": split})
        try:
            samplers[split] = HdriSampler(entries, config.seed, sampler_cfg)
        except ValueError:
            pass  # no maps of that split: subjects of that split cannot be planned
    items: list[WorkItem] = []
    draw = 0
    splits = subject_splits([s.subject_id for s in subjects], config.eval_subject_fraction, config.eval_subjects)
    for subject in sorted(subjects, key=lambda s: s.subject_id):
        split = splits[subject.subject_id]
        if split not in samplers:
            raise ValueError(
                f"subject {subject.subject_id} is in split {split!r} but the HDRI library has no {split} maps; "
                "re-index the library with a different --eval-fraction/--eval-count"
            )
        for view, pitch, yaw in subject.views:
            for k in range(config.per_view):
                hdri = samplers[split].sample(draw).to_record()
                sample_id = f"{config.source}-{subject.subject_id}-{view}-{k:03d}"
                items.append(
                    WorkItem(
                        index=len(items),
                        sample_id=sample_id,
                        source=config.source,
                        subject=subject.subject_id,
                        view=view,
                        pitch_deg=float(pitch),
                        yaw_deg=float(yaw),
                        hdri=hdri,
                        renderer=config.renderer,
                        spp=config.spp,
                        seed=int(hashlib.sha256(f"{config.seed}:{sample_id}".encode()).hexdigest()[:8], 16),
                        split=split,
                        resolution_px=config.resolution_px,
                    )
                )
                draw += 1
    ids = [i.sample_id for i in items]
    if len(set(ids)) != len(ids):
        raise ValueError("duplicate sample ids in plan (subject or view names collide)")
    return items


def plan_statistics(items: Sequence[WorkItem], seconds_per_item: float | None = None) -> dict[str, Any]:
    """Counts per split, class ratios, subjects; an estimated time when a per-item cost is given."""
    stats: dict[str, Any] = {
        "items": len(items),
        "per_split": dict(sorted(Counter(i.split for i in items).items())),
        "per_class": dict(sorted(Counter(i.hdri["hdri_class"] for i in items).items())),
        "subjects": {s: sorted({i.subject for i in items if i.split == s}) for s in ("train", "eval")},
        "hdris_per_split": {s: sorted({i.hdri["hdri_id"] for i in items if i.split == s}) for s in ("train", "eval")},
    }
    stats["empty_splits"] = missing_splits(stats["per_split"])
    if seconds_per_item is not None:
        stats["estimated_seconds_one_worker"] = round(seconds_per_item * len(items), 1)
    return stats


def empty_split_warning(items: Sequence[WorkItem]) -> str | None:
    """A sentence naming the splits of the plan that hold no sample (a trainer that needs both, such as the
    paper's MixDataset, fails on an empty one), or None."""
    empty = plan_statistics(items)["empty_splits"]
    if not empty:
        return None
    subjects = len({i.subject for i in items})
    return (
        f"split(s) {', '.join(empty)} will be empty ({subjects} subject(s); eval takes round(f·N) subjects, none when N = 1): "
        "add subjects, or pass --eval-subjects / --eval-subject-fraction"
    )


def plan_digest(items: Sequence[WorkItem]) -> str:
    payload = json.dumps([i.to_json() for i in items], sort_keys=True, separators=(",", ":"))
    return hashlib.sha256(payload.encode()).hexdigest()


def resolve_hdri(library_dir: str | Path, hdri_id: str) -> HdriEntry:
    for e in load_library(library_dir):
        if e.hdri_id == hdri_id:
            return e
    raise KeyError(f"HDRI {hdri_id!r} not in library {library_dir}")


def resolve_hdri_path(library_dir: str | Path, hdri_id: str) -> Path:
    return resolve_hdri(library_dir, hdri_id).path
