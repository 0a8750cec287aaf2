"""A site's footprint: the drivable polygons and non_drivable holes drawn round its road graph.

Site frame, metres (``docs/design.md``, "Frames"). Each road is a polygon between its ragged
left / right boundaries (offsets of the centreline along its normals by the per-sample
half-widths). Junctions get a disk of clear radius ``Node.radius_m``, corners are filleted by a
local morphological closing, pads are irregular blobs. Stockpiles (on pads), berm islands (in
Y-junction gores) and roundabout islands are ``non_drivable`` holes that keep clear of every
road's full width. :func:`assemble_footprint` also sets each node's ``radius_m``.
"""

from __future__ import annotations

import math
from typing import TYPE_CHECKING

import numpy as np
import shapely
from shapely.geometry import Point, Polygon
from shapely.geometry.base import BaseGeometry

from model_export.world.layout import JUNCTION_ZONE_M, PAD_MIN_CLEAR_M, STEP_M, periodic_noise
from model_export.world.polyline import FloatArray, angle_between, tangents
from model_export.world.roadnet import PAD_KINDS, Edge
from service.maps import iter_polygons  # the one polygon walker, shared with the map loader

if TYPE_CHECKING:
    from model_export.world.layout import SiteBuilder


def _valid(g: BaseGeometry) -> BaseGeometry:
    if g.is_valid:
        return g
    polys = iter_polygons(shapely.make_valid(g))
    return shapely.unary_union(polys) if polys else Polygon()


def _road_polygon(e: Edge) -> BaseGeometry:
    cl = e.centerline_m
    t = tangents(cl)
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
    r += rough * periodic_noise(rng, th, perim, 3.0, 10.0, 4)
    return Polygon(c + np.stack([r * np.cos(th), r * np.sin(th)], axis=1))


def assemble_footprint(g: SiteBuilder) -> tuple[list[BaseGeometry], list[BaseGeometry], BaseGeometry]:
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
                    if any(angle_between(u, a) < math.radians(70) for a in arrive):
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
            for piece in iter_polygons(_valid(gore)):
                if piece.area > 60.0:
                    isl = piece.buffer(-1.0)
                    for ip in iter_polygons(isl):
                        if ip.area > 20.0:
                            holes.append(ip)
    drivable = _valid(shapely.unary_union([base] + fills))
    holes = [h for h in (_valid(h) for h in holes) if not h.is_empty]
    area = _valid(drivable.difference(shapely.unary_union(holes))) if holes else drivable
    return iter_polygons(drivable), [p for h in holes for p in iter_polygons(h)], area
