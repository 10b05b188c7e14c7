"""Argument types for every console script: ranges checked while the command line is parsed.

They live on the lowest floor so that every package's CLI module (``hdri.cli``, ``renderers.cli``, ``datagen``
and ``nersemble_scan``) can use them. Each type raises ``argparse.ArgumentTypeError`` with the accepted range,
so a bad value is refused before any work or file is written, and ``describe`` gives the same range for the
option's ``--help``.
"""

from __future__ import annotations

import argparse
import math
import os
import re
from pathlib import Path
from typing import Callable

__all__ = [
    "InputError",
    "int_range",
    "float_range",
    "positive_int",
    "nonneg_int",
    "fraction",
    "positive_float",
    "shard",
    "parse_shard",
    "int_list",
    "torch_device",
    "out_dir",
    "out_file",
    "describe",
    "SEED_MAX",
]

SEED_MAX = 2**31 - 1  # the largest seed both backends (Cycles' int seed, Mitsuba's uint32) and numpy accept


class InputError(ValueError):
    """Bad input, with the file or option it is about (``where``) and the fix; any floor may raise it and the
    console scripts' error boundary (``datagen.errors``) prints it as ``ERROR where: what (fix)``."""

    def __init__(self, where: str, what: str, fix: str = "") -> None:
        self.where, self.what, self.fix = str(where), str(what), str(fix)
        super().__init__(f"{self.where}: {self.what}" + (f" ({self.fix})" if self.fix else ""))


def _num(x: float) -> str:
    return str(x) if isinstance(x, int) else f"{x:g}"


def _range_text(lo: float | None, hi: float | None, lo_open: bool = False, hi_open: bool = False) -> str:
    if lo is not None and hi is not None:
        return f"in {'(' if lo_open else '['}{_num(lo)}, {_num(hi)}{')' if hi_open else ']'}"
    if lo is not None:
        return f"{'>' if lo_open else '>='} {_num(lo)}"
    if hi is not None:
        return f"{'<' if hi_open else '<='} {_num(hi)}"
    return "any value"


def int_range(lo: int | None = None, hi: int | None = None) -> Callable[[str], int]:
    """An integer in [lo, hi] (either bound may be open-ended)."""
    rng = _range_text(lo, hi)

    def parse(text: str) -> int:
        try:
            value = int(text, 10)
        except (TypeError, ValueError):
            raise argparse.ArgumentTypeError(f"expected an integer {rng}, got {text!r}") from None
        if (lo is not None and value < lo) or (hi is not None and value > hi):
            raise argparse.ArgumentTypeError(f"must be an integer {rng}, got {value}")
        return value

    parse.__name__ = f"integer {rng}"
    parse.range_text = f"integer {rng}"  # type: ignore[attr-defined]
    return parse


def float_range(lo: float | None = None, hi: float | None = None, *, lo_open: bool = False,
                hi_open: bool = False) -> Callable[[str], float]:
    """A finite number in the interval (bounds closed unless ``*_open``); NaN and inf are refused."""
    rng = _range_text(lo, hi, lo_open, hi_open)

    def parse(text: str) -> float:
        try:
            value = float(text)
        except (TypeError, ValueError):
            raise argparse.ArgumentTypeError(f"expected a number {rng}, got {text!r}") from None
        bad = not math.isfinite(value)
        if lo is not None:
            bad |= value <= lo if lo_open else value < lo
        if hi is not None:
            bad |= value >= hi if hi_open else value > hi
        if bad:
            raise argparse.ArgumentTypeError(f"must be a finite number {rng}, got {text}")
        return value

    parse.__name__ = f"number {rng}"
    parse.range_text = f"number {rng}"  # type: ignore[attr-defined]
    return parse


positive_int = int_range(1)
nonneg_int = int_range(0)
fraction = float_range(0.0, 1.0)
positive_float = float_range(0.0, None, lo_open=True)


def describe(parse: Callable[[str], object]) -> str:
    """The accepted range of a type made here, for ``--help`` texts."""
    return getattr(parse, "range_text", "")


def parse_shard(text: str) -> tuple[int, int]:
    """``"I/N"`` → ``(I, N)`` with ``0 <= I < N`` (the ``--shard`` option of every command); ValueError otherwise."""
    m = re.fullmatch(r"\s*(\d+)\s*/\s*(\d+)\s*", str(text or ""))
    if not m:
        raise ValueError(f"--shard: expected I/N with 0 <= I < N (e.g. 0/4), got {text!r}")
    i, n = int(m.group(1)), int(m.group(2))
    if not 0 <= i < n:
        raise ValueError(f"--shard: I/N needs 0 <= I < N, got {text!r}")
    return i, n


def shard(text: str) -> tuple[int, int]:
    """:func:`parse_shard` as an argparse type."""
    try:
        return parse_shard(text)
    except ValueError as exc:
        raise argparse.ArgumentTypeError(str(exc).removeprefix("--shard: ")) from None


def int_list(text: str) -> tuple[int, ...]:
    """Comma-separated integers >= 0 (``""`` is the empty list); duplicates refused."""
    parts = [p.strip() for p in (text or "").split(",")]
    if parts == [""]:
        return ()
    values = []
    for p in parts:
        if not re.fullmatch(r"\d+", p):
            raise argparse.ArgumentTypeError(f"expected comma-separated integers >= 0 (e.g. 17,203), got {p!r} in {text!r}")
        values.append(int(p))
    if len(set(values)) != len(values):
        raise argparse.ArgumentTypeError(f"lists a number twice: {text!r}")
    return tuple(values)


def torch_device(text: str) -> str:
    """``cpu``, ``auto``, ``cuda`` or ``cuda:N`` (whether CUDA is present is checked before work starts)."""
    if not re.fullmatch(r"cpu|auto|cuda(:\d+)?", text or ""):
        raise argparse.ArgumentTypeError(f"expected cpu, cuda, cuda:N or auto, got {text!r}")
    return text


def _nearest_existing(path: Path) -> Path:
    p = path.absolute()
    while not p.exists() and p != p.parent:
        p = p.parent
    return p


def _check_writable_folder(folder: Path, text: str) -> None:
    if not folder.is_dir():
        raise argparse.ArgumentTypeError(f"{text}: {folder} is a file, not a folder; choose another path")
    if not os.access(folder, os.W_OK | os.X_OK):
        raise argparse.ArgumentTypeError(f"{text}: the folder {folder} is not writable; choose another path")


def out_dir(text: str) -> Path:
    """An output folder: new, or an existing folder we may write in (never an existing file)."""
    path = Path(text)
    if not text:
        raise argparse.ArgumentTypeError("expected a folder path, got ''")
    if path.exists() and not path.is_dir():
        raise argparse.ArgumentTypeError(f"{text} is an existing file; give a folder (new or existing)")
    _check_writable_folder(_nearest_existing(path), text)
    return path


def out_file(text: str) -> Path:
    """An output file: new, or an existing file (replaced atomically); never a folder."""
    path = Path(text)
    if not text:
        raise argparse.ArgumentTypeError("expected a file path, got ''")
    if path.is_dir():
        raise argparse.ArgumentTypeError(f"{text} is a folder; give a file name (e.g. {Path(text) / 'report.json'})")
    _check_writable_folder(_nearest_existing(path.parent), text)
    return path
