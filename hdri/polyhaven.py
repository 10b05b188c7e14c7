"""HDRIs from their source: Poly Haven's public API, resumable and verified downloads, ``polyhaven.parquet``.

The API's shape is the one its own repository documents (Poly-Haven/Public-API, ``swagger.yml`` at commit
2a6218e of 2026-08-11, with ``README.md``, ``ToS.md`` and ``routes/files.js``); nothing here is guessed:

- ``GET /assets?t=hdris[&c=cat1,cat2]`` → ``{asset_id: {name, type (0 = HDRI), date_published (epoch seconds),
  authors {name: credit}, categories [...], tags [...], ...}}``; ``c`` keeps the assets in *all* the categories.
- ``GET /files/{id}`` → ``{"hdri": {"1k": {"exr": {"url", "md5", "size"}, "hdr": {...}}, "2k": ...}, ...}``
  (schemas ``hdriFiles`` and ``file``); a 404 when no asset has that id.
- Asset ids match ``^[a-zA-Z0-9_-]+$``, at most 50 characters (``routes/files.js``); only such ids become file names.
- Terms (``ToS.md`` 2.4): every call carries a unique User-Agent naming the software; the assets are CC0.

Flow: listing → records (:class:`RemoteFile`) → plan (local state of each file) → downloads (a small thread pool;
each file to ``<name>.part`` with HTTP range resume, size and MD5 checked, sha256 of what was written, renamed into
place) → ``polyhaven.parquet`` (through ``manifests.write_table``). Failures are collected, one line each, and the
run goes on. Tests point ``api_url`` at a local server; nothing here has a default that runs on import.
"""

from __future__ import annotations

import contextlib
import dataclasses
import email.utils
import hashlib
import http.client
import json
import logging
import os
import re
import threading
import time
import urllib.error
import urllib.parse
import urllib.request
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass, field
from pathlib import Path
from typing import Callable, Iterable, Iterator, Mapping, Sequence

import pyarrow as pa

from manifests import read_table, resolve_inside, write_table

log = logging.getLogger(__name__)

DEFAULT_API_URL = "https://api.polyhaven.com"
RESOLUTIONS = ("1k", "2k", "4k", "8k")
FORMATS = ("exr", "hdr")
LICENCE = "CC0 1.0 (Poly Haven, polyhaven.com)"
ASSET_PAGE = "https://polyhaven.com/a/{asset_id}"
ASSET_ID = re.compile(r"[A-Za-z0-9_-]{1,50}")  # routes/files.js: validPattern, MAX_ID_LENGTH
TABLE_NAME = "polyhaven.parquet"
TABLE_KIND = "polyhaven_downloads"
SCHEMA_VERSION = 1
CHUNK_BYTES = 1 << 18
MAX_JSON_BYTES = 64 << 20
HTML_PREFIXES = (b"<!doctype html", b"<html", b"<head", b"<body", b"<?xml")

SCHEMA = pa.schema(
    [
        ("asset_id", pa.string()),
        ("name", pa.string()),
        ("categories", pa.list_(pa.string())),
        ("tags", pa.list_(pa.string())),
        ("authors", pa.list_(pa.string())),
        ("licence", pa.string()),
        ("date_published", pa.timestamp("s", tz="UTC")),
        ("resolution", pa.string()),
        ("format", pa.string()),
        ("url", pa.string()),
        ("md5", pa.string()),
        ("size_bytes", pa.int64()),
        ("sha256", pa.string()),
        ("path", pa.string()),
    ]
)

# Poly Haven's own labels that say something about lighting (legacy `categories`, see swagger.yml's
# /categories example); the contrast ones map onto our frequency classes.
CONTRAST_LABELS = {"high contrast": "high", "medium contrast": "med", "low contrast": "low"}
LIGHT_LABELS = ("natural light", "artificial light", "studio", "outdoor", "indoor")
LABELS = (*CONTRAST_LABELS, *LIGHT_LABELS)
CLASSES = ("low", "med", "high")


def user_agent(contact: str | None = None) -> str:
    """The unique User-Agent the API's terms ask for: the toolkit's name and version (and a contact if given)."""
    from importlib import metadata

    try:
        version = metadata.version("opendelight-datagen")
    except metadata.PackageNotFoundError:
        version = "unknown"
    return f"opendelight-datagen/{version} (+{contact})" if contact else f"opendelight-datagen/{version}"


@dataclass(frozen=True)
class FetchConfig:
    """Settings of ``datagen hdri fetch polyhaven`` (times in seconds)."""

    api_url: str = DEFAULT_API_URL
    resolution: str = "1k"
    file_format: str = "exr"
    categories: tuple[str, ...] = ()
    limit: int | None = None
    workers: int = 3
    timeout_s: float = 60.0
    retries: int = 4
    retry_wait_s: float = 2.0  # first backoff; doubled per retry
    max_wait_s: float = 300.0  # cap on any single wait (Retry-After included)
    contact: str | None = None

    def __post_init__(self) -> None:
        if self.resolution not in RESOLUTIONS:
            raise ValueError(f"resolution must be one of {', '.join(RESOLUTIONS)}, got {self.resolution!r}")
        if self.file_format not in FORMATS:
            raise ValueError(f"file_format must be one of {', '.join(FORMATS)}, got {self.file_format!r}")
        if not re.match(r"https?://[^/\s]+", self.api_url):
            raise ValueError(f"api_url must be an http(s) URL, got {self.api_url!r}")
        if self.limit is not None and self.limit < 0:
            raise ValueError("limit must be >= 0")
        if not 1 <= self.workers <= 16:
            raise ValueError("workers must be in [1, 16]")
        if self.timeout_s <= 0 or self.retry_wait_s < 0 or self.max_wait_s < 0 or self.retries < 0:
            raise ValueError("timeout_s must be > 0; retries, retry_wait_s and max_wait_s >= 0")


@dataclass(frozen=True)
class RemoteFile:
    """One map of one asset as the API lists it (``size_bytes`` and ``md5`` are the API's)."""

    asset_id: str
    name: str
    categories: tuple[str, ...]
    tags: tuple[str, ...]
    authors: tuple[str, ...]
    date_published_s: int | None
    resolution: str
    file_format: str
    url: str
    md5: str
    size_bytes: int

    @property
    def filename(self) -> str:
        """Poly Haven's own file name, ``<id>_<res>.<format>``, built from the validated id only."""
        return f"{self.asset_id}_{self.resolution}.{self.file_format}"


@dataclass(frozen=True)
class Failure:
    """One thing that did not come through: ``where`` (asset id or URL), ``what``, ``fix``."""

    where: str
    what: str
    fix: str = "rerun the same command to retry; verified files are kept"

    def line(self) -> str:
        return f"ERROR {self.where}: {self.what} ({self.fix})"


@dataclass
class FetchResult:
    out_dir: Path
    files: list[RemoteFile] = field(default_factory=list)  # the plan
    verified: list[dict] = field(default_factory=list)  # table rows of this run's verified files
    downloaded_files: int = 0
    downloaded_bytes: int = 0
    already_verified: int = 0
    failures: list[Failure] = field(default_factory=list)
    table: Path | None = None
    listed_assets: int = 0


class FetchFailure(Exception):
    """A failure of one request or file that is not worth (or no longer worth) retrying."""

    def __init__(self, where: str, what: str) -> None:
        super().__init__(f"{where}: {what}")
        self.where, self.what = where, what


class _Retry(Exception):
    """A transient failure; ``wait_s`` overrides the backoff (Retry-After), ``progressed`` keeps the budget."""

    def __init__(self, what: str, wait_s: float | None = None, progressed: bool = False, hold_all: bool = False):
        super().__init__(what)
        self.what, self.wait_s, self.progressed, self.hold_all = what, wait_s, progressed, hold_all


# --------------------------------------------------------------------------- HTTP


def retry_after_s(value: str | None) -> float | None:
    """Seconds of a ``Retry-After`` header (delta-seconds or an HTTP-date), None when absent or unreadable."""
    if not value:
        return None
    value = value.strip()
    if re.fullmatch(r"\d+(\.\d+)?", value):
        return float(value)
    try:
        when = email.utils.parsedate_to_datetime(value)
    except (TypeError, ValueError):
        return None
    wall_timestamp_s = time.time()  # timestamp: only to turn an HTTP-date into a wait, never written
    return max(0.0, when.timestamp() - wall_timestamp_s)


class _Client:
    """GET with a User-Agent, a timeout, backoff on 429 (honouring Retry-After, for every worker) and 5xx."""

    def __init__(self, config: FetchConfig) -> None:
        self.config = config
        self.user_agent = user_agent(config.contact)
        self._lock = threading.Lock()
        self._not_before = 0.0  # time.monotonic() before which nobody sends (a 429's Retry-After)
        self.stop = threading.Event()  # set on Ctrl-C / SIGTERM: waits end, downloads stop at their next chunk

    def _sleep(self, seconds: float) -> None:
        if self.stop.wait(seconds):
            raise FetchFailure("run", "stopped; rerun the same command to resume")

    def open(self, url: str, headers: Mapping[str, str] | None = None) -> http.client.HTTPResponse:
        while True:
            with self._lock:
                wait = self._not_before - time.monotonic()
            if wait <= 0:
                break
            self._sleep(wait)
        req = urllib.request.Request(url, headers={"User-Agent": self.user_agent, **(headers or {})})
        return urllib.request.urlopen(req, timeout=self.config.timeout_s)  # noqa: S310 - http(s) checked in config

    def transient(self, exc: BaseException) -> _Retry | None:
        """The :class:`_Retry` an exception stands for, None when it is permanent."""
        if isinstance(exc, urllib.error.HTTPError):
            code = exc.code
            wait = retry_after_s(exc.headers.get("Retry-After") if exc.headers else None)
            if wait is not None:
                wait = min(wait, self.config.max_wait_s)
            if code == 429:
                after = f"Retry-After {wait:g} s" if wait is not None else "no Retry-After"
                return _Retry(f"HTTP 429 Too Many Requests ({after})", wait, hold_all=True)
            if 500 <= code < 600:
                return _Retry(f"HTTP {code} {exc.reason}", wait)
            return None
        if isinstance(exc, (urllib.error.URLError, OSError, http.client.HTTPException)):
            reason = getattr(exc, "reason", None) or exc
            return _Retry(f"{type(exc).__name__}: {reason}")
        return None

    def retrying(self, where: str, attempt: Callable[[], object]) -> object:
        """Run ``attempt`` until it returns, retrying transient failures with backoff; raise FetchFailure."""
        tries = 0
        while True:
            if self.stop.is_set():
                raise FetchFailure(where, "stopped")
            try:
                return attempt()
            except FetchFailure:
                raise
            except _Retry as r:
                retry = r
            except urllib.error.HTTPError as exc:
                retry = self.transient(exc)
                if retry is None:
                    raise FetchFailure(where, f"HTTP {exc.code} {exc.reason}") from None
            except (urllib.error.URLError, OSError, http.client.HTTPException) as exc:
                retry = self.transient(exc) or _Retry(f"{type(exc).__name__}: {exc}")
            if not retry.progressed:
                tries += 1
            if tries > self.config.retries:
                raise FetchFailure(where, f"{retry.what} (gave up after {tries} tries)") from None
            wait = retry.wait_s if retry.wait_s is not None else self.config.retry_wait_s * 2 ** max(tries - 1, 0)
            wait = min(wait, self.config.max_wait_s)
            if retry.hold_all:
                with self._lock:
                    self._not_before = max(self._not_before, time.monotonic() + wait)
            log.info("%s: %s; retrying in %.1f s", where, retry.what, wait)
            if not retry.hold_all:
                self._sleep(wait)

    def get_json(self, url: str) -> object:
        """A JSON document; a cut-off or non-JSON body is retried, then named."""

        def attempt() -> object:
            with self.open(url, {"Accept": "application/json"}) as resp:
                declared = resp.headers.get("Content-Length")
                body = resp.read(MAX_JSON_BYTES + 1)
            if len(body) > MAX_JSON_BYTES:
                raise FetchFailure(url, f"response larger than {MAX_JSON_BYTES >> 20} MiB")
            try:
                return json.loads(body.decode("utf-8"))
            except (UnicodeDecodeError, json.JSONDecodeError) as exc:
                log.debug("%s: %s", url, exc)
                cut = f" of {declared} declared" if declared else ""
                raise _Retry(f"not complete JSON ({len(body)} bytes{cut}: cut off, or not the API's answer)") from None

        return self.retrying(url, attempt)


# --------------------------------------------------------------------------- listing (pure parsing + requests)


def _strings(value: object) -> tuple[str, ...]:
    if not isinstance(value, list):
        return ()
    return tuple(sorted({str(v).strip() for v in value if isinstance(v, (str, int, float)) and str(v).strip()}))


def _authors(value: object) -> tuple[str, ...]:
    """``{"Greg Zaal": "All"}`` → ``("Greg Zaal",)``; another credit is kept: ``"Name (Photography)"``."""
    if not isinstance(value, dict):
        return ()
    out = []
    for name, credit in sorted(value.items()):
        credit = str(credit).strip()
        out.append(str(name) if credit in ("", "All") else f"{name} ({credit})")
    return tuple(out)


def select_assets(listing: object, categories: Sequence[str] = (), limit: int | None = None) -> list[tuple[str, dict]]:
    """The HDRI assets of an ``/assets`` answer, in all of ``categories``, sorted by id, the first ``limit``.

    Raises ValueError when the answer is not the documented ``{asset_id: {...}}`` object.
    """
    if not isinstance(listing, dict):
        raise ValueError(f"expected an object of assets by id, got {type(listing).__name__}")
    wanted = {c.strip().lower() for c in categories if c.strip()}
    chosen = []
    for asset_id, meta in sorted(listing.items()):
        if not isinstance(meta, dict) or meta.get("type", 0) != 0:
            continue
        cats = {c.lower() for c in _strings(meta.get("categories"))}
        if wanted <= cats:
            chosen.append((str(asset_id), meta))
    return chosen if limit is None else chosen[:limit]


def remote_file(asset_id: str, meta: Mapping, files: object, resolution: str, file_format: str) -> RemoteFile:
    """The :class:`RemoteFile` of one asset from its ``/files`` answer; ValueError naming what is missing."""
    if not ASSET_ID.fullmatch(asset_id):
        raise ValueError(f"asset id {asset_id!r} is not [A-Za-z0-9_-]{{1,50}}; refusing it as a file name")
    if not isinstance(files, dict) or not isinstance(files.get("hdri"), dict):
        raise ValueError("the /files answer has no 'hdri' object")
    by_format = files["hdri"].get(resolution)
    entry = by_format.get(file_format) if isinstance(by_format, dict) else None
    if not isinstance(entry, dict):
        offered = sorted(k for k, v in files["hdri"].items() if isinstance(v, dict) and file_format in v)
        raise ValueError(f"no {resolution} {file_format} file (offered: {', '.join(offered) or 'none'})")
    url, md5, size = entry.get("url"), entry.get("md5"), entry.get("size")
    if not (isinstance(url, str) and re.match(r"https?://", url)):
        raise ValueError(f"the {resolution} {file_format} file has no http(s) url")
    if not (isinstance(md5, str) and re.fullmatch(r"[0-9a-fA-F]{32}", md5)):
        raise ValueError(f"the {resolution} {file_format} file has no valid md5")
    if not (isinstance(size, int) and size > 0):
        raise ValueError(f"the {resolution} {file_format} file has no positive size")
    published = meta.get("date_published")
    return RemoteFile(
        asset_id=asset_id,
        name=str(meta.get("name") or asset_id),
        categories=_strings(meta.get("categories")),
        tags=_strings(meta.get("tags")),
        authors=_authors(meta.get("authors")),
        date_published_s=int(published) if isinstance(published, (int, float)) else None,
        resolution=resolution,
        file_format=file_format,
        url=url,
        md5=md5.lower(),
        size_bytes=size,
    )


def _api(config: FetchConfig, path: str, query: Mapping[str, str] | None = None) -> str:
    base = config.api_url.rstrip("/")
    url = f"{base}/{path.lstrip('/')}"
    return f"{url}?{urllib.parse.urlencode(query)}" if query else url


def list_files(config: FetchConfig, client: _Client, failures: list[Failure]) -> tuple[int, list[RemoteFile]]:
    """(assets listed, files to fetch): the listing, then each chosen asset's ``/files`` in the pool."""
    query = {"t": "hdris"}
    if config.categories:
        query["c"] = ",".join(config.categories)
    url = _api(config, "assets", query)
    try:
        listing = client.get_json(url)
        assets = select_assets(listing, config.categories, config.limit)
    except FetchFailure as exc:
        failures.append(Failure(exc.where, exc.what, "check --api-url, or retry later"))
        return 0, []
    except ValueError as exc:
        failures.append(Failure(url, f"not the documented asset listing: {exc}", "check --api-url"))
        return 0, []

    def one(item: tuple[str, dict]) -> RemoteFile | Failure:
        asset_id, meta = item
        if not ASSET_ID.fullmatch(asset_id):
            return Failure(repr(asset_id), "not a valid Poly Haven id; skipped", "report it to Poly Haven")
        try:
            files = client.get_json(_api(config, f"files/{asset_id}"))
            return remote_file(asset_id, meta, files, config.resolution, config.file_format)
        except FetchFailure as exc:
            if exc.what.startswith("HTTP 404"):
                return Failure(asset_id, f"{exc.what} at {exc.where}", "the API lists it but has no files for it; "
                               "retry later or leave it out")
            return Failure(asset_id, f"{exc.what} at {exc.where}")
        except ValueError as exc:
            return Failure(asset_id, str(exc), "choose another --resolution/--format, or skip this asset")

    out: list[RemoteFile] = []
    for res in _pool_map(client, one, assets):
        (failures if isinstance(res, Failure) else out).append(res)
    return len(assets), out


def _pool_map(client: _Client, fn: Callable, items: Sequence) -> Iterator:
    """``fn`` over ``items`` in ``client.config.workers`` threads, in order; Ctrl-C/SIGTERM stops them promptly."""
    pool = ThreadPoolExecutor(max_workers=client.config.workers, thread_name_prefix="polyhaven")
    try:
        yield from pool.map(fn, items)
    except BaseException:
        client.stop.set()  # waits end and downloads stop at their next chunk; .part files stay for a resume
        pool.shutdown(wait=True, cancel_futures=True)
        raise
    finally:
        pool.shutdown(wait=True)


# --------------------------------------------------------------------------- one file


def file_hashes(path: Path) -> tuple[str, str]:
    """(md5, sha256) of a file, in one pass."""
    md5, sha = hashlib.md5(usedforsecurity=False), hashlib.sha256()
    with open(path, "rb") as fh:
        for chunk in iter(lambda: fh.read(1 << 20), b""):
            md5.update(chunk)
            sha.update(chunk)
    return md5.hexdigest(), sha.hexdigest()


def verified_sha256(path: Path, rf: RemoteFile) -> str | None:
    """sha256 of ``path`` when it has the API's size and MD5, else None."""
    if not path.is_file() or path.stat().st_size != rf.size_bytes:
        return None
    md5, sha = file_hashes(path)
    return sha if md5 == rf.md5 else None


def _looks_like_html(head: bytes) -> bool:
    return head.lstrip()[:16].lower().startswith(HTML_PREFIXES)


def _content_range_start(value: str | None) -> int | None:
    m = re.fullmatch(r"\s*bytes\s+(\d+)-\d+/(\d+|\*)\s*", value or "")
    return int(m.group(1)) if m else None


def download_file(rf: RemoteFile, out_dir: Path, client: _Client, on_bytes: Callable[[int], None]) -> tuple[str, int]:
    """Fetch ``rf`` to ``out_dir/<filename>``: resume ``<filename>.part``, verify, rename; (sha256, bytes received).

    Raises :class:`FetchFailure` with the reason once retries are spent.
    """
    final = out_dir / rf.filename
    part = out_dir / (rf.filename + ".part")
    received = [0]
    fd = os.open(part, os.O_RDWR | os.O_CREAT, 0o644)
    try:
        try:
            import fcntl  # POSIX; elsewhere two runs into one folder are not guarded

            fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except ImportError:
            pass
        except BlockingIOError:
            raise FetchFailure(rf.asset_id, f"{part} is being written by another process") from None

        def attempt() -> str:
            have = os.fstat(fd).st_size
            if have > rf.size_bytes:
                os.ftruncate(fd, 0)
                have = 0
            if have < rf.size_bytes:
                _receive(rf, fd, have, client, on_bytes, received)
            md5, sha = file_hashes(part)
            if md5 != rf.md5:
                os.ftruncate(fd, 0)
                raise _Retry(f"MD5 mismatch: received {md5}, the API lists {rf.md5}")
            os.fsync(fd)
            os.replace(part, final)
            return sha

        sha = client.retrying(rf.asset_id, attempt)
        return str(sha), received[0]
    finally:
        os.close(fd)
        with contextlib.suppress(FileNotFoundError):
            if part.stat().st_size == 0:
                part.unlink()


def _receive(rf: RemoteFile, fd: int, have: int, client: _Client, on_bytes: Callable[[int], None],
             received: list[int]) -> None:
    """One GET of the missing bytes into ``fd`` (from ``have``); raises _Retry on a transient fault."""
    headers = {"Range": f"bytes={have}-"} if have else {}
    try:
        resp = client.open(rf.url, headers)
    except urllib.error.HTTPError as exc:
        if exc.code == 416:  # our part is not a prefix the server can continue: start over
            os.ftruncate(fd, 0)
            raise _Retry("HTTP 416 Range Not Satisfiable; starting the file over") from None
        raise
    got = 0
    with resp:
        if resp.headers.get_content_type() == "text/html":
            os.ftruncate(fd, 0)
            raise _Retry(f"the server sent an HTML page (text/html, HTTP {resp.status}), not the map")
        start = have
        if have and (resp.status != 206 or _content_range_start(resp.headers.get("Content-Range")) != have):
            start = 0  # the server ignored the range: the whole file follows
        os.ftruncate(fd, start)
        os.lseek(fd, start, os.SEEK_SET)
        try:
            while start + got < rf.size_bytes:
                if client.stop.is_set():
                    raise FetchFailure(rf.asset_id, "stopped; rerun to resume")
                chunk = resp.read1(min(CHUNK_BYTES, rf.size_bytes - start - got))
                if not chunk:
                    break
                if start + got == 0 and _looks_like_html(chunk[:64]):
                    raise _Retry("the server sent an HTML page, not the map")
                os.write(fd, chunk)
                got += len(chunk)
                received[0] += len(chunk)
                on_bytes(len(chunk))
        except (OSError, http.client.HTTPException) as exc:
            raise _Retry(f"{type(exc).__name__} after {start + got} of {rf.size_bytes} bytes; resuming",
                         progressed=got > 0) from None
        except _Retry:
            os.ftruncate(fd, 0)
            raise
    if start + got < rf.size_bytes:
        raise _Retry(f"connection closed after {start + got} of {rf.size_bytes} bytes; resuming", progressed=got > 0)


# --------------------------------------------------------------------------- the run


def _row(rf: RemoteFile, sha256: str) -> dict:
    return {
        "asset_id": rf.asset_id,
        "name": rf.name,
        "categories": list(rf.categories),
        "tags": list(rf.tags),
        "authors": list(rf.authors),
        "licence": LICENCE,
        "date_published": rf.date_published_s,
        "resolution": rf.resolution,
        "format": rf.file_format,
        "url": rf.url,
        "md5": rf.md5,
        "size_bytes": rf.size_bytes,
        "sha256": sha256,
        "path": rf.filename,
    }


def read_downloads(folder: str | os.PathLike[str]) -> list[dict]:
    """Rows of ``folder/polyhaven.parquet`` ([] when there is none)."""
    path = Path(folder) / TABLE_NAME
    if not path.is_file():
        return []
    return read_table(path, kind=TABLE_KIND, max_schema_version=SCHEMA_VERSION).to_pylist()


def fetch_polyhaven(config: FetchConfig, out_dir: str | os.PathLike[str], *, dry_run: bool = False,
                    progress: bool = True) -> FetchResult:
    """List, download and verify; write ``out_dir/polyhaven.parquet``. Failures are in the result, not raised."""
    from manifests.progress import tqdm

    out = Path(out_dir)
    client = _Client(config)
    result = FetchResult(out)
    result.listed_assets, result.files = list_files(config, client, result.failures)
    if dry_run or not result.files:
        return result
    out.mkdir(parents=True, exist_ok=True)

    def local(rf: RemoteFile) -> tuple[RemoteFile, str | None, int]:
        part = out / (rf.filename + ".part")
        have = part.stat().st_size if part.is_file() else 0
        return rf, verified_sha256(out / rf.filename, rf), min(have, rf.size_bytes)

    states = list(_pool_map(client, local, result.files))
    todo = []
    for rf, sha, have in states:
        if sha is not None:
            result.verified.append(_row(rf, sha))
            result.already_verified += 1
        else:
            todo.append((rf, have))

    bar = tqdm(total=sum(rf.size_bytes - have for rf, have in todo), unit="B", unit_scale=True, unit_divisor=1024,
               desc="Poly Haven", disable=not progress)
    bar_lock = threading.Lock()

    def on_bytes(n: int) -> None:
        with bar_lock:
            bar.update(n)

    def one(item: tuple[RemoteFile, int]) -> tuple[RemoteFile, str | None, int, Failure | None]:
        rf, _ = item
        try:
            sha, got = download_file(rf, out, client, on_bytes)
            return rf, sha, got, None
        except FetchFailure as exc:
            return rf, None, 0, Failure(rf.asset_id, f"{exc.what} at {rf.url}")

    try:
        for rf, sha, got, failure in _pool_map(client, one, todo):
            result.downloaded_bytes += got
            if failure is not None:
                result.failures.append(failure)
            else:
                result.downloaded_files += 1
                result.verified.append(_row(rf, str(sha)))
    finally:
        bar.close()
    result.table = write_downloads(out, result.verified, config)
    return result


def write_downloads(out: Path, rows: Iterable[dict], config: FetchConfig) -> Path:
    """Merge this run's verified rows into ``out/polyhaven.parquet`` (rows of files still present are kept)."""
    merged: dict[str, dict] = {}
    for row in read_downloads(out):
        p = resolve_inside(out, row["path"])
        if p.is_file() and p.stat().st_size == row["size_bytes"]:
            merged[row["path"]] = row
    for row in rows:
        merged[row["path"]] = row
    table_rows = []
    for path in sorted(merged):
        row = dict(merged[path])
        ts = row.get("date_published")
        if ts is not None and not isinstance(ts, int):
            row["date_published"] = int(ts.timestamp())
        table_rows.append(row)
    meta = {"source": "polyhaven", **dataclasses.asdict(config), "user_agent": user_agent(config.contact)}
    meta.pop("contact", None)
    target = out / TABLE_NAME
    write_table(target, table_rows, kind=TABLE_KIND, schema_version=SCHEMA_VERSION, config=meta, schema=SCHEMA)
    return target


# --------------------------------------------------------------------------- provenance of local maps


def builtin_originals(license_txt: str | os.PathLike[str]) -> dict[str, dict]:
    """Poly Haven originals that Blender's ``studiolights/world/license.txt`` names, by lower-case map name.

    Its lines read ``- Sunrise: https://polyhaven.com/a/spruit_sunrise`` (``Probably https://...`` where the
    file is unsure, kept as ``certain: False``); the author comes from ``created by NAME (Poly Haven ...)``.
    """
    text = Path(license_txt).read_text(encoding="utf-8", errors="replace")
    author = re.search(r"created by\s+([^(\n]+?)\s*\(", text, re.IGNORECASE)
    authors = [author.group(1).strip()] if author else []
    out = {}
    pattern = r"^\s*-\s*([^:\n]+?)\s*:\s*(probably\s+)?https?://(?:www\.)?polyhaven\.com/a/([A-Za-z0-9_-]{1,50})"
    for m in re.finditer(pattern, text, re.IGNORECASE | re.MULTILINE):
        out[m.group(1).strip().lower()] = {
            "asset_id": m.group(3),
            "certain": m.group(2) is None,
            "authors": authors,
            "note": None if m.group(2) is None else f"{Path(license_txt).name} says 'probably'",
            "categories": [],
            "tags": [],
        }
    return out


class Provenance:
    """Poly Haven metadata of local maps: a ``polyhaven.parquet`` beside them, or the bundled ``license.txt``."""

    def __init__(self, builtin_dir: Path | None = None) -> None:
        self._builtin_dir = builtin_dir.resolve() if builtin_dir is not None else None
        self._builtin: dict[str, dict] | None = None
        self._tables: dict[Path, dict[str, dict]] = {}

    def of(self, path: Path, sha256: str) -> dict | None:
        """``{asset_id, categories, tags, authors, licence, ...}`` of the map at ``path``, or None."""
        folder = path.parent.resolve()
        if self._builtin_dir is not None and folder == self._builtin_dir:
            if self._builtin is None:
                lic = folder / "license.txt"
                self._builtin = builtin_originals(lic) if lic.is_file() else {}
            return self._builtin.get(path.stem.lower())
        if folder not in self._tables:
            self._tables[folder] = {r["path"]: r for r in read_downloads(folder)}
        row = self._tables[folder].get(path.name)
        if row is None:
            return None
        if row["sha256"] != sha256:
            log.warning("%s: its row in %s has another sha256 (the file changed); its Poly Haven metadata is not "
                        "carried", path, folder / TABLE_NAME)
            return None
        return row


# --------------------------------------------------------------------------- our classes vs Poly Haven's labels


def labels_of(row: Mapping) -> set[str]:
    """Poly Haven's lighting labels of a library row (its categories and tags, lower case)."""
    words = {str(w).strip().lower() for w in [*(row.get("categories") or []), *(row.get("tags") or [])]}
    return words & set(LABELS)


def label_agreement(rows: Sequence[Mapping]) -> dict | None:
    """How our automatic classes fall within each Poly Haven label (None when no map has one).

    ``counts[label][class]`` counts maps; ``contrast`` compares maps with exactly one contrast label to the class
    it names (high/medium/low contrast ↔ high/med/low).
    """
    labelled = [r for r in rows if labels_of(r)]
    if not labelled:
        return None
    counts = {lab: {c: 0 for c in CLASSES} for lab in LABELS}
    scores: dict[str, list[float]] = {lab: [] for lab in LABELS}
    n_contrast = agree = 0
    for r in labelled:
        cls = r.get("auto_class") or r["frequency_class"]
        labs = labels_of(r)
        for lab in labs:
            counts[lab][cls] += 1
            scores[lab].append(float(r["frequency_score"]))
        contrast = [CONTRAST_LABELS[lab] for lab in labs if lab in CONTRAST_LABELS]
        if len(contrast) == 1:
            n_contrast += 1
            agree += contrast[0] == cls
    return {
        "n_maps": len(labelled),
        "counts": counts,
        "mean_score": {lab: (sum(v) / len(v) if v else None) for lab, v in scores.items()},
        "contrast_n": n_contrast,
        "contrast_agreement": agree / n_contrast if n_contrast else None,
    }


def agreement_lines(agreement: Mapping) -> list[str]:
    """The agreement as a Markdown table (also printed by ``datagen hdri show``)."""
    lines = ["| Poly Haven label | maps | low | med | high | mean score |", "|---|---|---|---|---|---|"]
    for lab in LABELS:
        row = agreement["counts"][lab]
        n = sum(row.values())
        if not n:
            continue
        mean = agreement["mean_score"][lab]
        lines.append(f"| {lab} | {n} | {row['low']} | {row['med']} | {row['high']} | {mean:.3f} |")
    if agreement["contrast_n"]:
        lines += ["", f"Contrast labels agree with our classes (high/medium/low contrast = high/med/low) on "
                      f"{agreement['contrast_agreement']:.0%} of {agreement['contrast_n']} maps."]
    return lines


def credit_lines(records: Sequence[Mapping]) -> list[str]:
    """Markdown credit lines: each map's Poly Haven original and its authors."""
    lines = []
    for r in sorted(records, key=lambda r: r["hdri_id"]):
        asset_id = r.get("polyhaven_id")
        if not asset_id:
            continue
        authors = ", ".join(r.get("authors") or []) or "unknown author"
        note = f" ({r['polyhaven_note']})" if r.get("polyhaven_note") else ""
        lines.append(f"- `{r['hdri_id']}`: [{asset_id}]({ASSET_PAGE.format(asset_id=asset_id)}){note} by {authors}")
    return lines

