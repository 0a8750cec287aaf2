"""The app's state (``app.state.mmp``): settings, metrics, the predictor, readiness and map-reload orchestration."""

from __future__ import annotations

import asyncio
import logging
import os
import threading
import time
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass, field
from typing import Any

from service.errors import ReloadFailed, Unavailable
from service.maps import MapError, load_maps_dir_isolated
from service.metrics import ServiceMetrics
from service.predictor import Predictor
from service.settings import Settings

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
    reload_executor: ThreadPoolExecutor | None = field(default=None, repr=False)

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

    def _reload_executor(self) -> ThreadPoolExecutor:
        """One thread for map reloads, at a lower CPU priority than serving (Linux: nice +10 for that thread only)."""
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


def lower_thread_priority(niceness: int = 10) -> None:
    """Raise the calling thread's nice value (Linux schedules threads separately; elsewhere a no-op)."""
    try:
        os.setpriority(os.PRIO_PROCESS, threading.get_native_id(), niceness)
    except (AttributeError, OSError):
        pass
