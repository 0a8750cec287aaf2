"""A background worker: one daemon thread, at a lower CPU priority than serving, working through a bounded queue.

Live accuracy (:mod:`service.accuracy`) and the shadow model (:mod:`service.shadow`) do their work here, off the
response path: the request path only offers a job (a queue put), and a job beyond the bound is refused at once,
never waited for.
"""

from __future__ import annotations

import logging
import os
import queue
import threading
import time
from collections.abc import Callable
from typing import Generic, TypeVar

log = logging.getLogger(__name__)
J = TypeVar("J")


def lower_thread_priority(niceness: int = 10) -> None:
    """Raise the calling thread's nice value (Linux schedules threads separately; elsewhere a no-op)."""
    try:
        os.setpriority(os.PRIO_PROCESS, threading.get_native_id(), niceness)
    except (AttributeError, OSError):
        pass


class BackgroundWorker(Generic[J]):
    """Runs ``handle(job)`` for each offered job on its own thread; ``on_error`` is called (after the traceback is
    logged) when one raises, and the thread goes on. ``max_weight`` bounds the jobs waiting, each weighing what
    :meth:`offer` says (1, or e.g. its agents).

    ``drain_every_s`` > 0: after a job arrives the thread waits that long, then does every job queued by then in one
    go. Work that holds the interpreter lock then meets the request path in a few bursts instead of after every
    request, so most requests never wait for it (the latency percentiles that matter stay where they were)."""

    def __init__(self, name: str, handle: Callable[[J], None], on_error: Callable[[], None], max_weight: int,
                 drain_every_s: float = 0.0) -> None:
        self.name = name
        self.drain_every_s = drain_every_s
        self._handle = handle
        self._on_error = on_error
        self.max_weight = max_weight
        self._queue: queue.SimpleQueue[tuple[J, int] | None] = queue.SimpleQueue()
        self._weight = 0  # of the jobs offered and not yet done (approximate across threads: it only bounds)
        self._idle = threading.Event()
        self._idle.set()
        self._thread: threading.Thread | None = None

    def offer(self, job: J, weight: int = 1) -> bool:
        """Queue ``job``; False (nothing queued) when the jobs waiting already weigh ``max_weight``."""
        if self._weight + weight > self.max_weight:
            return False
        self._weight += weight
        self._idle.clear()
        self._queue.put((job, weight))
        return True

    def start(self) -> None:
        if self._thread is None:
            self._thread = threading.Thread(target=self._run, name=self.name, daemon=True)
            self._thread.start()

    def stop(self, timeout_s: float = 5.0) -> None:
        if self._thread is not None:
            self._queue.put(None)
            self._thread.join(timeout_s)
            self._thread = None

    def wait_idle(self, timeout_s: float = 5.0) -> bool:
        """Block until every offered job is done (tests, shutdown); False on timeout."""
        return self._idle.wait(timeout_s)

    def _run(self) -> None:
        lower_thread_priority()
        while True:
            first = self._queue.get()
            batch = [first]
            if first is not None and self.drain_every_s > 0:
                time.sleep(self.drain_every_s)
                while batch[-1] is not None:
                    try:
                        batch.append(self._queue.get_nowait())
                    except queue.Empty:
                        break
            for item in batch:
                if item is None:
                    return
                job, weight = item
                try:
                    self._handle(job)
                except Exception:  # a bug in one job must never take the thread down
                    log.exception("%s: a job failed", self.name)
                    self._on_error()
                finally:
                    self._weight -= weight
            if self._weight <= 0 and self._queue.empty():
                self._idle.set()
