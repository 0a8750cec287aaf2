"""The micro-batcher: coalescing, limits, shedding, failures, no idle wait."""

from __future__ import annotations

import asyncio
import threading
import time

import numpy as np
import pytest

from service.batching import MicroBatcher, Ticket
from service.errors import Unavailable


class FakeModel:
    """Echoes each agent's id (raster[0,0,0]) into its outputs; records batch sizes; optionally slow or failing."""

    def __init__(self, delay_s: float = 0.0, fail: bool = False) -> None:
        self.calls: list[int] = []
        self.delay_s = delay_s
        self.fail = fail
        self.threads: set[str] = set()
        self.call_threads: list[tuple[int, str]] = []  # (agents, thread) per call

    def __call__(self, raster: np.ndarray, state: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        self.calls.append(int(raster.shape[0]))
        self.threads.add(threading.current_thread().name)
        self.call_threads.append((int(raster.shape[0]), threading.current_thread().name))
        if self.delay_s:
            time.sleep(self.delay_s)
        if self.fail:
            raise RuntimeError("boom")
        ids = raster[:, 0, 0, 0].astype(np.float32)
        traj = np.broadcast_to(ids[:, None, None, None], (len(ids), 2, 3, 2)).copy()
        probs = np.tile(np.array([[0.5, 0.5]], dtype=np.float32), (len(ids), 1))
        return traj, probs


def _arrays(ids: list[int]) -> tuple[np.ndarray, np.ndarray]:
    raster = np.zeros((len(ids), 4, 4, 3), dtype=np.uint8)
    raster[:, 0, 0, 0] = ids
    return raster, np.zeros((len(ids), 3), dtype=np.float32)


def _batcher(model: FakeModel, **kw: float) -> MicroBatcher:
    args = {"max_batch": 8, "max_wait_s": 0.05, "max_queue_agents": 64, **kw}
    b = MicroBatcher(model, max_batch=int(args["max_batch"]), max_wait_s=float(args["max_wait_s"]),
                     max_queue_agents=int(args["max_queue_agents"]), inline_max_agents=int(args.get("inline_max_agents", 0)))
    b.start()
    return b


def test_coalesces_and_routes_results() -> None:
    model = FakeModel(delay_s=0.01)
    b = _batcher(model)

    async def main() -> list[float]:
        tickets = [b.admit(1) for _ in range(6)]  # all admitted first: the worker waits for the pending ones

        async def one(i: int) -> float:
            await asyncio.sleep(0.001 * i)
            out = await b.infer(tickets[i], *_arrays([i + 1]))
            assert out.trajectories.shape == (1, 2, 3, 2)
            return float(out.trajectories[0, 0, 0, 0])

        return list(await asyncio.gather(*(one(i) for i in range(6))))

    try:
        assert asyncio.run(main()) == [1.0, 2.0, 3.0, 4.0, 5.0, 6.0]
        assert sum(model.calls) == 6 and len(model.calls) < 6, model.calls
        assert model.threads == {"mmp-infer"}
    finally:
        b.stop()


def test_respects_max_batch_and_splits_large_requests() -> None:
    model = FakeModel(delay_s=0.005)
    b = _batcher(model, max_batch=4)

    async def main() -> None:
        tickets = [b.admit(n) for n in (3, 3, 3, 6)]
        outs = await asyncio.gather(*(b.infer(t, *_arrays([10 * k + j for j in range(t.agents)]))
                                      for k, t in enumerate(tickets)))
        for k, out in enumerate(outs):
            assert out.trajectories[:, 0, 0, 0].tolist() == [10 * k + j for j in range(tickets[k].agents)]

    try:
        asyncio.run(main())
        assert max(model.calls) <= 4 and sum(model.calls) == 15, model.calls  # the 6-agent request is split, too
        assert len(model.calls) == 4, model.calls  # and the places are used: 15 agents in ceil(15 / 4) calls
    finally:
        b.stop()


def test_fair_shares() -> None:
    from service.batching import fair_shares

    assert fair_shares([256, 1], 64) == [63, 1]  # the small request rides along whole
    assert fair_shares([256, 256, 256, 1], 64) == [63, 0, 0, 1]  # large ones in arrival order, not evenly
    assert fair_shares([32, 32], 16) == [16, 0]
    assert fair_shares([1000, 30, 2], 64) == [32, 30, 2]  # requests within an equal share ride along whole
    assert fair_shares([40, 30], 64) == [34, 30]  # from the smallest need up: the 30 fits an equal share (32)
    # mid-size requests beside an old large one: the oldest keeps an equal share, the smaller needs go first
    assert fair_shares([1000, 8, 8], 16) == [5, 8, 3]
    assert fair_shares([16, 32, 32], 16) == [16, 0, 0]  # a partly answered request finishes first
    assert fair_shares([10, 2, 3], 64) == [10, 2, 3]
    assert fair_shares([5] * 20, 8) == [5, 3] + [0] * 18  # more requests than places: the oldest first
    assert fair_shares([], 8) == []
    for remaining in ([7, 1, 300], [64, 64], [1] * 70, [3, 200, 5, 9]):
        shares = fair_shares(remaining, 64)
        assert sum(shares) == min(64, sum(remaining)) and all(0 <= s <= r for s, r in zip(shares, remaining))
    rng = np.random.default_rng(0)
    for _ in range(2000):  # no request waits for ever: the oldest always gets places
        remaining = rng.choice([1, 2, 5, 8, 16, 32, 100, 256], size=int(rng.integers(1, 9))).tolist()
        capacity = int(rng.choice([1, 4, 16, 64]))
        shares = fair_shares(remaining, capacity)
        assert sum(shares) == min(capacity, sum(remaining)) and shares[0] > 0, (remaining, capacity, shares)


def test_small_request_is_not_starved_by_a_large_one() -> None:
    """A 1-agent request queued behind a 256-agent one is answered after one call, not after all of it."""
    model = FakeModel(delay_s=0.01)
    b = _batcher(model, max_batch=16, max_queue_agents=512)
    finished: list[str] = []

    async def main() -> None:
        big_ticket = b.admit(256)

        async def big() -> None:
            out = await b.infer(big_ticket, *_arrays([k % 250 for k in range(256)]))
            assert out.trajectories[:, 0, 0, 0].tolist() == [k % 250 for k in range(256)]  # in order, all of it
            assert out.batch_agents <= 16
            finished.append("big")

        async def small() -> None:
            await asyncio.sleep(0.015)  # the large one is already running its first chunks
            out = await b.infer(b.admit(1), *_arrays([251]))
            assert out.trajectories[0, 0, 0, 0] == 251
            finished.append("small")

        await asyncio.gather(big(), small())

    try:
        asyncio.run(main())
        assert finished == ["small", "big"]
        assert max(model.calls) <= 16 and sum(model.calls) == 257, model.calls
    finally:
        b.stop()


def test_large_requests_are_answered_in_arrival_order() -> None:
    """Two 32-agent requests queued together over 16-agent calls: the first one's agents fill the first two calls and
    the second one's the last two (split evenly, both would wait for all four calls and then prepare their next
    requests at the same time while the model waits)."""
    model = FakeModel(delay_s=0.01)
    seen: list[list[int]] = []
    inner = model.__call__

    def recording(raster: np.ndarray, state: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        seen.append(raster[:, 0, 0, 0].tolist())
        return inner(raster, state)

    b = MicroBatcher(recording, max_batch=16, max_wait_s=0.05, max_queue_agents=512)
    b.start()

    async def main() -> None:
        tickets = [b.admit(32), b.admit(32)]  # both admitted first: the worker waits for both to be queued

        async def one(k: int) -> None:
            ids = [100 * k + i for i in range(32)]
            out = await b.infer(tickets[k], *_arrays(ids))
            assert out.trajectories[:, 0, 0, 0].tolist() == ids

        await asyncio.gather(one(0), one(1))

    try:
        asyncio.run(main())
        assert seen == [list(range(16)), list(range(16, 32)), list(range(100, 116)), list(range(116, 132))]
    finally:
        b.stop()


def test_no_wait_when_nothing_else_is_coming() -> None:
    model = FakeModel()
    b = _batcher(model, max_wait_s=2.0)

    async def main() -> float:
        t0 = time.perf_counter()
        out = await b.infer(b.admit(1), *_arrays([7]))
        assert out.batch_agents == 1 and out.queue_s < 1.0
        return time.perf_counter() - t0

    try:
        assert asyncio.run(main()) < 1.0
    finally:
        b.stop()


def test_a_lone_small_request_runs_on_the_calling_thread() -> None:
    """Idle: a request of at most inline_max_agents runs where it was awaited; a larger one, or one with another
    request admitted beside it, goes to the worker (and the two beside each other may share a call)."""
    model = FakeModel()
    b = _batcher(model, inline_max_agents=2)

    async def main() -> list[float]:
        alone = await b.infer(b.admit(2), *_arrays([3, 4]))
        assert alone.queue_s == 0.0 and alone.batch_agents == 2 and b.running_agents == 0
        big = await b.infer(b.admit(3), *_arrays([5, 6, 7]))
        tickets = [b.admit(1), b.admit(1)]
        pair = await asyncio.gather(*(b.infer(t, *_arrays([i])) for t, i in zip(tickets, (8, 9))))
        return [float(v) for o in (alone, big, *pair) for v in o.trajectories[:, 0, 0, 0]]

    try:
        assert asyncio.run(main()) == [3.0, 4.0, 5.0, 6.0, 7.0, 8.0, 9.0]
        here = threading.main_thread().name
        assert model.call_threads[:2] == [(2, here), (3, "mmp-infer")], model.call_threads
        assert {t for _, t in model.call_threads[2:]} == {"mmp-infer"} and sum(n for n, _ in model.call_threads) == 7
        assert b.inline_calls == 1 and b.batches == len(model.calls)
    finally:
        b.stop()


def test_a_lone_request_that_fails_frees_the_batcher() -> None:
    b = _batcher(FakeModel(fail=True), inline_max_agents=1)

    async def main() -> None:
        await b.infer(b.admit(1), *_arrays([1]))

    try:
        with pytest.raises(RuntimeError, match="boom"):
            asyncio.run(main())
        assert b.admitted_agents == 0 and b.running_agents == 0 and b.inline_calls == 0
    finally:
        b.stop()


def test_queue_bound_sheds_and_release_frees() -> None:
    b = _batcher(FakeModel(), max_queue_agents=10)
    try:
        t = b.admit(8)
        with pytest.raises(Unavailable) as info:
            b.admit(3)
        assert info.value.reason == "queue_full"
        b.admit(2)  # exactly at the bound is fine
        with pytest.raises(Unavailable):
            b.check_capacity()
        b.release(t)
        b.release(t)  # idempotent
        assert b.admitted_agents == 2
        b.check_capacity()
    finally:
        b.stop()


def test_failure_reaches_every_waiter() -> None:
    b = _batcher(FakeModel(fail=True))

    async def main() -> list[BaseException | object]:
        tickets = [b.admit(1), b.admit(1)]
        return list(await asyncio.gather(*(b.infer(t, *_arrays([1])) for t in tickets), return_exceptions=True))

    try:
        results = asyncio.run(main())
        assert all(isinstance(r, RuntimeError) for r in results)
        assert b.admitted_agents == 0
    finally:
        b.stop()


def test_stop_refuses_new_work() -> None:
    b = _batcher(FakeModel())
    b.stop()
    with pytest.raises(Unavailable):
        b.admit(1)

    async def main() -> None:
        await b.infer(Ticket(1), *_arrays([1]))

    with pytest.raises(Unavailable):
        asyncio.run(main())
