"""Progress bars: every bar of the toolkit is a :func:`tqdm` from here, so that ``-q`` silences all of them.

:func:`tqdm` is ``tqdm.tqdm`` with one switch added: while :func:`quiet` holds it is disabled, whatever the caller
asked. The console scripts set the switch from ``-q`` (``datagen.errors.configure_logging`` calls
:func:`set_quiet`) for the run only (``run_cli`` restores it, :func:`restored_quiet`); it lives in the environment
variable :data:`QUIET_ENV`, so the worker processes a run starts (process pools, a local Ray) inherit it, and
``datagen.jobs.ray_init_kwargs`` passes it to a Ray cluster's workers. A run without ``-q`` leaves an inherited
``OPENDELIGHT_QUIET=1`` in place. Without ``-q`` nothing changes: each bar follows its caller's
``disable`` (``--no-progress``, ``progress=False``, "only for several items") and tqdm's own behaviour, which
writes to stderr whether or not it is a terminal (redirected to a file or a pipe, the updates arrive as
``\\r``-separated lines, at most one per 0.1 s, plus the final state).
"""

from __future__ import annotations

import os
from collections.abc import Iterator
from contextlib import contextmanager
from typing import Any

QUIET_ENV = "OPENDELIGHT_QUIET"  # "1": every progress bar off (set from -q); absent: bars as their callers ask


def set_quiet(quiet: bool) -> None:
    """Turn every progress bar off (``True``) or back to its caller's choice, here and in processes started later."""
    if quiet:
        os.environ[QUIET_ENV] = "1"
    else:
        os.environ.pop(QUIET_ENV, None)


@contextmanager
def restored_quiet() -> Iterator[None]:
    """Put :data:`QUIET_ENV` back as it was on entry (set or absent) when the block ends, however it ends: a
    console script's ``-q`` holds for that run only (``run_cli``), also when called in-process. Not thread-safe:
    :data:`os.environ` is process-wide, so two runs in threads of one process share (and restore over) one switch."""
    saved = os.environ.get(QUIET_ENV)
    try:
        yield
    finally:
        if saved is None:
            os.environ.pop(QUIET_ENV, None)
        else:
            os.environ[QUIET_ENV] = saved


def quiet() -> bool:
    """Whether progress bars are off (``-q``)."""
    return os.environ.get(QUIET_ENV) == "1"


def tqdm(*args: Any, disable: bool | None = False, **kwargs: Any) -> Any:
    """``tqdm.tqdm(*args, **kwargs)``, disabled under :func:`quiet` (``disable=None``, tqdm's "off when stderr is not
    a terminal", is passed on as is otherwise)."""
    from tqdm import tqdm as _tqdm

    return _tqdm(*args, disable=True if quiet() else disable, **kwargs)
