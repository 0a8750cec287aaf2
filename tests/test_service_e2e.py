"""End to end: a real ``python -m service`` (uvicorn) on a free 127.0.0.1 port, driven over HTTP.

Runs against the fixture model; the last block repeats the main checks on the committed default
model ``models/default.onnx`` (or ``$MMP_TEST_DEFAULT_MODEL``).
"""

from __future__ import annotations

import json
import math
import os
import signal
import subprocess
import threading
import time
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import httpx
import pytest
from prometheus_client.parser import text_string_to_metric_families
from service_helpers import (
    REPO,
    body,
    free_port,
    road_agent,
    start_server,
    straight_history,
    wait_ready,
    write_fixture_model,
)

from service.maps import load_site_map
from service.schemas import PredictResponse

pytestmark = pytest.mark.slow
JSON = {"content-type": "application/json"}
DEFAULT_MODEL = Path(os.environ.get("MMP_TEST_DEFAULT_MODEL", str(REPO / "models" / "default.onnx")))


class Server:
    def __init__(self, proc: subprocess.Popen[bytes], url: str, log: Path) -> None:
        self.proc, self.url, self.log = proc, url, log
        self.http = httpx.Client(base_url=url, timeout=30.0)

    def post(self, path: str, content: Any, headers: dict[str, str] | None = None) -> httpx.Response:
        return self.http.post(path, content=content, headers=headers or JSON)

    def stop(self) -> None:
        self.http.close()
        if self.proc.poll() is None:
            self.proc.send_signal(signal.SIGTERM)
            try:
                self.proc.wait(20)
            except subprocess.TimeoutExpired:
                self.proc.kill()
                self.proc.wait()


def _serve(tmp: Path, model: Path, **env: str) -> Server:
    port = free_port()
    log = tmp / "server.log"
    proc = start_server(model, REPO / "maps", port, log, **env)
    url = f"http://127.0.0.1:{port}"
    try:
        wait_ready(url, proc)
    except Exception:
        proc.kill()
        proc.wait()
        raise RuntimeError(f"server did not start; log:\n{log.read_text()[-3000:]}") from None
    return Server(proc, url, log)


@pytest.fixture(scope="module")
def server(tmp_path_factory: pytest.TempPathFactory) -> Iterator[Server]:
    tmp = tmp_path_factory.mktemp("e2e")
    model = write_fixture_model(tmp / "fixture.onnx")
    s = _serve(tmp, model, MMP_MAX_QUEUE_AGENTS="256", MMP_DRAIN_DELAY_S="1.0", MMP_GRACEFUL_TIMEOUT_S="10",
               MMP_WARMUP_RUNS="1")
    yield s
    s.stop()


def _agents(n: int, x0: float = -300.0, dx: float = 8.0) -> list[dict[str, Any]]:
    return [road_agent(f"truck-{i}", x0 + dx * (i % 70)) for i in range(n)]


def _post_into(server: Server, content: bytes, result: dict[str, int]) -> None:
    with httpx.Client(base_url=server.url, timeout=30.0) as c:
        result["code"] = c.post("/predict", content=content, headers=JSON).status_code


def test_every_endpoint(server: Server) -> None:
    h = server.http
    assert h.get("/health/live").json() == {"status": "alive"}
    assert h.get("/health/ready").json() == {"status": "ready", "reason": None, "streams": "rebuilding"}
    m = h.get("/v1/model").json()
    assert m["name"] == "fixture-cv" and len(m["sha256"]) == 64
    assert [s["id"] for s in h.get("/v1/sites").json()["sites"]] == ["demo-pit", "pit-000-001", "pit-000-015"]
    r = server.post("/predict", body([road_agent("a", 0.0)]), headers={**JSON, "x-request-id": "e2e-1"})
    assert r.status_code == 200 and r.headers["x-request-id"] == "e2e-1"
    PredictResponse.model_validate(r.json())
    png = server.post("/v1/render", body([road_agent("a", 0.0)]))
    assert png.status_code == 200 and png.content.startswith(b"\x89PNG")
    assert "/predict" in h.get("/openapi.json").json()["paths"]
    assert h.get("/docs").status_code == 200
    metrics = h.get("/metrics")
    assert metrics.headers["content-type"].startswith("text/plain") and "mmp_model_info{" in metrics.text


def test_batch_of_64(server: Server) -> None:
    def batch_metrics() -> tuple[int, int, float]:
        text = server.http.get("/metrics").text
        family = next(f for f in text_string_to_metric_families(text) if f.name == "mmp_inference_batch_agents")
        le16 = next(s.value for s in family.samples if s.name.endswith("_bucket") and float(s.labels["le"]) == 16)
        count = next(s.value for s in family.samples if s.name.endswith("_count"))
        total = next(s.value for s in family.samples if s.name.endswith("_sum"))
        return int(le16), int(count), float(total)

    le16_0, count_0, sum_0 = batch_metrics()
    agents = _agents(64)
    r = server.post("/predict", body(agents))
    assert r.status_code == 200, r.text
    preds = r.json()["predictions"]
    assert [p["agent_id"] for p in preds] == [a["agent_id"] for a in agents]
    for p in preds:
        assert len(p["modes"]) == 3 and math.isclose(sum(m["probability"] for m in p["modes"]), 1.0, abs_tol=1e-9)
    # the 64 agents went through onnxruntime in calls of at most MMP_MAX_BATCH_AGENTS (16 by default), all answered
    le16, count, total = batch_metrics()
    assert count - count_0 >= 4 and le16 - le16_0 == count - count_0 and total - sum_0 == 64


def test_wgs84(server: Server) -> None:
    site = load_site_map(REPO / "maps" / "demo-pit.geojson")
    local = road_agent("w", 100.0)
    lon, lat = site.projection.to_wgs84([s["x"] for s in local["history"]], [s["y"] for s in local["history"]])
    hist = [{"t": s["t"], "lon": float(a), "lat": float(b), "heading": s["heading"], "speed": s["speed"]}
            for s, a, b in zip(local["history"], lon, lat)]
    r = server.post("/predict", body([{"agent_id": "w", "history": hist}], frame="wgs84"))
    assert r.status_code == 200, r.text
    pt = r.json()["predictions"][0]["modes"][0]["trajectory"][-1]
    x, y = site.projection.to_site(pt["lon"], pt["lat"])
    assert 100.0 + 40.0 < float(x) < 100.0 + 56.0 and abs(float(y)) < 30.0  # ~48 m ahead along the road


def test_filter_berm(server: Server) -> None:
    modes = server.post("/predict", body([road_agent("berm", -225.0)])).json()["predictions"][0]["modes"]
    zeroed = [m for m in modes if not m["drivable"]]
    assert len(zeroed) == 1 and zeroed[0]["probability"] == 0.0 and zeroed[0]["raw_probability"] > 0.4
    assert math.isclose(sum(m["probability"] for m in modes), 1.0)


def test_error_codes(server: Server) -> None:
    assert server.post("/predict", body([road_agent("a", 0.0)], site_id="nope")).status_code == 404
    # 413 from Content-Length, before the body is read or parsed
    big = b"{" + b" " * (1536 * 1024) + b"}"
    r = server.post("/predict", big)
    assert r.status_code == 413 and "1048576" in r.json()["detail"]

    def chunks() -> Iterator[bytes]:
        for _ in range(24):
            yield b" " * (64 * 1024)

    assert server.http.post("/predict", content=chunks(), headers=JSON).status_code == 413
    r = server.post("/predict", body([road_agent(f"a{i}", 0.0, n=1) for i in range(257)]))
    assert r.status_code == 413 and "256" in r.json()["detail"]
    assert server.post("/predict", body([road_agent("a", 0.0)]), headers={"content-type": "text/csv"}).status_code == 415
    nan = b'{"agents":[{"agent_id":"a","history":[{"t":NaN,"x":0,"y":0,"heading":0,"speed":1}]}]}'
    r = server.post("/predict", nan)
    assert r.status_code == 422 and r.json()["detail"][0]["loc"] == ["body", "agents", 0, "history", 0, "t"]
    dup = body([road_agent("a", 0.0), road_agent("a", 10.0)])
    assert server.post("/predict", dup).json()["detail"][0]["loc"] == ["body", "agents", 1, "agent_id"]
    gap = straight_history(0.0, 0.0, 0.0)
    gap[-1]["t"] += 60.0
    r = server.post("/predict", body([{"agent_id": "g", "history": gap}]))
    assert r.status_code == 422 and r.json()["detail"][0]["loc"] == ["body", "agents", 0, "history", 5, "t"]
    assert server.http.get("/health/live").status_code == 200  # the server is still fine


def _admitted(c: httpx.Client) -> float:
    text = c.get("/metrics").text
    return sum(float(line.split()[-1]) for line in text.splitlines()
               if line.startswith(("mmp_preparing_agents ", "mmp_queue_depth_agents ")))


def test_503_when_the_queue_is_full(server: Server) -> None:
    """A 256-agent request fills the 256-agent queue while it is prepared: a request sent meanwhile is shed."""
    big = body(_agents(256))
    small = body([road_agent("s", 0.0)])
    with httpx.Client(base_url=server.url, timeout=30.0) as c:
        for _ in range(5):
            result: dict[str, int] = {}
            t = threading.Thread(target=_post_into, args=(server, big, result))
            t.start()
            shed = None
            while t.is_alive():
                if _admitted(c) >= 256:  # only then: a small request sent earlier could make the big one shed
                    r = c.post("/predict", content=small, headers=JSON)
                    if r.status_code == 503:
                        shed = r
                    break
            t.join()
            assert result["code"] == 200
            if shed is not None:
                assert shed.json()["reason"] == "queue_full" and shed.headers["retry-after"] == "1"
                assert 'mmp_shed_requests_total{reason="queue_full"}' in c.get("/metrics").text
                return
    pytest.fail("no request was shed while the queue was full")


def test_json_log_lines(server: Server) -> None:
    server.post("/predict", body([road_agent("logged", 0.0)]), headers={**JSON, "x-request-id": "log-check-1"})
    time.sleep(0.2)
    lines = [json.loads(line) for line in server.log.read_text().splitlines() if line.startswith("{")]
    hit = [d for d in lines if d.get("request_id") == "log-check-1"]
    assert len(hit) == 1
    d = hit[0]
    assert d["msg"] == "request" and d["route"] == "/predict" and d["status"] == 200 and d["agents"] == 1
    assert d["site_id"] == "demo-pit" and d["duration_ms"] > 0


def test_sigterm_drains_then_exits(server: Server) -> None:
    """Last: readiness turns 503 'draining', the in-flight request finishes, the process exits 0."""
    big = body(_agents(256))
    result: dict[str, int] = {}
    t = threading.Thread(target=_post_into, args=(server, big, result))
    t.start()
    time.sleep(0.05)
    server.proc.send_signal(signal.SIGTERM)
    deadline = time.monotonic() + 1.0
    ready = None
    with httpx.Client(base_url=server.url, timeout=5.0) as c:
        while time.monotonic() < deadline:
            r = c.get("/health/ready")
            if r.status_code == 503:
                ready = r.json()
                break
            time.sleep(0.02)
        assert ready == {"status": "not_ready", "reason": "draining"}
        assert c.get("/health/live").status_code == 200
    t.join(30)
    assert result.get("code") == 200
    assert server.proc.wait(20) == 0
    assert '"msg": "stopped"' in server.log.read_text()


# ----------------------------------------------------------------------------- the committed default model


@pytest.fixture(scope="module")
def default_server(tmp_path_factory: pytest.TempPathFactory) -> Iterator[Server]:
    assert DEFAULT_MODEL.is_file(), f"the shipped model {DEFAULT_MODEL} is missing"
    s = _serve(tmp_path_factory.mktemp("e2e-default"), DEFAULT_MODEL, MMP_DRAIN_DELAY_S="0")
    yield s
    s.stop()


def test_default_model_end_to_end(default_server: Server) -> None:
    s = default_server
    m = s.http.get("/v1/model").json()
    assert m["file"] == DEFAULT_MODEL.name and len(m["sha256"]) == 64
    r = s.post("/predict", body(_agents(64)))
    assert r.status_code == 200, r.text
    doc = PredictResponse.model_validate(r.json())
    assert len(doc.predictions) == 64 and doc.model.modes == m["modes"]
    for p in doc.predictions:
        assert math.isclose(sum(md.probability for md in p.modes), 1.0, abs_tol=1e-9)
        assert all(len(md.trajectory) == m["horizon_steps"] for md in p.modes)
    modes = s.post("/predict", body([road_agent("berm", -225.0)])).json()["predictions"][0]["modes"]
    assert math.isclose(sum(md["probability"] for md in modes), 1.0, abs_tol=1e-9)
    assert s.post("/v1/render", body([road_agent("berm", -225.0)])).content.startswith(b"\x89PNG")
