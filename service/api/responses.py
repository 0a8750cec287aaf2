"""Error bodies and the mapping of :mod:`service.errors` exceptions to HTTP statuses."""

from __future__ import annotations

from collections.abc import Awaitable, Callable
from typing import Any

from fastapi import FastAPI, Request
from fastapi.responses import JSONResponse, Response

from service.api.deps import UnsupportedMedia, app_state
from service.errors import (
    Forbidden,
    MapVersionMismatch,
    ReloadFailed,
    RequestInvalid,
    TooLarge,
    Unavailable,
    UnknownSite,
)


def error_response(status: int, detail: str, request: Request | None = None, **extra: Any) -> JSONResponse:
    body: dict[str, Any] = {"detail": detail}
    body.update({k: v for k, v in extra.items() if v is not None})
    if request is not None and "mmp" in request.scope:
        body["request_id"] = request.scope["mmp"]["request_id"]
    return JSONResponse(body, status_code=status)


def add_exception_handlers(app: FastAPI) -> None:
    async def invalid(request: Request, exc: Exception) -> Response:
        assert isinstance(exc, RequestInvalid)
        return JSONResponse({"detail": exc.errors}, status_code=422)

    async def unknown_site(request: Request, exc: Exception) -> Response:
        assert isinstance(exc, UnknownSite)
        return error_response(404, str(exc), request, loaded_sites=exc.loaded)

    async def map_mismatch(request: Request, exc: Exception) -> Response:
        assert isinstance(exc, MapVersionMismatch)
        return error_response(409, str(exc), request, map_version=exc.held)

    async def too_large(request: Request, exc: Exception) -> Response:
        return error_response(413, str(exc), request)

    async def unsupported(request: Request, exc: Exception) -> Response:
        return error_response(415, str(exc), request)

    async def forbidden(request: Request, exc: Exception) -> Response:
        return error_response(403, str(exc), request)

    async def reload_failed(request: Request, exc: Exception) -> Response:
        assert isinstance(exc, ReloadFailed)
        if exc.extra is not None:
            return error_response(409, str(exc), request, **exc.extra)
        st = app_state(request)
        return error_response(409, str(exc), request, sites=sorted(st.predictor.sites) if st.predictor else None)

    async def unavailable(request: Request, exc: Exception) -> Response:
        assert isinstance(exc, Unavailable)
        st = app_state(request)
        st.metrics.shed.inc(reason=exc.reason)
        resp = error_response(503, str(exc), request, reason=exc.reason)
        resp.headers["Retry-After"] = str(st.settings.retry_after_s)
        return resp

    handlers: dict[type[Exception], Callable[[Request, Exception], Awaitable[Response]]] = {
        RequestInvalid: invalid, UnknownSite: unknown_site, TooLarge: too_large, UnsupportedMedia: unsupported,
        Unavailable: unavailable, Forbidden: forbidden, ReloadFailed: reload_failed, MapVersionMismatch: map_mismatch,
    }
    for exc_type, handler in handlers.items():
        app.add_exception_handler(exc_type, handler)
