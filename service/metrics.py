"""Prometheus metrics, written in the text exposition format (0.0.4) without a client library.

One :class:`Registry` per app (no process-global state, so tests can build many apps).
Counters, gauges and histograms are thread-safe: the event loop, the preparation threads and
the inference worker all record into them. Labels carry route templates, stages, statuses and
reasons — never ids.
"""

from __future__ import annotations

import bisect
import math
import threading
from collections.abc import Callable, Iterable, Sequence

PREFIX = "mmp_"
CONTENT_TYPE = "text/plain; version=0.0.4; charset=utf-8"

#: Seconds. Fine enough below 10 ms to tell 1 ms from 5 ms (and 1.5 ms from 2 ms).
LATENCY_BUCKETS_S: tuple[float, ...] = (
    0.00025, 0.0005, 0.00075, 0.001, 0.0015, 0.002, 0.003, 0.004, 0.005, 0.0075, 0.01, 0.015, 0.02, 0.03,
    0.05, 0.075, 0.1, 0.15, 0.25, 0.5, 1.0, 2.5, 5.0, 10.0,
)
#: Agents per request / per onnxruntime call.
COUNT_BUCKETS: tuple[float, ...] = (1, 2, 4, 8, 16, 32, 64, 128, 256, 512, 1024)

STAGES = ("validate", "rasterize", "queue", "infer", "filter", "serialize")


def _escape(v: str) -> str:
    return v.replace("\\", "\\\\").replace("\n", "\\n").replace('"', '\\"')


def _fmt(v: float) -> str:
    if math.isinf(v):
        return "+Inf" if v > 0 else "-Inf"
    if math.isnan(v):
        return "NaN"
    if v == int(v) and abs(v) < 1e15:
        return str(int(v))
    return repr(float(v))


def _labels(names: Sequence[str], values: Sequence[str], extra: tuple[str, str] | None = None) -> str:
    pairs = [f'{n}="{_escape(v)}"' for n, v in zip(names, values)]
    if extra is not None:
        pairs.append(f'{extra[0]}="{extra[1]}"')
    return "{" + ",".join(pairs) + "}" if pairs else ""


class _Metric:
    kind = ""

    def __init__(self, name: str, help_text: str, labelnames: Sequence[str] = ()) -> None:
        self.name = PREFIX + name
        self.help = help_text
        self.labelnames = tuple(labelnames)
        self._lock = threading.Lock()

    def _key(self, labels: dict[str, str]) -> tuple[str, ...]:
        try:
            if len(labels) == len(self.labelnames):
                return tuple([str(labels[n]) for n in self.labelnames])
        except KeyError:
            pass
        raise ValueError(f"{self.name}: labels {sorted(labels)} != {sorted(self.labelnames)}")

    def header(self) -> list[str]:
        return [f"# HELP {self.name} {self.help}", f"# TYPE {self.name} {self.kind}"]

    def lines(self) -> list[str]:
        raise NotImplementedError


class Counter(_Metric):
    kind = "counter"

    def __init__(self, name: str, help_text: str, labelnames: Sequence[str] = ()) -> None:
        super().__init__(name, help_text, labelnames)
        self._values: dict[tuple[str, ...], float] = {} if labelnames else {(): 0.0}

    def inc(self, amount: float = 1.0, **labels: str) -> None:
        key = self._key(labels)
        with self._lock:
            self._values[key] = self._values.get(key, 0.0) + amount

    def value(self, **labels: str) -> float:
        return self._values.get(self._key(labels), 0.0)

    def lines(self) -> list[str]:
        with self._lock:
            items = sorted(self._values.items())
        return self.header() + [f"{self.name}{_labels(self.labelnames, k)} {_fmt(v)}" for k, v in items]


class Gauge(_Metric):
    kind = "gauge"

    def __init__(
        self, name: str, help_text: str, labelnames: Sequence[str] = (), fn: Callable[[], float] | None = None
    ) -> None:
        super().__init__(name, help_text, labelnames)
        self._values: dict[tuple[str, ...], float] = {}
        self._fn = fn

    def set(self, value: float, **labels: str) -> None:
        with self._lock:
            self._values[self._key(labels)] = float(value)

    def inc(self, amount: float = 1.0, **labels: str) -> None:
        key = self._key(labels)
        with self._lock:
            self._values[key] = self._values.get(key, 0.0) + amount

    def dec(self, amount: float = 1.0, **labels: str) -> None:
        self.inc(-amount, **labels)

    def value(self, **labels: str) -> float:
        if self._fn is not None:
            return float(self._fn())
        return self._values.get(self._key(labels), 0.0)

    def lines(self) -> list[str]:
        if self._fn is not None:
            return self.header() + [f"{self.name} {_fmt(float(self._fn()))}"]
        with self._lock:
            items = sorted(self._values.items()) or ([((), 0.0)] if not self.labelnames else [])
        return self.header() + [f"{self.name}{_labels(self.labelnames, k)} {_fmt(v)}" for k, v in items]


class Histogram(_Metric):
    kind = "histogram"

    def __init__(self, name: str, help_text: str, buckets: Iterable[float], labelnames: Sequence[str] = ()) -> None:
        super().__init__(name, help_text, labelnames)
        self.buckets = tuple(sorted(float(b) for b in buckets))
        self._series: dict[tuple[str, ...], tuple[list[int], list[float]]] = {}  # counts per bucket (+Inf last), [sum]

    def observe(self, value: float, **labels: str) -> None:
        key = self._key(labels)
        i = bisect.bisect_left(self.buckets, value)  # first bucket with value <= le; len() = +Inf
        with self._lock:
            series = self._series.get(key)
            if series is None:
                series = ([0] * (len(self.buckets) + 1), [0.0])
                self._series[key] = series
            series[0][i] += 1
            series[1][0] += value

    def count(self, **labels: str) -> int:
        s = self._series.get(self._key(labels))
        return 0 if s is None else sum(s[0])

    def lines(self) -> list[str]:
        with self._lock:
            items = sorted((k, (list(c), s[0])) for k, (c, s) in self._series.items())
        out = self.header()
        for key, (counts, total) in items:
            cum = 0
            for b, c in zip((*self.buckets, math.inf), counts):
                cum += c
                out.append(f"{self.name}_bucket{_labels(self.labelnames, key, ('le', _fmt(b)))} {cum}")
            out.append(f"{self.name}_sum{_labels(self.labelnames, key)} {_fmt(total)}")
            out.append(f"{self.name}_count{_labels(self.labelnames, key)} {cum}")
        return out


class Registry:
    """Holds metrics in registration order and renders them."""

    def __init__(self) -> None:
        self._metrics: list[_Metric] = []

    def add(self, metric: _Metric) -> _Metric:
        if any(m.name == metric.name for m in self._metrics):
            raise ValueError(f"metric {metric.name} registered twice")
        self._metrics.append(metric)
        return metric

    def render(self) -> str:
        lines: list[str] = []
        for m in self._metrics:
            lines.extend(m.lines())
        return "\n".join(lines) + "\n"


class ServiceMetrics:
    """Every metric the service exports (names carry the ``mmp_`` prefix)."""

    def __init__(self) -> None:
        r = self.registry = Registry()
        self.requests = Counter("http_requests_total", "HTTP requests by route template, method and status.",
                                ("route", "method", "status"))
        self.latency = Histogram("http_request_duration_seconds", "HTTP request latency, seconds, by route template.",
                                 LATENCY_BUCKETS_S, ("route", "method"))
        self.stage = Histogram("stage_duration_seconds",
                               "Per-request time in each prediction stage, seconds: " + ", ".join(STAGES) + ".",
                               LATENCY_BUCKETS_S, ("stage",))
        self.batch_agents = Histogram("inference_batch_agents", "Agents per onnxruntime call.", COUNT_BUCKETS)
        self.request_agents = Histogram("request_agents", "Agents per prediction request.", COUNT_BUCKETS)
        self.batches = Counter("inference_batches_total", "onnxruntime calls.")
        self.agents = Counter("predicted_agents_total", "Agents predicted.")
        self.queue_depth = Gauge("queue_depth_agents", "Agents queued for the inference worker.")
        self.preparing = Gauge("preparing_agents", "Agents admitted and still being validated / rasterized.")
        self.inflight = Gauge("inflight_requests", "HTTP requests being handled.")
        self.shed = Counter("shed_requests_total", "Requests refused with 503, by reason.", ("reason",))
        self.zeroed = Counter("filter_modes_zeroed_total", "Modes whose probability the drivable filter set to zero.")
        self.all_failed = Counter("filter_all_modes_failed_total",
                                  "Agents whose every mode was non-drivable (raw probabilities kept).")
        self.warnings = Counter("prediction_warnings_total", "Warnings attached to predictions, by code.", ("code",))
        self.ready = Gauge("ready", "1 when the service is ready (model and maps loaded, warmed up, not draining).")
        self.model_info = Gauge("model_info", "The loaded model (value 1).", ("name", "version", "sha256"))
        self.sites = Gauge("sites_loaded", "Site maps loaded.")
        self.map_reloads = Counter("map_reloads_total", "Map folder reloads (SIGHUP or POST /admin/reload-maps), by "
                                   "result: ok, or failed (the old maps kept serving).", ("result",))
        self.transport_refused = Counter(
            "transport_refused_total", "Connections the transport answered and closed before the app saw a request, by "
            "reason: header_too_large, header_timeout, body_timeout, connection_limit, evicted.", ("reason",))
        for m in (self.requests, self.latency, self.stage, self.batch_agents, self.request_agents, self.batches,
                  self.agents, self.queue_depth, self.preparing, self.inflight, self.shed, self.zeroed, self.all_failed,
                  self.warnings, self.ready, self.model_info, self.sites, self.map_reloads, self.transport_refused):
            r.add(m)

    def render(self) -> str:
        return self.registry.render()
