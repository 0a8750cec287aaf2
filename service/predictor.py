"""Request → response, the composition of the request path's stages, each in its own module:

``intake`` (:mod:`service.intake`: parse, validate, project, resample) → ``raster`` (:mod:`service.raster`) →
``infer`` (:mod:`service.batching`: micro-batches onto onnxruntime) → ``decode`` and ``filter``
(:mod:`service.decode`, :mod:`service.drivable`) → ``response`` (:mod:`service.response`).

Nothing here knows HTTP: problems are raised as :mod:`service.errors` exceptions and
:mod:`service.api` maps them to status codes. The CPU work of a request (parsing included) runs
on a small thread pool (``MMP_PREPARE_THREADS``), inference on the :class:`MicroBatcher`'s one
worker thread. Only a small request (at most ``MMP_INLINE_MAX_AGENTS`` agents, body up to 16 KiB:
a fraction of a millisecond of work) is prepared and serialized on the event loop, where two
thread hops would cost more than the work itself; inference never runs there.

Per agent, site frame throughout (``docs/design.md`` §Frames): when the model declares a ``drive_side`` and the
site drives on the other side, raster and state vector are mirrored for the model (:mod:`service.drive_side`) and
its trajectories mirrored back in decode.
"""

from __future__ import annotations

import asyncio
import logging
import time
from concurrent.futures import Future, ThreadPoolExecutor
from dataclasses import dataclass, field
from typing import Any, Literal

import numpy as np
import numpy.typing as npt

from service import response
from service.batching import BatchOutput, MicroBatcher, Ticket
from service.decode import Decoded, decode
from service.drive_side import mirror_rasters_inplace, mirror_states, needs_mirror
from service.errors import RequestInvalid, TooLarge, Unavailable, UnknownSite
from service.intake import Intake, entry, intake, parse_request, precheck_request
from service.maps import SiteMap, load_maps_dir
from service.metrics import ServiceMetrics
from service.model import LoadedModel, load_model
from service.raster import prepare_site, rasterize_batch
from service.render import draw_modes, encode_png
from service.schemas import PredictRequest
from service.settings import Settings

log = logging.getLogger(__name__)

INLINE_MAX_BODY_BYTES = 16 * 1024  # bodies up to this size are parsed on the event loop (~0.1 ms)
# A body parsed on a worker thread counts as len(body) // this many agents while it waits for the thread
# (an underestimate: one agent with a 6-state history is ~700 bytes), so requests queued for the
# preparation threads are bounded by MMP_MAX_QUEUE_AGENTS too instead of piling up unbounded.
PROVISIONAL_BYTES_PER_AGENT = 4096

Lifecycle = Literal["warming_up", "ready", "draining", "stopped", "failed"]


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
    intake: Intake
    poses: npt.NDArray[np.float64]  # (N, 3) site frame x_m, y_m, heading_rad
    rasters: npt.NDArray[np.uint8]  # (N, S, S, 3)
    states: npt.NDArray[np.float32]  # (N, 3)
    timings: dict[str, float] = field(default_factory=dict)
    mirrored: bool = False  # rasters/states mirrored for the model's drive side (service.drive_side)

    @property
    def warnings(self) -> list[list[dict[str, str]]]:
        return self.intake.warnings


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
        self.state: Lifecycle = "warming_up"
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
            raise RequestInvalid([entry(["body", "agents"], f"POST /v1/render takes exactly one agent, got {n}", "too_long")])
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
            agents = intake(req, site, self.spec, max_history_states=self.settings.max_history_states,
                            max_gap_s=self.settings.max_history_gap_s, bounds_margin_m=self.settings.bounds_margin_m)
            t1 = time.perf_counter()
            spec = self.spec
            rasters = np.empty((n, spec.size_px, spec.size_px, 3), dtype=np.uint8)
            rasterize_batch(site, agents.histories, agents.sizes_m, spec, out=rasters)
            states = agents.states
            mirrored = needs_mirror(site.drive_side, self.model.metadata.drive_side)
            if mirrored:
                mirror_rasters_inplace(rasters)
                states = mirror_states(states)
            t2 = time.perf_counter()
        except BaseException:
            self.batcher.release(ticket)
            raise
        self.metrics.stage.observe(t1 - t0, stage="validate")
        self.metrics.stage.observe(t2 - t1, stage="rasterize")
        prepared = Prepared(request=req, site=site, agent_ids=[a.agent_id for a in req.agents], intake=agents,
                            poses=agents.poses, rasters=rasters, states=states, mirrored=mirrored)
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
            raise RequestInvalid([entry(
                ["body", "site_id"], f"is required when several sites are loaded (loaded: {sorted(sites)})", "missing"
            )])
        site = sites.get(site_id)  # a lookup, never a path: site ids are not joined into file names
        if site is None:
            raise UnknownSite(site_id, sorted(sites))
        return site

    # ---- after inference

    def _decode(self, prepared: Prepared, out: BatchOutput) -> Decoded:
        dec = decode(prepared.site, out.trajectories, out.probabilities, prepared.poses,
                     [size[0] for size in prepared.intake.sizes_m], mirrored=prepared.mirrored,
                     filter_non_drivable=prepared.request.filter_non_drivable)
        if prepared.request.filter_non_drivable:
            self.metrics.zeroed.inc(dec.zeroed)
        return dec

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
        dec = self._decode(prepared, out)
        self._add_filter_warnings(prepared, dec.all_failed)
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
        md = self.model.metadata
        doc = response.answer(prepared.site, prepared.request.frame, self.model_ref, prepared.agent_ids,
                              prepared.intake.t_newest, prepared.warnings, dec, md.horizon_steps, md.step_s)
        return response.to_bytes(doc)

    def _finish_render(self, prepared: Prepared, out: BatchOutput) -> bytes:
        dec = self._decode(prepared, out)
        self._add_filter_warnings(prepared, dec.all_failed)
        raster = prepared.rasters[0][:, ::-1] if prepared.mirrored else prepared.rasters[0]  # the real world, unmirrored
        img = draw_modes(np.ascontiguousarray(raster), self.spec, dec.agent_paths[0], dec.probability[0].tolist(),
                         dec.drivable[0].tolist())
        return encode_png(img)
