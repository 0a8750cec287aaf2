"""Drive-side canonicalisation: one model for right-hand and left-hand sites.

Driving on the left is the mirror image of driving on the right: keep-left instead of
keep-right, the tight turn is the other one. A model that declares a ``drive_side``
(metadata field, :class:`service.model.ModelMetadata`; ``ModelConfig.drive_side`` in a
checkpoint) was trained on — and is only ever fed — traffic on that side. Inputs from a site
whose map says the other side (:attr:`service.maps.SiteMap.drive_side`) are mirrored across
the agent's own heading (agent frame y → −y) before the model, and its outputs mirrored back:

* raster: columns reversed. The agent sits at column ``agent_px[0] = size_px / 2``
  (:mod:`service.raster`: pixel c covers u ∈ [c, c+1), u = u0 − y / pixel_size_m), so
  column c ↔ size_px − 1 − c is exactly y ↔ −y; :func:`check_mirrorable` refuses a spec
  where it is not.
* state (speed, accel, yaw_rate): the yaw rate changes sign.
* trajectories (agent frame, +y left): y changes sign.

The site-frame history, the drivable filter and everything the client sees stay in the real,
unmirrored world. Training (``model_export.training.train``), evaluation and the service all go through
these functions; a model with ``drive_side`` None gets its inputs as they are.
"""

from __future__ import annotations

from typing import Any, TypeVar

import cv2
import numpy as np
import numpy.typing as npt

from service.geometry import DriveSide
from service.raster import RasterSpec

F = TypeVar("F", bound=np.floating[Any])
DRIVE_SIDES: tuple[DriveSide, DriveSide] = ("right", "left")


def check_mirrorable(spec: RasterSpec) -> None:
    """``ValueError`` unless a column flip of ``spec``'s rasters is the agent-frame mirror y → −y."""
    if spec.agent_px[0] * 2.0 != float(spec.size_px):
        raise ValueError(
            f"raster spec {spec.name!r}: agent column agent_px[0] = {spec.agent_px[0]!r} is not size_px / 2 = "
            f"{spec.size_px / 2:g}, so a column flip is not a mirror about the agent; drive-side canonicalisation needs it"
        )


def needs_mirror(site_side: str, model_side: str | None) -> bool:
    """Whether inputs from a ``site_side`` site must be mirrored for a model trained on ``model_side`` traffic."""
    if model_side is None:
        return False
    for what, side in (("site drive_side", site_side), ("model drive_side", model_side)):
        if side not in DRIVE_SIDES:
            raise ValueError(f"{what} {side!r} is not 'right' or 'left'")
    return site_side != model_side


def mirror_rasters_inplace(rasters: npt.NDArray[np.uint8], where: npt.NDArray[np.bool_] | None = None) -> None:
    """Reverse the columns of (N, S, S, 3) ``rasters`` (all, or those with ``where``) in place.

    ``cv2.flip`` (SIMD) per image: ~10x faster than numpy's strided reversed copy (the request path uses it)."""
    for i in range(rasters.shape[0]) if where is None else np.flatnonzero(where):
        rasters[i] = cv2.flip(rasters[i], 1)


def mirror_rasters(rasters: npt.NDArray[np.uint8], where: npt.NDArray[np.bool_] | None = None) -> npt.NDArray[np.uint8]:
    """(N, S, S, 3) rasters with the columns of every sample (or of those with ``where``) reversed; a new array."""
    out = np.array(rasters, dtype=np.uint8, copy=True)
    mirror_rasters_inplace(out, where)
    return out


def mirror_states(states: npt.NDArray[F], where: npt.NDArray[np.bool_] | None = None) -> npt.NDArray[F]:
    """(N, 3) (speed m/s, accel m/s², yaw_rate rad/s) with the yaw rate negated (all rows or ``where``); a new array."""
    out = np.array(states, copy=True)
    if where is None:
        out[:, 2] = -out[:, 2]
    else:
        out[where, 2] = -out[where, 2]
    return out


def mirror_agent_xy(traj: npt.NDArray[F], where: npt.NDArray[np.bool_] | None = None) -> npt.NDArray[F]:
    """Agent-frame points (N, ..., 2) with y negated (all samples or ``where``); a new array."""
    out = np.array(traj, copy=True)
    if where is None:
        out[..., 1] = -out[..., 1]
    else:
        out[where, ..., 1] = -out[where, ..., 1]
    return out
