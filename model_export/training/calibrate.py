"""``python -m model_export.training.calibrate``: fit the probability temperature of a trained checkpoint on validation.

The MTP head's softmax is trained with cross-entropy on the mode the loss picks, which leaves the top
probability over- or under-confident on new sites. Temperature scaling (Guo et al., 2017) divides the logits
by one scalar T, fitted here by minimising the negative log-likelihood of the *best* mode (lowest ADE against
the ground truth, the event the evaluation's reliability diagram scores) on the **validation** split; the test
split is never looked at. T changes no trajectory and no ranking of modes, only how sharp the probabilities are.

    python -m model_export.training.calibrate --checkpoint runs/v2/m5/best.pt --data data/default/samples/cpu96v2 \\
        --out runs/v2/m5/calibrated.pt

writes a copy of the checkpoint with ``model_config.logit_temperature = T`` and prints the validation ECE
before and after (:func:`model_export.evaluation.metrics.top_mode_calibration`).
"""

from __future__ import annotations

import argparse
import json
import sys
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np
import numpy.typing as npt

from model_export.evaluation import metrics

#: Temperatures tried (log-spaced); the fit is a 1-D convex problem, a fine grid is exact enough.
T_GRID = np.exp(np.linspace(np.log(0.25), np.log(6.0), 400))


def _log_softmax(z: npt.NDArray[np.float64]) -> npt.NDArray[np.float64]:
    z = z - z.max(axis=1, keepdims=True)
    return np.asarray(z - np.log(np.exp(z).sum(axis=1, keepdims=True)), dtype=np.float64)


def fit_temperature(logits: npt.ArrayLike, best_mode: npt.ArrayLike) -> tuple[float, float, float]:
    """(T, NLL at T = 1, NLL at T) minimising the mean NLL of ``best_mode`` (N,) under softmax(logits / T)."""
    z = np.asarray(logits, dtype=np.float64)
    y = np.asarray(best_mode, dtype=np.int64)
    if z.ndim != 2 or y.shape != (z.shape[0],) or z.shape[0] == 0:
        raise ValueError(f"logits (N, M) and best_mode (N,) needed, got {z.shape} and {y.shape}")
    rows = np.arange(len(y))
    nll = np.array([-_log_softmax(z / t)[rows, y].mean() for t in T_GRID])
    k = int(nll.argmin())
    base = float(-_log_softmax(z)[rows, y].mean())
    return float(T_GRID[k]), base, float(nll[k])


def val_logits(checkpoint: Path, data: Path, max_samples: int | None = None, threads: int = 2,
               extra_val: Sequence[Path] = ()
               ) -> tuple[npt.NDArray[np.float64], npt.NDArray[np.float64], npt.NDArray[np.float64]]:
    """(trajectories (N, M, H, 2), logits (N, M), ground truth (N, H, 2)) of a checkpoint on the validation split,
    fed as the service feeds it (other-side sites mirrored). ``extra_val``: more samples folders whose validation
    splits are appended (a model trained with ``--extra-train`` is calibrated on the same mix of sources)."""
    import torch

    from model_export.data.samples import SampleSet, model_inputs
    from model_export.training.network import load_checkpoint
    from service.drive_side import mirror_agent_xy

    torch.set_num_threads(threads)
    model, cfg, _ = load_checkpoint(checkpoint)
    ds = SampleSet.load_all([data, *extra_val], "val")
    n = len(ds) if max_samples is None else min(max_samples, len(ds))
    mirror = ds.mirror_mask(cfg.drive_side)
    trajs, logits = [], []
    with torch.no_grad():
        for i in range(0, n, 256):
            r, s, mask = model_inputs(ds, np.arange(i, min(n, i + 256)), mirror)
            t, z, _ = model(torch.from_numpy(r), torch.from_numpy(s))
            tn = t.numpy()
            trajs.append(mirror_agent_xy(tn, mask) if mask is not None else tn)
            logits.append(z.numpy())
    gt = np.asarray(ds.arrays["future"][:n], dtype=np.float64)
    return np.concatenate(trajs).astype(np.float64), np.concatenate(logits).astype(np.float64), gt


def calibrate(checkpoint: Path, data: Path, out: Path, max_samples: int | None = None,
              extra_val: Sequence[Path] = ()) -> dict[str, Any]:
    """Fit T on validation (``data``'s, and that of each of ``extra_val``), write the calibrated checkpoint to
    ``out``; returns the figures."""
    import torch

    from model_export.training.network import CHECKPOINT_FORMAT

    if extra_val and max_samples is not None:
        raise ValueError("--max-samples would cut the validation mix to its first source; give one or the other")
    traj, logits, gt = val_logits(checkpoint, data, max_samples, extra_val=extra_val)
    best = metrics.ade_per_mode(traj, gt).argmin(axis=1)
    t, nll0, nll1 = fit_temperature(logits, best)
    before = metrics.top_mode_calibration(traj, np.exp(_log_softmax(logits)), gt)
    after = metrics.top_mode_calibration(traj, np.exp(_log_softmax(logits / t)), gt)
    doc = torch.load(checkpoint, map_location="cpu", weights_only=True)
    if doc.get("format") != CHECKPOINT_FORMAT:
        raise ValueError(f"{checkpoint}: not a {CHECKPOINT_FORMAT} checkpoint")
    doc["model_config"] = {**doc["model_config"], "logit_temperature": t}
    doc["calibration"] = {"split": "val", "samples": int(len(gt)), "sources": [str(data), *map(str, extra_val)],
                          "temperature": t, "nll_before": nll0, "nll_after": nll1,
                          "ece_before": before["ece"], "ece_after": after["ece"]}
    out.parent.mkdir(parents=True, exist_ok=True)
    tmp = out.with_name(out.name + ".tmp")
    torch.save(doc, tmp)
    tmp.replace(out)
    return dict(doc["calibration"])


def main(argv: Sequence[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="python -m model_export.training.calibrate", description=__doc__,
                                 formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--checkpoint", required=True, type=Path)
    ap.add_argument("--data", required=True, type=Path, help="samples folder with val.npz, e.g. DATA/samples/cpu96v2")
    ap.add_argument("--out", required=True, type=Path)
    ap.add_argument("--max-samples", type=int, default=None)
    ap.add_argument("--extra-val", action="append", default=[], type=Path, metavar="SAMPLES",
                    help="another samples folder whose val split joins the fit (repeatable), e.g. the read-network "
                         "driving set of the validation sites for a model trained with --extra-train")
    args = ap.parse_args(argv)
    try:
        res = calibrate(args.checkpoint, args.data, args.out, args.max_samples, extra_val=args.extra_val)
    except ValueError as e:
        print(f"error: {e}", file=sys.stderr)
        return 2
    print(json.dumps(res, indent=1))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
