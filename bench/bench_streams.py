"""Benchmark of the streaming path against /predict on the same vehicles (not a test).

    python bench/bench_streams.py [--vehicles 20] [--n 200]

Starts ``python -m service`` on the shipped model and maps, streams the recorded histories of
``bench/requests/pit-000-001.json`` (the first ``--vehicles`` of them: 10 Hz, 2.5 s) into
``POST /v1/sites/pit-000-001/observations``, then alternates ``GET /v1/sites/pit-000-001/predictions`` (every
streamed vehicle, from the buffer) with ``POST /predict`` carrying the same vehicles' buffered histories (what a
client keeping its own history would send), ``--n`` of each. Prints the p50 per vehicle of both and their ratio;
the target is streaming within 20 % of /predict.
"""

from __future__ import annotations

import argparse
import json
import os
import signal
import statistics
import subprocess
import sys
import time
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))
sys.path.insert(0, str(REPO / "bench"))

from bench_service import DEFAULT_REQUESTS, _free_port, workload  # noqa: E402


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--vehicles", type=int, default=20)
    ap.add_argument("--n", type=int, default=200)
    args = ap.parse_args()
    import httpx

    site_id, agents = workload(REPO / "maps", str(DEFAULT_REQUESTS))
    agents = agents[: args.vehicles]
    port = _free_port()
    env = dict(os.environ, MMP_MODEL_PATH=str(REPO / "models" / "default.onnx"), MMP_MAPS_DIR=str(REPO / "maps"),
               MMP_HOST="127.0.0.1", MMP_PORT=str(port), MMP_ORT_INTRA_OP_THREADS="1", MMP_ACCESS_LOG="false",
               MMP_LOG_LEVEL="warning", MMP_DRAIN_DELAY_S="0", MMP_STREAM_TTL_S="3600")
    server = subprocess.Popen([sys.executable, "-m", "service"], cwd=str(REPO), env=env)
    url = f"http://127.0.0.1:{port}"
    try:
        deadline = time.monotonic() + 120
        while True:
            try:
                if httpx.get(url + "/health/ready", timeout=1).status_code == 200:
                    break
            except httpx.HTTPError:
                pass
            if time.monotonic() > deadline or server.poll() is not None:
                print("error: server not ready", file=sys.stderr)
                return 1
            time.sleep(0.2)
        with httpx.Client(base_url=url, timeout=30) as c:
            obs = [{"agent_id": a["agent_id"], "vehicle_type": a.get("vehicle_type"), "t": s["t"], "x": s["x"],
                    "y": s["y"], "heading": s["heading"], "speed": s["speed"]} for a in agents for s in a["history"]]
            c.post(f"/v1/sites/{site_id}/observations", json={"observations": obs}).raise_for_status()
            streamed = c.get(f"/v1/sites/{site_id}/predictions").json()["predictions"]
            assert len(streamed) == len(agents), (len(streamed), len(agents))
            # /predict with the buffered histories (the last MMP_STREAM_KEEP_S of each track: all 2.5 s here)
            body = json.dumps({"site_id": site_id, "agents": [
                {"agent_id": a["agent_id"], "vehicle_type": a.get("vehicle_type"),
                 "history": [{k: s[k] for k in ("t", "x", "y", "heading", "speed")} for s in a["history"]]}
                for a in agents]}).encode()
            headers = {"content-type": "application/json"}
            for _ in range(20):
                c.get(f"/v1/sites/{site_id}/predictions").raise_for_status()
                c.post("/predict", content=body, headers=headers).raise_for_status()
            t_stream, t_predict = [], []
            for _ in range(args.n):
                t0 = time.perf_counter()
                c.get(f"/v1/sites/{site_id}/predictions").raise_for_status()
                t1 = time.perf_counter()
                c.post("/predict", content=body, headers=headers).raise_for_status()
                t2 = time.perf_counter()
                t_stream.append(t1 - t0)
                t_predict.append(t2 - t1)
        n = len(agents)
        ps, pp = statistics.median(t_stream) * 1e3 / n, statistics.median(t_predict) * 1e3 / n
        print(f"{n} vehicles, {args.n} requests each way, httpx client, {os.cpu_count()} CPUs")
        print(f"GET  /v1/sites/{site_id}/predictions  p50 {ps * n:.2f} ms  = {ps:.3f} ms per vehicle")
        print(f"POST /predict (same histories)          p50 {pp * n:.2f} ms  = {pp:.3f} ms per vehicle")
        ratio = ps / pp
        print(f"streaming / predict per vehicle: {ratio:.2f}  (target <= 1.20: {'met' if ratio <= 1.2 else 'NOT met'})")
        return 0
    finally:
        server.send_signal(signal.SIGTERM)
        try:
            server.wait(30)
        except subprocess.TimeoutExpired:
            server.kill()


if __name__ == "__main__":
    raise SystemExit(main())
