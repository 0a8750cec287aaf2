"""The HTTP API in-process (httpx against the ASGI app, real onnxruntime on the fixture model, real sample map)."""

from __future__ import annotations

import json
import math
import shutil
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import numpy as np
import pytest
from prometheus_client.parser import text_string_to_metric_families
from service_helpers import (
    REPO,
    AppClient,
    body,
    fixture_probabilities,
    pattern,
    road_agent,
    road_heading,
    road_y,
    straight_history,
    write_fixture_model,
)

from service.api import create_app
from service.maps import load_site_map
from service.schemas import PredictResponse
from service.settings import Settings

JSON = {"content-type": "application/json"}


@pytest.fixture(scope="module")
def model_path(tmp_path_factory: pytest.TempPathFactory) -> Path:
    return write_fixture_model(tmp_path_factory.mktemp("api") / "fixture.onnx")


@pytest.fixture(scope="module")
def one_site_maps(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """A maps folder with only the hand-made demo site (the repo's maps/ holds several)."""
    d = tmp_path_factory.mktemp("maps")
    shutil.copy(REPO / "maps" / "demo-pit.geojson", d / "demo-pit.geojson")
    return d


@pytest.fixture(scope="module")
def client(model_path: Path, one_site_maps: Path) -> Iterator[AppClient]:
    c = AppClient(create_app(Settings(model_path=model_path, maps_dir=one_site_maps, access_log=False, warmup_runs=1)))
    yield c
    c.close()


@pytest.fixture(scope="module")
def small(model_path: Path, one_site_maps: Path) -> Iterator[AppClient]:
    """An app with tiny limits."""
    s = Settings(model_path=model_path, maps_dir=one_site_maps, access_log=False, warmup_runs=1, max_body_bytes=4096,
                 max_agents_per_request=2, max_queue_agents=4, max_history_states=10)
    c = AppClient(create_app(s))
    yield c
    c.close()


def _predict(c: AppClient, agents: list[dict[str, Any]], **kw: Any) -> Any:
    return c.post("/predict", body(agents, **kw))


def _detail(r: Any) -> list[dict[str, Any]]:
    assert r.status_code == 422, (r.status_code, r.text)
    d = r.json()["detail"]
    assert isinstance(d, list) and d
    return list(d)


# ----------------------------------------------------------------------------- happy paths


def test_predict_local(client: AppClient) -> None:
    r = _predict(client, [road_agent("haul-17", 0.0), road_agent("haul-18", 100.0, speed=5.0)])
    assert r.status_code == 200, r.text
    assert r.headers["content-type"] == "application/json"
    doc = r.json()
    PredictResponse.model_validate(doc)
    assert doc["site_id"] == "demo-pit" and doc["frame"] == "local"
    assert doc["model"]["modes"] == 3 and doc["model"]["horizon_s"] == 6.0 and doc["model"]["step_s"] == 0.5
    assert len(doc["model"]["sha256"]) == 64
    assert [p["agent_id"] for p in doc["predictions"]] == ["haul-17", "haul-18"]
    for p in doc["predictions"]:
        probs = [m["probability"] for m in p["modes"]]
        assert probs == sorted(probs, reverse=True)
        assert math.isclose(sum(probs), 1.0, abs_tol=1e-9)
        assert math.isclose(sum(m["raw_probability"] for m in p["modes"]), 1.0, abs_tol=1e-9)
        for m in p["modes"]:
            assert len(m["trajectory"]) == 12 and set(m["trajectory"][0]) == {"t", "x", "y"}
        assert p["warnings"] == []


def test_trajectory_known_answer(client: AppClient) -> None:
    """The fixture predicts speed · C[m] in the agent frame; check the decoded site-frame points and times."""
    x0 = 0.0
    agent = road_agent("a", x0, speed=6.0)
    doc = _predict(client, [agent], filter_non_drivable=False).json()
    modes = doc["predictions"][0]["modes"]
    raw = fixture_probabilities(3)
    np.testing.assert_allclose([m["raw_probability"] for m in modes], sorted(raw, reverse=True), atol=1e-3)
    straight = modes[0]  # the fixture's likeliest mode goes straight
    h = road_heading(x0)
    c = pattern(3, 12, 0.5)[0]
    want_x = x0 + 6.0 * (c[:, 0] * math.cos(h) - c[:, 1] * math.sin(h))
    want_y = road_y(x0) + 6.0 * (c[:, 0] * math.sin(h) + c[:, 1] * math.cos(h))
    got = np.array([[p["x"], p["y"]] for p in straight["trajectory"]])
    np.testing.assert_allclose(got[:, 0], want_x, atol=2e-3)
    np.testing.assert_allclose(got[:, 1], want_y, atol=2e-3)
    t_newest = agent["history"][-1]["t"]
    assert [p["t"] for p in straight["trajectory"]] == pytest.approx([t_newest + 0.5 * k for k in range(1, 13)])


def test_wgs84_matches_local(client: AppClient) -> None:
    site = load_site_map(REPO / "maps" / "demo-pit.geojson")
    local = road_agent("p", -50.0)
    lon, lat = site.projection.to_wgs84([s["x"] for s in local["history"]], [s["y"] for s in local["history"]])
    conv = site.projection.grid_convergence_rad(float(lon[-1]), float(lat[-1]))
    wgs_hist = [{"t": s["t"], "lon": float(a), "lat": float(b), "heading": s["heading"] - conv, "speed": s["speed"]}
                for s, a, b in zip(local["history"], lon, lat)]
    wgs = {"agent_id": "p", "vehicle_type": "pickup", "history": wgs_hist}
    r = _predict(client, [wgs], frame="wgs84")
    assert r.status_code == 200, r.text
    doc = r.json()
    assert doc["frame"] == "wgs84"
    r_local = _predict(client, [local]).json()
    for mw, ml in zip(doc["predictions"][0]["modes"], r_local["predictions"][0]["modes"]):
        assert set(mw["trajectory"][0]) == {"t", "lon", "lat"}
        lons = [p["lon"] for p in mw["trajectory"]]
        lats = [p["lat"] for p in mw["trajectory"]]
        x, y = site.projection.to_site(lons, lats)
        np.testing.assert_allclose(x, [p["x"] for p in ml["trajectory"]], atol=0.01)
        np.testing.assert_allclose(y, [p["y"] for p in ml["trajectory"]], atol=0.01)


def test_filter_zeroes_the_mode_through_the_berm(client: AppClient) -> None:
    berm = road_agent("berm", -225.0)
    doc = _predict(client, [berm]).json()
    modes = doc["predictions"][0]["modes"]
    blocked = [m for m in modes if not m["drivable"]]
    assert len(blocked) == 1 and blocked[0]["probability"] == 0.0
    assert blocked[0]["raw_probability"] == pytest.approx(fixture_probabilities(3)[0], abs=1e-3)  # the straight one
    free = [m for m in modes if m["drivable"]]
    assert sum(m["probability"] for m in free) == pytest.approx(1.0)
    assert modes[-1] is blocked[0] or modes[-1]["probability"] == 0.0  # sorted: the zeroed mode is last
    ratio = free[0]["raw_probability"] / free[1]["raw_probability"]
    assert free[0]["probability"] / free[1]["probability"] == pytest.approx(ratio)
    assert doc["predictions"][0]["warnings"] == []
    # With the filter off the probabilities are the raw ones, the flag still reports the check.
    off = _predict(client, [berm], filter_non_drivable=False).json()["predictions"][0]["modes"]
    assert [m["probability"] for m in off] == [m["raw_probability"] for m in off]
    assert [m["drivable"] for m in off].count(False) == 1


def test_outside_the_site_warns_and_keeps_raw(client: AppClient) -> None:
    far = {"agent_id": "far", "history": straight_history(5000.0, 5000.0, 0.0)}
    r = _predict(client, [far])
    assert r.status_code == 200
    p = r.json()["predictions"][0]
    codes = [w["code"] for w in p["warnings"]]
    assert "outside_site_bounds" in codes and "all_modes_non_drivable" in codes
    assert [m["probability"] for m in p["modes"]] == [m["raw_probability"] for m in p["modes"]]
    assert not any(m["drivable"] for m in p["modes"])


def test_short_history_and_defaults(client: AppClient) -> None:
    one = {"agent_id": "one", "history": [{"t": 5.0, "x": 0.0, "y": 0.0, "heading": 0.0, "speed": 3.0}]}
    doc = _predict(client, [one]).json()
    p = doc["predictions"][0]
    assert [w["code"] for w in p["warnings"]] == ["short_history"]
    assert p["modes"][0]["trajectory"][0]["t"] == 5.5
    # site_id may be omitted with one site loaded; frame and filter default
    r = client.post("/predict", json.dumps({"agents": [one]}).encode())
    assert r.status_code == 200 and r.json()["site_id"] == "demo-pit" and r.json()["frame"] == "local"


def test_jittery_dense_history_is_served(client: AppClient) -> None:
    """Derived accel / yaw rate from 1 ms steps are huge; the model gets them clipped to the accepted ranges."""
    hist = [{"t": 0.001 * i, "x": 0.001 * i, "y": 0.0, "heading": 0.3 * (-1) ** i, "speed": 5.0 + (-1) ** i}
            for i in range(50)]
    r = _predict(client, [{"agent_id": "j", "history": hist}])
    assert r.status_code == 200, r.text


def test_concurrent_requests_are_answered_correctly(client: AppClient) -> None:
    calls = [("POST", "/predict", {"content": body([road_agent(f"c{i}-{j}", -300.0 + 20 * i + j) for j in range(4)]),
                                   "headers": JSON}) for i in range(12)]
    rs = client.gather(calls)
    for i, r in enumerate(rs):
        assert r.status_code == 200
        preds = r.json()["predictions"]
        assert [p["agent_id"] for p in preds] == [f"c{i}-{j}" for j in range(4)]
        # each answer belongs to its own agent: the first point lies just ahead of its newest x
        for j, p in enumerate(preds):
            x0 = -300.0 + 20 * i + j
            assert x0 < p["modes"][0]["trajectory"][0]["x"] < x0 + 8.0


# ----------------------------------------------------------------------------- 422


def _state(**kw: Any) -> dict[str, Any]:
    return {"t": 0.0, "x": 0.0, "y": 0.0, "heading": 0.0, "speed": 1.0, **kw}


@pytest.mark.parametrize(
    "raw, loc, needle",
    [
        (b'{"agents":[{"agent_id":"a","history":[{"t":NaN,"x":0,"y":0,"heading":0,"speed":1}]}]}',
         ["body", "agents", 0, "history", 0, "t"], "finite"),
        (b'{"agents":[{"agent_id":"a","history":[{"t":0,"x":Infinity,"y":0,"heading":0,"speed":1}]}]}',
         ["body", "agents", 0, "history", 0, "x"], "finite"),
        (b'{"agents":[{"agent_id":"a","history":[{"t":0,"x":1e999,"y":0,"heading":0,"speed":1}]}]}',
         ["body", "agents", 0, "history", 0, "x"], "finite"),
        (b'{"agents": [', ["body"], "Invalid JSON"),
        (b'[1, 2]', ["body"], "object"),
        (b'{"agents": []}', ["body", "agents"], "at least 1"),
        (b'{"agents":[{"agent_id":"a","vehicle_type":"bulldozer","history":[{"t":0,"x":0,"y":0,"heading":0,"speed":1}]}]}',
         ["body", "agents", 0, "vehicle_type"], "bulldozer"),
        (b'{"agents":[{"agent_id":"a","history":[{"t":0,"x":"1.5","y":0,"heading":0,"speed":1}]}]}',
         ["body", "agents", 0, "history", 0, "x"], "number"),
        (b'{"agents":[{"agent_id":"a","history":[{"t":0,"x":0,"y":0,"heading":0,"speed":-2}]}]}',
         ["body", "agents", 0, "history", 0, "speed"], "-2"),
        (b'{"agents":[{"agent_id":"a","history":[{"t":0,"x":2e6,"y":0,"heading":0,"speed":1}]}]}',
         ["body", "agents", 0, "history", 0, "x"], "1000000"),
        (b'{"agents":[{"agent_id":"a","history":[{"t":0,"x":0,"y":0,"heading":0,"speed":1,"yaw_rate":50}]}]}',
         ["body", "agents", 0, "history", 0, "yaw_rate"], "50"),
        (b'{"agents":[{"agent_id":"a","length_m":0,"history":[{"t":0,"x":0,"y":0,"heading":0,"speed":1}]}]}',
         ["body", "agents", 0, "length_m"], "greater than 0"),
        (b'{"frame":"utm","agents":[{"agent_id":"a","history":[{"t":0,"x":0,"y":0,"heading":0,"speed":1}]}]}',
         ["body", "frame"], "local"),
        (b'{"agents":[{"agent_id":"a","history":[{"t":0,"x":0,"y":0,"heading":0,"speed":1}]}],"filter":false}',
         ["body", "filter"], "Extra"),
        (b'{"agents":[{"agent_id":"a","history":[{"t":0,"x":0,"y":0,"heading":0,"speed":1}]}],"filter_non_drivable":1}',
         ["body", "filter_non_drivable"], "boolean"),
    ],
)
def test_schema_errors(client: AppClient, raw: bytes, loc: list[Any], needle: str) -> None:
    d = _detail(client.post("/predict", raw))
    assert d[0]["loc"] == loc, d
    assert needle in d[0]["msg"], d
    json.dumps(d, allow_nan=False)  # NaN inputs are echoed as strings, never as invalid JSON


def test_meaning_errors(client: AppClient) -> None:
    h = straight_history(0.0, 0.0, 0.0)
    unsorted = [dict(s) for s in h]
    unsorted[3]["t"], unsorted[2]["t"] = unsorted[2]["t"], unsorted[3]["t"]
    dup = [dict(s) for s in h]
    dup[4]["t"] = dup[3]["t"]
    gap = [dict(s) for s in h]
    gap[5]["t"] = gap[4]["t"] + 30.0
    agents = [{"agent_id": "u", "history": unsorted}, {"agent_id": "d", "history": dup}, {"agent_id": "g", "history": gap}]
    d = _detail(_predict(client, agents))
    assert d[0]["loc"] == ["body", "agents", 0, "history", 3, "t"] and "strictly increase" in d[0]["msg"]
    assert str(unsorted[3]["t"]) in d[0]["msg"]  # echoes the bad value
    assert d[1]["loc"] == ["body", "agents", 1, "history", 4, "t"]
    assert d[2]["loc"] == ["body", "agents", 2, "history", 5, "t"] and "gap" in d[2]["msg"]


def test_frame_pairs_and_duplicates(client: AppClient) -> None:
    no_y = [_state(), {"t": 0.5, "x": 1.0, "heading": 0.0, "speed": 1.0}]
    lonlat_in_local = [_state(lon=117.7, lat=29.0)]
    agents = [{"agent_id": "a", "history": no_y}, {"agent_id": "a", "history": lonlat_in_local}]
    d = _detail(_predict(client, agents))
    locs = [e["loc"] for e in d]
    assert ["body", "agents", 0, "history", 1, "y"] in locs
    assert ["body", "agents", 1, "agent_id"] in locs
    assert ["body", "agents", 1, "history", 0, "lon"] in locs
    dup = next(e for e in d if e["loc"][-1] == "agent_id")
    assert "duplicate" in dup["msg"] and "'a'" in dup["msg"]
    # wgs84 needs lon/lat
    d = _detail(_predict(client, [{"agent_id": "w", "history": [_state()]}], frame="wgs84"))
    assert {tuple(e["loc"]) for e in d} >= {("body", "agents", 0, "history", 0, "lon"),
                                             ("body", "agents", 0, "history", 0, "lat")}
    # out-of-range latitude is a schema error
    bad = [{"t": 0.0, "lon": 117.7, "lat": 95.0, "heading": 0.0, "speed": 1.0}]
    d = _detail(_predict(client, [{"agent_id": "w", "history": bad}], frame="wgs84"))
    assert d[0]["loc"] == ["body", "agents", 0, "history", 0, "lat"]


def test_history_length_limit(small: AppClient) -> None:
    hist = [_state(t=0.1 * i, x=0.1 * i) for i in range(11)]
    d = _detail(small.post("/predict", body([{"agent_id": "a", "history": hist}])))
    assert d[0]["loc"] == ["body", "agents", 0, "history"] and "at most 10" in d[0]["msg"]


# ----------------------------------------------------------------------------- other codes


def test_unknown_site_404(client: AppClient) -> None:
    r = _predict(client, [road_agent("a", 0.0)], site_id="other-pit")
    assert r.status_code == 404
    d = r.json()
    assert d["loaded_sites"] == ["demo-pit"] and "other-pit" in d["detail"] and "demo-pit" in d["detail"]
    assert d["request_id"] == r.headers["x-request-id"]


def test_413_body_and_agents(small: AppClient) -> None:
    big = body([road_agent(f"a{i}", 0.0) for i in range(6)])
    assert len(big) > 4096
    r = small.post("/predict", big)
    assert r.status_code == 413 and "4096" in r.json()["detail"]

    async def chunks() -> Any:  # no Content-Length: counted while streaming
        for i in range(0, len(big), 1000):
            yield big[i:i + 1000]

    r = small.request("POST", "/predict", content=chunks(), headers=JSON)
    assert r.status_code == 413
    r = small.post("/predict", body([road_agent(f"a{i}", 0.0, n=2) for i in range(3)]))
    assert r.status_code == 413 and "at most 2" in r.json()["detail"]


def test_415(client: AppClient) -> None:
    raw = body([road_agent("a", 0.0)])
    assert client.post("/predict", raw, content_type="text/plain").status_code == 415
    assert client.request("POST", "/predict", content=raw).status_code == 415
    assert client.post("/predict", raw, content_type="application/json; charset=utf-8").status_code == 200


def test_503_not_ready_and_queue_full(small: AppClient) -> None:
    st = small.app.state.mmp
    pred = st.predictor
    raw = body([road_agent("a", 0.0)])
    pred.state = "warming_up"
    try:
        r = small.post("/predict", raw)
        assert r.status_code == 503 and r.json()["reason"] == "not_ready" and r.headers["retry-after"] == "1"
        assert small.get("/health/ready").status_code == 503
        assert small.get("/health/live").status_code == 200
    finally:
        pred.state = "ready"
    ticket = pred.batcher.admit(4)  # fill the queue
    try:
        r = small.post("/predict", raw)
        assert r.status_code == 503 and r.json()["reason"] == "queue_full" and "retry-after" in r.headers
        assert small.get("/metrics").status_code == 200  # probes and metrics are never shed
        assert small.get("/health/ready").status_code == 200
    finally:
        pred.batcher.release(ticket)
    assert small.post("/predict", raw).status_code == 200
    m = small.get("/metrics").text
    assert 'mmp_shed_requests_total{reason="queue_full"} 1' in m
    assert 'mmp_shed_requests_total{reason="not_ready"} 1' in m


def test_draining_readiness(model_path: Path) -> None:
    c = AppClient(create_app(Settings(model_path=model_path, maps_dir=REPO / "maps", access_log=False, warmup_runs=0)))
    try:
        assert c.get("/health/ready").json() == {"status": "ready", "reason": None, "streams": "rebuilding"}
        c.app.state.mmp.begin_drain()
        r = c.get("/health/ready")
        assert r.status_code == 503 and r.json()["reason"] == "draining"
        assert c.post("/predict", body([road_agent("a", 0.0)])).status_code == 200  # still served while draining
    finally:
        c.close()


# ----------------------------------------------------------------------------- other endpoints


def test_model_and_sites(client: AppClient) -> None:
    m = client.get("/v1/model").json()
    assert m["name"] == "fixture-cv" and len(m["sha256"]) == 64 and m["evaluation"] == {"minADE_3": 9.99}
    assert m["raster_spec"]["size_px"] == 32 and m["runtime"]["intra_op_threads"] == 1
    sites = client.get("/v1/sites").json()["sites"]
    assert [s["id"] for s in sites] == ["demo-pit"]
    s = sites[0]
    assert s["origin"] == {"lon": 117.705, "lat": 29.005} and s["drive_side"] == "right" and len(s["bounds_m"]) == 4


def test_repo_maps_several_sites_need_site_id(model_path: Path) -> None:
    c = AppClient(create_app(Settings(model_path=model_path, maps_dir=REPO / "maps", access_log=False, warmup_runs=1)))
    try:
        ids = [s["id"] for s in c.get("/v1/sites").json()["sites"]]
        assert ids == ["demo-pit", "pit-000-001", "pit-000-015"]
        r = c.post("/predict", json.dumps({"agents": [road_agent("a", 0.0)]}).encode())
        assert r.status_code == 422 and "site_id" in json.dumps(r.json())
        assert c.post("/predict", body([road_agent("a", 0.0)])).status_code == 200
    finally:
        c.close()


def test_render_png(client: AppClient) -> None:
    r = client.post("/v1/render", body([road_agent("berm", -225.0)]))
    assert r.status_code == 200 and r.headers["content-type"] == "image/png"
    assert r.content[:8] == b"\x89PNG\r\n\x1a\n"
    import cv2

    img = cv2.imdecode(np.frombuffer(r.content, np.uint8), cv2.IMREAD_COLOR)
    assert img.shape == (128, 128 + 240, 3)  # the raster 4x, then the legend panel
    d = _detail(client.post("/v1/render", body([road_agent("a", 0.0), road_agent("b", 10.0)])))
    assert d[0]["loc"] == ["body", "agents"]


def test_request_id(client: AppClient) -> None:
    r = client.get("/health/live", headers={"x-request-id": "dispatch-42.7"})
    assert r.headers["x-request-id"] == "dispatch-42.7"
    generated = client.get("/health/live").headers["x-request-id"]
    assert len(generated) == 32
    bad = client.get("/health/live", headers={"x-request-id": "bad id\twith spaces"}).headers["x-request-id"]
    assert bad != "bad id\twith spaces" and len(bad) == 32


def test_metrics(client: AppClient) -> None:
    _predict(client, [road_agent("metrics-agent-7", 0.0)])
    client.get("/nope")
    text = client.get("/metrics").text
    for name in ("mmp_http_requests_total", "mmp_http_request_duration_seconds_bucket", "mmp_stage_duration_seconds_bucket",
                 "mmp_inference_batch_agents_bucket", "mmp_request_agents_bucket", "mmp_queue_depth_agents",
                 "mmp_shed_requests_total", "mmp_filter_modes_zeroed_total", "mmp_model_info", "mmp_ready 1"):
        assert name in text, name
    for stage in ("validate", "rasterize", "queue", "infer", "filter", "serialize"):
        assert f'mmp_stage_duration_seconds_count{{stage="{stage}"}}' in text
    assert 'le="0.001"' in text and 'le="0.005"' in text and 'le="0.0015"' in text
    requests = next(f for f in text_string_to_metric_families(text) if f.name == "mmp_http_requests")
    assert {"route": "/predict", "method": "POST", "status": "200"} in [s.labels for s in requests.samples]
    assert 'route="<unmatched>"' in text and "/nope" not in text
    assert "metrics-agent-7" not in text
    # every sample line parses as "name{labels} value"
    for line in text.splitlines():
        if line and not line.startswith("#"):
            float(line.rsplit(" ", 1)[1])


def test_openapi_declares_everything(client: AppClient) -> None:
    doc = client.get("/openapi.json").json()
    op = doc["paths"]["/predict"]["post"]
    assert {"200", "404", "413", "415", "422", "503"} <= set(op["responses"])
    assert "Retry-After" in op["responses"]["503"]["headers"]
    content = op["requestBody"]["content"]["application/json"]
    assert content["schema"] == {"$ref": "#/components/schemas/PredictRequest"}
    assert set(content["examples"]) == {"local", "wgs84"}
    comps = doc["components"]["schemas"]
    assert {"PredictRequest", "Agent", "State", "PredictResponse", "ValidationErrorResponse", "ErrorResponse"} <= set(comps)
    for name in ("State", "Agent", "PredictRequest", "Mode", "LocalPoint"):
        for field, spec in comps[name]["properties"].items():
            assert spec.get("description"), f"{name}.{field} has no description"
    assert "metres" in comps["State"]["properties"]["x"]["description"]
    assert {"200", "404", "413", "415", "422", "503"} <= set(doc["paths"]["/v1/render"]["post"]["responses"])
    assert "503" in doc["paths"]["/health/ready"]["get"]["responses"]
    assert any(p["name"] == "X-Request-ID" for p in op["parameters"])
    assert client.get("/docs").status_code == 200
