"""Hostile input against a real ``python -m service``: never a 5xx, every 4xx with a message, still ready afterwards.

Two parts, both bounded:

* schemathesis generates requests from the service's own ``/openapi.json`` (a fixed number of
  cases per operation, no example database, no deadline) - valid and invalid bodies, headers,
  parameters;
* a list of hand-made hostile bodies: garbage bytes, deep JSON nesting, huge numbers, NaN and
  Infinity literals, 10 000 agents, 100 000 history states, path-like site ids, wrong content types.

The server runs the fixture model with a 32 MiB body limit so the big bodies reach the parser and
the agent / history limits (a second check confirms the default 1 MiB limit answers 413 first).
"""

from __future__ import annotations

import json
import math
import os
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import httpx
import pytest
from service_helpers import REPO, free_port, road_agent, start_server, wait_ready, write_fixture_model

pytestmark = pytest.mark.slow
CASES_PER_OPERATION = {"POST /predict": 80, "POST /v1/render": 30}
OTHER_CASES = 8
JSON = {"content-type": "application/json"}
TOKEN = "hostile-test-token"


class Live:
    def __init__(self, url: str, proc: Any, log: Path) -> None:
        self.url, self.proc, self.log = url, proc, log
        self.http = httpx.Client(base_url=url, timeout=60.0)


@pytest.fixture(scope="module")
def live(tmp_path_factory: pytest.TempPathFactory) -> Iterator[Live]:
    tmp = tmp_path_factory.mktemp("hostile")
    model = write_fixture_model(tmp / "fixture.onnx")
    port = free_port()
    log = tmp / "server.log"
    proc = start_server(model, REPO / "maps", port, log, MMP_MAX_BODY_BYTES=str(32 << 20), MMP_ACCESS_LOG="false",
                        MMP_WARMUP_RUNS="1", MMP_MAX_AGENTS_PER_REQUEST="256", MMP_API_TOKEN=TOKEN)
    url = f"http://127.0.0.1:{port}"
    try:
        wait_ready(url, proc)
    except Exception:
        proc.kill()
        proc.wait()
        raise RuntimeError(f"server did not start; log:\n{log.read_text()[-3000:]}") from None
    s = Live(url, proc, log)
    yield s
    s.http.close()
    proc.terminate()
    proc.wait(30)


def _check(resp: httpx.Response, what: str) -> None:
    """No 5xx (503 only as deliberate shedding, with Retry-After); a 4xx carries a non-empty detail."""
    assert resp.status_code < 500 or (resp.status_code == 503 and "retry-after" in resp.headers), (
        f"{what}: {resp.status_code} {resp.text[:300]}")
    if 400 <= resp.status_code < 500:
        doc = resp.json()
        assert doc.get("detail"), f"{what}: {resp.status_code} without a message: {resp.text[:300]}"


def _still_healthy(live: Live) -> None:
    assert live.proc.poll() is None, "the server died"
    assert live.http.get("/health/ready").status_code == 200


def test_schemathesis_openapi(live: Live) -> None:
    schemathesis = pytest.importorskip("schemathesis")
    from hypothesis import HealthCheck, given, settings

    schema = schemathesis.openapi.from_url(live.url + "/openapi.json")
    counts: dict[str, dict[int, int]] = {}
    for result in schema.get_all_operations():
        op = result.ok()
        seen: dict[int, int] = {}
        _case_runner(op, live.url, seen, given, settings, HealthCheck)()
        counts[op.label] = seen
    print(json.dumps(counts, sort_keys=True))
    assert 200 in counts["POST /predict"] or 422 in counts["POST /predict"]
    _still_healthy(live)


def _case_runner(op: Any, url: str, seen: dict[int, int], given: Any, settings: Any, health: Any) -> Any:
    """A hypothesis test over ``op``'s generated cases (a fixed count, derandomized, no example database)."""
    label = op.label
    n = CASES_PER_OPERATION.get(label, OTHER_CASES)

    @given(case=op.as_strategy())
    @settings(max_examples=n, deadline=None, database=None, suppress_health_check=list(health), derandomize=True)
    def run(case: Any) -> None:
        headers = dict(case.headers or {})
        if label != "POST /admin/reload-maps":  # reload is tested on its own; here the calls are authorised
            headers["authorization"] = f"Bearer {TOKEN}"
        case.headers = headers
        r = case.call(base_url=url, timeout=60)
        seen[r.status_code] = seen.get(r.status_code, 0) + 1
        assert r.status_code < 500 or (r.status_code == 503 and "retry-after" in r.headers), (
            f"{label}: {r.status_code} {r.text[:300]}")
        if 400 <= r.status_code < 500:
            assert r.json().get("detail"), f"{label}: {r.status_code} without a message: {r.text[:300]}"

    return run


def _state(t: float, **kw: Any) -> dict[str, Any]:
    return {"t": t, "x": 0.0, "y": 0.0, "heading": 0.0, "speed": 5.0, **kw}


def _hostile_bodies() -> list[tuple[str, bytes, dict[str, str]]]:
    good = road_agent("a", 0.0)
    ok_doc = {"site_id": "demo-pit", "agents": [good]}
    many_agents = {"site_id": "demo-pit", "agents": [road_agent(f"a{i}", 0.0) for i in range(10_000)]}
    long_history = {"site_id": "demo-pit", "agents": [{"agent_id": "h", "history": [
        _state(1000.0 + 0.1 * i) for i in range(100_000)]}]}
    deep = 100_000
    out: list[tuple[str, bytes, dict[str, str]]] = [
        ("empty body", b"", JSON),
        ("garbage bytes", os.urandom(4096), JSON),
        ("zero bytes", b"\x00" * 1000, JSON),
        ("invalid utf-8 in a string", b'{"site_id": "\xff\xfe", "agents": []}', JSON),
        ("json null", b"null", JSON),
        ("json list", b"[]", JSON),
        ("json string", b'"predict"', JSON),
        ("json number", b"1e999999", JSON),
        ("deep list nesting", b"[" * deep + b"]" * deep, JSON),
        ("deep object nesting", b'{"a":' * 20_000 + b"1" + b"}" * 20_000, JSON),
        ("deep nesting in a field", json.dumps({"site_id": "demo-pit", "agents": [{**good, "history": [
            json.loads("[" * 500 + "]" * 500)]}]}).encode(), JSON),
        ("huge float", json.dumps({**ok_doc}).encode().replace(b'"speed": 8.0', b'"speed": 1e400', 1), JSON),
        ("huge negative float", json.dumps(ok_doc).encode().replace(b'"heading": ', b'"heading": -1e400, "x0": ', 1), JSON),
        ("huge integer", json.dumps({"site_id": "demo-pit", "agents": [{"agent_id": "a", "history": [
            _state(10**40), _state(10**40 + 1)]}]}).encode(), JSON),
        ("huge coordinates", json.dumps({"site_id": "demo-pit", "agents": [{"agent_id": "a", "history": [
            _state(1.0, x=1e300, y=-1e300), _state(1.5, x=1e300, y=-1e300)]}]}).encode(), JSON),
        ("huge wgs84", json.dumps({"site_id": "demo-pit", "frame": "wgs84", "agents": [{"agent_id": "a", "history": [
            {"t": 1.0, "lon": 1e308, "lat": 1e308, "heading": 0.0, "speed": 1.0},
            {"t": 1.5, "lon": 1e308, "lat": 1e308, "heading": 0.0, "speed": 1.0}]}]}).encode(), JSON),
        ("NaN literal", b'{"site_id": "demo-pit", "agents": [{"agent_id": "a", "history": [{"t": 1, "x": NaN, "y": 0, '
                        b'"heading": 0, "speed": 1}]}]}', JSON),
        ("Infinity literal", b'{"site_id": "demo-pit", "agents": [{"agent_id": "a", "history": [{"t": Infinity, "x": 0, '
                             b'"y": 0, "heading": 0, "speed": 1}]}]}', JSON),
        ("-Infinity literal", b'{"site_id": "demo-pit", "agents": [{"agent_id": "a", "history": [{"t": 1, "x": 0, '
                              b'"y": 0, "heading": -Infinity, "speed": 1}]}]}', JSON),
        ("NaN as a string", json.dumps({"site_id": "demo-pit", "agents": [{"agent_id": "a", "history": [
            _state(1.0, x="NaN"), _state(1.5, x="nan")]}]}).encode(), JSON),
        ("10 000 agents", json.dumps(many_agents).encode(), JSON),
        ("100 000 history states", json.dumps(long_history).encode(), JSON),
        ("path-like site id", json.dumps({**ok_doc, "site_id": "../../../../etc/passwd"}).encode(), JSON),
        ("absolute path site id", json.dumps({**ok_doc, "site_id": "/etc/hostname"}).encode(), JSON),
        ("site id with NUL", json.dumps({**ok_doc, "site_id": "demo-pit\u0000.geojson"}).encode(), JSON),
        ("huge agent id", json.dumps({"site_id": "demo-pit", "agents": [{**good, "agent_id": "x" * 100_000}]}).encode(), JSON),
        ("duplicate keys", b'{"site_id": "demo-pit", "site_id": "other", "agents": []}', JSON),
        ("unknown fields", json.dumps({**ok_doc, "extra": {"a": [1, 2, 3]}}).encode(), JSON),
        ("wrong types", json.dumps({"site_id": 12, "agents": {"a": 1}, "frame": ["x"]}).encode(), JSON),
        ("text/plain", json.dumps(ok_doc).encode(), {"content-type": "text/plain"}),
        ("form", b"site_id=demo-pit&agents=1", {"content-type": "application/x-www-form-urlencoded"}),
        ("multipart", b"--x\r\nContent-Disposition: form-data; name=a\r\n\r\n1\r\n--x--\r\n",
         {"content-type": "multipart/form-data; boundary=x"}),
        ("xml", b"<predict/>", {"content-type": "application/xml"}),
        ("no content type", json.dumps(ok_doc).encode(), {}),
        ("garbage content type", json.dumps(ok_doc).encode(), {"content-type": "\x7f;;;=="}),
        ("json charset latin-1", json.dumps({**ok_doc, "site_id": "d\u00e9mo"}).encode("latin-1"),
         {"content-type": "application/json; charset=latin-1"}),
    ]
    return out


def test_hostile_bodies(live: Live) -> None:
    auth = {"authorization": f"Bearer {TOKEN}"}
    statuses: dict[str, int] = {}
    for what, content, headers in _hostile_bodies():
        for path in ("/predict", "/v1/render"):
            r = live.http.post(path, content=content, headers={**headers, **auth})
            if what == "garbage content type" and r.status_code == 400:
                # DEL (0x7f) is not allowed in a header value (RFC 9110 field-vchar): uvicorn's C parser (httptools)
                # refuses the message itself before the app sees it; the pure-Python h11 passes it on (then 415).
                assert r.text == "Invalid HTTP request received.", r.text
            else:
                _check(r, f"{what} -> {path}")
            statuses[f"{what} {path}"] = r.status_code
    # the refusals say what was wrong
    assert statuses["10 000 agents /predict"] == 413
    assert statuses["100 000 history states /predict"] == 422
    assert statuses["path-like site id /predict"] == 404
    assert statuses["text/plain /predict"] == 415 and statuses["no content type /predict"] == 415
    for what in ("NaN literal", "Infinity literal", "-Infinity literal", "huge float", "garbage bytes",
                 "deep list nesting", "deep object nesting"):
        assert statuses[f"{what} /predict"] == 422, (what, statuses[f"{what} /predict"])
    # other methods and paths
    for method, path in (("GET", "/predict"), ("PUT", "/predict"), ("DELETE", "/v1/sites"), ("GET", "/../../etc/passwd"),
                         ("GET", "/v1/sites/..%2f..%2fetc%2fpasswd"), ("POST", "/health/ready")):
        r = live.http.request(method, path, headers=auth)
        _check(r, f"{method} {path}")
        assert r.status_code in (404, 405), (method, path, r.status_code)
    _still_healthy(live)
    ok = live.http.post("/predict", content=json.dumps({"site_id": "demo-pit", "agents": [road_agent("a", 0.0)]}),
                        headers={**JSON, **auth})
    assert ok.status_code == 200
    assert all(math.isfinite(m["probability"]) for m in ok.json()["predictions"][0]["modes"])


def test_default_body_limit_refuses_first(tmp_path: Path) -> None:
    """With the default 1 MiB limit the 10 000-agent body is refused from Content-Length, before parsing."""
    from service_helpers import AppClient

    from service.api import create_app
    from service.settings import Settings

    model = write_fixture_model(tmp_path / "m.onnx")
    client = AppClient(create_app(Settings(model_path=model, maps_dir=REPO / "maps", warmup_runs=0)))
    try:
        big = json.dumps({"site_id": "demo-pit", "agents": [road_agent(f"a{i}", 0.0) for i in range(10_000)]}).encode()
        r = client.post("/predict", big)
        assert r.status_code == 413 and "MMP_MAX_BODY_BYTES" in r.json()["detail"]
    finally:
        client.close()
