"""Build the hand-made sample site ``maps/demo-pit.geojson``.

A few hundred metres of haul road (site frame, metres): a meandering east-west two-lane road,
a T-junction with a single-lane branch north to a loading pad, a berm island splitting a wide
section of the main road, and a dump pad at the east end. Run: ``python tools/make_demo_map.py``.
"""

from __future__ import annotations

import json
import sys
from pathlib import Path

import numpy as np
import shapely
from shapely.geometry import LineString, Point, Polygon

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
from service.geometry import SiteProjection  # noqa: E402

ORIGIN = (117.705, 29.005)  # fictional, near Dexing, Jiangxi


def _to_lonlat(geom: Polygon, proj: SiteProjection) -> dict:
    def conv(coords: object) -> list[list[float]]:
        arr = np.asarray(coords)
        lon, lat = proj.to_wgs84(arr[:, 0], arr[:, 1])
        return [[round(float(a), 9), round(float(b), 9)] for a, b in zip(lon, lat)]

    polys = [geom] if isinstance(geom, Polygon) else list(geom.geoms)  # type: ignore[attr-defined]
    out = []
    for p in polys:
        p = shapely.geometry.polygon.orient(p, sign=1.0)
        out.append([conv(p.exterior.coords)] + [conv(r.coords) for r in p.interiors])
    if len(out) == 1:
        return {"type": "Polygon", "coordinates": out[0]}
    return {"type": "MultiPolygon", "coordinates": out}


def centreline_y(x_m: np.ndarray) -> np.ndarray:
    """The main road's centreline, site frame: y metres at x metres."""
    return 12 * np.sin(x_m / 90.0)


def centreline_heading(x_m: np.ndarray) -> np.ndarray:
    """The main road's direction eastwards at x metres, rad CCW from east."""
    return np.arctan2(12.0 / 90.0 * np.cos(x_m / 90.0), 1.0)


def build() -> dict:
    proj = SiteProjection(*ORIGIN)
    xs = np.linspace(-320, 260, 300)
    main = LineString(np.stack([xs, centreline_y(xs)], axis=1))
    road = main.buffer(10.0, cap_style="flat")
    wide = LineString(np.stack([np.linspace(-220, -120, 50), centreline_y(np.linspace(-220, -120, 50))], 1))
    road = road.union(wide.buffer(17.0))
    branch = LineString([(40, 0), (45, 80), (60, 160), (70, 230)]).buffer(6.5, cap_style="flat")
    junction = Point(40, 5).buffer(18.0)
    load_pad = Polygon([(20, 215), (65, 200), (115, 225), (120, 280), (80, 310), (30, 295), (10, 255)])
    dump_pad = Point(290, 0).buffer(45.0).union(Point(310, 25).buffer(30.0))
    west_end = Point(-320, -8).buffer(30.0)
    drivable = shapely.unary_union([road, branch, junction, load_pad, dump_pad, west_end]).simplify(0.2)
    bx = np.linspace(-200, -140, 30)
    berm = LineString(np.stack([bx, centreline_y(bx)], axis=1)).buffer(2.5)
    stockpile = Point(300, 5).buffer(9.0)
    feats = [
        {"type": "Feature", "properties": {"class": "drivable", "name": "haul roads and pads"}, "geometry": _to_lonlat(drivable, proj)},
        {"type": "Feature", "properties": {"class": "non_drivable", "name": "berm island"}, "geometry": _to_lonlat(berm, proj)},
        {"type": "Feature", "properties": {"class": "non_drivable", "name": "stockpile"}, "geometry": _to_lonlat(stockpile, proj)},
    ]
    return {
        "type": "FeatureCollection",
        "site": {
            "id": "demo-pit",
            "name": "Demo pit (hand-made sample)",
            "origin": {"lon": ORIGIN[0], "lat": ORIGIN[1]},
            "drive_side": "right",
        },
        "features": feats,
    }


if __name__ == "__main__":
    out = Path(__file__).resolve().parents[1] / "maps" / "demo-pit.geojson"
    out.write_text(json.dumps(build(), indent=1) + "\n")
    print(f"wrote {out}")
