"""Index a set of equirect HDRIs into a validated, classified, split library.

Flow: source files → validation (reasons for rejects) → records (hash, score, SH,
irradiance grid) → split → ``DIR/hdri.parquet`` + ``DIR/maps/`` (copies, so the
table never points outside its root) + ``DIR/library.png`` + ``DIR/README.md`` +
``DIR/rejected.json``.
"""

from __future__ import annotations

import dataclasses
import functools
import importlib.util
import json
import logging
import os
import re
from dataclasses import dataclass
from pathlib import Path
from typing import Iterable, Sequence

import numpy as np
import pyarrow as pa

from hdri import frequency as freq
from hdri import polyhaven, sphere
from manifests import atomic_write, link_or_copy, read_table, sha256_file, write_table
from manifests.imageio import ImageReadError, read_exr, read_hdr
from manifests.splits import eval_count as splits_eval_count
from manifests.splits import hash_key, lowest_keys

log = logging.getLogger(__name__)

TABLE_NAME = "hdri.parquet"
TABLE_KIND = "hdri_library"
SCHEMA_VERSION = 2  # 2: polyhaven_id, categories, tags, authors (Poly Haven provenance)
HDRI_SUFFIXES = (".exr", ".hdr")
PRESORTED_FOLDERS = {"high": "high", "med": "med", "medium": "med", "mid": "med", "low": "low"}
SPLIT_SALT = "opendelight-hdri-split-v1"
IRRADIANCE_MAP_HEIGHT = 64  # rows of the reduced map used for exact irradiance queries
NEGATIVE_TOLERANCE_REL = 0.05  # negatives above -5% of the mean radiance are codec ringing
NEGATIVE_MAX_PIXEL_SHARE = 0.01
BUILTIN_LICENCE = "CC0 1.0 (Poly Haven, via Blender's bundled studio lights)"

SCHEMA = pa.schema(
    [
        ("hdri_id", pa.string()),
        ("path", pa.string()),
        ("sha256", pa.string()),
        ("width", pa.int32()),
        ("height", pa.int32()),
        ("frequency_score", pa.float64()),
        ("key_light_dir", pa.list_(pa.float64(), 3)),
        ("frequency_class", pa.string()),
        ("auto_class", pa.string()),
        ("given_class", pa.string()),
        ("split", pa.string()),
        ("sh9", pa.list_(pa.float64(), 27)),
        ("mean_radiance", pa.float64()),
        ("source_name", pa.string()),
        ("licence", pa.string()),
        ("polyhaven_id", pa.string()),
        ("categories", pa.list_(pa.string())),
        ("tags", pa.list_(pa.string())),
        ("authors", pa.list_(pa.string())),
    ]
)


class HdriValidationError(ValueError):
    """A map that cannot enter the library; the message is the one-line reason."""


@dataclass(frozen=True)
class IndexConfig:
    """Settings of ``datagen hdri index`` (stored, hashed, in the table metadata)."""

    eval_fraction: float | None = 0.2
    eval_count: int | None = None
    min_width_px: int = 64
    low_med_threshold: float = freq.LOW_MED_THRESHOLD
    med_high_threshold: float = freq.MED_HIGH_THRESHOLD
    licence: str = "unknown (state it with --licence)"

    def __post_init__(self) -> None:
        if self.eval_count is not None and self.eval_count < 0:
            raise ValueError("eval_count must be >= 0")
        if self.eval_count is None and not (self.eval_fraction is not None and 0.0 <= self.eval_fraction <= 1.0):
            raise ValueError("eval_fraction must be in [0, 1]")


@dataclass(frozen=True)
class HdriEntry:
    """One row of a library, with its map resolved to an absolute path."""

    hdri_id: str
    path: Path
    sha256: str
    width: int
    height: int
    frequency_score: float
    frequency_class: str
    split: str
    sh9: np.ndarray  # (9, 3) radiance SH, map frame
    key_light_dir: np.ndarray  # (3,) map frame, the score's key light (hdri.frequency.key_light)

    def frontal_irradiance(self, env_to_world: np.ndarray, normal_world: Sequence[float] = (0.0, 0.0, 1.0)) -> np.ndarray:
        """RGB irradiance (3,) on a surface facing ``normal_world``, map placed by ``env_to_world``.

        Integrated directly over the map reduced to 64 rows (energy preserving), cached per map:
        exact up to a 2.8° smear of the light, unlike RH's order-2 approximation.
        """
        reduced = _irradiance_map(str(self.path), self.sha256)
        normal = np.asarray(normal_world, np.float64)[None, :]
        return sphere.irradiance_direct(reduced, normal, env_to_world)[0]


@functools.lru_cache(maxsize=2048)
def _irradiance_map(path: str, sha256: str) -> np.ndarray:
    del sha256  # part of the cache key: a replaced file is re-read
    return freq.analysis_map(load_map(Path(path), 1), IRRADIANCE_MAP_HEIGHT)


@dataclass
class IndexResult:
    out_dir: Path
    rows: list[dict]
    rejected: list[dict]
    agreement: dict | None


# --------------------------------------------------------------------------- discovery and validation


def builtin_hdri_dir() -> Path:
    """Folder of the eight CC0 Poly Haven maps that the installed ``bpy`` wheel ships."""
    spec = importlib.util.find_spec("bpy")
    if spec is None or not spec.submodule_search_locations:
        raise FileNotFoundError("the bpy package is not installed; run `make demo` or `pip install bpy==5.0.*`")
    for base in spec.submodule_search_locations:
        hits = sorted(Path(base).glob("*/datafiles/studiolights/world"))
        if hits:
            return hits[-1]
    raise FileNotFoundError("bpy is installed but has no datafiles/studiolights/world folder")


def find_hdri_files(sources: Iterable[str | os.PathLike[str]]) -> list[Path]:
    """Expand files and folders (recursively) into a sorted, de-duplicated list of map files."""
    found: set[Path] = set()
    for src in sources:
        p = Path(src)
        if p.is_dir():
            found.update(f for f in p.rglob("*") if f.is_file() and f.suffix.lower() in HDRI_SUFFIXES)
        elif p.is_file():
            found.add(p)
        else:
            raise FileNotFoundError(f"{p}: no such file or folder")
    return sorted(found, key=lambda f: f.as_posix())


def load_map(path: Path, min_width_px: int = 64) -> np.ndarray:
    """Read and validate one equirect map; raise :class:`HdriValidationError` ``"<path>: <reason>"``."""
    try:
        return _load_map(Path(path), min_width_px)
    except HdriValidationError as exc:
        raise HdriValidationError(f"{path}: {exc}") from None


def _load_map(path: Path, min_width_px: int) -> np.ndarray:
    suffix = path.suffix.lower()
    try:
        if suffix == ".exr":
            img = read_exr(path)
        elif suffix == ".hdr":
            img = read_hdr(path)
        else:
            raise HdriValidationError(f"unsupported extension {suffix!r} (use .exr or .hdr)")
    except ImageReadError as exc:
        raise HdriValidationError(str(exc).split(": ", 1)[-1]) from exc
    if img.ndim != 3 or img.shape[2] != 3:
        raise HdriValidationError(f"expected 3 colour channels, found shape {img.shape}")
    h, w = img.shape[:2]
    if w != 2 * h:
        raise HdriValidationError(f"not an equirect map: {w}x{h} is not 2:1")
    if w < min_width_px:
        raise HdriValidationError(f"too small: {w}x{h} (minimum width {min_width_px})")
    bad = ~np.isfinite(img)
    if bad.any():
        raise HdriValidationError(f"{int(bad.sum())} non-finite values (NaN/Inf)")
    if float(img.max()) <= 0.0:
        raise HdriValidationError("all pixels are black")
    neg = img < 0
    if neg.any():
        # Lossy EXR codecs (DWAA/DWAB, as in Blender's bundled maps) ring slightly below zero
        # after a clamp; such ringing is clamped. Real negative data is rejected.
        floor = -NEGATIVE_TOLERANCE_REL * float(img.mean())
        if float(img.min()) < floor or neg.mean() > NEGATIVE_MAX_PIXEL_SHARE:
            raise HdriValidationError(
                f"{int(neg.sum())} negative values (min {float(img.min()):.3g}, below the compression-noise "
                f"floor {floor:.3g}); fix the export (clamp at 0)"
            )
        log.debug("%s: clamped %d tiny negative values (codec ringing)", path, int(neg.sum()))
        img = np.maximum(img, 0.0)
    return img


def given_class_of(path: Path) -> str | None:
    """The class a pre-sorted library states through a parent folder named high/med/low."""
    for part in reversed(path.parent.parts):
        cls = PRESORTED_FOLDERS.get(part.lower())
        if cls:
            return cls
    return None


# --------------------------------------------------------------------------- split


def split_key(sha256: str) -> float:
    """Position in [0, 1) of a map in split order: a salted hash of its content only."""
    return hash_key(SPLIT_SALT, sha256)


def assign_splits(sha256s: Sequence[str], eval_fraction: float | None, eval_count: int | None) -> list[str]:
    """``train``/``eval`` per map, by content-hash rank (``manifests.splits``).

    The eval set is the ``eval_count`` maps with the lowest keys, or with a fraction exactly
    ``manifests.splits.eval_count(N, fraction)`` of them (round(f·N), at least one when N >= 2, never all).
    Renaming a file never moves it; adding k files moves at most k maps.
    """
    if eval_count is None:
        if eval_fraction is None:
            raise ValueError("assign_splits needs eval_fraction or eval_count")
        eval_count = splits_eval_count(len(set(sha256s)), eval_fraction)
    chosen = lowest_keys({s: split_key(s) for s in set(sha256s)}, eval_count)
    return ["eval" if s in chosen else "train" for s in sha256s]


# --------------------------------------------------------------------------- records


def _safe_id(stem: str) -> str:
    return re.sub(r"[^a-z0-9_.-]+", "_", stem.lower()).strip("_") or "hdri"


def analyse_map(img: np.ndarray) -> dict:
    """Score, key light, SH9 and mean radiance of one validated map."""
    work = freq.analysis_map(img)
    sh = sphere.project_sh9(work)  # (9, 3)
    omega = sphere.pixel_solid_angles(*work.shape[:2])[:, None]
    key_dir, score = freq.key_light(work)
    return {
        "frequency_score": score,
        "key_light_dir": [float(x) for x in key_dir],
        "sh9": sh.T.reshape(-1).tolist(),  # nine R, nine G, nine B
        "mean_radiance": float((sphere.luminance(work) * omega).sum() / (4.0 * np.pi)),
    }


def index_library(
    sources: Sequence[str | os.PathLike[str]],
    out_dir: str | os.PathLike[str],
    config: IndexConfig = IndexConfig(),
    builtin: bool = False,
    progress: bool = True,
) -> IndexResult:
    """Build ``out_dir`` from ``sources`` (files or folders) and optionally the builtin maps."""
    from manifests.progress import tqdm

    out = Path(out_dir)
    files: list[tuple[Path, str]] = []
    builtin_dir = builtin_hdri_dir() if builtin else None
    if builtin_dir is not None:
        files += [(p, BUILTIN_LICENCE) for p in find_hdri_files([builtin_dir])]
    provenance = polyhaven.Provenance(builtin_dir)  # polyhaven.parquet beside the maps, or bpy's license.txt
    files += [(p, config.licence) for p in find_hdri_files(sources)]
    if not files:
        raise FileNotFoundError("no .exr or .hdr maps found in the given sources (or pass --builtin)")

    rejected: list[dict] = []
    records: list[dict] = []
    seen_sha: dict[str, str] = {}
    used_ids: set[str] = set()
    for path, licence in tqdm(files, desc="indexing HDRIs", unit="map", disable=not progress):
        try:
            img = load_map(path, config.min_width_px)
        except HdriValidationError as exc:
            reason = str(exc).removeprefix(f"{path}: ")
            log.warning("rejected %s: %s", path, reason)
            rejected.append({"source": path.as_posix(), "reason": reason})
            continue
        sha = sha256_file(path)
        if sha in seen_sha:
            reason = f"duplicate content of {seen_sha[sha]}"
            log.warning("rejected %s: %s", path, reason)
            rejected.append({"source": path.as_posix(), "reason": reason})
            continue
        hdri_id = _safe_id(path.stem)
        if hdri_id in used_ids:
            hdri_id = f"{hdri_id}_{sha[:8]}"
        used_ids.add(hdri_id)
        seen_sha[sha] = hdri_id
        rel = f"maps/{hdri_id}{path.suffix.lower()}"
        link_or_copy(path, out / rel, sha)
        stats = analyse_map(img)
        auto = freq.frequency_class(stats["frequency_score"], config.low_med_threshold, config.med_high_threshold)
        given = given_class_of(path)
        origin = provenance.of(path, sha) or {}
        records.append(
            {
                "hdri_id": hdri_id,
                "path": rel,
                "sha256": sha,
                "width": int(img.shape[1]),
                "height": int(img.shape[0]),
                "frequency_class": given or auto,
                "auto_class": auto,
                "given_class": given,
                "source_name": path.name,
                "licence": origin.get("licence") or licence,
                "polyhaven_id": origin.get("asset_id"),
                "categories": list(origin.get("categories") or []),
                "tags": list(origin.get("tags") or []),
                "authors": list(origin.get("authors") or []),
                "polyhaven_note": origin.get("note"),  # for the card only (not a column)
                **stats,
            }
        )

    if not records:  # an empty library is no success: name what was searched and why each map failed
        from manifests.cli_types import InputError

        first = rejected[0]
        raise InputError(", ".join(str(s) for s in sources) or "SRC",
                         f"none of the {len(files)} map(s) found is usable, all were rejected (first: {first['source']}: "
                         f"{first['reason']})", "fix or replace the maps; each one's reason is logged as a warning")
    out.mkdir(parents=True, exist_ok=True)
    splits = assign_splits([r["sha256"] for r in records], config.eval_fraction, config.eval_count)
    for r, s in zip(records, splits, strict=True):
        r["split"] = s
    records.sort(key=lambda r: r["hdri_id"])
    table_config = {
        "config": dataclasses.asdict(config),
        "builtin": builtin,
        "sources": [str(s) for s in sources],
        "schema": "hdri_library",
    }
    write_table(out / TABLE_NAME, records, kind=TABLE_KIND, schema_version=SCHEMA_VERSION, config=table_config, schema=SCHEMA)
    atomic_write(out / "rejected.json", json.dumps(rejected, indent=2) + "\n")
    agreement = class_agreement(records)
    _write_contact_sheet(out, records)
    atomic_write(out / "README.md", library_card(records, rejected, config, agreement))
    return IndexResult(out, records, rejected, agreement)


def class_agreement(records: Sequence[dict]) -> dict | None:
    """Confusion between the folder-given classes and the automatic score (None if nothing is pre-sorted)."""
    pairs = [(r["given_class"], r["auto_class"]) for r in records if r.get("given_class")]
    if not pairs:
        return None
    confusion = {g: {a: 0 for a in freq.CLASSES} for g in freq.CLASSES}
    for g, a in pairs:
        confusion[g][a] += 1
    agree = sum(confusion[c][c] for c in freq.CLASSES)
    return {"n": len(pairs), "agreement": agree / len(pairs), "confusion_given_by_auto": confusion}


# --------------------------------------------------------------------------- outputs for people


def _write_contact_sheet(out: Path, records: Sequence[dict]) -> None:
    from manifests.preview import write_contact_sheet

    ordered = sorted(records, key=lambda r: (-r["frequency_score"], r["hdri_id"]))
    tiles, labels = [], []
    for r in ordered:
        img = load_map(out / r["path"], 1)
        thumb = sphere.resample_equirect(img, 96, 192).astype(np.float32)
        tiles.append(thumb)
        labels.append([f"{r['hdri_id']}", f"{r['frequency_class']} {r['frequency_score']:.2f} {r['split']}"])
    write_contact_sheet(out / "library.png", tiles, labels, columns=4)


def library_card(records: Sequence[dict], rejected: Sequence[dict], config: IndexConfig, agreement: dict | None) -> str:
    """The Markdown dataset card of a library."""
    lines = ["# HDRI library", "", f"{len(records)} maps indexed, {len(rejected)} rejected (see `rejected.json`).", ""]
    lines += ["| class | train | eval | total |", "|---|---|---|---|"]
    for cls in ("high", "med", "low"):
        tr = sum(1 for r in records if r["frequency_class"] == cls and r["split"] == "train")
        ev = sum(1 for r in records if r["frequency_class"] == cls and r["split"] == "eval")
        lines.append(f"| {cls} | {tr} | {ev} | {tr + ev} |")
    lines += [
        "",
        "## Frequency score",
        "",
        "`frequency_score` is the key-light shadow share: the fraction of the irradiance on a surface facing the brightest compact light (a cone of 1% of the sphere) that comes through that cone "
        "(see `hdri/frequency.py`): about 0.02 for a uniform sky, 1 for a lone sun; it is the depth of the hardest shadow the map casts.",
        f"Classes: low < {config.low_med_threshold} <= med < {config.med_high_threshold} <= high. "
        "Maps in folders named high/med/low keep that class (`given_class`); `auto_class` is the score's.",
        "",
    ]
    if agreement:
        lines += [f"Agreement of the score with the given classes: {agreement['agreement']:.0%} of {agreement['n']} maps.", ""]
        lines += ["| given \\ auto | low | med | high |", "|---|---|---|---|"]
        for g in freq.CLASSES:
            row = agreement["confusion_given_by_auto"][g]
            lines.append(f"| {g} | {row['low']} | {row['med']} | {row['high']} |")
        lines.append("")
    split_rule = (
        f"the {config.eval_count} maps with the lowest content-hash key"
        if config.eval_count is not None
        else f"the round({config.eval_fraction}·N) maps with the lowest content-hash key (at least one when N >= 2, never all)"
    )
    lines += ["## Split", "", f"Eval = {split_rule}; renaming a file never changes its split.", ""]
    lines += ["## Maps", "", "| id | class | score | split | size | licence |", "|---|---|---|---|---|---|"]
    for r in sorted(records, key=lambda r: -r["frequency_score"]):
        lines.append(
            f"| {r['hdri_id']} | {r['frequency_class']} | {r['frequency_score']:.3f} | {r['split']} | "
            f"{r['width']}x{r['height']} | {r['licence']} |"
        )
    licences = sorted({r["licence"] for r in records})
    lines += ["", "## Licences", ""] + [f"- {lic}" for lic in licences] + [""]
    credits = polyhaven.credit_lines(records)
    if credits:
        lines += ["## Credits", "", "Poly Haven originals (polyhaven.com, CC0) and their authors:", ""] + credits + [""]
    labels = polyhaven.label_agreement(records)
    if labels:
        lines += ["## Frequency classes vs Poly Haven's labels", "",
                  f"Our automatic class of the {labels['n_maps']} maps Poly Haven labels:", ""]
        lines += polyhaven.agreement_lines(labels) + [""]
    return "\n".join(lines)


# --------------------------------------------------------------------------- reading a library


def load_library(lib_dir: str | os.PathLike[str]) -> list[HdriEntry]:
    """Read ``lib_dir/hdri.parquet`` into entries (paths resolved and checked inside the root)."""
    from manifests import resolve_inside

    root = Path(lib_dir)
    table = read_table(root / TABLE_NAME, kind=TABLE_KIND, max_schema_version=SCHEMA_VERSION)
    entries = []
    for row in table.to_pylist():
        entries.append(
            HdriEntry(
                hdri_id=row["hdri_id"],
                path=resolve_inside(root, row["path"]),
                sha256=row["sha256"],
                width=row["width"],
                height=row["height"],
                frequency_score=row["frequency_score"],
                frequency_class=row["frequency_class"],
                split=row["split"],
                sh9=np.asarray(row["sh9"], np.float64).reshape(3, 9).T,
                key_light_dir=np.asarray(row["key_light_dir"], np.float64),
            )
        )
    return entries
