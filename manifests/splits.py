"""Held-out sets by hash rank, with an exact size.

Every input gets a key: a salted sha256 of something that does not change when the input is renamed or
moved (an HDRI's content hash, a subject's id). The eval set is the ``eval_count(N, f)`` inputs with the
lowest keys, where

    eval_count(N, f) = 0                          if N <= 1 or f <= 0
                       clamp(round_half_up(f·N), 1, N - 1)   otherwise

so a split never holds everything, nor nothing when there are two inputs or more and the fraction is
positive (three scans at 0.2 give one eval scan, one scan gives none). Renaming an input never moves it;
adding ``m`` inputs moves at most ``m`` existing ones (the eval set is a prefix of one fixed order).
Used by the HDRI library (``hdri.library``) and the pair plans (``datagen.pairs.plan``).
"""

from __future__ import annotations

import hashlib
import math
from typing import Mapping, Sequence


def hash_key(salt: str, text: str) -> float:
    """Position in [0, 1) of ``text`` in split order (a salted sha256)."""
    digest = hashlib.sha256(f"{salt}:{text}".encode()).digest()
    return int.from_bytes(digest[:8], "big") / 2.0**64


def eval_count(n: int, fraction: float) -> int:
    """Size of the eval set of ``n`` inputs at ``fraction`` (module docstring)."""
    if not 0.0 <= fraction <= 1.0:
        raise ValueError(f"eval fraction must be in [0, 1], got {fraction}")
    if n <= 1 or fraction <= 0.0:
        return 0
    return min(max(math.floor(fraction * n + 0.5), 1), n - 1)


def lowest_keys(keys: Mapping[str, float], count: int) -> set[str]:
    """The ``count`` names with the lowest keys (ties broken by name)."""
    order = sorted(keys, key=lambda name: (keys[name], name))
    return set(order[: max(0, min(count, len(order)))])


def rank_split(names: Sequence[str], salt: str, fraction: float | None = None, count: int | None = None) -> dict[str, str]:
    """``train``/``eval`` per name: the lowest-keyed ``count`` names (or ``eval_count(N, fraction)``) are eval."""
    unique = sorted(set(names))
    if count is None:
        if fraction is None:
            raise ValueError("rank_split needs a fraction or a count")
        count = eval_count(len(unique), fraction)
    chosen = lowest_keys({n: hash_key(salt, n) for n in unique}, count)
    return {n: ("eval" if n in chosen else "train") for n in unique}


def missing_splits(per_split: Mapping[str, int], splits: Sequence[str] = ("train", "eval")) -> list[str]:
    """The splits of ``splits`` that hold no item."""
    return [s for s in splits if per_split.get(s, 0) == 0]
