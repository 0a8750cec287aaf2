"""Where a sample happens, read from its site's map alone, and whether the modes cover the branch taken.

Places come from the road network read off the drivable geometry (:func:`model_export.world.from_map.
network_from_drivable`: skeleton junctions, pads), so they exist for imported real maps as well as generated
ones. One label per sample, first match wins:

* ``junction`` — the ground-truth future (or the current position) passes within ``JUNCTION_MARGIN_M`` of a
  junction node's radius: the vehicle goes through a branch point;
* ``pad`` — the current position lies within a load / dump pad node's radius;
* ``bend`` — the ground truth turns by more than ``BEND_DEG`` over the horizon on a plain road (switchback
  ramps show up here: a 2-D map carries no grade, so a ramp is not told apart from any other bend);
* ``road`` — the rest: straight-ish driving on a road.

**Junction coverage**: a sample has a branch ahead when its ground truth reaches its closest approach to the
junction node at least 1 s from now (the choice is still ahead) and it travels at least ``BRANCH_MIN_TRAVEL_M``.
The branch taken is the turn the vehicle makes: left, straight or right by its heading over the horizon's last
second against its heading now (within ``BRANCH_TOLERANCE_DEG``: straight). A mode takes the branch when it
makes the same turn. Coverage is the share of samples with a branch ahead where some mode does. (Mine
junctions are 30–60 m across, more than a vehicle covers in 6 s, so where the vehicle is heading at the end
tells the branches apart, not where it leaves the junction area.)
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
import numpy.typing as npt

from service.maps import SiteMap

PLACES = ("junction", "pad", "bend", "road")
JUNCTION_MARGIN_M = 5.0
BEND_DEG = 45.0
BRANCH_TOLERANCE_DEG = 30.0
BRANCH_MIN_TRAVEL_M = 5.0


@dataclass(frozen=True)
class SiteNodes:
    """Junction and pad nodes of one site: centres (K, 2) site frame m and radii (K,) m."""

    junction_xy: npt.NDArray[np.float64]
    junction_r: npt.NDArray[np.float64]
    pad_xy: npt.NDArray[np.float64]
    pad_r: npt.NDArray[np.float64]


def site_nodes(site: SiteMap) -> SiteNodes:
    """The junctions and pads of a site's map (skeleton network)."""
    from model_export.world.from_map import network_from_drivable

    net = network_from_drivable(site.drivable)
    junc = [n for n in net.nodes.values() if n.kind == "junction"]
    pads = [n for n in net.nodes.values() if n.kind in ("load_pad", "dump_pad")]

    def arr(nodes: list, attr: str) -> npt.NDArray[np.float64]:  # type: ignore[type-arg]
        if attr == "xy":
            return np.array([n.xy_m for n in nodes], dtype=np.float64).reshape(-1, 2)
        return np.array([n.radius_m for n in nodes], dtype=np.float64)

    return SiteNodes(arr(junc, "xy"), arr(junc, "r"), arr(pads, "xy"), arr(pads, "r"))


def _nearest_node(paths_xy: npt.NDArray[np.float64], xy: npt.NDArray[np.float64], r: npt.NDArray[np.float64]
                  ) -> tuple[npt.NDArray[np.int64], npt.NDArray[np.float64]]:
    """Per path (N, T, 2): the node with the smallest (distance − radius) over the path, and that clearance."""
    d = np.hypot(paths_xy[:, :, None, 0] - xy[None, None, :, 0], paths_xy[:, :, None, 1] - xy[None, None, :, 1])
    clear = (d - r[None, None, :]).min(axis=1)  # (N, K)
    k = clear.argmin(axis=1)
    return k, clear[np.arange(len(k)), k]


def _heading_change_deg(gt_agent: npt.NDArray[np.float64]) -> npt.NDArray[np.float64]:
    """|heading at the end − heading at the start| (N,) of agent-frame futures (start = the agent's heading)."""
    d = gt_agent[:, -1] - gt_agent[:, -3]
    moving = np.hypot(d[:, 0], d[:, 1]) > 0.3
    return np.where(moving, np.degrees(np.abs(np.arctan2(d[:, 1], d[:, 0]))), 0.0)


def classify_places(nodes: SiteNodes, pose: npt.ArrayLike, gt_site: npt.ArrayLike, gt_agent: npt.ArrayLike
                    ) -> tuple[npt.NDArray[np.int8], npt.NDArray[np.int64]]:
    """(place index into :data:`PLACES` (N,), junction node index or −1 (N,)) for samples of one site."""
    p = np.asarray(pose, dtype=np.float64)
    g = np.asarray(gt_site, dtype=np.float64)
    n = len(p)
    place = np.full(n, PLACES.index("road"), dtype=np.int8)
    junction = np.full(n, -1, dtype=np.int64)
    if n == 0:
        return place, junction
    path = np.concatenate([p[:, None, :2], g], axis=1)
    bend = _heading_change_deg(np.asarray(gt_agent, dtype=np.float64)) > BEND_DEG
    place[bend] = PLACES.index("bend")
    if len(nodes.pad_xy):
        d = np.hypot(p[:, None, 0] - nodes.pad_xy[None, :, 0], p[:, None, 1] - nodes.pad_xy[None, :, 1])
        place[(d <= nodes.pad_r[None, :]).any(axis=1)] = PLACES.index("pad")
    if len(nodes.junction_xy):
        k, clear = _nearest_node(path, nodes.junction_xy, nodes.junction_r)
        at = clear <= JUNCTION_MARGIN_M
        place[at] = PLACES.index("junction")
        junction[at] = k[at]
    return place, junction


def _turn_class(path_site: npt.NDArray[np.float64], heading_now: float) -> int:
    """−1 right, 0 straight, +1 left: the heading of the path's last 1 s against ``heading_now``
    (``BRANCH_TOLERANCE_DEG`` either way counts as straight); 0 for a path that barely moves at its end."""
    d = path_site[-1] - path_site[-3]
    if math.hypot(d[0], d[1]) < 0.3:
        return 0
    turn = math.degrees(math.remainder(math.atan2(d[1], d[0]) - heading_now, 2 * math.pi))
    return 0 if abs(turn) <= BRANCH_TOLERANCE_DEG else (1 if turn > 0 else -1)


def junction_coverage(nodes: SiteNodes, junction: npt.ArrayLike, pose: npt.ArrayLike, gt_site: npt.ArrayLike,
                      pred_site: npt.ArrayLike) -> tuple[npt.NDArray[np.bool_], npt.NDArray[np.bool_]]:
    """(has a branch ahead (N,), some mode takes it (N,)) for samples of one site; ``junction`` from
    :func:`classify_places` (−1 = not at a junction), ``pred_site`` (N, M, H, 2) site frame."""
    j = np.asarray(junction, dtype=np.int64)
    p = np.asarray(pose, dtype=np.float64)
    g = np.asarray(gt_site, dtype=np.float64)
    q = np.asarray(pred_site, dtype=np.float64)
    has = np.zeros(len(j), dtype=bool)
    hit = np.zeros(len(j), dtype=bool)
    for i in np.flatnonzero(j >= 0):
        c = nodes.junction_xy[j[i]]
        path = np.concatenate([p[i, None, :2], g[i]])
        d = np.hypot(path[:, 0] - c[0], path[:, 1] - c[1])
        if int(d.argmin()) < 2 or np.hypot(*(path[-1] - path[0])) < BRANCH_MIN_TRAVEL_M:
            continue  # the junction is behind or under the vehicle already, or it hardly moves: no choice ahead
        has[i] = True
        want = _turn_class(path, float(p[i, 2]))
        hit[i] = any(_turn_class(np.concatenate([p[i, None, :2], q[i, m]]), float(p[i, 2])) == want
                     for m in range(q.shape[1]))
    return has, hit


__all__ = ["PLACES", "SiteNodes", "site_nodes", "classify_places", "junction_coverage", "JUNCTION_MARGIN_M",
           "BEND_DEG", "BRANCH_TOLERANCE_DEG"]
