"""Micro-batching of inference across concurrent requests (split out of ``predictor.py``: it is testable alone).

Requests are admitted with the number of agents they carry (:meth:`MicroBatcher.admit`), prepare
their inputs elsewhere, then :meth:`MicroBatcher.infer` enqueues their ``(raster, state)`` arrays
and awaits the result. One worker thread takes whole requests from the head of the queue up to
``max_batch`` agents, concatenates them, makes ONE call and hands each request its slice back on its
event loop.

Idle service: a request of at most ``inline_max_agents`` agents that finds nothing queued, running or being
prepared beside it runs its call on the calling thread (the event loop; onnxruntime releases the interpreter lock
while it runs), saving the two thread hops to the worker and back. With anything else in flight it queues as usual,
so concurrent small requests still share calls.

Waiting: the worker never waits for company when nothing else is on its way. It holds a batch
that is not full for at most ``max_wait_s`` after its first request was queued, and only while
other admitted requests are still being prepared (they will join the batch). So an idle service
adds no latency and a busy one forms large batches.

Fair batching: no call carries more than ``max_batch`` agents. A request larger than that is split into
chunks over several calls (its agents are still answered together, when the last chunk is done), and each
call gives its ``max_batch`` places first to the small queued requests, whole, then to the oldest of the others
and the smallest remaining needs (:func:`fair_shares`): a small request waiting behind a large one rides in the
very next call instead of waiting for all of it, and like-sized large requests are answered in arrival order.

Bounded queue: agents admitted but not yet running (being prepared or queued) may not exceed
``max_queue_agents``; :meth:`admit` refuses beyond that with ``Unavailable("queue_full")``. ``backlog`` (optional)
counts agents admitted elsewhere against the same bound: during a model swap, those on the other model's batcher.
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
    taken: int = 0  # agents handed to the worker so far (chunks in order)
    done: int = 0  # agents whose results are in
    started: float | None = None  # when its first chunk went to the model
    infer_s: float = 0.0
    largest_batch: int = 0
    trajectories: npt.NDArray[np.float32] | None = None
    probabilities: npt.NDArray[np.float32] | None = None

    @property
    def agents(self) -> int:
        return int(self.raster.shape[0])

    @property
    def remaining(self) -> int:
        return self.agents - self.taken


def fair_shares(remaining: list[int], capacity: int) -> list[int]:
    """Split ``capacity`` places among requests needing ``remaining`` agents (queue order).

    1. From the smallest need up, a request that needs no more than an equal share of the places still left gets
       all it needs: a small request rides along whole in the next call.
    2. Of the others, the oldest gets at least an equal share of what is left (at least one place): no request
       waits for ever.
    3. What is still left goes to the smallest remaining needs first, the oldest first among equal ones.

    Every share is at most what its request needs. Like-sized large requests are so answered in arrival order, not
    split evenly: split evenly, they finished together and were then prepared together while onnxruntime waited
    (the 32-agent bench: onnxruntime busy 80 % of the time against 98 %, docs/model.md, Benchmarks).
    """
    n = len(remaining)
    shares = [0] * n
    left = capacity
    order = sorted(range(n), key=lambda i: (remaining[i], i))
    k = 0
    while k < n:
        i = order[k]
        equal = left // (n - k)
        if equal == 0 or remaining[i] > equal:
            break
        shares[i] = remaining[i]
        left -= remaining[i]
        k += 1
    rest = order[k:]
    if rest and left > 0:
        head = min(rest)  # the oldest of the large ones
        shares[head] = min(remaining[head], max(1, left // len(rest)))
        left -= shares[head]
        for i in sorted(rest, key=lambda i: (remaining[i] - shares[i], i)):
            if left <= 0:
                break
            extra = min(remaining[i] - shares[i], left)
            shares[i] += extra
            left -= extra
    return shares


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
        backlog: Callable[[], int] | None = None,
        inline_max_agents: int = 0,
    ) -> None:
        if max_batch < 1 or max_queue_agents < 1 or max_wait_s < 0 or inline_max_agents < 0:
            raise ValueError(f"max_batch {max_batch}, max_queue_agents {max_queue_agents} must be >= 1, max_wait_s "
                             f"{max_wait_s} and inline_max_agents {inline_max_agents} >= 0")
        self.inline_max_agents = inline_max_agents
        self.inline_calls = 0
        self._run = run
        self.max_batch = max_batch
        self.max_wait_s = max_wait_s
        self.max_queue_agents = max_queue_agents
        self._on_batch = on_batch
        self._name = name
        self._backlog = backlog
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

    def _counted_agents(self) -> int:
        """What the queue bound applies to: :attr:`admitted_agents` plus the ``backlog``."""
        return self.admitted_agents + (self._backlog() if self._backlog is not None else 0)

    def check_capacity(self) -> None:
        """Cheap early refusal (before parsing a body) when the queue is already full."""
        if self._stopping:
            raise Unavailable("stopping", "the service is shutting down")
        counted = self._counted_agents()
        if counted >= self.max_queue_agents:
            raise Unavailable("queue_full", f"inference queue is full ({counted} agents waiting)")

    def admit(self, agents: int) -> Ticket:
        """Reserve room for ``agents``; ``Unavailable('queue_full')`` when the bound would be passed."""
        with self._cond:
            if self._stopping:
                raise Unavailable("stopping", "the service is shutting down")
            counted = self._counted_agents()
            if counted + agents > self.max_queue_agents:
                raise Unavailable(
                    "queue_full",
                    f"inference queue is full ({counted} agents waiting, limit {self.max_queue_agents})",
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
            here = (ticket.agents <= self.inline_max_agents and not self._queue and self._running_agents == 0
                    and self._pending_agents == 0 and (self._backlog is None or self._backlog() == 0))
            if here:
                self._running_agents = ticket.agents  # alone: the call runs on this thread (module docstring)
            else:
                self._queue.append(_Job(raster, state, loop, fut))
                self._queued_agents += ticket.agents
                self._cond.notify_all()
        if here:
            return self._run_here(raster, state)
        return await fut

    def _run_here(self, raster: npt.NDArray[np.uint8], state: npt.NDArray[np.float32]) -> BatchOutput:
        """One idle request's call on the calling thread (``_running_agents`` was set for it under the lock)."""
        start = time.perf_counter()
        try:
            traj, probs = self._run(raster, state)
        except BaseException:
            log.exception("inference of one request (%d agents) failed", raster.shape[0])
            raise
        finally:
            with self._cond:
                self._running_agents = 0
                self._cond.notify_all()
        infer_s = time.perf_counter() - start
        n = int(raster.shape[0])
        self.inline_calls += 1
        self._count_call(n, infer_s)
        return BatchOutput(traj, probs, 0.0, infer_s, n)

    def _count_call(self, agents: int, infer_s: float) -> None:
        """Bookkeeping after every onnxruntime call, on whichever thread made it."""
        self.batches += 1
        if self._on_batch is not None:
            self._on_batch(agents, infer_s)

    # ---- worker

    def _take(self) -> list[tuple[_Job, int, int]] | None:
        """Under the lock: wait for work, then for company (see module docstring); pick one call's chunks.

        Returns (job, first agent, agents) pieces; None = stop.
        """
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
        jobs = list(self._queue)
        shares = fair_shares([j.remaining for j in jobs], self.max_batch)
        pieces: list[tuple[_Job, int, int]] = []
        for job, share in zip(jobs, shares):
            if share > 0:
                pieces.append((job, job.taken, share))
                job.taken += share
        self._queue = deque(j for j in jobs if j.remaining > 0)  # order kept: a split request keeps its place
        total = sum(n for _, _, n in pieces)
        self._queued_agents -= total
        self._running_agents = total
        return pieces

    def _worker(self) -> None:
        while True:
            with self._cond:
                pieces = self._take()
            if pieces is None:
                return
            start = time.perf_counter()
            try:
                if len(pieces) == 1:  # one request's agents, whole or a chunk: a view of its arrays, no copy
                    job, a, n = pieces[0]
                    raster, state = job.raster[a:a + n], job.state[a:a + n]
                else:
                    raster = np.concatenate([j.raster[a:a + n] for j, a, n in pieces], axis=0)
                    state = np.concatenate([j.state[a:a + n] for j, a, n in pieces], axis=0)
                traj, probs = self._run(raster, state)
                infer_s = time.perf_counter() - start
                total = int(raster.shape[0])
                self._count_call(total, infer_s)
                offset = 0
                for j, a, n in pieces:
                    if j.started is None:
                        j.started = start
                    j.infer_s += infer_s
                    j.largest_batch = max(j.largest_batch, total)
                    if a == 0 and n == j.agents:  # the whole request in one call: no copy
                        j.trajectories, j.probabilities = traj[offset:offset + n], probs[offset:offset + n]
                    else:
                        if j.trajectories is None or j.probabilities is None:
                            j.trajectories = np.empty((j.agents, *traj.shape[1:]), dtype=traj.dtype)
                            j.probabilities = np.empty((j.agents, *probs.shape[1:]), dtype=probs.dtype)
                        j.trajectories[a:a + n] = traj[offset:offset + n]
                        j.probabilities[a:a + n] = probs[offset:offset + n]
                    offset += n
                    j.done += n
                    if j.done == j.agents:
                        out = BatchOutput(j.trajectories, j.probabilities, j.started - j.enqueued, j.infer_s,
                                          j.largest_batch)
                        j.loop.call_soon_threadsafe(_resolve, j.future, out)
            except BaseException as exc:  # every waiter must hear about the failure
                log.exception("inference batch of %d requests failed", len(pieces))
                failed = {id(j): j for j, _, _ in pieces}
                with self._cond:  # the failed requests' other chunks must not run: drop them from the queue
                    for j in failed.values():
                        if j in self._queue:
                            self._queue.remove(j)
                            self._queued_agents -= j.remaining
                            j.taken = j.agents
                for j in failed.values():
                    try:
                        j.loop.call_soon_threadsafe(_resolve, j.future, exc)
                    except RuntimeError:  # loop closed
                        pass
            finally:
                with self._cond:
                    self._running_agents = 0
