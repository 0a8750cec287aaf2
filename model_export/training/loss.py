"""MTP loss (paper §3.4): pick the best mode m* by end-point angle and ADE, then
cross-entropy on m* plus α · ADE(m*).

Mode selection, per sample (vectorised over the batch, no Python loop):

1. θ_m = angle between the predicted end point of mode m and the true end point, both seen
   from the agent origin (agent frame), in [0, π].
2. Modes with θ_m ≤ ``angle_threshold_deg`` are candidates; m* is the candidate with the
   lowest ADE. If there is no candidate, m* is the mode with the smallest angle. The paper's
   threshold is 5° (this module's default); at 180° every mode is a candidate and m* is simply
   the lowest-ADE mode (the trainer's default, :mod:`model_export.training.train`).
3. If the true end point is within ``stationary_m`` of the origin (a stopped vehicle) the
   angle is undefined: every mode is a candidate, so the lowest ADE wins.

ADE here is the mean over the H steps of the L2 norm of the position error, in metres.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import torch
from torch import Tensor
from torch.nn import functional as F


@dataclass
class MTPLossOutput:
    """``loss`` = ``class_loss`` + α·``regression_loss`` (scalars, batch means); ``best_mode`` (B,) int64;
    ``ade`` (B, M) per-mode ADE in metres (detached)."""

    loss: Tensor
    class_loss: Tensor
    regression_loss: Tensor
    best_mode: Tensor
    ade: Tensor


def mode_ade(trajectories: Tensor, gt: Tensor) -> Tensor:
    """ADE per mode: trajectories (B, M, H, 2) m, gt (B, H, 2) m → (B, M) m (mean L2 over steps)."""
    return torch.linalg.vector_norm(trajectories - gt.unsqueeze(1), dim=-1).mean(dim=-1)


def end_point_angles(trajectories: Tensor, gt: Tensor) -> Tensor:
    """Angle (B, M) in radians, [0, π], between predicted and true end points seen from the origin.

    trajectories (B, M, H, 2), gt (B, H, 2), agent frame. A zero-length vector gives angle 0.
    """
    p = trajectories[:, :, -1, :]  # (B, M, 2)
    g = gt[:, -1, :].unsqueeze(1)  # (B, 1, 2)
    cross = p[..., 0] * g[..., 1] - p[..., 1] * g[..., 0]
    dot = (p * g).sum(dim=-1)
    return torch.atan2(cross, dot).abs()


def select_best_mode(
    trajectories: Tensor,
    gt: Tensor,
    angle_threshold_deg: float = 5.0,
    stationary_m: float = 0.5,
    ade: Tensor | None = None,
) -> Tensor:
    """m* (B,) int64 by the rule in the module docstring; computed without gradients.

    trajectories (B, M, H, 2), gt (B, H, 2) in the agent frame (metres); ``ade`` (B, M) may be
    passed to avoid recomputing it.
    """
    with torch.no_grad():
        ade_ = mode_ade(trajectories, gt) if ade is None else ade.detach()
        angles = end_point_angles(trajectories.detach(), gt)
        stationary = torch.linalg.vector_norm(gt[:, -1, :], dim=-1) < stationary_m  # (B,)
        within = (angles <= math.radians(angle_threshold_deg)) | stationary.unsqueeze(1)
        best_within = ade_.masked_fill(~within, float("inf")).argmin(dim=1)
        best_angle = angles.argmin(dim=1)
        return torch.where(within.any(dim=1), best_within, best_angle)


def mtp_loss(
    trajectories: Tensor,
    logits: Tensor,
    gt: Tensor,
    alpha: float = 1.0,
    angle_threshold_deg: float = 5.0,
    stationary_m: float = 0.5,
) -> MTPLossOutput:
    """MTP loss, batch-mean.

    Args:
        trajectories: (B, M, H, 2) predicted positions, agent frame, metres.
        logits: (B, M) unnormalised mode scores.
        gt: (B, H, 2) true positions, agent frame, metres.
        alpha: weight of the regression term (metres → loss units).
        angle_threshold_deg: end-point angle under which modes compete on ADE.
        stationary_m: a true end point closer than this to the origin counts as stationary.
    """
    if trajectories.ndim != 4 or trajectories.shape[-1] != 2:
        raise ValueError(f"trajectories must be (B, M, H, 2), got {tuple(trajectories.shape)}")
    b, m, h, _ = trajectories.shape
    if tuple(gt.shape) != (b, h, 2):
        raise ValueError(f"gt must be {(b, h, 2)}, got {tuple(gt.shape)}")
    if tuple(logits.shape) != (b, m):
        raise ValueError(f"logits must be {(b, m)}, got {tuple(logits.shape)}")
    gt = gt.to(trajectories.dtype)
    ade = mode_ade(trajectories, gt)  # (B, M), with grad
    best = select_best_mode(trajectories, gt, angle_threshold_deg, stationary_m, ade=ade)
    class_loss = F.cross_entropy(logits, best)
    reg = ade.gather(1, best.unsqueeze(1)).squeeze(1).mean()
    return MTPLossOutput(
        loss=class_loss + alpha * reg,
        class_loss=class_loss,
        regression_loss=reg,
        best_mode=best,
        ade=ade.detach(),
    )


__all__ = ["MTPLossOutput", "mode_ade", "end_point_angles", "select_best_mode", "mtp_loss"]
