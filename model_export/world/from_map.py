"""Driving on any map: a road network read from a map's drivable area, so :func:`simulate_site` can drive on it.

A mine's imported map (``python -m model_export.mapimport``) has polygons, not roads. The network the driver
model needs (:mod:`model_export.world.roadnet`) is recovered from the geometry itself (site frame throughout):

1. The drivable area is rendered at ``pixel_m`` (default 1 m) with the service's own bitmap renderer, closed and
   opened by a few pixels so survey-scale raggedness does not grow skeleton spurs.
2. Its skeleton (scikit-image) is the road centre lines; the distance transform on it is each point's half width.
3. Skeleton pixels with one neighbour are road ends, with three or more junctions (adjacent ones merged); the
   pixel paths between them are edges (networkx holds the graph). Spurs shorter than the road is wide (a ragged
   bulge, a pad's corner) are pruned repeatedly, and nodes left with two edges are merged away.
4. Node kinds: a road end in ground wider than ``pad_min_width_m`` is a pad (load and dump pads alternate, in a
   seeded order); one near the edge of the map's bounds is a ``pit_exit`` (vehicles enter and leave there);
   others are ``road_end``. Centre lines are smoothed and resampled every ~1.5 m; roads 14 m or wider get two
   lanes.

Entry point: :func:`site_from_map`.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import cv2
import networkx as nx
import numpy as np
import numpy.typing as npt
from shapely.geometry.base import BaseGeometry

from model_export.world.polyline import arclength, resample_arclength
from model_export.world.roadnet import Edge, Node, NodeKind, RoadNetwork, Site
from service.maps import SiteMap, render_bitmap

FloatArray = npt.NDArray[np.float64]
_NEIGH = [(-1, -1), (-1, 0), (-1, 1), (0, -1), (0, 1), (1, -1), (1, 0), (1, 1)]


@dataclass(frozen=True)
class NetworkConfig:
    """How a network is read from a drivable area (metres)."""

    pixel_m: float = 1.0
    smooth_m: float = 2.0  # morphological close + open radius before the skeleton
    pad_min_width_m: float = 36.0  # a road end in ground at least this wide is a pad
    exit_margin_m: float = 40.0  # a road end this close to the bounds' edge is a pit exit
    min_edge_m: float = 8.0  # shorter edges between two junctions are merged into one junction
    two_lane_width_m: float = 14.0
    sample_m: float = 1.5


def _skeleton(drivable: BaseGeometry, cfg: NetworkConfig) -> tuple[npt.NDArray[np.bool_], FloatArray, Any]:
    from skimage.morphology import skeletonize

    bm = render_bitmap(drivable, cfg.pixel_m, margin_m=4 * cfg.pixel_m)
    r = max(1, int(round(cfg.smooth_m / cfg.pixel_m)))
    k = cv2.getStructuringElement(cv2.MORPH_ELLIPSE, (2 * r + 1, 2 * r + 1))
    mask = np.asarray(cv2.morphologyEx(cv2.morphologyEx(bm.mask, cv2.MORPH_CLOSE, k), cv2.MORPH_OPEN, k), np.uint8)
    dist = cv2.distanceTransform((mask > 0).astype(np.uint8), cv2.DIST_L2, 5).astype(np.float64) * cfg.pixel_m
    return skeletonize(mask > 0), dist, bm


def _pixel_graph(skel: npt.NDArray[np.bool_]) -> nx.Graph:
    """Nodes: junction clusters and ends; edges: the pixel paths between them (attribute ``path``: (n, 2) rows, cols)."""
    rows, cols = np.nonzero(skel)
    on = set(zip(rows.tolist(), cols.tolist()))

    def nbrs(p: tuple[int, int]) -> list[tuple[int, int]]:
        r, c = p
        return [(r + dr, c + dc) for dr, dc in _NEIGH if (r + dr, c + dc) in on]

    degree = {p: len(nbrs(p)) for p in on}
    special = {p for p, d in degree.items() if d != 2}
    # merge touching junction pixels into one node
    label: dict[tuple[int, int], int] = {}
    g = nx.Graph()
    for p in special:
        if p in label:
            continue
        nid = len(g)
        stack, members = [p], []
        label[p] = nid
        while stack:
            q = stack.pop()
            members.append(q)
            for n in nbrs(q):
                if n in special and n not in label:
                    label[n] = nid
                    stack.append(n)
        arr = np.array(members, dtype=np.float64)
        g.add_node(nid, rc=arr.mean(axis=0), end=(len(members) == 1 and degree[p] <= 1))
    seen: set[tuple[tuple[int, int], tuple[int, int]]] = set()
    for p in special:
        for first in nbrs(p):
            if first in special:
                if label[first] != label[p] and (p, first) not in seen:
                    seen.add((p, first))
                    seen.add((first, p))
                    g.add_edge(label[p], label[first], path=np.array([p, first], dtype=np.float64))
                continue
            if (p, first) in seen:
                continue
            path = [p, first]
            prev, cur = p, first
            while cur not in special:
                nxt = [n for n in nbrs(cur) if n != prev and n not in path[-3:]]
                if not nxt:
                    break
                prev, cur = cur, nxt[0]
                path.append(cur)
            seen.add((p, first))
            if cur in special:
                seen.add((cur, path[-2]))
                a, b = label[p], label[cur]
                if a != b or len(path) > 8:  # a loop back to the same junction only when it is a real ring
                    if g.has_edge(a, b):  # parallel roads between the same two junctions: keep both, split one
                        mid = len(g)
                        half = len(path) // 2
                        g.add_node(mid, rc=np.array(path[half], dtype=np.float64), end=False)
                        g.add_edge(a, mid, path=np.array(path[: half + 1], dtype=np.float64))
                        g.add_edge(mid, b, path=np.array(path[half:], dtype=np.float64))
                    else:
                        g.add_edge(a, b, path=np.array(path, dtype=np.float64))
    return g


def _path_from(g: nx.Graph, a: int, b: int) -> FloatArray:
    """The pixel path of edge (a, b), oriented from a to b."""
    path: FloatArray = g.edges[a, b]["path"]
    ra = g.nodes[a]["rc"]
    return path if np.hypot(*(path[0] - ra)) <= np.hypot(*(path[-1] - ra)) else path[::-1]


def _length_px(path: FloatArray) -> float:
    return float(np.hypot(*np.diff(path, axis=0).T).sum()) if len(path) > 1 else 0.0


def _merge_degree_two(g: nx.Graph) -> None:
    for n in [n for n in g.nodes if g.degree(n) == 2]:
        if n not in g or g.degree(n) != 2:
            continue
        a, b = list(g.neighbors(n))
        if a == b or g.has_edge(a, b):
            continue
        pa, pb = _path_from(g, a, n), _path_from(g, n, b)
        g.remove_node(n)
        g.add_edge(a, b, path=np.concatenate([pa, pb[1:]]))


def _prune(g: nx.Graph, dist: FloatArray, cfg: NetworkConfig) -> None:
    """Remove spurs shorter than the local width, and edges between junctions shorter than ``min_edge_m``."""
    px = cfg.pixel_m
    for _ in range(6):
        changed = False
        for n in [n for n in g.nodes if g.degree(n) == 1]:
            if n not in g or g.degree(n) != 1:
                continue
            (m,) = list(g.neighbors(n))
            if g.degree(m) < 3:
                continue
            path = _path_from(g, m, n)
            r, c = (int(v) for v in np.round(g.nodes[m]["rc"]))
            width_m = 2.0 * float(dist[r, c])
            end_r, end_c = (int(v) for v in path[-1])
            end_width_m = 2.0 * float(dist[end_r, end_c])
            length_m = _length_px(path) * px
            if length_m < max(width_m, 10.0) and end_width_m < cfg.pad_min_width_m:
                g.remove_node(n)
                changed = True
        _merge_degree_two(g)
        for a, b in list(g.edges):
            if a in g and b in g and a != b and g.degree(a) >= 3 and g.degree(b) >= 3 and g.has_edge(a, b):
                if _length_px(g.edges[a, b]["path"]) * px < cfg.min_edge_m:
                    keep_rc = (g.nodes[a]["rc"] + g.nodes[b]["rc"]) / 2.0
                    for nb in list(g.neighbors(b)):
                        if nb in (a, b) or g.has_edge(a, nb):
                            continue
                        g.add_edge(a, nb, path=np.concatenate([[g.nodes[a]["rc"]], _path_from(g, b, nb)]))
                    g.remove_node(b)
                    g.nodes[a]["rc"] = keep_rc
                    changed = True
        g.remove_nodes_from([n for n in list(g.nodes) if g.degree(n) == 0])
        if not changed:
            break


def _smooth_polyline(pts: FloatArray, window: int) -> FloatArray:
    if len(pts) < 5:
        return pts
    w = min(window, len(pts) // 2 * 2 - 1)
    if w < 3:
        return pts
    k = np.ones(w) / w
    out = pts.copy()
    for d in range(2):
        pad = np.pad(pts[:, d], (w // 2, w // 2), mode="edge")
        out[:, d] = np.convolve(pad, k, mode="valid")
    out[0], out[-1] = pts[0], pts[-1]
    return out


def _resample(pts: FloatArray, step: float) -> FloatArray:
    """Spacing ≤ ``step`` (repeated vertices kept); a path no longer than ``step`` becomes its two ends."""
    if arclength(pts)[-1] <= step:
        return np.array([pts[0], pts[-1]])
    return resample_arclength(pts, step, round_up=True)[0]


def network_from_drivable(drivable: BaseGeometry, *, seed: int = 0, cfg: NetworkConfig | None = None) -> RoadNetwork:
    """The road network of a drivable area (site frame, metres): see the module docstring."""
    cfg = cfg or NetworkConfig()
    skel, dist, bm = _skeleton(drivable, cfg)
    g = _pixel_graph(skel)
    _prune(g, dist, cfg)
    if g.number_of_edges() == 0:
        raise ValueError("no roads found in the drivable area (is it smaller than a road?)")
    # keep the largest connected part: vehicles must be able to reach every node
    part = max(nx.connected_components(g), key=lambda c: sum(_length_px(g.edges[e]["path"]) for e in g.subgraph(c).edges))
    g = g.subgraph(part).copy()
    p = cfg.pixel_m

    def to_site(rc: FloatArray) -> FloatArray:
        rc = np.atleast_2d(rc)
        return np.stack([bm.x0_m + (rc[:, 1] + 0.5) * p, bm.y_top_m - (rc[:, 0] + 0.5) * p], axis=1)

    def half_width(rc: FloatArray) -> FloatArray:
        rc = np.atleast_2d(rc)
        r = np.clip(np.round(rc[:, 0]).astype(int), 0, dist.shape[0] - 1)
        c = np.clip(np.round(rc[:, 1]).astype(int), 0, dist.shape[1] - 1)
        return np.maximum(dist[r, c], 1.5)

    x0, y0, x1, y1 = drivable.bounds
    rng = np.random.default_rng(seed)
    ids = {n: i for i, n in enumerate(sorted(g.nodes))}
    net = RoadNetwork(drivable=drivable)
    ends = [n for n in g.nodes if g.degree(n) == 1]
    pads = [n for n in ends if 2.0 * float(half_width(g.nodes[n]["rc"])[0]) >= cfg.pad_min_width_m]
    exits = []
    for n in ends:
        if n in pads:
            continue
        x, y = to_site(g.nodes[n]["rc"])[0]
        if min(x - x0, x1 - x, y - y0, y1 - y) <= cfg.exit_margin_m:
            exits.append(n)
    order = [pads[i] for i in rng.permutation(len(pads))]
    pad_kind: dict[int, NodeKind] = {n: ("load_pad" if k % 2 == 0 else "dump_pad") for k, n in enumerate(order)}
    for n in g.nodes:
        rc = g.nodes[n]["rc"]
        hw = float(half_width(rc)[0])
        kind: NodeKind
        if n in pad_kind:
            kind = pad_kind[n]
        elif n in exits:
            kind = "pit_exit"
        elif g.degree(n) == 1:
            kind = "road_end"
        else:
            kind = "junction"
        xy = to_site(rc)[0]
        net.nodes[ids[n]] = Node(ids[n], (float(xy[0]), float(xy[1])), kind,
                                 radius_m=hw * (1.0 if kind != "junction" else 1.2))
    for k, (a, b) in enumerate(sorted(g.edges, key=lambda e: (ids[e[0]], ids[e[1]]))):
        path = _path_from(g, a, b)
        pts = _smooth_polyline(to_site(path), window=max(3, int(round(6.0 / p)) | 1))
        pts[0], pts[-1] = net.nodes[ids[a]].xy_m, net.nodes[ids[b]].xy_m
        pts = _resample(pts, cfg.sample_m)
        # half widths along the resampled line, from the pixel path's distance transform
        src = to_site(path)
        s_src = np.concatenate([[0.0], np.cumsum(np.hypot(*np.diff(src, axis=0).T))])
        s_dst = np.concatenate([[0.0], np.cumsum(np.hypot(*np.diff(pts, axis=0).T))])
        hw = np.interp(s_dst * (s_src[-1] / max(s_dst[-1], 1e-9)), s_src, half_width(path))
        lanes = 2 if float(np.median(2.0 * hw)) >= cfg.two_lane_width_m else 1
        net.edges[k] = Edge(k, ids[a], ids[b], pts, hw.copy(), hw.copy(), lanes=lanes)
    return net


def site_from_map(site_map: SiteMap, *, seed: int = 0, cfg: NetworkConfig | None = None) -> Site:
    """A drivable :class:`Site` for :func:`model_export.world.driving.simulate_site` from a loaded map."""
    net = network_from_drivable(site_map.drivable, seed=seed, cfg=cfg)
    return Site(site_id=site_map.site_id, name=site_map.name, origin_lon_deg=site_map.origin_lon_deg,
                origin_lat_deg=site_map.origin_lat_deg, drive_side=site_map.drive_side, network=net,
                drivable_parts=[site_map.drivable], non_drivable_parts=[])


def network_summary(net: RoadNetwork) -> dict[str, Any]:
    kinds: dict[str, int] = {}
    for n in net.nodes.values():
        kinds[n.kind] = kinds.get(n.kind, 0) + 1
    length = sum(float(np.hypot(*np.diff(e.centerline_m, axis=0).T).sum()) for e in net.edges.values())
    return {"nodes": kinds, "edges": len(net.edges), "road_km": round(length / 1000.0, 2)}
