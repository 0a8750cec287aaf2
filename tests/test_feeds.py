"""Degraded fleet feeds: sparse, noisy, jittered histories through the service's own resampler."""

from __future__ import annotations

import numpy as np
import pytest

from model_export.data.dataset import ExtractConfig, extract_samples
from model_export.data.feeds import FeedMix, degrade
from service.history import resample


def _arc(duration_s: float = 40.0, speed: float = 8.0, radius: float = 120.0) -> dict[str, np.ndarray]:
    t = np.arange(0.0, duration_s, 0.1)
    a = speed * t / radius
    n = len(t)
    return {"site_id": np.array(["s"] * n), "track_id": np.zeros(n, np.int64), "t": t,
            "x": radius * np.sin(a), "y": radius * (1 - np.cos(a)), "heading": a, "speed": np.full(n, speed),
            "accel": np.zeros(n), "yaw_rate": np.full(n, speed / radius), "length": np.full(n, 9.0),
            "width": np.full(n, 4.0), "vehicle_type": np.array(["dump_truck"] * n)}


def test_degrade_is_a_valid_sparse_noisy_feed() -> None:
    c = _arc()
    sl = slice(100, 126)  # 2.5 s of 10 Hz history
    cols = tuple(c[k][sl] for k in ("t", "x", "y", "heading", "speed", "accel", "yaw_rate"))
    rates, errors = [], []
    for seed in range(200):
        ts, xs, ys, hs, ss, ac, yr = degrade(*cols, np.random.default_rng(seed), FeedMix(share=1.0))
        assert ts[-1] == cols[0][-1] and np.all(np.diff(ts) > 0) and np.max(np.diff(ts), initial=0) <= 2.0
        assert np.all(ss >= 0) and np.isfinite(xs).all() and np.isfinite(hs).all()
        rates.append(len(ts))
        errors.append(float(np.hypot(xs - np.interp(ts, cols[0], cols[1]), ys - np.interp(ts, cols[0], cols[2])).mean()))
        resample(ts, xs, ys, hs, ss, ac, yr, steps=6, step_s=0.5)  # the service accepts it
    assert np.median(rates) <= 4  # mostly 1 Hz over 2.5 s
    assert 0.3 < np.median(errors) < 2.5
    a = degrade(*cols, np.random.default_rng(7), FeedMix(share=1.0))
    b = degrade(*cols, np.random.default_rng(7), FeedMix(share=1.0))
    assert all(np.array_equal(u, v, equal_nan=True) for u, v in zip(a, b))


def test_extraction_mix_and_determinism() -> None:
    cols = _arc()
    clean = extract_samples(cols, ExtractConfig())
    assert not clean.arrays["degraded"].any()
    mixed = extract_samples(cols, ExtractConfig(feeds=FeedMix(share=0.5), feed_seed=3))
    again = extract_samples(cols, ExtractConfig(feeds=FeedMix(share=0.5), feed_seed=3))
    share = float(mixed.arrays["degraded"].mean())
    assert 0.3 < share < 0.7 and len(mixed) == len(clean)
    assert np.array_equal(mixed.arrays["history"], again.arrays["history"], equal_nan=True)
    d = mixed.arrays["degraded"]
    # clean samples are untouched; degraded ones moved (noise), with the same future targets' reference times
    np.testing.assert_array_equal(mixed.arrays["state"][~d], clean.arrays["state"][~d])
    np.testing.assert_array_equal(mixed.arrays["t"], clean.arrays["t"])
    moved = np.hypot(*(mixed.arrays["pose"][d, :2] - clean.arrays["pose"][d, :2]).T)
    assert float(np.median(moved)) > 0.2
    with pytest.raises(ValueError):
        FeedMix(share=1.5)
