"""``python -m model_export.export``: a trained checkpoint → the ONNX file the service loads.

Steps: rebuild the network from the checkpoint (eval mode), export with ``torch.onnx.export``
(opset 17, dynamic batch axis, outputs ``trajectories``, ``logits``, ``probabilities``),
attach the metadata contract of :mod:`service.model` (RasterSpec from the training data,
horizon, modes, training-data identity, evaluation figures), ``onnx.checker``, then load the
file with :func:`service.model.load_model` — exactly as the service will — and check that
onnxruntime and torch agree on test samples (max abs difference ≤ 1e-4 m).

``--int8 PATH`` tries int8 variants (dynamic; static QDQ per-channel; the same leaving the first and the
depthwise convolutions in float) and writes the best one to PATH only if it is at least 1.5× faster at batch
16 with less than 2 % minADE loss; otherwise no int8 file exists (a rejected model does not ship). The
service's default stays the fp32 file.

Example::

    python -m model_export.export --checkpoint runs/m5/best.pt --data data/default/samples/cpu96 \\
        --out models/default.onnx --evaluation reports/evaluation.json --int8 models/default.int8.onnx
"""

from __future__ import annotations

import argparse
import json
import shutil
import tempfile
import time
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np
import numpy.typing as npt
import torch

from model_export.data.samples import SampleSet
from model_export.evaluation import metrics
from model_export.evaluation.evaluate import onnx_predict
from model_export.training.network import INPUT_NAMES, OUTPUT_NAMES, MTPNet, load_checkpoint, save_checkpoint
from service.model import LoadedModel, ModelMetadata, attach_metadata, load_model
from service.raster import RasterSpec

PARITY_TOL_M = 1e-4


def evaluation_summary(ev: dict[str, Any]) -> dict[str, Any]:
    """The part of ``python -m model_export.evaluation.evaluate``'s result that travels in the model file: Table 1 rows per
    set (test sites, real-geometry set), the target checks and the fleet-feed ratios."""
    keep = ("method", "modes", "samples", "minADE", "minFDE", "miss_rate", "over_ekf_minADE", "waymo_miss_rate_6s",
            "soft_mAP_6s", "brier_minFDE", "ece", "junction_coverage", "top1_ADE")
    out: dict[str, Any] = {"miss_threshold_m": ev.get("miss_threshold_m", 2.0), "raster_preset": ev.get("raster_preset")}
    for key in ("test", "real"):
        if key in ev:
            out[key] = {"sites": len(ev[key]["sites"]), "dataset_hash": ev[key]["dataset_hash"],
                        "rows": [{k: r.get(k) for k in keep} for r in ev[key]["rows"]]}
        fc = ev.get(f"feeds_{key}")
        if fc:
            out[f"feeds_{key}"] = {m: {c: round(v["over_clean"], 4) for c, v in d.items()} for m, d in fc["methods"].items()}
    if "rows" in ev and "test" not in ev:  # an evaluation.json written before the sets were split out
        out["test"] = {"rows": [{k: r.get(k) for k in keep} for r in ev["rows"]]}
    out["checks"] = {k: {"value": v["value"], "met": v["met"]} for k, v in ev.get("checks", {}).items()}
    return out


def export_onnx(model: MTPNet, path: Path, spec: RasterSpec, opset: int = 17) -> None:
    """Plain ONNX export of ``model`` (no metadata) with a dynamic batch axis."""
    model = model.eval()
    model.set_channels_last(False)
    s = spec.size_px
    dummy = (torch.zeros((2, s, s, 3), dtype=torch.uint8), torch.zeros((2, 3), dtype=torch.float32))
    with torch.no_grad():
        torch.onnx.export(
            model,
            dummy,
            str(path),
            input_names=list(INPUT_NAMES),
            output_names=list(OUTPUT_NAMES),
            dynamic_axes={n: {0: "batch"} for n in (*INPUT_NAMES, *OUTPUT_NAMES)},
            opset_version=opset,
            dynamo=False,
        )


def build_metadata(
    model: MTPNet, spec: RasterSpec, data_meta: dict[str, Any], *, name: str, version: str,
    evaluation: dict[str, Any] | None = None, quantization: dict[str, Any] | None = None, train_extra: dict[str, Any] | None = None,
    drive_side: str | None = "model",
) -> ModelMetadata:
    """``drive_side``: the metadata's (what the service feeds the model); "model" = the checkpoint's ``config.drive_side``."""
    cfg = model.config
    side = cfg.drive_side if drive_side == "model" else drive_side
    network = {**cfg.to_dict(), "drive_side": side}
    counts = data_meta.get("counts", {})
    training = {
        "dataset_hash": data_meta.get("dataset_hash", ""),
        "samples": {k: v.get("samples") for k, v in counts.items()},
        "sites": data_meta.get("sites", {}),
        "generator": "model_export.generate" if data_meta.get("dataset_hash") else "unknown",
    }
    if train_extra:
        training["training_run"] = train_extra
    return ModelMetadata.create(
        name=name, version=version, raster_spec=spec, modes=cfg.modes, horizon_steps=cfg.horizon_steps, step_s=cfg.step_s,
        training_data=training, evaluation=evaluation or {}, quantization=quantization, network=network,
        drive_side=side,  # type: ignore[arg-type]  # checked by ModelMetadata
    )


#: What the base checkpoint beside a model file keeps of its training checkpoint (no optimizer state, no RNG).
BASE_CHECKPOINT_KEYS = ("train_config", "raster_spec", "data_hash", "calibration", "epoch", "best_val")


def base_checkpoint_path(onnx_path: Path) -> Path:
    """Where the torch checkpoint of a model file lives: beside it, ``<name>.pt`` (``models/default.pt``)."""
    return onnx_path.with_suffix(".pt")


def write_base_checkpoint(model: MTPNet, path: Path, onnx_sha256: str, extra: dict[str, Any],
                          drive_side: str | None = None) -> Path:
    """The weights and configuration of the model an ONNX file was exported from, so fine-tuning (adaptation to a
    mine) starts from exactly the served model: its config (with the calibrated temperature), its weights, the
    ``onnx_sha256`` of the file it matches, the ``served_drive_side`` the service feeds it (the file's metadata), and
    :data:`BASE_CHECKPOINT_KEYS` of the training checkpoint."""
    keep = {k: extra[k] for k in BASE_CHECKPOINT_KEYS if k in extra}
    save_checkpoint(path, model, onnx_sha256=onnx_sha256, served_drive_side=drive_side or model.config.drive_side, **keep)
    return path


def write_model(onnx_plain: Path, out: Path, metadata: ModelMetadata) -> LoadedModel:
    """Attach metadata, check with onnx.checker, save to ``out``, and load it the service's way."""
    import onnx

    proto = onnx.load(str(onnx_plain))
    attach_metadata(proto, metadata)
    onnx.checker.check_model(proto)
    out.parent.mkdir(parents=True, exist_ok=True)
    onnx.save(proto, str(out))
    return load_model(out, intra_op_threads=2)


def parity(model: MTPNet, lm: LoadedModel, ds: SampleSet, n: int) -> dict[str, float]:
    """Max abs differences between torch and onnxruntime on ``n`` samples."""
    model.eval()
    with torch.no_grad():
        t, _, p = model(torch.from_numpy(np.ascontiguousarray(ds.rasters[:n])), torch.from_numpy(ds.arrays["state"][:n].astype(np.float32)))
    ot, op = onnx_predict(lm, ds, n, drive_side=None)  # the graph alone, the same inputs as torch
    return {"max_abs_traj_m": float(np.max(np.abs(t.numpy() - ot))), "max_abs_prob": float(np.max(np.abs(p.numpy() - op))), "samples": n}


class _Calib:
    def __init__(self, ds: SampleSet, n: int, batch: int = 16, seed: int = 0) -> None:
        idx = np.sort(np.random.default_rng(seed).choice(len(ds), size=min(n, len(ds)), replace=False))
        self.batches = [idx[i:i + batch] for i in range(0, len(idx), batch)]
        self.ds = ds
        self.it = iter(self.batches)

    def get_next(self) -> dict[str, npt.NDArray[Any]] | None:
        b = next(self.it, None)
        if b is None:
            return None
        return {"raster": np.ascontiguousarray(self.ds.rasters[b]), "state": self.ds.arrays["state"][b].astype(np.float32)}

    def rewind(self) -> None:
        self.it = iter(self.batches)


#: int8 variants tried (issue 13): name → (kind, what is left in float besides the output layer).
INT8_VARIANTS: dict[str, tuple[str, str]] = {
    "dynamic": ("dynamic", "output layer"),
    "qdq_per_channel": ("static", "output layer"),
    "qdq_per_channel_skip_first_and_depthwise": ("static", "output layer, first convolution, depthwise convolutions"),
}
INT8_MIN_SPEEDUP = 1.5
INT8_MAX_ADE_LOSS = 0.02


def quantize_int8(plain_fp32: Path, out_plain: Path, calib: SampleSet, n_calib: int = 512,
                  variant: str = "qdq_per_channel") -> dict[str, Any]:
    """One of :data:`INT8_VARIANTS`: dynamic (int8 weights, activations quantized at run time) or static QDQ
    (uint8 activations calibrated on training rasters, int8 per-channel weights). The last Gemm (metres and
    logits) and everything after it stay float, so the outputs keep their precision. Returns its description."""
    import onnx
    from onnxruntime.quantization import CalibrationMethod, QuantFormat, QuantType, quantize_dynamic, quantize_static
    from onnxruntime.quantization.shape_inference import quant_pre_process

    kind, kept = INT8_VARIANTS[variant]
    with tempfile.TemporaryDirectory() as d:
        pre = Path(d) / "pre.onnx"
        quant_pre_process(str(plain_fp32), str(pre), skip_symbolic_shape=True)
        nodes = onnx.load(str(pre)).graph.node
        gemms = [n.name for n in nodes if n.op_type == "Gemm"]
        exclude = gemms[-1:]
        if variant == "qdq_per_channel_skip_first_and_depthwise":
            convs = [n for n in nodes if n.op_type == "Conv"]
            depthwise = [n.name for n in convs if any(a.name == "group" and a.i > 1 for a in n.attribute)]
            exclude += [convs[0].name, *depthwise]
        if kind == "dynamic":
            quantize_dynamic(str(pre), str(out_plain), weight_type=QuantType.QInt8, per_channel=True,
                             op_types_to_quantize=["Conv", "Gemm"], nodes_to_exclude=exclude)
        else:
            quantize_static(
                str(pre), str(out_plain), _Calib(calib, n_calib), quant_format=QuantFormat.QDQ,
                activation_type=QuantType.QUInt8, weight_type=QuantType.QInt8, per_channel=True,
                calibrate_method=CalibrationMethod.MinMax, op_types_to_quantize=["Conv", "Gemm"], nodes_to_exclude=exclude,
            )
    return {"variant": variant, "method": kind, "weights": "int8 per-channel",
            "activations": "uint8, 512 training rasters, MinMax" if kind == "static" else "quantized at run time",
            "kept_float": kept, "nodes_excluded": len(exclude)}


def time_model(lm: LoadedModel, spec: RasterSpec, batch: int, repeats: int = 30) -> float:
    """Median seconds per call at ``batch`` (random rasters)."""
    rng = np.random.default_rng(0)
    feeds = {"raster": rng.integers(0, 256, (batch, spec.size_px, spec.size_px, 3), dtype=np.uint8),
             "state": rng.normal(size=(batch, 3)).astype(np.float32)}
    for _ in range(3):
        lm.session.run(None, feeds)
    ts = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        lm.session.run(None, feeds)
        ts.append(time.perf_counter() - t0)
    return float(np.median(ts))


def try_int8(model: MTPNet, plain: Path, work: Path, train: SampleSet, test: SampleSet, spec: RasterSpec,
             meta_args: dict[str, Any], out: Path, fp_ade: float, fp_b16: float) -> dict[str, Any]:
    """Every :data:`INT8_VARIANTS` against the fp32 model on the test split. The best variant that is at least
    ``INT8_MIN_SPEEDUP``× faster at batch 16 with less than ``INT8_MAX_ADE_LOSS`` minADE loss is written to
    ``out``; if none is, no int8 file is written and an old one at ``out`` is removed (a rejected model does not
    ship)."""
    gt = test.arrays["future"].astype(np.float64)
    tried: list[dict[str, Any]] = []
    best: tuple[float, Path, dict[str, Any]] | None = None
    for variant in INT8_VARIANTS:
        qplain = work / f"{variant}.onnx"
        try:
            desc = quantize_int8(plain, qplain, train, variant=variant)
            qlm = write_model(qplain, work / f"{variant}.meta.onnx", build_metadata(
                model, spec, test.meta, name=meta_args["name"] + "-int8", version=meta_args["version"],
                evaluation=meta_args["evaluation"], quantization=desc, train_extra=meta_args["train_extra"],
                drive_side=meta_args["drive_side"]))
        except Exception as e:  # noqa: BLE001 — a variant onnxruntime cannot build or run is reported, not fatal
            tried.append({"variant": variant, "error": f"{type(e).__name__}: {e}"[:300]})
            continue
        q_traj, _ = onnx_predict(qlm, test)
        q_ade = float(metrics.min_ade(q_traj, gt).mean())
        q16 = 16 / time_model(qlm, spec, 16)
        row = {"variant": variant, **desc, "min_ade_test": q_ade, "min_ade_change": (q_ade - fp_ade) / fp_ade,
               "throughput_b16": q16, "speedup_b16": q16 / fp_b16, "latency_ms_b1": time_model(qlm, spec, 1) * 1e3}
        row["passes"] = row["speedup_b16"] >= INT8_MIN_SPEEDUP and row["min_ade_change"] < INT8_MAX_ADE_LOSS
        print(f"int8 {variant}: minADE {fp_ade:.3f} → {q_ade:.3f} m ({row['min_ade_change']:+.1%}), "
              f"×{row['speedup_b16']:.2f} at batch 16: {'passes' if row['passes'] else 'rejected'}")
        tried.append(row)
        if row["passes"] and (best is None or row["speedup_b16"] > best[0]):
            best = (row["speedup_b16"], work / f"{variant}.meta.onnx", row)
    result: dict[str, Any] = {"rule": f"at least {INT8_MIN_SPEEDUP}x faster at batch 16 and less than "
                                      f"{INT8_MAX_ADE_LOSS:.0%} minADE loss", "tried": tried}
    if best is not None:
        shutil.copyfile(best[1], out)
        result.update(shipped=str(out), variant=best[2]["variant"])
    else:
        if out.exists():
            out.unlink()
        result.update(shipped=None)
    return result


def main(argv: Sequence[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="python -m model_export.export", description="Checkpoint → ONNX with metadata.")
    ap.add_argument("--checkpoint", required=True, type=Path)
    ap.add_argument("--data", required=True, type=Path, help="samples folder the model was trained on (…/samples/<preset>)")
    ap.add_argument("--out", required=True, type=Path, help="ONNX file to write, e.g. models/default.onnx")
    ap.add_argument("--name", default=None, help="model name (default mtp-m<M>-<preset>)")
    ap.add_argument("--version", default=time.strftime("%Y.%m.%d"))
    ap.add_argument("--evaluation", type=Path, help="reports/evaluation.json: its figures go into the metadata")
    ap.add_argument("--parity-samples", type=int, default=256)
    ap.add_argument("--int8", type=Path, help="try the int8 variants; write the best passing one here (none: no file)")
    ap.add_argument("--report", type=Path, default=Path("reports/export.json"))
    ap.add_argument("--no-base-checkpoint", action="store_true",
                    help="do not write the torch checkpoint beside the ONNX file (OUT with .pt; adaptation starts from it)")
    ap.add_argument("--drive-side", choices=("right", "left"), default=None,
                    help="the traffic side the service feeds the model (default: the checkpoint's own); for a checkpoint "
                         "trained before drive-side canonicalisation existed, whose config has none")
    args = ap.parse_args(argv)
    model, cfg, extra = load_checkpoint(args.checkpoint)
    if args.drive_side is not None and cfg.drive_side not in (None, args.drive_side):
        raise SystemExit(f"error: --drive-side {args.drive_side} but {args.checkpoint} was trained for {cfg.drive_side}")
    side = args.drive_side or cfg.drive_side
    model.eval()
    test = SampleSet.load(args.data, "test")
    train = SampleSet.load(args.data, "train")
    spec = test.spec
    if spec.size_px != cfg.raster_size_px:
        raise SystemExit(f"error: {args.checkpoint} was trained on {cfg.raster_size_px} px, {args.data} has {spec.size_px} px")
    name = args.name or f"mtp-m{cfg.modes}-{spec.name}"
    evaluation: dict[str, Any] = {}
    if args.evaluation and args.evaluation.exists():
        evaluation = evaluation_summary(json.loads(args.evaluation.read_text()))
    # the training run: its epoch, validation, settings (with any --extra-train sources), the hash of the data it
    # trained on (a mix has its own) and the temperature fit (T, on which validation sources)
    train_extra: dict[str, Any] = {k: extra[k] for k in ("epoch", "best_val", "train_config", "data_hash", "calibration")
                                   if k in extra}
    report: dict[str, Any] = {"checkpoint": str(args.checkpoint), "name": name}
    with tempfile.TemporaryDirectory() as d:
        plain = Path(d) / "plain.onnx"
        export_onnx(model, plain, spec)
        meta = build_metadata(model, spec, test.meta, name=name, version=args.version, evaluation=evaluation, train_extra=train_extra,
                              drive_side=side)
        lm = write_model(plain, args.out, meta)
        n = min(args.parity_samples, len(test))
        par = parity(model, lm, test, n)
        print(f"wrote {args.out} ({args.out.stat().st_size / 1e6:.1f} MB, sha256 {lm.sha256[:12]}…); parity {par}")
        if par["max_abs_traj_m"] > PARITY_TOL_M:
            raise SystemExit(f"error: onnxruntime and torch differ by {par['max_abs_traj_m']:.2e} m > {PARITY_TOL_M} m")
        if not args.no_base_checkpoint:
            base = write_base_checkpoint(model, base_checkpoint_path(args.out), lm.sha256, extra, side)
            report["base_checkpoint"] = {"path": str(base), "bytes": base.stat().st_size}
        gt = test.arrays["future"].astype(np.float64)
        fp_traj, fp_prob = onnx_predict(lm, test)
        fp_ade = float(metrics.min_ade(fp_traj, gt).mean())
        report.update({"fp32": {"path": str(args.out), "bytes": args.out.stat().st_size, "sha256": lm.sha256, "parity": par,
                                "min_ade_test": fp_ade, "latency_ms_b1": time_model(lm, spec, 1) * 1e3,
                                "latency_ms_b32": time_model(lm, spec, 32) * 1e3, "threads": 2}})
        report["fp32"]["throughput_b16"] = 16 / time_model(lm, spec, 16)
        if args.int8:
            report["int8"] = try_int8(model, plain, Path(d), train, test, spec, meta_args={
                "name": name, "version": args.version, "evaluation": evaluation, "train_extra": train_extra,
                "drive_side": side}, out=args.int8, fp_ade=fp_ade, fp_b16=report["fp32"]["throughput_b16"])
            report["default"] = "fp32"
    args.report.parent.mkdir(parents=True, exist_ok=True)
    args.report.write_text(json.dumps(report, indent=2))
    print(json.dumps(report, indent=2))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
