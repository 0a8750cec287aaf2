"""Optional OpenTelemetry tracing (service/tracing.py): off by default; when on, a request continues the caller's
W3C trace and carries one child span per prediction stage."""

from __future__ import annotations

from pathlib import Path

import pytest
from service_helpers import AppClient, body, demo_maps_dir, road_agent, write_fixture_model

pytest.importorskip("opentelemetry.sdk")
from opentelemetry.sdk.trace.export.in_memory_span_exporter import InMemorySpanExporter  # noqa: E402

TRACE_ID = "4bf92f3577b34da6a3ce929d0e0e4736"
PARENT_ID = "00f067aa0ba902b7"


def _app(tmp_path: Path, exporter: InMemorySpanExporter | None, **settings: object) -> AppClient:
    from service.api import create_app
    from service.settings import Settings

    s = Settings(model_path=write_fixture_model(tmp_path / "m.onnx"), maps_dir=demo_maps_dir(tmp_path / "maps"),
                 warmup_runs=0, **settings)
    return AppClient(create_app(s, span_exporter=exporter))


def test_spans_continue_the_callers_trace_with_one_span_per_stage(tmp_path: Path) -> None:
    exporter = InMemorySpanExporter()
    client = _app(tmp_path, exporter, tracing_enabled=True)
    try:
        exporter.clear()
        r = client.post("/predict", body([road_agent("t1", 0.0)]),
                        headers={"traceparent": f"00-{TRACE_ID}-{PARENT_ID}-01"})
        assert r.status_code == 200
        spans = exporter.get_finished_spans()
        server = [s for s in spans if s.name == "POST /predict"]
        assert len(server) == 1
        srv = server[0]
        assert format(srv.context.trace_id, "032x") == TRACE_ID
        assert srv.parent is not None and format(srv.parent.span_id, "016x") == PARENT_ID
        assert srv.attributes["http.response.status_code"] == 200 and srv.attributes["mmp.agents"] == 1
        stages = [s for s in spans if s.parent is not None and s.parent.span_id == srv.context.span_id]
        assert [s.name for s in stages] == ["validate", "rasterize", "queue", "infer", "filter", "serialize"]
        for s in stages:
            assert srv.start_time <= s.start_time <= s.end_time <= srv.end_time
        assert stages[0].end_time <= stages[1].start_time + 1000  # in order (1 µs slack for the clock conversion)
        # without a traceparent: a new trace
        exporter.clear()
        client.get("/health/live")
        (live,) = exporter.get_finished_spans()
        assert live.name == "GET /health/live" and live.parent is None
    finally:
        client.close()


def test_tracing_is_off_by_default(tmp_path: Path) -> None:
    exporter = InMemorySpanExporter()
    client = _app(tmp_path, exporter)
    try:
        assert client.post("/predict", body([road_agent("t1", 0.0)])).status_code == 200
        assert exporter.get_finished_spans() == ()
        assert client.app.state.mmp.tracing is None
    finally:
        client.close()
