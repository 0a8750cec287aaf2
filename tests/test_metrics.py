"""Known-answer tests for the pure-numpy metrics."""

from __future__ import annotations

import numpy as np
import pytest

from model_export import metrics as mt


def setup() -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """2 samples, 2 modes, H = 2. gt of both samples: (1, 0), (2, 0)."""
    gt = np.array([[[1.0, 0.0], [2.0, 0.0]]] * 2)
    pred = np.zeros((2, 2, 2, 2))
    pred[0, 0] = gt[0] + [0.0, 3.0]  # errors 3, 3   → ADE 3, FDE 3
    pred[0, 1] = gt[0] + [[0.0, 0.0], [0.0, 1.0]]  # errors 0, 1 → ADE 0.5, FDE 1
    pred[1, 0] = gt[1] + [[3.0, 4.0], [3.0, 4.0]]  # errors 5, 5 → ADE 5, FDE 5
    pred[1, 1] = gt[1] + [[0.0, 1.0], [0.0, 4.0]]  # errors 1, 4 → ADE 2.5, FDE 4
    probs = np.array([[0.6, 0.4], [0.1, 0.9]])
    return pred, gt, probs


def test_min_ade_fde() -> None:
    pred, gt, _ = setup()
    np.testing.assert_allclose(mt.ade_per_mode(pred, gt), [[3.0, 0.5], [5.0, 2.5]])
    np.testing.assert_allclose(mt.min_ade(pred, gt), [0.5, 2.5])
    np.testing.assert_allclose(mt.min_fde(pred, gt), [1.0, 4.0])


def test_miss_rate() -> None:
    pred, gt, _ = setup()
    np.testing.assert_array_equal(mt.miss_rate(pred, gt), [0.0, 1.0])
    np.testing.assert_array_equal(mt.miss_rate(pred, gt, threshold_m=5.0), [0.0, 0.0])
    # exactly at the threshold is a hit (miss means strictly greater)
    np.testing.assert_array_equal(mt.miss_rate(pred, gt, threshold_m=1.0), [0.0, 1.0])


def test_brier_min_fde_and_top1() -> None:
    pred, gt, probs = setup()
    # sample 0: best-FDE mode 1 (p 0.4) → 1 + 0.36; sample 1: mode 1 (p 0.9) → 4 + 0.01
    np.testing.assert_allclose(mt.brier_min_fde(pred, probs, gt), [1.36, 4.01])
    np.testing.assert_allclose(mt.top1_ade(pred, probs, gt), [3.0, 2.5])
    np.testing.assert_allclose(mt.top1_fde(pred, probs, gt), [3.0, 4.0])


def test_summarise() -> None:
    pred, gt, probs = setup()
    s = mt.summarise(pred, gt, probs)
    assert s["n"] == 2 and s["modes"] == 2
    assert s["min_ade"] == pytest.approx(1.5)
    assert s["min_fde"] == pytest.approx(2.5)
    assert s["miss_rate"] == pytest.approx(0.5)
    assert s["brier_min_fde"] == pytest.approx(2.685)
    assert s["top1_ade"] == pytest.approx(2.75)
    assert "brier_min_fde" not in mt.summarise(pred, gt)


def test_single_mode_equals_ade() -> None:
    pred, gt, _ = setup()
    np.testing.assert_allclose(mt.min_ade(pred[:, :1], gt), [3.0, 5.0])


def test_shape_guards() -> None:
    pred, gt, probs = setup()
    with pytest.raises(ValueError, match="pred must be"):
        mt.min_ade(pred[0], gt)
    with pytest.raises(ValueError, match="gt must be"):
        mt.min_fde(pred, gt[0])
    with pytest.raises(ValueError, match="disagree"):
        mt.min_ade(pred[:, :, :1], gt)
    with pytest.raises(ValueError, match="probs must be"):
        mt.brier_min_fde(pred, probs[:, :1], gt)
    with pytest.raises(ValueError, match="threshold_m"):
        mt.miss_rate(pred, gt, threshold_m=0.0)
    with pytest.raises(ValueError, match="N = 0"):
        mt.summarise(pred[:0], gt[:0])
