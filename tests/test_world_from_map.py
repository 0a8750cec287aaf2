"""Driving on any map: the road network read from a drivable area, and the real-geometry evaluation set."""

from __future__ import annotations

import json
import shutil
from pathlib import Path

import numpy as np
import pytest
import shapely
from shapely.geometry import LineString, Point

from model_export.data.samples import SampleSet
from model_export.world.driving import simulate_site
from model_export.world.from_map import network_from_drivable, site_from_map
from service.maps import load_site_map
from service.raster import DEFAULT_PRESET

pytestmark = pytest.mark.slow


def _y_junction_with_pads() -> shapely.Geometry:
    """A 20 m road from the west edge forking (a wedge Y) into two roads that end on 80 m pads."""
    stem = LineString([(0, 0), (300, 0)]).buffer(10.0, cap_style="flat")
    north = LineString([(300, 0), (550, 150)]).buffer(9.0)
    south = LineString([(300, 0), (550, -150)]).buffer(9.0)
    pads = [Point(560, 160).buffer(40.0), Point(560, -160).buffer(40.0)]
    return shapely.unary_union([stem, north, south, *pads])


def test_network_of_a_y_junction() -> None:
    net = network_from_drivable(_y_junction_with_pads(), seed=0)
    kinds = sorted(n.kind for n in net.nodes.values())
    assert kinds.count("junction") == 1
    assert sorted(k for k in kinds if k.endswith("pad")) == ["dump_pad", "load_pad"]
    assert kinds.count("pit_exit") == 1  # the stem's end at the west edge of the map
    junction = next(n for n in net.nodes.values() if n.kind == "junction")
    assert abs(junction.xy_m[0] - 300.0) < 25.0 and abs(junction.xy_m[1]) < 10.0
    assert len(net.edges) == 3
    for e in net.edges.values():  # centre lines stay on the road, with the road's half width
        assert shapely.contains_xy(net.drivable, e.centerline_m[:, 0], e.centerline_m[:, 1]).all()
        assert 6.0 < float(np.median(e.half_width_left_m)) < 45.0
    stem = next(e for e in net.edges.values() if {net.nodes[e.a].kind, net.nodes[e.b].kind} == {"junction", "pit_exit"})
    assert float(np.median(stem.half_width_left_m)) == pytest.approx(10.0, abs=1.5) and stem.lanes == 2


def test_vehicles_drive_on_an_imported_map(tmp_path: Path, repo_root: Path) -> None:
    sm = load_site_map(repo_root / "maps" / "demo-pit.geojson")
    site = site_from_map(sm, seed=0)
    cols = simulate_site(site, seed=0, duration_s=60.0, n_vehicles=4, position_noise=False)
    assert len(np.unique(cols["track_id"])) == 4 and len(cols["t"]) > 1000
    inside = shapely.contains_xy(sm.drivable.buffer(0.5), cols["x_true"], cols["y_true"])
    assert inside.mean() > 0.99
    assert np.nanmax(cols["speed"]) > 3.0  # they move


def test_real_geometry_set_is_all_test(tmp_path: Path, repo_root: Path) -> None:
    from model_export.data.realgeom import build

    maps = tmp_path / "maps-in"
    maps.mkdir()
    shutil.copy(repo_root / "maps" / "demo-pit.geojson", maps)
    m = build(maps, tmp_path / "real", duration_s=60.0, n_vehicles=4, progress=False)
    assert m["counts"]["test"]["samples"] > 0 and m["counts"]["train"]["samples"] == 0
    assert m["counts"]["val"]["samples"] == 0 and m["sites"] == ["demo-pit"]
    assert (tmp_path / "real" / "networks" / "demo-pit.png").stat().st_size > 1000
    meta = json.loads((tmp_path / "real" / "samples" / DEFAULT_PRESET / "meta.json").read_text())
    assert meta["sites"]["test"] == ["demo-pit"]

    # the same driving as training data (the read-network driving set): every sample in train, same content
    t = build(maps, tmp_path / "as-train", duration_s=60.0, n_vehicles=4, progress=False, split="train")
    assert t["counts"]["train"]["samples"] == m["counts"]["test"]["samples"] and t["counts"]["test"]["samples"] == 0
    assert t["content_hash"] == m["content_hash"] and t["split"] == "train" and "evaluation" not in t["kind"]
    assert SampleSet.load(tmp_path / "as-train" / "samples" / DEFAULT_PRESET, "train").meta["sites"]["train"] == ["demo-pit"]


def test_geometry_stats_known_answers() -> None:
    from shapely.geometry import box

    from model_export.world.geometry_stats import geometry_stats

    road = geometry_stats(box(0, 0, 1000, 30), with_network=False)
    assert road["road_width_m"]["median"] == pytest.approx(30.0, abs=1.5)
    assert road["area_over_15m_from_edge"] < 0.03  # only the centre line, within the half-pixel bias
    pad = geometry_stats(box(0, 0, 200, 200))
    assert pad["area_over_30m_from_edge"] == pytest.approx(140 * 140 / 200**2, abs=0.02)  # the inner 140 m square
    assert pad["area_over_15m_from_edge"] == pytest.approx(170 * 170 / 200**2, abs=0.02)


def test_no_vehicle_orbits_on_an_imported_map(repo_root: Path) -> None:
    """A skeleton's hooks and a pad loop's joins once left trucks circling at walking pace for minutes (278 s on
    this map, 16 vehicles × 300 s); now the longest stretch under 0.6 m/s is a mood's creep, well under 90 s."""
    site = site_from_map(load_site_map(repo_root / "maps" / "demo-pit.geojson"), seed=0)
    cols = simulate_site(site, seed=0, duration_s=300.0, n_vehicles=16, position_noise=False)
    crawl = (cols["speed"] > 0.03) & (cols["speed"] < 0.6)
    crawl[np.r_[True, cols["track_id"][1:] != cols["track_id"][:-1]]] = False  # runs stop at track ends
    edges = np.flatnonzero(np.diff(np.r_[0, crawl.astype(int), 0]))
    longest_s = float((edges[1::2] - edges[::2]).max(initial=0)) * 0.1
    assert longest_s < 90.0, longest_s


def test_realgeom_cli_refuses_every_without_sites_of(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    from model_export.data.realgeom import main

    assert main(["--maps", str(tmp_path), "--out", str(tmp_path / "o"), "--every", "2"]) == 2
    assert "--every 2: needs --sites-of" in capsys.readouterr().err
    assert main(["--maps", str(tmp_path), "--out", str(tmp_path / "o"), "--sites-of", "nowhere:bogus"]) == 2
    assert "expected DATA:SPLIT" in capsys.readouterr().err
    assert main(["--maps", str(tmp_path), "--out", str(tmp_path / "o"), "--start", "1"]) == 2
    assert "--start 1: needs --sites-of" in capsys.readouterr().err


def test_sites_of_every_and_start_split_a_dataset_split_into_disjoint_parts(tmp_path: Path) -> None:
    import json

    from model_export.data.realgeom import sites_of

    meta = tmp_path / "data" / "samples" / "cpu96v2" / "meta.json"
    meta.parent.mkdir(parents=True)
    names = [f"pit-{i:03d}" for i in range(7)]
    meta.write_text(json.dumps({"sites": {"train": names, "val": ["v"], "test": ["t"]}}))
    spec = f"{tmp_path / 'data'}:train"
    assert sites_of(spec, "cpu96v2") == names
    first, second = sites_of(spec, "cpu96v2", 2, 0), sites_of(spec, "cpu96v2", 2, 1)
    assert first == ["pit-000", "pit-002", "pit-004", "pit-006"] and second == ["pit-001", "pit-003", "pit-005"]
    assert sorted(first + second) == names
    for every, start in ((2, 2), (2, -1), (0, 0)):
        with pytest.raises(ValueError, match=f"--every {every} --start {start}"):
            sites_of(spec, "cpu96v2", every, start)
