"""Frames, projection and SE(2) helpers shared by training, evaluation and serving.

Frames (docs/design.md §Frames):

* **Site frame** — metres, +x east, +y north, origin at the site's ``origin``.
  Headings are radians counter-clockwise from +x (east).
* **WGS84** — lon/lat in degrees (RFC 7946 order). Projected to the site frame with a
  transverse Mercator centred at the site origin (``+proj=tmerc +lat_0 +lon_0 +k=1``).
* **Agent frame** — origin at the target's newest position, +x forward along its heading,
  +y to its left. Model targets and outputs live here.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Any, Literal

import numpy as np
import numpy.typing as npt
from pyproj import CRS, Transformer

FloatArray = npt.NDArray[np.float64]

#: Which side of the road traffic keeps to at a site (a site map property; a model may declare the side it was
#: trained for, see :mod:`service.drive_side`).
DriveSide = Literal["right", "left"]


def wrap_angle(angle_rad: npt.ArrayLike) -> Any:
    """Wrap angle(s) in radians to [-pi, pi)."""
    a = np.asarray(angle_rad, dtype=np.float64)
    out = (a + np.pi) % (2.0 * np.pi) - np.pi
    return float(out) if out.ndim == 0 else out


def site_to_agent(points_xy_m: npt.ArrayLike, origin_xy_m: npt.ArrayLike, heading_rad: float) -> FloatArray:
    """Express site-frame points (..., 2) in the agent frame at ``origin_xy_m`` facing ``heading_rad``."""
    p = np.asarray(points_xy_m, dtype=np.float64) - np.asarray(origin_xy_m, dtype=np.float64)
    c, s = math.cos(heading_rad), math.sin(heading_rad)
    x = p[..., 0] * c + p[..., 1] * s
    y = -p[..., 0] * s + p[..., 1] * c
    return np.stack([x, y], axis=-1)


def site_to_agent_xy(x_m: float, y_m: float, origin_x_m: float, origin_y_m: float, heading_rad: float) -> tuple[float, float]:
    """:func:`site_to_agent` for one point in plain floats (the same arithmetic, for per-point loops)."""
    dx, dy = x_m - origin_x_m, y_m - origin_y_m
    c, s = math.cos(heading_rad), math.sin(heading_rad)
    return dx * c + dy * s, -dx * s + dy * c


def agent_to_site(points_xy_m: npt.ArrayLike, origin_xy_m: npt.ArrayLike, heading_rad: float) -> FloatArray:
    """Inverse of :func:`site_to_agent`: agent-frame points (..., 2) back to the site frame."""
    p = np.asarray(points_xy_m, dtype=np.float64)
    c, s = math.cos(heading_rad), math.sin(heading_rad)
    x = p[..., 0] * c - p[..., 1] * s
    y = p[..., 0] * s + p[..., 1] * c
    return np.stack([x, y], axis=-1) + np.asarray(origin_xy_m, dtype=np.float64)


def box_corners(center_xy_m: npt.ArrayLike, heading_rad: float, length_m: float, width_m: float) -> FloatArray:
    """Corners (4, 2) of a vehicle box centred at ``center_xy_m``, counter-clockwise from front-left."""
    hl, hw = 0.5 * length_m, 0.5 * width_m
    local = np.array([[hl, hw], [-hl, hw], [-hl, -hw], [hl, -hw]], dtype=np.float64)
    return agent_to_site(local, center_xy_m, heading_rad)


def _check_poses(p: FloatArray, pose: FloatArray) -> tuple[int, ...]:
    if pose.ndim != 2 or pose.shape[1] != 3 or p.shape[0] != pose.shape[0] or p.shape[-1] != 2:
        raise ValueError(f"points {p.shape} and poses {pose.shape} do not match (N, ..., 2) / (N, 3)")
    return (1,) * (p.ndim - 2)


def agent_to_site_batch(points_agent_m: npt.ArrayLike, poses: npt.ArrayLike) -> FloatArray:
    """Agent-frame points (N, ..., 2) → site frame (N, ..., 2) for poses (N, 3) = (x_m, y_m, heading_rad)."""
    p = np.asarray(points_agent_m, dtype=np.float64)
    pose = np.asarray(poses, dtype=np.float64)
    extra = _check_poses(p, pose)
    c = np.cos(pose[:, 2]).reshape(-1, *extra)
    s = np.sin(pose[:, 2]).reshape(-1, *extra)
    x = p[..., 0] * c - p[..., 1] * s + pose[:, 0].reshape(-1, *extra)
    y = p[..., 0] * s + p[..., 1] * c + pose[:, 1].reshape(-1, *extra)
    return np.stack([x, y], axis=-1)


def site_to_agent_batch(points_site_m: npt.ArrayLike, poses: npt.ArrayLike) -> FloatArray:
    """Inverse of :func:`agent_to_site_batch`: site-frame points (N, ..., 2) → each pose's agent frame."""
    p = np.asarray(points_site_m, dtype=np.float64)
    pose = np.asarray(poses, dtype=np.float64)
    extra = _check_poses(p, pose)
    c = np.cos(pose[:, 2]).reshape(-1, *extra)
    s = np.sin(pose[:, 2]).reshape(-1, *extra)
    dx = p[..., 0] - pose[:, 0].reshape(-1, *extra)
    dy = p[..., 1] - pose[:, 1].reshape(-1, *extra)
    return np.stack([dx * c + dy * s, -dx * s + dy * c], axis=-1)


def _check_lonlat(lon_deg: float, lat_deg: float, what: str = "origin") -> None:
    if not (math.isfinite(lon_deg) and -180.0 <= lon_deg <= 180.0):
        raise ValueError(f"{what}: longitude {lon_deg!r} is outside [-180, 180] degrees")
    if not (math.isfinite(lat_deg) and -90.0 <= lat_deg <= 90.0):
        raise ValueError(f"{what}: latitude {lat_deg!r} is outside [-90, 90] degrees")


_CONVERGENCE_STEP_DEG = 1e-5


@dataclass(frozen=True)
class SiteProjection:
    """Transverse Mercator projection between WGS84 lon/lat (degrees) and a site frame (metres)."""

    origin_lon_deg: float
    origin_lat_deg: float
    _fwd: Transformer = field(init=False, repr=False, compare=False)
    _inv: Transformer = field(init=False, repr=False, compare=False)

    def __post_init__(self) -> None:
        _check_lonlat(self.origin_lon_deg, self.origin_lat_deg)
        crs = CRS.from_proj4(
            f"+proj=tmerc +lat_0={self.origin_lat_deg!r} +lon_0={self.origin_lon_deg!r} "
            "+k=1 +x_0=0 +y_0=0 +ellps=WGS84 +units=m +no_defs"
        )
        wgs84 = CRS.from_epsg(4326)
        object.__setattr__(self, "_fwd", Transformer.from_crs(wgs84, crs, always_xy=True))
        object.__setattr__(self, "_inv", Transformer.from_crs(crs, wgs84, always_xy=True))

    def to_site(self, lon_deg: npt.ArrayLike, lat_deg: npt.ArrayLike) -> tuple[FloatArray, FloatArray]:
        """lon/lat degrees → site-frame x, y metres (arrays of the same shape)."""
        x, y = self._fwd.transform(np.asarray(lon_deg, dtype=np.float64), np.asarray(lat_deg, dtype=np.float64))
        return np.asarray(x, dtype=np.float64), np.asarray(y, dtype=np.float64)

    def to_wgs84(self, x_m: npt.ArrayLike, y_m: npt.ArrayLike) -> tuple[FloatArray, FloatArray]:
        """site-frame x, y metres → lon/lat degrees."""
        lon, lat = self._inv.transform(np.asarray(x_m, dtype=np.float64), np.asarray(y_m, dtype=np.float64))
        return np.asarray(lon, dtype=np.float64), np.asarray(lat, dtype=np.float64)

    def to_site_with_convergence(self, lon_deg: npt.ArrayLike, lat_deg: npt.ArrayLike
                                 ) -> tuple[FloatArray, FloatArray, FloatArray]:
        """lon/lat degrees → site-frame x, y metres and the grid convergence (rad, CCW) at each point: the angle
        from true east to the site frame's +x, from the projected direction of a 1e-5° step east.

        A heading measured CCW from true east becomes ``heading + convergence`` in the site frame. It is zero on
        the central meridian and below 1e-3 rad within a few km.
        """
        lon = np.asarray(lon_deg, dtype=np.float64)
        x, y = self.to_site(lon, lat_deg)
        x1, y1 = self.to_site(lon + _CONVERGENCE_STEP_DEG, lat_deg)
        return x, y, np.arctan2(y1 - y, x1 - x)

    def grid_convergence_rad(self, lon_deg: float, lat_deg: float) -> float:
        """Angle (rad, CCW) from true east to the site frame's +x at one point (:meth:`to_site_with_convergence`)."""
        return float(self.to_site_with_convergence(lon_deg, lat_deg)[2])
