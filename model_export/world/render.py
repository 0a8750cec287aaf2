"""A site as a PNG picture: drivable area, and optionally its road graph (site frame, north up)."""

from __future__ import annotations

import math
from pathlib import Path

import cv2
import numpy as np
import numpy.typing as npt
import shapely

from model_export.world.polyline import FloatArray
from model_export.world.roadnet import Site
from service.maps import iter_polygons

_NODE_BGR: dict[str, tuple[int, int, int]] = {
    "junction": (255, 120, 0), "roundabout": (255, 0, 255), "load_pad": (0, 220, 255), "dump_pad": (0, 120, 255),
    "crusher": (0, 0, 255), "pit_exit": (0, 200, 0), "road_end": (160, 160, 160),
}


def render_site_png(site: Site, path: Path, *, px_per_m: float = 0.5, draw_graph: bool = True) -> None:
    """Render the drivable area (white) on non-drivable (black), north up, ``px_per_m`` pixels per metre.

    With ``draw_graph``, edges are drawn in colour (ramps red, roads blue) and nodes as dots
    coloured by kind (load pad yellow, dump orange, crusher red, pit exit green, junction blue,
    roundabout magenta, road end grey).
    """
    if not (px_per_m > 0 and math.isfinite(px_per_m)):
        raise ValueError(f"px_per_m {px_per_m!r} must be a positive number")
    area = site.network.drivable if site.network.drivable is not None else shapely.unary_union(site.drivable_parts)
    x0, y0, x1, y1 = area.bounds
    x0, y0, x1, y1 = x0 - 30, y0 - 30, x1 + 30, y1 + 30
    w, h = int(math.ceil((x1 - x0) * px_per_m)), int(math.ceil((y1 - y0) * px_per_m))
    img = np.zeros((h, w, 3), dtype=np.uint8)

    def pix(pts: FloatArray) -> npt.NDArray[np.int32]:
        u = (pts[:, 0] - x0) * px_per_m * 16
        v = (y1 - pts[:, 1]) * px_per_m * 16
        return np.round(np.stack([u, v], axis=1)).astype(np.int32).reshape(-1, 1, 2)

    for poly in iter_polygons(area):
        rings = [pix(np.asarray(poly.exterior.coords))] + [pix(np.asarray(r.coords)) for r in poly.interiors]
        cv2.fillPoly(img, rings, (255, 255, 255), lineType=cv2.LINE_AA, shift=4)
    if draw_graph:
        for e in site.network.edges.values():
            col = (0, 0, 230) if e.is_ramp else (230, 90, 0)
            cv2.polylines(img, [pix(e.centerline_m)], False, col, max(1, int(round(1.5 * px_per_m))), cv2.LINE_AA, shift=4)
        for nd in site.network.nodes.values():
            c = pix(np.asarray([nd.xy_m]))[0, 0]
            cv2.circle(img, (int(c[0]), int(c[1])), int(max(3.0, 7.0 * px_per_m) * 16), _NODE_BGR[nd.kind], -1,
                       cv2.LINE_AA, shift=4)
    Path(path).parent.mkdir(parents=True, exist_ok=True)
    if not cv2.imwrite(str(path), img):
        raise ValueError(f"could not write PNG to {path}")
