"""The drivable filter: known answers on a tiny map and on the demo pit's berm, renormalisation, the lenient start."""

from __future__ import annotations

import math

import numpy as np
import pytest
from conftest import map_doc
from service_helpers import DEMO_MAP, road_heading, road_y
from shapely.geometry import box

from service.drivable import DrivableResult, filter_modes, paths_drivable, renormalise
from service.maps import SiteMap, load_site_map, parse_site_map


@pytest.fixture(scope="module")
def strip() -> SiteMap:
    """A 100 x 20 m road from x=0 to 100 with a 10 x 4 m island at x 40..50, y 8..12."""
    return parse_site_map(map_doc([box(0, 0, 100, 20)], [box(40, 8, 50, 12)]))


@pytest.fixture(scope="module")
def demo() -> SiteMap:
    return load_site_map(DEMO_MAP)


def _line(x0: float, y0: float, x1: float, y1: float, h: int = 6) -> np.ndarray:
    t = np.linspace(0, 1, h + 1)[1:]
    return np.stack([x0 + t * (x1 - x0), y0 + t * (y1 - y0)], axis=-1)


def test_known_answers(strip: SiteMap) -> None:
    start = np.array([[5.0, 10.0]])
    paths = np.stack([
        _line(5, 10, 35, 10),  # along the road, stops short of the island
        _line(5, 10, 60, 10),  # through the island
        _line(5, 10, 60, 4),  # past the island in the lower lane
        _line(5, 10, 30, 30),  # off the road's north edge
        _line(5, 10, 5, 0),  # ends on the road edge (boundary counts as drivable)
    ])[None]
    ok = paths_drivable(strip, start, paths)
    assert ok.tolist() == [[True, False, True, False, True]]


def test_segment_between_points_counts(strip: SiteMap) -> None:
    # Both points are on the road but the straight segment between them crosses the island.
    start = np.array([[30.0, 10.0]])
    paths = np.array([[[[60.0, 10.0], [70.0, 10.0]]]])
    assert not paths_drivable(strip, start, paths)[0, 0]


def test_lenient_start(strip: SiteMap) -> None:
    # Centre 3 m west of the road's end, heading east onto the road: the first 4.5 m are not tested.
    start = np.array([[-3.0, 10.0]])
    paths = _line(-3, 10, 30, 10)[None, None]
    assert not paths_drivable(strip, start, paths, skip_m=0.0)[0, 0]
    assert paths_drivable(strip, start, paths, skip_m=4.5)[0, 0]
    # ... but a path that stays off-road beyond its own half-length fails.
    off = _line(-3, 10, -3, 40)[None, None]
    assert not paths_drivable(strip, start, off, skip_m=4.5)[0, 0]
    # skip exactly within the first segment / spanning several segments
    assert paths_drivable(strip, start, _line(-3, 10, 30, 10, h=40)[None, None], skip_m=4.5)[0, 0]


def test_standing_vehicle(strip: SiteMap) -> None:
    inside = np.full((1, 1, 6, 2), [5.0, 10.0])
    outside = np.full((1, 1, 6, 2), [-50.0, 10.0])
    assert paths_drivable(strip, np.array([[5.0, 10.0]]), inside)[0, 0]
    assert not paths_drivable(strip, np.array([[-50.0, 10.0]]), outside, skip_m=0.0)[0, 0]
    # a path no longer than the skipped stretch stays inside the vehicle's footprint: drivable
    assert paths_drivable(strip, np.array([[-50.0, 10.0]]), outside, skip_m=4.5)[0, 0]


def test_renormalise() -> None:
    p = np.array([[0.5, 0.3, 0.2], [0.6, 0.3, 0.1], [0.2, 0.2, 0.6]])
    ok = np.array([[False, True, True], [False, False, False], [True, True, True]])
    f, failed = renormalise(p, ok)
    np.testing.assert_allclose(f[0], [0.0, 0.6, 0.4])
    np.testing.assert_allclose(f[1], [0.6, 0.3, 0.1])  # every mode failed: raw stand
    np.testing.assert_allclose(f[2], p[2])
    assert failed.tolist() == [False, True, False]
    np.testing.assert_allclose(f.sum(axis=1), 1.0)
    # float32 softmax rows that are a hair off 1 come back summing to 1
    f2, _ = renormalise(np.array([[0.3333333, 0.3333333, 0.3333333]], dtype=np.float32), np.ones((1, 3), bool))
    assert abs(f2.sum() - 1.0) < 1e-12
    with pytest.raises(ValueError):
        renormalise(p, ok[:2])


def test_filter_modes_batch_api(strip: SiteMap) -> None:
    n, m, h = 4, 3, 6
    start = np.tile([[5.0, 10.0]], (n, 1))
    paths = np.stack([np.stack([_line(5, 10, 35, 10), _line(5, 10, 60, 10), _line(5, 10, 60, 4)])] * n)
    probs = np.tile([[0.2, 0.5, 0.3]], (n, 1))
    res = filter_modes(strip, start, paths, probs, skip_m=np.full(n, 2.0))
    assert isinstance(res, DrivableResult)
    assert res.probabilities.shape == (n, m) and res.drivable.shape == (n, m) and res.all_failed.shape == (n,)
    np.testing.assert_allclose(res.probabilities[0], [0.4, 0.0, 0.6])
    assert res.zeroed == n
    probs_f, drivable, all_failed = res  # also unpacks as a tuple
    assert drivable.dtype == bool and not all_failed.any() and probs_f is res.probabilities
    assert paths.shape == (n, m, h, 2)
    with pytest.raises(ValueError):
        filter_modes(strip, start[:2], paths, probs)
    with pytest.raises(ValueError):
        paths_drivable(strip, start, np.full((n, m, h, 2), np.nan))
    assert paths_drivable(strip, np.zeros((0, 2)), np.zeros((0, 3, 6, 2))).shape == (0, 3)


def test_demo_berm(demo: SiteMap) -> None:
    """Straight along the centreline at x = -225 runs into the berm island at x = -200; the lanes beside it are free."""
    x0 = -225.0
    y0, h0 = road_y(x0), road_heading(x0)
    fwd = np.array([math.cos(h0), math.sin(h0)])
    left = np.array([-math.sin(h0), math.cos(h0)])
    t = np.linspace(0.5, 6.0, 12)
    straight = np.array([x0, y0]) + (8.0 * t)[:, None] * fwd
    lane_left = straight + (np.minimum(1.0, t / 2.0) * 8.0)[:, None] * left
    lane_right = straight - (np.minimum(1.0, t / 2.0) * 8.0)[:, None] * left
    ok = paths_drivable(demo, np.array([[x0, y0]]), np.stack([straight, lane_left, lane_right])[None], skip_m=4.5)
    assert ok.tolist() == [[False, True, True]]


def test_trim_starts_matches_shapely_substring() -> None:
    """The start trim equals shapely's own substring from skip_m to the end, on random paths."""
    from shapely.geometry import LineString
    from shapely.ops import substring

    from service.drivable import _trim_starts

    rng = np.random.default_rng(3)
    coords = np.cumsum(rng.normal(0.0, 2.0, (200, 13, 2)), axis=1)
    coords[::7, 1] = coords[::7, 0]  # some zero-length first segments
    skip = rng.uniform(0.0, 8.0, 200)
    trimmed, short = _trim_starts(coords, skip)
    for k in range(200):
        line = LineString(coords[k])
        assert short[k] == (line.length <= skip[k])
        if short[k]:
            np.testing.assert_array_equal(trimmed[k], coords[k])
            continue
        dedup = [trimmed[k][0]] + [p for a, p in zip(trimmed[k][:-1], trimmed[k][1:]) if not np.array_equal(a, p)]
        ref = np.asarray(substring(line, skip[k], line.length).coords)
        np.testing.assert_allclose(np.asarray(dedup), ref, atol=1e-9)
