"""``python -m model_export.evaluation.evaluate``: the paper's Table 1 and what a planner's engineers need beside it.

On the held-out **test sites** of a dataset (and, with ``--real DIR``, side by side on a real-geometry set built
by :mod:`model_export.data.realgeom`), for the physics baselines — EKF (CTRA), constant velocity, constant turn rate
(CTRV) — and every ``--model NAME=PATH``:

* **Table 1**: minADE, minFDE (m), miss rate (best mode's final error > 2 m, Argoverse), brier-minFDE;
* **Waymo-style** miss rate and soft mAP at 3 s and 6 s (lateral / longitudinal thresholds scaled by the
  initial speed, :mod:`model_export.evaluation.metrics`);
* **calibration**: a reliability diagram of the top mode's probability against how often it is the best mode,
  and its ECE;
* **breakdowns**: per horizon (2, 4, 6 s), per vehicle type, per place (junction / pad / bend / road,
  :mod:`model_export.evaluation.places`), per input quality of the split as fed (clean / degraded history), per manoeuvre
  and drive side; **junction coverage** (some mode takes the branch the vehicle took);
* the share of modes off drivable ground, raw and after the service's filter (:func:`service.decode.decode`);
* with ``--feeds``: the same windows re-fed at each input quality (:mod:`model_export.data.feedclass`), minADE per
  class and against clean 2 Hz;
* with ``--stability``: top-mode shifts under 1 cm / 1 mrad perturbations and between predictions 0.5 s apart
  (:mod:`model_export.evaluation.stability`).

Writes ``OUT/evaluation.json`` and ``OUT/evaluation.md`` (:mod:`model_export.evaluation.eval_report`) with PNGs.

Example::

    python -m model_export.evaluation.evaluate --data data/default --real data/real-jiangtong --feeds --stability \\
        --model mtp_m5=models/default.onnx --out reports
"""

from __future__ import annotations

import argparse
import json
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Any

import cv2
import numpy as np
import numpy.typing as npt

from model_export.data.samples import MANOEUVRES, VEHICLE_TYPES, SampleSet, model_inputs
from model_export.evaluation import metrics
from model_export.evaluation.baselines import constant_turn_rate, constant_velocity, ekf_ctra
from model_export.evaluation.places import PLACES, SiteNodes, classify_places, junction_coverage, site_nodes
from service.decode import decode
from service.drive_side import mirror_agent_xy
from service.geometry import agent_to_site_batch
from service.maps import SiteMap, load_maps_dir
from service.raster import DEFAULT_PRESET
from service.render import draw_modes, encode_png

if TYPE_CHECKING:
    from model_export.training.network import MTPNet
    from service.model import LoadedModel


HORIZONS_S = (2.0, 4.0, 6.0)
WAYMO_TIMES_S = (3.0, 6.0)
BASELINES = ("ekf", "constant_velocity", "ctrv")
#: Issue 13's targets (M = 5 model against the EKF on the same samples).
TARGETS: dict[str, Any] = {"test": {"over_ekf_max": 0.35, "miss_rate_max": 0.15, "junction_coverage_min": 0.8},
           "real": {"over_ekf_max": 0.40, "miss_rate_max": 0.25},
           "ece_max": 0.05, "fleet_over_clean_max": 1.10, "perturbation_shift_median_max_m": 0.02,
           "perturbation_flips_max": 0.02}


@dataclass
class Prediction:
    """One method's output on a split: trajectories (N, M, H, 2) agent frame m, probabilities (N, M)."""

    method: str
    traj: npt.NDArray[np.float64]
    probs: npt.NDArray[np.float64]


def _batches(n: int, batch: int, progress: bool, desc: str) -> Any:
    """range(0, n, batch), under a progress bar when ``progress``."""
    it = range(0, n, batch)
    if not progress:
        return it
    from tqdm import tqdm

    return tqdm(it, desc=desc, unit="batch", mininterval=1.0)


def onnx_predict(
    lm: "LoadedModel", ds: SampleSet, n: int | None = None, batch: int = 128, drive_side: str | None = "model",
    progress: bool = False,
) -> tuple[npt.NDArray[np.float32], npt.NDArray[np.float32]]:
    """A loaded ONNX model over the first ``n`` (default all) samples of ``ds`` → (trajectories, probabilities).

    ``drive_side`` as in :func:`predict_model` ("model" = the metadata's; None = every sample as rendered).
    """
    n = len(ds) if n is None else min(n, len(ds))
    mirror = ds.mirror_mask(lm.metadata.drive_side if drive_side == "model" else drive_side)
    trajs, probs = [], []
    for i in _batches(n, batch, progress, f"predict {lm.path.name}"):
        raster, state, mask = model_inputs(ds, np.arange(i, min(n, i + batch)), mirror)
        t, p = lm.session.run(["trajectories", "probabilities"], {"raster": raster, "state": state})
        trajs.append(mirror_agent_xy(t, mask) if mask is not None else t)
        probs.append(p)
    return np.concatenate(trajs), np.concatenate(probs)


def predict_model(
    path: Path, ds: SampleSet, batch: int = 128, drive_side: str | None = "model", progress: bool = False
) -> tuple[npt.NDArray[np.float64], npt.NDArray[np.float64]]:
    """Run a ``.onnx`` file (through the service's loader) or a torch checkpoint over ``ds``, in the real world.

    ``drive_side``: the traffic side the model is fed, "model" = its own (ONNX metadata, checkpoint config);
    samples from other-side sites go in mirrored and come out mirrored back, as in the service.
    """
    if path.suffix == ".onnx":
        from service.model import load_model

        lm = load_model(path, intra_op_threads=2)
        if lm.metadata.raster_spec != ds.spec:
            raise ValueError(f"{path}: raster spec {lm.metadata.raster_spec.name} differs from the data's {ds.spec.name}")
        t, p = onnx_predict(lm, ds, batch=batch, drive_side=drive_side, progress=progress)
        return t.astype(np.float64), p.astype(np.float64)
    import torch

    from model_export.training.network import load_checkpoint

    torch.set_num_threads(2)
    model, cfg, _ = load_checkpoint(path)
    if cfg.raster_size_px != ds.spec.size_px:
        raise ValueError(f"{path}: trained on {cfg.raster_size_px} px rasters, the data has {ds.spec.size_px} px")
    with torch.no_grad():
        t, p = predict(model, ds, batch=batch, drive_side=drive_side, progress=progress, desc=f"predict {path.name}")
    return t.astype(np.float64), p.astype(np.float64)


def predict(
    model: "MTPNet", ds: SampleSet, batch: int = 256, max_samples: int | None = None, drive_side: str | None = "model",
    progress: bool = False, desc: str = "predict",
) -> tuple[npt.NDArray[np.float32], npt.NDArray[np.float32]]:
    """Run a torch model over a split → (trajectories (N, M, H, 2) agent m, probabilities (N, M)), in the real world.

    ``drive_side``: the traffic side the model is fed ("model": its ``config.drive_side``); samples
    from other-side sites go in mirrored and their outputs are mirrored back.
    """
    import torch

    was_training = model.training
    model.eval()
    side = model.config.drive_side if drive_side == "model" else drive_side
    mirror = ds.mirror_mask(side)
    n = len(ds) if max_samples is None else min(len(ds), max_samples)
    dev = next(model.parameters()).device
    trajs, probs = [], []
    with torch.no_grad():
        for i in _batches(n, batch, progress, desc):
            idx = np.arange(i, min(i + batch, n))
            r, s, mask = model_inputs(ds, idx, mirror)
            t, _, p = model(torch.from_numpy(r).to(dev), torch.from_numpy(s).to(dev))
            tn = t.cpu().numpy()
            trajs.append(mirror_agent_xy(tn, mask) if mask is not None else tn)
            probs.append(p.cpu().numpy())
    model.train(was_training)
    m, h = model.config.modes, model.config.horizon_steps
    if not trajs:
        return np.zeros((0, m, h, 2), np.float32), np.zeros((0, m), np.float32)
    return np.concatenate(trajs), np.concatenate(probs)


STATIONARY_SPEED_MPS = 0.5  # at or below this newest speed a sample counts as stationary in the ECE split


def validation_metrics(model: "MTPNet", ds: SampleSet, batch: int = 256, max_samples: int | None = None) -> dict[str, Any]:
    """The training loop's validation: :func:`model_export.evaluation.metrics.summarise` (minADE, minFDE, miss rate,
    brier-minFDE, top-1) of :func:`predict` on (the first ``max_samples`` of) ``ds``."""
    traj, probs = predict(model, ds, batch, max_samples)
    gt = np.asarray(ds.arrays["future"][: traj.shape[0]], dtype=np.float64)
    return metrics.summarise(traj, gt, probs)


def baselines(ds: SampleSet) -> list[Prediction]:
    """The physics baselines on ``ds``: EKF (CTRA), constant velocity, constant turn rate (one mode each)."""
    hist = ds.arrays["history"].astype(np.float64)
    pose, h, step = ds.arrays["pose"], ds.horizon_steps, float(ds.meta.get("step_s", 0.5))
    one = np.ones((len(ds), 1))
    return [Prediction("ekf", ekf_ctra(hist, pose, h, step), one),
            Prediction("constant_velocity", constant_velocity(hist, pose, h, step), one),
            Prediction("ctrv", constant_turn_rate(hist, pose, h, step), one)]


def offroad(
    pred: Prediction, ds: SampleSet, sites: dict[str, SiteMap], site_names: list[str]
) -> tuple[npt.NDArray[np.bool_], npt.NDArray[np.float64], npt.NDArray[np.bool_]]:
    """Drivable filter per sample → (drivable (N, M), filtered probabilities (N, M), all_failed (N,))."""
    n, m = pred.probs.shape
    ok = np.ones((n, m), dtype=bool)
    filt = pred.probs.copy()
    failed = np.zeros(n, dtype=bool)
    pose = ds.arrays["pose"]
    site_idx = ds.arrays["site"]
    for s in np.unique(site_idx):
        sel = np.flatnonzero(site_idx == s)
        dec = decode(sites[site_names[int(s)]], pred.traj[sel], pred.probs[sel], pose[sel],
                     ds.arrays["length_m"][sel])  # the service's own decode and filter
        ok[sel], filt[sel], failed[sel] = dec.drivable, dec.probability, dec.all_failed
    return ok, filt, failed


@dataclass
class SetContext:
    """What every method's scoring on one sample set shares: ground truth, places, site nodes."""

    name: str
    ds: SampleSet
    sites: dict[str, SiteMap]
    site_names: list[str]
    gt: npt.NDArray[np.float64]
    place: npt.NDArray[np.int8]
    junction: npt.NDArray[np.int64]
    nodes: dict[int, SiteNodes]


def set_context(name: str, ds: SampleSet, sites: dict[str, SiteMap]) -> SetContext:
    """Places and junction nodes of every sample of ``ds`` (from its sites' maps)."""
    site_names = list(ds.meta["sites"][ds.split])
    place = np.zeros(len(ds), dtype=np.int8)
    junction = np.full(len(ds), -1, dtype=np.int64)
    nodes: dict[int, SiteNodes] = {}
    a = ds.arrays
    for s in np.unique(a["site"]):
        sel = np.flatnonzero(a["site"] == s)
        nodes[int(s)] = site_nodes(sites[site_names[int(s)]])
        place[sel], junction[sel] = classify_places(nodes[int(s)], a["pose"][sel], a["future_site"][sel],
                                                    a["future"][sel].astype(np.float64))
    return SetContext(name, ds, sites, site_names, a["future"].astype(np.float64), place, junction, nodes)


def _group_metrics(pred: Prediction, gt: npt.NDArray[np.float64], groups: dict[str, npt.NDArray[np.bool_]]
                   ) -> dict[str, dict[str, float]]:
    """minADE / minFDE / miss rate / samples per non-empty group."""
    ade = metrics.min_ade(pred.traj, gt)
    fde = metrics.min_fde(pred.traj, gt)
    miss = metrics.miss_rate(pred.traj, gt, metrics.MISS_THRESHOLD_M)
    return {g: {"minADE": float(ade[sel].mean()), "minFDE": float(fde[sel].mean()), "miss_rate": float(miss[sel].mean()),
                "samples": int(sel.sum())} for g, sel in groups.items() if sel.any()}


def per_horizon(pred: Prediction, gt: npt.NDArray[np.float64], step_s: float) -> dict[str, dict[str, float]]:
    """minADE over the first T seconds, minFDE and miss rate at T, for T in :data:`HORIZONS_S`."""
    out = {}
    for t in HORIZONS_S:
        k = int(round(t / step_s))
        if k > gt.shape[1]:
            continue
        s = metrics.summarise(pred.traj[:, :, :k], gt[:, :k], threshold_m=metrics.MISS_THRESHOLD_M)
        out[f"{t:g}s"] = {"minADE": s["min_ade"], "minFDE": s["min_fde"], "miss_rate": s["miss_rate"], "samples": s["n"]}
    return out


def score(pred: Prediction, ctx: SetContext) -> dict[str, Any]:
    """Every figure of one method on one sample set (see the module docstring)."""
    ds, gt = ctx.ds, ctx.gt
    step_s = float(ds.meta.get("step_s", 0.5))
    s = metrics.summarise(pred.traj, gt, pred.probs, threshold_m=metrics.MISS_THRESHOLD_M)
    ok, filt, failed = offroad(pred, ds, ctx.sites, ctx.site_names)
    n, m = ok.shape
    top_off = ~ok[np.arange(n), np.argmax(filt, axis=1)]
    speed = ds.arrays["state"][:, 0].astype(np.float64)
    man = ds.arrays["manoeuvre"]
    row: dict[str, Any] = {
        "method": pred.method, "modes": int(m), "samples": int(n),
        "minADE": s["min_ade"], "minFDE": s["min_fde"], "miss_rate": s["miss_rate"],
        "brier_minFDE": s["brier_min_fde"], "top1_ADE": s["top1_ade"],
        "offroad_modes_raw": float((~ok).mean()),
        "offroad_modes_filtered": float(((~ok) & (filt > 0)).sum() / max(1, n * m)),
        "top_mode_offroad_after_filter": int((top_off & ~failed).sum()),
        "all_modes_offroad_samples": int(failed.sum()),
    }
    for t in WAYMO_TIMES_S:
        k = int(round(t / step_s)) - 1
        if k < gt.shape[1]:
            row[f"waymo_miss_rate_{t:g}s"] = float(metrics.waymo_miss_rate(pred.traj, gt, speed, k, t).mean())
            row[f"soft_mAP_{t:g}s"] = metrics.soft_map(pred.traj, pred.probs, gt, speed, k, t, buckets=man)
    calib = metrics.top_mode_calibration(pred.traj, pred.probs, gt) if m > 1 else None
    row["ece"] = calib["ece"] if calib else None
    # the same split by the newest speed: among a stopped vehicle's near-identical modes "the best one" is close to a
    # coin flip, so a set with many vehicles waiting reads as miscalibrated even where the moving ones are not
    motion = {"moving": speed > STATIONARY_SPEED_MPS, "stationary": speed <= STATIONARY_SPEED_MPS}
    row["ece_by_motion"] = {label: {"samples": int(mask.sum()), "ece": metrics.top_mode_calibration(
        pred.traj[mask], pred.probs[mask], gt[mask])["ece"] if mask.any() else None}
        for label, mask in motion.items()} if calib else None
    has = np.zeros(n, dtype=bool)
    hit = np.zeros(n, dtype=bool)
    site_idx = ds.arrays["site"]
    pred_site = agent_to_site_batch(pred.traj, ds.arrays["pose"])
    for si, nodes in ctx.nodes.items():
        sel = np.flatnonzero((site_idx == si) & (ctx.junction >= 0))
        if len(sel):
            has[sel], hit[sel] = junction_coverage(nodes, ctx.junction[sel], ds.arrays["pose"][sel],
                                                   ds.arrays["future_site"][sel], pred_site[sel])
    row["junction_coverage"] = float(hit[has].mean()) if has.any() else None
    row["junction_samples"] = int(has.sum())
    degraded = ds.arrays["degraded"].astype(bool) if "degraded" in ds.arrays else np.zeros(n, dtype=bool)
    breakdowns = {
        "horizon": per_horizon(pred, gt, step_s),
        "vehicle": _group_metrics(pred, gt, {v: ds.arrays["vehicle"] == i for i, v in enumerate(VEHICLE_TYPES)}),
        "place": _group_metrics(pred, gt, {p: ctx.place == i for i, p in enumerate(PLACES)}),
        "input": _group_metrics(pred, gt, {"clean": ~degraded, "degraded": degraded}),
        "manoeuvre": _group_metrics(pred, gt, {g: np.isin(man, [MANOEUVRES.index(x) for x in names]) for g, names in
                                               {"straight": ["straight"], "turns": ["left", "right", "u_turn"],
                                                "stops": ["stop"]}.items()}),
        "drive_side": _group_metrics(pred, gt, {side: ds.sample_drive_sides() == side for side in ("right", "left")}),
    }
    return {"row": row, "breakdowns": breakdowns, "calibration": calib, "drivable": ok}


def figures(preds: list[Prediction], ds: SampleSet, oks: dict[str, npt.NDArray[np.bool_]], out_dir: Path,
            n_fig: int = 6, seed: int = 0, prefix: str = "sample") -> list[str]:
    """Paper-style panels: per sample, one panel per method (raster, ground truth green, modes by probability)."""
    out_dir.mkdir(parents=True, exist_ok=True)
    man = ds.arrays["manoeuvre"]
    rng = np.random.default_rng(seed)
    picks: list[int] = []
    for name in ("left", "right", "straight", "u_turn", "stop"):
        cand = np.flatnonzero(man == MANOEUVRES.index(name))
        picks += [int(i) for i in rng.choice(cand, size=min(2 if name in ("left", "right") else 1, cand.size), replace=False)]
    files = []
    gt_all = ds.arrays["future"].astype(np.float64)
    for i in picks[:n_fig]:
        panels = []
        for p in preds:
            img = draw_modes(np.asarray(ds.rasters[i]), ds.spec, p.traj[i], p.probs[i], oks[p.method][i], gt_all[i], scale=3)
            cv2.putText(img, p.method, (6, 18), cv2.FONT_HERSHEY_SIMPLEX, 0.55, (0, 0, 0), 1, cv2.LINE_AA)
            panels.append(img)
        fn = f"{prefix}_{i}_{MANOEUVRES[int(man[i])]}.png"
        (out_dir / fn).write_bytes(encode_png(np.concatenate(panels, axis=1)))
        files.append(fn)
    return files


def evaluate_set(ctx: SetContext, models: dict[str, Path], drive_side: str | None, fig_dir: Path | None = None,
                 given: Sequence[Prediction] = (), progress: bool = False) -> dict[str, Any]:
    """Baselines and models on one sample set → rows, breakdowns, calibration tables, figure files.

    ``given``: predictions already made on ``ctx.ds`` (e.g. a model run before another was trained), scored
    after the baselines and before ``models``."""
    preds = baselines(ctx.ds) + list(given)
    for name, path in models.items():
        traj, probs = predict_model(path, ctx.ds, drive_side=drive_side, progress=progress)
        preds.append(Prediction(name, traj, probs))
    scored = {p.method: score(p, ctx) for p in preds}
    by = {k: v["row"] for k, v in scored.items()}
    for r in by.values():
        r["over_ekf_minADE"] = r["minADE"] / by["ekf"]["minADE"]
    figs: list[str] = []
    if fig_dir is not None:
        shown = [p for p in preds if p.method in ("ekf", *[g.method for g in given], *models)]
        figs = figures(shown, ctx.ds, {k: v["drivable"] for k, v in scored.items()}, fig_dir, prefix=ctx.name)
    return {"name": ctx.name, "samples": len(ctx.ds), "sites": ctx.site_names,
            "dataset_hash": ctx.ds.meta.get("dataset_hash", ""), "rows": list(by.values()),
            "breakdowns": {k: v["breakdowns"] for k, v in scored.items()},
            "calibration": {k: v["calibration"] for k, v in scored.items() if v["calibration"] is not None},
            "places": {p: int((ctx.place == i).sum()) for i, p in enumerate(PLACES)}, "figures": figs}


def read_set_tracks(data: Path, sites: dict[str, SiteMap]) -> dict[str, npt.NDArray[Any]] | None:
    """The tracks a sample set was cut from (``data/tracks.parquet`` or ``.csv``), site frame; None if absent."""
    from model_export.world.tracks_io import read_tracks

    tracks = next((p for p in (data / "tracks.parquet", data / "tracks.csv") if p.is_file()), None)
    return None if tracks is None else read_tracks(tracks, projections={k: v.projection for k, v in sites.items()})


def feed_classes(cols: dict[str, npt.NDArray[Any]] | None, ds: SampleSet, sites: dict[str, SiteMap],
                 models: dict[str, Path], drive_side: str | None, max_samples: int = 3000) -> dict[str, Any]:
    """minADE per input-quality class (:mod:`model_export.data.feedclass`) on the same windows, and against clean 2 Hz."""
    from model_export.data.feedclass import FEED_CLASSES, feed_class_sets

    if cols is None:
        raise ValueError("no tracks.parquet / tracks.csv beside the samples to re-feed the windows from")
    sets = feed_class_sets(cols, sites, list(ds.meta["sites"][ds.split]), ds.spec, max_samples=max_samples)
    out: dict[str, Any] = {"classes": list(FEED_CLASSES), "samples": len(next(iter(sets.values()))), "methods": {}}
    for name, fs in sets.items():
        gt = fs.arrays["future"].astype(np.float64)
        preds = baselines(fs)[:1]
        for mname, path in models.items():
            traj, probs = predict_model(path, fs, drive_side=drive_side)
            preds.append(Prediction(mname, traj, probs))
        for pr in preds:
            s = metrics.summarise(pr.traj, gt, threshold_m=metrics.MISS_THRESHOLD_M)
            out["methods"].setdefault(pr.method, {})[name] = {"minADE": s["min_ade"], "minFDE": s["min_fde"],
                                                              "miss_rate": s["miss_rate"]}
    for d in out["methods"].values():
        for name in d:
            d[name]["over_clean"] = d[name]["minADE"] / d["clean_2hz"]["minADE"]
    out["anchor"] = anchor_errors(sets)
    fleet = out["anchor"].get("fleet")
    # the floor the fleet feed's position noise alone sets, over each model's clean minADE (the check and the report):
    # the error of the better origin at hand, the raster's anchor or the EKF's filtered position
    out["fleet_floor_over_clean"] = {m: fleet_floor_m(fleet) / d["clean_2hz"]["minADE"] for m, d in out["methods"].items()
                                     if m != "ekf"} if fleet and "clean_2hz" in out["methods"].get("ekf", {}) else {}
    return out


def fleet_floor_m(errors: dict[str, float]) -> float:
    """The origin error a feed leaves (one class of :func:`anchor_errors`), m: the better of the raster's anchor and
    the EKF's filtered position."""
    return min(errors["filtered_m"], errors.get("anchor_m", float("inf")))


def anchor_errors(sets: dict[str, SampleSet]) -> dict[str, dict[str, float]]:
    """Per input-quality class: how far from where the vehicle really is (the clean 2 Hz class's logged newest
    position, same windows) the newest position lies, mean metres: as reported (``reported_m``), as the agent frame's
    origin (``anchor_m``: the sample's ``pose``, the raster spec's anchor) and after the EKF has filtered the whole
    history (``filtered_m``). Every mode starts from the origin and the future is scored where the vehicle really goes,
    so a predictor that knew each future movement exactly, relative to the vehicle, would still score about
    ``anchor_m`` of minADE, and about ``filtered_m`` with the EKF's origin: the better of the two is the floor a noisy
    feed sets (:func:`fleet_floor_m`)."""
    from model_export.evaluation.baselines import ekf_filter

    if "clean_2hz" not in sets:
        return {}
    truth = sets["clean_2hz"].arrays["history"][:, -1, 1:3].astype(np.float64)  # the newest row, as logged
    out: dict[str, dict[str, float]] = {}

    def off(xy: npt.NDArray[np.float64]) -> float:
        return float(np.hypot(*(xy - truth).T).mean()) if len(truth) else float("nan")

    for name, fs in sets.items():
        state, _, _ = ekf_filter(fs.arrays["history"].astype(np.float64))
        out[name] = {"reported_m": off(fs.arrays["history"][:, -1, 1:3].astype(np.float64)),
                     "anchor_m": off(fs.arrays["pose"][:, :2].astype(np.float64)),
                     "filtered_m": off(state[:, :2])}
    return out


def stability_figures(cols: dict[str, npt.NDArray[Any]] | None, ds: SampleSet, sites: dict[str, SiteMap], model: Path,
                      drive_side: str | None, n: int = 2000, consecutive_sites: int = 8) -> dict[str, Any]:
    """:mod:`model_export.evaluation.stability` on the split: perturbations, and predictions 0.5 s apart on a few sites."""
    from model_export.data.feedclass import feed_class_sets
    from model_export.evaluation import stability

    def run(s: SampleSet) -> tuple[npt.NDArray[np.float64], npt.NDArray[np.float64]]:
        return predict_model(model, s, drive_side=drive_side)

    names = list(ds.meta["sites"][ds.split])
    out = {"perturbation": stability.perturbation(ds, sites, names, run, n=n)}
    if cols is not None:
        sub = names[:consecutive_sites]
        half = feed_class_sets(cols, sites, sub, ds.spec, classes=["clean_2hz"], stride_s=0.5)["clean_2hz"]
        out["consecutive"] = stability.consecutive(half, run, step_s=0.5)
    return out


def checks(res: dict[str, Any], model: str) -> dict[str, Any]:
    """Issue 13's targets for ``model`` (the M = 5 candidate) → {name: {value, target, met}}."""
    out: dict[str, Any] = {}

    def put(name: str, value: float | None, target: float, le: bool = True) -> None:
        if value is None:
            return
        out[name] = {"value": value, "target": target, "met": bool(value <= target if le else value >= target)}

    for key, tgt in (("test", TARGETS["test"]), ("real", TARGETS["real"])):
        part = res.get(key)
        if not part:
            continue
        row = next((r for r in part["rows"] if r["method"] == model), None)
        if row is None:
            continue
        put(f"{key}: minADE / EKF", row["over_ekf_minADE"], tgt["over_ekf_max"])
        put(f"{key}: miss rate", row["miss_rate"], tgt["miss_rate_max"])
        if "junction_coverage_min" in tgt:
            put(f"{key}: junction coverage", row["junction_coverage"], tgt["junction_coverage_min"], le=False)
        put(f"{key}: top-mode ECE", row["ece"], TARGETS["ece_max"])
        fc = res.get(f"feeds_{key}", {}).get("methods", {}).get(model)
        if fc:
            put(f"{key}: fleet feed minADE / clean 2 Hz", fc["fleet"]["over_clean"], TARGETS["fleet_over_clean_max"])
            floor = res[f"feeds_{key}"].get("fleet_floor_over_clean", {}).get(model)
            if floor is not None:  # the floor the feed's noise alone sets (anchor_errors): above the target, unreachable
                put(f"{key}: fleet feed position floor / clean 2 Hz", floor, TARGETS["fleet_over_clean_max"])
    st = res.get("stability", {}).get("perturbation")
    if st:
        for case in ("translate_1cm", "rotate_1mrad"):
            put(f"perturbation {case}: median endpoint shift (m)", st[case]["endpoint_shift_median_m"],
                TARGETS["perturbation_shift_median_max_m"])
            put(f"perturbation {case}: top-mode flips", st[case]["top_mode_flips"], TARGETS["perturbation_flips_max"])
    return out


def _load(data: Path, preset: str, split: str, max_samples: int | None) -> tuple[SampleSet, dict[str, SiteMap]]:
    ds = SampleSet.load(data / "samples" / preset, split)
    if max_samples is not None and max_samples < len(ds):
        ds = SampleSet(ds.split, ds.spec, ds.meta, {k: v[:max_samples] for k, v in ds.arrays.items()},
                       ds.rasters[:max_samples], ds.folder)
    return ds, load_maps_dir(data / "maps")


def measured(command: str) -> dict[str, str]:
    """When, on what and by which command a report's figures were measured (its ``measured`` line)."""
    import datetime
    import os
    import platform

    return {"date_utc": datetime.datetime.now(datetime.UTC).strftime("%Y-%m-%d %H:%M UTC"),
            "machine": f"{os.cpu_count()} CPU cores, {platform.machine()}, {platform.system()}", "command": command}


def evaluate(data: Path, preset: str, models: dict[str, Path], report_dir: Path, max_samples: int | None = None,
             drive_side: str | None = "model", real: Path | None = None, feeds: bool = False, stability: bool = False,
             max_feed_samples: int = 3000, candidate: str = "mtp_m5", command: str | None = None,
             split: str = "test") -> dict[str, Any]:
    """Everything of the module docstring; writes ``report_dir/evaluation.{json,md}`` and figures. ``command``: the
    command line that asked for it, recorded with the date and the machine (:func:`measured`). ``split``: the
    split of ``data`` scored (``val`` to compare choices without looking at the test split)."""
    from model_export.evaluation.eval_report import write_report

    report_dir.mkdir(parents=True, exist_ok=True)
    fig_dir = report_dir / "figures"
    res: dict[str, Any] = {"measured": measured(command or "model_export.evaluation.evaluate.evaluate(...)"),
                           "raster_preset": preset, "miss_threshold_m": metrics.MISS_THRESHOLD_M, "drive_side": drive_side,
                           "models": {k: str(v) for k, v in models.items()}, "targets": TARGETS, "split": split}
    if split != "test":
        res["set_titles"] = {"test": f"{split} split of {data.name}"}
    parts = [("test", data)] + ([("real", real)] if real is not None else [])
    for key, folder in parts:
        ds, sites = _load(folder, preset, split if key == "test" else "test", max_samples)
        # no pictures of the real-geometry set: a real mine's mask may come without a licence to redistribute
        res[key] = evaluate_set(set_context(key, ds, sites), models, drive_side, fig_dir if key == "test" else None)
        res[key]["site_drive_sides"] = dict(zip(res[key]["sites"], ds.site_drive_sides()))
        want_stability = stability and key == "test" and candidate in models
        cols = read_set_tracks(folder, sites) if (feeds and models) or want_stability else None  # read once
        if feeds and models:
            res[f"feeds_{key}"] = feed_classes(cols, ds, sites, models, drive_side, max_feed_samples)
        if want_stability:
            res["stability"] = stability_figures(cols, ds, sites, models[candidate], drive_side)
    res["checks"] = checks(res, candidate)
    (report_dir / "evaluation.json").write_text(json.dumps(res, indent=2))
    write_report(res, report_dir)
    return res


def main(argv: Sequence[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="python -m model_export.evaluation.evaluate", description=__doc__,
                                 formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--data", required=True, type=Path, help="dataset folder (with maps/ and samples/)")
    ap.add_argument("--preset", default=DEFAULT_PRESET)
    ap.add_argument("--model", action="append", default=[], help="NAME=PATH (.pt checkpoint or .onnx), e.g. mtp_m5=models/default.onnx")
    ap.add_argument("--real", type=Path, default=None, help="a real-geometry set (python -m model_export.data.realgeom) to report beside")
    ap.add_argument("--feeds", action="store_true", help="re-feed the windows at each input quality (needs the tracks)")
    ap.add_argument("--stability", action="store_true", help="perturbation and consecutive-prediction stability")
    ap.add_argument("--candidate", default="mtp_m5", help="the model the targets are checked for")
    ap.add_argument("--out", type=Path, default=Path("reports"))
    ap.add_argument("--max-samples", type=int, default=None)
    ap.add_argument("--max-feed-samples", type=int, default=3000)
    ap.add_argument("--drive-side", choices=("model", "right", "left", "none"), default="model",
                    help="traffic side the models are fed (other-side sites mirrored, as the service does): 'model' = "
                         "each model's own (ONNX metadata, checkpoint config); 'none' = every sample as rendered")
    ap.add_argument("--split", choices=("test", "val"), default="test",
                    help="the split of --data scored (val: compare choices without the test split; --real is always test)")
    args = ap.parse_args(argv)
    import shlex
    import sys

    command = " ".join(["python -m model_export.evaluation.evaluate",
                        *(shlex.quote(a) for a in (sys.argv[1:] if argv is None else argv))])
    models: dict[str, Path] = {}
    for spec in args.model:
        name, _, path = spec.partition("=")
        if not path:
            ap.error(f"--model {spec!r} must be NAME=PATH")
        models[name] = Path(path)
    side = None if args.drive_side == "none" else args.drive_side
    res = evaluate(args.data, args.preset, models, args.out, args.max_samples, drive_side=side, real=args.real,
                   feeds=args.feeds, stability=args.stability, max_feed_samples=args.max_feed_samples,
                   candidate=args.candidate, command=command, split=args.split)
    for key in ("test", "real"):
        for r in res.get(key, {}).get("rows", []):
            print(f"{key:4s} {r['method']:18s} minADE {r['minADE']:.3f}  minFDE {r['minFDE']:.3f}  miss {r['miss_rate']:.3f}  "
                  f"/EKF {r['over_ekf_minADE']:.3f}")
    print(json.dumps(res["checks"], indent=1))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
