"""The one rasterizer, shared by training, evaluation and serving.

Image conventions (docs/design.md §Frames): an agent-centred RGB ``uint8`` image of ``size_px`` ×
``size_px``; the agent's newest position sits at ``agent_px`` = (column from the left,
row from the bottom) and its heading points **up**. Drivable ground is (255, 255, 255),
non-drivable (0, 0, 0); the target's box K steps back is red (255·b, 0, 0) with brightness
b = max(0, 1 − K·fade_delta), drawn oldest first so the newest box is on top. Channel order
is **RGB**.

Pixel geometry: image coordinates (u right, v down) are continuous, pixel (r, c) covers
u ∈ [c, c+1), v ∈ [r, r+1). Agent frame (x forward, y left, metres) maps to
``u = u0 − y / pixel_size_m`` and ``v = v0 − x / pixel_size_m`` with
``(u0, v0) = (agent_px[0], size_px − agent_px[1])``.

Two versions of the drawing (``RasterSpec.version``, part of the model file):

* **1 — hard pixels.** The map is thresholded at half coverage; a box lights the pixels whose
  centres it covers. A pose change of a millimetre can flip whole edge pixels.
* **2 — sub-pixel.** Every pixel holds the fraction of it that is drivable and each box is
  composited with its fractional coverage, so a pose change of 1 cm or 1 mrad changes the
  image by about that fraction. The map's coverage comes from the site bitmap box-filtered
  to the raster's pixel size (computed once per site and pixel size) and sampled bilinearly;
  a box's coverage of a pixel is the exact overlap of the box with a pixel-sized square
  centred on the pixel and aligned with the box (separable, closed form).

The anchor (``RasterSpec.anchor``, part of the model file too): the image is centred on the newest reported
position, or (presets ``*v3`` to ``*v7``) on the dead-reckoned one (:func:`service.history.anchored`: of the grid
states, ``*v4`` and ``*v5`` of every reported state of the last 8 s, ``*v6`` and ``*v7`` of the last 20 s weighted by age), where
the newest box is drawn as well. Every mode starts there, so the service and the sample builder take the agent
frame's origin from the same function.

The derivation (``RasterSpec.derive_window_s`` / ``derive_min_states`` / ``derive_short_window_s``, part of the model
file): how accel and yaw rate a feed omits are derived (:func:`service.history.resample`): the least-squares slope over
the last 2 s of reported states, at least 2 of them, or (presets ``cpu96v5`` to ``cpu96v7``) at least 3, so a jittered
1 Hz feed never falls back to a two-point difference; ``cpu96v7`` takes the 1-s slope instead where the 2-s one lags
it by more than the history's own noise allows (:func:`service.history._derive_adaptive`).
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from typing import TYPE_CHECKING, Any

import cv2
import numpy as np
import numpy.typing as npt
from pydantic import BaseModel, ConfigDict, Field, model_validator

from service.history import DERIVE_GAMMA, DERIVE_MIN_STATES, DERIVE_WINDOW_S, Anchor, anchored

if TYPE_CHECKING:
    from service.history import ResampledHistory
    from service.maps import Bitmap, SiteMap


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
    version: int = Field(default=1, ge=1, le=2,
                         description="Drawing: 1 = hard pixels (thresholded), 2 = sub-pixel fractional coverage.")
    anchor: Anchor = Field(
        default="newest",
        description="The agent frame's origin (raster centre, start of every mode): 'newest' = the newest reported "
                    "position; 'dead_reckoned' = every history grid position carried forward to the newest time by "
                    "the history's speeds and headings, averaged (service.history.anchored); 'dead_reckoned_8s' = "
                    "the same over every reported state of the last 8 s; 'dead_reckoned_20s_w5s' = over those of the "
                    "last 20 s, a state tau seconds old weighted 1 / (1 + (tau / 5 s)^2). Heading is the newest "
                    "reported either way.")
    derive_window_s: float = Field(
        default=DERIVE_WINDOW_S, gt=0.0, le=10.0,
        description="Accel / yaw rate a feed omits are derived as the least-squares slope of speed / heading over "
                    "the reported states of the last derive_window_s seconds up to each state, s "
                    "(service.history._derive).")
    derive_min_states: int = Field(
        default=DERIVE_MIN_STATES, ge=2, le=20,
        description="The derivation window (derive_window_s) widened back to at least this many reported states "
                    "(a 1 Hz feed's 1-s window holds two).")
    derive_short_window_s: float | None = Field(
        default=None, gt=0.0, le=10.0,
        description="None: every derived state takes the derive_window_s slope. Set: the adaptive derivation, s: "
                    "a state takes the slope over this shorter window (also widened to derive_min_states) where it "
                    "differs from the derive_window_s one by more than derive_gamma x the sum of their standard "
                    "errors, from the history's own noise (service.history._derive_adaptive).")
    derive_gamma: float = Field(
        default=DERIVE_GAMMA, gt=0.0, le=10.0,
        description="The adaptive derivation's confidence factor (derive_short_window_s); unused without it.")

    @model_validator(mode="after")
    def _short_window_shorter(self) -> "RasterSpec":
        if self.derive_short_window_s is not None and not self.derive_short_window_s < self.derive_window_s:
            raise ValueError(f"derive_short_window_s {self.derive_short_window_s!r} must be shorter than "
                             f"derive_window_s {self.derive_window_s!r}")
        return self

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

    def resample_kwargs(self) -> dict[str, Any]:
        """What :func:`service.history.resample` takes from this spec: the history grid, the anchor, the derivation."""
        return {"steps": self.history_steps, "step_s": self.history_step_s, "anchor": self.anchor,
                "derive_window_s": self.derive_window_s, "derive_min_states": self.derive_min_states,
                "derive_short_window_s": self.derive_short_window_s, "derive_gamma": self.derive_gamma}

    @property
    def origin_uv(self) -> tuple[float, float]:
        """Agent position in image coordinates (u right, v down), pixels."""
        return (self.agent_px[0], self.size_px - self.agent_px[1])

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


def _preset(name: str, size_px: int, pixel_size_m: float, version: int = 1, anchor: Anchor = "newest",
            derive_window_s: float = DERIVE_WINDOW_S, derive_min_states: int = DERIVE_MIN_STATES,
            derive_short_window_s: float | None = None) -> RasterSpec:
    return RasterSpec(
        name=name,
        version=version,
        anchor=anchor,
        derive_window_s=derive_window_s,
        derive_min_states=derive_min_states,
        derive_short_window_s=derive_short_window_s,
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
    # version 2 (sub-pixel) of the same windows
    "paperv2": _preset("paperv2", 1200, 0.1, version=2),
    "cpu96v2": _preset("cpu96v2", 96, 1.0, version=2),
    "cpu128v2": _preset("cpu128v2", 128, 0.75, version=2),
    # version 3: version 2 centred on the dead-reckoned newest position (service.history.anchored)
    "paperv3": _preset("paperv3", 1200, 0.1, version=2, anchor="dead_reckoned"),
    "cpu96v3": _preset("cpu96v3", 96, 1.0, version=2, anchor="dead_reckoned"),
    "cpu128v3": _preset("cpu128v3", 128, 0.75, version=2, anchor="dead_reckoned"),
    # version 4: version 2 centred on the dead-reckoned mean of the reported states of the last 8 s
    "cpu96v4": _preset("cpu96v4", 96, 1.0, version=2, anchor="dead_reckoned_8s"),
    # version 5: version 4 with omitted accel / yaw rate derived over 2 s widened to at least 3 reported states (a
    # jittered or gappy 1 Hz feed's 2 s often holds only two: a two-point difference of a noisy course)
    "cpu96v5": _preset("cpu96v5", 96, 1.0, version=2, anchor="dead_reckoned_8s", derive_min_states=3),
    # version 6: version 5 centred on the dead-reckoned mean of the reported states of the last 20 s, weighted by age
    # (origin error −8 % on the 1 Hz fleet feed, −11 % on the training mix: bench/anchor_window.py)
    "cpu96v6": _preset("cpu96v6", 96, 1.0, version=2, anchor="dead_reckoned_20s_w5s", derive_min_states=3),
    # version 7: version 6 with the adaptive derivation: a state's omitted accel / yaw rate is the 1-s slope where
    # the 2-s one lags it by more than their noise allows (a precise feed through a turn's onset), else the 2-s one
    "cpu96v7": _preset("cpu96v7", 96, 1.0, version=2, anchor="dead_reckoned_20s_w5s", derive_min_states=3,
                       derive_short_window_s=1.0),
}
DEFAULT_PRESET = "cpu96v7"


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


def _box_kernel(width_px: float) -> npt.NDArray[np.float32]:
    """1-D weights of a box of ``width_px`` bitmap pixels centred on a pixel centre (fractional end taps)."""
    half = 0.5 * width_px
    n = int(math.ceil(half - 0.5))
    j = np.arange(-n, n + 1, dtype=np.float64)
    w = np.clip(np.minimum(j + 0.5, half) - np.maximum(j - 0.5, -half), 0.0, None)
    return (w / w.sum()).astype(np.float32).reshape(1, -1)


def coverage_bitmap(bitmap: "Bitmap", pixel_size_m: float) -> npt.NDArray[np.uint8]:
    """The site bitmap box-filtered to ``pixel_size_m`` squares: each bitmap pixel holds the drivable share
    (0–255) of a ``pixel_size_m`` square centred on it. Computed once per (bitmap, pixel size) and kept."""
    key = round(pixel_size_m / bitmap.pixel_size_m, 6)
    cached = bitmap.coverage.get(key)
    if cached is not None:
        return cached
    k = _box_kernel(key)
    out = np.asarray(cv2.sepFilter2D(bitmap.mask, cv2.CV_8U, k, k, borderType=cv2.BORDER_CONSTANT), dtype=np.uint8)
    bitmap.coverage[key] = out
    return out


def prepare_site(site_map: "SiteMap", spec: RasterSpec) -> None:
    """Compute what rasterizing ``site_map`` with ``spec`` will need (the v2 coverage bitmap), so the first
    request does not pay for it. Idempotent."""
    if spec.version >= 2 and spec.pixel_size_m >= site_map.bitmap.pixel_size_m - 1e-9:
        coverage_bitmap(site_map.bitmap, spec.pixel_size_m)


#: Supersampling factor of the v2 map layer when the raster is finer than the site bitmap (drawn from geometry).
SUPERSAMPLE = 4


def rasterize_map(site_map: "SiteMap", pose: tuple[float, float, float], spec: RasterSpec) -> npt.NDArray[np.uint8]:
    """The static layer: (S, S) uint8, 255 where drivable, for an agent at ``pose`` (site frame).

    When ``spec.pixel_size_m`` is at least the site bitmap's pixel size this is a rotated crop
    of the pre-rendered bitmap (``cv2.warpAffine``, bilinear; version 1 thresholds it at half, version 2
    samples the bitmap's coverage at the raster's pixel size); for finer presets the geometry tiles in
    the window are drawn directly (version 2 at ``SUPERSAMPLE``× and area-averaged). Outside the site: 0.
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
        src = bm.mask if spec.version == 1 else coverage_bitmap(bm, spec.pixel_size_m)
        crop = cv2.warpAffine(
            src,
            m,
            (size, size),
            flags=cv2.INTER_LINEAR | cv2.WARP_INVERSE_MAP,
            borderMode=cv2.BORDER_CONSTANT,
            borderValue=0,
        )
        if spec.version == 1:
            cv2.threshold(crop, 127, 255, cv2.THRESH_BINARY, dst=crop)
        return np.asarray(crop, dtype=np.uint8)
    from shapely.geometry import Polygon

    site_from_raster, raster_from_site = _raster_pose_matrices(spec, pose)
    corners = np.array([[0.0, 0.0, 1.0], [size, 0.0, 1.0], [size, size, 1.0], [0.0, size, 1.0]]) @ site_from_raster.T
    window = Polygon(corners[:, :2])
    k = 1 if spec.version == 1 else SUPERSAMPLE
    draw = raster_from_site if k == 1 else np.diag([float(k), float(k), 1.0]) @ raster_from_site
    mask = np.zeros((size * k, size * k), dtype=np.uint8)
    for tile in site_map.tiles_in(window):
        fill_geometry(mask, tile, draw)
    if k > 1:
        mask = np.asarray(cv2.resize(mask, (size, size), interpolation=cv2.INTER_AREA), dtype=np.uint8)
    return mask


#: A history box in image coordinates: (u_centre, v_centre, cos, sin, half_length_px, half_width_px).
Box = tuple[float, float, float, float, float, float]


def _history_boxes(
    history: "ResampledHistory", vehicle_size_m: tuple[float, float], spec: RasterSpec
) -> list[Box]:
    """Per state, oldest first: (u_centre, v_centre, cos, sin, half_length_px, half_width_px) in image coordinates.

    The box's length axis in the image is (−sin, −cos)·(cos, sin) rotated: see :func:`draw_history`.
    """
    from service.geometry import site_to_agent_xy

    length_m, width_m = vehicle_size_m
    x_new, y_new, h_new = history.newest_pose
    u0, v0 = spec.origin_uv
    p = spec.pixel_size_m
    out = []
    for x, y, heading in zip(history.x.tolist(), history.y.tolist(), history.heading.tolist()):
        cx, cy = site_to_agent_xy(x, y, x_new, y_new, h_new)  # box centre, agent frame
        dh = heading - h_new
        out.append((u0 - cy / p, v0 - cx / p, math.cos(dh), math.sin(dh), 0.5 * length_m / p, 0.5 * width_m / p))
    return out


def _draw_history_hard(image: npt.NDArray[np.uint8], boxes: list[Box], spec: RasterSpec) -> None:
    shift = 8
    scale = float(1 << shift)
    pts = []
    for uc, vc, c, s, hl, hw in boxes:
        box = []
        for lx, ly in ((hl, hw), (-hl, hw), (-hl, -hw), (hl, -hw)):
            # agent frame offset (c·lx − s·ly, s·lx + c·ly) px → image (u, v) = (−y, −x)
            du, dv = -(s * lx + c * ly), -(c * lx - s * ly)
            box.append((round((uc + du - 0.5) * scale), round((vc + dv - 0.5) * scale)))
        pts.append(box)
    pts_all = np.array(pts, dtype=np.int32).reshape(-1, 4, 1, 2)  # (n, 4, 1, 2) fixed-point pixels
    n = len(pts)
    for i in range(n):
        b = max(0.0, 1.0 - (n - 1 - i) * spec.fade_delta)  # i = n-1 is the newest box
        cv2.fillPoly(image, [pts_all[i]], color=(int(round(255 * b)), 0, 0), lineType=cv2.LINE_8, shift=shift)


def _overlap_1d(centre: npt.NDArray[np.float32], half: npt.NDArray[np.float32]) -> npt.NDArray[np.float32]:
    """Length of [centre − ½, centre + ½] ∩ [−half, half] (pixel-sized square against a box side)."""
    a = np.minimum(centre + 0.5, half)
    a -= np.maximum(centre - 0.5, -half)
    return np.clip(a, 0.0, 1.0, out=a)


def _draw_history_subpixel(image: npt.NDArray[np.uint8], boxes: list[Box], spec: RasterSpec) -> None:
    """One agent's boxes: :func:`_draw_histories_subpixel` with a batch of one."""
    _draw_histories_subpixel(image[None], [boxes], spec)


#: Agents drawn together by :func:`_draw_histories_subpixel`, those of like footprints: each pass covers the union
#: of its agents' patches, so larger groups pay for pixels their smaller members do not cover (measured on the
#: benchmark's recorded fleet, 32 agents: per agent 0.147 ms drawn one by one, 0.080 ms by 4, 0.086 by 8, 0.178 by 16).
BOX_CHUNK_AGENTS = 4


def _draw_histories_subpixel(images: npt.NDArray[np.uint8], boxes: Sequence[list[Box]], spec: RasterSpec) -> None:
    """Every agent's boxes at once over the patch they all cover (agent-centred, so the patches nearly coincide):
    α (B, n, h, w) by the closed form, then the over-compositing oldest → newest in product form:
    colour = Σᵢ αᵢ·cᵢ·Πⱼ₍ⱼ>ᵢ₎(1 − αⱼ) + below·Πⱼ(1 − αⱼ).

    An agent with fewer than n boxes is padded at the old end with empty ones (α = 0, so factors of exactly 1 and
    terms of exactly 0): each image comes out bit for bit as if drawn alone. The numpy calls are most of one agent's
    cost, so a pass over a few agents costs little more than one.
    """
    # agents of like footprints together (each pass covers the union of its agents' patches): by the extent of
    # their boxes along the image's rows and columns
    def extent(k: int) -> tuple[float, float]:
        bx = boxes[k]
        if not bx:
            return (0.0, 0.0)
        vs = [b[1] for b in bx]
        us = [b[0] for b in bx]
        return (max(vs) - min(vs), max(us) - min(us))
    order = sorted(range(len(boxes)), key=extent) if len(boxes) > BOX_CHUNK_AGENTS else list(range(len(boxes)))
    for lo in range(0, len(order), BOX_CHUNK_AGENTS):
        _draw_chunk_subpixel(images, [k for k in order[lo:lo + BOX_CHUNK_AGENTS] if boxes[k]], boxes, spec)


def _draw_chunk_subpixel(images: npt.NDArray[np.uint8], drawn: list[int], boxes: Sequence[list[Box]],
                         spec: RasterSpec) -> None:
    """The boxes of the agents ``drawn`` (indices into ``images`` and ``boxes``, each with at least one box)."""
    if not drawn:
        return
    size = spec.size_px
    lengths = [len(boxes[k]) for k in drawn]
    n = max(lengths)
    if min(lengths) == n:  # the usual case: every agent has the whole history
        b = np.array([boxes[k] for k in drawn], dtype=np.float32)  # (B, n, 6): uc, vc, cos, sin, half sizes (px)
    else:
        b = np.zeros((len(drawn), n, 6), dtype=np.float32)
        for row, k in enumerate(drawn):
            bx = boxes[k]
            b[row, n - len(bx):] = bx
            b[row, :n - len(bx), :2] = bx[0][:2]  # empty boxes where the oldest is: they widen no patch
    reach = np.abs(b[..., 4]) + np.abs(b[..., 5]) + 1.5  # the box's footprint radius with the filter's reach
    c0 = max(0, int(math.floor(float((b[..., 0] - reach).min()))))
    r0 = max(0, int(math.floor(float((b[..., 1] - reach).min()))))
    c1 = min(size, int(math.ceil(float((b[..., 0] + reach).max()))))
    r1 = min(size, int(math.ceil(float((b[..., 1] + reach).max()))))
    if c1 <= c0 or r1 <= r0:
        return
    m = len(drawn)
    col = lambda k: b[..., k].reshape(m, n, 1, 1)  # noqa: E731
    du = (np.arange(c0, c1, dtype=np.float32) + 0.5)[None, None, None, :] - col(0)  # (B, n, 1, w)
    dv = (np.arange(r0, r1, dtype=np.float32) + 0.5)[None, None, :, None] - col(1)  # (B, n, h, 1)
    c, sn = col(2), col(3)
    # image offset (du, dv) = (−y, −x) in agent pixels; box axes: along = x·c + y·s, across = −x·s + y·c;
    # both axes at once: (2, B, n, h, w) against half sizes (2, B, n, 1, 1)
    axes = np.stack(np.broadcast_arrays(-(dv * c) - du * sn, dv * sn - du * c))
    ov = _overlap_1d(axes, b[..., 4:6].transpose(2, 0, 1).reshape(2, m, n, 1, 1))
    alpha = ov[0] * ov[1]  # (B, n, h, w)
    keep = 1.0 - alpha
    after = np.empty_like(alpha)  # after[:, i] = Π over newer boxes j > i of (1 − αⱼ), newest factor first
    after[:, n - 1] = 1.0
    for i in range(n - 2, -1, -1):  # a loop of n − 1 products: cumprod over the reversed axis is slower
        np.multiply(after[:, i + 1], keep[:, i + 1], out=after[:, i])
    brightness = np.maximum(0.0, 1.0 - (n - 1 - np.arange(n, dtype=np.float32)) * spec.fade_delta).reshape(1, n, 1, 1)
    red = (alpha * after * (255.0 * brightness)).sum(axis=1)  # (B, h, w)
    through = after[:, 0] * keep[:, 0]  # Π over all boxes of (1 − α)
    patch = images[drawn, r0:r1, c0:c1].astype(np.float32)
    patch *= through[..., None]
    patch[..., 0] += red
    images[drawn, r0:r1, c0:c1] = np.rint(patch).astype(np.uint8)


def draw_history(
    image: npt.NDArray[np.uint8],
    history: "ResampledHistory",
    vehicle_size_m: tuple[float, float],
    spec: RasterSpec,
) -> None:
    """Draw the target's boxes, oldest first, in place on an RGB image (S, S, 3).

    The box K steps back (K = 0 newest) is red (255·b, 0, 0), b = max(0, 1 − K·δ). Version 1: one
    ``cv2.fillPoly`` call per box, so overlapping boxes never cancel out (even-odd fill). Version 2: each box
    is composited over what is below with its fractional coverage α: colour ← α·box + (1 − α)·below.
    """
    boxes = _history_boxes(anchored(history, spec.anchor), vehicle_size_m, spec)
    if spec.version == 1:
        _draw_history_hard(image, boxes, spec)
    else:
        _draw_history_subpixel(image, boxes, spec)


def _map_layer(
    site_map: "SiteMap",
    history: "ResampledHistory",
    vehicle_size_m: tuple[float, float],
    spec: RasterSpec,
    img: npt.NDArray[np.uint8],
) -> "ResampledHistory":
    """Check one agent's inputs, write its map layer into ``img`` (S, S, 3) and return its anchored history."""
    length_m, width_m = vehicle_size_m
    if not (length_m > 0 and width_m > 0 and math.isfinite(length_m) and math.isfinite(width_m)):
        raise ValueError(f"vehicle_size_m {vehicle_size_m!r} must be positive finite (length, width)")
    if len(history) > spec.history_steps:
        raise ValueError(f"history has {len(history)} states; the spec draws at most {spec.history_steps}")
    if img.shape != (spec.size_px, spec.size_px, 3):
        raise ValueError(f"out has shape {img.shape}, expected {(spec.size_px, spec.size_px, 3)}")
    history = anchored(history, spec.anchor)
    cv2.cvtColor(rasterize_map(site_map, history.newest_pose, spec), cv2.COLOR_GRAY2RGB, dst=img)
    return history


def rasterize(
    site_map: "SiteMap",
    history: "ResampledHistory",
    vehicle_size_m: tuple[float, float],
    spec: RasterSpec,
    out: npt.NDArray[np.uint8] | None = None,
) -> npt.NDArray[np.uint8]:
    """The model input for one agent: (S, S, 3) uint8 RGB, agent-centred, heading up.

    ``history`` is on the model grid (site frame), as reported or already :func:`service.history.anchored` to
    ``spec.anchor`` (the raster is centred there either way); ``vehicle_size_m`` = (length, width).
    ``out`` (S, S, 3) may be given to write in place (batched form, memmaps).
    """
    img = out if out is not None else np.empty((spec.size_px, spec.size_px, 3), dtype=np.uint8)
    draw_history(img, _map_layer(site_map, history, vehicle_size_m, spec, img), vehicle_size_m, spec)
    return img


def rasterize_batch(
    site_map: "SiteMap",
    histories: Sequence["ResampledHistory"],
    vehicle_sizes_m: Sequence[tuple[float, float]],
    spec: RasterSpec,
    out: npt.NDArray[np.uint8] | None = None,
) -> npt.NDArray[np.uint8]:
    """Many agents of one site: (B, S, S, 3) uint8, written into ``out`` when given; each image equals
    :func:`rasterize`'s bit for bit (version 2 draws every agent's boxes in one pass)."""
    if len(histories) != len(vehicle_sizes_m):
        raise ValueError(f"{len(histories)} histories but {len(vehicle_sizes_m)} vehicle sizes")
    b = len(histories)
    arr = out if out is not None else np.empty((b, spec.size_px, spec.size_px, 3), dtype=np.uint8)
    boxes = []
    for i, (h, vs) in enumerate(zip(histories, vehicle_sizes_m)):
        anchored_h = _map_layer(site_map, h, vs, spec, arr[i])
        if spec.version == 1:
            draw_history(arr[i], anchored_h, vs, spec)
        else:
            boxes.append(_history_boxes(anchored_h, vs, spec))
    if spec.version != 1:
        _draw_histories_subpixel(arr, boxes, spec)
    return arr
