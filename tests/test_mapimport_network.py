"""model_export.mapimport.network: a road network (GeoJSON / OSM XML centre lines with a width) → the map contract."""

from __future__ import annotations

import json
import math
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import pytest

from model_export.mapimport import network
from model_export.mapimport.network import NetworkError, convert_network, main
from service.geometry import SiteProjection
from service.maps import load_site_map, parse_site_map

LON0, LAT0 = 117.705, 29.005  # an origin near the demo pit
PROJ = SiteProjection(LON0, LAT0)

# Two straight roads crossing at right angles at their midpoints: 200 m long each, 10 m (east-west) and 20 m wide
# (north-south), round caps. Exactly: two rectangles minus their overlap plus four half-discs (r = 5, 5, 10, 10).
CROSS_AREA_M2 = 10 * 200 + 20 * 200 - 10 * 20 + math.pi * (5**2 + 10**2)
# A 100 m, 10 m wide road ending at the middle of the west side of a 60 m square pad: its end cap lies inside the
# pad, its start cap (a half-disc of r = 5) does not.
PAD_AREA_M2 = 60 * 60 + 100 * 10 + 0.5 * math.pi * 5**2
ISLAND_M2 = 20 * 20  # a non-drivable square inside the pad


def lonlat(x_m: float, y_m: float) -> list[float]:
    lon, lat = PROJ.to_wgs84(x_m, y_m)
    return [float(lon), float(lat)]


def line(*pts: tuple[float, float]) -> list[list[float]]:
    return [lonlat(x, y) for x, y in pts]


def square(x0: float, y0: float, x1: float, y1: float) -> list[list[list[float]]]:
    return [line((x0, y0), (x1, y0), (x1, y1), (x0, y1), (x0, y0))]


def feature(geom_type: str, coords: Any, **props: Any) -> dict[str, Any]:
    return {"type": "Feature", "properties": props, "geometry": {"type": geom_type, "coordinates": coords}}


def write_geojson(path: Path, features: list[dict[str, Any]]) -> Path:
    path.write_text(json.dumps({"type": "FeatureCollection", "features": features}), encoding="utf-8")
    return path


def cross_features() -> list[dict[str, Any]]:
    return [feature("LineString", line((-100, 0), (100, 0)), width_m=10),
            feature("LineString", line((0, -100), (0, 100)), width_m=20.0)]


def pad_features(island: bool) -> list[dict[str, Any]]:
    feats = [feature("LineString", line((-100, 0), (0, 0)), width_m=10), feature("Polygon", square(0, -30, 60, 30))]
    if island:
        feats.append(feature("Polygon", square(20, -10, 40, 10), **{"class": "non_drivable"}))
    return feats


def osm_xml(nodes: dict[int, tuple[float, float]], ways: list[tuple[int, list[int], dict[str, str]]]) -> str:
    out = ['<?xml version="1.0" encoding="UTF-8"?>', '<osm version="0.6" generator="test">']
    for nid, (x, y) in nodes.items():
        lon, lat = lonlat(x, y)
        out.append(f'  <node id="{nid}" lat="{lat!r}" lon="{lon!r}"/>')
    for wid, refs, tags in ways:
        out.append(f'  <way id="{wid}">')
        out.extend(f'    <nd ref="{r}"/>' for r in refs)
        out.extend(f'    <tag k="{k}" v="{v}"/>' for k, v in tags.items())
        out.append("  </way>")
    out.append("</osm>")
    return "\n".join(out) + "\n"


CROSS_NODES = {1: (-100.0, 0.0), 2: (100.0, 0.0), 3: (0.0, -100.0), 4: (0.0, 100.0)}
CROSS_WAYS = [(10, [1, 2], {"highway": "service", "width": "10 m"}), (11, [3, 4], {"width": "20"})]


def convert(path: Path, out: Path, **kw: Any) -> dict[str, Any]:
    kw.setdefault("origin", (LON0, LAT0))
    return convert_network(path, out, site_id="net-test", **kw)


# ----------------------------------------------------------------------------- areas


def test_crossing_roads_area_matches_the_exact_answer_and_the_service_loads_it(tmp_path: Path) -> None:
    src = write_geojson(tmp_path / "roads.geojson", cross_features())
    net = network.read_geojson_network(src)
    assert [r.width_m for r in net.roads] == [10.0, 20.0] and not net.pads
    area = network.network_to_drivable(net.roads, net.pads, net.non_drivable, PROJ)
    assert area.is_valid and area.geom_type == "Polygon"
    assert area.area == pytest.approx(CROSS_AREA_M2, rel=0.005)
    assert area.bounds == pytest.approx((-105, -110, 105, 110), abs=0.01)  # round caps reach half a width past

    report = convert(src, tmp_path / "maps")
    out = Path(report["output"])
    assert out == tmp_path / "maps" / "net-test.geojson"
    assert report["roads"] == 2 and report["pads"] == 0 and report["format"] == "geojson"
    assert report["centreline_length_m"] == pytest.approx(400.0, abs=0.01)
    assert report["vertices"] > 10
    loaded = load_site_map(out)
    parsed = parse_site_map(json.loads(out.read_text(encoding="utf-8")), "x")
    assert loaded.site_id == "net-test" and loaded.drive_side == "right"
    assert (loaded.origin_lon_deg, loaded.origin_lat_deg) == (LON0, LAT0)
    assert parsed.drivable.area == pytest.approx(loaded.drivable.area, rel=1e-12)
    assert loaded.drivable.area == pytest.approx(CROSS_AREA_M2, rel=0.005)
    assert loaded.drivable.area == pytest.approx(area.area, rel=1e-3)  # simplified 5 cm, lon/lat to 8 decimals
    assert report["drivable_area_m2"] == pytest.approx(loaded.drivable.area, abs=0.01)
    assert loaded.contains_xy([0, 0, 104, 50, 50], [0, 109, 0, 50, 6]).tolist() == [True, True, True, False, False]


def test_default_origin_is_the_centre_of_the_bounds(tmp_path: Path) -> None:
    src = write_geojson(tmp_path / "roads.json", cross_features())
    report = convert_network(src, tmp_path / "maps", site_id="net-test", name="Crossing", drive_side="left")
    assert report["origin"]["lon"] == pytest.approx(LON0, abs=1e-7)
    assert report["origin"]["lat"] == pytest.approx(LAT0, abs=1e-7)
    sm = load_site_map(report["output"])
    assert sm.name == "Crossing" and sm.drive_side == "left"
    assert sm.drivable.area == pytest.approx(CROSS_AREA_M2, rel=0.005)


def test_road_ending_on_a_pad_and_an_island_cut_out_of_it(tmp_path: Path) -> None:
    net = network.read_geojson_network(write_geojson(tmp_path / "pad.geojson", pad_features(island=False)))
    plain = network.network_to_drivable(net.roads, net.pads, net.non_drivable, PROJ)
    assert plain.area == pytest.approx(PAD_AREA_M2, rel=0.001)
    assert plain.geom_type == "Polygon" and not list(plain.interiors)

    src = write_geojson(tmp_path / "pad-island.geojson", pad_features(island=True))
    net = network.read_geojson_network(src)
    assert len(net.pads) == 1 and len(net.non_drivable) == 1
    holed = network.network_to_drivable(net.roads, net.pads, net.non_drivable, PROJ)
    assert holed.is_valid and holed.geom_type == "Polygon" and len(holed.interiors) == 1
    assert holed.area == pytest.approx(PAD_AREA_M2 - ISLAND_M2, rel=0.001)

    report = convert(src, tmp_path / "maps")
    assert report["holes"] == 1 and report["non_drivable"] == 1
    sm = load_site_map(report["output"])
    assert sm.drivable.area == pytest.approx(PAD_AREA_M2 - ISLAND_M2, rel=0.001)
    assert sm.contains_xy([30, 10, -50, 50], [0, 0, 0, 25]).tolist() == [False, True, True, True]


def test_osm_crossing_matches_the_geojson_crossing(tmp_path: Path) -> None:
    gj = convert(write_geojson(tmp_path / "roads.geojson", cross_features()), tmp_path / "a")
    osm = tmp_path / "roads.osm"
    osm.write_text(osm_xml(CROSS_NODES, CROSS_WAYS), encoding="utf-8")
    net = network.read_osm_network(osm)
    assert [(r.where, r.width_m) for r in net.roads] == [("way 10", 10.0), ("way 11", 20.0)]
    report = convert(osm, tmp_path / "b")
    assert report["format"] == "osm" and report["roads"] == 2
    assert report["drivable_area_m2"] == pytest.approx(gj["drivable_area_m2"], rel=0.001)
    assert load_site_map(report["output"]).drivable.area == pytest.approx(CROSS_AREA_M2, rel=0.005)


def test_osm_area_way_is_a_pad_and_non_drivable_way_a_hole(tmp_path: Path) -> None:
    nodes = {1: (-100.0, 0.0), 2: (0.0, 0.0), 5: (0.0, -30.0), 6: (60.0, -30.0), 7: (60.0, 30.0), 8: (0.0, 30.0),
             9: (20.0, -10.0), 10: (40.0, -10.0), 11: (40.0, 10.0), 12: (20.0, 10.0)}
    ways = [(1, [1, 2], {"width": "10"}), (2, [5, 6, 7, 8, 5], {"area": "yes", "name": "dump 3"})]
    osm = tmp_path / "pad.xml"
    osm.write_text(osm_xml(nodes, ways), encoding="utf-8")
    net = network.read_osm_network(osm)
    assert len(net.roads) == 1 and [a.where for a in net.pads] == ["way 2"]
    assert network.network_to_drivable(net.roads, net.pads, net.non_drivable, PROJ).area == pytest.approx(
        PAD_AREA_M2, rel=0.001)
    osm.write_text(osm_xml(nodes, [*ways, (3, [9, 10, 11, 12, 9], {"mmp:class": "non_drivable"}),
                                   (4, [5, 6, 7, 8, 5], {"landuse": "quarry"})]), encoding="utf-8")
    net = network.read_osm_network(osm)
    assert len(net.pads) == 2 and len(net.non_drivable) == 1
    holed = network.network_to_drivable(net.roads, net.pads, net.non_drivable, PROJ)
    assert len(holed.interiors) == 1 and holed.area == pytest.approx(PAD_AREA_M2 - ISLAND_M2, rel=0.001)


@pytest.mark.parametrize("value,width", [("12", 12.0), ("12 m", 12.0), ("12.5m", 12.5), (" 7.25 ", 7.25)])
def test_osm_width_forms(value: str, width: float) -> None:
    assert network.parse_osm_width_m("f.osm", "way 1", value) == width


def test_default_width_applies_to_roads_without_one(tmp_path: Path) -> None:
    feats = cross_features()
    del feats[0]["properties"]["width_m"]
    net = network.read_geojson_network(write_geojson(tmp_path / "r.geojson", feats), default_width_m=10)
    assert [r.width_m for r in net.roads] == [10.0, 20.0]
    osm = tmp_path / "r.osm"
    osm.write_text(osm_xml(CROSS_NODES, [(10, [1, 2], {}), (11, [3, 4], {"width": "20"})]), encoding="utf-8")
    assert [r.width_m for r in network.read_osm_network(osm, default_width_m=10.0).roads] == [10.0, 20.0]


def test_rings_a_fraction_of_a_millimetre_apart_need_no_repair_on_load(tmp_path: Path) -> None:
    """Two pads 0.2 mm apart, edges at 30°: rounding the written lon/lat (about 1 mm) alone would make them overlap
    and the service would repair the file on every load; the converter snaps to the written grid first."""
    c, s = math.cos(math.radians(30)), math.sin(math.radians(30))

    def ring(pts: Sequence[tuple[float, float]]) -> list[list[list[float]]]:
        return [line(*[(x * c - y * s, x * s + y * c) for x, y in pts])]

    gap = 0.0002
    a = [(0, 0), (10, 0), (10, 2.5), (10, 5), (10, 7.5), (10, 10), (0, 10), (0, 0)]
    b = [(10 + gap, 0), (20, 0), (20, 10), (10 + gap, 10), (10 + gap, 7.5), (10 + gap, 5), (10 + gap, 2.5),
         (10 + gap, 0)]
    src = write_geojson(tmp_path / "pads.geojson", [feature("Polygon", ring(a)), feature("Polygon", ring(b))])
    report = convert(src, tmp_path / "maps", simplify_m=0.0)
    sm = load_site_map(report["output"])
    assert sm.repairs == [] and not report["repaired_on_load"]
    assert sm.drivable.area == pytest.approx(200.0, abs=0.05)


# ----------------------------------------------------------------------------- errors


def test_linestring_without_width_and_no_default_names_the_feature(tmp_path: Path) -> None:
    feats = cross_features()
    del feats[1]["properties"]["width_m"]
    src = write_geojson(tmp_path / "r.geojson", feats)
    with pytest.raises(NetworkError, match=r"r\.geojson: features\[1\]: .*width_m"):
        network.read_geojson_network(src)


@pytest.mark.parametrize("bad", [0, -3, "12", True, float("nan")])
def test_bad_width_m_names_the_feature_and_value(tmp_path: Path, bad: Any) -> None:
    feats = cross_features()
    feats[0]["properties"]["width_m"] = bad
    src = write_geojson(tmp_path / "r.geojson", feats)
    with pytest.raises(NetworkError, match=r"features\[0\]: properties\.width_m") as exc:
        network.read_geojson_network(src)
    assert repr(bad) in str(exc.value)


def test_geojson_position_and_class_errors(tmp_path: Path) -> None:
    feats = cross_features()
    feats[1]["geometry"]["coordinates"][1] = [29.0, 117.7]  # lat, lon swapped
    with pytest.raises(NetworkError, match=r"features\[1\]\.geometry\.coordinates\[1\]: position \[29\.0, 117\.7\]"):
        network.read_geojson_network(write_geojson(tmp_path / "a.geojson", feats))
    feats = [*cross_features(), feature("Polygon", square(0, 0, 10, 10), **{"class": "berm"})]
    with pytest.raises(NetworkError, match=r"features\[2\]: properties\.class 'berm'"):
        network.read_geojson_network(write_geojson(tmp_path / "b.geojson", feats))


def test_osm_width_in_feet_names_the_way_and_value(tmp_path: Path) -> None:
    osm = tmp_path / "r.osm"
    osm.write_text(osm_xml(CROSS_NODES, [CROSS_WAYS[0], (77, [3, 4], {"width": "3 ft"})]), encoding="utf-8")
    with pytest.raises(NetworkError, match=r"r\.osm: way 77: width '3 ft' is not metres"):
        network.read_osm_network(osm)


def test_osm_missing_node_names_the_way_and_node(tmp_path: Path) -> None:
    osm = tmp_path / "r.osm"
    osm.write_text(osm_xml(CROSS_NODES, [CROSS_WAYS[0], (12, [3, 99], {"width": "20"})]), encoding="utf-8")
    with pytest.raises(NetworkError, match=r"r\.osm: way 12: node 99 is not in the file"):
        network.read_osm_network(osm)


def test_osm_way_without_width_and_open_area_are_errors(tmp_path: Path) -> None:
    osm = tmp_path / "r.osm"
    osm.write_text(osm_xml(CROSS_NODES, [(10, [1, 2], {"highway": "track"})]), encoding="utf-8")
    with pytest.raises(NetworkError, match=r"way 10: road has no width tag"):
        network.read_osm_network(osm)
    osm.write_text(osm_xml(CROSS_NODES, [(10, [1, 2, 3, 4], {"area": "yes"})]), encoding="utf-8")
    with pytest.raises(NetworkError, match=r"way 10: tagged area=yes but not a closed way"):
        network.read_osm_network(osm)
    osm.write_text("<osm><node id='1' lat='29' lon='117'></osm>", encoding="utf-8")
    with pytest.raises(NetworkError, match=r"r\.osm: not valid XML"):
        network.read_osm_network(osm)


def test_unknown_extension_and_bad_site_id(tmp_path: Path) -> None:
    src = tmp_path / "roads.kml"
    src.write_text("<kml/>", encoding="utf-8")
    with pytest.raises(NetworkError, match=r"roads\.kml: extension '\.kml'"):
        convert(src, tmp_path / "maps")
    gj = write_geojson(tmp_path / "r.geojson", cross_features())
    with pytest.raises(NetworkError, match=r"site id '\.\./evil'"):
        convert_network(gj, tmp_path / "maps", site_id="../evil")


# ----------------------------------------------------------------------------- CLI


def test_cli_writes_the_map_and_prints_the_report(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    osm = tmp_path / "roads.osm"
    osm.write_text(osm_xml(CROSS_NODES, CROSS_WAYS), encoding="utf-8")
    rc = main([str(osm), "--out", str(tmp_path / "maps"), "--site-id", "cli-site", "--origin", f"{LON0},{LAT0}",
               "--simplify-m", "0.1"])
    captured = capsys.readouterr()
    assert rc == 0, captured.err
    report = json.loads(captured.out)
    assert report["output"] == str(tmp_path / "maps" / "cli-site.geojson")
    assert report["drivable_area_m2"] == pytest.approx(CROSS_AREA_M2, rel=0.005)


def test_cli_error_is_one_line_and_exit_2(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    osm = tmp_path / "roads.osm"
    osm.write_text(osm_xml(CROSS_NODES, [(5, [1, 2], {"width": "3 ft"})]), encoding="utf-8")
    rc = main([str(osm), "--out", str(tmp_path / "maps"), "--site-id", "cli-site"])
    err = capsys.readouterr().err
    assert rc == 2
    lines = err.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("error: ")
    assert "roads.osm" in lines[0] and "way 5" in lines[0] and "'3 ft'" in lines[0]
    assert not (tmp_path / "maps").exists()

    rc = main([str(tmp_path / "missing.geojson"), "--out", str(tmp_path / "maps"), "--site-id", "x"])
    lines = capsys.readouterr().err.strip().splitlines()
    assert rc == 2 and len(lines) == 1 and "missing.geojson: cannot read" in lines[0]

    rc = main([str(osm), "--out", str(tmp_path / "maps"), "--site-id", "x", "--origin", "117.7"])
    lines = capsys.readouterr().err.strip().splitlines()
    assert rc == 2 and len(lines) == 1 and "--origin '117.7'" in lines[0]
