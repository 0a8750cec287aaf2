import math

import numpy as np
import pytest
from shapely import affinity
from shapely.geometry import box

from service.history import resample
from service.maps import parse_site_map
from service.raster import PRESETS, RasterSpec, get_preset, rasterize, rasterize_batch
from tests.conftest import map_doc

TINY = RasterSpec(name="tiny", size_px=32, pixel_size_m=1.0, agent_px=(16, 8), history_steps=6, history_step_s=0.5, fade_delta=0.1)


def _road_site(heading_rad: float):  # type: ignore[no-untyped-def]
    """A 6.4 m wide, 400 m long straight road through the origin along ``heading_rad``."""
    road = affinity.rotate(box(-200, -3.2, 200, 3.2), heading_rad, origin=(0, 0), use_radians=True)
    return parse_site_map(map_doc([road]))


def _history(heading_rad: float, n: int = 6, speed: float = 2.0):  # type: ignore[no-untyped-def]
    t = np.arange(n) * 0.5
    back = (t[-1] - t) * speed
    x = -back * math.cos(heading_rad)
    y = -back * math.sin(heading_rad)
    return resample(t, x, y, np.full(n, heading_rad), np.full(n, speed))


# Golden expectation for a 6.4 m road pointing up through the agent: u ∈ [12.8, 19.2] → pixel centres 13.5..18.5.
GOLDEN_ROW = np.zeros(32, dtype=np.uint8)
GOLDEN_ROW[13:19] = 255


@pytest.mark.parametrize("heading_deg", [90.0, 0.0, 37.0])
def test_straight_road_points_up(heading_deg: float) -> None:
    h = math.radians(heading_deg)
    img = rasterize(_road_site(h), _history(h, n=1), (0.1, 0.1), TINY)  # a tiny box that covers no pixel centre
    assert img.shape == (32, 32, 3) and img.dtype == np.uint8
    green = img[:, :, 1]
    for row in (0, 10, 31):
        np.testing.assert_array_equal(green[row], GOLDEN_ROW)


def test_fade_levels_per_box_and_agent_position() -> None:
    h = math.radians(90.0)
    site = _road_site(h)
    hist = _history(h, n=6, speed=2.0)  # boxes 1 m apart going up
    img = rasterize(site, hist, (1.0, 1.0), TINY)  # 1x1 m boxes
    # newest box centred on the agent at (u, v) = (16, 24) → pixel centre (15.5, 23.5) rows 23/24, cols 15/16
    red = img[:, :, 0].astype(int)
    # K steps back is K metres behind = K rows lower; brightness 1 − 0.1 K
    for k in range(6):
        r = 24 + k
        expected = round(255 * (1 - 0.1 * k))
        assert red[r, 16] == expected, (k, red[r, 16], expected)
        assert img[r, 16, 1] == 0 and img[r, 16, 2] == 0
    # the road stays white beside the boxes
    assert tuple(img[10, 14]) == (255, 255, 255)
    # outside the road: black
    assert tuple(img[10, 2]) == (0, 0, 0)


def test_newest_box_on_top_of_overlapping_older_boxes() -> None:
    h = 0.0
    hist = _history(h, n=6, speed=0.5)  # boxes overlap heavily
    img = rasterize(_road_site(h), hist, (9.0, 4.0), TINY)
    # the agent pixel carries the newest (full brightness) red; overlapping polygons leave no hole
    assert tuple(img[23, 16]) == (255, 0, 0)
    assert tuple(img[24, 16]) == (255, 0, 0)


def test_vehicle_outside_map_is_black_without_crash() -> None:
    site = _road_site(0.0)
    t = np.arange(6) * 0.5
    hist = resample(t, 5000 + t, 5000 + 0 * t, np.zeros(6), np.ones(6))
    img = rasterize(site, hist, (1.0, 1.0), TINY)
    assert img[:, :, 1].max() == 0 and img[:, :, 2].max() == 0
    assert img[:, :, 0].max() == 255  # the target itself is still drawn


def test_fine_preset_draws_geometry_directly_and_agrees_with_crop() -> None:
    h = math.radians(37.0)
    site = _road_site(h)
    fine = RasterSpec(name="fine", size_px=64, pixel_size_m=0.25, agent_px=(32, 16), history_steps=6, history_step_s=0.5, fade_delta=0.1)
    coarse_equiv = RasterSpec(name="c", size_px=32, pixel_size_m=0.5, agent_px=(16, 8), history_steps=6, history_step_s=0.5, fade_delta=0.1)
    a = rasterize(site, _history(h, 1), (0.1, 0.1), fine)[:, :, 1]
    b = rasterize(site, _history(h, 1), (0.1, 0.1), coarse_equiv)[:, :, 1]
    # road 6.4 m wide = 25.6 fine px across, pointing up (fillPoly edges: within a pixel)
    assert 25 <= (a[0] > 0).sum() <= 26 and 25 <= (a[-1] > 0).sum() <= 26
    # the crop of the 0.5 m site bitmap and the direct drawing agree to within a pixel at the edges
    cols = np.arange(32) + 0.5
    for r in range(32):
        fine_rows = a[2 * r : 2 * r + 2] > 0
        width_fine_m = fine_rows.sum(axis=1).mean() * 0.25
        centre_fine_m = (fine_rows * (np.arange(64) + 0.5)).sum() / fine_rows.sum() * 0.25
        row_b = b[r] > 0
        assert abs(row_b.sum() * 0.5 - width_fine_m) <= 1.0
        assert abs((row_b * cols).sum() / row_b.sum() * 0.5 - centre_fine_m) <= 0.5


def test_presets_and_batch() -> None:
    assert PRESETS["paper"].size_px == 1200 and PRESETS["paper"].pixel_size_m == 0.1
    assert PRESETS["paper"].agent_px == (600, 300)
    assert get_preset("cpu96").extent_ahead_m >= 65 and get_preset("cpu128").extent_ahead_m >= 65
    with pytest.raises(ValueError, match="unknown raster preset 'nope'"):
        get_preset("nope")
    with pytest.raises(ValueError, match="outside a 32 px image"):
        RasterSpec(name="x", size_px=32, pixel_size_m=1, agent_px=(40, 8), history_steps=6, history_step_s=0.5, fade_delta=0.1)
    site = _road_site(0.0)
    batch = rasterize_batch(site, [_history(0.0), _history(0.0, n=3)], [(9, 4), (5, 2)], TINY)
    assert batch.shape == (2, 32, 32, 3)
    np.testing.assert_array_equal(batch[0], rasterize(site, _history(0.0), (9, 4), TINY))
    with pytest.raises(ValueError, match="vehicle_size_m"):
        rasterize(site, _history(0.0), (0.0, 2.0), TINY)


def test_spec_pixel_transforms_round_trip() -> None:
    spec = PRESETS["cpu128"]
    pts = np.random.default_rng(0).normal(size=(20, 2)) * 20
    np.testing.assert_allclose(spec.pixels_to_agent(spec.agent_to_pixels(pts)), pts, atol=1e-9)
    assert tuple(spec.agent_to_pixels([10.0, 0.0])) == pytest.approx((64.0, 96.0 - 10 / 0.75))


# ----------------------------------------------------------------------------- version 2: sub-pixel coverage

TINY2 = TINY.model_copy(update={"name": "tiny2", "version": 2})


def test_spec_version_defaults_to_hard_pixels_for_old_model_files() -> None:
    old = TINY.model_dump()
    del old["version"]
    assert RasterSpec.model_validate(old).version == 1
    assert get_preset("cpu96v2").version == 2 and get_preset("cpu96").version == 1
    with pytest.raises(ValueError):
        RasterSpec.model_validate({**old, "version": 3})


def test_subpixel_road_edge_holds_the_covered_fraction() -> None:
    # the 6.4 m road pointing up covers u ∈ [12.8, 19.2]: columns 13..18 fully, 12 and 19 by 0.2
    img = rasterize(_road_site(math.radians(90.0)), _history(math.radians(90.0), n=1), (0.1, 0.1), TINY2)
    g = img[16, :, 1].astype(float) / 255.0
    assert g[14:18].min() > 0.97 and g[:10].max() == 0.0 and g[23:].max() == 0.0
    # the row's total coverage is the road's width in pixels (the box filter and bilinear sampling keep area)
    assert g.sum() == pytest.approx(6.4, abs=0.15)


def test_subpixel_box_coverage_is_its_area() -> None:
    site = parse_site_map(map_doc([box(-200, -200, 200, 200)]))  # all drivable: the red channel stays 255
    for heading_deg in (0.0, 23.0, 45.0):
        h = math.radians(heading_deg)
        img = rasterize(site, _history(h, n=1), (6.0, 3.0), TINY2)
        alpha = 1.0 - img[:, :, 1].astype(float) / 255.0  # green is removed where the box covers
        assert alpha.sum() == pytest.approx(18.0, rel=0.03), heading_deg
        assert img[:, :, 0].min() == 255  # red: full brightness box over white ground


@pytest.mark.slow  # many full-size rasters
def test_subpixel_raster_moves_a_little_for_a_tiny_pose_change() -> None:
    """1 cm of translation or 1 mrad of rotation changes a v2 raster by a fraction of a level per edge pixel,
    while a v1 raster may flip whole pixels."""
    h = math.radians(37.0)
    site = _road_site(h)
    base = _history(h, n=6)

    def moved(dx: float, dh: float):  # type: ignore[no-untyped-def]
        return resample(base.t, base.x + dx, base.y, base.heading + dh, base.speed)

    for spec in (TINY2, get_preset("cpu96v2")):
        a = rasterize(site, base, (9.0, 4.0), spec).astype(int)
        u0, v0 = spec.origin_uv
        reach_px = math.hypot(max(u0, spec.size_px - u0), max(v0, spec.size_px - v0))  # farthest pixel from the agent
        for dx, dh in ((0.01, 0.0), (0.0, 0.001)):
            b = rasterize(site, moved(dx, dh), (9.0, 4.0), spec).astype(int)
            diff = np.abs(a - b)
            shift_px = dx / spec.pixel_size_m + dh * reach_px  # the most any image point moves
            # an edge pixel changes by about the share of it the edge sweeps (+ uint8 rounding), never by a pixel
            assert diff.max() <= 255 * shift_px * 1.3 + 3, (spec.name, dx, dh, diff.max(), shift_px)
    # the same 1 mrad turn flips at least one whole pixel somewhere on the hard raster of a long road
    flips = 0
    for k in range(20):
        hh = h + 0.003 * k
        s1 = rasterize(_road_site(hh), _history(hh, n=1), (0.1, 0.1), get_preset("cpu96"))
        s2 = rasterize(_road_site(hh), resample(*[np.atleast_1d(v) for v in (0.0, 0.0, 0.0, hh + 0.001, 2.0)]),
                       (0.1, 0.1), get_preset("cpu96"))
        flips += int((np.abs(s1.astype(int) - s2.astype(int)) == 255).any())
    assert flips > 0


def test_subpixel_batch_equals_each_agent_drawn_alone() -> None:
    """The v2 batch draws every agent's boxes in one pass, short histories padded with empty boxes: each image is
    the single-agent raster bit for bit, whatever the mix of lengths, speeds, headings, sizes and places."""
    site = parse_site_map(map_doc([box(-60, -8, 60, 8), box(-8, -60, 8, 60)]))  # a cross: edges in every image
    rng = np.random.default_rng(3)
    hists, sizes = [], []
    for _ in range(40):  # more than one chunk of agents
        n = int(rng.integers(1, 7))
        h = float(rng.uniform(-math.pi, math.pi))
        speed = float(rng.choice([0.0, 0.4, 3.0, 9.0]))
        t = np.arange(n) * 0.5
        hd = h + np.cumsum(rng.normal(0.0, 0.05, n))
        x = np.cumsum(np.cos(hd)) * speed * 0.5 + rng.uniform(-70, 70)  # some agents off the map
        y = np.cumsum(np.sin(hd)) * speed * 0.5 + rng.uniform(-20, 20)
        hists.append(resample(t, x, y, hd, np.full(n, speed)))
        sizes.append((float(rng.uniform(4, 14)), float(rng.uniform(2, 6))))
    for spec in (TINY2, get_preset("cpu96v3")):
        batch = rasterize_batch(site, hists, sizes, spec)
        for i, (hh, vs) in enumerate(zip(hists, sizes)):
            np.testing.assert_array_equal(batch[i], rasterize(site, hh, vs, spec), err_msg=f"{spec.name} agent {i}")
        assert (batch[..., 1] < batch[..., 0]).any()  # boxes were drawn (red over white ground)
