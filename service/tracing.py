"""Optional OpenTelemetry tracing (off by default: ``MMP_TRACING_ENABLED``).

When on, every HTTP request becomes a SERVER span that continues the caller's trace (W3C ``traceparent`` /
``tracestate`` headers, the TraceContext propagator), with one child span per prediction stage the request went
through: ``validate``, ``rasterize``, ``queue``, ``infer``, ``filter``, ``serialize`` (the stages of
``mmp_stage_duration_seconds``). Spans are built after the response from the timestamps the request path already
takes (``time.perf_counter`` at each stage boundary), so tracing adds no work inside the stages and nothing at all
when it is off. They are exported in batches by the SDK's ``BatchSpanProcessor`` over OTLP/HTTP to
``MMP_TRACING_OTLP_ENDPOINT`` (e.g. ``http://otel-collector:4318/v1/traces``).

The SDK and exporter are the ``[tracing]`` extra (``pip install 'mine-motion-prediction[tracing]'``); the serving
image does not include them (add their pins to ``deploy/docker/requirements.txt`` for an image that traces).
Enabling tracing without them installed fails at start-up with a message saying so.
"""

from __future__ import annotations

import logging
import time
from collections.abc import Iterable
from typing import Any

log = logging.getLogger(__name__)


class Tracing:
    """A tracer provider and what the edge needs to record one request."""

    def __init__(self, service_name: str, endpoint: str | None, exporter: Any = None) -> None:
        try:
            from opentelemetry.sdk.resources import Resource
            from opentelemetry.sdk.trace import TracerProvider
            from opentelemetry.sdk.trace.export import BatchSpanProcessor, SimpleSpanProcessor
            from opentelemetry.trace.propagation.tracecontext import TraceContextTextMapPropagator
        except ImportError as exc:
            raise RuntimeError("MMP_TRACING_ENABLED needs the OpenTelemetry SDK: pip install "
                               "'mine-motion-prediction[tracing]'") from exc
        self.provider = TracerProvider(resource=Resource.create({"service.name": service_name}))
        if exporter is not None:  # tests: an in-memory exporter, spans visible at once
            self.provider.add_span_processor(SimpleSpanProcessor(exporter))
        else:
            from opentelemetry.exporter.otlp.proto.http.trace_exporter import OTLPSpanExporter

            self.provider.add_span_processor(BatchSpanProcessor(OTLPSpanExporter(endpoint=endpoint)))
        self.tracer = self.provider.get_tracer("service")
        self.propagator = TraceContextTextMapPropagator()
        # perf_counter → epoch ns, fixed at start (drift over a process's life is far below a span's resolution)
        self._offset_ns = time.time_ns() - time.perf_counter_ns()

    def _ns(self, perf_s: float) -> int:
        return int(perf_s * 1e9) + self._offset_ns

    def record(self, headers: dict[bytes, bytes], method: str, route: str, status: int, start_s: float, end_s: float,
               stages: Iterable[tuple[str, float, float]], attributes: dict[str, Any]) -> None:
        """One request: the SERVER span (parent: the ``traceparent`` header, when valid) and its stages' spans."""
        from opentelemetry import trace

        carrier = {k.decode("latin-1"): v.decode("latin-1") for k, v in headers.items()
                   if k in (b"traceparent", b"tracestate")}
        parent = self.propagator.extract(carrier)
        span = self.tracer.start_span(f"{method} {route}", context=parent, kind=trace.SpanKind.SERVER,
                                      start_time=self._ns(start_s))
        span.set_attribute("http.request.method", method)
        span.set_attribute("http.route", route)
        span.set_attribute("http.response.status_code", status)
        for k, v in attributes.items():
            if isinstance(v, (str, int, float, bool)):
                span.set_attribute(f"mmp.{k}", v)
        if status >= 500:
            span.set_status(trace.Status(trace.StatusCode.ERROR))
        ctx = trace.set_span_in_context(span)
        for name, s, e in stages:
            child = self.tracer.start_span(name, context=ctx, start_time=self._ns(s))
            child.end(end_time=self._ns(e))
        span.end(end_time=self._ns(end_s))

    def shutdown(self) -> None:
        try:
            self.provider.shutdown()
        except Exception:  # an unreachable collector must not break shutdown
            log.warning("tracing: exporter shutdown failed", exc_info=True)
