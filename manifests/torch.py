"""PyTorch access to pair manifests: a ``Dataset`` over one or more manifests and a source-mixing sampler.

Import it explicitly (``from manifests.torch import PairDataset, SourceMixSampler``); ``import manifests``
stays free of torch.

- :class:`PairDataset` reads the rows of ``manifest.parquet`` files written by ``datagen pairs`` (each
  manifest's root is the folder that holds it) and returns per item a dict:
  ``image`` and ``albedo`` (3, H, W) float32, ``mask`` (1, H, W) float32 in [0, 1], ``source_index`` (int64
  scalar tensor: scan = 0, olat = 1, the paper's source-aware tokens), ``source``, ``sample_id``, ``split``
  (strings). Colour is linear Rec.709 by default (the ``*_exr`` file when the manifest has one, else the sRGB
  PNG decoded), or the PNG's sRGB-encoded values with ``colour="srgb"``. Files are opened only in
  ``__getitem__``, so the dataset pickles into ``DataLoader`` workers.
- :class:`SourceMixSampler` draws, for every index, the source first (scan with probability ``p``, else
  OLAT; the paper uses 0.5), then a uniform item of that source; deterministic per ``(seed, epoch)``.

Nothing is ever unpickled or ``torch.load``-ed; file contents can be checked against the manifest's sha256
on every read (``verify=True``).
"""

from __future__ import annotations

import logging
from collections import Counter
from pathlib import Path
from typing import Any, Callable, Iterator, Mapping, Sequence

import numpy as np
import torch
from torch.utils.data import Dataset, Sampler

from manifests.files import sha256_file
from manifests.pairs import COLOURS, ManifestSource, PairRecord, read_colour, read_mask, read_pair_records, record_path
from manifests.tables import ManifestError

log = logging.getLogger(__name__)

SPLITS = ("train", "eval")


def _as_list(value: str | int | Sequence[str | int] | None) -> list | None:
    if value is None:
        return None
    if isinstance(value, (str, int)):
        return [value]
    return list(value)


class PairDataset(Dataset):
    """Aligned training pairs from one or more pair manifests.

    Args:
        manifests: manifest files or dataset folders, or :class:`ManifestSource` entries (with overrides).
        split: ``"train"``, ``"eval"``, a list of them, or None for every row.
        sources: keep only these sources (names like ``"scan"`` or source indices); None keeps all.
        colour: ``"linear"`` (default; EXR when present, else decoded sRGB PNG) or ``"srgb"`` (PNG values).
        prefer_exr: in linear mode, read ``image_exr``/``albedo_exr`` when the manifest has them.
        verify: re-hash every file read against the manifest's sha256 (raises :class:`ManifestError`).
        transform: ``callable(sample_dict) -> sample_dict`` applied last (must be picklable for workers).
    """

    def __init__(
        self,
        manifests: str | Path | ManifestSource | Sequence[str | Path | ManifestSource],
        *,
        split: str | Sequence[str] | None = "train",
        sources: str | int | Sequence[str | int] | None = None,
        colour: str = "linear",
        prefer_exr: bool = True,
        verify: bool = False,
        transform: Callable[[dict[str, Any]], dict[str, Any]] | None = None,
    ) -> None:
        if colour not in COLOURS:
            raise ValueError(f"colour must be one of {COLOURS}, got {colour!r}")
        specs = [manifests] if isinstance(manifests, (str, Path, ManifestSource)) else list(manifests)
        if not specs:
            raise ValueError("PairDataset needs at least one manifest")
        splits = _as_list(split)
        if splits is not None:
            bad = [s for s in splits if s not in SPLITS]
            if bad:
                raise ValueError(f"unknown split(s) {bad}; use {SPLITS} or None for all")
        wanted = _as_list(sources)
        records: list[PairRecord] = []
        for spec in specs:
            records += read_pair_records(spec)
        if splits is not None:
            records = [r for r in records if r.split in splits]
        if wanted is not None:
            records = [r for r in records if r.source in wanted or r.source_index in wanted]
        dup = [sid for sid, n in Counter(r.sample_id for r in records).items() if n > 1]
        if dup:
            log.warning("%d sample ids appear in more than one manifest (e.g. %s)", len(dup), dup[0])
        self.records: tuple[PairRecord, ...] = tuple(records)
        self.colour = colour
        self.prefer_exr = prefer_exr
        self.verify = verify
        self.transform = transform

    def __len__(self) -> int:
        return len(self.records)

    @property
    def source_indices(self) -> np.ndarray:
        """(N,) int64: the source index of every item (what :class:`SourceMixSampler` mixes on)."""
        return np.array([r.source_index for r in self.records], dtype=np.int64)

    def _path(self, record: PairRecord, kind: str) -> Path:
        path = record_path(record, kind)
        if self.verify:
            sha = record.file(kind)[1]  # type: ignore[index]
            if not path.is_file():
                raise ManifestError(f"{path}: missing (sample {record.sample_id} of {record.manifest})")
            if sha is None or sha256_file(path) != sha:
                raise ManifestError(
                    f"{path}: does not match its sha256 in {record.manifest} (modified or corrupt); "
                    "run `datagen manifest verify` on the dataset and regenerate the sample"
                )
        return path

    def _colour(self, record: PairRecord, kind: str) -> np.ndarray:
        img = read_colour(record, kind, self.colour, prefer_exr=self.prefer_exr, path_of=self._path)
        return np.ascontiguousarray(img.transpose(2, 0, 1), dtype=np.float32)

    def _mask(self, record: PairRecord) -> np.ndarray:
        return np.ascontiguousarray(read_mask(record, path_of=self._path)[None], dtype=np.float32)

    def __getitem__(self, index: int) -> dict[str, Any]:
        record = self.records[index]
        image = self._colour(record, "image")
        albedo = self._colour(record, "albedo")
        mask = self._mask(record)
        if not (image.shape[1:] == albedo.shape[1:] == mask.shape[1:]):
            raise ManifestError(
                f"sample {record.sample_id} of {record.manifest}: image {image.shape[1:]}, albedo {albedo.shape[1:]} "
                f"and mask {mask.shape[1:]} differ in size"
            )
        sample: dict[str, Any] = {
            "image": torch.from_numpy(image),
            "albedo": torch.from_numpy(albedo),
            "mask": torch.from_numpy(mask),
            "source_index": torch.tensor(record.source_index, dtype=torch.int64),
            "source": record.source,
            "sample_id": record.sample_id,
            "split": record.split,
        }
        return self.transform(sample) if self.transform is not None else sample


def _seed_from(seed: int | None, generator: torch.Generator | None) -> int:
    if (seed is None) == (generator is None):
        raise ValueError("give exactly one of seed= or generator=")
    if generator is not None:
        return int(torch.randint(0, 2**62, (1,), generator=generator).item())
    return int(seed)


class SourceMixSampler(Sampler[int]):
    """Mix sources with fixed probabilities: per draw, a source, then a uniform item of it (with replacement).

    With two sources, ``p`` is the probability of ``first_source`` (default 0 = scan) and the other source
    gets ``1 - p`` (the paper: 0.5). ``probabilities`` (source index → probability) generalises to more
    sources. An epoch has ``num_samples`` draws (default: the dataset's length); the draws depend only on
    the seed (``seed=`` or one number drawn once from ``generator=``) and the epoch (:meth:`set_epoch`).
    """

    def __init__(
        self,
        data: PairDataset | Sequence[int] | np.ndarray,
        p: float = 0.5,
        *,
        probabilities: Mapping[int, float] | None = None,
        first_source: int = 0,
        num_samples: int | None = None,
        seed: int | None = None,
        generator: torch.Generator | None = None,
    ) -> None:
        indices = data.source_indices if isinstance(data, PairDataset) else np.asarray(data, dtype=np.int64)
        present = sorted(int(s) for s in np.unique(indices))
        if probabilities is None:
            if not 0.0 <= p <= 1.0:
                raise ValueError(f"p must be in [0, 1], got {p}")
            others = [s for s in present if s != first_source]
            if len(others) > 1:
                raise ValueError(f"sources {present} present: pass probabilities={{index: prob}} for more than two")
            other = others[0] if others else (1 if first_source == 0 else 0)
            probabilities = {first_source: p, other: 1.0 - p}
        probs = {int(k): float(v) for k, v in probabilities.items() if float(v) > 0.0}
        if any(v < 0 for v in probabilities.values()) or not probs:
            raise ValueError(f"probabilities must be >= 0 and not all zero, got {dict(probabilities)}")
        empty = [s for s in probs if s not in present]
        if empty:
            raise ValueError(
                f"source(s) {empty} have a non-zero probability but no items (sources present: {present}); "
                "add their manifest or set their probability to 0"
            )
        total = sum(probs.values())
        self.sources = tuple(sorted(probs))
        self.probs = np.array([probs[s] / total for s in self.sources])
        self.members = tuple(np.flatnonzero(indices == s).astype(np.int64) for s in self.sources)
        self.num_samples = int(num_samples if num_samples is not None else len(indices))
        if self.num_samples <= 0:
            raise ValueError("num_samples must be positive")
        self.seed = _seed_from(seed, generator)
        self.epoch = 0

    def set_epoch(self, epoch: int) -> None:
        """Select the epoch whose draws the next iteration yields (as DistributedSampler.set_epoch)."""
        self.epoch = int(epoch)

    def draws(self) -> np.ndarray:
        """(num_samples,) int64 dataset indices of the current epoch."""
        rng = np.random.default_rng(np.random.SeedSequence([self.seed, self.epoch]))
        which = rng.choice(len(self.sources), size=self.num_samples, p=self.probs)
        out = np.empty(self.num_samples, dtype=np.int64)
        for k, members in enumerate(self.members):
            sel = which == k
            out[sel] = members[rng.integers(0, len(members), size=int(sel.sum()))]
        return out

    def __iter__(self) -> Iterator[int]:
        return iter(self.draws().tolist())

    def __len__(self) -> int:
        return self.num_samples
