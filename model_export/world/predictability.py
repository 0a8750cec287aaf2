"""How predictable the simulated drivers are, measured with the project's own physics baselines.

The figure real driving is compared on (issue 12): the 6-s ADE / FDE of the EKF-CTRA baseline from a 6-state,
2 Hz history, and for pickups passing junctions, of constant velocity (CV) and constant turn rate and velocity
(CTRV). Real references: the paper's EKF on real mine data, 2.195 m ADE / 5.485 m FDE; real pickup trajectories
at mine junctions, CV ≈ 3.3 m and constant turn rate ≈ 2.3 m ADE. A sample is "at a junction" when a junction of
the network read from its map (:mod:`model_export.world.from_map`) lies within ``JUNCTION_REACH_M`` of the
vehicle's position.

``python -m model_export.world.predictability DATA [--split train]`` (DATA = a dataset folder with ``maps/``
and ``samples/``). Calibrate on the training split; report on the test split.
"""

from __future__ import annotations

import argparse
import json
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np

from model_export.data.samples import VEHICLE_TYPES, SampleSet
from model_export.evaluation.baselines import constant_turn_rate, constant_velocity, ekf_ctra
from service.raster import DEFAULT_PRESET

JUNCTION_REACH_M = 40.0
REFERENCE = {"ekf_ade_m": 2.195, "ekf_fde_m": 5.485, "junction_pickup_cv_ade_m": 3.3, "junction_pickup_ctrv_ade_m": 2.3}
TOLERANCE = 0.25


def _ade_fde(pred: np.ndarray, gt: np.ndarray) -> tuple[float, float]:
    if len(gt) == 0:
        return float("nan"), float("nan")
    err = np.hypot(*(pred[:, 0] - gt).transpose(2, 0, 1))
    return float(err.mean()), float(err[:, -1].mean())


def junction_mask(pose: np.ndarray, site_of: np.ndarray, maps: dict[str, Any]) -> np.ndarray:
    """(N,) True where the sample's position lies within ``JUNCTION_REACH_M`` of a junction of the network read from
    its site's map; ``pose`` (N, 3) site frame, ``site_of`` (N,) site ids, ``maps`` site id → SiteMap."""
    from model_export.evaluation.places import site_nodes

    near = np.zeros(len(pose), dtype=bool)
    for sid in set(np.asarray(site_of).tolist()):
        junctions = site_nodes(maps[sid]).junction_xy  # the evaluation's junctions: one reading of the map
        m = np.asarray(site_of) == sid
        if len(junctions):
            d = np.min(np.hypot(pose[m, None, 0] - junctions[None, :, 0], pose[m, None, 1] - junctions[None, :, 1]),
                       axis=1)
            near[m] = d <= JUNCTION_REACH_M
    return near


def figures(arrays: dict[str, np.ndarray], near_junction: np.ndarray) -> dict[str, Any]:
    """The module docstring's figures on samples (the arrays of :mod:`model_export.data.samples`: ``history``,
    ``history_len``, ``future``, ``vehicle``, optionally ``degraded``) with their junction mask (:func:`junction_mask`):
    as fed, the clean histories alone (``clean_only``), and ``checks`` against the references (±25 %)."""
    hist, gt = arrays["history"].astype(np.float64), arrays["future"].astype(np.float64)
    # the reference figures are for full 6-state histories: vehicles seen for less than 2.5 s are left out
    full = arrays["history_len"] >= hist.shape[1]
    hist, gt, near = hist[full], gt[full], np.asarray(near_junction)[full]
    vehicle = arrays["vehicle"][full]
    # the baselines answer in the samples' agent frame: its origin is ``pose`` (the raster spec's anchor), which
    # for a dead-reckoned anchor is not the newest reported row
    pose = np.asarray(arrays["pose"], dtype=np.float64)[full] if "pose" in arrays else None
    ekf = ekf_ctra(hist, pose)
    cv = constant_velocity(hist, pose)
    tr = constant_turn_rate(hist, pose)
    pick = (vehicle == VEHICLE_TYPES.index("pickup")) & near & (hist[:, -1, 4] > 0.5)

    def on(keep: np.ndarray) -> dict[str, Any]:
        f: dict[str, Any] = {"samples": int(keep.sum())}
        f["ekf_ade_m"], f["ekf_fde_m"] = _ade_fde(ekf[keep], gt[keep])
        f["cv_ade_m"], _ = _ade_fde(cv[keep], gt[keep])
        sel = pick & keep
        f["junction_pickup_samples"] = int(sel.sum())
        if sel.any():
            f["junction_pickup_cv_ade_m"], _ = _ade_fde(cv[sel], gt[sel])
            f["junction_pickup_ctrv_ade_m"], _ = _ade_fde(tr[sel], gt[sel])
        return {k: (round(v, 3) if isinstance(v, float) else v) for k, v in f.items()}

    out: dict[str, Any] = on(np.ones(len(gt), dtype=bool))
    degraded = arrays["degraded"][full].astype(bool) if "degraded" in arrays else np.zeros(len(gt), dtype=bool)
    # the split as fed (clean and degraded histories mixed) is what the checks use; the clean histories alone
    # (the logged 10 Hz states, as the real references were recorded) are reported beside it
    out["clean_only"] = on(~degraded)
    out["degraded_share"] = round(float(degraded.mean()), 3) if len(degraded) else 0.0
    checks = {}
    for k, ref in REFERENCE.items():
        if k in out:
            checks[k] = {"generated": out[k], "real": ref, "ratio": round(out[k] / ref, 3),
                         "within_25pct": abs(out[k] / ref - 1.0) <= TOLERANCE,
                         "clean_only": out["clean_only"].get(k)}
    out["checks"] = checks
    return out


def predictability(data: Path, split: str = "train", preset: str = DEFAULT_PRESET, max_samples: int | None = 20000,
                   seed: int = 0) -> dict[str, Any]:
    """The module docstring's figures on one split of a dataset, with the references and whether each is within
    ±25 %."""
    from service.maps import load_maps_dir

    ds = SampleSet.load(data / "samples" / preset, split)
    n = len(ds)
    idx = np.arange(n)
    if max_samples is not None and n > max_samples:
        idx = np.sort(np.random.default_rng(seed).choice(n, max_samples, replace=False))
    a = {k: v[idx] for k, v in ds.arrays.items()}
    names = ds.meta["sites"][split]
    site_of = np.asarray(names)[a["site"].astype(int)] if len(names) else np.array([])
    near = junction_mask(a["pose"], site_of, load_maps_dir(data / "maps"))
    return {"split": split, **figures(a, near)}


def main(argv: Sequence[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="python -m model_export.world.predictability", description=__doc__,
                                 formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("data", type=Path)
    ap.add_argument("--split", default="train")
    ap.add_argument("--preset", default=DEFAULT_PRESET)
    ap.add_argument("--max-samples", type=int, default=20000)
    args = ap.parse_args(argv)
    print(json.dumps(predictability(args.data, args.split, args.preset, args.max_samples), indent=1))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
