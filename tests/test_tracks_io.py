"""Tracks file format: round trips (CSV, Parquet, lon/lat) and every reader error with its row."""

from __future__ import annotations

import csv
import math
from pathlib import Path

import numpy as np
import pytest

from model_export.world.tracks_io import TRACK_COLUMNS, read_tracks, write_tracks
from service.geometry import SiteProjection


def _table(n_per_track: int = 5) -> dict[str, np.ndarray]:
    """Two sites, three tracks, 10 Hz, with awkward floats and a NaN accel/yaw_rate."""
    rows = []
    for site, tid, vt, length, width in (("pit-a", 1, "pickup", 5.3, 1.95), ("pit-a", 2, "haul_truck", 13.4, 6.7),
                                        ("pit-b", 1, "dump_truck", 9.0, 4.0)):
        for k in range(n_per_track):
            rows.append((site, tid, 100.0 + 0.1 * k, 1.0 / 3.0 + k * 0.7 + tid, -2.5e-3 * k - 7.1, 0.1 * k - 3.0,
                         4.0 + 0.05 * k, 0.123456789, -0.0123, length, width, vt))
    cols = {c: np.array([r[i] for r in rows]) for i, c in enumerate(TRACK_COLUMNS)}
    cols["track_id"] = cols["track_id"].astype(np.int64)
    cols["accel"][3] = np.nan
    cols["yaw_rate"][7] = np.nan
    cols["task"] = np.array(["loaded"] * len(rows))
    return cols


def _assert_same(a: dict[str, np.ndarray], b: dict[str, np.ndarray]) -> None:
    for c in (*TRACK_COLUMNS, "task"):
        if a[c].dtype.kind == "f":
            np.testing.assert_array_equal(a[c], b[c], err_msg=c)  # exact (NaN == NaN here)
        else:
            assert a[c].tolist() == b[c].tolist(), c


@pytest.mark.parametrize("suffix", [".csv", ".parquet"])
def test_round_trip_exact(tmp_path: Path, suffix: str) -> None:
    cols = _table()
    p = write_tracks(cols, tmp_path / f"tracks{suffix}")
    back = read_tracks(p)
    _assert_same(cols, back)
    assert back["track_id"].dtype == np.int64


def test_rows_sorted_on_read(tmp_path: Path) -> None:
    cols = _table()
    perm = np.random.default_rng(0).permutation(len(cols["t"]))
    back = read_tracks(write_tracks({k: v[perm] for k, v in cols.items()}, tmp_path / "t.csv"))
    _assert_same(cols, back)


def test_lonlat_round_trip(tmp_path: Path) -> None:
    cols = _table()
    projs = {"pit-a": SiteProjection(117.21, 28.94), "pit-b": SiteProjection(-70.4, -24.2)}
    ll = {k: v for k, v in cols.items() if k not in ("x", "y")}
    lon = np.empty_like(cols["x"])
    lat = np.empty_like(cols["y"])
    for s, pr in projs.items():
        m = cols["site_id"] == s
        lon[m], lat[m] = pr.to_wgs84(cols["x"][m], cols["y"][m])
    ll["lon"], ll["lat"] = lon, lat
    back = read_tracks(write_tracks(ll, tmp_path / "ll.csv"), projections=projs)
    np.testing.assert_allclose(back["x"], cols["x"], atol=1e-6)
    np.testing.assert_allclose(back["y"], cols["y"], atol=1e-6)
    # heading in true-east convention: near the origin the grid convergence is tiny
    np.testing.assert_allclose(back["heading"], cols["heading"], atol=1e-4)
    with pytest.raises(ValueError, match=r"row 11: site_id 'pit-b' has lon/lat positions but no projection"):
        read_tracks(tmp_path / "ll.csv", projections={"pit-a": projs["pit-a"]})


def _write_csv(path: Path, cols: dict[str, np.ndarray], edit: dict[tuple[int, str], str] | None = None,
               drop: str | None = None) -> Path:
    """Write ``cols`` as CSV, replacing cell (0-based data row, column) text by ``edit``."""
    names = [c for c in cols if c != drop]
    with path.open("w", newline="") as fh:
        w = csv.writer(fh)
        w.writerow(names)
        for i in range(len(cols["t"])):
            row = []
            for c in names:
                v = cols[c][i]
                row.append(repr(float(v)) if isinstance(v, float | np.floating) else str(v))
                if edit and (i, c) in edit:
                    row[-1] = edit[(i, c)]
            w.writerow(row)
    return path


@pytest.mark.parametrize(
    ("edit", "pattern"),
    [
        ({(6, "x"): "nan"}, r"row 7: column 'x' = nan is not a finite number"),
        ({(6, "heading"): "inf"}, r"row 7: column 'heading' = inf is not a finite number"),
        ({(2, "speed"): "abc"}, r"row 3: column 'speed' = 'abc' is not a number"),
        ({(2, "y"): ""}, r"row 3: column 'y' is empty"),
        ({(4, "speed"): "-0.5"}, r"row 5: column 'speed' = -0.5 is outside \[0, 60\] m/s"),
        ({(4, "speed"): "61"}, r"row 5: column 'speed' = 61.0 is outside"),
        ({(9, "vehicle_type"): "bulldozer"}, r"row 10: column 'vehicle_type' = 'bulldozer' is unknown"),
        ({(12, "length"): "0"}, r"row 13: column 'length' = 0.0 must be > 0"),
        ({(13, "width"): "-4"}, r"row 14: column 'width' = -4.0 must be > 0"),
        ({(3, "t"): "100.2"}, r"row 4: t=100.2 is not after previous t=100.2 of track 1 \(row 3\)"),
        ({(3, "t"): "103.5", (4, "t"): "103.6"}, r"row 4: t=103.5 is 3.3 s after previous t=100.2 of track 1"),
    ],
)
def test_reader_errors_name_row_and_column(tmp_path: Path, edit: dict[tuple[int, str], str], pattern: str) -> None:
    p = _write_csv(tmp_path / "bad.csv", _table(), edit)
    with pytest.raises(ValueError, match=pattern) as exc:
        read_tracks(p)
    assert str(p) in str(exc.value)


def test_missing_column(tmp_path: Path) -> None:
    p = _write_csv(tmp_path / "m.csv", _table(), drop="heading")
    with pytest.raises(ValueError, match=r"missing column\(s\) \['heading'\]"):
        read_tracks(p)


def test_accel_and_yaw_rate_may_be_empty_or_absent(tmp_path: Path) -> None:
    cols = _table()
    p = _write_csv(tmp_path / "e.csv", cols, {(0, "accel"): "", (1, "yaw_rate"): ""})
    back = read_tracks(p)
    assert math.isnan(back["accel"][0]) and math.isnan(back["yaw_rate"][1])
    q = _write_csv(tmp_path / "a.csv", {k: v for k, v in cols.items() if k != "yaw_rate"})
    assert np.isnan(read_tracks(q)["yaw_rate"]).all()


def test_split_on_gap(tmp_path: Path) -> None:
    cols = _table(8)
    cols["t"][3:8] += 5.0  # gap of 5.1 s inside track (pit-a, 1)
    p = write_tracks(cols, tmp_path / "g.parquet")
    with pytest.raises(ValueError, match=r"row 4: .* more than max_gap_s=2"):
        read_tracks(p)
    back = read_tracks(p, split_on_gap=True)
    a = back["site_id"] == "pit-a"
    assert sorted(set(back["track_id"][a].tolist())) == [1, 2, 3]  # new id 3 above the largest
    assert (back["track_id"][a] == 1).sum() == 3 and (back["track_id"][a] == 3).sum() == 5
    assert read_tracks(p, max_gap_s=10.0)["t"].shape == (24,)
    # string ids get "<id>~<k>"
    cols["track_id"] = np.array([f"v{i}" for i in cols["track_id"]])
    back = read_tracks(write_tracks(cols, tmp_path / "s.csv"), split_on_gap=True)
    assert "v1~1" in set(back["track_id"].tolist())


def test_unknown_suffix(tmp_path: Path) -> None:
    with pytest.raises(ValueError, match="use .csv or .parquet"):
        write_tracks(_table(), tmp_path / "t.json")
