"""The one rasterizer, shared by training, evaluation and serving.

Image conventions (DESIGN.md §3): an agent-centred RGB ``uint8`` image of ``size_px`` ×
``size_px``; the agent's newest position sits at ``agent_px`` = (column from the left,
row from the bottom) and its heading points **up**. Drivable ground is (255, 255, 255),
non-drivable (0, 0, 0); the target's box K steps back is red (255·b, 0, 0) with brightness
b = max(0, 1 − K·fade_delta), drawn oldest first so the newest box is on top. Channel order
is **RGB**.

Pixel geometry: image coordinates (u right, v down) are continuous, pixel (r, c) covers
u ∈ [c, c+1), v ∈ [r, r+1). Agent frame (x forward, y left, metres) maps to
``u = u0 − y / pixel_size_m`` and ``v = v0 − x / pixel_size_m`` with
``(u0, v0) = (agent_px[0], size_px − agent_px[1])``.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from typing import TYPE_CHECKING

import cv2
import numpy as np
import numpy.typing as npt
from pydantic import BaseModel, ConfigDict, Field, model_validator

if TYPE_CHECKING:
    from service.history import ResampledHistory
    from service.maps import SiteMap


class RasterSpec(BaseModel):
    """Everything that fixes what the model sees. Travels inside the model file."""

    model_config = ConfigDict(frozen=True, extra="forbid")

    name: str = Field(description="Preset name, e.g. 'cpu96' or 'paper'.")
    size_px: int = Field(ge=16, le=4096, description="Image width = height in pixels.")
    pixel_size_m: float = Field(gt=0.0, le=10.0, description="Ground size of one pixel in metres.")
    agent_px: tuple[float, float] = Field(
        description="Agent position in pixels: (column from the left, row from the bottom)."
    )
    history_steps: int = Field(ge=1, le=50, description="k, states on the history grid incl. the newest.")
    history_step_s: float = Field(gt=0.0, le=10.0, description="Spacing of the history grid in seconds.")
    fade_delta: float = Field(ge=0.0, le=1.0, description="Brightness drop per step back (paper δ = 0.1).")

    @model_validator(mode="after")
    def _agent_inside(self) -> "RasterSpec":
        u, h = self.agent_px
        if not (0.0 <= u <= self.size_px and 0.0 <= h <= self.size_px):
            raise ValueError(f"agent_px {self.agent_px!r} is outside a {self.size_px} px image")
        return self

    @property
    def extent_ahead_m(self) -> float:
        """How far ahead of the agent the image reaches, metres."""
        return (self.size_px - self.agent_px[1]) * self.pixel_size_m

    @property
    def origin_uv(self) -> tuple[float, float]:
        """Agent position in image coordinates (u right, v down), pixels."""
        return (self.agent_px[0], self.size_px - self.agent_px[1])

    def raster_from_agent(self) -> npt.NDArray[np.float64]:
        """3x3 homogeneous transform: agent frame (metres) → image (u, v pixels)."""
        u0, v0 = self.origin_uv
        s = 1.0 / self.pixel_size_m
        return np.array([[0.0, -s, u0], [-s, 0.0, v0], [0.0, 0.0, 1.0]], dtype=np.float64)

    def agent_to_pixels(self, points_agent_m: npt.ArrayLike) -> npt.NDArray[np.float64]:
        """Agent-frame points (..., 2) metres → image (u, v) pixels (..., 2)."""
        p = np.asarray(points_agent_m, dtype=np.float64)
        u0, v0 = self.origin_uv
        return np.stack([u0 - p[..., 1] / self.pixel_size_m, v0 - p[..., 0] / self.pixel_size_m], axis=-1)

    def pixels_to_agent(self, uv_px: npt.ArrayLike) -> npt.NDArray[np.float64]:
        """Inverse of :meth:`agent_to_pixels`."""
        q = np.asarray(uv_px, dtype=np.float64)
        u0, v0 = self.origin_uv
        return np.stack([(v0 - q[..., 1]) * self.pixel_size_m, (u0 - q[..., 0]) * self.pixel_size_m], axis=-1)


def _preset(name: str, size_px: int, pixel_size_m: float) -> RasterSpec:
    return RasterSpec(
        name=name,
        size_px=size_px,
        pixel_size_m=pixel_size_m,
        agent_px=(size_px / 2.0, size_px / 4.0),
        history_steps=6,
        history_step_s=0.5,
        fade_delta=0.1,
    )


#: Named presets. ``paper`` is the paper's 1200 px at 0.1 m/px with the agent at (600, 300).
#: The CPU presets see ≥ 65 m ahead at a size this machine can train on.
PRESETS: dict[str, RasterSpec] = {
    "paper": _preset("paper", 1200, 0.1),
    "cpu96": _preset("cpu96", 96, 1.0),
    "cpu128": _preset("cpu128", 128, 0.75),
    "cpu112": _preset("cpu112", 112, 0.875),
}
DEFAULT_PRESET = "cpu96"


def get_preset(name: str) -> RasterSpec:
    """Look up a preset by name; ``ValueError`` names the known ones."""
    try:
        return PRESETS[name]
    except KeyError:
        raise ValueError(f"unknown raster preset {name!r}; known: {sorted(PRESETS)}") from None


# ----------------------------------------------------------------------------- rasterizing

#: Default vehicle box when a client gives none (a wide-body dump truck), metres.
DEFAULT_VEHICLE_SIZE_M = (9.0, 4.0)


def _site_from_raster_affine(spec: RasterSpec, pose: tuple[float, float, float]) -> tuple[float, ...]:
    """(a, b, c, d, e, f): site x = a·u + b·v + c, y = d·u + e·v + f for image point (u, v), agent at ``pose``.

    Closed form of site_from_agent · agent_from_raster (raster (u, v) → agent ((v0 − v)·p, (u0 − u)·p)),
    in plain floats: the per-request cost is a few multiplications, not matrix inverses.
    """
    x0, y0, h = pose
    c, s = math.cos(h), math.sin(h)
    p = spec.pixel_size_m
    u0, v0 = spec.origin_uv
    return (s * p, -c * p, x0 + p * (c * v0 - s * u0), -c * p, -s * p, y0 + p * (s * v0 + c * u0))


def _raster_pose_matrices(
    spec: RasterSpec, pose: tuple[float, float, float]
) -> tuple[npt.NDArray[np.float64], npt.NDArray[np.float64]]:
    """(site_from_raster, raster_from_site) 3x3 for the agent pose (x_m, y_m, heading_rad)."""
    x0, y0, h = pose
    c, s = math.cos(h), math.sin(h)
    p = spec.pixel_size_m
    u0, v0 = spec.origin_uv
    a = _site_from_raster_affine(spec, pose)
    site_from_raster = np.array([a[:3], a[3:], (0.0, 0.0, 1.0)])
    raster_from_site = np.array([
        [s / p, -c / p, u0 - (s * x0 - c * y0) / p],
        [-c / p, -s / p, v0 + (c * x0 + s * y0) / p],
        [0.0, 0.0, 1.0],
    ])
    return site_from_raster, raster_from_site


def rasterize_map(site_map: "SiteMap", pose: tuple[float, float, float], spec: RasterSpec) -> npt.NDArray[np.uint8]:
    """The static layer: (S, S) uint8, 255 where drivable, for an agent at ``pose`` (site frame).

    When ``spec.pixel_size_m`` is at least the site bitmap's pixel size this is a rotated crop
    of the pre-rendered bitmap (``cv2.warpAffine``, bilinear then thresholded at half); for
    finer presets the geometry tiles in the window are drawn directly. Outside the site: 0.
    """
    from service.maps import fill_geometry  # local: maps imports nothing from here, avoid a cycle at import

    size = spec.size_px
    bm = site_map.bitmap
    if spec.pixel_size_m >= bm.pixel_size_m - 1e-9:
        # dst integer index (uc, vc) ↔ image point (uc+.5, vc+.5) → site (x, y) → bitmap continuous
        # (col, row) = ((x − x0)/q, (y_top − y)/q) ↔ source index (col−.5, row−.5); q = bitmap pixel size.
        a, b, c, d, e, f = _site_from_raster_affine(spec, pose)
        q = bm.pixel_size_m
        m = np.array([
            [a / q, b / q, (c + 0.5 * (a + b) - bm.x0_m) / q - 0.5],
            [-d / q, -e / q, (bm.y_top_m - f - 0.5 * (d + e)) / q - 0.5],
        ])
        crop = cv2.warpAffine(
            bm.mask,
            m,
            (size, size),
            flags=cv2.INTER_LINEAR | cv2.WARP_INVERSE_MAP,
            borderMode=cv2.BORDER_CONSTANT,
            borderValue=0,
        )
        cv2.threshold(crop, 127, 255, cv2.THRESH_BINARY, dst=crop)
        return np.asarray(crop, dtype=np.uint8)
    from shapely.geometry import Polygon

    site_from_raster, raster_from_site = _raster_pose_matrices(spec, pose)
    corners = np.array([[0.0, 0.0, 1.0], [size, 0.0, 1.0], [size, size, 1.0], [0.0, size, 1.0]]) @ site_from_raster.T
    window = Polygon(corners[:, :2])
    mask = np.zeros((size, size), dtype=np.uint8)
    for tile in site_map.tiles_in(window):
        fill_geometry(mask, tile, raster_from_site)
    return mask


def draw_history(
    image: npt.NDArray[np.uint8],
    history: "ResampledHistory",
    vehicle_size_m: tuple[float, float],
    spec: RasterSpec,
) -> None:
    """Draw the target's boxes, oldest first, in place on an RGB image (S, S, 3).

    The box K steps back (K = 0 newest) is red (255·b, 0, 0), b = max(0, 1 − K·δ). One
    ``cv2.fillPoly`` call per box, so overlapping boxes never cancel out (even-odd fill).
    """
    from service.geometry import site_to_agent_xy

    length_m, width_m = vehicle_size_m
    x_new, y_new, h_new = history.newest_pose
    hl, hw = 0.5 * length_m, 0.5 * width_m
    corners_m = ((hl, hw), (-hl, hw), (-hl, -hw), (hl, -hw))
    u0, v0 = spec.origin_uv
    p = spec.pixel_size_m
    shift = 8
    scale = float(1 << shift)
    # Plain floats (at most history_steps boxes of 4 corners): cheaper than a dozen numpy calls on (n, 4) arrays.
    boxes = []
    for x, y, heading in zip(history.x.tolist(), history.y.tolist(), history.heading.tolist()):
        cx, cy = site_to_agent_xy(x, y, x_new, y_new, h_new)  # box centre, agent frame
        c, s = math.cos(heading - h_new), math.sin(heading - h_new)
        box = []
        for lx, ly in corners_m:
            ax, ay = cx + c * lx - s * ly, cy + s * lx + c * ly
            box.append((round((u0 - ay / p - 0.5) * scale), round((v0 - ax / p - 0.5) * scale)))
        boxes.append(box)
    pts_all = np.array(boxes, dtype=np.int32).reshape(-1, 4, 1, 2)  # (n, 4, 1, 2) fixed-point pixels
    n = len(boxes)
    for i in range(n):
        b = max(0.0, 1.0 - (n - 1 - i) * spec.fade_delta)  # i = n-1 is the newest box
        cv2.fillPoly(image, [pts_all[i]], color=(int(round(255 * b)), 0, 0), lineType=cv2.LINE_8, shift=shift)


def rasterize(
    site_map: "SiteMap",
    history: "ResampledHistory",
    vehicle_size_m: tuple[float, float],
    spec: RasterSpec,
    out: npt.NDArray[np.uint8] | None = None,
) -> npt.NDArray[np.uint8]:
    """The model input for one agent: (S, S, 3) uint8 RGB, agent-centred, heading up.

    ``history`` is on the model grid (site frame); ``vehicle_size_m`` = (length, width).
    ``out`` (S, S, 3) may be given to write in place (batched form, memmaps).
    """
    length_m, width_m = vehicle_size_m
    if not (length_m > 0 and width_m > 0 and math.isfinite(length_m) and math.isfinite(width_m)):
        raise ValueError(f"vehicle_size_m {vehicle_size_m!r} must be positive finite (length, width)")
    if len(history) > spec.history_steps:
        raise ValueError(f"history has {len(history)} states; the spec draws at most {spec.history_steps}")
    mask = rasterize_map(site_map, history.newest_pose, spec)
    img = out if out is not None else np.empty((spec.size_px, spec.size_px, 3), dtype=np.uint8)
    if img.shape != (spec.size_px, spec.size_px, 3):
        raise ValueError(f"out has shape {img.shape}, expected {(spec.size_px, spec.size_px, 3)}")
    cv2.cvtColor(mask, cv2.COLOR_GRAY2RGB, dst=img)
    draw_history(img, history, vehicle_size_m, spec)
    return img


def rasterize_batch(
    site_map: "SiteMap",
    histories: Sequence["ResampledHistory"],
    vehicle_sizes_m: Sequence[tuple[float, float]],
    spec: RasterSpec,
    out: npt.NDArray[np.uint8] | None = None,
) -> npt.NDArray[np.uint8]:
    """Many agents of one site: (B, S, S, 3) uint8, written into ``out`` when given."""
    if len(histories) != len(vehicle_sizes_m):
        raise ValueError(f"{len(histories)} histories but {len(vehicle_sizes_m)} vehicle sizes")
    b = len(histories)
    arr = out if out is not None else np.empty((b, spec.size_px, spec.size_px, 3), dtype=np.uint8)
    for i, (h, vs) in enumerate(zip(histories, vehicle_sizes_m)):
        rasterize(site_map, h, vs, spec, out=arr[i])
    return arr
