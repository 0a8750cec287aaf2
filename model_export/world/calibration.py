"""Driving statistics of a tracks table, set beside figures measured on real mine pickups.

Reference: human-driven pickups at two open-pit mine intersections in China, 10 Hz GNSS —
speed in turns 2–5.7 m/s, through-movement 7–10.4 m/s; longitudinal acceleration −0.9 to
+1.7 m/s²; lateral acceleration 95th percentile 0.9–1.5 m/s², maximum ≈ 1.6 m/s²; yaw rate
at most 0.46 rad/s; jerk 95th percentile 0.4–0.8 m/s³. The figures are for pickups; trucks
are expected to be slower and gentler, so their rows carry no pass/fail.

Row classes (per 10 Hz row, moving = speed > 0.5 m/s, curvature κ = |yaw_rate| / speed):
*turn* κ > 1/40 m⁻¹ (radius under 40 m), *through* κ < 1/300 m⁻¹ and speed > 2 m/s.
Speeds are per *event* (the reference gives one speed per vehicle and movement): the median
speed of each run of consecutive turn rows lasting ≥ 1.5 s without a stop, and of each run
of through rows lasting ≥ 3 s while cruising (mean |accel| < 0.2 m/s²); the table shows the
p5–p95 (turns) and p10–p95 (through) of those run medians.
``accel``/``yaw_rate`` NaN (real logs) are derived per track from speed / heading.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import numpy.typing as npt

FloatArray = npt.NDArray[np.float64]

TURN_CURVATURE_MIN = 1.0 / 40.0  # 1/m
THROUGH_CURVATURE_MAX = 1.0 / 300.0  # 1/m
MOVING_SPEED_MIN = 0.5  # m/s


@dataclass(frozen=True)
class Reference:
    """A reference figure: an interval (low, high) in ``unit`` for ``metric``."""

    metric: str
    unit: str
    low: float
    high: float
    note: str


REFERENCE_PICKUP: dict[str, Reference] = {
    "speed_turn": Reference("speed in turns (p5–p95)", "m/s", 2.0, 5.7, "range"),
    "speed_through": Reference("speed through-movement (p10–p95)", "m/s", 7.0, 10.4, "range"),
    "accel_long": Reference("longitudinal accel (min–max)", "m/s²", -0.9, 1.7, "range"),
    "accel_lat_p95": Reference("lateral accel p95 (turns)", "m/s²", 0.9, 1.5, "value"),
    "accel_lat_max": Reference("lateral accel max", "m/s²", 0.0, 1.6, "value"),
    "yaw_rate_max": Reference("|yaw rate| max", "rad/s", 0.0, 0.46, "value"),
    "jerk_p95": Reference("|jerk| p95 (moving)", "m/s³", 0.4, 0.8, "value"),
}
TOLERANCE = 0.15  # a generated figure passes if inside the reference interval widened by 15 %


@dataclass(frozen=True)
class CalibrationRow:
    """One table row: ``generated`` is (low, high) for ranges or (value, value)."""

    key: str
    metric: str
    unit: str
    vehicle_type: str
    generated: tuple[float, float]
    reference: tuple[float, float] | None
    ok: bool | None
    n_rows: int


def _per_track_derivatives(cols: Mapping[str, np.ndarray]) -> tuple[FloatArray, FloatArray, FloatArray, FloatArray]:
    """(accel m/s², yaw_rate rad/s, jerk m/s³, same-track mask for jerk) per row (N,).

    NaN accel / yaw_rate are replaced by finite differences of speed / unwrapped heading
    within each track; jerk is the backward difference of accel (NaN at each track's first row)."""
    t = np.asarray(cols["t"], dtype=np.float64)
    n = len(t)
    key = np.char.add(np.asarray(cols["site_id"]).astype(str), np.char.add("|", np.asarray(cols["track_id"]).astype(str)))
    new = np.concatenate([[True], key[1:] != key[:-1]]) if n else np.zeros(0, bool)
    accel = np.asarray(cols.get("accel", np.full(n, np.nan)), dtype=np.float64).copy()
    yaw = np.asarray(cols.get("yaw_rate", np.full(n, np.nan)), dtype=np.float64).copy()
    speed = np.asarray(cols["speed"], dtype=np.float64)
    heading = np.asarray(cols["heading"], dtype=np.float64)
    dt = np.diff(t, prepend=np.nan)
    dt[new] = np.nan
    if np.isnan(accel).any():
        dv = np.diff(speed, prepend=np.nan) / dt
        accel = np.where(np.isnan(accel), dv, accel)
    if np.isnan(yaw).any():
        dh = np.angle(np.exp(1j * np.diff(heading, prepend=np.nan))) / dt
        yaw = np.where(np.isnan(yaw), dh, yaw)
    jerk = np.diff(accel, prepend=np.nan) / dt
    return accel, yaw, jerk, ~new


def _run_means(
    cols: Mapping[str, np.ndarray],
    mask: npt.NDArray[np.bool_],
    speed: FloatArray,
    accel: FloatArray,
    *,
    min_len: int,
    cruise: bool,
) -> tuple[FloatArray, npt.NDArray[np.str_]]:
    """Median speed (R,) and vehicle_type (R,) of each run of consecutive ``mask`` rows of one
    track with at least ``min_len`` rows; runs with a stop are dropped, and with ``cruise``
    so are runs whose mean |accel| is 0.2 m/s² or more."""
    n = len(speed)
    if n == 0:
        return np.zeros(0), np.zeros(0, dtype=str)
    key = np.char.add(np.asarray(cols["site_id"]).astype(str), np.char.add("|", np.asarray(cols["track_id"]).astype(str)))
    new_track = np.concatenate([[True], key[1:] != key[:-1]])
    start = mask & (new_track | ~np.concatenate([[False], mask[:-1]]))
    run = np.cumsum(start) - 1
    run = np.where(mask, run, -1)
    sel = run >= 0
    r = run[sel]
    nr = int(r.max()) + 1 if r.size else 0
    cnt = np.bincount(r, minlength=nr)
    sp = speed[sel]
    order = np.lexsort((sp, r))
    first_of_run = np.concatenate([[0], np.cumsum(cnt)[:-1]]) if nr else np.zeros(0, np.int64)
    mean_v = sp[order][first_of_run + cnt // 2] if nr else np.zeros(0)  # median per run
    min_v = np.full(nr, np.inf)
    np.minimum.at(min_v, r, speed[sel])
    acc = np.nan_to_num(np.abs(accel[sel]))
    mean_a = np.bincount(r, weights=acc, minlength=nr) / np.maximum(cnt, 1)
    keep = (cnt >= min_len) & (min_v > MOVING_SPEED_MIN)
    if cruise:
        keep &= mean_a < 0.2
    first = np.flatnonzero(start)
    vt = np.asarray(cols["vehicle_type"]).astype(str)[first]
    return mean_v[keep], vt[keep]


def _row_classes(cols: Mapping[str, np.ndarray]) -> tuple[
    FloatArray, FloatArray, FloatArray, FloatArray, npt.NDArray[np.str_], npt.NDArray[np.bool_], npt.NDArray[np.bool_],
    npt.NDArray[np.bool_],
]:
    """Per row: accel, yaw rate, jerk, speed, vehicle type, and the moving / turn / through-movement masks."""
    accel, yaw, jerk, _ = _per_track_derivatives(cols)
    speed = np.asarray(cols["speed"], dtype=np.float64)
    vt = np.asarray(cols["vehicle_type"]).astype(str)
    moving = speed > MOVING_SPEED_MIN
    kappa = np.abs(yaw) / np.maximum(speed, MOVING_SPEED_MIN)
    turn = moving & (kappa > TURN_CURVATURE_MIN)
    through = (speed > 2.0) & (kappa < THROUGH_CURVATURE_MAX)
    return accel, yaw, jerk, speed, vt, moving, turn, through


def track_statistics(cols: Mapping[str, np.ndarray]) -> dict[str, dict[str, tuple[float, float] | int]]:
    """Per vehicle_type statistics: keys of :data:`REFERENCE_PICKUP` → (low, high) plus
    ``"n_rows"``. Values are NaN where a class has no qualifying rows."""
    accel, yaw, jerk, speed, vt, moving, turn, through = _row_classes(cols)
    a_lat = np.abs(speed * yaw)
    out: dict[str, dict[str, tuple[float, float] | int]] = {}

    def pct(x: FloatArray, q: float) -> float:
        x = x[np.isfinite(x)]
        return float(np.percentile(x, q)) if x.size else float("nan")

    def ext(x: FloatArray, f: str) -> float:
        x = x[np.isfinite(x)]
        return float(getattr(np, f)(x)) if x.size else float("nan")

    turn_runs, turn_type = _run_means(cols, turn, speed, accel, min_len=15, cruise=False)
    thr_runs, thr_type = _run_means(cols, through, speed, accel, min_len=30, cruise=True)
    for v in sorted(set(vt.tolist())):
        m = vt == v
        st: dict[str, tuple[float, float] | int] = {
            "speed_turn": (pct(turn_runs[turn_type == v], 5), pct(turn_runs[turn_type == v], 95)),
            "speed_through": (pct(thr_runs[thr_type == v], 10), pct(thr_runs[thr_type == v], 95)),
            "accel_long": (ext(accel[m], "min"), ext(accel[m], "max")),
            "accel_lat_p95": (pct(a_lat[m & turn], 95),) * 2,
            "accel_lat_max": (ext(a_lat[m & moving], "max"),) * 2,
            "yaw_rate_max": (ext(np.abs(yaw[m]), "max"),) * 2,
            "jerk_p95": (pct(np.abs(jerk[m & moving]), 95),) * 2,
            "n_rows": int(m.sum()),
        }
        out[v] = st
    return out


def _passes(key: str, gen: tuple[float, float], ref: Reference) -> bool:
    lo, hi = ref.low, ref.high
    span = max(abs(lo), abs(hi))
    if key in ("accel_lat_max", "yaw_rate_max"):
        return bool(gen[1] <= hi * (1 + TOLERANCE))
    if key == "accel_long":
        return bool(gen[0] >= lo * (1 + TOLERANCE) and gen[1] <= hi * (1 + TOLERANCE))
    return bool(gen[0] >= lo - TOLERANCE * span and gen[1] <= hi + TOLERANCE * span)


def calibration_table(cols: Mapping[str, np.ndarray]) -> list[CalibrationRow]:
    """Rows (metric × vehicle_type) of generated figures beside the pickup reference."""
    stats = track_statistics(cols)
    rows: list[CalibrationRow] = []
    for key, ref in REFERENCE_PICKUP.items():
        for v, st in stats.items():
            gen = st[key]
            n_rows = st["n_rows"]
            assert isinstance(gen, tuple) and isinstance(n_rows, int)
            is_pickup = v == "pickup"
            finite = bool(np.all(np.isfinite(gen)))
            rows.append(
                CalibrationRow(
                    key=key,
                    metric=ref.metric,
                    unit=ref.unit,
                    vehicle_type=v,
                    generated=gen,
                    reference=(ref.low, ref.high) if is_pickup else None,
                    ok=_passes(key, gen, ref) if (is_pickup and finite) else None,
                    n_rows=n_rows,
                )
            )
    return rows


def _fmt(key: str, pair: tuple[float, float]) -> str:
    if REFERENCE_PICKUP[key].note == "range":
        return f"{pair[0]:.2f} – {pair[1]:.2f}"
    if key in ("accel_lat_max", "yaw_rate_max") and pair[0] == pair[1]:
        return f"{pair[1]:.2f}"
    return f"{pair[0]:.2f}" if pair[0] == pair[1] else f"{pair[0]:.2f} – {pair[1]:.2f}"


def render_markdown(rows: Sequence[CalibrationRow]) -> str:
    """A Markdown table of :func:`calibration_table` rows."""
    lines = [
        "| metric | unit | vehicle | generated | reference (pickups) | within |",
        "|---|---|---|---|---|---|",
    ]
    for r in rows:
        ref = REFERENCE_PICKUP[r.key]
        if r.reference is None:
            ref_s = "—"
        elif r.key in ("accel_lat_max", "yaw_rate_max"):
            ref_s = f"≤ {ref.high:.2f}" if r.key == "yaw_rate_max" else f"≈ {ref.high:.2f}"
        else:
            ref_s = f"{ref.low:.2f} – {ref.high:.2f}"
        ok = "" if r.ok is None else ("yes" if r.ok else "**no**")
        lines.append(f"| {r.metric} | {r.unit} | {r.vehicle_type} | {_fmt(r.key, r.generated)} | {ref_s} | {ok} |")
    return "\n".join(lines) + "\n"


def plot_calibration(cols: Mapping[str, np.ndarray], path: str | Path) -> Path:
    """Histograms per vehicle class (speed in turns / through, long. accel, lat. accel, yaw
    rate, jerk) with the pickup reference shaded; written as PNG to ``path``."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    accel, yaw, jerk, speed, vt, moving, turn, through = _row_classes(cols)
    panels: list[tuple[str, FloatArray, npt.NDArray[np.bool_], tuple[float, float], tuple[float, float]]] = [
        ("speed in turns [m/s]", speed, turn, (2.0, 5.7), (0, 12)),
        ("speed through [m/s]", speed, through, (7.0, 10.4), (0, 12)),
        ("longitudinal accel [m/s²]", accel, moving, (-0.9, 1.7), (-1.5, 2.0)),
        ("|lateral accel| in turns [m/s²]", np.abs(speed * yaw), turn, (0.9, 1.5), (0, 2.0)),
        ("|yaw rate| [rad/s]", np.abs(yaw), moving, (0.0, 0.46), (0, 0.6)),
        ("|jerk| [m/s³]", np.abs(jerk), moving, (0.4, 0.8), (0, 2.0)),
    ]
    fig, axes = plt.subplots(2, 3, figsize=(13, 7))
    classes = sorted(set(vt.tolist()))
    for ax, (title, x, mask, band, lim) in zip(axes.ravel(), panels, strict=True):
        ax.axvspan(*band, color="tab:green", alpha=0.15, label="pickup reference")
        for v in classes:
            sel = x[mask & (vt == v)]
            sel = sel[np.isfinite(sel)]
            if sel.size:
                ax.hist(sel, bins=60, range=lim, histtype="step", density=True, label=v)
        ax.set_title(title, fontsize=10)
        ax.set_xlim(*lim)
    axes[0, 0].legend(fontsize=8)
    fig.tight_layout()
    p = Path(path)
    p.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(p, dpi=100)
    plt.close(fig)
    return p
