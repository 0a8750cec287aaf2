"""Hostile-transport bench (not a test): the attacks of the transport hardening at full size, against a real
``python -m service`` with the default model and the sample maps, each on a fresh server.

    python bench/hostile_transport.py [--model models/default.onnx] [--json reports/hostile_transport.json]
                                      [--only memory,headers,idle,tokenless,reload,starvation,bigbody]

Scenarios (every loop bounded in count and time; every server stopped on every exit path):

- ``memory``: resident memory idle after warm-up, under load (4 clients x 4-agent requests for 10 s), after one
  256-agent request (the C heap trimmed after large requests), and peak (VmHWM).
- ``headers``: 100 connections, each sending 8 MiB of one header value: statuses, resident before / after / peak.
- ``idle``: the file-descriptor limit set to 1024 (soft = hard), 1100 idle sockets: probe latency (max of 20
  probes), whether the attacker sockets were closed, log bytes written, server CPU seconds over the attack.
- ``tokenless``: with a token set, 300 connections each announcing 1 MiB - 1 byte of body without the token.
- ``reload``: a 1 M-vertex map added to the maps folder, SIGHUP while 1-agent requests loop: reload seconds and
  the requests' p50 / p99 before and during the reload.
- ``starvation``: 1-agent request latency p50 / p99 alone, then while four clients loop 256-agent requests.
- ``bigbody``: ``MMP_MAX_BODY_BYTES`` = 64 MiB, a ~52 MB body of 10^6 states: status, seconds, peak resident, and
  the p99 of 1-agent requests sent meanwhile.
"""

from __future__ import annotations

import argparse
import json
import math
import os
import resource
import signal
import socket
import subprocess
import sys
import tempfile
import threading
import time
from collections.abc import Callable, Iterator
from contextlib import contextmanager
from pathlib import Path
from typing import Any

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))
sys.path.insert(0, str(REPO / "tests"))
sys.path.insert(0, str(REPO / "bench"))

import httpx  # noqa: E402
from bench_service import stat_cpu_s  # noqa: E402
from service_helpers import DEMO_MAP, body, free_port, road_agent  # noqa: E402

JSON_CT = {"content-type": "application/json"}
TOKEN = "bench-token"
EXTRA_ENV: dict[str, str] = {}  # --env KEY=VALUE, for every server


def pct(values: list[float], q: float) -> float:
    if not values:
        return math.nan
    v = sorted(values)
    return v[min(len(v) - 1, max(0, math.ceil(q / 100.0 * len(v)) - 1))]


def proc_status(pid: int, key: str) -> float:
    for line in Path(f"/proc/{pid}/status").read_text().splitlines():
        if line.startswith(key + ":"):
            return int(line.split()[1]) / 1024.0
    return math.nan


def cpu_s(pid: int) -> float:
    return stat_cpu_s(Path(f"/proc/{pid}/stat"))


class Server:
    def __init__(self, proc: subprocess.Popen[bytes], port: int, log: Path) -> None:
        self.proc, self.port, self.log = proc, port, log
        self.url = f"http://127.0.0.1:{port}"

    def rss(self) -> float:
        return proc_status(self.proc.pid, "VmRSS")

    def hwm(self) -> float:
        return proc_status(self.proc.pid, "VmHWM")

    def reset_hwm(self) -> None:
        Path(f"/proc/{self.proc.pid}/clear_refs").write_text("5")


@contextmanager
def serve(model: Path, maps: Path, nofile: int | None = None, **env: str) -> Iterator[Server]:
    port = free_port()
    log = Path(tempfile.mkstemp(prefix="mmp-hostile-", suffix=".log")[1])
    e = dict(os.environ, MMP_MODEL_PATH=str(model), MMP_MAPS_DIR=str(maps), MMP_HOST="127.0.0.1", MMP_PORT=str(port),
             MMP_ACCESS_LOG="false", MMP_DRAIN_DELAY_S="0", **{**EXTRA_ENV, **env})

    def limits() -> None:
        if nofile is not None:
            resource.setrlimit(resource.RLIMIT_NOFILE, (nofile, nofile))

    with open(log, "wb") as out:
        proc = subprocess.Popen([sys.executable, "-m", "service"], cwd=str(REPO), env=e, stdout=out,
                                stderr=subprocess.STDOUT, preexec_fn=limits)
    srv = Server(proc, port, log)
    try:
        deadline = time.monotonic() + 90
        while time.monotonic() < deadline:
            if proc.poll() is not None:
                raise RuntimeError(f"server exited {proc.returncode}: {log.read_text()[-2000:]}")
            try:
                if httpx.get(srv.url + "/health/ready", timeout=1).status_code == 200:
                    break
            except httpx.HTTPError:
                pass
            time.sleep(0.1)
        else:
            raise TimeoutError("server not ready")
        yield srv
    finally:
        if proc.poll() is None:
            proc.send_signal(signal.SIGTERM)
            try:
                proc.wait(30)
            except subprocess.TimeoutExpired:
                proc.kill()
                proc.wait()
        log.unlink(missing_ok=True)


def agents_body(n: int, site_id: str = "demo-pit") -> bytes:
    return body([road_agent(f"a{i}", -250.0 + 0.5 * (i % 400)) for i in range(n)], site_id=site_id)


class Looper:
    """Threads that send one body in a loop on their own keep-alive connection, recording latencies."""

    def __init__(self, url: str, payload: bytes, clients: int, headers: dict[str, str] | None = None) -> None:
        self.url, self.payload, self.clients = url, payload, clients
        self.headers = {**JSON_CT, **(headers or {})}
        self.latencies: list[tuple[float, float]] = []  # (end time, seconds)
        self.statuses: dict[int, int] = {}
        self.errors = 0
        self._stop = threading.Event()
        self._threads = [threading.Thread(target=self._run, daemon=True) for _ in range(clients)]

    def _run(self) -> None:
        with httpx.Client(base_url=self.url, timeout=60) as c:
            while not self._stop.is_set():
                t0 = time.perf_counter()
                try:
                    r = c.post("/predict", content=self.payload, headers=self.headers)
                    self.statuses[r.status_code] = self.statuses.get(r.status_code, 0) + 1
                except httpx.HTTPError:
                    self.errors += 1
                    continue
                t1 = time.perf_counter()
                self.latencies.append((t1, t1 - t0))

    def __enter__(self) -> Looper:
        for t in self._threads:
            t.start()
        return self

    def __exit__(self, *exc: object) -> None:
        self._stop.set()
        for t in self._threads:
            t.join(120)

    def between(self, t0: float, t1: float) -> list[float]:
        return [d for end, d in self.latencies if t0 <= end <= t1]


def ms(values: list[float]) -> dict[str, float]:
    return {"n": len(values), "p50_ms": round(1e3 * pct(values, 50), 2), "p99_ms": round(1e3 * pct(values, 99), 2)}


def probes(url: str, n: int = 20) -> float:
    worst = 0.0
    for _ in range(n):
        t0 = time.perf_counter()
        try:
            ok = httpx.get(url + "/health/ready", timeout=5).status_code == 200
        except httpx.HTTPError:
            ok = False
        worst = max(worst, time.perf_counter() - t0 if ok else math.inf)
        time.sleep(0.05)
    return round(worst * 1e3, 1)


def status_lines(socks: list[socket.socket]) -> dict[str, int]:
    """How many sockets got each response status line (``closed`` when none came within 2 s)."""
    out: dict[str, int] = {}
    for s in socks:
        s.settimeout(2)
        try:
            line = s.recv(64).split(b"\r\n", 1)[0].decode() or "closed"
        except OSError:
            line = "closed"
        out[line] = out.get(line, 0) + 1
    return out


def closed_count(socks: list[socket.socket], wait_s: float) -> int:
    import selectors

    sel = selectors.DefaultSelector()
    for s in socks:
        s.setblocking(False)
        sel.register(s, selectors.EVENT_READ)
    closed = 0
    deadline = time.monotonic() + wait_s
    while time.monotonic() < deadline and closed < len(socks):
        for key, _ in sel.select(timeout=0.1):
            sock = key.fileobj
            assert isinstance(sock, socket.socket)
            try:
                data = sock.recv(1 << 16)
            except (ConnectionResetError, BlockingIOError):
                data = b""
            if not data or data.startswith(b"HTTP/1.1 4") or data.startswith(b"HTTP/1.1 5"):
                closed += 1
                sel.unregister(sock)
    sel.close()
    return closed


# ----------------------------------------------------------------------------- scenarios


def memory(model: Path, maps: Path) -> dict[str, Any]:
    with serve(model, maps) as srv:
        time.sleep(1.0)
        idle = srv.rss()
        with Looper(srv.url, agents_body(4), 4) as load:
            peak_load = 0.0
            for _ in range(20):
                time.sleep(0.5)
                peak_load = max(peak_load, srv.rss())
        r = httpx.post(srv.url + "/predict", content=agents_body(256), headers=JSON_CT, timeout=120)
        assert r.status_code == 200, r.text[:200]
        after_big = srv.rss()
        time.sleep(5.0)
        later = srv.rss()
        return {"idle_mb": round(idle, 1), "load_max_mb": round(peak_load, 1), "load_requests": len(load.latencies),
                "after_256_agents_mb": round(after_big, 1), "after_256_agents_5s_mb": round(later, 1),
                "peak_hwm_mb": round(srv.hwm(), 1)}


def headers(model: Path, maps: Path, conns: int = 100, mib: int = 8) -> dict[str, Any]:
    with serve(model, maps) as srv:
        before = srv.rss()
        srv.reset_hwm()
        socks = [socket.create_connection(("127.0.0.1", srv.port), timeout=5) for _ in range(conns)]
        chunk = b"a" * (1 << 16)
        for s in socks:
            s.sendall(b"GET /health/live HTTP/1.1\r\nHost: x\r\nX-Big: ")
        sent_bytes = 0
        for _ in range(mib * 16):
            for s in socks:
                try:
                    s.sendall(chunk)
                    sent_bytes += len(chunk)
                except OSError:
                    pass
        statuses = status_lines(socks)
        for s in socks:
            s.close()
        time.sleep(1.0)
        return {"connections": conns, "header_mib_each": mib, "bytes_accepted_by_socket": sent_bytes,
                "statuses": statuses, "rss_before_mb": round(before, 1), "rss_after_mb": round(srv.rss(), 1),
                "peak_mb": round(srv.hwm(), 1), "probe_worst_ms": probes(srv.url)}


def idle(model: Path, maps: Path, sockets: int = 1100) -> dict[str, Any]:
    with serve(model, maps, nofile=1024) as srv:
        cap = next((json.loads(x) for x in srv.log.read_text().splitlines() if "lowered" in x), {})
        log0 = srv.log.stat().st_size
        cpu0 = cpu_s(srv.proc.pid)
        t0 = time.monotonic()
        socks = [socket.create_connection(("127.0.0.1", srv.port), timeout=5) for _ in range(sockets)]
        worst = probes(srv.url, 20)
        still_open = sockets - closed_count(socks, 0.5)
        for s in socks:
            s.close()
        took = time.monotonic() - t0
        return {"sockets": sockets, "nofile": 1024, "effective_max_connections": cap.get("effective_max_connections"),
                "probe_worst_ms": worst, "attacker_sockets_open_at_end": still_open,
                "log_bytes": srv.log.stat().st_size - log0, "server_cpu_s": round(cpu_s(srv.proc.pid) - cpu0, 2),
                "wall_s": round(took, 1), "alive": srv.proc.poll() is None}


def tokenless(model: Path, maps: Path, conns: int = 300) -> dict[str, Any]:
    with serve(model, maps, MMP_API_TOKEN=TOKEN) as srv:
        before = srv.rss()
        srv.reset_hwm()
        socks = [socket.create_connection(("127.0.0.1", srv.port), timeout=5) for _ in range(conns)]
        head = b"POST /predict HTTP/1.1\r\nHost: x\r\nContent-Type: application/json\r\nContent-Length: 1048575\r\n\r\n"
        for s in socks:
            try:
                s.sendall(head + b" " * (1 << 16))
            except OSError:
                pass
        statuses = status_lines(socks)
        closed = closed_count(socks, 1.0)
        for s in socks:
            s.close()
        return {"connections": conns, "statuses": statuses, "closed_by_server": closed,
                "rss_before_mb": round(before, 1), "rss_after_mb": round(srv.rss(), 1), "peak_mb": round(srv.hwm(), 1)}


def big_map(path: Path, vertices: int) -> None:
    """A site ~2 km across whose drivable polygon has a wavy edge of ``vertices`` vertices."""
    doc = json.loads(DEMO_MAP.read_text())
    lon0, lat0 = doc["site"]["origin"]["lon"], doc["site"]["origin"]["lat"]
    ring = []
    for k in range(vertices):
        a = 2 * math.pi * k / vertices
        r = 1000.0 + 3.0 * math.sin(400 * a)
        ring.append([lon0 + r * math.cos(a) / (111320.0 * math.cos(math.radians(lat0))), lat0 + r * math.sin(a) / 110540.0])
    ring.append(ring[0])
    doc["site"]["id"] = "big-site"
    doc["features"] = [{"type": "Feature", "properties": {"class": "drivable"},
                        "geometry": {"type": "Polygon", "coordinates": [ring]}}]
    path.write_text(json.dumps(doc))


def reload(model: Path, maps: Path, vertices: int = 1_000_000) -> dict[str, Any]:
    with tempfile.TemporaryDirectory() as d:
        folder = Path(d)
        for f in maps.glob("*.geojson"):
            (folder / f.name).write_bytes(f.read_bytes())
        with serve(model, folder) as srv, Looper(srv.url, agents_body(1), 2) as loop:
            time.sleep(6.0)
            t_before = time.perf_counter()
            big_map(folder / "big-site.geojson", vertices)
            size = (folder / "big-site.geojson").stat().st_size
            t_reload = time.perf_counter()
            srv.proc.send_signal(signal.SIGHUP)
            took = math.nan
            deadline = time.monotonic() + 120
            while time.monotonic() < deadline:
                done = [json.loads(x) for x in srv.log.read_text().splitlines() if '"maps reloaded"' in x]
                if done:
                    took = done[-1]["took_s"]
                    break
                time.sleep(0.1)
            t_end = time.perf_counter()
            time.sleep(1.0)
        before = loop.between(t_before - 5.0, t_before)
        during = loop.between(t_reload, t_end)
        return {"vertices": vertices, "file_mb": round(size / 2**20, 1), "reload_s": took,
                "before": ms(before), "during": ms(during),
                "p99_ratio": round(pct(during, 99) / pct(before, 99), 2) if before and during else None}


def starvation(model: Path, maps: Path) -> dict[str, Any]:
    with serve(model, maps) as srv:
        with Looper(srv.url, agents_body(1), 1) as alone:
            time.sleep(8.0)
        big = agents_body(256)
        with Looper(srv.url, big, 4) as heavy:
            time.sleep(3.0)
            with Looper(srv.url, agents_body(1), 1) as small:
                time.sleep(15.0)
        return {"alone": ms([d for _, d in alone.latencies]), "while_4x256": ms([d for _, d in small.latencies]),
                "big_requests": ms([d for _, d in heavy.latencies]), "big_statuses": heavy.statuses}


def bigbody(model: Path, maps: Path, states: int = 1_000_000) -> dict[str, Any]:
    with serve(model, maps, MMP_MAX_BODY_BYTES=str(64 << 20)) as srv:
        state = json.dumps({"t": 1.0, "x": 1.0, "y": 2.0, "heading": 0.1, "speed": 5.0}, separators=(",", ":"))
        payload = ('{"site_id": "demo-pit", "agents": [{"agent_id": "a", "history": ['
                   + ",".join([state] * states) + "]}]}").encode()
        base = srv.rss()
        srv.reset_hwm()
        with Looper(srv.url, agents_body(1), 1) as small:
            time.sleep(3.0)
            t0 = time.perf_counter()
            r = httpx.post(srv.url + "/predict", content=payload, headers=JSON_CT, timeout=120)
            took = time.perf_counter() - t0
            t1 = time.perf_counter()
            time.sleep(1.0)
        return {"body_mb": round(len(payload) / 1e6, 1), "states": states, "status": r.status_code,
                "detail": r.json().get("detail") if r.headers.get("content-type") == "application/json" else None,
                "seconds": round(took, 3), "rss_before_mb": round(base, 1), "peak_mb": round(srv.hwm(), 1),
                "small_before": ms(small.between(t0 - 3.0, t0)), "small_during": ms(small.between(t0, t1))}


SCENARIOS: dict[str, Callable[[Path, Path], dict[str, Any]]] = {
    "memory": memory, "headers": headers, "idle": idle, "tokenless": tokenless, "reload": reload,
    "starvation": starvation, "bigbody": bigbody,
}


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--model", type=Path, default=REPO / "models" / "default.onnx")
    ap.add_argument("--maps", type=Path, default=REPO / "maps")
    ap.add_argument("--only", default=",".join(SCENARIOS))
    ap.add_argument("--json", type=Path)
    ap.add_argument("--env", action="append", default=[], metavar="MMP_KEY=VALUE", help="a setting for every server")
    args = ap.parse_args()
    EXTRA_ENV.update(kv.split("=", 1) for kv in args.env)
    out: dict[str, Any] = {"date_utc": time.strftime("%Y-%m-%dT%H:%MZ", time.gmtime()), "cpus": os.cpu_count(),
                           "env": EXTRA_ENV,
                           "model": str(args.model.relative_to(REPO) if args.model.is_relative_to(REPO) else args.model)}
    for name in args.only.split(","):
        t0 = time.monotonic()
        print(f"== {name}", flush=True)
        out[name] = SCENARIOS[name](args.model, args.maps)
        out[name]["bench_s"] = round(time.monotonic() - t0, 1)
        print(json.dumps(out[name], indent=1), flush=True)
    if args.json:
        args.json.write_text(json.dumps(out, indent=1) + "\n")
    return 0


if __name__ == "__main__":
    sys.exit(main())
