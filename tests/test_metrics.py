"""Known-answer tests for the pure-numpy metrics."""

from __future__ import annotations

import numpy as np
import pytest

from model_export.evaluation import metrics as mt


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


# ----------------------------------------------------------------------------- Waymo-style and calibration

from model_export.evaluation.metrics import (  # noqa: E402
    average_precision,
    soft_map,
    top_mode_calibration,
    waymo_matches,
    waymo_miss_rate,
    waymo_speed_scale,
)


def _straight_gt(n: int = 1, speed: float = 5.0) -> np.ndarray:
    t = 0.5 * np.arange(1, 13)
    return np.repeat(np.stack([speed * t, np.zeros(12)], -1)[None], n, axis=0)


def test_waymo_speed_scale_and_thresholds_split_lateral_from_longitudinal() -> None:
    assert waymo_speed_scale([0.0, 1.4, 6.2, 11.0, 30.0]) == pytest.approx([0.5, 0.5, 0.75, 1.0, 1.0])
    gt = _straight_gt(1, speed=12.0)  # scale 1.0: 6-s thresholds lateral 2.2 m, longitudinal 4.4 m
    pred = np.repeat(gt[:, None], 4, axis=1).copy()
    pred[0, 0, -1] += (4.0, 0.0)  # 4 m long: inside
    pred[0, 1, -1] += (0.0, 2.5)  # 2.5 m lateral: outside
    pred[0, 2, -1] += (4.5, 0.0)  # 4.5 m long: outside
    pred[0, 3, -1] += (0.0, -2.1)  # 2.1 m lateral: inside
    assert waymo_matches(pred, gt, [12.0], 11, 6.0).tolist() == [[True, False, False, True]]
    slow = waymo_matches(pred, gt, [1.0], 11, 6.0)  # scale 0.5 halves both thresholds
    assert slow.tolist() == [[False, False, False, False]]
    assert waymo_miss_rate(pred[:, 1:3], gt, [12.0], 11, 6.0).tolist() == [1.0]
    with pytest.raises(ValueError, match="no Waymo thresholds"):
        waymo_matches(pred, gt, [12.0], 11, 7.0)


def test_waymo_frame_follows_the_ground_truth_heading() -> None:
    t = 0.5 * np.arange(1, 13)
    gt = np.stack([np.zeros(12), 5.0 * t], -1)[None]  # heading +90° (driving along +y)
    pred = np.repeat(gt[:, None], 2, axis=1).copy()
    pred[0, 0, -1] += (0.0, 3.0)  # along the heading: longitudinal 3 m, inside (scale 1.0 at 12 m/s)
    pred[0, 1, -1] += (3.0, 0.0)  # across it: lateral 3 m, outside
    assert waymo_matches(pred, gt, [12.0], 11, 6.0).tolist() == [[True, False]]


def test_average_precision_and_soft_map() -> None:
    assert average_precision(np.array([0.9, 0.8]), np.array([True, True]), 2) == pytest.approx(1.0)
    assert average_precision(np.array([0.9, 0.8]), np.array([False, True]), 2) == pytest.approx(0.25)
    gt = _straight_gt(2, speed=12.0)
    pred = np.repeat(gt[:, None], 2, axis=1).copy()
    pred[:, 1, -1] += (0.0, 10.0)  # mode 1 misses in both samples
    # the likely mode matches: perfect; the matching mode being the unlikely one costs precision
    assert soft_map(pred, [[0.9, 0.1], [0.8, 0.2]], gt, [12, 12], 11, 6.0) == pytest.approx(1.0)
    assert soft_map(pred, [[0.1, 0.9], [0.2, 0.8]], gt, [12, 12], 11, 6.0) < 0.6
    # soft: a second matching mode is ignored, not a false positive
    both = np.repeat(gt[:, None], 2, axis=1)
    assert soft_map(both, [[0.6, 0.4], [0.7, 0.3]], gt, [12, 12], 11, 6.0) == pytest.approx(1.0)


def test_top_mode_calibration_ece() -> None:
    rng = np.random.default_rng(0)
    n = 4000
    gt = np.zeros((n, 12, 2))
    pred = np.zeros((n, 2, 12, 2))
    p_top = rng.uniform(0.5, 1.0, n)
    right = rng.random(n) < p_top  # the top mode is the best one exactly p_top of the time: calibrated
    pred[:, 0] += np.where(right, 0.1, 1.0)[:, None, None]
    pred[:, 1] += np.where(right, 1.0, 0.1)[:, None, None]
    probs = np.stack([p_top, 1 - p_top], 1)
    cal = top_mode_calibration(pred, probs, gt)
    assert cal["ece"] < 0.03 and abs(cal["top_is_best_rate"] - p_top.mean()) < 0.03
    over = top_mode_calibration(pred, np.stack([np.full(n, 0.99), np.full(n, 0.01)], 1), gt)
    assert over["ece"] == pytest.approx(0.99 - right.mean(), abs=1e-9)
    assert sum(b["samples"] for b in cal["bins"]) == n
