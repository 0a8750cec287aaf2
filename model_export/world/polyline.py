"""Polyline and 2-vector helpers shared by the site generator and the driver model.

Everything is in the **site frame** (metres, +x east, +y north); a polyline is an (N, 2) float64
array, a vector a (2,) array. One definition of each helper: the site layout
(:mod:`model_export.world.layout`), its footprint, the driver model (:mod:`model_export.world.driving`)
and the map-to-network extraction (:mod:`model_export.world.from_map`) all use these. Where callers
need different details (resample spacing rounding, tangent epsilon) the difference is a parameter,
so every caller's output is exactly what it was when each kept its own copy.
"""

from __future__ import annotations

import math

import numpy as np
import numpy.typing as npt

FloatArray = npt.NDArray[np.float64]


# ----------------------------------------------------------------------------- 2-vectors


def unit(v: FloatArray) -> FloatArray:
    """``v`` scaled to length 1 (``[1, 0]`` for a zero vector)."""
    n = float(np.hypot(v[0], v[1]))
    return v / n if n > 1e-12 else np.array([1.0, 0.0])


def rot(v: FloatArray, ang_rad: float) -> FloatArray:
    """``v`` rotated counter-clockwise by ``ang_rad``."""
    c, s = math.cos(ang_rad), math.sin(ang_rad)
    return np.array([c * v[0] - s * v[1], s * v[0] + c * v[1]])


def angle_between(u: FloatArray, v: FloatArray) -> float:
    """Unsigned angle (rad) between two unit vectors."""
    return float(math.acos(max(-1.0, min(1.0, float(u[0] * v[0] + u[1] * v[1])))))


def cross(u: FloatArray, v: FloatArray) -> float:
    """z component of ``u × v`` (> 0 when ``v`` is counter-clockwise of ``u``)."""
    return float(u[0] * v[1] - u[1] * v[0])


# ----------------------------------------------------------------------------- polylines


def arclength(pts: FloatArray) -> FloatArray:
    """Cumulative arc length (N,) in metres of an (N, 2) polyline."""
    d = np.hypot(*np.diff(pts, axis=0).T)
    return np.concatenate([[0.0], np.cumsum(d)])


def resample_arclength(pts: FloatArray, step_m: float, *, round_up: bool) -> tuple[FloatArray, FloatArray, FloatArray]:
    """Uniformly resample a polyline (k, 2) by linear interpolation along its arc length.

    The output has ``n = ceil(L / step_m) + 1`` points (spacing ≤ ``step_m``) with ``round_up``,
    else ``floor(L / step_m) + 1`` (spacing ≥ ``step_m``); at least 2. Returns (points (n, 2), arc
    length of the input vertices (k,), arc length of the output points (n,)). Repeated vertices
    are kept (so the input arc lengths line up with the input), ends are whatever the
    interpolation gives.
    """
    s = arclength(pts)
    steps = math.ceil(s[-1] / step_m) if round_up else math.floor(s[-1] / step_m)
    n = max(2, int(steps) + 1)
    su = np.linspace(0.0, s[-1], n) if s[-1] > 0 else np.zeros(n)
    out = np.stack([np.interp(su, s, pts[:, 0]), np.interp(su, s, pts[:, 1])], axis=1)
    return out, s, su


def resample(pts: FloatArray, step_m: float) -> FloatArray:
    """Resample an (N, 2) polyline to (nearly) uniform spacing ≤ ``step_m``; ends kept exactly.

    Repeated vertices (closer than 1e-9 m) are dropped first.
    """
    d = np.hypot(*np.diff(pts, axis=0).T)
    keep = np.concatenate([[True], d > 1e-9])
    pts = pts[keep]
    out, _, _ = resample_arclength(pts, step_m, round_up=True)
    out[0], out[-1] = pts[0], pts[-1]
    return out


def tangents(pts: FloatArray, eps: float = 1e-12) -> FloatArray:
    """Unit tangents (N, 2) of a polyline (central differences); lengths floored at ``eps``."""
    g = np.gradient(pts, axis=0)
    return g / np.maximum(np.hypot(g[:, 0], g[:, 1]), eps)[:, None]


def curvature(pts: FloatArray) -> FloatArray:
    """Signed curvature (N,) 1/m of a uniformly spaced polyline (N, 2), lightly smoothed (5 samples)."""
    if len(pts) < 3:
        return np.zeros(len(pts))
    h = np.unwrap(np.arctan2(*np.diff(pts, axis=0).T[::-1]))
    seg = np.maximum(np.hypot(*np.diff(pts, axis=0).T), 1e-9)
    k = np.diff(h) / (0.5 * (seg[1:] + seg[:-1]))
    k = np.concatenate([[k[0]], k, [k[-1]]])
    # light smoothing (≈ 2 m window at 0.5 m spacing) against discretisation noise
    w = np.ones(5) / 5.0
    return np.convolve(np.pad(k, 2, mode="edge"), w, mode="valid")


def smooth(x: FloatArray, window: int) -> FloatArray:
    """Moving average (N,) with edge padding; ``window`` samples (odd or even)."""
    if len(x) < 3 or window < 2:
        return x
    w = min(window, 2 * len(x) - 1)
    k = np.ones(w) / w
    pad = np.pad(x, (w // 2, w - 1 - w // 2), mode="edge")
    return np.convolve(pad, k, mode="valid")


def local_radius_m(cl: FloatArray, window: int = 4) -> FloatArray:
    """Radius of curvature (m) over windows of ``window`` segments (≈5 m), one per window start.

    ``inf`` where straight. Robust to the sub-metre jitter of a sampled curve.
    """
    seg = np.diff(cl, axis=0)
    if len(seg) <= window:
        return np.full(1, np.inf)
    hd = np.unwrap(np.arctan2(seg[:, 1], seg[:, 0]))
    ln = np.hypot(seg[:, 0], seg[:, 1])
    cs = np.concatenate([[0.0], np.cumsum(ln)])
    mid = 0.5 * (cs[:-1] + cs[1:])
    dth = np.abs(hd[window:] - hd[:-window])
    ds = mid[window:] - mid[:-window]
    with np.errstate(divide="ignore"):
        return np.where(dth > 1e-9, ds / np.maximum(dth, 1e-12), np.inf)


def find_switchbacks(cl: FloatArray, max_radius_m: float = 30.0) -> list[tuple[int, int, float]]:
    """Hairpins of a centreline: (start index, end index, mean radius m) of each ≥170° turn.

    A hairpin is a maximal run where the local radius is below ``max_radius_m`` and whose
    heading changes by at least 170° in one sense; its mean radius is arc length / angle.
    """
    r = local_radius_m(cl, window=4)
    seg = np.diff(cl, axis=0)
    hd = np.unwrap(np.arctan2(seg[:, 1], seg[:, 0]))
    tight = r < max_radius_m
    out: list[tuple[int, int, float]] = []
    i, n = 0, len(tight)
    s = arclength(cl)
    while i < n:
        if not tight[i]:
            i += 1
            continue
        j = i
        while j + 1 < n and tight[j + 1]:
            j += 1
        a, b = i, min(j + 4, len(hd) - 1)
        ang = abs(float(hd[b] - hd[a]))
        if ang >= math.radians(170.0):
            out.append((a, b + 1, float((s[b] - s[a + 1]) / ang) if ang > 0 else math.inf))
        i = j + 1
    return out


__all__ = [
    "FloatArray",
    "angle_between",
    "arclength",
    "cross",
    "curvature",
    "find_switchbacks",
    "local_radius_m",
    "resample",
    "resample_arclength",
    "rot",
    "smooth",
    "tangents",
    "unit",
]
