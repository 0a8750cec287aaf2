"""Dashboard compatibility: the /metrics exposition keeps its family names, types, label names and buckets."""

from __future__ import annotations

import math

import pytest
from prometheus_client.parser import text_string_to_metric_families

from service.metrics import CONTENT_TYPE, ServiceMetrics

LATENCY = (0.00025, 0.0005, 0.00075, 0.001, 0.0015, 0.002, 0.003, 0.004, 0.005, 0.0075, 0.01, 0.015, 0.02, 0.03,
           0.05, 0.075, 0.1, 0.15, 0.25, 0.5, 1.0, 2.5, 5.0, 10.0, math.inf)
COUNTS = (1, 2, 4, 8, 16, 32, 64, 128, 256, 512, 1024, math.inf)
DISTANCES = (0.1, 0.25, 0.5, 1.0, 1.5, 2.0, 3.0, 4.0, 6.0, 8.0, 12.0, 16.0, 32.0, math.inf)

#: family -> (type, label names, bucket upper bounds). Counter samples are "<family>_total".
GOLDEN: dict[str, tuple[str, set[str], tuple[float, ...]]] = {
    "mmp_http_requests": ("counter", {"route", "method", "status"}, ()),
    "mmp_http_request_duration_seconds": ("histogram", {"route", "method"}, LATENCY),
    "mmp_stage_duration_seconds": ("histogram", {"stage"}, LATENCY),
    "mmp_inference_batch_agents": ("histogram", set(), COUNTS),
    "mmp_request_agents": ("histogram", set(), COUNTS),
    "mmp_inference_batches": ("counter", set(), ()),
    "mmp_predicted_agents": ("counter", set(), ()),
    "mmp_queue_depth_agents": ("gauge", set(), ()),
    "mmp_preparing_agents": ("gauge", set(), ()),
    "mmp_inflight_requests": ("gauge", set(), ()),
    "mmp_shed_requests": ("counter", {"reason"}, ()),
    "mmp_filter_modes_zeroed": ("counter", set(), ()),
    "mmp_filter_all_modes_failed": ("counter", set(), ()),
    "mmp_prediction_warnings": ("counter", {"code"}, ()),
    "mmp_ready": ("gauge", set(), ()),
    "mmp_model_info": ("gauge", {"name", "version", "sha256"}, ()),
    "mmp_sites_loaded": ("gauge", set(), ()),
    "mmp_map_reloads": ("counter", {"result"}, ()),
    "mmp_model_reloads": ("counter", {"result"}, ()),
    "mmp_transport_refused": ("counter", {"reason"}, ()),
    "mmp_live_scored_predictions": ("counter", {"site", "vehicle_type", "model"}, ()),
    "mmp_live_ade_meters": ("histogram", {"site", "vehicle_type", "model", "mode"}, DISTANCES),
    "mmp_live_displacement_meters": ("histogram", {"site", "vehicle_type", "model", "horizon_s", "mode"}, DISTANCES),
    "mmp_live_misses": ("counter", {"site", "vehicle_type", "model"}, ()),
    "mmp_live_offroad_paths": ("counter", {"site", "vehicle_type", "model"}, ()),
    "mmp_accuracy_drift_ratio": ("gauge", {"site", "model"}, ()),
    "mmp_accuracy_buffer_agents": ("gauge", set(), ()),
    "mmp_accuracy_buffer_bytes": ("gauge", set(), ()),
    "mmp_accuracy_dropped": ("counter", {"reason"}, ()),
    "mmp_stream_vehicles": ("gauge", set(), ()),
    "mmp_stream_buffer_bytes": ("gauge", set(), ()),
    "mmp_shadow_predicted_agents": ("counter", set(), ()),
    "mmp_shadow_skipped": ("counter", {"reason"}, ()),
    "mmp_shadow_model_info": ("gauge", {"name", "version", "sha256"}, ()),
}
SUFFIXES = {"counter": {"_total"}, "gauge": {""}, "histogram": {"_bucket", "_sum", "_count"}}


def _record_one_of_each(m: ServiceMetrics) -> None:
    m.requests.inc(route="/predict", method="POST", status="200")
    m.latency.observe(0.0012, route="/predict", method="POST")
    m.stage.observe(0.003, stage="infer")
    m.batch_agents.observe(16)
    m.request_agents.observe(3)
    m.batches.inc()
    m.agents.inc(3)
    m.queue_depth.set(4)
    m.preparing.set(2)
    m.inflight.inc()
    m.inflight.dec()
    m.shed.inc(reason="queue_full")
    m.zeroed.inc(2)
    m.all_failed.inc()
    m.warnings.inc(code="stale_history")
    m.ready.set(1)
    m.model_info.set(1, name="mtp", version="2", sha256="ab" * 32)
    m.sites.set(3)
    m.map_reloads.inc(result="ok")
    m.model_reloads.inc(result="ok")
    m.transport_refused.inc(reason="header_timeout")
    live = {"site": "pit-1", "vehicle_type": "pickup", "model": "active"}
    m.live_scored.inc(**live)
    m.live_ade.observe(0.7, mode="best", **live)
    m.live_displacement.observe(1.2, horizon_s="6", mode="top", **live)
    m.live_misses.inc(**live)
    m.live_offroad.inc(**live)
    m.accuracy_drift.set(1.3, site="pit-1", model="active")
    m.accuracy_agents.set(10)
    m.accuracy_bytes.set(20_000)
    m.accuracy_dropped.inc(reason="expired")
    m.stream_vehicles.set(3)
    m.stream_bytes.set(1200)
    m.shadow_agents.inc()
    m.shadow_skipped.inc(reason="queue_full")
    m.shadow_model_info.set(1, name="cand", version="3", sha256="cd" * 32)


def test_exposition_matches_the_golden_families() -> None:
    m = ServiceMetrics()
    _record_one_of_each(m)
    families = {f.name: f for f in text_string_to_metric_families(m.render())}
    assert sorted(families) == sorted(GOLDEN)
    for name, (kind, labels, buckets) in GOLDEN.items():
        f = families[name]
        assert f.type == kind, name
        assert f.documentation, name
        assert {s.name for s in f.samples} == {name + suffix for suffix in SUFFIXES[kind]}, name  # no _created
        for s in f.samples:
            assert set(s.labels) - {"le"} == labels, (name, s.labels)
        les = tuple(float(s.labels["le"]) for s in f.samples if s.name.endswith("_bucket"))
        assert les == buckets, name


def test_values_and_content_type() -> None:
    assert CONTENT_TYPE == "text/plain; version=0.0.4; charset=utf-8"
    m = ServiceMetrics()
    _record_one_of_each(m)
    samples = {(s.name, tuple(sorted(s.labels.items()))): s.value
               for f in text_string_to_metric_families(m.render()) for s in f.samples}
    assert samples[("mmp_http_requests_total", (("method", "POST"), ("route", "/predict"), ("status", "200")))] == 1
    assert samples[("mmp_inference_batch_agents_bucket", (("le", "8.0"),))] == 0
    assert samples[("mmp_inference_batch_agents_bucket", (("le", "16.0"),))] == 1
    assert samples[("mmp_inference_batch_agents_sum", ())] == 16
    assert samples[("mmp_predicted_agents_total", ())] == 3
    assert samples[("mmp_inflight_requests", ())] == 0
    assert samples[("mmp_ready", ())] == 1


def test_instances_do_not_share_state() -> None:
    a, b = ServiceMetrics(), ServiceMetrics()  # a second instance registers the same names without a clash
    a.shed.inc(reason="queue_full")
    a.latency.observe(0.5, route="/predict", method="POST")
    a.ready.set(1)
    text_b = b.render()
    assert 'reason="queue_full"' not in text_b and 'route="/predict"' not in text_b
    assert 'mmp_shed_requests_total{reason="queue_full"} 1' in a.render()
    ready_b = next(f for f in text_string_to_metric_families(text_b) if f.name == "mmp_ready")
    assert [s.value for s in ready_b.samples] == [0]


def test_kept_series_count_with_their_labels_and_bad_labels_still_raise() -> None:
    m = ServiceMetrics()
    for status in ("200", "422", "200"):  # the series are kept after the first lookup, per label values
        m.requests.inc(route="/predict", method="POST", status=status)
    m.stage.observe(0.001, stage="validate")
    m.stage.observe(0.003, stage="validate")
    samples = {(s.name, tuple(sorted(s.labels.items()))): s.value
               for f in text_string_to_metric_families(m.render()) for s in f.samples}
    assert samples[("mmp_http_requests_total", (("method", "POST"), ("route", "/predict"), ("status", "200")))] == 2
    assert samples[("mmp_http_requests_total", (("method", "POST"), ("route", "/predict"), ("status", "422")))] == 1
    assert samples[("mmp_stage_duration_seconds_count", (("stage", "validate"),))] == 2
    assert m.stage.child(stage="validate") is m.stage.child(stage="validate")
    for _ in range(2):  # a wrong name raises every time: nothing is kept for it
        with pytest.raises(ValueError):
            m.stage.observe(0.001, stag="validate")
        with pytest.raises(ValueError):
            m.requests.inc(route="/predict")
