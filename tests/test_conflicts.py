"""Conflicts (service/conflicts.py): known answers on hand-made paths, the exact box distance, and POST /v1/conflicts."""

from __future__ import annotations

import json
import math
from pathlib import Path

import numpy as np
import pytest
from service_helpers import body, demo_maps_dir, fixture_app, road_agent, road_heading, road_y
from shapely.geometry import Polygon

from service.conflicts import _corners, box_distance, find_conflicts, mode_headings

STEP_S = 0.5
H = 12


def _straight(x0: float, y0: float, heading: float, speed: float, lateral: tuple[float, ...] = (0.0,)) -> np.ndarray:
    """(M, H, 2) modes from (x0, y0): straight at ``speed``, each offset sideways by ``lateral[m]`` metres at 6 s
    (growing linearly)."""
    t = STEP_S * np.arange(1, H + 1)
    c, s = math.cos(heading), math.sin(heading)
    out = []
    for lat in lateral:
        along, side = speed * t, lat * t / t[-1]
        out.append(np.stack([x0 + along * c - side * s, y0 + along * s + side * c], axis=-1))
    return np.array(out)


def _run(paths: list[np.ndarray], probs: list[list[float]], poses: list[tuple[float, float, float]],
         sizes: list[tuple[float, float]] | None = None, t: list[float] | None = None, safety: float = 5.0):
    n = len(paths)
    return find_conflicts(np.array(paths), np.array(probs), np.array(poses, dtype=np.float64),
                          np.array(sizes or [(9.0, 4.0)] * n), np.array(t or [100.0] * n), STEP_S, safety)


def test_head_on_on_a_single_lane_ramp_is_certain() -> None:
    """Two trucks 100 m apart on one 8 m lane, 8 m/s towards each other: every mode pair meets about 6 s out."""
    lat = (0.0, 0.8, -0.8)
    a = _straight(0.0, 0.0, 0.0, 8.0, lat)
    b = _straight(100.0, 0.0, math.pi, 8.0, lat)
    found = _run([a, b], [[0.5, 0.3, 0.2]] * 2, [(0.0, 0.0, 0.0), (100.0, 0.0, math.pi)])
    assert len(found) == 1
    c = found[0]
    assert (c.a, c.b) == (0, 1) and c.probability == pytest.approx(1.0)
    assert c.min_distance_m == 0.0  # the boxes overlap
    # centres 100 - 16 t apart, boxes touch within 5 m when 100 - 16 t - 9 < 5, i.e. t > 5.375 s → first step 5.5 s
    assert c.earliest_t == pytest.approx(105.5)
    assert c.modes == (0, 0)


def test_parallel_roads_20_m_apart_never_conflict() -> None:
    a = _straight(0.0, 0.0, 0.0, 10.0, (0.0, 0.5, -0.5))
    b = _straight(0.0, 20.0, 0.0, 10.0, (0.0, 0.5, -0.5))
    c = _straight(60.0, 20.0, math.pi, 10.0, (0.0, 0.5, -0.5))  # oncoming on the other road
    # b and c meet on their road; a is never within 20 - 4 - 0.5 m of either: only the (b, c) pair
    found = _run([a, b, c], [[0.6, 0.2, 0.2]] * 3, [(0.0, 0.0, 0.0), (0.0, 20.0, 0.0), (60.0, 20.0, math.pi)])
    assert [(f.a, f.b) for f in found] == [(1, 2)]


def test_crossing_paths_that_miss_in_time_do_not_conflict() -> None:
    """a passes the crossing point (50, 0) at 1 s, b 4 s later: their paths cross but they are never close."""
    a = _straight(40.0, 0.0, 0.0, 10.0)
    b = _straight(50.0, -50.0, math.pi / 2, 10.0)  # reaches (50, 0) at 5 s
    assert _run([a, b], [[1.0], [1.0]], [(40.0, 0.0, 0.0), (50.0, -50.0, math.pi / 2)]) == []
    # the same geometry with b one second behind a: they meet at the crossing
    b_late = _straight(50.0, -10.0, math.pi / 2, 10.0)
    found = _run([a, b_late], [[1.0], [1.0]], [(40.0, 0.0, 0.0), (50.0, -10.0, math.pi / 2)])
    assert len(found) == 1 and found[0].probability == pytest.approx(1.0)


def test_probability_sums_the_conflicting_mode_pairs_only() -> None:
    """a turns off (mode 1, p 0.3) or goes straight into b's lane (mode 0, p 0.7); b waits: p = 0.7."""
    a_modes = np.concatenate([_straight(0.0, 0.0, 0.0, 8.0), _straight(0.0, 0.0, math.pi / 2, 8.0)])
    b_modes = np.repeat(np.array([[[40.0, 0.0]]]), H, axis=1).repeat(2, axis=0)  # stopped at (40, 0), two modes
    found = _run([a_modes, b_modes], [[0.7, 0.3], [1.0, 0.0]], [(0.0, 0.0, 0.0), (40.0, 0.0, math.pi)])
    assert len(found) == 1 and found[0].probability == pytest.approx(0.7) and found[0].modes == (0, 0)


def test_grid_aligns_vehicles_with_different_newest_times() -> None:
    """b's newest state is 1 s older than a's: it is moved along its own path onto a's clock."""
    a = _straight(0.0, 0.0, 0.0, 0.0)  # stopped at the origin
    b = _straight(-38.0, 0.0, 0.0, 4.0)  # at t = 99 it was at -38; at t = 100 it is at -34
    found = _run([a, b], [[1.0], [1.0]], [(0.0, 0.0, 0.0), (-38.0, 0.0, 0.0)], t=[100.0, 99.0], safety=1.0)
    # box gap at time T (on a's clock): 38 - 4 (T - 99) - 9 < 1 → T > 106, but the common horizon ends at 105
    assert found == []
    # gap < 5.5 → T > 104.875: the grid's 105 s step (b's own last step), never a's 105.5 s
    found = _run([a, b], [[1.0], [1.0]], [(0.0, 0.0, 0.0), (-38.0, 0.0, 0.0)], t=[100.0, 99.0], safety=5.5)
    assert len(found) == 1 and found[0].earliest_t == pytest.approx(105.0)


def test_box_distance_matches_shapely() -> None:
    rng = np.random.default_rng(0)
    n = 400
    xy_a, xy_b = rng.uniform(-15, 15, (n, 2)), rng.uniform(-15, 15, (n, 2))
    ha, hb = rng.uniform(-math.pi, math.pi, n), rng.uniform(-math.pi, math.pi, n)
    la, wa, lb, wb = rng.uniform(3, 14, n), rng.uniform(1.5, 7, n), rng.uniform(3, 14, n), rng.uniform(1.5, 7, n)
    ca, cb = _corners(xy_a, ha, la, wa), _corners(xy_b, hb, lb, wb)
    got = box_distance((xy_a, ha, la, wa), (xy_b, hb, lb, wb))
    want = np.array([Polygon(ca[i]).distance(Polygon(cb[i])) for i in range(n)])
    assert np.allclose(got, want, atol=1e-9)
    assert (want == 0).sum() > 20 and (want > 0).sum() > 100  # both cases exercised
    # a cross: no corner of either box inside the other, yet they overlap (the separating-axis test catches it)
    cross = box_distance((np.zeros((1, 2)), np.zeros(1), np.array([14.0]), np.array([2.0])),
                         (np.zeros((1, 2)), np.array([math.pi / 2]), np.array([14.0]), np.array([2.0])))
    assert cross[0] == 0.0
    assert np.allclose(Polygon(ca[0]).area, la[0] * wa[0])


def test_mode_headings_follow_the_path_and_keep_the_heading_when_stopped() -> None:
    paths = np.array([[[[1.0, 0.0], [1.0, 1.0], [1.0, 1.0]]]])  # east, then north, then stopped
    h = mode_headings(paths, np.array([[0.0, 0.0]]), np.array([0.3]))
    assert np.allclose(h[0, 0], [0.0, math.pi / 2, math.pi / 2])
    h = mode_headings(np.zeros((1, 1, 3, 2)), np.array([[0.0, 0.0]]), np.array([0.3]))
    assert np.allclose(h, 0.3)


def _westbound(agent_id: str, x: float, speed: float = 8.0) -> dict:
    """A dump truck on the demo road heading west, ending at x."""
    hist = []
    for i in range(6):
        xi = x + speed * (5 - i) * 0.5  # earlier states lie further east
        hist.append({"t": 1765600000.0 + 0.5 * i, "x": xi, "y": road_y(xi), "heading": road_heading(xi) + math.pi,
                     "speed": speed, "accel": 0.0, "yaw_rate": 0.0})
    return {"agent_id": agent_id, "vehicle_type": "dump_truck", "history": hist}


def test_post_conflicts_two_trucks_meeting_on_the_demo_road(tmp_path: Path) -> None:
    client = fixture_app(tmp_path, demo_maps_dir(tmp_path / "maps"),
                         conflict_safety_by_type_m={"haul_truck": 12.0})
    try:
        east = road_agent("east-1", -40.0, speed=8.0)
        west = _westbound("west-2", 40.0)
        far = road_agent("far-3", -250.0, speed=2.0)
        r = client.post("/v1/conflicts", body([east, west, far], safety_distance_m=5.0))
        assert r.status_code == 200, r.text
        doc = r.json()
        assert doc["safety_distance_m"] == 5.0 and doc["map_version"]["sha256"]
        assert [c["agent_ids"] for c in doc["conflicts"]] == [["east-1", "west-2"]]
        c = doc["conflicts"][0]
        # the fixture model's side modes drift 7 m sideways by 6 s, so a left-left pair passes: most pairs meet
        assert 0.5 < c["probability"] < 1.0 and c["min_distance_m"] == 0.0 and c["modes"] == [0, 0]
        assert 1765600002.5 < c["earliest_t"] <= 1765600002.5 + 6.0
        # the default by type: a haul truck pair uses 12 m
        haul = dict(east, vehicle_type="haul_truck")
        doc = client.post("/v1/conflicts", body([haul, west])).json()
        assert doc["safety_distance_m"] is None and doc["conflicts"][0]["safety_distance_m"] == 12.0
        # the same validation as /predict, and the conflicts-only field is refused by /predict
        bad = client.post("/v1/conflicts", body([east, west], safety_distance_m=-1.0))
        assert bad.status_code == 422 and bad.json()["detail"][0]["loc"] == ["body", "safety_distance_m"]
        assert client.post("/predict", body([east], safety_distance_m=5.0)).status_code == 422
        one = client.post("/v1/conflicts", body([east]))
        assert one.status_code == 200 and one.json()["conflicts"] == []
        assert json.loads(client.get("/openapi.json").text)["paths"]["/v1/conflicts"]["post"]
    finally:
        client.close()
