"""The HTTP edge, an ASGI middleware in front of the routes: limits, request ids, the token, metrics and access logs."""

from __future__ import annotations

import asyncio
import json
import logging
import re
import time
import uuid
from collections.abc import Sequence
from typing import Any

from fastapi import FastAPI
from starlette.routing import Match
from starlette.types import ASGIApp, Message, Receive, Scope, Send

from service.api.auth import _PROTECTED_PREFIXES, UNAUTHORIZED_DETAIL, token_ok
from service.api.state import AppState

log = logging.getLogger("service.api")
access_log = logging.getLogger("service.access")

REQUEST_ID_RE = re.compile(r"^[A-Za-z0-9._:/+=@-]{1,128}$")
UNMATCHED = "<unmatched>"
_BODY_METHODS = {"POST", "PUT", "PATCH"}


class EdgeMiddleware:
    """Pure ASGI: request id, body limit, in-flight gauge, per-route metrics, one JSON log line, 500 on a crash."""

    def __init__(self, app: ASGIApp, *, fastapi_app: FastAPI, state: AppState) -> None:
        self.app = app
        self.fastapi_app = fastapi_app
        self.state = state
        self._route_cache: dict[str, str] = {}
        self._body_bytes = 0  # request body bytes reserved by requests in progress (MMP_MAX_INFLIGHT_BODY_BYTES)
        self._refusal_headers: dict[int, tuple[tuple[bytes, bytes], ...]] = {
            401: ((b"www-authenticate", b"Bearer"),), 503: ((b"retry-after", str(state.settings.retry_after_s).encode()),)}

    def _route(self, scope: Scope) -> str:
        """The route template for the metrics label (cached per path for templates without parameters)."""
        path = scope.get("path", "")
        cached = self._route_cache.get(path)
        if cached is not None:
            return cached
        for route in self.fastapi_app.router.routes:
            match, _ = route.matches(scope)
            if match != Match.NONE:
                template = str(getattr(route, "path", UNMATCHED))
                if template == path:  # a static route: the cache stays as small as the route table
                    self._route_cache[path] = template
                return template
        return UNMATCHED

    async def __call__(self, scope: Scope, receive: Receive, send: Send) -> None:
        if scope["type"] != "http":
            await self.app(scope, receive, send)
            return
        t0 = time.perf_counter()
        st = self.state
        headers = dict(scope.get("headers") or [])
        raw_id = headers.get(b"x-request-id", b"").decode("latin-1")
        rid = raw_id if REQUEST_ID_RE.match(raw_id) else uuid.uuid4().hex
        ctx: dict[str, Any] = {"request_id": rid}
        scope["mmp"] = ctx
        method = scope["method"]
        route = self._route(scope)
        status = [500]
        started = [False]

        async def send_wrapped(message: Message) -> None:
            if message["type"] == "http.response.start":
                status[0] = int(message["status"])
                started[0] = True
                message["headers"] = [*message.get("headers", []), (b"x-request-id", rid.encode("latin-1"))]
            await send(message)

        st.metrics.inflight.inc()
        reserved = 0
        try:
            app_receive = receive
            refusal = self._refuse_from_headers(method, scope["path"], headers)
            if refusal is not None:
                code, detail = refusal
                await self._send_json(send_wrapped, code, {"detail": detail, "request_id": rid}, close=True,
                                      headers=self._refusal_headers.get(code, ()))
                return
            if method in _BODY_METHODS:
                body_or_error = await self._read_body(headers, receive)
                reserved = body_or_error[1]
                got = body_or_error[0]
                if got is None:  # the client went away (or the transport cut it off) before its body was complete
                    return
                if isinstance(got, tuple):
                    code, detail = got
                    extra: dict[str, Any] = {"reason": "body_budget"} if code == 503 else {}
                    await self._send_json(send_wrapped, code, {"detail": detail, "request_id": rid, **extra}, close=True,
                                          headers=self._refusal_headers.get(code, ()))
                    return
                app_receive = _replay(got, receive)
            await self.app(scope, app_receive, send_wrapped)
        except asyncio.CancelledError:
            # uvicorn cancels requests still running when the graceful-shutdown timeout ends; answer them in JSON
            # (its own answer would be a plain-text 500).
            if not started[0]:
                st.metrics.shed.inc(reason="stopping")
                await self._send_json(send_wrapped, 503, {
                    "detail": "the service is shutting down and this request could not finish in time; retry on "
                              "another instance", "reason": "stopping", "request_id": rid}, close=True,
                    headers=self._refusal_headers[503])
        except Exception:
            log.exception("unhandled error", extra={"request_id": rid, "route": route})
            if not started[0]:
                await self._send_json(send_wrapped, 500, {"detail": "internal error", "request_id": rid})
        finally:
            self._body_bytes -= reserved
            st.metrics.inflight.dec()
            dt = time.perf_counter() - t0
            st.metrics.requests.inc(route=route, method=method, status=str(status[0]))
            st.metrics.latency.observe(dt, route=route, method=method)
            if st.tracing is not None:
                try:
                    st.tracing.record(headers, method, route, status[0], t0, t0 + dt, ctx.get("_stages", ()),
                                      {k: v for k, v in ctx.items() if not k.startswith("_")})
                except Exception:  # tracing must never fail a request
                    log.warning("tracing: recording a request failed", exc_info=True)
            if st.settings.access_log:
                client = scope.get("client")
                access_log.info("request", extra={
                    "request_id": rid, "method": method, "route": route, "path": scope.get("path"), "status": status[0],
                    "duration_ms": round(dt * 1000.0, 3), "client": f"{client[0]}:{client[1]}" if client else None,
                    **{k: v for k, v in ctx.items() if k != "request_id" and not k.startswith("_")},
                })

    def _refuse_from_headers(self, method: str, path: str, headers: dict[bytes, bytes]) -> tuple[int, str] | None:
        """401 (the token: the one check, for every method on the protected routes) and 415 (a Content-Encoding on a
        body) are decided from the headers alone, before a byte of the body is read, so a client without the token
        cannot make the service hold its body."""
        settings = self.state.settings
        if settings.api_token is not None and path.startswith(_PROTECTED_PREFIXES):
            if not token_ok(settings, headers.get(b"authorization", b"").decode("latin-1")):
                return 401, UNAUTHORIZED_DETAIL
        if method not in _BODY_METHODS:
            return None
        encoding = headers.get(b"content-encoding", b"").decode("latin-1").strip()
        if encoding and encoding.lower() != "identity":
            return 415, (f"Content-Encoding {encoding!r} is not supported; send the body uncompressed "
                         "(Content-Encoding absent or 'identity')")
        return None

    async def _read_body(self, headers: dict[bytes, bytes], receive: Receive) -> tuple[bytes | tuple[int, str] | None, int]:
        """(the whole body, or (413 | 503, message), or None when the client disconnected; bytes reserved).

        Refuses from Content-Length before reading, else while counting. The bytes reserved against
        ``MMP_MAX_INFLIGHT_BODY_BYTES`` (the declared length up front, else as chunks arrive) are given back by the
        caller when the request ends.
        """
        settings = self.state.settings
        limit = settings.max_body_bytes
        budget = settings.max_inflight_body_bytes
        cl = headers.get(b"content-length")
        reserved = 0
        if cl is not None:
            try:
                declared = int(cl)
            except ValueError:
                declared = -1
            if declared > limit:
                return (413, f"request body of {declared} bytes exceeds the {limit} byte limit (MMP_MAX_BODY_BYTES)"), 0
            if declared > 0:
                if self._body_bytes + declared > budget:
                    return (503, self._budget_detail(budget)), 0
                self._body_bytes += declared
                reserved = declared
        chunks: list[bytes] = []
        size = 0
        while True:
            message = await receive()
            if message["type"] == "http.disconnect":
                return None, reserved
            chunk = message.get("body", b"")
            size += len(chunk)
            if size > limit:
                return (413, f"request body exceeds the {limit} byte limit (MMP_MAX_BODY_BYTES)"), reserved
            if size > reserved:  # no Content-Length (chunked): reserve as the bytes arrive
                if self._body_bytes + (size - reserved) > budget:
                    return (503, self._budget_detail(budget)), reserved
                self._body_bytes += size - reserved
                reserved = size
            chunks.append(chunk)
            if not message.get("more_body", False):
                break
        return b"".join(chunks), reserved

    def _budget_detail(self, budget: int) -> str:
        self.state.metrics.shed.inc(reason="body_budget")
        return (f"request bodies in progress already hold {self._body_bytes} of the {budget} bytes allowed "
                "(MMP_MAX_INFLIGHT_BODY_BYTES); retry later")

    @staticmethod
    async def _send_json(send: Send, status: int, body: dict[str, Any], close: bool = False,
                         headers: Sequence[tuple[bytes, bytes]] = ()) -> None:
        data = json.dumps(body).encode()
        out = [(b"content-type", b"application/json"), (b"content-length", str(len(data)).encode()), *headers]
        if close:
            out.append((b"connection", b"close"))
        await send({"type": "http.response.start", "status": status, "headers": out})
        await send({"type": "http.response.body", "body": data})


def _replay(body: bytes, receive: Receive) -> Receive:
    sent = False

    async def replay() -> Message:
        nonlocal sent
        if not sent:
            sent = True
            return {"type": "http.request", "body": body, "more_body": False}
        return await receive()

    return replay
