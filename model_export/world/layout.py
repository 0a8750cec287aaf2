"""The road-network layout of a procedural open-pit mine site: the builder that draws the graph.

Frames and units: everything is in the **site frame** (metres, +x east, +y north, origin at the
site's ``origin``); see ``docs/design.md`` ("Frames"). :func:`model_export.world.generator.generate_site`
drives a :class:`SiteBuilder` in this order (all randomness from the one
``numpy.random.default_rng(seed)`` stream, so the order of draws is part of the output):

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

Each road's per-sample half-widths (width drifting ±10–20 % over 30–100 m plus 0.3–1 m
roughness at 3–10 m wavelength) are drawn here too; turning the graph into polygons is
:mod:`model_export.world.footprint`.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any

import numpy as np
from shapely.geometry import LineString, Point, Polygon
from shapely.geometry.base import BaseGeometry

from model_export.world.polyline import (
    FloatArray,
    angle_between,
    arclength,
    cross,
    find_switchbacks,
    local_radius_m,
    resample,
    rot,
    tangents,
    unit,
)
from model_export.world.roadnet import PAD_KINDS, Edge, Node, NodeKind

STEP_M = 1.25  # centreline sample spacing
GAP_M = 10.0  # minimum clear ground between two roads that do not meet
JUNCTION_ZONE_M = 30.0  # largest junction clear radius (used for spacing while building)
MIN_RADIUS_M = 16.0  # centreline radius limit away from switchback hairpins
PAD_MIN_CLEAR_M = 28.0  # every pad keeps at least this clear radius
ASYM = 0.06  # left/right asymmetry of the half-widths (fraction)
TWO_LANE_WIDTH_M = (14.0, 50.0)
ONE_LANE_WIDTH_M = (8.0, 12.0)
HAIRPIN_RADIUS_M = (15.0, 25.0)


# ----------------------------------------------------------------------------- noise


def _noise(rng: np.random.Generator, s: FloatArray, lam_lo: float, lam_hi: float, n: int = 3) -> FloatArray:
    """Smooth noise in [-1, 1] along arc length ``s`` (m): sum of ``n`` sinusoids, wavelengths in range."""
    lam = rng.uniform(lam_lo, lam_hi, n)
    ph = rng.uniform(0.0, 2.0 * math.pi, n)
    amp = rng.uniform(0.5, 1.0, n)
    v = np.zeros_like(s)
    for k in range(n):
        v += amp[k] * np.sin(2.0 * math.pi * s / lam[k] + ph[k])
    return v / float(amp.sum())


def periodic_noise(rng: np.random.Generator, theta: FloatArray, perim_m: float, lam_lo: float, lam_hi: float,
                   n: int = 3) -> FloatArray:
    """Like :func:`_noise` but periodic in ``theta`` (whole cycles round a closed outline)."""
    cyc = np.maximum(1, np.round(perim_m / rng.uniform(lam_lo, lam_hi, n)))
    ph = rng.uniform(0.0, 2.0 * math.pi, n)
    amp = rng.uniform(0.5, 1.0, n)
    v = np.zeros_like(theta)
    for k in range(n):
        v += amp[k] * np.sin(cyc[k] * theta + ph[k])
    return v / float(amp.sum())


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


# ----------------------------------------------------------------------------- the builder


@dataclass
class PadShape:
    """A pad's irregular outline: polygon and its polar samples round the pad node."""

    poly: Polygon
    theta: FloatArray  # (M,) outline angles
    r_m: FloatArray  # (M,) outline radii (incl. roughness)
    r_max_m: float


class SiteBuilder:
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
        self.pads: dict[int, PadShape] = {}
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
        hl, hr = _width_profile(self.rng, spec, arclength(cl))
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
            out.append(unit(cl[min(len(cl) - 1, 12)] - p))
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
        s = arclength(e.centerline_m)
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
            cl = resample(pts + nrm * np.asarray(off)[:, None], STEP_M)
            if float(local_radius_m(cl).min()) >= min_radius_m:
                return cl
            amps *= 0.5
            t0 = unit(t0 + 0.6 * cdir)
            t1 = unit(t1 + 0.6 * cdir)
            if attempt >= 3:
                amps *= 0.0
        return None

    # ---- pads
    def pad_shape(self, c: FloatArray) -> PadShape:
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
        r += rough * periodic_noise(rng, th, perim, 3.0, 10.0, 4)
        pts = c + np.stack([r * np.cos(th), r * np.sin(th)], axis=1)
        return PadShape(Polygon(pts), th, r, float(r.max()))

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
            s = arclength(cl)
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
            tang = tangents(cl)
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
                phi = angle_between(t, d / dist)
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
                tk = tangents(cl0)[k]
                d = unit(p - q)
                t = tk if float(np.dot(tk, d)) >= 0 else -tk
                phi = angle_between(t, d)
                if y_mode:
                    dep = float(np.clip(phi, math.radians(30), math.radians(60)))
                else:
                    dep = phi if phi < math.radians(50) else float(rng.uniform(math.radians(75), math.radians(90)))
                t0 = rot(t, dep if cross(t, d) >= 0 else -dep)
            else:
                q = node_xy[ident]
                t0 = unit(p - q)
                if any(angle_between(t0, dv) < math.radians(55) for dv in self.departures(ident)):
                    continue
            t1 = rot(unit(p - q), float(rng.uniform(-0.35, 0.35)))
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
        d = unit(pts[-1][-1] - pts[-1][-2])
        inward = unit(ctr - end)
        turn = 1.0 if cross(d, inward) > 0 else -1.0
        rt = float(rng.uniform(40.0, 60.0))
        ct = end + rt * rot(d, turn * math.pi / 2)
        ang = float(rng.uniform(math.radians(60), math.radians(85)))
        ph = np.linspace(0.0, ang, max(8, int(ang * rt / 0.25)))
        r0 = end - ct
        arc = ct + np.stack([np.cos(turn * ph) * r0[0] - np.sin(turn * ph) * r0[1],
                             np.sin(turn * ph) * r0[0] + np.cos(turn * ph) * r0[1]], axis=1)
        pts.append(arc)
        d2 = unit(arc[-1] - arc[-2])
        run = float(rng.uniform(40.0, 70.0))
        pts.append(arc[-1] + np.linspace(0.0, run, max(4, int(run / 0.25)))[:, None] * d2)
        ramp = resample(np.concatenate(pts), STEP_M)
        p_exit = self.add_node(ramp[0], "pit_exit", JUNCTION_ZONE_M, "haul")
        r_floor = float(rng.uniform(28.0, 36.0))
        f = self.add_node(ramp[-1], "junction", r_floor + 4.0, "floor")
        self.ramp_radius = R
        self.add_edge(p_exit, f, ramp, spec, "ramp", is_ramp=True)
        self.floor_node, self.floor_radius = f, r_floor
        self.exit_dir = unit(-(ramp[8] - ramp[0]))
        # turn the exit direction outward (away from the pit centre) by 15–35°
        outward = unit(ramp[0] - ctr)
        s = 1.0 if cross(self.exit_dir, outward) > 0 else -1.0
        self.exit_dir = rot(self.exit_dir, s * float(rng.uniform(math.radians(15), math.radians(35))))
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
            base = t0 if t0 is not None else unit(pb - pa)
            t0i = rot(base, float(rng.uniform(-0.3, 0.3))) if t0 is None else base
            if any(angle_between(t0i, dv) < math.radians(55) for dv in dirs):
                continue
            t1 = rot(unit(pb - pa), float(rng.uniform(-0.35, 0.35)))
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
        eids = [e for e in self.edges if self.egroup[e] == "haul" and arclength(self.edges[e].centerline_m)[-1] > 450.0]
        if not eids:
            return False
        for _ in range(8):
            eid = int(rng.choice(eids))
            e = self.edges[eid]
            cl = e.centerline_m
            s = arclength(cl)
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
            tang = tangents(cl[k1:k2 + 1])
            nrm = np.stack([-tang[:, 1], tang[:, 0]], axis=1)
            par = resample(cl[k1:k2 + 1] + side * dist * prof[:, None] * nrm, STEP_M)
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
        s = arclength(cl)
        lo = self.zone[e.a] + JUNCTION_ZONE_M + 25.0
        hi = float(s[-1]) - (self.zone[e.b] + JUNCTION_ZONE_M + 25.0)
        if hi <= lo:
            return []
        rad = local_radius_m(cl)
        tang = tangents(cl)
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
            if angle_between(a1, du) < math.radians(25) or angle_between(a2, du) < math.radians(25):
                continue  # too parallel: a link would run along the road
            dep1 = float(np.clip(angle_between(a1, du), math.radians(35), math.radians(80)))
            dep2 = float(np.clip(angle_between(a2, du), math.radians(35), math.radians(80)))
            s0 = rot(a1, dep1 if cross(a1, du) >= 0 else -dep1)
            s1 = rot(a2, -dep2 if cross(a2, du) >= 0 else dep2)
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
            s = arclength(cl)
            lo = self.zone[e.a] + JUNCTION_ZONE_M + 30.0
            hi = float(s[-1]) - self.zone[e.b] - JUNCTION_ZONE_M - 30.0
            if hi <= lo:
                continue
            k = int(np.searchsorted(s, rng.uniform(lo, hi)))
            t = tangents(cl)[k]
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
            if min(angle_between(u, v) for i, u in enumerate(deps) for v in deps[i + 1:]) < math.radians(50):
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
