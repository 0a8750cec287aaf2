"""MMP_PIN_THREADS: the pinning plan, and a batcher worker that really runs on its CPUs (Linux)."""

from __future__ import annotations

import asyncio
import os
import shutil
from pathlib import Path

import numpy as np
import pytest

from service.batching import MicroBatcher
from service.cpu import allowed_cpus, plan_pinning
from service.settings import Settings

REPO = Path(__file__).resolve().parents[1]


def test_plan_off_auto_on() -> None:
    assert plan_pinning("off", [0, 1, 2, 3], 4) == (None, None)
    # auto: only for a dedicated CPU set (a strict subset of the machine)
    assert plan_pinning("auto", [0, 1, 2, 3], 4) == (None, None)
    assert plan_pinning("auto", [4, 5], 64) == ({4}, {5})
    assert plan_pinning("auto", [9, 3, 7], 64) == ({3}, {7, 9})
    assert plan_pinning("on", [0, 1], 2) == ({0}, {1})
    # one CPU: nothing to split
    assert plan_pinning("on", [3], 8) == (None, None)
    with pytest.raises(ValueError, match="auto, on or off"):
        plan_pinning("sometimes", [0, 1], 2)


def test_setting_validates() -> None:
    assert Settings().pin_threads == "auto"
    with pytest.raises(ValueError):
        Settings(pin_threads="always")  # type: ignore[arg-type]


@pytest.mark.skipif(not hasattr(os, "sched_getaffinity") or len(allowed_cpus()) < 2, reason="needs Linux and 2 CPUs")
def test_worker_pins_itself() -> None:
    target = {allowed_cpus()[-1]}
    seen: list[set[int]] = []

    def run(raster: np.ndarray, state: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        seen.append(os.sched_getaffinity(0))  # per thread on Linux: the worker's own mask
        b = raster.shape[0]
        return np.zeros((b, 1, 2, 2), np.float32), np.ones((b, 1), np.float32)

    before = os.sched_getaffinity(0)
    mb = MicroBatcher(run, max_batch=4, max_wait_s=0.0, max_queue_agents=8, cpus=target)
    mb.start()
    try:
        async def one() -> None:
            t = mb.admit(1)
            await mb.infer(t, np.zeros((1, 4, 4, 3), np.uint8), np.zeros((1, 3), np.float32))

        asyncio.run(one())
    finally:
        mb.stop()
    assert seen == [target]
    assert os.sched_getaffinity(0) == before  # the caller's thread is untouched


@pytest.mark.skipif(not hasattr(os, "sched_getaffinity") or len(allowed_cpus()) < 2, reason="needs Linux and 2 CPUs")
def test_app_pins_and_gives_the_thread_back(tmp_path: Path) -> None:
    """MMP_PIN_THREADS=on: predictions still work, the event loop runs on the first CPU, and closing restores it."""
    from service_helpers import AppClient, body, road_agent, write_fixture_model

    from service.api import create_app

    maps = tmp_path / "maps"
    maps.mkdir()
    shutil.copy(REPO / "maps" / "demo-pit.geojson", maps / "demo-pit.geojson")
    model = write_fixture_model(tmp_path / "fixture.onnx")
    before = os.sched_getaffinity(0)
    c = AppClient(create_app(Settings(model_path=model, maps_dir=maps, access_log=False, warmup_runs=1, pin_threads="on")))
    try:
        assert c._run(_affinity()) == {allowed_cpus()[0]}  # the event loop's thread
        r = c.post("/predict", body([road_agent("a", -250.0)]))
        assert r.status_code == 200, r.text
        c._run(c.client.aclose())
        c._run(c._lifespan.__aexit__(None, None, None))  # shutdown: the loop's thread is given its CPUs back
        assert c._run(_affinity()) == before
    finally:
        c.loop.call_soon_threadsafe(c.loop.stop)
        c._thread.join(10)
        c.loop.close()


async def _affinity() -> set[int]:
    return os.sched_getaffinity(0)
