"""Cost of live accuracy (service/accuracy.py), measured on its own (not a test).

    python bench/bench_accuracy.py [--n 3000]

1. What the request path pays: one ``AccuracyTracker.submit`` (building the job and a queue put) for a 1-agent and a
   32-agent answer of the shipped model's shape (5 modes x 12 steps).
2. What the tracker's thread pays per job (off the response path, but sharing the interpreter): ``process`` for the
   same answers, agents polled every 0.5 s so every job merges observations, keeps a prediction every 2 s and scores
   one that is due (every 4th job: the p50 is a job without scoring, the mean counts both).
3. Memory per agent held (tracemalloc).
The end-to-end check is ``bench/bench_service.py`` run with and without ``--server-env MMP_ACCURACY_ENABLED=false``.
"""

from __future__ import annotations

import argparse
import statistics
import sys
import time
import tracemalloc
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))

import numpy as np  # noqa: E402

from service.accuracy import AccuracyConfig, AccuracyTracker, Job, PredictionBatch  # noqa: E402
from service.maps import load_site_map  # noqa: E402
from service.metrics import ServiceMetrics  # noqa: E402


def job(site: object, n: int, t0: float) -> Job:
    obs_t = t0 - 0.5 * np.arange(6)[::-1]
    observed = [(obs_t, 4.0 * obs_t + 10 * i, np.zeros(6)) for i in range(n)]
    fut = t0 + 0.5 * np.arange(1, 13)
    paths = np.zeros((n, 5, 12, 2))
    paths[..., 0] = 4.0 * fut[None, None, :] + 10 * np.arange(n)[:, None, None] + np.arange(5)[None, :, None]
    probs = np.tile([0.4, 0.2, 0.2, 0.1, 0.1], (n, 1))
    return Job(site, [f"a{i}" for i in range(n)], ["pickup"] * n, observed,  # type: ignore[arg-type]
               [PredictionBatch("active", "sha", np.full(n, t0), 0.5, paths, probs)])


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--n", type=int, default=3000)
    args = ap.parse_args()
    site = load_site_map(REPO / "maps" / "pit-000-001.geojson")
    for n in (1, 32):
        tracker = AccuracyTracker(AccuracyConfig(queue_max=10**9), ServiceMetrics(), start=False)
        tracker.set_offline("sha", {"minADE_m": 1.0})
        jobs = [job(site, n, 1000.0 + 0.5 * k) for k in range(args.n)]
        t_submit = []
        for j in jobs:
            t0 = time.perf_counter()
            tracker.submit(j)
            t_submit.append(time.perf_counter() - t0)
        t_process = []
        for j in jobs:
            t0 = time.perf_counter()
            tracker.process(j)
            t_process.append(time.perf_counter() - t0)
        scored = tracker.snapshot({"active": "sha"}, [site.site_id])["sites"][0]["scored_predictions"]
        mean_us = statistics.fmean(t_process) * 1e6  # every 4th job also scores a due prediction: the mean counts it
        print(f"{n:2d}-agent answers: request path (submit) p50 {statistics.median(t_submit) * 1e6:6.1f} us; "
              f"tracker thread (process) p50 {statistics.median(t_process) * 1e6:7.1f} us "
              f"({statistics.median(t_process) * 1e6 / n:5.1f} us per agent), mean {mean_us:7.1f} us "
              f"({mean_us / n:5.1f} us per agent); {scored} predictions scored")
    tracker = AccuracyTracker(AccuracyConfig(), ServiceMetrics(), start=False)
    tracemalloc.start()
    base = tracemalloc.get_traced_memory()[0]
    for k in range(16):
        tracker.process(job(site, 1000, 1000.0 + 0.5 * k))
    held = tracemalloc.get_traced_memory()[0] - base
    tracemalloc.stop()
    print(f"memory: {held / 1000:.0f} B per agent held (reported {tracker.nbytes / 1000:.0f}); the default 5000 agents: "
          f"{5000 * held / 1000 / 1e6:.0f} MB")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
