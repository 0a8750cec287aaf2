"""``create_app``: the FastAPI app, its lifespan (load, start, warm up, drain) and its parts put together."""

from __future__ import annotations

import asyncio
import gc
import logging
import sys
from collections.abc import AsyncIterator
from contextlib import asynccontextmanager
from typing import Any

from fastapi import FastAPI

from service import __version__
from service.api.docs_pages import add_docs_pages
from service.api.edge import EdgeMiddleware
from service.api.openapi import openapi_builder
from service.api.responses import add_exception_handlers
from service.api.routes import add_routes
from service.api.state import AppState
from service.metrics import ServiceMetrics
from service.predictor import Predictor, Resources, load_resources
from service.settings import Settings

log = logging.getLogger("service.api")


def create_app(settings: Settings | None = None, resources: Resources | None = None,
               span_exporter: Any = None) -> FastAPI:
    """The service app. Loads ``resources`` in its lifespan unless they are given. ``span_exporter``: where the
    spans go when ``MMP_TRACING_ENABLED`` (default: OTLP/HTTP to ``MMP_TRACING_OTLP_ENDPOINT``)."""
    settings = settings or Settings()
    state = AppState(settings=settings, metrics=ServiceMetrics())
    if settings.tracing_enabled:
        from service.tracing import Tracing

        state.tracing = Tracing(settings.tracing_service_name, settings.tracing_otlp_endpoint, span_exporter)

    @asynccontextmanager
    async def lifespan(app: FastAPI) -> AsyncIterator[None]:
        # process-wide: set while the app serves, the interpreter's own value back when it stops
        switch_before_s = sys.getswitchinterval()
        sys.setswitchinterval(settings.gil_switch_interval_ms / 1000.0)
        try:
            async with serving(app):
                yield
        finally:
            sys.setswitchinterval(switch_before_s)

    @asynccontextmanager
    async def serving(app: FastAPI) -> AsyncIterator[None]:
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
            predictor.cancel_retirements()
            await asyncio.to_thread(predictor.close)
            if state.reload_executor is not None:
                state.reload_executor.shutdown(wait=False, cancel_futures=True)
            if state.tracing is not None:
                state.tracing.shutdown()
            log.info("stopped")

    app = FastAPI(
        title="mine-motion-prediction",
        version=__version__,
        description="Trajectory prediction for human-driven vehicles in open-pit mines: several 6-second futures with "
        "probabilities per vehicle, optionally without futures that cross non-drivable ground. Frames: site frame "
        "metres (+x east, +y north from the site origin) or WGS84 lon/lat; headings radians CCW from east.",
        lifespan=lifespan,
        docs_url=None,  # served offline by add_docs_pages
        redoc_url=None,
        openapi_tags=[{"name": "prediction"}, {"name": "streams"}, {"name": "model"}, {"name": "operations"}],
    )
    app.state.mmp = state
    add_routes(app)
    add_docs_pages(app)
    add_exception_handlers(app)
    app.openapi = openapi_builder(app)  # type: ignore[method-assign]
    app.add_middleware(EdgeMiddleware, fastapi_app=app, state=state)
    return app
