"""Reading and writing the tracks format (docs/design.md §Tracks format).

A tracks table is a dict of equal-length 1-D column arrays, one row per (track, time):

=============  =========  ===========================================================
column         dtype      meaning
=============  =========  ===========================================================
site_id        str        site the track belongs to (looks up the map / projection)
track_id       int | str  vehicle track id, unique within a site
t              float64    time, s (absolute or relative)
x, y           float64    site-frame position, m (+x east, +y north) — *or* ``lon``,
                          ``lat`` in WGS84 degrees, projected on read
heading        float64    rad, counter-clockwise from east
speed          float64    m/s, in [0, 60]
accel          float64    m/s², NaN allowed (derived later)
yaw_rate       float64    rad/s, NaN allowed (derived later)
length, width  float64    vehicle box, m, > 0
vehicle_type   str        one of :data:`VEHICLE_TYPES`
=============  =========  ===========================================================

Extra columns (e.g. the generator's ``task``) are written and read back unchanged.
Row numbers in error messages are 1-based data rows in file order (the CSV header is not a
row, so CSV row ``r`` is on line ``r + 1``).
"""

from __future__ import annotations

import csv
import math
from collections.abc import Mapping
from pathlib import Path

import numpy as np
import numpy.typing as npt

from model_export.data.samples import VEHICLE_TYPES as SAMPLE_VEHICLE_TYPES
from service.geometry import SiteProjection

Columns = dict[str, np.ndarray]

TRACK_COLUMNS: tuple[str, ...] = (
    "site_id",
    "track_id",
    "t",
    "x",
    "y",
    "heading",
    "speed",
    "accel",
    "yaw_rate",
    "length",
    "width",
    "vehicle_type",
)
VEHICLE_TYPES: frozenset[str] = frozenset(SAMPLE_VEHICLE_TYPES)  # one list, shared with the samples format
FLOAT_COLUMNS: tuple[str, ...] = ("t", "x", "y", "heading", "speed", "accel", "yaw_rate", "length", "width")
NULLABLE_COLUMNS: frozenset[str] = frozenset({"accel", "yaw_rate"})
MAX_SPEED_M_S = 60.0

_PARQUET_MISSING = (
    "pyarrow is required for Parquet tracks files ({path}); install pyarrow "
    "(pip install pyarrow) or use a .csv file instead"
)


def _format_kind(path: Path) -> str:
    suffix = path.suffix.lower()
    if suffix == ".csv":
        return "csv"
    if suffix in (".parquet", ".pq"):
        return "parquet"
    raise ValueError(f"{path}: unknown tracks file type {suffix!r}; use .csv or .parquet")


# --------------------------------------------------------------------------- writing


def write_tracks(columns: Mapping[str, npt.ArrayLike], path: str | Path) -> Path:
    """Write a tracks table to ``path`` (.csv or .parquet, chosen by suffix).

    ``columns`` maps column name → 1-D array (all of one length N). The contract columns of
    :data:`TRACK_COLUMNS` must be present (``lon``/``lat`` may replace ``x``/``y``); extra
    columns are written after them. Floats are written with ``repr`` in CSV, so a CSV round
    trip is exact. Returns the path written.
    """
    p = Path(path)
    kind = _format_kind(p)
    cols = {k: np.asarray(v) for k, v in columns.items()}
    required = [c for c in TRACK_COLUMNS if c not in ("x", "y")]
    required += ["x", "y"] if ("x" in cols or "lon" not in cols) else ["lon", "lat"]
    missing = [c for c in required if c not in cols]
    if missing:
        raise ValueError(f"{p}: cannot write tracks, missing column(s) {missing}")
    lengths = {k: v.shape for k, v in cols.items()}
    n = len(cols["t"])
    bad = {k: s for k, s in lengths.items() if s != (n,)}
    if bad:
        raise ValueError(f"{p}: every column must be 1-D of length {n}; got shapes {bad}")
    order = [c for c in TRACK_COLUMNS if c in cols]
    for c in ("lon", "lat"):
        if c in cols and c not in order:
            order.insert(order.index("heading"), c)
    order += [c for c in cols if c not in order]
    p.parent.mkdir(parents=True, exist_ok=True)
    if kind == "parquet":
        try:
            import pyarrow as pa
            import pyarrow.parquet as pq
        except ImportError as exc:  # pragma: no cover - pyarrow is installed in the dev env
            raise ImportError(_PARQUET_MISSING.format(path=p)) from exc
        arrays = []
        for c in order:
            v = cols[c]
            if v.dtype.kind in "US" or v.dtype == object:
                arrays.append(pa.array([str(s) for s in v.tolist()], type=pa.string()))
            else:
                arrays.append(pa.array(v))
        pq.write_table(pa.table(arrays, names=order), p)
        return p
    text_cols: list[list[str]] = []
    for c in order:
        v = cols[c]
        if v.dtype.kind == "f":
            text_cols.append(["" if math.isnan(f) else repr(f) for f in v.astype(np.float64).tolist()])
        else:
            text_cols.append([str(s) for s in v.tolist()])
    with p.open("w", newline="", encoding="utf-8") as fh:
        w = csv.writer(fh)
        w.writerow(order)
        w.writerows(zip(*text_cols, strict=True))
    return p


# --------------------------------------------------------------------------- reading


def _read_raw(p: Path, kind: str) -> dict[str, np.ndarray]:
    """Columns as read: numbers as float64/int64 where the file says so, the rest as str."""
    if kind == "parquet":
        try:
            import pyarrow.parquet as pq
        except ImportError as exc:  # pragma: no cover
            raise ImportError(_PARQUET_MISSING.format(path=p)) from exc
        table = pq.read_table(p)
        out: dict[str, np.ndarray] = {}
        for name in table.column_names:
            col = table.column(name)
            arr = col.to_numpy(zero_copy_only=False)
            if arr.dtype == object:
                arr = np.array(["" if s is None else str(s) for s in arr.tolist()], dtype=str)
            out[name] = arr
        return out
    with p.open(newline="", encoding="utf-8-sig") as fh:
        reader = csv.reader(fh)
        try:
            header = next(reader)
        except StopIteration:
            raise ValueError(f"{p}: empty file, expected a header row with {list(TRACK_COLUMNS)}") from None
        header = [h.strip() for h in header]
        rows = list(reader)
    for i, r in enumerate(rows, start=1):
        if len(r) != len(header):
            raise ValueError(f"{p}: row {i} (line {i + 1}) has {len(r)} fields, the header has {len(header)}")
    cols_txt = list(zip(*rows, strict=True)) if rows else [()] * len(header)
    return {h: np.array(c, dtype=str) for h, c in zip(header, cols_txt, strict=True)}


def _to_float(p: Path, name: str, raw: np.ndarray, nullable: bool) -> npt.NDArray[np.float64]:
    if raw.dtype.kind in "fiub":
        vals = raw.astype(np.float64)
    else:
        vals = np.empty(len(raw), dtype=np.float64)
        for i, s in enumerate(raw.tolist()):
            s = s.strip()
            if s == "" or (nullable and s.lower() in ("nan", "null", "none", "na")):
                if not nullable:
                    raise ValueError(f"{p}: row {i + 1}: column {name!r} is empty; a number is required")
                vals[i] = math.nan
                continue
            try:
                vals[i] = float(s)
            except ValueError:
                raise ValueError(f"{p}: row {i + 1}: column {name!r} = {s!r} is not a number") from None
    if nullable:
        bad = np.flatnonzero(np.isinf(vals))
    else:
        bad = np.flatnonzero(~np.isfinite(vals))
    if bad.size:
        i = int(bad[0])
        raise ValueError(f"{p}: row {i + 1}: column {name!r} = {vals[i].item()!r} is not a finite number")
    return vals


def _track_ids(raw: np.ndarray) -> np.ndarray:
    if raw.dtype.kind in "iu":
        return raw.astype(np.int64)
    if raw.dtype.kind == "f":
        if np.all(np.isfinite(raw)) and np.all(raw == np.round(raw)):
            return raw.astype(np.int64)
        return raw.astype(str)
    try:
        return np.array([int(s) for s in raw.tolist()], dtype=np.int64)
    except ValueError:
        return np.array([s.strip() for s in raw.tolist()], dtype=str)


def read_tracks(
    path: str | Path,
    *,
    projections: Mapping[str, SiteProjection] | None = None,
    max_gap_s: float = 2.0,
    split_on_gap: bool = False,
    vehicle_types: frozenset[str] = VEHICLE_TYPES,
) -> Columns:
    """Read and validate a tracks file (CSV or Parquet) into site-frame column arrays.

    Positions are ``x``/``y`` metres in the site frame, or ``lon``/``lat`` degrees projected
    with ``projections[site_id]`` (heading, radians CCW from true east, is turned by the grid
    convergence into the site frame). Rows come back sorted by (site_id, track_id, t); the
    returned dict holds every :data:`TRACK_COLUMNS` column (N,) plus any extra columns.

    Raises ``ValueError`` naming the file, the 1-based file row, the column and the value
    for: missing columns, unparseable / non-finite numbers (NaN is allowed only in ``accel``
    and ``yaw_rate``), a timestamp not after the previous one of its track, a gap above
    ``max_gap_s`` inside a track (unless ``split_on_gap``, which starts a new track there:
    integer ids get fresh ids above the largest, string ids get ``"<id>~<k>"``), a speed
    outside [0, 60] m/s, an unknown ``vehicle_type``, a non-positive ``length``/``width``, or
    a ``site_id`` without a projection when reading lon/lat.
    """
    p = Path(path)
    kind = _format_kind(p)
    raw = _read_raw(p, kind)
    has_xy = "x" in raw and "y" in raw
    has_ll = "lon" in raw and "lat" in raw
    required = [c for c in TRACK_COLUMNS if c not in ("x", "y", "accel", "yaw_rate")]
    missing = [c for c in required if c not in raw]
    if not has_xy and not has_ll:
        missing += ["x", "y"] if ("x" in raw or "y" in raw or not ("lon" in raw or "lat" in raw)) else ["lon", "lat"]
    if missing:
        raise ValueError(f"{p}: missing column(s) {sorted(set(missing))}; found {sorted(raw)}")
    n = len(raw["t"])
    out: Columns = {}
    out["site_id"] = np.array([str(s).strip() for s in raw["site_id"].tolist()], dtype=str)
    out["track_id"] = _track_ids(raw["track_id"])
    pos_cols = ("x", "y") if has_xy else ("lon", "lat")
    for c in ("t", *pos_cols, "heading", "speed", "accel", "yaw_rate", "length", "width"):
        if c in raw:
            out[c] = _to_float(p, c, raw[c], c in NULLABLE_COLUMNS)
        else:
            out[c] = np.full(n, np.nan)
    out["vehicle_type"] = np.array([str(s).strip() for s in raw["vehicle_type"].tolist()], dtype=str)

    # --- value checks (file order, so the row number is the file's)
    bad = np.flatnonzero((out["speed"] < 0.0) | (out["speed"] > MAX_SPEED_M_S))
    if bad.size:
        i = int(bad[0])
        raise ValueError(
            f"{p}: row {i + 1}: column 'speed' = {out['speed'][i].item()!r} is outside [0, {MAX_SPEED_M_S:g}] m/s"
        )
    for c in ("length", "width"):
        bad = np.flatnonzero(out[c] <= 0.0)
        if bad.size:
            i = int(bad[0])
            raise ValueError(f"{p}: row {i + 1}: column {c!r} = {out[c][i].item()!r} must be > 0 m")
    known = np.isin(out["vehicle_type"], sorted(vehicle_types))
    if not known.all():
        i = int(np.flatnonzero(~known)[0])
        raise ValueError(
            f"{p}: row {i + 1}: column 'vehicle_type' = {out['vehicle_type'][i].item()!r} is unknown; "
            f"expected one of {sorted(vehicle_types)}"
        )
    if has_ll and not has_xy:
        _project(p, out, projections)

    for c in raw:
        if c not in out and c not in ("lon", "lat"):
            out[c] = raw[c]

    # --- sort by (site_id, track_id, t), stable, remembering file rows
    tid_key = out["track_id"] if out["track_id"].dtype.kind == "i" else out["track_id"].astype(str)
    order = np.lexsort((out["t"], tid_key, out["site_id"]))
    cols = {k: v[order] for k, v in out.items()}
    file_row = order + 1
    _check_times(p, cols, file_row, max_gap_s, split_on_gap)
    if split_on_gap:  # fresh ids may sort elsewhere
        tid_key = cols["track_id"] if cols["track_id"].dtype.kind == "i" else cols["track_id"].astype(str)
        order = np.lexsort((cols["t"], tid_key, cols["site_id"]))
        cols = {k: v[order] for k, v in cols.items()}
    return cols


def _project(p: Path, out: Columns, projections: Mapping[str, SiteProjection] | None) -> None:
    """Replace lon/lat (degrees) by site-frame x/y (m) in place; rotate heading by grid convergence."""
    lon, lat = out.pop("lon"), out.pop("lat")
    bad = np.flatnonzero((np.abs(lon) > 180.0) | (np.abs(lat) > 90.0))
    if bad.size:
        i = int(bad[0])
        raise ValueError(f"{p}: row {i + 1}: lon/lat = ({lon[i].item()!r}, {lat[i].item()!r}) is outside the WGS84 range")
    x = np.empty_like(lon)
    y = np.empty_like(lat)
    for site in np.unique(out["site_id"]).tolist():
        rows = np.flatnonzero(out["site_id"] == site)
        proj = None if projections is None else projections.get(site)
        if proj is None:
            raise ValueError(
                f"{p}: row {int(rows[0]) + 1}: site_id {site!r} has lon/lat positions but no projection "
                f"(known sites: {sorted(projections or {})})"
            )
        x[rows], y[rows] = proj.to_site(lon[rows], lat[rows])
        x1, y1 = proj.to_site(lon[rows] + 1e-5, lat[rows])
        out["heading"][rows] = out["heading"][rows] + np.arctan2(y1 - y[rows], x1 - x[rows])
    out["heading"] = np.arctan2(np.sin(out["heading"]), np.cos(out["heading"]))
    out["x"], out["y"] = x, y


def _check_times(p: Path, cols: Columns, file_row: np.ndarray, max_gap_s: float, split_on_gap: bool) -> None:
    """Per-track strictly increasing t and no gap over ``max_gap_s`` (or split there), in place."""
    n = len(cols["t"])
    if n < 2:
        return
    tid = cols["track_id"]
    same = (cols["site_id"][1:] == cols["site_id"][:-1]) & (tid[1:] == tid[:-1])
    dt = np.diff(cols["t"])
    dup = np.flatnonzero(same & (dt <= 0.0))
    if dup.size:
        j = int(dup[0]) + 1
        raise ValueError(
            f"{p}: row {file_row[j]}: t={cols['t'][j].item()!r} is not after previous t={cols['t'][j - 1].item()!r} "
            f"of track {tid[j]} (row {file_row[j - 1]})"
        )
    gap = np.flatnonzero(same & (dt > max_gap_s))
    if not gap.size:
        return
    if not split_on_gap:
        j = int(gap[0]) + 1
        raise ValueError(
            f"{p}: row {file_row[j]}: t={cols['t'][j].item()!r} is {dt[j - 1]:.3g} s after previous "
            f"t={cols['t'][j - 1].item()!r} of track {tid[j]}, more than max_gap_s={max_gap_s:g} "
            "(pass split_on_gap=True to split the track there)"
        )
    # segment number within each (site, track): cumulative count of gaps since the track began
    starts = np.concatenate([[True], ~same])
    is_gap = np.concatenate([[False], same & (dt > max_gap_s)])
    seg = np.cumsum(is_gap) - np.maximum.accumulate(np.where(starts, np.cumsum(is_gap), 0))
    new = tid.copy()
    rows = np.flatnonzero(seg > 0)
    if tid.dtype.kind == "i":
        for site in np.unique(cols["site_id"][rows]).tolist():
            in_site = cols["site_id"] == site
            next_id = int(tid[in_site].max()) + 1
            keys = sorted({(int(tid[r]), int(seg[r])) for r in rows if cols["site_id"][r] == site})
            fresh = {k: next_id + i for i, k in enumerate(keys)}
            for r in rows:
                if cols["site_id"][r] == site:
                    new[r] = fresh[(int(tid[r]), int(seg[r]))]
    else:
        new = new.astype(object)
        for r in rows:
            new[r] = f"{tid[r]}~{int(seg[r])}"
        new = new.astype(str)
    cols["track_id"] = new
