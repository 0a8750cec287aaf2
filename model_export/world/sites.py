"""Procedural open-pit mine sites: road-network graph, drivable polygons, GeoJSON map, PNG.

This module only gathers the public names; the code lives in:

- :mod:`model_export.world.generator` — :func:`generate_site` (region, name, style, build order);
- :mod:`model_export.world.layout` — the road-graph builder (pit ramp, haul roads, widths);
- :mod:`model_export.world.footprint` — drivable polygons and non_drivable holes round the graph;
- :mod:`model_export.world.export` — the GeoJSON map file (``docs/design.md``, "Map contract");
- :mod:`model_export.world.render` — the PNG picture;
- :mod:`model_export.world.polyline` — polyline helpers shared with the driver model;
- :mod:`model_export.world.roadnet` — the graph types (``Site``, ``Node``, ``Edge``).

Everything is in the **site frame** (metres, +x east, +y north, origin at the site's ``origin``)
unless a name says otherwise (``docs/design.md``, "Frames"); the map writer projects to WGS84
lon/lat degrees with :class:`service.geometry.SiteProjection`.
"""

from __future__ import annotations

from model_export.world.export import LONLAT_GRID_DEG, lonlat_polygons, site_to_geojson, write_site_geojson
from model_export.world.generator import (
    PAD_STYLE_SHARE,
    REGIONS,
    STYLE_PAD_RADIUS_M,
    generate_site,
    realistic_bench_site,
    site_style,
)
from model_export.world.layout import (
    ASYM,
    GAP_M,
    HAIRPIN_RADIUS_M,
    JUNCTION_ZONE_M,
    MIN_RADIUS_M,
    ONE_LANE_WIDTH_M,
    PAD_MIN_CLEAR_M,
    STEP_M,
    TWO_LANE_WIDTH_M,
)
from model_export.world.polyline import find_switchbacks, local_radius_m
from model_export.world.render import render_site_png
from model_export.world.roadnet import PAD_KINDS, Edge, Node, NodeKind, RoadNetwork, Site

__all__ = [
    "ASYM",
    "Edge",
    "GAP_M",
    "HAIRPIN_RADIUS_M",
    "JUNCTION_ZONE_M",
    "LONLAT_GRID_DEG",
    "MIN_RADIUS_M",
    "Node",
    "NodeKind",
    "ONE_LANE_WIDTH_M",
    "PAD_KINDS",
    "PAD_MIN_CLEAR_M",
    "PAD_STYLE_SHARE",
    "REGIONS",
    "RoadNetwork",
    "STEP_M",
    "STYLE_PAD_RADIUS_M",
    "Site",
    "TWO_LANE_WIDTH_M",
    "find_switchbacks",
    "generate_site",
    "local_radius_m",
    "lonlat_polygons",
    "realistic_bench_site",
    "render_site_png",
    "site_style",
    "site_to_geojson",
    "write_site_geojson",
]
