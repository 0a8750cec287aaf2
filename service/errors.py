"""Domain errors of the prediction path. :mod:`service.api` turns each into its HTTP response; nothing here knows HTTP."""

from __future__ import annotations

from typing import Any


class RequestInvalid(ValueError):
    """The body breaks the schema or its meaning (→ 422).

    ``errors`` are FastAPI-style entries: ``{"type", "loc": ["body", ...], "msg", "input"?}``.
    """

    def __init__(self, errors: list[dict[str, Any]]) -> None:
        self.errors = errors
        super().__init__("; ".join(f"{'.'.join(str(p) for p in e['loc'])}: {e['msg']}" for e in errors[:5]))


class UnknownSite(LookupError):
    """``site_id`` names no loaded site (→ 404)."""

    def __init__(self, site_id: str, loaded: list[str]) -> None:
        self.site_id = site_id
        self.loaded = loaded
        super().__init__(f"unknown site_id {site_id!r}; loaded sites: {loaded}")


class MapVersionMismatch(LookupError):
    """The request names a map version the service does not hold for the site (→ 409)."""

    def __init__(self, site_id: str, wanted: str, held: dict[str, Any]) -> None:
        self.held = held
        version = f", version {held['version']!r}" if held.get("version") else ""
        super().__init__(f"map_version {wanted!r} does not match the map of site {site_id!r} the service holds "
                         f"(sha256 {held['sha256']!r}{version}); fetch GET /v1/sites, or reload the maps")


class TooLarge(ValueError):
    """The request is bigger than a configured limit (→ 413)."""


class Unavailable(RuntimeError):
    """The service cannot take the request now (→ 503 with Retry-After). ``reason`` is a metric label."""

    def __init__(self, reason: str, message: str) -> None:
        self.reason = reason
        super().__init__(message)


class Forbidden(PermissionError):
    """The call is disabled by configuration (→ 403)."""


class ReloadFailed(RuntimeError):
    """A map or model reload found a bad file; what is loaded keeps serving (→ 409). The message names the file.

    ``extra``: members added to the error body (a model reload's ``model``: the one still serving); without it a
    map reload's body lists the ``sites`` still served.
    """

    def __init__(self, message: str, extra: dict[str, Any] | None = None) -> None:
        self.extra = extra
        super().__init__(message)
