"""Atomic writes and hashing: the only way files are written by the toolkit.

Every output goes to a temporary name in the destination folder and is renamed
into place, so a crash (SIGKILL included) never leaves a half-written file
under the final name.
"""

from __future__ import annotations

import contextlib
import hashlib
import json
import os
import tempfile
from pathlib import Path
from typing import Any, Iterator

from manifests.writers import writer_tag

_CHUNK_BYTES = 1 << 20
_UMASK = os.umask(0o022)
os.umask(_UMASK)


@contextlib.contextmanager
def atomic_path(path: str | os.PathLike[str]) -> Iterator[Path]:
    """Yield a temporary path beside ``path``; rename it onto ``path`` on success.

    The temporary (``.<stem>.<host>.<pid>.<start>-<random>.tmp<suffix>``, the writer tag of
    ``manifests.writers``) keeps the final suffix so writers that dispatch on it work.
    On an exception the temporary is removed and ``path`` is left untouched.
    """
    final = Path(path)
    final.parent.mkdir(parents=True, exist_ok=True)
    # the writer's tag in the name lets a later run tell a killed writer's leftover from a live one's
    fd, tmp_name = tempfile.mkstemp(prefix=f".{final.stem}.{writer_tag()}-", suffix=f".tmp{final.suffix}",
                                    dir=final.parent)
    os.close(fd)
    tmp = Path(tmp_name)
    try:
        os.chmod(tmp, 0o666 & ~_UMASK)  # mkstemp creates 0600; published files get the usual mode
        yield tmp
        with open(tmp, "rb") as fh:
            os.fsync(fh.fileno())
        os.replace(tmp, final)
    except BaseException:
        with contextlib.suppress(FileNotFoundError):
            tmp.unlink()
        raise


def atomic_write(path: str | os.PathLike[str], data: bytes | str) -> str:
    """Write ``data`` atomically to ``path`` and return its sha256 hex digest."""
    payload = data.encode("utf-8") if isinstance(data, str) else data
    with atomic_path(path) as tmp:
        tmp.write_bytes(payload)
    return sha256_bytes(payload)


def link_or_copy(src: str | os.PathLike[str], dst: str | os.PathLike[str], sha256: str | None = None) -> None:
    """Publish ``src`` at ``dst`` as a hard link (a copy across file systems), atomically.

    Nothing is done when ``dst`` already is ``src`` or, given ``sha256``, already holds that content.
    """
    import shutil

    source, target = Path(src), Path(dst)
    if target.is_file() and (os.path.samefile(source, target) or (sha256 is not None and sha256_file(target) == sha256)):
        return
    with atomic_path(target) as tmp:
        tmp.unlink()
        try:
            os.link(source, tmp)
        except OSError:
            shutil.copyfile(source, tmp)


def sha256_bytes(data: bytes) -> str:
    return hashlib.sha256(data).hexdigest()


def sha256_file(path: str | os.PathLike[str]) -> str:
    digest = hashlib.sha256()
    with open(path, "rb") as fh:
        for chunk in iter(lambda: fh.read(_CHUNK_BYTES), b""):
            digest.update(chunk)
    return digest.hexdigest()


def canonical_json(obj: Any) -> str:
    """JSON with sorted keys and no whitespace: equal objects give equal strings."""
    return json.dumps(obj, sort_keys=True, separators=(",", ":"), ensure_ascii=True, default=_json_default)


def config_hash(config: Any) -> str:
    """sha256 of the canonical JSON of a configuration (stored in table metadata)."""
    return sha256_bytes(canonical_json(config).encode("utf-8"))


def _json_default(obj: Any) -> Any:
    import numpy as np

    if isinstance(obj, np.ndarray):
        return obj.tolist()
    if isinstance(obj, (np.floating, np.integer, np.bool_)):
        return obj.item()
    if isinstance(obj, Path):
        return obj.as_posix()
    raise TypeError(f"not JSON serialisable: {type(obj).__name__}")
