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

Model hot swap (``POST /admin/reload-model``, SIGHUP): the model, its raster spec and its batcher form one
:class:`Generation`. A request reads ``Predictor.gen`` once and carries it in :class:`Prepared`, so it is rasterized
for, inferred by and answered as one model; a swap replaces ``gen`` in one assignment and stops the old batcher once
the requests that picked it are done (:meth:`Predictor.swap`).

Per agent, site frame throughout (``docs/design.md`` §Frames): when the model declares a ``drive_side`` and the
site drives on the other side, raster and state vector are mirrored for the model (:mod:`service.drive_side`) and
its trajectories mirrored back in decode.
"""

from __future__ import annotations

import asyncio
import hashlib
import logging
import time
from concurrent.futures import Future, ThreadPoolExecutor
from dataclasses import dataclass, field
from datetime import UTC, datetime
from pathlib import Path
from typing import Any, Literal

import numpy as np
import numpy.typing as npt

from service import response
from service.accuracy import AccuracyConfig, AccuracyTracker, Job, PredictionBatch, offline_figures
from service.batching import BatchOutput, MicroBatcher, Ticket
from service.conflicts import Conflict, find_conflicts
from service.decode import Decoded, decode
from service.drive_side import mirror_rasters_inplace, mirror_states, needs_mirror
from service.errors import MapVersionMismatch, RequestInvalid, TooLarge, Unavailable, UnknownSite
from service.intake import Intake, entry, intake, parse_checked, parse_request
from service.maps import SiteMap, load_maps_dir
from service.metrics import ServiceMetrics
from service.model import LoadedModel, ModelError, load_model
from service.raster import RasterSpec, prepare_site, rasterize_batch
from service.render import WindowConflict, WindowVehicle, draw_modes, draw_site_window, encode_png
from service.schemas import ConflictsRequest, ObservationsRequest, PredictRequest
from service.settings import Settings
from service.shadow import ShadowJob, ShadowRunner
from service.streams import StreamBuffer, StreamConfig, observation_columns

log = logging.getLogger(__name__)

INLINE_MAX_BODY_BYTES = 16 * 1024  # bodies up to this size are parsed on the event loop (~0.1 ms)
# A body parsed on a worker thread counts as len(body) // this many agents while it waits for the thread
# (an underestimate: one agent with a 6-state history is ~700 bytes), so requests queued for the
# preparation threads are bounded by MMP_MAX_QUEUE_AGENTS too instead of piling up unbounded.
PROVISIONAL_BYTES_PER_AGENT = 4096

#: Which endpoint a request came in on: its schema and its limits (render: one agent).
Route = Literal["predict", "render", "conflicts"]

Lifecycle = Literal["warming_up", "ready", "draining", "stopped", "failed"]

#: After a model swap, how long the previous model's batcher waits for the requests admitted on it before it stops
#: (they all finish on the previous model; one still unfinished then gets 503 'stopping').
RETIRE_TIMEOUT_S = 60.0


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


def _when(t_s: float) -> str:
    """A render's time: UTC when ``t`` looks like Unix time, else seconds."""
    if 0 <= t_s < 4e9:
        return datetime.fromtimestamp(t_s, UTC).strftime("%Y-%m-%d %H:%M:%S UTC")
    return f"{t_s:.1f} s"


def release_memory() -> None:
    """Give the C heap's free pages back to the OS (glibc ``malloc_trim``; a no-op elsewhere)."""
    if _MALLOC_TRIM is not None:
        _MALLOC_TRIM(0)


@dataclass
class Resources:
    """What the service loads at start-up."""

    model: LoadedModel
    sites: dict[str, SiteMap]
    shadow: LoadedModel | None = None  # MMP_SHADOW_MODEL_PATH's model
    shadow_error: str | None = None  # why MMP_SHADOW_MODEL_PATH did not load (the service serves without a shadow)


def load_resources(settings: Settings) -> Resources:
    """Load the model and every map; raises :class:`service.model.ModelError` / :class:`service.maps.MapError`.

    A shadow model that does not load is logged and reported (``GET /v1/model``), never fatal: a candidate must not
    stop the serving model."""
    model = load_model(settings.model_path, intra_op_threads=settings.ort_intra_op_threads)
    sites = load_maps_dir(settings.maps_dir)
    shadow, shadow_error = None, None
    if settings.shadow_model_path is not None:
        try:
            shadow = load_model(settings.shadow_model_path, intra_op_threads=settings.ort_intra_op_threads)
        except (ModelError, OSError) as exc:
            shadow_error = str(exc)
            log.error("shadow model not loaded; serving without a shadow",
                      extra={"path": str(settings.shadow_model_path), "error": shadow_error})
    return Resources(model=model, sites=sites, shadow=shadow, shadow_error=shadow_error)


def model_ref(model: LoadedModel) -> dict[str, Any]:
    """What every answer's ``model`` member says."""
    md = model.metadata
    return {"name": md.name, "version": md.version, "sha256": model.sha256,
            "modes": md.modes, "horizon_s": md.horizon_s, "step_s": md.step_s}


@dataclass(eq=False)
class Generation:
    """One model with everything built for it: its raster spec, its own :class:`MicroBatcher` (whose worker is the
    only thread calling this model's session) and what answers say about it. Built once, never changed (but for
    ``inflight``); a model swap replaces the predictor's whole generation in one assignment. A request reads the
    generation once and keeps it to the end, so rasters made with a model's spec are inferred by that model."""

    model: LoadedModel
    spec: RasterSpec
    batcher: MicroBatcher
    model_ref: dict[str, Any]
    number: int = 1
    inflight: int = 0  # requests that picked this generation and have not finished inference (event loop only)
    shadow_mismatch: str | None = None  # why the shadow model cannot take this model's prepared inputs


@dataclass
class Prepared:
    """One request's agents, ready for the model. Arrays have N rows."""

    request: PredictRequest
    site: SiteMap
    gen: Generation  # the model the rasters were made for and that infers them
    agent_ids: list[str]
    intake: Intake
    poses: npt.NDArray[np.float64]  # (N, 3) site frame x_m, y_m, heading_rad
    rasters: npt.NDArray[np.uint8]  # (N, S, S, 3)
    states: npt.NDArray[np.float32]  # (N, 3)
    #: (stage, start, end) in time.perf_counter seconds, in order: the spans of optional tracing (service.tracing)
    stages: list[tuple[str, float, float]] = field(default_factory=list)
    mirrored: bool = False  # rasters/states mirrored for the model's drive side (service.drive_side)
    geojson: bool = False  # answer as an RFC 7946 FeatureCollection (Accept: application/geo+json)

    @property
    def warnings(self) -> list[list[dict[str, str]]]:
        return self.intake.warnings


class Predictor:
    """Owns the model, the sites, the batcher and the preparation threads for one app."""

    def __init__(self, resources: Resources, settings: Settings, metrics: ServiceMetrics) -> None:
        self.sites = resources.sites
        self.settings = settings
        self.metrics = metrics
        self.state: Lifecycle = "warming_up"
        self._draining: list[Generation] = []  # previous generations still finishing their requests
        self._retiring: set[asyncio.Task[None]] = set()
        self.tracker: AccuracyTracker | None = None
        if settings.accuracy_enabled:
            self.tracker = AccuracyTracker(AccuracyConfig(
                max_agents=settings.accuracy_max_agents, per_agent=settings.accuracy_per_agent,
                min_interval_s=settings.accuracy_min_interval_s, ttl_s=settings.accuracy_ttl_s,
                window=settings.accuracy_window, max_gap_s=settings.accuracy_max_gap_s), metrics, start=False)
        self.streams = StreamBuffer(StreamConfig(
            keep_s=settings.stream_keep_s, max_points=settings.stream_max_points, ttl_s=settings.stream_ttl_s,
            max_vehicles=min(settings.stream_max_vehicles_per_site, settings.max_agents_per_request)))
        self.shadow: ShadowRunner | None = None
        self.shadow_error = resources.shadow_error
        if resources.shadow is not None:
            self.shadow = ShadowRunner(resources.shadow, self.tracker, metrics, sample_rate=settings.shadow_sample_rate,
                                       max_queue_agents=settings.shadow_max_queue_agents)
        self.gen = self._generation(resources.model, 1)
        self.executor = ThreadPoolExecutor(max_workers=settings.prepare_threads, thread_name_prefix="mmp-prep")
        self._set_model_info(None, self.gen)
        self._track_models()
        metrics.sites.set(len(self.sites))

    # ---- the active generation (read ``self.gen`` once where one request needs several of these)

    @property
    def model(self) -> LoadedModel:
        return self.gen.model

    @property
    def spec(self) -> RasterSpec:
        return self.gen.spec

    @property
    def batcher(self) -> MicroBatcher:
        return self.gen.batcher

    @property
    def model_ref(self) -> dict[str, Any]:
        return self.gen.model_ref

    def _generation(self, model: LoadedModel, number: int) -> Generation:
        """A generation for ``model`` (its batcher not started yet)."""
        batcher: MicroBatcher | None = None

        def backlog() -> int:  # across a swap, agents admitted on the other model count against the one queue bound
            return sum(g.batcher.admitted_agents for g in (self.gen, *self._draining) if g.batcher is not batcher)

        batcher = MicroBatcher(
            model.run,
            max_batch=self.settings.max_batch_agents,
            max_wait_s=self.settings.max_wait_s,
            max_queue_agents=self.settings.max_queue_agents,
            on_batch=self._on_batch,
            name="mmp-infer" if number == 1 else f"mmp-infer-{number}",
            backlog=backlog,
            inline_max_agents=self.settings.inline_infer_max_agents,
        )
        mismatch = self.shadow.mismatch(model.spec, model.metadata.drive_side) if self.shadow is not None else None
        if mismatch is not None:
            log.warning("the shadow model cannot run beside this model", extra={"reason": mismatch})
        return Generation(model=model, spec=model.spec, batcher=batcher, model_ref=model_ref(model), number=number,
                          shadow_mismatch=mismatch)

    def _track_models(self) -> None:
        """Tell the live-accuracy tracker which files serve and their offline figures (at start and after a swap)."""
        if self.tracker is None:
            return
        shas = [self.gen.model.sha256]
        for m in (self.gen.model, self.shadow.model if self.shadow is not None else None):
            if m is not None:
                self.tracker.set_offline(m.sha256, offline_figures(m.metadata.evaluation, m.metadata.modes))
                shas.append(m.sha256)
        self.tracker.retain_models(shas)

    def model_shas(self) -> dict[str, str]:
        """Model role → the sha256 of the file serving in it."""
        out = {"active": self.gen.model.sha256}
        if self.shadow is not None:
            out["shadow"] = self.shadow.model.sha256
        return out

    def accuracy(self) -> dict[str, Any]:
        """``GET /v1/accuracy``'s body."""
        if self.tracker is None:
            return {"enabled": False, "sites": []}
        return {"enabled": True, **self.tracker.snapshot(self.model_shas(), list(self.sites))}

    def shadow_description(self) -> dict[str, Any] | None:
        """``GET /v1/model``'s ``shadow`` member: none configured → None."""
        if self.shadow is not None:
            gen = self.gen
            return self.shadow.describe(gen.spec, gen.model.metadata.drive_side)
        if self.shadow_error is not None:
            return {"status": "failed", "reason": self.shadow_error}
        return None

    def _set_model_info(self, old: Generation | None, new: Generation) -> None:
        """``mmp_model_info``: value 1 for the active model only."""
        if old is not None:
            ref = old.model_ref
            self.metrics.model_info.remove(name=ref["name"], version=ref["version"], sha256=ref["sha256"])
        ref = new.model_ref
        self.metrics.model_info.set(1, name=ref["name"], version=ref["version"], sha256=ref["sha256"])

    def load(self) -> tuple[int, int]:
        """(queued, admitted) agents over the active model and any previous one still draining."""
        gens = [self.gen, *self._draining]
        return (sum(g.batcher.queued_agents for g in gens), sum(g.batcher.admitted_agents for g in gens))

    # ---- model swap

    def build_generation(self, path: Path, unless_sha256: str | None = None) -> Generation | None:
        """Blocking (off the event loop): load the model file at ``path`` (:func:`load_model` validates it), prepare the
        sites' raster tables for its spec and warm it up. None when the file's sha256 is ``unless_sha256``.
        Raises :class:`ModelError` naming the file and the problem."""
        if unless_sha256 is not None:
            try:
                if hashlib.sha256(path.read_bytes()).hexdigest() == unless_sha256:
                    return None
            except OSError:
                pass  # load_model names the problem
        model = load_model(path, intra_op_threads=self.settings.ort_intra_op_threads)
        gen = self._generation(model, self.gen.number + 1)
        try:
            self._prepare_and_warm(gen)  # the reload lock keeps the maps from changing meanwhile
        except Exception as exc:
            raise ModelError(f"{path}: warm-up failed: {str(exc).strip().splitlines()[0] if str(exc) else exc!r}") from None
        return gen

    def swap(self, gen: Generation) -> Generation:
        """On the event loop: start ``gen``'s batcher and serve from it from now on (one assignment). Requests already
        admitted finish on the previous generation, whose batcher stops once they are done. Returns the previous one."""
        gen.batcher.start()
        old = self.gen
        self._draining.append(old)
        self.gen = gen
        self._set_model_info(old, gen)
        self._track_models()
        if self.state == "failed":  # a warm-up failure is cured by a model that warmed up
            self.state = "ready"
        task = asyncio.get_running_loop().create_task(self._retire(old))
        self._retiring.add(task)
        task.add_done_callback(self._retiring.discard)
        return old

    def cancel_retirements(self) -> None:
        """At shutdown (on the event loop): stop waiting for swapped-out models; :meth:`close` stops their batchers."""
        for task in list(self._retiring):
            task.cancel()

    async def _retire(self, old: Generation) -> None:
        loop = asyncio.get_running_loop()
        deadline = loop.time() + RETIRE_TIMEOUT_S
        while old.inflight > 0 and loop.time() < deadline:
            await asyncio.sleep(0.01)
        if old.inflight > 0:
            log.warning("previous model still has requests after the swap; stopping its batcher",
                        extra={"sha256": old.model.sha256, "requests": old.inflight})
        await asyncio.to_thread(old.batcher.stop)
        if old in self._draining:
            self._draining.remove(old)
        log.info("previous model retired", extra={"sha256": old.model.sha256, "generation": old.number,
                                                  "batches": old.batcher.batches})

    # ---- lifecycle

    def _on_batch(self, agents: int, infer_s: float) -> None:
        self.metrics.batch_agents.observe(agents)
        self.metrics.batches.inc()

    def warm_up(self) -> float:
        """Blocking: the sites' raster tables (:func:`service.raster.prepare_site`), then warm-up inferences at
        batch 1 and at the maximum batch. Returns seconds."""
        t0 = time.perf_counter()
        self._prepare_and_warm(self.gen)
        return time.perf_counter() - t0

    def _prepare_and_warm(self, gen: Generation) -> None:
        """Blocking: every site's raster tables for ``gen``'s spec, then its warm-up inferences (batch 1 and max)."""
        for site in self.sites.values():
            prepare_site(site, gen.spec)
        sizes = (1, self.settings.max_batch_agents) if self.settings.max_batch_agents > 1 else (1,)
        gen.model.warmup(self.settings.warmup_runs, sizes)
        if self.shadow is not None and gen.number == 1:
            self.shadow.model.warmup(self.settings.warmup_runs, sizes)

    def start(self) -> None:
        self.gen.batcher.start()
        if self.tracker is not None:
            self.tracker.start()
        if self.shadow is not None:
            self.shadow.start()

    def mark_ready(self) -> None:
        if self.state == "warming_up":
            self.state = "ready"

    def drain(self) -> None:
        if self.state in ("warming_up", "ready"):
            self.state = "draining"

    def close(self) -> None:
        self.state = "stopped"
        for gen in [self.gen, *self._draining]:
            gen.batcher.stop()
        if self.shadow is not None:
            self.shadow.stop()
        if self.tracker is not None:
            self.tracker.stop()
        self.executor.shutdown(wait=True, cancel_futures=True)

    def readiness(self) -> tuple[bool, str | None]:
        if self.state == "ready":
            return True, None
        return False, self.state

    def _admissible(self, gen: Generation) -> None:
        if self.state in ("warming_up", "failed"):
            raise Unavailable("not_ready", "the model is warming up" if self.state == "warming_up" else "warm-up failed")
        if self.state == "stopped":
            raise Unavailable("stopping", "the service is shutting down")
        gen.batcher.check_capacity()

    # ---- the pipeline

    async def predict(self, body: bytes, info: dict[str, Any] | None = None, geojson: bool = False) -> bytes:
        """``POST /predict``: JSON body → JSON (or GeoJSON) response bytes."""
        prepared, out = await self._run(body, info, "predict")
        prepared.geojson = geojson
        if self._inline(prepared):
            return self._finish_predict(prepared, out)
        return await self._in_pool(self._finish_predict, prepared, out)

    async def predict_and_trim(self, body: bytes, info: dict[str, Any] | None = None, geojson: bool = False) -> bytes:
        """:meth:`predict`, then, after a large request, free memory back to the OS (see :func:`release_memory`)."""
        data = await self.predict(body, info, geojson)
        if len(body) >= TRIM_AFTER_BODY_BYTES:
            await asyncio.get_running_loop().run_in_executor(self.executor, release_memory)
        return data

    async def conflicts(self, body: bytes, info: dict[str, Any] | None = None, geojson: bool = False) -> bytes:
        """``POST /v1/conflicts``: a ``/predict`` body → the pairs that may come within the safety distance."""
        prepared, out = await self._run(body, info, "conflicts")
        prepared.geojson = geojson
        if self._inline(prepared):
            return self._finish_conflicts(prepared, out)
        return await self._in_pool(self._finish_conflicts, prepared, out)

    # ---- streamed positions (service/streams.py)

    async def observe(self, site_id: str, body: bytes) -> bytes:
        """``POST /v1/sites/{site_id}/observations``: validate, project and buffer a batch of position updates."""
        if self.state == "stopped":
            raise Unavailable("stopping", "the service is shutting down")
        site = self._site(site_id)
        if len(body) <= INLINE_MAX_BODY_BYTES:
            return self._observe(site, body)
        return await self._in_pool(self._observe, site, body)

    def _observe(self, site: SiteMap, body: bytes) -> bytes:
        req = parse_request(body, ObservationsRequest)
        n = len(req.observations)
        if n > self.settings.stream_max_observations:
            raise TooLarge(f"{n} observations in one request; at most {self.settings.stream_max_observations} are "
                           "allowed (MMP_STREAM_MAX_OBSERVATIONS)")
        cols = observation_columns(req, site)
        counts = self.streams.add(site.site_id, cols)
        if self.tracker is not None:  # the updates are ground truth for earlier predictions of these vehicles
            ids, observed, vtypes = self.streams.positions(site.site_id, list(dict.fromkeys(cols["agent_id"])))
            self.tracker.submit(Job(site, ids, vtypes, observed, []))
        return response.to_bytes({"site_id": site.site_id, **counts, "vehicles": len(self.streams.live(site.site_id))})

    def _stream_request(self, site_id: str, frame: str, filter_non_drivable: bool, map_version: str | None,
                        schema: type[PredictRequest] = PredictRequest, **extra: Any) -> PredictRequest:
        site = self._site(site_id)
        if map_version is not None and not site.matches_version(map_version):
            raise MapVersionMismatch(site.site_id, map_version, site.map_version)
        agents = self.streams.agents(site.site_id, self.settings.max_history_gap_s)
        req = schema.model_construct(site_id=site.site_id, frame="local", filter_non_drivable=filter_non_drivable,
                                     map_version=map_version, agents=agents, **extra)
        req._answer_frame = frame  # histories are site frame; the answer is in the frame asked for
        return req

    async def predict_site(self, site_id: str, frame: str = "local", filter_non_drivable: bool = True,
                           map_version: str | None = None, info: dict[str, Any] | None = None,
                           geojson: bool = False) -> bytes:
        """``GET /v1/sites/{site_id}/predictions``: every live streamed vehicle of the site, as ``/predict`` answers."""
        req = self._stream_request(site_id, frame, filter_non_drivable, map_version)
        if not req.agents:
            gen = self.gen
            site = self._site(site_id)
            if geojson:
                return response.to_bytes({"type": "FeatureCollection", "site_id": site.site_id,
                                          "map_version": site.map_version, "model": gen.model_ref, "features": []})
            return response.to_bytes({"site_id": site.site_id, "map_version": site.map_version, "frame": frame,
                                      "model": gen.model_ref, "predictions": []})
        prepared, out = await self._run(req, info, "predict")
        prepared.geojson = geojson
        if self._inline(prepared):
            return self._finish_predict(prepared, out)
        return await self._in_pool(self._finish_predict, prepared, out)

    async def conflicts_site(self, site_id: str, safety_distance_m: float | None = None,
                             map_version: str | None = None, info: dict[str, Any] | None = None,
                             geojson: bool = False) -> bytes:
        """``GET /v1/sites/{site_id}/conflicts``: ``/v1/conflicts`` over the site's live streamed vehicles."""
        req = self._stream_request(site_id, "local", True, map_version, ConflictsRequest,
                                   safety_distance_m=safety_distance_m)
        if len(req.agents) < 2:
            site = self._site(site_id)
            doc: dict[str, Any] = {"site_id": site.site_id, "map_version": site.map_version, "model": self.gen.model_ref,
                   "safety_distance_m": safety_distance_m, "conflicts": []}
            return response.to_bytes(response.conflicts_geojson(site, doc, []) if geojson else doc)
        prepared, out = await self._run(req, info, "conflicts")
        prepared.geojson = geojson
        return await self._in_pool(self._finish_conflicts, prepared, out)

    async def render_site(self, site_id: str, x_m: float | None = None, y_m: float | None = None,
                          size_m: float | None = None, size_px: int = 900,
                          safety_distance_m: float | None = None) -> bytes:
        """``GET /v1/sites/{site_id}/render``: PNG of a site window with every live streamed vehicle, its modes and
        the conflicts between them. Without a centre the window frames the live vehicles (the whole site when
        there are none)."""
        req = self._stream_request(site_id, "local", True, None, ConflictsRequest, safety_distance_m=safety_distance_m)
        site = self._site(site_id)
        if not req.agents:
            return await self._in_pool(self._draw_window, site, x_m, y_m, size_m, size_px, [], [], None)
        prepared, out = await self._run(req, None, "conflicts")
        return await self._in_pool(self._finish_site_render, prepared, out, x_m, y_m, size_m, size_px)

    def _finish_site_render(self, prepared: Prepared, out: BatchOutput, x_m: float | None, y_m: float | None,
                            size_m: float | None, size_px: int) -> bytes:
        dec = self._decode(prepared, out)
        found, paths, probs, drivable = self._ranked_conflicts(prepared, dec)
        ids = prepared.agent_ids
        vehicles = [WindowVehicle(agent_id=ids[i], pose=(float(prepared.poses[i, 0]), float(prepared.poses[i, 1]),
                                                         float(prepared.poses[i, 2])),
                                  size_m=prepared.intake.sizes_m[i], paths=paths[i], probabilities=probs[i].tolist(),
                                  drivable=drivable[i].tolist()) for i in range(len(ids))]
        conflicts = [WindowConflict(agent_ids=(ids[c.a], ids[c.b]), probability=c.probability, a_xy=c.a_xy,
                                    b_xy=c.b_xy) for c in found]
        return self._draw_window(prepared.site, x_m, y_m, size_m, size_px, vehicles, conflicts,
                                 float(prepared.intake.t_newest.max()))

    def _draw_window(self, site: SiteMap, x_m: float | None, y_m: float | None, size_m: float | None, size_px: int,
                     vehicles: list[WindowVehicle], conflicts: list[WindowConflict], t_newest: float | None) -> bytes:
        if vehicles:
            pts = np.concatenate([np.array([v.pose[:2] for v in vehicles]),
                                  *[v.paths.reshape(-1, 2) for v in vehicles]])
            lo, hi = pts.min(axis=0), pts.max(axis=0)
        else:
            lo, hi = np.array(site.bounds_m[:2]), np.array(site.bounds_m[2:])
        cx = x_m if x_m is not None else float((lo[0] + hi[0]) / 2)
        cy = y_m if y_m is not None else float((lo[1] + hi[1]) / 2)
        side = size_m if size_m is not None else max(100.0, float((hi - lo).max()) + 60.0)
        md = self.gen.model.metadata
        legend = {"site": site.site_id, "model": f"{md.name} {md.version}", "vehicles": str(len(vehicles)),
                  "conflicts": str(len(conflicts)), "t": _when(t_newest) if t_newest is not None else ""}
        return encode_png(draw_site_window(site, (cx, cy), side, size_px, vehicles, conflicts, legend))

    async def render(self, body: bytes, info: dict[str, Any] | None = None) -> bytes:
        """``POST /v1/render``: JSON body with one agent → PNG bytes."""
        prepared, out = await self._run(body, info, "render")
        return await self._in_pool(self._finish_render, prepared, out)

    def _inline(self, prepared: Prepared) -> bool:
        return len(prepared.agent_ids) <= self.settings.inline_max_agents

    async def _in_pool(self, fn: Any, *args: Any) -> Any:
        return await asyncio.wrap_future(self.executor.submit(fn, *args))

    async def _run(self, body: bytes | PredictRequest, info: dict[str, Any] | None,
                   route: Route) -> tuple[Prepared, BatchOutput]:
        gen = self.gen  # read once: this request is prepared for, and inferred by, this model
        self._admissible(gen)
        gen.inflight += 1
        try:
            return await self._run_on(gen, body, info, route)
        finally:
            gen.inflight -= 1

    async def _run_on(self, gen: Generation, body: bytes | PredictRequest, info: dict[str, Any] | None,
                      route: Route) -> tuple[Prepared, BatchOutput]:
        batcher = gen.batcher
        t0 = time.perf_counter()
        req: PredictRequest | None = body if isinstance(body, PredictRequest) else None  # built by the streaming path
        if isinstance(body, bytes) and len(body) <= INLINE_MAX_BODY_BYTES and self.settings.inline_max_agents > 0:
            req = self._parse(body, route)  # small: cheaper here than a thread hop
        if req is not None:
            if len(req.agents) <= self.settings.inline_max_agents:
                prepared, ticket = self._prepare(gen, req, route, t0)
            else:
                # admitted here, before waiting for a thread: the wait counts against the queue bound
                site = self._check(req, route)
                early = batcher.admit(len(req.agents))
                prepared, ticket = await self._prepare_in_pool(gen, req, route, t0, early, site)
        else:
            assert isinstance(body, bytes)
            # provisional, see above; capped at the per-request limit so an oversized request gets its 413, not a 503
            guess = min(len(body) // PROVISIONAL_BYTES_PER_AGENT, self.settings.max_agents_per_request)
            early = batcher.admit(max(1, guess))
            prepared, ticket = await self._prepare_in_pool(gen, body, route, t0, early)
        try:
            n = len(prepared.agent_ids)
            if info is not None:
                info["agents"] = n
                info["site_id"] = prepared.site.site_id
            self.metrics.request_agents.observe(n)
            if info is not None:
                info["_stages"] = prepared.stages  # the edge's tracing reads it after the response
            out = await batcher.infer(ticket, prepared.rasters, prepared.states)
            t_end = time.perf_counter()
            prepared.stages.append(("queue", t_end - out.infer_s - out.queue_s, t_end - out.infer_s))
            prepared.stages.append(("infer", t_end - out.infer_s, t_end))
        finally:
            batcher.release(ticket)
        self.metrics.stage.observe(out.queue_s, stage="queue")
        self.metrics.stage.observe(out.infer_s, stage="infer")
        return prepared, out

    async def _prepare_in_pool(self, gen: Generation, req: PredictRequest | bytes, route: Route, t0: float,
                               early: Ticket, site: SiteMap | None = None) -> tuple[Prepared, Ticket]:
        """``_prepare`` on a worker thread, holding the ``early`` reservation while it waits (released on any failure)."""
        try:
            cfut: Future[tuple[Prepared, Ticket]] = self.executor.submit(self._prepare, gen, req, route, t0, early,
                                                                         site)
        except BaseException:
            gen.batcher.release(early)
            raise
        try:
            return await asyncio.wrap_future(cfut)
        except asyncio.CancelledError:
            cfut.add_done_callback(lambda f: self._release_abandoned(gen, f, early))  # its tickets must go back
            raise

    def _release_abandoned(self, gen: Generation, cfut: Future[tuple[Prepared, Ticket]],
                           early: Ticket | None = None) -> None:
        if early is not None:
            gen.batcher.release(early)  # idempotent: a no-op when _prepare released or used it
        if not cfut.cancelled() and cfut.exception() is None:
            gen.batcher.release(cfut.result()[1])

    def _parse(self, body: bytes, route: Route) -> PredictRequest:
        return parse_checked(body, ConflictsRequest if route == "conflicts" else PredictRequest,
                             self.settings.max_agents_per_request, self.settings.max_history_states)

    def _check(self, req: PredictRequest, route: Route) -> SiteMap:
        """The per-request limits and the site lookup (before any reservation)."""
        n = len(req.agents)
        if n > self.settings.max_agents_per_request:
            raise TooLarge(f"{n} agents in one request; at most {self.settings.max_agents_per_request} are allowed "
                           "(MMP_MAX_AGENTS_PER_REQUEST)")
        if route == "render" and n != 1:
            raise RequestInvalid([entry(["body", "agents"], f"POST /v1/render takes exactly one agent, got {n}", "too_long")])
        site = self._site(req.site_id)
        if req.map_version is not None and not site.matches_version(req.map_version):
            raise MapVersionMismatch(site.site_id, req.map_version, site.map_version)
        return site

    def _prepare(self, gen: Generation, req: PredictRequest | bytes, route: Route, t0: float,
                 early: Ticket | None = None, site: SiteMap | None = None) -> tuple[Prepared, Ticket]:
        """Parse (when given bytes), check limits, admit, validate and resample, rasterize.

        ``early`` is a reservation made before the thread hop: kept when it matches the agent count, else
        swapped for an exact one (which may be refused with 503 queue_full). ``site`` skips the checks done then.
        """
        batcher = gen.batcher
        ticket: Ticket | None = early
        try:
            if isinstance(req, bytes):
                req = self._parse(req, route)
            if site is None:
                site = self._check(req, route)
            n = len(req.agents)
            if ticket is not None and ticket.agents != n:
                batcher.release(ticket)
                ticket = None
            if ticket is None:
                ticket = batcher.admit(n)
        except BaseException:
            if ticket is not None:
                batcher.release(ticket)
            raise
        spec = gen.spec
        try:
            agents = intake(req, site, spec, max_history_states=self.settings.max_history_states,
                            max_gap_s=self.settings.max_history_gap_s, bounds_margin_m=self.settings.bounds_margin_m)
            t1 = time.perf_counter()
            rasters = np.empty((n, spec.size_px, spec.size_px, 3), dtype=np.uint8)
            rasterize_batch(site, agents.histories, agents.sizes_m, spec, out=rasters)
            states = agents.states
            mirrored = needs_mirror(site.drive_side, gen.model.metadata.drive_side)
            if mirrored:
                mirror_rasters_inplace(rasters)
                states = mirror_states(states)
            t2 = time.perf_counter()
        except BaseException:
            batcher.release(ticket)
            raise
        self.metrics.stage.observe(t1 - t0, stage="validate")
        self.metrics.stage.observe(t2 - t1, stage="rasterize")
        prepared = Prepared(request=req, site=site, gen=gen, agent_ids=[a.agent_id for a in req.agents], intake=agents,
                            poses=agents.poses, rasters=rasters, states=states, mirrored=mirrored,
                            stages=[("validate", t0, t1), ("rasterize", t1, t2)])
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
        prepared.stages += [("filter", t0, t1), ("serialize", t1, t2)]
        self.metrics.agents.inc(len(prepared.agent_ids))
        for w in prepared.warnings:
            for item in w:
                self.metrics.warnings.inc(code=item["code"])
        self._after_answer(prepared, dec)
        return body

    def _after_answer(self, prepared: Prepared, dec: Decoded) -> None:
        """Hand the answer to live accuracy and, sampled, the prepared inputs to the shadow model: queue puts only,
        the work runs on their own threads (:mod:`service.accuracy`, :mod:`service.shadow`)."""
        tracker, shadow = self.tracker, self.shadow
        if tracker is None and shadow is None:
            return
        req = prepared.request
        vtypes: list[str] = [a.vehicle_type or "unspecified" for a in req.agents]
        t0 = prepared.intake.t_newest
        gen = prepared.gen
        if tracker is not None:
            tracker.submit(Job(prepared.site, prepared.agent_ids, vtypes, prepared.intake.observed, [PredictionBatch(
                "active", gen.model.sha256, t0, gen.model.metadata.step_s, dec.site_paths, dec.probability)]))
        if shadow is not None and shadow.sampled():
            if gen.shadow_mismatch is not None:
                self.metrics.shadow_skipped.inc(reason="spec_mismatch")
                return
            shadow.offer(ShadowJob(prepared.site, prepared.agent_ids, vtypes, prepared.rasters, prepared.states,
                                   prepared.poses, [size[0] for size in prepared.intake.sizes_m], prepared.mirrored,
                                   req.filter_non_drivable, t0))

    def _serialize(self, prepared: Prepared, dec: Decoded) -> bytes:
        gen = prepared.gen
        md = gen.model.metadata
        if prepared.geojson:
            doc = response.answer_geojson(prepared.site, gen.model_ref, prepared.agent_ids, prepared.intake.t_newest,
                                          prepared.poses, prepared.warnings, dec, md.horizon_steps, md.step_s)
        else:
            doc = response.answer(prepared.site, prepared.request.answer_frame, gen.model_ref, prepared.agent_ids,
                                  prepared.intake.t_newest, prepared.warnings, dec, md.horizon_steps, md.step_s)
        return response.to_bytes(doc)

    def safety_distances(self, vehicle_types: list[str | None], requested_m: float | None) -> npt.NDArray[np.float64]:
        """(N,) safety distance per vehicle, m: the request's, else its type's (MMP_CONFLICT_SAFETY_BY_TYPE_M), else
        MMP_CONFLICT_SAFETY_DISTANCE_M."""
        if requested_m is not None:
            return np.full(len(vehicle_types), requested_m)
        by_type: dict[str, float] = {str(k): v for k, v in self.settings.conflict_safety_by_type_m.items()}
        default = self.settings.conflict_safety_distance_m
        return np.array([by_type.get(v or "unknown", default) for v in vehicle_types], dtype=np.float64)

    def _ranked_conflicts(self, prepared: Prepared, dec: Decoded) -> tuple[
            list[Conflict], npt.NDArray[np.float64], npt.NDArray[np.float64], npt.NDArray[np.bool_]]:
        """The request's conflicts, and its modes by rank: site paths (N, M, H, 2), probabilities, drivable (N, M)."""
        req = prepared.request
        order = response.mode_order(dec)
        paths = np.take_along_axis(dec.site_paths, order[:, :, None, None], axis=1)
        probs = np.take_along_axis(dec.probability, order, axis=1)
        drivable = np.take_along_axis(dec.drivable, order, axis=1)
        found = find_conflicts(paths, probs, prepared.poses, np.asarray(prepared.intake.sizes_m, dtype=np.float64),
                               prepared.intake.t_newest, prepared.gen.model.metadata.step_s,
                               self.safety_distances([a.vehicle_type for a in req.agents],
                                                     getattr(req, "safety_distance_m", None)))
        return found, paths, probs, drivable

    def _finish_conflicts(self, prepared: Prepared, out: BatchOutput) -> bytes:
        dec = self._decode(prepared, out)
        requested = getattr(prepared.request, "safety_distance_m", None)
        found, _, _, _ = self._ranked_conflicts(prepared, dec)
        ids = prepared.agent_ids
        doc = {"site_id": prepared.site.site_id, "map_version": prepared.site.map_version,
               "model": prepared.gen.model_ref, "safety_distance_m": requested,
               "conflicts": [{"agent_ids": [ids[c.a], ids[c.b]], "probability": round(c.probability, 6),
                              "earliest_t": round(c.earliest_t, 6), "min_distance_m": round(c.min_distance_m, 3),
                              "modes": list(c.modes), "safety_distance_m": c.safety_distance_m} for c in found]}
        if prepared.geojson:
            return response.to_bytes(response.conflicts_geojson(prepared.site, doc, [(c.a_xy, c.b_xy) for c in found]))
        return response.to_bytes(doc)

    def _finish_render(self, prepared: Prepared, out: BatchOutput) -> bytes:
        dec = self._decode(prepared, out)
        self._add_filter_warnings(prepared, dec.all_failed)
        raster = prepared.rasters[0][:, ::-1] if prepared.mirrored else prepared.rasters[0]  # the real world, unmirrored
        md = prepared.gen.model.metadata
        legend = {"agent_id": prepared.agent_ids[0], "site": prepared.site.site_id,
                  "model": f"{md.name} {md.version}", "t": _when(float(prepared.intake.t_newest[0]))}
        img = draw_modes(np.ascontiguousarray(raster), prepared.gen.spec, dec.agent_paths[0], dec.probability[0].tolist(),
                         dec.drivable[0].tolist(), legend=legend)
        return encode_png(img)
