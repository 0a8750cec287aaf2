"""The HTTP transport: uvicorn's httptools protocol with a limit on every resource a client controls.

uvicorn bounds none of these for its httptools parser (h11's ``h11_max_incomplete_event_size`` applies to h11
only; ``limit_concurrency`` answers 503 only once a request's headers have arrived, so it cannot stop idle or
half-sent connections from holding file descriptors). The limits live here, at the edge, per connection:

- **Header bytes** (``MMP_MAX_HEADER_BYTES``, default 16 KiB per request line + header block): counted while the
  block arrives, so an 8 MiB header value is refused after at most one socket read (≤ 256 KiB) past the limit:
  ``431`` and the connection is closed.
- **Header timeout** (``MMP_HEADER_TIMEOUT_S``): a new connection must complete its first request's headers within
  it, and so must every later request on a keep-alive connection from its first byte: ``408``, closed. An idle
  keep-alive connection is closed after ``MMP_KEEP_ALIVE_S`` as before.
- **Body timeout** (``MMP_BODY_TIMEOUT_S``): a total deadline from the end of the headers to the last body byte,
  however slowly the bytes trickle in: ``408``, closed.
- **Connections** (``MMP_MAX_CONNECTIONS`` per process, lowered at start-up to what the file-descriptor limit
  allows): at the cap a new connection evicts the connection that has been waiting longest without a request in
  progress (headers still arriving or never sent, then idle keep-alive); when every connection has a request in
  progress, the new one gets ``503`` + ``Retry-After`` and is closed. The process never runs out of descriptors,
  so ``accept()`` never fails and probes keep getting in.

Every refusal is a small JSON body (``detail``, ``reason``) with ``connection: close``, counted in
``mmp_transport_refused_total{reason}`` and logged at most once per reason every ``LOG_EVERY_S`` seconds (with the
count since the last line), so an attack cannot flood the log.
"""

from __future__ import annotations

import asyncio
import json
import logging
import time
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

from uvicorn.protocols.http.httptools_impl import HttpToolsProtocol

log = logging.getLogger(__name__)

LOG_EVERY_S = 10.0
# asyncio accepts up to the listen backlog's count of connections in one event-loop step, and a connection closed
# by the cap gives its descriptor back only a few steps later: the backlog is kept small so those few steps'
# worth of descriptors (4 batches) fit in the reserve below.
ACCEPT_BATCH = 64
# Descriptors the process keeps for itself besides client connections (listening socket, event-loop self-pipe,
# epoll, log files, the model and map files while they are read, onnxruntime and thread-pool internals), plus
# the connections accepted but not yet closed by the cap.
FD_RESERVE = 64 + 4 * ACCEPT_BATCH
# Fixed bytes per header line ("name: value\r\n") and for the request line ("METHOD  HTTP/1.1\r\n") and the final CRLF.
_PER_HEADER = 4
_REQUEST_LINE = 20

REASONS = ("header_too_large", "header_timeout", "body_timeout", "connection_limit", "evicted")


@dataclass(frozen=True)
class TransportLimits:
    """Per-process transport limits (see the module docstring); seconds and bytes as named."""

    max_header_bytes: int
    header_timeout_s: float
    body_timeout_s: float
    max_connections: int
    retry_after_s: int = 1


class RefusalLog:
    """Counts refusals by reason; logs at most one line per reason every ``every_s`` seconds."""

    def __init__(self, on_refuse: Callable[[str], None] | None = None, every_s: float = LOG_EVERY_S) -> None:
        self._on_refuse = on_refuse
        self._every_s = every_s
        self._last: dict[str, float] = {}
        self._since: dict[str, int] = {}

    def __call__(self, reason: str, client: str | None, detail: str) -> None:
        if self._on_refuse is not None:
            self._on_refuse(reason)
        self._since[reason] = self._since.get(reason, 0) + 1
        now = time.monotonic()
        if now - self._last.get(reason, -1e9) >= self._every_s:
            log.warning("connection refused by a transport limit", extra={
                "reason": reason, "client": client, "detail": detail, "count_since_last_line": self._since[reason]})
            self._last[reason] = now
            self._since[reason] = 0


def _json_response(status: int, phrase: str, body: dict[str, Any], retry_after_s: int | None = None) -> bytes:
    data = json.dumps(body).encode()
    head = [f"HTTP/1.1 {status} {phrase}", "content-type: application/json", f"content-length: {len(data)}",
            "connection: close"]
    if retry_after_s is not None:
        head.append(f"retry-after: {retry_after_s}")
    return ("\r\n".join(head) + "\r\n\r\n").encode() + data


def protocol_class(limits: TransportLimits, refusals: RefusalLog) -> type[HttpToolsProtocol]:
    """A :class:`LimitedHttpToolsProtocol` subclass bound to ``limits`` (uvicorn's ``Config(http=...)`` takes a class)."""
    return type("BoundLimitedHttpToolsProtocol", (LimitedHttpToolsProtocol,), {"limits": limits, "refusals": refusals})


class LimitedHttpToolsProtocol(HttpToolsProtocol):
    """uvicorn's httptools protocol plus the limits of the module docstring. Bind it with :func:`protocol_class`."""

    limits: TransportLimits
    refusals: RefusalLog

    def __init__(self, *args: Any, **kwargs: Any) -> None:
        super().__init__(*args, **kwargs)
        self._refused = False
        self._in_headers = False  # a request has begun and its header block is not complete
        self._in_body = False  # its headers are complete and its body is not
        self._header_bytes = 0  # bytes of the incomplete header block received so far (see data_received)
        self._any_byte = False
        self._last_active = time.monotonic()
        self._header_timer: asyncio.TimerHandle | None = None
        self._body_timer: asyncio.TimerHandle | None = None

    # ---- connection lifecycle

    def connection_made(self, transport: asyncio.Transport) -> None:  # type: ignore[override]
        super().connection_made(transport)
        self._last_active = time.monotonic()
        if len(self.connections) > self.limits.max_connections:
            victim = self._evictable()
            if victim is None:
                self._refuse("connection_limit", 503, "Service Unavailable",
                             f"the service holds its maximum of {self.limits.max_connections} connections, each with a "
                             "request in progress (MMP_MAX_CONNECTIONS); retry later", retry=True)
                return
            victim._evict()
        self._header_timer = self.loop.call_later(self.limits.header_timeout_s, self._header_timeout)

    def connection_lost(self, exc: Exception | None) -> None:
        self._cancel_timers()
        super().connection_lost(exc)

    def _cancel_timers(self) -> None:
        for timer in (self._header_timer, self._body_timer):
            if timer is not None:
                timer.cancel()
        self._header_timer = self._body_timer = None

    def _busy(self) -> bool:
        """A request is in progress: its headers are complete and its response is not."""
        return self.cycle is not None and not self.cycle.response_complete

    def _evict_rank(self) -> tuple[int, float]:
        # headers still arriving, or nothing sent yet: first; idle keep-alive (served before): second
        return (0 if (self._in_headers or not self._any_byte) else 1, self._last_active)

    def _evictable(self) -> LimitedHttpToolsProtocol | None:
        best: LimitedHttpToolsProtocol | None = None
        for conn in self.connections:
            if conn is self or not isinstance(conn, LimitedHttpToolsProtocol) or conn._refused or conn._busy():
                continue
            if best is None or conn._evict_rank() < best._evict_rank():
                best = conn
        return best

    def _evict(self) -> None:
        self.refusals("evicted", self._client_str(), "closed to make room for a new connection (MMP_MAX_CONNECTIONS)")
        self._refused = True
        self._cancel_timers()
        if self._in_headers:
            self._write_close(_json_response(503, "Service Unavailable", {
                "detail": "connection closed to make room for a new one: its request headers did not complete",
                "reason": "connection_limit"}, self.limits.retry_after_s))
        else:
            self.transport.close()

    # ---- refusals

    def _client_str(self) -> str | None:
        return f"{self.client[0]}:{self.client[1]}" if self.client else None

    def _write_close(self, data: bytes) -> None:
        if not self.transport.is_closing():
            self.transport.write(data)
            self.transport.close()

    def _refuse(self, reason: str, status: int, phrase: str, detail: str, retry: bool = False) -> None:
        """Answer ``status`` with a JSON body (unless a response already started) and close the connection."""
        if self._refused:
            return
        self._refused = True
        self._cancel_timers()
        self.refusals(reason, self._client_str(), detail)
        cycle = self.cycle
        if cycle is not None and not cycle.response_complete:
            started = cycle.response_started
            cycle.disconnected = True  # the app's later sends are dropped, its receive() sees a disconnect
            cycle.message_event.set()
            if started:
                self.transport.close()
                return
        self._write_close(_json_response(status, phrase, {"detail": detail, "reason": reason},
                                         self.limits.retry_after_s if retry else None))

    def _header_timeout(self) -> None:
        self._header_timer = None
        if self._refused or self._busy():
            return
        if not self._in_headers:  # never sent a byte of a request: nothing to answer
            self._refused = True
            self.refusals("header_timeout", self._client_str(), "no request within the header timeout")
            self.transport.close()
            return
        self._refuse("header_timeout", 408, "Request Timeout",
                     f"request headers did not complete within {self.limits.header_timeout_s:g} s (MMP_HEADER_TIMEOUT_S)")

    def _body_timeout(self) -> None:
        self._body_timer = None
        if self._refused or self.cycle is None or not self.cycle.more_body:
            return
        self._refuse("body_timeout", 408, "Request Timeout",
                     f"request body did not complete within {self.limits.body_timeout_s:g} s of its headers "
                     "(MMP_BODY_TIMEOUT_S)")

    def _too_large(self, size: int) -> None:
        self._refuse("header_too_large", 431, "Request Header Fields Too Large",
                     f"request line and headers of {size} bytes or more exceed the {self.limits.max_header_bytes} "
                     "byte limit (MMP_MAX_HEADER_BYTES)")

    # ---- parser input and callbacks

    def data_received(self, data: bytes) -> None:
        if self._refused:
            return
        self._any_byte = True
        self._last_active = time.monotonic()
        # Every byte of this chunk belongs to an incomplete header block if the chunk started in one (or on an idle
        # connection) and the block is still incomplete after it. A chunk that ends a body and starts the next
        # request is not counted (at most one socket read of undercount; completed blocks are measured exactly).
        whole_chunk_is_headers = self._in_headers or not self._in_body
        super().data_received(data)
        if self._refused or not self._in_headers:
            return
        if whole_chunk_is_headers:
            self._header_bytes += len(data)
            if self._header_bytes > self.limits.max_header_bytes:
                self._too_large(self._header_bytes)

    def on_message_begin(self) -> None:
        if self._refused:
            return
        self._in_headers = True
        self._header_bytes = 0
        if self._header_timer is None:  # a later request on a keep-alive connection: its headers are timed too
            self._header_timer = self.loop.call_later(self.limits.header_timeout_s, self._header_timeout)
        super().on_message_begin()

    def on_url(self, url: bytes) -> None:
        if not self._refused:
            super().on_url(url)

    def on_header(self, name: bytes, value: bytes) -> None:
        if not self._refused:
            super().on_header(name, value)

    def on_headers_complete(self) -> None:
        if self._refused:
            return
        self._in_headers = False
        if self._header_timer is not None:
            self._header_timer.cancel()
            self._header_timer = None
        size = _REQUEST_LINE + len(self.url) + sum(len(n) + len(v) + _PER_HEADER for n, v in self.headers)
        if size > self.limits.max_header_bytes:
            self._too_large(size)
            return
        super().on_headers_complete()
        self._in_body = True
        self._body_timer = self.loop.call_later(self.limits.body_timeout_s, self._body_timeout)

    def on_body(self, body: bytes) -> None:
        if not self._refused:
            super().on_body(body)

    def on_message_complete(self) -> None:
        if self._refused:
            return
        self._in_body = False
        if self._body_timer is not None:
            self._body_timer.cancel()
            self._body_timer = None
        super().on_message_complete()

    def on_response_complete(self) -> None:
        self._last_active = time.monotonic()
        super().on_response_complete()
