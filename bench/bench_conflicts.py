"""Benchmark of the conflict computation (service/conflicts.py) for a 100-vehicle site (not a test).

    python bench/bench_conflicts.py [--vehicles 100] [--repeats 50]

Vehicles stand on random drivable points of a shipped site map (``maps/pit-000-001.geojson``) with random headings
and speeds, five modes each (straight, gentle and sharp turns both ways, 12 steps of 0.5 s, as the shipped model
answers), boxes by vehicle type. Two layouts: ``site``, spread over the whole site as a fleet is; ``crowded``, all of
them inside a 600 m square (a busy pit floor: many pairs near each other). Prints the median and p95 time of
one ``find_conflicts`` call and the pairs found; the target is ≤ 20 ms for 100 vehicles.
"""

from __future__ import annotations

import argparse
import statistics
import sys
import time
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))

import numpy as np  # noqa: E402

from service.conflicts import find_conflicts  # noqa: E402
from service.maps import load_site_map  # noqa: E402

SIZES = np.array([(5.2, 2.0), (9.0, 4.0), (13.4, 6.7)])


def scene(site: object, n: int, box_m: float | None, rng: np.random.Generator) -> tuple[np.ndarray, ...]:
    x0, y0, x1, y1 = site.bounds_m  # type: ignore[attr-defined]
    if box_m is not None:
        cx, cy = (x0 + x1) / 2, (y0 + y1) / 2
        x0, x1, y0, y1 = cx - box_m / 2, cx + box_m / 2, cy - box_m / 2, cy + box_m / 2
    pts: list[tuple[float, float]] = []
    while len(pts) < n:
        cand = rng.uniform((x0, y0), (x1, y1), (4 * n, 2))
        ok = site.contains_xy(cand[:, 0], cand[:, 1])  # type: ignore[attr-defined]
        pts.extend(map(tuple, cand[ok][: n - len(pts)]))
    xy = np.array(pts)
    heading = rng.uniform(-np.pi, np.pi, n)
    speed = rng.uniform(0.0, 12.0, n)
    t = 0.5 * np.arange(1, 13)
    yaw = np.array([0.0, 0.04, -0.04, 0.12, -0.12])  # rad/s per mode
    ang = heading[:, None, None] + yaw[None, :, None] * t[None, None, :]
    step = speed[:, None, None] * 0.5
    paths = xy[:, None, None, :] + np.cumsum(np.stack([step * np.cos(ang), step * np.sin(ang)], -1), axis=2)
    probs = np.tile(np.array([0.4, 0.2, 0.2, 0.1, 0.1]), (n, 1))
    poses = np.column_stack([xy, heading])
    sizes = SIZES[rng.integers(0, 3, n)]
    return paths, probs, poses, sizes, np.full(n, 1000.0) - rng.uniform(0, 0.9, n)


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--vehicles", type=int, default=100)
    ap.add_argument("--repeats", type=int, default=50)
    ap.add_argument("--map", type=Path, default=REPO / "maps" / "pit-000-001.geojson")
    args = ap.parse_args()
    site = load_site_map(args.map)
    rng = np.random.default_rng(0)
    print(f"{args.vehicles} vehicles, 5 modes x 12 steps, safety distance 5 m, map {args.map.name}, "
          f"median of {args.repeats} scenes")
    worst = 0.0
    for layout, box in (("site", None), ("crowded", 600.0)):
        times, pairs = [], []
        for _ in range(args.repeats):
            sc = scene(site, args.vehicles, box, rng)
            t0 = time.perf_counter()
            found = find_conflicts(*sc, step_s=0.5, safety_m=5.0)
            times.append(time.perf_counter() - t0)
            pairs.append(len(found))
        med = statistics.median(times) * 1e3
        p95 = sorted(times)[int(0.95 * (len(times) - 1))] * 1e3
        worst = max(worst, med)
        print(f"{layout:8s} median {med:6.2f} ms  p95 {p95:6.2f} ms  conflicting pairs per scene: median "
              f"{statistics.median(pairs):.0f}")
    print(f"target: <= 20 ms for {args.vehicles} vehicles (median, worst layout): {'met' if worst <= 20 else 'NOT met'}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
