"""The torch checkpoint shipped beside the model file is the served model: same weights, same outputs, same file."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import torch

from model_export.export import BASE_CHECKPOINT_KEYS, PARITY_TOL_M, base_checkpoint_path, write_base_checkpoint
from model_export.training.network import load_checkpoint
from service.model import load_model

REPO = Path(__file__).resolve().parents[1]
SHIPPED = REPO / "models" / "default.onnx"


def test_shipped_checkpoint_is_the_shipped_model() -> None:
    lm = load_model(SHIPPED, intra_op_threads=1)
    model, cfg, extra = load_checkpoint(base_checkpoint_path(SHIPPED))
    assert extra["onnx_sha256"] == lm.sha256
    assert "optimizer" not in extra and "torch_rng" not in extra
    assert extra["served_drive_side"] == lm.metadata.drive_side
    assert (cfg.modes, cfg.horizon_steps, cfg.raster_size_px) == (lm.metadata.modes, lm.metadata.horizon_steps,
                                                                   lm.spec.size_px)
    rng = np.random.default_rng(0)
    s = lm.spec.size_px
    raster = rng.integers(0, 256, size=(4, s, s, 3), dtype=np.uint8)
    raster[..., 1:] = raster[..., :1]  # grey ground, as the rasterizer draws it
    state = np.array([[8.0, 0.0, 0.0], [3.0, 0.5, 0.1], [0.0, 0.0, 0.0], [12.0, -0.8, -0.2]], dtype=np.float32)
    traj_o, prob_o = lm.run(raster, state)
    with torch.no_grad():
        traj_t, _, prob_t = model(torch.from_numpy(raster), torch.from_numpy(state))
    assert np.abs(traj_t.numpy() - traj_o).max() < PARITY_TOL_M
    assert np.abs(prob_t.numpy() - prob_o).max() < 1e-4


def test_write_base_checkpoint_keeps_weights_and_config_only(tmp_path: Path) -> None:
    model, _, extra = load_checkpoint(base_checkpoint_path(SHIPPED))
    extra = {**extra, "optimizer": {"state": {}}, "torch_rng": torch.get_rng_state(), "step": 7}
    out = write_base_checkpoint(model, tmp_path / "m.pt", "ab" * 32, extra)
    again, cfg, kept = load_checkpoint(out)
    assert set(kept) <= {*BASE_CHECKPOINT_KEYS, "onnx_sha256", "served_drive_side"} and kept["onnx_sha256"] == "ab" * 32
    for (k, a), (_, b) in zip(model.state_dict().items(), again.state_dict().items(), strict=True):
        assert torch.equal(a, b), k
    assert cfg.to_dict() == model.config.to_dict()
