"""What the routes depend on: the app state, the loaded predictor, a JSON body."""

from __future__ import annotations

from typing import Annotated

from fastapi import Depends, Request

from service.api.state import AppState
from service.errors import Unavailable
from service.predictor import Predictor


def app_state(request: Request) -> AppState:
    st: AppState = request.app.state.mmp
    return st


async def get_predictor(request: Request) -> Predictor:
    """The loaded predictor, or 503 'not_ready' while starting (async: FastAPI would run a plain def on a thread)."""
    p = app_state(request).predictor
    if p is None:
        raise Unavailable("not_ready", "the model and maps are still loading")
    return p


PredictorDep = Annotated[Predictor, Depends(get_predictor)]


def require_json(request: Request) -> None:
    ctype = request.headers.get("content-type", "")
    media = ctype.split(";", 1)[0].strip().lower()
    if media != "application/json" and not (media.startswith("application/") and media.endswith("+json")):
        raise UnsupportedMedia(ctype)


class UnsupportedMedia(ValueError):
    def __init__(self, ctype: str) -> None:
        super().__init__(f"Content-Type {ctype!r} is not supported; send the body as application/json" if ctype
                         else "Content-Type is missing; send the body as application/json")
