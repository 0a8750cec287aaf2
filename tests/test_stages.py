"""The request path's stages one by one, as pure functions: intake, decode (with the filter), response."""

from __future__ import annotations

import json
import math
from pathlib import Path

import numpy as np
import pytest
from service_helpers import REPO, road_heading, road_y, straight_history

from service import response
from service.decode import START_SKIP_FRACTION, decode, start_skip_m
from service.errors import RequestInvalid, TooLarge
from service.intake import intake, parse_checked, parse_request, precheck_request
from service.maps import SiteMap, load_site_map
from service.raster import get_preset
from service.schemas import PredictRequest

SPEC = get_preset("cpu96v2")
REF = {"name": "m", "version": "1", "sha256": "0" * 64, "modes": 3, "horizon_s": 6.0, "step_s": 0.5}


@pytest.fixture(scope="module")
def demo() -> SiteMap:
    return load_site_map(Path(REPO) / "maps" / "demo-pit.geojson")


def _req(agents: list[dict], **kw: object) -> bytes:
    return json.dumps({"site_id": "demo-pit", **kw, "agents": agents}).encode()


def _intake(demo: SiteMap, body: bytes):  # type: ignore[no-untyped-def]
    return intake(parse_request(body), demo, SPEC, max_history_states=100, max_gap_s=2.0, bounds_margin_m=50.0)


# ----------------------------------------------------------------------------- intake


def _outcome(fn, body: bytes):  # type: ignore[no-untyped-def]
    """What a parse gives: the model's dump, or the refusal (its type and what the client reads)."""
    try:
        return ("ok", fn(body).model_dump())
    except RequestInvalid as exc:
        return ("422", exc.errors)
    except TooLarge as exc:
        return ("413", str(exc))


def test_parse_checked_answers_as_precheck_then_parse() -> None:
    """The cheap order gives the answer of the standard one (precheck, then the schema parse) on every kind of body,
    the false alarms of the duplicate-key count included."""
    agent = {"agent_id": "a", "history": straight_history(0.0, 0.0, 0.0, n=3)}
    state = json.dumps(agent["history"][0])[1:-1]
    bodies = [
        _req([agent]),
        _req([agent, {**agent, "agent_id": "b"}], filter_non_drivable=False),
        _req([{**agent, "agent_id": 'say ":" twice": "'}]),  # ": inside a string (a false alarm)
        _req([agent]).replace(b'"heading":', b'"heading" :'),  # white space before a colon
        _req([agent]).replace(state.encode(), (state + ', "x": 5.0').encode(), 1),  # a repeated key in a state
        _req([agent]).replace(state.encode(), (state + ', "x" : 5.0').encode(), 1),  # ... written with a space
        _req([agent]).replace(b'"agent_id":', b'"vehicle_type": "pickup", "agent_id":').replace(
            b'"agent_id": "a"', b'"agent_id": "a", "vehicle_type": "pickup"'),  # repeated in an agent
        _req([agent] * 3),  # too many agents (413) and repeated agent ids (left to intake)
        _req([{**agent, "history": straight_history(0.0, 0.0, 0.0, n=5)}]),  # too many states (422)
        _req([{**agent, "history": straight_history(0.0, 0.0, 0.0, n=5)}] * 3, frame="utm"),  # 413 wins over 422
        _req([{**agent, "history": []}, agent]).replace(state.encode(), (state + ', "t": 1.0').encode(), 1),
        b'{"site_id": "demo-pit", "site_id": "other", "agents": []}',
        b'{"agents": [' + b'{' * 5,  # not JSON
        _req([{**agent, "agent_id": "xCOLONy"}]).replace(b"COLON", b"\\u003a"),  # a colon written as an escape
        _req([{**agent, "agent_id": "xCOLONy"}]).replace(b"COLON", b"\\u003a").replace(
            state.encode(), (state + ', "x": 5.0').encode(), 1),  # ... beside a repeated key
        _req([agent]).replace(b'"agent_id": "a"', b'"agent_id": "p:q", "agent_id": "a"'),  # the lost value held a colon
    ]
    for body in bodies:
        def standard(b: bytes) -> PredictRequest:
            precheck_request(b, 2, 4)
            return parse_request(b)

        expected = _outcome(standard, body)
        assert _outcome(lambda b: parse_checked(b, PredictRequest, 2, 4), body) == expected, body
    assert [_outcome(lambda b: parse_checked(b, PredictRequest, 2, 4), b)[0] for b in bodies] == [
        "ok", "ok", "ok", "ok", "422", "422", "422", "413", "422", "413", "422", "422", "422", "ok", "422", "422"]


def test_intake_local_and_wgs84_agree(demo: SiteMap) -> None:
    """A history sent in lon/lat (headings CCW from true east) lands on the same site-frame poses as sent in x/y."""
    x0 = 60.0
    hist = straight_history(x0, road_y(x0), road_heading(x0), 7.0)
    local = _intake(demo, _req([{"agent_id": "a", "history": hist}]))
    xs, ys = np.array([s["x"] for s in hist]), np.array([s["y"] for s in hist])
    lon, lat = demo.projection.to_wgs84(xs, ys)
    _, _, conv = demo.projection.to_site_with_convergence(lon, lat)
    wgs_hist = [{"t": s["t"], "lon": float(lo), "lat": float(la), "heading": s["heading"] - float(c), "speed": s["speed"]}
                for s, lo, la, c in zip(hist, lon, lat, conv)]
    wgs = _intake(demo, _req([{"agent_id": "a", "history": wgs_hist}], frame="wgs84"))
    np.testing.assert_allclose(wgs.poses, local.poses, atol=1e-6)
    assert local.warnings == [[]] and local.sizes_m == [(9.0, 4.0)]  # a dump truck's default box


def test_intake_grid_convergence_is_the_projections(demo: SiteMap) -> None:
    """The vectorised convergence equals the one-point figure, and is zero on the central meridian."""
    proj = demo.projection
    lon = proj.origin_lon_deg + np.array([0.0, 0.02, -0.03])
    lat = proj.origin_lat_deg + np.array([0.0, 0.01, -0.02])
    _, _, conv = proj.to_site_with_convergence(lon, lat)
    assert conv[0] == pytest.approx(0.0, abs=1e-6)
    for lo, la, c in zip(lon, lat, conv):
        assert proj.grid_convergence_rad(float(lo), float(la)) == c


def test_intake_reports_every_problem_with_its_path(demo: SiteMap) -> None:
    hist = straight_history(0.0, road_y(0.0), 0.0)
    bad = [dict(s) for s in hist]
    bad[2]["lon"] = 117.0  # x/y frame: lon must be absent
    body = _req([{"agent_id": "a", "history": hist}, {"agent_id": "a", "history": bad}])
    with pytest.raises(RequestInvalid) as info:
        _intake(demo, body)
    locs = [e["loc"] for e in info.value.errors]
    assert ["body", "agents", 1, "agent_id"] in locs and ["body", "agents", 1, "history", 2, "lon"] in locs


def test_intake_state_vector_is_clipped_to_the_schema(demo: SiteMap) -> None:
    """A derived yaw rate from a jittery history can exceed what a client may send; the model never sees that."""
    hist = straight_history(0.0, road_y(0.0), 0.0, 5.0, extra=False)
    hist[-1]["heading"] = 2.5  # a 2.5 rad jump in the last 0.5 s
    got = _intake(demo, _req([{"agent_id": "a", "history": hist}]))
    assert abs(float(got.states[0, 2])) <= 1.0 + 1e-6 and got.states.dtype == np.float32


# ----------------------------------------------------------------------------- decode and filter


def _paths(n: int, m: int = 3) -> np.ndarray:
    t = 0.5 * np.arange(1, 13)
    out = np.zeros((n, m, 12, 2), dtype=np.float32)
    for k in range(m):
        out[:, k, :, 0] = 3.0 * t
        out[:, k, :, 1] = (k - 1) * 3.0 * t * t  # hard right, straight, hard left
    return out


def test_decode_filters_and_normalises(demo: SiteMap) -> None:
    poses = np.array([[0.0, road_y(0.0), road_heading(0.0)]])
    probs = np.array([[0.2, 0.3, 0.1]], dtype=np.float32)  # not summing to 1
    dec = decode(demo, _paths(1), probs, poses, [9.0])
    assert dec.raw.sum() == pytest.approx(1.0) and dec.raw[0].tolist() == pytest.approx([1 / 3, 1 / 2, 1 / 6])
    assert dec.drivable[0].tolist() == [False, True, False]  # the swerves leave the road
    assert dec.probability[0].tolist() == [0.0, 1.0, 0.0] and dec.zeroed == 2 and not dec.all_failed[0]
    off = decode(demo, _paths(1), probs, poses, [9.0], filter_non_drivable=False)
    assert off.probability[0].tolist() == off.raw[0].tolist() and off.zeroed == 0
    # site frame: the straight mode's last point is 18 m ahead along the heading
    end = dec.site_paths[0, 1, -1] - poses[0, :2]
    assert math.hypot(*end) == pytest.approx(18.0) and math.atan2(end[1], end[0]) == pytest.approx(poses[0, 2])


def test_decode_mirrors_back_and_refuses_non_finite(demo: SiteMap) -> None:
    poses = np.array([[0.0, road_y(0.0), 0.0]])
    traj = _paths(1)
    dec = decode(demo, traj, np.full((1, 3), 1 / 3), poses, [9.0], mirrored=True)
    np.testing.assert_allclose(dec.agent_paths[0, 1, :, 1], -traj[0, 1, :, 1])
    traj[0, 0, 3, 0] = np.nan
    with pytest.raises(RuntimeError, match="non-finite"):
        decode(demo, traj, np.full((1, 3), 1 / 3), poses, [9.0])


def test_start_skip_is_half_the_vehicle() -> None:
    assert START_SKIP_FRACTION == 0.5 and start_skip_m([9.0, 13.4]).tolist() == [4.5, 6.7]


# ----------------------------------------------------------------------------- response


def test_response_sorted_timed_and_in_the_request_frame(demo: SiteMap) -> None:
    poses = np.array([[0.0, road_y(0.0), road_heading(0.0)]])
    dec = decode(demo, _paths(1), np.array([[0.2, 0.3, 0.5]]), poses, [9.0], filter_non_drivable=False)
    doc = response.answer(demo, "local", REF, ["a"], np.array([100.0]), [[]], dec, 12, 0.5)
    modes = doc["predictions"][0]["modes"]
    assert [m["probability"] for m in modes] == pytest.approx([0.5, 0.3, 0.2])
    assert [p["t"] for p in modes[0]["trajectory"]] == [100.5 + 0.5 * k for k in range(12)]
    assert all(round(p["x"], 3) == p["x"] for m in modes for p in m["trajectory"])
    wgs = response.answer(demo, "wgs84", REF, ["a"], np.array([100.0]), [[]], dec, 12, 0.5)
    p = wgs["predictions"][0]["modes"][0]["trajectory"][-1]
    x, y = demo.projection.to_site(p["lon"], p["lat"])
    right = [q for q in modes if q["raw_probability"] == wgs["predictions"][0]["modes"][0]["raw_probability"]][0]
    assert (float(x), float(y)) == pytest.approx((right["trajectory"][-1]["x"], right["trajectory"][-1]["y"]), abs=2e-3)
    assert json.loads(response.to_bytes(doc)) == doc


def test_response_ties_break_on_the_raw_probability(demo: SiteMap) -> None:
    poses = np.array([[0.0, road_y(0.0), road_heading(0.0)]])
    dec = decode(demo, _paths(1), np.array([[0.2, 0.3, 0.5]]), poses, [9.0])  # filtered: 0, 1, 0
    modes = response.answer(demo, "local", REF, ["a"], np.array([0.0]), [[]], dec, 12, 0.5)["predictions"][0]["modes"]
    assert [m["probability"] for m in modes] == [1.0, 0.0, 0.0]
    assert [m["raw_probability"] for m in modes][1:] == pytest.approx([0.5, 0.2])  # zeroed modes, likelier first
