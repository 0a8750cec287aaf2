import copy
import gc
import json
import logging
import math
import sys
from pathlib import Path
from typing import Any

import numpy as np
import pytest
import shapely
from shapely.geometry import Point, Polygon, box

from service.geometry import SiteProjection
from service.maps import TILE_SIZE_M, MapError, load_maps_dir, load_site_map, parse_site_map
from tests.conftest import map_doc, write_map

ROAD = box(-5, -100, 5, 100)


def test_load_sample_maps(repo_root: Path) -> None:
    sites = load_maps_dir(repo_root / "maps")
    assert sites, "maps/ ships at least one site"
    for sm in sites.values():
        assert sm.drivable.is_valid and sm.drivable.area > 1000
        assert sm.warnings == []
        x0, y0, x1, y1 = sm.bounds_m
        assert x1 > x0 and y1 > y0
        assert sm.bitmap.mask.dtype == np.uint8


def test_demo_pit_has_junction_pad_and_berm(repo_root: Path) -> None:
    sm = load_site_map(repo_root / "maps" / "demo-pit.geojson")
    assert sm.site_id == "demo-pit" and sm.drive_side == "right"
    # the berm island is a hole in the drivable ground, the road around it is drivable
    yc = 12 * np.sin(-170.0 / 90.0)  # road centreline
    assert not sm.contains_xy(-170.0, yc)
    assert sm.contains_xy(-170.0, yc + 9.0) and sm.contains_xy(-170.0, yc - 9.0)
    assert sm.contains_xy(70.0, 250.0)  # loading pad
    assert sm.contains_xy(40.0, 5.0)  # T-junction


def test_bitmap_matches_geometry() -> None:
    sm = parse_site_map(map_doc([ROAD, Point(0, 100).buffer(30)], [Point(0, 100).buffer(8)]))
    bm = sm.bitmap
    rows, cols = np.mgrid[0 : bm.mask.shape[0], 0 : bm.mask.shape[1]]
    xs = bm.x0_m + (cols + 0.5) * bm.pixel_size_m
    ys = bm.y_top_m - (rows + 0.5) * bm.pixel_size_m
    truth = sm.contains_xy(xs.ravel(), ys.ravel()).reshape(bm.mask.shape)
    disagree = truth != (bm.mask > 0)
    # only edge pixels may disagree: every disagreeing pixel centre lies within one pixel of the boundary
    assert disagree.mean() < 0.01
    from shapely import distance, points

    d = distance(sm.drivable.boundary, points(xs[disagree], ys[disagree]))
    assert np.all(d <= bm.pixel_size_m)


def test_site_must_be_feature_collection() -> None:
    doc = map_doc([ROAD])
    doc["type"] = "Feature"
    with pytest.raises(MapError, match=r"f.geojson: type: Input should be 'FeatureCollection', got 'Feature'"):
        parse_site_map(doc, "f.geojson")


@pytest.mark.parametrize(
    "mutate,match",
    [
        (lambda d: d.pop("site"), r"site: the foreign member 'site'"),
        (lambda d: d["site"].pop("origin"), r"site.origin: must be"),
        (lambda d: d["site"].__setitem__("origin", {"lon": 190.0, "lat": 0.0}), r"site.origin.lon: Input should be less than or equal to 180, got 190.0"),
        (lambda d: d["site"].__setitem__("drive_side", "middle"), r"site.drive_side: Input should be 'right' or 'left', got 'middle'"),
        (lambda d: d["site"].__setitem__("id", "../etc"), r"site.id: '../etc' is not a site id"),
        (lambda d: d["features"][0]["properties"].__setitem__("class", "road"), r"features\[0\].properties.class: Input should be 'drivable' or 'non_drivable', got 'road'"),
        (
            lambda d: d["features"][0].__setitem__("geometry", {"type": "LineString", "coordinates": [[0, 0], [1, 1]]}),
            r"features\[0\].geometry.type: Input should be 'Polygon' or 'MultiPolygon', got 'LineString'",
        ),
        (
            lambda d: d["features"][0]["geometry"]["coordinates"][0][1].__setitem__(1, 91.0),
            r"features\[0\].geometry.coordinates\[0\]\[1\]: latitude 91.0",
        ),
        (lambda d: d["features"][0]["geometry"]["coordinates"][0].pop(), r"ring is not closed"),
        (lambda d: d.__setitem__("features", []), r"no 'drivable' feature"),
    ],
)
def test_validation_errors_name_file_feature_and_problem(mutate, match) -> None:  # type: ignore[no-untyped-def]
    doc = map_doc([ROAD])
    mutate(doc)
    with pytest.raises(MapError, match="^m.geojson: .*" + match):
        parse_site_map(doc, "m.geojson")


def test_empty_after_non_drivable() -> None:
    with pytest.raises(MapError, match="drivable area is empty after removing"):
        parse_site_map(map_doc([ROAD], [box(-10, -110, 10, 110)]), "m.geojson")


def test_self_intersecting_ring_repaired_with_warning(caplog: pytest.LogCaptureFixture) -> None:
    bowtie = Polygon([(0, 0), (40, 40), (40, 0), (0, 40)])
    doc = map_doc([ROAD])
    # write the bow-tie by hand (orient() would refuse it)
    from service.geometry import SiteProjection

    proj = SiteProjection(117.21, 28.94)
    lon, lat = proj.to_wgs84(np.array(bowtie.exterior.xy[0]), np.array(bowtie.exterior.xy[1]))
    doc["features"].append(
        {"type": "Feature", "properties": {"class": "drivable"},
         "geometry": {"type": "Polygon", "coordinates": [[[a, b] for a, b in zip(lon, lat)]]}}
    )
    with caplog.at_level(logging.WARNING):
        sm = parse_site_map(copy.deepcopy(doc), "m.geojson")
    assert any("features[1]: repaired invalid Polygon" in w for w in sm.warnings)
    assert "Self-intersection" in caplog.text
    with pytest.raises(MapError, match=r"m.geojson: features\[1\]: invalid Polygon \(Self-intersection"):
        parse_site_map(doc, "m.geojson", repair=False)


def test_duplicate_site_ids_and_bad_files(tmp_path: Path) -> None:
    write_map(tmp_path, map_doc([ROAD], site_id="a"), "one")
    write_map(tmp_path, map_doc([ROAD], site_id="a"), "two")
    with pytest.raises(MapError, match=r"two.geojson: site.id: duplicate site id 'a'"):
        load_maps_dir(tmp_path)
    empty = tmp_path / "empty"
    empty.mkdir()
    with pytest.raises(MapError, match="no \\*.geojson map files"):
        load_maps_dir(empty)
    bad = tmp_path / "bad.geojson"
    bad.write_text("{not json")
    with pytest.raises(MapError, match="bad.geojson: not valid JSON"):
        load_site_map(bad)
    json_list = tmp_path / "list.geojson"
    json_list.write_text(json.dumps([1, 2]))
    with pytest.raises(MapError, match="top level must be a JSON object"):
        load_site_map(json_list)


# ----------------------------------------------------------------------------- repairs in the summary, vectorised checks


def _bowtie_doc() -> dict[str, Any]:
    bowtie = Polygon([(0, 0), (40, 40), (40, 0), (0, 40)])
    proj = SiteProjection(117.21, 28.94)
    lon, lat = proj.to_wgs84(np.array(bowtie.exterior.xy[0]), np.array(bowtie.exterior.xy[1]))
    doc = map_doc([ROAD])
    doc["features"].append(
        {"type": "Feature", "properties": {"class": "drivable"},
         "geometry": {"type": "Polygon", "coordinates": [[[a, b] for a, b in zip(lon, lat)]]}}
    )
    return doc


def test_summary_shows_repairs() -> None:
    sm = parse_site_map(_bowtie_doc(), "m.geojson")
    s = sm.summary()
    assert s["repaired"] is True
    assert len(s["repairs"]) == 1
    r = s["repairs"][0]
    assert set(r) == {"feature", "reason", "area_before_m2", "area_after_m2"}
    assert r["feature"] == 1 and r["reason"].startswith("Self-intersection")
    # buffer(0) keeps one lobe of the bow-tie, make_valid both triangles
    assert r["area_before_m2"] == pytest.approx(400.0, rel=1e-6)
    assert r["area_after_m2"] == pytest.approx(800.0, rel=1e-6)
    assert sm.repairs[0].geometry_type == "Polygon"
    assert sm.warnings == [f"m.geojson: features[1]: repaired invalid Polygon ({r['reason']}); area 400.0 m² -> 800.0 m²"]
    json.dumps(s)  # what GET /v1/sites sends


def test_summary_of_a_clean_map_has_no_repairs() -> None:
    s = parse_site_map(map_doc([ROAD])).summary()
    assert s["repaired"] is False and s["repairs"] == []


def _with_positions(doc: dict[str, Any], fn: Any) -> dict[str, Any]:
    ring = doc["features"][0]["geometry"]["coordinates"][0]
    doc["features"][0]["geometry"]["coordinates"][0] = [fn(i, p) for i, p in enumerate(ring)]
    return doc


def test_positions_with_altitude_mixed_lengths_and_tuples() -> None:
    ref = parse_site_map(map_doc([ROAD]))
    for fn in (
        lambda i, p: [p[0], p[1], 312.5],  # [lon, lat, alt] everywhere
        lambda i, p: [p[0], p[1], "n/a"] if i % 2 else p,  # some with an altitude (never checked)
        lambda i, p: (p[0], p[1]),  # tuples, from a document built in Python
        lambda i, p: [np.float64(p[0]), p[1]],  # float subclasses pass (the per-vertex check accepts them)
    ):
        sm = parse_site_map(_with_positions(map_doc([ROAD]), fn))
        assert sm.drivable.equals_exact(ref.drivable, 0.0)


@pytest.mark.parametrize(
    "bad,problem",
    [
        ("117.21", "has non-numeric coordinates"),
        (True, "has non-numeric coordinates"),
        (None, "has non-numeric coordinates"),
        (np.float32(117.21), "has non-numeric coordinates"),
        (float("nan"), "longitude nan is outside"),
        (float("inf"), "longitude inf is outside"),
        (181, "longitude 181 is outside"),
    ],
)
def test_non_numeric_and_out_of_range_longitude_refused(bad, problem) -> None:  # type: ignore[no-untyped-def]
    doc = _with_positions(map_doc([ROAD]), lambda i, p: [bad, p[1]] if i == 2 else p)
    with pytest.raises(MapError, match=r"^m.geojson: features\[0\].geometry.coordinates\[0\]\[2\]: ") as ei:
        parse_site_map(doc, "m.geojson")
    assert problem in str(ei.value)
    if "non-numeric" in problem:
        assert str(ei.value).endswith(f"position {[bad, doc['features'][0]['geometry']['coordinates'][0][2][1]]!r} {problem}")


@pytest.mark.parametrize("bad", [[117.21], 117.21, {"lon": 117.21, "lat": 28.94}, "117.21,28.94"])
def test_malformed_position_refused(bad) -> None:  # type: ignore[no-untyped-def]
    doc = _with_positions(map_doc([ROAD]), lambda i, p: bad if i == 1 else p)
    with pytest.raises(MapError, match=r"^m.geojson: features\[0\].geometry.coordinates\[0\]\[1\]: position .* is not \[lon, lat\]$"):
        parse_site_map(doc, "m.geojson")


def _big_ring_doc(n: int) -> dict[str, Any]:
    t = np.linspace(0.0, 2.0 * np.pi, n, endpoint=False)
    circle = Polygon(np.stack([300.0 * np.cos(t), 300.0 * np.sin(t)], axis=1))
    return map_doc([circle])


def test_bad_vertex_deep_in_a_large_ring_is_named() -> None:
    doc = _big_ring_doc(100_000)
    ring = doc["features"][0]["geometry"]["coordinates"][0]
    assert len(ring) == 100_001
    good = copy.deepcopy(ring)
    ring[70_001] = [ring[70_001][0], 91.5]
    with pytest.raises(MapError, match=r"^m.geojson: features\[0\].geometry.coordinates\[0\]\[70001\]: latitude 91.5 is outside \[-90, 90\]$"):
        parse_site_map(doc, "m.geojson")
    ring[:] = good
    ring[99_999] = [ring[99_999][0], False]
    with pytest.raises(MapError, match=r"coordinates\[0\]\[99999\]: position \[.*, False\] has non-numeric coordinates$"):
        parse_site_map(doc, "m.geojson")
    ring[:] = good
    ring[40_000] = [ring[40_000][0], "28.9"]  # the first bad vertex is reported, not a later one
    ring[90_000] = [200.0, ring[90_000][1]]
    with pytest.raises(MapError, match=r"coordinates\[0\]\[40000\]: position \[.*, '28.9'\] has non-numeric"):
        parse_site_map(doc, "m.geojson")
    ring[:] = good
    ring[-1] = [ring[-1][0] + 1e-6, ring[-1][1]]
    with pytest.raises(MapError, match=r"features\[0\].geometry.coordinates\[0\]: ring is not closed"):
        parse_site_map(doc, "m.geojson")


def test_large_ring_loads_with_the_same_geometry(tmp_path: Path) -> None:
    doc = _big_ring_doc(100_000)
    sm = load_site_map(write_map(tmp_path, doc))
    assert sm.drivable.area == pytest.approx(np.pi * 300.0**2, rel=1e-4)
    assert set(sm.load_timings_s) == {"read", "json", "validate", "union", "bitmap", "tiles"}


def test_tiles_match_clipping_each_cell() -> None:
    sm = parse_site_map(map_doc([ROAD, Point(0, 100).buffer(80), box(-200, -30, 170, -5)], [Point(0, 100).buffer(8)]))
    geom = sm.drivable
    x0, y0, x1, y1 = geom.bounds
    ref = []
    for i in range(max(1, math.ceil((x1 - x0) / TILE_SIZE_M))):
        for j in range(max(1, math.ceil((y1 - y0) / TILE_SIZE_M))):
            piece = shapely.clip_by_rect(geom, x0 + i * TILE_SIZE_M, y0 + j * TILE_SIZE_M,
                                         x0 + (i + 1) * TILE_SIZE_M, y0 + (j + 1) * TILE_SIZE_M)
            if not piece.is_empty and piece.area > 0:
                ref.append(piece)
    assert len(sm._tiles) == len(ref) > 20
    for got, want in zip(sm._tiles, ref):
        assert got.area == pytest.approx(want.area, rel=1e-9)
        assert shapely.symmetric_difference(got, want).area < 1e-9
    assert sum(t.area for t in sm._tiles) == pytest.approx(geom.area, rel=1e-9)
    window = box(-20, 40, 60, 90)
    assert [t.area for t in sm.tiles_in(window)] == pytest.approx([t.area for t in ref if t.intersects(window)])
    # a site within one tile
    small = parse_site_map(map_doc([box(0, 0, 10, 10)]))
    assert len(small._tiles) == 1 and small._tiles[0].area == pytest.approx(100.0)


def test_load_restores_the_garbage_collector_and_switch_interval(tmp_path: Path) -> None:
    path = write_map(tmp_path, map_doc([ROAD]))
    assert gc.isenabled()
    interval = sys.getswitchinterval()
    load_site_map(path)
    assert gc.isenabled() and sys.getswitchinterval() == interval
    with pytest.raises(MapError, match="x.geojson: site: the foreign member 'site'"):
        load_site_map(write_map(tmp_path, {"type": "FeatureCollection"}, "x"))
    (tmp_path / "broken.geojson").write_text('{"type": [1, 2')
    with pytest.raises(MapError, match="broken.geojson: not valid JSON"):
        load_site_map(tmp_path / "broken.geojson")
    assert gc.isenabled() and sys.getswitchinterval() == interval
    bad = _with_positions(map_doc([ROAD]), lambda i, p: [p[0], 95.0] if i == 1 else p)
    with pytest.raises(MapError, match="latitude 95.0"):
        load_site_map(write_map(tmp_path, bad, "bad"))
    assert gc.isenabled()
    gc.disable()
    try:
        load_site_map(path)
        assert not gc.isenabled()  # left as the caller had it
    finally:
        gc.enable()


def test_isolated_loader_gives_the_same_sites_and_errors(tmp_path: Path, repo_root: Path) -> None:
    """Reloads load in a child process; the sites and the error texts are those of the in-process loader."""
    from service.maps import load_maps_dir_isolated

    here = load_maps_dir(repo_root / "maps")
    there = load_maps_dir_isolated(repo_root / "maps")
    assert sorted(here) == sorted(there)
    for site_id, a in here.items():
        b = there[site_id]
        assert (a.name, a.drive_side, a.bounds_m, a.source) == (b.name, b.drive_side, b.bounds_m, b.source)
        assert shapely.equals_exact(a.drivable, b.drivable, 0.0)
        assert np.array_equal(a.bitmap.mask, b.bitmap.mask) and a.bitmap.x0_m == b.bitmap.x0_m
        assert len(a._tiles) == len(b._tiles) and a.summary() == b.summary()
        window = shapely.box(a.bounds_m[0], a.bounds_m[1], a.bounds_m[0] + 120.0, a.bounds_m[1] + 120.0)
        assert len(a.tiles_in(window)) == len(b.tiles_in(window))
        assert bool(b.contains_xy(*a.drivable.representative_point().coords[0]))
    bad = tmp_path / "maps"
    bad.mkdir()
    (bad / "broken.geojson").write_text('{"type": "FeatureCollection"')
    with pytest.raises(MapError) as inproc:
        load_maps_dir(bad)
    with pytest.raises(MapError) as child:
        load_maps_dir_isolated(bad)
    assert str(child.value) == str(inproc.value)
