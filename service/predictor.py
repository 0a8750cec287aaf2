"""Request → response: validate, resample, rasterize, batch through the model, decode, filter, serialize.

Nothing here knows HTTP: problems are raised as :mod:`service.errors` exceptions and
:mod:`service.api` maps them to status codes. The CPU work of a request (parsing included) runs
on a small thread pool (``MMP_PREPARE_THREADS``), inference on the :class:`MicroBatcher`'s one
worker thread. Only a small request (at most ``MMP_INLINE_MAX_AGENTS`` agents, body up to 16 KiB:
a fraction of a millisecond of work) is prepared and serialized on the event loop, where two
thread hops would cost more than the work itself; inference never runs there.

Per agent (site frame throughout; DESIGN.md §3):

1. ``wgs84`` positions are projected with the site's :class:`SiteProjection`; headings (CCW from
   true east) get the grid convergence at each state added, so they are CCW from the site's +x.
2. The history is validated and resampled onto the model's grid (``raster_spec.history_steps``
   states, ``history_step_s`` apart, ending at the newest state); :class:`HistoryError` becomes a
   422 entry at ``["body", "agents", i, "history", j, field]``.
3. The raster is drawn with the model's own RasterSpec; the state vector is the newest
   resampled (speed, accel, yaw_rate). When the model declares a ``drive_side`` and the site drives
   on the other side, both are mirrored (:mod:`service.drive_side`) and so, after the model, are
   its trajectories: everything from step 4 on is in the real world.
4. The model's agent-frame trajectories are rotated into the site frame at the newest pose,
   checked by :mod:`service.drivable` (skipping the first half vehicle length), renormalised,
   sorted by probability and written in the request's frame.
"""

from __future__ import annotations

import asyncio
import json
import logging
import math
import time
from concurrent.futures import Future, ThreadPoolExecutor
from dataclasses import dataclass, field
from typing import Any, Literal

import numpy as np
import numpy.typing as npt
import pydantic_core
from pydantic import ValidationError

from service.batching import BatchOutput, MicroBatcher, Ticket
from service.drivable import filter_modes
from service.drive_side import mirror_agent_xy, mirror_rasters_inplace, mirror_states, needs_mirror
from service.errors import RequestInvalid, TooLarge, Unavailable, UnknownSite
from service.geometry import agent_to_site_batch
from service.history import MAX_SPEED_MPS, HistoryError, ResampledHistory, resample
from service.maps import SiteMap, load_maps_dir
from service.metrics import ServiceMetrics
from service.model import LoadedModel, future_times, load_model
from service.raster import prepare_site, rasterize_batch
from service.render import draw_modes, encode_png
from service.schemas import (
    MAX_ABS_ACCEL_MPS2,
    MAX_ABS_XY_M,
    MAX_ABS_YAW_RATE_RADPS,
    VEHICLE_SIZES_M,
    Agent,
    PredictRequest,
)
from service.settings import Settings

log = logging.getLogger(__name__)

MAX_ERRORS = 50  # validation entries reported per request
INLINE_MAX_BODY_BYTES = 16 * 1024  # bodies up to this size are parsed on the event loop (~0.1 ms)
# A body parsed on a worker thread counts as len(body) // this many agents while it waits for the thread
# (an underestimate: one agent with a 6-state history is ~700 bytes), so requests queued for the
# preparation threads are bounded by MMP_MAX_QUEUE_AGENTS too instead of piling up unbounded.
PROVISIONAL_BYTES_PER_AGENT = 4096
START_SKIP_FRACTION = 0.5  # drivable check skips this fraction of the vehicle length at the start of each path
_CONVERGENCE_STEP_DEG = 1e-5
# Model state input (speed, accel, yaw_rate) is clipped to the request's accepted ranges: derived values from jittery
# or very dense histories can be far outside them, and the model never saw such inputs.
_STATE_LOW = np.array([0.0, -MAX_ABS_ACCEL_MPS2, -MAX_ABS_YAW_RATE_RADPS], dtype=np.float64)
_STATE_HIGH = np.array([MAX_SPEED_MPS, MAX_ABS_ACCEL_MPS2, MAX_ABS_YAW_RATE_RADPS], dtype=np.float64)

State = Literal["warming_up", "ready", "draining", "stopped", "failed"]


# After a request with a body this large (~100 agents), the C heap is trimmed, so the pages its parse, rasters and
# response freed go back to the OS (measured 2026-12-16, default model, 2 cores, MMP_MAX_BATCH_AGENTS=64: three
# 256-agent requests left the process at 233 MB resident with the trim, 240 MB without, 214 MB idle). Inference never runs more than
# MMP_MAX_BATCH_AGENTS agents at once, which bounds onnxruntime's arena.
TRIM_AFTER_BODY_BYTES = 64 * 1024


def _libc_trim() -> Any:
    try:
        import ctypes
        import ctypes.util

        name = ctypes.util.find_library("c")
        return getattr(ctypes.CDLL(name), "malloc_trim", None) if name else None
    except (OSError, AttributeError):
        return None


_MALLOC_TRIM = _libc_trim()


def release_memory() -> None:
    """Give the C heap's free pages back to the OS (glibc ``malloc_trim``; a no-op elsewhere)."""
    if _MALLOC_TRIM is not None:
        _MALLOC_TRIM(0)


@dataclass
class Resources:
    """What the service loads at start-up."""

    model: LoadedModel
    sites: dict[str, SiteMap]


def load_resources(settings: Settings) -> Resources:
    """Load the model and every map; raises :class:`service.model.ModelError` / :class:`service.maps.MapError`."""
    model = load_model(settings.model_path, intra_op_threads=settings.ort_intra_op_threads)
    sites = load_maps_dir(settings.maps_dir)
    return Resources(model=model, sites=sites)


@dataclass
class Prepared:
    """One request's agents, ready for the model. Arrays have N rows."""

    request: PredictRequest
    site: SiteMap
    agent_ids: list[str]
    histories: list[ResampledHistory]
    sizes_m: list[tuple[float, float]]
    poses: npt.NDArray[np.float64]  # (N, 3) site frame x_m, y_m, heading_rad
    t_newest: npt.NDArray[np.float64]  # (N,)
    rasters: npt.NDArray[np.uint8]  # (N, S, S, 3)
    states: npt.NDArray[np.float32]  # (N, 3)
    warnings: list[list[dict[str, str]]]
    timings: dict[str, float] = field(default_factory=dict)
    mirrored: bool = False  # rasters/states mirrored for the model's drive side (service.drive_side)


@dataclass
class Decoded:
    """Model output after decoding and the drivable check, modes in model order."""

    site_paths: npt.NDArray[np.float64]  # (N, M, H, 2)
    agent_paths: npt.NDArray[np.float64]  # (N, M, H, 2)
    probability: npt.NDArray[np.float64]  # (N, M) what the client gets
    raw: npt.NDArray[np.float64]  # (N, M)
    drivable: npt.NDArray[np.bool_]  # (N, M)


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


def _entry(loc: list[str | int], msg: str, typ: str, value: Any = None) -> dict[str, Any]:
    e: dict[str, Any] = {"type": typ, "loc": loc, "msg": msg}
    safe = _json_safe(value)
    if safe is not None:
        e["input"] = safe
    return e


def _max_length(model: type[Agent] | type[PredictRequest], name: str) -> int:
    return int(next(m.max_length for m in model.model_fields[name].metadata if getattr(m, "max_length", None)))


_AGENT_ID_MAX_CHARS = _max_length(Agent, "agent_id")
_SITE_ID_MAX_CHARS = _max_length(PredictRequest, "site_id")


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
    objects = 1 + max_agents * (1 + max_states)
    braces = body.count(b"{")
    if braces > objects + max_agents * _AGENT_ID_MAX_CHARS + _SITE_ID_MAX_CHARS:
        raise TooLarge(f"request body holds {braces} '{{' characters; a request of at most {max_agents} agents "
                       f"(MMP_MAX_AGENTS_PER_REQUEST) with at most {max_states} states each (MMP_MAX_HISTORY_STATES) "
                       f"holds at most {objects} JSON objects")
    try:
        doc = json.loads(body, object_pairs_hook=_unique_keys)
    except _DuplicateKey as exc:
        raise RequestInvalid([_entry(["body"], f"duplicate key {exc.key!r} in a JSON object (keys {exc.keys}); "
                                     "every key may appear once per object", "duplicate_key", exc.key)]) from None
    except (ValueError, RecursionError):
        return
    agents = doc.get("agents") if isinstance(doc, dict) else None
    if not isinstance(agents, list):
        return
    if len(agents) > max_agents:
        raise TooLarge(f"{len(agents)} agents in one request; at most {max_agents} are allowed "
                       "(MMP_MAX_AGENTS_PER_REQUEST)")
    errors = []
    for i, agent in enumerate(agents):
        history = agent.get("history") if isinstance(agent, dict) else None
        if isinstance(history, list) and len(history) > max_states:
            errors.append(_history_too_long(i, len(history), max_states))
            if len(errors) >= MAX_ERRORS:
                break
    if errors:
        raise RequestInvalid(errors)


def _history_too_long(index: int, states: int, max_states: int) -> dict[str, Any]:
    return _entry(["body", "agents", index, "history"],
                  f"has {states} states; at most {max_states} are accepted (MMP_MAX_HISTORY_STATES)", "too_long")


def parse_request(body: bytes) -> PredictRequest:
    """JSON bytes → :class:`PredictRequest`; ``RequestInvalid`` with FastAPI-style entries (NaN/Infinity refused)."""
    try:
        return PredictRequest.model_validate_json(body)
    except ValidationError as exc:
        entries = []
        for e in exc.errors(include_url=False)[:MAX_ERRORS]:
            value = e.get("input")
            msg = e["msg"]
            if e["type"] != "json_invalid" and _json_safe(value) is not None:
                msg = f"{msg}, got {value!r}"
            entries.append(_entry(["body", *e["loc"]], msg, e["type"], value))
        raise RequestInvalid(entries) from None


class Predictor:
    """Owns the model, the sites, the batcher and the preparation threads for one app."""

    def __init__(self, resources: Resources, settings: Settings, metrics: ServiceMetrics) -> None:
        self.model = resources.model
        self.sites = resources.sites
        self.settings = settings
        self.metrics = metrics
        self.spec = self.model.spec
        md = self.model.metadata
        self.model_ref: dict[str, Any] = {
            "name": md.name, "version": md.version, "sha256": self.model.sha256,
            "modes": md.modes, "horizon_s": md.horizon_s, "step_s": md.step_s,
        }
        self.state: State = "warming_up"
        self.batcher = MicroBatcher(
            self.model.run,
            max_batch=settings.max_batch_agents,
            max_wait_s=settings.max_wait_s,
            max_queue_agents=settings.max_queue_agents,
            on_batch=self._on_batch,
        )
        self.executor = ThreadPoolExecutor(max_workers=settings.prepare_threads, thread_name_prefix="mmp-prep")
        metrics.model_info.set(1, name=md.name, version=md.version, sha256=self.model.sha256)
        metrics.sites.set(len(self.sites))

    # ---- lifecycle

    def _on_batch(self, agents: int, infer_s: float) -> None:
        self.metrics.batch_agents.observe(agents)
        self.metrics.batches.inc()

    def warm_up(self) -> float:
        """Blocking: the sites' raster tables (:func:`service.raster.prepare_site`), then warm-up inferences at
        batch 1 and at the maximum batch. Returns seconds."""
        t0 = time.perf_counter()
        self.prepare_sites(self.sites)
        sizes = (1, self.settings.max_batch_agents) if self.settings.max_batch_agents > 1 else (1,)
        self.model.warmup(self.settings.warmup_runs, sizes)
        return time.perf_counter() - t0

    def start(self) -> None:
        self.batcher.start()

    def mark_ready(self) -> None:
        if self.state == "warming_up":
            self.state = "ready"

    def drain(self) -> None:
        if self.state in ("warming_up", "ready"):
            self.state = "draining"

    def close(self) -> None:
        self.state = "stopped"
        self.batcher.stop()
        self.executor.shutdown(wait=True, cancel_futures=True)

    def readiness(self) -> tuple[bool, str | None]:
        if self.state == "ready":
            return True, None
        return False, self.state

    def _admissible(self) -> None:
        if self.state in ("warming_up", "failed"):
            raise Unavailable("not_ready", "the model is warming up" if self.state == "warming_up" else "warm-up failed")
        if self.state == "stopped":
            raise Unavailable("stopping", "the service is shutting down")
        self.batcher.check_capacity()

    # ---- the pipeline

    async def predict(self, body: bytes, info: dict[str, Any] | None = None) -> bytes:
        """``POST /predict``: JSON body → JSON response bytes."""
        prepared, out = await self._run(body, info, single=False)
        if self._inline(prepared):
            return self._finish_predict(prepared, out)
        return await self._in_pool(self._finish_predict, prepared, out)

    async def predict_and_trim(self, body: bytes, info: dict[str, Any] | None = None) -> bytes:
        """:meth:`predict`, then, after a large request, free memory back to the OS (see :func:`release_memory`)."""
        data = await self.predict(body, info)
        if len(body) >= TRIM_AFTER_BODY_BYTES:
            await asyncio.get_running_loop().run_in_executor(self.executor, release_memory)
        return data

    async def render(self, body: bytes, info: dict[str, Any] | None = None) -> bytes:
        """``POST /v1/render``: JSON body with one agent → PNG bytes."""
        prepared, out = await self._run(body, info, single=True)
        return await self._in_pool(self._finish_render, prepared, out)

    def _inline(self, prepared: Prepared) -> bool:
        return len(prepared.agent_ids) <= self.settings.inline_max_agents

    async def _in_pool(self, fn: Any, *args: Any) -> Any:
        return await asyncio.wrap_future(self.executor.submit(fn, *args))

    async def _run(self, body: bytes, info: dict[str, Any] | None, single: bool) -> tuple[Prepared, BatchOutput]:
        self._admissible()
        t0 = time.perf_counter()
        if len(body) <= INLINE_MAX_BODY_BYTES and self.settings.inline_max_agents > 0:
            req = self._parse(body)  # small: cheaper here than a thread hop
            if len(req.agents) <= self.settings.inline_max_agents:
                prepared, ticket = self._prepare(req, single, t0)
            else:
                # admitted here, before waiting for a thread: the wait counts against the queue bound
                site = self._check(req, single)
                early = self.batcher.admit(len(req.agents))
                prepared, ticket = await self._prepare_in_pool(req, single, t0, early, site)
        else:
            # provisional, see above; capped at the per-request limit so an oversized request gets its 413, not a 503
            guess = min(len(body) // PROVISIONAL_BYTES_PER_AGENT, self.settings.max_agents_per_request)
            early = self.batcher.admit(max(1, guess))
            prepared, ticket = await self._prepare_in_pool(body, single, t0, early)
        try:
            n = len(prepared.agent_ids)
            if info is not None:
                info["agents"] = n
                info["site_id"] = prepared.site.site_id
            self.metrics.request_agents.observe(n)
            out = await self.batcher.infer(ticket, prepared.rasters, prepared.states)
        finally:
            self.batcher.release(ticket)
        self.metrics.stage.observe(out.queue_s, stage="queue")
        self.metrics.stage.observe(out.infer_s, stage="infer")
        return prepared, out

    async def _prepare_in_pool(self, req: PredictRequest | bytes, single: bool, t0: float, early: Ticket,
                               site: SiteMap | None = None) -> tuple[Prepared, Ticket]:
        """``_prepare`` on a worker thread, holding the ``early`` reservation while it waits (released on any failure)."""
        try:
            cfut: Future[tuple[Prepared, Ticket]] = self.executor.submit(self._prepare, req, single, t0, early, site)
        except BaseException:
            self.batcher.release(early)
            raise
        try:
            return await asyncio.wrap_future(cfut)
        except asyncio.CancelledError:
            cfut.add_done_callback(lambda f: self._release_abandoned(f, early))  # its tickets must go back
            raise

    def _release_abandoned(self, cfut: Future[tuple[Prepared, Ticket]], early: Ticket | None = None) -> None:
        if early is not None:
            self.batcher.release(early)  # idempotent: a no-op when _prepare released or used it
        if not cfut.cancelled() and cfut.exception() is None:
            self.batcher.release(cfut.result()[1])

    def _parse(self, body: bytes) -> PredictRequest:
        precheck_request(body, self.settings.max_agents_per_request, self.settings.max_history_states)
        return parse_request(body)

    def _check(self, req: PredictRequest, single: bool) -> SiteMap:
        """The per-request limits and the site lookup (before any reservation)."""
        n = len(req.agents)
        if n > self.settings.max_agents_per_request:
            raise TooLarge(f"{n} agents in one request; at most {self.settings.max_agents_per_request} are allowed "
                           "(MMP_MAX_AGENTS_PER_REQUEST)")
        if single and n != 1:
            raise RequestInvalid([_entry(["body", "agents"], f"POST /v1/render takes exactly one agent, got {n}", "too_long")])
        return self._site(req.site_id)

    def _prepare(self, req: PredictRequest | bytes, single: bool, t0: float, early: Ticket | None = None,
                 site: SiteMap | None = None) -> tuple[Prepared, Ticket]:
        """Parse (when given bytes), check limits, admit, validate and resample, rasterize.

        ``early`` is a reservation made before the thread hop: kept when it matches the agent count, else
        swapped for an exact one (which may be refused with 503 queue_full). ``site`` skips the checks done then.
        """
        ticket: Ticket | None = early
        try:
            if isinstance(req, bytes):
                req = self._parse(req)
            if site is None:
                site = self._check(req, single)
            n = len(req.agents)
            if ticket is not None and ticket.agents != n:
                self.batcher.release(ticket)
                ticket = None
            if ticket is None:
                ticket = self.batcher.admit(n)
        except BaseException:
            if ticket is not None:
                self.batcher.release(ticket)
            raise
        try:
            histories, sizes, warnings = self._histories(req, site)
            t1 = time.perf_counter()
            spec = self.spec
            rasters = np.empty((n, spec.size_px, spec.size_px, 3), dtype=np.uint8)
            rasterize_batch(site, histories, sizes, spec, out=rasters)
            states = np.clip(np.stack([h.state_vector for h in histories]), _STATE_LOW, _STATE_HIGH).astype(np.float32)
            mirrored = needs_mirror(site.drive_side, self.model.metadata.drive_side)
            if mirrored:
                mirror_rasters_inplace(rasters)
                states = mirror_states(states)
            t2 = time.perf_counter()
        except BaseException:
            self.batcher.release(ticket)
            raise
        poses = np.array([h.newest_pose for h in histories], dtype=np.float64)
        self.metrics.stage.observe(t1 - t0, stage="validate")
        self.metrics.stage.observe(t2 - t1, stage="rasterize")
        prepared = Prepared(
            request=req, site=site, agent_ids=[a.agent_id for a in req.agents], histories=histories, sizes_m=sizes,
            poses=poses, t_newest=np.array([h.t[-1] for h in histories]), rasters=rasters, states=states,
            warnings=warnings, mirrored=mirrored,
        )
        return prepared, ticket

    def prepare_sites(self, sites: dict[str, SiteMap]) -> None:
        """Blocking: what rasterizing each site with the model's spec needs (run off the event loop)."""
        for site in sites.values():
            prepare_site(site, self.spec)

    def replace_sites(self, sites: dict[str, SiteMap]) -> None:
        """Serve ``sites`` from now on (one reference swap: requests already prepared keep their old SiteMap)."""
        self.sites = sites
        self.metrics.sites.set(len(sites))

    def _site(self, site_id: str | None) -> SiteMap:
        sites = self.sites  # read once: a map reload swaps the dict, never mutates it
        if site_id is None:
            if len(sites) == 1:
                return next(iter(sites.values()))
            raise RequestInvalid([_entry(
                ["body", "site_id"], f"is required when several sites are loaded (loaded: {sorted(sites)})", "missing"
            )])
        site = sites.get(site_id)  # a lookup, never a path: site ids are not joined into file names
        if site is None:
            raise UnknownSite(site_id, sorted(sites))
        return site

    def _histories(self, req: PredictRequest, site: SiteMap) -> tuple[
        list[ResampledHistory], list[tuple[float, float]], list[list[dict[str, str]]]
    ]:
        """Semantic checks, projection and resampling of every agent; all problems reported together."""
        errors: list[dict[str, Any]] = []
        seen: dict[str, int] = {}
        wgs = req.frame == "wgs84"
        need, other = (("lon", "lat"), ("x", "y")) if wgs else (("x", "y"), ("lon", "lat"))
        for i, agent in enumerate(req.agents):
            base: list[str | int] = ["body", "agents", i]
            if agent.agent_id in seen:
                errors.append(_entry([*base, "agent_id"], f"duplicate agent_id {agent.agent_id!r} (also agents[{seen[agent.agent_id]}])",
                                     "duplicate", agent.agent_id))
            else:
                seen[agent.agent_id] = i
            if len(agent.history) > self.settings.max_history_states:
                errors.append(_history_too_long(i, len(agent.history), self.settings.max_history_states))
                continue
            for j, s in enumerate(agent.history):
                for f in need:
                    if getattr(s, f) is None:
                        errors.append(_entry([*base, "history", j, f], f"Field required: frame {req.frame!r} needs "
                                             f"{need[0]} and {need[1]}", "missing"))
                for f in other:
                    if getattr(s, f) is not None:
                        errors.append(_entry([*base, "history", j, f], f"must be absent with frame {req.frame!r} "
                                             f"(give {need[0]}/{need[1]})", "extra_forbidden", getattr(s, f)))
            if len(errors) >= MAX_ERRORS:
                break
        if errors:
            raise RequestInvalid(errors[:MAX_ERRORS])

        cols = [_columns(a) for a in req.agents]
        if wgs:
            errors.extend(self._project(site, cols))
            if errors:
                raise RequestInvalid(errors[:MAX_ERRORS])
        spec = self.spec
        histories: list[ResampledHistory] = []
        sizes: list[tuple[float, float]] = []
        warnings: list[list[dict[str, str]]] = []
        for i, (agent, c) in enumerate(zip(req.agents, cols)):
            try:
                h = resample(c["t"], c["x"], c["y"], c["heading"], c["speed"], c["accel"], c["yaw_rate"],
                             steps=spec.history_steps, step_s=spec.history_step_s,
                             max_gap_s=self.settings.max_history_gap_s)
            except HistoryError as exc:
                loc: list[str | int] = ["body", "agents", i, "history"]
                if exc.index is not None:
                    loc.append(exc.index)
                    if exc.field is not None:
                        loc.append({"x": "lon", "y": "lat"}.get(exc.field, exc.field) if wgs else exc.field)
                errors.append(_entry(loc, str(exc), "history"))
                if len(errors) >= MAX_ERRORS:
                    break
                continue
            histories.append(h)
            sizes.append(_vehicle_size(agent))
            warnings.append(self._agent_warnings(h, site))
        if errors:
            raise RequestInvalid(errors[:MAX_ERRORS])
        return histories, sizes, warnings

    def _project(self, site: SiteMap, cols: list[dict[str, Any]]) -> list[dict[str, Any]]:
        """In place: lon/lat → site x/y and headings + grid convergence, all agents in two projection calls."""
        lon = np.concatenate([c["x"] for c in cols])
        lat = np.concatenate([c["y"] for c in cols])
        proj = site.projection
        x, y = proj.to_site(lon, lat)
        x1, y1 = proj.to_site(lon + _CONVERGENCE_STEP_DEG, lat)
        conv = np.arctan2(y1 - y, x1 - x)
        bad = ~(np.isfinite(x) & np.isfinite(y) & np.isfinite(conv)) | (np.abs(x) > MAX_ABS_XY_M) | (np.abs(y) > MAX_ABS_XY_M)
        errors: list[dict[str, Any]] = []
        offset = 0
        for i, c in enumerate(cols):
            n = len(c["t"])
            sl = slice(offset, offset + n)
            if bad[sl].any():
                j = int(np.argmax(bad[sl]))
                errors.append(_entry(["body", "agents", i, "history", j, "lon"],
                                     f"lon/lat ({float(lon[offset + j])!r}, {float(lat[offset + j])!r}) cannot be projected "
                                     f"to the site frame of {site.site_id!r} (more than {MAX_ABS_XY_M:g} m from its origin)",
                                     "projection",
                                     float(lon[offset + j])))
            c["x"], c["y"] = x[sl], y[sl]
            c["heading"] = c["heading"] + conv[sl]
            offset += n
        return errors

    def _agent_warnings(self, h: ResampledHistory, site: SiteMap) -> list[dict[str, str]]:
        out: list[dict[str, str]] = []
        x, y, _ = h.newest_pose
        if not site.in_bounds(x, y, self.settings.bounds_margin_m):
            b = site.bounds_m
            out.append({"code": "outside_site_bounds",
                        "message": f"newest position ({x:.1f}, {y:.1f}) m is outside the bounds of site {site.site_id!r} "
                                   f"[{b[0]:.0f}, {b[1]:.0f}, {b[2]:.0f}, {b[3]:.0f}] m; the model sees no road there"})
        if len(h) < self.spec.history_steps:
            out.append({"code": "short_history",
                        "message": f"history covers {len(h)} of the model's {self.spec.history_steps} steps of "
                                   f"{self.spec.history_step_s:g} s"})
        return out

    # ---- after inference

    def _decode(self, prepared: Prepared, out: BatchOutput) -> tuple[Decoded, npt.NDArray[np.bool_]]:
        traj = out.trajectories.astype(np.float64)
        if not (np.isfinite(traj).all() and np.isfinite(out.probabilities).all()):
            raise RuntimeError("the model produced non-finite outputs")
        if prepared.mirrored:
            traj = mirror_agent_xy(traj)
        site_paths = agent_to_site_batch(traj, prepared.poses)
        skip = START_SKIP_FRACTION * np.array([s[0] for s in prepared.sizes_m])
        res = filter_modes(prepared.site, prepared.poses[:, :2], site_paths, out.probabilities, skip)
        raw = np.clip(out.probabilities.astype(np.float64), 0.0, None)
        raw = raw / np.maximum(raw.sum(axis=1, keepdims=True), 1e-300)
        if prepared.request.filter_non_drivable:
            prob = res.probabilities
            all_failed = res.all_failed
            self.metrics.zeroed.inc(res.zeroed)
        else:
            prob = raw
            all_failed = np.zeros(len(prepared.agent_ids), dtype=bool)
        return Decoded(site_paths=site_paths, agent_paths=traj, probability=prob, raw=raw, drivable=res.drivable), all_failed

    def _add_filter_warnings(self, prepared: Prepared, all_failed: npt.NDArray[np.bool_]) -> None:
        for i in np.flatnonzero(all_failed):
            prepared.warnings[i].append({
                "code": "all_modes_non_drivable",
                "message": "every predicted mode crosses non-drivable ground; the raw probabilities are kept",
            })
        if all_failed.any():
            self.metrics.all_failed.inc(int(all_failed.sum()))

    def _finish_predict(self, prepared: Prepared, out: BatchOutput) -> bytes:
        t0 = time.perf_counter()
        dec, all_failed = self._decode(prepared, out)
        self._add_filter_warnings(prepared, all_failed)
        t1 = time.perf_counter()
        body = self._serialize(prepared, dec)
        t2 = time.perf_counter()
        self.metrics.stage.observe(t1 - t0, stage="filter")
        self.metrics.stage.observe(t2 - t1, stage="serialize")
        self.metrics.agents.inc(len(prepared.agent_ids))
        for w in prepared.warnings:
            for item in w:
                self.metrics.warnings.inc(code=item["code"])
        return body

    def _serialize(self, prepared: Prepared, dec: Decoded) -> bytes:
        req = prepared.request
        md = self.model.metadata
        times = np.round(future_times(prepared.t_newest, md.horizon_steps, md.step_s), 6).tolist()
        if req.frame == "wgs84":
            lon, lat = prepared.site.projection.to_wgs84(dec.site_paths[..., 0].ravel(), dec.site_paths[..., 1].ravel())
            shape = dec.site_paths.shape[:3]
            a, b = _rounded(lon.reshape(shape), 9), _rounded(lat.reshape(shape), 9)
            ka, kb = "lon", "lat"
        else:
            a, b = _rounded(dec.site_paths[..., 0], 3), _rounded(dec.site_paths[..., 1], 3)
            ka, kb = "x", "y"
        order = np.lexsort((-dec.raw, -dec.probability), axis=-1).tolist()
        prob = dec.probability.tolist()
        raw = dec.raw.tolist()
        drv = dec.drivable.tolist()
        predictions = []
        for i, agent_id in enumerate(prepared.agent_ids):
            ts = times[i]
            modes = [
                {"probability": prob[i][m], "raw_probability": raw[i][m], "drivable": drv[i][m],
                 "trajectory": [{"t": t, ka: u, kb: v} for t, u, v in zip(ts, a[i][m], b[i][m])]}
                for m in order[i]
            ]
            predictions.append({"agent_id": agent_id, "modes": modes, "warnings": prepared.warnings[i]})
        doc = {"site_id": prepared.site.site_id, "frame": req.frame, "model": self.model_ref, "predictions": predictions}
        return pydantic_core.to_json(doc)  # ~5x faster than json.dumps here; every number was checked finite

    def _finish_render(self, prepared: Prepared, out: BatchOutput) -> bytes:
        dec, all_failed = self._decode(prepared, out)
        self._add_filter_warnings(prepared, all_failed)
        raster = prepared.rasters[0][:, ::-1] if prepared.mirrored else prepared.rasters[0]  # the real world, unmirrored
        img = draw_modes(np.ascontiguousarray(raster), self.spec, dec.agent_paths[0], dec.probability[0].tolist(),
                         dec.drivable[0].tolist())
        return encode_png(img)


def _rounded(values: npt.NDArray[np.float64], decimals: int) -> list[Any]:
    return list(np.round(values, decimals).tolist())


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


def _vehicle_size(agent: Agent) -> tuple[float, float]:
    """(length, width) metres: the agent's own figures, else its type's default, else a dump truck's."""
    default = VEHICLE_SIZES_M[agent.vehicle_type or "dump_truck"]
    return (agent.length_m or default[0], agent.width_m or default[1])
