"""`datagen hdri fetch polyhaven` against a local server in the API's documented shape, with real faults.

The server (127.0.0.1, port 0) answers ``/assets?t=hdris[&c=...]`` and ``/files/{id}`` as Poly-Haven/Public-API's
``swagger.yml`` documents them (schemas ``hdri``, ``hdriFiles``, ``file``) and serves the maps with HTTP ranges.
Faults are injected per asset: a connection reset mid-file, a server that then ignores the range, an MD5
mismatch, 429 with Retry-After, 503, a 404 asset, a cut-off ``/files`` answer, an HTML error page, and a cut-off
listing. Nothing here contacts the network.
"""

from __future__ import annotations

import contextlib
import hashlib
import json
import os
import re
import signal
import socket
import struct
import subprocess
import sys
import threading
import time
import urllib.parse
from http.server import BaseHTTPRequestHandler, ThreadingHTTPServer
from pathlib import Path

import numpy as np
import pyarrow.parquet as pq
import pytest

from datagen.cli import main as datagen_main
from hdri import polyhaven as ph
from manifests.imageio import write_exr, write_hdr

N_ASSETS = 50
SIZE_HW = (32, 64)


def _map(i: int) -> np.ndarray:
    """Even ids: a lone small sun over a dark sky (a hard shadow); odd ids: a near-uniform sky (none)."""
    rng = np.random.default_rng(np.random.SeedSequence([22, i]))
    h, w = SIZE_HW
    if i % 2 == 0:
        img = 0.01 + 0.005 * rng.random((h, w, 3))
        img[8, 10 + i % 40] = 4000.0
    else:
        img = 0.8 + 0.2 * rng.random((h, w, 3))
    return img.astype(np.float32)


def _meta(i: int) -> dict:
    contrast = "high contrast" if i % 2 == 0 else "low contrast"
    if i == 5:
        contrast = "high contrast"  # a label that disagrees with the map (a near-uniform sky)
    place = ["outdoor", "natural light"] if i % 3 else ["indoor", "artificial light", "studio"]
    return {
        "name": f"PH Map {i:02d}",
        "type": 0,
        "date_published": 1600000000 + 86400 * i,
        "download_count": 100 + i,
        "files_hash": f"{i:040x}",
        "authors": {"Greg Zaal": "All"} if i % 4 else {"Andreas Mischok": "Photography", "Greg Zaal": "Processing"},
        "categories": sorted([contrast, *place]),
        "tags": [f"tag{i % 5}", "sky"],
        "max_resolution": [SIZE_HW[1], SIZE_HW[0]],
    }


@pytest.fixture(scope="module")
def assets(tmp_path_factory) -> dict[str, dict]:
    """id → {meta, exr bytes, hdr bytes}: 50 tiny valid maps, made once."""
    folder = tmp_path_factory.mktemp("ph_src")
    out = {}
    for i in range(N_ASSETS):
        write_exr(folder / f"{i}.exr", _map(i))
        write_hdr(folder / f"{i}.hdr", _map(i))
        out[f"ph_{i:02d}"] = {"meta": _meta(i), "exr": (folder / f"{i}.exr").read_bytes(),
                              "hdr": (folder / f"{i}.hdr").read_bytes()}
    return out


HTML_PAGE = b"<!DOCTYPE html><html><head><title>502 Bad Gateway</title></head><body>cloudflare</body></html>"


class FakeHaven:
    """A Poly Haven API + CDN on 127.0.0.1 with per-asset faults; records every request it answers."""

    def __init__(self, assets: dict[str, dict], faults: dict[str, str] | None = None) -> None:
        self.assets = assets
        self.faults = dict(faults or {})
        self.truncate_listing = False
        self.log: list[dict] = []
        self.file_requests: dict[str, int] = {}
        self.lock = threading.Lock()
        haven = self

        class Handler(BaseHTTPRequestHandler):
            def log_message(self, *args) -> None:  # quiet
                pass

            def do_GET(self) -> None:  # noqa: N802 - http.server's name
                haven.handle(self)

        self.server = ThreadingHTTPServer(("127.0.0.1", 0), Handler)
        self.server.daemon_threads = True
        self.url = f"http://127.0.0.1:{self.server.server_address[1]}"
        self.thread = threading.Thread(target=self.server.serve_forever, kwargs={"poll_interval": 0.05}, daemon=True)
        self.thread.start()

    def close(self) -> None:
        self.server.shutdown()
        self.server.server_close()

    def record(self, req, asset: str | None, status: int, sent: int, rng: int | None = None) -> None:
        with self.lock:
            self.log.append({"t": time.monotonic(), "path": req.path, "asset": asset, "status": status, "sent": sent,
                             "range": rng, "ua": req.headers.get("User-Agent")})

    def files_doc(self, asset_id: str) -> dict:
        doc = {"hdri": {}, "tonemapped": {"url": f"{self.url}/dl/tm/{asset_id}.jpg", "md5": "0" * 32, "size": 1}}
        for res in ("1k", "2k"):
            doc["hdri"][res] = {}
            for fmt in ("exr", "hdr"):
                data = self.assets[asset_id][fmt]
                doc["hdri"][res][fmt] = {"url": f"{self.url}/dl/HDRIs/{fmt}/{res}/{asset_id}_{res}.{fmt}",
                                         "md5": hashlib.md5(data).hexdigest(), "size": len(data)}
        return doc

    @staticmethod
    def send(req, status: int, body: bytes, ctype: str = "application/json", headers: dict | None = None) -> None:
        req.send_response(status)
        req.send_header("Content-Type", ctype)
        req.send_header("Content-Length", str(len(body)))
        for k, v in (headers or {}).items():
            req.send_header(k, v)
        req.end_headers()
        req.wfile.write(body)

    def handle(self, req) -> None:
        url = urllib.parse.urlsplit(req.path)
        query = urllib.parse.parse_qs(url.query)
        if url.path == "/assets":
            assert query.get("t") == ["hdris"], query
            wanted = set(query["c"][0].split(",")) if "c" in query else set()
            body = json.dumps({k: v["meta"] for k, v in self.assets.items()
                               if wanted <= set(v["meta"]["categories"])}).encode()
            if self.truncate_listing:
                body = body[: len(body) // 2]
            self.record(req, None, 200, len(body))
            return self.send(req, 200, body)
        m = re.fullmatch(r"/files/([A-Za-z0-9_-]+)", url.path)
        if m:
            asset_id = m.group(1)
            fault = self.faults.get(asset_id)
            if asset_id not in self.assets or fault == "404":
                self.record(req, asset_id, 404, 0)
                return self.send(req, 404, f"No asset with id {asset_id}".encode(), "text/html")
            body = json.dumps(self.files_doc(asset_id)).encode()
            if fault == "files_cut":
                body = body[: len(body) // 3]
            self.record(req, asset_id, 200, len(body))
            return self.send(req, 200, body)
        m = re.fullmatch(r"/dl/HDRIs/(exr|hdr)/(1k|2k)/([A-Za-z0-9_-]+)_(1k|2k)\.(exr|hdr)", url.path)
        if not m:
            self.record(req, None, 404, 0)
            return self.send(req, 404, b"not found", "text/plain")
        self.serve_file(req, m.group(3), m.group(1))

    def serve_file(self, req, asset_id: str, fmt: str) -> None:
        data = self.assets[asset_id][fmt]
        fault = self.faults.get(asset_id)
        with self.lock:
            nth = self.file_requests.get(asset_id, 0)
            self.file_requests[asset_id] = nth + 1
        rm = re.fullmatch(r"bytes=(\d+)-", req.headers.get("Range") or "")
        start = int(rm.group(1)) if rm else None
        if fault == "429" and nth == 0:
            self.record(req, asset_id, 429, 0, start)
            return self.send(req, 429, b"slow down", "text/plain", {"Retry-After": "1"})
        if fault == "503" and nth == 0:
            self.record(req, asset_id, 503, 0, start)
            return self.send(req, 503, b"unavailable", "text/plain")
        if fault == "html":
            self.record(req, asset_id, 200, len(HTML_PAGE), start)
            return self.send(req, 200, HTML_PAGE, "text/html; charset=utf-8")
        if fault == "md5":
            data = bytes([data[0] ^ 0xFF]) + data[1:]  # same size, other content
        if fault in ("reset", "reset_then_no_range") and nth == 0:
            half = len(data) // 2
            self.record(req, asset_id, 200, half, start)
            req.send_response(200)
            req.send_header("Content-Type", "application/octet-stream")
            req.send_header("Content-Length", str(len(data)))
            req.end_headers()
            req.wfile.write(data[:half])
            req.wfile.flush()
            time.sleep(0.3)  # let the client read the first half, then reset the connection (RST)
            req.connection.setsockopt(socket.SOL_SOCKET, socket.SO_LINGER, struct.pack("ii", 1, 0))
            req.connection.close()
            req.close_connection = True
            return
        if fault == "slow":  # a slow connection: 512 bytes every 20 ms
            self.record(req, asset_id, 200, len(data), start)
            req.send_response(200)
            req.send_header("Content-Type", "application/octet-stream")
            req.send_header("Content-Length", str(len(data)))
            req.end_headers()
            with contextlib.suppress(OSError):
                for k in range(0, len(data), 512):
                    req.wfile.write(data[k:k + 512])
                    time.sleep(0.02)
            return
        if start is not None and fault != "reset_then_no_range":
            body = data[start:]
            self.record(req, asset_id, 206, len(body), start)
            return self.send(req, 206, body, "application/octet-stream",
                      {"Content-Range": f"bytes {start}-{len(data) - 1}/{len(data)}"})
        self.record(req, asset_id, 200, len(data), start)
        self.send(req, 200, data, "application/octet-stream")

    def bytes_sent(self, ids) -> int:
        return sum(e["sent"] for e in self.log if e["asset"] in ids and "/dl/" in e["path"])


@pytest.fixture
def haven_factory(assets):
    made = []

    def make(faults=None, subset=None) -> FakeHaven:
        chosen = assets if subset is None else {k: assets[k] for k in subset}
        h = FakeHaven(chosen, faults)
        made.append(h)
        return h

    yield make
    for h in made:
        h.close()


def _sha(data: bytes) -> str:
    return hashlib.sha256(data).hexdigest()


def _fetch(haven: FakeHaven, out: Path, *extra: str) -> int:
    return datagen_main(["-q", "hdri", "fetch", "polyhaven", "--out", str(out), "--api-url", haven.url,
                         "--workers", "4", "--retries", "2", "--retry-wait", "0.05", "--timeout", "5",
                         "--no-progress", *extra])


FAULTS = {"ph_03": "reset", "ph_29": "reset_then_no_range", "ph_07": "md5", "ph_11": "429", "ph_23": "503",
          "ph_13": "404", "ph_17": "files_cut", "ph_19": "html"}
BAD = {"ph_07": "MD5 mismatch", "ph_13": "HTTP 404", "ph_17": "not complete JSON", "ph_19": "HTML page"}


def test_fetch_with_faults_verifies_good_names_bad_and_resumes(haven_factory, assets, tmp_path, capsys):
    haven = haven_factory(FAULTS)
    out = tmp_path / "hdris"
    assert _fetch(haven, out) == 1
    captured = capsys.readouterr()
    good = sorted(set(assets) - set(BAD))
    assert len(good) == 46

    # every bad asset named on exactly one stderr line, with its reason
    for asset_id, reason in BAD.items():
        lines = [ln for ln in captured.err.splitlines() if ln.startswith(f"ERROR {asset_id}:")]
        assert len(lines) == 1 and reason in lines[0], (asset_id, captured.err)
        assert not (out / f"{asset_id}_1k.exr").exists()
    assert "4 failed" in captured.err and "internal error" not in captured.err
    assert not list(out.glob("*.part"))  # failed files leave no partial behind (theirs were bad bytes)

    # every good file is byte-identical to what the server holds, and the table says so
    for asset_id in good:
        assert _sha((out / f"{asset_id}_1k.exr").read_bytes()) == _sha(assets[asset_id]["exr"]), asset_id
    rows = {r["asset_id"]: r for r in ph.read_downloads(out)}
    assert sorted(rows) == good
    for asset_id, r in rows.items():
        data, meta = assets[asset_id]["exr"], assets[asset_id]["meta"]
        assert (r["sha256"], r["md5"], r["size_bytes"]) == (_sha(data), hashlib.md5(data).hexdigest(), len(data))
        assert r["categories"] == sorted(meta["categories"]) and r["tags"] == sorted(meta["tags"])
        assert r["path"] == f"{asset_id}_1k.exr" and r["resolution"] == "1k" and r["format"] == "exr"
        assert int(r["date_published"].timestamp()) == meta["date_published"]
        assert r["licence"].startswith("CC0")
    assert rows["ph_04"]["authors"] == ["Andreas Mischok (Photography)", "Greg Zaal (Processing)"]
    assert rows["ph_01"]["authors"] == ["Greg Zaal"]

    log = haven.log
    # the reset file was resumed with a Range from where the connection broke, and the server answered 206
    ph03 = [e for e in log if e["asset"] == "ph_03" and "/dl/" in e["path"]]
    assert len(ph03) == 2 and ph03[0]["range"] is None and 0 < ph03[1]["range"] <= ph03[0]["sent"]
    assert ph03[1]["status"] == 206 and ph03[1]["range"] + ph03[1]["sent"] == len(assets["ph_03"]["exr"])
    # a server that ignores the Range (200 with the whole file) is handled: the file is still exact (checked above)
    ph29 = [e for e in log if e["asset"] == "ph_29" and "/dl/" in e["path"]]
    assert ph29[1]["range"] is not None and ph29[1]["status"] == 200
    # the MD5 mismatch was retried (--retries 2: three tries), then named
    assert len([e for e in log if e["asset"] == "ph_07" and "/dl/" in e["path"]]) == 3
    # 429 Retry-After: 1 is honoured
    ph11 = [e for e in log if e["asset"] == "ph_11" and "/dl/" in e["path"]]
    assert [e["status"] for e in ph11] == [429, 200] and ph11[1]["t"] - ph11[0]["t"] >= 0.95
    # 503 is retried; a 404 asset is asked for once and never retried
    assert [e["status"] for e in log if e["asset"] == "ph_23" and "/dl/" in e["path"]] == [503, 200]
    assert len([e for e in log if e["asset"] == "ph_13"]) == 1
    # every request carries the toolkit's User-Agent (the API's terms)
    assert {e["ua"] for e in log} == {ph.user_agent()} and ph.user_agent().startswith("opendelight-datagen/")

    # a rerun downloads 0 bytes of the verified files and keeps the table
    table_before = pq.read_table(out / ph.TABLE_NAME)
    haven.log.clear()
    assert _fetch(haven, out) == 1
    rerun = capsys.readouterr()
    assert haven.bytes_sent(good) == 0
    assert "0 downloaded, 46 already there" in rerun.out
    assert pq.read_table(out / ph.TABLE_NAME).equals(table_before)

    # once the server is healthy, only the four missing maps are fetched
    haven.faults.clear()
    haven.log.clear()
    assert _fetch(haven, out) == 0
    assert haven.bytes_sent(good) == 0
    assert haven.bytes_sent(BAD) == sum(len(assets[k]["exr"]) for k in BAD)
    assert len(ph.read_downloads(out)) == N_ASSETS


def test_partial_file_from_a_killed_run_is_resumed(haven_factory, assets, tmp_path):
    haven = haven_factory(subset=["ph_00", "ph_01"])
    out = tmp_path / "hdris"
    out.mkdir()
    data = assets["ph_01"]["exr"]
    (out / "ph_01_1k.exr.part").write_bytes(data[:1000])
    (out / "ph_00_1k.exr").write_bytes(b"stale content of another version")  # a final file that fails verification
    assert _fetch(haven, out) == 0
    reqs = {e["asset"]: e for e in haven.log if "/dl/" in e["path"]}
    assert reqs["ph_01"]["range"] == 1000 and reqs["ph_01"]["sent"] == len(data) - 1000
    assert reqs["ph_00"]["range"] is None
    for asset_id in ("ph_00", "ph_01"):
        assert _sha((out / f"{asset_id}_1k.exr").read_bytes()) == _sha(assets[asset_id]["exr"])


def test_ctrl_c_keeps_the_partial_file_and_a_rerun_resumes_it(haven_factory, assets, tmp_path):
    haven = haven_factory({"ph_00": "slow"}, subset=["ph_00"])
    out = tmp_path / "hdris"
    part = out / "ph_00_1k.exr.part"
    repo = Path(__file__).resolve().parents[1]
    proc = subprocess.Popen([sys.executable, "-m", "datagen.cli", "-q", "hdri", "fetch", "polyhaven", "--out", str(out),
                             "--api-url", haven.url, "--no-progress"], cwd=repo,
                            env={**os.environ, "PYTHONPATH": str(repo)}, stderr=subprocess.PIPE, text=True)
    deadline = time.monotonic() + 30
    while not (part.is_file() and part.stat().st_size > 0) and time.monotonic() < deadline and proc.poll() is None:
        time.sleep(0.02)
    proc.send_signal(signal.SIGINT)
    _, err = proc.communicate(timeout=30)
    assert proc.returncode == 130 and "interrupted" in err, err
    kept = part.stat().st_size
    assert 0 < kept < len(assets["ph_00"]["exr"]) and not (out / "ph_00_1k.exr").exists()
    haven.faults.clear()
    haven.log.clear()
    assert _fetch(haven, out) == 0
    assert [e["range"] for e in haven.log if "/dl/" in e["path"]] == [kept]
    assert _sha((out / "ph_00_1k.exr").read_bytes()) == _sha(assets["ph_00"]["exr"])


def test_cut_off_listing_is_named_not_a_crash(haven_factory, tmp_path, capsys):
    haven = haven_factory()
    haven.truncate_listing = True
    out = tmp_path / "hdris"
    assert _fetch(haven, out) == 1
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 2 and err[0].startswith(f"ERROR {haven.url}/assets?t=hdris: not complete JSON"), err
    assert "gave up after 3 tries" in err[0]
    assert len(haven.log) == 3 and not (out / ph.TABLE_NAME).exists()


def test_dry_run_counts_and_filters(haven_factory, assets, tmp_path, capsys):
    haven = haven_factory()
    out = tmp_path / "hdris"
    assert _fetch(haven, out, "--dry-run", "--categories", "outdoor, high contrast", "--limit", "5",
                  "--resolution", "2k", "--format", "hdr") == 0
    expected = sorted(k for k, v in assets.items() if {"outdoor", "high contrast"} <= set(v["meta"]["categories"]))[:5]
    total = sum(len(assets[k]["hdr"]) for k in expected)
    stdout = capsys.readouterr().out
    assert f"5 maps (2k hdr) of 5 listed assets: {total} bytes" in stdout
    assert not out.exists() and not any("/dl/" in e["path"] for e in haven.log)
    assert sorted(e["asset"] for e in haven.log if e["path"].startswith("/files/")) == expected


def test_index_carries_polyhaven_metadata_and_show_compares_classes_with_labels(haven_factory, assets, tmp_path,
                                                                                 capsys):
    ids = [f"ph_{i:02d}" for i in range(8)]
    haven = haven_factory(subset=ids)
    src = tmp_path / "hdris"
    assert _fetch(haven, src, "--format", "hdr") == 0
    write_hdr(src / "ph_07_1k.hdr", _map(101))  # replaced after the download: its Poly Haven row no longer applies
    lib = tmp_path / "lib"
    assert datagen_main(["-q", "hdri", "index", str(src), "--out", str(lib), "--eval-count", "2"]) == 0
    rows = {r["polyhaven_id"] or r["hdri_id"]: r for r in pq.read_table(lib / "hdri.parquet").to_pylist()}
    assert sorted(rows) == [*ids[:7], "ph_07_1k"]
    assert rows.pop("ph_07_1k")["categories"] == []
    for asset_id, r in rows.items():
        meta = assets[asset_id]["meta"]
        assert r["categories"] == sorted(meta["categories"]) and r["tags"] == sorted(meta["tags"])
        assert r["licence"] == ph.LICENCE and r["hdri_id"] == f"{asset_id}_1k"
        # the maps were made so: a lone sun casts a hard shadow, a uniform sky none
        assert r["auto_class"] == ("high" if int(asset_id[3:]) % 2 == 0 else "low"), (asset_id, r["frequency_score"])
    card = (lib / "README.md").read_text()
    assert "- `ph_04_1k`: [ph_04](https://polyhaven.com/a/ph_04) by Andreas Mischok (Photography), Greg Zaal" in card
    capsys.readouterr()
    assert datagen_main(["hdri", "show", str(lib)]) == 0
    shown = capsys.readouterr().out
    # ph_00/02/04/06 (suns) and ph_05 (a sky) are labelled high contrast; ph_01/03 (skies) low contrast
    assert "| high contrast | 5 | 1 | 0 | 4 |" in shown
    assert "| low contrast | 2 | 2 | 0 | 0 |" in shown
    indoor = [i for i in range(8) if i % 3 == 0]  # ph_00, ph_03, ph_06: indoor, artificial light, studio
    n_high = sum(1 for i in indoor if i % 2 == 0)
    assert f"| studio | {len(indoor)} | {len(indoor) - n_high} | 0 | {n_high} |" in shown
    assert "on 86% of 7 maps" in shown  # 6 of 7 contrast labels agree


def test_builtin_maps_name_their_poly_haven_originals(builtin_library):
    from hdri.library import builtin_hdri_dir

    folder = builtin_hdri_dir()
    originals = ph.builtin_originals(folder / "license.txt")
    assert set(originals) == {p.stem for p in folder.glob("*.exr")}
    assert originals["sunrise"]["asset_id"] == "spruit_sunrise" and originals["courtyard"]["asset_id"] == "courtyard"
    text = (folder / "license.txt").read_text()
    for name, o in originals.items():
        line = next(ln for ln in text.splitlines() if ln.lower().lstrip("- ").startswith(name + ":"))
        assert line.endswith("/a/" + o["asset_id"]) and o["certain"] == ("probably" not in line.lower())
    rows = {r["hdri_id"]: r for r in pq.read_table(builtin_library / "hdri.parquet").to_pylist()}
    assert {k: r["polyhaven_id"] for k, r in rows.items()} == {k: o["asset_id"] for k, o in originals.items()}
    assert all(r["authors"] == ["Greg Zaal"] for r in rows.values())


def test_pure_parts():
    assert ph.retry_after_s("1") == 1.0 and ph.retry_after_s(None) is None and ph.retry_after_s("soon") is None
    assert ph.retry_after_s("Wed, 21 Oct 2015 07:28:00 GMT") == 0.0  # a date in the past: go now
    listing = {"b": {"type": 0, "categories": ["outdoor", "skies"]}, "a": {"type": 0, "categories": ["outdoor"]},
               "t": {"type": 1, "categories": ["outdoor"]}}
    assert [k for k, _ in ph.select_assets(listing, ["Outdoor"])] == ["a", "b"]
    assert [k for k, _ in ph.select_assets(listing, ["outdoor", "skies"])] == ["b"]
    assert [k for k, _ in ph.select_assets(listing, (), limit=1)] == ["a"]
    with pytest.raises(ValueError, match="object of assets"):
        ph.select_assets(["a"])
    files = {"hdri": {"1k": {"exr": {"url": "https://x/a_1k.exr", "md5": "a" * 32, "size": 10}}}}
    assert ph.remote_file("a", {}, files, "1k", "exr").filename == "a_1k.exr"
    with pytest.raises(ValueError, match="refusing"):
        ph.remote_file("../../etc", {}, files, "1k", "exr")
    with pytest.raises(ValueError, match="no 2k exr file .offered: 1k"):
        ph.remote_file("a", {}, files, "2k", "exr")
