"""What the generated OpenAPI document adds to FastAPI's: the error responses, the request examples, the request schema
with its definitions, and the X-Request-ID header on every operation."""

from __future__ import annotations

from collections.abc import Callable
from typing import Any

from fastapi import FastAPI
from fastapi.openapi.utils import get_openapi

from service.schemas import (
    EXAMPLES,
    ConflictsRequest,
    ErrorResponse,
    ObservationsRequest,
    PredictRequest,
    ValidationErrorResponse,
)

ERROR_503 = {
    "model": ErrorResponse,
    "description": "Not ready (starting, warming up) or overloaded (queue full); retry after Retry-After seconds.",
    "headers": {"Retry-After": {"description": "Seconds to wait before retrying.", "schema": {"type": "integer"}}},
}
ERROR_401 = {
    "model": ErrorResponse, "description": "MMP_API_TOKEN is set and the bearer token is missing or wrong.",
    "headers": {"WWW-Authenticate": {"description": "Bearer", "schema": {"type": "string"}}},
}
PREDICT_ERRORS: dict[int | str, dict[str, Any]] = {
    401: ERROR_401,
    404: {"model": ErrorResponse, "description": "Unknown site_id; `loaded_sites` lists the loaded ones."},
    409: {"model": ErrorResponse, "description": "The request's `map_version` is not the site's map the service holds "
          "(`map_version` in the body says which one it holds)."},
    413: {"model": ErrorResponse, "description": "Body over MMP_MAX_BODY_BYTES, or more agents than MMP_MAX_AGENTS_PER_REQUEST."},
    415: {"model": ErrorResponse, "description": "The body is not application/json."},
    422: {"model": ValidationErrorResponse, "description": "Schema or meaning errors, each naming the field path and the problem."},
    500: {"model": ErrorResponse, "description": "A fault of the service (never of the request)."},
    503: ERROR_503,
}
REQUEST_BODY = {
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

CONFLICTS_BODY = {
    "requestBody": {
        "required": True,
        "content": {"application/json": {
            "schema": {"$ref": "#/components/schemas/ConflictsRequest"},
            "examples": {"local": {"summary": "Site frame (x/y metres), 8 m safety distance",
                                   "value": {**EXAMPLES["local"], "safety_distance_m": 8.0}}},
        }},
    }
}

OBSERVATIONS_BODY = {
    "requestBody": {
        "required": True,
        "content": {"application/json": {
            "schema": {"$ref": "#/components/schemas/ObservationsRequest"},
            "examples": {"local": {"summary": "Two 1 Hz fixes of one truck, one of another (site frame)", "value": {
                "frame": "local", "observations": [
                    {"agent_id": "haul-17", "t": 1765600000.0, "x": -270.0, "y": -1.69, "speed": 8.0,
                     "vehicle_type": "haul_truck"},
                    {"agent_id": "haul-17", "t": 1765600001.0, "x": -262.1, "y": -2.74, "accuracy_m": 0.8},
                    {"agent_id": "pickup-3", "t": 1765600000.6, "x": 40.2, "y": 12.0, "heading": 3.1,
                     "speed": 11.0, "vehicle_type": "pickup"}]}}},
        }},
    }
}


def openapi_builder(app: FastAPI) -> Callable[[], dict[str, Any]]:
    def build() -> dict[str, Any]:
        if app.openapi_schema:
            return app.openapi_schema
        doc = get_openapi(title=app.title, version=app.version, description=app.description, routes=app.routes,
                          tags=app.openapi_tags)
        comps = doc.setdefault("components", {}).setdefault("schemas", {})
        for model in (PredictRequest, ConflictsRequest, ObservationsRequest):
            req = model.model_json_schema(ref_template="#/components/schemas/{model}")
            for name, sub in req.pop("$defs", {}).items():
                comps.setdefault(name, sub)
            comps[model.__name__] = req
        rid = {"name": "X-Request-ID", "in": "header", "required": False, "schema": {"type": "string", "maxLength": 128},
               "description": "Echoed on the response; generated when absent or not [A-Za-z0-9._:/+=@-]{1,128}."}
        for ops in doc.get("paths", {}).values():
            for op in ops.values():
                op.setdefault("parameters", []).append(rid)
        app.openapi_schema = doc
        return doc

    return build
