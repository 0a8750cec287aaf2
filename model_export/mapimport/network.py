"""A mine's road network (centre lines with a width, plus pads) → the map contract.

Inputs, both in WGS84 lon/lat degrees:

* **GeoJSON** (RFC 7946, ``.geojson`` / ``.json``): a FeatureCollection. LineString / MultiLineString features are
  roads and carry ``properties.width_m`` (metres, > 0; a road without it takes ``default_width_m`` or is an
  error). Polygon / MultiPolygon features are pads (loading / dump areas), drivable as drawn, unless
  ``properties.class`` is ``"non_drivable"`` (a berm island, a stockpile): those are cut out of the drivable
  area. Point / MultiPoint features (stop names, beacons) are ignored, with a warning.
* **OSM XML** (``.osm`` / ``.xml``, streamed with ``xml.etree.ElementTree.iterparse``): ``node`` (id, lat, lon)
  and ``way`` (``nd ref``, ``tag k v``) elements. A closed way tagged ``area=yes``, ``landuse=*`` or
  ``mmp:pad=yes`` is a pad; a closed way tagged ``mmp:class=non_drivable`` is cut out; every other way is a
  road whose ``width`` tag is in metres (``"12"``, ``"12 m"``, ``"12.5m"``; other units are refused). Relations
  are ignored, with a warning. Elements with ``action="delete"`` (JOSM edits) are skipped.

Drivable area (:func:`network_to_drivable`), in the site frame (metres east / north of the site origin,
transverse Mercator, :class:`service.geometry.SiteProjection`): every centre line is projected vertex by vertex
and buffered by ``width_m / 2`` with round joins and **round caps** (a flat cap would stop the road short at a
dead end and leave a notch where two roads meet end to end), unioned with the pads, minus the non-drivable
polygons, made valid. :func:`convert_network` simplifies it to ``simplify_m`` (topology kept), snaps it to the
1e-8 degree lon/lat grid the file is written on (GEOS snap rounding, so that rounding the written coordinates cannot
make rings cross), and writes ``<site_id>.geojson`` through :func:`model_export.mapimport.common.write_and_validate`,
i.e. loaded back by the service's own loader.

Errors are :class:`NetworkError` (a ``ValueError``) naming the file, the feature (``features[3]``) or way
(``way 42``) and the bad value.
"""

from __future__ import annotations

import argparse
import json
import math
import re
import sys
import time
import xml.etree.ElementTree as ET
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import numpy.typing as npt
import shapely
from shapely.errors import GEOSException
from shapely.geometry import LineString, MultiLineString, MultiPolygon, Polygon
from shapely.geometry.base import BaseGeometry

from model_export.mapimport.common import map_document, write_and_validate
from service.geometry import SiteProjection
from service.mapfile import SITE_ID_RE
from service.maps import iter_polygons

DEFAULT_SIMPLIFY_M = 0.05

GEOJSON_SUFFIXES = (".geojson", ".json")
OSM_SUFFIXES = (".osm", ".xml")
# OSM ``width``: metres, optionally followed by "m" ("12", "12 m", "12.5m"); anything else is refused.
_OSM_WIDTH_RE = re.compile(r"^\s*(\d+(?:\.\d*)?|\.\d+)\s*(m)?\s*$")
# A GeoJSON ``crs`` member (GeoJSON 2008; RFC 7946 dropped it) that still means WGS84 lon/lat.
_LONLAT_CRS_NAMES = frozenset({"urn:ogc:def:crs:ogc:1.3:crs84", "urn:ogc:def:crs:ogc::crs84", "epsg:4326",
                               "urn:ogc:def:crs:epsg::4326", "urn:ogc:def:crs:epsg:6.6:4326"})
_PAD_CLASSES = (None, "drivable", "pad")


class NetworkError(ValueError):
    """A road network the converter cannot use; the message names the file, feature or way, and the bad value."""


@dataclass(frozen=True)
class Road:
    """One road: its centre line in WGS84 lon/lat degrees (x = lon, y = lat) and its full width in metres."""

    centreline_lonlat: LineString | MultiLineString
    width_m: float
    where: str  # "features[3]" (GeoJSON) or "way 42" (OSM)


@dataclass(frozen=True)
class Area:
    """A pad (drivable as drawn) or a non-drivable island: a polygon in WGS84 lon/lat degrees."""

    polygon_lonlat: Polygon | MultiPolygon
    where: str


@dataclass
class Network:
    """What a reader found in one file; all geometry in WGS84 lon/lat degrees."""

    source: str
    format: str  # "geojson" or "osm"
    roads: list[Road] = field(default_factory=list)
    pads: list[Area] = field(default_factory=list)
    non_drivable: list[Area] = field(default_factory=list)
    warnings: list[str] = field(default_factory=list)

    def bounds_lonlat(self) -> tuple[float, float, float, float]:
        """(min lon, min lat, max lon, max lat) in degrees over roads, pads and non-drivable polygons."""
        geoms = [r.centreline_lonlat for r in self.roads] + [a.polygon_lonlat for a in self.pads + self.non_drivable]
        if not geoms:
            raise NetworkError(f"{self.source}: no roads or pads")
        b = shapely.total_bounds(np.array(geoms, dtype=object))
        return float(b[0]), float(b[1]), float(b[2]), float(b[3])


# ----------------------------------------------------------------------------- shared checks


def _check_default_width(default_width_m: float | None) -> float | None:
    if default_width_m is None:
        return None
    if isinstance(default_width_m, bool) or not isinstance(default_width_m, (int, float)) or not (
        math.isfinite(default_width_m) and default_width_m > 0
    ):
        raise NetworkError(f"default_width_m {default_width_m!r} must be a positive number of metres")
    return float(default_width_m)


def _lonlat_ok(lon: float, lat: float) -> bool:
    return math.isfinite(lon) and math.isfinite(lat) and -180.0 <= lon <= 180.0 and -90.0 <= lat <= 90.0


def _polygon_or_error(source: str, where: str, rings: list[list[tuple[float, float]]]) -> Polygon:
    try:
        return Polygon(rings[0], rings[1:])
    except (ValueError, GEOSException) as exc:
        raise NetworkError(f"{source}: {where}: not a polygon: {exc}") from None


# ----------------------------------------------------------------------------- GeoJSON


def _gj_position(source: str, where: str, pos: Any) -> tuple[float, float]:
    if not isinstance(pos, (list, tuple)) or len(pos) < 2:
        raise NetworkError(f"{source}: {where}: position {pos!r} is not [lon, lat]")
    lon, lat = pos[0], pos[1]
    if not all(isinstance(v, (int, float)) and not isinstance(v, bool) for v in (lon, lat)):
        raise NetworkError(f"{source}: {where}: position {pos!r} has non-numeric coordinates")
    if not _lonlat_ok(float(lon), float(lat)):
        raise NetworkError(f"{source}: {where}: position {pos!r} is not lon/lat degrees (lon in [-180, 180], "
                           "lat in [-90, 90]; RFC 7946 order is [lon, lat])")
    return float(lon), float(lat)


def _gj_line(source: str, where: str, coords: Any) -> list[tuple[float, float]]:
    if not isinstance(coords, list) or len(coords) < 2:
        n = len(coords) if isinstance(coords, list) else coords
        raise NetworkError(f"{source}: {where}: a line needs at least 2 positions, got {n!r}")
    return [_gj_position(source, f"{where}[{k}]", p) for k, p in enumerate(coords)]


def _gj_ring(source: str, where: str, coords: Any) -> list[tuple[float, float]]:
    if not isinstance(coords, list) or len(coords) < 4:
        n = len(coords) if isinstance(coords, list) else coords
        raise NetworkError(f"{source}: {where}: a linear ring needs at least 4 positions, got {n!r}")
    ring = [_gj_position(source, f"{where}[{k}]", p) for k, p in enumerate(coords)]
    if ring[0] != ring[-1]:
        raise NetworkError(f"{source}: {where}: ring is not closed: first {list(ring[0])} != last {list(ring[-1])}")
    return ring


def _gj_polygon(source: str, where: str, coords: Any) -> Polygon:
    if not isinstance(coords, list) or not coords:
        raise NetworkError(f"{source}: {where}: a Polygon needs a non-empty list of rings")
    return _polygon_or_error(source, where, [_gj_ring(source, f"{where}[{i}]", r) for i, r in enumerate(coords)])


def _gj_width(source: str, where: str, props: dict[str, Any], default_width_m: float | None) -> float:
    w = props.get("width_m")
    if w is None:
        if default_width_m is None:
            raise NetworkError(f"{source}: {where}: road has no properties.width_m and there is no default width "
                               "(give default_width_m / --default-width-m)")
        return default_width_m
    if isinstance(w, bool) or not isinstance(w, (int, float)) or not (math.isfinite(w) and w > 0):
        raise NetworkError(f"{source}: {where}: properties.width_m {w!r} is not a positive number of metres")
    return float(w)


def read_geojson_network(path: str | Path, *, default_width_m: float | None = None) -> Network:
    """Roads, pads and non-drivable polygons (lon/lat degrees) from a GeoJSON FeatureCollection (RFC 7946).

    LineString / MultiLineString → :class:`Road` (width ``properties.width_m`` metres, else ``default_width_m``,
    else an error naming the feature index). Polygon / MultiPolygon → a pad, or a non-drivable polygon when
    ``properties.class == "non_drivable"`` (``class`` absent, ``"drivable"`` or ``"pad"`` means a pad; any other
    value is an error, so that a ``"berm"`` is never silently drivable). Point features are ignored.
    """
    p = Path(path)
    source = str(p)
    default_width_m = _check_default_width(default_width_m)
    try:
        with p.open("rb") as fh:
            doc = json.load(fh)
    except OSError as exc:
        raise NetworkError(f"{source}: cannot read: {exc.strerror or exc}") from None
    except (json.JSONDecodeError, UnicodeDecodeError) as exc:
        raise NetworkError(f"{source}: not valid JSON: {exc}") from None
    if not isinstance(doc, dict) or doc.get("type") != "FeatureCollection":
        got = doc.get("type") if isinstance(doc, dict) else type(doc).__name__
        raise NetworkError(f"{source}: type: must be 'FeatureCollection', got {got!r}")
    crs = doc.get("crs")
    if crs is not None:
        name = crs.get("properties", {}).get("name") if isinstance(crs, dict) else None
        if not isinstance(name, str) or name.lower() not in _LONLAT_CRS_NAMES:
            raise NetworkError(f"{source}: crs: {name or crs!r} is not WGS84 lon/lat (RFC 7946 GeoJSON is lon/lat "
                               "degrees; reproject the export to EPSG:4326)")
    features = doc.get("features")
    if not isinstance(features, list):
        raise NetworkError(f"{source}: features: must be a list")
    net = Network(source=source, format="geojson")
    ignored = 0
    for i, feat in enumerate(features):
        where = f"features[{i}]"
        if not isinstance(feat, dict) or feat.get("type") != "Feature":
            got = feat.get("type") if isinstance(feat, dict) else feat
            raise NetworkError(f"{source}: {where}: type must be 'Feature', got {got!r}")
        props = feat.get("properties") or {}
        if not isinstance(props, dict):
            raise NetworkError(f"{source}: {where}: properties must be an object, got {props!r}")
        geom = feat.get("geometry")
        if geom is None:
            ignored += 1
            continue
        if not isinstance(geom, dict):
            raise NetworkError(f"{source}: {where}: geometry must be an object, got {geom!r}")
        gtype, coords = geom.get("type"), geom.get("coordinates")
        gwhere = f"{where}.geometry.coordinates"
        cls = props.get("class")
        if gtype in ("LineString", "MultiLineString"):
            if cls == "non_drivable":
                raise NetworkError(f"{source}: {where}: class 'non_drivable' on a {gtype}: only polygons can be "
                                   "cut out of the drivable area")
            width = _gj_width(source, where, props, default_width_m)
            if gtype == "LineString":
                line: LineString | MultiLineString = LineString(_gj_line(source, gwhere, coords))
            else:
                if not isinstance(coords, list) or not coords:
                    raise NetworkError(f"{source}: {gwhere}: a MultiLineString needs a non-empty list of lines")
                line = MultiLineString([_gj_line(source, f"{gwhere}[{k}]", c) for k, c in enumerate(coords)])
            net.roads.append(Road(line, width, where))
        elif gtype in ("Polygon", "MultiPolygon"):
            if cls not in _PAD_CLASSES and cls != "non_drivable":
                raise NetworkError(f"{source}: {where}: properties.class {cls!r} is not 'non_drivable' (cut out) "
                                   "or absent / 'drivable' / 'pad' (a pad)")
            if gtype == "Polygon":
                poly: Polygon | MultiPolygon = _gj_polygon(source, gwhere, coords)
            else:
                if not isinstance(coords, list) or not coords:
                    raise NetworkError(f"{source}: {gwhere}: a MultiPolygon needs a non-empty list of polygons")
                poly = MultiPolygon([_gj_polygon(source, f"{gwhere}[{k}]", c) for k, c in enumerate(coords)])
            (net.non_drivable if cls == "non_drivable" else net.pads).append(Area(poly, where))
        elif gtype in ("Point", "MultiPoint"):
            ignored += 1
        else:
            raise NetworkError(f"{source}: {where}.geometry: type {gtype!r} is not a LineString / MultiLineString "
                               "(road) or Polygon / MultiPolygon (pad)")
    if ignored:
        net.warnings.append(f"{source}: {ignored} feature(s) without a line or polygon (points, null) ignored")
    return net


# ----------------------------------------------------------------------------- OSM XML


def parse_osm_width_m(source: str, where: str, value: str) -> float:
    """An OSM ``width`` tag in metres: ``"12"``, ``"12 m"``, ``"12.5m"``; other units or forms are an error."""
    m = _OSM_WIDTH_RE.match(value)
    if m is None:
        raise NetworkError(f"{source}: {where}: width {value!r} is not metres (accepted: '12', '12 m', '12.5m'; "
                           "convert feet or other units first)")
    w = float(m.group(1))
    if not (math.isfinite(w) and w > 0):
        raise NetworkError(f"{source}: {where}: width {value!r} must be > 0 m")
    return w


def _osm_node(source: str, elem: ET.Element, index: int) -> tuple[str, tuple[float, float]]:
    nid = elem.get("id")
    if nid is None:
        raise NetworkError(f"{source}: node #{index} (counting from 0) has no id")
    lat_s, lon_s = elem.get("lat"), elem.get("lon")
    try:
        lat, lon = float(lat_s or "nan"), float(lon_s or "nan")
    except ValueError:
        raise NetworkError(f"{source}: node {nid}: lat {lat_s!r} / lon {lon_s!r} are not numbers") from None
    if not _lonlat_ok(lon, lat):
        raise NetworkError(f"{source}: node {nid}: lat {lat_s!r} / lon {lon_s!r} are not degrees "
                           "(lat in [-90, 90], lon in [-180, 180])")
    return nid, (lon, lat)


def read_osm_network(path: str | Path, *, default_width_m: float | None = None) -> Network:
    """Roads, pads and non-drivable polygons (lon/lat degrees) from OSM XML, streamed (``iterparse``).

    A closed way (first node = last node, ≥ 4 node refs) tagged ``area=yes``, ``landuse=*`` or ``mmp:pad=yes`` is a
    pad; one tagged ``mmp:class=non_drivable`` is cut out (either tag on an open way is an error). Every other way
    is a road of its ``width`` tag in metres, else ``default_width_m``, else an error naming the way. A way that
    references a node the file does not hold is an error naming the way and the node. Ways are resolved after the
    whole file is read, so nodes may come after the ways that use them.
    """
    p = Path(path)
    source = str(p)
    default_width_m = _check_default_width(default_width_m)
    nodes: dict[str, tuple[float, float]] = {}
    ways: list[tuple[str, list[str], dict[str, str]]] = []
    n_nodes = n_ways = relations = skipped = 0
    depth = 0
    root: ET.Element | None = None
    try:
        for event, elem in ET.iterparse(str(p), events=("start", "end")):
            if event == "start":
                if root is None:
                    root = elem
                    if elem.tag != "osm":
                        raise NetworkError(f"{source}: root element is <{elem.tag}>, not <osm>: not an OSM XML file")
                depth += 1
                continue
            depth -= 1
            if depth != 1:  # only <osm>'s own children; their <nd> / <tag> are read with them
                continue
            if elem.get("action") == "delete":
                skipped += 1
            elif elem.tag == "node":
                nid, lonlat = _osm_node(source, elem, n_nodes)
                nodes[nid] = lonlat
                n_nodes += 1
            elif elem.tag == "way":
                wid = elem.get("id")
                if wid is None:
                    raise NetworkError(f"{source}: way #{n_ways} (counting from 0) has no id")
                refs = [nd.get("ref") or "" for nd in elem.iterfind("nd")]
                tags = {t.get("k") or "": t.get("v") or "" for t in elem.iterfind("tag")}
                ways.append((wid, refs, tags))
                n_ways += 1
            elif elem.tag == "relation":
                relations += 1
            assert root is not None
            root.clear()  # streaming: drop what was read (nodes are kept as plain tuples)
    except ET.ParseError as exc:
        raise NetworkError(f"{source}: not valid XML: {exc}") from None
    except OSError as exc:
        raise NetworkError(f"{source}: cannot read: {exc.strerror or exc}") from None
    net = Network(source=source, format="osm")
    for wid, refs, tags in ways:
        where = f"way {wid}"
        if len(refs) < 2:
            raise NetworkError(f"{source}: {where}: needs at least 2 nodes, has {len(refs)}")
        coords: list[tuple[float, float]] = []
        for ref in refs:
            pt = nodes.get(ref)
            if pt is None:
                raise NetworkError(f"{source}: {where}: node {ref or '(empty ref)'} is not in the file")
            coords.append(pt)
        closed = len(refs) >= 4 and refs[0] == refs[-1]
        pad_tag = next((f"{k}={tags[k]}" for k in ("area", "landuse", "mmp:pad")
                        if k in tags and (k == "landuse" or tags[k] == "yes")), None)
        blocked = tags.get("mmp:class") == "non_drivable"
        if pad_tag is not None or blocked:
            what = "mmp:class=non_drivable" if blocked else pad_tag
            if not closed:
                raise NetworkError(f"{source}: {where}: tagged {what} but not a closed way (first node {refs[0]}, "
                                   f"last node {refs[-1]}, {len(refs)} nodes)")
            poly = _polygon_or_error(source, where, [coords])
            (net.non_drivable if blocked else net.pads).append(Area(poly, where))
            continue
        if "width" in tags:
            width = parse_osm_width_m(source, where, tags["width"])
        elif default_width_m is not None:
            width = default_width_m
        else:
            raise NetworkError(f"{source}: {where}: road has no width tag and there is no default width "
                               "(give default_width_m / --default-width-m)")
        net.roads.append(Road(LineString(coords), width, where))
    if relations:
        net.warnings.append(f"{source}: {relations} relation(s) ignored (multipolygon pads are not read; draw a pad "
                            "as a closed way)")
    if skipped:
        net.warnings.append(f"{source}: {skipped} element(s) with action=delete skipped")
    return net


def read_network(path: str | Path, *, default_width_m: float | None = None) -> Network:
    """:func:`read_geojson_network` or :func:`read_osm_network`, chosen by the file's extension."""
    p = Path(path)
    suffix = p.suffix.lower()
    if suffix in GEOJSON_SUFFIXES:
        return read_geojson_network(p, default_width_m=default_width_m)
    if suffix in OSM_SUFFIXES:
        return read_osm_network(p, default_width_m=default_width_m)
    raise NetworkError(f"{p}: extension {p.suffix!r} is not {' / '.join(GEOJSON_SUFFIXES)} (GeoJSON) or "
                       f"{' / '.join(OSM_SUFFIXES)} (OSM XML)")


# ----------------------------------------------------------------------------- geometry


def _to_site_fn(projection: SiteProjection) -> Callable[[npt.NDArray[np.float64]], npt.NDArray[np.float64]]:
    def fn(lonlat: npt.NDArray[np.float64]) -> npt.NDArray[np.float64]:
        x, y = projection.to_site(lonlat[:, 0], lonlat[:, 1])
        return np.column_stack([x, y])

    return fn


def _project(geoms: Sequence[BaseGeometry], projection: SiteProjection) -> npt.NDArray[np.object_]:
    """lon/lat geometries → the site frame (metres), vertex by vertex, all in one projection call."""
    arr = np.empty(len(geoms), dtype=object)
    arr[:] = list(geoms)
    if not len(arr):
        return arr
    return np.asarray(shapely.transform(arr, _to_site_fn(projection)), dtype=object)


def _polygonal(geom: BaseGeometry) -> Polygon | MultiPolygon:
    """The polygonal parts of a geometry, made valid, as one Polygon / MultiPolygon (empty Polygon if none)."""
    polys = iter_polygons(shapely.make_valid(geom))
    if not polys:
        return Polygon()
    return polys[0] if len(polys) == 1 else MultiPolygon(polys)


def centreline_length_m(roads: Sequence[Road], projection: SiteProjection) -> float:
    """Total length (metres, in the site frame of ``projection``) of the roads' centre lines."""
    return float(np.sum(shapely.length(_project([r.centreline_lonlat for r in roads], projection)))) if roads else 0.0


def network_to_drivable(lines: Sequence[Road], pads: Sequence[Area], non_drivable: Sequence[Area],
                        projection: SiteProjection, *, quad_segs: int = 8) -> Polygon | MultiPolygon:
    """The drivable area in the site frame of ``projection`` (metres east / north of its origin).

    Each centre line (lon/lat) is projected vertex by vertex and buffered by ``width_m / 2`` with round joins
    and round caps: a road's drivable surface reaches half a width past its last vertex, so a dead end or two
    roads meeting end to end leave no notch (flat caps would). Arcs have ``quad_segs`` segments per quarter
    circle (8: the polygon is within 0.5 % of the true radius). The buffers are unioned (``unary_union``) with the
    pads, the non-drivable polygons are subtracted, and the result is made valid; only polygonal parts are kept.
    """
    parts: list[BaseGeometry] = []
    if lines:
        site_lines = _project([r.centreline_lonlat for r in lines], projection)
        half_widths = np.array([0.5 * r.width_m for r in lines], dtype=np.float64)
        parts.extend(shapely.buffer(site_lines, half_widths, quad_segs=quad_segs, cap_style="round",
                                    join_style="round"))
    if pads:
        parts.extend(_polygonal(g) for g in _project([a.polygon_lonlat for a in pads], projection))
    if not parts:
        return Polygon()
    area: BaseGeometry = shapely.unary_union(parts)
    if non_drivable:
        blocked = shapely.unary_union([_polygonal(g) for g in _project([a.polygon_lonlat for a in non_drivable],
                                                                         projection)])
        area = shapely.difference(area, blocked)
    return _polygonal(area)


# ----------------------------------------------------------------------------- conversion


def convert_network(path: str | Path, out_dir: str | Path, *, site_id: str, name: str | None = None,
                    origin: tuple[float, float] | None = None, drive_side: str = "right",
                    default_width_m: float | None = None, simplify_m: float = DEFAULT_SIMPLIFY_M) -> dict[str, Any]:
    """Convert a road network file to ``out_dir/<site_id>.geojson`` (the map contract) and validate it.

    ``origin`` is the site origin (lon, lat degrees); default: the centre of the network's lon/lat bounds. The
    drivable area (:func:`network_to_drivable`, site frame) is simplified to ``simplify_m`` metres (topology kept;
    0 = not simplified), snapped to the written 1e-8 degree lon/lat grid, written with :func:`common.map_document` and loaded back with the service's loader
    (:func:`common.write_and_validate`). Returns a report: counts, centre-line length (m), drivable area (m², as
    the service loads it), vertices, output path.
    """
    t0 = time.perf_counter()
    p = Path(path)
    if not isinstance(site_id, str) or not SITE_ID_RE.match(site_id):
        raise NetworkError(f"site id {site_id!r} is not a site id (letters, digits, '_', '.', '-'; <= 64 characters)")
    if drive_side not in ("right", "left"):
        raise NetworkError(f"drive side {drive_side!r} is not 'right' or 'left'")
    if isinstance(simplify_m, bool) or not isinstance(simplify_m, (int, float)) or not (
        math.isfinite(simplify_m) and simplify_m >= 0
    ):
        raise NetworkError(f"simplify_m {simplify_m!r} must be a number of metres >= 0")
    net = read_network(p, default_width_m=default_width_m)
    if not net.roads and not net.pads:
        raise NetworkError(f"{p}: no roads or pads: nothing is drivable")
    if origin is None:
        x0, y0, x1, y1 = net.bounds_lonlat()
        lon0, lat0 = 0.5 * (x0 + x1), 0.5 * (y0 + y1)
    else:
        lon0, lat0 = float(origin[0]), float(origin[1])
        if not _lonlat_ok(lon0, lat0):
            raise NetworkError(f"origin {origin!r} is not (lon, lat) degrees")
    proj = SiteProjection(lon0, lat0)
    t1 = time.perf_counter()
    area = network_to_drivable(net.roads, net.pads, net.non_drivable, proj)
    if simplify_m > 0:
        area = _polygonal(shapely.simplify(area, simplify_m, preserve_topology=True))
    if area.is_empty:
        raise NetworkError(f"{p}: the drivable area is empty (the non-drivable polygons cover every road and pad)")
    t2 = time.perf_counter()
    doc = map_document(area, site_id=site_id, name=site_id if name is None else name, origin_lon_deg=lon0,
                       origin_lat_deg=lat0, drive_side=drive_side,
                       source=f"road network {p.name}, simplified {simplify_m:g} m")
    out = Path(out_dir) / f"{site_id}.geojson"
    site = write_and_validate(doc, out)
    t3 = time.perf_counter()
    polys = iter_polygons(site.drivable)
    return {
        "output": str(out), "site_id": site_id, "format": net.format, "origin": {"lon": lon0, "lat": lat0},
        "roads": len(net.roads), "pads": len(net.pads), "non_drivable": len(net.non_drivable),
        "centreline_length_m": round(centreline_length_m(net.roads, proj), 3),
        "drivable_area_m2": round(float(site.drivable.area), 3),
        "polygons": len(polys), "holes": sum(len(q.interiors) for q in polys),
        "vertices": int(shapely.get_num_coordinates(site.drivable)), "simplify_m": simplify_m,
        "file_bytes": out.stat().st_size, "repaired_on_load": bool(site.repairs), "warnings": net.warnings,
        "seconds": {"read": round(t1 - t0, 2), "geometry": round(t2 - t1, 2), "write_validate": round(t3 - t2, 2)},
    }


def _origin_arg(text: str) -> tuple[float, float]:
    try:
        lon, lat = (float(v) for v in text.split(","))
    except ValueError:
        raise NetworkError(f"--origin {text!r} is not LON,LAT (two comma-separated numbers)") from None
    if not _lonlat_ok(lon, lat):
        raise NetworkError(f"--origin {text!r} is not LON,LAT in degrees (lon in [-180, 180], lat in [-90, 90])")
    return lon, lat


def main(argv: list[str] | None = None) -> int:
    """``python -m model_export.mapimport network FILE --out DIR --site-id ID ...``: prints the report as JSON.

    Bad input: one ``error: ...`` line on stderr, exit status 2 (argparse usage errors exit 2 as argparse does).
    """
    ap = argparse.ArgumentParser(prog="python -m model_export.mapimport network", description=__doc__,
                                 formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("network_file", type=Path, help="road network: .geojson / .json (GeoJSON) or .osm / .xml (OSM XML)")
    ap.add_argument("--out", type=Path, required=True, help="folder to write <site-id>.geojson into")
    ap.add_argument("--site-id", required=True)
    ap.add_argument("--name", help="site name (default: the site id)")
    ap.add_argument("--origin", help="site origin LON,LAT degrees (default: the centre of the network's bounds); "
                                     "a negative longitude needs the = form: --origin=-70.4,-23.6")
    ap.add_argument("--drive-side", choices=("right", "left"), default="right")
    ap.add_argument("--default-width-m", type=float, help="width (m) of roads that carry none")
    ap.add_argument("--simplify-m", type=float, default=DEFAULT_SIMPLIFY_M,
                    help=f"simplification tolerance, metres (default {DEFAULT_SIMPLIFY_M}; 0 = none)")
    args = ap.parse_args(argv)
    try:
        origin = _origin_arg(args.origin) if args.origin else None
        report = convert_network(args.network_file, args.out, site_id=args.site_id, name=args.name, origin=origin,
                                 drive_side=args.drive_side, default_width_m=args.default_width_m,
                                 simplify_m=args.simplify_m)
    except (ValueError, OSError) as exc:  # NetworkError, service.maps.MapError (both ValueError), a write failure
        msg = " ".join(str(exc).split())  # one line
        print(f"error: {msg}", file=sys.stderr)
        return 2
    print(json.dumps(report, indent=1))
    return 0


if __name__ == "__main__":
    sys.exit(main())
