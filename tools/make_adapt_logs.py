"""Logs of a fleet for the adaptation budget (``reports/adapt.md``): two hours from 20 vehicles on one site map.

100 trips are simulated on the map (:func:`model_export.data.realgeom.simulate_maps`, 7 200 s) and chained into
20 vehicles: each vehicle drives trips of one vehicle type one after another, at least 10 s apart (a gap in its
log); the 20 vehicles with the most driving are kept. Written in the tracks format as a mine would send it:
Parquet, lon/lat, UTC epoch times from 2026-12-15 06:00, string vehicle ids. Run::

    python tools/make_adapt_logs.py MAPS_DIR OUT.parquet [--vehicles 20] [--hours 2] [--trips 100] [--seed 1]
"""

from __future__ import annotations

import argparse
import sys
from collections.abc import Sequence
from pathlib import Path

import numpy as np
import numpy.typing as npt

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
from model_export.data.realgeom import simulate_maps  # noqa: E402
from model_export.world.tracks_io import write_tracks  # noqa: E402
from service.maps import load_maps_dir  # noqa: E402

T0_UTC = 1797314400.0  # 2026-12-15T06:00:00Z
MIN_GAP_S = 10.0


def main(argv: Sequence[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("maps", type=Path, help="folder with one site map")
    ap.add_argument("out", type=Path, help="tracks file to write (.parquet or .csv)")
    ap.add_argument("--vehicles", type=int, default=20)
    ap.add_argument("--hours", type=float, default=2.0)
    ap.add_argument("--trips", type=int, default=100, help="simulated trips to chain into the vehicles")
    ap.add_argument("--seed", type=int, default=1)
    a = ap.parse_args(argv)
    sites = load_maps_dir(a.maps)
    if len(sites) != 1:
        raise SystemExit(f"{a.maps}: one site map expected, found {len(sites)}")
    cols, _ = simulate_maps(sites, duration_s=a.hours * 3600.0, n_vehicles=a.trips, seed=a.seed)
    t = cols["t"]
    trips = [np.flatnonzero(cols["track_id"] == k) for k in np.unique(cols["track_id"])]
    lanes: dict[str, list[list[npt.NDArray[np.int64]]]] = {}
    for rows in sorted(trips, key=lambda r: float(t[r[0]])):
        same_type = lanes.setdefault(str(cols["vehicle_type"][rows[0]]), [])
        lane = next((ln for ln in same_type if t[ln[-1][-1]] + MIN_GAP_S <= t[rows[0]]), None)
        if lane is None:
            same_type.append([rows])
        else:
            lane.append(rows)

    def driving_s(lane: list[npt.NDArray[np.int64]]) -> float:
        return float(sum(t[r[-1]] - t[r[0]] for r in lane))

    keep = sorted((ln for v in lanes.values() for ln in v), key=driving_s, reverse=True)[:a.vehicles]
    rows = np.concatenate([np.concatenate(ln) for ln in keep])
    vid = np.concatenate([np.full(sum(len(r) for r in ln), f"veh-{i:02d}") for i, ln in enumerate(keep)])
    proj = next(iter(sites.values())).projection
    x, y = cols["x"][rows], cols["y"][rows]
    lon, lat = proj.to_wgs84(x, y)
    x1, y1 = proj.to_site(lon + 1e-5, lat)
    convergence = np.arctan2(y1 - y, x1 - x)  # the reader turns a lon/lat heading by it into the site frame
    heading = cols["heading"][rows] - convergence
    logs = {"site_id": cols["site_id"][rows], "track_id": vid, "t": T0_UTC + t[rows], "lon": lon, "lat": lat,
            "heading": np.arctan2(np.sin(heading), np.cos(heading)),
            **{k: cols[k][rows] for k in ("speed", "accel", "yaw_rate", "length", "width", "vehicle_type")}}
    write_tracks(logs, a.out)
    hours = sum(driving_s(ln) for ln in keep) / 3600.0
    print(f"{a.out}: {len(rows)} rows, {len(keep)} vehicles, {hours:.1f} vehicle-hours of driving, "
          f"{(logs['t'].max() - logs['t'].min()) / 3600:.2f} h span")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
