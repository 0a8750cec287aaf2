"""Trajectory-prediction metrics: flat, pure-numpy functions, one signature style (l5kit-like).

Shapes: ``pred`` (N, M, H, 2) metres, ``gt`` (N, H, 2) metres (same frame, usually agent),
``probs`` (N, M) mode probabilities. Per-sample functions return (N,) float64; aggregate with
:func:`summarise`. Every function checks shapes and raises ``ValueError`` naming the bad one.
"""

from __future__ import annotations

from typing import Any

import numpy as np
import numpy.typing as npt

FloatArray = npt.NDArray[np.float64]

#: Argoverse miss threshold on the final displacement, metres.
MISS_THRESHOLD_M = 2.0


def _check(pred: npt.ArrayLike, gt: npt.ArrayLike) -> tuple[FloatArray, FloatArray]:
    p = np.asarray(pred, dtype=np.float64)
    g = np.asarray(gt, dtype=np.float64)
    if p.ndim != 4 or p.shape[-1] != 2:
        raise ValueError(f"pred must be (N, M, H, 2), got shape {p.shape}")
    if g.ndim != 3 or g.shape[-1] != 2:
        raise ValueError(f"gt must be (N, H, 2), got shape {g.shape}")
    if p.shape[0] != g.shape[0] or p.shape[2] != g.shape[1]:
        raise ValueError(f"pred {p.shape} and gt {g.shape} disagree on N or H")
    if p.shape[1] < 1:
        raise ValueError(f"pred has no modes: shape {p.shape}")
    return p, g


def _check_probs(probs: npt.ArrayLike, n: int, m: int) -> FloatArray:
    q = np.asarray(probs, dtype=np.float64)
    if q.shape != (n, m):
        raise ValueError(f"probs must be ({n}, {m}), got shape {q.shape}")
    return q


def displacement_errors(pred: npt.ArrayLike, gt: npt.ArrayLike) -> FloatArray:
    """L2 error (N, M, H) in metres of every mode at every step."""
    p, g = _check(pred, gt)
    return np.asarray(np.linalg.norm(p - g[:, None], axis=-1), dtype=np.float64)


def ade_per_mode(pred: npt.ArrayLike, gt: npt.ArrayLike) -> FloatArray:
    """Average displacement error (N, M) of each mode, metres."""
    return displacement_errors(pred, gt).mean(axis=-1)


def fde_per_mode(pred: npt.ArrayLike, gt: npt.ArrayLike) -> FloatArray:
    """Final displacement error (N, M) of each mode, metres."""
    return displacement_errors(pred, gt)[..., -1]


def min_ade(pred: npt.ArrayLike, gt: npt.ArrayLike) -> FloatArray:
    """minADE (N,): the lowest over modes of the mean L2 error over the H steps, metres."""
    return ade_per_mode(pred, gt).min(axis=1)


def min_fde(pred: npt.ArrayLike, gt: npt.ArrayLike) -> FloatArray:
    """minFDE (N,): the lowest over modes of the L2 error at the last step, metres."""
    return fde_per_mode(pred, gt).min(axis=1)


def miss_rate(pred: npt.ArrayLike, gt: npt.ArrayLike, threshold_m: float = MISS_THRESHOLD_M) -> FloatArray:
    """Miss indicator (N,) in {0., 1.}: 1 where minFDE > ``threshold_m`` (Argoverse); mean it for the rate."""
    if not threshold_m > 0:
        raise ValueError(f"threshold_m must be > 0, got {threshold_m!r}")
    return (min_fde(pred, gt) > threshold_m).astype(np.float64)


def brier_min_fde(pred: npt.ArrayLike, probs: npt.ArrayLike, gt: npt.ArrayLike) -> FloatArray:
    """brier-minFDE (N,) (Argoverse 2): minFDE + (1 − p)², p = probability of the min-FDE mode."""
    fde = fde_per_mode(pred, gt)
    q = _check_probs(probs, fde.shape[0], fde.shape[1])
    best = fde.argmin(axis=1)
    rows = np.arange(fde.shape[0])
    return np.asarray(fde[rows, best] + (1.0 - q[rows, best]) ** 2, dtype=np.float64)


def top1_ade(pred: npt.ArrayLike, probs: npt.ArrayLike, gt: npt.ArrayLike) -> FloatArray:
    """ADE (N,) of the most probable mode, metres."""
    ade = ade_per_mode(pred, gt)
    q = _check_probs(probs, ade.shape[0], ade.shape[1])
    return np.asarray(ade[np.arange(ade.shape[0]), q.argmax(axis=1)], dtype=np.float64)


def top1_fde(pred: npt.ArrayLike, probs: npt.ArrayLike, gt: npt.ArrayLike) -> FloatArray:
    """FDE (N,) of the most probable mode, metres."""
    fde = fde_per_mode(pred, gt)
    q = _check_probs(probs, fde.shape[0], fde.shape[1])
    return np.asarray(fde[np.arange(fde.shape[0]), q.argmax(axis=1)], dtype=np.float64)


def summarise(
    pred: npt.ArrayLike,
    gt: npt.ArrayLike,
    probs: npt.ArrayLike | None = None,
    threshold_m: float = MISS_THRESHOLD_M,
) -> dict[str, Any]:
    """Dataset means: ``n``, ``modes``, ``min_ade``, ``min_fde``, ``miss_rate`` and, with ``probs``,
    ``brier_min_fde``, ``top1_ade``, ``top1_fde``. Values are Python floats (metres / fraction)."""
    p, g = _check(pred, gt)
    n = p.shape[0]
    if n == 0:
        raise ValueError("summarise needs at least one sample, got N = 0")
    out: dict[str, Any] = {
        "n": int(n),
        "modes": int(p.shape[1]),
        "min_ade": float(min_ade(p, g).mean()),
        "min_fde": float(min_fde(p, g).mean()),
        "miss_rate": float(miss_rate(p, g, threshold_m).mean()),
    }
    if probs is not None:
        out["brier_min_fde"] = float(brier_min_fde(p, probs, g).mean())
        out["top1_ade"] = float(top1_ade(p, probs, g).mean())
        out["top1_fde"] = float(top1_fde(p, probs, g).mean())
    return out


__all__ = [
    "MISS_THRESHOLD_M",
    "displacement_errors",
    "ade_per_mode",
    "fde_per_mode",
    "min_ade",
    "min_fde",
    "miss_rate",
    "brier_min_fde",
    "top1_ade",
    "top1_fde",
    "summarise",
]


# ----------------------------------------------------------------------------- Waymo-style and calibration metrics

#: Waymo Open Motion miss thresholds (lateral, longitudinal) in metres at 3 s and 5 s / 8 s; the 6-s pair is the
#: linear interpolation between the 5-s (1.8, 3.6) and 8-s (3.0, 6.0) pairs.
WAYMO_THRESHOLDS_M: dict[float, tuple[float, float]] = {3.0: (1.0, 2.0), 5.0: (1.8, 3.6), 6.0: (2.2, 4.4), 8.0: (3.0, 6.0)}
#: Waymo's speed scaling of the thresholds: 0.5 at or below 1.4 m/s, 1.0 at or above 11 m/s, linear between.
WAYMO_SPEED_SCALE = ((1.4, 0.5), (11.0, 1.0))


def waymo_speed_scale(speed_mps: npt.ArrayLike) -> FloatArray:
    """Threshold scale (N,) from each agent's initial speed, m/s (Waymo Open Motion)."""
    (v0, s0), (v1, s1) = WAYMO_SPEED_SCALE
    v = np.asarray(speed_mps, dtype=np.float64)
    return np.asarray(np.clip(s0 + (v - v0) * (s1 - s0) / (v1 - v0), s0, s1), dtype=np.float64)


def _gt_headings(g: FloatArray) -> FloatArray:
    """Heading (N, H) of the ground truth at each step, from its displacement; steps with almost no motion keep
    the previous heading (the agent frame's 0 = the initial heading before any)."""
    n, h, _ = g.shape
    prev = np.concatenate([np.zeros((n, 1, 2)), g[:, :-1]], axis=1)
    d = g - prev
    step = np.hypot(d[..., 0], d[..., 1])
    ang = np.arctan2(d[..., 1], d[..., 0])
    out = np.zeros((n, h))
    last = np.zeros(n)
    for k in range(h):
        last = np.where(step[:, k] > 0.05, ang[:, k], last)
        out[:, k] = last
    return out


def waymo_matches(pred: npt.ArrayLike, gt: npt.ArrayLike, speed_mps: npt.ArrayLike, step: int, time_s: float) -> npt.NDArray[np.bool_]:
    """(N, M): mode within Waymo's lateral / longitudinal thresholds of the ground truth at step index ``step``
    (time ``time_s``, whose thresholds are used), the error split along the ground truth's heading there."""
    p, g = _check(pred, gt)
    if time_s not in WAYMO_THRESHOLDS_M:
        raise ValueError(f"time_s {time_s!r} has no Waymo thresholds; known {sorted(WAYMO_THRESHOLDS_M)}")
    lat_t, lon_t = WAYMO_THRESHOLDS_M[time_s]
    scale = waymo_speed_scale(speed_mps)
    yaw = _gt_headings(g)[:, step]
    d = p[:, :, step] - g[:, None, step]
    c, s = np.cos(yaw)[:, None], np.sin(yaw)[:, None]
    lon = d[..., 0] * c + d[..., 1] * s
    lat = -d[..., 0] * s + d[..., 1] * c
    return np.asarray((np.abs(lat) <= lat_t * scale[:, None]) & (np.abs(lon) <= lon_t * scale[:, None]), dtype=bool)


def waymo_miss_rate(pred: npt.ArrayLike, gt: npt.ArrayLike, speed_mps: npt.ArrayLike, step: int, time_s: float) -> FloatArray:
    """Miss indicator (N,): no mode within Waymo's thresholds at ``time_s`` (see :func:`waymo_matches`)."""
    return np.asarray(~waymo_matches(pred, gt, speed_mps, step, time_s).any(axis=1), dtype=np.float64)


def average_precision(scores: FloatArray, tp: npt.NDArray[np.bool_], n_positive: int) -> float:
    """Area under the precision envelope over recall (VOC / Waymo style) of detections ``scores`` (K,) labelled
    ``tp`` (K,), with ``n_positive`` objects to find."""
    if n_positive == 0:
        return float("nan")
    order = np.argsort(-scores, kind="stable")
    hits = tp[order].astype(np.float64)
    ctp = np.cumsum(hits)
    precision = ctp / np.arange(1, len(hits) + 1)
    recall = ctp / n_positive
    env = np.maximum.accumulate(precision[::-1])[::-1]  # best precision at this recall or beyond
    r_prev = np.concatenate([[0.0], recall[:-1]])
    return float(np.sum((recall - r_prev) * env))


def soft_map(pred: npt.ArrayLike, probs: npt.ArrayLike, gt: npt.ArrayLike, speed_mps: npt.ArrayLike, step: int,
             time_s: float, buckets: npt.ArrayLike | None = None) -> float:
    """Waymo soft mAP at ``time_s``: every mode is a detection scored by its probability; per agent the likeliest
    matching mode is a true positive, the other matching modes are ignored (the *soft* part, no penalty) and the
    rest are false positives. AP per bucket of ``buckets`` (N,) (Waymo: trajectory type; here the caller's
    classes), averaged over non-empty buckets."""
    p, g = _check(pred, gt)
    q = _check_probs(probs, p.shape[0], p.shape[1])
    match = waymo_matches(p, g, speed_mps, step, time_s)
    best = np.where(match, q, -np.inf).argmax(axis=1)
    rows = np.arange(p.shape[0])
    is_tp = np.zeros_like(match)
    has = match.any(axis=1)
    is_tp[rows[has], best[has]] = True
    ignored = match & ~is_tp
    b = np.zeros(p.shape[0], dtype=np.int64) if buckets is None else np.asarray(buckets)
    aps = []
    for k in np.unique(b):
        sel = b == k
        keep = ~ignored[sel]
        aps.append(average_precision(q[sel][keep], is_tp[sel][keep], int(sel.sum())))
    return float(np.nanmean(aps)) if aps else float("nan")


def top_mode_calibration(pred: npt.ArrayLike, probs: npt.ArrayLike, gt: npt.ArrayLike, bins: int = 10) -> dict[str, Any]:
    """Reliability of the top probability: per bin of the top mode's probability, the mean probability and how
    often the top mode is the best one (lowest ADE); ECE = Σ (bin share) · |hit rate − mean probability|."""
    ade = ade_per_mode(pred, gt)
    q = _check_probs(probs, ade.shape[0], ade.shape[1])
    top = q.argmax(axis=1)
    conf = q[np.arange(len(q)), top]
    hit = (top == ade.argmin(axis=1)).astype(np.float64)
    edges = np.linspace(0.0, 1.0, bins + 1)
    idx = np.clip(np.digitize(conf, edges[1:-1]), 0, bins - 1)
    table = []
    ece = 0.0
    for k in range(bins):
        sel = idx == k
        if not sel.any():
            continue
        c, a = float(conf[sel].mean()), float(hit[sel].mean())
        ece += sel.mean() * abs(a - c)
        table.append({"low": float(edges[k]), "high": float(edges[k + 1]), "mean_probability": c, "hit_rate": a,
                      "samples": int(sel.sum())})
    return {"ece": float(ece), "bins": table, "mean_top_probability": float(conf.mean()), "top_is_best_rate": float(hit.mean())}


__all__ += ["WAYMO_THRESHOLDS_M", "waymo_speed_scale", "waymo_matches", "waymo_miss_rate", "average_precision",
            "soft_map", "top_mode_calibration"]
