"""The bearer token (``MMP_API_TOKEN``): checked once at the edge for the protected routes; admin routes also need one set."""

from __future__ import annotations

import hashlib
import hmac

from fastapi import Request

from service.api.deps import app_state
from service.errors import Forbidden
from service.settings import Settings

_PROTECTED_PREFIXES = ("/predict", "/v1/render", "/v1/conflicts", "/v1/sites/", "/admin/")  # need the token when MMP_API_TOKEN is set
UNAUTHORIZED_DETAIL = "missing or wrong bearer token (send 'Authorization: Bearer <MMP_API_TOKEN>')"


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
    if app_state(request).settings.api_token is None:
        raise Forbidden("admin calls are disabled: set MMP_API_TOKEN to enable them (or send SIGHUP to reload the maps and the "
                        "model)")
