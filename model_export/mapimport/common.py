"""What both converters share: the site frame, the map contract document, and validation as the service loads it."""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

import numpy as np
import numpy.typing as npt
import shapely
from shapely.geometry.base import BaseGeometry

from model_export.world.sites import _polygon_lonlat
from service.geometry import SiteProjection
from service.maps import SiteMap, iter_polygons, load_site_map

LONLAT_GRID_DEG = 1e-8  # map_document writes lon/lat rounded to 8 decimals (about 1 mm)


def map_document(drivable_site_m: BaseGeometry, *, site_id: str, name: str, origin_lon_deg: float,
                 origin_lat_deg: float, drive_side: str = "right", source: str = "") -> dict[str, Any]:
    """A GeoJSON FeatureCollection in the map contract: one ``drivable`` feature (lon/lat degrees, RFC 7946
    orientation) for ``drivable_site_m``, given in the site frame (metres east / north of the origin)."""
    proj = SiteProjection(origin_lon_deg, origin_lat_deg)
    polys = iter_polygons(snap_to_written_grid(drivable_site_m, proj))
    if not polys:
        raise ValueError("the drivable area is empty: nothing to write")
    coords = [_polygon_lonlat(p, proj) for p in polys]
    geom = {"type": "Polygon", "coordinates": coords[0]} if len(coords) == 1 else {"type": "MultiPolygon",
                                                                                  "coordinates": coords}
    props: dict[str, Any] = {"class": "drivable"}
    if source:
        props["source"] = source
    return {
        "type": "FeatureCollection",
        "site": {"id": site_id, "name": name, "origin": {"lon": origin_lon_deg, "lat": origin_lat_deg},
                 "drive_side": drive_side},
        "features": [{"type": "Feature", "properties": props, "geometry": geom}],
    }


def snap_to_written_grid(area: BaseGeometry, projection: SiteProjection) -> BaseGeometry:
    """``area`` (site frame) with its vertices on the 1e-8 degree lon/lat grid :func:`map_document` writes, snapped by
    GEOS so it stays valid on that grid, then back in the site frame.

    Without it, rounding the written lon/lat (about 1 mm) can make two rings that pass within a millimetre of each
    other cross, and the service would repair the file (with a warning) every time it loads it.
    """

    def to_lonlat(xy: npt.NDArray[np.float64]) -> npt.NDArray[np.float64]:
        lon, lat = projection.to_wgs84(xy[:, 0], xy[:, 1])
        return np.column_stack([lon, lat])

    def to_site(ll: npt.NDArray[np.float64]) -> npt.NDArray[np.float64]:
        x, y = projection.to_site(ll[:, 0], ll[:, 1])
        return np.column_stack([x, y])

    snapped = shapely.set_precision(shapely.transform(area, to_lonlat), LONLAT_GRID_DEG)
    return shapely.transform(shapely.make_valid(snapped), to_site)


def write_and_validate(doc: dict[str, Any], out: Path) -> SiteMap:
    """Write ``doc`` (compact JSON) to ``out`` and load it back with :func:`service.maps.load_site_map`, the service's
    own loader; raises :class:`service.maps.MapError` naming the problem if the service would refuse it."""
    out.parent.mkdir(parents=True, exist_ok=True)
    out.write_text(json.dumps(doc, separators=(",", ":")), encoding="utf-8")
    return load_site_map(out)
