"""GeoJSON out (Accept: application/geo+json): predictions and conflicts as RFC 7946 FeatureCollections in WGS84,
validated with geojson-pydantic (the RFC 7946 object model: geometry types, position arrays, LineStrings of at
least two positions, FeatureCollection members)."""

from __future__ import annotations

import json
import math
from pathlib import Path

import numpy as np
import pytest
from geojson_pydantic import FeatureCollection
from service_helpers import body, demo_maps_dir, fixture_app, road_agent, road_heading, road_y

from service.maps import load_maps_dir

GEO = {"accept": "application/geo+json"}


def _west(agent_id: str, x: float) -> dict:
    hist = [{"t": 1765600000.0 + 0.5 * i, "x": x + 4.0 * (5 - i), "y": road_y(x + 4.0 * (5 - i)),
             "heading": road_heading(x + 4.0 * (5 - i)) + math.pi, "speed": 8.0} for i in range(6)]
    return {"agent_id": agent_id, "vehicle_type": "dump_truck", "history": hist}


def test_predictions_as_geojson(tmp_path: Path) -> None:
    maps = demo_maps_dir(tmp_path / "maps")
    site = load_maps_dir(maps)["demo-pit"]
    client = fixture_app(tmp_path, maps)
    try:
        req = body([road_agent("t1", -100.0), road_agent("t2", 50.0)])
        plain = client.post("/predict", req).json()
        r = client.post("/predict", req, headers=GEO)
        assert r.status_code == 200 and r.headers["content-type"] == "application/geo+json"
        doc = r.json()
        FeatureCollection.model_validate(doc)  # RFC 7946 structure
        assert doc["site_id"] == "demo-pit" and doc["map_version"] == plain["map_version"]
        feats = doc["features"]
        assert len(feats) == 2 * 3  # one LineString per mode (the fixture model has 3)
        for f in feats:
            p = f["properties"]
            pred = next(a for a in plain["predictions"] if a["agent_id"] == p["agent_id"])
            mode = pred["modes"][p["rank"]]
            assert p["probability"] == mode["probability"] and p["drivable"] == mode["drivable"]
            coords = np.array(f["geometry"]["coordinates"])
            assert coords.shape == (13, 2) and len(p["t"]) == 13  # the newest position, then 12 predicted points
            assert p["t"][1:] == [q["t"] for q in mode["trajectory"]]
            x, y = site.projection.to_site(coords[1:, 0], coords[1:, 1])
            want = np.array([[q["x"], q["y"]] for q in mode["trajectory"]])
            assert np.allclose(np.stack([x, y], -1), want, atol=2e-3)  # lon/lat of the same points
        assert client.post("/predict", req, headers={"accept": "application/json"}).json() == plain
    finally:
        client.close()


def test_conflicts_and_streamed_predictions_as_geojson(tmp_path: Path) -> None:
    client = fixture_app(tmp_path, demo_maps_dir(tmp_path / "maps"))
    try:
        req = body([road_agent("east-1", -40.0), _west("west-2", 40.0)], safety_distance_m=5.0)
        doc = client.post("/v1/conflicts", req, headers=GEO).json()
        FeatureCollection.model_validate(doc)
        kinds = [f["properties"]["kind"] for f in doc["features"]]
        assert kinds == ["conflict", "gap"]
        point = doc["features"][0]
        assert point["geometry"]["type"] == "Point" and point["properties"]["agent_ids"] == ["east-1", "west-2"]
        assert point["properties"]["probability"] > 0.5
        obs = [{"agent_id": "a", "t": 1765600000.0 + k, "x": -60.0 + 8 * k, "y": road_y(-60.0 + 8 * k)}
               for k in range(4)]
        client.post("/v1/sites/demo-pit/observations", json.dumps({"observations": obs}).encode())
        streamed = client.get("/v1/sites/demo-pit/predictions", headers=GEO).json()
        FeatureCollection.model_validate(streamed)
        assert {f["properties"]["agent_id"] for f in streamed["features"]} == {"a"}
        empty = client.get("/v1/sites/demo-pit/conflicts", headers=GEO).json()
        FeatureCollection.model_validate(empty)
        assert empty["features"] == []
    finally:
        client.close()


@pytest.mark.parametrize("accept,want", [("application/geo+json", True), ("application/json, application/geo+json;q=0.9", True),
                                         ("application/json", False), ("*/*", False), ("", False)])
def test_accept_negotiation(accept: str, want: bool) -> None:
    from service.response import wants_geojson

    assert wants_geojson(accept) is want
