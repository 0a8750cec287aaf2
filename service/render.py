"""PNG renders of rasters, predictions and whole sites (what an engineer opens to look).

CLI::

    python -m service.render --map maps/demo-pit.geojson --x -150 --y 0 --heading 0 --speed 8 --out raster.png
    python -m service.render --map maps/demo-pit.geojson --history agent.json --out raster.png
    python -m service.render --map maps/demo-pit.geojson --site-png site.png [--x … --y … --heading …]

``agent.json`` is one agent of the ``POST /predict`` body (``{"history": [{t, x, y, heading, speed}, …],
"length_m": …, "width_m": …}``) in the site frame. Without ``--history`` a straight history
at constant ``--speed`` ending at (x, y, heading) is synthesised.
"""

from __future__ import annotations

import argparse
import json
import math
import sys
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np
import numpy.typing as npt

from service.history import ResampledHistory, resample, resample_states
from service.maps import SiteMap, load_site_map
from service.raster import DEFAULT_PRESET, DEFAULT_VEHICLE_SIZE_M, RasterSpec, get_preset, rasterize


def encode_png(image_rgb: npt.NDArray[np.uint8]) -> bytes:
    """RGB (H, W, 3) or grey (H, W) uint8 → PNG bytes."""
    img = image_rgb[..., ::-1] if image_rgb.ndim == 3 else image_rgb
    ok, buf = cv2.imencode(".png", np.ascontiguousarray(img))
    if not ok:
        raise ValueError("PNG encoding failed")
    return bytes(buf.tobytes())


#: Mode colours by rank (RGB): 0 = likeliest. Distinct hues, readable on white and on the washed-out raster.
RANK_COLOURS: tuple[tuple[int, int, int], ...] = (
    (20, 60, 200), (230, 120, 0), (0, 150, 60), (150, 40, 170), (140, 90, 40), (0, 160, 190), (200, 40, 80),
)
NON_DRIVABLE_MARK = (220, 0, 0)
LEGEND_WIDTH_PX = 240


def rank_colour(rank: int) -> tuple[int, int, int]:
    return RANK_COLOURS[rank % len(RANK_COLOURS)]


def _dashed(img: npt.NDArray[np.uint8], pts: npt.NDArray[np.int32], colour: tuple[int, int, int], width: int) -> None:
    for a, b in zip(pts[:-1:2], pts[1::2]):
        cv2.line(img, (int(a[0]), int(a[1])), (int(b[0]), int(b[1])), colour, width, cv2.LINE_AA)


class _Labels:
    """Places text boxes without overlap: each label tries spots around its anchor until one is free."""

    OFFSETS = ((6, -6), (6, 14), (-46, -6), (-46, 14), (6, -22), (6, 30), (-46, -22), (-46, 30), (6, 46), (6, -38))

    def __init__(self, shape: tuple[int, int]) -> None:
        self.h, self.w = shape
        self.boxes: list[tuple[int, int, int, int]] = []

    def place(self, img: npt.NDArray[np.uint8], text: str, anchor: tuple[int, int],
              colour: tuple[int, int, int]) -> None:
        (tw, th), _ = cv2.getTextSize(text, cv2.FONT_HERSHEY_SIMPLEX, 0.4, 1)
        cands = [(anchor[0] + dx, anchor[1] + dy) for dx, dy in self.OFFSETS]
        cands += [(anchor[0] + 6, anchor[1] + 16 * k) for k in range(3, 30)]  # further down, as a last resort
        for x, y in cands:
            x = min(max(x, 1), self.w - tw - 2)
            y = min(max(y, th + 1), self.h - 2)
            box = (x - 1, y - th - 1, x + tw + 1, y + 3)
            if all(box[2] < b[0] or box[0] > b[2] or box[3] < b[1] or box[1] > b[3] for b in self.boxes):
                self.boxes.append(box)
                cv2.rectangle(img, box[:2], box[2:], (255, 255, 255), -1)
                cv2.putText(img, text, (x, y), cv2.FONT_HERSHEY_SIMPLEX, 0.4, colour, 1, cv2.LINE_AA)
                return


_BAR_LENGTHS_M = (1000.0, 500.0, 200.0, 100.0, 50.0, 20.0, 10.0, 5.0, 2.0, 1.0, 0.5, 0.2, 0.1)


def _scale_bar(panel: npt.NDArray[np.uint8], y: int, px_per_m: float) -> None:
    """A scale bar at height ``y`` of a legend panel: the longest round length that fits, labelled in metres."""
    room = panel.shape[1] - 70
    bar_m = next((b for b in _BAR_LENGTHS_M if b * px_per_m <= room), _BAR_LENGTHS_M[-1])
    bar = max(1, int(round(bar_m * px_per_m)))
    cv2.line(panel, (8, y), (8 + bar, y), (0, 0, 0), 2)
    for x in (8, 8 + bar):
        cv2.line(panel, (x, y - 4), (x, y + 4), (0, 0, 0), 1)
    cv2.putText(panel, f"{bar_m:g} m", (14 + bar, y + 4), cv2.FONT_HERSHEY_SIMPLEX, 0.4, (0, 0, 0), 1, cv2.LINE_AA)


def _legend(img_h: int, spec: RasterSpec, scale: int, ranks: list[tuple[int, float, bool]],
            info: dict[str, str] | None) -> npt.NDArray[np.uint8]:
    """The panel to the right of a render: who, where, which model, when, a scale bar and the modes' key."""
    panel = np.full((img_h, LEGEND_WIDTH_PX, 3), 255, dtype=np.uint8)
    y = 20
    font = cv2.FONT_HERSHEY_SIMPLEX
    for key in ("agent_id", "site", "model", "t"):
        if info and info.get(key):
            cv2.putText(panel, f"{key}: {info[key]}"[:38], (8, y), font, 0.4, (0, 0, 0), 1, cv2.LINE_AA)
            y += 16
    y += 6
    for rank, p, ok in ranks:
        c = rank_colour(rank)
        cv2.line(panel, (8, y - 4), (40, y - 4), c, max(1, int(round(1 + 5 * p))), cv2.LINE_AA)
        label = f"mode {rank}  p={p:.2f}" + ("" if ok else "  non-drivable")
        cv2.putText(panel, label, (48, y), font, 0.4, NON_DRIVABLE_MARK if not ok else (0, 0, 0), 1, cv2.LINE_AA)
        y += 16
    y += 10
    _scale_bar(panel, y, scale / spec.pixel_size_m)
    y += 20
    cv2.putText(panel, "line width ~ probability", (8, y), font, 0.35, (90, 90, 90), 1, cv2.LINE_AA)
    cv2.putText(panel, "dashed + X: leaves drivable ground", (8, y + 14), font, 0.35, (90, 90, 90), 1, cv2.LINE_AA)
    return panel


def draw_modes(
    raster_rgb: npt.NDArray[np.uint8],
    spec: RasterSpec,
    modes_agent_m: npt.NDArray[np.float64],
    probabilities: Sequence[float],
    drivable: Sequence[bool] | None = None,
    ground_truth_agent_m: npt.NDArray[np.float64] | None = None,
    scale: int = 4,
    legend: dict[str, str] | None = None,
) -> npt.NDArray[np.uint8]:
    """Upscale the raster ``scale``× and draw modes (M, H, 2, agent frame m); returns a new RGB image.

    Each mode has its rank's colour (:data:`RANK_COLOURS`, rank 0 = likeliest) and a line width growing with its
    probability; a non-drivable mode is dashed with a red X at its end. Labels ("#rank p") are placed so they do not
    overlap. Ground truth in green. With ``legend`` (``agent_id``, ``site``, ``model``, ``t``) a panel on the right
    names them and holds a scale bar and the modes' key.
    """
    size = raster_rgb.shape[0] * scale
    big = cv2.resize(raster_rgb, (size, size), interpolation=cv2.INTER_NEAREST)
    img: npt.NDArray[np.uint8] = np.asarray(0.55 * big + 0.45 * 255, dtype=np.uint8)  # washed out: lines stand out

    def to_px(pts: npt.NDArray[np.float64]) -> npt.NDArray[np.int32]:
        origin = np.zeros((1, 2))
        uv = spec.agent_to_pixels(np.concatenate([origin, pts], axis=0)) * scale
        return np.round(uv).astype(np.int32)

    if ground_truth_agent_m is not None:
        cv2.polylines(img, [to_px(ground_truth_agent_m)], False, (0, 170, 0), 2, cv2.LINE_AA)
    probs = np.asarray(probabilities, dtype=np.float64)
    by_rank = [int(m) for m in np.argsort(-probs, kind="stable")]
    pmax = max(1e-9, float(probs.max()))
    labels = _Labels((size, size))
    for rank in reversed(range(len(by_rank))):  # the likeliest last, on top
        m = by_rank[rank]
        p = float(probs[m])
        pts = to_px(np.asarray(modes_agent_m[m]))
        ok = True if drivable is None else bool(drivable[m])
        colour = rank_colour(rank)
        width = max(1, int(round(1 + 4 * p / pmax)))
        if ok:
            cv2.polylines(img, [pts], False, colour, width, cv2.LINE_AA)
        else:
            _dashed(img, pts, colour, width)
            e = pts[-1]
            cv2.drawMarker(img, (int(e[0]), int(e[1])), NON_DRIVABLE_MARK, cv2.MARKER_TILTED_CROSS, 12, 2)
    for rank, m in enumerate(by_rank):  # labels after every line, likeliest first (it gets the best spot)
        e = to_px(np.asarray(modes_agent_m[m]))[-1]
        labels.place(img, f"#{rank} {float(probs[m]):.2f}", (int(e[0]), int(e[1])), rank_colour(rank))
    if legend is None:
        return img
    ranks = [(rank, float(probs[m]), True if drivable is None else bool(drivable[m])) for rank, m in enumerate(by_rank)]
    return np.concatenate([img, _legend(size, spec, scale, ranks, legend)], axis=1)


def render_site(
    site_map: SiteMap,
    max_px: int = 1600,
    window: tuple[tuple[float, float, float], RasterSpec] | None = None,
) -> npt.NDArray[np.uint8]:
    """The whole site north-up (RGB), drivable white; optionally a raster window outlined in red."""
    mask = site_map.bitmap.mask
    h, w = mask.shape
    f = min(1.0, max_px / max(h, w))
    small = cv2.resize(mask, (max(1, int(w * f)), max(1, int(h * f))), interpolation=cv2.INTER_AREA)
    img = cv2.cvtColor(small, cv2.COLOR_GRAY2RGB)
    if window is not None:
        from service.raster import _raster_pose_matrices

        pose, spec = window
        site_from_raster, _ = _raster_pose_matrices(spec, pose)
        s = spec.size_px
        corners = np.array([[0, 0, 1], [s, 0, 1], [s, s, 1], [0, s, 1]], dtype=np.float64) @ site_from_raster.T
        px = corners @ site_map.bitmap.site_to_pixel().T
        pts = np.round(px[:, :2] * f).astype(np.int32).reshape(-1, 1, 2)
        cv2.polylines(img, [pts], True, (255, 0, 0), 2, cv2.LINE_AA)
        ax, ay, ah = pose
        a = (np.array([ax, ay, 1.0]) @ site_map.bitmap.site_to_pixel().T)[:2] * f
        tip = a + 25 * np.array([math.cos(ah), -math.sin(ah)])
        cv2.arrowedLine(img, tuple(int(v) for v in a), tuple(int(v) for v in tip), (255, 0, 0), 2, cv2.LINE_AA)
    return np.asarray(img, dtype=np.uint8)


def _synth_history(x: float, y: float, heading: float, speed: float, spec: RasterSpec) -> ResampledHistory:
    n = spec.history_steps
    back = spec.history_step_s * np.arange(n - 1, -1, -1)
    t = -back
    xs = x - speed * back * math.cos(heading)
    ys = y - speed * back * math.sin(heading)
    return resample(t, xs, ys, np.full(n, heading), np.full(n, speed), **spec.resample_kwargs())


def main(argv: Sequence[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="python -m service.render", description="Render an agent's raster to PNG.")
    ap.add_argument("--map", required=True, help="site map .geojson")
    ap.add_argument("--preset", default=DEFAULT_PRESET, help="raster preset (default %(default)s)")
    ap.add_argument("--history", help="JSON file: one agent of the POST /predict body (site frame)")
    ap.add_argument("--x", type=float, help="newest x, site frame, metres")
    ap.add_argument("--y", type=float, help="newest y, site frame, metres")
    ap.add_argument("--heading", type=float, default=0.0, help="radians CCW from east")
    ap.add_argument("--speed", type=float, default=8.0, help="m/s, for a synthesised straight history")
    ap.add_argument("--length-m", type=float, default=DEFAULT_VEHICLE_SIZE_M[0])
    ap.add_argument("--width-m", type=float, default=DEFAULT_VEHICLE_SIZE_M[1])
    ap.add_argument("--scale", type=int, default=4, help="upscale factor of the raster PNG")
    ap.add_argument("--out", help="raster PNG to write")
    ap.add_argument("--site-png", help="also write the whole site with the raster window outlined")
    args = ap.parse_args(argv)
    try:
        site = load_site_map(args.map)
        spec = get_preset(args.preset)
        length, width = args.length_m, args.width_m
        if args.history:
            agent = json.loads(Path(args.history).read_text())
            hist = resample_states(agent["history"], **spec.resample_kwargs())
            length = float(agent.get("length_m", length))
            width = float(agent.get("width_m", width))
        elif args.x is not None and args.y is not None:
            hist = _synth_history(args.x, args.y, args.heading, args.speed, spec)
        elif args.site_png and not args.out:
            hist = None
        else:
            ap.error("give --history FILE or --x and --y (or only --site-png)")
        if args.out and hist is not None:
            img = rasterize(site, hist, (length, width), spec)
            if args.scale > 1:
                img = np.asarray(cv2.resize(img, (img.shape[1] * args.scale,) * 2, interpolation=cv2.INTER_NEAREST), dtype=np.uint8)
            Path(args.out).write_bytes(encode_png(img))
            print(f"wrote {args.out} ({spec.name}: {spec.size_px} px at {spec.pixel_size_m} m/px)")
        if args.site_png:
            window = (hist.newest_pose, spec) if hist is not None else None
            Path(args.site_png).write_bytes(encode_png(render_site(site, window=window)))
            print(f"wrote {args.site_png}")
    except (ValueError, OSError, KeyError) as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2
    return 0


if __name__ == "__main__":
    raise SystemExit(main())


def site_to_window(center_xy: tuple[float, float], size_m: float, size_px: int) -> npt.NDArray[np.float64]:
    """3x3: site frame (m) → pixels of a north-up ``size_px`` square window of ``size_m`` centred on ``center_xy``."""
    s = size_px / size_m
    cx, cy = center_xy
    return np.array([[s, 0.0, size_px / 2 - s * cx], [0.0, -s, size_px / 2 + s * cy], [0.0, 0.0, 1.0]])


@dataclass
class WindowVehicle:
    agent_id: str
    pose: tuple[float, float, float]  # site frame x_m, y_m, heading_rad
    size_m: tuple[float, float]  # length, width
    paths: npt.NDArray[np.float64]  # (M, H, 2) site frame, by rank
    probabilities: list[float]  # by rank
    drivable: list[bool]  # by rank


@dataclass
class WindowConflict:
    agent_ids: tuple[str, str]
    probability: float
    a_xy: tuple[float, float]
    b_xy: tuple[float, float]


def draw_site_window(site_map: SiteMap, center_xy: tuple[float, float], size_m: float, size_px: int,
                     vehicles: list[WindowVehicle], conflicts: list[WindowConflict],
                     legend: dict[str, str]) -> npt.NDArray[np.uint8]:
    """A dispatcher's view: a north-up square of the site (drivable white), every vehicle's footprint and id, its
    modes in rank colours (width by probability, dashed when non-drivable), each conflict as a red ring between the
    two vehicles with its probability, and a legend panel (site, model, time, counts, the likeliest conflicts, a
    scale bar)."""
    w2p = site_to_window(center_xy, size_m, size_px)
    m = w2p @ np.linalg.inv(site_map.bitmap.site_to_pixel())  # bitmap px → window px
    ground = cv2.warpAffine(site_map.bitmap.mask, m[:2], (size_px, size_px), flags=cv2.INTER_AREA,
                            borderValue=0)
    img = np.asarray(cv2.cvtColor(ground, cv2.COLOR_GRAY2RGB) * 0.35 + 0.65 * 255, dtype=np.uint8)
    img[ground < 128] = (150, 150, 150)

    def px(xy: npt.NDArray[np.float64]) -> npt.NDArray[np.int32]:
        pts = np.concatenate([xy.reshape(-1, 2), np.ones((xy.reshape(-1, 2).shape[0], 1))], axis=1) @ w2p.T
        return np.round(pts[:, :2]).astype(np.int32)

    labels = _Labels((size_px, size_px))
    for v in vehicles:
        paths = np.asarray(v.paths, dtype=np.float64)
        probs = np.asarray(v.probabilities, dtype=np.float64)
        drv = v.drivable
        x, y, h = v.pose
        pmax = max(1e-9, float(probs.max())) if len(probs) else 1.0
        for rank in reversed(range(len(paths))):
            pts = px(np.concatenate([[[x, y]], paths[rank]], axis=0))
            width = max(1, int(round(1 + 3 * probs[rank] / pmax)))
            (cv2.polylines(img, [pts], False, rank_colour(rank), width, cv2.LINE_AA) if drv[rank]
             else _dashed(img, pts, rank_colour(rank), width))
        length, wid = v.size_m
        c, s = math.cos(h), math.sin(h)
        corners = np.array([[x + c * length / 2 - s * wid / 2, y + s * length / 2 + c * wid / 2],
                            [x - c * length / 2 - s * wid / 2, y - s * length / 2 + c * wid / 2],
                            [x - c * length / 2 + s * wid / 2, y - s * length / 2 - c * wid / 2],
                            [x + c * length / 2 + s * wid / 2, y + s * length / 2 - c * wid / 2]])
        cv2.fillPoly(img, [px(corners)], (40, 40, 40), cv2.LINE_AA)
    for cf in conflicts:
        a, b = px(np.array([cf.a_xy, cf.b_xy], dtype=np.float64))
        mid = ((a + b) // 2).astype(int)
        radius = max(8, int(np.hypot(*(a - b)) / 2) + 6)
        cv2.line(img, (int(a[0]), int(a[1])), (int(b[0]), int(b[1])), NON_DRIVABLE_MARK, 1, cv2.LINE_AA)
        cv2.circle(img, (int(mid[0]), int(mid[1])), radius, NON_DRIVABLE_MARK, 2, cv2.LINE_AA)
    for v in vehicles:
        anchor = px(np.array(v.pose[:2]))[0]
        labels.place(img, v.agent_id[:16], (int(anchor[0]), int(anchor[1])), (0, 0, 0))
    for cf in conflicts:
        a, b = px(np.array([cf.a_xy, cf.b_xy], dtype=np.float64))
        mid = (a + b) // 2
        labels.place(img, f"p={cf.probability:.2f}", (int(mid[0]), int(mid[1])), NON_DRIVABLE_MARK)
    panel = np.full((size_px, LEGEND_WIDTH_PX + 40, 3), 255, dtype=np.uint8)
    font = cv2.FONT_HERSHEY_SIMPLEX
    y_txt = 20
    for key in ("site", "model", "t", "vehicles", "conflicts"):
        if legend.get(key):
            cv2.putText(panel, f"{key}: {legend[key]}"[:44], (8, y_txt), font, 0.4, (0, 0, 0), 1, cv2.LINE_AA)
            y_txt += 16
    y_txt += 6
    for cf in sorted(conflicts, key=lambda c: -c.probability)[:12]:
        text = f"{cf.agent_ids[0]} / {cf.agent_ids[1]}  p={cf.probability:.2f}"
        cv2.putText(panel, text[:44], (8, y_txt), font, 0.38, NON_DRIVABLE_MARK, 1, cv2.LINE_AA)
        y_txt += 15
    y_txt += 10
    for rank in range(min(5, max((len(v.paths) for v in vehicles), default=0))):
        cv2.line(panel, (8, y_txt - 4), (40, y_txt - 4), rank_colour(rank), 2, cv2.LINE_AA)
        cv2.putText(panel, f"mode {rank}" + (" (likeliest)" if rank == 0 else ""), (48, y_txt), font, 0.38,
                    (0, 0, 0), 1, cv2.LINE_AA)
        y_txt += 15
    y_txt += 12
    _scale_bar(panel, y_txt, size_px / size_m)
    cv2.putText(panel, "north up; red ring: a conflict", (8, y_txt + 20), font, 0.35, (90, 90, 90), 1, cv2.LINE_AA)
    return np.concatenate([img, panel], axis=1)
