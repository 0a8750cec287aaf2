"""Train the MTP network on pre-rendered samples (:mod:`model_export.data.samples`).

    python -m model_export.training.train --data DATA/samples/cpu96 --out runs/m5            # M = 5, 10 epochs

Design points:

* **Fair budgets.** Training stops when the wall-clock budget (``--budget-min``, training +
  validation time, summed over resumes) or ``--epochs`` runs out, whichever first — at an
  epoch boundary or mid-epoch, always followed by a final validation and checkpoint. So
  M = 1, 2, 3, 5 can be trained with the *same* budget.
* **Schedule.** AdamW, linear warm-up then cosine decay, driven by *progress* =
  max(elapsed / budget, step / (epochs · steps_per_epoch)), so the decay finishes exactly
  when training stops whichever limit bites. ``--schedule constant --lr 1e-4 --angle-threshold 5``
  reproduces the paper (Adam 1e-4, no schedule, best mode within 5° of the true end point). With
  only ``--epochs`` the run is fully deterministic; with a time budget the schedule depends on
  the machine's speed (the price of fairness).
  Default: peak 3e-3, 10 epochs (Table 1's recipe; the learning-rate comparison is in
  ``reports/training.md``).
* **Data.** The raster memmap (N, S, S, 3) uint8 is fancy-indexed with sorted random indices
  per batch (sorted ⇒ sequential reads); no workers. No augmentation: a left/right mirror
  would put vehicles on the wrong side of the road (drive side is part of the site rules).
* **Normalisation** (state mean/std, target scale) comes from the training split and is
  stored in the model's buffers, so the model takes raw SI inputs.
* **Fine-tuning** (``--init CHECKPOINT``, :mod:`model_export.adapt`): the run starts from that checkpoint's
  weights and keeps its whole config, the normalisation buffers included, so the fine-tuned model takes the
  same inputs as the one it started from; give it a lower ``--lr`` than a run from scratch.
* **Outputs** in ``--out``: ``log.jsonl`` (one JSON record per event/epoch), ``last.pt``
  (every epoch; model, optimizer, configs, epoch, best val) and ``best.pt`` (best val minADE).
  ``--resume`` continues from ``last.pt``.
"""

from __future__ import annotations

import argparse
import json
import math
import sys
import time
from collections.abc import Iterator, Sequence
from dataclasses import asdict, dataclass, field, fields
from pathlib import Path
from typing import Any

import numpy as np
import numpy.typing as npt
import torch
from tqdm import tqdm

from model_export.data.samples import SampleSet, model_inputs
from model_export.evaluation.evaluate import validation_metrics
from model_export.training import distributed
from model_export.training.loss import mtp_loss
from model_export.training.network import (
    ModelConfig,
    MTPNet,
    build_model,
    count_parameters,
    load_checkpoint,
    save_checkpoint,
)
from service.drive_side import mirror_agent_xy, mirror_states
from service.raster import RasterSpec, get_preset


@dataclass
class TrainConfig:
    """Training run settings (stored in checkpoints and the log)."""

    data: str = ""
    out: str = ""
    modes: int = 5  # the shipped default
    width_mult: float = 0.5
    hidden: int = 512
    dropout: float = 0.0
    batch: int = 64
    lr: float = 3e-3  # see the module docstring
    weight_decay: float = 1e-4
    schedule: str = "cosine"  # "cosine" (warm-up + cosine to final_lr_frac·lr) or "constant"
    warmup_frac: float = 0.03
    final_lr_frac: float = 0.02
    grad_clip: float = 10.0
    epochs: int | None = 10  # Table 1's recipe: 10 epochs (~40 min alone on 2 cores, ~55 min two at a time)
    budget_min: float | None = None
    seed: int = 0
    alpha: float = 1.0
    #: 180 = every mode competes on ADE (pure min-ADE selection, measured better than the paper's 5° on validation:
    #: reports/training.md § Choices); ``--angle-threshold 5`` is the paper's rule
    angle_threshold_deg: float = 180.0
    stationary_m: float = 0.5
    threads: int = 2
    channels_last: bool = True
    val_batch: int = 256
    max_val_samples: int | None = None
    progress: bool = True
    raster_preset: str | None = None  # None: whatever the data folder holds; else must match
    drive_side: str | None = None  # "right"/"left": train on that traffic side, other-side sites mirrored
    device: str = "cpu"  # "cpu" or "cuda"; under torchrun one process per device (model_export.training.distributed)
    #: Fine-tuning: start from this checkpoint's weights and keep its config — normalisation buffers, temperature,
    #: drive side — instead of a fresh network with statistics of the training split (``--init``).
    init_from: str | None = None
    #: More training data: the ``train`` split of each of these sample folders is appended to ``data``'s (validation
    #: stays ``data``'s), e.g. the read-network driving set of ``docs/world.md`` (``--extra-train``).
    extra_train: list[str] = field(default_factory=list)

    def __post_init__(self) -> None:
        if self.modes < 1:
            raise ValueError(f"modes must be >= 1, got {self.modes!r}")
        if self.batch < 2:
            raise ValueError(f"batch must be >= 2 (BatchNorm), got {self.batch!r}")
        if not self.lr > 0:
            raise ValueError(f"lr must be > 0, got {self.lr!r}")
        if self.schedule not in ("cosine", "constant"):
            raise ValueError(f"schedule must be 'cosine' or 'constant', got {self.schedule!r}")
        if self.epochs is None and self.budget_min is None:
            raise ValueError("give epochs or budget_min (or both); neither means training forever")
        if self.epochs is not None and self.epochs < 1:
            raise ValueError(f"epochs must be >= 1, got {self.epochs!r}")
        if self.budget_min is not None and not self.budget_min > 0:
            raise ValueError(f"budget_min must be > 0 minutes, got {self.budget_min!r}")
        if self.threads < 1:
            raise ValueError(f"threads must be >= 1, got {self.threads!r}")
        if self.drive_side not in (None, "right", "left"):
            raise ValueError(f"drive_side must be 'right', 'left' or None, got {self.drive_side!r}")

    @classmethod
    def from_dict(cls, d: dict[str, Any]) -> "TrainConfig":
        known = {f.name for f in fields(cls)}
        unknown = sorted(set(d) - known)
        if unknown:
            raise ValueError(f"unknown TrainConfig keys {unknown}")
        return cls(**d)


# ------------------------------------------------------------------------------------ data


def normalisation_stats(
    train: SampleSet, mirror: npt.NDArray[np.bool_] | None = None
) -> tuple[tuple[float, float, float], tuple[float, float, float], float]:
    """From the training split as the model sees it (``mirror``: those samples' yaw rates negated):
    state mean (3,), state std (3,) in SI units, and the target scale in metres (RMS of the
    agent-frame future coordinates, floored at 1 m; a mirror does not change it)."""
    state = np.asarray(train.arrays["state"], dtype=np.float64)
    if mirror is not None:
        state = mirror_states(state, mirror)
    fut = np.asarray(train.arrays["future"], dtype=np.float64)
    if state.shape[0] == 0:
        raise ValueError("training split is empty")
    if not np.isfinite(state).all() or not np.isfinite(fut).all():
        raise ValueError("training split has non-finite state or future values")
    mean = state.mean(axis=0)
    std = np.maximum(state.std(axis=0), 1e-3)
    scale = max(float(np.sqrt(np.mean(fut**2))), 1.0)
    return (
        (float(mean[0]), float(mean[1]), float(mean[2])),
        (float(std[0]), float(std[1]), float(std[2])),
        scale,
    )


def batch_indices(n: int, batch: int, rng: np.random.Generator, drop_last: bool = True) -> Iterator[npt.NDArray[np.int64]]:
    """Shuffled batches of sorted indices into [0, n). With ``drop_last`` a short tail is dropped
    (unless it is the only batch)."""
    perm = rng.permutation(n)
    for i in range(0, n, batch):
        idx = perm[i : i + batch]
        if drop_last and len(idx) < batch and i > 0:
            return
        if len(idx) < 2:  # BatchNorm needs 2 samples in training mode
            return
        yield np.sort(idx)


def get_batch(
    ds: SampleSet, idx: npt.NDArray[np.int64], mirror: npt.NDArray[np.bool_] | None = None
) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """(raster uint8 (B,S,S,3), state float32 (B,3), future float32 (B,H,2) agent-frame m) as the model sees them.

    ``mirror`` (:meth:`SampleSet.mirror_mask`): those samples come mirrored, their targets too.
    """
    raster, state, mask = model_inputs(ds, idx, mirror)
    future = np.ascontiguousarray(ds.arrays["future"][idx], dtype=np.float32)
    if mask is not None:
        future = mirror_agent_xy(future, mask)
    return torch.from_numpy(raster), torch.from_numpy(state), torch.from_numpy(future)


# -------------------------------------------------------------------------------- schedule


def lr_at(progress: float, cfg: TrainConfig) -> float:
    """Learning rate at training progress in [0, 1] (warm-up + cosine, or constant)."""
    if cfg.schedule == "constant":
        return cfg.lr
    p = min(max(progress, 0.0), 1.0)
    if cfg.warmup_frac > 0 and p < cfg.warmup_frac:
        return cfg.lr * max(p / cfg.warmup_frac, 0.01)
    q = (p - cfg.warmup_frac) / max(1.0 - cfg.warmup_frac, 1e-9)
    lo = cfg.lr * cfg.final_lr_frac
    return lo + 0.5 * (cfg.lr - lo) * (1.0 + math.cos(math.pi * q))


# -------------------------------------------------------------------------------- training


class _Log:
    def __init__(self, path: Path, enabled: bool = True) -> None:
        self.path = path
        self.enabled = enabled  # under torchrun only rank 0 writes

    def write(self, record: dict[str, Any]) -> None:
        if not self.enabled:
            return
        with self.path.open("a") as f:
            f.write(json.dumps(record, default=float) + "\n")


def _data_hash(ds: SampleSet) -> str | None:
    """The dataset's identity from ``meta.json`` (``dataset_hash``), if recorded."""
    for key in ("dataset_hash", "content_hash", "hash"):
        if key in ds.meta:
            return str(ds.meta[key])
    return None


def _model_config(cfg: TrainConfig, train: SampleSet) -> ModelConfig:
    mean, std, scale = normalisation_stats(train, train.mirror_mask(cfg.drive_side))
    if "step_s" not in train.meta:
        raise ValueError(f"{cfg.data}/meta.json lacks 'step_s' (the future grid spacing, seconds)")
    step_s = float(train.meta["step_s"])
    return ModelConfig(
        modes=cfg.modes,
        horizon_steps=train.horizon_steps,
        step_s=step_s,
        width_mult=cfg.width_mult,
        hidden=cfg.hidden,
        raster_preset=train.spec.name,
        raster_size_px=train.spec.size_px,
        dropout=cfg.dropout,
        state_mean=mean,
        state_std=std,
        target_scale_m=scale,
        drive_side=cfg.drive_side,
    )


def recentred(preset: str | None, spec: RasterSpec) -> bool:
    """Whether raster preset ``preset`` draws exactly as ``spec`` and differs only in its anchor (``RasterSpec.anchor``)
    or in how omitted accel / yaw rate are derived (``derive_*``): a checkpoint trained
    on it may be fine-tuned on (and served with) ``spec``."""
    try:
        old = get_preset(preset or "")
    except ValueError:
        return False
    same = {k: getattr(spec, k) for k in ("name", "anchor", "derive_window_s", "derive_min_states",
                                          "derive_short_window_s", "derive_gamma")}
    return old.model_copy(update=same) == spec


def _init_model(cfg: TrainConfig, train: SampleSet) -> tuple[MTPNet, ModelConfig]:
    """The checkpoint ``cfg.init_from`` to fine-tune: its weights and its config, checked against ``cfg`` and the data."""
    model, mcfg, _ = load_checkpoint(str(cfg.init_from))
    want = {"modes": cfg.modes, "width_mult": cfg.width_mult, "hidden": cfg.hidden, "horizon_steps": train.horizon_steps,
            "step_s": float(train.meta.get("step_s", mcfg.step_s)), "raster_size_px": train.spec.size_px}
    for k, v in want.items():
        if getattr(mcfg, k) != v:
            raise ValueError(f"--init {cfg.init_from}: {k} = {getattr(mcfg, k)!r}, the run needs {v!r}")
    if mcfg.raster_preset != train.spec.name:
        if not recentred(mcfg.raster_preset, train.spec):
            raise ValueError(f"--init {cfg.init_from}: trained on raster preset {mcfg.raster_preset!r}, {cfg.data} holds "
                             f"{train.spec.name!r}")
        mcfg.raster_preset = train.spec.name  # the same drawing, another anchor or derivation: the fine-tune adapts it
    if mcfg.drive_side is None:  # a checkpoint from before drive-side canonicalisation: it was served this side
        mcfg.drive_side = cfg.drive_side
    elif cfg.drive_side != mcfg.drive_side:
        raise ValueError(f"--init {cfg.init_from}: trained for drive side {mcfg.drive_side!r}, the run asks {cfg.drive_side!r}")
    return model, mcfg


def _inherit_drive_side(cfg: TrainConfig) -> None:
    """Fine-tuning without ``--drive-side`` keeps the base checkpoint's traffic side (an explicit other side is
    refused by :func:`_init_model`)."""
    if cfg.init_from is not None and cfg.drive_side is None:
        cfg.drive_side = load_checkpoint(str(cfg.init_from))[1].drive_side


def train(cfg: TrainConfig, resume: bool = False) -> dict[str, Any]:
    """Train per ``cfg``; returns a summary (epochs, steps, elapsed_s, best val metrics, paths)."""
    torch.set_num_threads(cfg.threads)
    _inherit_drive_side(cfg)
    ranks = distributed.setup(cfg.device)
    try:
        return _train(cfg, resume, ranks)
    finally:
        distributed.teardown(ranks)


@dataclass
class _Run:
    """What a run carries from step to step (and through a checkpoint)."""

    out: Path
    log: _Log
    train_ds: SampleSet
    val_ds: SampleSet
    model: MTPNet
    mcfg: ModelConfig
    opt: torch.optim.Optimizer
    stepper: Any  # the model, or its DDP wrapper under torchrun
    steps_per_epoch: int
    epoch: int = 0
    step: int = 0
    elapsed_s: float = 0.0
    best_val: dict[str, Any] | None = None
    best_epoch: int = -1

    def progress(self, cfg: TrainConfig) -> float:
        """max(elapsed / budget, step / total steps): what the schedule is driven by."""
        p = 0.0
        if cfg.budget_min is not None:
            p = max(p, self.elapsed_s / (cfg.budget_min * 60.0))
        if cfg.epochs is not None:
            p = max(p, self.step / (cfg.epochs * self.steps_per_epoch))
        return p

    def out_of_budget(self, cfg: TrainConfig) -> bool:
        return ((cfg.budget_min is not None and self.elapsed_s >= cfg.budget_min * 60.0)
                or (cfg.epochs is not None and self.epoch >= cfg.epochs))


def _train(cfg: TrainConfig, resume: bool, ranks: distributed.Ranks) -> dict[str, Any]:
    """The run as named steps: open (data, model, optimizer, or a resumed checkpoint), then epochs of training,
    validation and checkpoint until the budget or the epochs run out, then the summary."""
    run = _open(cfg, resume, ranks)
    if run.out_of_budget(cfg):
        run.log.write({"event": "end", "reason": "nothing to do: budget/epochs already spent", "epoch": run.epoch})
        return {"epochs": run.epoch, "steps": run.step, "elapsed_s": run.elapsed_s, "best_val": run.best_val,
                "out": str(run.out)}
    stop_reason = ""
    while not run.out_of_budget(cfg):
        stats, stop_reason = _train_epoch(run, cfg, ranks)
        _validate_and_checkpoint(run, cfg, ranks, stats)
        if stop_reason:
            break
    return _finish(run, ranks, stop_reason)


def _open(cfg: TrainConfig, resume: bool, ranks: distributed.Ranks) -> _Run:
    """Load the splits; build the model and optimizer, or restore them (and the progress) from ``last.pt``."""
    out = Path(cfg.out)
    out.mkdir(parents=True, exist_ok=True)
    log = _Log(out / "log.jsonl", enabled=ranks.main)
    train_ds = SampleSet.load_all([cfg.data, *cfg.extra_train], "train")
    val_ds = SampleSet.load(cfg.data, "val")
    if cfg.raster_preset is not None and cfg.raster_preset != train_ds.spec.name:
        raise ValueError(f"raster_preset {cfg.raster_preset!r} but {cfg.data} holds {train_ds.spec.name!r}")
    if len(train_ds) < 2:
        raise ValueError(f"{cfg.data}: training split has {len(train_ds)} samples, need >= 2")
    last = out / "last.pt"
    if not resume and last.exists():
        raise ValueError(f"{last} exists: pass --resume to continue it, or choose a new --out")
    extra: dict[str, Any] = {}
    if resume:
        if not last.is_file():
            raise ValueError(f"--resume: {last} does not exist")
        model, mcfg, extra = load_checkpoint(last)
        old = TrainConfig.from_dict(extra["train_config"])
        for k in ("modes", "width_mult", "hidden", "batch", "seed", "alpha", "angle_threshold_deg", "drive_side",
                  "extra_train"):
            if getattr(old, k) != getattr(cfg, k):
                raise ValueError(f"--resume: {k} = {getattr(cfg, k)!r} differs from the checkpoint's {getattr(old, k)!r}")
        torch.set_rng_state(extra["torch_rng"])
    else:
        torch.manual_seed(cfg.seed)
        if cfg.init_from:
            model, mcfg = _init_model(cfg, train_ds)
        else:
            mcfg = _model_config(cfg, train_ds)
            model = build_model(mcfg)
    model.to(ranks.device)
    model.set_channels_last(cfg.channels_last)
    model.train()
    stepper = distributed.wrap(model, ranks)  # DDP under torchrun: averages the gradients of every rank
    opt = torch.optim.AdamW(model.parameters(), lr=cfg.lr, weight_decay=cfg.weight_decay)
    if resume:
        opt.load_state_dict(extra["optimizer"])
    steps_per_epoch = max(1, len(train_ds) // cfg.batch) if len(train_ds) >= cfg.batch else 1
    run = _Run(out, log, train_ds, val_ds, model, mcfg, opt, stepper, steps_per_epoch)
    if resume:
        run.epoch, run.step, run.elapsed_s = int(extra["epoch"]), int(extra["step"]), float(extra["elapsed_s"])
        run.best_val, run.best_epoch = extra.get("best_val"), int(extra.get("best_epoch", -1))
    log.write({
        "event": "resume" if resume else "start",
        "time": time.time(),
        "train_config": asdict(cfg),
        "model_config": mcfg.to_dict(),
        "raster_spec": train_ds.spec.model_dump(mode="json"),
        "data_hash": _data_hash(train_ds),
        "n_train": len(train_ds),
        "n_val": len(val_ds),
        "parameters": count_parameters(model),
        "steps_per_epoch": steps_per_epoch,
        "ranks": ranks.world,
        "device": str(ranks.device),
        "epoch": run.epoch,
        "step": run.step,
        "elapsed_s": run.elapsed_s,
    })
    return run


def _train_epoch(run: _Run, cfg: TrainConfig, ranks: distributed.Ranks) -> tuple[dict[str, Any], str]:
    """One pass over the training split (or until the budget or the step limit stops it) → (stats, stop reason)."""
    rng = np.random.default_rng([cfg.seed, run.epoch])
    mirror = run.train_ds.mirror_mask(cfg.drive_side)
    total_steps = None if cfg.epochs is None else cfg.epochs * run.steps_per_epoch
    budget_s = None if cfg.budget_min is None else cfg.budget_min * 60.0
    t_epoch = time.perf_counter()
    sums = {"loss": 0.0, "class_loss": 0.0, "regression_loss": 0.0}
    n_batches, n_samples = 0, 0
    partial, stop_reason = False, ""
    bar = tqdm(batch_indices(len(run.train_ds), cfg.batch, rng), total=run.steps_per_epoch, desc=f"epoch {run.epoch}",
               disable=not cfg.progress, leave=False, file=sys.stderr)
    for idx in bar:
        t0 = time.perf_counter()
        lr = lr_at(run.progress(cfg), cfg)
        for g in run.opt.param_groups:
            g["lr"] = lr
        mine = idx[ranks.rank :: ranks.world]  # this rank's slice of the global batch
        raster, state, future = (t.to(ranks.device) for t in get_batch(run.train_ds, mine, mirror))
        traj, logits, _ = run.stepper(raster, state)
        res = mtp_loss(traj, logits, future, cfg.alpha, cfg.angle_threshold_deg, cfg.stationary_m)
        run.opt.zero_grad(set_to_none=True)
        res.loss.backward()
        if cfg.grad_clip > 0:
            torch.nn.utils.clip_grad_norm_(run.model.parameters(), cfg.grad_clip)
        run.opt.step()
        run.step += 1
        n_batches += 1
        n_samples += len(idx)  # the global batch: every rank trains on its slice of it
        sums["loss"] += res.loss.item()
        sums["class_loss"] += res.class_loss.item()
        sums["regression_loss"] += res.regression_loss.item()
        run.elapsed_s += time.perf_counter() - t0
        bar.set_postfix(loss=f"{res.loss.item():.3f}", ade=f"{res.regression_loss.item():.2f}", lr=f"{lr:.1e}")
        if budget_s is not None and distributed.any_rank(run.elapsed_s >= budget_s, ranks):
            partial = n_batches < run.steps_per_epoch
            stop_reason = "budget"
            break
        if total_steps is not None and run.step >= total_steps:
            stop_reason = "epochs"
            break
    bar.close()
    train_s = time.perf_counter() - t_epoch
    stats = {"partial": partial, "train_s": train_s, "samples_per_s": n_samples / max(train_s, 1e-9),
             **{f"train_{k}": v / max(n_batches, 1) for k, v in sums.items()}}
    return stats, stop_reason


def _validate_and_checkpoint(run: _Run, cfg: TrainConfig, ranks: distributed.Ranks, stats: dict[str, Any]) -> None:
    """Validate (rank 0), count the epoch, log it, write ``last.pt`` (and ``best.pt`` when validation improved)."""
    t_val = time.perf_counter()
    val = (validation_metrics(run.model, run.val_ds, cfg.val_batch, cfg.max_val_samples)
           if len(run.val_ds) and ranks.main else {})
    val_s = time.perf_counter() - t_val
    run.elapsed_s += val_s
    run.epoch += 1
    improved = bool(val) and (run.best_val is None or val["min_ade"] < run.best_val["min_ade"])
    if improved:
        run.best_val, run.best_epoch = val, run.epoch
    record = {
        "event": "epoch",
        "epoch": run.epoch,
        "partial": stats["partial"],
        "step": run.step,
        "lr": lr_at(run.progress(cfg), cfg),
        "elapsed_s": run.elapsed_s,
        "train_s": stats["train_s"],
        "val_s": val_s,
        "samples_per_s": stats["samples_per_s"],
        **{k: v for k, v in stats.items() if k.startswith("train_") and k != "train_s"},
        **{f"val_{k}": v for k, v in val.items()},
        "best_epoch": run.best_epoch,
    }
    run.log.write(record)
    extra = {
        "train_config": asdict(cfg),
        "optimizer": run.opt.state_dict(),
        "epoch": run.epoch,
        "step": run.step,
        "elapsed_s": run.elapsed_s,
        "val": val,
        "best_val": run.best_val,
        "best_epoch": run.best_epoch,
        "raster_spec": run.train_ds.spec.model_dump(mode="json"),
        "data_hash": _data_hash(run.train_ds),
        "torch_rng": torch.get_rng_state(),
    }
    if ranks.main:
        save_checkpoint(run.out / "last.pt", run.model, **extra)
        if improved or not (run.out / "best.pt").exists():
            save_checkpoint(run.out / "best.pt", run.model, **extra)
    distributed.barrier(ranks)
    if cfg.progress and ranks.main:
        print(
            f"epoch {run.epoch}{' (partial)' if stats['partial'] else ''}: loss {record['train_loss']:.3f} "
            f"val minADE {val.get('min_ade', float('nan')):.3f} minFDE {val.get('min_fde', float('nan')):.3f} "
            f"miss {val.get('miss_rate', float('nan')):.3f} [{record['samples_per_s']:.0f} samples/s, "
            f"{run.elapsed_s / 60:.1f} min]",
            file=sys.stderr,
        )


def _finish(run: _Run, ranks: distributed.Ranks, stop_reason: str) -> dict[str, Any]:
    """The summary; under torchrun the ranks' weight digests must agree."""
    summary = {
        "epochs": run.epoch,
        "steps": run.step,
        "elapsed_s": run.elapsed_s,
        "best_val": run.best_val,
        "best_epoch": run.best_epoch,
        "stop_reason": stop_reason or "epochs",
        "out": str(run.out),
    }
    if ranks.distributed:
        digest = distributed.digests(run.model, ranks)
        summary.update(ranks=ranks.world, ranks_identical=len(set(digest)) == 1, weights_sha256=digest[0])
        if not summary["ranks_identical"]:
            run.log.write({"event": "end", **summary})
            raise RuntimeError(f"DDP replicas diverged: weight digests {digest}")
    run.log.write({"event": "end", **summary})
    return summary


def parse_args(argv: Sequence[str] | None) -> tuple[TrainConfig, bool]:
    """The CLI arguments → (the training configuration, whether to resume)."""
    d = TrainConfig()
    ap = argparse.ArgumentParser(prog="python -m model_export.training.train", description=__doc__.split("\n\n")[0])
    ap.add_argument("--data", required=True, help="samples folder, e.g. DATA/samples/cpu96")
    ap.add_argument("--out", required=True, help="run folder, e.g. runs/m5")
    ap.add_argument("--modes", type=int, default=d.modes)
    ap.add_argument("--width", type=float, default=d.width_mult, help="MobileNetV2 width multiplier")
    ap.add_argument("--hidden", type=int, default=d.hidden)
    ap.add_argument("--dropout", type=float, default=d.dropout)
    ap.add_argument("--batch", type=int, default=d.batch)
    ap.add_argument("--lr", type=float, default=d.lr, help="peak learning rate (AdamW)")
    ap.add_argument("--weight-decay", type=float, default=d.weight_decay)
    ap.add_argument("--schedule", choices=("cosine", "constant"), default=d.schedule)
    ap.add_argument("--epochs", type=int, default=d.epochs, help="epochs (0 = no limit: then give --budget-min)")
    ap.add_argument("--budget-min", type=float, default=0.0, help="wall-clock budget, minutes (0 = none)")
    ap.add_argument("--seed", type=int, default=d.seed)
    ap.add_argument("--alpha", type=float, default=d.alpha, help="weight of the ADE term")
    ap.add_argument("--angle-threshold", type=float, default=d.angle_threshold_deg,
                    help="degrees: modes whose end point lies within this angle of the true one compete on ADE for the "
                         "loss's best mode (default 180 = all of them; the paper's rule is 5)")
    ap.add_argument("--threads", type=int, default=d.threads)
    ap.add_argument("--no-channels-last", action="store_true")
    ap.add_argument("--max-val", type=int, default=None, help="validate on at most this many samples")
    ap.add_argument("--preset", default=None, help="expected raster preset (checked against the data)")
    ap.add_argument("--drive-side", choices=("right", "left"), default=None,
                    help="train for this traffic side: samples from other-side sites are mirrored (service.drive_side)")
    ap.add_argument("--no-progress", action="store_true")
    ap.add_argument("--resume", action="store_true", help="continue from OUT/last.pt")
    ap.add_argument("--init", default=None, metavar="CHECKPOINT",
                    help="fine-tune: start from this checkpoint's weights and config (normalisation kept); use a lower --lr")
    ap.add_argument("--extra-train", action="append", default=[], metavar="SAMPLES",
                    help="another samples folder whose train split is appended to --data's (repeatable); "
                         "validation stays --data's")
    ap.add_argument("--device", choices=("cpu", "cuda"), default=d.device,
                    help="cpu (gloo under torchrun) or cuda (nccl under torchrun, one GPU per process)")
    a = ap.parse_args(argv)
    cfg = TrainConfig(
        data=a.data,
        out=a.out,
        modes=a.modes,
        width_mult=a.width,
        hidden=a.hidden,
        dropout=a.dropout,
        batch=a.batch,
        lr=a.lr,
        weight_decay=a.weight_decay,
        schedule=a.schedule,
        epochs=a.epochs if a.epochs and a.epochs > 0 else None,
        budget_min=a.budget_min if a.budget_min and a.budget_min > 0 else None,
        seed=a.seed,
        alpha=a.alpha,
        angle_threshold_deg=a.angle_threshold,
        threads=a.threads,
        channels_last=not a.no_channels_last,
        max_val_samples=a.max_val,
        progress=not a.no_progress,
        raster_preset=a.preset,
        drive_side=a.drive_side,
        device=a.device,
        init_from=a.init,
        extra_train=list(a.extra_train),
    )
    return cfg, bool(a.resume)


def main(argv: Sequence[str] | None = None) -> int:
    """CLI entry point; returns the exit status."""
    try:
        cfg, resume = parse_args(argv)
        summary = train(cfg, resume=resume)
    except ValueError as e:
        print(f"error: {e}", file=sys.stderr)
        return 2
    print(json.dumps(summary, default=float))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
