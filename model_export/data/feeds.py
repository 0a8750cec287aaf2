"""Histories as a fleet system really sends them: sparse, noisy, jittered GNSS updates without accel or yaw rate.

A sample's history is cut from 10 Hz tracks. With probability :attr:`FeedMix.share` it is first degraded, per
sample, the way real feeds are (site frame, SI units); the result then goes through the service's own resampler
and derivation (:func:`service.history.resample`), exactly as a request would:

- **Rate**: 1 Hz (``p_1hz``), else 2 Hz (``p_2hz``), else 5 or 10 Hz; update times jittered by up to
  ``jitter_s`` around the nominal grid, and updates dropped with ``p_drop`` (never making a gap wider than the
  resampler accepts). The newest update is the sample's time, as in serving.
- **Position**: white GNSS noise of σ drawn per sample in ``pos_sigma_m`` (0.3-2 m), plus an occasional jump
  (``p_jump`` per update, 3-10 m).
- **Heading**: the GNSS course (from Doppler velocity): the true heading plus noise of
  σ = ``heading_sigma_rad`` + ``course_velocity_sigma_mps`` / speed, capped at ``max_heading_sigma_rad``:
  about 0.02 rad at driving speed, poor at walking pace and standstill.
- **Speed**: from the CAN bus (σ ``can_speed_sigma_mps``) or from GNSS (σ ``gnss_speed_sigma_mps``), half each.
- **Accel and yaw rate**: absent (derived by the resampler) with ``p_no_derivatives``.

Deterministic for a seed (the caller gives each sample its own generator).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
import numpy.typing as npt

FloatArray = npt.NDArray[np.float64]


@dataclass(frozen=True)
class FeedMix:
    """The degraded-feed mix (see the module docstring). ``share`` = 0 keeps every history clean."""

    share: float = 0.0
    p_1hz: float = 0.6
    p_2hz: float = 0.2
    jitter_s: float = 0.15
    p_drop: float = 0.1
    pos_sigma_m: tuple[float, float] = (0.3, 2.0)
    p_jump: float = 0.02
    jump_m: tuple[float, float] = (3.0, 10.0)
    heading_sigma_rad: float = 0.015
    course_velocity_sigma_mps: float = 0.05  # Doppler velocity noise behind the course
    max_heading_sigma_rad: float = 0.3
    can_speed_sigma_mps: float = 0.05
    gnss_speed_sigma_mps: float = 0.2
    p_no_derivatives: float = 0.8

    def __post_init__(self) -> None:
        if not 0.0 <= self.share <= 1.0:
            raise ValueError(f"FeedMix.share {self.share!r} must be within [0, 1]")


def degrade(t: FloatArray, x: FloatArray, y: FloatArray, heading: FloatArray, speed: FloatArray, accel: FloatArray,
            yaw_rate: FloatArray, rng: np.random.Generator, mix: FeedMix, max_gap_s: float = 2.0
            ) -> tuple[FloatArray, FloatArray, FloatArray, FloatArray, FloatArray, FloatArray, FloatArray]:
    """One history (oldest first, newest last) as a degraded feed would report it; same columns, fewer rows."""
    u = rng.random()
    period = 1.0 if u < mix.p_1hz else (0.5 if u < mix.p_1hz + mix.p_2hz else float(rng.choice([0.2, 0.1])))
    t_new = float(t[-1])
    times = [t_new]
    k = 1
    while True:
        nominal = t_new - k * period
        if nominal < t[0] - 1e-9:
            break
        jit = float(rng.uniform(-mix.jitter_s, mix.jitter_s)) * min(1.0, period / 0.5)
        times.append(min(max(nominal + jit, float(t[0])), times[-1] - 0.05))
        k += 1
    ts = np.array(times[::-1])
    keep = np.ones(len(ts), dtype=bool)
    for i in range(1, len(ts) - 1):  # drop updates, never the newest, never opening a gap the resampler refuses
        if rng.random() < mix.p_drop:
            prev = ts[np.flatnonzero(keep[:i])[-1]]
            if ts[i + 1] - prev <= max_gap_s:
                keep[i] = False
    ts = ts[keep]
    sigma = float(rng.uniform(*mix.pos_sigma_m))
    xs = np.interp(ts, t, x) + rng.normal(0.0, sigma, len(ts))
    ys = np.interp(ts, t, y) + rng.normal(0.0, sigma, len(ts))
    jumps = rng.random(len(ts)) < mix.p_jump
    if jumps.any():
        ang = rng.uniform(0.0, 2.0 * math.pi, int(jumps.sum()))
        r = rng.uniform(*mix.jump_m, int(jumps.sum()))
        xs[jumps] += r * np.cos(ang)
        ys[jumps] += r * np.sin(ang)
    sp_true = np.interp(ts, t, speed)
    hd_true = np.interp(ts, t, np.unwrap(heading))
    hd_sigma = mix.heading_sigma_rad + mix.course_velocity_sigma_mps / np.maximum(sp_true, 0.05)
    hs = hd_true + rng.normal(0.0, 1.0, len(ts)) * np.minimum(hd_sigma, mix.max_heading_sigma_rad)
    hs = (hs + math.pi) % (2.0 * math.pi) - math.pi
    sp_sigma = mix.can_speed_sigma_mps if rng.random() < 0.5 else mix.gnss_speed_sigma_mps
    ss = np.maximum(sp_true + rng.normal(0.0, sp_sigma, len(ts)), 0.0)
    if rng.random() < mix.p_no_derivatives:
        ac = np.full(len(ts), np.nan)
        yr = np.full(len(ts), np.nan)
    else:
        ac = np.interp(ts, t, accel)
        yr = np.interp(ts, t, yaw_rate)
    return ts, xs, ys, hs, ss, ac, yr
