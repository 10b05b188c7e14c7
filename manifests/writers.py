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
import logging
import os
import re
import socket
import threading
import time
from dataclasses import dataclass
from pathlib import Path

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
        return time.time()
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
        return start is None or writer.start == 0 or start == writer.start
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
