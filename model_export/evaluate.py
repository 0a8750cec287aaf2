"""``python -m model_export.evaluate``: the paper's Table 1 on the held-out **test sites**.

Rows: EKF (CTRA), constant velocity, and the MTP models (M = 1, 2, 3, 5). Columns: minADE,
minFDE (metres), miss rate (final displacement of the best mode > 2 m, as Argoverse),
brier-minFDE (Argoverse: minFDE + (1 − p)² of that mode), and the share of predicted modes
whose path leaves drivable ground — raw, and after the service's drivable filter
(:func:`service.drivable.filter_modes`; "after" counts off-road modes that still carry
probability, which only happens where every mode of a sample failed). Also a per-manoeuvre
breakdown, whether the top mode is ever off drivable ground after the filter, and figures
like the paper's Figures 4–5.

Writes ``reports/evaluation.json`` (``rows``: one object per method with ``method``,
``minADE``, ``minFDE``, ``miss_rate``, ``brier_minFDE``, ``offroad_modes_raw``,
``offroad_modes_filtered``, ``samples``) and ``reports/evaluation.md`` with PNGs.

Example::

    python -m model_export.evaluate --data data/default --preset cpu96 \\
        --model mtp_m1=runs/m1/best.pt --model mtp_m2=runs/m2/best.pt --model mtp_m3=runs/m3/best.pt \\
        --model mtp_m5=models/default.onnx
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

from model_export import metrics
from model_export.baselines import constant_velocity, ekf_ctra
from model_export.samples import MANOEUVRES, SampleSet, model_inputs
from service.drivable import filter_modes
from service.drive_side import mirror_agent_xy
from service.geometry import agent_to_site_batch
from service.maps import SiteMap, load_maps_dir
from service.render import draw_modes, encode_png

if TYPE_CHECKING:
    from service.model import LoadedModel

MISS_THRESHOLD_M = 2.0
TARGETS = {"ekf_ratio_max": 0.40, "miss_rate_m5_max": 0.30}


@dataclass
class Prediction:
    """One method's output on the test split: trajectories (N, M, H, 2) agent frame m, probabilities (N, M)."""

    method: str
    traj: npt.NDArray[np.float64]
    probs: npt.NDArray[np.float64]


def onnx_predict(
    lm: "LoadedModel", ds: SampleSet, n: int | None = None, batch: int = 128, drive_side: str | None = "model"
) -> tuple[npt.NDArray[np.float32], npt.NDArray[np.float32]]:
    """A loaded ONNX model over the first ``n`` (default all) samples of ``ds`` → (trajectories, probabilities).

    ``drive_side`` as in :func:`predict_model` ("model" = the metadata's; None = every sample as rendered).
    """
    n = len(ds) if n is None else min(n, len(ds))
    mirror = ds.mirror_mask(lm.metadata.drive_side if drive_side == "model" else drive_side)
    trajs, probs = [], []
    for i in range(0, n, batch):
        raster, state, mask = model_inputs(ds, np.arange(i, min(n, i + batch)), mirror)
        t, p = lm.session.run(["trajectories", "probabilities"], {"raster": raster, "state": state})
        trajs.append(mirror_agent_xy(t, mask) if mask is not None else t)
        probs.append(p)
    return np.concatenate(trajs), np.concatenate(probs)


def predict_model(
    path: Path, ds: SampleSet, batch: int = 128, drive_side: str | None = "model"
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
        t, p = onnx_predict(lm, ds, batch=batch, drive_side=drive_side)
        return t.astype(np.float64), p.astype(np.float64)
    import torch

    from model_export.network import load_checkpoint
    from model_export.train import predict

    torch.set_num_threads(2)
    model, cfg, _ = load_checkpoint(path)
    if cfg.raster_size_px != ds.spec.size_px:
        raise ValueError(f"{path}: trained on {cfg.raster_size_px} px rasters, the data has {ds.spec.size_px} px")
    t, p = predict(model, ds, batch=batch, drive_side=drive_side)
    return t.astype(np.float64), p.astype(np.float64)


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
    paths = agent_to_site_batch(pred.traj, pose)
    skip = 0.5 * ds.arrays["length_m"].astype(np.float64)
    for s in np.unique(site_idx):
        sel = np.flatnonzero(site_idx == s)
        res = filter_modes(sites[site_names[int(s)]], pose[sel, :2], paths[sel], pred.probs[sel], skip[sel])
        ok[sel], filt[sel], failed[sel] = res.drivable, res.probabilities, res.all_failed
    return ok, filt, failed


def table_row(pred: Prediction, gt: npt.NDArray[np.float64], ok: npt.NDArray[np.bool_], filt: npt.NDArray[np.float64],
              failed: npt.NDArray[np.bool_]) -> dict[str, Any]:
    s = metrics.summarise(pred.traj, gt, pred.probs, threshold_m=MISS_THRESHOLD_M)
    n, m = ok.shape
    still_off = (~ok) & (filt > 0)
    top = np.argmax(filt, axis=1)
    top_off = ~ok[np.arange(n), top]
    return {
        "method": pred.method,
        "modes": int(m),
        "minADE": s["min_ade"],
        "minFDE": s["min_fde"],
        "miss_rate": s["miss_rate"],
        "brier_minFDE": s["brier_min_fde"],
        "brier_minFDE_filtered": float(metrics.brier_min_fde(pred.traj, filt, gt).mean()),
        "top1_ADE": s["top1_ade"],
        "offroad_modes_raw": float((~ok).mean()),
        "offroad_modes_filtered": float(still_off.sum() / max(1, n * m)),
        "all_modes_offroad_samples": int(failed.sum()),
        "top_mode_offroad_after_filter": int((top_off & ~failed).sum()),
        "top_mode_offroad_after_filter_incl_all_failed": int(top_off.sum()),
        "samples": int(n),
    }


def _grouped(pred: Prediction, gt: npt.NDArray[np.float64], groups: dict[str, npt.NDArray[np.bool_]]) -> dict[str, dict[str, float]]:
    """minADE / minFDE / miss rate / samples per non-empty group of samples."""
    ade = metrics.min_ade(pred.traj, gt)
    fde = metrics.min_fde(pred.traj, gt)
    miss = metrics.miss_rate(pred.traj, gt, MISS_THRESHOLD_M)
    return {g: {"minADE": float(ade[sel].mean()), "minFDE": float(fde[sel].mean()), "miss_rate": float(miss[sel].mean()),
                "samples": int(sel.sum())} for g, sel in groups.items() if sel.any()}


def per_manoeuvre(pred: Prediction, gt: npt.NDArray[np.float64], man: npt.NDArray[np.int8]) -> dict[str, dict[str, float]]:
    groups = {"straight": ["straight"], "turns": ["left", "right", "u_turn"], "stops": ["stop"]}
    return _grouped(pred, gt, {g: np.isin(man, [MANOEUVRES.index(x) for x in names]) for g, names in groups.items()})


def per_drive_side(pred: Prediction, gt: npt.NDArray[np.float64], sides: npt.NDArray[np.str_]) -> dict[str, dict[str, float]]:
    """minADE / minFDE / miss rate on the samples of right-hand and of left-hand sites."""
    return _grouped(pred, gt, {side: sides == side for side in ("right", "left")})


def figures(preds: list[Prediction], ds: SampleSet, oks: dict[str, npt.NDArray[np.bool_]], out_dir: Path,
            n_fig: int = 6, seed: int = 0) -> list[str]:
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
        fn = f"sample_{i}_{MANOEUVRES[int(man[i])]}.png"
        (out_dir / fn).write_bytes(encode_png(np.concatenate(panels, axis=1)))
        files.append(fn)
    return files


def _plot(rows: list[dict[str, Any]], path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(1, 3, figsize=(12, 3.6), dpi=110)
    names = [r["method"] for r in rows]
    for ax, key, label in zip(axes, ("minADE", "minFDE", "miss_rate"), ("minADE (m)", "minFDE (m)", "miss rate (FDE > 2 m)")):
        ax.bar(names, [r[key] for r in rows], color=["grey", "silver"] + ["tab:red"] * (len(rows) - 2))
        ax.set_title(label)
        ax.tick_params(axis="x", rotation=40)
    fig.tight_layout()
    fig.savefig(path)
    plt.close(fig)


def evaluate(data: Path, preset: str, models: dict[str, Path], report_dir: Path, max_samples: int | None = None,
             drive_side: str | None = "model") -> dict[str, Any]:
    """Table 1 on the test split; ``drive_side`` as in :func:`predict_model` (applies to every model)."""
    ds = SampleSet.load(data / "samples" / preset, "test")
    if max_samples is not None and max_samples < len(ds):
        ds = SampleSet(ds.split, ds.spec, ds.meta, {k: v[:max_samples] for k, v in ds.arrays.items()}, ds.rasters[:max_samples],
                       ds.folder)
    site_names = list(ds.meta["sites"]["test"])
    sites = load_maps_dir(data / "maps")
    gt = ds.arrays["future"].astype(np.float64)
    hist = ds.arrays["history"].astype(np.float64)
    h_steps, step = ds.horizon_steps, float(ds.meta["step_s"])
    preds = [
        Prediction("ekf", ekf_ctra(hist, ds.arrays["pose"], h_steps, step), np.ones((len(ds), 1))),
        Prediction("constant_velocity", constant_velocity(hist, ds.arrays["pose"], h_steps, step), np.ones((len(ds), 1))),
    ]
    for name, path in models.items():
        traj, probs = predict_model(path, ds, drive_side=drive_side)
        preds.append(Prediction(name, traj, probs))
    rows, breakdown, oks, by_side = [], {}, {}, {}
    sample_sides = ds.sample_drive_sides()
    for p in preds:
        ok, filt, failed = offroad(p, ds, sites, site_names)
        oks[p.method] = ok
        rows.append(table_row(p, gt, ok, filt, failed))
        breakdown[p.method] = per_manoeuvre(p, gt, ds.arrays["manoeuvre"])
        by_side[p.method] = per_drive_side(p, gt, sample_sides)
    report_dir.mkdir(parents=True, exist_ok=True)
    fig_dir = report_dir / "figures"
    fig_files = figures([p for p in preds if p.method in ("ekf", "mtp_m2", "mtp_m3", "mtp_m5")] or preds, ds, oks, fig_dir)
    _plot(rows, report_dir / "evaluation_table.png")
    by = {r["method"]: r for r in rows}
    checks: dict[str, Any] = {}
    if "mtp_m5" in by:
        ratio = by["mtp_m5"]["minADE"] / by["ekf"]["minADE"]
        checks["m5_over_ekf_minADE"] = ratio
        checks["m5_over_ekf_minADE_target_met"] = ratio <= TARGETS["ekf_ratio_max"]
        checks["m5_miss_rate_target_met"] = by["mtp_m5"]["miss_rate"] <= TARGETS["miss_rate_m5_max"]
        checks["top_mode_never_offroad_after_filter"] = by["mtp_m5"]["top_mode_offroad_after_filter"] == 0
    mtp = [by[k] for k in ("mtp_m1", "mtp_m2", "mtp_m3", "mtp_m5") if k in by]
    if len(mtp) > 1:
        checks["minADE_falls_with_M"] = all(a["minADE"] > b["minADE"] for a, b in zip(mtp, mtp[1:]))
        checks["minFDE_falls_with_M"] = all(a["minFDE"] > b["minFDE"] for a, b in zip(mtp, mtp[1:]))
    result = {"split": "test", "test_sites": site_names, "dataset_hash": ds.meta.get("dataset_hash", ""),
              "raster_preset": ds.spec.name, "miss_threshold_m": MISS_THRESHOLD_M, "rows": rows,
              "per_manoeuvre": breakdown, "checks": checks, "models": {k: str(v) for k, v in models.items()},
              "drive_side": drive_side, "test_site_drive_sides": dict(zip(site_names, ds.site_drive_sides())), "per_drive_side": by_side}
    (report_dir / "evaluation.json").write_text(json.dumps(result, indent=2))
    (report_dir / "evaluation.md").write_text(_markdown(result, fig_files))
    return result


def _group_rows(by_method: dict[str, dict[str, dict[str, float]]], groups: tuple[str, ...]) -> list[str]:
    """Markdown table rows: per method, ``minADE / minFDE / miss (samples)`` per group."""
    rows = []
    for m, d in by_method.items():
        cells = [f"{d[g]['minADE']:.2f} / {d[g]['minFDE']:.2f} / {d[g]['miss_rate']:.2f} ({d[g]['samples']})" if g in d else "–"
                 for g in groups]
        rows.append(f"| {m} | " + " | ".join(cells) + " |")
    return rows


def _markdown(res: dict[str, Any], figs: list[str]) -> str:
    lines = ["# Evaluation on the held-out test sites", "",
             f"Test sites: {', '.join(res['test_sites'])} ({res['rows'][0]['samples']} samples, raster `{res['raster_preset']}`, "
             f"dataset `{res['dataset_hash'][:16]}`). Horizon 6 s at 2 Hz. Miss = final displacement of the best mode "
             f"> {res['miss_threshold_m']:g} m (Argoverse). Brier-minFDE = minFDE + (1 − p)² of the minFDE mode. "
             "Off-road = share of all predicted modes whose path (segments from the current position) leaves drivable "
             "ground; *filtered* counts those still carrying probability after the service's drivable filter.", "",
             "| method | minADE (m) | minFDE (m) | miss rate | brier-minFDE | off-road modes raw | off-road modes filtered | samples |",
             "|---|---|---|---|---|---|---|---|"]
    for r in res["rows"]:
        lines.append(f"| {r['method']} | {r['minADE']:.3f} | {r['minFDE']:.3f} | {r['miss_rate']:.3f} | {r['brier_minFDE']:.3f} | "
                     f"{r['offroad_modes_raw']:.3%} | {r['offroad_modes_filtered']:.3%} | {r['samples']} |")
    lines += ["", "![table](evaluation_table.png)", "", "## Checks against the targets", ""]
    for k, v in res["checks"].items():
        lines.append(f"- {k}: {v:.3f}" if isinstance(v, float) else f"- {k}: {v}")
    lines += ["", "## Per manoeuvre (minADE / minFDE / miss rate, samples)", "", "| method | straight | turns | stops |", "|---|---|---|---|"]
    lines += _group_rows(res["per_manoeuvre"], ("straight", "turns", "stops"))
    sides = res.get("test_site_drive_sides", {})
    lines += ["", "## Per drive side (minADE / minFDE / miss rate, samples)", "",
              "Left-hand test sites: " + (", ".join(k for k, v in sides.items() if v == "left") or "none") + ". Models are fed "
              + ("their own drive side (other-side sites mirrored, as the service does)" if res.get("drive_side") == "model" else
                 f"drive side `{res.get('drive_side')}`") + ".", "", "| method | right-hand sites | left-hand sites |", "|---|---|---|"]
    lines += _group_rows(res.get("per_drive_side", {}), ("right", "left"))
    lines += ["", "## Figures", "", "Raster the model saw; ground truth green; modes blue, darker = likelier (probability at the end); "
              "dashed orange with a cross = mode the drivable filter zeroes.", ""]
    lines += [f"![{f}](figures/{f})" for f in figs]
    return "\n".join(lines) + "\n"


def main(argv: Sequence[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="python -m model_export.evaluate", description="Table 1 on the test sites.")
    ap.add_argument("--data", required=True, type=Path, help="dataset folder (with maps/ and samples/)")
    ap.add_argument("--preset", default="cpu96")
    ap.add_argument("--model", action="append", default=[], help="NAME=PATH (.pt checkpoint or .onnx), e.g. mtp_m5=models/default.onnx")
    ap.add_argument("--out", type=Path, default=Path("reports"))
    ap.add_argument("--max-samples", type=int, default=None)
    ap.add_argument("--drive-side", choices=("model", "right", "left", "none"), default="model",
                    help="traffic side the models are fed (other-side sites mirrored, as the service does): 'model' = "
                         "each model's own (ONNX metadata, checkpoint config); 'none' = every sample as rendered")
    args = ap.parse_args(argv)
    models: dict[str, Path] = {}
    for spec in args.model:
        name, _, path = spec.partition("=")
        if not path:
            ap.error(f"--model {spec!r} must be NAME=PATH")
        models[name] = Path(path)
    side = None if args.drive_side == "none" else args.drive_side
    res = evaluate(args.data, args.preset, models, args.out, args.max_samples, drive_side=side)
    for r in res["rows"]:
        print(f"{r['method']:18s} minADE {r['minADE']:.3f}  minFDE {r['minFDE']:.3f}  miss {r['miss_rate']:.3f}  "
              f"brier {r['brier_minFDE']:.3f}  offroad raw {r['offroad_modes_raw']:.2%} filtered {r['offroad_modes_filtered']:.2%}")
    print(json.dumps(res["checks"], indent=2))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
