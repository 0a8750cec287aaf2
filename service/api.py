"""The FastAPI application: thin routes, the HTTP edge (limits, request ids, metrics, logs) and error mapping.

``create_app(settings)`` builds an app whose lifespan loads the model and the maps (unless
``resources`` are handed in, as ``python -m service`` does after checking them), starts the
inference worker and warms the model up in the background; ``/health/ready`` turns 200 when
that is done and 503 again once draining starts.

Status codes: 200; 404 unknown ``site_id``; 413 body over ``MMP_MAX_BODY_BYTES`` (refused from
Content-Length or while counting the streamed bytes, before any parsing) or more agents than
``MMP_MAX_AGENTS_PER_REQUEST``; 415 a body that is not ``application/json``; 422 schema and
meaning errors (FastAPI's ``detail`` list); 503 + ``Retry-After`` when not ready or overloaded.
401 + ``WWW-Authenticate: Bearer`` when ``MMP_API_TOKEN`` is set and the token is missing or wrong (``/predict``,
``/v1/render``, ``/admin/*``; probes, ``/metrics``, ``/v1/model``, ``/v1/sites`` stay open); 403 admin calls while
no token is set; 409 a map reload that found a bad file (the loaded maps keep serving).
A 500 means a fault of the service, never of the request.
"""

from __future__ import annotations

import asyncio
import gc
import hashlib
import hmac
import json
import logging
import os
import re
import threading
import time
import uuid
from collections.abc import AsyncIterator, Awaitable, Callable, Sequence
from concurrent.futures import ThreadPoolExecutor
from contextlib import asynccontextmanager
from dataclasses import dataclass, field
from typing import Annotated, Any

from fastapi import Depends, FastAPI, Request
from fastapi.openapi.utils import get_openapi
from fastapi.responses import JSONResponse, Response
from starlette.routing import Match
from starlette.types import ASGIApp, Message, Receive, Scope, Send

from service import __version__
from service.errors import Forbidden, ReloadFailed, RequestInvalid, TooLarge, Unavailable, UnknownSite
from service.maps import MapError, load_maps_dir_isolated
from service.metrics import CONTENT_TYPE as METRICS_CONTENT_TYPE
from service.metrics import ServiceMetrics
from service.predictor import Predictor, Resources, load_resources
from service.schemas import (
    EXAMPLES,
    ErrorResponse,
    LiveResponse,
    ModelDescription,
    PredictRequest,
    PredictResponse,
    ReadyResponse,
    SitesResponse,
    ValidationErrorResponse,
)
from service.settings import Settings

log = logging.getLogger(__name__)
access_log = logging.getLogger("service.access")

REQUEST_ID_RE = re.compile(r"^[A-Za-z0-9._:/+=@-]{1,128}$")
UNMATCHED = "<unmatched>"
_BODY_METHODS = {"POST", "PUT", "PATCH"}
_PROTECTED_PREFIXES = ("/predict", "/v1/render", "/admin/")  # need the token when MMP_API_TOKEN is set
UNAUTHORIZED_DETAIL = "missing or wrong bearer token (send 'Authorization: Bearer <MMP_API_TOKEN>')"


@dataclass
class AppState:
    """Everything the routes need, on ``app.state.mmp``."""

    settings: Settings
    metrics: ServiceMetrics
    predictor: Predictor | None = None
    draining: bool = False
    warm_task: asyncio.Task[None] | None = field(default=None, repr=False)
    reload_lock: asyncio.Lock = field(default_factory=asyncio.Lock, repr=False)
    last_reload: dict[str, Any] | None = None
    reload_executor: ThreadPoolExecutor | None = field(default=None, repr=False)

    def begin_drain(self) -> None:
        """Readiness turns 503 'draining'; requests are still served until the server stops accepting."""
        self.draining = True
        if self.predictor is not None:
            self.predictor.drain()
        self.metrics.ready.set(0)

    async def reload_maps(self, trigger: str) -> dict[str, Any]:
        """Reload every map of ``MMP_MAPS_DIR`` in a child process (:func:`load_maps_dir_isolated`) and swap them in.

        All or nothing: one bad file raises :class:`ReloadFailed` naming it and the maps already loaded keep serving.
        Requests prepared before the swap finish on the maps they started with.
        """
        predictor = self.predictor
        if predictor is None:
            raise Unavailable("not_ready", "the model and maps are still loading")
        async with self.reload_lock:
            t0 = time.perf_counter()
            try:
                loop = asyncio.get_running_loop()
                sites = await loop.run_in_executor(self._reload_executor(), load_maps_dir_isolated, self.settings.maps_dir)
                removed = sorted(set(predictor.sites) - set(sites))
                if removed and not self.settings.reload_allow_removal:
                    raise MapError(
                        f"{self.settings.maps_dir}: the reload would drop loaded site(s) {removed} (no file in the "
                        "folder has their site.id any more); restore their files, or set MMP_RELOAD_ALLOW_REMOVAL=true "
                        "to allow removing sites")
            except (MapError, OSError) as exc:
                self.metrics.map_reloads.inc(result="failed")
                self.last_reload = {"status": "failed", "trigger": trigger, "error": str(exc),
                                    "sites": sorted(predictor.sites)}
                log.error("map reload failed; the loaded maps keep serving",
                          extra={"trigger": trigger, "error": str(exc), "sites": sorted(predictor.sites)})
                raise ReloadFailed(f"map reload failed, the loaded maps keep serving: {exc}") from None
            await asyncio.to_thread(predictor.prepare_sites, sites)  # raster tables off the event loop
            old = sorted(predictor.sites)
            predictor.replace_sites(sites)
            took = time.perf_counter() - t0
            self.metrics.map_reloads.inc(result="ok")
            self.last_reload = {"status": "reloaded", "trigger": trigger, "sites": sorted(sites),
                                "took_s": round(took, 3)}
            log.info("maps reloaded", extra={"trigger": trigger, "sites": sorted(sites), "previous_sites": old,
                                             "took_s": round(took, 3)})
            return self.last_reload

    def _reload_executor(self) -> ThreadPoolExecutor:
        """One thread for map reloads, at a lower CPU priority than serving (Linux: nice +10 for that thread only)."""
        if self.reload_executor is None:
            self.reload_executor = ThreadPoolExecutor(max_workers=1, thread_name_prefix="mmp-reload",
                                                      initializer=_lower_thread_priority)
        return self.reload_executor

    def readiness(self) -> tuple[bool, str]:
        if self.draining:
            return False, "draining"
        if self.predictor is None:
            return False, "starting"
        ok, reason = self.predictor.readiness()
        return ok, reason or "ready"


def _lower_thread_priority(niceness: int = 10) -> None:
    """Raise the calling thread's nice value (Linux schedules threads separately; elsewhere a no-op)."""
    try:
        os.setpriority(os.PRIO_PROCESS, threading.get_native_id(), niceness)
    except (AttributeError, OSError):
        pass


def _error(status: int, detail: str, request: Request | None = None, **extra: Any) -> JSONResponse:
    body: dict[str, Any] = {"detail": detail}
    body.update({k: v for k, v in extra.items() if v is not None})
    if request is not None and "mmp" in request.scope:
        body["request_id"] = request.scope["mmp"]["request_id"]
    return JSONResponse(body, status_code=status)


# ----------------------------------------------------------------------------- the HTTP edge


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
            if st.settings.access_log:
                client = scope.get("client")
                access_log.info("request", extra={
                    "request_id": rid, "method": method, "route": route, "path": scope.get("path"), "status": status[0],
                    "duration_ms": round(dt * 1000.0, 3), "client": f"{client[0]}:{client[1]}" if client else None,
                    **{k: v for k, v in ctx.items() if k != "request_id"},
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


# ----------------------------------------------------------------------------- dependencies and routes


def _state(request: Request) -> AppState:
    st: AppState = request.app.state.mmp
    return st


async def get_predictor(request: Request) -> Predictor:
    """The loaded predictor, or 503 'not_ready' while starting (async: FastAPI would run a plain def on a thread)."""
    p = _state(request).predictor
    if p is None:
        raise Unavailable("not_ready", "the model and maps are still loading")
    return p


PredictorDep = Annotated[Predictor, Depends(get_predictor)]


def _token_digest(value: str) -> bytes:
    return hashlib.sha256(value.encode("utf-8", "surrogateescape")).digest()


def token_ok(settings: Settings, authorization: str) -> bool:
    """Whether an ``Authorization`` header value carries ``MMP_API_TOKEN`` (True while no token is set).

    SHA-256 digests compared in constant time, so neither the token's bytes nor its length leak through timing.
    """
    token = settings.api_token
    if token is None:
        return True
    scheme, _, given = authorization.partition(" ")
    ok = hmac.compare_digest(_token_digest(given.strip()), _token_digest(token.get_secret_value()))
    return ok and scheme.lower() == "bearer"


async def require_admin(request: Request) -> None:
    """Admin calls need a configured token: 403 while ``MMP_API_TOKEN`` is unset (the edge checks the token itself)."""
    if _state(request).settings.api_token is None:
        raise Forbidden("admin calls are disabled: set MMP_API_TOKEN to enable them (or send SIGHUP to reload maps)")


def _require_json(request: Request) -> None:
    ctype = request.headers.get("content-type", "")
    media = ctype.split(";", 1)[0].strip().lower()
    if media != "application/json" and not (media.startswith("application/") and media.endswith("+json")):
        raise _UnsupportedMedia(ctype)


class _UnsupportedMedia(ValueError):
    def __init__(self, ctype: str) -> None:
        super().__init__(f"Content-Type {ctype!r} is not supported; send the body as application/json" if ctype
                         else "Content-Type is missing; send the body as application/json")


_503 = {
    "model": ErrorResponse,
    "description": "Not ready (starting, warming up) or overloaded (queue full); retry after Retry-After seconds.",
    "headers": {"Retry-After": {"description": "Seconds to wait before retrying.", "schema": {"type": "integer"}}},
}
_401 = {
    "model": ErrorResponse, "description": "MMP_API_TOKEN is set and the bearer token is missing or wrong.",
    "headers": {"WWW-Authenticate": {"description": "Bearer", "schema": {"type": "string"}}},
}
_PREDICT_ERRORS: dict[int | str, dict[str, Any]] = {
    401: _401,
    404: {"model": ErrorResponse, "description": "Unknown site_id; `loaded_sites` lists the loaded ones."},
    413: {"model": ErrorResponse, "description": "Body over MMP_MAX_BODY_BYTES, or more agents than MMP_MAX_AGENTS_PER_REQUEST."},
    415: {"model": ErrorResponse, "description": "The body is not application/json."},
    422: {"model": ValidationErrorResponse, "description": "Schema or meaning errors, each naming the field path and the problem."},
    500: {"model": ErrorResponse, "description": "A fault of the service (never of the request)."},
    503: _503,
}
_REQUEST_BODY = {
    "requestBody": {
        "required": True,
        "content": {"application/json": {
            "schema": {"$ref": "#/components/schemas/PredictRequest"},
            "examples": {
                "local": {"summary": "Site frame (x/y metres)", "value": EXAMPLES["local"]},
                "wgs84": {"summary": "WGS84 (lon/lat degrees)", "value": EXAMPLES["wgs84"]},
            },
        }},
    }
}


def _routes(app: FastAPI) -> None:
    @app.post(
        "/predict",
        summary="Predict several 6-second futures per agent",
        response_model=None,
        responses={200: {"model": PredictResponse, "description": "Predictions in request order."}, **_PREDICT_ERRORS},
        openapi_extra=_REQUEST_BODY,
        tags=["prediction"],
    )
    async def predict(request: Request) -> Response:
        """Modes sorted by probability (descending, summing to 1), trajectory points in the request's frame.

        With `filter_non_drivable` (default) a mode whose path crosses non-drivable ground gets probability 0 and the
        rest are renormalised; if every mode fails the raw probabilities stand and `warnings` says so.
        """
        # The predictor lookup is called, not declared as a dependency: FastAPI's dependency resolution costs
        # ~0.1 ms a request, a fair share of a 1-agent prediction's overhead. The edge checked the token.
        predictor = await get_predictor(request)
        _require_json(request)
        body = await request.body()
        data = await predictor.predict_and_trim(body, request.scope.get("mmp"))
        return Response(data, media_type="application/json")

    @app.post(
        "/v1/render",
        summary="PNG of the raster the model saw, with the predicted modes drawn on it",
        response_class=Response,
        responses={200: {"content": {"image/png": {}}, "description": "RGB PNG, 4x the raster size."}, **_PREDICT_ERRORS},
        openapi_extra=_REQUEST_BODY,
        tags=["prediction"],
    )
    async def render(request: Request, predictor: PredictorDep) -> Response:
        """The same body as `/predict` with exactly one agent. Modes are shaded by probability (darkest = likeliest);
        non-drivable ones are dashed orange with an X at their end."""
        _require_json(request)
        body = await request.body()
        png = await predictor.render(body, request.scope.get("mmp"))
        return Response(png, media_type="image/png")

    @app.get("/health/live", response_model=LiveResponse, tags=["operations"], summary="Liveness: the process is up")
    async def live() -> LiveResponse:
        """Never touches the model."""
        return LiveResponse()

    @app.get(
        "/health/ready", response_model=ReadyResponse, tags=["operations"],
        summary="Readiness: model and maps loaded, warmed up, not draining",
        responses={503: {"model": ReadyResponse, "description": "Not ready; `reason` says why."}},
    )
    async def ready(request: Request) -> JSONResponse:
        ok, reason = _state(request).readiness()
        if ok:
            return JSONResponse({"status": "ready", "reason": None})
        return JSONResponse({"status": "not_ready", "reason": reason}, status_code=503,
                            headers={"Retry-After": str(_state(request).settings.retry_after_s)})

    @app.get(
        "/metrics", tags=["operations"], summary="Prometheus metrics (text format 0.0.4)", response_class=Response,
        responses={200: {"content": {"text/plain": {}}, "description": "Prometheus text exposition."}},
    )
    async def metrics(request: Request) -> Response:
        st = _state(request)
        if st.predictor is not None:
            st.metrics.queue_depth.set(st.predictor.batcher.queued_agents)
            st.metrics.preparing.set(st.predictor.batcher.admitted_agents - st.predictor.batcher.queued_agents)
        st.metrics.ready.set(1 if st.readiness()[0] else 0)
        return Response(st.metrics.render(), media_type=METRICS_CONTENT_TYPE)

    @app.get(
        "/v1/model", response_model=ModelDescription, tags=["model"],
        summary="The model's metadata, file hash and evaluation figures", responses={503: _503},
    )
    async def model(predictor: PredictorDep) -> JSONResponse:
        return JSONResponse(predictor.model.describe())

    @app.get("/v1/sites", response_model=SitesResponse, tags=["model"], summary="Loaded sites", responses={503: _503})
    async def sites(predictor: PredictorDep) -> JSONResponse:
        return JSONResponse({"sites": [s.summary() for s in predictor.sites.values()]})

    @app.post(
        "/admin/reload-maps", tags=["operations"], summary="Reload the maps folder without a restart (as SIGHUP does)",
        dependencies=[Depends(require_admin)],
        responses={
            200: {"description": "Reloaded: `sites` now served, `took_s`."},
            401: _401,
            403: {"model": ErrorResponse, "description": "Admin calls are disabled (MMP_API_TOKEN unset)."},
            409: {"model": ErrorResponse, "description": "A map file is bad (named in `detail`); the maps already "
                  "loaded keep serving."},
            503: _503,
        },
    )
    async def reload_maps(request: Request) -> JSONResponse:
        """Reads every `*.geojson` of MMP_MAPS_DIR (the configured folder only: nothing in the request names a path)
        and swaps the whole set in at once; requests already being prepared finish on the old maps."""
        return JSONResponse(await _state(request).reload_maps("admin"))


def _exception_handlers(app: FastAPI) -> None:
    async def invalid(request: Request, exc: Exception) -> Response:
        assert isinstance(exc, RequestInvalid)
        return JSONResponse({"detail": exc.errors}, status_code=422)

    async def unknown_site(request: Request, exc: Exception) -> Response:
        assert isinstance(exc, UnknownSite)
        return _error(404, str(exc), request, loaded_sites=exc.loaded)

    async def too_large(request: Request, exc: Exception) -> Response:
        return _error(413, str(exc), request)

    async def unsupported(request: Request, exc: Exception) -> Response:
        return _error(415, str(exc), request)

    async def forbidden(request: Request, exc: Exception) -> Response:
        return _error(403, str(exc), request)

    async def reload_failed(request: Request, exc: Exception) -> Response:
        st = _state(request)
        return _error(409, str(exc), request, sites=sorted(st.predictor.sites) if st.predictor else None)

    async def unavailable(request: Request, exc: Exception) -> Response:
        assert isinstance(exc, Unavailable)
        st = _state(request)
        st.metrics.shed.inc(reason=exc.reason)
        resp = _error(503, str(exc), request, reason=exc.reason)
        resp.headers["Retry-After"] = str(st.settings.retry_after_s)
        return resp

    handlers: dict[type[Exception], Callable[[Request, Exception], Awaitable[Response]]] = {
        RequestInvalid: invalid, UnknownSite: unknown_site, TooLarge: too_large, _UnsupportedMedia: unsupported,
        Unavailable: unavailable, Forbidden: forbidden, ReloadFailed: reload_failed,
    }
    for exc_type, handler in handlers.items():
        app.add_exception_handler(exc_type, handler)


def _openapi(app: FastAPI) -> Callable[[], dict[str, Any]]:
    def build() -> dict[str, Any]:
        if app.openapi_schema:
            return app.openapi_schema
        doc = get_openapi(title=app.title, version=app.version, description=app.description, routes=app.routes,
                          tags=app.openapi_tags)
        comps = doc.setdefault("components", {}).setdefault("schemas", {})
        req = PredictRequest.model_json_schema(ref_template="#/components/schemas/{model}")
        for name, sub in req.pop("$defs", {}).items():
            comps.setdefault(name, sub)
        comps["PredictRequest"] = req
        rid = {"name": "X-Request-ID", "in": "header", "required": False, "schema": {"type": "string", "maxLength": 128},
               "description": "Echoed on the response; generated when absent or not [A-Za-z0-9._:/+=@-]{1,128}."}
        for ops in doc.get("paths", {}).values():
            for op in ops.values():
                op.setdefault("parameters", []).append(rid)
        app.openapi_schema = doc
        return doc

    return build


def create_app(settings: Settings | None = None, resources: Resources | None = None) -> FastAPI:
    """The service app. Loads ``resources`` in its lifespan unless they are given."""
    settings = settings or Settings()
    state = AppState(settings=settings, metrics=ServiceMetrics())

    @asynccontextmanager
    async def lifespan(app: FastAPI) -> AsyncIterator[None]:
        res = resources if resources is not None else await asyncio.to_thread(load_resources, settings)
        predictor = Predictor(res, settings, state.metrics)
        predictor.start()
        state.predictor = predictor

        async def warm() -> None:
            try:
                took = await asyncio.to_thread(predictor.warm_up)
            except Exception:
                log.exception("warm-up failed; staying not ready")
                predictor.state = "failed"
                return
            # Everything loaded so far (model, maps, modules) lives as long as the process: move it out of the
            # cyclic collector's view, so a full collection never walks it in the middle of a request.
            gc.collect()
            gc.freeze()
            predictor.mark_ready()
            state.metrics.ready.set(1 if state.readiness()[0] else 0)
            log.info("ready", extra={"warmup_s": round(took, 3), "model": predictor.model_ref["name"],
                                     "sha256": predictor.model.sha256, "sites": sorted(predictor.sites)})

        state.warm_task = asyncio.create_task(warm())
        try:
            yield
        finally:
            state.begin_drain()
            if not state.warm_task.done():
                state.warm_task.cancel()
            try:
                await state.warm_task
            except (asyncio.CancelledError, Exception):  # a failed warm-up was logged by the task
                pass
            await asyncio.to_thread(predictor.close)
            if state.reload_executor is not None:
                state.reload_executor.shutdown(wait=False, cancel_futures=True)
            log.info("stopped")

    app = FastAPI(
        title="mine-motion-prediction",
        version=__version__,
        description="Trajectory prediction for human-driven vehicles in open-pit mines: several 6-second futures with "
        "probabilities per vehicle, optionally without futures that cross non-drivable ground. Frames: site frame "
        "metres (+x east, +y north from the site origin) or WGS84 lon/lat; headings radians CCW from east.",
        lifespan=lifespan,
        openapi_tags=[{"name": "prediction"}, {"name": "model"}, {"name": "operations"}],
    )
    app.state.mmp = state
    _routes(app)
    _exception_handlers(app)
    app.openapi = _openapi(app)  # type: ignore[method-assign]
    app.add_middleware(EdgeMiddleware, fastapi_app=app, state=state)
    return app
