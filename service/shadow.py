"""Shadow model: a candidate model run on the serving model's prepared inputs, off the response path, and scored live.

``MMP_SHADOW_MODEL_PATH`` names the candidate. After a ``/predict`` answer is built, a sampled share of requests
(``MMP_SHADOW_SAMPLE_RATE``) hands its rasters and state vectors, the very arrays the serving model saw, to the
shadow's own thread, which runs the candidate's onnxruntime session, decodes its modes with the same
:func:`service.decode.decode` (same drivable filter setting as the request) and gives them to the
:class:`service.accuracy.AccuracyTracker` as model ``shadow``. Its answers never reach a client.

Same inputs means the same raster spec and drive side: a candidate whose metadata differs from the serving model's
in either is not run (``mmp_shadow_skipped_total{reason="spec_mismatch"}``, and ``GET /v1/model`` says why). The
shadow's thread runs at a lower CPU priority than serving and its queue is bounded (``MMP_SHADOW_MAX_QUEUE_AGENTS``):
when it is behind, sampled requests are skipped, never waited for.
"""

from __future__ import annotations

import logging
import random
from dataclasses import dataclass
from typing import Any

import numpy as np
import numpy.typing as npt

from service.accuracy import AccuracyTracker, Job, PredictionBatch
from service.decode import decode
from service.maps import SiteMap
from service.metrics import ServiceMetrics
from service.model import LoadedModel
from service.raster import RasterSpec
from service.worker import BackgroundWorker

log = logging.getLogger(__name__)


@dataclass
class ShadowJob:
    site: SiteMap
    agent_ids: list[str]
    vehicle_types: list[str]
    rasters: npt.NDArray[np.uint8]
    states: npt.NDArray[np.float32]
    poses: npt.NDArray[np.float64]
    lengths_m: list[float]
    mirrored: bool
    filter_non_drivable: bool
    t0: npt.NDArray[np.float64]


class ShadowRunner:
    """Owns the shadow model's session and its one worker thread."""

    def __init__(self, model: LoadedModel, tracker: AccuracyTracker | None, metrics: ServiceMetrics, *,
                 sample_rate: float, max_queue_agents: int, seed: int | None = None) -> None:
        self.model = model
        self.tracker = tracker
        self.metrics = metrics
        self.sample_rate = sample_rate
        self.max_queue_agents = max_queue_agents
        self._rng = random.Random(seed)
        self._worker: BackgroundWorker[ShadowJob] = BackgroundWorker(
            "mmp-shadow", self.predict, lambda: metrics.shadow_skipped.inc(reason="error"), max_queue_agents)
        self.predicted_agents = 0
        md = model.metadata
        metrics.shadow_model_info.set(1, name=md.name, version=md.version, sha256=model.sha256)

    def mismatch(self, spec: RasterSpec, drive_side: str | None) -> str | None:
        """Why the shadow cannot take inputs prepared for a model with ``spec`` and ``drive_side`` (None: it can)."""
        md = self.model.metadata
        if md.raster_spec != spec:
            return (f"the shadow model's raster spec {md.raster_spec.name!r} differs from the serving model's "
                    f"{spec.name!r}")
        if md.drive_side != drive_side:
            return f"the shadow model's drive side {md.drive_side!r} differs from the serving model's {drive_side!r}"
        return None

    def describe(self, spec: RasterSpec, drive_side: str | None) -> dict[str, Any]:
        md = self.model.metadata
        why = self.mismatch(spec, drive_side)
        return {"file": self.model.path.name, "sha256": self.model.sha256, "name": md.name, "version": md.version,
                "sample_rate": self.sample_rate, "status": "running" if why is None else "not_run", "reason": why,
                "predicted_agents": self.predicted_agents}

    # ---- request path side: a draw and a queue put

    def sampled(self) -> bool:
        return self.sample_rate > 0.0 and (self.sample_rate >= 1.0 or self._rng.random() < self.sample_rate)

    def offer(self, job: ShadowJob) -> bool:
        if not self._worker.offer(job, weight=len(job.agent_ids)):
            self.metrics.shadow_skipped.inc(reason="queue_full")
            return False
        return True

    # ---- the shadow's thread

    def start(self) -> None:
        self._worker.start()

    def stop(self, timeout_s: float = 5.0) -> None:
        self._worker.stop(timeout_s)

    def wait_idle(self, timeout_s: float = 5.0) -> bool:
        return self._worker.wait_idle(timeout_s)

    def predict(self, job: ShadowJob) -> None:
        traj, probs = self.model.run(job.rasters, job.states)
        dec = decode(job.site, traj, probs, job.poses, job.lengths_m, mirrored=job.mirrored,
                     filter_non_drivable=job.filter_non_drivable)
        n = len(job.agent_ids)
        self.predicted_agents += n
        self.metrics.shadow_agents.inc(n)
        if self.tracker is not None:
            md = self.model.metadata
            self.tracker.submit(Job(job.site, job.agent_ids, job.vehicle_types, None, [PredictionBatch(
                "shadow", self.model.sha256, job.t0, md.step_s, dec.site_paths, dec.probability)]))
