"""Conflicts: which vehicles may come within a safety distance of which, when, and how likely.

For a pair of vehicles (a, b) with modes i, j and probabilities p_a[i], p_b[j]:

* the footprint of a vehicle on a mode at a time is its length × width box centred on the predicted position and
  oriented along the mode's direction of travel there (the direction of the path's last segment longer than
  :data:`MIN_SEGMENT_M`; the vehicle's own heading before it has moved);
* modes i and j conflict when the two footprints come within ``safety_distance_m`` of each other (the distance
  between the boxes, 0 when they overlap) at some time of the common horizon, the vehicles' current poses
  included;
* **independence**: the pair's conflict probability is Σ p_a[i]·p_b[j] over the conflicting mode pairs, i.e. the
  two vehicles' futures are taken as independent of each other. Real drivers react to each other (one yields), so
  this is the probability that they *would* come close if neither reacted: what a dispatcher or a collision
  avoidance system wants to be warned of.

Times: every vehicle's path is interpolated onto one grid, the newest ``t`` of the request (or buffer) plus k·step,
up to the earliest horizon end among the vehicles (a vehicle whose newest state is older is moved along its own
predicted path to the grid's times). Distances are exact box-to-box distances (separating axes for the overlap,
then the shortest vertex-to-edge distance), computed only where disc bounds cannot decide (a box lies inside the
disc of its half diagonal and holds the disc of its half width); pairs whose whole predicted areas are farther
apart are never looked at. ``min_distance_m`` is the exact footprint distance where the centres of a conflicting
mode pair come closest (0: the boxes overlap).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import numpy.typing as npt

DEFAULT_SAFETY_DISTANCE_M = 5.0
MIN_SEGMENT_M = 0.05  # a shorter step keeps the previous direction (a stopped vehicle keeps its heading)


@dataclass
class Conflict:
    a: int  # agent indices
    b: int
    probability: float
    earliest_t: float  # s, the grid's epoch
    min_distance_m: float  # footprint distance where the centres of a conflicting mode pair come closest
    modes: tuple[int, int]  # the likeliest conflicting mode pair
    safety_distance_m: float
    a_xy: tuple[float, float] = (0.0, 0.0)  # site frame, m: both vehicles on the likeliest pair at its first
    b_xy: tuple[float, float] = (0.0, 0.0)  # conflicting time (where a map shows the conflict)


def mode_headings(paths: npt.NDArray[np.float64], start_xy: npt.NDArray[np.float64],
                  start_heading: npt.NDArray[np.float64]) -> npt.NDArray[np.float64]:
    """(N, M, H) direction of travel at each predicted point, rad: the last segment longer than MIN_SEGMENT_M
    (from the current position), else the current heading."""
    n, m, h, _ = paths.shape
    prev = np.concatenate([np.broadcast_to(start_xy[:, None, None, :], (n, m, 1, 2)), paths[:, :, :-1]], axis=2)
    d = paths - prev
    moving = np.hypot(d[..., 0], d[..., 1]) > MIN_SEGMENT_M
    ang = np.arctan2(d[..., 1], d[..., 0])
    # forward-fill: index of the last moving step at or before k (-1: none yet → the current heading)
    idx = np.where(moving, np.arange(h)[None, None, :], -1)
    last = np.maximum.accumulate(idx, axis=2)
    filled = np.take_along_axis(ang, np.maximum(last, 0), axis=2)
    return np.where(last >= 0, filled, start_heading[:, None, None])


def _corners(xy: npt.NDArray[np.float64], heading: npt.NDArray[np.float64], length: npt.NDArray[np.float64],
             width: npt.NDArray[np.float64]) -> npt.NDArray[np.float64]:
    """(E, 4, 2) box corners, counter-clockwise."""
    c, s = np.cos(heading), np.sin(heading)
    hl, hw = 0.5 * length, 0.5 * width
    fx, fy = c * hl, s * hl  # half the length along the heading
    lx, ly = -s * hw, c * hw  # half the width to the left
    x, y = xy[:, 0], xy[:, 1]
    return np.stack([np.stack([x + fx - lx, y + fy - ly], -1), np.stack([x + fx + lx, y + fy + ly], -1),
                     np.stack([x - fx + lx, y - fy + ly], -1), np.stack([x - fx - lx, y - fy - ly], -1)], axis=1)


Box = tuple[npt.NDArray[np.float64], npt.NDArray[np.float64], npt.NDArray[np.float64], npt.NDArray[np.float64]]


def _in_frame(corners: npt.NDArray[np.float64], box: Box) -> tuple[npt.NDArray[np.float64], npt.NDArray[np.float64]]:
    """Corners (E, 4, 2) in the frame of ``box`` (centre, heading): along (u) and across (v) it, (E, 4) each."""
    xy, heading = box[0], box[1]
    dx, dy = corners[..., 0] - xy[:, None, 0], corners[..., 1] - xy[:, None, 1]
    c, s = np.cos(heading)[:, None], np.sin(heading)[:, None]
    return dx * c + dy * s, dy * c - dx * s


def box_distance(a: Box, b: Box) -> npt.NDArray[np.float64]:
    """(E,) distance between the boxes a and b, each (centre (E, 2), heading (E,), length (E,), width (E,)), m; 0
    where they overlap. Each box's corners in the other's frame give both the separating-axis test (the four axes
    are the two frames' axes) and, for separated boxes, the exact distance: the closest points of two disjoint
    convex polygons include a vertex of one, and a point's distance to a box is simple in the box's frame."""
    ua, va = _in_frame(_corners(*a), b)  # a's corners in b's frame
    ub, vb = _in_frame(_corners(*b), a)
    hla, hwa, hlb, hwb = 0.5 * a[2][:, None], 0.5 * a[3][:, None], 0.5 * b[2][:, None], 0.5 * b[3][:, None]
    separated = ((ub.min(1, keepdims=True) > hla) | (ub.max(1, keepdims=True) < -hla)
                 | (vb.min(1, keepdims=True) > hwa) | (vb.max(1, keepdims=True) < -hwa)
                 | (ua.min(1, keepdims=True) > hlb) | (ua.max(1, keepdims=True) < -hlb)
                 | (va.min(1, keepdims=True) > hwb) | (va.max(1, keepdims=True) < -hwb))[:, 0]
    d_b = np.hypot(np.maximum(np.abs(ub) - hla, 0.0), np.maximum(np.abs(vb) - hwa, 0.0)).min(1)
    d_a = np.hypot(np.maximum(np.abs(ua) - hlb, 0.0), np.maximum(np.abs(va) - hwb, 0.0)).min(1)
    return np.where(separated, np.minimum(d_a, d_b), 0.0)


def _on_grid(paths: npt.NDArray[np.float64], poses: npt.NDArray[np.float64], t_newest: npt.NDArray[np.float64],
             step_s: float) -> tuple[npt.NDArray[np.float64], npt.NDArray[np.float64], float]:
    """Positions (N, M, K, 2) and headings (N, M, K) on the common grid t_ref + k·step_s, k = 0..K-1; t_ref."""
    n, m, h, _ = paths.shape
    heads = mode_headings(paths, poses[:, :2], poses[:, 2])
    full_xy = np.concatenate([np.broadcast_to(poses[:, None, None, :2], (n, m, 1, 2)), paths], axis=2)  # (N,M,H+1,2)
    full_h = np.concatenate([np.broadcast_to(poses[:, None, None, 2], (n, m, 1)), heads], axis=2)
    t_ref = float(t_newest.max())
    lag = t_ref - t_newest  # ≥ 0: how far behind the grid each vehicle's newest state is
    k_max = int(np.floor((h * step_s - lag.max()) / step_s + 1e-9))
    if k_max < 0:
        k_max = 0
    grid = np.arange(k_max + 1) * step_s  # seconds after t_ref
    u = (lag[:, None] + grid[None, :]) / step_s  # (N, K) fractional index into each vehicle's own steps 0..H
    i0 = np.clip(np.floor(u).astype(np.int64), 0, h)
    i1 = np.clip(i0 + 1, 0, h)
    f = (u - i0)[:, None, :, None]
    g0 = np.broadcast_to(i0[:, None, :], (n, m, len(grid)))
    g1 = np.broadcast_to(i1[:, None, :], (n, m, len(grid)))
    x0 = np.take_along_axis(full_xy, g0[..., None], axis=2)
    x1 = np.take_along_axis(full_xy, g1[..., None], axis=2)
    xy = x0 + f * (x1 - x0)
    hd = np.take_along_axis(full_h, np.where(f[..., 0] < 0.5, g0, g1), axis=2)  # the nearer point's direction
    return xy, hd, t_ref


def find_conflicts(paths: npt.NDArray[np.float64], probabilities: npt.NDArray[np.float64],
                   poses: npt.NDArray[np.float64], sizes_m: npt.NDArray[np.float64],
                   t_newest: npt.NDArray[np.float64], step_s: float,
                   safety_m: npt.NDArray[np.float64] | float = DEFAULT_SAFETY_DISTANCE_M) -> list[Conflict]:
    """Every pair with a conflict probability above 0, sorted by probability (descending).

    paths (N, M, H, 2) site frame m; probabilities (N, M); poses (N, 3) x_m, y_m, heading_rad (the newest state);
    sizes_m (N, 2) length, width; t_newest (N,) s; safety_m: one distance, or (N,) per vehicle (a pair uses the
    larger of its two).
    """
    n = paths.shape[0]
    if n < 2:
        return []
    safety = np.broadcast_to(np.asarray(safety_m, dtype=np.float64), (n,))
    xy, hd, t_ref = _on_grid(paths, poses, t_newest, step_s)
    k = xy.shape[2]
    half_diag = 0.5 * np.hypot(sizes_m[:, 0], sizes_m[:, 1])
    # 1. pairs whose predicted areas (all modes, grown by the footprint) come within the safety distance at the same
    #    time: per vehicle and time, the bounding box of its modes' positions
    lo = xy.min(axis=1) - half_diag[:, None, None]  # (N, K, 2)
    hi = xy.max(axis=1) + half_diag[:, None, None]
    lo_all, hi_all = lo.min(axis=1), hi.max(axis=1)  # (N, 2): the whole horizon, a cheap first cut
    ia, ib = np.triu_indices(n, 1)
    reach = np.maximum(safety[ia], safety[ib])
    r2 = reach[:, None]
    near = ((lo_all[ia] <= hi_all[ib] + r2) & (lo_all[ib] <= hi_all[ia] + r2)).all(axis=1)
    ia, ib, reach = ia[near], ib[near], reach[near]
    r3 = reach[:, None, None]
    near_t = ((lo[ia] <= hi[ib] + r3) & (lo[ib] <= hi[ia] + r3)).all(axis=2)  # (P, K)
    keep_pairs = near_t.any(axis=1)
    ia, ib, reach, near_t = ia[keep_pairs], ib[keep_pairs], reach[keep_pairs], near_t[keep_pairs]
    if not len(ia):
        return []
    # 2. centre distances of every mode pair at every time, bounded by discs: a box lies inside the disc of its half
    #    diagonal and holds the disc of its half width, so centre - (hd_a + hd_b) <= box distance <=
    #    centre - (hw_a + hw_b). Certain hits and misses need nothing more; exact boxes only in between, and only
    #    before a mode pair's first certain hit (what comes after cannot change its earliest time).
    ca = xy[ia][:, :, None]  # (P, M, 1, K, 2)
    cb = xy[ib][:, None, :]  # (P, 1, M, K, 2)
    centre = np.sqrt(((ca - cb) ** 2).sum(-1))  # (P, M, M, K)
    r4 = reach[:, None, None, None]
    centre = np.where(near_t[:, None, None, :], centre, np.inf)  # times the bounding boxes already ruled out
    lower = centre - (half_diag[ia] + half_diag[ib])[:, None, None, None]
    upper = centre - 0.5 * (sizes_m[ia, 1] + sizes_m[ib, 1])[:, None, None, None]
    sure = upper < r4
    first_sure = np.where(sure.any(axis=3), sure.argmax(axis=3), k)  # (P, M, M)
    ambiguous = (lower < r4) & ~sure & (np.arange(k)[None, None, None, :] < first_sure[..., None])
    hit = sure.copy()
    p_i, m_i, m_j, k_i = np.nonzero(ambiguous)
    if len(p_i):
        a_idx, b_idx = ia[p_i], ib[p_i]
        box_a = (xy[a_idx, m_i, k_i], hd[a_idx, m_i, k_i], sizes_m[a_idx, 0], sizes_m[a_idx, 1])
        box_b = (xy[b_idx, m_j, k_i], hd[b_idx, m_j, k_i], sizes_m[b_idx, 0], sizes_m[b_idx, 1])
        hit[p_i, m_i, m_j, k_i] = box_distance(box_a, box_b) < reach[p_i]
    pair_hit = hit.any(axis=3)  # (P, M, M)
    out: list[Conflict] = []
    joint = probabilities[ia][:, :, None] * probabilities[ib][:, None, :]  # (P, M, M)
    prob = (joint * pair_hit).sum(axis=(1, 2))
    first_k = np.where(pair_hit, hit.argmax(axis=3), k)  # (P, M, M) first time step of each mode pair
    keep = np.flatnonzero(pair_hit.any(axis=(1, 2)) & (prob > 0.0))
    if not len(keep):
        return []
    # min_distance_m: the exact footprint distance where the centres of a conflicting mode pair come closest
    closest = np.where(hit, centre, np.inf)[keep].reshape(len(keep), -1).argmin(axis=1)
    mi, mj, kk = np.unravel_index(closest, (centre.shape[1], centre.shape[2], k))
    a_idx, b_idx = ia[keep], ib[keep]
    gap = box_distance((xy[a_idx, mi, kk], hd[a_idx, mi, kk], sizes_m[a_idx, 0], sizes_m[a_idx, 1]),
                       (xy[b_idx, mj, kk], hd[b_idx, mj, kk], sizes_m[b_idx, 0], sizes_m[b_idx, 1]))
    mm = centre.shape[1] * centre.shape[2]
    best = np.where(pair_hit[keep], joint[keep], -1.0).reshape(len(keep), mm).argmax(axis=1)
    bi, bj = np.unravel_index(best, (centre.shape[1], centre.shape[2]))
    earliest = np.where(pair_hit[keep], first_k[keep], k).reshape(len(keep), mm).min(axis=1)
    k_likely = first_k[keep, bi, bj]
    where_a, where_b = xy[ia[keep], bi, k_likely], xy[ib[keep], bj, k_likely]
    for q, p in enumerate(keep):
        out.append(Conflict(a=int(ia[p]), b=int(ib[p]), probability=float(min(prob[p], 1.0)),
                            earliest_t=t_ref + float(earliest[q]) * step_s, min_distance_m=float(gap[q]),
                            modes=(int(bi[q]), int(bj[q])), safety_distance_m=float(reach[p]),
                            a_xy=(float(where_a[q, 0]), float(where_a[q, 1])),
                            b_xy=(float(where_b[q, 0]), float(where_b[q, 1]))))
    out.sort(key=lambda c: (-c.probability, c.earliest_t, c.a, c.b))
    return out
