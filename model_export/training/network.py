"""The torch model: MobileNetV2 backbone + MTP head, taking the *serving* inputs.

The module's ``forward`` takes exactly what the ONNX file takes, so the exported graph is
self-contained (no pre/post-processing outside it):

* ``raster`` — ``uint8`` (B, S, S, 3), RGB, the output of :func:`service.raster.rasterize`.
* ``state`` — ``float32`` (B, 3): speed m/s, accel m/s², yaw_rate rad/s (SI units).

and returns a tuple in :data:`OUTPUT_NAMES` order:

* ``trajectories`` — ``float32`` (B, M, H, 2), **agent frame** metres (+x forward, +y left),
  the positions at t = step_s, 2·step_s, …, H·step_s after the newest state.
* ``logits`` — ``float32`` (B, M), unnormalised mode scores.
* ``probabilities`` — ``float32`` (B, M), ``softmax(logits)``.

Inside: NHWC → NCHW (channels-last memory, which is what the permute of an NHWC tensor already
is), ``/255`` and a fixed per-channel mean/std; the state is standardised with buffers computed
from the training split; the head's trajectory values are multiplied by ``target_scale_m``.

nanoGPT style: this file imports nothing from training. A checkpoint stores the
:class:`ModelConfig` (as a plain dict) next to the weights so :func:`load_checkpoint`
rebuilds the model with :func:`build_model`; anything wrong with the file raises ``ValueError``.
"""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass, fields
from pathlib import Path
from typing import Any

import torch
from torch import Tensor, nn

#: ONNX / forward input and output names, in order.
INPUT_NAMES: tuple[str, str] = ("raster", "state")
OUTPUT_NAMES: tuple[str, str, str] = ("trajectories", "logits", "probabilities")

#: Fixed image normalisation applied after /255 (RGB). Rasters are mostly pure white/black/red,
#: so mid-grey centring with a unit-ish spread is all that is needed (no pretrained weights).
IMAGE_MEAN: tuple[float, float, float] = (0.5, 0.5, 0.5)
IMAGE_STD: tuple[float, float, float] = (0.5, 0.5, 0.5)

#: Checkpoint format tag; :func:`load_checkpoint` refuses anything else.
CHECKPOINT_FORMAT = "mine-mtp-checkpoint/1"

#: MobileNetV2 inverted-residual settings: expansion t, output channels c, repeats n, stride s.
MOBILENET_V2_SETTINGS: tuple[tuple[int, int, int, int], ...] = (
    (1, 16, 1, 1),
    (6, 24, 2, 2),
    (6, 32, 3, 2),
    (6, 64, 4, 2),
    (6, 96, 3, 1),
    (6, 160, 3, 2),
    (6, 320, 1, 1),
)


@dataclass
class ModelConfig:
    """Everything that rebuilds the network (stored in checkpoints and in the ONNX metadata).

    ``state_mean`` / ``state_std`` are in SI units (speed m/s, accel m/s², yaw_rate rad/s);
    ``target_scale_m`` multiplies the head's raw trajectory values (metres per unit).
    """

    modes: int = 3
    horizon_steps: int = 12
    step_s: float = 0.5
    width_mult: float = 0.5
    hidden: int = 512
    raster_preset: str = "cpu96"
    raster_size_px: int = 96
    dropout: float = 0.0
    state_mean: tuple[float, float, float] = (0.0, 0.0, 0.0)
    state_std: tuple[float, float, float] = (1.0, 1.0, 1.0)
    target_scale_m: float = 1.0
    last_channel: int = 1280
    drive_side: str | None = None  # traffic side it is trained for / fed (service.drive_side); None: as rendered
    #: probabilities = softmax(logits / T); 1 while training, fitted on the validation split afterwards
    #: (``python -m model_export.training.calibrate``) so a top probability of p is right about p of the time
    logit_temperature: float = 1.0

    def __post_init__(self) -> None:
        self.state_mean = tuple(float(v) for v in self.state_mean)  # type: ignore[assignment]
        self.state_std = tuple(float(v) for v in self.state_std)  # type: ignore[assignment]
        if self.modes < 1:
            raise ValueError(f"modes must be >= 1, got {self.modes!r}")
        if self.horizon_steps < 1:
            raise ValueError(f"horizon_steps must be >= 1, got {self.horizon_steps!r}")
        if not self.step_s > 0:
            raise ValueError(f"step_s must be > 0 s, got {self.step_s!r}")
        if not self.width_mult > 0:
            raise ValueError(f"width_mult must be > 0, got {self.width_mult!r}")
        if self.hidden < 1:
            raise ValueError(f"hidden must be >= 1, got {self.hidden!r}")
        if self.raster_size_px < 16:
            raise ValueError(f"raster_size_px must be >= 16, got {self.raster_size_px!r}")
        if not 0.0 <= self.dropout < 1.0:
            raise ValueError(f"dropout must be in [0, 1), got {self.dropout!r}")
        if len(self.state_mean) != 3 or len(self.state_std) != 3:
            raise ValueError(f"state_mean/state_std need 3 values, got {self.state_mean!r} / {self.state_std!r}")
        if not all(math.isfinite(s) and s > 0 for s in self.state_std):
            raise ValueError(f"state_std must be finite and > 0, got {self.state_std!r}")
        if not (math.isfinite(self.target_scale_m) and self.target_scale_m > 0):
            raise ValueError(f"target_scale_m must be finite and > 0, got {self.target_scale_m!r}")
        if not (math.isfinite(self.logit_temperature) and 0.05 <= self.logit_temperature <= 20.0):
            raise ValueError(f"logit_temperature must be within [0.05, 20], got {self.logit_temperature!r}")
        if self.drive_side not in (None, "right", "left"):
            raise ValueError(f"drive_side must be 'right', 'left' or None, got {self.drive_side!r}")

    @property
    def outputs_per_sample(self) -> int:
        """Head width: M·H·2 trajectory values followed by M logits."""
        return self.modes * self.horizon_steps * 2 + self.modes

    def to_dict(self) -> dict[str, Any]:
        """Plain JSON-able dict (tuples become lists)."""
        d = asdict(self)
        d["state_mean"] = list(self.state_mean)
        d["state_std"] = list(self.state_std)
        return d

    @classmethod
    def from_dict(cls, d: dict[str, Any]) -> "ModelConfig":
        """Inverse of :meth:`to_dict`; ``ValueError`` on unknown keys (fail loudly)."""
        known = {f.name for f in fields(cls)}
        unknown = sorted(set(d) - known)
        if unknown:
            raise ValueError(f"unknown ModelConfig keys {unknown}; known: {sorted(known)}")
        kw = dict(d)
        for k in ("state_mean", "state_std"):
            if k in kw:
                kw[k] = tuple(kw[k])
        return cls(**kw)


def _make_divisible(v: float, divisor: int = 8, min_value: int | None = None) -> int:
    """Round channel count ``v`` to a multiple of ``divisor`` without dropping more than 10 %."""
    min_value = divisor if min_value is None else min_value
    new_v = max(min_value, int(v + divisor / 2) // divisor * divisor)
    if new_v < 0.9 * v:
        new_v += divisor
    return new_v


class ConvBNReLU(nn.Sequential):
    """Conv2d (no bias) → BatchNorm2d → ReLU6."""

    def __init__(self, in_ch: int, out_ch: int, kernel: int = 3, stride: int = 1, groups: int = 1) -> None:
        pad = (kernel - 1) // 2
        super().__init__(
            nn.Conv2d(in_ch, out_ch, kernel, stride, pad, groups=groups, bias=False),
            nn.BatchNorm2d(out_ch),
            nn.ReLU6(inplace=True),
        )


class InvertedResidual(nn.Module):
    """MobileNetV2 block: 1x1 expand (t) → 3x3 depthwise (stride) → 1x1 linear projection.

    Residual connection when stride is 1 and the channel count is unchanged.
    """

    def __init__(self, in_ch: int, out_ch: int, stride: int, expand_ratio: int) -> None:
        super().__init__()
        if stride not in (1, 2):
            raise ValueError(f"stride must be 1 or 2, got {stride!r}")
        hidden = int(round(in_ch * expand_ratio))
        self.use_res = stride == 1 and in_ch == out_ch
        layers: list[nn.Module] = []
        if expand_ratio != 1:
            layers.append(ConvBNReLU(in_ch, hidden, kernel=1))
        layers += [
            ConvBNReLU(hidden, hidden, kernel=3, stride=stride, groups=hidden),
            nn.Conv2d(hidden, out_ch, 1, 1, 0, bias=False),
            nn.BatchNorm2d(out_ch),
        ]
        self.conv = nn.Sequential(*layers)

    def forward(self, x: Tensor) -> Tensor:
        """(B, in_ch, h, w) → (B, out_ch, h/stride, w/stride)."""
        if self.use_res:
            return x + self.conv(x)
        return self.conv(x)


class MobileNetV2Features(nn.Module):
    """MobileNetV2 feature extractor (no classifier): (B, 3, S, S) → (B, last_channel, S/32, S/32)."""

    def __init__(self, width_mult: float = 1.0, last_channel: int = 1280, round_nearest: int = 8) -> None:
        super().__init__()
        in_ch = _make_divisible(32 * width_mult, round_nearest)
        self.out_channels = _make_divisible(last_channel * max(1.0, width_mult), round_nearest)
        layers: list[nn.Module] = [ConvBNReLU(3, in_ch, kernel=3, stride=2)]
        for t, c, n, s in MOBILENET_V2_SETTINGS:
            out_ch = _make_divisible(c * width_mult, round_nearest)
            for i in range(n):
                layers.append(InvertedResidual(in_ch, out_ch, s if i == 0 else 1, t))
                in_ch = out_ch
        layers.append(ConvBNReLU(in_ch, self.out_channels, kernel=1))
        self.features = nn.Sequential(*layers)
        for m in self.modules():
            if isinstance(m, nn.Conv2d):
                nn.init.kaiming_normal_(m.weight, mode="fan_out")
            elif isinstance(m, nn.BatchNorm2d):
                nn.init.ones_(m.weight)
                nn.init.zeros_(m.bias)

    def forward(self, x: Tensor) -> Tensor:
        """(B, 3, S, S) float → (B, C, S/32, S/32)."""
        out: Tensor = self.features(x)
        return out


class MTPNet(nn.Module):
    """Raster + state → M trajectories (agent frame, metres) and their probabilities.

    ``forward(raster uint8 (B,S,S,3) RGB, state float32 (B,3) SI)`` →
    ``(trajectories (B,M,H,2) m, logits (B,M), probabilities (B,M))``.
    """

    img_scale: Tensor
    img_shift: Tensor
    state_mean: Tensor
    state_std: Tensor
    target_scale: Tensor

    def __init__(self, config: ModelConfig) -> None:
        super().__init__()
        self.config = config
        self.channels_last = False
        self.backbone = MobileNetV2Features(config.width_mult, config.last_channel)
        feat = self.backbone.out_channels
        self.head = nn.Sequential(
            nn.Linear(feat + 3, config.hidden),
            nn.ReLU(inplace=True),
            nn.Dropout(config.dropout),
            nn.Linear(config.hidden, config.outputs_per_sample),
        )
        # (x/255 − mean)/std  ==  x·img_scale + img_shift
        mean = torch.tensor(IMAGE_MEAN, dtype=torch.float32)
        std = torch.tensor(IMAGE_STD, dtype=torch.float32)
        self.register_buffer("img_scale", (1.0 / (255.0 * std)).view(1, 3, 1, 1))
        self.register_buffer("img_shift", (-mean / std).view(1, 3, 1, 1))
        self.register_buffer("state_mean", torch.tensor(config.state_mean, dtype=torch.float32))
        self.register_buffer("state_std", torch.tensor(config.state_std, dtype=torch.float32))
        self.register_buffer("target_scale", torch.tensor(config.target_scale_m, dtype=torch.float32))

    def set_channels_last(self, enabled: bool = True) -> "MTPNet":
        """Switch weights and the internal image tensor to channels-last (faster on CPU); returns self."""
        self.channels_last = enabled
        self.to(memory_format=torch.channels_last if enabled else torch.contiguous_format)  # type: ignore[call-overload]
        return self

    def forward(self, raster: Tensor, state: Tensor) -> tuple[Tensor, Tensor, Tensor]:
        """raster uint8 (B,S,S,3) RGB, state float32 (B,3) [m/s, m/s², rad/s] →
        (trajectories (B,M,H,2) agent-frame metres, logits (B,M), probabilities (B,M))."""
        cfg = self.config
        x = raster.permute(0, 3, 1, 2).to(torch.float32)  # NCHW view over NHWC memory
        if self.channels_last:
            x = x.contiguous(memory_format=torch.channels_last)
        else:
            x = x.contiguous()
        x = x * self.img_scale + self.img_shift
        f = self.backbone(x).mean(dim=(2, 3))  # global average pool → (B, C)
        s = (state.to(torch.float32) - self.state_mean) / self.state_std
        out = self.head(torch.cat([f, s], dim=1))
        n_traj = cfg.modes * cfg.horizon_steps * 2
        traj = out[:, :n_traj].reshape(-1, cfg.modes, cfg.horizon_steps, 2) * self.target_scale
        logits = out[:, n_traj:]
        probs = torch.softmax(logits / cfg.logit_temperature if cfg.logit_temperature != 1.0 else logits, dim=1)
        return traj, logits, probs


def build_model(config: ModelConfig) -> MTPNet:
    """Build an (untrained, or to-be-loaded) :class:`MTPNet` from its config."""
    return MTPNet(config)


def count_parameters(model: nn.Module) -> int:
    """Number of trainable parameters."""
    return sum(p.numel() for p in model.parameters() if p.requires_grad)


def checkpoint_dict(model: MTPNet, **extra: Any) -> dict[str, Any]:
    """The on-disk checkpoint document: format tag, model config, weights, plus ``extra``
    (optimizer state, train config, epoch, best val, …). Weights are saved in contiguous format."""
    reserved = {"format", "model_config", "model_state"}
    clash = reserved & set(extra)
    if clash:
        raise ValueError(f"extra keys {sorted(clash)} are reserved")
    state = {k: v.detach().contiguous().clone() for k, v in model.state_dict().items()}
    return {"format": CHECKPOINT_FORMAT, "model_config": model.config.to_dict(), "model_state": state, **extra}


def save_checkpoint(path: str | Path, model: MTPNet, **extra: Any) -> None:
    """Write :func:`checkpoint_dict` atomically (temp file + rename) to ``path``."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(path.name + ".tmp")
    torch.save(checkpoint_dict(model, **extra), tmp)
    tmp.replace(path)


def load_checkpoint(path: str | Path, map_location: str = "cpu") -> tuple[MTPNet, ModelConfig, dict[str, Any]]:
    """Load a checkpoint → ``(model in eval mode, config, extra)``; ``ValueError`` if it is not one of ours."""
    path = Path(path)
    if not path.is_file():
        raise ValueError(f"{path}: no such checkpoint file")
    doc = torch.load(path, map_location=map_location, weights_only=True)
    if not isinstance(doc, dict) or doc.get("format") != CHECKPOINT_FORMAT:
        fmt = doc.get("format") if isinstance(doc, dict) else type(doc).__name__
        raise ValueError(f"{path}: not a {CHECKPOINT_FORMAT} checkpoint (format {fmt!r})")
    for key in ("model_config", "model_state"):
        if key not in doc:
            raise ValueError(f"{path}: checkpoint lacks {key!r}")
    config = ModelConfig.from_dict(doc["model_config"])
    model = build_model(config)
    try:
        model.load_state_dict(doc["model_state"], strict=True)
    except RuntimeError as e:
        raise ValueError(f"{path}: weights do not match its config: {e}") from None
    model.eval()
    extra = {k: v for k, v in doc.items() if k not in ("format", "model_config", "model_state")}
    return model, config, extra


__all__ = [
    "CHECKPOINT_FORMAT",
    "INPUT_NAMES",
    "OUTPUT_NAMES",
    "ModelConfig",
    "MTPNet",
    "MobileNetV2Features",
    "InvertedResidual",
    "build_model",
    "count_parameters",
    "checkpoint_dict",
    "save_checkpoint",
    "load_checkpoint",
]
