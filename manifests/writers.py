"""Who is writing a file or folder, and whether that writer still runs: safe on one host and across hosts.

Every staging folder, temporary file and output lock carries a **writer tag** ``<host>.<pid>.<start>``: the
host name (made of ``[A-Za-z0-9_]`` only, so the tag splits on dots), the process id, and the process start
time (clock ticks since boot, field 22 of ``/proc/<pid>/stat``; ``0`` where unknown). Liveness
(:func:`writer_alive`):

- **same host**: alive when the pid runs *and* has the same start time (a recycled pid is a new process, so
  its old writer is dead). Exact, no waiting.
- **another host**: its pids mean nothing here, so the writer's own **lease** decides: the file or folder's
  mtime, which a live writer renews (:class:`Heartbeat`, every ``LEASE_RENEW_S``). It is dead once that mtime is
  older than ``lease_s`` (default ``LEASE_S`` = 10 min), measured against the shared file system's own clock
  (a probe file's mtime), so clock skew between the nodes does not count.

The host name is ``socket.gethostname()`` unless ``OPENDELIGHT_HOST`` is set (two processes with different
values look like two hosts: the tests simulate a cluster that way). On one shared folder every node must have
a distinct host name.
"""

from __future__ import annotations

import contextlib
import hashlib
import json
import logging
import os
import re
import socket
import threading
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Iterator

log = logging.getLogger(__name__)

HOST_ENV = "OPENDELIGHT_HOST"
LEASE_S = 600.0  # another host's writer is dead once its lease is this old
LEASE_RENEW_S = 30.0  # how often a live writer renews its leases (well inside LEASE_S)
_HOST_MAX = 40


def host_name(raw: str | None = None) -> str:
    """This host's name as a tag part: ``[A-Za-z0-9_]`` only (long names end in a short hash, so distinct
    hosts keep distinct tags)."""
    name = raw if raw is not None else (os.environ.get(HOST_ENV) or socket.gethostname() or "host")
    clean = re.sub(r"[^A-Za-z0-9_]", "_", name) or "host"
    if clean != name or len(clean) > _HOST_MAX:  # a changed or shortened name: keep it distinct by a hash
        digest = hashlib.sha256(name.encode("utf-8")).hexdigest()[:8]
        clean = f"{clean[:_HOST_MAX - 9]}_{digest}"
    return clean


def process_start(pid: int) -> int | None:
    """The start time of process ``pid`` in clock ticks since boot, or None when it does not run (or this is
    not Linux: then liveness on this host falls back to the pid alone)."""
    try:
        stat = Path(f"/proc/{pid}/stat").read_text()
    except FileNotFoundError:
        return None
    except OSError:
        return None
    # the command name (field 2) is in parentheses and may hold spaces: split after its closing one
    fields = stat[stat.rindex(")") + 2:].split()
    return int(fields[19])  # field 22 overall


def _pid_runs(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:
        return True
    return True


@dataclass(frozen=True)
class Writer:
    host: str
    pid: int
    start: int  # 0: unknown

    @property
    def tag(self) -> str:
        return f"{self.host}.{self.pid}.{self.start}"

    @classmethod
    def parse(cls, tag: str) -> Writer | None:
        """The writer of ``<host>.<pid>.<start>``, or None when ``tag`` is not one."""
        parts = tag.split(".")
        if len(parts) != 3 or not parts[0] or not re.fullmatch(r"[A-Za-z0-9_]+", parts[0]):
            return None
        if not (parts[1].isdigit() and parts[2].isdigit()):
            return None
        return cls(parts[0], int(parts[1]), int(parts[2]))


def current_writer() -> Writer:
    """This process (the host name is read each call, so ``OPENDELIGHT_HOST`` set later counts)."""
    pid = os.getpid()
    if pid not in _START:
        _START[pid] = process_start(pid) or 0
    return Writer(host_name(), pid, _START[pid])


_START: dict[int, int] = {}


def writer_tag() -> str:
    return current_writer().tag


def fs_now(folder: Path) -> float:
    """The current time by the clock of the file system holding ``folder`` (the mtime of a probe file written
    there); the local clock if the folder cannot be written."""
    probe = Path(folder) / f".clock.{writer_tag()}.{threading.get_ident()}"
    try:
        probe.write_bytes(b"")
        return probe.stat().st_mtime
    except OSError:
        return time.time()  # lease clock: compared with mtimes for lease ages, never written anywhere
    finally:
        with contextlib.suppress(OSError):
            probe.unlink()


def writer_alive(writer: Writer, path: Path, lease_s: float = LEASE_S, now: float | None = None) -> bool:
    """Whether ``writer`` (of the file or folder ``path``) still runs; see the module docstring.

    ``now``: the file system's current time for another host's lease (:func:`fs_now` of ``path``'s folder
    when not given). A path that is gone is dead."""
    me = current_writer()
    if writer.host == me.host:
        if writer.pid == me.pid:  # this process (or an earlier one with a recycled pid): alive only if held now
            return writer.start == me.start and HEARTBEAT.holds(Path(path))
        if not _pid_runs(writer.pid):
            return False
        start = process_start(writer.pid)
        if start is None:  # gone since the kill test (Linux), or no /proc here: then the pid alone decides
            return not Path("/proc/self/stat").exists()
        return writer.start == 0 or start == writer.start
    try:
        mtime = Path(path).stat().st_mtime
    except FileNotFoundError:
        return False
    if now is None:
        now = fs_now(Path(path).parent)
    return now - mtime <= lease_s


class Heartbeat:
    """Renews the leases (mtimes) of the paths a live writer holds, every ``LEASE_RENEW_S``, on one daemon
    thread per process; ``with HEARTBEAT.hold(path): ...`` holds one."""

    def __init__(self, renew_s: float = LEASE_RENEW_S) -> None:
        self.renew_s = renew_s
        self._held: dict[Path, int] = {}
        self._lock = threading.Lock()
        self._thread: threading.Thread | None = None
        self._pid = 0

    @contextlib.contextmanager
    def hold(self, path: Path):
        path = Path(path)
        with self._lock:
            self._held[path] = self._held.get(path, 0) + 1
            if self._thread is None or self._pid != os.getpid() or not self._thread.is_alive():
                self._pid = os.getpid()
                self._thread = threading.Thread(target=self._run, name="lease-heartbeat", daemon=True)
                self._thread.start()
        try:
            yield path
        finally:
            with self._lock:
                self._held[path] -= 1
                if not self._held[path]:
                    del self._held[path]

    def holds(self, path: Path) -> bool:
        with self._lock:
            return Path(path) in self._held

    def renew(self) -> None:
        with self._lock:
            paths = list(self._held)
        for p in paths:
            with contextlib.suppress(OSError):
                os.utime(p)  # no explicit time: the file server's clock, as fs_now reads it

    def _run(self) -> None:
        while True:
            time.sleep(self.renew_s)
            self.renew()


HEARTBEAT = Heartbeat()


# --------------------------------------------------------------------------- one writer per output folder


class OutputBusy(ValueError):
    """Another live writer holds the output folder; the message names it and the folder."""


def _lock_holder(path: Path) -> tuple[Writer | None, str]:
    try:
        text = path.read_text(encoding="utf-8")
        doc = json.loads(text)
        return Writer(str(doc["host"]), int(doc["pid"]), int(doc["start"])), text
    except FileNotFoundError:
        raise
    except (OSError, ValueError, KeyError, TypeError):
        return None, ""


class OutputLock:
    """One writer per output folder ``out``: the lock file ``<parent>/.<name>.lock`` (JSON: host, pid, start,
    command), created exclusively, renewed by the heartbeat while held, removed on release.

    A lock whose holder is dead by :func:`writer_alive` (this host: pid gone or recycled; another host: lease
    older than ``lease_s``) is taken over; a live one raises :class:`OutputBusy`. Taking over renames the stale
    lock aside first and checks it moved the stale one (two takers cannot both win)."""

    def __init__(self, out: Path, lease_s: float = LEASE_S, what: str = "--out") -> None:
        out = Path(out).absolute()
        self.out, self.lease_s, self.what = out, lease_s, what
        self.path = out.parent / f".{out.name}.lock"
        self._hold: contextlib.AbstractContextManager | None = None

    def acquire(self) -> OutputLock:
        import sys

        me = current_writer()
        self.path.parent.mkdir(parents=True, exist_ok=True)
        record = json.dumps({"host": me.host, "pid": me.pid, "start": me.start, "command": " ".join(sys.argv)[:500]})
        for _ in range(5):
            try:
                fd = os.open(self.path, os.O_CREAT | os.O_EXCL | os.O_WRONLY, 0o644)
            except FileExistsError:
                try:
                    holder, text = _lock_holder(self.path)
                except FileNotFoundError:
                    continue  # released meanwhile: try again
                if holder is None:  # being written right now, or garbage: its age decides
                    try:
                        age = fs_now(self.path.parent) - self.path.stat().st_mtime
                    except FileNotFoundError:
                        continue
                    if age <= self.lease_s:
                        raise self._busy(None) from None
                elif writer_alive(holder, self.path, self.lease_s):
                    raise self._busy(holder) from None
                self._take_over(text)
                continue
            with os.fdopen(fd, "w", encoding="utf-8") as fh:
                fh.write(record)
            self._hold = HEARTBEAT.hold(self.path)
            self._hold.__enter__()
            return self
        raise self._busy(None)

    def _take_over(self, stale_text: str) -> None:
        aside = self.path.with_name(f"{self.path.name}.takeover.{writer_tag()}")
        try:
            os.rename(self.path, aside)
        except FileNotFoundError:
            return
        try:
            moved = aside.read_text(encoding="utf-8")
        except OSError:
            moved = None
        if moved == stale_text:
            log.warning("%s: took over the lock of a writer that is gone (%s)", self.out, stale_text or "unreadable")
        else:  # another taker won and we moved its fresh lock: put it back
            with contextlib.suppress(OSError):
                os.link(aside, self.path)
        with contextlib.suppress(OSError):
            aside.unlink()

    def _busy(self, holder: Writer | None) -> OutputBusy:
        who = "another process" if holder is None else f"host {holder.host}, pid {holder.pid}"
        return OutputBusy(f"{self.what} {self.out}: {who} is writing into this folder (lock {self.path}) (wait for it "
                          "to end or choose another folder; a lock of a writer that is gone is taken over by itself)")

    def release(self) -> None:
        if self._hold is not None:
            self._hold.__exit__(None, None, None)
            self._hold = None
            with contextlib.suppress(FileNotFoundError):
                self.path.unlink()

    def __enter__(self) -> OutputLock:
        return self.acquire()

    def __exit__(self, *exc: object) -> None:
        self.release()


def clear_stale_beside(out: Path, lease_s: float = LEASE_S) -> list[Path]:
    """Remove the ``.<name>.staging.<tag>`` / ``.<name>.old.<tag>`` folders beside ``out`` whose writer is dead
    (and the ``.<name>.staging-<pid>`` / ``.<name>.old-<pid>`` ones of the versions before writer tags, as
    they were: all of them). An ``old`` folder while ``out`` is missing (a writer killed between moving the
    earlier output aside and putting the new one in place) is put back at ``out`` instead."""
    import shutil

    out = Path(out).absolute()
    if not out.parent.is_dir():
        return []
    removed = []
    now = fs_now(out.parent)
    for entry in out.parent.glob(f".{out.name}.*"):
        rest = entry.name[len(out.name) + 2:]
        kind, _, tag = rest.partition(".")
        if kind in ("staging", "old"):
            writer = Writer.parse(tag)
            if writer is None or writer_alive(writer, entry, lease_s, now):
                continue
        elif not re.fullmatch(r"(staging|old)-\d+", rest):
            continue
        if kind.startswith("old") and not out.exists():  # killed between its two renames: the old output is back
            os.rename(entry, out)
            log.warning("%s: restored the earlier output that a killed writer had moved aside", out)
            continue
        shutil.rmtree(entry, ignore_errors=True)
        removed.append(entry)
    return removed


@contextlib.contextmanager
def staged_output(out: Path, marker: str, what: str = "--out") -> Iterator[Path]:
    """Write a whole output folder through staging: ``with staged_output(out, "weights.json") as stage:``
    write everything into ``stage``; on success it replaces ``out`` wholesale by rename (a crash leaves the
    old ``out`` intact, never a mix); on an error nothing of it stays. One writer per ``out`` at a time
    (:class:`OutputLock`). ``out`` must be new, empty or an earlier output of the same kind (it holds
    ``marker``); anything else is refused, never deleted."""
    import shutil

    out = Path(out).absolute()
    if out.is_dir() and any(out.iterdir()) and not (out / marker).is_file():
        raise ValueError(f"{what} {out}: holds files that are not an earlier output of this command (no {marker}) "
                         "(give a new or empty folder)")
    with OutputLock(out, what=what):
        clear_stale_beside(out)
        stage = out.with_name(f".{out.name}.staging.{writer_tag()}")
        shutil.rmtree(stage, ignore_errors=True)
        stage.mkdir(parents=True)
        try:
            with HEARTBEAT.hold(stage):
                yield stage
            if not (stage / marker).is_file():
                raise RuntimeError(f"{out}: the command wrote no {marker}")
            if out.exists():
                old = out.with_name(f".{out.name}.old.{writer_tag()}")
                os.rename(out, old)
                os.rename(stage, out)
                shutil.rmtree(old, ignore_errors=True)
            else:
                os.rename(stage, out)
        finally:
            shutil.rmtree(stage, ignore_errors=True)
