"""Prometheus metrics, on ``prometheus_client``, in the text exposition format (0.0.4).

One :class:`prometheus_client.CollectorRegistry` per app (never the library's process-global default registry, so
tests can build many apps). ``prometheus_client`` metrics are thread-safe: the event loop, the preparation threads
and the inference worker all record into them. Labels carry route templates, stages, statuses and reasons — never
ids.

Exposed names: a counter registered as ``mmp_x_total`` is the family ``mmp_x`` with the sample ``mmp_x_total``
(``prometheus_client`` strips and re-appends the suffix). The per-series ``_created`` samples that
``prometheus_client`` adds to counters and histograms are dropped by this module's registry (per registry, not with
the process-global ``disable_created_metrics()``), so the exposition holds only ``_total``, ``_bucket``, ``_sum``,
``_count`` and gauge samples.

The wrappers below take labels as keyword arguments (``inc(route=..., status=...)``, ``observe(dt, stage=...)``)
so that call sites record in one call instead of ``.labels(...).inc()``; a missing or unknown label raises
``ValueError``.
"""

from __future__ import annotations

from collections.abc import Iterable, Iterator, Sequence
from typing import Any

import prometheus_client as prom
from prometheus_client.metrics_core import Metric

PREFIX = "mmp_"
#: What ``GET /metrics`` answers with (``prometheus_client.generate_latest`` writes this format).
CONTENT_TYPE = "text/plain; version=0.0.4; charset=utf-8"

#: Seconds. Fine enough below 10 ms to tell 1 ms from 5 ms (and 1.5 ms from 2 ms).
LATENCY_BUCKETS_S: tuple[float, ...] = (
    0.00025, 0.0005, 0.00075, 0.001, 0.0015, 0.002, 0.003, 0.004, 0.005, 0.0075, 0.01, 0.015, 0.02, 0.03,
    0.05, 0.075, 0.1, 0.15, 0.25, 0.5, 1.0, 2.5, 5.0, 10.0,
)
#: Agents per request / per onnxruntime call.
COUNT_BUCKETS: tuple[float, ...] = (1, 2, 4, 8, 16, 32, 64, 128, 256, 512, 1024)

#: Metres: live displacement and ADE of scored predictions (service/accuracy.py).
DISTANCE_BUCKETS_M: tuple[float, ...] = (0.1, 0.25, 0.5, 1.0, 1.5, 2.0, 3.0, 4.0, 6.0, 8.0, 12.0, 16.0, 32.0)

STAGES = ("validate", "rasterize", "queue", "infer", "filter", "serialize")


class _Registry(prom.CollectorRegistry):
    """A registry whose collection leaves out the ``<family>_created`` samples."""

    def collect(self) -> Iterator[Metric]:
        for family in super().collect():
            created = family.name + "_created"
            family.samples = [s for s in family.samples if s.name != created]
            yield family


class _Series:
    """The series of a labelled metric by label values, kept after the first lookup: ``labels()`` takes the metric's
    lock and checks the names on every call, a few µs per record on the request path. Counters and histograms never
    drop a series, so a kept one stays the metric's own."""

    def __init__(self, metric: Any) -> None:
        self._metric = metric
        self._series: dict[tuple[tuple[str, str], ...], Any] = {}

    def _child(self, labels: dict[str, str]) -> Any:
        if not labels:
            return self._metric
        key = tuple(labels.items())
        series = self._series.get(key)
        if series is None:  # unknown or missing names raise here, and nothing is kept
            series = self._series[key] = self._metric.labels(**labels)
        return series


class Counter(_Series):
    def __init__(self, registry: prom.CollectorRegistry, name: str, help_text: str,
                 labelnames: Sequence[str] = ()) -> None:
        super().__init__(prom.Counter(PREFIX + name, help_text, labelnames, registry=registry))

    def inc(self, amount: float = 1.0, **labels: str) -> None:
        self._child(labels).inc(amount)

    def child(self, **labels: str) -> Any:
        """The series of ``labels``, to keep and update without the label lookup (hot paths)."""
        return self._child(labels)


class Gauge:
    def __init__(self, registry: prom.CollectorRegistry, name: str, help_text: str,
                 labelnames: Sequence[str] = ()) -> None:
        self._metric = prom.Gauge(PREFIX + name, help_text, labelnames, registry=registry)
        self._labelnames = tuple(labelnames)

    def remove(self, **labels: str) -> None:
        """Drop one label set's series (a no-op when it is not there)."""
        try:
            self._metric.remove(*(labels[n] for n in self._labelnames))
        except KeyError:
            pass

    def set(self, value: float, **labels: str) -> None:
        (self._metric.labels(**labels) if labels else self._metric).set(value)

    def inc(self, amount: float = 1.0, **labels: str) -> None:
        (self._metric.labels(**labels) if labels else self._metric).inc(amount)

    def dec(self, amount: float = 1.0, **labels: str) -> None:
        (self._metric.labels(**labels) if labels else self._metric).dec(amount)


class Histogram(_Series):
    def __init__(self, registry: prom.CollectorRegistry, name: str, help_text: str, buckets: Iterable[float],
                 labelnames: Sequence[str] = ()) -> None:
        super().__init__(prom.Histogram(PREFIX + name, help_text, labelnames, registry=registry,
                                        buckets=sorted(float(b) for b in buckets)))

    def observe(self, value: float, **labels: str) -> None:
        self._child(labels).observe(value)

    def child(self, **labels: str) -> Any:
        """The series of ``labels``, to keep and update without the label lookup (hot paths)."""
        return self._child(labels)


class ServiceMetrics:
    """Every metric the service exports (names carry the ``mmp_`` prefix), in its own registry."""

    def __init__(self) -> None:
        r = self.registry = _Registry()
        self.requests = Counter(r, "http_requests_total", "HTTP requests by route template, method and status.",
                                ("route", "method", "status"))
        self.latency = Histogram(r, "http_request_duration_seconds",
                                 "HTTP request latency, seconds, by route template.", LATENCY_BUCKETS_S,
                                 ("route", "method"))
        self.stage = Histogram(r, "stage_duration_seconds",
                               "Per-request time in each prediction stage, seconds: " + ", ".join(STAGES) + ".",
                               LATENCY_BUCKETS_S, ("stage",))
        self.batch_agents = Histogram(r, "inference_batch_agents", "Agents per onnxruntime call.", COUNT_BUCKETS)
        self.request_agents = Histogram(r, "request_agents", "Agents per prediction request.", COUNT_BUCKETS)
        self.batches = Counter(r, "inference_batches_total", "onnxruntime calls.")
        self.agents = Counter(r, "predicted_agents_total", "Agents predicted.")
        self.queue_depth = Gauge(r, "queue_depth_agents", "Agents queued for the inference worker.")
        self.preparing = Gauge(r, "preparing_agents", "Agents admitted and still being validated / rasterized.")
        self.inflight = Gauge(r, "inflight_requests", "HTTP requests being handled.")
        self.shed = Counter(r, "shed_requests_total", "Requests refused with 503, by reason.", ("reason",))
        self.zeroed = Counter(r, "filter_modes_zeroed_total",
                              "Modes whose probability the drivable filter set to zero.")
        self.all_failed = Counter(r, "filter_all_modes_failed_total",
                                  "Agents whose every mode was non-drivable (raw probabilities kept).")
        self.warnings = Counter(r, "prediction_warnings_total", "Warnings attached to predictions, by code.",
                                ("code",))
        self.ready = Gauge(r, "ready", "1 when the service is ready (model and maps loaded, warmed up, not draining).")
        self.model_info = Gauge(r, "model_info", "The model serving (value 1; a swapped-out model's series is "
                                "removed).", ("name", "version", "sha256"))
        self.sites = Gauge(r, "sites_loaded", "Site maps loaded.")
        self.map_reloads = Counter(r, "map_reloads_total", "Map folder reloads (SIGHUP or POST /admin/reload-maps), "
                                   "by result: ok, or failed (the old maps kept serving).", ("result",))
        self.model_reloads = Counter(r, "model_reloads_total", "Model file reloads (SIGHUP or POST "
                                     "/admin/reload-model), by result: ok (swapped, or the file was unchanged), or "
                                     "failed (the old model kept serving).", ("result",))
        self.transport_refused = Counter(
            r, "transport_refused_total", "Connections the transport answered and closed before the app saw a "
            "request, by reason: header_too_large, header_timeout, body_timeout, connection_limit, evicted.",
            ("reason",))

        # ---- live accuracy (service/accuracy.py): labels are site, vehicle type, horizon and model role, never ids
        live = ("site", "vehicle_type", "model")
        self.live_scored = Counter(r, "live_scored_predictions_total", "Predictions scored against where the vehicle "
                                   "went next, by site, vehicle type and model (active, shadow).", live)
        self.live_ade = Histogram(r, "live_ade_meters", "ADE of scored predictions over their observed steps, metres, "
                                  "by mode: best (minADE) or top (the most probable mode).", DISTANCE_BUCKETS_M,
                                  (*live, "mode"))
        self.live_displacement = Histogram(
            r, "live_displacement_meters", "Displacement of scored predictions at a horizon (2, 4, 6 s), metres, by "
            "mode: best (the closest mode at that time) or top (the most probable mode).", DISTANCE_BUCKETS_M,
            (*live, "horizon_s", "mode"))
        self.live_misses = Counter(r, "live_misses_total", "Scored predictions whose best mode ended more than 2 m "
                                   "from where the vehicle was at the final time.", live)
        self.live_offroad = Counter(r, "live_offroad_paths_total", "Scored predictions whose realised path left the "
                                    "site's drivable ground (a map out of date, or a position feed in error).", live)
        self.accuracy_drift = Gauge(r, "accuracy_drift_ratio", "Live minADE over the rolling window divided by the "
                                    "model's offline minADE from its metadata, by site and model role.",
                                    ("site", "model"))
        self.accuracy_agents = Gauge(r, "accuracy_buffer_agents", "Agents whose recent predictions the live-accuracy "
                                     "buffer holds.")
        self.accuracy_bytes = Gauge(r, "accuracy_buffer_bytes", "Estimated memory of the live-accuracy buffer, bytes.")
        self.accuracy_dropped = Counter(
            r, "accuracy_dropped_total", "Predictions (or scoring jobs) the live-accuracy buffer let go unscored, by "
            "reason: queue_full, per_agent_limit, agent_limit, expired, clock_reset, unobserved, error.", ("reason",))
        self.stream_vehicles = Gauge(r, "stream_vehicles", "Streamed vehicles in the track buffer, all sites (read at "
                                     "scrape time).")
        self.stream_bytes = Gauge(r, "stream_buffer_bytes", "Estimated memory of the streamed-position track buffer, "
                                  "bytes (read at scrape time).")
        self.shadow_agents = Counter(r, "shadow_predicted_agents_total", "Agents the shadow model predicted.")
        self.shadow_skipped = Counter(r, "shadow_skipped_total", "Sampled requests the shadow model did not run, by "
                                      "reason: queue_full, spec_mismatch, error.", ("reason",))
        self.shadow_model_info = Gauge(r, "shadow_model_info", "The shadow model (value 1), when one is loaded.",
                                       ("name", "version", "sha256"))

    def render(self) -> str:
        return prom.generate_latest(self.registry).decode("utf-8")
