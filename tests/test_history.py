import math

import numpy as np
import pytest

from service.history import HistoryError, plausible_many, resample, resample_states, validate_arrays


def _line(n: int = 31, dt: float = 0.1, v: float = 5.0, heading: float = 0.0):  # type: ignore[no-untyped-def]
    t = np.arange(n) * dt + 100.0
    d = (t - t[0]) * v
    return t, d * math.cos(heading), d * math.sin(heading), np.full(n, heading), np.full(n, v)


def test_resample_10hz_to_2hz_grid_ends_at_newest() -> None:
    t, x, y, h, s = _line()
    r = resample(t, x, y, h, s, steps=6, step_s=0.5)
    assert len(r) == 6
    np.testing.assert_allclose(r.t, 103.0 - 0.5 * np.arange(5, -1, -1))
    np.testing.assert_allclose(r.x, 5.0 * (r.t - 100.0), atol=1e-9)
    # accel / yaw rate derived: constant speed and heading → zeros
    np.testing.assert_allclose(r.accel, 0.0, atol=1e-9)
    np.testing.assert_allclose(r.yaw_rate, 0.0, atol=1e-9)


def test_irregular_rate_interpolates_linearly() -> None:
    t = np.array([0.0, 0.3, 1.1, 1.7, 2.6])
    x = 2.0 * t
    r = resample(t, x, np.zeros(5), np.zeros(5), np.full(5, 2.0), steps=6, step_s=0.5)
    np.testing.assert_allclose(r.t, [0.1, 0.6, 1.1, 1.6, 2.1, 2.6])
    np.testing.assert_allclose(r.x, 2.0 * r.t)


def test_short_history_gives_fewer_states() -> None:
    t, x, y, h, s = _line(n=8)  # 0.7 s
    r = resample(t, x, y, h, s, steps=6, step_s=0.5)
    assert len(r) == 2
    one = resample(t[:1], x[:1], y[:1], h[:1], s[:1])
    assert len(one) == 1 and one.accel[0] == 0.0 and one.yaw_rate[0] == 0.0


def test_heading_interpolates_on_the_circle() -> None:
    t = np.array([0.0, 1.0])
    h = np.array([math.pi - 0.1, -math.pi + 0.1])  # crossing ±pi
    r = resample(t, [0, 1], [0, 0], h, [1, 1], steps=3, step_s=0.5)
    assert abs(abs(r.heading[1]) - math.pi) < 1e-9  # midpoint is pi, not 0
    assert r.yaw_rate[-1] == pytest.approx(0.2)


def test_given_accel_and_yaw_rate_are_used_and_partial_derived() -> None:
    t, x, y, h, s = _line(n=11)
    acc = np.full(11, 0.7)
    acc[3] = np.nan
    r = resample(t, x, y, h, s, accel=acc, yaw_rate=np.full(11, 0.05), steps=3, step_s=0.5)
    np.testing.assert_allclose(r.accel, 0.7)
    np.testing.assert_allclose(r.yaw_rate, 0.05)
    np.testing.assert_allclose(r.state_vector, [5.0, 0.7, 0.05], rtol=1e-6)


@pytest.mark.parametrize(
    "field,index,value,match",
    [
        ("x", 3, float("nan"), r"history\[3\].x: nan is not a finite number"),
        ("y", 2, float("inf"), r"history\[2\].y: inf is not a finite number"),
        ("speed", 4, -1.0, r"history\[4\].speed: -1.0 m/s is outside \[0, 60\] m/s"),
        ("speed", 1, 61.0, r"history\[1\].speed: 61.0 m/s is outside"),
        ("t", 5, 100.3, r"history\[5\].t: 100.3 s is not after the previous state's t = 100.4"),
        ("accel", 0, float("inf"), r"history\[0\].accel: inf is not a finite number"),
    ],
)
def test_refusals_name_index_and_value(field: str, index: int, value: float, match: str) -> None:
    t, x, y, h, s = _line(n=10)
    cols = {"t": t, "x": x, "y": y, "heading": h, "speed": s, "accel": np.zeros(10), "yaw_rate": np.zeros(10)}
    cols[field] = cols[field].copy()
    cols[field][index] = value
    with pytest.raises(HistoryError, match=match) as ei:
        resample(**cols)  # type: ignore[arg-type]
    assert ei.value.index == index and ei.value.field == field


def test_duplicate_time_gap_and_empty() -> None:
    t, x, y, h, s = _line(n=5)
    t2 = t.copy()
    t2[2] = t2[1]
    with pytest.raises(HistoryError, match=r"history\[2\].t: .* not after"):
        resample(t2, x, y, h, s)
    t3 = t.copy()
    t3[3:] += 2.5
    with pytest.raises(HistoryError, match=r"history\[3\].t: gap of 2.600 s .* exceeds the 2 s limit"):
        resample(t3, x, y, h, s)
    assert len(resample(t3, x, y, h, s, max_gap_s=3.0)) >= 1  # configurable limit
    with pytest.raises(HistoryError, match="history: is empty"):
        resample([], [], [], [], [])
    with pytest.raises(HistoryError, match="history: is empty"):
        resample_states([])
    with pytest.raises(HistoryError, match=r"history\[0\].speed: is missing"):
        resample_states([{"t": 0.0, "x": 0.0, "y": 0.0, "heading": 0.0}])


def test_derived_rates_fit_a_line_over_the_last_two_seconds() -> None:
    # exact on a steady turn, at any rate
    for period in (0.1, 1.0):
        t = np.arange(0.0, 4.01, period)
        h = resample(t, t * 3.0, np.zeros_like(t), 0.2 + 0.05 * t, 3.0 + 0.4 * t)
        assert h.yaw_rate == pytest.approx(np.full(6, 0.05), abs=1e-9)
        assert h.accel == pytest.approx(np.full(6, 0.4), abs=1e-9)
    # a 1 Hz GNSS course with 0.02 rad noise: the fit's newest yaw rate is far steadier than a two-point difference
    rng = np.random.default_rng(0)
    t = np.arange(0.0, 4.01, 1.0)
    fit, two_point = [], []
    for _ in range(400):
        course = 0.02 * rng.normal(size=len(t))
        fit.append(resample(t, t * 3.0, np.zeros_like(t), course, np.full(len(t), 3.0)).yaw_rate[-1])
        two_point.append(course[-1] - course[-2])
    assert np.std(fit) < 0.6 * np.std(two_point)


def test_plausible_many_agrees_with_validate_arrays_history_by_history() -> None:
    """The one-pass check of a request's agents passes exactly the histories validate_arrays passes, whatever breaks
    where: bad values in any column, first or last state, steps across the boundary between two histories."""
    rng = np.random.default_rng(7)
    nan, inf = math.nan, math.inf
    spoils = [
        lambda c, j: c["x"].__setitem__(j, nan), lambda c, j: c["heading"].__setitem__(j, inf),
        lambda c, j: c["t"].__setitem__(j, nan), lambda c, j: c["speed"].__setitem__(j, -0.1),
        lambda c, j: c["speed"].__setitem__(j, 1e3), lambda c, j: c["accel"].__setitem__(j, -inf),
        lambda c, j: c["yaw_rate"].__setitem__(j, inf), lambda c, j: c["t"].__setitem__(j, c["t"][j - 1] if j else 0.0),
        lambda c, j: c["t"].__setitem__(slice(j, None), c["t"][j:] + 30.0),  # a gap over the limit
        lambda c, j: c["accel"].__setitem__(j, nan),  # allowed: derived
    ]
    for trial in range(60):
        hists = []
        for _ in range(int(rng.integers(1, 6))):
            n = int(rng.integers(1, 9))
            t0 = float(rng.choice([1.7e9, 0.0, -5.0]))
            c = {"t": t0 + np.cumsum(rng.uniform(0.05, 1.0, n)), "x": rng.normal(0, 50, n), "y": rng.normal(0, 50, n),
                 "heading": rng.uniform(-3, 3, n), "speed": rng.uniform(0, 15, n),
                 "accel": rng.normal(0, 1, n), "yaw_rate": np.full(n, nan) if rng.random() < 0.3 else rng.normal(0, .1, n)}
            if rng.random() < 0.4:
                spoils[int(rng.integers(len(spoils)))](c, int(rng.integers(n)))
            hists.append(c)
        expected = []
        for c in hists:
            try:
                validate_arrays(c["t"], c["x"], c["y"], c["heading"], c["speed"], c["accel"], c["yaw_rate"], max_gap_s=5.0)
                expected.append(True)
            except HistoryError:
                expected.append(False)
        assert plausible_many(hists, 5.0).tolist() == expected, trial
    empty = {k: np.empty(0) for k in ("t", "x", "y", "heading", "speed", "accel", "yaw_rate")}
    one = {k: np.zeros(1) for k in empty}
    assert plausible_many([empty, one, empty], 5.0).tolist() == [False, True, False]


def _derive_one_window_at_a_time(values: np.ndarray, t: np.ndarray, window_s: float = 2.0) -> np.ndarray:
    """The estimator's definition, state by state: the least-squares slope over the trailing window."""
    n = values.shape[0]
    out = np.zeros(n)
    for i in range(n):
        j = 0 if i == 0 else min(int(np.searchsorted(t, t[i] - window_s - 1e-9, side="left")), i - 1)
        k = 2 if i == 0 else i + 1
        tt, vv = t[j:k] - t[0], values[j:k]
        out[i] = np.polyfit(tt, vv, 1)[0]
    return out


def test_derived_rates_are_the_trailing_least_squares_slope() -> None:
    from service.history import _derive

    rng = np.random.default_rng(11)
    for _ in range(50):
        n = int(rng.integers(2, 40))
        t = float(rng.choice([1.7e9, 0.0])) + np.cumsum(rng.choice([0.1, 0.5, 1.0]) * rng.uniform(0.7, 1.3, n))
        v = np.cumsum(rng.normal(0, 0.3, n)) + float(rng.uniform(-20, 20))
        np.testing.assert_allclose(_derive(v, t), _derive_one_window_at_a_time(v, t), rtol=1e-6, atol=1e-9)
    assert _derive(np.array([3.0]), np.array([5.0])).tolist() == [0.0]
    t = np.arange(10) * 0.5
    np.testing.assert_allclose(_derive(2.5 * t + 1.0, t), 2.5, rtol=1e-12)  # a straight line: its slope everywhere
