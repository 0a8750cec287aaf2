"""``python -m model_export.generate``: build a synthetic open-pit dataset in the documented formats.

Writes, under ``--out DIR``:

* ``DIR/maps/<site_id>.geojson`` — each site in the map contract (docs/design.md §Map contract), and a PNG
  of it under ``DIR/sites/``;
* ``DIR/tracks.parquet`` (``.csv`` with ``--csv`` or without pyarrow) — the tracks format,
  10 Hz, GNSS-like noise — exactly what a mine's own logs would look like;
* ``DIR/samples/<preset>/`` — samples cut from those tracks *read back through the public
  reader*, split by site, rasters pre-rendered (see :mod:`model_export.data.dataset`);
* ``DIR/manifest.json`` — counts per split, per vehicle class, per manoeuvre, content hash;
* ``DIR/report/`` — the generator's report (:mod:`model_export.world.report`) unless ``--no-report``.

``--sites 30`` (default) gives order 50 000 samples; ``--small`` builds a tiny version in seconds.
"""

from __future__ import annotations

import argparse
import json
import os
import time
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np

from model_export.data.dataset import ExtractConfig, build_samples, content_hash
from model_export.data.feeds import FeedMix
from service.raster import DEFAULT_PRESET

DEFAULT_SITES = 300
DEFAULT_DURATION_S = 40.0
DEFAULT_DEGRADED_SHARE = 0.3  # the share of histories degraded as fleet feeds send them (model_export/data/feeds.py)
GENERATOR_VERSION = "5"  # 3: sub-pixel rasters (cpu96v2), windowed derivatives, 30 % degraded feeds; 4: plans without cusps, no orbiting a point out of reach; 5: pickups pass straight-through junctions without stops, yields or moods


def site_ids(n: int, seed: int) -> list[tuple[str, int]]:
    """(site_id, site_seed) for ``n`` sites derived from ``seed``."""
    ss = np.random.SeedSequence(seed)
    seeds = [int(s.generate_state(1)[0]) for s in ss.spawn(n)]
    return [(f"pit-{seed:03d}-{i:03d}", s) for i, s in enumerate(seeds)]


def site_job(sid: str, sseed: int, duration_s: float, n_vehicles: int, site_size_m: tuple[float, float] | None,
             maps_dir: Path, png_dir: Path) -> tuple[Any, dict[str, np.ndarray]]:
    """One site, start to end: layout (retrying derived seeds), its map and picture, its simulated tracks.

    A pure function of its arguments (the site's seed comes from ``(seed, site index)`` via :func:`site_ids`),
    so sites can be fanned out to processes here, or to a Ray task or a Kubernetes Job array per site.
    """
    from model_export.world.driving import simulate_site
    from model_export.world.export import write_site_geojson
    from model_export.world.generator import generate_site
    from model_export.world.render import render_site_png

    site = None
    for attempt in range(5):  # the odd seed yields no valid layout: derive the next one, deterministically
        try:
            site = generate_site(sid, sseed + attempt, size_m=site_size_m) if site_size_m else generate_site(sid, sseed + attempt)
            break
        except RuntimeError:
            continue
    if site is None:
        raise RuntimeError(f"{sid}: no valid site layout from seeds {sseed}..{sseed + 4}")
    sseed += attempt
    write_site_geojson(site, maps_dir / f"{sid}.geojson")
    render_site_png(site, png_dir / f"{sid}.png")
    return site, simulate_site(site, seed=sseed, duration_s=duration_s, n_vehicles=n_vehicles)


def generate(
    out: Path,
    *,
    n_sites: int = DEFAULT_SITES,
    seed: int = 0,
    duration_s: float = DEFAULT_DURATION_S,
    n_vehicles: int = 10,
    preset: str = DEFAULT_PRESET,
    csv: bool = False,
    report: bool = True,
    site_size_m: tuple[float, float] | None = None,
    progress: bool = True,
    degraded_share: float = DEFAULT_DEGRADED_SHARE,
    workers: int = 1,
    reference_maps: list[Path] | None = None,
) -> dict[str, Any]:
    """Build the whole dataset; returns the manifest."""
    from tqdm import tqdm

    from model_export.world.tracks_io import read_tracks, write_tracks

    t_start = time.perf_counter()
    out.mkdir(parents=True, exist_ok=True)
    maps_dir = out / "maps"
    maps_dir.mkdir(exist_ok=True)
    png_dir = out / "sites"
    png_dir.mkdir(exist_ok=True)
    jobs = [(sid, sseed, duration_s, n_vehicles, site_size_m, maps_dir, png_dir) for sid, sseed in site_ids(n_sites, seed)]
    parts: list[dict[str, np.ndarray]] = []
    sites = []
    if workers <= 1:
        done = (site_job(*j) for j in jobs)
        for site, cols in tqdm(done, total=len(jobs), desc="sites + driving", unit="site", disable=not progress):
            sites.append(site)
            parts.append(cols)
    else:
        import multiprocessing
        from concurrent.futures import ProcessPoolExecutor

        # spawn: no state shared with the parent; each site is a pure function of (seed, site index) either way
        with ProcessPoolExecutor(workers, mp_context=multiprocessing.get_context("spawn")) as pool:
            results = pool.map(site_job, *zip(*jobs))  # in site order, whatever finishes first
            for site, cols in tqdm(results, total=len(jobs), desc=f"sites + driving ({workers} workers)", unit="site",
                                   disable=not progress):
                sites.append(site)
                parts.append(cols)
    keys = list(parts[0])
    tracks = {k: np.concatenate([p[k] for p in parts]) for k in keys}
    tracks_path = out / ("tracks.csv" if csv else "tracks.parquet")
    if not csv:
        try:
            import pyarrow  # noqa: F401
        except ImportError:
            tracks_path = out / "tracks.csv"
    write_tracks(tracks, tracks_path)
    t_sim = time.perf_counter() - t_start
    # Read back through the public reader, exactly as a mine's own logs would enter training.
    from service.maps import load_maps_dir

    loaded = load_maps_dir(maps_dir)
    cols_read = read_tracks(tracks_path, projections={k: v.projection for k, v in loaded.items()})
    map_files = sorted(maps_dir.glob("*.geojson"))
    extra: dict[str, Any] = {"generator": GENERATOR_VERSION, "seed": seed}
    if degraded_share:
        extra["degraded_share"] = degraded_share
    dataset_hash = content_hash([tracks_path, *map_files], extra)
    meta = build_samples(cols_read, maps_dir, out / "samples", preset=preset, seed=seed,
                         cfg=ExtractConfig(feeds=FeedMix(share=degraded_share), feed_seed=seed),
                         dataset_hash=dataset_hash, progress=progress)
    manifest = {
        "generator_version": GENERATOR_VERSION,
        "seed": seed,
        "n_sites": n_sites,
        "duration_s": duration_s,
        "vehicles_per_site": n_vehicles,
        "tracks_file": tracks_path.name,
        "track_rows": int(len(tracks["t"])),
        "tracks": int(len({(s, t) for s, t in zip(tracks["site_id"], tracks["track_id"])})),
        "content_hash": dataset_hash,
        "splits": meta["sites"],
        "counts": meta["counts"],
        "skipped": meta["skipped"],
        "samples": {preset: f"samples/{preset}"},
        "build_seconds": {"sites_and_driving": round(t_sim, 1), "total": round(time.perf_counter() - t_start, 1)},
    }
    (out / "manifest.json").write_text(json.dumps(manifest, indent=2))
    if report:
        from model_export.world.report import write_report

        write_report(out, sites, tracks, manifest, progress=progress, reference_maps=reference_maps)
        manifest["build_seconds"]["total"] = round(time.perf_counter() - t_start, 1)
        (out / "manifest.json").write_text(json.dumps(manifest, indent=2))
    return manifest


def main(argv: Sequence[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="python -m model_export.generate", description=__doc__.split("\n")[0])
    ap.add_argument("--out", required=True, type=Path, help="output folder")
    ap.add_argument("--sites", type=int, default=DEFAULT_SITES, help="number of sites (default %(default)s)")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--duration-s", type=float, default=DEFAULT_DURATION_S, help="simulated seconds per site")
    ap.add_argument("--vehicles", type=int, default=10, help="vehicles per site")
    ap.add_argument("--preset", default=DEFAULT_PRESET, help="raster preset to pre-render")
    ap.add_argument("--csv", action="store_true", help="write tracks as CSV instead of Parquet")
    ap.add_argument("--no-report", action="store_true")
    ap.add_argument("--workers", type=int, default=max(1, min(4, os.cpu_count() or 1)),
                    help="processes for the per-site work (same result for any count; default: the cores, at most 4)")
    ap.add_argument("--reference-map", type=Path, action="append", default=[],
                    help="a real map (the map contract) to compare the generated geometry with in the report")
    ap.add_argument("--degraded-share", type=float, default=DEFAULT_DEGRADED_SHARE,
                    help="share of sample histories degraded as a fleet feed sends them (model_export/data/feeds.py)")
    ap.add_argument("--small", action="store_true", help="tiny dataset for tests: 3 small sites, 60 s, 4 vehicles")
    args = ap.parse_args(argv)
    kw: dict[str, Any] = {}
    if args.small:
        args.sites, args.duration_s, args.vehicles = 3, 60.0, 4
        kw["site_size_m"] = (900.0, 750.0)
    m = generate(args.out, n_sites=args.sites, seed=args.seed, duration_s=args.duration_s, n_vehicles=args.vehicles,
                 preset=args.preset, csv=args.csv, report=not args.no_report, degraded_share=args.degraded_share, workers=args.workers,
                 reference_maps=args.reference_map, **kw)
    print(json.dumps({"counts": m["counts"], "build_seconds": m["build_seconds"], "content_hash": m["content_hash"]}, indent=2))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
