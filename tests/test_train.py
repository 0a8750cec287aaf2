"""Training loop: one short epoch on a tiny fake samples folder, checkpoint, resume, log."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
import torch

from model_export.data.samples import SampleSet
from model_export.training.network import load_checkpoint
from model_export.training.train import TrainConfig, batch_indices, lr_at, main, normalisation_stats, train
from service.raster import RasterSpec

pytestmark = pytest.mark.slow  # trains networks

torch.set_num_threads(1)
S, H, K = 32, 12, 6


def write_fake_samples(folder: Path, sizes: dict[str, int], seed: int = 0) -> Path:
    """A samples folder in the :mod:`model_export.data.samples` format with 32 px rasters."""
    rng = np.random.default_rng(seed)
    spec = RasterSpec(name="test32", size_px=S, pixel_size_m=2.0, agent_px=(S / 2, S / 4),
                      history_steps=K, history_step_s=0.5, fade_delta=0.1)
    folder.mkdir(parents=True, exist_ok=True)
    for split, n in sizes.items():
        speed = rng.uniform(2.0, 12.0, n)
        yaw = rng.uniform(-0.1, 0.1, n)
        t = 0.5 * np.arange(1, H + 1)
        s = speed[:, None] * t
        fut = np.stack([s * np.cos(yaw[:, None] * t / 2), s * np.sin(yaw[:, None] * t / 2)], -1)
        hist = np.full((n, K, 7), np.nan, np.float32)
        hist[:, :, 0] = -0.5 * np.arange(K - 1, -1, -1)
        hist[:, :, 1] = speed[:, None] * hist[:, :, 0]
        hist[:, :, 2] = 0.0
        hist[:, :, 3] = 0.0
        hist[:, :, 4] = speed[:, None]
        hist[:, :, 5] = 0.0
        hist[:, :, 6] = yaw[:, None]
        arrays: dict[str, np.ndarray] = {
            "state": np.stack([speed, np.zeros(n), yaw], 1).astype(np.float32),
            "history": hist,
            "history_len": np.full(n, K, np.int16),
            "pose": np.zeros((n, 3)),
            "future": fut.astype(np.float32),
            "future_site": fut.astype(np.float64),
            "site": np.zeros(n, np.int16),
            "track_id": np.arange(n, dtype=np.int32),
            "t": np.arange(n, dtype=np.float64),
            "vehicle": np.zeros(n, np.int8),
            "length_m": np.full(n, 5.0, np.float32),
            "width_m": np.full(n, 2.0, np.float32),
            "manoeuvre": np.zeros(n, np.int8),
        }
        np.savez(folder / f"{split}.npz", **arrays)  # type: ignore[arg-type]
        rasters = rng.integers(0, 256, size=(n, S, S, 3), dtype=np.uint8)
        rasters.tofile(folder / f"{split}_raster.u8")
    meta = {"raster_spec": spec.model_dump(), "horizon_steps": H, "step_s": 0.5,
            "splits": sizes, "sites": {}, "vehicle_types": [], "manoeuvres": [], "dataset_hash": "fake"}
    (folder / "meta.json").write_text(json.dumps(meta))
    return folder


@pytest.fixture()
def data(tmp_path: Path) -> Path:
    return write_fake_samples(tmp_path / "samples" / "test32", {"train": 48, "val": 16, "test": 8})


def small_cfg(data: Path, out: Path, **kw: object) -> TrainConfig:
    base: dict[str, object] = dict(data=str(data), out=str(out), modes=2, width_mult=0.25, hidden=32,
                                   batch=16, epochs=1, budget_min=None, threads=1, progress=False)
    base.update(kw)
    return TrainConfig(**base)  # type: ignore[arg-type]


def read_log(out: Path) -> list[dict]:
    return [json.loads(line) for line in (out / "log.jsonl").read_text().splitlines()]


def test_one_epoch_checkpoint_and_resume(data: Path, tmp_path: Path) -> None:
    out = tmp_path / "run"
    summary = train(small_cfg(data, out))
    assert summary["epochs"] == 1 and summary["steps"] == 3
    assert (out / "last.pt").is_file() and (out / "best.pt").is_file()
    model, mcfg, extra = load_checkpoint(out / "last.pt")
    assert mcfg.modes == 2 and mcfg.raster_size_px == S and mcfg.raster_preset == "test32"
    assert extra["epoch"] == 1 and extra["step"] == 3 and "optimizer" in extra
    assert extra["raster_spec"]["size_px"] == S and extra["data_hash"] == "fake"
    assert set(extra["val"]) >= {"min_ade", "min_fde", "miss_rate"}
    # normalisation comes from the training split
    mean, std, scale = normalisation_stats(SampleSet.load(data, "train"))
    assert mcfg.state_mean == pytest.approx(mean) and mcfg.target_scale_m == pytest.approx(scale)
    log = read_log(out)
    assert [r["event"] for r in log] == ["start", "epoch", "end"]
    assert np.isfinite(log[1]["train_loss"]) and np.isfinite(log[1]["val_min_ade"])

    # resume for one more epoch
    summary2 = train(small_cfg(data, out, epochs=2), resume=True)
    assert summary2["epochs"] == 2 and summary2["steps"] == 6
    _, _, extra2 = load_checkpoint(out / "last.pt")
    assert extra2["epoch"] == 2 and extra2["elapsed_s"] > extra["elapsed_s"]
    assert [r["event"] for r in read_log(out)][3:] == ["resume", "epoch", "end"]
    with pytest.raises(ValueError, match="--resume"):
        train(small_cfg(data, out))  # refuses to overwrite a run silently
    with pytest.raises(ValueError, match="differs"):
        train(small_cfg(data, out, epochs=3, modes=3), resume=True)


def test_deterministic_with_seed(data: Path, tmp_path: Path) -> None:
    a = train(small_cfg(data, tmp_path / "a"))
    b = train(small_cfg(data, tmp_path / "b"))
    assert a["best_val"]["min_ade"] == pytest.approx(b["best_val"]["min_ade"], rel=1e-5)


def test_budget_stops_mid_epoch_with_final_validation(data: Path, tmp_path: Path) -> None:
    out = tmp_path / "budget"
    summary = train(small_cfg(data, out, epochs=None, budget_min=1e-6))
    assert summary["stop_reason"] == "budget" and summary["steps"] == 1
    rec = [r for r in read_log(out) if r["event"] == "epoch"]
    assert len(rec) == 1 and rec[0]["partial"] is True and "val_min_ade" in rec[0]
    assert (out / "best.pt").is_file()


def test_extra_train_appends_another_folders_train_split(data: Path, tmp_path: Path) -> None:
    extra = write_fake_samples(tmp_path / "extra" / "test32", {"train": 32}, seed=1)
    out = tmp_path / "mix"
    summary = train(small_cfg(data, out, extra_train=[str(extra)]))
    assert summary["steps"] == (48 + 32) // 16  # both training splits, one epoch
    start = read_log(out)[0]
    assert start["n_train"] == 80 and start["n_val"] == 16  # validation stays --data's
    assert start["data_hash"] not in (None, "fake")  # the mix is recorded as a mix
    _, _, ckpt = load_checkpoint(out / "last.pt")
    assert ckpt["train_config"]["extra_train"] == [str(extra)]
    with pytest.raises(ValueError, match="extra_train"):
        train(small_cfg(data, out, epochs=2), resume=True)  # resuming on other data is refused


def test_cli(data: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    out = tmp_path / "cli"
    rc = main(["--data", str(data), "--out", str(out), "--modes", "1", "--width", "0.25", "--hidden", "16",
               "--batch", "24", "--epochs", "1", "--budget-min", "0", "--threads", "1", "--no-progress"])
    assert rc == 0
    assert json.loads(capsys.readouterr().out.strip().splitlines()[-1])["epochs"] == 1
    assert main(["--data", str(tmp_path / "nope"), "--out", str(out), "--epochs", "1"]) == 2


def test_schedule_and_batches() -> None:
    cfg = TrainConfig(lr=1e-3, warmup_frac=0.1, final_lr_frac=0.0, epochs=1)
    assert lr_at(0.05, cfg) == pytest.approx(5e-4)
    assert lr_at(0.1, cfg) == pytest.approx(1e-3)
    assert lr_at(1.0, cfg) == pytest.approx(0.0, abs=1e-12)
    assert lr_at(0.3, TrainConfig(lr=1e-4, schedule="constant", epochs=1)) == 1e-4
    idx = list(batch_indices(10, 4, np.random.default_rng(0)))
    assert [len(i) for i in idx] == [4, 4]  # short tail dropped
    assert all(np.all(np.diff(i) > 0) for i in idx)  # sorted for sequential memmap reads
    assert len(np.unique(np.concatenate(idx))) == 8
    with pytest.raises(ValueError, match="epochs or budget_min"):
        TrainConfig(epochs=None, budget_min=None)


@pytest.mark.slow
def test_torchrun_two_cpu_processes_end_with_identical_weights(tmp_path: Path) -> None:
    """DistributedDataParallel over gloo: 2 CPU ranks train a few steps; rank 0 logs that their weights agree."""
    import subprocess
    import sys

    data = write_fake_samples(tmp_path / "samples" / "test32", {"train": 64, "val": 16, "test": 8})
    out = tmp_path / "ddp"
    cmd = [sys.executable, "-m", "torch.distributed.run", "--standalone", "--nproc_per_node", "2", "-m", "model_export.training.train",
           "--data", str(data), "--out", str(out), "--modes", "2", "--width", "0.25", "--hidden", "32", "--batch", "16",
           "--epochs", "2", "--threads", "1", "--no-progress"]
    proc = subprocess.run(cmd, capture_output=True, text=True, timeout=300)
    assert proc.returncode == 0, proc.stderr[-3000:]
    log = read_log(out)
    start, end = log[0], log[-1]
    assert start["ranks"] == 2 and end["event"] == "end" and end["ranks_identical"] is True
    assert end["steps"] == 2 * 4  # 64 samples / global batch 16, two epochs: each rank took 8 half-batches
    model, _, _ = load_checkpoint(out / "last.pt")
    from model_export.training.distributed import weights_digest

    assert weights_digest(model) == end["weights_sha256"]  # rank 0's checkpoint holds the agreed weights


def test_fit_temperature_recovers_a_known_temperature() -> None:
    from model_export.training.calibrate import fit_temperature

    rng = np.random.default_rng(0)
    z = rng.normal(0.0, 2.0, size=(20000, 5))
    p = np.exp(z / 1.6)
    p /= p.sum(1, keepdims=True)
    best = (rng.random(len(z))[:, None] > np.cumsum(p, 1)).sum(1)  # labels drawn from softmax(z / 1.6)
    t, nll1, nll_t = fit_temperature(z, best)
    assert t == pytest.approx(1.6, rel=0.05) and nll_t < nll1


def test_calibrate_on_a_validation_mix(data: Path, tmp_path: Path) -> None:
    from model_export.training.calibrate import calibrate
    from model_export.training.calibrate import main as calibrate_main

    out = tmp_path / "run"
    train(small_cfg(data, out))
    extra = write_fake_samples(tmp_path / "extra" / "test32", {"val": 24}, seed=2)
    res = calibrate(out / "best.pt", data, tmp_path / "cal.pt", extra_val=[extra])
    assert res["samples"] == 16 + 24 and res["sources"] == [str(data), str(extra)]
    _, mcfg, ckpt = load_checkpoint(tmp_path / "cal.pt")
    assert mcfg.logit_temperature == pytest.approx(res["temperature"]) and ckpt["calibration"]["samples"] == 40
    assert calibrate(out / "best.pt", data, tmp_path / "cal1.pt")["samples"] == 16
    # a cap on the samples would silently drop the extra source: refused, with a clear message
    assert calibrate_main(["--checkpoint", str(out / "best.pt"), "--data", str(data), "--out", str(tmp_path / "c.pt"),
                           "--extra-val", str(extra), "--max-samples", "8"]) == 2


def test_average_of_two_runs_is_their_weighted_mean(data: Path, tmp_path: Path,
                                                     capsys: pytest.CaptureFixture[str]) -> None:
    from model_export.training.average import main as average_main

    train(small_cfg(data, tmp_path / "a", seed=1))
    train(small_cfg(data, tmp_path / "b", seed=2))
    out = tmp_path / "soup" / "best.pt"
    assert average_main([f"{tmp_path / 'a' / 'best.pt'}:1", f"{tmp_path / 'b' / 'best.pt'}:3", "--out", str(out)]) == 0
    a = torch.load(tmp_path / "a" / "best.pt", weights_only=True)["model_state"]
    b = torch.load(tmp_path / "b" / "best.pt", weights_only=True)["model_state"]
    model, _, extra = load_checkpoint(out)  # a checkpoint like any other
    soup = model.state_dict()
    floats = [k for k in b if b[k].is_floating_point()]
    assert any(not torch.equal(a[k], b[k]) for k in floats)
    for k in b:
        want = (0.25 * a[k].double() + 0.75 * b[k].double()).to(b[k].dtype) if k in floats else b[k]
        assert torch.allclose(soup[k], want, rtol=0, atol=1e-7), k
    assert "optimizer" not in extra and [p["weight"] for p in extra["averaged_from"]] == [1.0, 3.0]

    train(small_cfg(data, tmp_path / "c", modes=3))
    capsys.readouterr()
    assert average_main([f"{tmp_path / 'a' / 'best.pt'}:1", f"{tmp_path / 'c' / 'best.pt'}:1", "--out", str(out)]) == 2
    assert "model_config" in capsys.readouterr().err
    assert average_main([f"{tmp_path / 'a' / 'best.pt'}:0", f"{tmp_path / 'b' / 'best.pt'}:1", "--out", str(out)]) == 2


def test_average_across_an_anchor_recentring(data: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    """A fine-tune that re-centred a model (same drawing, another ``RasterSpec.anchor``) averages with its start; the
    soup is served the last checkpoint's way. Another drawing is refused."""
    from model_export.training.average import main as average_main
    from service.raster import get_preset

    train(small_cfg(data, tmp_path / "a", seed=1))
    train(small_cfg(data, tmp_path / "b", seed=2))

    def as_preset(run: str, preset: str) -> Path:
        ck = torch.load(tmp_path / run / "best.pt", weights_only=False)
        ck["model_config"]["raster_preset"] = preset
        ck["raster_spec"] = get_preset(preset).model_dump(mode="json")
        path = tmp_path / f"{run}-{preset}.pt"
        torch.save(ck, path)
        return path

    out = tmp_path / "soup.pt"
    v2, v3 = as_preset("a", "cpu96v2"), as_preset("b", "cpu96v3")
    assert average_main([f"{v2}:1", f"{v3}:1", "--out", str(out)]) == 0
    _, cfg, extra = load_checkpoint(out)
    assert cfg.raster_preset == "cpu96v3" and extra["raster_spec"]["anchor"] == "dead_reckoned"
    capsys.readouterr()
    assert average_main([f"{as_preset('a', 'cpu96')}:1", f"{v3}:1", "--out", str(out)]) == 2  # hard pixels: no
    assert "model_config" in capsys.readouterr().err
