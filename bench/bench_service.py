"""Benchmark of the prediction service against bare onnxruntime on the same model (not a test).

    python bench/bench_service.py [--model models/default.onnx] [--maps maps] [--threads 1] [--seconds 5] [--starts 3]

1. Bare onnxruntime (same file, same thread settings as the service): time per agent at batch 1
   and batch 32, on real rasters of the sample site.
2. Starts ``python -m service`` on a free 127.0.0.1 port and drives it from another process
   (``--client``, over loopback, keep-alive): 1-agent and 32-agent requests one at a time
   (latency p50/p95/p99) from a minimal raw-socket HTTP/1.1 client, the 1-agent case again from
   httpx (what a Python client pays on top), then several connections sending 32-agent requests back to back
   (throughput at saturation, agents/s). Every loop is bounded in count and in time.
3. Repeats step 2 with ``--starts`` fresh servers (default 3) and reports the start whose 1-agent
   p50 is the median: on the 2-core development VM some server processes run every stage,
   onnxruntime included, ~15 % slower for their whole life (p50 3.85 against 3.3 ms), so one
   start is not a measurement.
4. Prints the figures, the server's own per-stage means for the 1-agent phase (from
   ``/metrics``), the ratio of service throughput to bare onnxruntime throughput at batch 32,
   and whether the targets hold (ratio ≥ 0.8; 1-agent p50 within 2 ms of bare batch 1).

Workload (``--requests``): by default ``bench/requests/pit-000-001.json``, 64 recorded 2.5 s
histories (10 Hz) of the generator's drivers on a test-split site (``bench/make_requests.py``);
``random`` drops agents on random drivable pixels with random headings instead (most of their
modes leave the road, which exercises the filter's slow path);
``bench/requests/pit-000-001-no-derivatives.json`` is the recorded one without accel and yaw rate
(``make_requests.py --strip-derivatives``), so the service derives both, as for most fleet feeds.

The client shares the machine's cores with the server: on a small machine its own CPU use
lowers the measured throughput.
"""

from __future__ import annotations

import argparse
import json
import math
import os
import signal
import socket
import statistics
import subprocess
import sys
import threading
import time
from pathlib import Path
from typing import Any

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))

import numpy as np  # noqa: E402


def _free_port() -> int:
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


def _pct(values: list[float], q: float) -> float:
    if not values:
        return math.nan
    v = sorted(values)
    return v[min(len(v) - 1, max(0, math.ceil(q / 100.0 * len(v)) - 1))]


def _agents(site: Any, n: int, seed: int = 0) -> list[dict[str, Any]]:
    """n agents with straight 3 s histories ending on drivable pixels of the site (site frame)."""
    rng = np.random.default_rng(seed)
    bm = site.bitmap
    rows, cols = np.nonzero(bm.mask)
    pick = rng.choice(len(rows), size=n, replace=len(rows) < n)
    out = []
    for i, k in enumerate(pick):
        x = bm.x0_m + (cols[k] + 0.5) * bm.pixel_size_m
        y = bm.y_top_m - (rows[k] + 0.5) * bm.pixel_size_m
        h = float(rng.uniform(-math.pi, math.pi))
        v = float(rng.uniform(3.0, 12.0))
        hist = [{"t": 1765600000.0 + 0.5 * j, "x": x - v * 0.5 * (6 - 1 - j) * math.cos(h),
                 "y": y - v * 0.5 * (6 - 1 - j) * math.sin(h), "heading": h, "speed": v, "accel": 0.0, "yaw_rate": 0.0}
                for j in range(6)]
        out.append({"agent_id": f"a{i}", "vehicle_type": "dump_truck", "history": hist})
    return out


def _body(site_id: str, agents: list[dict[str, Any]]) -> bytes:
    return json.dumps({"site_id": site_id, "frame": "local", "filter_non_drivable": True, "agents": agents}).encode()


DEFAULT_REQUESTS = REPO / "bench" / "requests" / "pit-000-001.json"
STAGES = ("validate", "rasterize", "queue", "infer", "filter", "serialize", "/predict")


def workload(maps: Path, requests: str) -> tuple[str, list[dict[str, Any]]]:
    """(site_id, 64 agents): recorded histories from a requests file (bench/make_requests.py), or ``random``."""
    from service.maps import load_maps_dir

    if requests == "random":
        site = next(iter(load_maps_dir(maps).values()))
        return site.site_id, _agents(site, 64, seed=1)
    doc = json.loads(Path(requests).read_text())
    return str(doc["site_id"]), list(doc["agents"])


# ----------------------------------------------------------------------------- bare onnxruntime


def bare_onnxruntime(model_path: Path, maps: Path, threads: int, seconds: float, requests: str) -> dict[str, float]:
    from service.history import resample_states
    from service.maps import load_maps_dir
    from service.model import load_model
    from service.raster import rasterize_batch

    model = load_model(model_path, intra_op_threads=threads)
    site_id, agents = workload(maps, requests)
    site = load_maps_dir(maps)[site_id]
    spec = model.spec
    agents = agents[:32]
    hists = [resample_states(a["history"], **spec.resample_kwargs()) for a in agents]
    rasters = rasterize_batch(site, hists, [(9.0, 4.0)] * 32, spec)
    states = np.stack([h.state_vector for h in hists])
    out: dict[str, float] = {}
    for b, max_runs in ((1, 2000), (32, 300)):
        r, s = np.ascontiguousarray(rasters[:b]), np.ascontiguousarray(states[:b])
        for _ in range(5):
            model.run(r, s)
        times: list[float] = []
        t_end = time.perf_counter() + seconds
        while len(times) < max_runs and time.perf_counter() < t_end:
            t0 = time.perf_counter()
            model.run(r, s)
            times.append(time.perf_counter() - t0)
        out[f"batch{b}_ms"] = statistics.median(times) * 1e3
        out[f"batch{b}_per_agent_ms"] = statistics.median(times) * 1e3 / b
    out["throughput_b32_agents_s"] = 32.0 / (out["batch32_ms"] / 1e3)
    return out


# ----------------------------------------------------------------------------- client (separate process)


class RawClient:
    """A minimal keep-alive HTTP/1.1 client on one socket (TCP_NODELAY): the request bytes are built once.

    It measures the service rather than the client library: httpx spends ~1 ms of Python per request
    building and parsing on this machine, which a dispatch system written in another language does not
    pay. Reads the status line and ``content-length`` (the service always sends one) and returns the body.
    """

    def __init__(self, host: str, port: int) -> None:
        self.host = host
        self.sock = socket.create_connection((host, port), timeout=30.0)
        self.sock.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
        self.buf = b""

    @classmethod
    def for_url(cls, url: str) -> "RawClient":
        """A client of ``http://host:port``."""
        host, port = url.removeprefix("http://").split(":")
        return cls(host, int(port))

    def request_bytes(self, path: str, body: bytes) -> bytes:
        head = (f"POST {path} HTTP/1.1\r\nHost: {self.host}\r\nContent-Type: application/json\r\n"
                f"Content-Length: {len(body)}\r\n\r\n")
        return head.encode("ascii") + body

    def send(self, raw: bytes) -> tuple[int, bytes]:
        self.sock.sendall(raw)
        while b"\r\n\r\n" not in self.buf:
            chunk = self.sock.recv(1 << 16)
            if not chunk:
                raise ConnectionError("server closed the connection")
            self.buf += chunk
        head, _, rest = self.buf.partition(b"\r\n\r\n")
        lines = head.split(b"\r\n")
        status = int(lines[0].split(b" ", 2)[1])
        length = next(int(v) for k, _, v in (ln.partition(b":") for ln in lines[1:]) if k.strip().lower() == b"content-length")
        while len(rest) < length:
            chunk = self.sock.recv(1 << 16)
            if not chunk:
                raise ConnectionError("server closed the connection mid-body")
            rest += chunk
        self.buf = rest[length:]
        return status, rest[:length]

    def close(self) -> None:
        self.sock.close()


def stat_cpu_s(stat: Path) -> float:
    """CPU seconds (user + system) from a ``/proc/<pid>/stat`` or ``/proc/<pid>/task/<tid>/stat`` file."""
    fields = stat.read_text().rsplit(")", 1)[1].split()
    return (int(fields[11]) + int(fields[12])) / os.sysconf("SC_CLK_TCK")  # utime, stime


def thread_cpu_s(pid: int) -> dict[str, float] | None:
    """CPU seconds per thread of process ``pid`` from ``/proc`` (None where there is no ``/proc``)."""
    base = Path(f"/proc/{pid}/task")
    if not base.is_dir():
        return None
    out: dict[str, float] = {}
    for task in base.iterdir():
        try:
            out[task.name] = stat_cpu_s(task / "stat")
        except (FileNotFoundError, ProcessLookupError):  # the thread ended meanwhile
            continue
    return out


def _advanced(agent: dict[str, Any], dt_s: float) -> dict[str, Any]:
    return {**agent, "history": [{**s, "t": s["t"] + dt_s} for s in agent["history"]]}


def client(url: str, maps: Path, seconds: float, connections: int, requests: str,
           advance_s: float = 0.5, server_pid: int = -1) -> dict[str, Any]:
    import httpx

    site_id, agents = workload(maps, requests)
    # 1-agent requests cycle through the agents; each cycle's histories are ``advance_s`` later than the last one's, so
    # the service sees every agent move on in time and live accuracy does its whole work (0: identical bodies)
    cycles = (3000 // len(agents) + 1) if advance_s > 0 else 1
    singles = [_body(site_id, [_advanced(a, c * advance_s)]) for c in range(cycles) for a in agents]
    b32s = [_body(site_id, agents[i:i + 32]) for i in range(0, len(agents) - 31, 32)]
    b32 = b32s[0]
    headers = {"content-type": "application/json"}
    res: dict[str, Any] = {}
    modes = {"total": 0, "drivable": 0}

    def count_modes(data: bytes) -> None:
        for pred in json.loads(data)["predictions"]:
            for m in pred["modes"]:
                modes["total"] += 1
                modes["drivable"] += bool(m["drivable"])

    def sequential(bodies: list[bytes], max_n: int) -> list[float]:
        lat: list[float] = []
        with httpx.Client(base_url=url, timeout=30.0) as c:
            for i in range(20):
                c.post("/predict", content=bodies[i % len(bodies)], headers=headers).raise_for_status()
            t_end = time.perf_counter() + seconds
            while len(lat) < max_n and time.perf_counter() < t_end:
                body = bodies[len(lat) % len(bodies)]
                t0 = time.perf_counter()
                r = c.post("/predict", content=body, headers=headers)
                lat.append(time.perf_counter() - t0)
                r.raise_for_status()
        return lat

    def sequential_raw(bodies: list[bytes], max_n: int) -> list[float]:
        c = RawClient.for_url(url)
        raws = [c.request_bytes("/predict", b) for b in bodies]
        try:
            warm = min(len(raws), len(agents))
            for raw in raws[:warm]:  # warm-up (one cycle), and the share of drivable modes in the answers
                status, data = c.send(raw)
                if status != 200:
                    raise RuntimeError(f"POST /predict answered {status}: {data[:200]!r}")
                count_modes(data)
            lat: list[float] = []
            t_end = time.perf_counter() + seconds
            while len(lat) < max_n and time.perf_counter() < t_end:
                raw = raws[(warm + len(lat)) % len(raws)]
                t0 = time.perf_counter()
                status, data = c.send(raw)
                lat.append(time.perf_counter() - t0)
                if status != 200:
                    raise RuntimeError(f"POST /predict answered {status}: {data[:200]!r}")
        finally:
            c.close()
        return lat

    def stage_sums() -> dict[str, tuple[float, float]]:
        """(sum s, count) per stage and for the server-side /predict duration, from GET /metrics."""
        from prometheus_client.parser import text_string_to_metric_families

        sums: dict[str, float] = {}
        counts: dict[str, float] = {}
        for fam in text_string_to_metric_families(httpx.get(url + "/metrics", timeout=10).text):
            if fam.name not in ("mmp_stage_duration_seconds", "mmp_http_request_duration_seconds"):
                continue
            for sample in fam.samples:
                key = sample.labels.get("stage") or sample.labels.get("route")
                if key is None:
                    continue
                if sample.name.endswith("_sum"):
                    sums[key] = sums.get(key, 0.0) + sample.value
                elif sample.name.endswith("_count"):
                    counts[key] = counts.get(key, 0.0) + sample.value
        return {k: (sums.get(k, 0.0), v) for k, v in counts.items()}

    for name, fn, bodies, max_n in (("agents1", sequential_raw, singles, 3000), ("agents32", sequential_raw, b32s, 1000),
                                    ("agents1_httpx", sequential, singles, 3000)):
        before = stage_sums()
        lat = fn(bodies, max_n)
        after = stage_sums()
        res[name] = {"n": len(lat), "p50_ms": _pct(lat, 50) * 1e3, "p95_ms": _pct(lat, 95) * 1e3, "p99_ms": _pct(lat, 99) * 1e3,
                     "server_mean_ms": {k: (after[k][0] - before.get(k, (0.0, 0.0))[0]) * 1e3
                                        / max(1.0, after[k][1] - before.get(k, (0.0, 0.0))[1])
                                        for k in after if k in STAGES}}
    res["modes"] = modes

    counts = [0] * connections
    errors = [0] * connections
    stop = time.perf_counter() + seconds

    def hammer(k: int) -> None:
        # the raw client, as for the latencies: httpx's per-request Python (building the request, reading a 32-agent
        # answer through h11) ran on the same 2 cores as the server and took CPU the service would otherwise have
        c = RawClient.for_url(url)
        raw = c.request_bytes("/predict", b32)
        try:
            while time.perf_counter() < stop and counts[k] < 100_000:
                status, _ = c.send(raw)
                if status == 200:
                    counts[k] += 32
                else:
                    errors[k] += 1
        finally:
            c.close()

    threads = [threading.Thread(target=hammer, args=(k,)) for k in range(connections)]
    server0 = thread_cpu_s(server_pid) if server_pid > 0 else None
    t0, cpu0 = time.perf_counter(), time.process_time()
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    dt, cpu = time.perf_counter() - t0, time.process_time() - cpu0
    server1 = thread_cpu_s(server_pid) if server_pid > 0 else None
    res["saturation"] = {"connections": connections, "agents_s": sum(counts) / dt, "non_200": sum(errors),
                         "client_cpu_share": cpu / dt}
    if server0 is not None and server1 is not None:
        # per server thread, the share of the phase it was on a CPU; the busiest is the batcher's, which makes every
        # onnxruntime call with one intra-op thread (how much of the time the model was kept busy)
        shares = sorted(((v - server0.get(k, 0.0)) / dt for k, v in server1.items()), reverse=True)
        res["saturation"]["server_thread_cpu_shares"] = [round(x, 3) for x in shares[:4]]
        res["saturation"]["server_cpu_share"] = round(sum(shares), 3)
    return res


# ----------------------------------------------------------------------------- driver


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--model", type=Path, default=REPO / "models" / "default.onnx")
    ap.add_argument("--maps", type=Path, default=REPO / "maps")
    ap.add_argument("--threads", type=int, default=1, help="onnxruntime intra-op threads, bare and in the service")
    ap.add_argument("--seconds", type=float, default=5.0, help="time bound of each measurement")
    ap.add_argument("--connections", type=int, default=4, help="concurrent connections at saturation")
    ap.add_argument("--advance-s", type=float, default=0.5,
                    help="1-agent workload: each cycle through the agents is this many seconds later, so the service "
                    "sees them move on (live accuracy scores them); 0 replays identical bodies")
    ap.add_argument("--server-env", action="append", default=[], metavar="MMP_X=VALUE",
                    help="extra environment of the server (repeatable), e.g. MMP_ACCURACY_ENABLED=false for an A/B run")
    ap.add_argument("--client-cpu", type=int, default=-1,
                    help="pin the client process to this CPU (default -1: not pinned)")
    ap.add_argument("--requests", default=str(DEFAULT_REQUESTS),
                    help="agents to send: a file of bench/make_requests.py (default: recorded histories on a test "
                         "site) or 'random' (random drivable pixels, random headings, straight 3 s histories)")
    ap.add_argument("--starts", type=int, default=3,
                    help="fresh server starts (default 3; the one with the median 1-agent p50 is reported): on this VM "
                         "a server process now and then runs every stage ~15 %% slower for its whole life")
    ap.add_argument("--client", help=argparse.SUPPRESS)
    ap.add_argument("--server-pid", type=int, default=-1, help=argparse.SUPPRESS)
    args = ap.parse_args()
    if args.client:
        if args.client_cpu >= 0 and hasattr(os, "sched_setaffinity"):
            os.sched_setaffinity(0, {args.client_cpu})
        print(json.dumps(client(args.client, args.maps, args.seconds, args.connections, args.requests,
                                args.advance_s, args.server_pid)))
        return 0
    if not args.model.is_file():
        print(f"error: model file not found: {args.model}", file=sys.stderr)
        return 2
    bare = bare_onnxruntime(args.model, args.maps, args.threads, args.seconds, args.requests)
    runs = []
    for start in range(args.starts):
        one = run_service(args)
        if one is None:
            return 1
        runs.append(one)
        if args.starts > 1:
            print(f"  start {start + 1}/{args.starts}: 1-agent p50 {one['agents1']['p50_ms']:.2f} ms, "
                  f"{one['saturation']['agents_s']:.0f} agents/s at saturation", flush=True)
    # The run whose 1-agent p50 is the median of the starts (the upper median for an even count) is reported whole.
    svc = sorted(runs, key=lambda r: r["agents1"]["p50_ms"])[len(runs) // 2]
    ratio = svc["saturation"]["agents_s"] / bare["throughput_b32_agents_s"]
    gap = svc["agents1"]["p50_ms"] - bare["batch1_ms"]
    print(f"model {args.model.name}, onnxruntime intra-op threads {args.threads}, {os.cpu_count()} CPUs, "
          f"client on CPU {args.client_cpu if args.client_cpu >= 0 else 'any'}, "
          f"{args.starts} server start(s), the median one reported")
    md = svc["modes"]
    print(f"workload: {args.requests if args.requests == 'random' else Path(args.requests).name}; "
          f"{md['drivable']} of {md['total']} returned modes drivable ({md['drivable'] / max(1, md['total']):.0%})")
    print(f"bare onnxruntime   batch 1: {bare['batch1_ms']:.3f} ms/agent   batch 32: {bare['batch32_per_agent_ms']:.3f} ms/agent "
          f"({bare['throughput_b32_agents_s']:.0f} agents/s)")
    for k, label in (("agents1", "1-agent "), ("agents32", "32-agent"), ("agents1_httpx", "1-agent (httpx client)")):
        r = svc[k]
        print(f"service {label} request latency  p50 {r['p50_ms']:.2f} ms  p95 {r['p95_ms']:.2f} ms  p99 {r['p99_ms']:.2f} ms"
              f"  (n={r['n']})")
    sm = svc["agents1"]["server_mean_ms"]
    print("  server side, 1-agent requests (mean ms): " + "  ".join(f"{k} {sm[k]:.3f}" for k in STAGES if k in sm))
    sat = svc["saturation"]
    print(f"service throughput at saturation ({sat['connections']} connections x 32 agents): {sat['agents_s']:.0f} agents/s"
          f" (non-200: {sat['non_200']}; the client process used {sat['client_cpu_share']:.2f} of a CPU)")
    if "server_thread_cpu_shares" in sat:
        print(f"  server threads on a CPU at saturation (share of the phase, busiest first; the first is the batcher's, "
              f"whose onnxruntime calls run on it): {', '.join(f'{x:.2f}' for x in sat['server_thread_cpu_shares'])}; "
              f"all threads {sat['server_cpu_share']:.2f} CPUs")
    print(f"throughput ratio service / bare batch-32: {ratio:.2f}  (target >= 0.8: {'met' if ratio >= 0.8 else 'NOT met'})")
    print(f"1-agent p50 - bare batch-1: {gap:.2f} ms  (target <= 2 ms: {'met' if gap <= 2.0 else 'NOT met'})")
    if args.starts > 1:
        gaps = sorted(r["agents1"]["p50_ms"] - bare["batch1_ms"] for r in runs)
        print(f"  1-agent p50 - bare batch-1 over the {args.starts} starts: " + ", ".join(f"{g:.2f}" for g in gaps) + " ms")
    return 0


def run_service(args: argparse.Namespace) -> dict[str, Any] | None:
    """Start ``python -m service`` on a free port, run the client process against it, stop it; None on failure."""
    import httpx

    port = _free_port()
    env = dict(os.environ, MMP_MODEL_PATH=str(args.model), MMP_MAPS_DIR=str(args.maps), MMP_HOST="127.0.0.1",
               MMP_PORT=str(port), MMP_ORT_INTRA_OP_THREADS=str(args.threads), MMP_ACCESS_LOG="false",
               MMP_LOG_LEVEL="warning", MMP_DRAIN_DELAY_S="0")
    for item in args.server_env:
        key, _, value = item.partition("=")
        env[key] = value
    server = subprocess.Popen([sys.executable, "-m", "service"], cwd=str(REPO), env=env)
    url = f"http://127.0.0.1:{port}"
    try:
        deadline = time.monotonic() + 120
        while True:
            if server.poll() is not None:
                print(f"error: server exited with {server.returncode}", file=sys.stderr)
                return None
            try:
                if httpx.get(url + "/health/ready", timeout=1).status_code == 200:
                    break
            except httpx.HTTPError:
                pass
            if time.monotonic() > deadline:
                print("error: server not ready after 120 s", file=sys.stderr)
                return None
            time.sleep(0.2)
        out = subprocess.run(
            [sys.executable, __file__, "--client", url, "--maps", str(args.maps), "--seconds", str(args.seconds),
             "--connections", str(args.connections), "--requests", args.requests, "--client-cpu", str(args.client_cpu),
             "--advance-s", str(args.advance_s), "--server-pid", str(server.pid)],
            check=True, capture_output=True, text=True, timeout=20 * args.seconds + 120,
        )
        result: dict[str, Any] = json.loads(out.stdout)
        return result
    finally:
        server.send_signal(signal.SIGTERM)
        try:
            server.wait(30)
        except subprocess.TimeoutExpired:
            server.kill()
            server.wait()


if __name__ == "__main__":
    raise SystemExit(main())
