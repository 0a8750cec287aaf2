"""A drone-survey drivable mask (PNG or GeoTIFF, white = drivable) → the map contract.

Georeference: the mask is north-up; ``pixel_size_m`` metres per pixel and the world position of the top-left
corner of the top-left pixel (``corner_xy``), in a projected CRS (``EPSG:<code>``, metres) or ``local`` (the
site frame itself: metres east / north of ``origin``). A GeoTIFF brings its own pixel size, corner and EPSG code
(ModelPixelScale, ModelTiepoint, GeoKeyDirectory), read with tifffile (pure Python, no GDAL).

Polygonisation (OpenCV, no GDAL):

1. ``drivable = mask > threshold``, minus an optional non-drivable mask.
2. Specks: drivable blobs smaller than ``min_area_m2`` are dropped and non-drivable holes smaller than
   ``min_hole_m2`` filled (8-connected components).
3. ``cv2.findContours`` (outer boundaries and their holes) traces the centres of the boundary pixels; each
   polygon is grown by half a pixel (mitred), which puts axis-aligned edges exactly on the pixel edges (the area
   then equals the pixel count; on a 45° staircase the edge sits 0.15 px outside the staircase's mean line).
4. Simplified to ``simplify_m`` (default 0.25 m, topology kept), made valid, and written through
   :func:`model_export.mapimport.common.write_and_validate`, i.e. loaded back by the service's own loader.
"""

from __future__ import annotations

import argparse
import json
import math
import sys
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import cv2
import numpy as np
import numpy.typing as npt
import shapely
from pyproj import CRS, Transformer
from shapely import affinity
from shapely.geometry import MultiPolygon, Polygon
from shapely.geometry.base import BaseGeometry

from model_export.mapimport.common import map_document, write_and_validate
from service.geometry import SiteProjection
from service.maps import iter_polygons

DEFAULT_SIMPLIFY_M = 0.25
DEFAULT_MIN_AREA_M2 = 25.0


class MaskError(ValueError):
    """An input the converter cannot use; the message names the file or option and the bad value."""


@dataclass(frozen=True)
class Georef:
    """North-up georeference: ``corner_xy`` = top-left corner of the top-left pixel in ``crs`` units (metres)."""

    pixel_size_m: float
    corner_xy: tuple[float, float]
    crs: str  # "local" (site frame) or "EPSG:<code>" (projected, metres)


def read_mask(path: Path) -> tuple[npt.NDArray[np.uint8], Georef | None]:
    """A single-band uint8 mask and, for a GeoTIFF, its georeference (else None)."""
    if not path.is_file():
        raise MaskError(f"{path}: mask file not found")
    if path.suffix.lower() in (".tif", ".tiff"):
        return _read_geotiff(path)
    img = cv2.imread(str(path), cv2.IMREAD_UNCHANGED)
    if img is None:
        raise MaskError(f"{path}: not a readable image (PNG or GeoTIFF expected)")
    return _single_band(path, img), None


def _single_band(path: Path, img: npt.NDArray[Any]) -> npt.NDArray[np.uint8]:
    if img.ndim == 3:
        img = img[..., :3].max(axis=2) if img.shape[2] >= 3 else img[..., 0]
    if img.dtype != np.uint8:
        top = float(img.max()) or 1.0
        img = (img.astype(np.float64) * (255.0 / top)).astype(np.uint8)
    if img.ndim != 2 or min(img.shape) < 2:
        raise MaskError(f"{path}: mask of shape {img.shape} is not a 2-D image")
    return np.ascontiguousarray(img)


def _read_geotiff(path: Path) -> tuple[npt.NDArray[np.uint8], Georef | None]:
    try:
        import tifffile
    except ImportError as exc:  # the training extra installs it
        raise MaskError(f"{path}: reading GeoTIFF needs tifffile (pip install -e '.[train]')") from exc
    with tifffile.TiffFile(path) as tif:
        page = tif.pages.first
        img = page.asarray()
        tags = {t.name: t.value for t in page.tags.values()}
    mask = _single_band(path, np.asarray(img))
    scale, tie, keys = tags.get("ModelPixelScaleTag"), tags.get("ModelTiepointTag"), tags.get("GeoKeyDirectoryTag")
    if scale is None or tie is None:
        return mask, None
    sx, sy = float(scale[0]), float(scale[1])
    if not math.isclose(sx, sy, rel_tol=1e-6):
        raise MaskError(f"{path}: pixels are not square ({sx} x {sy}); resample the mask first")
    i, j, x, y = float(tie[0]), float(tie[1]), float(tie[3]), float(tie[4])
    epsg = None
    if keys is not None:
        k = list(keys)
        for n in range(4, len(k) - 3, 4):
            if k[n] in (3072, 2048) and k[n + 1] == 0:  # ProjectedCSTypeGeoKey / GeographicTypeGeoKey
                epsg = int(k[n + 3])
    if epsg is None:
        raise MaskError(f"{path}: GeoTIFF has no EPSG code in its GeoKeyDirectory; give --crs")
    return mask, Georef(pixel_size_m=sx, corner_xy=(x - i * sx, y + j * sy), crs=f"EPSG:{epsg}")


def drivable_pixels(mask: npt.NDArray[np.uint8], *, threshold: int = 127,
                    non_drivable: npt.NDArray[np.uint8] | None = None, min_area_px: int = 0,
                    min_hole_px: int = 0) -> npt.NDArray[np.uint8]:
    """0/255 drivable mask after the non-drivable mask and the speck rules (module docstring, steps 1-2)."""
    drv = mask > threshold
    if non_drivable is not None:
        if non_drivable.shape != mask.shape:
            raise MaskError(f"non-drivable mask shape {non_drivable.shape} differs from the mask's {mask.shape}")
        drv &= ~(non_drivable > threshold)
    out = drv.astype(np.uint8)
    if min_area_px > 1:
        n, labels, stats, _ = cv2.connectedComponentsWithStats(out, connectivity=8)
        keep = stats[:, cv2.CC_STAT_AREA] >= min_area_px
        keep[0] = False
        out = keep.astype(np.uint8)[np.asarray(labels, dtype=np.int32)]
        del labels
    if min_hole_px > 1:
        holes = (out == 0).astype(np.uint8)
        n, labels, stats, _ = cv2.connectedComponentsWithStats(holes, connectivity=4)
        small = stats[:, cv2.CC_STAT_AREA] < min_hole_px
        small[0] = False  # label 0 is the drivable ground itself
        out[small[labels]] = 1
        del labels
    return out * np.uint8(255)


def polygonize(drv: npt.NDArray[np.uint8]) -> BaseGeometry:
    """The drivable pixels as (Multi)Polygon in pixel units: x = column, y = row, (0, 0) the top-left corner."""
    contours, hierarchy = cv2.findContours((drv > 0).astype(np.uint8), cv2.RETR_CCOMP, cv2.CHAIN_APPROX_SIMPLE)
    if not contours:
        return Polygon()
    hier = hierarchy[0]
    polys: list[BaseGeometry] = []
    for i, c in enumerate(contours):
        if hier[i][3] != -1:
            continue  # a hole: taken with its parent
        shell = c[:, 0, :].astype(np.float64) + 0.5
        holes = []
        child = hier[i][2]
        while child != -1:
            h = contours[child][:, 0, :].astype(np.float64) + 0.5
            if len(h) >= 3:
                holes.append(h)
            child = hier[child][0]
        if len(shell) >= 3:
            geom: BaseGeometry = shapely.make_valid(Polygon(shell, holes))
        else:  # one pixel, or a one-pixel-wide line
            geom = shapely.LineString(shell) if len(shell) == 2 else shapely.Point(shell[0])
        polys.append(geom)
    # Contours run through boundary pixel centres: growing by half a pixel puts edges on the pixel edges.
    grown = shapely.buffer(np.array(polys, dtype=object), 0.5, cap_style="square", join_style="mitre",
                           mitre_limit=2.0)
    return shapely.unary_union(grown)


def _crs_to_lonlat(crs: str) -> Transformer:
    try:
        src = CRS.from_user_input(crs)
    except Exception as exc:  # pyproj raises CRSError, a plain Exception subclass
        raise MaskError(f"--crs {crs!r} is not a known CRS: {exc}") from None
    if not src.is_projected:
        raise MaskError(f"--crs {crs!r} is not a projected CRS in metres; reproject the mask first")
    return Transformer.from_crs(src, CRS.from_epsg(4326), always_xy=True)


def convert_mask(mask_path: Path, out_dir: Path, *, site_id: str, georef: Georef | None = None,
                 origin: tuple[float, float] | None = None, name: str | None = None, drive_side: str = "right",
                 non_drivable_path: Path | None = None, simplify_m: float = DEFAULT_SIMPLIFY_M,
                 min_area_m2: float = DEFAULT_MIN_AREA_M2, min_hole_m2: float = DEFAULT_MIN_AREA_M2,
                 threshold: int = 127) -> dict[str, Any]:
    """Convert one mask; writes ``out_dir/<site_id>.geojson`` and returns a report (areas, vertices, timings)."""
    t0 = time.perf_counter()
    mask, own = read_mask(mask_path)
    ref = georef or own
    if ref is None:
        raise MaskError(f"{mask_path}: no georeference: give --pixel-size-m and --corner (and --crs)")
    if not (math.isfinite(ref.pixel_size_m) and ref.pixel_size_m > 0):
        raise MaskError(f"--pixel-size-m {ref.pixel_size_m!r} must be a positive number of metres")
    if ref.crs == "local" and origin is None:
        raise MaskError("--crs local needs --origin LON,LAT (the site origin the corner is measured from)")
    nd = read_mask(non_drivable_path)[0] if non_drivable_path is not None else None
    px = ref.pixel_size_m
    drv = drivable_pixels(mask, threshold=threshold, non_drivable=nd, min_area_px=math.ceil(min_area_m2 / px**2),
                          min_hole_px=math.ceil(min_hole_m2 / px**2))
    del mask, nd
    pixels = int(np.count_nonzero(drv))
    t1 = time.perf_counter()
    geom_px = polygonize(drv)
    del drv
    t2 = time.perf_counter()
    # pixel (col, row) → CRS metres: x = x0 + col·p, y = y_top − row·p
    x0, y_top = ref.corner_xy
    geom_crs = affinity.affine_transform(geom_px, [px, 0.0, 0.0, -px, x0, y_top])
    geom_crs = shapely.make_valid(shapely.simplify(geom_crs, simplify_m, preserve_topology=True))
    polys = [p for p in iter_polygons(geom_crs) if p.area >= min_area_m2]
    geom_crs = MultiPolygon(polys) if len(polys) != 1 else polys[0]
    if geom_crs.is_empty:
        raise MaskError(f"{mask_path}: no drivable area left (threshold {threshold}, min area {min_area_m2} m²)")
    if ref.crs == "local":
        assert origin is not None
        lon0, lat0 = origin
        geom_site = geom_crs
    else:
        to_ll = _crs_to_lonlat(ref.crs)
        if origin is None:
            cx, cy = geom_crs.envelope.centroid.coords[0]
            lon0, lat0 = (float(v) for v in to_ll.transform(cx, cy))
        else:
            lon0, lat0 = origin
        proj = SiteProjection(lon0, lat0)

        def crs_to_site(coords: npt.NDArray[np.float64]) -> npt.NDArray[np.float64]:
            lon, lat = to_ll.transform(coords[:, 0], coords[:, 1])
            x, y = proj.to_site(lon, lat)
            return np.stack([x, y], axis=1)

        geom_site = shapely.transform(geom_crs, crs_to_site)
    doc = map_document(geom_site, site_id=site_id, name=name or site_id, origin_lon_deg=lon0, origin_lat_deg=lat0,
                       drive_side=drive_side, source=f"mask {mask_path.name}, {px:g} m/px, simplified {simplify_m:g} m")
    out = out_dir / f"{site_id}.geojson"
    site = write_and_validate(doc, out)
    t3 = time.perf_counter()
    mask_area = pixels * px * px
    loaded = float(site.drivable.area)
    return {
        "output": str(out), "site_id": site_id, "origin": {"lon": lon0, "lat": lat0}, "crs": ref.crs,
        "pixel_size_m": px,
        "drivable_pixels": pixels, "mask_area_m2": round(mask_area, 1), "polygon_area_m2": round(loaded, 1),
        "area_rel_diff": round((loaded - mask_area) / mask_area, 6) if mask_area else None,
        "polygons": len(iter_polygons(site.drivable)),
        "holes": sum(len(p.interiors) for p in iter_polygons(site.drivable)),
        "vertices": int(shapely.get_num_coordinates(site.drivable)), "simplify_m": simplify_m,
        "file_bytes": out.stat().st_size,
        "seconds": {"mask": round(t1 - t0, 2), "polygonize": round(t2 - t1, 2), "write_validate": round(t3 - t2, 2)},
    }


def _pair(text: str, what: str) -> tuple[float, float]:
    try:
        a, b = (float(v) for v in text.split(","))
    except ValueError:
        raise MaskError(f"{what} {text!r} is not two comma-separated numbers") from None
    if not (math.isfinite(a) and math.isfinite(b)):
        raise MaskError(f"{what} {text!r} must be finite")
    return a, b


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="python -m model_export.mapimport mask", description=__doc__,
                                 formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("mask", type=Path, help="drivable mask: PNG or GeoTIFF, white = drivable")
    ap.add_argument("--out", type=Path, required=True, help="folder to write <site-id>.geojson into")
    ap.add_argument("--site-id", required=True)
    ap.add_argument("--name")
    ap.add_argument("--pixel-size-m", type=float, help="metres per pixel (a GeoTIFF's own scale otherwise)")
    ap.add_argument("--corner", help="X,Y of the top-left corner of the top-left pixel, in --crs units (metres)")
    ap.add_argument("--crs", default="local", help="'local' (site frame, metres from --origin) or EPSG:<code>")
    ap.add_argument("--origin", help="site origin LON,LAT degrees (default for a projected CRS: the centre)")
    ap.add_argument("--drive-side", choices=("right", "left"), default="right")
    ap.add_argument("--non-drivable", type=Path, help="optional mask of non-drivable ground (white = blocked)")
    ap.add_argument("--simplify-m", type=float, default=DEFAULT_SIMPLIFY_M)
    ap.add_argument("--min-area-m2", type=float, default=DEFAULT_MIN_AREA_M2, help="drop drivable specks below this")
    ap.add_argument("--min-hole-m2", type=float, default=DEFAULT_MIN_AREA_M2, help="fill holes below this")
    ap.add_argument("--threshold", type=int, default=127, help="mask values above it are drivable (0-254)")
    args = ap.parse_args(argv)
    try:
        georef = None
        if args.pixel_size_m is not None or args.corner is not None:
            if args.pixel_size_m is None or args.corner is None:
                raise MaskError("--pixel-size-m and --corner go together")
            georef = Georef(args.pixel_size_m, _pair(args.corner, "--corner"), args.crs)
        origin = _pair(args.origin, "--origin") if args.origin else None
        if origin is not None and not (-180 <= origin[0] <= 180 and -90 <= origin[1] <= 90):
            raise MaskError(f"--origin {args.origin!r} is not lon,lat in degrees")
        if args.simplify_m < 0 or not math.isfinite(args.simplify_m):
            raise MaskError(f"--simplify-m {args.simplify_m!r} must be >= 0")
        report = convert_mask(args.mask, args.out, site_id=args.site_id, georef=georef, origin=origin, name=args.name,
                              drive_side=args.drive_side, non_drivable_path=args.non_drivable,
                              simplify_m=args.simplify_m, min_area_m2=args.min_area_m2, min_hole_m2=args.min_hole_m2,
                              threshold=args.threshold)
    except (MaskError, ValueError) as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2
    print(json.dumps(report, indent=1))
    return 0
