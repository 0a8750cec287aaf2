"""The app's state (``app.state.mmp``): settings, metrics, the predictor, readiness, map and model reloads."""

from __future__ import annotations

import asyncio
import logging
import time
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass, field
from typing import Any

from service.errors import ReloadFailed, Unavailable
from service.maps import MapError, load_maps_dir_isolated
from service.metrics import ServiceMetrics
from service.model import ModelError
from service.predictor import Predictor
from service.settings import Settings
from service.worker import lower_thread_priority

log = logging.getLogger("service.api")


@dataclass
class AppState:
    """Everything the routes need, on ``app.state.mmp``."""

    settings: Settings
    metrics: ServiceMetrics
    predictor: Predictor | None = None
    draining: bool = False
    warm_task: asyncio.Task[None] | None = field(default=None, repr=False)
    reload_lock: asyncio.Lock = field(default_factory=asyncio.Lock, repr=False)
    last_reload: dict[str, Any] | None = None
    last_model_reload: dict[str, Any] | None = None
    reload_executor: ThreadPoolExecutor | None = field(default=None, repr=False)
    tracing: Any = field(default=None, repr=False)  # service.tracing.Tracing when MMP_TRACING_ENABLED

    def begin_drain(self) -> None:
        """Readiness turns 503 'draining'; requests are still served until the server stops accepting."""
        self.draining = True
        if self.predictor is not None:
            self.predictor.drain()
        self.metrics.ready.set(0)

    async def reload_maps(self, trigger: str) -> dict[str, Any]:
        """Reload every map of ``MMP_MAPS_DIR`` in a child process (:func:`load_maps_dir_isolated`) and swap them in.

        All or nothing: one bad file raises :class:`ReloadFailed` naming it and the maps already loaded keep serving.
        Requests prepared before the swap finish on the maps they started with.
        """
        predictor = self.predictor
        if predictor is None:
            raise Unavailable("not_ready", "the model and maps are still loading")
        async with self.reload_lock:
            t0 = time.perf_counter()
            try:
                loop = asyncio.get_running_loop()
                sites = await loop.run_in_executor(self._reload_executor(), load_maps_dir_isolated, self.settings.maps_dir)
                removed = sorted(set(predictor.sites) - set(sites))
                if removed and not self.settings.reload_allow_removal:
                    raise MapError(
                        f"{self.settings.maps_dir}: the reload would drop loaded site(s) {removed} (no file in the "
                        "folder has their site.id any more); restore their files, or set MMP_RELOAD_ALLOW_REMOVAL=true "
                        "to allow removing sites")
            except (MapError, OSError) as exc:
                self.metrics.map_reloads.inc(result="failed")
                self.last_reload = {"status": "failed", "trigger": trigger, "error": str(exc),
                                    "sites": sorted(predictor.sites)}
                log.error("map reload failed; the loaded maps keep serving",
                          extra={"trigger": trigger, "error": str(exc), "sites": sorted(predictor.sites)})
                raise ReloadFailed(f"map reload failed, the loaded maps keep serving: {exc}") from None
            await asyncio.to_thread(predictor.prepare_sites, sites)  # raster tables off the event loop
            old = sorted(predictor.sites)
            predictor.replace_sites(sites)
            took = time.perf_counter() - t0
            self.metrics.map_reloads.inc(result="ok")
            self.last_reload = {"status": "reloaded", "trigger": trigger, "sites": sorted(sites),
                                "took_s": round(took, 3)}
            log.info("maps reloaded", extra={"trigger": trigger, "sites": sorted(sites), "previous_sites": old,
                                             "took_s": round(took, 3)})
            return self.last_reload

    async def reload_model(self, trigger: str) -> dict[str, Any]:
        """Load ``MMP_MODEL_PATH`` again, prepare the sites for its raster spec and warm it up (on the reload thread),
        then swap it in (:meth:`Predictor.swap`): requests already admitted finish on the old model.

        A file whose sha256 is the serving model's is ``unchanged`` (nothing swapped). A bad file raises
        :class:`ReloadFailed` naming it and the problem; the old model keeps serving.
        """
        predictor = self.predictor
        if predictor is None:
            raise Unavailable("not_ready", "the model and maps are still loading")
        async with self.reload_lock:  # one lock with the map reloads: the sites cannot change while it is prepared
            t0 = time.perf_counter()
            serving = predictor.model_ref
            path = self.settings.model_path
            if predictor.state == "stopped":
                raise Unavailable("stopping", "the service is shutting down")
            try:
                loop = asyncio.get_running_loop()
                gen = await loop.run_in_executor(self._reload_executor(), predictor.build_generation, path,
                                                 serving["sha256"])
            except (ModelError, OSError) as exc:
                self.metrics.model_reloads.inc(result="failed")
                self.last_model_reload = {"status": "failed", "trigger": trigger, "error": str(exc),
                                          "model": _brief(serving)}
                log.error("model reload failed; the loaded model keeps serving",
                          extra={"trigger": trigger, "error": str(exc), "sha256": serving["sha256"]})
                raise ReloadFailed(f"model reload failed, the loaded model keeps serving: {exc}",
                                   extra={"model": _brief(serving)}) from None
            took = round(time.perf_counter() - t0, 3)
            self.metrics.model_reloads.inc(result="ok")
            if gen is None:
                self.last_model_reload = {"status": "unchanged", "trigger": trigger, "model": _brief(serving),
                                          "took_s": took}
                log.info("model file unchanged; nothing swapped", extra={"trigger": trigger, "sha256": serving["sha256"]})
                return self.last_model_reload
            predictor.swap(gen)
            self.last_model_reload = {"status": "reloaded", "trigger": trigger, "model": _brief(gen.model_ref),
                                      "previous_sha256": serving["sha256"], "took_s": took}
            log.info("model reloaded", extra={"trigger": trigger, "model": gen.model_ref["name"],
                                              "version": gen.model_ref["version"], "sha256": gen.model_ref["sha256"],
                                              "previous_sha256": serving["sha256"], "took_s": took})
            return self.last_model_reload

    async def reload_on_signal(self, trigger: str = "SIGHUP") -> dict[str, Any]:
        """SIGHUP: the maps, then the model; each one's failure is logged and leaves the other's reload standing."""
        out: dict[str, Any] = {}
        for what, reload in (("maps", self.reload_maps), ("model", self.reload_model)):
            try:
                out[what] = await reload(trigger)
            except (ReloadFailed, Unavailable) as exc:
                out[what] = {"status": "failed", "error": str(exc)}
        return out

    def _reload_executor(self) -> ThreadPoolExecutor:
        """One thread for map and model reloads, at a lower CPU priority than serving (Linux: nice +10 for that thread only)."""
        if self.reload_executor is None:
            self.reload_executor = ThreadPoolExecutor(max_workers=1, thread_name_prefix="mmp-reload",
                                                      initializer=lower_thread_priority)
        return self.reload_executor

    def readiness(self) -> tuple[bool, str]:
        if self.draining:
            return False, "draining"
        if self.predictor is None:
            return False, "starting"
        ok, reason = self.predictor.readiness()
        return ok, reason or "ready"


def _brief(ref: dict[str, Any]) -> dict[str, Any]:
    return {"name": ref["name"], "version": ref["version"], "sha256": ref["sha256"]}
