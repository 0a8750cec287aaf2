"""Write ``bench/requests/<site>.json``: real vehicle histories for the service benchmark (not a test).

    python bench/make_requests.py [--tracks data/default/tracks.parquet] [--site pit-000-001] [--agents 64]

The histories are cut from the generator's human driving on a **test-split** site that ships in
``maps/`` (so the file works on a fresh clone, where ``data/`` does not exist): each agent is one
track at a random time, its last 2.5 s at the track's own rate (10 Hz, 26 states), site frame,
times shifted to a Unix epoch. The benchmark then sends what a dispatch system would: vehicles
on their roads, most of their predicted modes on drivable ground. (Agents dropped at random
pixels with random headings, the benchmark's ``--agents random``, mostly point off the road.)
Deterministic for a given ``--seed``.

    python bench/make_requests.py --strip-derivatives bench/requests/pit-000-001.json

writes the same agents with accel and yaw rate left out of every state (``…-no-derivatives.json``), as a feed
without a CAN bus or IMU sends them: the service then derives both from speed and heading.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))

T0_UNIX_S = 1765600000.0
HISTORY_S = 2.5


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--tracks", type=Path, default=REPO / "data" / "default" / "tracks.parquet")
    ap.add_argument("--site", default="pit-000-001")
    ap.add_argument("--agents", type=int, default=64)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--out", type=Path, default=None)
    ap.add_argument("--strip-derivatives", type=Path, metavar="REQUESTS",
                    help="write this workload again without accel and yaw rate, and do nothing else")
    a = ap.parse_args()
    if a.strip_derivatives:
        return _strip_derivatives(a.strip_derivatives, a.out)
    from model_export.world.tracks_io import read_tracks

    if not (REPO / "maps" / f"{a.site}.geojson").is_file():
        print(f"error: maps/{a.site}.geojson does not exist: pick a site that ships in maps/", file=sys.stderr)
        return 2
    cols = read_tracks(a.tracks)
    sel = cols["site_id"] == a.site
    if not sel.any():
        print(f"error: no tracks of site {a.site!r} in {a.tracks}", file=sys.stderr)
        return 2
    c = {k: np.asarray(v)[sel] for k, v in cols.items()}
    rng = np.random.default_rng(a.seed)
    tracks = np.unique(c["track_id"])
    agents = []
    while len(agents) < a.agents:
        tid = tracks[rng.integers(len(tracks))]
        rows = np.flatnonzero(c["track_id"] == tid)
        t = c["t"][rows]
        ends = rows[t >= t[0] + HISTORY_S]
        if ends.size == 0:
            continue
        end = ends[rng.integers(ends.size)]
        keep = rows[(c["t"][rows] > c["t"][end] - HISTORY_S - 1e-6) & (rows <= end)]
        hist = []
        for i in keep:
            state = {"t": round(T0_UNIX_S + float(c["t"][i]), 3), "x": round(float(c["x"][i]), 3),
                     "y": round(float(c["y"][i]), 3), "heading": round(float(c["heading"][i]), 5),
                     "speed": round(float(c["speed"][i]), 3)}
            for k, nd in (("accel", 3), ("yaw_rate", 5)):  # optional: left out where the track has none (NaN)
                if np.isfinite(c[k][i]):
                    state[k] = round(float(c[k][i]), nd)
            hist.append(state)
        agents.append({"agent_id": f"{c['vehicle_type'][end]}-{int(tid)}-{len(agents)}",
                       "vehicle_type": str(c["vehicle_type"][end]), "length_m": round(float(c["length"][end]), 2),
                       "width_m": round(float(c["width"][end]), 2), "history": hist})
    out = a.out or REPO / "bench" / "requests" / f"{a.site}.json"
    out.parent.mkdir(parents=True, exist_ok=True)
    doc = {"site_id": a.site, "frame": "local", "source": f"{a.tracks.name} (generator, test split), seed {a.seed}",
           "agents": agents}
    out.write_text(json.dumps(doc, separators=(",", ":")) + "\n")
    print(f"wrote {out} ({len(agents)} agents, {out.stat().st_size / 1024:.0f} KiB)")
    return 0


def _strip_derivatives(src: Path, out: Path | None) -> int:
    doc = json.loads(src.read_text())
    for agent in doc["agents"]:
        for state in agent["history"]:
            state.pop("accel", None)
            state.pop("yaw_rate", None)
    doc["source"] = f"{src.name} with accel and yaw rate left out"
    out = out or src.with_name(f"{src.stem}-no-derivatives.json")
    out.write_text(json.dumps(doc, separators=(",", ":")) + "\n")
    print(f"wrote {out} ({len(doc['agents'])} agents, {out.stat().st_size / 1024:.0f} KiB)")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
