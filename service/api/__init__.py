"""The FastAPI application, one module per concern (the layout of the FastAPI full-stack template's ``api/``):

``main`` (:func:`create_app`, lifespan), ``state`` (app state, readiness, map reloads), ``edge`` (the ASGI middleware:
limits, request ids, token, metrics, access log), ``auth`` (the bearer token), ``deps`` (route dependencies),
``routes``, ``responses`` (error bodies, exception → status) and ``openapi`` (what the schema adds).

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

from service.api.auth import token_ok
from service.api.edge import EdgeMiddleware
from service.api.main import create_app
from service.api.state import AppState

__all__ = ["AppState", "EdgeMiddleware", "create_app", "token_ok"]
