"""Model hot swap: ``POST /admin/reload-model`` and SIGHUP reload MMP_MODEL_PATH; in-flight requests finish on the old
model, a bad file is refused with 409 and the old model keeps serving."""

from __future__ import annotations

import os
import signal
import threading
import time
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import httpx
import pytest
from prometheus_client.parser import text_string_to_metric_families
from service_helpers import (
    TEST_SPEC,
    AppClient,
    body,
    demo_maps_dir,
    fixture_app,
    free_port,
    road_agent,
    start_server,
    wait_ready,
    write_fixture_model,
)

from service.raster import RasterSpec

TOKEN = "model-swap-token"
AUTH = {"authorization": f"Bearer {TOKEN}"}
JSON = {"content-type": "application/json"}
# A second model, distinguishable by its answers (the drifting-left mode is the likeliest) and with another raster
# spec (48 px): a request rasterized for one model and inferred by the other would fail on the input shape.
SPEC_48 = RasterSpec(name="test48", size_px=48, pixel_size_m=2.0, agent_px=(24.0, 12.0), history_steps=6,
                     history_step_s=0.5, fade_delta=0.1)
OTHER = {"spec": SPEC_48, "logits": (0.0, 1.5, -1.0)}


@pytest.fixture()
def maps_dir(tmp_path: Path) -> Path:
    return demo_maps_dir(tmp_path / "maps")


_client = fixture_app


@pytest.fixture()
def secured(tmp_path: Path, maps_dir: Path) -> Iterator[AppClient]:
    c = _client(tmp_path, maps_dir, api_token=TOKEN)
    yield c
    c.close()


def _replace(path: Path, **kw: Any) -> Path:
    """Write a fixture model next to ``path`` and move it over ``path`` (atomically, as a deployment would)."""
    tmp = write_fixture_model(path.with_name(path.name + ".new"), **kw)
    os.replace(tmp, path)
    return path


def _predict(c: AppClient) -> dict[str, Any]:
    r = c.post("/predict", body([road_agent("a", 0.0)]), headers=AUTH)
    assert r.status_code == 200, r.text
    doc: dict[str, Any] = r.json()
    return doc


def _model_info(text: str) -> dict[str, float]:
    return {s.labels["sha256"]: s.value for f in text_string_to_metric_families(text) if f.name == "mmp_model_info"
            for s in f.samples}


def test_reload_swaps_the_model(secured: AppClient, tmp_path: Path) -> None:
    pred = secured.app.state.mmp.predictor
    old_gen = pred.gen
    before = _predict(secured)
    sha_a = secured.get("/v1/model").json()["sha256"]
    assert before["model"]["sha256"] == sha_a
    _replace(tmp_path / "m.onnx", **OTHER)
    r = secured.post("/admin/reload-model", b"", headers=AUTH)
    assert r.status_code == 200, r.text
    doc = r.json()
    assert doc["status"] == "reloaded" and doc["previous_sha256"] == sha_a and doc["trigger"] == "admin"
    sha_b = doc["model"]["sha256"]
    assert sha_b != sha_a
    assert secured.get("/v1/model").json()["sha256"] == sha_b
    assert secured.get("/v1/model").json()["raster_spec"]["size_px"] == 48
    after = _predict(secured)
    assert after["model"]["sha256"] == sha_b
    p_before = [m["raw_probability"] for m in before["predictions"][0]["modes"]]
    p_after = [m["raw_probability"] for m in after["predictions"][0]["modes"]]
    assert p_before != p_after
    # the render draws on the new model's 48 px raster (PNG 4x: 192 px)
    png = secured.post("/v1/render", body([road_agent("a", 0.0)]), headers=AUTH)
    assert png.status_code == 200 and int.from_bytes(png.content[16:20], "big") == 4 * 48 + 240  # the raster 4x, then the legend
    text = secured.get("/metrics").text
    assert _model_info(text) == {sha_b: 1.0}  # the old model's series is gone
    assert 'mmp_model_reloads_total{result="ok"} 1' in text
    # the old batcher's worker stops once its requests are done
    deadline = time.monotonic() + 10
    while old_gen.batcher._thread is not None:
        assert time.monotonic() < deadline, "the previous model's batcher did not stop"
        time.sleep(0.02)
    assert pred.gen.batcher._thread is not None and pred.gen.batcher._thread.is_alive()
    # the same file again: nothing to swap
    r = secured.post("/admin/reload-model", b"", headers=AUTH)
    assert r.status_code == 200 and r.json()["status"] == "unchanged" and r.json()["model"]["sha256"] == sha_b
    assert pred.gen.model.sha256 == sha_b
    assert secured.get("/health/ready").status_code == 200


@pytest.mark.parametrize("fault,words", [
    ("corrupt", ("not a loadable onnx model",)),
    ("missing", ("does not exist",)),
    ("no_metadata", ("metadata",)),
    ("empty", ("empty",)),
])
def test_bad_model_file_is_refused_and_the_old_model_keeps_serving(secured: AppClient, tmp_path: Path, fault: str,
                                                                   words: tuple[str, ...]) -> None:
    path = tmp_path / "m.onnx"
    sha_a = secured.get("/v1/model").json()["sha256"]
    if fault == "corrupt":
        path.write_bytes(path.read_bytes()[: 200])
    elif fault == "missing":
        path.unlink()
    elif fault == "no_metadata":
        _replace(path, metadata=False, **OTHER)
    else:
        path.write_bytes(b"")
    r = secured.post("/admin/reload-model", b"", headers=AUTH)
    assert r.status_code == 409, r.text
    detail = r.json()["detail"]
    assert str(path) in detail and "keeps serving" in detail, detail
    for w in words:
        assert w in detail.lower(), (w, detail)
    assert r.json()["model"]["sha256"] == sha_a
    assert secured.get("/v1/model").json()["sha256"] == sha_a
    assert _predict(secured)["model"]["sha256"] == sha_a
    assert secured.get("/health/ready").status_code == 200
    text = secured.get("/metrics").text
    assert 'mmp_model_reloads_total{result="failed"} 1' in text and _model_info(text) == {sha_a: 1.0}
    # fixed: the next reload swaps
    _replace(path, **OTHER)
    r = secured.post("/admin/reload-model", b"", headers=AUTH)
    assert r.status_code == 200 and r.json()["status"] == "reloaded"
    assert _predict(secured)["model"]["sha256"] == r.json()["model"]["sha256"] != sha_a


def test_reload_model_needs_the_token(secured: AppClient, tmp_path: Path, maps_dir: Path) -> None:
    for headers in ({}, {"authorization": "Bearer wrong"}, {"authorization": TOKEN}):
        r = secured.post("/admin/reload-model", b"", headers=headers)
        assert r.status_code == 401 and r.headers["www-authenticate"] == "Bearer", (headers, r.status_code)
    open_app = _client(tmp_path / "open", maps_dir, api_token="")
    try:
        r = open_app.post("/admin/reload-model", b"")
        assert r.status_code == 403 and "MMP_API_TOKEN" in r.json()["detail"]
    finally:
        open_app.close()


def test_requests_racing_a_swap_all_succeed(secured: AppClient, tmp_path: Path) -> None:
    """Concurrent predictions (inline and on the preparation threads) around a swap to a model with another raster
    spec: every one is answered, each by one model."""
    sha_a = secured.get("/v1/model").json()["sha256"]
    _replace(tmp_path / "m.onnx", **OTHER)
    calls: list[tuple[str, str, dict[str, Any]]] = []
    for i in range(30):
        n = 1 if i % 2 else 6  # 6 agents: prepared on a thread
        calls.append(("POST", "/predict", {"content": body([road_agent(f"a{i}-{k}", -100.0 + 10 * k) for k in range(n)]),
                                           "headers": {**JSON, **AUTH}}))
        if i == 10:
            calls.append(("POST", "/admin/reload-model", {"headers": AUTH}))
    results = secured.gather(calls)
    assert [r.status_code for r in results] == [200] * len(results), [r.text[:200] for r in results if r.status_code != 200]
    shas = {r.json()["model"]["sha256"] for r in results if "predictions" in r.json()}
    sha_b = secured.get("/v1/model").json()["sha256"]
    assert sha_b != sha_a and shas <= {sha_a, sha_b}
    assert _predict(secured)["model"]["sha256"] == sha_b


def test_queue_bound_counts_the_draining_model(tmp_path: Path, maps_dir: Path) -> None:
    """Agents still admitted on the swapped-out model count against MMP_MAX_QUEUE_AGENTS on the new one."""
    c = _client(tmp_path, maps_dir, api_token=TOKEN, max_queue_agents=8, max_agents_per_request=8)
    try:
        pred = c.app.state.mmp.predictor
        old = pred.gen
        ticket = old.batcher.admit(8)  # the old model's queue is full ...
        old.inflight += 1  # ... with a request that keeps it from retiring
        _replace(tmp_path / "m.onnx", **OTHER)
        assert c.post("/admin/reload-model", b"", headers=AUTH).status_code == 200
        assert pred.gen is not old
        r = c.post("/predict", body([road_agent("a", 0.0)]), headers=AUTH)
        assert r.status_code == 503 and r.json()["reason"] == "queue_full"
        assert pred.load() == (0, 8)
        old.batcher.release(ticket)
        old.inflight -= 1
        assert _predict(c)["model"]["sha256"] == pred.gen.model.sha256
    finally:
        c.close()


# ----------------------------------------------------------------------------- a real server, under load


@pytest.mark.slow
def test_hot_swap_under_load_on_a_real_server(tmp_path: Path, maps_dir: Path) -> None:
    """Client threads post /predict without pause while the model file is replaced twice, swapped in once with
    POST /admin/reload-model and once with SIGHUP: no request fails, each client sees the models in order, readiness
    stays 200 and each swapped-out model's batcher stops."""
    model = write_fixture_model(tmp_path / "m.onnx")
    port = free_port()
    log = tmp_path / "server.log"
    proc = start_server(model, maps_dir, port, log, MMP_WARMUP_RUNS="1", MMP_ACCESS_LOG="false", MMP_API_TOKEN=TOKEN)
    url = f"http://127.0.0.1:{port}"
    stop = threading.Event()
    seen: list[list[tuple[int, str]]] = [[] for _ in range(4)]
    ready_codes: list[int] = []

    def client(k: int) -> None:
        with httpx.Client(base_url=url, headers={**JSON, **AUTH}, timeout=30) as h:
            i = 0
            while not stop.is_set():
                n = 1 if (i + k) % 3 else 5
                r = h.post("/predict", content=body([road_agent(f"c{k}-{i}-{j}", -100.0 + 10 * j) for j in range(n)]))
                seen[k].append((r.status_code, r.json()["model"]["sha256"] if r.status_code == 200 else r.text[:200]))
                i += 1

    def prober() -> None:
        with httpx.Client(base_url=url, timeout=30) as h:
            while not stop.is_set():
                ready_codes.append(h.get("/health/ready").status_code)
                time.sleep(0.02)

    def wait_all_saw(sha: str, at_least: int = 3) -> None:
        deadline = time.monotonic() + 60
        while not all(sum(1 for _, s in one[-50:] if s == sha) >= at_least for one in seen):
            assert time.monotonic() < deadline, (sha, [one[-3:] for one in seen], log.read_text()[-2000:])
            assert proc.poll() is None, log.read_text()[-2000:]
            time.sleep(0.05)

    threads = [threading.Thread(target=client, args=(k,), daemon=True) for k in range(4)]
    threads.append(threading.Thread(target=prober, daemon=True))
    try:
        wait_ready(url, proc)
        sha_a = httpx.get(url + "/v1/model").json()["sha256"]
        for t in threads:
            t.start()
        wait_all_saw(sha_a)
        _replace(model, **OTHER)
        r = httpx.post(url + "/admin/reload-model", headers=AUTH, timeout=60)
        assert r.status_code == 200 and r.json()["status"] == "reloaded", r.text
        sha_b = r.json()["model"]["sha256"]
        wait_all_saw(sha_b)
        _replace(model, spec=TEST_SPEC, logits=(-1.0, 0.0, 1.0))
        proc.send_signal(signal.SIGHUP)
        deadline = time.monotonic() + 60
        while (sha_c := httpx.get(url + "/v1/model").json()["sha256"]) == sha_b:
            assert time.monotonic() < deadline, log.read_text()[-2000:]
            time.sleep(0.05)
        wait_all_saw(sha_c)
        stop.set()
        for t in threads:
            t.join(60)
        deadline = time.monotonic() + 20
        while log.read_text().count("previous model retired") < 2:
            assert time.monotonic() < deadline, log.read_text()[-3000:]
            time.sleep(0.05)
        text = httpx.get(url + "/metrics").text
        assert _model_info(text) == {sha_c: 1.0}
        assert 'mmp_model_reloads_total{result="ok"} 2' in text
    finally:
        stop.set()
        proc.send_signal(signal.SIGTERM)
        try:
            proc.wait(30)
        except Exception:
            proc.kill()
            proc.wait()
    order = {sha_a: 0, sha_b: 1, sha_c: 2}
    total = 0
    for one in seen:
        assert all(code == 200 for code, _ in one), [x for x in one if x[0] != 200][:5]
        ranks = [order[s] for _, s in one]
        assert ranks == sorted(ranks) and set(ranks) == {0, 1, 2}, ranks  # each client: A, then B, then C
        total += len(one)
    assert total > 100 and ready_codes and set(ready_codes) == {200}, (total, set(ready_codes))
    assert proc.returncode == 0
