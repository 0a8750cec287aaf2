"""The drivable filter, shared by serving and evaluation: pure functions over numpy and a :class:`SiteMap`.

A mode is **non-drivable** when its path — line segments from the agent's current position
through all its predicted points, site frame — leaves drivable ground
(``site_map.drivable``; its boundary counts as drivable). Non-drivable modes get probability 0
and the others are renormalised to sum to 1. When every mode of an agent fails, its raw
probabilities stand and the agent is flagged (``all_failed``), so a caller never gets an
all-zero distribution.

The start of the path is treated leniently: the first ``skip_m`` metres of arc length are not
tested (the service passes half the vehicle's length: that stretch lies inside the vehicle's
own footprint, where it already stands). So an agent parked with its centre a few metres off
the road edge, or a map drawn slightly too tight, does not kill every mode — but a path that
keeps going off-road beyond its own bumper does fail. A path no longer than ``skip_m``
(a standing vehicle) is drivable. An agent far off the map fails every mode, so its raw
probabilities stand with the all-failed flag (the service adds an out-of-bounds warning).

The check is on the path of the vehicle's reference point, not its swept box.

Cost: one vectorised ``shapely.covers`` over the N·M whole paths against the prepared drivable
geometry, and a second one over the start-trimmed versions of those that failed (~15 µs per
agent with 5 modes on the demo site).
"""

from __future__ import annotations

import math
from typing import TYPE_CHECKING, NamedTuple

import numpy as np
import numpy.typing as npt
import shapely

if TYPE_CHECKING:
    from service.maps import SiteMap


class DrivableResult(NamedTuple):
    """Result of :func:`filter_modes` for N agents with M modes; unpacks as ``(probabilities, drivable, all_failed)``."""

    probabilities: npt.NDArray[np.float64]  # (N, M) filtered and renormalised (raw where all_failed)
    drivable: npt.NDArray[np.bool_]  # (N, M)
    all_failed: npt.NDArray[np.bool_]  # (N,)

    @property
    def zeroed(self) -> int:
        """How many modes had their probability set to zero."""
        return int((~self.drivable & ~self.all_failed[:, None]).sum())


def _trim_starts(coords: npt.NDArray[np.float64], skip_m: npt.NDArray[np.float64]) -> tuple[
    npt.NDArray[np.float64], npt.NDArray[np.bool_]
]:
    """Move every vertex within the first ``skip_m`` of arc length to the point at ``skip_m``.

    coords (K, P, 2), skip_m (K,) → (trimmed coords (K, P, 2), short (K,) = path length ≤ skip_m).
    Rows that are ``short`` come back unchanged (nothing of them is left to test).

    Plain Python on purpose: the cut lies within the first segment or two (``skip_m`` is half a
    vehicle length), so each path is walked only that far — a few µs a path, where the
    vectorised form costs ~90 µs in numpy call overhead even for one agent.
    """
    out = coords.copy()
    short = np.zeros(coords.shape[0], dtype=bool)
    for k, (path, skip) in enumerate(zip(coords.tolist(), skip_m.tolist())):
        run = 0.0  # arc length at vertex j
        for j in range(len(path) - 1):
            (x0, y0), (x1, y1) = path[j], path[j + 1]
            d = math.hypot(x1 - x0, y1 - y0)
            if run + d > skip:  # the cut is on segment j (d > 0 here)
                f = (skip - run) / d
                out[k, : j + 1] = (x0 + f * (x1 - x0), y0 + f * (y1 - y0))
                break
            run += d
        else:
            short[k] = True
    return out, short


def paths_drivable(
    site_map: "SiteMap",
    start_xy: npt.ArrayLike,
    paths_xy: npt.ArrayLike,
    skip_m: float | npt.ArrayLike = 0.0,
) -> npt.NDArray[np.bool_]:
    """Whether each path stays on drivable ground.

    ``start_xy`` (N, 2) current positions, ``paths_xy`` (N, M, H, 2) predicted points, both site
    frame metres; ``skip_m`` scalar or (N,) metres of each path's start not tested. → (N, M) bool.
    """
    start = np.asarray(start_xy, dtype=np.float64)
    paths = np.asarray(paths_xy, dtype=np.float64)
    if paths.ndim != 4 or paths.shape[-1] != 2 or start.shape != (paths.shape[0], 2):
        raise ValueError(f"start_xy {start.shape} and paths_xy {paths.shape} do not match (N, 2) / (N, M, H, 2)")
    n, m, h, _ = paths.shape
    if n == 0 or m == 0:
        return np.zeros((n, m), dtype=bool)
    # (Few numpy calls on this path: with one agent each costs more than its arithmetic.)
    skip = np.asarray(skip_m, dtype=np.float64)
    if skip.ndim == 0:
        skip = np.full(n, float(skip))
    if skip.shape != (n,):
        raise ValueError(f"skip_m has shape {skip.shape}, expected a scalar or ({n},)")
    lo, hi = float(skip.min()), float(skip.max())
    if not (math.isfinite(float(paths.sum()) + float(start.sum()) + hi) and lo >= 0.0):
        raise ValueError("start_xy, paths_xy and skip_m must be finite, skip_m >= 0")
    coords = np.empty((n, m, h + 1, 2), dtype=np.float64)
    coords[:, :, 0] = start[:, None]
    coords[:, :, 1:] = paths
    coords = coords.reshape(n * m, h + 1, 2)
    # Whole paths first: most pass, and a path that passes whole passes with its start trimmed (a sub-curve of it).
    # (A zero-length path is a degenerate line: GEOS then tests its point.)
    ok = site_map.covers(shapely.linestrings(coords))  # under the site's GEOS lock: prepared geometry is not thread-safe
    if ok.all():
        return ok.reshape(n, m)
    skip_k = np.repeat(skip, m)
    retry = np.flatnonzero(~ok & (skip_k > 0.0))
    if retry.size:
        trimmed, short = _trim_starts(coords[retry], skip_k[retry])
        test = np.flatnonzero(~short)
        ok[retry[short]] = True
        if test.size:
            ok[retry[test]] = site_map.covers(shapely.linestrings(trimmed[test]))
    return ok.reshape(n, m)


def normalise_rows(probabilities: npt.ArrayLike) -> npt.NDArray[np.float64]:
    """(N, M) → float64 rows clipped at 0 and scaled to sum to 1 (a row of zeros becomes uniform): the one
    normalisation of model probabilities, for the raw answer and before the filter."""
    p = np.clip(np.asarray(probabilities, dtype=np.float64), 0.0, None)
    total = p.sum(axis=1, keepdims=True)
    return np.divide(p, total, out=np.full_like(p, 1.0 / max(1, p.shape[1])), where=total > 0)


def renormalise(
    probabilities: npt.ArrayLike, drivable: npt.ArrayLike
) -> tuple[npt.NDArray[np.float64], npt.NDArray[np.bool_]]:
    """Zero non-drivable modes and renormalise each row to 1; rows where every mode fails keep their raw values.

    probabilities (N, M), drivable (N, M) bool → (filtered (N, M) float64, all_failed (N,) bool).
    Raw rows are themselves renormalised to sum to 1 (float32 softmax outputs are off by ~1e-7).
    """
    p = np.asarray(probabilities, dtype=np.float64)
    ok = np.asarray(drivable, dtype=bool)
    if p.shape != ok.shape or p.ndim != 2:
        raise ValueError(f"probabilities {p.shape} and drivable {ok.shape} must both be (N, M)")
    raw = normalise_rows(p)
    kept = np.where(ok, raw, 0.0)
    kept_sum = kept.sum(axis=1, keepdims=True)
    all_failed = kept_sum[:, 0] <= 0.0
    filtered = np.where(all_failed[:, None], raw, kept / np.where(kept_sum > 0, kept_sum, 1.0))
    return filtered, all_failed


def filter_modes(
    site_map: "SiteMap",
    start_xy: npt.ArrayLike,
    paths_xy: npt.ArrayLike,
    probabilities: npt.ArrayLike,
    skip_m: float | npt.ArrayLike = 0.0,
) -> DrivableResult:
    """The batch filter: :func:`paths_drivable` then :func:`renormalise`.

    start_xy (N, 2), paths_xy (N, M, H, 2) site frame metres, probabilities (N, M), skip_m scalar or (N,) m.
    """
    ok = paths_drivable(site_map, start_xy, paths_xy, skip_m)
    filtered, all_failed = renormalise(probabilities, ok)
    return DrivableResult(probabilities=filtered, drivable=ok, all_failed=all_failed)
