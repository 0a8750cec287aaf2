"""MobileNetV2 + MTP head: shapes, serving-input contract, checkpoints, ONNX parity."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
import torch

from model_export.training.network import (
    INPUT_NAMES,
    OUTPUT_NAMES,
    ModelConfig,
    build_model,
    count_parameters,
    load_checkpoint,
    save_checkpoint,
)

torch.set_num_threads(1)


def tiny_config(**kw: object) -> ModelConfig:
    base: dict[str, object] = dict(
        modes=3, horizon_steps=12, width_mult=0.25, hidden=32, raster_preset="test32", raster_size_px=32,
        state_mean=(5.0, 0.0, 0.0), state_std=(3.0, 0.5, 0.1), target_scale_m=10.0,
    )
    base.update(kw)
    return ModelConfig(**base)  # type: ignore[arg-type]


def inputs(b: int = 2, s: int = 32, seed: int = 0) -> tuple[torch.Tensor, torch.Tensor]:
    g = torch.Generator().manual_seed(seed)
    raster = torch.randint(0, 256, (b, s, s, 3), dtype=torch.uint8, generator=g)
    state = torch.randn(b, 3, generator=g) * torch.tensor([3.0, 0.5, 0.1]) + torch.tensor([5.0, 0.0, 0.0])
    return raster, state


def test_shapes_and_probabilities() -> None:
    torch.manual_seed(0)
    model = build_model(tiny_config()).eval()
    traj, logits, probs = model(*inputs(4))
    assert traj.shape == (4, 3, 12, 2) and traj.dtype == torch.float32
    assert logits.shape == (4, 3) and probs.shape == (4, 3)
    torch.testing.assert_close(probs.sum(dim=1), torch.ones(4))
    torch.testing.assert_close(probs, torch.softmax(logits, dim=1))


def test_default_config_size() -> None:
    cfg = ModelConfig(modes=5)
    model = build_model(cfg)
    n = count_parameters(model)
    assert 1.2e6 < n < 1.6e6  # ≈ 5.6 MB of float32
    assert model.backbone.out_channels == 1280
    assert model.head[-1].out_features == 5 * 12 * 2 + 5


def test_channels_last_matches_contiguous() -> None:
    torch.manual_seed(0)
    model = build_model(tiny_config()).eval()
    r, s = inputs(3)
    ref = model(r, s)
    model.set_channels_last(True)
    out = model(r, s)
    for a, b in zip(ref, out):
        torch.testing.assert_close(a, b, atol=1e-5, rtol=1e-5)


def test_target_scale_and_state_normalisation() -> None:
    torch.manual_seed(0)
    m1 = build_model(tiny_config(target_scale_m=1.0)).eval()
    m2 = build_model(tiny_config(target_scale_m=4.0)).eval()
    sd = {k: v for k, v in m1.state_dict().items() if k != "target_scale"}
    m2.load_state_dict(sd, strict=False)
    r, s = inputs(2)
    t1, l1, _ = m1(r, s)
    t2, l2, _ = m2(r, s)
    torch.testing.assert_close(t2, 4.0 * t1)
    torch.testing.assert_close(l1, l2)
    assert torch.equal(m1.state_std, torch.tensor([3.0, 0.5, 0.1]))


def test_config_roundtrip_and_validation() -> None:
    cfg = tiny_config()
    assert ModelConfig.from_dict(cfg.to_dict()) == cfg
    with pytest.raises(ValueError, match="unknown ModelConfig keys"):
        ModelConfig.from_dict({**cfg.to_dict(), "bogus": 1})
    with pytest.raises(ValueError, match="state_std"):
        tiny_config(state_std=(1.0, 0.0, 1.0))
    with pytest.raises(ValueError, match="modes"):
        tiny_config(modes=0)


def test_checkpoint_roundtrip(tmp_path: Path) -> None:
    torch.manual_seed(0)
    model = build_model(tiny_config()).eval().set_channels_last(True)
    path = tmp_path / "m.pt"
    save_checkpoint(path, model, epoch=3, note="x")
    loaded, cfg, extra = load_checkpoint(path)
    assert cfg == model.config and extra == {"epoch": 3, "note": "x"}
    assert not loaded.training
    r, s = inputs(2)
    for a, b in zip(model(r, s), loaded(r, s)):
        torch.testing.assert_close(a, b, atol=1e-5, rtol=1e-5)


def test_load_checkpoint_fails_loudly(tmp_path: Path) -> None:
    with pytest.raises(ValueError, match="no such checkpoint"):
        load_checkpoint(tmp_path / "missing.pt")
    torch.save({"hello": 1}, tmp_path / "bad.pt")
    with pytest.raises(ValueError, match="not a"):
        load_checkpoint(tmp_path / "bad.pt")


@pytest.mark.filterwarnings("ignore::DeprecationWarning")
def test_onnx_export_parity(tmp_path: Path) -> None:
    onnx = pytest.importorskip("onnx")
    ort = pytest.importorskip("onnxruntime")
    torch.manual_seed(0)
    model = build_model(tiny_config(modes=2)).eval()
    # make BatchNorm statistics non-trivial so the parity check means something
    model.train()
    with torch.no_grad():
        for seed in range(3):
            model(*inputs(8, seed=seed))
    model.eval()
    path = tmp_path / "m.onnx"
    torch.onnx.export(
        model,
        inputs(2),
        str(path),
        input_names=list(INPUT_NAMES),
        output_names=list(OUTPUT_NAMES),
        dynamic_axes={n: {0: "batch"} for n in (*INPUT_NAMES, *OUTPUT_NAMES)},
        opset_version=17,
        dynamo=False,
    )
    onnx.checker.check_model(onnx.load(str(path)))
    sess = ort.InferenceSession(str(path), providers=["CPUExecutionProvider"])
    assert [i.name for i in sess.get_inputs()] == list(INPUT_NAMES)
    assert [o.name for o in sess.get_outputs()] == list(OUTPUT_NAMES)
    r, s = inputs(5, seed=7)  # a different batch size than exported with
    got = sess.run(None, {"raster": r.numpy(), "state": s.numpy().astype(np.float32)})
    with torch.no_grad():
        ref = model(r, s)
    for g, e in zip(got, ref):
        assert g.shape == tuple(e.shape)
        assert float(np.abs(g - e.numpy()).max()) <= 1e-4
