"""Human-driving simulator: determinism, drivable ground, kinematic limits, behaviour variety."""

from __future__ import annotations

import dataclasses
import math
from pathlib import Path

import numpy as np
import pytest
import shapely
from shapely.geometry import LineString, Point
from shapely.ops import unary_union

from model_export.world import driving
from model_export.world.calibration import calibration_table, plot_calibration, render_markdown
from model_export.world.driving import VEHICLE_CLASSES, SimulationStats, simulate_site
from model_export.world.polyline import curvature
from model_export.world.roadnet import Edge, Node, RoadNetwork, Site
from model_export.world.tracks_io import TRACK_COLUMNS, read_tracks, write_tracks


def _line(a: tuple[float, float], b: tuple[float, float], step: float = 1.5) -> np.ndarray:
    pa, pb = np.asarray(a, float), np.asarray(b, float)
    n = int(np.ceil(np.hypot(*(pb - pa)) / step)) + 1
    return pa + np.linspace(0.0, 1.0, n)[:, None] * (pb - pa)


def make_site(kind: str = "T", drive_side: str = "right", half_width_m: float = 12.0) -> Site:
    """T: load pad (south), dump pad (east), crusher (west) around a junction at the origin.
    Y: load pad south, dump pad NE, load pad NW, pit exit north."""
    if kind == "T":
        nodes = {0: Node(0, (0.0, 0.0), "junction", 25.0), 1: Node(1, (0.0, -300.0), "load_pad", 45.0),
                 2: Node(2, (320.0, 0.0), "dump_pad", 45.0), 3: Node(3, (-320.0, 0.0), "crusher", 40.0)}
        ends = [(1, 0), (0, 2), (0, 3)]
    else:
        nodes = {0: Node(0, (0.0, 0.0), "junction", 25.0), 1: Node(1, (0.0, -300.0), "load_pad", 45.0),
                 2: Node(2, (220.0, 220.0), "dump_pad", 40.0), 3: Node(3, (-220.0, 220.0), "load_pad", 35.0),
                 4: Node(4, (0.0, 300.0), "pit_exit", 0.0)}
        ends = [(1, 0), (0, 2), (0, 3), (0, 4)]
    edges = {}
    for i, (a, b) in enumerate(ends):
        c = _line(nodes[a].xy_m, nodes[b].xy_m)
        edges[i] = Edge(i, a, b, c, np.full(len(c), half_width_m), np.full(len(c), half_width_m), 2)
    parts = [LineString(e.centerline_m).buffer(half_width_m, cap_style="flat") for e in edges.values()]
    parts += [Point(n.xy_m).buffer(n.radius_m) for n in nodes.values() if n.radius_m > 0]
    drivable = unary_union(parts)
    net = RoadNetwork(nodes, edges, drivable)
    return Site(f"test-{kind}", kind, 117.21, 28.94, drive_side, net, [drivable], [])  # type: ignore[arg-type]


@pytest.fixture(scope="module")
def t_site() -> Site:
    return make_site("T")


@pytest.fixture(scope="module")
def t_tracks(t_site: Site) -> dict[str, np.ndarray]:
    return simulate_site(t_site, seed=7, duration_s=300.0, n_vehicles=36)


def _tracks(cols: dict[str, np.ndarray]) -> list[np.ndarray]:
    tid = cols["track_id"]
    return [np.flatnonzero(tid == k) for k in np.unique(tid)]


def test_columns_and_10hz(t_tracks: dict[str, np.ndarray]) -> None:
    for c in (*TRACK_COLUMNS, "task", "x_true", "y_true"):
        assert c in t_tracks and len(t_tracks[c]) == len(t_tracks["t"]), c
    assert set(t_tracks["vehicle_type"].tolist()) == {"pickup", "dump_truck", "haul_truck"}
    assert set(t_tracks["task"].tolist()) <= {"loaded", "empty", "none"}
    for rows in _tracks(t_tracks):
        np.testing.assert_allclose(np.diff(t_tracks["t"][rows]), 0.1, atol=1e-6)
        vt = t_tracks["vehicle_type"][rows[0]]
        cls = VEHICLE_CLASSES[str(vt)]
        assert cls.length_m[0] <= t_tracks["length"][rows[0]] <= cls.length_m[1]
        assert cls.width_m[0] <= t_tracks["width"][rows[0]] <= cls.width_m[1]


def test_deterministic_by_seed(t_site: Site, t_tracks: dict[str, np.ndarray]) -> None:
    again = simulate_site(t_site, seed=7, duration_s=300.0, n_vehicles=36)
    for c, v in t_tracks.items():
        assert np.array_equal(v, again[c]), c
    other = simulate_site(t_site, seed=8, duration_s=60.0, n_vehicles=5)
    assert not np.array_equal(other["x"][:50], t_tracks["x"][:50])


def test_true_positions_on_drivable_ground(t_site: Site, t_tracks: dict[str, np.ndarray]) -> None:
    st = SimulationStats()
    y = simulate_site(make_site("Y"), seed=3, duration_s=200.0, n_vehicles=20, stats=st)
    assert st.vehicles == 20 and st.truncated_off_road == 0
    for site, cols in ((t_site, t_tracks), (make_site("Y"), y)):
        drivable = site.network.drivable
        assert drivable is not None
        assert shapely.contains_xy(drivable, cols["x_true"], cols["y_true"]).all()
    # the noisy positions stay close to the truth (GNSS noise: cm to decimetres)
    err = np.hypot(t_tracks["x"] - t_tracks["x_true"], t_tracks["y"] - t_tracks["y_true"])
    assert 0.01 < float(np.median(err)) < 0.5 and float(err.max()) < 2.0


def test_kinematic_limits(t_tracks: dict[str, np.ndarray]) -> None:
    v, w, a = t_tracks["speed"], t_tracks["yaw_rate"], t_tracks["accel"]
    assert np.all(np.abs(w) <= 0.46 + 1e-6)
    assert a.min() >= -0.9 - 1e-6 and a.max() <= 1.7 + 1e-6
    assert v.min() >= 0.0 and v.max() < 11.5
    for vt, cls in VEHICLE_CLASSES.items():
        m = (t_tracks["vehicle_type"] == vt) & (np.abs(w) > 1e-4) & (v > 0.5)
        # true speed / yaw rate (noise on speed is a few cm/s)
        radius = (v[m] + 0.2) / np.abs(w[m])
        assert radius.min() >= cls.min_turn_radius_m * 0.97, vt
    # heading, yaw rate and positions agree (noise-free positions)
    for rows in _tracks(t_tracks)[:15]:
        x, y, h = t_tracks["x_true"][rows], t_tracks["y_true"][rows], t_tracks["heading"][rows]
        d = np.hypot(np.diff(x), np.diff(y))
        mv = d > 0.3
        course = np.arctan2(np.diff(y), np.diff(x))
        dh = np.angle(np.exp(1j * (course - h[:-1])))
        assert np.all(np.abs(dh[mv]) < 0.08)
        # heading change over 2 s equals the integrated yaw rate (up to ≤ 0.01 rad heading noise)
        hu = np.unwrap(h)
        w = t_tracks["yaw_rate"][rows]
        integ = np.concatenate([[0.0], np.cumsum(0.5 * (w[1:] + w[:-1]) * 0.1)])
        k = 20
        assert np.all(np.abs((hu[k:] - hu[:-k]) - (integ[k:] - integ[:-k])) < 0.08)


def test_route_variety_at_junction(t_tracks: dict[str, np.ndarray], t_site: Site) -> None:
    """Loaded trucks coming up the south road go both east (dump) and west (crusher)."""
    exits: set[str] = set()
    pickups: set[str] = set()
    for rows in _tracks(t_tracks):
        x, y = t_tracks["x_true"][rows], t_tracks["y_true"][rows]
        south = np.flatnonzero((np.abs(x) < 15) & (y < -60) & (y > -200))
        if not south.size:
            continue
        later = np.arange(south[0], len(rows))
        going_north = later[(y[later] > y[south[0]] + 1)]
        if not going_north.size:
            continue
        far = later[np.abs(x[later]) > 100]
        if not far.size:
            continue
        side = "east" if x[far[0]] > 0 else "west"
        vt = t_tracks["vehicle_type"][rows[0]]
        if vt != "pickup" and t_tracks["task"][rows][south[0]] == "loaded":
            exits.add(side)
        elif vt == "pickup":
            pickups.add(side)
    assert exits == {"east", "west"}
    assert pickups


def test_stops_and_short_tracks(t_tracks: dict[str, np.ndarray]) -> None:
    durations = []
    junction_stops = 0
    pad_stops = 0
    for rows in _tracks(t_tracks):
        durations.append(t_tracks["t"][rows[-1]] - t_tracks["t"][rows[0]])
        v = t_tracks["speed"][rows]
        r = np.hypot(t_tracks["x_true"][rows], t_tracks["y_true"][rows])
        stopped = v == 0.0
        junction_stops += int(np.any(stopped & (r < 60)))
        pad_stops += int(np.any(stopped & (r > 250)))
    assert min(durations) < 45.0 and max(durations) > 200.0
    assert junction_stops >= 1 and pad_stops >= 3


@pytest.mark.parametrize("side", ["right", "left"])
def test_drive_side(side: str) -> None:
    cols = simulate_site(make_site("T", drive_side=side), seed=11, duration_s=120.0, n_vehicles=12)
    h, x, y = cols["heading"], cols["x_true"], cols["y_true"]
    north = (np.abs(h - math.pi / 2) < 0.15) & (y < -80) & (y > -220) & (cols["speed"] > 1)
    assert north.sum() > 50
    share_east = float(np.mean(x[north] > 0))
    assert share_east > 0.9 if side == "right" else share_east < 0.1


def test_output_passes_the_tracks_reader(tmp_path: Path, t_tracks: dict[str, np.ndarray]) -> None:
    back = read_tracks(write_tracks(t_tracks, tmp_path / "sim.parquet"))
    assert len(back["t"]) == len(t_tracks["t"])
    np.testing.assert_array_equal(back["x"], t_tracks["x"])


def test_calibration_table_and_plot(tmp_path: Path, t_tracks: dict[str, np.ndarray]) -> None:
    rows = calibration_table(t_tracks)
    pick = {r.key: r for r in rows if r.vehicle_type == "pickup"}
    assert pick["yaw_rate_max"].ok and pick["accel_long"].ok and pick["accel_lat_max"].ok
    assert all(r.ok is None for r in rows if r.vehicle_type != "pickup")
    md = render_markdown(rows)
    assert md.startswith("| metric |") and "haul_truck" in md
    p = plot_calibration(t_tracks, tmp_path / "cal.png")
    assert p.stat().st_size > 10_000


def test_bad_arguments(t_site: Site) -> None:
    with pytest.raises(ValueError, match="duration_s"):
        simulate_site(t_site, seed=0, duration_s=0.0, n_vehicles=1)
    with pytest.raises(ValueError, match="unknown vehicle types"):
        simulate_site(t_site, seed=0, duration_s=10.0, n_vehicles=1, class_mix={"tank": 1.0})


def test_generated_site() -> None:
    sites = pytest.importorskip("model_export.world.sites")
    site = sites.generate_site("gen-test", 2)
    st = SimulationStats()
    cols = simulate_site(site, seed=2, duration_s=120.0, n_vehicles=12, stats=st)
    assert st.vehicles >= 10 and st.truncated_off_road == 0
    assert shapely.contains_xy(site.network.drivable, cols["x_true"], cols["y_true"]).all()
    assert np.all(np.abs(cols["yaw_rate"]) <= 0.46 + 1e-6)
    assert cols["accel"].min() >= -0.9 - 1e-6 and cols["accel"].max() <= 1.7 + 1e-6


def _piece(pts: np.ndarray) -> "driving._Piece":
    return driving._Piece(pts, np.full(len(pts), 8.0), np.zeros(len(pts), np.int8))


def test_plan_drops_back_and_forth_cusps() -> None:
    """A piece that starts 2 m behind and 0.5 m beside the end of the last one (a curved lane after a pad loop)
    leaves no cusp in the plan: its curvature stays that of a gentle lane change, not of a 0.2 m hook."""
    drv = driving._draw_driver(VEHICLE_CLASSES["haul_truck"], np.random.default_rng(0))
    a = np.stack([np.arange(0.0, 40.0, 0.5), np.zeros(80)], axis=1)
    xb = np.arange(37.5, 80.0, 0.5)
    b = np.stack([xb, np.full(len(xb), 0.5)], axis=1)
    plan = driving._assemble([_piece(a), _piece(b)], drv, ends_at_exit=True)
    assert np.abs(curvature(plan.pts)).max() < 0.3  # 4.2 m⁻¹ with the cusp left in
    d = np.diff(plan.pts, axis=0)
    assert np.all(np.einsum("ij,ij->i", d[:-1], d[1:]) > 0.0)
    # and a plan without a back-step keeps every point
    c = np.stack([np.arange(40.0, 80.0, 0.5), np.zeros(80)], axis=1)
    assert len(driving._assemble([_piece(a), _piece(c)], drv, ends_at_exit=True).pts) == 160


def test_tracker_does_not_orbit_a_hook_it_cannot_steer() -> None:
    """A 1-m U-hook in the plan (an imported map's skeleton) is cut by a truck that cannot turn tighter than 14 m:
    it drives on at the pace the truck can steer, instead of crawling round the hook for minutes (it did: 127 s
    under 0.5 m/s before the speed profile capped the curvature it reads and the tracker looked past a cut hook)."""
    drv = driving._draw_driver(VEHICLE_CLASSES["haul_truck"], np.random.default_rng(1))
    leg_in = np.stack([np.arange(0.0, 60.0, 0.5), np.zeros(120)], axis=1)
    th = np.linspace(-math.pi / 2, math.pi / 2, 12)
    hook = np.stack([60.0 + np.cos(th), 1.0 + np.sin(th)], axis=1)
    leg_out = hook[-1] + np.arange(0.5, 80.0, 0.5)[:, None] * np.array([-1.0, 0.0])  # back the way it came
    plan = driving._assemble([_piece(leg_in), _piece(hook), _piece(leg_out)], drv, ends_at_exit=True)
    tr = driving._track(plan, drv, 0, 5.0, int(600.0 / driving._DT_S), np.random.default_rng(2))
    assert len(tr["x"]) * driving.OUTPUT_DT_S < 90.0  # 140 m of plan; 167 s before
    assert (tr["speed"] < 0.5).sum() * driving.OUTPUT_DT_S <= 10.0


def test_lane_drift_follows_the_class(t_site: Site) -> None:
    """``lane_drift_m`` sets how far a driver wanders across the lane on open road (a calibration knob)."""
    sm = driving._SiteModel(t_site)
    eid = max(sm.edge_len, key=lambda e: sm.edge_len[e])
    a = sm.net.edges[eid].a

    def spread(drift: tuple[float, float]) -> float:
        cls = dataclasses.replace(VEHICLE_CLASSES["pickup"], lane_drift_m=drift, drift_wavelength_m=(60.0, 60.0))
        drv = driving._draw_driver(cls, np.random.default_rng(3))
        piece = driving._road_piece(sm, drv, eid, a, 0.0, sm.edge_len[eid], 0, np.random.default_rng(4))
        assert piece is not None
        c, _, _, _ = sm.oriented(eid, a)
        return float(np.ptp(np.hypot(*(piece.pts - c[: len(piece.pts)]).T)))

    assert spread((0.0, 0.0)) < 0.05
    assert spread((1.0, 1.5)) > 1.0


def test_open_road_hesitations_follow_p_open_slow() -> None:
    """``Moods.p_open_slow``: open-road stretches become short hesitations; at 0 the profile is as before."""
    near = np.zeros(4000, dtype=bool)  # 2 km of open road
    base = driving.Moods()
    f0, _ = driving._mood_profile(near, np.random.default_rng(7), base)
    assert f0.min() >= base.open_road[0] - 1e-12 and f0.max() <= base.open_road[1] + 1e-12
    f1, _ = driving._mood_profile(near, np.random.default_rng(7), dataclasses.replace(base, p_open_slow=1.0))
    slow = f1 <= base.hesitate[1] + 1e-12
    assert slow.mean() > 0.9  # every stretch after the first is a hesitation
    assert f1[slow].min() >= base.hesitate[0] - 1e-12


def _straight_pass_min_speeds(cols: dict[str, np.ndarray]) -> np.ndarray:
    """Per track that drives straight through the Y site's junction (from 40 m south of it to 40 m north, or back,
    within 30 m of the south–north axis), its lowest speed there, m/s."""
    out = []
    for rows in _tracks(cols):
        x, y, v = cols["x"][rows], cols["y"][rows], cols["speed"][rows]
        s = np.flatnonzero(np.abs(y) < 40.0)
        if not len(s):
            continue
        a, b = s[0], s[-1]
        if a > 0 and b + 1 < len(y) and np.sign(y[a - 1]) != np.sign(y[b + 1]) and (np.abs(x[a:b + 1]) < 30.0).all():
            out.append(float(v[a:b + 1].min()))
    return np.array(out)


def test_straight_junction_passes_follow_their_knobs(monkeypatch: pytest.MonkeyPatch) -> None:
    """``straight_stop_factor`` and ``straight_moods``: at 0 / False (the pickups' defaults) a pickup passing a
    junction straight through neither stops, yields nor hesitates there; at 1 / True (the other classes' defaults)
    some passes stop, as at a turn (calibration knobs, issue 12)."""
    site = make_site("Y")
    base = VEHICLE_CLASSES["pickup"]
    assert (base.straight_stop_factor, base.straight_moods) == (0.0, False)
    lowest = {}
    for free, knobs in ((False, {"straight_stop_factor": 1.0, "straight_moods": True}),
                        (True, {"straight_stop_factor": 0.0, "straight_moods": False})):
        monkeypatch.setitem(driving.VEHICLE_CLASSES, "pickup", dataclasses.replace(base, **knobs))
        cols = simulate_site(site, seed=3, duration_s=600.0, n_vehicles=120, class_mix={"pickup": 1.0})
        lowest[free] = _straight_pass_min_speeds(cols)
    assert len(lowest[False]) >= 8 and len(lowest[True]) >= 8
    assert (lowest[False] < 1.0).sum() >= 2  # stops and yields at a straight pass, too
    assert lowest[True].min() > 4.0  # the pass is driven at about cruising pace (× 0.8–1.0)
