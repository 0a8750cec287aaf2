"""Benchmark (not a test): loading a large site map, and how much a load stalls other threads.

Writes a synthetic GeoJSON site of about ``--vertices`` positions to a temp folder: one large
drivable ellipse with a wavy edge and wavy-edged holes (berm islands), a MultiPolygon of two
pads overlapping it, and wavy non_drivable blobs. Then:

* times :func:`service.maps.load_site_map` (median of ``--repeats``) and prints the stage split
  (read, JSON parse, validation, union/difference, bitmap, tiles) that the loader records in
  ``SiteMap.load_timings_s``;
* loads it once more in a background thread while two probe threads run: one sleeps 1 ms in a
  loop and records the oversleep (how long it waited for the GIL), one runs a small
  request-like job (a few numpy / shapely calls) every 5 ms and records its latency. Both are
  also measured with no load running, as the baseline.

Run: ``.venv/bin/python bench/bench_maps.py --vertices 1000000``.
"""

from __future__ import annotations

import argparse
import json
import statistics
import sys
import tempfile
import threading
import time
from pathlib import Path
from typing import Any

import numpy as np
import shapely

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from service.geometry import SiteProjection  # noqa: E402
from service.maps import iter_polygons, load_site_map  # noqa: E402

ORIGIN = (117.21, 28.94)


def wavy_ring(cx: float, cy: float, a: float, b: float, n: int, amp_m: float, verts_per_wave: int = 40,
              clockwise: bool = False) -> np.ndarray:
    """A closed (n + 1, 2) ring: an ellipse with semi-axes a, b whose radius wobbles by about ``amp_m``."""
    n = max(n, 8)
    t = np.linspace(0.0, 2.0 * np.pi, n, endpoint=False)
    if clockwise:
        t = -t
    waves = max(3, n // verts_per_wave)
    r = 1.0 + (amp_m / max(a, b)) * np.sin(waves * t)
    ring = np.stack([cx + a * np.cos(t) * r, cy + b * np.sin(t) * r], axis=1)
    return np.vstack([ring, ring[:1]])


def synthetic_site(vertices: int) -> tuple[list[tuple[str, list[list[np.ndarray]]]], int]:
    """[(class, [polygon = [exterior, *holes]])] in the site frame, and the vertex count."""
    a, b = 1500.0, 1000.0  # 3 km x 2 km
    n_ext = int(vertices * 0.40)
    # holes: a grid of small islands well inside the ellipse
    centres = [(x, y) for x in np.arange(-1200.0, 1201.0, 60.0) for y in np.arange(-750.0, 751.0, 60.0)
               if (x / (a - 150)) ** 2 + (y / (b - 150)) ** 2 < 1.0]
    n_holes = min(len(centres), 300)
    centres = centres[:: max(1, len(centres) // n_holes)][:n_holes]
    per_hole = max(8, int(vertices * 0.30) // n_holes)
    holes = [wavy_ring(x, y, 12.0, 8.0, per_hole, 0.3, clockwise=True) for x, y in centres]
    main = [wavy_ring(0.0, 0.0, a, b, n_ext, 0.3)] + holes
    # two pads overlapping the ellipse's east and west ends, as one MultiPolygon feature
    per_pad = max(8, int(vertices * 0.05) // 2)
    pads = [[wavy_ring(1480.0, 0.0, 120.0, 80.0, per_pad, 0.3)], [wavy_ring(-1480.0, 0.0, 120.0, 80.0, per_pad, 0.3)]]
    # non_drivable blobs on an offset grid (some overlap holes)
    blob_c = [(x, y) for x in np.arange(-1170.0, 1171.0, 90.0) for y in np.arange(-720.0, 721.0, 90.0)
              if (x / (a - 100)) ** 2 + (y / (b - 100)) ** 2 < 1.0][:200]
    per_blob = max(8, int(vertices * 0.25) // len(blob_c))
    blobs = [[wavy_ring(x, y, 6.0, 10.0, per_blob, 0.2)] for x, y in blob_c]
    feats: list[tuple[str, list[list[np.ndarray]]]] = [("drivable", [main]), ("drivable", pads)]
    feats += [("non_drivable", [blob]) for blob in blobs]
    count = sum(len(r) for _, polys in feats for poly in polys for r in poly)
    return feats, count


def write_geojson(path: Path, feats: list[tuple[str, list[list[np.ndarray]]]], altitude: bool) -> None:
    proj = SiteProjection(*ORIGIN)

    def ring_json(ring: np.ndarray) -> list[list[float]]:
        lon, lat = proj.to_wgs84(ring[:, 0], ring[:, 1])
        cols = [np.round(lon, 9), np.round(lat, 9)]
        if altitude:
            cols.append(np.round(300.0 + 0.01 * ring[:, 0], 2))
        return np.stack(cols, axis=1).tolist()

    features = []
    for cls, polys in feats:
        coords = [[ring_json(r) for r in poly] for poly in polys]
        geom: dict[str, Any] = (
            {"type": "Polygon", "coordinates": coords[0]} if len(coords) == 1
            else {"type": "MultiPolygon", "coordinates": coords}
        )
        features.append({"type": "Feature", "properties": {"class": cls}, "geometry": geom})
    doc = {
        "type": "FeatureCollection",
        "site": {"id": "bench-maps", "name": "bench-maps", "origin": {"lon": ORIGIN[0], "lat": ORIGIN[1]},
                 "drive_side": "right"},
        "features": features,
    }
    path.write_text(json.dumps(doc, separators=(",", ":")), encoding="utf-8")


class Probes:
    """Two threads: a 1 ms sleeper (records oversleep) and a small request-like job every 5 ms (records latency)."""

    def __init__(self) -> None:
        self.stop = threading.Event()
        self.oversleep_s: list[float] = []
        self.job_s: list[float] = []
        self._poly = shapely.Polygon(wavy_ring(0.0, 0.0, 50.0, 30.0, 200, 1.0))
        shapely.prepare(self._poly)
        self._xy = np.random.default_rng(0).uniform(-60.0, 60.0, size=(2, 64))
        self._threads = [threading.Thread(target=self._sleeper, daemon=True),
                         threading.Thread(target=self._job, daemon=True)]

    def _sleeper(self) -> None:
        while not self.stop.is_set():
            t0 = time.perf_counter()
            time.sleep(0.001)
            self.oversleep_s.append(time.perf_counter() - t0 - 0.001)

    def _job(self) -> None:
        while not self.stop.is_set():
            t0 = time.perf_counter()
            for _ in range(10):  # ten GIL hand-offs, as a request does between its C calls
                hit = shapely.intersects_xy(self._poly, self._xy[0], self._xy[1])
                float(np.sum(hit) + np.mean(self._xy))
            self.job_s.append(time.perf_counter() - t0)
            time.sleep(0.005)

    def __enter__(self) -> Probes:
        for t in self._threads:
            t.start()
        return self

    def __exit__(self, *exc: object) -> None:
        self.stop.set()
        for t in self._threads:
            t.join()


def _pct(xs: list[float], q: float) -> float:
    return float(np.percentile(np.asarray(xs), q)) if xs else float("nan")


def _report(label: str, p: Probes) -> None:
    over = np.asarray(p.oversleep_s)
    jobs = np.asarray(p.job_s)
    print(f"  {label}")
    print(f"    sleeper (1 ms sleeps, n={over.size}): oversleep p50 {_pct(p.oversleep_s, 50) * 1e3:.2f} ms, "
          f"p99 {_pct(p.oversleep_s, 99) * 1e3:.2f} ms, max {over.max(initial=0) * 1e3:.1f} ms; "
          f"{int(np.sum(over > 0.010))} waits > 10 ms, {over.sum():.2f} s waited in all")
    print(f"    job (10 GIL hand-offs, n={jobs.size}): p50 {_pct(p.job_s, 50) * 1e3:.2f} ms, "
          f"p99 {_pct(p.job_s, 99) * 1e3:.2f} ms, max {jobs.max(initial=0) * 1e3:.1f} ms; "
          f"{int(np.sum(jobs > 0.010))} jobs > 10 ms")


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--vertices", type=int, default=1_000_000, help="positions in the map (default %(default)s)")
    ap.add_argument("--repeats", type=int, default=3, help="timed loads (median reported; default %(default)s)")
    ap.add_argument("--altitude", action="store_true", help="write [lon, lat, alt] positions")
    ap.add_argument("--no-stall", action="store_true", help="skip the GIL stall measurement")
    args = ap.parse_args()

    feats, count = synthetic_site(args.vertices)
    with tempfile.TemporaryDirectory() as d:
        path = Path(d) / "bench-maps.geojson"
        t0 = time.perf_counter()
        write_geojson(path, feats, args.altitude)
        print(f"map: {count} positions in {len(feats)} features, {path.stat().st_size / 1e6:.1f} MB GeoJSON "
              f"(written in {time.perf_counter() - t0:.1f} s){' with altitude' if args.altitude else ''}")

        loads: list[float] = []
        stages: list[dict[str, float]] = []
        sm = None
        for _ in range(args.repeats):
            sm = None  # free the previous one first
            t0 = time.perf_counter()
            sm = load_site_map(path)
            loads.append(time.perf_counter() - t0)
            stages.append(dict(getattr(sm, "load_timings_s", {}) or {}))
        assert sm is not None
        verts = sum(len(p.exterior.coords) + sum(len(r.coords) for r in p.interiors) for p in iter_polygons(sm.drivable))
        print(f"drivable: {sm.drivable.area:.1f} m², {verts} vertices, {len(sm._tiles)} tiles, bitmap "
              f"{sm.bitmap.mask.shape[1]}x{sm.bitmap.mask.shape[0]} px, {int(np.count_nonzero(sm.bitmap.mask))} "
              f"drivable px, warnings {len(sm.warnings)}")
        print(f"load_site_map: median {statistics.median(loads):.2f} s  (runs: {', '.join(f'{t:.2f}' for t in loads)})")
        if stages[0]:
            keys = list(stages[0])
            split = "  ".join(f"{k} {statistics.median(s.get(k, 0.0) for s in stages):.2f}" for k in keys)
            print(f"  stages (median s): {split}")
        else:
            print("  stages: (this loader records no SiteMap.load_timings_s)")
        del sm

        if not args.no_stall:
            print("GIL stall (2 probe threads):")
            with Probes() as idle:
                time.sleep(2.0)
            _report("idle", idle)
            box: dict[str, Any] = {}

            def load() -> None:
                t = time.perf_counter()
                box["sm"] = load_site_map(path)
                box["s"] = time.perf_counter() - t

            with Probes() as busy:
                time.sleep(0.2)
                th = threading.Thread(target=load)
                th.start()
                th.join()
            _report(f"during load ({box['s']:.2f} s)", busy)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
