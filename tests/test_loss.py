"""MTP loss: mode selection by end-point angle + ADE, known answers, and an overfit check."""

from __future__ import annotations

import math

import pytest
import torch

from model_export.training.loss import end_point_angles, mode_ade, mtp_loss, select_best_mode
from model_export.training.network import ModelConfig, build_model

torch.set_num_threads(1)
H = 4


def line(end_x: float, end_y: float, h: int = H) -> torch.Tensor:
    """(h, 2) points evenly spaced from the origin to (end_x, end_y)."""
    f = torch.arange(1, h + 1, dtype=torch.float32) / h
    return torch.stack([f * end_x, f * end_y], dim=-1)


def polar(r: float, deg: float) -> tuple[float, float]:
    return r * math.cos(math.radians(deg)), r * math.sin(math.radians(deg))


def test_mode_ade_known_answer() -> None:
    gt = torch.zeros(1, H, 2)
    pred = torch.stack([gt[0] + torch.tensor([3.0, 4.0]), gt[0]])[None]  # offsets 5 m and 0 m
    torch.testing.assert_close(mode_ade(pred, gt), torch.tensor([[5.0, 0.0]]))
    # errors 1, 2, 3, 4 m along x → mean 2.5
    gt2 = torch.zeros(1, H, 2)
    pred2 = torch.stack([torch.arange(1, H + 1, dtype=torch.float32), torch.zeros(H)], -1)[None, None]
    torch.testing.assert_close(mode_ade(pred2, gt2), torch.tensor([[2.5]]))


def test_angles_known_answer() -> None:
    gt = line(10.0, 0.0)[None]
    pred = torch.stack([line(*polar(5.0, 30.0)), line(*polar(20.0, -90.0)), line(-3.0, 0.0)])[None]
    expected = torch.tensor([[math.radians(30.0), math.radians(90.0), math.pi]])
    torch.testing.assert_close(end_point_angles(pred, gt), expected)


def test_lowest_ade_among_modes_within_threshold() -> None:
    gt = line(20.0, 0.0)[None]
    pred = torch.stack(
        [
            line(*polar(10.0, 2.0)),  # within 5°, ADE ≈ 5 m
            line(*polar(16.0, -4.0)),  # within 5°, ADE ≈ 2.1 m  ← expected
            line(*polar(19.0, 8.0)),  # outside 5° though its ADE ≈ 1.8 m is the lowest
        ]
    )[None]
    ade = mode_ade(pred, gt)[0]
    assert ade[2] < ade[1] < ade[0]
    assert select_best_mode(pred, gt).tolist() == [1]
    # widen the threshold: mode 2 becomes a candidate and wins on ADE
    assert select_best_mode(pred, gt, angle_threshold_deg=10.0).tolist() == [2]


def test_smallest_angle_when_none_within_threshold() -> None:
    gt = line(20.0, 0.0)[None]
    pred = torch.stack([line(*polar(20.0, 20.0)), line(*polar(5.0, 12.0)), line(*polar(20.0, -30.0))])[None]
    ade = mode_ade(pred, gt)[0]
    assert int(ade.argmin()) == 0  # the lowest ADE is NOT chosen
    assert select_best_mode(pred, gt).tolist() == [1]


def test_threshold_180_is_pure_lowest_ade() -> None:
    """180° makes every mode a candidate (the trainer's default): m* is the lowest-ADE mode, whatever the angles."""
    g = torch.Generator().manual_seed(3)
    pred, gt = torch.randn(64, 5, H, 2, generator=g) * 10.0, torch.randn(64, H, 2, generator=g) * 10.0
    torch.testing.assert_close(select_best_mode(pred, gt, angle_threshold_deg=180.0), mode_ade(pred, gt).argmin(dim=1))
    assert (select_best_mode(pred, gt) != mode_ade(pred, gt).argmin(dim=1)).any()  # the paper's 5° differs here


def test_stationary_ground_truth_uses_lowest_ade() -> None:
    gt = torch.zeros(1, H, 2) + torch.tensor([0.1, 0.0])  # stopped vehicle, end 0.1 m away
    pred = torch.stack([line(0.0, 3.0), line(-1.0, 0.0), line(0.0, -0.5)])[None]
    ade = mode_ade(pred, gt)[0]
    assert int(ade.argmin()) == 2
    assert select_best_mode(pred, gt).tolist() == [2]


def test_batch_is_vectorised_per_sample() -> None:
    gts = torch.stack([line(20.0, 0.0), line(0.0, 20.0), torch.zeros(H, 2)])
    pred = torch.stack(
        [
            torch.stack([line(*polar(20.0, 3.0)), line(*polar(20.0, 90.0))]),  # → 0
            torch.stack([line(*polar(20.0, 3.0)), line(*polar(20.0, 88.0))]),  # → 1
            torch.stack([line(5.0, 0.0), line(1.0, 0.0)]),  # stationary → 1
        ]
    )
    assert select_best_mode(pred, gts).tolist() == [0, 1, 1]


def test_loss_known_answer_and_gradient_only_through_best_mode() -> None:
    gt = line(20.0, 0.0)[None]
    pred = torch.stack([line(*polar(20.0, 40.0)), line(16.0, 0.0)])[None].requires_grad_(True)
    logits = torch.zeros(1, 2, requires_grad=True)
    out = mtp_loss(pred, logits, gt, alpha=0.5)
    # mode 1: errors 1, 2, 3, 4 m → ADE 2.5; CE with equal logits = ln 2
    assert out.best_mode.tolist() == [1]
    assert out.class_loss.item() == pytest.approx(math.log(2.0), abs=1e-6)
    assert out.regression_loss.item() == pytest.approx(2.5, abs=1e-5)
    assert out.loss.item() == pytest.approx(math.log(2.0) + 0.5 * 2.5, abs=1e-5)
    out.loss.backward()
    assert pred.grad is not None and logits.grad is not None
    assert torch.all(pred.grad[0, 0] == 0) and torch.any(pred.grad[0, 1] != 0)
    torch.testing.assert_close(logits.grad, torch.tensor([[0.5, -0.5]]))


def test_loss_shape_guards() -> None:
    with pytest.raises(ValueError, match="gt must be"):
        mtp_loss(torch.zeros(2, 3, H, 2), torch.zeros(2, 3), torch.zeros(2, H + 1, 2))
    with pytest.raises(ValueError, match="logits must be"):
        mtp_loss(torch.zeros(2, 3, H, 2), torch.zeros(2, 2), torch.zeros(2, H, 2))


@pytest.mark.slow  # trains a network to overfit
def test_overfit_small_set() -> None:
    """The network + loss can memorise 8 samples (low minADE) within 200 steps."""
    torch.manual_seed(0)
    g = torch.Generator().manual_seed(0)
    n, h = 8, 12
    raster = torch.randint(0, 256, (n, 32, 32, 3), dtype=torch.uint8, generator=g)
    state = torch.rand(n, 3, generator=g) * torch.tensor([10.0, 1.0, 0.2])
    t = 0.5 * torch.arange(1, h + 1, dtype=torch.float32)
    speed = 4.0 + 8.0 * torch.rand(n, 1, generator=g)
    curv = (torch.rand(n, 1, generator=g) - 0.5) * 0.08
    s = speed * t  # arc length
    gt = torch.stack([s * torch.cos(curv * s / 2), s * torch.sin(curv * s / 2)], dim=-1)  # (n, h, 2)
    cfg = ModelConfig(modes=2, horizon_steps=h, width_mult=0.25, hidden=64, raster_preset="test32",
                      raster_size_px=32, state_mean=(5.0, 0.5, 0.1), state_std=(3.0, 0.3, 0.06),
                      target_scale_m=float(gt.pow(2).mean().sqrt()))
    model = build_model(cfg).set_channels_last(True).train()
    opt = torch.optim.AdamW(model.parameters(), lr=3e-3)
    steps = 200
    for i in range(steps):
        for gr in opt.param_groups:
            gr["lr"] = 3e-3 * (0.5 * (1 + math.cos(math.pi * i / steps)))
        traj, logits, _ = model(raster, state)
        res = mtp_loss(traj, logits, gt)
        opt.zero_grad()
        res.loss.backward()
        opt.step()
    # measured with batch statistics (train-mode BatchNorm): 8 memorised samples at 1x1 final
    # feature maps make running statistics a poor stand-in, which is not what this test is about
    with torch.no_grad():
        traj, _, _ = model(raster, state)
    min_ade = mode_ade(traj, gt).min(dim=1).values.mean().item()
    initial = gt.norm(dim=-1).mean().item()
    assert min_ade < 0.1 * initial and min_ade < 2.0, (min_ade, initial)
