"""A site's map file: GeoJSON FeatureCollection in lon/lat degrees (``docs/design.md``, "Map contract").

Site-frame (metres) polygons are projected to WGS84 with :class:`service.geometry.SiteProjection`
(``docs/design.md``, "Frames").
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

import numpy as np
import shapely
from shapely.geometry.base import BaseGeometry
from shapely.geometry.polygon import orient

from model_export.world.polyline import FloatArray
from model_export.world.roadnet import Site
from service.geometry import SiteProjection
from service.maps import iter_polygons

LONLAT_GRID_DEG = 1e-8  # map files carry lon/lat to 8 decimals (about 1 mm)


def lonlat_polygons(geom: BaseGeometry, proj: SiteProjection) -> list[list[list[list[float]]]]:
    """A site-frame (Multi)Polygon as GeoJSON polygon coordinates in lon/lat (RFC 7946: exterior CCW, holes CW).

    Vertices are snapped by GEOS to the 1e-8 degree grid the file carries, keeping the result valid there:
    rounding alone could make rings that pass within a millimetre of each other cross, and the service would
    repair the map (with a warning) every time it loads it.
    """

    def to_lonlat(xy: FloatArray) -> FloatArray:
        lon, lat = proj.to_wgs84(xy[:, 0], xy[:, 1])
        return np.column_stack([lon, lat])

    ll = shapely.set_precision(shapely.make_valid(shapely.transform(geom, to_lonlat)), LONLAT_GRID_DEG)
    out = []
    for p in iter_polygons(shapely.make_valid(ll)):
        p = orient(p, sign=1.0)
        rings = [p.exterior.coords, *(r.coords for r in p.interiors)]
        out.append([[[round(float(a), 8), round(float(b), 8)] for a, b in ring] for ring in rings])
    return out


def site_to_geojson(site: Site) -> dict[str, Any]:
    """The site's map as a GeoJSON FeatureCollection in the ``docs/design.md`` "Map contract" (lon/lat degrees)."""
    proj = SiteProjection(site.origin_lon_deg, site.origin_lat_deg)
    feats: list[dict[str, Any]] = []
    for cls, parts in (("drivable", site.drivable_parts), ("non_drivable", site.non_drivable_parts)):
        for g in parts:
            coords = lonlat_polygons(g, proj)
            if not coords:
                continue
            if len(coords) == 1:
                geom = {"type": "Polygon", "coordinates": coords[0]}
            else:
                geom = {"type": "MultiPolygon", "coordinates": coords}
            feats.append({"type": "Feature", "properties": {"class": cls}, "geometry": geom})
    return {
        "type": "FeatureCollection",
        "site": {
            "id": site.site_id,
            "name": site.name,
            "origin": {"lon": site.origin_lon_deg, "lat": site.origin_lat_deg},
            "drive_side": site.drive_side,
            "style": site.style,
        },
        "features": feats,
    }


def write_site_geojson(site: Site, path: Path) -> None:
    """Write :func:`site_to_geojson` to ``path`` (compact JSON, UTF-8)."""
    Path(path).write_text(json.dumps(site_to_geojson(site), separators=(",", ":")), encoding="utf-8")
