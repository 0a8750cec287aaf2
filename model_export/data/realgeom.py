"""``python -m model_export.data.realgeom``: a real-geometry evaluation set — simulated driving on real mine maps.

The generated test split measures the model on the generator's own geometry. This set measures transfer to real
geometry: the maps are real (a drone-survey mask converted with ``python -m model_export.mapimport mask``), the
road network is read from them (:mod:`model_export.world.from_map`), and the generator's drivers drive on it. It
is never used for training: every site goes to the ``test`` split, so ``python -m model_export.evaluation.evaluate --data
OUT`` reports on it directly.

    python -m model_export.mapimport mask ../shared/real-maps/jiangtong-drivable-mask.png --out /tmp/jt \\
        --site-id jiangtong --pixel-size-m 0.15 --corner=-2269.8,1103.025 --crs local --origin 117.70,29.00
    python -m model_export.data.realgeom --maps /tmp/jt --out data/real-jiangtong --duration-s 900 --vehicles 24
    python -m model_export.evaluation.evaluate --data data/real-jiangtong --model mtp_m5=models/default.onnx --out reports/real-jiangtong

Writes ``OUT/maps/`` (copies of the maps), ``OUT/tracks.parquet``, ``OUT/samples/<preset>/`` (all in ``test``),
``OUT/networks/<site_id>.png`` (the road network read from each map, with the tracks) and ``OUT/manifest.json``.
A real mask without a redistribution licence must stay out of the repository: write OUT outside it or under
``data/`` (ignored by git).

The same driving on the generated world's own maps is training and validation data (``--split train`` / ``val``,
``--sites-of data/default:train`` to keep the world's split by site): a model that has only seen the networks the
generator designed is weak on networks read from a map (``docs/world.md`` § Read-network driving).
"""

from __future__ import annotations

import argparse
import json
import shutil
import sys
import time
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import cv2
import numpy as np

from model_export.data.dataset import ExtractConfig, build_samples, content_hash
from service.maps import SiteMap, load_maps_dir, render_bitmap
from service.raster import DEFAULT_PRESET

VERSION = "1"


def render_network_png(site: Any, tracks: dict[str, np.ndarray] | None, path: Path, px_m: float = 2.0) -> None:
    """The drivable area (grey), the network's centre lines (blue), nodes by kind, and tracks (red)."""
    net = site.network
    bm = render_bitmap(net.drivable, px_m, margin_m=10.0)
    img = cv2.cvtColor(bm.mask // 2, cv2.COLOR_GRAY2BGR)

    def px(xy: np.ndarray) -> np.ndarray:
        return np.stack([(xy[:, 0] - bm.x0_m) / px_m, (bm.y_top_m - xy[:, 1]) / px_m], axis=1).astype(np.int32)

    for e in net.edges.values():
        cv2.polylines(img, [px(e.centerline_m)], False, (255, 160, 0), 1, cv2.LINE_AA)
    if tracks is not None:
        for tid in np.unique(tracks["track_id"]):
            m = tracks["track_id"] == tid
            cv2.polylines(img, [px(np.stack([tracks["x"][m], tracks["y"][m]], axis=1))], False, (0, 0, 255), 1)
    colour = {"junction": (0, 200, 255), "road_end": (160, 160, 160), "load_pad": (0, 255, 0),
              "dump_pad": (0, 0, 255), "crusher": (0, 0, 200), "pit_exit": (255, 0, 255), "roundabout": (255, 255, 0)}
    for n in net.nodes.values():
        cv2.circle(img, tuple(int(v) for v in px(np.array([n.xy_m]))[0]), 4, colour[n.kind], -1)
    path.parent.mkdir(parents=True, exist_ok=True)
    cv2.imwrite(str(path), img)


def simulate_maps(sites: dict[str, SiteMap], *, duration_s: float, n_vehicles: int, seed: int = 0,
                  progress: bool = True, networks_dir: Path | None = None
                  ) -> tuple[dict[str, np.ndarray], dict[str, Any]]:
    """Driving on any map: the road network read from each site map (:func:`model_export.world.from_map.site_from_map`)
    and the generator's drivers on it (:func:`model_export.world.driving.simulate_site`), ``duration_s`` seconds
    with ``n_vehicles`` per site; the k-th site (sorted by id) is seeded ``seed + k``. Returns (the tracks
    columns of every site, site id → :func:`~model_export.world.from_map.network_summary`); with
    ``networks_dir``, a picture of each network and its tracks goes there (``<site_id>.png``)."""
    from tqdm import tqdm

    from model_export.world.driving import simulate_site
    from model_export.world.from_map import network_summary, site_from_map

    parts, networks = [], {}
    for k, (sid, sm) in enumerate(tqdm(sorted(sites.items()), desc="networks + driving", unit="site",
                                       disable=not progress)):
        site = site_from_map(sm, seed=seed + k)
        networks[sid] = network_summary(site.network)
        cols = simulate_site(site, seed=seed + k, duration_s=duration_s, n_vehicles=n_vehicles)
        if networks_dir is not None:
            render_network_png(site, cols, networks_dir / f"{sid}.png")
        parts.append(cols)
    tracks = {key: np.concatenate([p[key] for p in parts]) for key in parts[0]}
    return tracks, networks


def build(maps: Path, out: Path, *, duration_s: float = 900.0, n_vehicles: int = 24, seed: int = 0,
          preset: str = DEFAULT_PRESET, progress: bool = True, degraded_share: float | None = None,
          split: str = "test", site_ids: Sequence[str] | None = None) -> dict[str, Any]:
    """Simulate driving on every map of ``maps`` and cut a sample set wholly in ``split``; returns the manifest.

    ``split`` is "test" for an evaluation set; "train" builds training data from maps the evaluation never sees
    (the generated world's own training sites driven on the networks read from their maps: ``docs/world.md``).

    ``degraded_share`` (default: the generator's, so the set is fed like the generated test split) of the
    histories are degraded as fleet feeds send them (:mod:`model_export.data.feeds`)."""
    from model_export.data.feeds import FeedMix
    from model_export.generate import DEFAULT_DEGRADED_SHARE
    from model_export.world.tracks_io import read_tracks, write_tracks

    t0 = time.perf_counter()
    sites = load_maps_dir(maps)
    if site_ids is not None:
        missing = sorted(set(site_ids) - set(sites))
        if missing:
            raise ValueError(f"{maps}: no map for sites {missing[:5]}{' …' if len(missing) > 5 else ''}")
        sites = {k: sites[k] for k in sorted(set(site_ids))}
    if not sites:
        raise ValueError(f"{maps}: no site maps to drive on")
    maps_out = out / "maps"
    maps_out.mkdir(parents=True, exist_ok=True)
    for sid, sm in sites.items():
        shutil.copyfile(sm.source, maps_out / f"{sid}.geojson")
    tracks, networks = simulate_maps(sites, duration_s=duration_s, n_vehicles=n_vehicles, seed=seed, progress=progress,
                                     networks_dir=out / "networks")
    tracks_path = out / "tracks.parquet"
    write_tracks(tracks, tracks_path)
    loaded = load_maps_dir(maps_out)
    cols_read = read_tracks(tracks_path, projections={k: v.projection for k, v in loaded.items()})
    files = sorted(maps_out.glob("*.geojson"))
    dataset_hash = content_hash([tracks_path, *files], {"realgeom": VERSION, "seed": seed})
    share = DEFAULT_DEGRADED_SHARE if degraded_share is None else degraded_share
    meta = build_samples(cols_read, maps_out, out / "samples", preset=preset, seed=seed,
                         cfg=ExtractConfig(feeds=FeedMix(share=share), feed_seed=seed),
                         dataset_hash=dataset_hash, progress=progress, all_in=split)
    kind = "real-geometry evaluation set" if split == "test" else f"read-network driving, {split} split"
    manifest = {"kind": kind, "version": VERSION, "split": split, "seed": seed, "duration_s": duration_s,
                "vehicles_per_site": n_vehicles, "degraded_share": share, "sites": sorted(sites), "networks": networks,
                "track_rows": int(len(tracks["t"])), "content_hash": dataset_hash, "counts": meta["counts"],
                "samples": {preset: f"samples/{preset}"}, "build_seconds": round(time.perf_counter() - t0, 1)}
    (out / "manifest.json").write_text(json.dumps(manifest, indent=2))
    return manifest


def sites_of(spec: str, preset: str = DEFAULT_PRESET, every: int = 1, start: int = 0) -> list[str]:
    """``DATA:SPLIT`` → the site ids a generated dataset put in that split (its ``samples/<preset>/meta.json``),
    in its order; every ``every``-th of them from the ``start``-th (0-based, below ``every``)."""
    if every < 1 or not 0 <= start < every:
        raise ValueError(f"--every {every} --start {start}: needs every >= 1 and 0 <= start < every")
    data, sep, split = spec.rpartition(":")
    if not sep or not data or split not in ("train", "val", "test"):
        raise ValueError(f"--sites-of {spec!r}: expected DATA:SPLIT with SPLIT train, val or test")
    meta_path = Path(data) / "samples" / preset / "meta.json"
    if not meta_path.is_file():
        raise ValueError(f"--sites-of {spec!r}: {meta_path} does not exist")
    return list(json.loads(meta_path.read_text())["sites"][split])[start::every]


def main(argv: Sequence[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="python -m model_export.data.realgeom", description=__doc__,
                                 formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--maps", required=True, type=Path, help="folder of real site maps (the map contract)")
    ap.add_argument("--out", required=True, type=Path)
    ap.add_argument("--duration-s", type=float, default=900.0, help="simulated seconds per site")
    ap.add_argument("--vehicles", type=int, default=24, help="vehicles per site")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--preset", default=DEFAULT_PRESET)
    ap.add_argument("--degraded-share", type=float, default=None,
                    help="share of histories degraded as fleet feeds send them (default: the generator's)")
    ap.add_argument("--split", choices=("test", "train", "val"), default="test",
                    help="the split every sample goes to: test (an evaluation set, the default), train (extra "
                         "training data: python -m model_export.training.train --extra-train) or val (extra "
                         "validation data: python -m model_export.training.calibrate --extra-val, evaluate --split val)")
    ap.add_argument("--sites-of", default=None, metavar="DATA:SPLIT",
                    help="drive only on the sites a generated dataset put in one split, e.g. data/default:train "
                         "(read from DATA/samples/<preset>/meta.json; --maps is then usually DATA/maps)")
    ap.add_argument("--every", type=int, default=1, help="with --sites-of: every N-th of those sites (default all)")
    ap.add_argument("--start", type=int, default=0,
                    help="with --every: the first of those sites taken (0-based; --every 2 --start 1 is the other half)")
    args = ap.parse_args(argv)
    site_ids = None
    try:
        if args.sites_of is not None:  # sites_of checks --every and --start
            site_ids = sites_of(args.sites_of, args.preset, args.every, args.start)
        elif args.every != 1:
            raise ValueError(f"--every {args.every}: needs --sites-of and a value of at least 1")
        elif args.start != 0:
            raise ValueError(f"--start {args.start}: needs --sites-of and --every")
        m = build(args.maps, args.out, duration_s=args.duration_s, n_vehicles=args.vehicles, seed=args.seed,
                  preset=args.preset, degraded_share=args.degraded_share, split=args.split, site_ids=site_ids)
    except ValueError as e:
        print(f"error: {e}", file=sys.stderr)
        return 2
    print(json.dumps({k: m[k] for k in ("sites", "networks", "counts", "build_seconds")}, indent=2))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
