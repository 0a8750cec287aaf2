"""Live accuracy: every answered prediction is scored against where the vehicle went next.

A request from the dispatch system carries each vehicle's recent states, so it also carries the ground truth of
the predictions made for that vehicle a few seconds earlier. The :class:`AccuracyTracker` keeps, per
(site, agent_id), the vehicle's recent observed positions and a few of its recent predictions, and scores a
prediction once the service has seen the vehicle at (or after) the prediction's final time:

* the observed position at each predicted time is linearly interpolated between the two observed states around it
  (raw states, site frame, as received; never across a gap wider than ``max_gap_s``); a step with no such pair is
  unobserved, and ADE is the mean over the observed steps (``docs/operations.md`` §Live accuracy);
* per prediction: best-mode ADE (minADE), best-mode final error (minFDE, when the final step is observed), miss
  (minFDE > :data:`MISS_THRESHOLD_M`), top-mode ADE (the mode with the highest probability the client got) and
  whether the realised path stayed on drivable ground;
* per labelled horizon (every 2 s): the top-mode and best-mode displacement, into Prometheus histograms.

Everything runs on the tracker's own thread, off the response path: the request path only puts one job (references
to arrays it already has) on a queue; when the queue is full the job is dropped and counted. Memory is bounded:
at most ``per_agent`` predictions per agent and model (kept at least ``min_interval_s`` apart in the vehicle's own
time), at most ``max_agents`` agents (the least recently seen is evicted first), and an agent not seen for ``ttl_s``
seconds (wall clock) is dropped. Agent ids never appear in metric labels.

Rolling figures per (site, model) over the last ``window`` scored predictions are what ``GET /v1/accuracy``
reports beside the model's offline figures from its metadata; their ratio is ``mmp_accuracy_drift_ratio``.
"""

from __future__ import annotations

import logging
import math
import threading
import time
from collections import OrderedDict, deque
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from typing import Any

import numpy as np
import numpy.typing as npt

from service.maps import SiteMap
from service.metrics import ServiceMetrics
from service.worker import BackgroundWorker

log = logging.getLogger(__name__)

MISS_THRESHOLD_M = 2.0  # final-step error above this is a miss (the offline evaluation's threshold)
HORIZON_LABEL_EVERY_S = 2.0  # displacement histograms at 2, 4, 6 s (bounded label set)
DRAIN_EVERY_S = 0.1  # the tracker's thread works in bursts of 0.1 s of requests (service.worker.BackgroundWorker)
MIN_SCORED_FOR_DRIFT = 20  # the drift gauge is set once a window holds this many scored predictions
CLOCK_RESET_S = 30.0  # a newest state this much older than one already seen restarts the agent's record
MAX_TRACK_POINTS = 512  # observed states kept per agent (a 10 Hz feed over ~50 s)
_BASELINES = ("ekf", "constant_velocity", "ctrv", "cv", "ctra")
# Rough per-object overheads (CPython objects around the numpy buffers), bytes, for the reported memory.
_AGENT_OVERHEAD_B = 900
_PENDING_OVERHEAD_B = 700


@dataclass(frozen=True)
class AccuracyConfig:
    """The tracker's bounds (from :class:`service.settings.Settings`, ``MMP_ACCURACY_*``)."""

    max_agents: int = 5000
    per_agent: int = 4
    min_interval_s: float = 2.0
    ttl_s: float = 60.0
    window: int = 1000
    max_gap_s: float = 2.0
    queue_max: int = 10_000


@dataclass
class PredictionBatch:
    """Predictions one model made for some agents of one request, site frame."""

    model: str  # "active" | "shadow"
    sha256: str
    t0: npt.NDArray[np.float64]  # (N,) newest state's time, s (the request's epoch)
    step_s: float
    paths: npt.NDArray[np.float64]  # (N, M, H, 2) site frame, m
    probabilities: npt.NDArray[np.float64]  # (N, M) as the client got them


@dataclass
class Job:
    """One request's contribution: its agents' observed states, then zero or more prediction batches."""

    site: SiteMap
    agent_ids: list[str]
    vehicle_types: list[str]
    observed: list[tuple[npt.NDArray[np.float64], npt.NDArray[np.float64], npt.NDArray[np.float64]]] | None
    predictions: list[PredictionBatch] = field(default_factory=list)


class _Pending:
    __slots__ = ("model", "sha256", "vehicle_type", "t0", "times", "paths", "probs")

    def __init__(self, model: str, sha256: str, vehicle_type: str, t0: float, times: npt.NDArray[np.float64],
                 paths: npt.NDArray[np.float64], probs: npt.NDArray[np.float64]) -> None:
        self.model, self.sha256, self.vehicle_type, self.t0 = model, sha256, vehicle_type, t0
        self.times, self.paths, self.probs = times, paths, probs

    @property
    def nbytes(self) -> int:
        return _PENDING_OVERHEAD_B + self.times.nbytes + self.paths.nbytes + self.probs.nbytes


class _Agent:
    __slots__ = ("site", "t", "x", "y", "pending", "touched", "nbytes")

    def __init__(self, site: SiteMap) -> None:
        self.site = site
        self.t = np.zeros(0)
        self.x = np.zeros(0)
        self.y = np.zeros(0)
        self.pending: dict[str, list[_Pending]] = {}
        self.touched = 0.0
        self.nbytes = 0

    def size(self) -> int:
        return (_AGENT_OVERHEAD_B + self.t.nbytes + self.x.nbytes + self.y.nbytes
                + sum(p.nbytes for ps in self.pending.values() for p in ps))


@dataclass
class Score:
    """One scored prediction."""

    model: str
    sha256: str
    vehicle_type: str
    observed_steps: int
    min_ade_m: float
    top1_ade_m: float
    min_fde_m: float | None  # None when the final step was not observed
    miss: bool | None
    on_drivable: bool
    horizon_errors: dict[float, tuple[float, float]]  # horizon_s → (top-mode, best-mode) displacement, m


def score_prediction(p: _Pending, t: npt.NDArray[np.float64], x: npt.NDArray[np.float64], y: npt.NDArray[np.float64],
                     max_gap_s: float, site: SiteMap | None) -> Score | None:
    """Score ``p`` against the observed track (t, x, y), sorted by t. None when no predicted step is observed."""
    times = p.times
    j = np.searchsorted(t, times, side="left")  # t[j-1] < time <= t[j]
    exact = (j < len(t)) & (t[np.minimum(j, len(t) - 1)] == times)
    inside = (j > 0) & (j < len(t))
    lo = np.clip(j - 1, 0, max(len(t) - 1, 0))
    hi = np.clip(j, 0, max(len(t) - 1, 0))
    bracket_ok = inside & ((t[hi] - t[lo]) <= max_gap_s)
    observed = exact | bracket_ok
    if not observed.any():
        return None
    gx = np.interp(times, t, x)
    gy = np.interp(times, t, y)
    gt = np.stack([gx, gy], axis=-1)  # (H, 2)
    err = np.linalg.norm(p.paths - gt[None], axis=-1)  # (M, H)
    obs = err[:, observed]
    ade = obs.mean(axis=1)
    top = int(np.argmax(p.probs))
    min_fde = float(err[:, -1].min()) if observed[-1] else None
    on_drivable = bool(site.contains_xy(gx[observed], gy[observed]).all()) if site is not None else True
    horizons: dict[float, tuple[float, float]] = {}
    step_s = float(times[1] - times[0]) if len(times) > 1 else float(times[0] - p.t0)
    for k in range(len(times)):
        h = round((k + 1) * step_s, 6)
        if observed[k] and abs(h / HORIZON_LABEL_EVERY_S - round(h / HORIZON_LABEL_EVERY_S)) < 1e-6:
            horizons[h] = (float(err[top, k]), float(err[:, k].min()))
    return Score(model=p.model, sha256=p.sha256, vehicle_type=p.vehicle_type, observed_steps=int(observed.sum()),
                 min_ade_m=float(ade.min()), top1_ade_m=float(ade[top]), min_fde_m=min_fde,
                 miss=None if min_fde is None else min_fde > MISS_THRESHOLD_M, on_drivable=on_drivable,
                 horizon_errors=horizons)


#: The figures /v1/accuracy reports (live and offline) → the evaluation's row key of each.
FIGURES = {"minADE_m": "minADE", "minFDE_m": "minFDE", "miss_rate": "miss_rate", "top1_ADE_m": "top1_ADE"}


def _no_figures() -> dict[str, float | None]:
    return dict.fromkeys(FIGURES)


class _Window:
    """The last ``size`` scored predictions of one (site, model, file), with running sums: adding one and reading the
    mean minADE are O(1) whatever the size (the drift gauge is set on every scored prediction)."""

    #: Recompute the running sums from the rows after this many adds (keeps float drift in them negligible).
    RESUM_EVERY = 10_000

    def __init__(self, size: int) -> None:
        self.rows: deque[tuple[float, float, float, float]] = deque(maxlen=size)  # minADE, top1ADE, minFDE, miss
        self.scored = 0
        self._sums = [0.0, 0.0, 0.0, 0.0]  # over the finite values of each column
        self._counts = [0, 0, 0, 0]

    def add(self, s: Score) -> None:
        self.scored += 1
        nan = float("nan")
        row = (s.min_ade_m, s.top1_ade_m, nan if s.min_fde_m is None else s.min_fde_m,
               nan if s.miss is None else float(s.miss))
        if len(self.rows) == self.rows.maxlen:
            self._account(self.rows[0], -1)
        self.rows.append(row)
        self._account(row, 1)
        if self.scored % self.RESUM_EVERY == 0:
            self._sums, self._counts = [0.0, 0.0, 0.0, 0.0], [0, 0, 0, 0]
            for r in self.rows:
                self._account(r, 1)

    def _account(self, row: tuple[float, float, float, float], sign: int) -> None:
        for k, v in enumerate(row):
            if math.isfinite(v):
                self._sums[k] += sign * v
                self._counts[k] += sign

    def mean(self, column: int) -> float | None:
        """Mean of the finite values of ``column`` (0 minADE, 1 top-1 ADE, 2 minFDE, 3 miss) over the window."""
        n = self._counts[column]
        return self._sums[column] / n if n else None

    def figures(self) -> dict[str, float | None]:
        """The rolling figures (:data:`FIGURES`' keys); None where the window holds no value (an empty window: all)."""
        return {"minADE_m": self.mean(0), "minFDE_m": self.mean(2), "miss_rate": self.mean(3),
                "top1_ADE_m": self.mean(1)}


def _drift(w: _Window, offline: dict[str, float | None]) -> float | None:
    """Live minADE over offline minADE, once the window holds MIN_SCORED_FOR_DRIFT predictions."""
    off = offline.get("minADE_m")
    live = w.mean(0) if len(w.rows) >= MIN_SCORED_FOR_DRIFT else None
    return live / off if off and live is not None else None


def offline_figures(evaluation: dict[str, Any], modes: int) -> dict[str, float | None]:
    """The model's own row from its metadata's evaluation: the mine's held-out set (``mine``, written by
    ``python -m model_export.adapt``) when present, else the generated test split (``test``)."""
    for set_name in ("mine", "test"):
        rows = (evaluation.get(set_name) or {}).get("rows") or []
        for r in rows:
            if r.get("method") not in _BASELINES and r.get("modes") == modes:
                return {k: (float(r[v]) if isinstance(r.get(v), (int, float)) else None) for k, v in FIGURES.items()}
    return _no_figures()


class _Series:
    """The live-accuracy metric series of one (site, vehicle type, model), looked up once and kept (a label lookup
    costs more than the update). None of these series is ever removed, so a kept one stays the exported one."""

    def __init__(self, metrics: ServiceMetrics, site_id: str, vehicle_type: str, model: str) -> None:
        self._metrics = metrics
        self._labels = {"site": site_id, "vehicle_type": vehicle_type, "model": model}
        self.scored = metrics.live_scored.child(**self._labels)
        self.ade_best = metrics.live_ade.child(mode="best", **self._labels)
        self.ade_top = metrics.live_ade.child(mode="top", **self._labels)
        self.misses = metrics.live_misses.child(**self._labels)
        self.offroad = metrics.live_offroad.child(**self._labels)
        self._displacement: dict[float, tuple[Any, Any]] = {}

    def displacement(self, horizon_s: float) -> tuple[Any, Any]:
        """(top-mode, best-mode) displacement series at a labelled horizon."""
        pair = self._displacement.get(horizon_s)
        if pair is None:
            hl = f"{horizon_s:g}"
            d = self._metrics.live_displacement
            pair = self._displacement[horizon_s] = (d.child(horizon_s=hl, mode="top", **self._labels),
                                                    d.child(horizon_s=hl, mode="best", **self._labels))
        return pair


class AccuracyTracker:
    """Keeps recent predictions per (site, agent_id) and scores them off the response path (module docstring)."""

    def __init__(self, config: AccuracyConfig, metrics: ServiceMetrics, *, start: bool = True,
                 clock: Callable[[], float] = time.monotonic) -> None:
        self.config = config
        self.metrics = metrics
        self._clock = clock
        self._agents: OrderedDict[tuple[str, str], _Agent] = OrderedDict()  # least recently seen first
        self._bytes = 0
        self._windows: dict[tuple[str, str, str], _Window] = {}
        self._series_cache: dict[tuple[str, str, str], _Series] = {}  # the tracker's thread only
        self._lock = threading.Lock()  # guards _windows and the figures read by snapshot()
        self._last_sweep = 0.0
        self._worker: BackgroundWorker[Job] = BackgroundWorker(
            "mmp-accuracy", self.process, lambda: metrics.accuracy_dropped.inc(reason="error"), config.queue_max,
            drain_every_s=DRAIN_EVERY_S)
        self.offline: dict[str, dict[str, float | None]] = {}  # sha256 → offline figures
        if start:
            self.start()

    # ---- the request path's side: O(1)

    def submit(self, job: Job) -> bool:
        """Queue ``job`` for the tracker's thread; False (and counted) when the queue is full."""
        if not self._worker.offer(job):
            self.metrics.accuracy_dropped.inc(reason="queue_full")
            return False
        return True

    def set_offline(self, sha256: str, figures: dict[str, float | None]) -> None:
        """The offline figures a model's live figures are compared with (from its metadata)."""
        with self._lock:
            self.offline[sha256] = figures

    def retain_models(self, shas: Sequence[str]) -> None:
        """Forget the rolling figures of model files that no longer serve (after a swap)."""
        keep = set(shas)
        with self._lock:
            for key in [k for k in self._windows if k[2] not in keep]:
                del self._windows[key]
            for sha in [s for s in self.offline if s not in keep]:
                del self.offline[sha]

    # ---- the tracker's thread

    def start(self) -> None:
        self._worker.start()

    def stop(self, timeout_s: float = 5.0) -> None:
        self._worker.stop(timeout_s)

    def wait_idle(self, timeout_s: float = 5.0) -> bool:
        """Block until every submitted job has been processed (tests, shutdown)."""
        return self._worker.wait_idle(timeout_s)

    def process(self, job: Job) -> None:
        """Observations first (they score older predictions), then the job's new predictions."""
        now = self._clock()
        sid = job.site.site_id
        for i, agent_id in enumerate(job.agent_ids):
            key = (sid, agent_id)
            agent = self._agents.get(key)
            if agent is None:
                agent = self._agents[key] = _Agent(job.site)
            else:
                self._agents.move_to_end(key)
            agent.site = job.site  # a map reload gives a new SiteMap for the same site
            agent.touched = now
            if job.observed is not None:
                self._observe(agent, *job.observed[i])
            for batch in job.predictions:
                self._add_prediction(agent, batch, i, job.vehicle_types[i])
            self._score_ready(agent)
            size = agent.size()
            self._bytes += size - agent.nbytes
            agent.nbytes = size
        self._bound(now)
        self.metrics.accuracy_agents.set(len(self._agents))
        self.metrics.accuracy_bytes.set(self._bytes)

    def _observe(self, agent: _Agent, t: npt.NDArray[np.float64], x: npt.NDArray[np.float64],
                 y: npt.NDArray[np.float64]) -> None:
        if len(t) == 0:
            return
        if len(agent.t) and t[-1] < agent.t[-1] - CLOCK_RESET_S:
            # the vehicle's clock went far back (a replay, a restarted feed): what is kept no longer lines up.
            # A request only a little older than one already seen (two requests crossing) just adds nothing new.
            self.metrics.accuracy_dropped.inc(sum(len(v) for v in agent.pending.values()), reason="clock_reset")
            agent.pending.clear()
            agent.t, agent.x, agent.y = np.zeros(0), np.zeros(0), np.zeros(0)
        new = t > agent.t[-1] if len(agent.t) else np.ones(len(t), dtype=bool)
        if new.any():
            agent.t = np.concatenate([agent.t, t[new]])
            agent.x = np.concatenate([agent.x, x[new]])
            agent.y = np.concatenate([agent.y, y[new]])
        self._trim_track(agent)

    def _trim_track(self, agent: _Agent) -> None:
        """Keep the observed states the pending predictions still need (from the one before the oldest t0)."""
        oldest = min((p.t0 for ps in agent.pending.values() for p in ps), default=None)
        keep_from = 0
        if oldest is not None:
            keep_from = max(int(np.searchsorted(agent.t, oldest, side="right")) - 1, 0)
        elif len(agent.t):
            keep_from = len(agent.t) - 1  # only the newest: the next prediction starts there
        keep_from = max(keep_from, len(agent.t) - MAX_TRACK_POINTS)
        if keep_from > 0:
            agent.t, agent.x, agent.y = agent.t[keep_from:], agent.x[keep_from:], agent.y[keep_from:]

    def _add_prediction(self, agent: _Agent, batch: PredictionBatch, i: int, vehicle_type: str) -> None:
        t0 = float(batch.t0[i])
        kept = agent.pending.setdefault(batch.model, [])
        if kept and t0 - kept[-1].t0 < self.config.min_interval_s - 1e-9:
            return  # too close to the last kept one: predictions 0.5 s apart are nearly the same test
        h = batch.paths.shape[2]
        times = t0 + batch.step_s * np.arange(1, h + 1)
        kept.append(_Pending(batch.model, batch.sha256, vehicle_type, t0, times,
                             np.array(batch.paths[i], dtype=np.float64), np.array(batch.probabilities[i])))
        if len(kept) > self.config.per_agent:
            del kept[0]
            self.metrics.accuracy_dropped.inc(reason="per_agent_limit")

    def _score_ready(self, agent: _Agent) -> None:
        if not len(agent.t):
            return
        newest = agent.t[-1]
        for kept in agent.pending.values():
            while kept and kept[0].times[-1] <= newest + 1e-9:
                p = kept.pop(0)
                s = score_prediction(p, agent.t, agent.x, agent.y, self.config.max_gap_s, agent.site)
                if s is None:
                    self.metrics.accuracy_dropped.inc(reason="unobserved")
                else:
                    self._record(agent.site.site_id, s)
        self._trim_track(agent)

    def _series(self, site_id: str, vehicle_type: str, model: str) -> _Series:
        key = (site_id, vehicle_type, model)
        ser = self._series_cache.get(key)
        if ser is None:
            ser = self._series_cache[key] = _Series(self.metrics, site_id, vehicle_type, model)
        return ser

    def _record(self, site_id: str, s: Score) -> None:
        m = self.metrics
        ser = self._series(site_id, s.vehicle_type, s.model)
        ser.scored.inc(1.0)
        ser.ade_best.observe(s.min_ade_m)
        ser.ade_top.observe(s.top1_ade_m)
        for h, (top, best) in s.horizon_errors.items():
            top_child, best_child = ser.displacement(h)
            top_child.observe(top)
            best_child.observe(best)
        if s.miss:
            ser.misses.inc(1.0)
        if not s.on_drivable:
            ser.offroad.inc(1.0)
        with self._lock:
            if s.sha256 not in self.offline:
                return  # a model no longer serving (predictions made before a swap): counted, not windowed
            key = (site_id, s.model, s.sha256)
            w = self._windows.get(key)
            if w is None:
                w = self._windows[key] = _Window(self.config.window)
            w.add(s)
            drift = _drift(w, self.offline[s.sha256])
            if drift is not None:
                m.accuracy_drift.set(drift, site=site_id, model=s.model)

    def _bound(self, now: float) -> None:
        cfg = self.config
        while len(self._agents) > cfg.max_agents:
            _, agent = self._agents.popitem(last=False)
            self._bytes -= agent.nbytes
            self.metrics.accuracy_dropped.inc(reason="agent_limit")
        if now - self._last_sweep < 1.0:
            return
        self._last_sweep = now
        while self._agents:
            key, agent = next(iter(self._agents.items()))
            if now - agent.touched <= cfg.ttl_s:
                break
            del self._agents[key]
            self._bytes -= agent.nbytes
            self.metrics.accuracy_dropped.inc(reason="expired")

    # ---- reading

    @property
    def agents(self) -> int:
        return len(self._agents)

    @property
    def nbytes(self) -> int:
        """Estimated memory of what the tracker keeps, bytes (numpy buffers + per-object overheads)."""
        return self._bytes

    def snapshot(self, shas: dict[str, str], sites: Sequence[str]) -> dict[str, Any]:
        """``GET /v1/accuracy``'s body. ``shas``: model role (active, shadow) → the file serving in it."""
        out_sites = []
        with self._lock:
            for sid in sorted(sites):
                entry = self._site_entry(sid, "active", shas.get("active"))
                if "shadow" in shas:
                    entry["shadow"] = self._site_entry(sid, "shadow", shas["shadow"])
                out_sites.append(entry)
        return {"sites": out_sites, "window": self.config.window,
                "buffer": {"agents": len(self._agents), "max_agents": self.config.max_agents,
                           "bytes": self._bytes, "per_agent": self.config.per_agent,
                           "min_interval_s": self.config.min_interval_s, "ttl_s": self.config.ttl_s}}

    def _site_entry(self, sid: str, role: str, sha: str | None) -> dict[str, Any]:
        w = self._windows.get((sid, role, sha or ""))
        live = w.figures() if w is not None else _no_figures()
        offline = self.offline.get(sha or "", _no_figures())
        drift = _drift(w, offline) if w is not None else None
        return {"site_id": sid, "model_sha256": sha, "scored_predictions": w.scored if w is not None else 0,
                "window_predictions": len(w.rows) if w is not None else 0, "live": live, "offline": dict(offline),
                "drift_ratio": drift}
