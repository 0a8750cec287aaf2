"""Decode, after inference: the model's agent-frame outputs → site-frame paths and probabilities, filtered.

Shared by serving (:mod:`service.predictor`) and offline evaluation (:mod:`model_export.evaluation.evaluate`), so the
vehicle-footprint rule and the normalisation exist once.

1. Outputs must be finite (a model that produced NaN is a server fault, not a client's).
2. When the rasters were mirrored for the model's drive side (:mod:`service.drive_side`), the trajectories are
   mirrored back: from here on everything is in the real world.
3. Agent frame (origin at the newest position, +x forward, +y left) → site frame at each agent's newest pose.
4. Probabilities are clipped and normalised per agent (:func:`service.drivable.normalise_rows`): the raw answer.
5. The drivable filter (:func:`service.drivable.filter_modes`) tests each mode's path from the agent's position,
   skipping the first ``START_SKIP_FRACTION`` of the vehicle's length (that stretch lies in its own footprint),
   zeroes the modes that leave drivable ground and renormalises the rest; an agent whose every mode fails keeps
   its raw probabilities and is flagged ``all_failed``.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import TYPE_CHECKING

import numpy as np
import numpy.typing as npt

from service.drivable import filter_modes, normalise_rows
from service.drive_side import mirror_agent_xy
from service.geometry import agent_to_site_batch

if TYPE_CHECKING:
    from service.maps import SiteMap

#: The drivable check skips this fraction of the vehicle's length at the start of each path.
START_SKIP_FRACTION = 0.5


@dataclass
class Decoded:
    """N agents' M modes after decoding and the drivable check, in model order."""

    site_paths: npt.NDArray[np.float64]  # (N, M, H, 2) site frame, m
    agent_paths: npt.NDArray[np.float64]  # (N, M, H, 2) agent frame, m (real world: unmirrored)
    probability: npt.NDArray[np.float64]  # (N, M) what the client gets (filtered, or raw when the filter is off)
    raw: npt.NDArray[np.float64]  # (N, M) the model's, normalised
    drivable: npt.NDArray[np.bool_]  # (N, M)
    all_failed: npt.NDArray[np.bool_]  # (N,) every mode crosses non-drivable ground (raw kept); False when off
    zeroed: int  # modes whose probability the filter set to 0


def start_skip_m(lengths_m: npt.ArrayLike) -> npt.NDArray[np.float64]:
    """(N,) metres of each path's start that the drivable check skips: half the vehicle's length."""
    return START_SKIP_FRACTION * np.asarray(lengths_m, dtype=np.float64)


def decode(site: "SiteMap", trajectories: npt.ArrayLike, probabilities: npt.ArrayLike,
           poses: npt.NDArray[np.float64], lengths_m: npt.ArrayLike, *, mirrored: bool = False,
           filter_non_drivable: bool = True) -> Decoded:
    """Steps 1–5 of the module docstring. trajectories (N, M, H, 2) agent frame m, probabilities (N, M),
    poses (N, 3) site frame (x_m, y_m, heading_rad), lengths_m (N,) vehicle lengths."""
    traj = np.asarray(trajectories).astype(np.float64)
    probs = np.asarray(probabilities)
    if not (np.isfinite(traj).all() and np.isfinite(probs).all()):
        raise RuntimeError("the model produced non-finite outputs")
    if mirrored:
        traj = mirror_agent_xy(traj)
    site_paths = agent_to_site_batch(traj, poses)
    res = filter_modes(site, poses[:, :2], site_paths, probs, start_skip_m(lengths_m))
    raw = normalise_rows(probs)
    if filter_non_drivable:
        return Decoded(site_paths, traj, res.probabilities, raw, res.drivable, res.all_failed, res.zeroed)
    return Decoded(site_paths, traj, raw, raw, res.drivable, np.zeros(len(traj), dtype=bool), 0)
