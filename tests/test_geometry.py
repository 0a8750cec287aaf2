import math

import numpy as np
import pytest

from service.geometry import SiteProjection, agent_to_site, box_corners, site_to_agent, wrap_angle


def test_projection_round_trip_under_1mm() -> None:
    proj = SiteProjection(117.21, 28.94)
    rng = np.random.default_rng(0)
    lon = 117.21 + rng.uniform(-0.03, 0.03, 200)
    lat = 28.94 + rng.uniform(-0.03, 0.03, 200)
    x, y = proj.to_site(lon, lat)
    lon2, lat2 = proj.to_wgs84(x, y)
    x2, y2 = proj.to_site(lon2, lat2)
    assert np.max(np.hypot(x2 - x, y2 - y)) < 1e-3
    # lon/lat → site → lon/lat: 1 mm is ~1e-8 degrees
    assert np.max(np.abs(lon2 - lon)) < 1e-8 and np.max(np.abs(lat2 - lat)) < 1e-8


def test_projection_origin_and_axes() -> None:
    proj = SiteProjection(117.21, 28.94)
    x, y = proj.to_site(117.21, 28.94)
    assert abs(float(x)) < 1e-6 and abs(float(y)) < 1e-6
    xe, ye = proj.to_site(117.211, 28.94)  # east of origin → +x
    assert float(xe) > 90 and abs(float(ye)) < 1.0
    xn, yn = proj.to_site(117.21, 28.941)  # north → +y, ~111 m
    assert abs(float(xn)) < 1e-6 and 110 < float(yn) < 112


@pytest.mark.parametrize("lon,lat", [(200.0, 0.0), (0.0, 95.0), (float("nan"), 0.0)])
def test_projection_refuses_bad_origin(lon: float, lat: float) -> None:
    with pytest.raises(ValueError, match="outside"):
        SiteProjection(lon, lat)


def test_agent_frame_round_trip_and_axes() -> None:
    origin = (10.0, -5.0)
    heading = math.radians(37.0)
    fwd = agent_to_site([[1.0, 0.0]], origin, heading)[0]
    assert fwd == pytest.approx([10 + math.cos(heading), -5 + math.sin(heading)])
    left = site_to_agent([[10 - math.sin(heading), -5 + math.cos(heading)]], origin, heading)[0]
    assert left == pytest.approx([0.0, 1.0])
    pts = np.random.default_rng(1).normal(size=(50, 2)) * 30
    back = agent_to_site(site_to_agent(pts, origin, heading), origin, heading)
    np.testing.assert_allclose(back, pts, atol=1e-9)


def test_box_corners_and_wrap() -> None:
    c = box_corners((0, 0), 0.0, 4.0, 2.0)
    np.testing.assert_allclose(c, [[2, 1], [-2, 1], [-2, -1], [2, -1]])
    assert wrap_angle(3 * math.pi) == pytest.approx(-math.pi)
    assert wrap_angle(0.5) == pytest.approx(0.5)


def test_site_to_agent_xy_matches_the_array_form() -> None:
    import numpy as np

    from service.geometry import site_to_agent, site_to_agent_xy

    rng = np.random.default_rng(0)
    for _ in range(50):
        p, o, h = rng.normal(0, 100, 2), rng.normal(0, 100, 2), float(rng.uniform(-4, 4))
        assert site_to_agent_xy(p[0], p[1], o[0], o[1], h) == tuple(site_to_agent(p, o, h).tolist())
