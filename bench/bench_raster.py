"""Benchmark (not a test): site load time and per-agent raster time on a realistic site.

A generated ~3 km × 2 km site (thousands of polygon vertices) is written as GeoJSON and
loaded through the service's loader; then the median per-agent time of ``rasterize`` for the
``cpu96`` / ``cpu96v2`` / ``cpu96v3`` and ``paper`` / ``paperv2`` presets (hard and sub-pixel drawing; v3 adds the dead-reckoned anchor), single and batched (``rasterize_batch``), over agents placed
on road centrelines. Run: ``python bench/bench_raster.py [--agents 200]``.
"""

from __future__ import annotations

import argparse
import statistics
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from model_export.world.sites import generate_site, write_site_geojson  # noqa: E402
from service.history import resample  # noqa: E402
from service.maps import iter_polygons, load_site_map  # noqa: E402
from service.raster import get_preset, rasterize, rasterize_batch  # noqa: E402


def main() -> int:
    ap = argparse.ArgumentParser()
    ap.add_argument("--agents", type=int, default=200)
    ap.add_argument("--repeats", type=int, default=5)
    args = ap.parse_args()
    site = generate_site("bench-site", 4, size_m=(3000.0, 2000.0))
    with tempfile.TemporaryDirectory() as d:
        path = Path(d) / "bench-site.geojson"
        write_site_geojson(site, path)
        loads = []
        for _ in range(3):
            t0 = time.perf_counter()
            sm = load_site_map(path)
            loads.append(time.perf_counter() - t0)
    verts = sum(len(p.exterior.coords) + sum(len(r.coords) for r in p.interiors) for p in iter_polygons(sm.drivable))
    x0, y0, x1, y1 = sm.bounds_m
    print(f"site: {x1 - x0:.0f} m x {y1 - y0:.0f} m, {verts} polygon vertices, bitmap {sm.bitmap.mask.shape[1]}x"
          f"{sm.bitmap.mask.shape[0]} px at {sm.bitmap.pixel_size_m} m = {sm.bitmap.nbytes / 1e6:.1f} MB "
          f"({sm.bitmap.nbytes / 1e6 / ((x1 - x0) * (y1 - y0) / 1e6):.1f} MB/km² of bounding box)")
    print(f"site load (GeoJSON → SiteMap incl. bitmap): median {statistics.median(loads):.2f} s")
    rng = np.random.default_rng(0)
    edges = list(site.network.edges.values())
    hists = []
    for _ in range(args.agents):
        e = edges[int(rng.integers(len(edges)))]
        i = int(rng.integers(6, len(e.centerline_m)))
        p, q = e.centerline_m[i - 1], e.centerline_m[i]
        h = float(np.arctan2(q[1] - p[1], q[0] - p[0]))
        t = np.arange(6) * 0.5
        back = (2.5 - t) * 8.0
        hists.append(resample(t, q[0] - back * np.cos(h), q[1] - back * np.sin(h), np.full(6, h), np.full(6, 8.0)))
    sizes = [(9.0, 4.0)] * len(hists)
    for name in ("cpu96", "cpu96v2", "cpu96v3", "cpu128", "paper", "paperv2"):
        spec = get_preset(name)
        rasterize(sm, hists[0], sizes[0], spec)
        single = []
        for h in hists:
            t0 = time.perf_counter()
            rasterize(sm, h, (9.0, 4.0), spec)
            single.append(time.perf_counter() - t0)
        out = np.empty((len(hists), spec.size_px, spec.size_px, 3), dtype=np.uint8)
        batched = []
        for _ in range(args.repeats):
            t0 = time.perf_counter()
            rasterize_batch(sm, hists, sizes, spec, out=out)
            batched.append((time.perf_counter() - t0) / len(hists))
        print(f"{name:7s} ({spec.size_px} px @ {spec.pixel_size_m} m): single median {statistics.median(single) * 1e3:.3f} ms/agent, "
              f"batched median {statistics.median(batched) * 1e3:.3f} ms/agent")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
