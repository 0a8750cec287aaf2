"""The mask converter on known-answer shapes: the written map is what the service loads, with the mask's area."""

from __future__ import annotations

import json
from pathlib import Path

import cv2
import numpy as np
import pytest
import shapely
from shapely.geometry import box

from model_export.mapimport.mask import Georef, convert_mask, main
from service.maps import iter_polygons, load_site_map

PX = 0.5  # metres per pixel in these masks


def _write(path: Path, mask: np.ndarray) -> Path:
    assert cv2.imwrite(str(path), mask)
    return path


def _convert(tmp_path: Path, mask: np.ndarray, **kw: object) -> tuple[dict, object]:
    src = _write(tmp_path / "mask.png", mask)
    h = mask.shape[0]
    report = convert_mask(src, tmp_path / "out", site_id="test-site", origin=(117.7, 29.0),
                          georef=Georef(PX, (0.0, h * PX), "local"), simplify_m=0.0, **kw)  # type: ignore[arg-type]
    return report, load_site_map(Path(report["output"]))


def test_ring_with_a_hole(tmp_path: Path) -> None:
    mask = np.zeros((200, 300), np.uint8)
    mask[40:160, 50:250] = 255  # 120 x 200 px
    mask[80:120, 100:200] = 0  # 40 x 100 px hole
    report, site = _convert(tmp_path, mask)
    polys = iter_polygons(site.drivable)
    assert len(polys) == 1 and len(polys[0].interiors) == 1
    expected = (120 * 200 - 40 * 100) * PX * PX
    assert report["mask_area_m2"] == pytest.approx(expected)
    assert site.drivable.area == pytest.approx(expected, rel=1e-4)  # edges on pixel edges (lon/lat written to 1e-8 deg: ~1 mm)
    # the outer edge is where the pixels end: x from 50 px to 250 px, y (north-up, row 0 at the top) 40..160 px
    x0, y0, x1, y1 = site.drivable.bounds
    assert (x0, x1) == pytest.approx((50 * PX, 250 * PX), abs=5e-3)
    assert (y0, y1) == pytest.approx(((200 - 160) * PX, (200 - 40) * PX), abs=5e-3)


def test_two_touching_pads_are_one_area(tmp_path: Path) -> None:
    mask = np.zeros((100, 200), np.uint8)
    mask[10:60, 10:90] = 255
    mask[60:90, 60:150] = 255  # shares an edge with the first
    mask[5:15, 170:180] = 255  # touches nothing: a separate pad
    _, site = _convert(tmp_path, mask)
    polys = sorted(iter_polygons(site.drivable), key=lambda p: -p.area)
    assert len(polys) == 2
    assert polys[0].area == pytest.approx((50 * 80 + 30 * 90) * PX * PX, rel=1e-4)
    assert polys[1].area == pytest.approx(100 * PX * PX, rel=1e-4)


def test_speckled_edge_is_cleaned_within_tolerance(tmp_path: Path) -> None:
    rng = np.random.default_rng(0)
    mask = np.zeros((300, 300), np.uint8)
    mask[50:250, 50:250] = 255
    edge = np.zeros_like(mask, dtype=bool)
    edge[40:260, 40:260] = True
    edge[60:240, 60:240] = False
    specks = edge & (rng.random(mask.shape) < 0.02)  # isolated survey noise near the edge, both ways
    mask[specks] = np.where(mask[specks] > 0, 0, 255)
    src = _write(tmp_path / "mask.png", mask)
    report = convert_mask(src, tmp_path / "out", site_id="speckled", origin=(117.7, 29.0),
                          georef=Georef(PX, (0.0, 300 * PX), "local"), simplify_m=0.25, min_area_m2=2.0,
                          min_hole_m2=2.0)
    site = load_site_map(Path(report["output"]))
    polys = iter_polygons(site.drivable)
    assert len(polys) == 1 and not polys[0].interiors  # specks outside dropped, pinholes inside filled
    truth = box(50 * PX, 50 * PX, 250 * PX, 250 * PX)
    # every edge within the simplification tolerance plus the pixels the specks bit out of the edge itself
    assert shapely.hausdorff_distance(polys[0].exterior, truth.exterior) <= 0.25 + 2 * PX
    assert abs(site.drivable.area - truth.area) / truth.area < 0.01


def test_geotiff_georeference_and_projected_crs(tmp_path: Path) -> None:
    tifffile = pytest.importorskip("tifffile")
    mask = np.zeros((100, 100), np.uint8)
    mask[20:80, 30:70] = 255
    x0, y_top = 500000.0, 3210000.0  # UTM 50N (EPSG:32650) metres
    geokeys = (1, 1, 0, 1, 3072, 0, 1, 32650)
    tifffile.imwrite(tmp_path / "m.tif", mask, extratags=[
        (33550, "d", 3, (PX, PX, 0.0)), (33922, "d", 6, (0.0, 0.0, 0.0, x0, y_top, 0.0)), (34735, "H", 8, geokeys)])
    report = convert_mask(tmp_path / "m.tif", tmp_path / "out", site_id="utm-site", simplify_m=0.0)
    assert report["crs"] == "EPSG:32650"
    site = load_site_map(Path(report["output"]))
    assert site.drivable.area == pytest.approx(60 * 40 * PX * PX, rel=2e-3)  # tmerc vs UTM scale (k0 = 0.9996)


def test_cli_errors_name_the_problem(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    src = _write(tmp_path / "m.png", np.full((20, 20), 255, np.uint8))
    assert main([str(src), "--out", str(tmp_path), "--site-id", "x"]) == 2
    assert "no georeference" in capsys.readouterr().err
    assert main([str(src), "--out", str(tmp_path), "--site-id", "x", "--pixel-size-m", "1", "--corner", "0,20"]) == 2
    assert "--origin" in capsys.readouterr().err
    assert main([str(src), "--out", str(tmp_path), "--site-id", "x", "--pixel-size-m", "1", "--corner", "0,20",
                 "--crs", "EPSG:4326"]) == 2
    assert "not a projected CRS" in capsys.readouterr().err
    assert main([str(src), "--out", str(tmp_path), "--site-id", "x", "--pixel-size-m", "1", "--corner", "a,b",
                 "--origin", "117,29"]) == 2
    assert "'a,b'" in capsys.readouterr().err
    assert main([str(src), "--out", str(tmp_path), "--site-id", "ok-site", "--pixel-size-m", "1", "--corner", "0,20",
                 "--origin", "117,29"]) == 0
    assert json.loads(capsys.readouterr().out)["site_id"] == "ok-site"
