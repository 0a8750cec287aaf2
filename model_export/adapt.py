"""``python -m model_export.adapt``: make the shipped model a mine's own, from its maps and (optionally) its logs.

    python -m model_export.adapt --maps MAPS_DIR [--tracks LOGS.parquet|.csv] [--base models/default.pt] \\
        --out models/my-mine.onnx [--sim-share 0.5] [--budget-min 25] [--epochs 4] [--force] \\
        [--report-dir reports/adapt-my-mine] [--seed 0] [--work DIR]

1. **Training data.** With maps only, the generator's drivers drive on the mine's own maps (the road network is
   read from each map, :func:`model_export.data.realgeom.simulate_maps`). With ``--tracks`` (the tracks format:
   CSV or Parquet, site frame or lon/lat, :mod:`model_export.world.tracks_io`), the logs are the data, optionally
   mixed with simulated driving on the same maps (``--sim-share``: the share of the training samples that are
   simulated; simulated samples are only ever trained on).
2. **Held-out rule.** Each vehicle-day (site, track, UTC day) is cut by time: its first 70 % trains, the next 10 %
   picks the epoch and fits the probability temperature, its last 20 % is held out
   (:func:`model_export.data.dataset.split_by_time`). A window (history and future) lies wholly on one side of a
   cut or is dropped. Never a random split: overlapping windows of one vehicle would leak into the held-out part.
3. **Fine-tuning** from the base checkpoint (``models/default.pt``, beside the shipped ONNX file): its weights,
   normalisation and config are kept (:class:`model_export.training.train.TrainConfig` ``init_from``), peak
   learning rate 3e-4 (a tenth of the from-scratch rate), warm-up + cosine, the best validation epoch kept, then
   the temperature refitted on validation (:mod:`model_export.training.calibrate`).
4. **Report.** Base vs adapted vs the physics baselines (EKF = CTRA, constant velocity, CTRV) on the held-out
   part, with the figures of ``python -m model_export.evaluation.evaluate`` (:func:`~model_export.evaluation.evaluate.evaluate_set`):
   ``REPORT_DIR/report.md`` and ``report.json``, with counts, the held-out rule, timings and the gate's decision.
   Both models are scored as ONNX files run by onnxruntime: the base's file beside its checkpoint (when its
   sha256 is the checkpoint's ``onnx_sha256``, else the checkpoint itself) and the adapted file as it would ship.
5. **Export gate.** The adapted model is exported only if it beats the base on the held-out part (lower minADE,
   minFDE no higher, :func:`gate`); otherwise nothing is written, the exit status is 3 and stderr says why.
   ``--force`` exports anyway and says so in the report and in the file's metadata. The file carries the
   metadata contract of :mod:`service.model` (its held-out evaluation under ``evaluation.mine``), is loaded
   back with :func:`service.model.load_model` and checked against torch, and ``<out>.pt`` (its base checkpoint)
   is written beside it, so a later adaptation can start from it.
6. **Budget.** ``--budget-min`` bounds the whole run: training gets what is left after the data and the base's
   evaluation, less a reserve for the rest (measured on the base's evaluation). Progress bars throughout.

Exit status: 0 exported, 3 refused by the gate, 2 bad input.
"""

from __future__ import annotations

import argparse
import hashlib
import json
import math
import os
import shutil
import sys
import tempfile
import time
from collections.abc import Sequence
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import torch

from model_export.data.dataset import (
    ExtractConfig,
    RawSamples,
    content_hash,
    extract_samples,
    split_by_time,
    write_samples,
)
from model_export.data.feeds import FeedMix
from model_export.data.realgeom import simulate_maps
from model_export.data.samples import SPLITS, SampleSet
from model_export.evaluation.evaluate import Prediction, evaluate_set, predict_model, score, set_context
from model_export.export import (
    PARITY_TOL_M,
    base_checkpoint_path,
    build_metadata,
    evaluation_summary,
    export_onnx,
    parity,
    write_base_checkpoint,
    write_model,
)
from model_export.generate import DEFAULT_DEGRADED_SHARE
from model_export.training.calibrate import calibrate
from model_export.training.network import load_checkpoint
from model_export.training.train import TrainConfig, train
from model_export.world.tracks_io import read_tracks, write_tracks
from service.maps import SiteMap, load_maps_dir
from service.raster import get_preset

VERSION = "1"
#: Shares of each vehicle-day's time span: train before the first cut, validation between, held out after.
CUTS = (0.7, 0.8)
#: Fine-tuning defaults (measured in reports/adapt.md § Learning rate): a tenth of the from-scratch peak rate.
DEFAULT_LR = 3e-4
DEFAULT_EPOCHS = 4
DEFAULT_BUDGET_MIN = 25.0
#: Simulated track ids start here, so they never meet a log's (factorised) track ids on the same site.
SIM_TRACK_BASE = 1 << 30
EXIT_REFUSED = 3
WARMUP_FRAC = 0.1
#: Seconds per sample of a torch forward pass on 2 CPU cores (the temperature fit), pessimistic, for the budget.
TORCH_EVAL_S_PER_SAMPLE = 0.008
MIN_HELD_OUT = 20


@dataclass
class AdaptConfig:
    """One adaptation run (the CLI's arguments)."""

    maps: Path
    out: Path
    tracks: Path | None = None
    base: Path = Path("models/default.pt")
    #: Share of the training samples that are simulated on the maps. Maps only: 1 (all data simulated).
    sim_share: float | None = None
    sim_duration_s: float = 1800.0
    sim_vehicles: int = 16
    budget_min: float = DEFAULT_BUDGET_MIN
    epochs: int = DEFAULT_EPOCHS
    lr: float = DEFAULT_LR
    batch: int = 64
    max_val_samples: int = 3000
    stride_s: float = 1.0
    seed: int = 0
    force: bool = False
    report_dir: Path | None = None
    work: Path | None = None
    name: str | None = None
    version: str | None = None
    threads: int = 2
    progress: bool = True

    def __post_init__(self) -> None:
        if self.sim_share is None:
            self.sim_share = 1.0 if self.tracks is None else 0.0
        if not 0.0 <= self.sim_share <= 1.0:
            raise ValueError(f"--sim-share must be in [0, 1], got {self.sim_share!r}")
        if self.tracks is None and self.sim_share != 1.0:
            raise ValueError("--sim-share needs --tracks: with maps only, every sample is simulated")
        if not self.budget_min > 0 or self.epochs < 1 or not self.lr > 0:
            raise ValueError("--budget-min and --lr must be > 0 and --epochs >= 1")
        if self.sim_duration_s <= 0 or self.sim_vehicles < 1:
            raise ValueError("--sim-duration-s must be > 0 and --sim-vehicles >= 1")


@dataclass(frozen=True)
class GateDecision:
    """Whether the adapted model is exported, and why."""

    beats_base: bool
    export: bool
    forced: bool
    reason: str


def gate(base: dict[str, Any], adapted: dict[str, Any], force: bool = False) -> GateDecision:
    """The export gate on the held-out rows (``minADE``, ``minFDE``) of the base and the adapted model: the adapted
    model beats the base when its minADE is lower and its minFDE no higher. Only a model that beats the base
    is exported, unless ``force``."""
    d_ade = adapted["minADE"] - base["minADE"]
    d_fde = adapted["minFDE"] - base["minFDE"]
    beats = bool(d_ade < 0.0 and d_fde <= 0.0)
    figures = (f"held-out minADE {base['minADE']:.3f} → {adapted['minADE']:.3f} m ({d_ade / base['minADE']:+.1%}), "
               f"minFDE {base['minFDE']:.3f} → {adapted['minFDE']:.3f} m ({d_fde / base['minFDE']:+.1%})")
    if beats:
        return GateDecision(True, True, False, f"the adapted model beats the base: {figures}")
    why = "minADE is not lower" if d_ade >= 0.0 else "minFDE is higher"
    if force:
        return GateDecision(False, True, True, f"exported with --force although it does not beat the base ({why}): {figures}")
    return GateDecision(False, False, False, f"not exported: the adapted model does not beat the base ({why}): {figures}")


# ------------------------------------------------------------------------------------------------ data


@dataclass
class MineData:
    """The samples folder of one adaptation and what went into it."""

    folder: Path
    meta: dict[str, Any]
    sources: dict[str, Any] = field(default_factory=dict)


def _log(msg: str, progress: bool) -> None:
    if progress:
        print(msg, file=sys.stderr, flush=True)


def _int_track_ids(cols: dict[str, np.ndarray]) -> int:
    """Replace the track ids by integers 0..n−1 (string ids allowed in the tracks format) in place; returns n."""
    keys = np.char.add(np.char.add(np.asarray(cols["site_id"]).astype(str), "\x1f"), np.asarray(cols["track_id"]).astype(str))
    uniq, inv = np.unique(keys, return_inverse=True)
    cols["track_id"] = inv.astype(np.int64)
    return int(len(uniq))


def _simulate(sites: dict[str, SiteMap], cfg: AdaptConfig, work: Path) -> dict[str, np.ndarray]:
    """Simulated driving on the maps, written in the tracks format and read back through the public reader."""
    tracks, _ = simulate_maps(sites, duration_s=cfg.sim_duration_s, n_vehicles=cfg.sim_vehicles, seed=cfg.seed,
                              progress=cfg.progress)
    if not len(tracks["t"]):
        raise ValueError(f"the simulation on {cfg.maps} produced no tracks (no drivable network in the maps?)")
    path = write_tracks(tracks, work / "simulated_tracks.parquet")
    return read_tracks(path, projections={k: v.projection for k, v in sites.items()})


def build_mine_samples(cfg: AdaptConfig, sites: dict[str, SiteMap], spec_name: str, work: Path,
                       timings: dict[str, float]) -> MineData:
    """Samples of the mine split by time (module docstring, 1 and 2) → ``work/samples/<preset>/``."""
    spec = get_preset(spec_name)
    # Logs are taken as logged; simulated histories are degraded as fleet feeds send them (as the base was trained).
    log_cfg = ExtractConfig.for_spec(spec, stride_s=cfg.stride_s, feed_seed=cfg.seed)
    sim_cfg = ExtractConfig.for_spec(spec, stride_s=cfg.stride_s, feeds=FeedMix(share=DEFAULT_DEGRADED_SHARE),
                                     feed_seed=cfg.seed)
    sources: dict[str, Any] = {}
    hashed = sorted(Path(sm.source) for sm in sites.values())
    t0 = time.perf_counter()
    if cfg.tracks is not None:
        # a gap in a log is no error: windows across it are skipped at extraction, the vehicle-day stays one
        cols = read_tracks(cfg.tracks, projections={k: v.projection for k, v in sites.items()}, max_gap_s=math.inf)
        unknown = sorted(set(np.unique(cols["site_id"]).tolist()) - set(sites))
        if unknown:
            raise ValueError(f"{cfg.tracks}: sites without a map in {cfg.maps}: {unknown}")
        n_tracks = _int_track_ids(cols)
        timings["read logs"] = time.perf_counter() - t0
        t0 = time.perf_counter()
        raw_logs = extract_samples(cols, log_cfg)
        parts, held_out = split_by_time(raw_logs, cols, log_cfg, CUTS)
        timings["extract + split"] = time.perf_counter() - t0
        sources["logs"] = {"file": str(cfg.tracks), "rows": int(len(cols["t"])), "tracks": n_tracks,
                           "hours": _hours(cols), "samples": len(raw_logs), "degraded_share": 0.0}
        hashed.insert(0, cfg.tracks)
        raw = raw_logs
        if cfg.sim_share and cfg.sim_share > 0:
            t0 = time.perf_counter()
            sim = _simulate(sites, cfg, work)
            sim["track_id"] = np.asarray(sim["track_id"], dtype=np.int64) + SIM_TRACK_BASE
            timings["simulate"] = time.perf_counter() - t0
            t0 = time.perf_counter()
            raw_sim = extract_samples(sim, sim_cfg)
            n_log_train = len(parts["train"])
            want = len(raw_sim) if cfg.sim_share >= 1.0 else int(round(n_log_train * cfg.sim_share / (1.0 - cfg.sim_share)))
            rng = np.random.default_rng(cfg.seed)
            pick = np.sort(rng.choice(len(raw_sim), size=min(want, len(raw_sim)), replace=False))
            raw = RawSamples.concat([raw_logs, raw_sim.subset(pick)])
            train_idx = parts["train"] if cfg.sim_share < 1.0 else np.zeros(0, dtype=np.int64)
            parts["train"] = np.concatenate([train_idx, len(raw_logs) + np.arange(len(pick))])
            timings["extract + split"] += time.perf_counter() - t0
            sources["simulation"] = {"duration_s": cfg.sim_duration_s, "vehicles_per_site": cfg.sim_vehicles,
                                     "samples": len(raw_sim), "used_for_training": int(len(pick)),
                                     "share_of_training": len(pick) / max(1, len(parts["train"])),
                                     "degraded_share": DEFAULT_DEGRADED_SHARE}
    else:
        sim = _simulate(sites, cfg, work)
        timings["simulate"] = time.perf_counter() - t0
        t0 = time.perf_counter()
        raw = extract_samples(sim, sim_cfg)
        parts, held_out = split_by_time(raw, sim, sim_cfg, CUTS)
        timings["extract + split"] = time.perf_counter() - t0
        sources["simulation"] = {"duration_s": cfg.sim_duration_s, "vehicles_per_site": cfg.sim_vehicles,
                                 "rows": int(len(sim["t"])), "tracks": int(len(np.unique(sim["track_id"]))),
                                 "hours": _hours(sim), "samples": len(raw), "degraded_share": DEFAULT_DEGRADED_SHARE}
        hashed.insert(0, work / "simulated_tracks.parquet")
    dataset_hash = content_hash(hashed, {"adapt": VERSION, "seed": cfg.seed, "sim_share": cfg.sim_share,
                                         "sim": [cfg.sim_duration_s, cfg.sim_vehicles], "stride_s": cfg.stride_s})
    t0 = time.perf_counter()
    meta = write_samples(raw, parts, sites, work / "samples", spec, log_cfg, seed=cfg.seed, dataset_hash=dataset_hash,
                         progress=cfg.progress, extra_meta={"split_rule": held_out, "sources": sources})
    timings["render samples"] = time.perf_counter() - t0
    return MineData(work / "samples" / spec.name, meta, sources)


def _hours(cols: dict[str, np.ndarray], max_gap_s: float = 2.0) -> float:
    """Vehicle-hours of logged driving: the time between consecutive states of a track, gaps over ``max_gap_s``
    left out (rows sorted by site, track and time, as :func:`~model_export.world.tracks_io.read_tracks` returns them)."""
    t = np.asarray(cols["t"], dtype=np.float64)
    same = (np.asarray(cols["site_id"])[1:] == np.asarray(cols["site_id"])[:-1]) & \
        (np.asarray(cols["track_id"])[1:] == np.asarray(cols["track_id"])[:-1])
    dt = np.diff(t)
    return round(float(dt[same & (dt <= max_gap_s)].sum()) / 3600.0, 2)


# ------------------------------------------------------------------------------------------------ run


def _budget_left(t_start: float, cfg: AdaptConfig) -> float:
    return cfg.budget_min * 60.0 - (time.perf_counter() - t_start)


def adapt(cfg: AdaptConfig, argv: Sequence[str] | None = None) -> dict[str, Any]:
    """The whole run (module docstring); returns the report's JSON document (``exit_status`` 0 or 3).
    ``ValueError`` for bad input (nothing written then but what is under ``cfg.work``)."""
    t_start = time.perf_counter()
    out = cfg.out
    if out.suffix != ".onnx":
        raise ValueError(f"--out {out}: the model file must end in .onnx")
    if base_checkpoint_path(out).resolve() == cfg.base.resolve():
        raise ValueError(f"--out {out}: its checkpoint {base_checkpoint_path(out)} would overwrite the base {cfg.base}")
    if cfg.work is None:
        with tempfile.TemporaryDirectory(prefix="adapt-") as d:
            return _adapt(cfg, argv, t_start, Path(d))
    cfg.work.mkdir(parents=True, exist_ok=True)
    return _adapt(cfg, argv, t_start, cfg.work)


def _adapt(cfg: AdaptConfig, argv: Sequence[str] | None, t_start: float, work: Path) -> dict[str, Any]:
    torch.set_num_threads(cfg.threads)
    timings: dict[str, float] = {}
    report_dir = cfg.report_dir or Path("reports") / f"adapt-{cfg.out.stem}"
    _, base_mcfg, base_extra = load_checkpoint(cfg.base)
    side = base_extra.get("served_drive_side") or base_mcfg.drive_side
    preset = base_mcfg.raster_preset
    if get_preset(preset).size_px != base_mcfg.raster_size_px:
        raise ValueError(f"{cfg.base}: raster preset {preset} is not the {base_mcfg.raster_size_px} px the model takes")
    sites = load_maps_dir(cfg.maps)
    if not sites:
        raise ValueError(f"{cfg.maps}: no site maps (*.geojson)")
    data = build_mine_samples(cfg, sites, preset, work, timings)
    counts = {s: data.meta["counts"][s]["samples"] for s in SPLITS}
    _log(f"samples: {counts} ({data.meta['split_rule']['rule']})", cfg.progress)
    if counts["test"] < MIN_HELD_OUT or counts["val"] < 2:
        raise ValueError(f"too little data: {counts['test']} held-out and {counts['val']} validation samples "
                         f"(need >= {MIN_HELD_OUT} and >= 2); give longer logs or a longer --sim-duration-s")
    if counts["train"] < cfg.batch:
        raise ValueError(f"too little data: {counts['train']} training samples, fewer than one batch of {cfg.batch}")
    test = SampleSet.load(data.folder, "test")

    # The base on the held-out part, before training: its figures for the gate, its time for the budget.
    t0 = time.perf_counter()
    ctx = set_context("mine", test, sites)
    t_ctx = time.perf_counter() - t0
    t0 = time.perf_counter()
    base_file = base_model_file(cfg.base, base_extra)
    base_pred = Prediction("base", *predict_model(base_file, test, drive_side=side, progress=cfg.progress))
    t_pred = time.perf_counter() - t0
    t0 = time.perf_counter()
    score(base_pred, ctx)
    t_score = time.perf_counter() - t0
    timings["evaluate base"] = t_ctx + t_pred + t_score

    # Training gets what is left of the budget less a reserve for the rest: the temperature (torch on validation),
    # the export, the adapted model's prediction on the held-out part (as long as the base's) and scoring five methods.
    n_val = min(counts["val"], cfg.max_val_samples)
    reserve = 1.3 * (n_val * TORCH_EVAL_S_PER_SAMPLE + t_pred + 5 * t_score) + 60.0
    train_budget_s = _budget_left(t_start, cfg) - reserve
    over_budget = train_budget_s < 60.0
    train_budget_s = max(train_budget_s, 60.0)
    _log(f"training: at most {cfg.epochs} epochs or {train_budget_s / 60:.1f} min, peak lr {cfg.lr:g}", cfg.progress)
    run_dir = work / "train"
    if run_dir.exists():
        shutil.rmtree(run_dir)
    tcfg = TrainConfig(data=str(data.folder), out=str(run_dir), modes=base_mcfg.modes, width_mult=base_mcfg.width_mult,
                       hidden=base_mcfg.hidden, batch=cfg.batch, lr=cfg.lr, warmup_frac=WARMUP_FRAC, epochs=cfg.epochs,
                       budget_min=train_budget_s / 60.0, seed=cfg.seed, threads=cfg.threads,
                       max_val_samples=cfg.max_val_samples, progress=cfg.progress, raster_preset=preset,
                       drive_side=side, init_from=str(cfg.base))
    t0 = time.perf_counter()
    summary = train(tcfg)
    timings["train"] = time.perf_counter() - t0

    t0 = time.perf_counter()
    adapted_path = work / "adapted.pt"
    calibration = calibrate(run_dir / "best.pt", data.folder, adapted_path, max_samples=cfg.max_val_samples)
    timings["calibrate"] = time.perf_counter() - t0

    # Export to ONNX first: the held-out figures are those of the file that would ship.
    t0 = time.perf_counter()
    model, mcfg, extra = load_checkpoint(adapted_path)
    name = cfg.name or f"mtp-m{mcfg.modes}-{mcfg.raster_preset}-{cfg.out.stem}"
    version = cfg.version or time.strftime("%Y.%m.%d")
    plain = work / "adapted.plain.onnx"
    export_onnx(model, plain, test.spec)
    staged = work / "adapted.onnx"
    lm = write_model(plain, staged, _metadata(model, extra, test, data, name, version, side, {}))
    par = parity(model, lm, test, min(256, len(test)))
    if par["max_abs_traj_m"] > PARITY_TOL_M:
        raise RuntimeError(f"onnxruntime and torch differ by {par['max_abs_traj_m']:.2e} m > {PARITY_TOL_M} m")
    timings["export"] = time.perf_counter() - t0

    t0 = time.perf_counter()
    res = evaluate_set(ctx, {"adapted": staged}, side, given=[base_pred], progress=cfg.progress)
    timings["evaluate adapted"] = time.perf_counter() - t0
    rows = {r["method"]: r for r in res["rows"]}
    decision = gate(rows["base"], rows["adapted"], cfg.force)
    print(decision.reason, file=sys.stderr, flush=True)

    doc: dict[str, Any] = {
        "kind": "adaptation", "version": VERSION, "command": ["python", "-m", "model_export.adapt", *(argv or [])],
        "date_utc": time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime()),
        "machine": {"cpus": os.cpu_count(), "torch_threads": cfg.threads},
        "config": {k: (str(v) if isinstance(v, Path) else v) for k, v in asdict(cfg).items()},
        "base": {"checkpoint": str(cfg.base), "evaluated": str(base_file), "onnx_sha256": base_extra.get("onnx_sha256"),
                 "drive_side": side, "raster_preset": preset},
        "maps": sorted(sites), "mode": ("logs" if cfg.tracks is not None else "maps only")
        + (" + simulation" if cfg.tracks is not None and cfg.sim_share else ""),
        "data": {"samples": counts, "held_out": data.meta["split_rule"], "sources": data.sources,
                 "skipped": data.meta["skipped"], "dataset_hash": data.meta["dataset_hash"]},
        "training": {**{k: summary.get(k) for k in ("epochs", "steps", "elapsed_s", "best_epoch", "best_val", "stop_reason")},
                     "lr": cfg.lr, "epochs_max": cfg.epochs, "budget_s": round(train_budget_s, 1),
                     "over_budget": over_budget, "calibration": calibration},
        "evaluation": {k: v for k, v in res.items() if k != "figures"},
        "gate": asdict(decision),
        "export": None,
    }
    if decision.export:
        t0 = time.perf_counter()
        final = work / cfg.out.name
        lm = write_model(plain, final, _metadata(model, extra, test, data, name, version, side,
                                                 _evaluation(res, decision, doc)))
        cfg.out.parent.mkdir(parents=True, exist_ok=True)
        tmp_out = cfg.out.with_name(cfg.out.name + ".tmp")
        shutil.copyfile(final, tmp_out)
        tmp_out.replace(cfg.out)
        pt = write_base_checkpoint(model, base_checkpoint_path(cfg.out), lm.sha256, extra, side)
        doc["export"] = {"path": str(cfg.out), "name": name, "version": version, "sha256": lm.sha256,
                         "bytes": cfg.out.stat().st_size, "parity": par, "checkpoint": str(pt),
                         "checkpoint_bytes": pt.stat().st_size, "forced": decision.forced}
        timings["export"] += time.perf_counter() - t0
    doc["timings_s"] = {k: round(v, 1) for k, v in timings.items()}
    doc["total_s"] = round(time.perf_counter() - t_start, 1)
    doc["within_budget"] = doc["total_s"] <= cfg.budget_min * 60.0
    doc["exit_status"] = 0 if decision.export else EXIT_REFUSED
    write_report(doc, report_dir)
    return doc


def base_model_file(base: Path, extra: dict[str, Any]) -> Path:
    """What the base is evaluated with: the ONNX file beside its checkpoint when it is the file the checkpoint
    was exported to (``onnx_sha256``; onnxruntime runs it several times faster than torch), else the checkpoint."""
    onnx = base.with_suffix(".onnx")
    if onnx.is_file() and extra.get("onnx_sha256") == hashlib.sha256(onnx.read_bytes()).hexdigest():
        return onnx
    return base


def _evaluation(res: dict[str, Any], decision: GateDecision, doc: dict[str, Any]) -> dict[str, Any]:
    """The metadata's ``evaluation`` of an adapted model: evaluate's summary of its held-out set under ``mine`` (the
    baselines and this model; :mod:`service.accuracy` reads this model's row as its offline figures), the base's
    row and the gate's decision under ``adaptation``."""
    summary = evaluation_summary({"miss_threshold_m": 2.0, "raster_preset": doc["base"]["raster_preset"], "test": res})
    mine = summary.pop("test")
    rows = mine["rows"]
    mine["rows"] = [r for r in rows if r["method"] != "base"]
    mine.update(samples=res["samples"], held_out=doc["data"]["held_out"]["rule"])
    return {**summary, "mine": mine, "adaptation": {
        "base": {"checkpoint": doc["base"]["checkpoint"], "onnx_sha256": doc["base"]["onnx_sha256"],
                 "mine": next(r for r in rows if r["method"] == "base")},
        "beats_base": decision.beats_base, "forced": decision.forced, "gate": decision.reason,
        "mode": doc["mode"], "samples": doc["data"]["samples"]}}


def _metadata(model: Any, extra: dict[str, Any], test: SampleSet, data: MineData, name: str, version: str,
              side: str | None, evaluation: dict[str, Any]) -> Any:
    """:func:`model_export.export.build_metadata` for an adapted model (training data: the mine's)."""
    train_extra: dict[str, Any] = {k: extra[k] for k in ("epoch", "best_val", "train_config") if k in extra}
    meta = build_metadata(model, test.spec, data.meta, name=name, version=version, evaluation=evaluation,
                          train_extra=train_extra, drive_side=side)
    meta.training_data["generator"] = "model_export.adapt"
    meta.training_data["sources"] = data.sources
    return meta


# ------------------------------------------------------------------------------------------------ report


def write_report(doc: dict[str, Any], report_dir: Path) -> Path:
    """``report_dir/report.json`` (the whole document) and ``report.md``."""
    from model_export.evaluation.eval_report import set_tables

    report_dir.mkdir(parents=True, exist_ok=True)
    (report_dir / "report.json").write_text(json.dumps(doc, indent=2, default=float))
    ev = doc["evaluation"]
    rows = {r["method"]: r for r in ev["rows"]}
    b, a, e = rows["base"], rows["adapted"], rows["ekf"]
    d = doc["data"]
    tr = doc["training"]
    lines = [f"# Adaptation to {', '.join(doc['maps'])}", "",
             f"`{' '.join(doc['command'])}` ({doc['date_utc']}, {doc['machine']['cpus']} CPUs, "
             f"{doc['machine']['torch_threads']} torch threads).", "",
             f"**Gate:** {doc['gate']['reason']}." + (" **Exported with --force.**" if doc["gate"]["forced"] else ""), ""]
    if doc["export"]:
        x = doc["export"]
        lines += [f"Exported `{x['path']}` ({x['name']} {x['version']}, {x['bytes'] / 1e6:.1f} MB, sha256 "
                  f"`{x['sha256'][:16]}`, loaded by `service.model.load_model`, torch/onnxruntime max difference "
                  f"{x['parity']['max_abs_traj_m']:.1e} m) and its checkpoint `{x['checkpoint']}`.", ""]
    else:
        lines += ["No model file was written.", ""]
    lines += ["## Held-out data: base vs adapted vs EKF", "",
              "| | base | adapted | EKF |", "|---|---|---|---|"]
    for key, label in (("minADE", "minADE (m)"), ("minFDE", "minFDE (m)"), ("miss_rate", "miss rate (FDE > 2 m)"),
                       ("top1_ADE", "top-1 ADE (m)"), ("over_ekf_minADE", "minADE / EKF")):
        lines.append(f"| {label} | {b[key]:.3f} | {a[key]:.3f} | {e[key]:.3f} |")
    lines += ["", f"{ev['samples']} held-out samples on {len(ev['sites'])} site(s). All methods, every figure of "
              "`python -m model_export.evaluation.evaluate`:", ""]
    lines += set_tables(ev)
    src = d["sources"]
    lines += ["", "## Data", "", f"Mode: {doc['mode']}. Held-out rule: {d['held_out']['rule']} "
              f"({d['held_out']['vehicle_days']} vehicle-days, {d['held_out']['dropped_at_cuts']} windows dropped at the cuts).", "",
              "| split | samples |", "|---|---|"] + [f"| {s} | {n} |" for s, n in d["samples"].items()] + [""]
    if "logs" in src:
        lg = src["logs"]
        lines.append(f"- logs `{lg['file']}`: {lg['rows']} rows, {lg['tracks']} tracks, {lg['hours']} vehicle-hours, "
                     f"{lg['samples']} samples (as logged)")
    if "simulation" in src:
        sm = src["simulation"]
        used = f", {sm['used_for_training']} used for training ({sm['share_of_training']:.0%} of it)" \
            if "used_for_training" in sm else ""
        lines.append(f"- simulated driving on the maps: {sm['duration_s']:g} s × {sm['vehicles_per_site']} vehicles per "
                     f"site, {sm['samples']} samples{used}; {sm['degraded_share']:.0%} of histories degraded as fleet feeds send them")
    lines += ["", "## Training", "",
              f"From `{doc['base']['checkpoint']}` (its weights, normalisation and config), peak lr {tr['lr']:g}, warm-up + "
              f"cosine, at most {tr['epochs_max']} epochs or {tr['budget_s'] / 60:.1f} min: {tr['epochs']} epochs "
              f"({tr['steps']} steps, stopped by {tr['stop_reason']}), best validation epoch {tr['best_epoch']} "
              f"(val minADE {(tr['best_val'] or {}).get('min_ade', float('nan')):.3f} m); temperature refitted on "
              f"validation: T = {tr['calibration']['temperature']:.3f} (ECE {tr['calibration']['ece_before']:.3f} → "
              f"{tr['calibration']['ece_after']:.3f})." + (" The data and evaluation left under a minute of the budget "
                                                            "for training: it got one." if tr["over_budget"] else ""),
              "", "## Timings", "", "| stage | s |", "|---|---|"]
    lines += [f"| {k} | {v:.1f} |" for k, v in doc["timings_s"].items()]
    lines += [f"| **total** | **{doc['total_s']:.1f}** |", "",
              f"Budget {doc['config']['budget_min']:g} min: {'met' if doc['within_budget'] else '**exceeded**'}.", ""]
    path = report_dir / "report.md"
    path.write_text("\n".join(lines))
    return path


# ------------------------------------------------------------------------------------------------ CLI


def parse_args(argv: Sequence[str] | None) -> AdaptConfig:
    d = AdaptConfig(maps=Path("."), out=Path("x.onnx"))
    ap = argparse.ArgumentParser(prog="python -m model_export.adapt", description=__doc__,
                                 formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--maps", required=True, type=Path, help="the mine's maps folder (one <site_id>.geojson per site)")
    ap.add_argument("--tracks", type=Path, default=None,
                    help="the mine's logs in the tracks format (.parquet or .csv; site frame or lon/lat)")
    ap.add_argument("--base", type=Path, default=d.base, help="base checkpoint (default: %(default)s)")
    ap.add_argument("--out", required=True, type=Path, help="the adapted model file to write (.onnx; <out>.pt beside it)")
    ap.add_argument("--sim-share", type=float, default=None,
                    help="with --tracks: share of the training samples simulated on the maps (default 0)")
    ap.add_argument("--sim-duration-s", type=float, default=d.sim_duration_s, help="simulated seconds per site")
    ap.add_argument("--sim-vehicles", type=int, default=d.sim_vehicles, help="simulated vehicles per site")
    ap.add_argument("--budget-min", type=float, default=d.budget_min, help="wall-clock budget of the whole run, minutes")
    ap.add_argument("--epochs", type=int, default=d.epochs, help="at most this many epochs (the budget may stop earlier)")
    ap.add_argument("--lr", type=float, default=d.lr, help="peak learning rate of the fine-tuning")
    ap.add_argument("--batch", type=int, default=d.batch)
    ap.add_argument("--max-val", type=int, default=d.max_val_samples, help="validate on at most this many samples")
    ap.add_argument("--stride-s", type=float, default=d.stride_s, help="seconds between samples of a track")
    ap.add_argument("--seed", type=int, default=d.seed)
    ap.add_argument("--force", action="store_true", help="export even if the adapted model does not beat the base")
    ap.add_argument("--report-dir", type=Path, default=None, help="default: reports/adapt-<out name>")
    ap.add_argument("--work", type=Path, default=None,
                    help="keep the samples, runs and checkpoints here (default: a temporary folder, removed)")
    ap.add_argument("--name", default=None, help="model name in the metadata (default mtp-m<M>-<preset>-<out name>)")
    ap.add_argument("--version", default=None, help="model version in the metadata (default: today, YYYY.MM.DD)")
    ap.add_argument("--threads", type=int, default=d.threads)
    ap.add_argument("--no-progress", action="store_true")
    a = ap.parse_args(argv)
    return AdaptConfig(maps=a.maps, out=a.out, tracks=a.tracks, base=a.base, sim_share=a.sim_share,
                       sim_duration_s=a.sim_duration_s, sim_vehicles=a.sim_vehicles, budget_min=a.budget_min,
                       epochs=a.epochs, lr=a.lr, batch=a.batch, max_val_samples=a.max_val, stride_s=a.stride_s,
                       seed=a.seed, force=a.force, report_dir=a.report_dir, work=a.work, name=a.name,
                       version=a.version, threads=a.threads, progress=not a.no_progress)


def main(argv: Sequence[str] | None = None) -> int:
    """CLI entry point; returns the exit status (0 exported, 3 refused by the gate, 2 bad input)."""
    args = list(sys.argv[1:] if argv is None else argv)
    try:
        cfg = parse_args(args)
        doc = adapt(cfg, args)
    except ValueError as e:
        print(f"error: {e}", file=sys.stderr)
        return 2
    where = Path(doc["config"]["report_dir"] or Path("reports") / f"adapt-{cfg.out.stem}")
    print(json.dumps({"gate": doc["gate"], "export": doc["export"], "report": str(where / "report.md"),
                      "total_s": doc["total_s"]}, indent=2, default=float))
    return int(doc["exit_status"])


if __name__ == "__main__":
    raise SystemExit(main())
