"""How omitted accel / yaw rate are derived (``RasterSpec.derive_window_s`` / ``derive_min_states``): the estimator,
that the service's intake and the sample builder take it from the raster spec, and that a re-cut changes only the
derived columns."""

from __future__ import annotations

import json
import math
from pathlib import Path

import numpy as np
import pytest
from pydantic import ValidationError
from service_helpers import REPO

from model_export.data.recut import recut
from model_export.data.samples import SampleSet
from model_export.training.train import recentred
from service.history import _derive, resample
from service.intake import intake, parse_request
from service.maps import load_site_map
from service.raster import RasterSpec, get_preset
from tests.test_anchor import _dataset

V4, V5 = get_preset("cpu96v4"), get_preset("cpu96v5")


def _slopes_one_state_at_a_time(values: np.ndarray, t: np.ndarray, window_s: float, min_states: int) -> np.ndarray:
    """The estimator's definition: the least-squares slope over the trailing window, widened to ``min_states``."""
    out = np.zeros(values.shape[0])
    for i in range(values.shape[0]):
        if i == 0:
            j, k = 0, 2
        else:
            j = min(int(np.searchsorted(t, t[i] - window_s - 1e-9, side="left")), i - max(min_states, 2) + 1)
            j, k = max(j, 0), i + 1
        out[i] = np.polyfit(t[j:k] - t[0], values[j:k], 1)[0]
    return out


def test_derivation_widens_the_window_to_its_fewest_states() -> None:
    rng = np.random.default_rng(4)
    for _ in range(40):
        n = int(rng.integers(2, 30))
        t = np.cumsum(float(rng.choice([0.1, 0.5, 1.0])) * rng.uniform(0.7, 1.3, n))
        v = np.cumsum(rng.normal(0, 0.3, n))
        for window_s, states in ((1.0, 3), (2.0, 2), (0.5, 4)):
            np.testing.assert_allclose(_derive(v, t, window_s, states),
                                       _slopes_one_state_at_a_time(v, t, window_s, states), rtol=1e-6, atol=1e-9)
    # 1 Hz: a 1-s window holds two states, so three states reach 2 s back; 2 Hz: 1 s holds three already
    t1, t2 = np.arange(6.0), np.arange(12) * 0.5
    v1, v2 = np.array([0, 0, 0, 0, 1, 3.0]), np.r_[np.zeros(9), 0.5, 1.5, 3.0]
    assert _derive(v1, t1, 1.0, 3)[-1] == pytest.approx(np.polyfit(t1[-3:], v1[-3:], 1)[0])
    assert _derive(v2, t2, 1.0, 3)[-1] == pytest.approx(np.polyfit(t2[-3:], v2[-3:], 1)[0])
    assert _derive(v2, t2, 2.0, 2)[-1] == pytest.approx(np.polyfit(t2[-5:], v2[-5:], 1)[0])
    # the defaults are the 2-s window of two states that models without the fields were trained with
    np.testing.assert_array_equal(_derive(v2, t2), _derive(v2, t2, 2.0, 2))


def test_spec_fields_default_to_the_old_derivation_and_are_checked() -> None:
    old = V4.model_dump()
    for k in ("derive_window_s", "derive_min_states"):
        old.pop(k)
    spec = RasterSpec.model_validate(old)  # a model file written before the fields existed
    assert (spec.derive_window_s, spec.derive_min_states) == (2.0, 2)
    assert (V5.derive_window_s, V5.derive_min_states) == (2.0, 3)
    for bad in ({"derive_window_s": 0.0}, {"derive_window_s": -1.0}, {"derive_min_states": 1}):
        with pytest.raises(ValidationError):
            RasterSpec.model_validate({**V4.model_dump(), **bad})
    # the same drawing: a checkpoint of one preset fine-tunes on the other, not on another drawing
    assert recentred("cpu96v4", V5) and recentred("cpu96v5", V4) and recentred("cpu96v2", V5)
    assert not recentred("cpu96", V5) and not recentred("cpu128v2", V5)


def test_intake_derives_as_the_spec_says() -> None:
    site = load_site_map(Path(REPO) / "maps" / "demo-pit.geojson")
    # a jittered 1 Hz feed, heading only (no yaw rate reported): its last 2 s hold two states, its last three 2.2 s
    t = np.array([0.0, 1.0, 2.1, 2.9, 4.0, 5.0, 6.1, 7.2])
    heading = np.array([0.0, 0.01, -0.01, 0.0, 0.02, 0.0, 0.03, 0.01])
    hist = [{"t": float(t[i]), "x": -380.0 + 8.0 * t[i], "y": -5.0, "heading": float(heading[i]), "speed": 8.0}
            for i in range(len(t))]
    req = parse_request(json.dumps({"site_id": "demo-pit", "agents": [{"agent_id": "a", "history": hist}]}).encode())
    kw = dict(max_history_states=100, max_gap_s=2.0, bounds_margin_m=50.0)
    v4, v5 = intake(req, site, V4, **kw), intake(req, site, V5, **kw)  # type: ignore[arg-type]
    assert v4.histories[0].yaw_rate[-1] == pytest.approx((heading[-1] - heading[-2]) / (t[-1] - t[-2]))  # two points
    assert v5.histories[0].yaw_rate[-1] == pytest.approx(np.polyfit(t[-3:], heading[-3:], 1)[0])
    # a reported yaw rate is never replaced
    given = [{**s, "yaw_rate": 0.01} for s in hist]
    req2 = parse_request(json.dumps({"site_id": "demo-pit", "agents": [{"agent_id": "a", "history": given}]}).encode())
    np.testing.assert_allclose(intake(req2, site, V5, **kw).histories[0].yaw_rate, 0.01)  # type: ignore[arg-type]
    h = resample(t, 8.0 * t, np.zeros(len(t)), heading, np.full(len(t), 8.0), derive_window_s=2.0, derive_min_states=3)
    assert h.yaw_rate[-1] == pytest.approx(v5.histories[0].yaw_rate[-1])


def test_recut_for_another_derivation_changes_only_the_derived_columns(tmp_path: Path) -> None:
    data = _dataset(tmp_path / "d", share=0.5)
    recut(data, "cpu96v4", progress=False)
    recut(data, "cpu96v5", source_preset="cpu96v4", progress=False)
    changed = 0
    for split in ("train", "val", "test"):
        old, new = SampleSet.load(data / "samples" / "cpu96v4", split), SampleSet.load(data / "samples" / "cpu96v5", split)
        assert new.spec == V5 and len(new) == len(old)
        for key in ("t", "track_id", "degraded", "pose", "future", "anchor_weight"):
            np.testing.assert_array_equal(new.arrays[key], old.arrays[key])
        np.testing.assert_array_equal(new.arrays["history"][..., :5], old.arrays["history"][..., :5])
        np.testing.assert_array_equal(new.rasters, old.rasters)  # the drawing does not read accel or yaw rate
        deg = new.arrays["degraded"].astype(bool)
        np.testing.assert_array_equal(new.arrays["state"][~deg], old.arrays["state"][~deg])  # logged, not derived
        changed += int(np.sum(np.any(new.arrays["state"][deg] != old.arrays["state"][deg], axis=1)))
    assert changed > 0


V6, V7 = get_preset("cpu96v6"), get_preset("cpu96v7")


def _turn_onset(rate_hz: float, sigma_rad: float, rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray, float]:
    """12 s of headings at ``rate_hz`` with white noise ``sigma_rad``: straight, then the yaw rate ramping up at
    0.1 rad/s² from 1.5 s before the newest state (a turn's onset). (t, heading, the newest true yaw rate)."""
    t = np.arange(0.0, 12.0 + 1e-9, 1.0 / rate_hz)
    onset = t[-1] - 1.5
    heading = np.where(t > onset, 0.05 * (t - onset) ** 2, 0.0) + rng.normal(0.0, sigma_rad, len(t))
    return t, heading, 0.1 * 1.5


def test_adaptive_derivation_follows_a_precise_feed_and_keeps_a_noisy_one() -> None:
    from service.history import _derive_adaptive, _scatter

    rng = np.random.default_rng(7)
    # a precise 2 Hz and 10 Hz feed through a turn's onset: the 2-s slope lags by about half its window, the
    # adaptive one takes the 1-s slope there
    for rate_hz in (2.0, 10.0):
        errs = {"long": [], "short": [], "adaptive": []}
        for _ in range(50):
            t, h, truth = _turn_onset(rate_hz, 0.002, rng)
            errs["long"].append(abs(_derive(h, t, 2.0, 3)[-1] - truth))
            errs["short"].append(abs(_derive(h, t, 1.0, 3)[-1] - truth))
            errs["adaptive"].append(abs(_derive_adaptive(h, t, 2.0, 1.0, 3)[-1] - truth))
        mean = {k: float(np.mean(v)) for k, v in errs.items()}
        assert mean["adaptive"] == pytest.approx(mean["short"], rel=0.05), (rate_hz, mean)
        assert mean["adaptive"] < 0.6 * mean["long"], (rate_hz, mean)
    # a noisy 2 Hz course (0.03 rad) on a steady turn: no lag to correct, the noise estimate keeps the 2-s slope
    kept, errs_long, errs_adaptive, sigmas = 0, [], [], []
    for _ in range(200):
        t = np.arange(0.0, 12.0 + 1e-9, 0.5)
        h = 0.1 * t + rng.normal(0.0, 0.03, len(t))
        sigmas.append(_scatter(h, t))
        a, b = _derive_adaptive(h, t, 2.0, 1.0, 3)[-1], _derive(h, t, 2.0, 3)[-1]
        kept += int(a == b)
        errs_long.append(abs(b - 0.1))
        errs_adaptive.append(abs(a - 0.1))
    assert 0.025 < np.median(sigmas) < 0.035  # the noise estimate finds the course's 0.03 rad
    assert kept >= 180 and np.mean(errs_adaptive) < 1.05 * np.mean(errs_long)
    # at 1 Hz both windows hold the same three states; with fewer than five states there is no noise estimate
    t1 = np.arange(8.0)
    h1 = 0.02 * t1**2
    np.testing.assert_array_equal(_derive_adaptive(h1, t1, 2.0, 1.0, 3), _derive(h1, t1, 2.0, 3))
    assert math.isnan(_scatter(h1[:4], t1[:4]))
    np.testing.assert_array_equal(_derive_adaptive(h1[:4], t1[:4], 2.0, 1.0, 3), _derive(h1[:4], t1[:4], 2.0, 3))


def test_adaptive_derivation_is_the_spec_s_and_older_specs_are_unchanged() -> None:
    # cpu96v7 = cpu96v6 with the adaptive derivation; a model file without the fields derives as before
    assert V7.model_copy(update={"name": "cpu96v6", "derive_short_window_s": None}) == V6
    assert (V7.derive_short_window_s, V7.derive_gamma) == (1.0, 2.0) and V6.derive_short_window_s is None
    old = V6.model_dump()
    old.pop("derive_short_window_s"), old.pop("derive_gamma")
    assert RasterSpec.model_validate(old) == V6
    for bad in ({"derive_short_window_s": 2.0}, {"derive_short_window_s": 3.0}, {"derive_short_window_s": 0.0},
                {"derive_gamma": 0.0}):
        with pytest.raises(ValidationError):
            RasterSpec.model_validate({**V7.model_dump(), **bad})
    assert recentred("cpu96v6", V7) and recentred("cpu96v7", V6)
    # through resample, as intake and the sample builder call it: accel and yaw rate adaptive, reported ones kept
    rng = np.random.default_rng(3)
    t, h, _ = _turn_onset(2.0, 0.002, rng)
    speed = 5.0 + 0.05 * np.maximum(t - 10.0, 0.0) ** 2
    x = np.cumsum(np.r_[0.0, np.diff(t)] * speed)
    h6 = resample(t, x, np.zeros(len(t)), h, speed, **V6.resample_kwargs())
    h7 = resample(t, x, np.zeros(len(t)), h, speed, **V7.resample_kwargs())
    assert h7.yaw_rate[-1] == pytest.approx(_derive(h, t, 1.0, 3)[-1])
    assert h6.yaw_rate[-1] == pytest.approx(_derive(h, t, 2.0, 3)[-1])
    assert h7.accel[-1] == pytest.approx(_derive(speed, t, 1.0, 3)[-1])
    np.testing.assert_array_equal(h7.x, h6.x)
    given = resample(t, x, np.zeros(len(t)), h, speed, np.zeros(len(t)), np.full(len(t), 0.01), **V7.resample_kwargs())
    np.testing.assert_allclose(given.yaw_rate, 0.01)
