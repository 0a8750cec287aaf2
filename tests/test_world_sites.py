"""Procedural mine sites (model_export/world/sites.py): graph, geometry, map file, PNG."""

from __future__ import annotations

import json
import math
from pathlib import Path

import numpy as np
import pytest
import shapely
from shapely.geometry import LinearRing, LineString, Point, Polygon

from model_export.world.roadnet import PAD_KINDS, Site
from model_export.world.sites import (
    ONE_LANE_WIDTH_M,
    REGIONS,
    TWO_LANE_WIDTH_M,
    find_switchbacks,
    generate_site,
    local_radius_m,
    realistic_bench_site,
    render_site_png,
    site_to_geojson,
    write_site_geojson,
)
from service.geometry import SiteProjection

SEEDS = (0, 3, 8)  # 0: left-hand drive with a roundabout; 8: left-hand; 3: right-hand


@pytest.fixture(scope="module")
def sites() -> dict[int, Site]:
    return {seed: generate_site(f"test-{seed}", seed) for seed in SEEDS}


def _normals(cl: np.ndarray) -> np.ndarray:
    t = np.gradient(cl, axis=0)
    t /= np.hypot(t[:, 0], t[:, 1])[:, None]
    return np.stack([-t[:, 1], t[:, 0]], axis=1)


def test_same_seed_same_site(sites: dict[int, Site]) -> None:
    a = sites[3]
    b = generate_site("test-3", 3)
    assert (a.name, a.origin_lon_deg, a.origin_lat_deg, a.drive_side) == (b.name, b.origin_lon_deg, b.origin_lat_deg, b.drive_side)
    assert a.network.nodes == b.network.nodes
    assert a.network.edges.keys() == b.network.edges.keys()
    for k, ea in a.network.edges.items():
        eb = b.network.edges[k]
        np.testing.assert_array_equal(ea.centerline_m, eb.centerline_m)
        np.testing.assert_array_equal(ea.half_width_left_m, eb.half_width_left_m)
        np.testing.assert_array_equal(ea.half_width_right_m, eb.half_width_right_m)
    assert a.network.drivable is not None and b.network.drivable is not None
    assert a.network.drivable.equals_exact(b.network.drivable, 0.0)
    assert site_to_geojson(a) == site_to_geojson(b)
    assert sites[0].network.drivable is not None
    assert not sites[0].network.drivable.equals(a.network.drivable)


def test_geojson_contract(sites: dict[int, Site]) -> None:
    for site in sites.values():
        doc = json.loads(json.dumps(site_to_geojson(site)))
        assert doc["type"] == "FeatureCollection"
        meta = doc["site"]
        assert set(meta) == {"id", "name", "origin", "drive_side", "style"} and meta["style"] in ("road", "pad")
        assert meta["id"] == site.site_id and meta["drive_side"] in ("left", "right")
        region = next(r for r in REGIONS if r.lon[0] <= meta["origin"]["lon"] <= r.lon[1]
                      and r.lat[0] <= meta["origin"]["lat"] <= r.lat[1])
        assert region.drive_side == meta["drive_side"]
        proj = SiteProjection(meta["origin"]["lon"], meta["origin"]["lat"])
        classes = set()
        for feat in doc["features"]:
            assert feat["type"] == "Feature"
            classes.add(feat["properties"]["class"])
            geom = feat["geometry"]
            assert geom["type"] in ("Polygon", "MultiPolygon")
            polys = [geom["coordinates"]] if geom["type"] == "Polygon" else geom["coordinates"]
            for rings in polys:
                site_rings = []
                for i, ring in enumerate(rings):
                    assert len(ring) >= 4 and ring[0] == ring[-1]
                    arr = np.asarray(ring, dtype=np.float64)
                    assert np.all(np.abs(arr[:, 0]) <= 180) and np.all(np.abs(arr[:, 1]) <= 90)
                    assert np.all(np.abs(arr[:, 0] - meta["origin"]["lon"]) < 0.1)  # lon first, near origin
                    assert np.all(np.abs(arr[:, 1] - meta["origin"]["lat"]) < 0.1)
                    assert LinearRing(arr).is_ccw == (i == 0)  # RFC 7946: exterior CCW, holes CW
                    x, y = proj.to_site(arr[:, 0], arr[:, 1])
                    site_rings.append(np.stack([x, y], axis=1))
                assert Polygon(site_rings[0], site_rings[1:]).is_valid
        assert classes == {"drivable", "non_drivable"}


def test_written_map_loads_with_service(sites: dict[int, Site], tmp_path: Path) -> None:
    maps = pytest.importorskip("service.maps")
    for site in sites.values():
        path = tmp_path / f"{site.site_id}.geojson"
        write_site_geojson(site, path)
        sm = maps.load_site_map(path)
        assert sm.warnings == []
        assert (sm.site_id, sm.drive_side, sm.name) == (site.site_id, site.drive_side, site.name)
        assert site.network.drivable is not None
        assert sm.drivable.area == pytest.approx(site.network.drivable.area, rel=1e-4)


def test_drivable_holds_every_road(sites: dict[int, Site]) -> None:
    for site in sites.values():
        net = site.network
        area = net.drivable
        assert area is not None and area.is_valid and area.area > 1e5
        rings = {n: nd for n, nd in net.nodes.items() if nd.kind == "roundabout"}
        for e in net.edges.values():
            cl = e.centerline_m
            n = _normals(cl)
            pts = np.concatenate([cl, cl + n * (0.95 * e.half_width_left_m[:, None]),
                                  cl - n * (0.95 * e.half_width_right_m[:, None])])
            ok = shapely.intersects_xy(area, pts[:, 0], pts[:, 1])
            for nid in (e.a, e.b):  # a roundabout's island sits on the node; drivers go round the ring
                if nid in rings:
                    ok |= np.hypot(*(pts - np.asarray(rings[nid].xy_m)).T) < rings[nid].radius_m
            assert ok.all(), f"{site.site_id} edge {e.edge_id}: {int((~ok).sum())} samples off drivable ground"


def test_node_areas_clear(sites: dict[int, Site]) -> None:
    for site in sites.values():
        net = site.network
        assert net.drivable is not None
        for nid, nd in net.nodes.items():
            if nd.kind == "roundabout":
                assert 0 < nd.island_radius_m < nd.radius_m - 12.0
                ring = Point(nd.xy_m).buffer(nd.radius_m * 0.98).difference(Point(nd.xy_m).buffer(nd.island_radius_m + 0.5))
                assert net.drivable.contains(ring)
                assert not net.drivable.contains(Point(nd.xy_m))
                continue
            assert nd.radius_m >= (28.0 if nd.kind in PAD_KINDS else 20.0)
            assert net.drivable.contains(Point(nd.xy_m).buffer(nd.radius_m * 0.98)), (site.site_id, nid, nd.kind)
    assert any(nd.kind == "roundabout" for nd in sites[0].network.nodes.values())


def test_centreline_sampling_and_curvature(sites: dict[int, Site]) -> None:
    for site in sites.values():
        net = site.network
        for e in net.edges.values():
            cl = e.centerline_m
            assert cl.shape[1] == 2 and len(e.half_width_left_m) == len(cl) == len(e.half_width_right_m)
            np.testing.assert_allclose(cl[0], net.nodes[e.a].xy_m, atol=1e-9)
            np.testing.assert_allclose(cl[-1], net.nodes[e.b].xy_m, atol=1e-9)
            step = np.hypot(*np.diff(cl, axis=0).T)
            assert step.min() >= 0.9 and step.max() <= 2.0
            if not e.is_ramp:
                assert local_radius_m(cl).min() >= 15.5, (site.site_id, e.edge_id)
            assert LineString(cl).is_simple


def test_widths(sites: dict[int, Site]) -> None:
    lanes_seen = set()
    for site in sites.values():
        for e in site.network.edges.values():
            w = e.half_width_left_m + e.half_width_right_m
            lo, hi = TWO_LANE_WIDTH_M if e.lanes == 2 else ONE_LANE_WIDTH_M
            assert lo - 1e-6 <= w.min() and w.max() <= hi + 1e-6, (e.edge_id, e.lanes, w.min(), w.max())
            assert e.half_width_left_m.min() > 3.0 and e.half_width_right_m.min() > 3.0
            lanes_seen.add(e.lanes)
            if len(w) > 200:  # drifts and is ragged, not a constant-width buffer
                assert w.max() - w.min() > 1.0
                assert np.abs(np.diff(e.half_width_left_m)).max() > 0.05
    assert lanes_seen == {1, 2}


def test_graph_kinds_and_leaves(sites: dict[int, Site]) -> None:
    for site in sites.values():
        net = site.network
        kinds = [nd.kind for nd in net.nodes.values()]
        assert 2 <= kinds.count("load_pad") <= 8
        assert 1 <= kinds.count("dump_pad") + kinds.count("crusher") <= 3
        assert kinds.count("pit_exit") == 1
        ramps = [e for e in net.edges.values() if e.is_ramp]
        hairpins = [h for e in ramps for h in find_switchbacks(e.centerline_m)]
        assert hairpins, site.site_id
        for _, _, radius in hairpins:
            assert 14.0 <= radius <= 26.0
        degrees = {nid: len(net.neighbours(nid)) for nid in net.nodes}
        assert min(degrees.values()) >= 1
        for nid, deg in degrees.items():
            if deg == 1:
                assert net.nodes[nid].kind in PAD_KINDS, (site.site_id, nid, net.nodes[nid].kind)
        assert max(degrees.values()) >= 3
        # connected: every node reachable from the pit exit
        start = net.nodes_of_kind("pit_exit")[0]
        seen, todo = {start}, [start]
        while todo:
            for _, other in net.neighbours(todo.pop()):
                if other not in seen:
                    seen.add(other)
                    todo.append(other)
        assert seen == set(net.nodes)


def test_bench_site_size() -> None:
    site = realistic_bench_site()
    assert site.network.drivable is not None
    x0, y0, x1, y1 = site.network.drivable.bounds
    assert 1500 < x1 - x0 <= 3000 and 1000 < y1 - y0 <= 2000
    verts = sum(len(p.exterior.coords) + sum(len(r.coords) for r in p.interiors) for p in site.drivable_parts)
    assert verts > 5000


def test_size_validation() -> None:
    with pytest.raises(ValueError, match="size_m"):
        generate_site("x", 1, size_m=(100.0, 2000.0))


def test_render_png(sites: dict[int, Site], tmp_path: Path) -> None:
    cv2 = pytest.importorskip("cv2")
    site = sites[3]
    path = tmp_path / "site.png"
    render_site_png(site, path, px_per_m=0.25, draw_graph=True)
    img = cv2.imread(str(path))
    assert site.network.drivable is not None
    x0, y0, x1, y1 = site.network.drivable.bounds
    assert img.shape[1] == math.ceil((x1 - x0 + 60) * 0.25)
    white = (img == 255).all(axis=2).mean()
    assert 0.005 < white < 0.5
    render_site_png(site, tmp_path / "plain.png", px_per_m=0.25, draw_graph=False)
    plain = cv2.imread(str(tmp_path / "plain.png"))
    assert set(np.unique(plain[..., 0])) >= {0, 255}


@pytest.mark.slow  # generates and measures several full-size sites
def test_site_styles_shape_the_ground() -> None:
    """Road-dominated sites have real-mine road widths; pad-dominated ones are shaped by large open areas."""
    from model_export.world.geometry_stats import geometry_stats

    road = geometry_stats(generate_site("style-road", 5, style="road").network.drivable, with_network=False)
    pad = generate_site("style-pad", 5, style="pad")
    assert pad.style == "pad"
    pad_stats = geometry_stats(pad.network.drivable, with_network=False)
    assert road["road_width_m"]["median"] >= 26.0
    assert pad_stats["area_over_30m_from_edge"] >= 0.15 > road["area_over_30m_from_edge"]
