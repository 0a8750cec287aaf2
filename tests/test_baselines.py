"""Constant-velocity and EKF-CTRA baselines: exact kinematics, padding, clamping, speed."""

from __future__ import annotations

import math

import numpy as np
import pytest

from model_export.evaluation.baselines import (
    EKFParams,
    constant_turn_rate,
    constant_velocity,
    ctra_step,
    ekf_ctra,
    ekf_filter,
)
from service.geometry import agent_to_site

H, STEP = 12, 0.5
T_FUT = STEP * np.arange(1, H + 1)


def arc_history(
    v: float, w: float, a: float = 0.0, k: int = 6, x0: float = 100.0, y0: float = -50.0, th0: float = 0.7
) -> np.ndarray:
    """(k, 7) exact CTRA history ending at t_rel = 0 (site frame); the newest pose is (x0, y0, th0)."""
    rows = []
    for i in range(k):
        t = -(k - 1 - i) * STEP
        # integrate backwards analytically in the agent frame of the newest pose
        vt = v + a * t
        th = th0 + w * t
        if abs(w) < 1e-12:
            s = v * t + 0.5 * a * t * t
            local = np.array([s, 0.0])
        else:
            assert a == 0.0
            local = np.array([v / w * math.sin(w * t), v / w * (1.0 - math.cos(w * t))])
        p = agent_to_site(local, (x0, y0), th0)
        rows.append([t, p[0], p[1], th, vt, a, w])
    return np.array(rows)


def test_constant_velocity_straight() -> None:
    hist = arc_history(v=3.0, w=0.0)[None]
    out = constant_velocity(hist)
    assert out.shape == (1, 1, H, 2)
    np.testing.assert_allclose(out[0, 0, :, 0], 3.0 * T_FUT, atol=1e-9)
    np.testing.assert_allclose(out[0, 0, :, 1], 0.0, atol=1e-9)


def test_constant_velocity_uses_pose_as_agent_frame() -> None:
    hist = arc_history(v=2.0, w=0.0, th0=0.0, x0=0.0, y0=0.0)[None]
    pose = np.array([[0.0, 0.0, math.pi / 2]])  # agent frame rotated 90° CCW: +x site is −y agent
    out = constant_velocity(hist, pose)
    np.testing.assert_allclose(out[0, 0, :, 0], 0.0, atol=1e-9)
    np.testing.assert_allclose(out[0, 0, :, 1], -2.0 * T_FUT, atol=1e-9)


def test_cv_and_ctrv_start_at_the_frame_origin_not_the_newest_fix() -> None:
    # a dead-reckoned origin 1.5 m beside a noisy newest fix: both extrapolations start at the origin, so at the
    # origin the answer is (0, 0) plus the motion, whatever the fix says
    v, w = 4.0, 0.15
    hist = arc_history(v=v, w=w, th0=0.3, x0=10.0, y0=20.0)[None]
    pose = np.array([[10.0 + 1.2, 20.0 - 0.9, 0.3]])
    cv = constant_velocity(hist, pose)
    np.testing.assert_allclose(cv[0, 0, :, 0], v * T_FUT, atol=1e-9)
    np.testing.assert_allclose(cv[0, 0, :, 1], 0.0, atol=1e-9)
    tr = constant_turn_rate(hist, pose)
    exact = np.stack([v / w * np.sin(w * T_FUT), v / w * (1 - np.cos(w * T_FUT))], axis=-1)
    np.testing.assert_allclose(tr[0, 0], exact, atol=0.05)
    # without a pose the newest state is the origin, as before
    np.testing.assert_allclose(constant_turn_rate(hist)[0, 0], exact, atol=0.05)


def test_ekf_exact_on_circular_arc() -> None:
    v, w = 5.0, 0.2
    out = ekf_ctra(arc_history(v, w)[None])
    exp = np.stack([v / w * np.sin(w * T_FUT), v / w * (1 - np.cos(w * T_FUT))], axis=-1)
    np.testing.assert_allclose(out[0, 0], exp, atol=1e-2)


def test_ekf_zero_yaw_rate_with_acceleration() -> None:
    v, a = 4.0, 0.5
    out = ekf_ctra(arc_history(v, 0.0, a)[None])
    assert np.isfinite(out).all()
    np.testing.assert_allclose(out[0, 0, :, 0], v * T_FUT + 0.5 * a * T_FUT**2, atol=1e-6)
    np.testing.assert_allclose(out[0, 0, :, 1], 0.0, atol=1e-6)


def test_speed_clamped_at_zero() -> None:
    # decelerating at 2 m/s² from 4 m/s: stops after 2 s at 4 m and stays there
    hist = arc_history(4.0, 0.0, -2.0, k=1)[None]
    out = ekf_ctra(hist)
    exp = np.where(T_FUT < 2.0, 4.0 * T_FUT - T_FUT**2, 4.0)
    np.testing.assert_allclose(out[0, 0, :, 0], exp, atol=1e-9)
    s = ctra_step(np.array([[0.0, 0.0, 0.0, 1.0, 0.0, -5.0]]), np.array([1.0]))
    assert s[0, 3] == 0.0 and s[0, 0] == pytest.approx(0.1)


def test_front_padding_is_skipped() -> None:
    full = arc_history(6.0, 0.1, k=3)
    padded = np.concatenate([np.full((3, 7), np.nan), full])
    a = ekf_ctra(full[None])
    b = ekf_ctra(padded[None])
    np.testing.assert_allclose(a, b, atol=1e-12)
    # a batch mixing padded and unpadded histories of equal k
    batch = np.stack([padded, arc_history(6.0, 0.1, k=6)])
    out = ekf_ctra(batch)
    assert np.isfinite(out).all()
    np.testing.assert_allclose(out[0], a[0], atol=1e-12)


def test_yaw_rate_inferred_from_headings_when_not_measured() -> None:
    hist = arc_history(8.0, 0.15, k=6)
    hist[:, 5:7] = np.nan  # accel and yaw rate not given
    s, cov, t = ekf_filter(hist[None])
    assert t[0] == 0.0
    assert s[0, 4] == pytest.approx(0.15, abs=0.04)
    assert np.all(np.linalg.eigvalsh(cov[0]) > 0)
    s2, _, _ = ekf_filter(arc_history(8.0, 0.15, k=6)[None], EKFParams(use_yaw_rate=False, use_accel=False))
    assert s2[0, 4] == pytest.approx(0.15, abs=0.04)


def test_shape_guards() -> None:
    with pytest.raises(ValueError, match="history must be"):
        ekf_ctra(np.zeros((2, 6, 5)))
    with pytest.raises(ValueError, match="no valid history row"):
        constant_velocity(np.full((1, 6, 7), np.nan))
    with pytest.raises(ValueError, match="pose must be"):
        ekf_ctra(arc_history(1.0, 0.0)[None], pose=np.zeros((2, 3)))


def test_ten_thousand_noisy_histories() -> None:
    """10 000 noisy histories, a third of them with missing positions, all get finite predictions (bench/ times it)."""
    rng = np.random.default_rng(0)
    base = arc_history(5.0, 0.05)
    hist = np.repeat(base[None], 10_000, axis=0)
    hist[:, :, 1:3] += rng.normal(0, 0.3, size=(10_000, 6, 2))
    hist[:, :, 4] = np.abs(hist[:, :, 4] + rng.normal(0, 0.5, size=(10_000, 6)))
    hist[::3, :2] = np.nan
    out = ekf_ctra(hist)
    cv = constant_velocity(hist)
    assert out.shape == cv.shape == (10_000, 1, H, 2)
    assert np.isfinite(out).all()
