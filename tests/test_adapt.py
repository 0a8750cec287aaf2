"""``python -m model_export.adapt``: the by-time holdout of each vehicle-day, the export gate, and adaptation of a small
generated mine (maps only, and from its logs) that must beat the base on the mine's own held-out data."""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

import numpy as np
import pytest

import model_export.adapt as adapt_mod
from model_export.adapt import SIM_TRACK_BASE, gate, main
from model_export.data.dataset import (
    DAY_S,
    FEED_EXTRA_S,
    ExtractConfig,
    extract_samples,
    split_by_time,
    vehicle_days,
)
from model_export.data.feeds import FeedMix
from model_export.data.samples import SPLITS

DAY0 = 20437 * DAY_S  # 2025-12-15 00:00 UTC


def _track(track_id: int, t0: float, duration_s: float, dt: float = 0.1, gap: tuple[float, float] | None = None
           ) -> dict[str, np.ndarray]:
    """A pickup driving east at 5 m/s from ``t0`` for ``duration_s`` (absolute epoch times), optionally with no
    states logged in ``gap`` (start, end)."""
    t = t0 + np.arange(0.0, duration_s, dt)
    if gap is not None:
        t = t[(t < gap[0]) | (t >= gap[1])]
    n = len(t)
    return {"site_id": np.full(n, "s"), "track_id": np.full(n, track_id, np.int64), "t": t, "x": 5.0 * (t - t0),
            "y": np.zeros(n), "heading": np.zeros(n), "speed": np.full(n, 5.0), "accel": np.zeros(n),
            "yaw_rate": np.zeros(n), "length": np.full(n, 5.0), "width": np.full(n, 2.0),
            "vehicle_type": np.full(n, "pickup")}


def _cat(parts: list[dict[str, np.ndarray]]) -> dict[str, np.ndarray]:
    return {k: np.concatenate([p[k] for p in parts]) for k in parts[0]}


def test_holdout_is_the_last_fifth_of_each_vehicle_day_and_no_window_straddles_a_cut() -> None:
    cols = _cat([
        _track(1, DAY0 + 10 * 3600.0, 600.0),                              # one vehicle-day
        _track(2, DAY0 + DAY_S - 300.0, 600.0),                            # across midnight: two vehicle-days
        _track(3, DAY0 + 12 * 3600.0, 900.0, gap=(DAY0 + 12 * 3600.0 + 300.0, DAY0 + 12 * 3600.0 + 330.0)),
    ])
    cfg = ExtractConfig(feeds=FeedMix(share=0.3), feed_seed=1)
    raw = extract_samples(cols, cfg)
    parts, summary = split_by_time(raw, cols, cfg, (0.7, 0.8))
    days = vehicle_days(cols)
    assert summary["vehicle_days"] == len(days) == 4
    assert summary["dropped_at_cuts"] > 0

    a = raw.arrays
    hist = (cfg.history_steps - 1) * cfg.step_s
    first = a["t"] - hist - np.where(a["degraded"], FEED_EXTRA_S, 0.0)
    last = a["t"] + cfg.horizon_steps * cfg.step_s
    split_of = np.full(len(raw), -1)
    for k, split in enumerate(SPLITS):
        split_of[parts[split]] = k
    dt = 0.1  # one logging period: the states a window reads lie within it of the window's ends
    per_day_test: dict[tuple[str, int, int], int] = {}
    for i in range(len(raw)):
        tid = int(a["track_id"][i])
        track_t = cols["t"][cols["track_id"] == tid]
        lo = max(first[i], float(track_t[0]))  # a history never reaches before the track's first state
        d0, d1 = int(np.floor(lo / DAY_S)), int(np.floor(last[i] / DAY_S))
        if split_of[i] < 0:  # dropped: its window crosses a cut or a midnight
            if d0 == d1:
                t0, t1 = days[("s", tid, d0)]
                cuts = [t0 + f * (t1 - t0) for f in (0.7, 0.8)]
                assert any(lo - dt <= c <= last[i] + dt for c in cuts), (tid, a["t"][i])
            continue
        assert d0 == d1, "a kept window lies within one UTC day"
        t0, t1 = days[("s", tid, d0)]
        bounds = [t0, t0 + 0.7 * (t1 - t0), t0 + 0.8 * (t1 - t0), t1]
        k = split_of[i]
        assert bounds[k] - dt <= lo and last[i] <= bounds[k + 1] + dt, (SPLITS[k], tid, a["t"][i])
        if SPLITS[k] == "test":
            per_day_test[("s", tid, d0)] = per_day_test.get(("s", tid, d0), 0) + 1
    assert set(per_day_test) == set(days), "every vehicle-day has held-out samples"
    # track 1: 600 s at a sample per second; its last 120 s hold the held-out windows (less history and future)
    assert 100 <= per_day_test[("s", 1, int(DAY0 // DAY_S))] <= 120


def test_holdout_rejects_bad_fractions() -> None:
    cols = _track(1, DAY0, 120.0)
    cfg = ExtractConfig()
    raw = extract_samples(cols, cfg)
    for bad in ((0.8, 0.7), (0.0, 0.8), (0.7,), (0.7, 1.0)):
        with pytest.raises(ValueError, match="fractions"):
            split_by_time(raw, cols, cfg, bad)


def test_gate_exports_only_a_model_that_beats_the_base_unless_forced() -> None:
    base = {"minADE": 0.80, "minFDE": 1.50}
    better = gate(base, {"minADE": 0.60, "minFDE": 1.10})
    assert better.beats_base and better.export and not better.forced
    for worse in ({"minADE": 0.80, "minFDE": 1.40},   # minADE not lower
                  {"minADE": 0.90, "minFDE": 1.40},   # minADE higher
                  {"minADE": 0.70, "minFDE": 1.60}):  # minFDE higher
        refused = gate(base, worse)
        assert not refused.beats_base and not refused.export and "not exported" in refused.reason
        forced = gate(base, worse, force=True)
        assert forced.export and forced.forced and not forced.beats_base and "--force" in forced.reason


def test_fine_tuning_starts_from_the_checkpoint_and_keeps_its_config() -> None:
    import torch

    from model_export.data.samples import SampleSet
    from model_export.training.network import load_checkpoint
    from model_export.training.train import TrainConfig, _inherit_drive_side, _init_model
    from service.raster import get_preset

    def samples(preset: str) -> SampleSet:
        spec = get_preset(preset)
        arrays = {"future": np.zeros((4, 12, 2), np.float32), "state": np.zeros((4, 3), np.float32)}
        return SampleSet("train", spec, {"step_s": 0.5}, arrays, np.zeros((4, spec.size_px, spec.size_px, 3), np.uint8))

    cfg = TrainConfig(data="d", out="o", init_from="models/default.pt", drive_side="right")
    base, base_cfg, _ = load_checkpoint("models/default.pt")
    own = str(base_cfg.raster_preset)
    model, mcfg = _init_model(cfg, samples(own))
    assert mcfg == base_cfg  # normalisation, temperature, drive side: the base's, not the new data's
    assert all(torch.equal(a, b) for a, b in zip(model.state_dict().values(), base.state_dict().values()))
    with pytest.raises(ValueError, match="raster preset"):
        _init_model(cfg, samples("cpu96"))
    # the same drawing centred on the other anchor: a fine-tune may re-centre the model
    other = {"cpu96v2": "cpu96v3", "cpu96v3": "cpu96v2", "cpu96v4": "cpu96v3", "cpu96v5": "cpu96v4", "cpu96v6": "cpu96v5",
             "cpu96v7": "cpu96v6"}[own]
    assert _init_model(cfg, samples(other))[1].raster_preset == other
    with pytest.raises(ValueError, match="modes"):
        _init_model(TrainConfig(data="d", out="o", init_from="models/default.pt", drive_side="right", modes=3),
                    samples(own))
    with pytest.raises(ValueError, match="drive side"):
        _init_model(TrainConfig(data="d", out="o", init_from="models/default.pt", drive_side="left"), samples(own))
    unsided = TrainConfig(data="d", out="o", init_from="models/default.pt")  # no --drive-side: the base's is kept
    _inherit_drive_side(unsided)
    assert unsided.drive_side == base_cfg.drive_side == "right"
    _init_model(unsided, samples(own))


def test_cli_refuses_bad_arguments(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    maps = tmp_path / "maps"
    maps.mkdir()
    assert main(["--maps", str(maps), "--out", str(tmp_path / "m.onnx"), "--sim-share", "0.5"]) == 2
    assert "--sim-share needs --tracks" in capsys.readouterr().err
    assert main(["--maps", str(maps), "--out", str(tmp_path / "m.bin")]) == 2
    assert "must end in .onnx" in capsys.readouterr().err
    assert main(["--maps", str(maps), "--out", "models/default.onnx"]) == 2
    assert "would overwrite the base" in capsys.readouterr().err
    assert not (tmp_path / "m.onnx").exists()


# ----------------------------------------------------------------------------------------- a small generated mine


@pytest.fixture(scope="module")
def mine_maps(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """One small generated site (900 m × 750 m) the base model never saw, in the map contract."""
    from model_export.generate import site_ids
    from model_export.world.export import write_site_geojson
    from model_export.world.generator import generate_site

    maps = tmp_path_factory.mktemp("mine") / "maps"
    maps.mkdir()
    sid, seed = site_ids(1, 7)[0]
    write_site_geojson(generate_site(sid, seed, size_m=(900.0, 750.0)), maps / f"{sid}.geojson")
    return maps


def _report(folder: Path) -> dict[str, Any]:
    doc: dict[str, Any] = json.loads((folder / "report.json").read_text())
    assert (folder / "report.md").read_text().startswith("# Adaptation")
    return doc


@pytest.mark.slow
def test_adapt_on_maps_improves_the_mines_held_out_min_ade(mine_maps: Path, tmp_path: Path) -> None:
    from model_export.training.network import load_checkpoint
    from service.model import load_model

    out, report = tmp_path / "models" / "mine.onnx", tmp_path / "report"
    rc = main(["--maps", str(mine_maps), "--out", str(out), "--sim-duration-s", "1200", "--sim-vehicles", "16",
               "--epochs", "4", "--budget-min", "5", "--report-dir", str(report), "--no-progress"])
    assert rc == 0
    doc = _report(report)
    rows = {r["method"]: r for r in doc["evaluation"]["rows"]}
    assert set(rows) == {"ekf", "constant_velocity", "ctrv", "base", "adapted"}
    assert rows["adapted"]["minADE"] < rows["base"]["minADE"]
    assert doc["gate"]["beats_base"] and doc["export"]["path"] == str(out)
    assert doc["data"]["samples"]["test"] >= 300 and doc["mode"] == "maps only"
    assert doc["within_budget"]

    lm = load_model(out)  # the service's loader accepts it
    ev = lm.metadata.evaluation
    assert [r["method"] for r in ev["mine"]["rows"]] == ["ekf", "constant_velocity", "ctrv", "adapted"]
    assert ev["mine"]["rows"][-1]["minADE"] == pytest.approx(rows["adapted"]["minADE"])
    assert ev["adaptation"]["base"]["mine"]["minADE"] == pytest.approx(rows["base"]["minADE"])
    assert ev["adaptation"]["beats_base"] and not ev["adaptation"]["forced"]
    assert lm.metadata.drive_side == "right"

    _, base_cfg, _ = load_checkpoint("models/default.pt")
    _, cfg, extra = load_checkpoint(out.with_suffix(".pt"))  # the checkpoint beside it: the next adaptation's base
    assert extra["onnx_sha256"] == lm.sha256
    for k in ("state_mean", "state_std", "target_scale_m", "modes", "raster_preset", "drive_side"):
        assert getattr(cfg, k) == getattr(base_cfg, k), k  # the base's normalisation and config are kept


@pytest.mark.slow
def test_adapt_on_logs_gate_refuses_without_writing_then_force_exports(
        mine_maps: Path, tmp_path: Path, monkeypatch: pytest.MonkeyPatch, capsys: pytest.CaptureFixture[str]) -> None:
    """Logs (CSV, lon/lat, string vehicle ids) mixed with simulation; a gate that the model cannot pass."""
    from model_export.data.realgeom import simulate_maps
    from model_export.world.tracks_io import write_tracks
    from service.maps import load_maps_dir
    from service.model import load_model

    sites = load_maps_dir(mine_maps)
    cols, _ = simulate_maps(sites, duration_s=400.0, n_vehicles=8, seed=5, progress=False)
    proj = next(iter(sites.values())).projection
    lon, lat = proj.to_wgs84(cols.pop("x"), cols.pop("y"))
    logs = {**cols, "lon": lon, "lat": lat, "t": DAY0 + 8 * 3600.0 + cols["t"],
            "track_id": np.array([f"truck-{k}" for k in cols["track_id"]])}
    tracks = write_tracks({k: logs[k] for k in ("site_id", "track_id", "t", "lon", "lat", "heading", "speed", "accel",
                                                 "yaw_rate", "length", "width", "vehicle_type")}, tmp_path / "logs.csv")
    real_gate = gate
    monkeypatch.setattr(adapt_mod, "gate", lambda b, a, force=False: real_gate({"minADE": 1e-6, "minFDE": 1e-6}, a, force))
    out, work = tmp_path / "models" / "mine.onnx", tmp_path / "work"
    args = ["--maps", str(mine_maps), "--tracks", str(tracks), "--out", str(out), "--sim-share", "0.3",
            "--sim-duration-s", "150", "--sim-vehicles", "4", "--epochs", "1", "--budget-min", "5", "--no-progress",
            "--work", str(work)]

    assert main([*args, "--report-dir", str(tmp_path / "refused")]) == 3
    assert "not exported" in capsys.readouterr().err
    assert not out.exists() and not out.with_suffix(".pt").exists()
    doc = _report(tmp_path / "refused")
    assert doc["exit_status"] == 3 and doc["export"] is None and not doc["gate"]["export"]
    assert doc["mode"] == "logs + simulation" and doc["data"]["sources"]["logs"]["tracks"] == len(np.unique(logs["track_id"]))
    assert doc["data"]["sources"]["simulation"]["used_for_training"] > 0
    (samples,) = (work / "samples").iterdir()  # one preset: the base model's
    assert samples.name == doc["base"]["raster_preset"]
    with np.load(samples / "test.npz") as z:
        assert len(z["track_id"]) and z["track_id"].max() < SIM_TRACK_BASE  # held out: the logs only
    with np.load(samples / "train.npz") as z:
        assert (z["track_id"] >= SIM_TRACK_BASE).any() and (z["track_id"] < SIM_TRACK_BASE).any()

    assert main([*args, "--force", "--report-dir", str(tmp_path / "forced")]) == 0
    doc = _report(tmp_path / "forced")
    assert doc["gate"]["forced"] and doc["export"]["forced"]
    assert "--force" in (tmp_path / "forced" / "report.md").read_text()
    lm = load_model(out)
    assert lm.metadata.evaluation["adaptation"]["forced"] is True
    assert out.with_suffix(".pt").is_file()
