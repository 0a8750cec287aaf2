"""The road-network contract between the site generator (``layout.py``, ``generator.py``) and the driver model.

All coordinates are in the **site frame** (metres, +x east, +y north). A ``RoadNetwork`` is a
graph: nodes are junctions, pads and road ends; edges are roads with a sampled centreline.
Driving code only needs this module and shapely; it never looks at how the site was drawn.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Literal

import numpy as np
import numpy.typing as npt
from shapely.geometry.base import BaseGeometry

NodeKind = Literal[
    "junction",  # T / Y / four-way junction of roads
    "roundabout",  # centre of a roundabout (the island is a non_drivable hole)
    "load_pad",  # loading pad with a shovel: empty trucks go here
    "dump_pad",  # waste dump: loaded trucks go here
    "crusher",  # crusher pad: loaded trucks go here
    "pit_exit",  # top of the in-pit ramp
    "road_end",  # dead end / parking / workshop
]

PAD_KINDS: frozenset[str] = frozenset({"load_pad", "dump_pad", "crusher", "road_end"})


@dataclass
class Node:
    """A graph node. ``radius_m`` is the clear radius around ``xy_m`` (junction mouth / pad size).

    For a ``roundabout`` node, ``radius_m`` is the outer radius of the drivable ring and
    ``island_radius_m`` the radius of the non_drivable island at its centre (both metres);
    edges still run to the centre, so a driver leaves the centreline at ``radius_m`` and goes
    round the ring (between the two radii) to the exit edge. ``island_radius_m`` is 0 elsewhere.
    """

    node_id: int
    xy_m: tuple[float, float]
    kind: NodeKind
    radius_m: float = 0.0
    island_radius_m: float = 0.0


@dataclass
class Edge:
    """A road between nodes ``a`` and ``b``.

    ``centerline_m`` is (N, 2), sampled every ~1–2 m, running from node ``a`` to node ``b``
    (its ends lie at the nodes' centres). ``half_width_left_m`` / ``half_width_right_m`` are
    (N,) distances from the centreline to the ragged edges, left/right as seen travelling
    a → b. ``lanes`` is 1 (single-lane) or 2 (two-lane).
    """

    edge_id: int
    a: int
    b: int
    centerline_m: npt.NDArray[np.float64]
    half_width_left_m: npt.NDArray[np.float64]
    half_width_right_m: npt.NDArray[np.float64]
    lanes: int = 2
    is_ramp: bool = False


@dataclass
class RoadNetwork:
    """Nodes, edges and the resulting drivable geometry of one site (site frame, metres)."""

    nodes: dict[int, Node] = field(default_factory=dict)
    edges: dict[int, Edge] = field(default_factory=dict)
    # Union of drivable polygons minus non_drivable holes (what the map file encodes).
    drivable: BaseGeometry | None = None

    def neighbours(self, node_id: int) -> list[tuple[int, int]]:
        """(edge_id, other_node_id) for every edge touching ``node_id``."""
        out: list[tuple[int, int]] = []
        for e in self.edges.values():
            if e.a == node_id:
                out.append((e.edge_id, e.b))
            elif e.b == node_id:
                out.append((e.edge_id, e.a))
        return out

    def nodes_of_kind(self, *kinds: str) -> list[int]:
        return [n.node_id for n in self.nodes.values() if n.kind in kinds]

    def edge_polyline(self, edge_id: int, from_node: int) -> npt.NDArray[np.float64]:
        """The centreline of ``edge_id`` oriented to start at ``from_node``."""
        e = self.edges[edge_id]
        if e.a == from_node:
            return e.centerline_m
        if e.b == from_node:
            return e.centerline_m[::-1].copy()
        raise ValueError(f"edge {edge_id} does not touch node {from_node}")


@dataclass
class Site:
    """A generated site: identity, geographic anchor, drive side and its road network."""

    site_id: str
    name: str
    origin_lon_deg: float
    origin_lat_deg: float
    drive_side: Literal["right", "left"]
    network: RoadNetwork
    # Drivable polygons (pads, roads) and non_drivable holes (berm islands, stockpiles) as
    # written to the GeoJSON map, site frame.
    drivable_parts: list[BaseGeometry] = field(default_factory=list)
    non_drivable_parts: list[BaseGeometry] = field(default_factory=list)
    # "road": a road-dominated mine; "pad": one shaped by huge irregular loading and dump areas
    style: Literal["road", "pad"] = "road"
