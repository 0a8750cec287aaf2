"""Human-like driving on a generated mine site → tracks (``docs/design.md``, "Tracks format").

Pipeline per vehicle (all in the site frame, metres / seconds / radians CCW from east):

1. **Route** — a task-driven walk on the :class:`~model_export.world.roadnet.RoadNetwork`:
   trucks cycle load pad → (loaded) dump/crusher → (empty) load pad …, pickups go to any pad;
   each leg is a randomised shortest path, so from one approach several exits are plausible.
2. **Planned path** — dense polyline (``_DS_M`` spacing): edge centrelines shifted to the
   drive-side lane with a slow random drift, cubic-Bézier corner-cutting transitions in
   junctions, a ring around roundabout islands, a balloon loop (three tangent arcs) on pads.
   Each transition is checked against the class's minimum turning radius and the drivable area;
   where pieces join, points that step back along the path (a cusp) are dropped.
3. **Speed profile** — ``v ≤ min(v_desired, sqrt(a_lat,max/|κ|), ω_max/|κ|, junction caps)``,
   zero at stops, then forward (acceleration) and backward (braking) passes.
4. **Tracking** — kinematic bicycle at ``_DT_S`` = 0.05 s: pure-pursuit steering (curvature
   limited by the minimum turning radius and the yaw-rate limit), jerk-limited acceleration
   following the profile, dwell at stops. A hook tighter than the class can steer (an imported
   map's skeleton can have them) is cut: the profile reads curvature only up to
   ``_KAPPA_CAP_FACTOR`` / r_min, and a vehicle that makes no progress for ``_RECOVER_S`` looks
   ``_RECOVER_AHEAD_M`` along the plan for a nearer point; after ``_STALL_S`` without progress
   its track ends rather than orbit the hook.
5. **Output** — 10 Hz rows; GNSS-like noise (white + drifting bias) on x/y, small noise on
   heading and speed; ``accel`` and ``yaw_rate`` are the true values.

Entry point: :func:`simulate_site`.
"""

from __future__ import annotations

import heapq
import math
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field

import numpy as np
import numpy.typing as npt
import shapely
from shapely.geometry.base import BaseGeometry

from model_export.world.polyline import FloatArray, curvature, resample_arclength, smooth, tangents
from model_export.world.roadnet import Node, RoadNetwork, Site

_DS_M = 0.5  # planned-path spacing, m
_STALL_S = 30.0  # moving (not dwelling) this long without progress along the plan ends a track
_RECOVER_S, _RECOVER_AHEAD_M = 2.0, 12.0  # no progress for this long: look this far along the plan for the nearest point
_KAPPA_CAP_FACTOR = 1.5  # the speed profile reads curvature up to this × 1 / (minimum turning radius)
_CUSP_PASSES = 8  # rounds of cusp-vertex removal when a plan is assembled
_CUSP_BACK_M = 0.05  # a vertex whose next step goes back more than this is a cusp (mm-scale join jitter is not)
_TANGENT_EPS = 1e-9  # length floor of the planned path's tangents (the site layout uses 1e-12)
_DT_S = 0.05  # internal integration step, s
_OUT_EVERY = 2  # output every 2 internal steps → 10 Hz
OUTPUT_DT_S = _DT_S * _OUT_EVERY
YAW_RATE_MAX_RAD_S = 0.44  # hard limit in the tracker (reference data: ≤ 0.46 rad/s)
_EXIT_KINDS = frozenset({"pit_exit"})
TASK_CODES: tuple[str, ...] = ("none", "empty", "loaded")


@dataclass(frozen=True)
class VehicleClass:
    """Dimensions and driver-behaviour ranges of one vehicle class (SI units).

    Each ``*_range`` is (low, high) of a uniform draw per vehicle/driver.
    """

    vehicle_type: str
    length_m: tuple[float, float]
    width_m: tuple[float, float]
    min_turn_radius_m: float
    v_desired_m_s: tuple[float, float]  # cruising speed on straight roads
    v_turn_m_s: tuple[float, float]  # speed cap for turning movements in junctions
    a_lat_max_m_s2: tuple[float, float]
    accel_max_m_s2: tuple[float, float]
    brake_max_m_s2: tuple[float, float]
    jerk_max_m_s3: tuple[float, float]
    loaded_speed_factor: float = 1.0  # trucks are slower when loaded
    #: junction turns start this many × the node radius out (1 = as tight as the class allows; larger = wider, gentler)
    turn_sweep: tuple[float, float] = (1.0, 1.0)
    #: share of ``accel_max`` a driver uses when pulling away and speeding up (below 0.8: a gentler driver)
    accel_use: tuple[float, float] = (0.8, 0.8)
    #: amplitude of each of the two sinusoids of a road piece's slow lateral drift across the lane, m
    lane_drift_m: tuple[float, float] = (0.15, 0.45)
    #: their wavelength along the road, m
    drift_wavelength_m: tuple[float, float] = (120.0, 400.0)
    #: a junction passed straight through (turn ≤ 25°): its stop and yield chances × this (1: as at a turn)
    straight_stop_factor: float = 1.0
    #: whether a junction passed straight through is a place for :class:`Moods` (hesitating, creeping, stopping)
    straight_moods: bool = True


VEHICLE_CLASSES: dict[str, VehicleClass] = {
    "pickup": VehicleClass(
        "pickup", (4.5, 5.8), (1.9, 2.05), 6.0, (7.5, 10.8), (2.3, 5.6),
        (0.9, 1.5), (1.1, 1.7), (0.6, 0.85), (0.6, 1.2),
        # a pickup drives a junction it passes straight through at its pace (reports/behaviour_calibration.md, K3)
        straight_stop_factor=0.0, straight_moods=False,
    ),
    "dump_truck": VehicleClass(
        "dump_truck", (9.0, 9.0), (4.0, 4.0), 12.0, (6.0, 9.0), (2.0, 4.5),
        (0.6, 1.0), (0.5, 0.9), (0.45, 0.7), (0.4, 0.8), loaded_speed_factor=0.85,
    ),
    "haul_truck": VehicleClass(
        "haul_truck", (13.4, 13.4), (6.7, 6.7), 14.2, (5.5, 8.5), (2.0, 4.0),
        (0.5, 0.9), (0.35, 0.7), (0.35, 0.6), (0.3, 0.6), loaded_speed_factor=0.8,
    ),
}
DEFAULT_CLASS_MIX: dict[str, float] = {"pickup": 0.4, "dump_truck": 0.25, "haul_truck": 0.35}


@dataclass
class _Driver:
    cls: VehicleClass
    length_m: float
    width_m: float
    v_des: float
    v_turn: float
    a_lat: float
    a_max: float
    b_max: float
    j_max: float
    lane_frac: float  # lane centre as a fraction of the drive-side half width
    cut: float  # Bézier handle factor (smaller → more corner cutting)
    p_stop: float  # probability of a full stop at a junction
    p_yield: float
    sweep: float  # junction turns start ``sweep`` × the node radius out
    a_use: float  # share of a_max used when speeding up
    offset_cache: dict[tuple[int, int], tuple[FloatArray, FloatArray, FloatArray]] = field(default_factory=dict)


@dataclass
class _Piece:
    """A chunk of planned path: points (k, 2), per-point speed cap (k,), task code (k,)."""

    pts: FloatArray
    cap: FloatArray
    task: npt.NDArray[np.int8]
    stops: list[tuple[int, float]] = field(default_factory=list)  # (local index, dwell s)
    decision: bool = False  # a junction, roundabout or pad: where moods other than cruising happen


@dataclass
class _Plan:
    pts: FloatArray  # (N, 2) uniform spacing _DS_M
    vprof: FloatArray  # (N,) m/s
    task: npt.NDArray[np.int8]  # (N,)
    stops: list[tuple[int, float]]  # (index, dwell s), increasing index
    ends_at_exit: bool


# --------------------------------------------------------------------------- geometry helpers


def _bezier(p0: FloatArray, t0: FloatArray, p3: FloatArray, t3: FloatArray, handle: float) -> FloatArray:
    """Cubic Bézier from p0 (tangent t0) to p3 (tangent t3), handles ``handle`` × chord."""
    chord = float(np.hypot(*(p3 - p0)))
    h = handle * max(chord, 1e-3)
    p1, p2 = p0 + h * t0, p3 - h * t3
    n = max(8, int(chord * 1.6 / _DS_M))
    u = np.linspace(0.0, 1.0, n)[:, None]
    pts = (1 - u) ** 3 * p0 + 3 * (1 - u) ** 2 * u * p1 + 3 * (1 - u) * u**2 * p2 + u**3 * p3
    return np.asarray(pts, dtype=np.float64)


def _arc(p: FloatArray, heading: float, radius: float, angle: float, turn: int) -> tuple[FloatArray, float]:
    """Circular arc from ``p`` with ``heading``, turning left (turn=+1) or right (-1) by
    ``angle`` rad on ``radius`` m. Returns (points (k, 2) including the start, end heading)."""
    n = max(2, int(radius * angle / _DS_M) + 1)
    c = p + radius * turn * np.array([-math.sin(heading), math.cos(heading)])
    a0 = heading - turn * math.pi / 2
    a = a0 + turn * np.linspace(0.0, angle, n)
    pts = np.stack([c[0] + radius * np.cos(a), c[1] + radius * np.sin(a)], axis=1)
    return pts, heading + turn * angle


# --------------------------------------------------------------------------- the site model


class _SiteModel:
    """Pre-computed per-site data shared by all vehicles."""

    def __init__(self, site: Site) -> None:
        net = site.network
        if net.drivable is None:
            raise ValueError(f"site {site.site_id!r}: network.drivable is None; driving needs the drivable area")
        self.site = site
        self.net: RoadNetwork = net
        self.drive_sign = -1.0 if site.drive_side == "right" else 1.0  # lane side, left-positive
        self.drivable: BaseGeometry = net.drivable
        shapely.prepare(self.drivable)
        self.safe = net.drivable.buffer(-0.8)
        shapely.prepare(self.safe)
        self.adj: dict[int, list[tuple[int, int]]] = {n: net.neighbours(n) for n in net.nodes}
        self.edge_len = {
            e.edge_id: float(np.hypot(*np.diff(e.centerline_m, axis=0).T).sum()) for e in net.edges.values()
        }
        self.leaves = [n for n, nb in self.adj.items() if len(nb) == 1]
        self.pads = [n for n in net.nodes if net.nodes[n].kind in ("load_pad", "dump_pad", "crusher", "road_end")]
        self.island_r: dict[int, float] = {}
        for n in net.nodes.values():
            if n.kind == "roundabout":
                pt = shapely.Point(n.xy_m)
                self.island_r[n.node_id] = 0.0 if self.drivable.contains(pt) else float(self.drivable.distance(pt))
        self._edge_cache: dict[tuple[int, int], tuple[FloatArray, FloatArray, FloatArray, FloatArray]] = {}

    def oriented(self, edge_id: int, from_node: int) -> tuple[FloatArray, FloatArray, FloatArray, FloatArray]:
        """Resampled centreline (N,2), arc length (N,), half-widths left/right (N,) as travelled."""
        key = (edge_id, from_node)
        if key not in self._edge_cache:
            e = self.net.edges[edge_id]
            pts = self.net.edge_polyline(edge_id, from_node)
            hl, hr = e.half_width_left_m, e.half_width_right_m
            if e.a != from_node:
                hl, hr = hr[::-1], hl[::-1]
            rs, s_in, s_out = resample_arclength(pts, _DS_M, round_up=False)
            self._edge_cache[key] = (rs, s_out, np.interp(s_out, s_in, hl), np.interp(s_out, s_in, hr))
        return self._edge_cache[key]

    def ok(self, pts: FloatArray) -> bool:
        return bool(np.all(shapely.contains_xy(self.safe, pts[:, 0], pts[:, 1])))


# --------------------------------------------------------------------------- route planning


def _shortest_path(sm: _SiteModel, start: int, goal: int, rng: np.random.Generator, banned_edge: int | None) -> list[
    tuple[int, int]
] | None:
    """Randomised Dijkstra. Returns [(edge_id, next_node), …] from ``start`` to ``goal``."""
    noise = {e: float(rng.uniform(1.0, 1.35)) for e in sm.edge_len}
    dist = {start: 0.0}
    prev: dict[int, tuple[int, int]] = {}
    heap = [(0.0, start)]
    while heap:
        d, u = heapq.heappop(heap)
        if u == goal:
            break
        if d > dist.get(u, math.inf):
            continue
        for e, v in sm.adj[u]:
            if u == start and e == banned_edge and len(sm.adj[u]) > 1:
                continue
            nd = d + sm.edge_len[e] * noise[e]
            if nd < dist.get(v, math.inf):
                dist[v] = nd
                prev[v] = (e, u)
                heapq.heappush(heap, (nd, v))
    if goal not in prev:
        return None
    out: list[tuple[int, int]] = []
    v = goal
    while v != start:
        e, u = prev[v]
        out.append((e, v))
        v = u
    return out[::-1]


def _choose_goal(sm: _SiteModel, task: str, here: int, rng: np.random.Generator) -> int | None:
    net = sm.net
    if task == "loaded":
        cands = net.nodes_of_kind("dump_pad", "crusher") or net.nodes_of_kind("pit_exit")
    elif task == "empty":
        cands = net.nodes_of_kind("load_pad")
    else:
        cands = [n for n in sm.leaves if net.nodes[n].kind in ("load_pad", "dump_pad", "crusher", "road_end", "pit_exit")]
    cands = [c for c in cands if c != here and len(sm.adj[c]) > 0]
    if not cands:
        cands = [c for c in sm.leaves if c != here]
    if not cands:
        return None
    return int(cands[int(rng.integers(len(cands)))])


# --------------------------------------------------------------------------- path pieces


def _base_offsets(sm: _SiteModel, drv: _Driver, edge_id: int, from_node: int) -> tuple[FloatArray, FloatArray, FloatArray]:
    """Drive-side lane offset (N,) along an oriented edge (left positive, m), and its bounds
    (lo, hi) (N,) that keep the vehicle body ≥ 0.7 m inside the ragged edges.

    The lane follows the road width smoothed over ~60 m (not the ragged edge), and moves to
    the outside of bends tighter than 1.1 × the class's minimum turning radius."""
    key = (edge_id, from_node)
    hit = drv.offset_cache.get(key)
    if hit is not None:
        return hit
    c, _, hl, hr = sm.oriented(edge_id, from_node)
    m = 0.5 * drv.width_m + 0.7
    lo, hi = -(hr - m), hl - m
    narrow = lo > hi
    mid = 0.5 * (hl - hr)
    lo, hi = np.where(narrow, mid, lo), np.where(narrow, mid, hi)
    side = smooth(hr if sm.drive_sign < 0 else hl, 120)
    base = sm.drive_sign * drv.lane_frac * side if sm.net.edges[edge_id].lanes >= 2 else smooth(mid, 120)
    kc = smooth(curvature(c), 20)
    room = 1.0 / np.maximum(np.abs(kc), 1e-6) - 1.1 * drv.cls.min_turn_radius_m  # allowed shift inwards
    base = np.where(kc > 0, np.minimum(base, room), np.maximum(base, -room))
    base = smooth(base, 40)
    base = np.where(kc > 0, np.minimum(base, room), np.maximum(base, -room))
    base = np.clip(base, lo, hi)
    out = (base, lo, hi)
    drv.offset_cache[key] = out
    return out


def _lane_point(sm: _SiteModel, drv: _Driver, edge_id: int, from_node: int, s: float) -> tuple[FloatArray, FloatArray]:
    """Lane-centre point and unit tangent at arc length ``s`` along ``edge_id`` from ``from_node``
    (no drift: drift is tapered to zero at road-piece ends)."""
    c, sa, _, _ = sm.oriented(edge_id, from_node)
    base, _, _ = _base_offsets(sm, drv, edge_id, from_node)
    s = float(np.clip(s, 0.0, sa[-1]))
    i = min(int(s / _DS_M), len(c) - 2)
    t = c[i + 1] - c[i]
    t = t / max(float(np.hypot(*t)), 1e-9)
    p = c[i] + (s - sa[i]) * t
    off = float(base[i] + (base[i + 1] - base[i]) * (s - sa[i]) / _DS_M)
    return p + off * np.array([-t[1], t[0]]), t


def _road_piece(
    sm: _SiteModel, drv: _Driver, edge_id: int, from_node: int, s0: float, s1: float, task: int, rng: np.random.Generator
) -> _Piece | None:
    """The drive-side lane of ``edge_id`` between arc lengths s0 < s1 (from ``from_node``),
    with a slow random lateral drift (the class's ``lane_drift_m`` and ``drift_wavelength_m``) tapered to 0 at the ends."""
    c, _, _, _ = sm.oriented(edge_id, from_node)
    i0, i1 = int(math.ceil(s0 / _DS_M)), int(math.floor(s1 / _DS_M))
    if i1 - i0 < 2:
        return None
    sl = slice(i0, i1 + 1)
    t = tangents(c, eps=_TANGENT_EPS)[sl]
    base, lo, hi = _base_offsets(sm, drv, edge_id, from_node)
    n = i1 - i0 + 1
    sp = np.arange(n) * _DS_M
    drift = np.zeros(n)
    for _ in range(2):
        lam = float(rng.uniform(*drv.cls.drift_wavelength_m))
        drift += float(rng.uniform(*drv.cls.lane_drift_m)) * np.sin(2 * math.pi * sp / lam + float(rng.uniform(0, 2 * math.pi)))
    taper = np.clip(np.minimum(sp, sp[-1] - sp) / 20.0, 0.0, 1.0)
    off = np.clip(base[sl] + drift * taper, lo[sl], hi[sl])
    pts = c[sl] + off[:, None] * np.stack([-t[:, 1], t[:, 0]], axis=1)
    return _Piece(pts, np.full(len(pts), drv.v_des), np.full(len(pts), task, np.int8))


def _feasible(pts: FloatArray, r_min: float) -> float:
    """Largest |κ|·r_min along a transition (≤ 1 means drivable by the class)."""
    rs, _, _ = resample_arclength(pts, _DS_M, round_up=False)
    if len(rs) < 5:
        return 0.0
    return float(np.max(np.abs(curvature(rs)))) * r_min


def _transition(
    sm: _SiteModel, drv: _Driver, node: Node, e_in: int, n_in_from: int, e_out: int, rng: np.random.Generator
) -> tuple[float, float, FloatArray]:
    """Corner-cutting transition through a junction/bend node.

    Returns (trim on the incoming edge measured back from the node, trim on the outgoing edge,
    points (k, 2)). Tries growing trims until the curve respects the class turning radius and
    stays on drivable ground."""
    len_in, len_out = sm.edge_len[e_in], sm.edge_len[e_out]
    r = max(node.radius_m, 4.0)
    best: tuple[float, float, float, FloatArray] | None = None
    handle = drv.cut
    for f in (1.0, 1.25, 1.6, 2.0, 2.6, 3.3):
        tin = min(r * f * drv.sweep, 0.45 * len_in)
        tout = min(r * f * drv.sweep, 0.45 * len_out)
        p0, t0 = _lane_point(sm, drv, e_in, n_in_from, len_in - tin)
        p3, t3 = _lane_point(sm, drv, e_out, node.node_id, tout)
        for h in (handle, min(handle + 0.12, 0.6)):
            pts = _bezier(p0, t0, p3, t3, h)
            k = _feasible(pts, drv.cls.min_turn_radius_m * 1.08)
            on = sm.ok(pts)
            score = k + (0.0 if on else 10.0)
            if best is None or score < best[0]:
                best = (score, tin, tout, pts)
            if k <= 1.0 and on:
                return tin, tout, pts
    assert best is not None
    return best[1], best[2], best[3]


def _roundabout(
    sm: _SiteModel, drv: _Driver, node: Node, e_in: int, n_in_from: int, e_out: int, rng: np.random.Generator
) -> tuple[float, float, FloatArray]:
    """Entry Bézier → ring arc around the island (CCW for right-hand traffic) → exit Bézier."""
    c = np.asarray(node.xy_m, dtype=np.float64)
    r_out = max(node.radius_m, 8.0)
    r_isl = sm.island_r.get(node.node_id, 0.0)
    lo, hi = r_isl + 0.5 * drv.width_m + 1.0, r_out - 0.5 * drv.width_m - 1.0
    ring = float(np.clip(lo + (hi - lo) * rng.uniform(0.35, 0.65), max(lo, drv.cls.min_turn_radius_m * 1.05), max(hi, lo)))
    d = -1.0 * sm.drive_sign  # +1 CCW for right-hand traffic
    len_in, len_out = sm.edge_len[e_in], sm.edge_len[e_out]
    tin = min(r_out + 6.0, 0.45 * len_in)
    tout = min(r_out + 6.0, 0.45 * len_out)
    p0, t0 = _lane_point(sm, drv, e_in, n_in_from, len_in - tin)
    p3, t3 = _lane_point(sm, drv, e_out, node.node_id, tout)
    th_in = math.atan2(p0[1] - c[1], p0[0] - c[0]) + d * 0.6
    th_out = math.atan2(p3[1] - c[1], p3[0] - c[0]) - d * 0.6
    sweep = (d * (th_out - th_in)) % (2 * math.pi)
    if sweep < 0.3:
        sweep += 2 * math.pi
    n = max(4, int(ring * sweep / _DS_M))
    th = th_in + d * np.linspace(0.0, sweep, n)
    arc = np.stack([c[0] + ring * np.cos(th), c[1] + ring * np.sin(th)], axis=1)

    def tan_at(a: float) -> FloatArray:
        return np.array([-math.sin(a), math.cos(a)]) * d

    b_in = _bezier(p0, t0, arc[0], tan_at(th_in), 0.35)
    b_out = _bezier(arc[-1], tan_at(th_in + d * sweep), p3, t3, 0.35)
    return tin, tout, np.concatenate([b_in[:-1], arc, b_out[1:]])


def _balloon(
    sm: _SiteModel, drv: _Driver, node: Node, e: int, rng: np.random.Generator
) -> tuple[float, FloatArray, int] | None:
    """Turn-around loop on a pad reached via edge ``e`` and left via ``e`` again.

    Three tangent arcs of radius R (right β, left π+2β, right β for right-hand traffic), whose
    big circle is centred on the pad centre. Returns (trim from the pad centre, points (k, 2),
    index of the loop's far point where the vehicle dwells), or None if no loop fits."""
    pad_r = max(node.radius_m, 1.0)
    r_min = drv.cls.min_turn_radius_m * 1.1
    r_fit = pad_r - 0.5 * drv.width_m - 2.0
    if r_fit < r_min:
        return None
    len_e = sm.edge_len[e]
    ed = sm.net.edges[e]
    other = ed.b if ed.a == node.node_id else ed.a
    c, _, _, _ = sm.oriented(e, node.node_id)  # from the pad centre outwards
    sgn = -sm.drive_sign  # +1: the big loop turns left (right-hand traffic)
    for attempt in range(4):
        radius = float(rng.uniform(r_min, min(r_fit, max(r_min, 2.2 * drv.cls.min_turn_radius_m))))
        radius = r_min + (radius - r_min) * 0.5**attempt
        beta = math.pi / 3
        for _ in range(3):  # fixed point: trim depends on beta, beta on the lane offsets at trim
            trim = min(2 * radius * math.sin(beta), 0.9 * len_e)
            p_out, t_out = _lane_point(sm, drv, e, node.node_id, trim)  # leaving the pad
            p0, _ = _lane_point(sm, drv, e, other, len_e - trim)  # arriving at the pad
            u = -t_out  # travel direction into the pad
            n_left = np.array([-u[1], u[0]])
            shift = sgn * float(np.dot(p_out - p0, n_left))
            cosb = float(np.clip((1.0 + shift / (2 * radius)) / 2.0, 0.0, 1.0))
            beta = math.acos(cosb)
        h0 = math.atan2(u[1], u[0])
        a1, h1 = _arc(p0, h0, radius, beta, -int(sgn))
        a2, h2 = _arc(a1[-1], h1, radius, math.pi + 2 * beta, int(sgn))
        a3, _ = _arc(a2[-1], h2, radius, beta, -int(sgn))
        pts = np.concatenate([a1[:-1], a2[:-1], a3])
        # blend the small end mismatch (curved pad entry) onto the outgoing lane
        err = p_out - pts[-1]
        w = (np.arange(len(pts)) / max(len(pts) - 1, 1)) ** 2
        pts = pts + w[:, None] * err
        if sm.ok(pts):
            return trim, pts, len(a1) - 1 + len(a2) // 2
    return None


# --------------------------------------------------------------------------- plan assembly


def _build_plan(
    sm: _SiteModel, drv: _Driver, start: int, task: str, length_goal_m: float, rng: np.random.Generator
) -> tuple[_Plan, bool] | None:
    """Plan a path from pad/leaf ``start`` covering ≈ ``length_goal_m``. Returns (plan, started
    on a pad loop) or None if the start is unusable."""
    net = sm.net
    code = {"none": 0, "empty": 1, "loaded": 2}
    is_truck = drv.cls.vehicle_type != "pickup"
    pieces: list[_Piece] = []
    total = 0.0
    here = start
    if not sm.adj[start]:
        return None
    # --- departure
    e0, _ = sm.adj[start][int(rng.integers(len(sm.adj[start])))]
    node0 = net.nodes[start]
    trim_start = 3.0  # site-edge entries start just inside the map
    on_pad = False
    if node0.kind not in _EXIT_KINDS and len(sm.adj[start]) == 1:
        loop = _balloon(sm, drv, node0, e0, rng)
        if loop is not None:
            trim_start, pts, di = loop
            cap = np.full(len(pts) - di, drv.v_des)
            if is_truck and node0.kind == "load_pad":
                task = "loaded"
            elif is_truck and node0.kind in ("dump_pad", "crusher"):
                task = "empty"
            pieces.append(_Piece(pts[di:], cap, np.full(len(cap), code[task], np.int8), decision=True))
            pieces[-1].stops.append((0, float(rng.uniform(0.0, 6.0))))
            on_pad = True
    if is_truck and task == "none":
        task = "loaded" if rng.random() < 0.5 else "empty"
    if not is_truck:
        task = "none"
    cur_edge, cur_from, cur_s0 = e0, start, trim_start
    ends_at_exit = False
    while True:
        goal = _choose_goal(sm, task, here, rng)
        if goal is None:
            break
        route = _shortest_path(sm, here, goal, rng, None)
        if not route:
            break
        # the first hop must leave along cur_edge (we are already on it)
        if route[0][0] != cur_edge:
            route = _shortest_path(sm, here, goal, rng, None)
            if not route or route[0][0] != cur_edge:
                # reroute from the far end of cur_edge instead
                far = net.edges[cur_edge].b if net.edges[cur_edge].a == cur_from else net.edges[cur_edge].a
                rest = _shortest_path(sm, far, goal, rng, cur_edge) if far != goal else []
                if rest is None:
                    break
                route = [(cur_edge, far), *rest]
        for k, (e, nxt) in enumerate(route):
            node = net.nodes[nxt]
            tc = code[task]
            if k + 1 < len(route):  # pass through node nxt onto route[k+1]
                e_next = route[k + 1][0]
                deg = len(sm.adj[nxt])
                if node.kind == "roundabout":
                    tin, tout, tr = _roundabout(sm, drv, node, e, cur_from, e_next, rng)
                else:
                    tin, tout, tr = _transition(sm, drv, node, e, cur_from, e_next, rng)
                road = _road_piece(sm, drv, e, cur_from, cur_s0, sm.edge_len[e] - tin, tc, rng)
                if road is not None:
                    pieces.append(road)
                    total += len(road.pts) * _DS_M
                cap = np.full(len(tr), drv.v_des)
                tp = _Piece(tr, cap, np.full(len(tr), tc, np.int8), decision=len(sm.adj[nxt]) >= 3 or node.kind == "roundabout")
                if deg >= 3 or node.kind == "roundabout":
                    h_in = tangents(tr[:3], eps=_TANGENT_EPS)[0]
                    h_out = tangents(tr[-3:], eps=_TANGENT_EPS)[-1]
                    turn = abs(math.atan2(h_in[0] * h_out[1] - h_in[1] * h_out[0], float(np.dot(h_in, h_out))))
                    f = 1.0
                    if turn > math.radians(25) or node.kind == "roundabout":
                        tp.cap[:] = drv.v_turn
                    else:
                        tp.cap[:] = drv.v_des * float(rng.uniform(0.8, 1.0))
                        f = drv.cls.straight_stop_factor
                        tp.decision = drv.cls.straight_moods
                    u = rng.random()
                    if u < f * drv.p_stop:
                        tp.stops.append((0, float(rng.uniform(0.5, 4.0))))
                    elif u < f * (drv.p_stop + drv.p_yield):
                        tp.cap[: max(1, len(tp.cap) // 3)] = min(drv.v_turn, 2.0)
                pieces.append(tp)
                total += len(tr) * _DS_M
                cur_edge, cur_from, cur_s0 = e_next, nxt, tout
                continue
            # arrival at the goal nxt
            if node.kind in _EXIT_KINDS or len(sm.adj[nxt]) != 1:
                loop = None
            else:
                loop = _balloon(sm, drv, node, e, rng)
            if loop is None:
                # leave the site (or stop at a dead end) just before the road's end node
                end_trim = 3.0 if node.kind in _EXIT_KINDS else max(3.0, node.radius_m - drv.length_m)
                road = _road_piece(sm, drv, e, cur_from, cur_s0, sm.edge_len[e] - end_trim, tc, rng)
                if road is not None:
                    pieces.append(road)
                ends_at_exit = True
                break
            trim, pts, di = loop
            road = _road_piece(sm, drv, e, cur_from, cur_s0, sm.edge_len[e] - trim, tc, rng)
            if road is not None:
                pieces.append(road)
                total += len(road.pts) * _DS_M
            new_task = task
            if is_truck:
                if node.kind == "load_pad":
                    new_task = "loaded"
                elif node.kind in ("dump_pad", "crusher"):
                    new_task = "empty"
            tcodes = np.full(len(pts), tc, np.int8)
            tcodes[di:] = code[new_task]
            lp = _Piece(pts, np.full(len(pts), drv.v_des), tcodes, decision=True)
            p_dwell = 0.75 if is_truck else 0.3
            if rng.random() < p_dwell:
                lp.stops.append((di, float(rng.uniform(3.0, 20.0) if is_truck else rng.uniform(1.0, 8.0))))
            pieces.append(lp)
            total += len(pts) * _DS_M
            task = new_task
            here = nxt
            cur_edge, cur_from, cur_s0 = e, nxt, trim
        if ends_at_exit or total >= length_goal_m or len(pieces) > 400:
            break
    if not pieces:
        return None
    return _assemble(pieces, drv, ends_at_exit, rng), on_pad


@dataclass(frozen=True)
class Moods:
    """A driver is a person with moods, not a controller: along the path, stretches of ``stretch_m`` metres
    (uniform) each get a speed factor. On open road the factor is ``open_road`` (small changes of pace, so
    through-road speeds keep their calibration), or with ``p_open_slow`` a hesitation over ``slow_m``; near a
    junction, roundabout or pad (within ``near_m`` before it, and in it) a stretch is cruising (``cruise``),
    hesitating (``p_hesitate``: ``hesitate``) or creeping (``p_creep``: ``creep``), and starts with a stop for no visible reason with ``p_stop`` (dwell ``stop_s``),
    after which the driver pulls away from standstill. Factors scale the speed caps; the curvature,
    lateral-acceleration and yaw-rate limits still apply."""

    stretch_m: tuple[float, float] = (30.0, 120.0)
    near_m: float = 60.0
    open_road: tuple[float, float] = (0.9, 1.06)
    cruise: tuple[float, float] = (0.85, 1.08)
    p_hesitate: float = 0.25
    hesitate: tuple[float, float] = (0.35, 0.7)
    p_creep: float = 0.05
    creep: tuple[float, float] = (0.12, 0.3)
    slow_m: tuple[float, float] = (6.0, 20.0)  # hesitating and creeping are short: a yield, not a slow drive
    p_stop: float = 0.12
    stop_s: tuple[float, float] = (1.0, 6.0)
    #: chance that an open-road stretch is a short hesitation instead (0: never, and nothing extra is drawn)
    p_open_slow: float = 0.0


MOODS = Moods()
#: per vehicle type, where its drivers' moods differ from :data:`MOODS` (none by default)
CLASS_MOODS: dict[str, Moods] = {}


def _mood_profile(near: npt.NDArray[np.bool_], rng: np.random.Generator, moods: Moods = MOODS
                  ) -> tuple[FloatArray, list[tuple[int, float]]]:
    """(speed factor (n,), stops [(index, dwell s)]) along a path of n points ``_DS_M`` apart; ``near`` (n,) marks
    the points near a decision place."""
    n = len(near)
    factor = np.ones(n)
    stops: list[tuple[int, float]] = []
    i = int(rng.uniform(*moods.stretch_m) / _DS_M * rng.random())  # the first stretch is already under way
    factor[:i] = rng.uniform(*moods.open_road)
    while i < n:
        j = min(n, i + int(rng.uniform(*moods.stretch_m) / _DS_M))
        u = rng.random()
        if not near[i:j].any():
            if u < moods.p_open_slow:  # slowing on open road for no visible reason: a short hesitation
                j = min(n, i + int(rng.uniform(*moods.slow_m) / _DS_M))
                factor[i:j] = rng.uniform(*moods.hesitate)
            else:
                factor[i:j] = rng.uniform(*moods.open_road)
            i = j
            continue
        if u < moods.p_creep + moods.p_hesitate:
            f = rng.uniform(*(moods.creep if u < moods.p_creep else moods.hesitate))
            j = min(n, i + int(rng.uniform(*moods.slow_m) / _DS_M))
        else:
            f = rng.uniform(*moods.cruise)
        factor[i:j] = f
        if rng.random() < moods.p_stop and i > 0:
            stops.append((i, float(rng.uniform(*moods.stop_s))))
        i = j
    return factor, stops


def _assemble(pieces: Sequence[_Piece], drv: _Driver, ends_at_exit: bool,
              rng: np.random.Generator | None = None) -> _Plan:
    """Concatenate pieces, resample uniformly, smooth, build the speed profile (with :class:`Moods` when ``rng``)."""
    pts = np.concatenate([p.pts for p in pieces])
    decision = np.concatenate([np.full(len(p.pts), p.decision) for p in pieces])
    cap = np.concatenate([p.cap for p in pieces])
    task = np.concatenate([p.task for p in pieces])
    stop_raw: list[tuple[int, float]] = []
    off = 0
    for p in pieces:
        stop_raw += [(off + i, d) for i, d in p.stops]
        off += len(p.pts)
    # drop duplicate points, then the points of back-and-forth cusps (a join whose next piece starts
    # behind the last, a loop's end blended onto a curved lane): no vehicle drives a cusp, and its huge
    # curvature would cap the speed profile near zero
    keep = np.concatenate([[True], np.hypot(*np.diff(pts, axis=0).T) > 1e-6])
    kept = np.flatnonzero(keep)
    for _ in range(_CUSP_PASSES):
        q = pts[kept]
        if len(q) < 3:
            break
        step = np.diff(q, axis=0)
        back = np.einsum("ij,ij->i", step[:-1], step[1:]) / np.maximum(np.hypot(*step[:-1].T), 1e-9)
        cusp = np.flatnonzero(back < -_CUSP_BACK_M) + 1  # the next step goes back along the last one
        if not len(cusp):
            break
        kept = np.delete(kept, cusp[np.r_[True, np.diff(cusp) > 1]])  # non-adjacent first: one per cusp each pass
    keep = np.zeros(len(pts), bool)
    keep[kept] = True
    idx_map = np.cumsum(keep) - 1  # the first point is never a cusp, so every index maps to a kept one
    pts, cap, task, decision = pts[keep], cap[keep], task[keep], decision[keep]
    stop_raw = [(int(idx_map[i]), d) for i, d in stop_raw]
    rs, s_in, s_out = resample_arclength(pts, _DS_M, round_up=False)
    # light smoothing of joins (keep the ends fixed)
    if len(rs) > 9:
        w = np.ones(5) / 5.0
        sm_ = np.stack([np.convolve(np.pad(rs[:, j], 2, mode="edge"), w, mode="valid") for j in range(2)], axis=1)
        sm_[:2], sm_[-2:] = rs[:2], rs[-2:]
        rs = sm_
    near = np.clip(np.searchsorted(s_in, s_out), 0, len(s_in) - 1)
    task_u = task[near]
    cap_u = np.where(task_u == 2, cap[near] * drv.cls.loaded_speed_factor, cap[near])
    stops_d = {int(np.searchsorted(s_out, s_in[i])): d for i, d in stop_raw}
    if rng is not None:
        moods = CLASS_MOODS.get(drv.cls.vehicle_type, MOODS)
        ahead = int(moods.near_m / _DS_M)  # a place counts from near_m before it
        dec_u = decision[near].astype(np.int32)
        csum = np.concatenate([[0], np.cumsum(dec_u)])
        k = np.arange(len(dec_u))
        near_pts = (csum[np.minimum(k + ahead + 1, len(dec_u))] - csum[k]) > 0
        mood, mood_stops = _mood_profile(near_pts, rng, moods)
        cap_u = cap_u * mood
        for i, d in mood_stops:
            stops_d.setdefault(i, d)
    stops = sorted(stops_d.items())
    kappa = np.abs(curvature(rs))
    v = np.minimum(cap_u, drv.v_des)
    # a tighter kink than the class can steer is cut by the tracker (pure pursuit), not crawled through
    kk = np.clip(kappa, 1e-6, _KAPPA_CAP_FACTOR / drv.cls.min_turn_radius_m)
    v = np.minimum(v, np.sqrt(drv.a_lat / kk))
    v = np.minimum(v, 0.95 * YAW_RATE_MAX_RAD_S / kk)
    # widen caps a little backwards/forwards (the car is 5–13 m long, reacts early)
    win = 12
    vpad = np.pad(v, win, mode="edge")
    v = np.min(np.lib.stride_tricks.sliding_window_view(vpad, 2 * win + 1), axis=1)
    for i, _ in stops:
        v[min(i, len(v) - 1)] = 0.0
    # forward (accelerate) and backward (brake) passes in v² form via running minima
    n = len(v)
    ii = np.arange(n) * _DS_M
    a_f, a_b = drv.a_use * drv.a_max, 0.65 * drv.b_max  # margins for the jerk-limited tracker
    w2 = v**2
    w2 = np.minimum(w2, 2 * a_f * ii + np.minimum.accumulate(w2 - 2 * a_f * ii))
    rev = w2[::-1]
    rev = np.minimum(rev, 2 * a_b * ii + np.minimum.accumulate(rev - 2 * a_b * ii))
    vprof = np.sqrt(np.maximum(rev[::-1], 0.0))
    return _Plan(rs, vprof, task_u, [(i, d) for i, d in stops], ends_at_exit)


# --------------------------------------------------------------------------- tracking


def _track(
    plan: _Plan, drv: _Driver, i_start: int, v0: float, n_steps_max: int, rng: np.random.Generator
) -> dict[str, FloatArray]:
    """Follow ``plan`` with a kinematic bicycle (pure pursuit) for up to ``n_steps_max`` steps of
    ``_DT_S``. Returns 10 Hz arrays x, y, heading, speed, accel, yaw_rate, task (n,)."""
    px = plan.pts[:, 0].tolist()
    py = plan.pts[:, 1].tolist()
    vp = plan.vprof.tolist()
    n = len(px)
    stops = [(i, d) for i, d in plan.stops if i >= i_start]
    k_max = 1.0 / drv.cls.min_turn_radius_m
    x, y = px[i_start], py[i_start]
    j2 = min(i_start + 2, n - 1)
    psi = math.atan2(py[j2] - py[i_start], px[j2] - px[i_start])
    v, a, kap = v0, 0.0, 0.0
    idx = i_start
    dwell = 0.0
    idx_seen, stalled, stall_steps, recover_steps = i_start, 0, int(_STALL_S / _DT_S), int(_RECOVER_S / _DT_S)
    if stops and stops[0][0] <= i_start + 1:
        dwell = stops[0][1]
        stops.pop(0)
        v = 0.0
    out_x: list[float] = []
    out_y: list[float] = []
    out_h: list[float] = []
    out_v: list[float] = []
    out_a: list[float] = []
    out_w: list[float] = []
    out_i: list[int] = []
    dk_max = 1.5 * k_max  # max curvature rate, 1/m per s (steering rate: lock to lock ≈ 1.3 s)
    dt = _DT_S
    step = 0
    while step < n_steps_max:
        if step % _OUT_EVERY == 0:
            out_x.append(x)
            out_y.append(y)
            out_h.append(psi)
            out_v.append(v)
            out_a.append(a)
            out_w.append(v * kap)
            out_i.append(idx)
        step += 1
        if dwell > 0.0:
            dwell -= dt
            continue
        # progress: nearest path index, searched forward
        while idx + 1 < n:
            d0 = (px[idx] - x) ** 2 + (py[idx] - y) ** 2
            d1 = (px[idx + 1] - x) ** 2 + (py[idx + 1] - y) ** 2
            if d1 <= d0:
                idx += 1
            else:
                break
        if idx >= n - 3:
            break
        if idx > idx_seen:
            idx_seen, stalled = idx, 0
        else:
            stalled += 1
            if stalled > stall_steps:  # circling a point it cannot reach: the track ends here, not in an orbit
                break
            if stalled % recover_steps == 0:  # past a hook it cut: the nearest point a little further on
                d_here = (px[idx] - x) ** 2 + (py[idx] - y) ** 2
                j_end = min(n - 1, idx + int(_RECOVER_AHEAD_M / _DS_M))
                d_min, j_min = min(((px[j] - x) ** 2 + (py[j] - y) ** 2, j) for j in range(idx, j_end + 1))
                if j_min > idx and d_min < d_here:
                    idx = idx_seen = j_min
                    stalled = 0
        # stops
        if stops:
            si, sd = stops[0]
            if idx >= si - 2 and v < 0.35:
                v, a = 0.0, 0.0
                dwell = sd
                stops.pop(0)
                # served: lift the profile's zero so the vehicle can pull away afterwards
                v_go = max(vp[min(n - 1, si + 1)], 0.5)
                for j in range(max(idx - 2, 0), min(n, si + 2)):
                    vp[j] = max(vp[j], v_go)
                continue
            if idx > si + 6:
                stops.pop(0)
        # longitudinal: jerk-limited tracking of the profile with preview
        ip = min(n - 1, idx + int((0.6 * v + 0.5) / _DS_M))
        vt = min(vp[ip], vp[min(n - 1, idx + 1)] + 0.3)
        if stops and stops[0][0] - idx < 8:
            vt = min(vt, 0.5 * math.sqrt(max(stops[0][0] - idx, 0) * _DS_M * drv.b_max))
        a_des = max(-drv.b_max, min(drv.a_max * min(1.0, drv.a_use + 0.2), 0.9 * (vt - v)))
        da = drv.j_max * dt
        a = a + max(-da, min(da, a_des - a))
        v = v + a * dt
        if v <= 0.0:
            v = 0.0
            a = max(a, 0.0)
        # lateral: pure pursuit
        ld = min(12.0, max(4.0, 3.0 + 0.7 * v))
        il = min(n - 1, idx + int(ld / _DS_M))
        dx, dy = px[il] - x, py[il] - y
        alpha = math.atan2(dy, dx) - psi
        alpha = (alpha + math.pi) % (2 * math.pi) - math.pi
        dist = max(math.hypot(dx, dy), 1.0)
        kc = 2.0 * math.sin(alpha) / dist
        lim = min(k_max, YAW_RATE_MAX_RAD_S / max(v, 1e-3))
        kc = max(-lim, min(lim, kc))
        kap = kap + max(-dk_max * dt, min(dk_max * dt, kc - kap))
        kap = max(-lim, min(lim, kap))
        psi += v * kap * dt
        x += v * math.cos(psi) * dt
        y += v * math.sin(psi) * dt
    idx_arr = np.asarray(out_i, dtype=np.int64)
    return {
        "x": np.asarray(out_x),
        "y": np.asarray(out_y),
        "heading": np.arctan2(np.sin(out_h), np.cos(out_h)),
        "speed": np.asarray(out_v),
        "accel": np.asarray(out_a),
        "yaw_rate": np.asarray(out_w),
        "task": plan.task[idx_arr].astype(np.float64),
    }


def _gnss_noise(n: int, rng: np.random.Generator) -> FloatArray:
    """(n, 2) position noise, m: white (σ 2–8 cm) plus an Ornstein–Uhlenbeck bias (σ 5–30 cm,
    time constant 20–120 s) sampled at 10 Hz."""
    sw = rng.uniform(0.02, 0.08)
    sb = rng.uniform(0.05, 0.3)
    tau = rng.uniform(20.0, 120.0)
    phi = math.exp(-OUTPUT_DT_S / tau)
    q = sb * math.sqrt(1 - phi * phi)
    eps = rng.standard_normal((n, 2)) * q
    b = np.empty((n, 2))
    b[0] = rng.standard_normal(2) * sb
    # first-order recursion, vectorised via cumulative scaling: b_k = φ^k (b0 + Σ φ^-j ε_j)
    # (chunked to stay numerically safe)
    chunk = max(1, int(50.0 * tau / OUTPUT_DT_S / 10))
    start = 0
    prev = b[0] - eps[0]
    while start < n:
        stop = min(n, start + chunk)
        k = np.arange(stop - start)[:, None]
        pw = phi ** (k + 1)
        b[start:stop] = pw * prev + pw * np.cumsum(eps[start:stop] / pw, axis=0)
        prev = b[stop - 1]
        start = stop
    return np.asarray(b + rng.standard_normal((n, 2)) * sw, dtype=np.float64)


# --------------------------------------------------------------------------- public API


def _draw_driver(cls: VehicleClass, rng: np.random.Generator) -> _Driver:
    def u(r: tuple[float, float]) -> float:
        return float(rng.uniform(r[0], r[1]))

    def u_or_fixed(r: tuple[float, float]) -> float:  # a fixed value draws nothing: the default world is unchanged
        return float(r[0]) if r[0] == r[1] else u(r)

    return _Driver(
        cls=cls,
        length_m=round(u(cls.length_m), 2),
        width_m=round(u(cls.width_m), 2),
        v_des=u(cls.v_desired_m_s),
        v_turn=u(cls.v_turn_m_s),
        a_lat=u(cls.a_lat_max_m_s2),
        a_max=u(cls.accel_max_m_s2),
        b_max=u(cls.brake_max_m_s2),
        j_max=u(cls.jerk_max_m_s3),
        lane_frac=float(rng.uniform(0.35, 0.6)),
        cut=float(rng.uniform(0.28, 0.42)),
        p_stop=float(rng.uniform(0.1, 0.35)),
        p_yield=float(rng.uniform(0.05, 0.2)),
        sweep=u_or_fixed(cls.turn_sweep),
        a_use=u_or_fixed(cls.accel_use),
    )


@dataclass
class SimulationStats:
    """Bookkeeping of one :func:`simulate_site` call."""

    vehicles: int = 0
    rows: int = 0
    truncated_off_road: int = 0
    failed_starts: int = 0


def simulate_site(
    site: Site,
    *,
    seed: int,
    duration_s: float,
    n_vehicles: int,
    class_mix: Mapping[str, float] | None = None,
    short_track_share: float = 0.25,
    position_noise: bool = True,
    stats: SimulationStats | None = None,
) -> dict[str, np.ndarray]:
    """Simulate ``n_vehicles`` human-driven vehicles on ``site`` for ``duration_s`` seconds.

    Vehicles appear at staggered times (on pads, mid-route, or entering at a ``pit_exit``) and
    disappear when they leave the site, when their lifetime ends (``short_track_share`` of them
    live only 5–40 s) or at ``duration_s``. Deterministic for a given ``seed``.

    Returns the tracks format as column arrays, one row per vehicle per 0.1 s, sorted by
    (track_id, t): ``site_id`` (str), ``track_id`` (int64), ``t`` (s from 0), ``x``, ``y`` (m,
    site frame, with GNSS-like noise unless ``position_noise=False``), ``heading`` (rad CCW
    from east), ``speed`` (m/s), ``accel`` (m/s²), ``yaw_rate`` (rad/s), ``length``, ``width``
    (m), ``vehicle_type`` (str) — plus ground-truth extras ``task`` ("loaded"/"empty"/"none"),
    ``x_true``, ``y_true`` (m, noise-free). ``stats``, if given, is filled in.
    """
    if duration_s <= 0 or n_vehicles < 0:
        raise ValueError(f"duration_s={duration_s!r} must be > 0 and n_vehicles={n_vehicles!r} ≥ 0")
    mix = dict(DEFAULT_CLASS_MIX if class_mix is None else class_mix)
    unknown = set(mix) - set(VEHICLE_CLASSES)
    if unknown:
        raise ValueError(f"class_mix has unknown vehicle types {sorted(unknown)}; known: {sorted(VEHICLE_CLASSES)}")
    names = sorted(mix)
    probs = np.array([mix[k] for k in names], dtype=np.float64)
    if probs.sum() <= 0 or np.any(probs < 0):
        raise ValueError(f"class_mix weights must be ≥ 0 and not all zero, got {mix}")
    probs /= probs.sum()
    sm = _SiteModel(site)
    st = stats if stats is not None else SimulationStats()
    starts = [n for n in sm.leaves] or list(sm.net.nodes)
    children = np.random.SeedSequence(seed).spawn(max(n_vehicles, 1))
    n_total_steps = int(round(duration_s / _DT_S))
    chunks: dict[str, list[np.ndarray]] = {}
    for vid in range(n_vehicles):
        rng = np.random.default_rng(children[vid])
        cls = VEHICLE_CLASSES[names[int(rng.choice(len(names), p=probs))]]
        drv = _draw_driver(cls, rng)
        t0 = float(rng.uniform(0.0, 0.75 * duration_s)) if rng.random() < 0.8 else 0.0
        k0 = int(round(t0 / OUTPUT_DT_S)) * _OUT_EVERY
        life = float(rng.uniform(5.0, 40.0)) if rng.random() < short_track_share else duration_s
        steps = min(n_total_steps - k0, int(round(life / _DT_S)))
        if steps < 2 * _OUT_EVERY:
            continue
        start = int(starts[int(rng.integers(len(starts)))])
        task0 = "none" if cls.vehicle_type == "pickup" else ("loaded" if rng.random() < 0.5 else "empty")
        res = _build_plan(sm, drv, start, task0, drv.v_des * steps * _DT_S + 100.0, rng)
        if res is None:
            st.failed_starts += 1
            continue
        plan, on_pad = res
        i0, v0 = 0, 0.0
        if sm.net.nodes[start].kind in _EXIT_KINDS or not on_pad:
            v0 = float(plan.vprof[min(4, len(plan.vprof) - 1)])
        if rng.random() < 0.35 and len(plan.pts) > 200:  # start mid-route, already moving
            i0 = int(rng.integers(40, min(len(plan.pts) - 100, 900)))
            v0 = float(plan.vprof[i0])
        tr = _track(plan, drv, i0, v0, steps, rng)
        m = len(tr["x"])
        on = shapely.contains_xy(sm.drivable, tr["x"], tr["y"])
        if not on.all():
            st.truncated_off_road += 1
            m = int(np.argmin(on))
        if m < 2:
            continue
        tr = {k: v[:m] for k, v in tr.items()}
        noise = _gnss_noise(m, rng) if position_noise else np.zeros((m, 2))
        h_noise = rng.normal(0.0, rng.uniform(0.003, 0.01), m) if position_noise else np.zeros(m)
        v_noise = rng.normal(0.0, rng.uniform(0.02, 0.05), m) if position_noise else np.zeros(m)
        speed = np.where(tr["speed"] > 0.0, np.abs(tr["speed"] + v_noise), 0.0)
        cols = {
            "track_id": np.full(m, vid, np.int64),
            "t": np.round((k0 // _OUT_EVERY + np.arange(m)) * OUTPUT_DT_S, 6),
            "x": tr["x"] + noise[:, 0],
            "y": tr["y"] + noise[:, 1],
            "heading": np.arctan2(np.sin(tr["heading"] + h_noise), np.cos(tr["heading"] + h_noise)),
            "speed": speed,
            "accel": tr["accel"],
            "yaw_rate": tr["yaw_rate"],
            "length": np.full(m, drv.length_m),
            "width": np.full(m, drv.width_m),
            "task_code": tr["task"].astype(np.int8),
            "x_true": tr["x"],
            "y_true": tr["y"],
            "type_code": np.full(m, list(VEHICLE_CLASSES).index(cls.vehicle_type), np.int8),
        }
        for k, v in cols.items():
            chunks.setdefault(k, []).append(v)
        st.vehicles += 1
        st.rows += m
    if not chunks:
        empty_f = np.zeros(0)
        out0: dict[str, np.ndarray] = {
            "site_id": np.zeros(0, dtype=str),
            "track_id": np.zeros(0, np.int64),
            **{k: empty_f for k in ("t", "x", "y", "heading", "speed", "accel", "yaw_rate", "length", "width")},
            "vehicle_type": np.zeros(0, dtype=str),
            "task": np.zeros(0, dtype=str),
            "x_true": empty_f,
            "y_true": empty_f,
        }
        return out0
    cat = {k: np.concatenate(v) for k, v in chunks.items()}
    n_rows = len(cat["t"])
    types = np.array(list(VEHICLE_CLASSES))
    out: dict[str, np.ndarray] = {
        "site_id": np.full(n_rows, site.site_id),
        "track_id": cat["track_id"],
        "t": cat["t"],
        "x": cat["x"],
        "y": cat["y"],
        "heading": cat["heading"],
        "speed": cat["speed"],
        "accel": cat["accel"],
        "yaw_rate": cat["yaw_rate"],
        "length": cat["length"],
        "width": cat["width"],
        "vehicle_type": types[cat["type_code"]],
        "task": np.array(TASK_CODES)[cat["task_code"]],
        "x_true": cat["x_true"],
        "y_true": cat["y_true"],
    }
    return out
