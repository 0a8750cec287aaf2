"""Micro-batching of inference across concurrent requests (split out of ``predictor.py``: it is testable alone).

Requests are admitted with the number of agents they carry (:meth:`MicroBatcher.admit`), prepare
their inputs elsewhere, then :meth:`MicroBatcher.infer` enqueues their ``(raster, state)`` arrays
and awaits the result. One worker thread — the only thread that touches the onnxruntime session —
takes whole requests from the head of the queue up to ``max_batch`` agents, concatenates them, makes
ONE call and hands each request its slice back on its event loop.

Waiting: the worker never waits for company when nothing else is on its way. It holds a batch
that is not full for at most ``max_wait_s`` after its first request was queued, and only while
other admitted requests are still being prepared (they will join the batch). So an idle service
adds no latency and a busy one forms large batches.

A request with more agents than ``max_batch`` is never split: it runs alone in one call.

Bounded queue: agents admitted but not yet running (being prepared or queued) may not exceed
``max_queue_agents``; :meth:`admit` refuses beyond that with ``Unavailable("queue_full")``.
"""

from __future__ import annotations

import asyncio
import logging
import threading
import time
from collections import deque
from collections.abc import Callable
from dataclasses import dataclass, field

import numpy as np
import numpy.typing as npt

from service.errors import Unavailable

log = logging.getLogger(__name__)

RunFn = Callable[[npt.NDArray[np.uint8], npt.NDArray[np.float32]], tuple[npt.NDArray[np.float32], npt.NDArray[np.float32]]]


@dataclass(frozen=True)
class BatchOutput:
    """One request's slice of a batch: trajectories (n, M, H, 2), probabilities (n, M), and timings in seconds."""

    trajectories: npt.NDArray[np.float32]
    probabilities: npt.NDArray[np.float32]
    queue_s: float
    infer_s: float
    batch_agents: int


@dataclass
class Ticket:
    """Agents a request has reserved room for; give it to :meth:`MicroBatcher.infer` or :meth:`MicroBatcher.release`."""

    agents: int
    pending: bool = True


@dataclass
class _Job:
    raster: npt.NDArray[np.uint8]
    state: npt.NDArray[np.float32]
    loop: asyncio.AbstractEventLoop
    future: asyncio.Future[BatchOutput]
    enqueued: float = field(default_factory=time.perf_counter)

    @property
    def agents(self) -> int:
        return int(self.raster.shape[0])


def _resolve(fut: asyncio.Future[BatchOutput], value: BatchOutput | BaseException) -> None:
    if fut.done():  # the awaiting request was cancelled (client went away)
        return
    if isinstance(value, BaseException):
        fut.set_exception(value)
    else:
        fut.set_result(value)


class MicroBatcher:
    """See the module docstring. ``on_batch(agents, infer_s)`` is called by the worker after each call."""

    def __init__(
        self,
        run: RunFn,
        *,
        max_batch: int,
        max_wait_s: float,
        max_queue_agents: int,
        on_batch: Callable[[int, float], None] | None = None,
        name: str = "mmp-infer",
    ) -> None:
        if max_batch < 1 or max_queue_agents < 1 or max_wait_s < 0:
            raise ValueError(f"max_batch {max_batch}, max_queue_agents {max_queue_agents} must be >= 1, max_wait_s >= 0")
        self._run = run
        self.max_batch = max_batch
        self.max_wait_s = max_wait_s
        self.max_queue_agents = max_queue_agents
        self._on_batch = on_batch
        self._name = name
        self._cond = threading.Condition()
        self._queue: deque[_Job] = deque()
        self._queued_agents = 0
        self._pending_agents = 0  # admitted, still being prepared
        self._running_agents = 0
        self._stopping = False
        self._worker_done = False
        self._thread: threading.Thread | None = None
        self.batches = 0

    # ---- lifecycle

    def start(self) -> None:
        if self._thread is not None:
            return
        self._thread = threading.Thread(target=self._worker, name=self._name, daemon=True)
        self._thread.start()

    def stop(self, timeout_s: float = 10.0) -> None:
        """Refuse new work, let the worker finish what is queued, join it."""
        with self._cond:
            self._stopping = True
            self._cond.notify_all()
        if self._thread is not None:
            self._thread.join(timeout_s)
            self._thread = None

    @property
    def running(self) -> bool:
        return self._thread is not None and self._thread.is_alive() and not self._stopping

    # ---- load

    @property
    def queued_agents(self) -> int:
        """Agents waiting in the queue for the worker."""
        return self._queued_agents

    @property
    def admitted_agents(self) -> int:
        """Agents admitted and not yet running: being prepared plus queued (what the bound applies to)."""
        return self._queued_agents + self._pending_agents

    @property
    def running_agents(self) -> int:
        return self._running_agents

    def check_capacity(self) -> None:
        """Cheap early refusal (before parsing a body) when the queue is already full."""
        if self._stopping:
            raise Unavailable("stopping", "the service is shutting down")
        if self.admitted_agents >= self.max_queue_agents:
            raise Unavailable("queue_full", f"inference queue is full ({self.admitted_agents} agents waiting)")

    def admit(self, agents: int) -> Ticket:
        """Reserve room for ``agents``; ``Unavailable('queue_full')`` when the bound would be passed."""
        with self._cond:
            if self._stopping:
                raise Unavailable("stopping", "the service is shutting down")
            if self.admitted_agents + agents > self.max_queue_agents:
                raise Unavailable(
                    "queue_full",
                    f"inference queue is full ({self.admitted_agents} agents waiting, limit {self.max_queue_agents})",
                )
            self._pending_agents += agents
            return Ticket(agents)

    def release(self, ticket: Ticket) -> None:
        """Give back a reservation that will not be submitted (the request failed validation)."""
        with self._cond:
            if ticket.pending:
                ticket.pending = False
                self._pending_agents -= ticket.agents
                self._cond.notify_all()

    async def infer(
        self, ticket: Ticket, raster: npt.NDArray[np.uint8], state: npt.NDArray[np.float32]
    ) -> BatchOutput:
        """Queue one request's arrays (n agents, n == ticket.agents) and await its slice of a batch."""
        if raster.shape[0] != state.shape[0] or raster.shape[0] != ticket.agents or not ticket.pending:
            raise ValueError(f"raster {raster.shape} / state {state.shape} do not match the ticket for {ticket.agents} agents")
        loop = asyncio.get_running_loop()
        fut: asyncio.Future[BatchOutput] = loop.create_future()
        with self._cond:
            ticket.pending = False
            self._pending_agents -= ticket.agents
            if self._worker_done or self._thread is None:
                self._cond.notify_all()
                raise Unavailable("stopping", "the inference worker is not running")
            self._queue.append(_Job(raster, state, loop, fut))
            self._queued_agents += ticket.agents
            self._cond.notify_all()
        return await fut

    # ---- worker

    def _take(self) -> list[_Job] | None:
        """Under the lock: wait for work, then for company (see module docstring); pop a batch. None = stop."""
        while not self._queue:
            if self._stopping:
                self._worker_done = True
                return None
            self._cond.wait()
        deadline = self._queue[0].enqueued + self.max_wait_s
        while True:
            if self._queued_agents >= self.max_batch or self._pending_agents == 0 or self._stopping:
                break
            remaining = deadline - time.perf_counter()
            if remaining <= 0:
                break
            self._cond.wait(remaining)
        jobs = [self._queue.popleft()]
        total = jobs[0].agents
        while self._queue and total + self._queue[0].agents <= self.max_batch:
            job = self._queue.popleft()
            jobs.append(job)
            total += job.agents
        self._queued_agents -= total
        self._running_agents = total
        return jobs

    def _worker(self) -> None:
        while True:
            with self._cond:
                jobs = self._take()
            if jobs is None:
                return
            start = time.perf_counter()
            try:
                if len(jobs) == 1:
                    raster, state = jobs[0].raster, jobs[0].state
                else:
                    raster = np.concatenate([j.raster for j in jobs], axis=0)
                    state = np.concatenate([j.state for j in jobs], axis=0)
                traj, probs = self._run(raster, state)
                infer_s = time.perf_counter() - start
                n = int(raster.shape[0])
                self.batches += 1
                if self._on_batch is not None:
                    self._on_batch(n, infer_s)
                offset = 0
                for j in jobs:
                    a = j.agents
                    out = BatchOutput(traj[offset:offset + a], probs[offset:offset + a], start - j.enqueued, infer_s, n)
                    offset += a
                    j.loop.call_soon_threadsafe(_resolve, j.future, out)
            except BaseException as exc:  # every waiter must hear about the failure
                log.exception("inference batch of %d requests failed", len(jobs))
                for j in jobs:
                    try:
                        j.loop.call_soon_threadsafe(_resolve, j.future, exc)
                    except RuntimeError:  # loop closed
                        pass
            finally:
                with self._cond:
                    self._running_agents = 0
