"""Stable inputs, stable outputs: how much the answer moves when the input barely does.

Two measurements on held-out samples, both in the site frame (where a planner uses the answer):

* **Perturbation.** The newest state is moved by 1 cm (in a random direction) or turned by 1 mrad, the raster
  is drawn again from the moved history (the whole image moves with the agent frame), and the model runs again.
  Reported: the median and p99 shift of the top mode's endpoint, and the share of agents whose top mode changes
  identity (another mode index becomes the likeliest).
* **Consecutive predictions.** The same vehicle predicted 0.5 s apart (windows at t and t + 0.5 s): the shift
  of the top mode's position at the common last time t + 6 s, beside how far the vehicle really moved in that
  0.5 s and how much the newer prediction's error at that time improved on the older one's.

``predict`` is any callable (SampleSet) → (trajectories (N, M, H, 2) agent frame, probabilities (N, M)), e.g.
:func:`model_export.evaluation.evaluate.predict_model` bound to a model file.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import replace
from typing import Any

import numpy as np
import numpy.typing as npt

from model_export.data.dataset import sample_history
from model_export.data.samples import SampleSet
from service.geometry import agent_to_site_batch
from service.history import RAW_ANCHOR_WINDOWS_S, anchored
from service.maps import SiteMap
from service.raster import rasterize

Predict = Callable[[SampleSet], tuple[npt.NDArray[np.float64], npt.NDArray[np.float64]]]
PERTURB_TRANSLATION_M = 0.01
PERTURB_ROTATION_RAD = 0.001


def _subset(ds: SampleSet, idx: npt.NDArray[np.int64], rasters: npt.NDArray[np.uint8] | None = None,
            pose: npt.NDArray[np.float64] | None = None) -> SampleSet:
    arrays = {k: v[idx] for k, v in ds.arrays.items()}
    if pose is not None:
        arrays["pose"] = pose
    return SampleSet(ds.split, ds.spec, ds.meta, arrays, np.asarray(ds.rasters[idx]) if rasters is None else rasters,
                     ds.folder)


def perturbed(ds: SampleSet, sites: dict[str, SiteMap], site_names: list[str], idx: npt.NDArray[np.int64],
              dxy_m: npt.NDArray[np.float64], dheading_rad: float) -> SampleSet:
    """The samples ``idx`` with their newest state moved by ``dxy_m`` (K, 2) site frame and turned by
    ``dheading_rad``, rasters drawn again."""
    s = ds.spec.size_px
    rasters = np.empty((len(idx), s, s, 3), dtype=np.uint8)
    pose = np.asarray(ds.arrays["pose"][idx], dtype=np.float64).copy()
    raw_window = ds.spec.anchor in RAW_ANCHOR_WINDOWS_S
    for k, i in enumerate(idx):
        h = sample_history(ds.arrays, int(i))
        h.x[-1] += dxy_m[k, 0]
        h.y[-1] += dxy_m[k, 1]
        h.heading[-1] = math.remainder(h.heading[-1] + dheading_rad, 2 * math.pi)
        if raw_window:
            # the reported states the origin averaged are not stored: it moves by the newest one's share of the
            # move; the turn's effect on the states carried forward (under 3 mm for 1 mrad) is left out
            h = replace(h, reckoned_anchor=ds.spec.anchor, reckoned_xy=(
                float(pose[k, 0] + ds.arrays["anchor_weight"][i] * dxy_m[k, 0]),
                float(pose[k, 1] + ds.arrays["anchor_weight"][i] * dxy_m[k, 1])))
        site = sites[site_names[int(ds.arrays["site"][i])]]
        rasterize(site, h, (float(ds.arrays["length_m"][i]), float(ds.arrays["width_m"][i])), ds.spec, out=rasters[k])
        pose[k] = anchored(h, ds.spec.anchor).newest_pose  # the frame the raster is drawn in
    return _subset(ds, idx, rasters, pose)


def _top_end_site(traj: npt.NDArray[np.float64], probs: npt.NDArray[np.float64], pose: npt.NDArray[np.float64],
                  step: int = -1) -> tuple[npt.NDArray[np.float64], npt.NDArray[np.int64]]:
    top = probs.argmax(axis=1)
    site = agent_to_site_batch(traj, pose)  # (N, M, H, 2)
    return site[np.arange(len(top)), top, step], top


def perturbation(ds: SampleSet, sites: dict[str, SiteMap], site_names: list[str], predict: Predict,
                 n: int = 2000, seed: int = 0) -> dict[str, Any]:
    """Top-mode endpoint shift (median, p99, m) and identity flips (share) under 1 cm and 1 mrad changes."""
    rng = np.random.default_rng(seed)
    idx = np.sort(rng.choice(len(ds), min(n, len(ds)), replace=False)).astype(np.int64)
    base = _subset(ds, idx)
    t0, p0 = predict(base)
    end0, top0 = _top_end_site(t0, p0, base.arrays["pose"])
    out: dict[str, Any] = {"samples": int(len(idx))}
    ang = rng.uniform(0.0, 2 * math.pi, len(idx))
    cases = {"translate_1cm": (PERTURB_TRANSLATION_M * np.stack([np.cos(ang), np.sin(ang)], axis=1), 0.0),
             "rotate_1mrad": (np.zeros((len(idx), 2)), PERTURB_ROTATION_RAD)}
    for name, (dxy, dh) in cases.items():
        moved = perturbed(ds, sites, site_names, idx, dxy, dh)
        t1, p1 = predict(moved)
        end1, top1 = _top_end_site(t1, p1, moved.arrays["pose"])
        shift = np.hypot(*(end1 - end0).T)
        out[name] = {"endpoint_shift_median_m": float(np.median(shift)), "endpoint_shift_p99_m": float(np.percentile(shift, 99)),
                     "top_mode_flips": float((top1 != top0).mean()),
                     "top_probability_change_median": float(np.median(np.abs(p1.max(axis=1) - p0.max(axis=1))))}
    return out


def consecutive(ds: SampleSet, predict: Predict, step_s: float = 0.5) -> dict[str, Any]:
    """Top-mode shift between predictions of the same vehicle ``step_s`` apart (``ds`` cut with that stride)."""
    a = ds.arrays
    key = {(int(s), int(tr), int(round(t * 1000))): i for i, (s, tr, t) in enumerate(zip(a["site"], a["track_id"], a["t"]))}
    dt_ms = int(round(step_s * 1000))
    pairs = [(i, key[(s, tr, t + dt_ms)]) for (s, tr, t), i in key.items() if (s, tr, t + dt_ms) in key]
    if not pairs:
        return {"pairs": 0}
    older = np.array([p[0] for p in pairs], dtype=np.int64)
    newer = np.array([p[1] for p in pairs], dtype=np.int64)
    traj, probs = predict(ds)
    lag = int(round(step_s / float(ds.meta.get("step_s", 0.5))))
    e_old, _ = _top_end_site(traj[older], probs[older], a["pose"][older], step=-1)  # time t + H·dt
    e_new, _ = _top_end_site(traj[newer], probs[newer], a["pose"][newer], step=-1 - lag)  # the same time
    gt_end = a["future_site"][older, -1]
    shift = np.hypot(*(e_new - e_old).T)
    moved = np.hypot(*(a["pose"][newer, :2] - a["pose"][older, :2]).T)
    gain = np.hypot(*(gt_end - e_old).T) - np.hypot(*(gt_end - e_new).T)
    return {"pairs": int(len(pairs)), "step_s": step_s,
            "top_mode_shift_median_m": float(np.median(shift)), "top_mode_shift_p90_m": float(np.percentile(shift, 90)),
            "vehicle_moved_median_m": float(np.median(moved)),
            "error_improvement_median_m": float(np.median(gain)),
            "shift_over_improvement": float(np.median(shift) / max(1e-6, abs(float(np.median(gain)))))}


__all__ = ["perturbation", "consecutive", "perturbed", "PERTURB_TRANSLATION_M", "PERTURB_ROTATION_RAD"]
