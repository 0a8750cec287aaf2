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


def draw_modes(
    raster_rgb: npt.NDArray[np.uint8],
    spec: RasterSpec,
    modes_agent_m: npt.NDArray[np.float64],
    probabilities: Sequence[float],
    drivable: Sequence[bool] | None = None,
    ground_truth_agent_m: npt.NDArray[np.float64] | None = None,
    scale: int = 4,
) -> npt.NDArray[np.uint8]:
    """Upscale the raster ``scale``× and draw modes (M, H, 2, agent frame m) shaded by probability.

    The most likely mode is drawn darkest blue; lower probabilities fade towards light blue.
    Non-drivable modes are dashed in orange with an X at their end. Ground truth in green.
    Returns a new RGB image.
    """
    size = raster_rgb.shape[0] * scale
    img = cv2.resize(raster_rgb, (size, size), interpolation=cv2.INTER_NEAREST)
    img = (0.55 * img + 0.45 * 255).astype(np.uint8)  # wash out so lines stand out

    def to_px(pts: npt.NDArray[np.float64]) -> npt.NDArray[np.int32]:
        origin = np.zeros((1, 2))
        uv = spec.agent_to_pixels(np.concatenate([origin, pts], axis=0)) * scale
        return np.round(uv).astype(np.int32)

    if ground_truth_agent_m is not None:
        cv2.polylines(img, [to_px(ground_truth_agent_m)], False, (0, 170, 0), 2, cv2.LINE_AA)
    order = np.argsort(np.asarray(probabilities))  # draw the likeliest last (on top)
    pmax = max(1e-9, float(np.max(probabilities)))
    for m in order:
        p = float(probabilities[m])
        pts = to_px(np.asarray(modes_agent_m[m]))
        ok = True if drivable is None else bool(drivable[m])
        if ok:
            w = p / pmax
            colour = (int(200 - 170 * w), int(220 - 180 * w), 255)
            cv2.polylines(img, [pts], False, colour, 2, cv2.LINE_AA)
        else:
            for a, b in zip(pts[:-1:2], pts[1::2]):
                cv2.line(img, tuple(int(v) for v in a), tuple(int(v) for v in b), (255, 140, 0), 2, cv2.LINE_AA)
            e = pts[-1]
            cv2.drawMarker(img, (int(e[0]), int(e[1])), (255, 80, 0), cv2.MARKER_TILTED_CROSS, 12, 2)
        e = pts[-1]
        cv2.putText(img, f"{p:.2f}", (int(e[0]) + 4, int(e[1])), cv2.FONT_HERSHEY_SIMPLEX, 0.4, (0, 0, 90), 1, cv2.LINE_AA)
    return np.asarray(img, dtype=np.uint8)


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
    return resample(t, xs, ys, np.full(n, heading), np.full(n, speed), steps=n, step_s=spec.history_step_s)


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
            hist = resample_states(agent["history"], steps=spec.history_steps, step_s=spec.history_step_s)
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
