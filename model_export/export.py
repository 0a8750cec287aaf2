"""``python -m model_export.export``: a trained checkpoint → the ONNX file the service loads.

Steps: rebuild the network from the checkpoint (eval mode), export with ``torch.onnx.export``
(opset 17, dynamic batch axis, outputs ``trajectories``, ``logits``, ``probabilities``),
attach the metadata contract of :mod:`service.model` (RasterSpec from the training data,
horizon, modes, training-data identity, evaluation figures), ``onnx.checker``, then load the
file with :func:`service.model.load_model` — exactly as the service will — and check that
onnxruntime and torch agree on test samples (max abs difference ≤ 1e-4 m).

``--int8 PATH`` also writes a static QDQ int8 model (uint8 activations, int8 weights,
calibrated on training rasters) and reports its speed-up and minADE change; it replaces the
default file only if minADE worsens by less than 2 % and it is faster (``--promote-int8``).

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

from model_export import metrics
from model_export.evaluate import onnx_predict
from model_export.network import INPUT_NAMES, OUTPUT_NAMES, MTPNet, load_checkpoint
from model_export.samples import SampleSet
from service.model import LoadedModel, ModelMetadata, attach_metadata, load_model
from service.raster import RasterSpec

PARITY_TOL_M = 1e-4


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


def quantize_int8(plain_fp32: Path, out_plain: Path, calib: SampleSet, n_calib: int = 512) -> None:
    """Static QDQ int8 (uint8 activations, int8 weights), calibrated on training rasters."""
    import onnx
    from onnxruntime.quantization import CalibrationMethod, QuantFormat, QuantType, quantize_static
    from onnxruntime.quantization.shape_inference import quant_pre_process

    with tempfile.TemporaryDirectory() as d:
        pre = Path(d) / "pre.onnx"
        quant_pre_process(str(plain_fp32), str(pre), skip_symbolic_shape=True)
        # Only the backbone and the hidden layer are quantized: the last Gemm (metres and logits)
        # and everything after it (scale, reshape, softmax) stay float, so the outputs keep
        # their precision and the probabilities still sum to 1.
        gemms = [n.name for n in onnx.load(str(pre)).graph.node if n.op_type == "Gemm"]
        quantize_static(
            str(pre), str(out_plain), _Calib(calib, n_calib), quant_format=QuantFormat.QDQ,
            activation_type=QuantType.QUInt8, weight_type=QuantType.QInt8, per_channel=True,
            calibrate_method=CalibrationMethod.MinMax, op_types_to_quantize=["Conv", "Gemm"],
            nodes_to_exclude=gemms[-1:],
        )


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


def main(argv: Sequence[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="python -m model_export.export", description="Checkpoint → ONNX with metadata.")
    ap.add_argument("--checkpoint", required=True, type=Path)
    ap.add_argument("--data", required=True, type=Path, help="samples folder the model was trained on (…/samples/<preset>)")
    ap.add_argument("--out", required=True, type=Path, help="ONNX file to write, e.g. models/default.onnx")
    ap.add_argument("--name", default=None, help="model name (default mtp-m<M>-<preset>)")
    ap.add_argument("--version", default=time.strftime("%Y.%m.%d"))
    ap.add_argument("--evaluation", type=Path, help="reports/evaluation.json: its figures go into the metadata")
    ap.add_argument("--parity-samples", type=int, default=256)
    ap.add_argument("--int8", type=Path, help="also write a static int8 QDQ model here")
    ap.add_argument("--promote-int8", action="store_true", help="make the int8 file the default if it passes the 2 %% rule")
    ap.add_argument("--report", type=Path, default=Path("reports/export.json"))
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
        ev = json.loads(args.evaluation.read_text())
        evaluation = {"split": "test", "rows": ev.get("rows", []), "miss_threshold_m": ev.get("miss_threshold_m", 2.0)}
    train_extra: dict[str, Any] = {k: extra[k] for k in ("epoch", "best_val", "train_config") if k in extra}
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
        gt = test.arrays["future"].astype(np.float64)
        fp_traj, fp_prob = onnx_predict(lm, test)
        fp_ade = float(metrics.min_ade(fp_traj, gt).mean())
        report.update({"fp32": {"path": str(args.out), "bytes": args.out.stat().st_size, "sha256": lm.sha256, "parity": par,
                                "min_ade_test": fp_ade, "latency_ms_b1": time_model(lm, spec, 1) * 1e3,
                                "latency_ms_b32": time_model(lm, spec, 32) * 1e3, "threads": 2}})
        report["fp32"]["throughput_b16"] = 16 / time_model(lm, spec, 16)
        if args.int8:
            qplain = Path(d) / "int8.onnx"
            quantize_int8(plain, qplain, train)
            qmeta = build_metadata(model, spec, test.meta, name=name + "-int8", version=args.version, evaluation=evaluation,
                                   quantization={"method": "static QDQ", "activations": "uint8", "weights": "int8 per-channel",
                                                 "calibration": "512 training rasters, MinMax",
                                                 "quantized_ops": "Conv, hidden Gemm; output layer float"}, train_extra=train_extra,
                                   drive_side=side)
            qlm = write_model(qplain, args.int8, qmeta)
            q_traj, _ = onnx_predict(qlm, test)
            q_ade = float(metrics.min_ade(q_traj, gt).mean())
            q16 = 16 / time_model(qlm, spec, 16)
            change = (q_ade - fp_ade) / fp_ade
            report["int8"] = {"path": str(args.int8), "bytes": args.int8.stat().st_size, "min_ade_test": q_ade,
                              "min_ade_change": change, "throughput_b16": q16,
                              "speedup_b16": q16 / report["fp32"]["throughput_b16"],
                              "latency_ms_b1": time_model(qlm, spec, 1) * 1e3, "latency_ms_b32": time_model(qlm, spec, 32) * 1e3}
            passes = change < 0.02 and report["int8"]["speedup_b16"] > 1.0
            report["int8"]["passes_2pct_rule"] = passes
            print(f"int8: minADE {fp_ade:.3f} → {q_ade:.3f} m ({change:+.1%}), speed-up at batch 16 ×{report['int8']['speedup_b16']:.2f}")
            if passes and args.promote_int8:
                shutil.copyfile(args.int8, args.out)
                report["default"] = "int8"
            else:
                report["default"] = "fp32"
    args.report.parent.mkdir(parents=True, exist_ok=True)
    args.report.write_text(json.dumps(report, indent=2))
    print(json.dumps(report, indent=2))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
