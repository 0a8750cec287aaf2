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
