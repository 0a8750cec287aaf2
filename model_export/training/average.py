"""``python -m model_export.training.average``: a weighted average of checkpoints of one network (a "model soup").

Two fine-tunes from the same start lie in one basin of the loss; the weighted mean of their parameters
(Wortsman et al., 2022, "Model soups") can keep what each does well. It is chosen on validation like any other
model: ``python -m model_export.evaluation.evaluate --split val``.

    python -m model_export.training.average runs/v2/m5rs/best.pt:0.25 runs/v2/m5rt/best.pt:0.75 \\
        --out runs/v2/m5mix/best.pt

Every checkpoint must have the same network (``model_config``), raster (``raster_spec``) and parameter names and
shapes; the one exception is a raster preset that draws the same pixels around another anchor or derives omitted inputs otherwise (a fine-tune that
re-centred the model, ``RasterSpec.anchor``, or re-derived its inputs): the average takes the last checkpoint's. Floating-point parameters and buffers (batch-norm statistics included) are averaged in float64 with the
weights (which must be positive; they are normalised to sum to 1) and cast back; integer buffers (batch-norm's
step counters) are taken from the last checkpoint. The output is a copy of the last checkpoint with the averaged
``model_state``, without the optimizer state (a soup is a model, not a run to resume), and with ``averaged_from``
naming its parts.
"""

from __future__ import annotations

import argparse
import sys
from collections.abc import Sequence
from pathlib import Path
from typing import Any


def parse_part(text: str) -> tuple[Path, float]:
    """``PATH:WEIGHT`` (the weight after the last colon) → (path, weight)."""
    path, sep, weight = text.rpartition(":")
    if not sep or not path:
        raise ValueError(f"expected PATH:WEIGHT, got {text!r}")
    try:
        w = float(weight)
    except ValueError:
        raise ValueError(f"weight of {path!r} is not a number: {weight!r}") from None
    if not w > 0:
        raise ValueError(f"weight of {path!r} must be > 0, got {w!r}")
    return Path(path), w


def _recentring(c: dict[str, Any], last: dict[str, Any]) -> bool:
    """Whether ``c`` differs from ``last`` only by a raster preset that draws the same pixels around another anchor or derivation
    (:func:`model_export.training.train.recentred`): the average is served the last one's way."""
    from model_export.training.train import recentred
    from service.raster import RasterSpec

    mc, ml = c.get("model_config") or {}, last.get("model_config") or {}

    def rest(cfg: dict[str, Any]) -> dict[str, Any]:
        return {k: v for k, v in cfg.items() if k != "raster_preset"}

    if not mc or mc.get("raster_preset") == ml.get("raster_preset") or rest(mc) != rest(ml):
        return False
    try:
        spec = RasterSpec.model_validate(last.get("raster_spec"))
    except ValueError:
        return False
    return recentred(mc.get("raster_preset"), spec)


def average(checkpoints: Sequence[dict[str, Any]], weights: Sequence[float]) -> dict[str, Any]:
    """The weighted average of ``checkpoints`` (module docstring); ``weights`` are normalised."""
    import torch

    if len(checkpoints) < 2 or len(checkpoints) != len(weights):
        raise ValueError(f"need two or more checkpoints with one weight each, got {len(checkpoints)} and {len(weights)}")
    if min(weights) <= 0:
        raise ValueError(f"weights must be > 0, got {list(weights)}")
    last = checkpoints[-1]
    for i, c in enumerate(checkpoints[:-1]):
        if _recentring(c, last):
            continue
        for key in ("model_config", "raster_spec"):
            if c.get(key) != last.get(key):
                raise ValueError(f"checkpoint {i} has another {key} than the last one: {c.get(key)} != {last.get(key)}")
        a, b = c["model_state"], last["model_state"]
        if a.keys() != b.keys() or any(a[k].shape != b[k].shape for k in b):
            raise ValueError(f"checkpoint {i} has other parameter names or shapes than the last one")
    total = float(sum(weights))
    w = [x / total for x in weights]
    state: dict[str, Any] = {}
    for k, ref in last["model_state"].items():
        if ref.is_floating_point():
            acc = torch.zeros(ref.shape, dtype=torch.float64)
            for c, wi in zip(checkpoints, w):
                acc += wi * c["model_state"][k].double()
            state[k] = acc.to(ref.dtype)
        else:
            state[k] = ref.clone()
    out = {k: v for k, v in last.items() if k != "optimizer"}
    out["model_state"] = state
    return out


def main(argv: Sequence[str] | None = None) -> int:
    import torch

    ap = argparse.ArgumentParser(prog="python -m model_export.training.average", description=__doc__,
                                 formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("parts", nargs="+", metavar="PATH:WEIGHT", help="checkpoints and their weights (two or more)")
    ap.add_argument("--out", type=Path, required=True)
    args = ap.parse_args(argv)
    try:
        parts = [parse_part(p) for p in args.parts]
        ckpts = [torch.load(p, map_location="cpu", weights_only=True) for p, _ in parts]
        soup = average(ckpts, [w for _, w in parts])
    except (ValueError, OSError) as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2
    soup["averaged_from"] = [{"path": str(p), "weight": w} for p, w in parts]
    args.out.parent.mkdir(parents=True, exist_ok=True)
    torch.save(soup, args.out)
    print(f"wrote {args.out}: " + " + ".join(f"{w:g} x {p}" for p, w in parts))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
