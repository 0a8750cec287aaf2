"""The routes: thin, each hands the body to the predictor or answers from the app state."""

from __future__ import annotations

from typing import Annotated

from fastapi import Depends, FastAPI, Query, Request
from fastapi.responses import JSONResponse, Response

from service.api.auth import require_admin
from service.api.deps import PredictorDep, app_state, get_predictor, require_json
from service.api.openapi import CONFLICTS_BODY, ERROR_401, ERROR_503, OBSERVATIONS_BODY, PREDICT_ERRORS, REQUEST_BODY
from service.metrics import CONTENT_TYPE as METRICS_CONTENT_TYPE
from service.response import GEOJSON_MEDIA_TYPE, wants_geojson
from service.schemas import (
    AccuracyResponse,
    ConflictsResponse,
    ErrorResponse,
    Frame,
    LiveResponse,
    ModelDescription,
    ObservationsResponse,
    PredictResponse,
    ReadyResponse,
    SitesResponse,
)


def add_routes(app: FastAPI) -> None:
    @app.post(
        "/predict",
        summary="Predict several 6-second futures per agent",
        response_model=None,
        responses={200: {"model": PredictResponse, "description": "Predictions in request order."}, **PREDICT_ERRORS},
        openapi_extra=REQUEST_BODY,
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
        require_json(request)
        body = await request.body()
        geo = wants_geojson(request.headers.get("accept", ""))
        data = await predictor.predict_and_trim(body, request.scope.get("mmp"), geo)
        return Response(data, media_type=GEOJSON_MEDIA_TYPE if geo else "application/json")

    @app.post(
        "/v1/conflicts",
        summary="Which vehicles may come within a safety distance of which, when, and how likely",
        response_model=None,
        responses={200: {"model": ConflictsResponse, "description": "Pairs with a conflict probability above 0, most "
                         "likely first."}, **PREDICT_ERRORS},
        openapi_extra=CONFLICTS_BODY,
        tags=["prediction"],
    )
    async def conflicts(request: Request) -> Response:
        """A `/predict` body (plus `safety_distance_m`). Each agent's modes are predicted as for `/predict`; two
        vehicles conflict on a mode pair when their length x width footprints, oriented along the modes, come within
        the safety distance at some time of the horizon. The pair's probability sums the joint probabilities of its
        conflicting mode pairs, the two vehicles' modes taken as independent (docs/api.md)."""
        predictor = await get_predictor(request)
        require_json(request)
        body = await request.body()
        geo = wants_geojson(request.headers.get("accept", ""))
        return Response(await predictor.conflicts(body, request.scope.get("mmp"), geo),
                        media_type=GEOJSON_MEDIA_TYPE if geo else "application/json")

    @app.post(
        "/v1/sites/{site_id}/observations",
        summary="Stream position updates into the site's track buffer",
        response_model=ObservationsResponse,
        responses={**PREDICT_ERRORS},
        openapi_extra=OBSERVATIONS_BODY,
        tags=["streams"],
    )
    async def observations(site_id: str, request: Request) -> Response:
        """A batch of position updates (any vehicles, any order, e.g. 1 Hz GNSS fixes); same field rules and units as
        `/predict`'s history states, heading and speed optional. Out-of-order updates are put in order, duplicates
        (same vehicle, same `t`) dropped, vehicles without an update for MMP_STREAM_TTL_S dropped."""
        predictor = await get_predictor(request)
        require_json(request)
        body = await request.body()
        return Response(await predictor.observe(site_id, body), media_type="application/json")

    @app.get(
        "/v1/sites/{site_id}/predictions",
        summary="Predict every live streamed vehicle of the site",
        response_model=None,
        responses={200: {"model": PredictResponse, "description": "As /predict, vehicles sorted by agent_id."},
                   **PREDICT_ERRORS},
        tags=["streams"],
    )
    async def site_predictions(
        site_id: str, request: Request,
        frame: Annotated[Frame, Query(description="Frame of the answer's points: 'local' or 'wgs84'.")] = "local",
        filter_non_drivable: Annotated[bool, Query(description="As in /predict.")] = True,
        map_version: Annotated[str | None, Query(min_length=1, max_length=100,
                                                 description="As in /predict: 409 when another map is held.")] = None,
    ) -> Response:
        """Every vehicle with an update in the last MMP_STREAM_TTL_S, from its buffered history, through the same
        path as `/predict` (model, validation, warnings, drivable filter, answer)."""
        predictor = await get_predictor(request)
        geo = wants_geojson(request.headers.get("accept", ""))
        data = await predictor.predict_site(site_id, frame, filter_non_drivable, map_version,
                                            request.scope.get("mmp"), geo)
        return Response(data, media_type=GEOJSON_MEDIA_TYPE if geo else "application/json")

    @app.get(
        "/v1/sites/{site_id}/conflicts",
        summary="Conflicts between the live streamed vehicles of the site",
        response_model=None,
        responses={200: {"model": ConflictsResponse, "description": "As POST /v1/conflicts."}, **PREDICT_ERRORS},
        tags=["streams"],
    )
    async def site_conflicts(
        site_id: str, request: Request,
        safety_distance_m: Annotated[float | None, Query(gt=0.0, le=200.0, description="As in POST /v1/conflicts, "
                                                         "metres.")] = None,
        map_version: Annotated[str | None, Query(min_length=1, max_length=100)] = None,
    ) -> Response:
        """`POST /v1/conflicts` over every live streamed vehicle of the site."""
        predictor = await get_predictor(request)
        geo = wants_geojson(request.headers.get("accept", ""))
        data = await predictor.conflicts_site(site_id, safety_distance_m, map_version, request.scope.get("mmp"), geo)
        return Response(data, media_type=GEOJSON_MEDIA_TYPE if geo else "application/json")

    @app.get(
        "/v1/sites/{site_id}/render",
        summary="PNG of a site window: every live streamed vehicle, its modes and the conflicts",
        response_class=Response,
        responses={200: {"content": {"image/png": {}}, "description": "RGB PNG, north up, with a legend panel."},
                   **PREDICT_ERRORS},
        tags=["streams"],
    )
    async def site_render(
        site_id: str, request: Request,
        x_m: Annotated[float | None, Query(ge=-1e6, le=1e6, description="Window centre, site frame x, metres "
                                           "(default: the live vehicles' centre).")] = None,
        y_m: Annotated[float | None, Query(ge=-1e6, le=1e6, description="Window centre, site frame y, metres.")] = None,
        size_m: Annotated[float | None, Query(gt=0.0, le=20_000.0, description="Window side, metres (default: "
                                              "the live vehicles and their modes, 60 m margin).")] = None,
        size_px: Annotated[int, Query(ge=200, le=2000, description="Map square side, pixels.")] = 900,
        safety_distance_m: Annotated[float | None, Query(gt=0.0, le=200.0, description="As in /v1/conflicts.")] = None,
    ) -> Response:
        """What a dispatcher looks at: the site north up, each streamed vehicle's footprint and id, its modes in rank
        colours (line width by probability, dashed when non-drivable), conflicts as red rings with their probability,
        and a legend (site, model, time, counts, likeliest conflicts, scale bar)."""
        predictor = await get_predictor(request)
        png = await predictor.render_site(site_id, x_m, y_m, size_m, size_px, safety_distance_m)
        return Response(png, media_type="image/png")

    @app.post(
        "/v1/render",
        summary="PNG of the raster the model saw, with the predicted modes drawn on it",
        response_class=Response,
        responses={200: {"content": {"image/png": {}}, "description": "RGB PNG, 4x the raster size."}, **PREDICT_ERRORS},
        openapi_extra=REQUEST_BODY,
        tags=["prediction"],
    )
    async def render(request: Request, predictor: PredictorDep) -> Response:
        """The same body as `/predict` with exactly one agent. Modes are shaded by probability (darkest = likeliest);
        non-drivable ones are dashed orange with an X at their end."""
        require_json(request)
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
        st = app_state(request)
        ok, reason = st.readiness()
        if ok:
            streams = st.predictor.streams.state() if st.predictor is not None else None
            return JSONResponse({"status": "ready", "reason": None, "streams": streams})
        return JSONResponse({"status": "not_ready", "reason": reason}, status_code=503,
                            headers={"Retry-After": str(app_state(request).settings.retry_after_s)})

    @app.get(
        "/metrics", tags=["operations"], summary="Prometheus metrics (text format 0.0.4)", response_class=Response,
        responses={200: {"content": {"text/plain": {}}, "description": "Prometheus text exposition."}},
    )
    async def metrics(request: Request) -> Response:
        st = app_state(request)
        if st.predictor is not None:
            queued, admitted = st.predictor.load()  # a swapped-out model still draining included
            st.metrics.queue_depth.set(queued)
            st.metrics.preparing.set(admitted - queued)
            st.metrics.stream_vehicles.set(st.predictor.streams.vehicles)
            st.metrics.stream_bytes.set(st.predictor.streams.nbytes)
        st.metrics.ready.set(1 if st.readiness()[0] else 0)
        return Response(st.metrics.render(), media_type=METRICS_CONTENT_TYPE)

    @app.get(
        "/v1/model", response_model=ModelDescription, tags=["model"],
        summary="The model's metadata, file hash and evaluation figures", responses={503: ERROR_503},
    )
    async def model(predictor: PredictorDep) -> JSONResponse:
        doc = predictor.model.describe()
        doc["shadow"] = predictor.shadow_description()
        return JSONResponse(doc)

    @app.get(
        "/v1/accuracy", response_model=AccuracyResponse, tags=["model"], responses={503: ERROR_503},
        summary="Live accuracy per site: answered predictions scored against where each vehicle went next",
    )
    async def accuracy(predictor: PredictorDep) -> JSONResponse:
        """A prediction is scored once a later request carries the same agent at (or after) its final predicted time;
        ADE is over the predicted times that were observed. Rolling live figures sit beside the model's offline
        figures from its metadata; `drift_ratio` = live minADE / offline minADE (also `mmp_accuracy_drift_ratio`)."""
        return JSONResponse(predictor.accuracy())

    @app.get("/v1/sites", response_model=SitesResponse, tags=["model"], summary="Loaded sites", responses={503: ERROR_503})
    async def sites(predictor: PredictorDep) -> JSONResponse:
        return JSONResponse({"sites": [s.summary() for s in predictor.sites.values()]})

    @app.post(
        "/admin/reload-maps", tags=["operations"], summary="Reload the maps folder without a restart (as SIGHUP does)",
        dependencies=[Depends(require_admin)],
        responses={
            200: {"description": "Reloaded: `sites` now served, `took_s`."},
            401: ERROR_401,
            403: {"model": ErrorResponse, "description": "Admin calls are disabled (MMP_API_TOKEN unset)."},
            409: {"model": ErrorResponse, "description": "A map file is bad (named in `detail`); the maps already "
                  "loaded keep serving."},
            503: ERROR_503,
        },
    )
    async def reload_maps(request: Request) -> JSONResponse:
        """Reads every `*.geojson` of MMP_MAPS_DIR (the configured folder only: nothing in the request names a path)
        and swaps the whole set in at once; requests already being prepared finish on the old maps."""
        return JSONResponse(await app_state(request).reload_maps("admin"))

    @app.post(
        "/admin/reload-model", tags=["operations"],
        summary="Reload the model file without a restart (as SIGHUP does), swapping it in under load",
        dependencies=[Depends(require_admin)],
        responses={
            200: {"description": "`status` `reloaded` (the new model serves: `model`, `previous_sha256`, `took_s`) "
                  "or `unchanged` (the file's sha256 is the one serving; nothing swapped)."},
            401: ERROR_401,
            403: {"model": ErrorResponse, "description": "Admin calls are disabled (MMP_API_TOKEN unset)."},
            409: {"model": ErrorResponse, "description": "The model file is missing, corrupt or fails validation "
                  "(named in `detail`); the old model keeps serving (`model`)."},
            503: ERROR_503,
        },
    )
    async def reload_model(request: Request) -> JSONResponse:
        """Reads MMP_MODEL_PATH again (the configured path only: nothing in the request names a path), validates,
        prepares and warms the model up off the event loop, then swaps it in at once; requests already admitted
        finish on the old model. Readiness stays 200 throughout."""
        return JSONResponse(await app_state(request).reload_model("admin"))
