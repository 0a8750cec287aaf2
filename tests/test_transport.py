"""Hostile clients below the app, against a real ``python -m service``: each defect of the transport, scaled down.

Every test holds the attacker's sockets itself (raw ``socket``), bounded in count, bytes and time, and asserts
the fixed behaviour: the attacker's connections are answered and closed, probes answer within 1 s, the server
stays ready, and its resident memory (``/proc/<pid>/status``) stays within a stated bound.
"""

from __future__ import annotations

import json
import os
import resource
import shutil
import signal
import socket
import subprocess
import sys
import time
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path
from typing import Any

import httpx
import pytest
from service_helpers import DEMO_MAP, REPO, body, free_port, road_agent, wait_ready, write_fixture_model

pytestmark = pytest.mark.slow
TOKEN = "transport-test-token"
AUTH = {"authorization": f"Bearer {TOKEN}"}
PROBE_S = 1.0


class Server:
    def __init__(self, proc: subprocess.Popen[bytes], port: int, log: Path) -> None:
        self.proc, self.port, self.log = proc, port, log
        self.url = f"http://127.0.0.1:{port}"

    def status(self, key: str) -> int:
        """A ``/proc/<pid>/status`` figure in MB (VmRSS: resident now; VmHWM: peak resident)."""
        for line in Path(f"/proc/{self.proc.pid}/status").read_text().splitlines():
            if line.startswith(key + ":"):
                return int(line.split()[1]) // 1024
        raise KeyError(key)

    def probe(self) -> None:
        """Both probes answer 200 within PROBE_S."""
        for path in ("/health/live", "/health/ready"):
            t0 = time.monotonic()
            r = httpx.get(self.url + path, timeout=PROBE_S)
            assert r.status_code == 200 and time.monotonic() - t0 < PROBE_S, (path, r.status_code)

    def log_lines(self) -> list[dict[str, Any]]:
        return [json.loads(line) for line in self.log.read_text().splitlines() if line.strip()]

    def connect(self) -> socket.socket:
        s = socket.create_connection(("127.0.0.1", self.port), timeout=5)
        return s


@contextmanager
def serve(tmp: Path, maps: Path | None = None, nofile: int | None = None, **env: str) -> Iterator[Server]:
    """``python -m service`` as the image starts it (SIGHUP ignored until Python installs its own handler)."""
    model = tmp / "fixture.onnx"
    if not model.exists():
        write_fixture_model(model)
    port = free_port()
    log = tmp / f"server-{port}.log"
    e = dict(os.environ)
    e.update({"MMP_MODEL_PATH": str(model), "MMP_MAPS_DIR": str(maps or REPO / "maps"), "MMP_HOST": "127.0.0.1",
              "MMP_PORT": str(port), "MMP_ORT_INTRA_OP_THREADS": "1", "MMP_WARMUP_RUNS": "1",
              "MMP_DRAIN_DELAY_S": "0", **env})

    def limit_files() -> None:
        if nofile is not None:
            resource.setrlimit(resource.RLIMIT_NOFILE, (nofile, nofile))

    with open(log, "wb") as out:
        proc = subprocess.Popen(["/bin/sh", "-c", f"trap '' HUP; exec {sys.executable} -m service"], cwd=str(REPO),
                                env=e, stdout=out, stderr=subprocess.STDOUT, preexec_fn=limit_files)
    server = Server(proc, port, log)
    try:
        wait_ready(server.url, proc)
        yield server
    finally:
        if proc.poll() is None:
            proc.send_signal(signal.SIGTERM)
            try:
                proc.wait(20)
            except subprocess.TimeoutExpired:
                proc.kill()
                proc.wait()


def read_until_closed(s: socket.socket, timeout_s: float) -> tuple[bytes, bool]:
    """(bytes received, whether the server closed the connection) within ``timeout_s``."""
    s.settimeout(0.2)
    got = b""
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        try:
            chunk = s.recv(65536)
        except TimeoutError:
            continue
        except (ConnectionResetError, BrokenPipeError):
            return got, True
        if not chunk:
            return got, True
        got += chunk
    return got, False


def count_closed(socks: list[socket.socket], wait_s: float) -> int:
    """How many of ``socks`` the server has closed (readable with nothing to read, or reset) within ``wait_s``."""
    import selectors

    sel = selectors.DefaultSelector()
    for s in socks:
        s.setblocking(False)
        sel.register(s, selectors.EVENT_READ)
    closed: set[int] = set()
    deadline = time.monotonic() + wait_s
    while time.monotonic() < deadline:
        for key, _ in sel.select(timeout=0.1):
            sock = key.fileobj
            assert isinstance(sock, socket.socket)
            try:
                data = sock.recv(65536)
            except (ConnectionResetError, BlockingIOError):
                data = b""
            if not data:
                closed.add(id(sock))
                sel.unregister(sock)
    sel.close()
    return len(closed)


def send_quietly(s: socket.socket, data: bytes) -> bool:
    try:
        s.sendall(data)
        return True
    except (BrokenPipeError, ConnectionResetError, TimeoutError):
        return False


@pytest.fixture(scope="module")
def tmp(tmp_path_factory: pytest.TempPathFactory) -> Path:
    return tmp_path_factory.mktemp("transport")


# ----------------------------------------------------------------------------- 1. header size


def test_huge_headers_get_431_and_memory_stays_flat(tmp: Path) -> None:
    """Was: 100 connections x 8 MiB of one header value took the process from 215 MB to 1148 MB and kept it."""
    with serve(tmp, MMP_ACCESS_LOG="false") as srv:
        base = srv.status("VmRSS")
        socks = [srv.connect() for _ in range(30)]
        value = b"a" * (64 * 1024)
        for s in socks:
            send_quietly(s, b"GET /health/live HTTP/1.1\r\nHost: x\r\nX-Big: ")
        for _ in range(16):  # up to 1 MiB each, while the server must refuse after 16 KiB
            for s in socks:
                send_quietly(s, value)
        srv.probe()
        answers = [read_until_closed(s, 5.0) for s in socks]
        assert all(closed for _, closed in answers)
        assert all(got.startswith(b"HTTP/1.1 431 ") and b"MMP_MAX_HEADER_BYTES" in got for got, _ in answers)
        grown = srv.status("VmRSS") - base
        assert grown < 40, f"resident memory grew by {grown} MB"
        srv.probe()
        # a request just under the limit is still served
        r = httpx.get(srv.url + "/health/live", headers={"x-fill": "b" * 15000})
        assert r.status_code == 200


# ----------------------------------------------------------------------------- 2. timeouts, connection cap, token


def test_idle_and_half_sent_connections_are_closed(tmp: Path) -> None:
    """Was: idle and half-sent connections were still open after 200 s."""
    with serve(tmp, MMP_HEADER_TIMEOUT_S="1", MMP_BODY_TIMEOUT_S="2", MMP_API_TOKEN=TOKEN) as srv:
        idle = [srv.connect() for _ in range(10)]
        half = [srv.connect() for _ in range(10)]
        for s in half:
            send_quietly(s, b"GET /health/live HTTP/1.1\r\nHost: x\r\nX-Slow: ")
        slow_body = [srv.connect() for _ in range(5)]
        head = (b"POST /predict HTTP/1.1\r\nHost: x\r\nContent-Type: application/json\r\nAuthorization: Bearer "
                + TOKEN.encode() + b"\r\nContent-Length: 100000\r\n\r\n")
        for s in slow_body:
            send_quietly(s, head + b'{"agents": [')
        t0 = time.monotonic()
        for _ in range(8):  # trickle: one byte per 0.4 s per connection, never finishing
            time.sleep(0.4)
            for s in slow_body:
                send_quietly(s, b" ")
        srv.probe()
        results = {name: [read_until_closed(s, 3.0) for s in group]
                   for name, group in (("idle", idle), ("half", half), ("slow_body", slow_body))}
        assert time.monotonic() - t0 < 8.0
        assert all(closed for group in results.values() for _, closed in group)
        assert all(got == b"" for got, _ in results["idle"])  # never sent a byte: closed without an answer
        assert all(got.startswith(b"HTTP/1.1 408 ") and b"MMP_HEADER_TIMEOUT_S" in got for got, _ in results["half"])
        assert all(got.startswith(b"HTTP/1.1 408 ") and b"MMP_BODY_TIMEOUT_S" in got
                   for got, _ in results["slow_body"])
        metrics = httpx.get(srv.url + "/metrics").text
        assert 'mmp_transport_refused_total{reason="header_timeout"} 20' in metrics
        assert 'mmp_transport_refused_total{reason="body_timeout"} 5' in metrics
        srv.probe()


def test_connection_cap_fits_the_descriptor_limit_and_probes_get_in(tmp: Path) -> None:
    """Was: with the file limit at 1024, 1100 idle sockets made the probes time out, the server spun at 100 % CPU
    and wrote 73 MB of 'socket.accept() out of system resource' tracebacks in 15 s."""
    with serve(tmp, nofile=512, MMP_HEADER_TIMEOUT_S="60", MMP_ACCESS_LOG="false") as srv:
        lowered = [r for r in srv.log_lines() if "lowered" in r.get("msg", "")]
        cap = 512 - 320
        assert lowered and lowered[0]["effective_max_connections"] == cap
        socks = []
        for _ in range(700):  # well past the descriptor limit
            socks.append(srv.connect())
        time.sleep(0.5)
        srv.probe()
        open_now = len(socks) - count_closed(socks, 1.0)
        assert open_now <= cap, f"{open_now} attacker connections still open (cap {cap})"
        for _ in range(5):
            srv.probe()
        assert srv.proc.poll() is None
        size = srv.log.stat().st_size
        assert size < 100_000, f"log grew to {size} bytes"
        assert "out of system resource" not in srv.log.read_text()
        evicted = httpx.get(srv.url + "/metrics").text
        assert 'mmp_transport_refused_total{reason="evicted"}' in evicted
        for s in socks:
            s.close()


def test_every_connection_busy_gets_503(tmp: Path) -> None:
    """At the cap with every connection inside a request, a new connection is answered 503 + Retry-After."""
    with serve(tmp, MMP_MAX_CONNECTIONS="8", MMP_BODY_TIMEOUT_S="30", MMP_MAX_BODY_BYTES=str(1 << 20)) as srv:
        busy = []
        for _ in range(8):
            s = srv.connect()
            send_quietly(s, b"POST /predict HTTP/1.1\r\nHost: x\r\nContent-Type: application/json\r\n"
                            b"Content-Length: 1000\r\n\r\n{")
            busy.append(s)
        time.sleep(0.3)
        extra = srv.connect()
        got, closed = read_until_closed(extra, 2.0)
        assert closed and got.startswith(b"HTTP/1.1 503 ") and b"retry-after: 1" in got.lower()
        for s in busy:
            s.close()
        time.sleep(0.3)
        srv.probe()


def test_token_is_checked_before_the_body_is_read(tmp: Path) -> None:
    """Was: 300 tokenless connections each holding 1 MiB - 1 byte of body pinned 305 MB indefinitely."""
    with serve(tmp, MMP_API_TOKEN=TOKEN, MMP_ACCESS_LOG="false") as srv:
        base = srv.status("VmRSS")
        socks = [srv.connect() for _ in range(60)]
        head = (b"POST /predict HTTP/1.1\r\nHost: x\r\nContent-Type: application/json\r\n"
                b"Content-Length: 1048575\r\n\r\n")
        for s in socks:
            send_quietly(s, head + b"[" * 200_000)
        answers = [read_until_closed(s, 3.0) for s in socks]
        assert all(closed and got.startswith(b"HTTP/1.1 401 ") and b"www-authenticate: Bearer" in got
                   for got, closed in answers)
        grown = srv.status("VmRSS") - base
        assert grown < 40, f"resident memory grew by {grown} MB"
        srv.probe()


# ----------------------------------------------------------------------------- 3-4. reloads


def test_reload_never_silently_drops_a_site_and_sighup_at_startup_is_safe(tmp: Path) -> None:
    """Was: a map file moved out, then SIGHUP, reloaded 'ok' and the site's requests got 404; a SIGHUP during
    start-up ended the process (exit 129, no log line)."""
    maps = tmp / "maps-reload"
    maps.mkdir()
    shutil.copy(DEMO_MAP, maps / "demo-pit.geojson")
    doc = json.loads(DEMO_MAP.read_text())
    doc["site"]["id"] = "bench-7"
    (maps / "bench-7.geojson").write_text(json.dumps(doc))
    model = tmp / "fixture.onnx"
    if not model.exists():
        write_fixture_model(model)
    # SIGHUPs from the first instant: the shell ignores them until Python installs its own handler
    port = free_port()
    log = tmp / "startup.log"
    env = dict(os.environ, MMP_MODEL_PATH=str(model), MMP_MAPS_DIR=str(maps), MMP_HOST="127.0.0.1",
               MMP_PORT=str(port), MMP_WARMUP_RUNS="1", MMP_DRAIN_DELAY_S="0")
    with open(log, "wb") as out:
        proc = subprocess.Popen(["/bin/sh", "-c", f"trap '' HUP; exec {sys.executable} -m service"], cwd=str(REPO),
                                env=env, stdout=out, stderr=subprocess.STDOUT)
    url = f"http://127.0.0.1:{port}"
    try:
        time.sleep(0.05)  # /bin/sh has run its trap (a few ms); Python is still starting
        deadline = time.monotonic() + 60
        ready = False
        while time.monotonic() < deadline and not ready:
            proc.send_signal(signal.SIGHUP)
            time.sleep(0.02)
            assert proc.poll() is None, f"exit {proc.returncode}: {log.read_text()[-2000:]}"
            try:
                ready = httpx.get(url + "/health/ready", timeout=0.5).status_code == 200
            except httpx.HTTPError:
                pass
        assert ready
        lines = [json.loads(x) for x in log.read_text().splitlines() if x.strip()]
        assert any("SIGHUP received during start-up" in r["msg"] for r in lines), lines

        (maps / "bench-7.geojson").rename(tmp / "bench-7.moved")
        proc.send_signal(signal.SIGHUP)
        failed: list[dict[str, Any]] = []
        deadline = time.monotonic() + 30  # the reload runs in a child process at low priority
        while not failed and time.monotonic() < deadline:
            time.sleep(0.2)
            failed = [r for r in (json.loads(x) for x in log.read_text().splitlines() if x.strip())
                      if r["msg"].startswith("map reload failed")]
        assert failed and "bench-7" in failed[-1]["error"] and "MMP_RELOAD_ALLOW_REMOVAL" in failed[-1]["error"]
        r = httpx.post(url + "/predict", content=body([road_agent("a", 0.0)], site_id="bench-7"),
                       headers={"content-type": "application/json"})
        assert r.status_code == 200, r.text
        assert httpx.get(url + "/health/ready").status_code == 200
    finally:
        proc.send_signal(signal.SIGTERM)
        proc.wait(20)


# ----------------------------------------------------------------------------- 6. memory of big bodies


def test_oversized_history_never_materialises(tmp: Path) -> None:
    """Was: with MMP_MAX_BODY_BYTES at 64 MiB a 57 MB body of 10^6 states peaked at 1.93 GB and stalled every
    request for 6.4 s, because counts were applied only after the whole body was parsed."""
    with serve(tmp, MMP_MAX_BODY_BYTES=str(64 << 20), MMP_ACCESS_LOG="false") as srv:
        base = srv.status("VmRSS")
        state = {"t": 0.0, "x": 1.0, "y": 2.0, "heading": 0.1, "speed": 5.0}
        states = json.dumps(state)
        huge = ('{"site_id": "demo-pit", "agents": [{"agent_id": "a", "history": ['
                + ",".join([states] * 300_000) + "]}]}").encode()  # ~20 MB, more states than any valid request
        t0 = time.monotonic()
        r = httpx.post(srv.url + "/predict", content=huge, headers={"content-type": "application/json"}, timeout=30)
        took = time.monotonic() - t0
        assert r.status_code == 413 and "MMP_MAX_HISTORY_STATES" in r.json()["detail"], r.text[:300]
        history = ",".join([states] * 5000)
        long_history = ('{"site_id": "demo-pit", "agents": [' + ",".join(
            f'{{"agent_id": "a{i}", "history": [{history}]}}' for i in range(4)) + "]}").encode()
        r = httpx.post(srv.url + "/predict", content=long_history, headers={"content-type": "application/json"},
                       timeout=30)
        assert r.status_code == 422, r.text[:300]
        detail = r.json()["detail"]
        assert [d["loc"] for d in detail] == [["body", "agents", i, "history"] for i in range(4)]
        assert "has 5000 states; at most 1000" in detail[0]["msg"]
        peak = srv.status("VmHWM") - base
        assert peak < 250, f"peak resident memory {peak} MB above the idle figure for a {len(huge) >> 20} MB body"
        assert took < 5.0
        srv.probe()


# ----------------------------------------------------------------------------- 7. the smaller items


def test_small_transport_items(tmp: Path) -> None:
    """ASCII-safe log lines, duplicate keys refused, 415 for Content-Encoding, start-up warnings in JSON,
    a repaired map shown in /v1/sites."""
    maps = tmp / "maps-repair"
    maps.mkdir()
    doc = json.loads(DEMO_MAP.read_text())
    ring = [[doc["site"]["origin"]["lon"] + dx, doc["site"]["origin"]["lat"] + dy]
            for dx, dy in ((0.0, 0.0), (0.001, 0.001), (0.001, 0.0), (0.0, 0.001), (0.0, 0.0))]  # a bow-tie
    doc["features"].append({"type": "Feature", "properties": {"class": "drivable"},
                            "geometry": {"type": "Polygon", "coordinates": [ring]}})
    (maps / "demo-pit.geojson").write_text(json.dumps(doc))
    with serve(tmp, maps=maps) as srv:
        lines = srv.log_lines()  # every line is JSON (json.loads would fail otherwise), the repair warning too
        assert any("repaired invalid Polygon" in r["msg"] and r["level"] == "warning" for r in lines)
        site = httpx.get(srv.url + "/v1/sites").json()["sites"][0]
        assert site["repaired"] is True and site["repairs"][0]["area_after_m2"] > 0

        r = httpx.get(srv.url + "/no/%E2%80%A8such")  # U+2028, a line separator to some JSON readers
        assert r.status_code == 404
        raw = srv.log.read_bytes()
        assert "\u2028".encode() not in raw and all(line.isascii() for line in raw.splitlines())
        deadline = time.monotonic() + 5.0  # the access line is written after the response is sent
        while not any(r.get("path") == "/no/\u2028such" for r in srv.log_lines()) and time.monotonic() < deadline:
            time.sleep(0.05)
        assert any(r.get("path") == "/no/\u2028such" for r in srv.log_lines()), srv.log_lines()[-5:]

        dup = b'{"site_id": "demo-pit", "site_id": "other", "agents": []}'
        r = httpx.post(srv.url + "/predict", content=dup, headers={"content-type": "application/json"})
        assert r.status_code == 422 and "duplicate key 'site_id'" in r.json()["detail"][0]["msg"]

        r = httpx.post(srv.url + "/predict", content=body([road_agent("a", 0.0)]),
                       headers={"content-type": "application/json", "content-encoding": "gzip"})
        assert r.status_code == 415 and "Content-Encoding 'gzip'" in r.json()["detail"]
        srv.probe()


def test_request_cancelled_at_shutdown_gets_json_503(tmp: Path) -> None:
    """Was: requests cancelled past the graceful timeout got uvicorn's plain-text 500."""
    import asyncio

    from service.api import AppState, EdgeMiddleware, create_app
    from service.metrics import ServiceMetrics
    from service.settings import Settings

    settings = Settings(model_path=tmp / "none.onnx", retry_after_s=3)
    state = AppState(settings=settings, metrics=ServiceMetrics())

    async def slow_app(scope: Any, receive: Any, send: Any) -> None:
        await asyncio.sleep(60)

    edge = EdgeMiddleware(slow_app, fastapi_app=create_app(settings), state=state)
    sent: list[dict[str, Any]] = []

    async def main() -> None:
        async def receive() -> dict[str, Any]:
            return {"type": "http.request", "body": b"{}", "more_body": False}

        async def send(message: dict[str, Any]) -> None:
            sent.append(message)

        scope = {"type": "http", "method": "POST", "path": "/predict", "headers": [], "client": ("127.0.0.1", 1)}
        task = asyncio.create_task(edge(scope, receive, send))
        await asyncio.sleep(0.05)
        task.cancel(msg="Task cancelled, timeout graceful shutdown exceeded")  # what uvicorn does
        await task

    asyncio.run(main())
    start, payload = sent
    assert start["status"] == 503
    headers = dict(start["headers"])
    assert headers[b"content-type"] == b"application/json" and headers[b"retry-after"] == b"3"
    doc = json.loads(payload["body"])
    assert doc["reason"] == "stopping" and "shutting down" in doc["detail"]
    assert 'mmp_shed_requests_total{reason="stopping"} 1' in state.metrics.render()
