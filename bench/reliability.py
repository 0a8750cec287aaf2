"""Reliability bench (not a test): bounded loopback load, then SIGTERM during load, against ``python -m service``.

    python bench/reliability.py [--model models/default.onnx] [--requests 12000] [--concurrency 48]
                                [--agents 4] [--queue-agents 64] [--json reports/reliability.json]

1. **Load**: a fixed number of ``POST /predict`` requests (``--agents`` agents each on the demo pit) from
   ``--concurrency`` keep-alive connections, more agents in flight than ``MMP_MAX_QUEUE_AGENTS``
   admits, so some requests are shed on purpose (503 + Retry-After; not retried). Pass: no status
   other than 200 and 503, no transport error; latency percentiles and throughput reported; resident
   memory (VmRSS of the server, sampled every 0.5 s) grows less than 5 % from the end of warm-up
   (the first 10 % of requests) to the end.
2. **Shutdown**: a fresh server under the same load gets SIGTERM after ``--shutdown-after-s``. Pass:
   ``/health/ready`` answers 503 within 0.25 s (polled every 20 ms on its own connection); every
   request the server accepted (it logs one access line per request, with the client's
   X-Request-ID) got its complete response at the client; requests still succeed during the drain;
   transport errors only for requests the server never saw (connection refused once it stopped
   listening); the process exits 0 within MMP_DRAIN_DELAY_S + MMP_GRACEFUL_TIMEOUT_S.

Uses the committed default model when it exists, else the tests' fixture model (say which in the
report). Client and server share the machine's cores: figures are for this machine, as it is loaded.
Every loop is bounded in count and time; the servers are stopped on every exit path.
"""

from __future__ import annotations

import argparse
import asyncio
import json
import math
import os
import signal
import statistics
import subprocess
import sys
import tempfile
import threading
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))
sys.path.insert(0, str(REPO / "tests"))

import httpx  # noqa: E402
from service_helpers import free_port, road_agent, write_fixture_model  # noqa: E402

JSON_CT = {"content-type": "application/json"}


def pct(values: list[float], q: float) -> float:
    if not values:
        return math.nan
    v = sorted(values)
    return v[min(len(v) - 1, max(0, math.ceil(q / 100.0 * len(v)) - 1))]


def rss_mb(pid: int) -> float:
    try:
        for line in Path(f"/proc/{pid}/status").read_text().splitlines():
            if line.startswith("VmRSS:"):
                return int(line.split()[1]) / 1024.0
    except OSError:
        pass
    return math.nan


def server_percentiles(url: str, route: str = "/predict") -> dict[str, float]:
    """p50/p90/p99 (ms, bucket upper bounds) of the server's own latency histogram for ``route`` (all statuses)."""
    text = httpx.get(url + "/metrics", timeout=5).text
    buckets: list[tuple[float, float]] = []
    for line in text.splitlines():
        if line.startswith("mmp_http_request_duration_seconds_bucket{") and f'route="{route}"' in line:
            le = line.split('le="', 1)[1].split('"', 1)[0]
            buckets.append((math.inf if le == "+Inf" else float(le), float(line.rsplit(" ", 1)[1])))
    buckets.sort()
    total = buckets[-1][1] if buckets else 0.0
    out: dict[str, float] = {"count": total}
    for q in (50, 90, 99):
        le = next((b for b, c in buckets if c >= q / 100.0 * total), math.nan)
        out[f"p{q}_le"] = round(1000 * le, 1) if math.isfinite(le) else le
    return out


def bodies(n_agents: int, variants: int = 16) -> list[bytes]:
    out = []
    for v in range(variants):
        agents = [road_agent(f"truck-{i}", -250.0 + 30.0 * ((v * n_agents + i) % 18), speed=5.0 + (i % 4)) for i in range(n_agents)]
        out.append(json.dumps({"site_id": "demo-pit", "agents": agents}).encode())
    return out


@dataclass
class Server:
    proc: subprocess.Popen[bytes]
    url: str
    log: Path
    env: dict[str, str]

    def stop(self) -> None:
        if self.proc.poll() is None:
            self.proc.send_signal(signal.SIGTERM)
            try:
                self.proc.wait(30)
            except subprocess.TimeoutExpired:
                self.proc.kill()
                self.proc.wait()


def start(model: Path, tmp: Path, name: str, **env: str) -> Server:
    port = free_port()
    e = dict(os.environ)
    settings = {"MMP_MODEL_PATH": str(model), "MMP_MAPS_DIR": str(REPO / "maps"), "MMP_HOST": "127.0.0.1",
                "MMP_PORT": str(port), "MMP_ORT_INTRA_OP_THREADS": "1", **env}
    e.update(settings)
    log = tmp / f"{name}.log"
    with open(log, "wb") as fh:
        proc = subprocess.Popen([sys.executable, "-m", "service"], cwd=str(REPO), env=e, stdout=fh, stderr=subprocess.STDOUT)
    url = f"http://127.0.0.1:{port}"
    deadline = time.monotonic() + 120
    while time.monotonic() < deadline:
        if proc.poll() is not None:
            raise RuntimeError(f"server exited {proc.returncode}: {log.read_text()[-2000:]}")
        try:
            if httpx.get(url + "/health/ready", timeout=1.0).status_code == 200:
                return Server(proc, url, log, settings)
        except httpx.HTTPError:
            pass
        time.sleep(0.1)
    proc.kill()
    raise RuntimeError("server not ready in 120 s")


@dataclass
class Outcome:
    rid: str
    t_start: float
    t_end: float
    status: int | None  # None: transport error
    error: str = ""


@dataclass
class LoadResult:
    outcomes: list[Outcome] = field(default_factory=list)
    rss: list[tuple[float, float]] = field(default_factory=list)  # (t, MB)


async def drive(url: str, payloads: list[bytes], *, concurrency: int, total: int | None, until: threading.Event | None,
                max_s: float, prefix: str, pid: int, res: LoadResult) -> None:
    """``concurrency`` workers sending back to back until ``total`` requests were sent or ``until`` is set."""
    sent = 0
    lock = asyncio.Lock()
    t_end = time.monotonic() + max_s
    limits = httpx.Limits(max_connections=concurrency, max_keepalive_connections=concurrency)
    async with httpx.AsyncClient(base_url=url, timeout=60.0, limits=limits) as client:
        async def worker() -> None:
            nonlocal sent
            while time.monotonic() < t_end and not (until is not None and until.is_set()):
                async with lock:
                    if total is not None and sent >= total:
                        return
                    n = sent
                    sent += 1
                rid = f"{prefix}-{n}"
                t0 = time.monotonic()
                try:
                    r = await client.post("/predict", content=payloads[n % len(payloads)],
                                          headers={**JSON_CT, "x-request-id": rid})
                    await r.aread()
                    ok = r.status_code != 503 or "retry-after" in r.headers
                    res.outcomes.append(Outcome(rid, t0, time.monotonic(), r.status_code, "" if ok else "503 without Retry-After"))
                except httpx.HTTPError as exc:
                    res.outcomes.append(Outcome(rid, t0, time.monotonic(), None, type(exc).__name__))
                    await asyncio.sleep(0.02)

        async def sampler() -> None:
            while time.monotonic() < t_end:
                res.rss.append((time.monotonic(), rss_mb(pid)))
                await asyncio.sleep(0.5)

        s = asyncio.create_task(sampler())
        await asyncio.gather(*(worker() for _ in range(concurrency)))
        s.cancel()


def summarize(outs: list[Outcome], wall_s: float, agents: int) -> dict[str, Any]:
    statuses: dict[str, int] = {}
    for o in outs:
        k = str(o.status) if o.status is not None else f"error:{o.error}"
        statuses[k] = statuses.get(k, 0) + 1
    ok = [o.t_end - o.t_start for o in outs if o.status == 200]
    shed = [o.t_end - o.t_start for o in outs if o.status == 503]
    return {
        "requests": len(outs), "statuses": statuses, "wall_s": round(wall_s, 2),
        "throughput_req_s": round(len(ok) / wall_s, 1), "throughput_agents_s": round(len(ok) * agents / wall_s, 1),
        "latency_ms_200": {f"p{q}": round(1000 * pct(ok, q), 2) for q in (50, 90, 95, 99, 99.9)} | {
            "max": round(1000 * max(ok), 2) if ok else math.nan, "mean": round(1000 * statistics.fmean(ok), 2) if ok else math.nan},
        "latency_ms_503": {f"p{q}": round(1000 * pct(shed, q), 2) for q in (50, 99)},
        "shed_fraction": round(len(shed) / max(1, len(outs)), 4),
    }


def phase_load(model: Path, tmp: Path, args: argparse.Namespace, payloads: list[bytes]) -> dict[str, Any]:
    srv = start(model, tmp, "load", MMP_MAX_QUEUE_AGENTS=str(args.queue_agents), MMP_ACCESS_LOG="false",
                MMP_MAX_AGENTS_PER_REQUEST=str(min(args.queue_agents, 256)))
    try:
        res = LoadResult()
        rss0 = rss_mb(srv.proc.pid)
        t0 = time.monotonic()
        asyncio.run(drive(srv.url, payloads, concurrency=args.concurrency, total=args.requests, until=None,
                          max_s=args.max_seconds, prefix="load", pid=srv.proc.pid, res=res))
        wall = time.monotonic() - t0
        alive = srv.proc.poll() is None
        ready_after = httpx.get(srv.url + "/health/ready", timeout=5).status_code if alive else None
        server_side = server_percentiles(srv.url) if alive else {}
    finally:
        srv.stop()
    outs = sorted(res.outcomes, key=lambda o: o.t_start)
    s = summarize(outs, wall, args.agents)
    # memory: after warm-up (first 10 % of requests) vs the last quarter of the run
    warm_t = outs[len(outs) // 10].t_end if outs else t0
    after = [m for t, m in res.rss if t >= warm_t and not math.isnan(m)]
    tail = after[-max(1, len(after) // 4):]
    base = after[0] if after else math.nan
    growth = (max(tail) - base) / base if after else math.nan
    bad = {k: v for k, v in s["statuses"].items() if k not in ("200", "503")}
    s.update({
        "concurrency": args.concurrency, "agents_per_request": args.agents, "max_queue_agents": args.queue_agents,
        "agents_in_flight_max": args.concurrency * args.agents,
        "rss_mb": {"before_load": round(rss0, 1), "after_warmup": round(base, 1), "end_max": round(max(tail), 1) if tail else None,
                   "peak": round(max(after), 1) if after else None, "samples": len(res.rss)},
        "rss_growth_after_warmup": round(growth, 4),
        "server_latency_ms_histogram": server_side,
        "unexpected": bad, "server_alive_after": alive, "ready_after": ready_after,
        "pass": not bad and alive and ready_after == 200 and growth < 0.05 and s["statuses"].get("503", 0) > 0,
    })
    return s


def phase_shutdown(model: Path, tmp: Path, args: argparse.Namespace, payloads: list[bytes]) -> dict[str, Any]:
    drain_s, graceful_s = 2.0, 10
    srv = start(model, tmp, "shutdown", MMP_MAX_QUEUE_AGENTS=str(args.queue_agents), MMP_ACCESS_LOG="true",
                MMP_MAX_AGENTS_PER_REQUEST=str(min(args.queue_agents, 256)), MMP_DRAIN_DELAY_S=str(drain_s),
                MMP_GRACEFUL_TIMEOUT_S=str(graceful_s))
    stop = threading.Event()
    res = LoadResult()
    probe: dict[str, Any] = {}

    def load() -> None:
        asyncio.run(drive(srv.url, payloads, concurrency=args.concurrency, total=None, until=stop,
                          max_s=args.shutdown_after_s + drain_s + graceful_s + 10, prefix="sd", pid=srv.proc.pid, res=res))

    def poll_ready(t_sig: list[float]) -> None:
        with httpx.Client(base_url=srv.url, timeout=1.0) as c:
            while srv.proc.poll() is None and time.monotonic() < (t_sig[0] if t_sig else time.monotonic()) + 30:
                try:
                    code = c.get("/health/ready").status_code
                except httpx.HTTPError:
                    code = -1
                now = time.monotonic()
                if t_sig and "first_503_s" not in probe and code == 503:
                    probe["first_503_s"] = round(now - t_sig[0], 3)
                if t_sig and code == -1 and "refused_s" not in probe:
                    probe["refused_s"] = round(now - t_sig[0], 3)
                time.sleep(0.02)

    t_sig: list[float] = []
    th = threading.Thread(target=load)
    pr = threading.Thread(target=poll_ready, args=(t_sig,))
    try:
        th.start()
        pr.start()
        time.sleep(args.shutdown_after_s)
        t_sig.append(time.monotonic())
        srv.proc.send_signal(signal.SIGTERM)
        try:
            rc = srv.proc.wait(drain_s + graceful_s + 15)
        except subprocess.TimeoutExpired:
            rc = None
        exit_s = time.monotonic() - t_sig[0]
        time.sleep(0.3)
        stop.set()
        th.join(60)
        pr.join(10)
    finally:
        stop.set()
        srv.stop()
    # the server's view: one access line per request it accepted (written after the response was sent)
    served: dict[str, int] = {}
    for line in srv.log.read_text(errors="replace").splitlines():
        try:
            doc = json.loads(line)
        except ValueError:
            continue
        if doc.get("msg") == "request" and doc.get("route") == "/predict":
            served[doc["request_id"]] = int(doc["status"])
    outs = res.outcomes
    client = {o.rid: o for o in outs}
    lost = [rid for rid in served if rid not in client or client[rid].status != served[rid]]
    errors = [o for o in outs if o.status is None]
    errors_seen_by_server = [o.rid for o in errors if o.rid in served]
    after = [o for o in outs if o.t_start >= t_sig[0]]
    ok_after = sum(1 for o in after if o.status == 200)
    last_ok = max((o.t_end for o in outs if o.status == 200), default=t_sig[0]) - t_sig[0]
    bad = sorted({str(o.status) for o in outs if o.status not in (200, 503, None)})
    s = summarize(outs, args.shutdown_after_s + exit_s, args.agents)
    s.update({
        "drain_delay_s": drain_s, "graceful_timeout_s": graceful_s, "sigterm_after_s": args.shutdown_after_s,
        "readiness_503_after_s": probe.get("first_503_s"), "listener_closed_after_s": probe.get("refused_s"),
        "exit_code": rc, "exit_after_s": round(exit_s, 3),
        "accepted_by_server": len(served), "accepted_without_complete_response": len(lost),
        "requests_started_after_sigterm": len(after), "served_200_after_sigterm": ok_after,
        "last_200_after_sigterm_s": round(last_ok, 3),
        "transport_errors": len(errors), "transport_errors_for_accepted_requests": len(errors_seen_by_server),
        "transport_error_kinds": sorted({o.error for o in errors}), "unexpected_statuses": bad,
    })
    s["pass"] = bool(
        rc == 0 and exit_s <= drain_s + graceful_s + 1.0 and probe.get("first_503_s") is not None
        and probe["first_503_s"] <= 0.25 and not lost and not errors_seen_by_server and not bad and ok_after > 0
    )
    return s


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0] if __doc__ else None)
    ap.add_argument("--model", type=Path, default=REPO / "models" / "default.onnx")
    ap.add_argument("--requests", type=int, default=12000)
    ap.add_argument("--concurrency", type=int, default=48)
    ap.add_argument("--agents", type=int, default=4)
    ap.add_argument("--queue-agents", type=int, default=64)
    ap.add_argument("--max-seconds", type=float, default=420.0, help="hard cap on the load phase")
    ap.add_argument("--shutdown-after-s", type=float, default=6.0)
    ap.add_argument("--skip-load", action="store_true")
    ap.add_argument("--json", type=Path, default=None, help="also write the figures here")
    args = ap.parse_args()
    tmp = Path(tempfile.mkdtemp(prefix="mmp-rel-"))
    model = args.model
    model_note = str(model.relative_to(REPO) if model.is_relative_to(REPO) else model)
    if not model.is_file():
        model = write_fixture_model(tmp / "fixture.onnx")
        model_note = "tests fixture model (models/default.onnx not present)"
    payloads = bodies(args.agents)
    report: dict[str, Any] = {"model": model_note, "cpus": os.cpu_count(), "load_average_at_start": os.getloadavg()}
    if not args.skip_load:
        print(f"== load: {args.requests} requests x {args.agents} agents, {args.concurrency} connections, "
              f"queue limit {args.queue_agents} agents ({model_note})", flush=True)
        report["load"] = phase_load(model, tmp, args, payloads)
        print(json.dumps(report["load"], indent=1), flush=True)
    print(f"== shutdown: SIGTERM after {args.shutdown_after_s} s of load", flush=True)
    report["shutdown"] = phase_shutdown(model, tmp, args, payloads)
    print(json.dumps(report["shutdown"], indent=1), flush=True)
    report["load_average_at_end"] = os.getloadavg()
    if args.json:
        args.json.write_text(json.dumps(report, indent=1) + "\n")
    ok = all(report[k]["pass"] for k in ("load", "shutdown") if k in report)
    print("PASS" if ok else "FAIL")
    return 0 if ok else 1


if __name__ == "__main__":
    sys.exit(main())
