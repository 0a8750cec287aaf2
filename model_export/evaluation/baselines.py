"""Physics baselines, pure numpy: constant velocity and an EKF with a CTRA motion model.

Inputs follow :mod:`model_export.data.samples`: ``history`` float (N, k, 7), oldest first, site frame,
columns ``t_rel_s, x_m, y_m, heading_rad, speed_mps, accel_mps2, yaw_rate_radps`` (t_rel_s is
0 at the newest row); rows before the first real state are NaN (front padding) and are skipped.
``pose`` float64 (N, 3) is the newest ``x_m, y_m, heading_rad`` (the agent frame's origin);
when omitted, the newest valid history row is used.

Outputs are future positions (N, 1, H, 2) in the **agent frame** (metres, +x forward, +y left)
at t = step_s, 2·step_s, …, H·step_s after the newest state — the same layout as the network's
``trajectories`` with M = 1, so :mod:`model_export.evaluation.metrics` applies unchanged.

The CTRA model (state ``[x, y, heading, speed, yaw_rate, accel]``) is integrated in sub-steps
of at most ``EKFParams.sub_step_s`` with the mid-point heading, which needs no division by the
yaw rate (ω ≈ 0 is the ordinary case, not a special one). Speed is clamped at 0: a decelerating
vehicle stops and stays stopped (vehicles do not reverse).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
import numpy.typing as npt

from service.geometry import site_to_agent_batch

FloatArray = npt.NDArray[np.float64]

# history columns
T, HX, HY, HTH, HV, HA, HW = range(7)
# EKF state indices
X, Y, TH, V, W, A = range(6)
NX = 6


@dataclass(frozen=True)
class EKFParams:
    """Noise model of the CTRA EKF (standard deviations, SI units).

    Process noise is white jerk (``sigma_jerk``, m/s³) on speed/accel, white yaw acceleration
    (``sigma_yaw_acc``, rad/s²) on heading/yaw rate, plus a small random walk on position
    (``sigma_pos_walk``, m/√s) for model mismatch. Measurement noise: ``r_*``.
    """

    sigma_jerk: float = 1.0
    sigma_yaw_acc: float = 0.1
    sigma_pos_walk: float = 0.2
    r_pos_m: float = 0.5
    r_heading_rad: float = 0.03
    r_speed_mps: float = 0.3
    r_yaw_rate_radps: float = 0.03
    r_accel_mps2: float = 0.3
    p0_yaw_rate_radps: float = 0.2
    p0_accel_mps2: float = 1.0
    sub_step_s: float = 0.1
    use_accel: bool = True
    use_yaw_rate: bool = True


def _check_history(history: npt.ArrayLike) -> FloatArray:
    h = np.asarray(history, dtype=np.float64)
    if h.ndim != 3 or h.shape[2] != 7:
        raise ValueError(f"history must be (N, k, 7), got shape {h.shape}")
    return h


def _valid_rows(h: FloatArray) -> npt.NDArray[np.bool_]:
    """(N, k) rows with finite t, x, y, heading and speed."""
    return np.all(np.isfinite(h[:, :, [T, HX, HY, HTH, HV]]), axis=2)


def _newest_valid(h: FloatArray) -> FloatArray:
    """(N, 7) the newest valid history row of each sample; ``ValueError`` if a sample has none."""
    valid = _valid_rows(h)
    if not valid.any(axis=1).all():
        bad = np.flatnonzero(~valid.any(axis=1))
        raise ValueError(f"samples {bad[:10].tolist()} have no valid history row")
    k = h.shape[1]
    idx = k - 1 - np.argmax(valid[:, ::-1], axis=1)
    return np.asarray(h[np.arange(h.shape[0]), idx], dtype=np.float64)


def _origin(h: FloatArray, pose: npt.ArrayLike | None) -> FloatArray:
    if pose is None:
        return _newest_valid(h)[:, [HX, HY, HTH]]
    p = np.asarray(pose, dtype=np.float64)
    if p.shape != (h.shape[0], 3):
        raise ValueError(f"pose must be ({h.shape[0]}, 3), got shape {p.shape}")
    return p


def _to_agent(points_site: FloatArray, origin: FloatArray) -> FloatArray:
    """(N, H, 2) site frame → (N, 1, H, 2) agent frame via :func:`service.geometry.site_to_agent_batch`."""
    return site_to_agent_batch(points_site, origin)[:, None]


def _check_horizon(horizon_steps: int, step_s: float) -> None:
    if horizon_steps < 1:
        raise ValueError(f"horizon_steps must be >= 1, got {horizon_steps!r}")
    if not step_s > 0:
        raise ValueError(f"step_s must be > 0 s, got {step_s!r}")


def constant_velocity(
    history: npt.ArrayLike,
    pose: npt.ArrayLike | None = None,
    horizon_steps: int = 12,
    step_s: float = 0.5,
) -> FloatArray:
    """Constant speed along the newest heading, from the agent frame's origin. history (N, k, 7) → (N, 1, H, 2)
    agent frame, m.

    Negative measured speeds are treated as 0. The extrapolation starts where the frame's origin puts the vehicle
    (``pose``, else the newest state): for a dead-reckoned anchor that is the service's own estimate of the position
    now, nearer the truth on a noisy feed than the newest fix, and where the model's answers start too.
    """
    _check_horizon(horizon_steps, step_s)
    h = _check_history(history)
    newest = _newest_valid(h)
    origin = _origin(h, pose)
    t = step_s * np.arange(1, horizon_steps + 1, dtype=np.float64)  # (H,)
    v = np.maximum(newest[:, HV], 0.0)
    d = v[:, None] * t[None, :]  # (N, H)
    xs = origin[:, None, 0] + d * np.cos(newest[:, None, HTH])
    ys = origin[:, None, 1] + d * np.sin(newest[:, None, HTH])
    return _to_agent(np.stack([xs, ys], axis=-1), origin)


def constant_turn_rate(
    history: npt.ArrayLike,
    pose: npt.ArrayLike | None = None,
    horizon_steps: int = 12,
    step_s: float = 0.5,
) -> FloatArray:
    """Constant turn rate and velocity (CTRV) from the newest state's speed and yaw rate (a missing yaw rate
    counts as 0), starting at the agent frame's origin as :func:`constant_velocity` does. history (N, k, 7) →
    (N, 1, H, 2) agent frame, m."""
    _check_horizon(horizon_steps, step_s)
    h = _check_history(history)
    newest = _newest_valid(h)
    origin = _origin(h, pose)
    s = np.zeros((len(h), NX))
    s[:, X], s[:, Y], s[:, TH] = origin[:, 0], origin[:, 1], newest[:, HTH]
    s[:, V] = np.maximum(newest[:, HV], 0.0)
    s[:, W] = np.nan_to_num(newest[:, HW])
    xy = ctra_rollout(s, step_s * np.arange(1, horizon_steps + 1, dtype=np.float64))
    return _to_agent(xy, origin)


# --------------------------------------------------------------------------------------- CTRA


def ctra_step(s: FloatArray, dt: FloatArray) -> FloatArray:
    """One CTRA sub-step: s (N, 6) [x, y, heading, speed, yaw_rate, accel], dt (N,) s → (N, 6).

    Mid-point heading integration (no 1/ω); speed clamped at 0 with the exact stopping distance.
    """
    x, y, th, v, w, a = (s[:, i] for i in range(NX))
    v = np.maximum(v, 0.0)
    v_new = v + a * dt
    stops = v_new < 0.0
    # distance travelled: v·dt + a·dt²/2, or v²/(2|a|) when the vehicle stops within the step
    d_free = v * dt + 0.5 * a * dt * dt
    with np.errstate(divide="ignore", invalid="ignore"):
        d_stop = np.where(a < 0.0, v * v / (-2.0 * a), 0.0)
    d = np.maximum(np.where(stops, d_stop, d_free), 0.0)
    phi = th + 0.5 * w * dt
    out = np.empty_like(s)
    out[:, X] = x + d * np.cos(phi)
    out[:, Y] = y + d * np.sin(phi)
    out[:, TH] = th + w * dt
    out[:, V] = np.maximum(v_new, 0.0)
    out[:, W] = w
    out[:, A] = a
    return out


def ctra_jacobian(s: FloatArray, dt: FloatArray) -> FloatArray:
    """Jacobian (N, 6, 6) of :func:`ctra_step` w.r.t. the state (unclamped branch; speed row
    w.r.t. accel is 0 where the vehicle stops)."""
    n = s.shape[0]
    th, v, w, a = s[:, TH], np.maximum(s[:, V], 0.0), s[:, W], s[:, A]
    d = v * dt + 0.5 * a * dt * dt
    phi = th + 0.5 * w * dt
    c, sn = np.cos(phi), np.sin(phi)
    f = np.broadcast_to(np.eye(NX), (n, NX, NX)).copy()
    f[:, X, TH] = -d * sn
    f[:, X, V] = dt * c
    f[:, X, W] = -d * sn * 0.5 * dt
    f[:, X, A] = 0.5 * dt * dt * c
    f[:, Y, TH] = d * c
    f[:, Y, V] = dt * sn
    f[:, Y, W] = d * c * 0.5 * dt
    f[:, Y, A] = 0.5 * dt * dt * sn
    f[:, TH, W] = dt
    f[:, V, A] = np.where(v + a * dt < 0.0, 0.0, dt)
    return f


def _process_noise(dt: FloatArray, p: EKFParams) -> FloatArray:
    """Q (N, 6, 6) for a sub-step of dt (N,) seconds (white jerk / yaw acceleration)."""
    n = dt.shape[0]
    q = np.zeros((n, NX, NX))
    q3, q2, q1 = dt**3 / 3.0, dt**2 / 2.0, dt
    sj, sw = p.sigma_jerk**2, p.sigma_yaw_acc**2
    q[:, V, V], q[:, V, A], q[:, A, V], q[:, A, A] = sj * q3, sj * q2, sj * q2, sj * q1
    q[:, TH, TH], q[:, TH, W], q[:, W, TH], q[:, W, W] = sw * q3, sw * q2, sw * q2, sw * q1
    q[:, X, X] = q[:, Y, Y] = p.sigma_pos_walk**2 * dt
    return q


def _predict(s: FloatArray, cov: FloatArray, dt: FloatArray, p: EKFParams) -> tuple[FloatArray, FloatArray]:
    """EKF predict over dt (N,) seconds (dt = 0 leaves a sample unchanged), in equal sub-steps."""
    max_dt = float(dt.max()) if dt.size else 0.0
    if max_dt <= 0.0:
        return s, cov
    n_sub = max(1, math.ceil(max_dt / p.sub_step_s - 1e-9))
    h = dt / n_sub
    for _ in range(n_sub):
        f = ctra_jacobian(s, h)
        s = ctra_step(s, h)
        cov = f @ cov @ f.transpose(0, 2, 1) + _process_noise(h, p)
    return s, cov


def _measurement(rows: FloatArray, p: EKFParams) -> tuple[FloatArray, npt.NDArray[np.bool_]]:
    """rows (N, 7) history → z (N, 6) in state order and its availability mask (N, 6)."""
    z = np.stack([rows[:, HX], rows[:, HY], rows[:, HTH], rows[:, HV], rows[:, HW], rows[:, HA]], axis=1)
    mask = np.isfinite(z)
    if not p.use_yaw_rate:
        mask[:, W] = False
    if not p.use_accel:
        mask[:, A] = False
    return np.where(mask, z, 0.0), mask


def _update(
    s: FloatArray, cov: FloatArray, z: FloatArray, mask: npt.NDArray[np.bool_], r_diag: FloatArray
) -> tuple[FloatArray, FloatArray]:
    """EKF update with H = diag(mask): missing components get zero gain exactly."""
    n = s.shape[0]
    hm = mask.astype(np.float64)  # (N, 6) diagonal of H
    innov = (z - s) * hm
    innov[:, TH] = (innov[:, TH] + np.pi) % (2.0 * np.pi) - np.pi
    innov[:, TH] *= hm[:, TH]
    ph = cov * hm[:, None, :]  # P Hᵀ (H diagonal)
    hph = ph * hm[:, :, None]  # H P Hᵀ
    r = np.broadcast_to(np.diag(r_diag), (n, NX, NX))
    smat = hph + r
    gain = np.linalg.solve(smat, ph.transpose(0, 2, 1)).transpose(0, 2, 1)  # P Hᵀ S⁻¹ (S symmetric)
    s_new = s + np.einsum("nij,nj->ni", gain, innov)
    ikh = np.eye(NX)[None] - gain * hm[:, None, :]
    cov_new = ikh @ cov @ ikh.transpose(0, 2, 1) + gain @ r @ gain.transpose(0, 2, 1)  # Joseph form
    return s_new, cov_new


def ekf_filter(history: npt.ArrayLike, params: EKFParams | None = None) -> tuple[FloatArray, FloatArray, FloatArray]:
    """Run the CTRA EKF over each history → (state (N, 6), covariance (N, 6, 6), time (N,) s).

    ``state`` is ``[x, y, heading, speed, yaw_rate, accel]`` in the site frame at the newest
    valid row's ``t_rel_s`` (returned as ``time``). Invalid (NaN) rows are skipped.
    """
    p = params or EKFParams()
    h = _check_history(history)
    n, k = h.shape[:2]
    valid = _valid_rows(h)
    if not valid.any(axis=1).all():
        bad = np.flatnonzero(~valid.any(axis=1))
        raise ValueError(f"samples {bad[:10].tolist()} have no valid history row")
    r_diag = np.array(
        [p.r_pos_m, p.r_pos_m, p.r_heading_rad, p.r_speed_mps, p.r_yaw_rate_radps, p.r_accel_mps2]
    ) ** 2
    s = np.zeros((n, NX))
    cov = np.broadcast_to(np.eye(NX), (n, NX, NX)).copy()
    t_last = np.zeros(n)
    started = np.zeros(n, dtype=bool)
    for j in range(k):
        rows = h[:, j]
        ok = valid[:, j]
        z, zmask = _measurement(rows, p)
        # samples already running: predict to this row's time, then update
        run = ok & started
        if run.any():
            dt = np.where(run, np.maximum(rows[:, T] - t_last, 0.0), 0.0)
            dt = np.nan_to_num(dt)
            s_p, cov_p = _predict(s, cov, dt, p)
            s_u, cov_u = _update(s_p, cov_p, z, zmask & run[:, None], r_diag)
            s = np.where(run[:, None], s_u, s)
            cov = np.where(run[:, None, None], cov_u, cov)
        # samples starting here: initialise from the measurement
        init = ok & ~started
        if init.any():
            s0 = z.copy()
            s0[:, V] = np.maximum(s0[:, V], 0.0)
            p0 = np.broadcast_to(r_diag, (n, NX)).copy()
            p0[:, W] = np.where(zmask[:, W], r_diag[W], p.p0_yaw_rate_radps**2)
            p0[:, A] = np.where(zmask[:, A], r_diag[A], p.p0_accel_mps2**2)
            cov0 = np.einsum("ni,ij->nij", p0, np.eye(NX))
            s = np.where(init[:, None], s0, s)
            cov = np.where(init[:, None, None], cov0, cov)
        t_last = np.where(ok, rows[:, T], t_last)
        started |= ok
    return s, cov, t_last


def ctra_rollout(state: FloatArray, times_s: FloatArray, sub_step_s: float = 0.1) -> FloatArray:
    """Propagate CTRA states (N, 6) to the increasing relative times ``times_s`` (H,) s → (N, H, 2) x, y."""
    times = np.asarray(times_s, dtype=np.float64)
    if times.ndim != 1 or np.any(np.diff(times) < 0) or (times.size and times[0] < 0):
        raise ValueError(f"times_s must be non-negative and increasing, got {times!r}")
    s = np.array(state, dtype=np.float64, copy=True)
    n = s.shape[0]
    out = np.empty((n, times.size, 2))
    t_prev = 0.0
    for i, t in enumerate(times):
        gap = float(t - t_prev)
        if gap > 0:
            n_sub = max(1, math.ceil(gap / sub_step_s - 1e-9))
            dt = np.full(n, gap / n_sub)
            for _ in range(n_sub):
                s = ctra_step(s, dt)
        out[:, i] = s[:, [X, Y]]
        t_prev = float(t)
    return out


def ekf_ctra(
    history: npt.ArrayLike,
    pose: npt.ArrayLike | None = None,
    horizon_steps: int = 12,
    step_s: float = 0.5,
    params: EKFParams | None = None,
) -> FloatArray:
    """EKF-CTRA forecast: filter ``history`` (N, k, 7), then propagate H steps of ``step_s``
    from the newest state → (N, 1, H, 2) agent-frame metres."""
    _check_horizon(horizon_steps, step_s)
    p = params or EKFParams()
    h = _check_history(history)
    origin = _origin(h, pose)
    s, _, t_last = ekf_filter(h, p)
    # forecast times are relative to t_rel = 0 (the newest row); t_last is ≤ 0
    offsets = step_s * np.arange(1, horizon_steps + 1, dtype=np.float64)
    lead = -np.minimum(t_last, 0.0)
    if np.any(lead > 0):
        s = _rollout_states(s, lead, p.sub_step_s)
    xy = ctra_rollout(s, offsets, p.sub_step_s)
    return _to_agent(xy, origin)


def _rollout_states(s: FloatArray, dt: FloatArray, sub_step_s: float) -> FloatArray:
    """Advance each state (N, 6) by its own dt (N,) seconds."""
    max_dt = float(dt.max())
    n_sub = max(1, math.ceil(max_dt / sub_step_s - 1e-9))
    h = dt / n_sub
    for _ in range(n_sub):
        s = ctra_step(s, h)
    return s


__all__ = [
    "EKFParams",
    "constant_velocity",
    "ctra_step",
    "ctra_jacobian",
    "ekf_filter",
    "ctra_rollout",
    "ekf_ctra",
]
