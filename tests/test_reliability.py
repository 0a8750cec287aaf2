"""Production faults and controls: start-up refusals, the bearer token, map reload (admin call and SIGHUP)."""

from __future__ import annotations

import json
import shutil
import signal
import subprocess
import sys
import time
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import httpx
import pytest
from service_helpers import (
    DEMO_MAP,
    REPO,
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

from service.__main__ import main

pytestmark = pytest.mark.slow  # real servers, reloads and threads under load

TOKEN = "s3cret-token-for-tests"
AUTH = {"authorization": f"Bearer {TOKEN}"}


def _copy_site(dst_dir: Path, site_id: str) -> Path:
    doc = json.loads(DEMO_MAP.read_text())
    doc["site"]["id"] = site_id
    out = dst_dir / f"{site_id}.geojson"
    out.write_text(json.dumps(doc))
    return out


# ----------------------------------------------------------------------------- start-up faults: exit 2, one line


def _start(monkeypatch: pytest.MonkeyPatch, capsys: pytest.CaptureFixture[str], model: Path, maps: Path) -> tuple[int, str]:
    monkeypatch.setenv("MMP_MODEL_PATH", str(model))
    monkeypatch.setenv("MMP_MAPS_DIR", str(maps))
    rc = main([])
    err = capsys.readouterr().err.strip()
    return rc, err


def _one_line_naming(err: str, path: Path, *words: str) -> None:
    lines = err.splitlines()
    assert len(lines) == 1, lines
    assert str(path) in lines[0], lines[0]
    for w in words:
        assert w in lines[0].lower(), (w, lines[0])


def test_truncated_model_exits_with_one_line(tmp_path: Path, monkeypatch: pytest.MonkeyPatch,
                                             capsys: pytest.CaptureFixture[str]) -> None:
    good = write_fixture_model(tmp_path / "good.onnx")
    bad = tmp_path / "truncated.onnx"
    bad.write_bytes(good.read_bytes()[: good.stat().st_size // 2])
    rc, err = _start(monkeypatch, capsys, bad, REPO / "maps")
    assert rc == 2
    _one_line_naming(err, bad)


def test_model_without_metadata_exits_with_one_line(tmp_path: Path, monkeypatch: pytest.MonkeyPatch,
                                                    capsys: pytest.CaptureFixture[str]) -> None:
    bare = write_fixture_model(tmp_path / "bare.onnx", metadata=False)
    rc, err = _start(monkeypatch, capsys, bare, REPO / "maps")
    assert rc == 2
    _one_line_naming(err, bare, "metadata")


def test_empty_model_file_exits_with_one_line(tmp_path: Path, monkeypatch: pytest.MonkeyPatch,
                                              capsys: pytest.CaptureFixture[str]) -> None:
    empty = tmp_path / "empty.onnx"
    empty.write_bytes(b"")
    rc, err = _start(monkeypatch, capsys, empty, REPO / "maps")
    assert rc == 2
    _one_line_naming(err, empty)


@pytest.mark.parametrize("content,words", [
    (b"{not json", ("json",)),
    (b'{"type": "FeatureCollection", "features": []}', ("site",)),
    (b"\xff\xfe\x00garbage", ("json",)),
])
def test_malformed_map_exits_with_one_line(tmp_path: Path, monkeypatch: pytest.MonkeyPatch,
                                           capsys: pytest.CaptureFixture[str], content: bytes,
                                           words: tuple[str, ...]) -> None:
    model = write_fixture_model(tmp_path / "m.onnx")
    maps = tmp_path / "maps"
    maps.mkdir()
    shutil.copy(DEMO_MAP, maps / "demo-pit.geojson")  # one bad map among good ones still refuses to start
    bad = maps / "zz-bad.geojson"
    bad.write_bytes(content)
    rc, err = _start(monkeypatch, capsys, model, maps)
    assert rc == 2
    _one_line_naming(err, bad, *words)


def test_empty_maps_folder_exits_with_one_line(tmp_path: Path, monkeypatch: pytest.MonkeyPatch,
                                               capsys: pytest.CaptureFixture[str]) -> None:
    model = write_fixture_model(tmp_path / "m.onnx")
    maps = tmp_path / "maps"
    maps.mkdir()
    (maps / "README.txt").write_text("not a map")
    rc, err = _start(monkeypatch, capsys, model, maps)
    assert rc == 2
    _one_line_naming(err, maps, "no *.geojson")


# ----------------------------------------------------------------------------- in-process: token and admin reload


@pytest.fixture()
def maps_dir(tmp_path: Path) -> Path:
    return demo_maps_dir(tmp_path / "maps")


_client = fixture_app


@pytest.fixture()
def secured(tmp_path: Path, maps_dir: Path) -> Iterator[AppClient]:
    c = _client(tmp_path, maps_dir, api_token=TOKEN)
    yield c
    c.close()


def test_token_guards_predict_render_and_admin(secured: AppClient) -> None:
    req = body([road_agent("a", 0.0)])
    for path in ("/predict", "/v1/render", "/admin/reload-maps"):
        for headers in ({}, {"authorization": "Bearer wrong"}, {"authorization": TOKEN}, {"authorization": "Basic " + TOKEN},
                        {"authorization": f"Bearer {TOKEN}x"}, {"authorization": "Bearer"}):
            r = secured.post(path, req, headers=headers)
            assert r.status_code == 401, (path, headers, r.status_code)
            assert r.headers["www-authenticate"] == "Bearer" and r.json()["detail"]
    assert secured.post("/predict", req, headers=AUTH).status_code == 200
    assert secured.post("/predict", req, headers={"authorization": f"bearer {TOKEN}"}).status_code == 200
    assert secured.post("/v1/render", req, headers=AUTH).status_code == 200
    # probes, metrics and the descriptive endpoints stay open
    for path in ("/health/live", "/health/ready", "/metrics", "/v1/model", "/v1/sites", "/openapi.json"):
        assert secured.get(path).status_code == 200, path
    assert 'status="401"' in secured.get("/metrics").text


def test_no_token_means_open_and_admin_disabled(tmp_path: Path, maps_dir: Path) -> None:
    c = _client(tmp_path, maps_dir, api_token="")  # empty = unset
    try:
        assert c.post("/predict", body([road_agent("a", 0.0)])).status_code == 200
        r = c.post("/admin/reload-maps", b"")
        assert r.status_code == 403 and "MMP_API_TOKEN" in r.json()["detail"]
    finally:
        c.close()


def test_admin_reload_adds_sites_and_a_bad_map_keeps_the_old_ones(secured: AppClient, maps_dir: Path) -> None:
    def site_ids() -> list[str]:
        return sorted(s["id"] for s in secured.get("/v1/sites").json()["sites"])

    assert site_ids() == ["demo-pit"]
    _copy_site(maps_dir, "bench-7")
    r = secured.post("/admin/reload-maps", b"", headers=AUTH)
    assert r.status_code == 200, r.text
    assert r.json()["sites"] == ["bench-7", "demo-pit"] and r.json()["status"] == "reloaded"
    assert site_ids() == ["bench-7", "demo-pit"]
    assert secured.post("/predict", body([road_agent("a", 0.0)], site_id="bench-7"), headers=AUTH).status_code == 200

    bad = maps_dir / "broken.geojson"
    bad.write_text('{"type": "FeatureCollection"')
    (maps_dir / "bench-7.geojson").unlink()  # would remove bench-7 - but the reload is all or nothing
    r = secured.post("/admin/reload-maps", b"", headers=AUTH)
    assert r.status_code == 409 and str(bad) in r.json()["detail"] and r.json()["sites"] == ["bench-7", "demo-pit"]
    assert site_ids() == ["bench-7", "demo-pit"]
    assert secured.post("/predict", body([road_agent("a", 0.0)], site_id="bench-7"), headers=AUTH).status_code == 200
    text = secured.get("/metrics").text
    assert 'mmp_map_reloads_total{result="ok"} 1' in text and 'mmp_map_reloads_total{result="failed"} 1' in text

    bad.unlink()  # now the folder is valid, but it no longer holds bench-7: dropping a site is refused
    r = secured.post("/admin/reload-maps", b"", headers=AUTH)
    assert r.status_code == 409 and "bench-7" in r.json()["detail"] and "MMP_RELOAD_ALLOW_REMOVAL" in r.json()["detail"]
    assert site_ids() == ["bench-7", "demo-pit"]
    assert secured.post("/predict", body([road_agent("a", 0.0)], site_id="bench-7"), headers=AUTH).status_code == 200
    assert 'mmp_map_reloads_total{result="failed"} 2' in secured.get("/metrics").text


def test_reload_drops_a_site_only_when_allowed(tmp_path: Path, maps_dir: Path) -> None:
    extra = _copy_site(maps_dir, "bench-7")
    c = _client(tmp_path, maps_dir, api_token=TOKEN, reload_allow_removal=True)
    try:
        assert sorted(s["id"] for s in c.get("/v1/sites").json()["sites"]) == ["bench-7", "demo-pit"]
        extra.unlink()
        r = c.post("/admin/reload-maps", b"", headers=AUTH)
        assert r.status_code == 200 and r.json()["sites"] == ["demo-pit"], r.text
        r = c.post("/predict", body([road_agent("a", 0.0)], site_id="bench-7"), headers=AUTH)
        assert r.status_code == 404 and r.json()["loaded_sites"] == ["demo-pit"]
    finally:
        c.close()


def test_requests_during_reload_all_succeed(secured: AppClient, maps_dir: Path) -> None:
    """Predictions racing a reload finish (on the old or the new maps), none fails."""
    _copy_site(maps_dir, "east-pit")
    calls: list[tuple[str, str, dict[str, Any]]] = []
    for i in range(24):
        calls.append(("POST", "/predict", {"content": body([road_agent(f"a{i}", -100.0 + i), road_agent(f"b{i}", 50.0)]),
                                           "headers": {"content-type": "application/json", **AUTH}}))
        if i % 8 == 3:
            calls.append(("POST", "/admin/reload-maps", {"headers": AUTH}))
    results = secured.gather(calls)
    assert [r.status_code for r in results] == [200] * len(results)


def test_requests_waiting_for_a_thread_count_against_the_queue(tmp_path: Path, maps_dir: Path) -> None:
    """A burst above MMP_MAX_QUEUE_AGENTS is shed with 503 + Retry-After, including requests not yet on a thread."""
    c = _client(tmp_path, maps_dir, prepare_threads=1, max_queue_agents=16, max_agents_per_request=8)
    try:
        req = body([road_agent(f"a{i}", -100.0 + 10 * i) for i in range(4)])  # > inline_max_agents: prepared on a thread
        results = c.gather([("POST", "/predict", {"content": req, "headers": {"content-type": "application/json"}})] * 40)
        codes = [r.status_code for r in results]
        assert set(codes) <= {200, 503} and 200 in codes and 503 in codes, codes
        assert all("retry-after" in r.headers for r in results if r.status_code == 503)
        big = body([road_agent(f"b{i}", 0.0) for i in range(120)])  # > 16 KiB: parsed on a thread, provisional hold
        r = c.post("/predict", big)
        assert r.status_code == 413 and "MMP_MAX_AGENTS_PER_REQUEST" in r.json()["detail"]
        assert c.post("/predict", req).status_code == 200  # every reservation was given back
    finally:
        c.close()


def test_site_id_is_looked_up_never_a_path(secured: AppClient, maps_dir: Path) -> None:
    for sid in ("../maps/demo-pit", str(maps_dir / "demo-pit.geojson"), "demo-pit.geojson", "/etc/passwd"):
        r = secured.post("/predict", body([road_agent("a", 0.0)], site_id=sid), headers=AUTH)
        assert r.status_code in (404, 422), (sid, r.status_code)
        assert r.json()["detail"]


# ----------------------------------------------------------------------------- threads share the GEOS geometry

_STRESS = r"""
import sys, threading
import numpy as np
from service.drivable import filter_modes
from service.maps import load_site_map

site = load_site_map(sys.argv[1])
x0, y0, x1, y1 = site.bounds_m
def work(seed):
    rng = np.random.default_rng(seed)
    for _ in range(int(sys.argv[2])):
        start = np.column_stack([rng.uniform(x0, x1, 8), rng.uniform(y0, y1, 8)])
        paths = start[:, None, None, :] + rng.normal(0, 3, (8, 3, 12, 2)).cumsum(axis=2)
        filter_modes(site, start, paths, np.full((8, 3), 1 / 3), np.full(8, 4.0))
ts = [threading.Thread(target=work, args=(i,)) for i in range(4)]
[t.start() for t in ts]
[t.join() for t in ts]
print("ok")
"""


def test_drivable_filter_is_thread_safe() -> None:
    """GEOS prepared geometries are not thread-safe: without SiteMap.geos_lock this segfaulted every run."""
    site = sorted((REPO / "maps").glob("*.geojson"), key=lambda p: p.stat().st_size)[-1]  # the most detailed map
    r = subprocess.run([sys.executable, "-c", _STRESS, str(site), "800"], cwd=str(REPO), capture_output=True, text=True,
                       timeout=120)
    assert r.returncode == 0 and r.stdout.strip() == "ok", (r.returncode, r.stderr[-2000:])


# ----------------------------------------------------------------------------- SIGHUP on a real server


@pytest.mark.slow
def test_sighup_reloads_maps(tmp_path: Path, maps_dir: Path) -> None:
    model = write_fixture_model(tmp_path / "m.onnx")
    port = free_port()
    log = tmp_path / "server.log"
    proc = start_server(model, maps_dir, port, log, MMP_WARMUP_RUNS="0", MMP_ACCESS_LOG="false")
    url = f"http://127.0.0.1:{port}"
    try:
        wait_ready(url, proc)

        def ids() -> list[str]:
            return sorted(s["id"] for s in httpx.get(url + "/v1/sites").json()["sites"])

        def wait_for(want: list[str]) -> None:
            deadline = time.monotonic() + 20
            while ids() != want:
                assert time.monotonic() < deadline, (ids(), want)
                time.sleep(0.05)

        _copy_site(maps_dir, "west-pit")
        proc.send_signal(signal.SIGHUP)
        wait_for(["demo-pit", "west-pit"])
        (maps_dir / "west-pit.geojson").write_text("{")  # a bench advanced, the new file is broken
        proc.send_signal(signal.SIGHUP)
        deadline = time.monotonic() + 20
        while "map reload failed" not in log.read_text():
            assert time.monotonic() < deadline, log.read_text()[-2000:]
            time.sleep(0.05)
        assert ids() == ["demo-pit", "west-pit"] and proc.poll() is None
        r = httpx.post(url + "/predict", content=body([road_agent("a", 0.0)], site_id="west-pit"),
                       headers={"content-type": "application/json"})
        assert r.status_code == 200
        assert httpx.get(url + "/health/ready").status_code == 200
    finally:
        proc.send_signal(signal.SIGTERM)
        try:
            proc.wait(20)
        except Exception:
            proc.kill()
            proc.wait()
    assert proc.returncode == 0
