"""Live accuracy (service/accuracy.py) and the shadow model (service/shadow.py).

* A known-answer replay: a simulated vehicle on a shipped map is sent through ``POST /predict`` once per 0.5 s with
  its last six 2 Hz states (the shipped model, the real app); the live figures of ``GET /v1/accuracy`` must equal
  those this test computes from the answers it got and the track it sent.
* The buffer's memory bound with 10 000 distinct agent ids, measured with tracemalloc beside what it reports.
* Interpolation, unobserved steps, the clock reset, the TTL, the metrics' labels (never agent ids).
* A shadow model runs on the same prepared inputs and is scored beside the active one; a shadow that does not fit
  is reported and never stops serving.
"""

from __future__ import annotations

import functools
import json
import time
import tracemalloc
from pathlib import Path
from typing import Any

import numpy as np
import pytest
from prometheus_client.parser import text_string_to_metric_families
from service_helpers import REPO, AppClient, body, demo_maps_dir, road_agent, write_fixture_model

from service.accuracy import (
    AccuracyConfig,
    AccuracyTracker,
    Job,
    PredictionBatch,
    Score,
    _Pending,
    _Window,
    score_prediction,
)
from service.maps import load_maps_dir
from service.metrics import ServiceMetrics

SITE = "pit-000-001"


def _wait_scored(client: AppClient, want: int, role: str = "active", timeout_s: float = 20.0) -> dict[str, Any]:
    deadline = time.monotonic() + timeout_s
    while True:
        doc = client.get("/v1/accuracy").json()
        site = next(s for s in doc["sites"] if s["site_id"] == SITE) if role == "active" else \
            next(s for s in doc["sites"] if s["site_id"] == SITE)["shadow"]
        if site["scored_predictions"] >= want or time.monotonic() > deadline:
            return doc
        time.sleep(0.05)


@pytest.fixture(scope="module")
def track() -> dict[str, np.ndarray]:
    """One simulated vehicle's 2 Hz track on the shipped map ``pit-000-001``: the longest one that moves."""
    from model_export.world.driving import simulate_site
    from model_export.world.from_map import site_from_map

    sm = load_maps_dir(REPO / "maps")[SITE]
    cols = simulate_site(site_from_map(sm, seed=1), seed=1, duration_s=90.0, n_vehicles=3)
    best = None
    for tid in np.unique(cols["track_id"]):
        m = cols["track_id"] == tid
        if best is None or m.sum() > best.sum():
            best = m
    assert best is not None
    t = cols["t"][best]
    keep = np.isclose(np.round(t * 2.0), t * 2.0)  # 10 Hz → 2 Hz, on whole half seconds
    out = {k: cols[k][best][keep] for k in ("t", "x", "y", "heading", "speed")}
    out["t"] = np.round(out["t"] * 2.0) / 2.0 + 1_765_600_000.0
    assert len(out["t"]) >= 60 and float(np.ptp(out["x"]) + np.ptp(out["y"])) > 20.0
    return out


def _request(track: dict[str, np.ndarray], k: int) -> bytes:
    hist = [{"t": float(track["t"][j]), "x": float(track["x"][j]), "y": float(track["y"][j]),
             "heading": float(track["heading"][j]), "speed": float(track["speed"][j])} for j in range(k - 5, k + 1)]
    return json.dumps({"site_id": SITE, "agents": [{"agent_id": "pickup-7", "vehicle_type": "pickup",
                                                     "history": hist}]}).encode()


def test_live_ade_equals_offline_ade_on_a_replayed_track(track: dict[str, np.ndarray]) -> None:
    from service.api import create_app
    from service.settings import Settings

    settings = Settings(model_path=REPO / "models" / "default.onnx", maps_dir=REPO / "maps", warmup_runs=0,
                        accuracy_min_interval_s=0.0, accuracy_per_agent=16)
    client = AppClient(create_app(settings))
    try:
        answers: list[dict[str, Any]] = []
        n = len(track["t"])
        for k in range(5, n):
            r = client.post("/predict", _request(track, k))
            assert r.status_code == 200, r.text
            answers.append(r.json()["predictions"][0])
        # offline, from the answers and the track: a prediction counts once its final time has been sent
        gt = {round(float(t), 3): (float(x), float(y)) for t, x, y in zip(track["t"], track["x"], track["y"])}
        t_last = float(track["t"][-1])
        ade, fde, top1 = [], [], []
        for a in answers:
            modes = a["modes"]
            times = [p["t"] for p in modes[0]["trajectory"]]
            if times[-1] > t_last + 1e-9:
                continue
            truth = np.array([gt[round(t, 3)] for t in times])
            paths = np.array([[[p["x"], p["y"]] for p in m["trajectory"]] for m in modes])
            err = np.linalg.norm(paths - truth[None], axis=-1)
            ade.append(err.mean(axis=1).min())
            fde.append(err[:, -1].min())
            top1.append(err[0].mean())  # answers list modes by the probability the client got, likeliest first
        assert len(ade) >= 40
        doc = _wait_scored(client, len(ade))
        site = next(s for s in doc["sites"] if s["site_id"] == SITE)
        assert site["scored_predictions"] == len(ade)
        live = site["live"]
        assert live["minADE_m"] == pytest.approx(float(np.mean(ade)), abs=2e-3)  # answers are rounded to 1 mm
        assert live["minFDE_m"] == pytest.approx(float(np.mean(fde)), abs=2e-3)
        assert live["top1_ADE_m"] == pytest.approx(float(np.mean(top1)), abs=2e-3)
        assert live["miss_rate"] == pytest.approx(float(np.mean(np.array(fde) > 2.0)))
        assert site["offline"]["minADE_m"] is not None and site["offline"]["minADE_m"] > 0
        assert site["drift_ratio"] == pytest.approx(live["minADE_m"] / site["offline"]["minADE_m"])
        # Prometheus: the same count, labelled by site, vehicle type and model role; no agent id anywhere
        text = client.get("/metrics").text
        assert "pickup-7" not in text
        fams = {f.name: f for f in text_string_to_metric_families(text)}
        scored = [s for s in fams["mmp_live_scored_predictions"].samples if s.name.endswith("_total")]
        assert [(s.labels, s.value) for s in scored] == [
            ({"site": SITE, "vehicle_type": "pickup", "model": "active"}, float(len(ade)))]
        horizons = {s.labels["horizon_s"] for s in fams["mmp_live_displacement_meters"].samples}
        assert horizons == {"2", "4", "6"}
        drift = [s for s in fams["mmp_accuracy_drift_ratio"].samples]
        assert drift and drift[0].value == pytest.approx(site["drift_ratio"], rel=1e-6)
    finally:
        client.close()


# ----------------------------------------------------------------------------- the tracker alone


def _tracker(**kw: Any) -> tuple[AccuracyTracker, ServiceMetrics]:
    m = ServiceMetrics()
    t = AccuracyTracker(AccuracyConfig(**kw), m, start=False)
    t.set_offline("sha", {"minADE_m": 1.0, "minFDE_m": 2.0, "miss_rate": 0.2, "top1_ADE_m": 1.5})
    return t, m


@functools.lru_cache(maxsize=1)
def _site() -> Any:
    return load_maps_dir(REPO / "maps")["demo-pit"]


def _job(site: Any, ids: list[str], t0: float, n_obs: int = 6, modes: int = 3, steps: int = 12) -> Job:
    """Agents moving +x at 4 m/s from x = 100 + 10·i; each predicted mode is the truth shifted by (m, 0) m."""
    obs_t = t0 - 0.5 * np.arange(n_obs)[::-1]
    observed = []
    paths = np.zeros((len(ids), modes, steps, 2))
    for i in range(len(ids)):
        x0 = 100.0 + 10.0 * i
        observed.append((obs_t.copy(), x0 + 4.0 * (obs_t - 1000.0), np.full(n_obs, 250.0)))
        fut = t0 + 0.5 * np.arange(1, steps + 1)
        for m in range(modes):
            paths[i, m, :, 0] = x0 + 4.0 * (fut - 1000.0) + m + 0.5
            paths[i, m, :, 1] = 250.0
    probs = np.tile(np.linspace(0.2, 0.5, modes)[::-1], (len(ids), 1))
    return Job(site, ids, ["dump_truck"] * len(ids), observed,
               [PredictionBatch("active", "sha", np.full(len(ids), t0), 0.5, paths, probs)])


def test_interpolated_and_unobserved_steps() -> None:
    p = _Pending("active", "sha", "pickup", 0.0, np.arange(1, 5) * 1.0, np.zeros((2, 4, 2)), np.array([0.3, 0.7]))
    p.paths[1, :, 0] = 1.0  # mode 1 (the likeliest) is 1 m off in x at every step
    t = np.array([0.0, 0.5, 2.5, 10.0])  # 2.5 → 10 is a 7.5 s gap: steps at 3 s and 4 s are not observed
    x = np.array([0.0, 0.0, 0.0, 0.0])
    y = np.array([0.0, 1.0, 3.0, 3.0])  # y(1 s) = 1.5, y(2 s) = 2.5 (interpolated)
    s = score_prediction(p, t, x, y, max_gap_s=2.0, site=None)
    assert s is not None and s.observed_steps == 2
    assert s.min_ade_m == pytest.approx((1.5 + 2.5) / 2)
    assert s.top1_ade_m == pytest.approx((np.hypot(1, 1.5) + np.hypot(1, 2.5)) / 2)
    assert s.min_fde_m is None and s.miss is None  # the final step (4 s) was not observed
    assert set(s.horizon_errors) == {2.0}
    assert s.horizon_errors[2.0] == pytest.approx((np.hypot(1, 2.5), 2.5))


def test_tracker_scores_once_the_final_time_is_seen() -> None:
    tracker, metrics = _tracker(min_interval_s=0.0, per_agent=16)
    site = _site()
    for k in range(20):  # 0.5 s apart: the first prediction's final time (t0 + 6 s) is seen at k = 12
        tracker.process(_job(site, ["a"], 1000.0 + 0.5 * k))
    doc = tracker.snapshot({"active": "sha"}, ["demo-pit"])
    entry = doc["sites"][0]
    assert entry["scored_predictions"] == 20 - 12
    assert entry["live"]["minADE_m"] == pytest.approx(0.5)  # mode 0 is 0.5 m off at every step
    assert entry["live"]["top1_ADE_m"] == pytest.approx(0.5)
    assert entry["live"]["miss_rate"] == 0.0
    assert doc["buffer"]["agents"] == 1


def test_window_running_means_match_the_rows_through_eviction_and_resum() -> None:
    """The rolling figures are running sums (O(1) per scored prediction); they must equal the means over the rows
    the window holds, through evictions, missing final errors and the periodic re-summing."""
    rng = np.random.default_rng(3)
    w = _Window(50)
    w.RESUM_EVERY = 137  # type: ignore[misc]  # re-sum inside the test's range
    for k in range(400):
        fde = None if rng.random() < 0.3 else float(rng.uniform(0, 5))
        w.add(Score(model="m", sha256="s", vehicle_type="pickup", observed_steps=12, min_ade_m=float(rng.uniform(0, 3)),
                    top1_ade_m=float(rng.uniform(0, 4)), min_fde_m=fde, miss=None if fde is None else fde > 2.0,
                    on_drivable=True, horizon_errors={}))
        rows = np.array(w.rows)
        want = [float(np.nanmean(rows[:, c])) if np.isfinite(rows[:, c]).any() else None for c in range(4)]
        got = w.figures()
        assert len(w.rows) == min(k + 1, 50)
        for name, c in (("minADE_m", 0), ("top1_ADE_m", 1), ("minFDE_m", 2), ("miss_rate", 3)):
            assert (got[name] is None) == (want[c] is None)
            if want[c] is not None:
                assert got[name] == pytest.approx(want[c], rel=1e-9, abs=1e-12), (k, name)


def test_live_metric_series_are_the_exported_ones() -> None:
    """Scores recorded through the kept series (no label lookup per update) land in the exported metrics."""
    tracker, metrics = _tracker(min_interval_s=0.0, per_agent=16)
    site = _site()
    for k in range(20):
        tracker.process(_job(site, ["a", "b"], 1000.0 + 0.5 * k))
    families = {f.name: f for f in text_string_to_metric_families(metrics.render())}
    scored = [s for s in families["mmp_live_scored_predictions"].samples if s.name.endswith("_total")]
    assert sum(s.value for s in scored) == 2 * (20 - 12)
    counts = [s for s in families["mmp_live_displacement_meters"].samples if s.name.endswith("_count")]
    assert {s.labels["horizon_s"] for s in counts} == {"2", "4", "6"}
    assert all(s.value == 2 * (20 - 12) for s in counts)


def test_min_interval_and_per_agent_limit() -> None:
    tracker, _ = _tracker(min_interval_s=2.0, per_agent=4)
    site = _site()
    for k in range(40):
        tracker.process(_job(site, ["a"], 1000.0 + 0.5 * k))
    # kept every 2 s (every 4th request); each is scored 6 s later: t0 = 1000, 1002, ..., 1012 by t = 1019.5
    assert tracker.snapshot({"active": "sha"}, ["demo-pit"])["sites"][0]["scored_predictions"] == 7
    agent = next(iter(tracker._agents.values()))
    assert len(agent.pending["active"]) <= 4
    assert len(agent.t) <= 4 * 4 + 2  # observations kept only back to the oldest pending prediction


def test_clock_reset_and_ttl() -> None:
    now = [0.0]
    m = ServiceMetrics()
    tracker = AccuracyTracker(AccuracyConfig(ttl_s=10.0), m, start=False, clock=lambda: now[0])
    tracker.set_offline("sha", {"minADE_m": 1.0})
    site = _site()
    tracker.process(_job(site, ["a", "b"], 1000.0))
    tracker.process(_job(site, ["a"], 100.0))  # 900 s back: a replay restarts the agent's record
    text = m.render()
    assert 'mmp_accuracy_dropped_total{reason="clock_reset"} 1.0' in text
    now[0] = 5.0
    tracker.process(_job(site, ["a"], 102.0))
    now[0] = 12.0  # b last seen at 0 s: past the 10 s TTL; a seen at 5 s stays
    tracker.process(_job(site, ["c"], 2000.0))
    assert sorted(k[1] for k in tracker._agents) == ["a", "c"]
    assert 'mmp_accuracy_dropped_total{reason="expired"} 1.0' in m.render()


def test_memory_bound_with_10000_agent_ids() -> None:
    cap = 1000
    tracker, metrics = _tracker(max_agents=cap)
    site = _site()
    ids = [f"truck-{i:05d}" for i in range(10_000)]
    tracemalloc.start()
    try:
        base = tracemalloc.get_traced_memory()[0]
        at_cap = None
        for k in range(0, len(ids), 100):
            tracker.process(_job(site, ids[k:k + 100], 1000.0))
            if k + 100 == cap:
                at_cap = tracemalloc.get_traced_memory()[0] - base
        held = tracemalloc.get_traced_memory()[0] - base
    finally:
        tracemalloc.stop()
    assert tracker.agents == cap
    assert at_cap is not None and held < 1.2 * at_cap  # 10x the ids, the same memory: the bound holds
    reported = tracker.nbytes
    assert 0.5 * held < reported < 2.0 * held  # what /v1/accuracy and mmp_accuracy_buffer_bytes say is about right
    assert f"mmp_accuracy_buffer_agents {float(cap)}" in metrics.render()
    assert f'mmp_accuracy_dropped_total{{reason="agent_limit"}} {float(10_000 - cap)}' in metrics.render()


# ----------------------------------------------------------------------------- the shadow model


def _app(tmp_path: Path, **settings: Any) -> AppClient:
    from service.api import create_app
    from service.settings import Settings

    maps = demo_maps_dir(tmp_path / "maps")
    model = write_fixture_model(tmp_path / "m.onnx")
    return AppClient(create_app(Settings(model_path=model, maps_dir=maps, warmup_runs=0, **settings)))


def test_shadow_model_runs_on_the_same_inputs_and_is_scored(tmp_path: Path) -> None:
    shadow = write_fixture_model(tmp_path / "candidate.onnx", modes=2)  # same spec, a different file
    client = _app(tmp_path, shadow_model_path=shadow, shadow_sample_rate=1.0, accuracy_min_interval_s=0.0,
                  accuracy_per_agent=16)
    try:
        desc = client.get("/v1/model").json()["shadow"]
        assert desc["status"] == "running" and desc["file"] == "candidate.onnx" and desc["reason"] is None
        x0 = -200.0
        for k in range(20):  # one truck on the demo road, 8 m/s, one request per 0.5 s
            r = client.post("/predict", body([road_agent("t1", x0 + 4.0 * k, t0=1765600000.0 + 0.5 * k)]))
            assert r.status_code == 200
        deadline = time.monotonic() + 20
        while True:
            doc = client.get("/v1/accuracy").json()
            site = doc["sites"][0]
            if site["shadow"]["scored_predictions"] >= 8 or time.monotonic() > deadline:
                break
            time.sleep(0.05)
        assert site["scored_predictions"] == 8 and site["shadow"]["scored_predictions"] == 8
        assert site["shadow"]["model_sha256"] == desc["sha256"] != site["model_sha256"]
        assert site["shadow"]["live"]["minADE_m"] is not None
        text = client.get("/metrics").text
        assert "mmp_shadow_predicted_agents_total 20.0" in text
        assert 'model="shadow"' in text
    finally:
        client.close()


def test_a_shadow_that_does_not_fit_is_reported_and_never_stops_serving(tmp_path: Path) -> None:
    from service.raster import RasterSpec

    other = RasterSpec(name="other48", size_px=48, pixel_size_m=2.0, agent_px=(24.0, 12.0), history_steps=6,
                       history_step_s=0.5, fade_delta=0.1)
    client = _app(tmp_path, shadow_model_path=write_fixture_model(tmp_path / "c.onnx", spec=other),
                  shadow_sample_rate=1.0)
    try:
        desc = client.get("/v1/model").json()["shadow"]
        assert desc["status"] == "not_run" and "raster spec 'other48'" in desc["reason"]
        assert client.post("/predict", body([road_agent("t1", 0.0)])).status_code == 200
        assert 'mmp_shadow_skipped_total{reason="spec_mismatch"} 1.0' in client.get("/metrics").text
    finally:
        client.close()
    client = _app(tmp_path, shadow_model_path=tmp_path / "missing.onnx")
    try:
        desc = client.get("/v1/model").json()["shadow"]
        assert desc["status"] == "failed" and "missing.onnx" in desc["reason"]
        assert client.post("/predict", body([road_agent("t1", 0.0)])).status_code == 200
    finally:
        client.close()
