"""Site maps: load and validate ``maps/<site_id>.geojson`` into a :class:`SiteMap`.

Contract (`docs/design.md` §Map contract): a GeoJSON FeatureCollection (lon/lat, RFC 7946) with a foreign
member ``site`` = {id, name, origin {lon, lat}, drive_side}; features of class
``drivable`` or ``non_drivable`` with Polygon / MultiPolygon geometry. Drivable ground is
the union of ``drivable`` features minus the union of ``non_drivable`` ones; everything
else is non-drivable.

A :class:`SiteMap` holds that geometry in the site frame (metres, +x east, +y north), a
pre-rendered drivable bitmap for fast cropping (``bitmap_pixel_size_m``, default 0.5 m:
4 MB per km², one uint8 per pixel), tiles of the geometry for drawing windows finer than
the bitmap, bounds and drive side.

Loading is vectorised so that a large map (a million vertices) loads in a few seconds and a
reload in a background thread does not starve the request threads of the GIL: positions are
checked a chunk at a time with C-level passes (the per-vertex check only runs on a chunk that
fails, to name the first bad vertex exactly as before), the JSON parse gives the GIL away
often (a Python ``parse_float``, a 0.5 ms switch interval while it runs), the cyclic garbage
collector is paused while the parsed document is alive, GEOS is called through the shapely
functions that release the GIL, and tiles are clipped recursively (halving blocks of tiles)
instead of clipping each tile from the whole geometry.
"""

from __future__ import annotations

import dataclasses
import gc
import hashlib
import json
import logging
import math
import pickle
import subprocess
import sys
import threading
import time
from collections.abc import Iterator
from contextlib import contextmanager
from dataclasses import dataclass, field
from operator import itemgetter
from pathlib import Path
from typing import Any, TypeVar

import cv2
import numpy as np
import numpy.typing as npt
import shapely
from pydantic import BaseModel, ValidationError
from shapely.geometry import MultiPolygon, Polygon, box
from shapely.geometry.base import BaseGeometry
from shapely.strtree import STRtree
from shapely.validation import explain_validity

from service.geometry import DriveSide, SiteProjection
from service.mapfile import FeatureEnvelope, MapEnvelope

log = logging.getLogger(__name__)
_M = TypeVar("_M", bound=BaseModel)

DEFAULT_BITMAP_PIXEL_SIZE_M = 0.5
TILE_SIZE_M = 50.0


@dataclass(frozen=True)
class Bitmap:
    """A north-up raster of the drivable area: ``mask[row, col]`` is 255 where drivable.

    Pixel (row, col) covers x ∈ [x0 + col·p, x0 + (col+1)·p), y ∈ (y_top − (row+1)·p, y_top − row·p].
    """

    mask: npt.NDArray[np.uint8]
    x0_m: float
    y_top_m: float
    pixel_size_m: float
    #: the mask box-filtered to a raster's pixel size, by (raster pixel / bitmap pixel), filled on first use
    #: (``service.raster.coverage_bitmap``)
    coverage: dict[float, npt.NDArray[np.uint8]] = field(default_factory=dict, repr=False, compare=False, hash=False)

    @property
    def nbytes(self) -> int:
        return int(self.mask.nbytes + sum(a.nbytes for a in self.coverage.values()))

    def site_to_pixel(self) -> npt.NDArray[np.float64]:
        """3x3: site frame (m) → continuous bitmap coordinates (col, row)."""
        s = 1.0 / self.pixel_size_m
        return np.array([[s, 0.0, -self.x0_m * s], [0.0, -s, self.y_top_m * s], [0.0, 0.0, 1.0]])


@dataclass(frozen=True)
class MapRepair:
    """An invalid feature geometry repaired on load (``shapely.make_valid``, polygonal parts kept)."""

    feature: int  # index in the file's ``features``
    geometry_type: str  # "Polygon" or "MultiPolygon"
    reason: str  # GEOS ``explain_validity``, e.g. "Self-intersection[20 20]"
    area_before_m2: float  # area of the invalid geometry as ``buffer(0)`` reads it, m²
    area_after_m2: float  # area of the repaired geometry, m²

    def summary(self) -> dict[str, Any]:
        return {"feature": self.feature, "reason": self.reason, "area_before_m2": self.area_before_m2,
                "area_after_m2": self.area_after_m2}


@dataclass
class SiteMap:
    """One loaded site, site frame throughout."""

    site_id: str
    name: str
    origin_lon_deg: float
    origin_lat_deg: float
    drive_side: DriveSide
    projection: SiteProjection
    drivable: BaseGeometry
    bounds_m: tuple[float, float, float, float]  # min_x, min_y, max_x, max_y of the drivable area
    bitmap: Bitmap
    source: str = ""
    file_sha256: str = ""  # SHA-256 of the map file's bytes, hex
    version: str | None = None  # the file's optional site.version
    warnings: list[str] = field(default_factory=list)
    repairs: list[MapRepair] = field(default_factory=list)
    # seconds per loading stage (read, json, validate, union, bitmap, tiles), for logs and bench/bench_maps.py
    load_timings_s: dict[str, float] = field(default_factory=dict, repr=False, compare=False)
    _tiles: list[BaseGeometry] = field(default_factory=list, repr=False)
    _tile_tree: STRtree | None = field(default=None, repr=False)
    # GEOS prepared geometries are not thread-safe (libgeos/geos#825): shapely releases the GIL, and two
    # threads testing the same prepared ``drivable`` at once crash the process (seen under load). Every
    # prepared-geometry predicate on ``drivable`` holds this lock; the calls are short (well under a ms).
    geos_lock: threading.Lock = field(default_factory=threading.Lock, repr=False, compare=False)

    def __getstate__(self) -> dict[str, Any]:  # a lock does not pickle (e.g. to a DataLoader worker)
        state = dict(self.__dict__)
        state.pop("geos_lock", None)
        return state

    def __setstate__(self, state: dict[str, Any]) -> None:
        self.__dict__.update(state)
        self.geos_lock = threading.Lock()
        shapely.prepare(self.drivable)

    def covers(self, geoms: Any) -> npt.NDArray[np.bool_]:
        """``shapely.covers(drivable, geoms)``, element-wise, under :attr:`geos_lock`."""
        with self.geos_lock:
            return np.asarray(shapely.covers(self.drivable, geoms), dtype=bool)

    def __post_init__(self) -> None:
        shapely.prepare(self.drivable)
        if not self._tiles:
            t0 = time.perf_counter()
            self._tiles = _make_tiles(self.drivable, TILE_SIZE_M)
            self._tile_tree = STRtree(self._tiles) if self._tiles else None
            self.load_timings_s["tiles"] = time.perf_counter() - t0

    def tiles_in(self, window: BaseGeometry) -> list[BaseGeometry]:
        """Pieces of the drivable geometry (≤ ``TILE_SIZE_M`` square each) that touch ``window``."""
        if self._tile_tree is None:
            return []
        idx = self._tile_tree.query(window)
        return [self._tiles[i] for i in sorted(int(i) for i in idx)]

    def contains_xy(self, x_m: npt.ArrayLike, y_m: npt.ArrayLike) -> npt.NDArray[np.bool_]:
        """Whether site-frame points are on drivable ground (boundary counts as drivable)."""
        with self.geos_lock:
            return np.asarray(shapely.intersects_xy(self.drivable, x_m, y_m), dtype=bool)

    def in_bounds(self, x_m: float, y_m: float, margin_m: float = 0.0) -> bool:
        """Whether a point lies inside the site's bounding box grown by ``margin_m``."""
        x0, y0, x1, y1 = self.bounds_m
        return (x0 - margin_m) <= x_m <= (x1 + margin_m) and (y0 - margin_m) <= y_m <= (y1 + margin_m)

    @property
    def map_version(self) -> dict[str, Any]:
        """What every answer and ``GET /v1/sites`` say about the map used: the file's sha256 and its own version."""
        return {"sha256": self.file_sha256, "version": self.version}

    def matches_version(self, wanted: str) -> bool:
        """Whether a request's ``map_version`` names this map: its file's sha256 (hex, any case) or its version."""
        return wanted.lower() == self.file_sha256 or (self.version is not None and wanted == self.version)

    def summary(self) -> dict[str, Any]:
        """What ``GET /v1/sites`` shows."""
        return {
            "id": self.site_id,
            "map_version": self.map_version,
            "name": self.name,
            "origin": {"lon": self.origin_lon_deg, "lat": self.origin_lat_deg},
            "drive_side": self.drive_side,
            "bounds_m": list(self.bounds_m),
            "drivable_area_m2": float(self.drivable.area),
            "repaired": bool(self.repairs),
            "repairs": [r.summary() for r in self.repairs],
        }


def _make_tiles(geom: BaseGeometry, tile_m: float) -> list[BaseGeometry]:
    """``geom`` clipped to each cell of a ``tile_m`` grid from its lower-left bounds; cells with area, column-major.

    Clipped recursively: a block of cells is halved along its longer side and each half clipped from
    the block's piece, so every vertex is clipped O(log cells) times rather than once per cell (clipping
    each cell from the whole geometry was O(cells × vertices): 12 s for a 1 M-vertex, 2000-tile site).
    Block edges are grid lines computed as ``x0 + i * tile_m``, the same floats as each cell's own edges.
    """
    if geom.is_empty:
        return []
    x0, y0, x1, y1 = geom.bounds
    nx = max(1, math.ceil((x1 - x0) / tile_m))
    ny = max(1, math.ceil((y1 - y0) / tile_m))

    def clip(piece: BaseGeometry, i0: int, i1: int, j0: int, j1: int) -> BaseGeometry | None:
        out = shapely.clip_by_rect(piece, x0 + i0 * tile_m, y0 + j0 * tile_m, x0 + i1 * tile_m, y0 + j1 * tile_m)
        return None if out.is_empty or not out.area > 0 else out

    tiles: dict[tuple[int, int], BaseGeometry] = {}
    root = clip(geom, 0, nx, 0, ny) if nx * ny == 1 else geom
    work: list[tuple[BaseGeometry, int, int, int, int]] = [(root, 0, nx, 0, ny)] if root is not None else []
    while work:
        piece, i0, i1, j0, j1 = work.pop()
        if i1 - i0 == 1 and j1 - j0 == 1:
            tiles[(i0, j0)] = piece
            continue
        if i1 - i0 >= j1 - j0:
            im = (i0 + i1) // 2
            halves = ((i0, im, j0, j1), (im, i1, j0, j1))
        else:
            jm = (j0 + j1) // 2
            halves = ((i0, i1, j0, jm), (i0, i1, jm, j1))
        for h in halves:
            part = clip(piece, *h)
            if part is not None:
                work.append((part, *h))
    return [tiles[k] for k in sorted(tiles)]


def polygon_rings(geom: BaseGeometry) -> list[npt.NDArray[np.float64]]:
    """All exterior and interior rings (each (n, 2), site frame) of a (Multi)Polygon or collection."""
    rings: list[npt.NDArray[np.float64]] = []
    for poly in iter_polygons(geom):
        rings.append(np.asarray(poly.exterior.coords, dtype=np.float64))
        rings.extend(np.asarray(r.coords, dtype=np.float64) for r in poly.interiors)
    return rings


def iter_polygons(geom: BaseGeometry) -> list[Polygon]:
    """The polygons inside any geometry (other parts ignored)."""
    if isinstance(geom, Polygon):
        return [] if geom.is_empty else [geom]
    if hasattr(geom, "geoms"):
        out: list[Polygon] = []
        for g in geom.geoms:
            out.extend(iter_polygons(g))
        return out
    return []


def fill_geometry(
    mask: npt.NDArray[np.uint8], geom: BaseGeometry, pixel_from_site: npt.NDArray[np.float64], value: int = 255
) -> None:
    """Draw a polygonal geometry into ``mask`` in place; ``pixel_from_site`` is 3x3 to continuous (u, v).

    One ``cv2.fillPoly`` call per polygon (exterior + holes, even-odd), so overlapping
    polygons never punch holes in each other. Sub-pixel precision via 8 fractional bits.
    """
    shift = 8
    scale = float(1 << shift)
    for poly in iter_polygons(geom):
        rings = [np.asarray(poly.exterior.coords, dtype=np.float64)]
        rings.extend(np.asarray(r.coords, dtype=np.float64) for r in poly.interiors)
        pts = []
        for ring in rings:
            uv = ring @ pixel_from_site[:2, :2].T + pixel_from_site[:2, 2]
            # cv2 treats integer coordinates as pixel centres; continuous pixel (c, r) covers [c, c+1).
            pts.append(np.round((uv - 0.5) * scale).astype(np.int32).reshape(-1, 1, 2))
        cv2.fillPoly(mask, pts, color=value, lineType=cv2.LINE_8, shift=shift)


def render_bitmap(geom: BaseGeometry, pixel_size_m: float, margin_m: float = 0.0) -> Bitmap:
    """Pre-render ``geom`` (site frame) into a north-up drivable bitmap."""
    if not (math.isfinite(pixel_size_m) and pixel_size_m > 0):
        raise ValueError(f"bitmap pixel_size_m {pixel_size_m!r} must be a positive number")
    x0, y0, x1, y1 = geom.bounds
    x0 -= margin_m
    y0 -= margin_m
    x1 += margin_m
    y1 += margin_m
    w = max(1, math.ceil((x1 - x0) / pixel_size_m))
    h = max(1, math.ceil((y1 - y0) / pixel_size_m))
    if w * h > 2_000_000_000:
        raise ValueError(f"site of {x1 - x0:.0f} x {y1 - y0:.0f} m is too large for a {pixel_size_m} m bitmap")
    bm = Bitmap(mask=np.zeros((h, w), dtype=np.uint8), x0_m=x0, y_top_m=y1, pixel_size_m=pixel_size_m)
    fill_geometry(bm.mask, geom, bm.site_to_pixel())
    return bm


# ----------------------------------------------------------------------------- validation


class MapError(ValueError):
    """A map file that breaks the contract. The message names the file, the feature and the problem."""


def _err(source: str, where: str, problem: str) -> MapError:
    return MapError(f"{source}: {where}: {problem}")


def _envelope(model: type[_M], doc: Any, source: str, where: str | None) -> _M:
    """``doc`` validated by one of :mod:`service.mapfile`'s models; the first problem as a :class:`MapError` naming
    its JSON path and the bad value."""
    try:
        return model.model_validate(doc)
    except ValidationError as exc:
        e = exc.errors(include_url=False)[0]
        path = ".".join(str(p) for p in e["loc"]) or "document"
        value = e.get("input")
        msg = _ENVELOPE_MESSAGES.get((path, e["type"]))
        if msg is None:
            shown = "" if isinstance(value, (dict, list)) or e["type"] == "missing" else f", got {value!r}"
            msg = f"{e['msg']}{shown}"
        raise _err(source, f"{where}.{path}" if where else path, msg.format(value=value)) from None


#: Where the validator's own words would not tell a map author what the contract wants.
_ENVELOPE_MESSAGES = {
    ("site", "missing"): "the foreign member 'site' {{id, name, origin, drive_side}} is missing",
    ("site.origin", "missing"): "must be {{'lon': …, 'lat': …}} (the site frame's origin, degrees), missing",
    ("site.id", "string_pattern_mismatch"): "{value!r} is not a site id (letters, digits, '_', '.', '-'; ≤ 64)",
    ("site.id", "string_type"): "{value!r} is not a site id (letters, digits, '_', '.', '-'; ≤ 64)",
}


def _check_position(source: str, where: str, pos: Any) -> tuple[float, float]:
    if not isinstance(pos, (list, tuple)) or len(pos) < 2:
        raise _err(source, where, f"position {pos!r} is not [lon, lat]")
    lon, lat = pos[0], pos[1]
    if not all(isinstance(v, (int, float)) and not isinstance(v, bool) for v in (lon, lat)):
        raise _err(source, where, f"position {pos!r} has non-numeric coordinates")
    lon_f, lat_f = float(lon), float(lat)
    if not (math.isfinite(lon_f) and -180.0 <= lon_f <= 180.0):
        raise _err(source, where, f"longitude {lon!r} is outside [-180, 180]")
    if not (math.isfinite(lat_f) and -90.0 <= lat_f <= 90.0):
        raise _err(source, where, f"latitude {lat!r} is outside [-90, 90]")
    return lon_f, lat_f


_CHUNK = 32768  # positions per vectorised check: each C-level pass holds the GIL ~1 ms
_POSITION_TYPES = frozenset((list, tuple))
_NUMBER_TYPES = frozenset((float, int))  # exact types: bool (an int subclass) and "1.5" are refused
_lon_of, _lat_of = itemgetter(0), itemgetter(1)


def _positions_fast(part: list[Any]) -> npt.NDArray[np.float64] | None:
    """(n, 2) lon/lat of ``part`` when every position passes :func:`_check_position`; ``None`` when unsure.

    C-level passes only (``map``/``set``/numpy): positions must be exactly lists or tuples, lon and lat
    exactly ``float`` or ``int`` (extra elements, an altitude, are ignored as before), and finite and in
    range. ``None`` never means an error by itself: the caller then runs the exact per-vertex check.
    """
    if not set(map(type, part)) <= _POSITION_TYPES:
        return None
    try:
        lon = list(map(_lon_of, part))
        lat = list(map(_lat_of, part))  # IndexError: a position shorter than 2
    except IndexError:
        return None
    if not (set(map(type, lon)) | set(map(type, lat))) <= _NUMBER_TYPES:
        return None
    out = np.empty((len(part), 2), dtype=np.float64)
    try:
        out[:, 0] = lon
        out[:, 1] = lat
    except OverflowError:  # an int beyond float range: the per-vertex check says what it said before
        return None
    lo, la = out[:, 0], out[:, 1]
    if not bool(np.all((lo >= -180.0) & (lo <= 180.0) & (la >= -90.0) & (la <= 90.0))):  # NaN fails too
        return None
    return out


def _ring_positions(source: str, where: str, ring: list[Any]) -> npt.NDArray[np.float64]:
    """Validated (n, 2) lon/lat of a ring; raises the same :class:`MapError` as checking vertex by vertex.

    Chunks are checked in order, so the first chunk the fast check refuses holds the first bad vertex;
    the per-vertex check runs on that chunk only and names it (file, feature, ring, vertex, value).
    """
    chunks: list[npt.NDArray[np.float64]] = []
    for start in range(0, len(ring), _CHUNK):
        part = ring[start : start + _CHUNK]
        pts = _positions_fast(part)
        if pts is None:
            pts = np.array(
                [_check_position(source, f"{where}[{start + k}]", p) for k, p in enumerate(part)], dtype=np.float64
            )
        chunks.append(pts)
    return chunks[0] if len(chunks) == 1 else np.concatenate(chunks)


def _ring_to_site(source: str, where: str, ring: Any, proj: SiteProjection) -> npt.NDArray[np.float64]:
    if not isinstance(ring, list) or len(ring) < 4:
        raise _err(source, where, f"a linear ring needs at least 4 positions, got {len(ring) if isinstance(ring, list) else ring!r}")
    pts = _ring_positions(source, where, ring)
    if not np.array_equal(pts[0], pts[-1]):
        raise _err(source, where, f"ring is not closed: first {pts[0].tolist()} != last {pts[-1].tolist()}")
    x, y = proj.to_site(pts[:, 0], pts[:, 1])
    return np.stack([x, y], axis=1)


def _polygon_from_coords(source: str, where: str, coords: Any, proj: SiteProjection) -> Polygon:
    if not isinstance(coords, list) or not coords:
        raise _err(source, where, "Polygon needs a non-empty list of rings")
    rings = [_ring_to_site(source, f"{where}.coordinates[{i}]", r, proj) for i, r in enumerate(coords)]
    return Polygon(rings[0], rings[1:])


def _feature_geometry(
    source: str, index: int, feat: Any, proj: SiteProjection, repair: bool, warnings: list[str],
    repairs: list[MapRepair],
) -> tuple[str, BaseGeometry]:
    where = f"features[{index}]"
    env = _envelope(FeatureEnvelope, feat, source, where)
    cls = env.properties.class_
    gtype = env.geometry.type
    coords = env.geometry.coordinates
    if gtype == "Polygon":
        shape: BaseGeometry = _polygon_from_coords(source, f"{where}.geometry", coords, proj)
    else:
        shape = MultiPolygon(
            [_polygon_from_coords(source, f"{where}.geometry.coordinates[{i}]", c, proj) for i, c in enumerate(coords)]
        )
    if not shapely.is_valid(shape):  # the function releases the GIL; the property (a scalar fast path) does not
        why = explain_validity(shape)
        if not repair:
            raise _err(source, where, f"invalid {gtype} ({why})")
        fixed = shapely.make_valid(shape)
        polys = iter_polygons(fixed)
        fixed_poly = MultiPolygon(polys) if polys else Polygon()
        if fixed_poly.is_empty or fixed_poly.area <= 0:
            raise _err(source, where, f"invalid {gtype} ({why}) cannot be repaired into an area")
        fix = MapRepair(index, str(gtype), why, float(shape.buffer(0).area), float(fixed_poly.area))
        msg = (
            f"{source}: {where}: repaired invalid {gtype} ({why}); area {fix.area_before_m2:.1f} m² "
            f"-> {fix.area_after_m2:.1f} m²"
        )
        log.warning(msg)
        warnings.append(msg)
        repairs.append(fix)
        shape = fixed_poly
    if shape.is_empty or shape.area <= 0:
        raise _err(source, where, f"{gtype} encloses no area")
    return str(cls), shape


def parse_site_map(
    doc: Any,
    source: str = "<map>",
    *,
    bitmap_pixel_size_m: float = DEFAULT_BITMAP_PIXEL_SIZE_M,
    repair: bool = True,
    file_sha256: str | None = None,
) -> SiteMap:
    """Validate a parsed GeoJSON document and build the :class:`SiteMap`. Raises :class:`MapError`.

    ``file_sha256``: the hash of the file the document was read from (:func:`load_site_map` passes it); a document
    built in memory gets the hash of its canonical JSON text (sorted keys, compact)."""
    if not isinstance(doc, dict):
        raise _err(source, "document", f"top level must be a JSON object, got {type(doc).__name__}")
    env = _envelope(MapEnvelope, doc, source, None)
    site_id = env.site.id
    lon0, lat0 = env.site.origin.lon, env.site.origin.lat
    drive_side = env.site.drive_side
    name = env.site.name if env.site.name is not None else site_id
    features = env.features
    proj = SiteProjection(lon0, lat0)
    warnings: list[str] = []
    repairs: list[MapRepair] = []
    drivable: list[BaseGeometry] = []
    blocked: list[BaseGeometry] = []
    t0 = time.perf_counter()
    for i, feat in enumerate(features):
        cls, shape = _feature_geometry(source, i, feat, proj, repair, warnings, repairs)
        (drivable if cls == "drivable" else blocked).append(shape)
    if not drivable:
        raise _err(source, "features", "no 'drivable' feature: the drivable area is empty")
    t1 = time.perf_counter()
    area = shapely.unary_union(drivable)
    if blocked:
        area = shapely.difference(area, shapely.unary_union(blocked))  # as is_valid: the function frees the GIL
    polys = iter_polygons(area)
    area = MultiPolygon(polys) if len(polys) != 1 else polys[0]
    if area.is_empty or area.area <= 1.0:
        raise _err(source, "features", "drivable area is empty after removing non_drivable features")
    t2 = time.perf_counter()
    bm = render_bitmap(area, bitmap_pixel_size_m, margin_m=2.0 * bitmap_pixel_size_m)
    t3 = time.perf_counter()
    bx0, by0, bx1, by1 = area.bounds
    return SiteMap(
        site_id=site_id,
        name=name,
        origin_lon_deg=lon0,
        origin_lat_deg=lat0,
        drive_side=drive_side,
        projection=proj,
        drivable=area,
        bounds_m=(float(bx0), float(by0), float(bx1), float(by1)),
        bitmap=bm,
        source=source,
        file_sha256=file_sha256 if file_sha256 is not None else hashlib.sha256(
            json.dumps(doc, sort_keys=True, separators=(",", ":")).encode()).hexdigest(),
        version=env.site.version,
        warnings=warnings,
        repairs=repairs,
        load_timings_s={"validate": t1 - t0, "union": t2 - t1, "bitmap": t3 - t2},
    )


def _parse_float(text: str) -> float:
    # A Python-level parse_float makes the C JSON scanner run bytecode once per number, where the
    # interpreter can hand the GIL to a waiting thread (after a switch interval): a 30 MB map then stalls
    # other threads for milliseconds, not for the whole parse (0.3-0.8 s). Costs ~0.1 s per million positions.
    return float(text)


@contextmanager
def _gc_paused() -> Iterator[None]:
    """Pause the cyclic GC while a large parsed document is alive.

    A parsed map is millions of lists; with the collector on, the parse re-traverses them again and
    again (a 1 M-vertex map parsed in 0.75 s instead of 0.26 s), each full collection holding the GIL
    for ~0.1 s. A JSON tree has no reference cycles and is freed by reference counting.
    """
    was_enabled = gc.isenabled()
    gc.disable()
    try:
        yield
    finally:
        if was_enabled:
            gc.enable()


_switch_lock = threading.Lock()
_switch_users = 0
_switch_saved_s = 0.005


@contextmanager
def _short_switch_interval(seconds: float = 0.0005) -> Iterator[None]:
    """Shorten the interpreter's switch interval (default 5 ms) while a GIL-bound step runs.

    During the JSON parse the loading thread runs bytecode all the time; every time another thread
    gives the GIL up for a C call it then waits a whole switch interval to get it back, so a request
    with a few dozen such hand-offs took 10-50 ms longer. With 0.5 ms it does not notice. Process-wide,
    so kept short and restored; overlapping loads share one setting and the last one restores it.
    """
    global _switch_users, _switch_saved_s
    with _switch_lock:
        if _switch_users == 0:
            _switch_saved_s = sys.getswitchinterval()
            sys.setswitchinterval(min(seconds, _switch_saved_s))
        _switch_users += 1
    try:
        yield
    finally:
        with _switch_lock:
            _switch_users -= 1
            if _switch_users == 0:
                sys.setswitchinterval(_switch_saved_s)


def _free_gradually(doc: Any) -> None:
    """Empty a parsed (valid) map document ring by ring, in slices, so that no single deallocation
    holds the GIL for long (freeing a 1 M-position document at once takes ~40 ms)."""
    features = doc.get("features") if isinstance(doc, dict) else None
    while isinstance(features, list) and features:
        feat = features.pop()
        geom = feat.get("geometry") if isinstance(feat, dict) else None
        coords = geom.get("coordinates") if isinstance(geom, dict) else None
        stack = [coords]
        while stack:
            node = stack.pop()
            if not isinstance(node, list) or not node:
                continue
            if isinstance(node[0], list) and node[0] and isinstance(node[0][0], list):
                stack.extend(node)  # rings of a polygon, polygons of a multipolygon
                node.clear()
            else:  # a ring: positions
                while node:
                    del node[-_CHUNK:]


def load_site_map(path: str | Path, **kwargs: Any) -> SiteMap:
    """Read and validate one ``.geojson`` map file (see :func:`parse_site_map`)."""
    p = Path(path)
    t0 = time.perf_counter()
    try:
        raw = p.read_bytes()
        sha = hashlib.sha256(raw).hexdigest()  # the map's version (hashlib frees the GIL on large buffers)
        text = raw.decode("utf-8")  # one 30 MB str: ~15 ms with the GIL (allocation), unavoidable
        del raw
    except OSError as exc:
        raise MapError(f"{p}: cannot read: {exc.strerror or exc}") from exc
    except UnicodeDecodeError as exc:
        raise MapError(f"{p}: not valid JSON: {exc}") from exc
    t1 = time.perf_counter()
    with _gc_paused():
        try:
            with _short_switch_interval():
                doc = json.loads(text, parse_float=_parse_float)
        except json.JSONDecodeError as exc:
            raise MapError(f"{p}: not valid JSON: {exc}") from exc
        del text
        t2 = time.perf_counter()
        try:
            sm = parse_site_map(doc, str(p), file_sha256=sha, **kwargs)
            with _short_switch_interval():
                _free_gradually(doc)
        finally:
            doc = None  # not kept alive by a MapError's traceback
    sm.load_timings_s = {"read": t1 - t0, "json": t2 - t1, **sm.load_timings_s}
    log.debug("loaded %s in %.2f s (%s)", p, time.perf_counter() - t0,
              ", ".join(f"{k} {v:.2f} s" for k, v in sm.load_timings_s.items()))
    return sm


def load_maps_dir(folder: str | Path, **kwargs: Any) -> dict[str, SiteMap]:
    """Load every ``*.geojson`` in ``folder`` (sorted). Duplicate site ids and an empty folder are errors."""
    d = Path(folder)
    if not d.is_dir():
        raise MapError(f"{d}: maps folder does not exist")
    files = sorted(d.glob("*.geojson"))
    if not files:
        raise MapError(f"{d}: no *.geojson map files")
    sites: dict[str, SiteMap] = {}
    for f in files:
        sm = load_site_map(f, **kwargs)
        if sm.site_id in sites:
            raise MapError(f"{f}: site.id: duplicate site id {sm.site_id!r}, also in {sites[sm.site_id].source}")
        sites[sm.site_id] = sm
    return sites


# ----------------------------------------------------------------------------- loading in a child process


def _payload(sm: SiteMap) -> dict[str, Any]:
    """A loaded site as plain data (bytes, numbers, strings) for the parent of a loader process."""
    bm = sm.bitmap
    return {
        "site_id": sm.site_id, "name": sm.name, "origin_lon_deg": sm.origin_lon_deg, "origin_lat_deg": sm.origin_lat_deg,
        "drive_side": sm.drive_side, "bounds_m": sm.bounds_m, "source": sm.source, "warnings": sm.warnings,
        "file_sha256": sm.file_sha256, "version": sm.version,
        "repairs": [dataclasses.asdict(r) for r in sm.repairs], "load_timings_s": sm.load_timings_s,
        "drivable_wkb": shapely.to_wkb(sm.drivable),
        "tiles_wkb": shapely.to_wkb(np.array(sm._tiles, dtype=object)).tolist() if sm._tiles else [],
        "bitmap": (bm.mask.tobytes(), bm.mask.shape, bm.x0_m, bm.y_top_m, bm.pixel_size_m),
    }


def _from_payload(p: dict[str, Any]) -> SiteMap:
    """The :class:`SiteMap` of a :func:`_payload`. The geometry is decoded with shapely's vectorised ``from_wkb``,
    which releases the GIL, so building a large site here does not stall the threads serving requests."""
    drivable = shapely.from_wkb(np.array([p["drivable_wkb"]], dtype=object))[0]
    tiles = list(shapely.from_wkb(np.array(p["tiles_wkb"], dtype=object))) if p["tiles_wkb"] else []
    raw, shape, x0, y_top, pixel = p["bitmap"]
    bitmap = Bitmap(mask=np.frombuffer(raw, dtype=np.uint8).reshape(shape), x0_m=x0, y_top_m=y_top, pixel_size_m=pixel)
    return SiteMap(
        site_id=p["site_id"], name=p["name"], origin_lon_deg=p["origin_lon_deg"], origin_lat_deg=p["origin_lat_deg"],
        drive_side=p["drive_side"], projection=SiteProjection(p["origin_lon_deg"], p["origin_lat_deg"]),
        drivable=drivable, bounds_m=tuple(p["bounds_m"]), bitmap=bitmap, source=p["source"], warnings=p["warnings"],
        file_sha256=p["file_sha256"], version=p["version"],
        repairs=[MapRepair(**r) for r in p["repairs"]], load_timings_s=p["load_timings_s"],
        _tiles=tiles, _tile_tree=STRtree(tiles) if tiles else None,
    )


def load_maps_dir_isolated(folder: str | Path, timeout_s: float = 600.0) -> dict[str, SiteMap]:
    """:func:`load_maps_dir` in a child process (``python -m service.maps FOLDER``), for reloads while serving.

    Parsing and validating a large map is mostly bytecode holding the GIL; in a child process it cannot slow the
    threads serving requests. The child sends the validated sites back as bytes (geometry as WKB, the bitmap raw),
    which are decoded here with GIL-releasing calls. Same checks, same :class:`MapError` texts; the child's
    warnings (map repairs) are logged here. Memory: the child's peak (≈ 15x the largest file while it parses)
    counts against the container's limit while it runs.
    """
    cmd = [sys.executable, "-m", "service.maps", str(folder)]
    try:
        done = subprocess.run(cmd, capture_output=True, timeout=timeout_s, check=False)
    except subprocess.TimeoutExpired:
        raise MapError(f"{folder}: loading the maps took longer than {timeout_s:g} s") from None
    if done.returncode != 0:
        lines = done.stderr.decode("utf-8", "replace").strip().splitlines()
        if done.returncode == 2 and lines:
            raise MapError(lines[-1])
        raise MapError(f"{folder}: the map loader process failed (exit {done.returncode}): {' | '.join(lines[-3:])}")
    sites = {p["site_id"]: _from_payload(p) for p in pickle.loads(done.stdout)}  # our own child's output
    for sm in sites.values():
        for w in sm.warnings:
            log.warning(w)
    return sites


def _loader_main(argv: list[str]) -> int:
    """``python -m service.maps FOLDER``: load FOLDER, write the sites' payloads (pickle) to stdout.

    Exit 2 with the :class:`MapError` text as the last stderr line when a file breaks the contract.
    """
    logging.disable(logging.CRITICAL)  # the parent logs the warnings it gets back
    try:
        sites = load_maps_dir(argv[0])
    except MapError as exc:
        print(str(exc).replace("\n", " "), file=sys.stderr)
        return 2
    sys.stdout.buffer.write(pickle.dumps([_payload(sm) for sm in sites.values()], protocol=pickle.HIGHEST_PROTOCOL))
    sys.stdout.buffer.flush()
    return 0


__all__ = [
    "Bitmap",
    "MapError",
    "MapRepair",
    "SiteMap",
    "box",
    "fill_geometry",
    "load_maps_dir",
    "load_maps_dir_isolated",
    "load_site_map",
    "parse_site_map",
    "polygon_rings",
    "render_bitmap",
]


if __name__ == "__main__":
    sys.exit(_loader_main(sys.argv[1:]))
