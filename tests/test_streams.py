"""Streamed positions (service/streams.py): the track buffer's rules, and the endpoints end to end.

The streaming-equivalence test runs a real uvicorn process on the shipped model: a simulated vehicle's track is
streamed at 1 Hz (one POST per second), and ``GET /v1/sites/{site_id}/predictions`` must answer what ``/predict``
answers for the same states as a history.
"""

from __future__ import annotations

import json
import math
from pathlib import Path
from typing import Any

import httpx
import numpy as np
import pytest
from service_helpers import REPO, demo_maps_dir, fixture_app, free_port, road_heading, road_y, start_server, wait_ready

from service.maps import load_maps_dir
from service.schemas import ObservationsRequest
from service.streams import StreamBuffer, StreamConfig, Track, observation_columns

T0 = 1_765_600_000.0


def _cols(rows: list[dict[str, Any]], site: Any, frame: str = "local") -> dict[str, Any]:
    return observation_columns(ObservationsRequest.model_validate({"frame": frame, "observations": rows}), site)


@pytest.fixture(scope="module")
def demo_site() -> Any:
    return load_maps_dir(REPO / "maps")["demo-pit"]


def test_order_duplicates_window_and_counts(demo_site: Any) -> None:
    buf = StreamBuffer(StreamConfig(keep_s=5.0, max_points=64, ttl_s=10.0, max_vehicles=10), clock=lambda: 0.0)
    rows = [{"agent_id": "a", "t": T0 + k, "x": 2.0 * k, "y": 0.0, "speed": 2.0} for k in (0, 2, 1, 3)]
    c = buf.add("demo-pit", _cols(rows, demo_site))
    assert c == {"accepted": 4, "duplicates": 0, "out_of_order": 1, "too_old": 0}
    c = buf.add("demo-pit", _cols([{"agent_id": "a", "t": T0 + 2, "x": 99.0, "y": 9.0},  # duplicate time: dropped
                                   {"agent_id": "a", "t": T0 + 9, "x": 18.0, "y": 0.0},
                                   {"agent_id": "a", "t": T0 + 3.5, "x": 7.0, "y": 0.0},  # in the window, late
                                   {"agent_id": "a", "t": T0 + 1, "x": 2.0, "y": 0.0}], demo_site))
    # newest 9 s: the window keeps t >= 4 s, so 3.5 s and the old 0-3 s states fall out
    assert c == {"accepted": 1, "duplicates": 2, "out_of_order": 0, "too_old": 1}
    (_, tr), = buf.live("demo-pit")
    assert list(tr.t - T0) == [9.0]
    c = buf.add("demo-pit", _cols([{"agent_id": "a", "t": T0 + 6, "x": 12.0, "y": 0.0}], demo_site))
    assert c == {"accepted": 1, "duplicates": 0, "out_of_order": 1, "too_old": 0}
    assert list(buf.live("demo-pit")[0][1].t - T0) == [6.0, 9.0]


def test_ttl_and_vehicle_cap(demo_site: Any) -> None:
    now = [0.0]
    buf = StreamBuffer(StreamConfig(ttl_s=10.0, max_vehicles=3), clock=lambda: now[0])
    for k, agent in enumerate("abcd"):
        now[0] = float(k)
        buf.add("demo-pit", _cols([{"agent_id": agent, "t": T0, "x": 0.0, "y": 0.0}], demo_site))
    assert [a for a, _ in buf.live("demo-pit")] == ["b", "c", "d"]  # 'a', the least recently updated, made room
    now[0] = 11.5  # b updated at 1 s, c at 2 s, d at 3 s
    assert [a for a, _ in buf.live("demo-pit")] == ["c", "d"]
    assert buf.vehicles == 2 and buf.nbytes == 2 * (400 + 48)


def test_heading_and_speed_are_derived_when_absent() -> None:
    tr = Track()
    tr.t = T0 + np.arange(5.0)
    tr.x = np.array([0.0, 3.0, 6.0, 6.2, 6.2])  # east at 3 m/s, then stops (0.2 m: GNSS noise, no course)
    tr.y = np.array([0.0, 0.0, 0.0, 0.0, 0.0])
    tr.heading = np.full(5, np.nan)
    tr.speed = np.array([np.nan, np.nan, 3.1, np.nan, np.nan])
    states = tr.history(max_gap_s=2.0)
    assert [s.heading for s in states] == pytest.approx([0.0] * 5)
    assert [s.speed for s in states] == pytest.approx([3.0, 3.0, 3.1, 0.2, 0.0])
    tr.t = np.array([T0, T0 + 1, T0 + 4, T0 + 5])  # a 3 s gap: only the newest run is a history
    tr.x, tr.y = np.array([0.0, 0.0, 0.0, 0.0]), np.array([0.0, 2.0, 4.0, 6.0])
    tr.heading, tr.speed = np.full(4, np.nan), np.full(4, np.nan)
    states = tr.history(max_gap_s=2.0)
    assert [s.t for s in states] == [T0 + 4, T0 + 5] and states[0].heading == pytest.approx(math.pi / 2)


def test_wgs84_updates_are_projected_like_predict(demo_site: Any) -> None:
    lon, lat = demo_site.projection.to_wgs84(np.array([-100.0]), np.array([5.0]))
    cols = _cols([{"agent_id": "a", "t": T0, "lon": float(lon[0]), "lat": float(lat[0]), "heading": 0.5}], demo_site,
                 "wgs84")
    x, y, conv = demo_site.projection.to_site_with_convergence(lon, lat)
    assert cols["x"][0] == pytest.approx(-100.0, abs=1e-6) and cols["y"][0] == pytest.approx(5.0, abs=1e-6)
    assert cols["heading"][0] == pytest.approx(0.5 + conv[0])


def _fix(agent_id: str, t: float, x: float, speed: float, vehicle_type: str = "dump_truck") -> dict[str, Any]:
    return {"agent_id": agent_id, "t": t, "x": x, "y": road_y(x), "heading": road_heading(x), "speed": speed,
            "vehicle_type": vehicle_type}


def test_endpoints_in_process(tmp_path: Path) -> None:
    client = fixture_app(tmp_path, demo_maps_dir(tmp_path / "maps"))
    try:
        assert client.get("/health/ready").json()["streams"] == "rebuilding"
        doc = client.get("/v1/sites/demo-pit/predictions").json()
        assert doc["predictions"] == [] and doc["map_version"]["sha256"]
        rows = [_fix("east-1", T0 + k, -60.0 + 8.0 * k, 8.0) for k in range(6)]
        rows += [{**_fix("west-2", T0 + k, 60.0 - 8.0 * k, 8.0), "heading": road_heading(60.0 - 8.0 * k) + math.pi}
                 for k in range(6)]
        r = client.post("/v1/sites/demo-pit/observations", json.dumps({"observations": rows}).encode())
        assert r.status_code == 200, r.text
        assert r.json() == {"site_id": "demo-pit", "accepted": 12, "duplicates": 0, "out_of_order": 0, "too_old": 0,
                            "vehicles": 2}
        doc = client.get("/v1/sites/demo-pit/predictions").json()
        assert [p["agent_id"] for p in doc["predictions"]] == ["east-1", "west-2"]
        assert doc["predictions"][0]["modes"][0]["trajectory"][0]["t"] == T0 + 5.5
        wgs = client.get("/v1/sites/demo-pit/predictions?frame=wgs84").json()
        assert wgs["frame"] == "wgs84" and "lon" in wgs["predictions"][0]["modes"][0]["trajectory"][0]
        conf = client.get("/v1/sites/demo-pit/conflicts?safety_distance_m=5").json()
        assert [c["agent_ids"] for c in conf["conflicts"]] == [["east-1", "west-2"]]
        png = client.get("/v1/sites/demo-pit/render?size_px=400")
        assert png.status_code == 200 and png.headers["content-type"] == "image/png"
        import cv2

        img = cv2.imdecode(np.frombuffer(png.content, np.uint8), cv2.IMREAD_COLOR)
        assert img.shape == (400, 400 + 280, 3)  # the window, then the legend panel
        window = img[:, :400]
        assert (np.abs(window.astype(int) - window[..., ::-1].astype(int)).sum(-1) > 60).sum() > 200  # coloured modes
        assert client.get("/v1/sites/demo-pit/render?size_px=100").status_code == 422
        assert client.get("/v1/sites/demo-pit/render?size_m=1&size_px=200").status_code == 200  # a tiny window
        # errors: the same rules as /predict, with the observation's index
        bad = client.post("/v1/sites/demo-pit/observations", json.dumps(
            {"observations": [{"agent_id": "a", "t": T0, "lon": 117.0, "lat": 28.0}]}).encode())
        assert bad.status_code == 422 and bad.json()["detail"][0]["loc"] == ["body", "observations", 0, "x"]
        bad = client.post("/v1/sites/demo-pit/observations", json.dumps(
            {"observations": [{"agent_id": "a", "t": T0, "x": 0.0, "y": 0.0, "speed": -1.0}]}).encode())
        assert bad.status_code == 422 and bad.json()["detail"][0]["loc"] == ["body", "observations", 0, "speed"]
        assert client.post("/v1/sites/nowhere/observations", json.dumps({"observations": rows}).encode()
                           ).status_code == 404
        assert client.get("/v1/sites/demo-pit/predictions?map_version=old").status_code == 409
        assert client.get("/v1/sites/demo-pit/predictions?frame=utm").status_code == 422
    finally:
        client.close()


@pytest.fixture(scope="module")
def replay() -> dict[str, np.ndarray]:
    """A simulated vehicle's track on the shipped map pit-000-001, at 1 Hz."""
    from model_export.world.driving import simulate_site
    from model_export.world.from_map import site_from_map

    sm = load_maps_dir(REPO / "maps")["pit-000-001"]
    cols = simulate_site(site_from_map(sm, seed=2), seed=2, duration_s=60.0, n_vehicles=3)
    ids, counts = np.unique(cols["track_id"], return_counts=True)
    m = cols["track_id"] == ids[np.argmax(counts)]
    t = cols["t"][m]
    keep = np.isclose(t, np.round(t))
    return {k: cols[k][m][keep] for k in ("t", "x", "y", "heading", "speed")}


def test_streaming_gives_the_predictions_of_predict_with_the_same_history(tmp_path: Path,
                                                                          replay: dict[str, np.ndarray]) -> None:
    port = free_port()
    proc = start_server(REPO / "models" / "default.onnx", REPO / "maps", port, tmp_path / "server.log",
                        MMP_STREAM_KEEP_S="5", MMP_WARMUP_RUNS="1")
    url = f"http://127.0.0.1:{port}"
    try:
        wait_ready(url, proc)
        with httpx.Client(base_url=url, timeout=30) as c:
            n = len(replay["t"])
            compared = 0
            for k in range(n):
                fix = {"agent_id": "pickup-9", "t": float(T0 + replay["t"][k]), "x": float(replay["x"][k]),
                       "y": float(replay["y"][k]), "heading": float(replay["heading"][k]),
                       "speed": float(replay["speed"][k]), "vehicle_type": "pickup"}
                r = c.post("/v1/sites/pit-000-001/observations", json={"observations": [fix]})
                assert r.status_code == 200 and r.json()["accepted"] == 1
                if k < 5 or k % 7:
                    continue
                streamed = c.get("/v1/sites/pit-000-001/predictions").json()
                # the equivalent history: the buffered states, the last 5 s of fixes
                hist = [{"t": float(T0 + replay["t"][j]), "x": float(replay["x"][j]), "y": float(replay["y"][j]),
                         "heading": float(replay["heading"][j]), "speed": float(replay["speed"][j])}
                        for j in range(k - 5, k + 1)]
                direct = c.post("/predict", json={"site_id": "pit-000-001", "agents": [
                    {"agent_id": "pickup-9", "vehicle_type": "pickup", "history": hist}]}).json()
                assert streamed["model"] == direct["model"] and streamed["map_version"] == direct["map_version"]
                (a,), (b,) = streamed["predictions"], direct["predictions"]
                assert a["warnings"] == b["warnings"]
                for ma, mb in zip(a["modes"], b["modes"]):
                    assert ma["probability"] == pytest.approx(mb["probability"], abs=1e-6)
                    assert ma["drivable"] == mb["drivable"]
                    for pa, pb in zip(ma["trajectory"], mb["trajectory"]):
                        assert pa["t"] == pb["t"]
                        assert pa["x"] == pytest.approx(pb["x"], abs=2e-3) and pa["y"] == pytest.approx(pb["y"], abs=2e-3)
                compared += 1
            assert compared >= 5
    finally:
        proc.terminate()
        proc.wait(30)


def test_streamed_updates_score_the_predictions_made_from_them(tmp_path: Path) -> None:
    """GET .../predictions answers go to live accuracy; later updates of the same vehicles score them."""
    import time

    client = fixture_app(tmp_path, demo_maps_dir(tmp_path / "maps"), accuracy_min_interval_s=0.0)
    try:
        for k in range(16):
            fix = _fix("east-1", T0 + k, -150.0 + 8.0 * k, 8.0)
            client.post("/v1/sites/demo-pit/observations", json.dumps({"observations": [fix]}).encode())
            if 3 <= k <= 6:
                assert client.get("/v1/sites/demo-pit/predictions").status_code == 200
        deadline = time.monotonic() + 10
        while True:  # predictions made at 3-6 s end at 9-12 s, all seen by 15 s
            site = client.get("/v1/accuracy").json()["sites"][0]
            if site["scored_predictions"] >= 4 or time.monotonic() > deadline:
                break
            time.sleep(0.05)
        assert site["scored_predictions"] == 4 and site["live"]["minADE_m"] is not None
    finally:
        client.close()
