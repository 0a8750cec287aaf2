"""History validation and resampling onto the model's time grid.

Input: a vehicle's states oldest first, at any rate — ``t`` seconds, ``x``/``y`` site-frame
metres, ``heading`` rad CCW from east, ``speed`` m/s, optional ``accel`` m/s² and
``yaw_rate`` rad/s. Output: ``k`` states at a fixed step ``step_s`` ending at the newest
state (fewer when the history is shorter), positions interpolated linearly and headings on
the circle. Missing accel / yaw rate are derived by finite differences.

The agent frame's origin (the *anchor*) is the newest position as reported, or, for a raster spec that asks for
it, the dead-reckoned one (:func:`anchored`): every history position carried forward to the newest time by the
history's own speeds and headings, then averaged, which takes most GNSS noise out of a fleet feed's newest fix.
``dead_reckoned`` averages the states on the model grid (its 2.5 s); ``dead_reckoned_8s`` averages every reported
state of the last 8 s instead (:data:`RAW_ANCHOR_WINDOWS_S`, computed by :func:`resample` from the raw states), which
roughly doubles the independent fixes of a 1 Hz feed. ``dead_reckoned_20s_w5s`` takes the reported states of the last
20 s, each weighted by its age τ as 1 / (1 + (τ / 5 s)²) (:data:`RAW_ANCHOR_TAU_S`): more fixes than 8 s give, while
the older ones, whose carried displacement has gathered more speed and heading error, count less.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any, Literal, get_args

import numpy as np
import numpy.typing as npt

from service.geometry import wrap_angle

MAX_SPEED_MPS = 60.0
DEFAULT_MAX_GAP_S = 2.0
FIELDS = ("t", "x", "y", "heading", "speed", "accel", "yaw_rate")
#: Where the agent frame is centred: the newest reported position, or the dead-reckoned mean (:func:`anchored`) of the
#: grid states or of the reported states of a trailing window.
Anchor = Literal["newest", "dead_reckoned", "dead_reckoned_8s", "dead_reckoned_20s_w5s"]
ANCHORS: tuple[str, ...] = get_args(Anchor)
#: Anchors averaged over the reported states themselves: anchor → trailing window in seconds before the newest state.
RAW_ANCHOR_WINDOWS_S: dict[str, float] = {"dead_reckoned_8s": 8.0, "dead_reckoned_20s_w5s": 20.0}
#: Raw-window anchors whose average is weighted by age: anchor → τ₀ in seconds, a state τ seconds older than the
#: newest weighing 1 / (1 + (τ / τ₀)²). The others weigh every state of the window alike.
RAW_ANCHOR_TAU_S: dict[str, float] = {"dead_reckoned_20s_w5s": 5.0}


def raw_anchor_args(anchor: str) -> tuple[float, float | None]:
    """(window_s, tau_s) of a raw-window anchor (:data:`RAW_ANCHOR_WINDOWS_S`, :data:`RAW_ANCHOR_TAU_S`)."""
    return RAW_ANCHOR_WINDOWS_S[anchor], RAW_ANCHOR_TAU_S.get(anchor)


class HistoryError(ValueError):
    """A history that cannot be used. ``index`` and ``field`` locate the bad value."""

    def __init__(self, index: int | None, field: str | None, message: str) -> None:
        self.index = index
        self.field = field
        where = "history" if index is None else f"history[{index}]" + (f".{field}" if field else "")
        super().__init__(f"{where}: {message}")
        self.problem = message


@dataclass(frozen=True)
class ResampledHistory:
    """States on the model grid, oldest first; every array has shape (n,), 1 ≤ n ≤ k.

    ``t`` seconds (absolute, as given), ``x``/``y`` metres in the input frame, ``heading``
    rad, ``speed`` m/s, ``accel`` m/s², ``yaw_rate`` rad/s.
    """

    t: npt.NDArray[np.float64]
    x: npt.NDArray[np.float64]
    y: npt.NDArray[np.float64]
    heading: npt.NDArray[np.float64]
    speed: npt.NDArray[np.float64]
    accel: npt.NDArray[np.float64]
    yaw_rate: npt.NDArray[np.float64]
    #: What the newest ``x``/``y`` are: "newest" = as reported (resampled), else the :func:`anchored` anchor's.
    anchor: str = "newest"
    #: For a raw-window anchor (:data:`RAW_ANCHOR_WINDOWS_S`): which one :func:`resample` computed and its (x_m, y_m);
    #: None when not computed.
    reckoned_anchor: str | None = None
    reckoned_xy: tuple[float, float] | None = None
    #: The newest reported state's weight in the origin: 1 as reported, 1 / states averaged once dead-reckoned (1 / the
    #: weights' sum for an age-weighted one; set by :func:`resample` for a raw-window anchor, by :func:`anchored` for
    #: the grid's).
    reckoned_newest_weight: float = 1.0

    def __len__(self) -> int:
        return int(self.t.shape[0])

    @property
    def newest_pose(self) -> tuple[float, float, float]:
        """(x_m, y_m, heading_rad) of the newest state."""
        return float(self.x[-1]), float(self.y[-1]), float(self.heading[-1])

    @property
    def state_vector(self) -> npt.NDArray[np.float32]:
        """The model's state input (3,): speed m/s, accel m/s², yaw_rate rad/s of the newest state."""
        return np.array([self.speed[-1], self.accel[-1], self.yaw_rate[-1]], dtype=np.float32)

    def as_array(self) -> npt.NDArray[np.float64]:
        """(n, 7): t, x, y, heading, speed, accel, yaw_rate."""
        return np.stack([self.t, self.x, self.y, self.heading, self.speed, self.accel, self.yaw_rate], axis=1)


def validate_arrays(
    t: npt.ArrayLike,
    x: npt.ArrayLike,
    y: npt.ArrayLike,
    heading: npt.ArrayLike,
    speed: npt.ArrayLike,
    accel: npt.ArrayLike | None = None,
    yaw_rate: npt.ArrayLike | None = None,
    *,
    max_gap_s: float = DEFAULT_MAX_GAP_S,
) -> None:
    """Refuse unusable histories with a :class:`HistoryError` naming the index, field and value.

    ``accel`` / ``yaw_rate`` may contain NaN (meaning: not given, derive it).
    """
    cols = {"t": t, "x": x, "y": y, "heading": heading, "speed": speed}
    arrs = {k: np.asarray(v, dtype=np.float64) for k, v in cols.items()}
    n = arrs["t"].shape[0] if arrs["t"].ndim == 1 else -1
    if n <= 0:
        raise HistoryError(None, None, "is empty: at least one state is needed")
    for k, a in arrs.items():
        if a.shape != (n,):
            raise HistoryError(None, k, f"has shape {a.shape}, expected ({n},)")
    optional = {"accel": accel, "yaw_rate": yaw_rate}
    for k, v in optional.items():
        if v is not None:
            a = np.asarray(v, dtype=np.float64)
            if a.shape != (n,):
                raise HistoryError(None, k, f"has shape {a.shape}, expected ({n},)")
            arrs[k] = a
    if _plausible(arrs, max_gap_s):
        return
    # Something is wrong: find the first problem and name it.
    for k in FIELDS:
        if k not in arrs:
            continue
        a = arrs[k]
        bad = np.isinf(a) if k in optional else ~np.isfinite(a)
        if bad.any():
            i = int(np.argmax(bad))
            raise HistoryError(i, k, f"{float(a[i])!r} is not a finite number")
    s = arrs["speed"]
    bad_s = (s < 0.0) | (s > MAX_SPEED_MPS)
    if bad_s.any():
        i = int(np.argmax(bad_s))
        raise HistoryError(i, "speed", f"{float(s[i])!r} m/s is outside [0, {MAX_SPEED_MPS:g}] m/s")
    tt = arrs["t"]
    if n > 1:
        dt = np.diff(tt)
        nonpos = dt <= 0.0
        if nonpos.any():
            i = int(np.argmax(nonpos)) + 1
            raise HistoryError(
                i, "t", f"{float(tt[i])!r} s is not after the previous state's t = {float(tt[i - 1])!r} s (times must strictly increase)"
            )
        wide = dt > max_gap_s
        if wide.any():
            i = int(np.argmax(wide)) + 1
            raise HistoryError(
                i, "t", f"gap of {dt[i - 1]:.3f} s after t = {float(tt[i - 1])!r} s exceeds the {max_gap_s:g} s limit"
            )


def _plausible(arrs: dict[str, npt.NDArray[np.float64]], max_gap_s: float) -> bool:
    """All checks of :func:`validate_arrays` at once, in a handful of numpy calls (the common, valid case)."""
    required = np.stack([arrs["t"], arrs["x"], arrs["y"], arrs["heading"], arrs["speed"]])
    if not np.isfinite(required).all():
        return False
    for k in ("accel", "yaw_rate"):  # NaN allowed (derive), ±inf not
        if k in arrs and np.isinf(arrs[k]).any():
            return False
    s = required[4]
    if not (float(s.min()) >= 0.0 and float(s.max()) <= MAX_SPEED_MPS):
        return False
    if required.shape[1] > 1:
        dt = np.diff(required[0])
        if not (float(dt.min()) > 0.0 and float(dt.max()) <= max_gap_s):
            return False
    return True


def plausible_many(histories: "list[dict[str, npt.NDArray[np.float64]]]", max_gap_s: float) -> npt.NDArray[np.bool_]:
    """Per history (columns ``t, x, y, heading, speed, accel, yaw_rate`` as float arrays, NaN in accel / yaw rate
    meaning not given): whether it passes every check of :func:`validate_arrays`, all histories in one pass over
    their concatenation (a request's agents at once instead of a dozen numpy calls each). False sends a history
    through :func:`validate_arrays`, which names the problem."""
    lengths = np.array([h["t"].shape[0] for h in histories], dtype=np.int64)
    ok = lengths > 0  # an empty history goes to validate_arrays
    if not ok.any():
        return ok
    if len(histories) == 1:  # one agent: the plain checks cost half the concatenation's
        return np.array([_plausible(histories[0], max_gap_s)])
    kept = [h for h, n in zip(histories, lengths.tolist()) if n > 0]
    cat = {k: np.concatenate([h[k] for h in kept]) for k in ("t", "x", "y", "heading", "speed", "accel", "yaw_rate")}
    bad = ~np.isfinite(np.stack([cat["t"], cat["x"], cat["y"], cat["heading"], cat["speed"]])).all(axis=0)
    bad |= np.isinf(cat["accel"]) | np.isinf(cat["yaw_rate"])
    s = cat["speed"]
    bad |= ~((s >= 0.0) & (s <= MAX_SPEED_MPS))
    starts = np.concatenate([[0], np.cumsum(lengths[ok])[:-1]])  # strictly increasing: every kept history has a state
    dt = np.diff(cat["t"])
    step_bad = ~((dt > 0.0) & (dt <= max_gap_s))
    step_bad[starts[1:] - 1] = False  # the step from one history's last state to the next one's first
    bad[1:] |= step_bad
    ok[ok] = np.add.reduceat(bad.astype(np.int64), starts) == 0
    return ok


def _unwrap(heading: npt.NDArray[np.float64]) -> npt.NDArray[np.float64]:
    """``np.unwrap`` (period 2π), skipped when no step reaches π: then it would return its input unchanged."""
    if heading.shape[0] < 2 or float(np.abs(np.diff(heading)).max()) < math.pi:
        return heading
    return np.asarray(np.unwrap(heading), dtype=np.float64)


#: Derived accel / yaw rate: the slope of a least-squares line through the states of the last
#: ``DERIVE_WINDOW_S`` seconds up to each state, widened to reach ``DERIVE_MIN_STATES`` reported states. A
#: two-point difference of 1 Hz GNSS course (0.02 rad noise) has ~0.03 rad/s of noise, which bends a 6-s
#: constant-turn extrapolation by metres; the fit averages it down. These are the defaults (a model file without
#: ``RasterSpec.derive_window_s``); a raster spec names its own, since the derivation is part of what the model sees.
DERIVE_WINDOW_S = 2.0
DERIVE_MIN_STATES = 2
#: The adaptive derivation's confidence factor (``RasterSpec.derive_gamma``): the shorter window's slope is taken
#: where it differs from the longer one's by more than this × the sum of their standard errors.
DERIVE_GAMMA = 2.0


def _derive(values: npt.NDArray[np.float64], t: npt.NDArray[np.float64], window_s: float = DERIVE_WINDOW_S,
            min_states: int = DERIVE_MIN_STATES) -> npt.NDArray[np.float64]:
    """d(values)/dt at each state: least-squares slope over the trailing ``window_s``, widened back to at least
    ``min_states`` states where the history has them (≥ 2; the first state: the slope to the next one). Every
    window at once, as rows of a masked (n, longest window) matrix, in time and value relative to the window's
    newest state (the slope is the same; epoch-second times keep their digits)."""
    return _slopes(values, t, (window_s,), min_states)[0][0]


def _slopes(values: npt.NDArray[np.float64], t: npt.NDArray[np.float64], windows_s: Sequence[float], min_states: int,
            rows: npt.NDArray[np.int64] | None = None) -> tuple[npt.NDArray[np.float64], npt.NDArray[np.float64]]:
    """(slope, Σ(t − t̄)²), each (len(windows_s), len(rows)): :func:`_derive`'s slope at each state of ``rows``
    (default: every state) for each window, all in one masked matrix; the second gives a slope's standard error
    σ / √Σ(t − t̄)² for values with independent noise of σ."""
    n, w = values.shape[0], len(windows_s)
    i = np.arange(n) if rows is None else rows
    if n < 2:
        return np.zeros((w, len(i))), np.full((w, len(i)), np.inf)
    starts = [np.searchsorted(t, t[i] - window_s - 1e-9, side="left") for window_s in windows_s]
    first = np.maximum(np.minimum(np.concatenate(starts), np.tile(i, w) - max(min_states, 2) + 1), 0)
    first[np.tile(i, w) == 0] = 0
    last = np.tile(np.maximum(i, 1), w)  # inclusive: the first state's window is states 0 and 1
    length = last - first + 1
    col = np.arange(int(length.max()))
    mask = col[None, :] < length[:, None]
    idx = np.minimum(first[:, None] + col[None, :], last[:, None])  # past a window's end: its newest state again
    tt = np.where(mask, t[idx] - t[last][:, None], 0.0)
    vv = np.where(mask, values[idx] - values[last][:, None], 0.0)
    dt = np.where(mask, tt - (tt.sum(axis=1) / length)[:, None], 0.0)
    dv = vv - (vv.sum(axis=1) / length)[:, None]
    sxx = (dt * dt).sum(axis=1)
    slope = np.asarray((dt * dv).sum(axis=1) / sxx, dtype=np.float64)
    return slope.reshape(w, len(i)), np.asarray(sxx, dtype=np.float64).reshape(w, len(i))


def _scatter(values: npt.NDArray[np.float64], t: npt.NDArray[np.float64]) -> float:
    """A robust estimate of the values' own noise σ: each inner state against the straight line through its two
    neighbours, scaled to one state's noise (÷ √(1 + a² + (1 − a)²) for the interpolation weights a, 1 − a), the
    median absolute residual × 1.4826 (σ of a normal). NaN with fewer than five states. A smooth signal's curvature
    adds a little (a yaw acceleration of 0.1 rad/s² about 0.006 rad at 2 Hz, nothing at 10 Hz)."""
    if values.shape[0] < 5:
        return float("nan")
    a = (t[2:] - t[1:-1]) / (t[2:] - t[:-2])
    r = np.abs(values[1:-1] - (a * values[:-2] + (1.0 - a) * values[2:])) / np.sqrt(1.0 + a * a + (1.0 - a) ** 2)
    m = r.shape[0] // 2  # the median as np.median takes it (the middle one, or the mean of the middle two), faster
    if r.shape[0] % 2:
        return float(1.4826 * np.partition(r, m)[m])
    lo_hi = np.partition(r, (m - 1, m))
    return float(1.4826 * ((lo_hi[m - 1] + lo_hi[m]) / 2.0))


def _derive_adaptive(values: npt.NDArray[np.float64], t: npt.NDArray[np.float64], window_s: float,
                     short_window_s: float, min_states: int, gamma: float = DERIVE_GAMMA,
                     from_index: int = 0) -> npt.NDArray[np.float64]:
    """:func:`_derive` over ``window_s``, except at the states where the slope over ``short_window_s`` disagrees
    with it by more than ``gamma`` × the sum of the two slopes' standard errors, which take the short one (the rule
    of the intersection of confidence intervals, for two nested windows: the long window's lag is then larger than
    its lower noise is worth). The noise σ is the history's own (:func:`_scatter`, over every state); without an
    estimate (fewer than five states) every state keeps the long window. A precise feed (RTK positions, course to a
    few mrad) so gets a 1-s slope through a turn's onset, a noisy one the 2-s slope; at 1 Hz both windows hold the
    same three states. Only the states from ``from_index`` on are derived (the resampler's grid reads no earlier
    one); the earlier ones are NaN."""
    sigma = _scatter(values, t)
    if not math.isfinite(sigma):
        return _derive(values, t, window_s, min_states)
    n = values.shape[0]
    rows = np.arange(min(max(from_index, 0), n - 1), n)
    out = np.full(n, np.nan)
    starts = [np.searchsorted(t, t[rows] - w - 1e-9, side="left") for w in (window_s, short_window_s)]
    floor = rows - max(min_states, 2) + 1
    if np.array_equal(np.minimum(starts[0], floor), np.minimum(starts[1], floor)):  # the same states (a 1 Hz feed)
        out[rows] = _slopes(values, t, (window_s,), min_states, rows)[0][0]
        return out
    (b_long, b_short), (sxx_long, sxx_short) = _slopes(values, t, (window_s, short_window_s), min_states, rows)
    se = sigma * (1.0 / np.sqrt(sxx_short) + 1.0 / np.sqrt(sxx_long))  # Σ(t − t̄)² > 0: every window holds 2 times
    out[rows] = np.where(np.abs(b_short - b_long) > gamma * se, b_short, b_long)
    return out


def resample(
    t: npt.ArrayLike,
    x: npt.ArrayLike,
    y: npt.ArrayLike,
    heading: npt.ArrayLike,
    speed: npt.ArrayLike,
    accel: npt.ArrayLike | None = None,
    yaw_rate: npt.ArrayLike | None = None,
    *,
    steps: int = 6,
    step_s: float = 0.5,
    max_gap_s: float = DEFAULT_MAX_GAP_S,
    checked: bool = False,
    anchor: str = "newest",
    reckoned: tuple[float, float, float] | None = None,
    derive_window_s: float = DERIVE_WINDOW_S,
    derive_min_states: int = DERIVE_MIN_STATES,
    derive_short_window_s: float | None = None,
    derive_gamma: float = DERIVE_GAMMA,
) -> ResampledHistory:
    """Validate (unless ``checked``: :func:`plausible_many` passed it), then resample onto ``t_newest − K·step_s`` for K = steps−1 … 0 (only K within the history).

    NaN in ``accel`` / ``yaw_rate`` (or ``None``) is filled from the raw states: the slope of speed / unwrapped
    heading over the trailing ``derive_window_s`` and at least ``derive_min_states`` states (:func:`_derive`; the
    raster spec's ``derive_window_s`` / ``derive_min_states``), or with ``derive_short_window_s`` the adaptive
    choice between it and that shorter window (:func:`_derive_adaptive`, ``derive_gamma``). For a raw-window ``anchor``
    (:data:`RAW_ANCHOR_WINDOWS_S`) the dead-reckoned position of the reported states in its window is computed here,
    where they still are (:func:`dead_reckoned_raw`), for :func:`anchored` to use; the history itself is unchanged.
    ``reckoned`` gives that (x_m, y_m, states used or their weights' sum) when the caller computed it already, for
    many histories at once (:func:`dead_reckoned_many`).
    """
    if steps < 1 or not (step_s > 0 and math.isfinite(step_s)):
        raise ValueError(f"steps={steps!r} and step_s={step_s!r} must be ≥ 1 and > 0")
    if not checked:
        validate_arrays(t, x, y, heading, speed, accel, yaw_rate, max_gap_s=max_gap_s)
    tt = np.asarray(t, dtype=np.float64)
    xx = np.asarray(x, dtype=np.float64)
    yy = np.asarray(y, dtype=np.float64)
    hh = _unwrap(np.asarray(heading, dtype=np.float64))
    ss = np.asarray(speed, dtype=np.float64)
    n = tt.shape[0]
    aa = np.full(n, np.nan) if accel is None else np.asarray(accel, dtype=np.float64).copy()
    ww = np.full(n, np.nan) if yaw_rate is None else np.asarray(yaw_rate, dtype=np.float64).copy()
    # Grid points inside [t_first, t_newest], tolerance 1 ms so 10 Hz input hits a 0.5 s grid exactly.
    span = tt[-1] - tt[0]
    k_avail = min(steps - 1, int(math.floor(span / step_s + 1e-3)))
    grid = tt[-1] - step_s * np.arange(k_avail, -1, -1, dtype=np.float64)
    grid[0] = max(grid[0], tt[0])
    # the grid reads the states from the one at or before its oldest point on (np.interp's neighbours)
    grid_from = int(np.searchsorted(tt, grid[0], side="right")) - 1

    def derived(v: npt.NDArray[np.float64]) -> npt.NDArray[np.float64]:
        if derive_short_window_s is None:
            return _derive(v, tt, derive_window_s, derive_min_states)
        return _derive_adaptive(v, tt, derive_window_s, derive_short_window_s, derive_min_states, derive_gamma,
                                from_index=grid_from)

    if np.isnan(aa).any():
        aa = np.where(np.isnan(aa), derived(ss), aa)
    if np.isnan(ww).any():
        ww = np.where(np.isnan(ww), derived(hh), ww)
    interp = lambda v: np.interp(grid, tt, v)  # noqa: E731
    heading_grid = wrap_angle(interp(hh))
    origin: dict[str, object] = {}
    if anchor in RAW_ANCHOR_WINDOWS_S:
        rx, ry, n_used = reckoned or dead_reckoned_raw(tt, xx, yy, hh, ss, *raw_anchor_args(anchor))
        origin = {"reckoned_anchor": anchor, "reckoned_xy": (rx, ry), "reckoned_newest_weight": 1.0 / n_used}
    elif anchor not in ANCHORS:
        raise ValueError(f"anchor {anchor!r} is not one of {ANCHORS}")
    return ResampledHistory(
        t=grid,
        x=interp(xx),
        y=interp(yy),
        heading=np.atleast_1d(np.asarray(heading_grid, dtype=np.float64)),
        speed=interp(ss),
        accel=interp(aa),
        yaw_rate=interp(ww),
        **origin,  # type: ignore[arg-type]
    )


def _age_weights(age_s: npt.NDArray[np.float64], tau_s: float | None) -> npt.NDArray[np.float64]:
    """Each state's weight in a raw-window anchor: 1 / (1 + (age / τ₀)²), or 1 for every state without a τ₀."""
    if tau_s is None:
        return np.ones(age_s.shape[0])
    return 1.0 / (1.0 + np.square(age_s / tau_s))


def dead_reckoned_raw(t: npt.NDArray[np.float64], x: npt.NDArray[np.float64], y: npt.NDArray[np.float64],
                      heading: npt.NDArray[np.float64], speed: npt.NDArray[np.float64], window_s: float,
                      tau_s: float | None = None) -> tuple[float, float, float]:
    """(x_m, y_m, states used): the newest time's position from the reported states of the trailing ``window_s``
    (oldest first): each carried forward to the newest time by the reported speeds and headings (trapezoid between
    consecutive states), then averaged. As :func:`dead_reckoned_position` does on the grid, but every independent
    fix counts once: a 1 Hz feed's last 8 s give about 8 of them, its 2.5-s grid about 3. A systematic speed error of
    b % moves the estimate along the path by about b % of the distance driven in half the window. With ``tau_s``
    the mean is weighted by age (:func:`_age_weights`, the newest weighing 1) and the third member is the weights'
    sum, so 1 / it is the newest state's share either way. One history of :func:`dead_reckoned_many` (the same sums,
    for one history in fewer numpy calls)."""
    oldest = float(t[-1]) - window_s - 1e-9
    first = 0 if float(t[0]) >= oldest else int(np.searchsorted(t, oldest, side="left"))
    n = int(t.shape[0]) - first
    if n == 1:
        return float(x[-1]), float(y[-1]), 1.0
    w = _age_weights(float(t[-1]) - t[first:], tau_s)
    total = float(w.sum())
    # state i is carried over the steps i … n−2: step k (trapezoid (v_k + v_{k+1})·dt_k / 2) counts for the states
    # 0 … k, with their weights' sum c_k
    cdt = np.cumsum(w)[:-1] * np.diff(t[first:])  # c_k·dt_k
    u = np.zeros(n)
    u[:-1] = cdt
    u[1:] += cdt
    carried = complex((speed[first:] * np.exp(1j * heading[first:])) @ u) / (2 * total)
    if tau_s is None:  # the plain mean, summed as it always was (bit for bit the same origins for older presets)
        sx, sy = float(x[first:].sum()), float(y[first:].sum())
    else:
        sx, sy = float(x[first:] @ w), float(y[first:] @ w)
    return sx / total + carried.real, sy / total + carried.imag, total


def dead_reckoned_many(histories: Sequence[tuple[npt.NDArray[np.float64], ...]], window_s: float,
                       tau_s: float | None = None
                       ) -> tuple[npt.NDArray[np.float64], npt.NDArray[np.float64], npt.NDArray[np.float64]]:
    """:func:`dead_reckoned_raw` of every history ``(t, x, y, heading, speed)`` (each non-empty, times increasing)
    in one pass over their concatenation (a request's agents at once): (x_m, y_m, states used or weights' sum), one
    entry each.

    A history's states 0 … n−1 in the window, weights w_j (1 without ``tau_s``), c_k = w_0 + … + w_k: state i is
    carried over the steps i … n−2, so step k (trapezoid (v_k + v_{k+1})·dt_k / 2) counts c_k times, and the weighted
    mean carried displacement is Σ_j v_j·(c_{j−1}·dt_{j−1} + c_j·dt_j) / (2·c_{n−1}), velocities as complex numbers
    vx + i·vy (heading need not be unwrapped).
    """
    if len(histories) == 1:  # one agent: the plain sums cost a third of the concatenation's
        t, x, y, hd, sp = histories[0][:5]
        one = dead_reckoned_raw(t, x, y, hd, sp, window_s, tau_s)
        return np.array([one[0]]), np.array([one[1]]), np.array([one[2]])
    lengths = np.array([h[0].shape[0] for h in histories], dtype=np.int64)
    t, x, y, hd, sp = (np.concatenate([h[c] for h in histories]).astype(np.float64, copy=False) for c in range(5))
    ends = np.cumsum(lengths)
    agent = np.repeat(np.arange(len(histories)), lengths)
    t_newest = t[ends - 1][agent]
    keep = t >= t_newest - window_s - 1e-9
    t, x, y, hd, sp, agent, t_newest = t[keep], x[keep], y[keep], hd[keep], sp[keep], agent[keep], t_newest[keep]
    n = np.bincount(agent, minlength=len(histories))
    starts = np.concatenate([[0], np.cumsum(n)[:-1]])
    w = _age_weights(t_newest - t, tau_s)
    csum = np.cumsum(w)
    before = np.concatenate([[0.0], csum])[starts]  # the weights of the histories before each one
    c = csum - before[agent]  # c_j within each history
    total = c[starts + n - 1]
    dt = np.zeros(t.shape[0])
    dt[:-1] = np.diff(t)
    dt[(starts + n - 1)] = 0.0  # no step after a history's newest state
    u = c * dt
    first = np.zeros(t.shape[0], dtype=bool)
    first[starts] = True
    u[1:] += np.where(first[1:], 0.0, c[:-1] * dt[:-1])  # c_{j−1}·dt_{j−1}: none at each history's first state
    v = sp * np.exp(1j * hd)
    carried = np.add.reduceat(v * u, starts) / (2 * total)
    return (np.add.reduceat(x * w, starts) / total + carried.real, np.add.reduceat(y * w, starts) / total + carried.imag,
            total)


def dead_reckoned_position(h: ResampledHistory) -> tuple[float, float]:
    """(x_m, y_m) of the newest time estimated from the whole history: each state's position carried forward to the
    newest state's time by the history's velocities (speed along heading, trapezoid between grid states), then the
    mean over the states. With independent position noise of σ per state the estimate's noise is about σ/√n; a clean
    history gives back its newest position to within the trapezoid's error (millimetres at the model's 0.5 s grid)."""
    n = len(h)
    t, x, y = h.t.tolist(), h.x.tolist(), h.y.tolist()
    polar = list(zip(h.speed.tolist(), h.heading.tolist()))
    vx = [v * math.cos(a) for v, a in polar]
    vy = [v * math.sin(a) for v, a in polar]
    # newest first: carried = displacement from state i to the newest state (plain floats: n ≤ a few dozen, and
    # a request's agents pass here one by one, where numpy's per-call cost would be most of the work)
    sum_x, sum_y = x[-1], y[-1]
    carried_x = carried_y = 0.0
    for i in range(n - 2, -1, -1):
        dt = t[i + 1] - t[i]
        carried_x += 0.5 * (vx[i] + vx[i + 1]) * dt
        carried_y += 0.5 * (vy[i] + vy[i + 1]) * dt
        sum_x += x[i] + carried_x
        sum_y += y[i] + carried_y
    return sum_x / n, sum_y / n


def anchored(h: ResampledHistory, anchor: str) -> ResampledHistory:
    """``h`` with its newest position moved to the ``anchor`` (:data:`ANCHORS`); headings, speeds and the older
    states are kept. Idempotent: a history already anchored so comes back as it is. ``ValueError`` for an unknown
    anchor, for re-anchoring a history anchored otherwise, or for a raw-window anchor that :func:`resample` was
    not asked for (``resample(..., anchor=...)``: the reported states are gone by now)."""
    if anchor not in ANCHORS:
        raise ValueError(f"anchor {anchor!r} is not one of {ANCHORS}")
    if h.anchor == anchor:
        return h
    if h.anchor != "newest":
        raise ValueError(f"the history is already anchored {h.anchor!r}; it cannot be re-anchored {anchor!r}")
    if anchor in RAW_ANCHOR_WINDOWS_S:
        if h.reckoned_anchor != anchor or h.reckoned_xy is None:
            raise ValueError(f"anchor {anchor!r} needs the reported states: resample the history with "
                             f"anchor={anchor!r} (it was resampled for {h.reckoned_anchor!r})")
        x_m, y_m = h.reckoned_xy
        weight = h.reckoned_newest_weight
    else:
        x_m, y_m = dead_reckoned_position(h)
        weight = 1.0 / len(h)
    x, y = h.x.copy(), h.y.copy()
    x[-1], y[-1] = x_m, y_m
    return ResampledHistory(h.t, x, y, h.heading, h.speed, h.accel, h.yaw_rate, anchor=anchor,
                            reckoned_anchor=h.reckoned_anchor, reckoned_xy=h.reckoned_xy,
                            reckoned_newest_weight=weight)


def resample_states(states: Sequence[dict[str, float | None]], **kwargs: Any) -> ResampledHistory:
    """Convenience: resample a list of dicts with keys of :data:`FIELDS` (accel/yaw_rate optional)."""
    if not states:
        raise HistoryError(None, None, "is empty: at least one state is needed")
    cols: dict[str, list[float]] = {k: [] for k in FIELDS}
    for i, s in enumerate(states):
        for k in FIELDS:
            v = s.get(k)
            if v is None:
                if k in ("accel", "yaw_rate"):
                    cols[k].append(float("nan"))
                    continue
                raise HistoryError(i, k, "is missing")
            cols[k].append(float(v))
    return resample(
        cols["t"], cols["x"], cols["y"], cols["heading"], cols["speed"], cols["accel"], cols["yaw_rate"], **kwargs  # type: ignore[arg-type]
    )
