"""One procedural open-pit mine site from a seed: where it is, what it is called, how it is built.

:func:`generate_site` picks the region (lon/lat anchor, drive side) and name, then drives the
:class:`~model_export.world.layout.SiteBuilder` (pit and ramp, haul terminals, parallel roads,
links, roadside pads, roundabout) and :func:`~model_export.world.footprint.assemble_footprint`.
All randomness comes from ``numpy.random.default_rng(seed)``: same seed → identical site.
Site frame, metres (``docs/design.md``, "Frames").

Guarantees the driver model can rely on (checked by ``tests/test_world_sites.py``):
every edge centreline runs node centre to node centre, sampled every ~1.25 m, and the full
road width along it is drivable (except inside a roundabout island, see ``Node``); the disk
of ``radius_m`` round every junction / pad / pit-exit node is drivable and hole-free; every
leaf node is a pad (kind in ``PAD_KINDS``), pads have a clear radius ≥ 28 m.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Literal

import numpy as np

from model_export.world.footprint import assemble_footprint
from model_export.world.layout import SiteBuilder
from model_export.world.roadnet import NodeKind, RoadNetwork, Site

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

# ----------------------------------------------------------------------------- the site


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
    g = SiteBuilder(rng, width, height, pad_radius_m=STYLE_PAD_RADIUS_M[style])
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
    drivable_parts, non_drivable_parts, area = assemble_footprint(g)
    net = RoadNetwork(nodes=dict(sorted(g.nodes.items())), edges=dict(sorted(g.edges.items())), drivable=area)
    return Site(site_id=site_id, name=name, origin_lon_deg=lon, origin_lat_deg=lat, drive_side=region.drive_side,
                network=net, drivable_parts=drivable_parts, non_drivable_parts=non_drivable_parts, style=style)


def realistic_bench_site(seed: int = 20240601) -> Site:
    """A ~3 km × 2 km site with tens of thousands of polygon vertices (benchmarks use it)."""
    return generate_site("bench-3x2km", seed, size_m=(3000.0, 2000.0))
