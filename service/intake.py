"""Intake, the first stage of the request path: request bytes → validated, projected, resampled histories.

Pure functions over a :class:`PredictRequest` and a :class:`SiteMap` (nothing here knows HTTP or threads);
problems are raised as :class:`service.errors.RequestInvalid` with FastAPI-style entries at
``["body", "agents", i, "history", j, field]``, all of a request's problems together (at most ``MAX_ERRORS``).

1. :func:`precheck_request` refuses oversized or duplicate-key bodies before they are materialised;
   :func:`parse_request` is the schema parse (pydantic: types, ranges, units); :func:`parse_checked` gives the
   answer of the two in that order at the cost of about one parse.
2. :func:`intake` checks what the schema cannot (the frame's coordinate pairs, duplicate agent ids),
   projects ``wgs84`` positions with the site's :class:`service.geometry.SiteProjection` (headings, CCW from true
   east, get the grid convergence added so they are CCW from the site's +x), and resamples every history onto the
   model's grid (``RasterSpec.history_steps`` states, ``history_step_s`` apart, ending at the newest state) with
   :func:`service.history.resample`, which validates times and values and derives missing accel / yaw rate.
"""

from __future__ import annotations

import functools
import json
import math
import typing
from dataclasses import dataclass, field
from typing import Any, TypeVar

import numpy as np
import numpy.typing as npt
from pydantic import BaseModel, ValidationError

from service.errors import RequestInvalid, TooLarge
from service.history import (
    MAX_SPEED_MPS,
    RAW_ANCHOR_WINDOWS_S,
    HistoryError,
    ResampledHistory,
    anchored,
    dead_reckoned_many,
    plausible_many,
    raw_anchor_args,
    resample,
)
from service.maps import SiteMap
from service.raster import RasterSpec
from service.schemas import (
    MAX_ABS_ACCEL_MPS2,
    MAX_ABS_XY_M,
    MAX_ABS_YAW_RATE_RADPS,
    VEHICLE_SIZES_M,
    Agent,
    PredictRequest,
)

MAX_ERRORS = 50  # validation entries reported per request
_Body = TypeVar("_Body", bound=BaseModel)
_STATE_LOW = np.array([0.0, -MAX_ABS_ACCEL_MPS2, -MAX_ABS_YAW_RATE_RADPS], dtype=np.float64)
_STATE_HIGH = np.array([MAX_SPEED_MPS, MAX_ABS_ACCEL_MPS2, MAX_ABS_YAW_RATE_RADPS], dtype=np.float64)


@dataclass
class Intake:
    """A request's agents after intake, in request order."""

    histories: list[ResampledHistory]
    sizes_m: list[tuple[float, float]]  # (length_m, width_m)
    warnings: list[list[dict[str, str]]]
    #: Per agent, the states as received (t s, x m, y m), site frame, before resampling: what live accuracy
    #: (:mod:`service.accuracy`) scores earlier predictions against.
    observed: list[tuple[npt.NDArray[np.float64], npt.NDArray[np.float64], npt.NDArray[np.float64]]] = \
        field(default_factory=list)

    @property
    def poses(self) -> npt.NDArray[np.float64]:
        """(N, 3) newest pose per agent, site frame: x_m, y_m, heading_rad."""
        return np.array([h.newest_pose for h in self.histories], dtype=np.float64)

    @property
    def t_newest(self) -> npt.NDArray[np.float64]:
        """(N,) newest state's time per agent, s (the request's epoch)."""
        return np.array([h.t[-1] for h in self.histories])

    @property
    def states(self) -> npt.NDArray[np.float32]:
        """(N, 3) the model's state input: newest (speed m/s, accel m/s², yaw rate rad/s), clipped to the schema's
        ranges (a derived value can fall outside them)."""
        return np.clip(np.stack([h.state_vector for h in self.histories]), _STATE_LOW, _STATE_HIGH).astype(np.float32)


# ----------------------------------------------------------------------------- error entries


def _json_safe(v: Any) -> Any:
    """A validation error's ``input`` for the response: scalars only, NaN/Inf as strings, long strings cut."""
    if isinstance(v, bool) or v is None or isinstance(v, int):
        return v
    if isinstance(v, float):
        return v if math.isfinite(v) else repr(v)
    if isinstance(v, (bytes, bytearray)):
        v = v[:200].decode("utf-8", "replace")
    if isinstance(v, str):
        return v if len(v) <= 200 else v[:200] + "…"
    return None


def entry(loc: list[str | int], msg: str, typ: str, value: Any = None) -> dict[str, Any]:
    """One FastAPI-style validation entry (``type``, ``loc``, ``msg``, and the bad ``input`` when it is a scalar)."""
    e: dict[str, Any] = {"type": typ, "loc": loc, "msg": msg}
    safe = _json_safe(value)
    if safe is not None:
        e["input"] = safe
    return e


def _max_length(model: type[Agent] | type[PredictRequest], name: str) -> int:
    return int(next(m.max_length for m in model.model_fields[name].metadata if getattr(m, "max_length", None)))


_AGENT_ID_MAX_CHARS = _max_length(Agent, "agent_id")
_SITE_ID_MAX_CHARS = _max_length(PredictRequest, "site_id")


# ----------------------------------------------------------------------------- bytes → request


class _DuplicateKey(ValueError):
    def __init__(self, key: str, keys: list[str]) -> None:
        super().__init__(key)
        self.key = key
        self.keys = keys


def _unique_keys(pairs: list[tuple[str, Any]]) -> dict[str, Any]:
    """``json.loads`` object hook: refuses an object that names a key twice (JSON parsers keep the last silently)."""
    doc = dict(pairs)
    if len(doc) != len(pairs):
        seen: set[str] = set()
        for key, _ in pairs:
            if key in seen:
                raise _DuplicateKey(key, list(doc))
            seen.add(key)
    return doc


def precheck_request(body: bytes, max_agents: int, max_states: int) -> None:
    """The checks that must come before the request is materialised, cheapest first.

    1. An upper bound from the raw bytes (C speed, nothing allocated): a valid request has at most
       ``1 + max_agents · (1 + max_states)`` JSON objects, plus the ``{`` its strings may hold (agent ids of at
       most 128 characters, a site id of at most 64), so a body with more ``{`` is refused at once (413).
    2. One pass of the standard JSON parser (about as fast as the schema parse, ~5x the body in memory while it
       runs) that refuses duplicate keys (422 naming the key) and counts agents (413) and each agent's states (422)
       before the schema parse builds a model object per state.

    Bodies it cannot parse pass through: the schema parse names their problem.
    """
    _brace_bound(body, max_agents, max_states)
    try:
        doc = json.loads(body, object_pairs_hook=_unique_keys)
    except _DuplicateKey as exc:
        raise RequestInvalid([entry(["body"], f"duplicate key {exc.key!r} in a JSON object (keys {exc.keys}); "
                                    "every key may appear once per object", "duplicate_key", exc.key)]) from None
    except (ValueError, RecursionError):
        return
    agents = doc.get("agents") if isinstance(doc, dict) else None
    if not isinstance(agents, list):
        return
    histories = [a.get("history") if isinstance(a, dict) else None for a in agents]
    _refuse_counts(len(agents), [len(h) if isinstance(h, list) else 0 for h in histories], max_agents, max_states)


def _refuse_counts(agents: int, history_states: list[int], max_agents: int, max_states: int) -> None:
    """413 for more than ``max_agents`` agents, else 422 naming each history of more than ``max_states`` states."""
    if agents > max_agents:
        raise TooLarge(f"{agents} agents in one request; at most {max_agents} are allowed "
                       "(MMP_MAX_AGENTS_PER_REQUEST)")
    errors = [_history_too_long(i, n, max_states) for i, n in enumerate(history_states) if n > max_states]
    if errors:
        raise RequestInvalid(errors[:MAX_ERRORS])


def _brace_bound(body: bytes, max_agents: int, max_states: int) -> None:
    """:func:`precheck_request`'s first check (413 on more ``{`` than a request of the limits can hold)."""
    objects = 1 + max_agents * (1 + max_states)
    braces = body.count(b"{")
    if braces > objects + max_agents * _AGENT_ID_MAX_CHARS + _SITE_ID_MAX_CHARS:
        raise TooLarge(f"request body holds {braces} '{{' characters; a request of at most {max_agents} agents "
                       f"(MMP_MAX_AGENTS_PER_REQUEST) with at most {max_states} states each (MMP_MAX_HISTORY_STATES) "
                       f"holds at most {objects} JSON objects")


@functools.cache
def _model_parts(cls: type[BaseModel]) -> tuple[tuple[str, ...], tuple[str, ...]]:
    """(fields that can hold models, fields that can hold strings) of a schema class."""
    def holds(tp: Any, kind: type) -> bool:
        if isinstance(tp, type) and issubclass(tp, kind):
            return True
        return any(holds(a, kind) for a in typing.get_args(tp))

    fields = cls.model_fields.items()
    return (tuple(n for n, f in fields if holds(f.annotation, BaseModel)),
            tuple(n for n, f in fields if holds(f.annotation, str)))


def _colons_expected(value: Any) -> int:
    """The ``:`` a parsed body's JSON text must hold: one per key (each model's ``model_fields_set``, nested models
    included) plus those inside its string values."""
    if isinstance(value, BaseModel):
        given = value.model_fields_set
        nested, strings = _model_parts(type(value))
        n = len(given)
        for k in strings:
            if k in given:
                v = getattr(value, k)
                n += v.count(":") if isinstance(v, str) else _colons_expected(v)
        for k in nested:
            if k in given:
                n += _colons_expected(getattr(value, k))
        return n
    if isinstance(value, list) and value:
        head = value[0]
        if isinstance(head, BaseModel) and _model_parts(type(head)) == ((), ()) and all(type(v) is type(head) for v in value):
            return sum(len(v.model_fields_set) for v in value)  # e.g. states: keys only
        return sum(_colons_expected(v) for v in value)
    return 0


def _keys_distinct(body: bytes, parsed: BaseModel) -> bool:
    """True only when no object of ``body`` names a key twice; False may be a false alarm (then ask the exact check).

    Every key of a body the strict schema accepted is a field of its object and holds no ``:``, and a number holds
    none, so the text's colons are one per key plus those written inside string values. A repeated key loses one
    key and its value's colons from the parsed body, so the counts then differ, unless a string wrote a colon as
    ``\\u003a`` (one more in the parsed value than in the text): bodies with a ``\\u`` escape take the exact check."""
    if b"\\u" in body:
        return False
    return body.count(b":") == _colons_expected(parsed)


def parse_checked(body: bytes, schema: type[_Body], max_agents: int, max_states: int) -> _Body:
    """:func:`precheck_request` then :func:`parse_request`, with the same answer (the precheck's refusal wins over
    a schema error) for about the cost of the schema parse alone: the standard parser's pass with its per-object
    hook, several times the schema parse, runs only when the schema parse fails or :func:`_keys_distinct` cannot
    rule out a repeated key. The parse itself is bounded first (:func:`_brace_bound`)."""
    _brace_bound(body, max_agents, max_states)
    try:
        req = parse_request(body, schema)
    except RequestInvalid:
        precheck_request(body, max_agents, max_states)  # its refusal, when it has one, comes first
        raise
    if not _keys_distinct(body, req):
        precheck_request(body, max_agents, max_states)  # names the repeated key (or finds none: a false alarm)
    agents = getattr(req, "agents", None)
    if isinstance(agents, list):
        _refuse_counts(len(agents), [len(a.history) for a in agents], max_agents, max_states)
    return req


def _history_too_long(index: int, states: int, max_states: int) -> dict[str, Any]:
    return entry(["body", "agents", index, "history"],
                 f"has {states} states; at most {max_states} are accepted (MMP_MAX_HISTORY_STATES)", "too_long")


def parse_request(body: bytes, schema: type[_Body] = PredictRequest) -> _Body:  # type: ignore[assignment]
    """JSON bytes → :class:`PredictRequest` (or another body model: ``POST /v1/conflicts``'s, the observations');
    ``RequestInvalid`` with FastAPI-style entries (NaN/Infinity refused)."""
    try:
        return schema.model_validate_json(body)
    except ValidationError as exc:
        entries = []
        for e in exc.errors(include_url=False)[:MAX_ERRORS]:
            value = e.get("input")
            msg = e["msg"]
            if e["type"] != "json_invalid" and _json_safe(value) is not None:
                msg = f"{msg}, got {value!r}"
            entries.append(entry(["body", *e["loc"]], msg, e["type"], value))
        raise RequestInvalid(entries) from None


# ----------------------------------------------------------------------------- request → histories


def intake(req: PredictRequest, site: SiteMap, spec: RasterSpec, *, max_history_states: int, max_gap_s: float,
           bounds_margin_m: float) -> Intake:
    """Semantic checks, projection and resampling of every agent of ``req`` on ``site`` (module docstring)."""
    errors: list[dict[str, Any]] = []
    seen: dict[str, int] = {}
    wgs = req.frame == "wgs84"
    need, other = (("lon", "lat"), ("x", "y")) if wgs else (("x", "y"), ("lon", "lat"))
    for i, agent in enumerate(req.agents):
        base: list[str | int] = ["body", "agents", i]
        if agent.agent_id in seen:
            errors.append(entry([*base, "agent_id"], f"duplicate agent_id {agent.agent_id!r} (also agents[{seen[agent.agent_id]}])",
                                "duplicate", agent.agent_id))
        else:
            seen[agent.agent_id] = i
        if len(agent.history) > max_history_states:
            errors.append(_history_too_long(i, len(agent.history), max_history_states))
            continue
        for j, s in enumerate(agent.history):
            for f in need:
                if getattr(s, f) is None:
                    errors.append(entry([*base, "history", j, f], f"Field required: frame {req.frame!r} needs "
                                        f"{need[0]} and {need[1]}", "missing"))
            for f in other:
                if getattr(s, f) is not None:
                    errors.append(entry([*base, "history", j, f], f"must be absent with frame {req.frame!r} "
                                        f"(give {need[0]}/{need[1]})", "extra_forbidden", getattr(s, f)))
        if len(errors) >= MAX_ERRORS:
            break
    if errors:
        raise RequestInvalid(errors[:MAX_ERRORS])

    cols = [_columns(a) for a in req.agents]
    if wgs:
        errors.extend(project(site, cols))
        if errors:
            raise RequestInvalid(errors[:MAX_ERRORS])
    histories: list[ResampledHistory] = []
    sizes: list[tuple[float, float]] = []
    warnings: list[list[dict[str, str]]] = []
    checked = plausible_many(cols, max_gap_s).tolist()  # every agent's checks at once; a failing one is named below
    reckoned: list[tuple[float, float, float] | None] = [None] * len(cols)
    if spec.anchor in RAW_ANCHOR_WINDOWS_S and all(checked):  # the raw-window origins of all agents at once too
        rx, ry, rn = dead_reckoned_many([(c["t"], c["x"], c["y"], c["heading"], c["speed"]) for c in cols],
                                        *raw_anchor_args(spec.anchor))
        reckoned = list(zip(rx.tolist(), ry.tolist(), rn.tolist()))
    for i, (agent, c) in enumerate(zip(req.agents, cols)):
        try:
            h = anchored(resample(c["t"], c["x"], c["y"], c["heading"], c["speed"], c["accel"], c["yaw_rate"],
                                  max_gap_s=max_gap_s, checked=checked[i], reckoned=reckoned[i],
                                  **spec.resample_kwargs()),
                         spec.anchor)
        except HistoryError as exc:
            loc: list[str | int] = ["body", "agents", i, "history"]
            if exc.index is not None:
                loc.append(exc.index)
                if exc.field is not None:
                    loc.append({"x": "lon", "y": "lat"}.get(exc.field, exc.field) if wgs else exc.field)
            errors.append(entry(loc, str(exc), "history"))
            if len(errors) >= MAX_ERRORS:
                break
            continue
        histories.append(h)
        sizes.append(vehicle_size(agent))
        warnings.append(agent_warnings(h, site, spec, bounds_margin_m))
    if errors:
        raise RequestInvalid(errors[:MAX_ERRORS])
    return Intake(histories, sizes, warnings, [(c["t"], c["x"], c["y"]) for c in cols])


def project(site: SiteMap, cols: list[dict[str, Any]]) -> list[dict[str, Any]]:
    """In place: lon/lat → site x/y and headings + grid convergence, all agents in one projection call.
    Returns the entries of positions that cannot be projected."""
    lon = np.concatenate([c["x"] for c in cols])
    lat = np.concatenate([c["y"] for c in cols])
    x, y, conv = site.projection.to_site_with_convergence(lon, lat)
    bad = ~(np.isfinite(x) & np.isfinite(y) & np.isfinite(conv)) | (np.abs(x) > MAX_ABS_XY_M) | (np.abs(y) > MAX_ABS_XY_M)
    errors: list[dict[str, Any]] = []
    offset = 0
    for i, c in enumerate(cols):
        n = len(c["t"])
        sl = slice(offset, offset + n)
        if bad[sl].any():
            j = int(np.argmax(bad[sl]))
            errors.append(entry(["body", "agents", i, "history", j, "lon"],
                                f"lon/lat ({float(lon[offset + j])!r}, {float(lat[offset + j])!r}) cannot be projected "
                                f"to the site frame of {site.site_id!r} (more than {MAX_ABS_XY_M:g} m from its origin)",
                                "projection", float(lon[offset + j])))
        c["x"], c["y"] = x[sl], y[sl]
        c["heading"] = c["heading"] + conv[sl]
        offset += n
    return errors


def agent_warnings(h: ResampledHistory, site: SiteMap, spec: RasterSpec, bounds_margin_m: float) -> list[dict[str, str]]:
    """The warnings of one served agent: outside the site's bounds, shorter history than the model's."""
    out: list[dict[str, str]] = []
    x, y, _ = h.newest_pose
    if not site.in_bounds(x, y, bounds_margin_m):
        b = site.bounds_m
        out.append({"code": "outside_site_bounds",
                    "message": f"newest position ({x:.1f}, {y:.1f}) m is outside the bounds of site {site.site_id!r} "
                               f"[{b[0]:.0f}, {b[1]:.0f}, {b[2]:.0f}, {b[3]:.0f}] m; the model sees no road there"})
    if len(h) < spec.history_steps:
        out.append({"code": "short_history",
                    "message": f"history covers {len(h)} of the model's {spec.history_steps} steps of "
                               f"{spec.history_step_s:g} s"})
    return out


def _columns(agent: Agent) -> dict[str, Any]:
    """An agent's history as float arrays; ``x``/``y`` hold lon/lat for wgs84 until projected; NaN = not given."""
    nan = math.nan
    rows = [
        (s.t,
         s.x if s.x is not None else (s.lon if s.lon is not None else nan),
         s.y if s.y is not None else (s.lat if s.lat is not None else nan),
         s.heading, s.speed,
         nan if s.accel is None else s.accel,
         nan if s.yaw_rate is None else s.yaw_rate)
        for s in agent.history
    ]
    cols = np.array(rows, dtype=np.float64).T.copy()  # (7, n), each row contiguous: one allocation, not seven
    return dict(zip(("t", "x", "y", "heading", "speed", "accel", "yaw_rate"), cols))


def vehicle_size(agent: Agent) -> tuple[float, float]:
    """(length, width) metres: the agent's own figures, else its type's default, else a dump truck's."""
    default = VEHICLE_SIZES_M[agent.vehicle_type or "dump_truck"]
    return (agent.length_m or default[0], agent.width_m or default[1])
