"""The one error boundary of the console scripts (``datagen``, ``nersemble-scan``).

Every expected failure ends in exactly one line on stderr,

    ERROR <file or option>: <what went wrong> (<how to fix it>)

and a documented exit status (:data:`EXIT_STATUSES`); ``-v`` adds the traceback above that line. Library code
raises ``OSError`` or a ``ValueError`` subclass whose message starts with the file or key it is about
(``"scene.json: camera.width must be ..."``); :class:`InputError` (``manifests.cli_types``) carries the three parts explicitly.
"""

from __future__ import annotations

import argparse
import contextlib
import errno
import logging
import re
import signal
import sys
import threading
import traceback
from typing import Callable, Iterator, Sequence

from manifests.cli_types import InputError
from manifests.progress import restored_quiet

__all__ = ["InputError", "CliParser", "Terminated", "run_cli", "configure_logging", "describe", "error_line",
           "EXIT_STATUSES"]

EXIT_OK = 0
EXIT_FAILED_ITEMS = 1
EXIT_BAD_INPUT = 2
EXIT_INTERNAL = 3
EXIT_INTERRUPTED = 130
EXIT_TERMINATED = 143

EXIT_STATUSES = f"""\
exit status:
  {EXIT_OK}    success
  {EXIT_FAILED_ITEMS}    the run finished but some items failed or a check found problems (they are listed)
  {EXIT_BAD_INPUT}    bad input or an unusable file/folder (nothing was started, or what was written is complete)
  {EXIT_INTERNAL}    an internal error (a bug: rerun with -v and report the traceback)
  {EXIT_INTERRUPTED}  interrupted (Ctrl-C / SIGINT); rerun the same command to resume
  {EXIT_TERMINATED}  terminated (SIGTERM, e.g. a scheduler's preemption); rerun the same command to resume
errors are one line, `ERROR <file or option>: <what> (<fix>)`; -v prints the traceback too.
"""

log = logging.getLogger(__name__)


class CliParser(argparse.ArgumentParser):
    """``ArgumentParser`` whose errors become one :class:`InputError` line instead of usage + exit."""

    def error(self, message: str):  # type: ignore[override]
        where, what = _split_argparse(message)
        raise InputError(where, what, f"see `{self.prog} --help`")


def _split_argparse(message: str) -> tuple[str, str]:
    m = re.match(r"argument ([^:]+): (.*)", message, re.S)
    if m:
        where = m.group(1).split("/")[-1]  # "-o/--out" → "--out"
        return where, m.group(2)
    m = re.match(r"the following arguments are required: (.*)", message, re.S)
    if m:
        return m.group(1), "required"
    m = re.match(r"unrecognized arguments: (.*)", message, re.S)
    if m:
        return m.group(1), "unrecognized argument(s)"
    return "command line", message


_OS_FIXES = {
    errno.ENOENT: "check the path",
    errno.EACCES: "choose a folder you can write to, or fix its permissions",
    errno.EPERM: "choose a folder you can write to, or fix its permissions",
    errno.EROFS: "the file system is read-only; choose another --out",
    errno.ENOSPC: "the disk is full; free space and rerun the same command",
    errno.EDQUOT: "the disk quota is exhausted; free space and rerun the same command",
    errno.EEXIST: "remove it or choose another name",
    errno.ENOTDIR: "a file stands where a folder is needed; choose another path",
    errno.EISDIR: "a folder stands where a file is needed; choose another path",
    errno.ENAMETOOLONG: "use a shorter path",
}

_DEFAULT_FIXES = (
    ("SceneError", "fix the scene JSON; schema in docs/rendering.md"),
    ("ManifestError", "regenerate it, or check the dataset folder"),
    ("ImageReadError", "replace the file with a readable image"),
    ("OlatLayoutError", "check the FaceOLAT layout, see docs/olat.md"),
    ("ScanFormatError", "check the scan folder, see docs/scan_format.md"),
    ("UnicodeDecodeError", "save the file as UTF-8 text"),
    ("JSONDecodeError", "fix the JSON text"),
    ("HdriValidationError", "give an equirect .exr/.hdr map"),
    ("NersembleError", "check the NeRSemble layout, see docs/nersemble_scan.md"),
    ("OSError", "check the path"),
)


def _one_line(text: str) -> str:
    return " ".join(str(text).split())


def _looks_like_where(text: str) -> bool:
    return bool(text) and (text.startswith("-") or "/" in text or "\\" in text or "." in text) and len(text) < 400


def describe(exc: BaseException, command: str) -> tuple[str, str, str]:
    """``(where, what, fix)`` of an expected failure."""
    if isinstance(exc, InputError):
        return exc.where, exc.what, exc.fix or "see --help"
    if isinstance(exc, OSError) and (exc.filename is not None or exc.strerror is not None):
        where = exc.filename if exc.filename is not None else command
        what = exc.strerror or str(exc) or type(exc).__name__
        if exc.filename2 is not None:
            what = f"{what} (to {exc.filename2})"
        return str(where), what, _OS_FIXES.get(exc.errno or -1, "check the path and its permissions")
    message = _one_line(str(exc)) or type(exc).__name__
    if isinstance(exc, KeyError) and exc.args:
        message = f"missing key {exc.args[0]!r}"
    where, what = command, message
    head, sep, rest = message.partition(": ")
    if sep and _looks_like_where(head):
        where, what = head, rest
    m = re.search(r"^(.*?);\s+([^;]+)$", what)  # our messages: "<file>: <what>; <how to fix>"
    if m:
        return where, m.group(1), m.group(2)
    names = [c.__name__ for c in type(exc).__mro__]
    return where, what, next((f for n, f in _DEFAULT_FIXES if n in names), "see --help")


def error_line(where: str, what: str, fix: str) -> str:
    line = f"ERROR {_one_line(where)}: {_one_line(what)}"
    return line + (f" ({_one_line(fix)})" if fix else "")


class Terminated(KeyboardInterrupt):
    """SIGTERM, raised in the main thread so that it unwinds like Ctrl-C (staging removed, queued jobs cancelled)."""


@contextlib.contextmanager
def _sigterm_unwinds():
    if threading.current_thread() is not threading.main_thread():
        yield
        return

    def handler(_signum, _frame):
        raise Terminated()

    previous = signal.signal(signal.SIGTERM, handler)
    try:
        yield
    finally:
        signal.signal(signal.SIGTERM, previous)


_GLOBAL_FLAG = re.compile(r"-v+|--verbose|-q|--quiet")


def hoist_global_flags(argv: Sequence[str]) -> list[str]:
    """``-v``/``-q`` may come anywhere (``datagen pairs scans ... -v``): moved before the command."""
    cut = argv.index("--") if "--" in argv else len(argv)
    head = list(argv[:cut])
    flags = [a for a in head if _GLOBAL_FLAG.fullmatch(a)]
    return flags + [a for a in head if not _GLOBAL_FLAG.fullmatch(a)] + list(argv[cut:])


def _wants_traceback(argv: Sequence[str]) -> bool:
    for a in argv:
        if a == "--":
            break
        if a == "--verbose" or re.fullmatch(r"-v+", a):
            return True
    return False


@contextlib.contextmanager
def _restored_root_level() -> Iterator[None]:
    """Put the root logger's level back as it was on entry when the block ends, however it ends."""
    root = logging.getLogger()
    saved = root.level
    try:
        yield
    finally:
        root.setLevel(saved)


def run_cli(
    prog: str,
    build_parser: Callable[[], argparse.ArgumentParser],
    argv: Sequence[str] | None,
    configure: Callable[[argparse.Namespace], None] | None = None,
) -> int:
    """Parse ``argv``, run the chosen command and turn every failure into one line and an exit status."""
    argv = hoist_global_flags(list(sys.argv[1:] if argv is None else argv))
    verbose = _wants_traceback(argv)
    command = [prog]  # the command's name once parsed, for errors that name no file

    def fail(where: str, what: str, fix: str, status: int) -> int:
        if verbose:
            traceback.print_exc()
        print(error_line(where, what, fix), file=sys.stderr)
        return status

    try:
        # -q/-v (configure_logging) hold for this run only: the next in-process command starts from the same state
        with _sigterm_unwinds(), restored_quiet(), _restored_root_level():
            parser = build_parser()
            args = parser.parse_args(argv)
            command[0] = " ".join([prog, *(str(v) for k, v in vars(args).items()
                                          if (k == "command" or k.endswith(("_command", "_source"))) and v)])
            if configure is not None:
                configure(args)
            func = getattr(args, "func", None)
            if func is None:
                parser.print_help(sys.stderr)
                return EXIT_BAD_INPUT
            return int(func(args) or 0)
    except Terminated:
        return fail(command[0], "terminated (SIGTERM)", "rerun the same command to resume; finished work is kept",
                    EXIT_TERMINATED)
    except KeyboardInterrupt:
        return fail(command[0], "interrupted", "rerun the same command to resume; finished work is kept",
                    EXIT_INTERRUPTED)
    except (OSError, ValueError, KeyError) as exc:
        return fail(*describe(exc, command[0]), EXIT_BAD_INPUT)
    except SystemExit:
        raise  # --help, --version
    except Exception as exc:  # noqa: BLE001 - the boundary: a bug still ends in one line
        return fail(command[0], f"internal error {type(exc).__name__}: {exc}",
                    "a bug: rerun with -v for the traceback and report it", EXIT_INTERNAL)


def configure_logging(args: argparse.Namespace) -> None:
    """Log level from ``-v``/``-q`` (INFO by default); ``-q`` also turns every progress bar off
    (:func:`manifests.progress.set_quiet`, inherited by worker processes; :func:`run_cli` puts the switch and the
    root logger's level back when the command ends)."""
    from manifests.progress import set_quiet

    if getattr(args, "quiet", False):  # without -q an inherited OPENDELIGHT_QUIET=1 stays (run_cli restores it)
        set_quiet(True)
    verbose = getattr(args, "verbose", 0) or 0
    level = logging.WARNING if getattr(args, "quiet", False) else (logging.DEBUG if verbose > 1 else logging.INFO)
    logging.basicConfig(level=level, format="%(levelname)s %(name)s: %(message)s")
    logging.getLogger().setLevel(level)  # basicConfig sets nothing once the root has a handler (an earlier run)
