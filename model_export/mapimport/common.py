"""What both converters share: the site frame, the map contract document, and validation as the service loads it."""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

from shapely.geometry.base import BaseGeometry

from model_export.world.sites import lonlat_polygons
from service.geometry import SiteProjection
from service.maps import SiteMap, load_site_map


def map_document(drivable_site_m: BaseGeometry, *, site_id: str, name: str, origin_lon_deg: float,
                 origin_lat_deg: float, drive_side: str = "right", source: str = "") -> dict[str, Any]:
    """A GeoJSON FeatureCollection in the map contract: one ``drivable`` feature (lon/lat degrees, RFC 7946
    orientation) for ``drivable_site_m``, given in the site frame (metres east / north of the origin)."""
    proj = SiteProjection(origin_lon_deg, origin_lat_deg)
    coords = lonlat_polygons(drivable_site_m, proj)
    if not coords:
        raise ValueError("the drivable area is empty: nothing to write")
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


def write_and_validate(doc: dict[str, Any], out: Path) -> SiteMap:
    """Write ``doc`` (compact JSON) to ``out`` and load it back with :func:`service.maps.load_site_map`, the service's
    own loader; raises :class:`service.maps.MapError` naming the problem if the service would refuse it."""
    out.parent.mkdir(parents=True, exist_ok=True)
    out.write_text(json.dumps(doc, separators=(",", ":")), encoding="utf-8")
    return load_site_map(out)
