"""Shape statistics of a drivable area, the same for generated sites and real masks (site frame, metres).

- **Road width**: twice the distance transform sampled on the skeleton of the drivable mask (median, p10, p90).
- **Open ground**: the share of the drivable area more than 15 m and more than 30 m from any edge.
- **Junctions per km** of road and the **curvature** of the road centre lines (|κ| p50 / p90, 1/m), from the
  network :mod:`model_export.world.from_map` reads from the same area.

``python -m model_export.world.geometry_stats MAP.geojson [...]`` prints them as JSON.
"""

from __future__ import annotations

import argparse
import json
import sys
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import cv2
import numpy as np
from shapely.geometry.base import BaseGeometry

from service.maps import load_site_map, render_bitmap

PIXEL_M = 0.5


def geometry_stats(drivable: BaseGeometry, *, pixel_m: float = PIXEL_M, with_network: bool = True) -> dict[str, Any]:
    """The statistics of the module docstring for one drivable area."""
    from skimage.morphology import skeletonize

    bm = render_bitmap(drivable, pixel_m, margin_m=4 * pixel_m)
    inside = bm.mask > 0
    dist = cv2.distanceTransform(inside.astype(np.uint8), cv2.DIST_L2, 5).astype(np.float64) * pixel_m
    widths = 2.0 * dist[skeletonize(inside)]
    area_d = dist[inside]
    out: dict[str, Any] = {
        "drivable_area_km2": round(float(drivable.area) / 1e6, 4),
        "road_width_m": {"p10": round(float(np.percentile(widths, 10)), 1),
                         "median": round(float(np.median(widths)), 1),
                         "p90": round(float(np.percentile(widths, 90)), 1)},
        "area_over_15m_from_edge": round(float(np.mean(area_d > 15.0)), 3),
        "area_over_30m_from_edge": round(float(np.mean(area_d > 30.0)), 3),
    }
    if with_network:
        from model_export.world.from_map import network_from_drivable

        net = network_from_drivable(drivable)
        road_km = sum(float(np.hypot(*np.diff(e.centerline_m, axis=0).T).sum()) for e in net.edges.values()) / 1e3
        junctions = sum(1 for n in net.nodes.values() if n.kind in ("junction", "roundabout"))
        kappa = []
        for e in net.edges.values():
            c = e.centerline_m
            if len(c) < 5:
                continue
            d1 = np.gradient(c, axis=0)
            d2 = np.gradient(d1, axis=0)
            k = np.abs(d1[:, 0] * d2[:, 1] - d1[:, 1] * d2[:, 0]) / np.maximum(np.hypot(*d1.T) ** 3, 1e-9)
            kappa.append(k[2:-2])
        kk = np.concatenate(kappa) if kappa else np.zeros(1)
        out.update({"road_km": round(road_km, 2), "junctions_per_km": round(junctions / max(road_km, 1e-9), 2),
                    "curvature_per_m": {"p50": round(float(np.median(kk)), 4), "p90": round(float(np.percentile(kk, 90)), 4)}})
    return out


def main(argv: Sequence[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="python -m model_export.world.geometry_stats", description=__doc__,
                                 formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("maps", nargs="+", type=Path, help="map files (the map contract)")
    args = ap.parse_args(argv)
    result = {}
    for p in args.maps:
        sm = load_site_map(p)
        result[sm.site_id] = geometry_stats(sm.drivable)
    json.dump(result, sys.stdout, indent=1)
    print()
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
