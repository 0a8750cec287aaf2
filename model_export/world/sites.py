"""Procedural open-pit mine sites: road-network graph, drivable polygons, GeoJSON map, PNG.

Frames and units: everything is in the **site frame** (metres, +x east, +y north, origin at
the site's ``origin``) unless a name says otherwise. The GeoJSON writer projects to WGS84
lon/lat degrees with :class:`service.geometry.SiteProjection` (DESIGN.md §3, §4).

How a site is drawn (all randomness from ``numpy.random.default_rng(seed)``):

1. **Pit**: a circular pit of radius ``rho0``. The in-pit ramp (one edge, ``is_ramp``) starts
   at the ``pit_exit`` node on the rim and zig-zags down the wall: legs are arcs concentric
   with the pit, joined by 1–3 exact 180° hairpins of centreline radius 15–25 m. It ends at
   the pit-floor junction; 1–5 ``load_pad`` nodes on the floor / benches hang off it.
2. **Haul network**: dumps / crusher (1–3), further load pads and the odd ``road_end``
   (workshop, parking) are placed outside the pit and joined to the network one by one,
   farthest first: each new road leaves an existing road at a new junction (mostly acute
   Y, some T), or an existing junction (making a four-way). Roads are cubic Béziers with
   low-frequency meanders; curvature is checked (centreline radius ≥ max(16 m, half-width
   + 6 m)) and no road comes within ``GAP_M`` of another except at its junctions.
3. Parallel roads (a loop a few tens of metres beside a long road), roadside pads on short
   spurs and, on some sites, one roundabout.
4. Geometry: each road is a polygon between its ragged left / right boundaries (offsets of
   the centreline along its normals by the per-sample half-widths: width drifting ±10–20 %
   over 30–100 m plus 0.3–1 m roughness at 3–10 m wavelength). Junctions get a disk of clear
   radius ``Node.radius_m``, corners are filleted by a local morphological closing, pads are
   irregular blobs. Stockpiles (on pads), berm islands (in Y-junction gores) and roundabout
   islands are ``non_drivable`` holes that keep clear of every road's full width.

Guarantees the driver model can rely on (checked by ``tests/test_world_sites.py``):
every edge centreline runs node centre to node centre, sampled every ~1.25 m, and the full
road width along it is drivable (except inside a roundabout island, see ``Node``); the disk
of ``radius_m`` round every junction / pad / pit-exit node is drivable and hole-free; every
leaf node is a pad (kind in ``PAD_KINDS``), pads have a clear radius ≥ 28 m.
"""

from __future__ import annotations

import json
import math
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Literal

import cv2
import numpy as np
import numpy.typing as npt
import shapely
from shapely.geometry import LineString, Point, Polygon
from shapely.geometry.base import BaseGeometry
from shapely.geometry.polygon import orient

from model_export.world.roadnet import PAD_KINDS, Edge, Node, NodeKind, RoadNetwork, Site
from service.geometry import SiteProjection
from service.maps import iter_polygons

FloatArray = npt.NDArray[np.float64]

STEP_M = 1.25  # centreline sample spacing
GAP_M = 10.0  # minimum clear ground between two roads that do not meet
JUNCTION_ZONE_M = 30.0  # largest junction clear radius (used for spacing while building)
MIN_RADIUS_M = 16.0  # centreline radius limit away from switchback hairpins
PAD_MIN_CLEAR_M = 28.0  # every pad keeps at least this clear radius
ASYM = 0.06  # left/right asymmetry of the half-widths (fraction)
TWO_LANE_WIDTH_M = (14.0, 50.0)
ONE_LANE_WIDTH_M = (8.0, 12.0)
HAIRPIN_RADIUS_M = (15.0, 25.0)


# ----------------------------------------------------------------------------- regions, names


@dataclass(frozen=True)
class _Region:
    name: str
    lon: tuple[float, float]
    lat: tuple[float, float]
    drive_side: Literal["right", "left"]
    weight: float


REGIONS: tuple[_Region, ...] = (
    _Region("Pilbara, Western Australia", (116.8, 120.2), (-23.2, -21.6), "left", 1.0),
    _Region("Goldfields, Western Australia", (121.0, 121.9), (-31.2, -30.4), "left", 0.6),
    _Region("Bowen Basin, Queensland", (148.0, 149.3), (-23.4, -21.8), "left", 0.4),
    _Region("Northern Cape, South Africa", (22.8, 23.3), (-28.2, -27.2), "left", 0.3),
    _Region("Jiangxi, China", (114.6, 117.4), (26.2, 29.0), "right", 1.0),
    _Region("Inner Mongolia, China", (109.5, 119.5), (40.5, 45.0), "right", 1.0),
    _Region("Atacama, Chile", (-69.8, -68.6), (-24.8, -21.2), "right", 1.0),
    _Region("Minas Gerais, Brazil", (-44.2, -43.1), (-20.4, -19.2), "right", 0.8),
    _Region("Sudbury, Ontario", (-81.3, -80.8), (46.35, 46.75), "right", 0.5),
    _Region("Arizona, USA", (-111.5, -109.5), (31.8, 33.6), "right", 0.5),
)
_SYL_A = ("Kar", "Mun", "Yan", "Bel", "Tor", "Wir", "Ost", "Cal", "Ner", "Quil", "Dar", "Mar", "Pel", "Zha", "Hal")
_SYL_B = ("ra", "do", "li", "ga", "ton", "ja", "mi", "ro", "wa", "shan", "no", "ku", "te", "ba")
_SYL_C = ("Ridge", "Hill", "Creek", "Flats", "Range", "Valley", "Downs", "Mesa", "Peak", "Basin")


# ----------------------------------------------------------------------------- small helpers


def _unit(v: FloatArray) -> FloatArray:
    n = float(np.hypot(v[0], v[1]))
    return v / n if n > 1e-12 else np.array([1.0, 0.0])


def _rot(v: FloatArray, ang_rad: float) -> FloatArray:
    c, s = math.cos(ang_rad), math.sin(ang_rad)
    return np.array([c * v[0] - s * v[1], s * v[0] + c * v[1]])


def _angle_between(u: FloatArray, v: FloatArray) -> float:
    """Unsigned angle (rad) between two unit vectors."""
    return float(math.acos(max(-1.0, min(1.0, float(u[0] * v[0] + u[1] * v[1])))))


def _cross(u: FloatArray, v: FloatArray) -> float:
    return float(u[0] * v[1] - u[1] * v[0])


def _arclength(pts: FloatArray) -> FloatArray:
    """Cumulative arc length (N,) in metres of an (N, 2) polyline."""
    d = np.hypot(*np.diff(pts, axis=0).T)
    return np.concatenate([[0.0], np.cumsum(d)])


def _resample(pts: FloatArray, step_m: float = STEP_M) -> FloatArray:
    """Resample an (N, 2) polyline to (nearly) uniform spacing ≤ ``step_m``; ends kept exactly."""
    d = np.hypot(*np.diff(pts, axis=0).T)
    keep = np.concatenate([[True], d > 1e-9])
    pts = pts[keep]
    s = _arclength(pts)
    n = max(2, int(math.ceil(s[-1] / step_m)) + 1)
    si = np.linspace(0.0, s[-1], n)
    out = np.stack([np.interp(si, s, pts[:, 0]), np.interp(si, s, pts[:, 1])], axis=1)
    out[0], out[-1] = pts[0], pts[-1]
    return out


def _tangents(cl: FloatArray) -> FloatArray:
    """Unit tangents (N, 2) of a polyline (central differences)."""
    g = np.gradient(cl, axis=0)
    n = np.hypot(g[:, 0], g[:, 1])[:, None]
    return g / np.maximum(n, 1e-12)


def local_radius_m(cl: FloatArray, window: int = 4) -> FloatArray:
    """Radius of curvature (m) over windows of ``window`` segments (≈5 m), one per window start.

    ``inf`` where straight. Robust to the sub-metre jitter of a sampled curve.
    """
    seg = np.diff(cl, axis=0)
    if len(seg) <= window:
        return np.full(1, np.inf)
    hd = np.unwrap(np.arctan2(seg[:, 1], seg[:, 0]))
    ln = np.hypot(seg[:, 0], seg[:, 1])
    cs = np.concatenate([[0.0], np.cumsum(ln)])
    mid = 0.5 * (cs[:-1] + cs[1:])
    dth = np.abs(hd[window:] - hd[:-window])
    ds = mid[window:] - mid[:-window]
    with np.errstate(divide="ignore"):
        return np.where(dth > 1e-9, ds / np.maximum(dth, 1e-12), np.inf)


def find_switchbacks(cl: FloatArray, max_radius_m: float = 30.0) -> list[tuple[int, int, float]]:
    """Hairpins of a centreline: (start index, end index, mean radius m) of each ≥170° turn.

    A hairpin is a maximal run where the local radius is below ``max_radius_m`` and whose
    heading changes by at least 170° in one sense; its mean radius is arc length / angle.
    """
    r = local_radius_m(cl, window=4)
    seg = np.diff(cl, axis=0)
    hd = np.unwrap(np.arctan2(seg[:, 1], seg[:, 0]))
    tight = r < max_radius_m
    out: list[tuple[int, int, float]] = []
    i, n = 0, len(tight)
    s = _arclength(cl)
    while i < n:
        if not tight[i]:
            i += 1
            continue
        j = i
        while j + 1 < n and tight[j + 1]:
            j += 1
        a, b = i, min(j + 4, len(hd) - 1)
        ang = abs(float(hd[b] - hd[a]))
        if ang >= math.radians(170.0):
            out.append((a, b + 1, float((s[b] - s[a + 1]) / ang) if ang > 0 else math.inf))
        i = j + 1
    return out


def _noise(rng: np.random.Generator, s: FloatArray, lam_lo: float, lam_hi: float, n: int = 3) -> FloatArray:
    """Smooth noise in [-1, 1] along arc length ``s`` (m): sum of ``n`` sinusoids, wavelengths in range."""
    lam = rng.uniform(lam_lo, lam_hi, n)
    ph = rng.uniform(0.0, 2.0 * math.pi, n)
    amp = rng.uniform(0.5, 1.0, n)
    v = np.zeros_like(s)
    for k in range(n):
        v += amp[k] * np.sin(2.0 * math.pi * s / lam[k] + ph[k])
    return v / float(amp.sum())


def _periodic_noise(rng: np.random.Generator, theta: FloatArray, perim_m: float, lam_lo: float, lam_hi: float,
                    n: int = 3) -> FloatArray:
    """Like :func:`_noise` but periodic in ``theta`` (whole cycles round a closed outline)."""
    cyc = np.maximum(1, np.round(perim_m / rng.uniform(lam_lo, lam_hi, n)))
    ph = rng.uniform(0.0, 2.0 * math.pi, n)
    amp = rng.uniform(0.5, 1.0, n)
    v = np.zeros_like(theta)
    for k in range(n):
        v += amp[k] * np.sin(cyc[k] * theta + ph[k])
    return v / float(amp.sum())


_polygonal = iter_polygons  # the one polygon walker, shared with the map loader


def _valid(g: BaseGeometry) -> BaseGeometry:
    if g.is_valid:
        return g
    polys = _polygonal(shapely.make_valid(g))
    return shapely.unary_union(polys) if polys else Polygon()


# ----------------------------------------------------------------------------- widths


@dataclass(frozen=True)
class _WidthSpec:
    """How wide a road is: base total width (m), drift fraction, edge roughness (m), clip range."""

    lanes: int
    base_m: float
    drift: float
    rough_m: float
    lo_m: float  # clip range of the smooth total width (already inset by the roughness)
    hi_m: float

    @property
    def hw_max_m(self) -> float:
        return 0.5 * min(self.hi_m, self.base_m * (1 + self.drift)) * (1 + ASYM) + self.rough_m

    @property
    def min_radius_m(self) -> float:
        return max(MIN_RADIUS_M, self.hw_max_m + 6.0)


def _width_spec(rng: np.random.Generator, lanes: int, max_total_m: float | None = None) -> _WidthSpec:
    if lanes == 2:
        lo, hi = TWO_LANE_WIDTH_M
        base, rough = rng.uniform(24.0, 42.0), rng.uniform(0.3, 1.0)
    else:
        lo, hi = ONE_LANE_WIDTH_M
        base, rough = rng.uniform(9.3, 10.7), rng.uniform(0.3, 0.5)
    lo_e, hi_e = lo + 2 * rough, hi - 2 * rough
    if max_total_m is not None:
        hi_e = max(lo_e, min(hi_e, max_total_m - 2 * rough))
    base = float(np.clip(base, lo_e, hi_e))
    return _WidthSpec(lanes, base, float(rng.uniform(0.10, 0.20)), float(rough), lo_e, hi_e)


def _width_profile(rng: np.random.Generator, spec: _WidthSpec, s: FloatArray) -> tuple[FloatArray, FloatArray]:
    """Left / right half-widths (m) along arc length ``s``: drifting width plus ragged edges."""
    w = np.clip(spec.base_m * (1.0 + spec.drift * _noise(rng, s, 60.0, 200.0)), spec.lo_m, spec.hi_m)
    asym = ASYM * _noise(rng, s, 80.0, 300.0)
    hl = 0.5 * w * (1.0 + asym) + spec.rough_m * _noise(rng, s, 3.0, 10.0, n=4)
    hr = 0.5 * w * (1.0 - asym) + spec.rough_m * _noise(rng, s, 3.0, 10.0, n=4)
    return hl, hr


# ----------------------------------------------------------------------------- the generator


@dataclass
class _PadShape:
    poly: Polygon
    theta: FloatArray  # (M,) outline angles
    r_m: FloatArray  # (M,) outline radii (incl. roughness)
    r_max_m: float


class _Gen:
    """Mutable state while one site is drawn. Node ``zone`` radii are the spacing radii."""

    def __init__(self, rng: np.random.Generator, width_m: float, height_m: float,
                 pad_radius_m: tuple[float, float] = (38.0, 56.0)) -> None:
        self.rng = rng
        self.pad_radius_m = pad_radius_m
        self.W, self.H = width_m, height_m
        self.scale = float(np.clip(min(width_m, height_m) / 1800.0, 0.6, 1.3))
        self.nodes: dict[int, Node] = {}
        self.zone: dict[int, float] = {}
        self.ngroup: dict[int, str] = {}
        self.edges: dict[int, Edge] = {}
        self.egroup: dict[int, str] = {}
        self.ehw: dict[int, float] = {}
        self.corr: dict[int, BaseGeometry] = {}
        self.pads: dict[int, _PadShape] = {}
        self._nid = 0
        self._eid = 0
        self.margin = 40.0
        self.haul_keepout: BaseGeometry = Polygon()
        self.p_y = float(rng.uniform(0.6, 0.9))  # share of Y (vs T) branches
        self.p_four = float(rng.uniform(0.1, 0.35))  # chance a branch may start at a 3-way junction
        self.meander = float(rng.uniform(0.6, 1.0))
        self.ring_nodes: dict[int, float] = {}  # roundabout node -> island radius

    # ---- bookkeeping
    def add_node(self, xy: FloatArray, kind: NodeKind, zone_m: float, group: str) -> int:
        nid = self._nid
        self._nid += 1
        self.nodes[nid] = Node(nid, (float(xy[0]), float(xy[1])), kind, 0.0)
        self.zone[nid] = zone_m
        self.ngroup[nid] = group
        return nid

    def remove_node(self, nid: int) -> None:
        for d in (self.nodes, self.zone, self.ngroup, self.pads):
            d.pop(nid, None)

    def xy(self, nid: int) -> FloatArray:
        return np.asarray(self.nodes[nid].xy_m, dtype=np.float64)

    def _register(self, e: Edge, group: str) -> int:
        self.edges[e.edge_id] = e
        self.egroup[e.edge_id] = group
        hw = float(max(e.half_width_left_m.max(), e.half_width_right_m.max()))
        self.ehw[e.edge_id] = hw
        self.corr[e.edge_id] = LineString(e.centerline_m).simplify(0.5).buffer(hw + 0.5 * GAP_M, quad_segs=4)
        return e.edge_id

    def add_edge(self, a: int, b: int, cl: FloatArray, spec: _WidthSpec, group: str, is_ramp: bool = False) -> int:
        cl = cl.copy()
        cl[0], cl[-1] = self.xy(a), self.xy(b)
        hl, hr = _width_profile(self.rng, spec, _arclength(cl))
        eid = self._eid
        self._eid += 1
        return self._register(Edge(eid, a, b, cl, hl, hr, spec.lanes, is_ramp), group)

    def split(self, eid: int, k: int) -> int:
        """Split edge ``eid`` at sample ``k`` with a new junction node; returns the node id."""
        e = self.edges.pop(eid)
        group = self.egroup.pop(eid)
        self.corr.pop(eid)
        self.ehw.pop(eid)
        nid = self.add_node(e.centerline_m[k], "junction", JUNCTION_ZONE_M, group)
        for lo, hi, a, b in ((0, k + 1, e.a, nid), (k, len(e.centerline_m), nid, e.b)):
            new_id = self._eid
            self._eid += 1
            self._register(
                Edge(new_id, a, b, e.centerline_m[lo:hi].copy(), e.half_width_left_m[lo:hi].copy(),
                     e.half_width_right_m[lo:hi].copy(), e.lanes, e.is_ramp), group)
        return nid

    def degree(self, nid: int) -> int:
        return sum(1 for e in self.edges.values() if nid in (e.a, e.b))

    def departures(self, nid: int) -> list[FloatArray]:
        """Unit directions in which the incident edges leave ``nid`` (measured ~15 m out)."""
        out = []
        p = self.xy(nid)
        for e in self.edges.values():
            if nid not in (e.a, e.b):
                continue
            cl = e.centerline_m if e.a == nid else e.centerline_m[::-1]
            out.append(_unit(cl[min(len(cl) - 1, 12)] - p))
        return out

    def conflicts(self, geom: BaseGeometry, skip_edges: set[int] | frozenset[int] = frozenset(),
                  skip_nodes: set[int] | frozenset[int] = frozenset()) -> bool:
        """Whether ``geom`` touches any road corridor or node zone (each grown by GAP/2)."""
        if geom.is_empty:
            return False
        for eid, c in self.corr.items():
            if eid not in skip_edges and c.intersects(geom):
                return True
        for nid, r in self.zone.items():
            if nid in skip_nodes:
                continue
            if Point(self.nodes[nid].xy_m).buffer(r + 0.5 * GAP_M, quad_segs=8).intersects(geom):
                return True
        return False

    def junction_clear(self, eid: int, k: int, skip_nodes: set[int] | frozenset[int] = frozenset()) -> bool:
        """Whether a new junction at sample ``k`` of edge ``eid`` has room: its zone touches no other
        road, node, or a far part of the same edge (a neighbouring ramp leg, say)."""
        e = self.edges[eid]
        q = e.centerline_m[k]
        if self.conflicts(Point(q).buffer(JUNCTION_ZONE_M + 0.5 * GAP_M), skip_edges={eid}, skip_nodes=skip_nodes):
            return False
        s = _arclength(e.centerline_m)
        far = np.abs(s - s[k]) > JUNCTION_ZONE_M + 60.0
        if np.any(far):
            dmin = float(np.min(np.hypot(*(e.centerline_m[far] - q).T)))
            if dmin < JUNCTION_ZONE_M + self.ehw[eid] + GAP_M:
                return False
        return True

    def inside(self, pts: FloatArray, pad_m: float) -> bool:
        m = self.margin + pad_m
        return bool(np.all(np.abs(pts[:, 0]) <= 0.5 * self.W - m) and np.all(np.abs(pts[:, 1]) <= 0.5 * self.H - m))

    # ---- curves
    def curve(self, p0: FloatArray, t0: FloatArray, p1: FloatArray, t1: FloatArray, meander: float,
              min_radius_m: float) -> FloatArray | None:
        """A smooth road p0 → p1 leaving along ``t0``, arriving along ``t1`` (unit vectors), or None.

        A cubic Bézier plus low-frequency lateral meanders that vanish (with their slope) at the
        ends; amplitudes and end angles shrink on retry until the radius limit holds.
        """
        rng = self.rng
        chord = p1 - p0
        dist = float(np.hypot(*chord))
        if dist < 1.0:
            return None
        cdir = chord / dist
        amps = rng.uniform(-1.0, 1.0, 3) * np.array([0.14, 0.07, 0.035]) * dist * meander
        if dist < 150.0:
            amps *= dist / 150.0
        h0, h1 = rng.uniform(0.28, 0.40, 2) * dist
        n = max(64, int(dist / 0.5))
        t = np.linspace(0.0, 1.0, n)[:, None]
        for attempt in range(6):
            c0, c1, c2, c3 = p0, p0 + h0 * t0, p1 - h1 * t1, p1
            mt = 1.0 - t
            pts = mt**3 * c0 + 3 * mt**2 * t * c1 + 3 * mt * t**2 * c2 + t**3 * c3
            der = 3 * mt**2 * (c1 - c0) + 6 * mt * t * (c2 - c1) + 3 * t**2 * (c3 - c2)
            nrm = np.stack([-der[:, 1], der[:, 0]], axis=1) / np.maximum(np.hypot(der[:, 0], der[:, 1]), 1e-9)[:, None]
            tt = t[:, 0]
            off = sum(amps[k] * np.sin((k + 1) * math.pi * tt) for k in range(3)) * np.sin(math.pi * tt)
            cl = _resample(pts + nrm * np.asarray(off)[:, None])
            if float(local_radius_m(cl).min()) >= min_radius_m:
                return cl
            amps *= 0.5
            t0 = _unit(t0 + 0.6 * cdir)
            t1 = _unit(t1 + 0.6 * cdir)
            if attempt >= 3:
                amps *= 0.0
        return None

    # ---- pads
    def pad_shape(self, c: FloatArray) -> _PadShape:
        rng = self.rng
        r_mean = float(rng.uniform(*self.pad_radius_m))
        harm = float(rng.uniform(0.06, 0.15))
        rough = float(rng.uniform(0.3, 1.0))
        perim = 2 * math.pi * r_mean
        m = max(64, int(perim / STEP_M))
        th = np.linspace(0.0, 2 * math.pi, m, endpoint=False)
        w = rng.uniform(0.2, 1.0, 4)
        w = w / w.sum() * harm
        r = np.full(m, r_mean)
        for i, k in enumerate((2, 3, 4, 5)):
            r += r_mean * w[i] * np.cos(k * th + rng.uniform(0, 2 * math.pi))
        r += rough * _periodic_noise(rng, th, perim, 3.0, 10.0, 4)
        pts = c + np.stack([r * np.cos(th), r * np.sin(th)], axis=1)
        return _PadShape(Polygon(pts), th, r, float(r.max()))

    def place_pad(self, kind: NodeKind, sampler: Any, group: str, min_sep_m: float,
                  keepout: BaseGeometry | None = None, tries: int = 60) -> int | None:
        """Place a pad node where its blob (plus GAP/2) is clear of everything; None if no room."""
        for _ in range(tries):
            c = np.asarray(sampler(), dtype=np.float64)
            shape = self.pad_shape(c)
            if not self.inside(c[None, :], shape.r_max_m):
                continue
            zone = Point(c).buffer(shape.r_max_m + 0.5 * GAP_M, quad_segs=8)
            if keepout is not None and zone.intersects(keepout):
                continue
            if any(float(np.hypot(*(c - self.xy(n)))) < min_sep_m for n in self.nodes if self.nodes[n].kind in PAD_KINDS):
                continue
            if self.conflicts(zone):
                continue
            nid = self.add_node(c, kind, shape.r_max_m, group)
            self.pads[nid] = shape
            return nid
        return None

    # ---- connecting a pad to the network
    def edge_ok(self, cl: FloatArray, hw_m: float, near: list[tuple[FloatArray, float]], skip_nodes: set[int],
                group: str) -> bool:
        if not self.inside(cl, hw_m):
            return False
        test = LineString(cl).simplify(0.5).buffer(hw_m + 0.5 * GAP_M, quad_segs=4)
        if group == "haul" and test.intersects(self.haul_keepout):
            return False
        for c, r in near:
            test = test.difference(Point(c).buffer(r, quad_segs=8))
        return not self.conflicts(test, skip_nodes=skip_nodes)

    def connect(self, term: int, groups: tuple[str, ...], lanes: int | None = None, max_tries: int = 14) -> bool:
        """Join pad ``term`` to the network by a new road; True on success."""
        rng = self.rng
        p = self.xy(term)
        y_mode = rng.random() < self.p_y
        allow_four = rng.random() < self.p_four
        lanes = lanes if lanes is not None else (2 if rng.random() < 0.85 else 1)
        spec = _width_spec(rng, lanes)
        cands: list[tuple[float, str, int, int]] = []
        node_xy = {n: self.xy(n) for n in self.nodes if n != term}
        for eid, e in self.edges.items():
            if self.egroup[eid] not in groups:
                continue
            cl = e.centerline_m
            s = _arclength(cl)
            lo = self.zone[e.a] + JUNCTION_ZONE_M + 25.0
            hi = s[-1] - (self.zone[e.b] + JUNCTION_ZONE_M + 25.0)
            if hi <= lo:
                continue
            if e.is_ramp:  # bench / floor roads leave the ramp only below its last hairpin
                sb = find_switchbacks(cl)
                if sb:
                    lo = max(lo, float(s[sb[-1][1]]) + JUNCTION_ZONE_M + 30.0)
                    if hi <= lo:
                        continue
            rad = local_radius_m(cl)
            tang = _tangents(cl)
            for k in np.searchsorted(s, np.arange(lo, hi, 12.0)):
                k = int(min(k, len(cl) - 2))
                if float(rad[max(0, min(len(rad) - 1, k - 2))]) < 80.0:
                    continue
                q = cl[k]
                d = p - q
                dist = float(np.hypot(*d))
                if dist < 90.0:
                    continue
                t = tang[k] if float(np.dot(tang[k], d)) >= 0 else -tang[k]
                phi = _angle_between(t, d / dist)
                pen = ((phi - math.radians(45)) / math.radians(45)) ** 2 if y_mode else \
                    ((phi - math.radians(90)) / math.radians(60)) ** 2
                cands.append((dist * (1.0 + 0.8 * pen), "edge", eid, k))
        for nid, nd in self.nodes.items():
            if nid == term or self.ngroup[nid] not in groups:
                continue
            deg = self.degree(nid)
            ok = (nd.kind == "pit_exit" and deg < 3) or (nd.kind == "junction" and (
                (self.ngroup[nid] == "floor" and deg < 4) or (allow_four and deg == 3)))
            if ok:
                cands.append((float(np.hypot(*(p - node_xy[nid]))) * 1.1, "node", nid, -1))
        cands.sort(key=lambda c: c[0])
        for _, what, ident, k in cands[:max_tries]:
            if what == "edge":
                cl0 = self.edges[ident].centerline_m
                q = cl0[k]
                if any(float(np.hypot(*(q - xy))) < self.zone[n] + JUNCTION_ZONE_M + 15.0 for n, xy in node_xy.items()):
                    continue
                if not self.junction_clear(ident, k, skip_nodes={term}):
                    continue
                tk = _tangents(cl0)[k]
                d = _unit(p - q)
                t = tk if float(np.dot(tk, d)) >= 0 else -tk
                phi = _angle_between(t, d)
                if y_mode:
                    dep = float(np.clip(phi, math.radians(30), math.radians(60)))
                else:
                    dep = phi if phi < math.radians(50) else float(rng.uniform(math.radians(75), math.radians(90)))
                t0 = _rot(t, dep if _cross(t, d) >= 0 else -dep)
            else:
                q = node_xy[ident]
                t0 = _unit(p - q)
                if any(_angle_between(t0, dv) < math.radians(55) for dv in self.departures(ident)):
                    continue
            t1 = _rot(_unit(p - q), float(rng.uniform(-0.35, 0.35)))
            road = self.curve(q, t0, p, t1, self.meander * float(rng.uniform(0.5, 1.0)), spec.min_radius_m)
            if road is None:
                continue
            near = [(q, JUNCTION_ZONE_M + 60.0)]
            if not self.edge_ok(road, spec.hw_max_m, near, {term}, self.ngroup[term]):
                continue
            jn = self.split(ident, k) if what == "edge" else ident
            self.add_edge(jn, term, road, spec, self.ngroup[term])
            return True
        return False

    # ---- the pit and its ramp
    def build_pit(self, n_load: int) -> int:
        """Pit, switchback ramp, floor junction and floor load pads. Returns how many load pads were placed."""
        rng = self.rng
        R = float(rng.uniform(16.0, 24.0))
        half = 0.5 * min(self.W, self.H) - self.margin - 30.0
        rho0 = float(min(half, max(rng.uniform(230.0, 380.0) * self.scale, 170.0 + 2 * R)))
        nh = int(rng.integers(1, 4))
        while nh > 1 and rho0 - 2 * R * nh < 150.0:
            nh -= 1
        # pit centre: anywhere the pit fits, biased away from the site centre
        ax, ay = 0.5 * self.W - rho0 - self.margin - 20.0, 0.5 * self.H - rho0 - self.margin - 20.0
        ctr = np.array([rng.uniform(0.3, 1.0) * ax * rng.choice([-1, 1]), rng.uniform(0.0, 1.0) * ay * rng.choice([-1, 1])])
        self.pit_centre, self.pit_radius = ctr, rho0
        lanes = 2 if rng.random() < 0.75 else 1
        spec = _width_spec(rng, lanes, max_total_m=2.0 * (R - 4.0))
        leg = float(rng.uniform(170.0, 300.0) * self.scale)
        dalpha = leg / rho0
        a0 = float(rng.uniform(0.0, 2 * math.pi))
        sig = float(rng.choice([-1.0, 1.0]))
        # pit exit: put it on the rim side facing the site centre, so haul roads leave inward
        a0 = math.atan2(-ctr[1], -ctr[0]) - sig * 0.5 * dalpha + float(rng.uniform(-0.5, 0.5))

        def er(a: float) -> FloatArray:
            return np.array([math.cos(a), math.sin(a)])

        def ea(a: float) -> FloatArray:
            return np.array([-math.sin(a), math.cos(a)])

        pts: list[FloatArray] = []
        lead = float(rng.uniform(R + JUNCTION_ZONE_M + 45.0, R + JUNCTION_ZONE_M + 90.0)) / rho0
        for k in range(nh + 1):
            rho = rho0 - 2 * R * k
            sk = sig if k % 2 == 0 else -sig
            a_start = a0 if k % 2 == 0 else a0 + sig * dalpha
            span = dalpha * (float(rng.uniform(0.45, 0.8)) if k == nh else 1.0)
            if k == 0:
                a_start -= sig * lead
                span += lead
            aa = a_start + sk * np.linspace(0.0, span, max(8, int(span * rho / 0.25)))
            pts.append(ctr + rho * np.stack([np.cos(aa), np.sin(aa)], axis=1))
            if k < nh:
                a_end = a_start + sk * span
                c = ctr + (rho - R) * er(a_end)
                dtrav = sk * ea(a_end)
                ph = np.linspace(0.0, math.pi, max(16, int(math.pi * R / 0.25)))[:, None]
                pts.append(c + R * (np.cos(ph) * er(a_end) + np.sin(ph) * dtrav))
        # run-out: from the last leg turn in towards the pit centre, then straight onto the floor
        end = pts[-1][-1]
        d = _unit(pts[-1][-1] - pts[-1][-2])
        inward = _unit(ctr - end)
        turn = 1.0 if _cross(d, inward) > 0 else -1.0
        rt = float(rng.uniform(40.0, 60.0))
        ct = end + rt * _rot(d, turn * math.pi / 2)
        ang = float(rng.uniform(math.radians(60), math.radians(85)))
        ph = np.linspace(0.0, ang, max(8, int(ang * rt / 0.25)))
        r0 = end - ct
        arc = ct + np.stack([np.cos(turn * ph) * r0[0] - np.sin(turn * ph) * r0[1],
                             np.sin(turn * ph) * r0[0] + np.cos(turn * ph) * r0[1]], axis=1)
        pts.append(arc)
        d2 = _unit(arc[-1] - arc[-2])
        run = float(rng.uniform(40.0, 70.0))
        pts.append(arc[-1] + np.linspace(0.0, run, max(4, int(run / 0.25)))[:, None] * d2)
        ramp = _resample(np.concatenate(pts))
        p_exit = self.add_node(ramp[0], "pit_exit", JUNCTION_ZONE_M, "haul")
        r_floor = float(rng.uniform(28.0, 36.0))
        f = self.add_node(ramp[-1], "junction", r_floor + 4.0, "floor")
        self.ramp_radius = R
        self.add_edge(p_exit, f, ramp, spec, "ramp", is_ramp=True)
        self.floor_node, self.floor_radius = f, r_floor
        self.exit_dir = _unit(-(ramp[8] - ramp[0]))
        # turn the exit direction outward (away from the pit centre) by 15–35°
        outward = _unit(ramp[0] - ctr)
        s = 1.0 if _cross(self.exit_dir, outward) > 0 else -1.0
        self.exit_dir = _rot(self.exit_dir, s * float(rng.uniform(math.radians(15), math.radians(35))))
        self.haul_keepout = Point(ctr).buffer(rho0 + 25.0).difference(Point(ramp[0]).buffer(JUNCTION_ZONE_M + 70.0))
        # floor / bench load pads
        inner = rho0 - 45.0

        def sampler() -> FloatArray:
            rr = inner * math.sqrt(float(rng.uniform(0.0, 1.0)))
            aa = float(rng.uniform(0, 2 * math.pi))
            return ctr + rr * er(aa)

        placed = 0
        want = min(n_load, int(rng.integers(2, 6)))
        for _ in range(want + 3):
            if placed >= want:
                break
            pad = self.place_pad("load_pad", sampler, "floor", min_sep_m=110.0)
            if pad is None:
                continue
            if placed == 0:
                ok = self._connect_direct(f, pad, "floor")
            else:
                ok = self.connect(pad, ("floor", "ramp"), lanes=2 if rng.random() < 0.6 else 1)
            if ok:
                placed += 1
            else:
                self.remove_node(pad)
        return placed

    def _connect_direct(self, a: int, term: int, group: str, t0: FloatArray | None = None) -> bool:
        rng = self.rng
        pa, pb = self.xy(a), self.xy(term)
        dirs = self.departures(a)
        for _ in range(6):
            spec = _width_spec(rng, 2)
            base = t0 if t0 is not None else _unit(pb - pa)
            t0i = _rot(base, float(rng.uniform(-0.3, 0.3))) if t0 is None else base
            if any(_angle_between(t0i, dv) < math.radians(55) for dv in dirs):
                continue
            t1 = _rot(_unit(pb - pa), float(rng.uniform(-0.35, 0.35)))
            cl = self.curve(pa, t0i, pb, t1, self.meander, spec.min_radius_m)
            if cl is None:
                continue
            if self.edge_ok(cl, spec.hw_max_m, [(pa, self.zone[a] + 60.0)], {term}, group):
                self.add_edge(a, term, cl, spec, group)
                return True
        return False

    # ---- haul terminals
    def site_sampler(self) -> Any:
        rng = self.rng

        def f() -> FloatArray:
            return np.array([rng.uniform(-0.5, 0.5) * self.W, rng.uniform(-0.5, 0.5) * self.H])
        return f

    def place_far(self, kind: NodeKind, group: str, min_sep_m: float, ref: FloatArray, lo_m: float, hi_m: float) -> int | None:
        """Place a pad whose distance from ``ref`` is within [lo, hi] m (favouring far)."""
        rng = self.rng
        base = self.site_sampler()

        def f() -> FloatArray:
            best, score = base(), -1.0
            for _ in range(12):
                c = base()
                dd = float(np.hypot(*(c - ref)))
                sc = dd * float(rng.uniform(0.7, 1.0)) if lo_m <= dd <= hi_m else -dd
                if sc > score:
                    best, score = c, sc
            return best
        return self.place_pad(kind, f, group, min_sep_m, keepout=self.haul_keepout)

    # ---- parallel roads
    def add_parallel(self) -> bool:
        rng = self.rng
        eids = [e for e in self.edges if self.egroup[e] == "haul" and _arclength(self.edges[e].centerline_m)[-1] > 450.0]
        if not eids:
            return False
        for _ in range(8):
            eid = int(rng.choice(eids))
            e = self.edges[eid]
            cl = e.centerline_m
            s = _arclength(cl)
            L = float(s[-1])
            length = float(rng.uniform(260.0, 600.0))
            lo = self.zone[e.a] + JUNCTION_ZONE_M + 40.0
            hi = L - self.zone[e.b] - JUNCTION_ZONE_M - 40.0 - length
            if hi <= lo:
                length = L - self.zone[e.a] - self.zone[e.b] - 2 * JUNCTION_ZONE_M - 80.0
                if length < 220.0:
                    continue
                hi = lo + 1.0
            s1 = float(rng.uniform(lo, hi))
            k1 = int(np.searchsorted(s, s1))
            k2 = int(np.searchsorted(s, s1 + length))
            if k2 >= len(cl) - 2 or k2 - k1 < 50:
                continue
            spec = _width_spec(rng, 2 if rng.random() < 0.7 else 1)
            dist = self.ehw[eid] + spec.hw_max_m + GAP_M + float(rng.uniform(0.0, 40.0))
            lt = float(rng.uniform(max(70.0, 1.6 * dist), max(90.0, 2.4 * dist)))
            lt = min(lt, 0.45 * (s[k2] - s[k1]))
            x = s[k1:k2 + 1] - s[k1]
            tot = x[-1]
            prof = np.ones_like(x)
            up, dn = x < lt, x > tot - lt
            prof[up] = 1 - (1 - x[up] / lt) ** 2
            prof[dn] = 1 - (1 - (tot - x[dn]) / lt) ** 2
            side = float(rng.choice([-1.0, 1.0]))
            tang = _tangents(cl[k1:k2 + 1])
            nrm = np.stack([-tang[:, 1], tang[:, 0]], axis=1)
            par = _resample(cl[k1:k2 + 1] + side * dist * prof[:, None] * nrm)
            if float(local_radius_m(par).min()) < spec.min_radius_m:
                continue
            q1, q2 = cl[k1], cl[k2]
            others = {n: self.xy(n) for n in self.nodes}
            if any(float(np.hypot(*(q - xy))) < self.zone[n] + JUNCTION_ZONE_M + 15.0 for q in (q1, q2) for n, xy in others.items()):
                continue
            near = [(q1, JUNCTION_ZONE_M + 60.0), (q2, JUNCTION_ZONE_M + 60.0)]
            if not self.edge_ok(par, spec.hw_max_m, near, set(), "haul"):
                continue
            if not (self.junction_clear(eid, k1) and self.junction_clear(eid, k2)):
                continue
            j2 = self.split(eid, k2)
            first = next(i for i, ed in self.edges.items() if ed.b == j2 and ed.a == e.a and len(ed.centerline_m) == k2 + 1)
            j1 = self.split(first, k1)
            self.add_edge(j1, j2, par, spec, "haul")
            return True
        return False

    # ---- cross links (loops between two roads)
    def _edge_points(self, eid: int, spacing_m: float) -> list[tuple[int, FloatArray, FloatArray]]:
        """(index, point, tangent) every ``spacing_m`` along edge ``eid``, clear of its end junctions."""
        e = self.edges[eid]
        cl = e.centerline_m
        s = _arclength(cl)
        lo = self.zone[e.a] + JUNCTION_ZONE_M + 25.0
        hi = float(s[-1]) - (self.zone[e.b] + JUNCTION_ZONE_M + 25.0)
        if hi <= lo:
            return []
        rad = local_radius_m(cl)
        tang = _tangents(cl)
        out = []
        for k in np.searchsorted(s, np.arange(lo, hi, spacing_m)):
            k = int(min(k, len(cl) - 2))
            if float(rad[max(0, min(len(rad) - 1, k - 2))]) >= 80.0:
                out.append((k, cl[k], tang[k]))
        return out

    def add_link(self) -> bool:
        """A road between two points of the haul network that are close in space but far apart by road."""
        rng = self.rng
        eids = [e for e in self.edges if self.egroup[e] == "haul"]
        pts = [(eid, k, q, t) for eid in eids for k, q, t in self._edge_points(eid, 25.0)]
        if len(pts) < 2:
            return False
        for _ in range(25):
            i, j = (int(v) for v in rng.choice(len(pts), 2, replace=False))
            e1, k1, q1, t1 = pts[i]
            e2, k2, q2, t2 = pts[j]
            d = q2 - q1
            dist = float(np.hypot(*d))
            if not (180.0 <= dist <= 650.0 * self.scale) or (e1 == e2 and abs(k1 - k2) * STEP_M < 2.5 * dist):
                continue
            du = d / dist
            a1 = t1 if float(np.dot(t1, du)) >= 0 else -t1
            a2 = t2 if float(np.dot(t2, du)) >= 0 else -t2
            if _angle_between(a1, du) < math.radians(25) or _angle_between(a2, du) < math.radians(25):
                continue  # too parallel: a link would run along the road
            dep1 = float(np.clip(_angle_between(a1, du), math.radians(35), math.radians(80)))
            dep2 = float(np.clip(_angle_between(a2, du), math.radians(35), math.radians(80)))
            s0 = _rot(a1, dep1 if _cross(a1, du) >= 0 else -dep1)
            s1 = _rot(a2, -dep2 if _cross(a2, du) >= 0 else dep2)
            spec = _width_spec(rng, 2 if rng.random() < 0.75 else 1)
            cl = self.curve(q1, s0, q2, s1, self.meander * 0.7, spec.min_radius_m)
            if cl is None:
                continue
            others = {n: self.xy(n) for n in self.nodes}
            if any(float(np.hypot(*(q - xy))) < self.zone[n] + JUNCTION_ZONE_M + 15.0 for q in (q1, q2) for n, xy in others.items()):
                continue
            near = [(q1, JUNCTION_ZONE_M + 60.0), (q2, JUNCTION_ZONE_M + 60.0)]
            if not self.edge_ok(cl, spec.hw_max_m, near, set(), "haul"):
                continue
            if not (self.junction_clear(e1, k1) and self.junction_clear(e2, k2)):
                continue
            ja = self.split(e1, k1)
            # e2 may have been e1 (now split in two): find the edge that holds q2
            hold = next((eid, int(np.argmin(np.hypot(*(ed.centerline_m - q2).T)))) for eid, ed in self.edges.items()
                        if self.egroup[eid] == "haul" and float(np.min(np.hypot(*(ed.centerline_m - q2).T))) < 1e-6)
            jb = self.split(hold[0], hold[1])
            self.add_edge(ja, jb, cl, spec, "haul")
            return True
        return False

    # ---- roadside pads
    def add_roadside_pad(self) -> bool:
        rng = self.rng
        eids = [e for e in self.edges if self.egroup[e] == "haul"]
        for _ in range(10):
            if not eids:
                return False
            eid = int(rng.choice(eids))
            e = self.edges[eid]
            cl = e.centerline_m
            s = _arclength(cl)
            lo = self.zone[e.a] + JUNCTION_ZONE_M + 30.0
            hi = float(s[-1]) - self.zone[e.b] - JUNCTION_ZONE_M - 30.0
            if hi <= lo:
                continue
            k = int(np.searchsorted(s, rng.uniform(lo, hi)))
            t = _tangents(cl)[k]
            side = float(rng.choice([-1.0, 1.0]))
            nrm = side * np.array([-t[1], t[0]])
            shape_r = 60.0
            c = cl[k] + nrm * (self.ehw[eid] + shape_r + GAP_M + float(rng.uniform(2.0, 25.0)))
            kind: NodeKind = "road_end"
            pad = self.place_pad(kind, lambda c=c: c, "haul", min_sep_m=150.0, keepout=self.haul_keepout, tries=1)
            if pad is None:
                continue
            if self.connect(pad, ("haul",), lanes=1 if rng.random() < 0.6 else 2, max_tries=6):
                self.nodes[pad].kind = "road_end"
                return True
            self.remove_node(pad)
        return False

    # ---- roundabout
    def make_roundabout(self) -> bool:
        rng = self.rng
        for nid in [int(n) for n in rng.permutation(sorted(self.nodes))]:
            nd = self.nodes[nid]
            if nd.kind != "junction" or self.ngroup[nid] != "haul" or self.degree(nid) < 3:
                continue
            deps = self.departures(nid)
            if min(_angle_between(u, v) for i, u in enumerate(deps) for v in deps[i + 1:]) < math.radians(50):
                continue
            r_out = float(rng.uniform(30.0, 38.0))
            inc = {e for e, ed in self.edges.items() if nid in (ed.a, ed.b)}
            if self.conflicts(Point(nd.xy_m).buffer(r_out + 8.0), skip_edges=inc, skip_nodes={nid}):
                continue
            nd.kind = "roundabout"
            self.ring_nodes[nid] = float(rng.uniform(10.0, 14.0))
            nd.radius_m = r_out
            return True
        return False


# ----------------------------------------------------------------------------- geometry assembly


def _road_polygon(e: Edge) -> BaseGeometry:
    cl = e.centerline_m
    t = _tangents(cl)
    n = np.stack([-t[:, 1], t[:, 0]], axis=1)
    left = cl + n * e.half_width_left_m[:, None]
    right = cl - n * e.half_width_right_m[:, None]
    return _valid(Polygon(np.concatenate([left, right[::-1]])))


def _disk_blob(rng: np.random.Generator, c: FloatArray, r_clear_m: float) -> Polygon:
    """An irregular disk whose boundary never comes inside ``r_clear_m`` of ``c``."""
    rough = float(rng.uniform(0.3, 1.0))
    harm = float(rng.uniform(0.02, 0.07))
    r_mean = (r_clear_m + 0.5 + rough) / (1.0 - harm) + float(rng.uniform(0.0, 3.0))
    perim = 2 * math.pi * r_mean
    m = max(48, int(perim / STEP_M))
    th = np.linspace(0.0, 2 * math.pi, m, endpoint=False)
    r = r_mean * (1.0 + harm * np.cos(2 * th + rng.uniform(0, 6.3)) * 0.6 + harm * 0.4 * np.cos(3 * th + rng.uniform(0, 6.3)))
    r += rough * _periodic_noise(rng, th, perim, 3.0, 10.0, 4)
    return Polygon(c + np.stack([r * np.cos(th), r * np.sin(th)], axis=1))


def _assemble(g: _Gen) -> tuple[list[BaseGeometry], list[BaseGeometry], BaseGeometry]:
    """Drivable parts, non-drivable parts and the resulting drivable area; sets node radii."""
    rng = g.rng
    fillet = float(rng.uniform(12.0, 20.0))
    roads = {eid: _road_polygon(e) for eid, e in g.edges.items()}
    # exact corridors (full width + 1.5 m) that holes must keep clear of
    keep_clear = shapely.unary_union([r.buffer(1.5, quad_segs=4) for r in roads.values()])
    incident: dict[int, list[int]] = {n: [] for n in g.nodes}
    for eid, e in g.edges.items():
        incident[e.a].append(eid)
        incident[e.b].append(eid)
    blobs: list[BaseGeometry] = []
    holes: list[BaseGeometry] = []
    for nid, nd in g.nodes.items():
        c = g.xy(nid)
        if nd.kind in PAD_KINDS:
            shape = g.pads[nid]
            blobs.append(shape.poly)
            nd.radius_m = float(shape.r_m.min()) - 1.0
            # stockpiles at the pad edge, away from where the road comes in
            if rng.random() < 0.55:
                arrive = g.departures(nid)
                for _ in range(int(rng.integers(1, 3))):
                    i = int(rng.integers(len(shape.theta)))
                    u = np.array([math.cos(shape.theta[i]), math.sin(shape.theta[i])])
                    if any(_angle_between(u, a) < math.radians(70) for a in arrive):
                        continue
                    dist = float(shape.r_m[i]) - float(rng.uniform(0.0, 4.0))
                    sp_r = min(float(rng.uniform(7.0, 13.0)), dist - PAD_MIN_CLEAR_M - 5.0)
                    if sp_r < 4.0:
                        continue
                    pile = _disk_blob(rng, c + u * dist, sp_r - 2.0)
                    reach = float(np.max(np.hypot(*(np.asarray(pile.exterior.coords) - (c + u * dist)).T)))
                    if dist - reach - 1.0 < PAD_MIN_CLEAR_M or pile.intersects(keep_clear):
                        continue
                    holes.append(pile)
                    nd.radius_m = min(nd.radius_m, dist - reach - 1.0)
        elif nd.kind == "roundabout":
            blobs.append(_disk_blob(rng, c, nd.radius_m))
            r_isl = g.ring_nodes[nid]
            holes.append(_disk_blob(rng, c, r_isl - 6.0).intersection(Point(c).buffer(r_isl, quad_segs=16)))
            nd.island_radius_m = g.ring_nodes[nid]
        else:
            hw = max(g.ehw[e] for e in incident[nid]) if incident[nid] else 10.0
            r = g.floor_radius if nid == g.floor_node else float(np.clip(hw + 9.0, 20.0, JUNCTION_ZONE_M))
            nd.radius_m = r
            blobs.append(_disk_blob(rng, c, r))
    base = shapely.unary_union(list(roads.values()) + blobs)
    # fillets: local closing of each junction's own roads; gores beyond the clear disk become berm islands
    fills: list[BaseGeometry] = []
    for nid, nd in g.nodes.items():
        if nd.kind in PAD_KINDS or len(incident[nid]) < 2:
            continue
        c = g.xy(nid)
        reach = Point(c).buffer(nd.radius_m + 3.0 * fillet, quad_segs=8)
        own = shapely.unary_union([roads[e] for e in incident[nid]] + [Point(c).buffer(nd.radius_m)]).intersection(reach)
        closed = own.buffer(fillet, quad_segs=6).buffer(-fillet, quad_segs=6)
        add = closed.intersection(Point(c).buffer(nd.radius_m + 2.5 * fillet, quad_segs=8)).difference(own)
        add = _valid(add)
        if add.is_empty:
            continue
        fills.append(add)
        if nd.kind == "junction" and len(incident[nid]) >= 3 and rng.random() < 0.6:
            gore = add.difference(keep_clear).difference(Point(c).buffer(nd.radius_m + 4.0))
            for piece in _polygonal(_valid(gore)):
                if piece.area > 60.0:
                    isl = piece.buffer(-1.0)
                    for ip in _polygonal(isl):
                        if ip.area > 20.0:
                            holes.append(ip)
    drivable = _valid(shapely.unary_union([base] + fills))
    holes = [h for h in (_valid(h) for h in holes) if not h.is_empty]
    area = _valid(drivable.difference(shapely.unary_union(holes))) if holes else drivable
    return _polygonal(drivable), [p for h in holes for p in _polygonal(h)], area


# ----------------------------------------------------------------------------- public API


def _pick_region(rng: np.random.Generator) -> _Region:
    w = np.array([r.weight for r in REGIONS])
    return REGIONS[int(rng.choice(len(REGIONS), p=w / w.sum()))]


PAD_STYLE_SHARE = 0.3  # share of pad-dominated sites
STYLE_PAD_RADIUS_M = {"road": (38.0, 56.0), "pad": (65.0, 130.0)}


def site_style(seed: int) -> Literal["road", "pad"]:
    """The site's style, from its own stream so the layout's random draws are unchanged by it."""
    return "pad" if np.random.default_rng([seed, 1]).random() < PAD_STYLE_SHARE else "road"


def generate_site(site_id: str, seed: int, *, size_m: tuple[float, float] | None = None,
                  style: Literal["road", "pad"] | None = None) -> Site:
    """Draw one procedural open-pit mine site (site frame, metres); same seed → identical site.

    ``size_m`` = (width east–west, height north–south) of the site rectangle in metres,
    centred on the origin; default drawn in 1.2–3 km × 1.0–2.4 km. Raises ``ValueError`` for
    sizes outside 700–8000 m.
    """
    rng = np.random.default_rng(seed)
    if size_m is None:
        width, height = float(rng.uniform(1200.0, 3000.0)), float(rng.uniform(1000.0, 2400.0))
    else:
        width, height = float(size_m[0]), float(size_m[1])
        if not (700.0 <= width <= 8000.0 and 700.0 <= height <= 8000.0):
            raise ValueError(f"size_m {size_m!r} must be within 700–8000 m on each side")
    region = _pick_region(rng)
    lon = float(rng.uniform(*region.lon))
    lat = float(rng.uniform(*region.lat))
    name = f"{rng.choice(_SYL_A)}{rng.choice(_SYL_B)} {rng.choice(_SYL_C)} Mine ({region.name})"
    style = style or site_style(seed)
    g = _Gen(rng, width, height, pad_radius_m=STYLE_PAD_RADIUS_M[style])
    n_load = int(rng.integers(2, 9))
    n_dc = int(rng.integers(1, 4))
    placed = g.build_pit(n_load)
    p_exit = next(n for n, nd in g.nodes.items() if nd.kind == "pit_exit")
    pe = g.xy(p_exit)
    diag = math.hypot(width, height)
    sep = 260.0 * g.scale
    # haul terminals: dumps / crusher, remaining load pads, workshop / parking ends
    kinds: list[NodeKind] = []
    crusher = n_dc >= 2 or rng.random() < 0.4
    kinds += ["crusher"] if crusher else []
    kinds += ["dump_pad"] * (n_dc - (1 if crusher else 0))
    kinds += ["load_pad"] * max(0, n_load - placed)
    km2 = width * height / 1e6
    kinds += ["road_end"] * int(rng.integers(0, 3 + int(km2 // 2)))
    terms: list[int] = []
    for kind in kinds:
        for _ in range(3):
            if kind == "dump_pad":
                t = g.place_far(kind, "haul", sep, g.pit_centre, 0.35 * diag, diag)
            elif kind == "crusher":
                t = g.place_far(kind, "haul", sep, pe, 0.2 * diag, 0.5 * diag)
            else:
                t = g.place_pad(kind, g.site_sampler(), "haul", sep, keepout=g.haul_keepout)
            if t is not None:
                terms.append(t)
                break
    terms.sort(key=lambda t: -float(np.hypot(*(g.xy(t) - pe))))
    first = True
    for t in terms:
        ok = g._connect_direct(p_exit, t, "haul", t0=g.exit_dir) if first else g.connect(t, ("haul",))
        if not ok and first:
            ok = g.connect(t, ("haul",))
        if ok:
            first = False
        else:
            g.remove_node(t)
    n_dc_got = sum(1 for nd in g.nodes.values() if nd.kind in ("dump_pad", "crusher"))
    tries = 0
    while n_dc_got == 0 and tries < 6:  # a site needs somewhere to dump
        tries += 1
        t = g.place_pad("dump_pad", g.site_sampler(), "haul", 150.0, keepout=g.haul_keepout)
        if t is None:
            continue
        ok = g._connect_direct(p_exit, t, "haul", t0=g.exit_dir) if g.degree(p_exit) < 2 else g.connect(t, ("haul",))
        if ok:
            n_dc_got += 1
        else:
            g.remove_node(t)
    if n_dc_got == 0 or g.degree(p_exit) < 2:
        raise RuntimeError(f"site generation failed for seed {seed}: no dump reachable from the pit")
    n_par = int(rng.choice([0, 1, 1, 2])) + int(km2 // 3)
    for _ in range(n_par):
        g.add_parallel()
    for _ in range(int(rng.integers(1, 3)) + int(km2 // 2)):
        g.add_link()
    for _ in range(int(rng.integers(1, 4)) + int(km2 // 2)):
        g.add_roadside_pad()
    if rng.random() < 0.35:
        g.make_roundabout()
    drivable_parts, non_drivable_parts, area = _assemble(g)
    net = RoadNetwork(nodes=dict(sorted(g.nodes.items())), edges=dict(sorted(g.edges.items())), drivable=area)
    return Site(site_id=site_id, name=name, origin_lon_deg=lon, origin_lat_deg=lat, drive_side=region.drive_side,
                network=net, drivable_parts=drivable_parts, non_drivable_parts=non_drivable_parts, style=style)


def realistic_bench_site(seed: int = 20240601) -> Site:
    """A ~3 km × 2 km site with tens of thousands of polygon vertices (benchmarks use it)."""
    return generate_site("bench-3x2km", seed, size_m=(3000.0, 2000.0))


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
    """The site's map as a GeoJSON FeatureCollection in the DESIGN.md §4 contract (lon/lat degrees)."""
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

    for poly in _polygonal(area):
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


__all__ = [
    "REGIONS",
    "find_switchbacks",
    "generate_site",
    "local_radius_m",
    "realistic_bench_site",
    "render_site_png",
    "site_to_geojson",
    "write_site_geojson",
]
