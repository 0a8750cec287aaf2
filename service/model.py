"""The model file: its contract, loading it into onnxruntime, running it and decoding its output.

Model file contract
===================
One ``.onnx`` file. The training side writes exactly this; the service refuses anything else
with a :class:`ModelError` that names the file and the problem.

Inputs
  * ``raster`` — ``uint8 [batch, S, S, 3]``: RGB, NHWC, exactly what
    :func:`service.raster.rasterize` returns for the file's own RasterSpec (S = ``size_px``).
  * ``state`` — ``float32 [batch, 3]``: speed m/s, accel m/s², yaw_rate rad/s of the newest
    resampled state (:attr:`service.history.ResampledHistory.state_vector`).

Outputs
  * ``trajectories`` — ``float32 [batch, M, H, 2]``: agent frame metres (+x forward, +y left,
    origin at the newest position); step k (0-based) is at ``t_newest + (k+1)·step_s``.
  * ``probabilities`` — ``float32 [batch, M]``: softmax already applied (rows sum to 1).
  * ``logits`` — ``float32 [batch, M]``, optional.

The batch axis must be dynamic; every other axis fixed and equal to the metadata.

Metadata
  ``metadata_props`` key :data:`METADATA_KEY` (``"mmp_metadata"``) holds one JSON document,
  validated by :class:`ModelMetadata`::

    {"format_version": 1,
     "name": "mtp-mobilenetv2", "version": "2026.12.13", "created_utc": "2026-12-13T06:00:00Z",
     "raster_spec": {"name": "cpu96", "size_px": 96, "pixel_size_m": 1.0, "agent_px": [48.0, 24.0],
                     "history_steps": 6, "history_step_s": 0.5, "fade_delta": 0.1},
     "horizon_s": 6.0, "step_s": 0.5, "horizon_steps": 12, "modes": 5,
     "inputs":  [{"name": "raster", "dtype": "uint8", "shape": ["batch", 96, 96, 3], "layout": "NHWC", "units": "RGB 0-255"},
                 {"name": "state", "dtype": "float32", "shape": ["batch", 3], "layout": "speed,accel,yaw_rate",
                  "units": "m/s, m/s², rad/s"}],
     "outputs": [{"name": "trajectories", "dtype": "float32", "shape": ["batch", 5, 12, 2], "layout": "B,M,H,xy",
                  "frame": "agent", "units": "m"},
                 {"name": "probabilities", "dtype": "float32", "shape": ["batch", 5], "layout": "B,M", "units": "softmax"},
                 {"name": "logits", "dtype": "float32", "shape": ["batch", 5], "layout": "B,M"}],
     "training_data": {"dataset_hash": "…", "samples": 120000, "sites": ["…"]},
     "evaluation": {"minADE_5": 1.2, "minFDE_5": 2.9, "miss_rate_2m": 0.21},
     "quantization": null,
     "drive_side": "right",
     "network": {"...": "ModelConfig.to_dict(), informational"}}

  ``drive_side`` (optional, null when absent): the traffic side the model was trained for; the
  service mirrors the inputs from sites with the other drive side and mirrors the outputs back
  (:mod:`service.drive_side`). Null: inputs go in as they are, whatever the site.

  :meth:`ModelMetadata.create` builds it with the standard ``inputs``/``outputs``.

The exporter calls :func:`attach_metadata` (on an ``onnx.ModelProto``) or
:func:`write_metadata` (on a file), then :func:`load_model` on the written file to verify
it exactly as the service will. The service itself never imports ``onnx``: it reads the
metadata through onnxruntime's ``get_modelmeta().custom_metadata_map``.
"""

from __future__ import annotations

import hashlib
import json
import math
import time
from dataclasses import dataclass
from datetime import UTC, datetime
from pathlib import Path
from typing import Any, Literal

import numpy as np
import numpy.typing as npt
from pydantic import BaseModel, ConfigDict, Field, ValidationError, field_validator, model_validator

from service.drive_side import check_mirrorable
from service.raster import RasterSpec

METADATA_KEY = "mmp_metadata"
FORMAT_VERSION: Literal[1] = 1
INPUT_NAMES = ("raster", "state")
REQUIRED_OUTPUTS = ("trajectories", "probabilities")
OPTIONAL_OUTPUTS = ("logits",)
_ORT_DTYPES = {"tensor(uint8)": "uint8", "tensor(float)": "float32"}


class ModelError(ValueError):
    """A model file the service refuses. The message names the file and the problem."""


class TensorInfo(BaseModel):
    """One graph input or output as the metadata describes it."""

    model_config = ConfigDict(extra="forbid", frozen=True)

    name: str = Field(description="Tensor name in the ONNX graph.")
    dtype: Literal["uint8", "float32"] = Field(description="Element type.")
    shape: list[int | str] = Field(description="Dimensions; a string is a symbolic (dynamic) axis, e.g. 'batch'.")
    layout: str | None = Field(default=None, description="Axis meaning, e.g. 'NHWC' or 'B,M,H,xy'.")
    frame: str | None = Field(default=None, description="Coordinate frame of the values, e.g. 'agent'.")
    units: str | None = Field(default=None, description="Units of the values.")
    description: str | None = None


class ModelMetadata(BaseModel):
    """The JSON document under ``metadata_props[mmp_metadata]`` (see the module docstring)."""

    model_config = ConfigDict(extra="forbid", frozen=True)

    format_version: Literal[1] = Field(description="Version of this metadata format.")
    name: str = Field(min_length=1, max_length=200, description="Model name.")
    version: str = Field(min_length=1, max_length=100, description="Model version.")
    created_utc: str = Field(description="When the file was exported, ISO 8601 UTC.")
    raster_spec: RasterSpec = Field(description="The rasterizer settings the model was trained with.")
    horizon_s: float = Field(gt=0.0, le=60.0, description="Prediction horizon, seconds (= horizon_steps · step_s).")
    step_s: float = Field(gt=0.0, le=10.0, description="Spacing of predicted points, seconds.")
    horizon_steps: int = Field(ge=1, le=600, description="H, predicted points per mode.")
    modes: int = Field(ge=1, le=64, description="M, predicted futures per agent.")
    inputs: list[TensorInfo] = Field(description="Graph inputs: raster, state.")
    outputs: list[TensorInfo] = Field(description="Graph outputs: trajectories, probabilities (, logits).")
    training_data: dict[str, Any] = Field(default_factory=dict, description="Identity of the training data.")
    evaluation: dict[str, Any] = Field(default_factory=dict, description="Evaluation figures (may be empty).")
    quantization: dict[str, Any] | None = Field(default=None, description="How the weights were quantized, if they were.")
    network: dict[str, Any] = Field(default_factory=dict, description="Network configuration (informational).")
    drive_side: Literal["right", "left"] | None = Field(
        default=None,
        description="Traffic side the model was trained for: inputs from sites with the other drive side are mirrored "
        "(agent frame y -> -y) before the model and its outputs mirrored back (service.drive_side). "
        "null: no canonicalisation.",
    )

    @field_validator("created_utc")
    @classmethod
    def _iso_time(cls, v: str) -> str:
        try:
            datetime.fromisoformat(v.replace("Z", "+00:00"))
        except ValueError:
            raise ValueError(f"created_utc {v!r} is not an ISO 8601 time") from None
        return v

    @model_validator(mode="after")
    def _consistent(self) -> "ModelMetadata":
        if not math.isclose(self.horizon_s, self.horizon_steps * self.step_s, rel_tol=1e-6, abs_tol=1e-6):
            raise ValueError(
                f"horizon_s {self.horizon_s!r} != horizon_steps {self.horizon_steps} x step_s {self.step_s!r}"
            )
        s, m, h = self.raster_spec.size_px, self.modes, self.horizon_steps
        want_in: dict[str, tuple[str, list[int | None]]] = {"raster": ("uint8", [None, s, s, 3]), "state": ("float32", [None, 3])}
        want_out: dict[str, tuple[str, list[int | None]]] = {
            "trajectories": ("float32", [None, m, h, 2]),
            "probabilities": ("float32", [None, m]),
            "logits": ("float32", [None, m]),
        }
        _check_tensors("inputs", self.inputs, want_in, required=INPUT_NAMES)
        _check_tensors("outputs", self.outputs, want_out, required=REQUIRED_OUTPUTS)
        if self.drive_side is not None:
            check_mirrorable(self.raster_spec)
        return self

    @classmethod
    def create(
        cls,
        *,
        name: str,
        version: str,
        raster_spec: RasterSpec,
        modes: int,
        horizon_steps: int,
        step_s: float,
        training_data: dict[str, Any] | None = None,
        evaluation: dict[str, Any] | None = None,
        quantization: dict[str, Any] | None = None,
        network: dict[str, Any] | None = None,
        with_logits: bool = True,
        created_utc: str | None = None,
        drive_side: Literal["right", "left"] | None = None,
    ) -> "ModelMetadata":
        """Metadata with the standard ``inputs``/``outputs`` for the contract in the module docstring."""
        s = raster_spec.size_px
        outputs = [
            TensorInfo(name="trajectories", dtype="float32", shape=["batch", modes, horizon_steps, 2], layout="B,M,H,xy",
                       frame="agent", units="m", description=f"step k at t_newest + (k+1)*{step_s:g} s; +x forward, +y left"),
            TensorInfo(name="probabilities", dtype="float32", shape=["batch", modes], layout="B,M", units="softmax",
                       description="mode probabilities, rows sum to 1"),
        ]
        if with_logits:
            outputs.append(TensorInfo(name="logits", dtype="float32", shape=["batch", modes], layout="B,M",
                                      description="pre-softmax mode scores"))
        return cls(
            format_version=FORMAT_VERSION,
            name=name,
            version=version,
            created_utc=created_utc or datetime.now(UTC).strftime("%Y-%m-%dT%H:%M:%SZ"),
            raster_spec=raster_spec,
            horizon_s=horizon_steps * step_s,
            step_s=step_s,
            horizon_steps=horizon_steps,
            modes=modes,
            inputs=[
                TensorInfo(name="raster", dtype="uint8", shape=["batch", s, s, 3], layout="NHWC", units="RGB 0-255",
                           description="service.raster.rasterize output"),
                TensorInfo(name="state", dtype="float32", shape=["batch", 3], layout="speed,accel,yaw_rate",
                           units="m/s, m/s^2, rad/s", description="newest resampled state"),
            ],
            outputs=outputs,
            training_data=training_data or {},
            evaluation=evaluation or {},
            quantization=quantization,
            network=network or {},
            drive_side=drive_side,
        )


def _check_tensors(
    what: str, got: list[TensorInfo], want: dict[str, tuple[str, list[int | None]]], required: tuple[str, ...]
) -> None:
    names = [t.name for t in got]
    if len(set(names)) != len(names):
        raise ValueError(f"{what}: duplicate tensor names {names}")
    unknown = sorted(set(names) - set(want))
    if unknown:
        raise ValueError(f"{what}: unexpected tensors {unknown}; the contract has {sorted(want)}")
    missing = [n for n in required if n not in names]
    if missing:
        raise ValueError(f"{what}: missing tensors {missing}")
    for t in got:
        dtype, shape = want[t.name]
        if t.dtype != dtype:
            raise ValueError(f"{what}: {t.name} has dtype {t.dtype}, the contract says {dtype}")
        if len(t.shape) != len(shape):
            raise ValueError(f"{what}: {t.name} has shape {t.shape}, expected {_fmt_shape(shape)}")
        if not isinstance(t.shape[0], str):
            raise ValueError(f"{what}: {t.name} batch axis must be symbolic (e.g. 'batch'), got {t.shape[0]!r}")
        for i, (a, b) in enumerate(zip(t.shape[1:], shape[1:]), start=1):
            if a != b:
                raise ValueError(f"{what}: {t.name} axis {i} is {a!r}, expected {b} from raster_spec/modes/horizon_steps")


def _fmt_shape(shape: list[int | None]) -> str:
    return "[" + ", ".join("batch" if d is None else str(d) for d in shape) + "]"


# ----------------------------------------------------------------------------- writing (export side)


def attach_metadata(model_proto: Any, metadata: ModelMetadata) -> Any:
    """Put ``metadata`` into an ``onnx.ModelProto``'s ``metadata_props`` (replacing an old entry); returns it.

    Needs no ``onnx`` import: it only touches the protobuf fields.
    """
    doc = metadata.model_dump_json()
    keep = [(p.key, p.value) for p in model_proto.metadata_props if p.key != METADATA_KEY]
    del model_proto.metadata_props[:]
    for k, v in keep:
        entry = model_proto.metadata_props.add()
        entry.key, entry.value = k, v
    entry = model_proto.metadata_props.add()
    entry.key, entry.value = METADATA_KEY, doc
    return model_proto


def write_metadata(onnx_path: str | Path, metadata: ModelMetadata) -> None:
    """Attach ``metadata`` to the model file at ``onnx_path`` in place (imports ``onnx``, the train extra).

    Verify the result with :func:`load_model`.
    """
    import onnx  # local: the serving install does not have onnx

    path = Path(onnx_path)
    proto = onnx.load(str(path))
    attach_metadata(proto, metadata)
    onnx.save(proto, str(path))


# ----------------------------------------------------------------------------- loading (service side)


@dataclass
class LoadedModel:
    """An onnxruntime session with its validated metadata. ``run`` is not re-entrant: one thread calls it."""

    path: Path
    sha256: str
    size_bytes: int
    metadata: ModelMetadata
    session: Any  # onnxruntime.InferenceSession
    intra_op_threads: int
    output_names: tuple[str, str] = REQUIRED_OUTPUTS

    @property
    def spec(self) -> RasterSpec:
        return self.metadata.raster_spec

    def run(self, raster: npt.NDArray[np.uint8], state: npt.NDArray[np.float32]) -> tuple[
        npt.NDArray[np.float32], npt.NDArray[np.float32]
    ]:
        """raster uint8 (B, S, S, 3), state float32 (B, 3) → trajectories (B, M, H, 2) agent-frame m, probabilities (B, M).

        One onnxruntime call. Raises ``RuntimeError`` when the outputs have the wrong shape.
        """
        b = raster.shape[0]
        traj, probs = self.session.run(list(self.output_names), {"raster": raster, "state": state})
        md = self.metadata
        if traj.shape != (b, md.modes, md.horizon_steps, 2) or probs.shape != (b, md.modes):
            raise RuntimeError(
                f"{self.path.name}: outputs have shapes {traj.shape} / {probs.shape}, "
                f"expected {(b, md.modes, md.horizon_steps, 2)} / {(b, md.modes)}"
            )
        return traj, probs

    def dummy_inputs(self, batch: int) -> tuple[npt.NDArray[np.uint8], npt.NDArray[np.float32]]:
        """Plausible inputs for warm-up: an all-drivable raster and a vehicle at 5 m/s."""
        s = self.spec.size_px
        raster = np.full((batch, s, s, 3), 255, dtype=np.uint8)
        state = np.tile(np.array([[5.0, 0.0, 0.0]], dtype=np.float32), (batch, 1))
        return raster, state

    def warmup(self, runs: int, batch_sizes: tuple[int, ...] = (1,)) -> float:
        """Run ``runs`` inferences at each batch size; returns the seconds spent."""
        t0 = time.perf_counter()
        for b in batch_sizes:
            inputs = self.dummy_inputs(b)
            for _ in range(runs):
                self.run(*inputs)
        return time.perf_counter() - t0

    def describe(self) -> dict[str, Any]:
        """What ``GET /v1/model`` shows: metadata, file identity and runtime settings."""
        import onnxruntime as ort

        out: dict[str, Any] = {"file": self.path.name, "sha256": self.sha256, "size_bytes": self.size_bytes}
        out.update(self.metadata.model_dump(mode="json"))
        out["runtime"] = {
            "onnxruntime": ort.__version__,
            "providers": list(self.session.get_providers()),
            "intra_op_threads": self.intra_op_threads,
            "inter_op_threads": 1,
        }
        return out


def _session_options(intra_op_threads: int) -> Any:
    import onnxruntime as ort

    so = ort.SessionOptions()
    so.intra_op_num_threads = intra_op_threads
    so.inter_op_num_threads = 1
    so.execution_mode = ort.ExecutionMode.ORT_SEQUENTIAL
    so.graph_optimization_level = ort.GraphOptimizationLevel.ORT_ENABLE_ALL
    so.add_session_config_entry("session.intra_op.allow_spinning", "0")
    so.add_session_config_entry("session.inter_op.allow_spinning", "0")
    so.log_severity_level = 3
    return so


def read_metadata(session: Any, source: str) -> ModelMetadata:
    """Parse and validate the ``mmp_metadata`` document of an onnxruntime session."""
    props = dict(session.get_modelmeta().custom_metadata_map)
    doc = props.get(METADATA_KEY)
    if doc is None:
        raise ModelError(f"{source}: no '{METADATA_KEY}' entry in metadata_props (keys: {sorted(props)}); "
                         "export with service.model.attach_metadata")
    try:
        raw = json.loads(doc)
    except json.JSONDecodeError as exc:
        raise ModelError(f"{source}: '{METADATA_KEY}' is not valid JSON: {exc}") from None
    try:
        return ModelMetadata.model_validate(raw)
    except ValidationError as exc:
        problems = "; ".join(
            f"{'.'.join(str(p) for p in e['loc']) or '<document>'}: {e['msg']}" for e in exc.errors(include_url=False)
        )
        raise ModelError(f"{source}: '{METADATA_KEY}' does not validate: {problems}") from None


def check_graph(session: Any, metadata: ModelMetadata, source: str) -> None:
    """Refuse a graph whose inputs/outputs disagree with the metadata (names, dtypes, fixed axes, dynamic batch)."""
    for kind, nodes, described in (
        ("input", session.get_inputs(), metadata.inputs),
        ("output", session.get_outputs(), metadata.outputs),
    ):
        graph = {n.name: n for n in nodes}
        meta = {t.name: t for t in described}
        if set(graph) != set(meta):
            raise ModelError(
                f"{source}: graph {kind}s {sorted(graph)} disagree with the metadata's {sorted(meta)}"
            )
        for name, t in meta.items():
            node = graph[name]
            dtype = _ORT_DTYPES.get(node.type, node.type)
            if dtype != t.dtype:
                raise ModelError(f"{source}: graph {kind} {name!r} is {node.type}, metadata says {t.dtype}")
            gshape = list(node.shape)
            if len(gshape) != len(t.shape):
                raise ModelError(f"{source}: graph {kind} {name!r} has shape {gshape}, metadata says {t.shape}")
            if isinstance(gshape[0], int):
                raise ModelError(
                    f"{source}: graph {kind} {name!r} has a fixed batch axis {gshape[0]}; export with a dynamic batch axis"
                )
            for i, (g, m) in enumerate(zip(gshape[1:], t.shape[1:]), start=1):
                if isinstance(g, int) and g != m:
                    raise ModelError(f"{source}: graph {kind} {name!r} axis {i} is {g}, metadata says {m}")


def load_model(path: str | Path, *, intra_op_threads: int = 1) -> LoadedModel:
    """Read, hash, validate and open a model file; one trial inference checks the output shapes and the softmax.

    Raises :class:`ModelError` (naming the file) for a missing, unreadable, corrupt or truncated file, missing or
    invalid metadata, a graph that disagrees with the metadata, or outputs that break the contract.
    """
    import onnxruntime as ort

    p = Path(path)
    source = str(p.resolve()) if not p.is_absolute() else str(p)
    if not p.exists():
        raise ModelError(f"{source}: model file does not exist")
    if not p.is_file():
        raise ModelError(f"{source}: is not a file")
    try:
        data = p.read_bytes()
    except OSError as exc:
        raise ModelError(f"{source}: cannot read: {exc.strerror or exc}") from None
    if not data:
        raise ModelError(f"{source}: file is empty")
    try:
        session = ort.InferenceSession(data, sess_options=_session_options(intra_op_threads),
                                       providers=["CPUExecutionProvider"])
    except Exception as exc:  # onnxruntime raises its own exception types for corrupt files
        first = str(exc).strip().splitlines()[0] if str(exc).strip() else type(exc).__name__
        raise ModelError(f"{source}: not a loadable ONNX model (corrupt or truncated?): {first}") from None
    metadata = read_metadata(session, source)
    check_graph(session, metadata, source)
    model = LoadedModel(
        path=p, sha256=hashlib.sha256(data).hexdigest(), size_bytes=len(data), metadata=metadata, session=session,
        intra_op_threads=intra_op_threads,
    )
    try:
        traj, probs = model.run(*model.dummy_inputs(2))
    except Exception as exc:
        raise ModelError(f"{source}: trial inference failed: {str(exc).strip().splitlines()[0] if str(exc) else exc!r}") from None
    if not (np.isfinite(traj).all() and np.isfinite(probs).all()):
        raise ModelError(f"{source}: trial inference gave non-finite outputs")
    sums = probs.astype(np.float64).sum(axis=1)
    if not np.allclose(sums, 1.0, atol=1e-3) or (probs < 0).any():
        raise ModelError(
            f"{source}: 'probabilities' rows sum to {sums.tolist()} (or are negative); the contract wants softmax applied"
        )
    return model


# ----------------------------------------------------------------------------- decoding


def future_times(t_newest_s: npt.ArrayLike, horizon_steps: int, step_s: float) -> npt.NDArray[np.float64]:
    """(N,) newest times → (N, H) times of the predicted points, ``t_newest + (k+1)·step_s``."""
    t = np.asarray(t_newest_s, dtype=np.float64)
    return t[:, None] + step_s * np.arange(1, horizon_steps + 1, dtype=np.float64)[None, :]
