"""A fast loop for calibrating the simulated drivers: behaviour overrides in, predictability and kinematics out.

A full ``python -m model_export.generate`` takes about 15 minutes; tuning a driver parameter needs minutes. This
simulates ``--sites`` sites of a world seed (by default 1000, a world the default dataset, seed 0, never holds, so
no test split is ever looked at), cuts the samples exactly as the dataset does (``dataset.extract_samples`` with the
default degraded-feed mix) but renders no raster, and prints the figures the world report checks:
:mod:`model_export.world.predictability` (EKF ADE/FDE, junction pickups' CV and CTRV ADE, as fed and clean) and the
pickup kinematics of :mod:`model_export.world.calibration`. 100 sites take about 2 minutes on 2 cores.

Overrides (``--set``, JSON) name the driver model's own parameters (:mod:`model_export.world.driving`):

* ``classes``: per vehicle type, fields of :class:`~model_export.world.driving.VehicleClass`, ranges as [low, high]
  (e.g. ``accel_use``, ``turn_sweep``, ``v_turn_m_s``);
* ``moods``: fields of :class:`~model_export.world.driving.Moods` for every driver;
* ``class_moods``: per vehicle type, Moods fields on top of ``moods`` (``CLASS_MOODS``);
* ``class_mix``: the share of each vehicle type among a site's vehicles (``DEFAULT_CLASS_MIX``, summing to 1).

Sample-to-sample noise is large (samples of one vehicle overlap; ±0.1 m on the junction figures between two
100-site worlds), so compare settings on the same sites and look for changes well above it.

``python -m model_export.world.calibrate_behaviour --sites 100 --set '{"classes": {"pickup": {"accel_use": [0.35, 0.6]}}}'``
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import multiprocessing
import tempfile
from collections.abc import Sequence
from concurrent.futures import ProcessPoolExecutor
from pathlib import Path
from typing import Any

import numpy as np

CALIBRATION_SEED = 1000
_KINEMATICS = ("speed_turn", "speed_through", "accel_long", "accel_lat_p95", "yaw_rate_max", "jerk_p95")


def apply_overrides(overrides: dict[str, Any]) -> None:
    """Set the driver model's parameters in this process (see the module docstring); unknown keys raise."""
    from model_export.world import driving

    unknown = set(overrides) - {"classes", "moods", "class_moods", "class_mix"}
    if unknown:
        raise ValueError(f"unknown override groups {sorted(unknown)}; known: classes, moods, class_moods, class_mix")

    def tuples(kw: dict[str, Any]) -> dict[str, Any]:
        return {k: tuple(v) if isinstance(v, list) else v for k, v in kw.items()}

    if "moods" in overrides:
        driving.MOODS = dataclasses.replace(driving.MOODS, **tuples(overrides["moods"]))
    for vtype, kw in overrides.get("class_moods", {}).items():
        driving.CLASS_MOODS[vtype] = dataclasses.replace(driving.MOODS, **tuples(kw))
    if "class_mix" in overrides:
        mix = {str(k): float(v) for k, v in overrides["class_mix"].items()}
        if set(mix) - set(driving.VEHICLE_CLASSES) or abs(sum(mix.values()) - 1.0) > 1e-6 or min(mix.values()) < 0:
            raise ValueError(f"class_mix {mix} must give shares ≥ 0 of {sorted(driving.VEHICLE_CLASSES)} summing to 1")
        driving.DEFAULT_CLASS_MIX.clear()
        driving.DEFAULT_CLASS_MIX.update(mix)
    for vtype, kw in overrides.get("classes", {}).items():
        if vtype not in driving.VEHICLE_CLASSES:
            raise ValueError(f"unknown vehicle type {vtype!r}; known: {sorted(driving.VEHICLE_CLASSES)}")
        driving.VEHICLE_CLASSES[vtype] = dataclasses.replace(driving.VEHICLE_CLASSES[vtype], **tuples(kw))


def _site(args: tuple[str, int, float, int, dict[str, Any], str]) -> tuple[str, dict[str, np.ndarray],
                                                                         dict[str, np.ndarray]]:
    """One site: its map written to ``folder``, its tracks, its samples (no rasters)."""
    sid, sseed, duration_s, n_vehicles, overrides, folder = args
    apply_overrides(overrides)
    from model_export.data.dataset import ExtractConfig, extract_samples
    from model_export.data.feeds import FeedMix
    from model_export.generate import DEFAULT_DEGRADED_SHARE, site_job

    out = Path(folder)
    _, cols = site_job(sid, sseed, duration_s, n_vehicles, None, out, out)
    raw = extract_samples(cols, ExtractConfig(feeds=FeedMix(share=DEFAULT_DEGRADED_SHARE), feed_seed=0))
    return sid, raw.arrays, cols


#: The sample arrays ``--save-samples`` keeps, with ``near_junction`` (the predictability figures' junction mask).
SAVED_ARRAYS = ("history", "history_len", "future", "vehicle", "degraded", "pose")


def calibrate(overrides: dict[str, Any], n_sites: int = 100, seed: int = CALIBRATION_SEED, workers: int = 2,
              duration_s: float = 40.0, n_vehicles: int = 10, save_samples: Path | None = None) -> dict[str, Any]:
    """Figures of the module docstring for ``n_sites`` sites of world ``seed`` under ``overrides``; with
    ``save_samples``, the samples' :data:`SAVED_ARRAYS` and junction mask go to that ``.npz`` (for a closer look)."""
    from model_export.generate import site_ids
    from model_export.world.calibration import calibration_table
    from model_export.world.predictability import figures, junction_mask
    from service.maps import load_maps_dir

    apply_overrides(overrides)  # checked here too, before any worker starts
    with tempfile.TemporaryDirectory(prefix="mmp-calibrate-") as folder:
        jobs = [(sid, sseed, duration_s, n_vehicles, overrides, folder) for sid, sseed in site_ids(n_sites, seed)]
        if workers <= 1:
            res = [_site(j) for j in jobs]
        else:
            with ProcessPoolExecutor(workers, mp_context=multiprocessing.get_context("spawn")) as pool:
                res = list(pool.map(_site, jobs))
        maps = load_maps_dir(Path(folder))
    arrays = {k: np.concatenate([a[k] for _, a, _ in res]) for k in res[0][1]}
    site_of = np.concatenate([np.full(len(a["t"]), sid) for sid, a, _ in res])
    near = junction_mask(arrays["pose"], site_of, maps)
    if save_samples is not None:
        saved: dict[str, Any] = {"near_junction": near, **{k: arrays[k] for k in SAVED_ARRAYS}}
        np.savez_compressed(save_samples, **saved)
    out: dict[str, Any] = {"sites": n_sites, "seed": seed, "overrides": overrides, **figures(arrays, near)}
    tracks = {k: np.concatenate([c[k] for _, _, c in res]) for k in res[0][2]}
    out["pickup_kinematics"] = {r.key: {"generated": [round(v, 3) for v in r.generated], "reference": r.reference,
                                        "within": r.ok}
                                for r in calibration_table(tracks) if r.vehicle_type == "pickup" and r.key in _KINEMATICS}
    return out


def main(argv: Sequence[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="python -m model_export.world.calibrate_behaviour", description=__doc__,
                                 formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--sites", type=int, default=100)
    ap.add_argument("--seed", type=int, default=CALIBRATION_SEED, help="world seed (the default dataset is seed 0)")
    ap.add_argument("--workers", type=int, default=2)
    ap.add_argument("--set", default="{}", help="overrides, JSON (see above)")
    ap.add_argument("--save-samples", type=Path, default=None, metavar="NPZ",
                    help="also write the samples (history, future, vehicle, degraded, pose) and their junction mask")
    args = ap.parse_args(argv)
    try:
        overrides = json.loads(args.set)
        apply_overrides(overrides)
    except (json.JSONDecodeError, ValueError, TypeError) as e:
        ap.error(f"--set {args.set!r}: {e}")
    print(json.dumps(calibrate(overrides, args.sites, args.seed, args.workers, save_samples=args.save_samples),
                     indent=1))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
