import copy
import json
import logging
from pathlib import Path

import numpy as np
import pytest
from shapely.geometry import Point, Polygon, box

from service.maps import MapError, load_maps_dir, load_site_map, parse_site_map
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
    with pytest.raises(MapError, match=r"f.geojson: type: must be 'FeatureCollection'"):
        parse_site_map(doc, "f.geojson")


@pytest.mark.parametrize(
    "mutate,match",
    [
        (lambda d: d.pop("site"), r"site: the foreign member 'site'"),
        (lambda d: d["site"].pop("origin"), r"site.origin: must be"),
        (lambda d: d["site"].__setitem__("origin", {"lon": 190.0, "lat": 0.0}), r"site.origin: longitude 190.0"),
        (lambda d: d["site"].__setitem__("drive_side", "middle"), r"site.drive_side: 'middle'"),
        (lambda d: d["site"].__setitem__("id", "../etc"), r"site.id: '../etc' is not a site id"),
        (lambda d: d["features"][0]["properties"].__setitem__("class", "road"), r"features\[0\]: properties.class 'road'"),
        (
            lambda d: d["features"][0].__setitem__("geometry", {"type": "LineString", "coordinates": [[0, 0], [1, 1]]}),
            r"features\[0\].geometry: type 'LineString' is not Polygon or MultiPolygon",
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
