"""Shared test helpers: build small real GeoJSON maps from site-frame shapely geometry."""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

import numpy as np
import pytest
from shapely.geometry import Polygon
from shapely.geometry.polygon import orient

from service.geometry import SiteProjection

ORIGIN = (117.21, 28.94)


def polygon_feature(poly: Polygon, cls: str, origin: tuple[float, float] = ORIGIN) -> dict[str, Any]:
    """A GeoJSON Feature (lon/lat) for a site-frame polygon."""
    proj = SiteProjection(*origin)
    poly = orient(poly, sign=1.0)

    def ring(coords: Any) -> list[list[float]]:
        arr = np.asarray(coords)
        lon, lat = proj.to_wgs84(arr[:, 0], arr[:, 1])
        return [[float(a), float(b)] for a, b in zip(lon, lat)]

    rings = [ring(poly.exterior.coords)] + [ring(r.coords) for r in poly.interiors]
    return {"type": "Feature", "properties": {"class": cls}, "geometry": {"type": "Polygon", "coordinates": rings}}


def map_doc(
    drivable: list[Polygon], non_drivable: list[Polygon] | None = None, site_id: str = "test-site",
    origin: tuple[float, float] = ORIGIN, drive_side: str = "right",
) -> dict[str, Any]:
    feats = [polygon_feature(p, "drivable", origin) for p in drivable]
    feats += [polygon_feature(p, "non_drivable", origin) for p in (non_drivable or [])]
    return {
        "type": "FeatureCollection",
        "site": {"id": site_id, "name": site_id, "origin": {"lon": origin[0], "lat": origin[1]}, "drive_side": drive_side},
        "features": feats,
    }


def write_map(folder: Path, doc: dict[str, Any], name: str | None = None) -> Path:
    p = folder / f"{name or doc['site']['id']}.geojson"
    p.write_text(json.dumps(doc))
    return p


@pytest.fixture()
def repo_root() -> Path:
    return Path(__file__).resolve().parents[1]
