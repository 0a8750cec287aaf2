"""The Table 1 rebuild script and the training report: legs, resume flags, threads, the report's recipe line."""

from __future__ import annotations

import importlib.util
import json
import os
import subprocess
import sys
from pathlib import Path
from typing import Any

import pytest

ROOT = Path(__file__).resolve().parents[1]


def _report_module() -> Any:
    spec = importlib.util.spec_from_file_location("training_report", ROOT / "tools" / "training_report.py")
    assert spec is not None and spec.loader is not None
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod


# Stands in for python: parses its arguments with the trainer's own parser (model_export.training.train.parse_args), records
# the configuration it would train with in OUT/calls.jsonl and creates OUT/last.pt.
FAKE_TRAIN = """#!/usr/bin/env bash
shift 2  # -m model_export.training.train
exec "{python}" -c '
import json, pathlib, sys
from model_export.training.train import parse_args
cfg, resume = parse_args(sys.argv[1:])
out = pathlib.Path(cfg.out); out.mkdir(parents=True, exist_ok=True)
with open(out / "calls.jsonl", "a") as f:
    f.write(json.dumps({{"modes": cfg.modes, "epochs": cfg.epochs, "lr": cfg.lr, "threads": cfg.threads,
                        "data": cfg.data, "resume": resume, "budget_min": cfg.budget_min,
                        "angle": cfg.angle_threshold_deg}}) + "\\n")
(out / "last.pt").touch()
' "$@"
"""


def _calls(runs: Path, m: int) -> list[dict[str, Any]]:
    return [json.loads(line) for line in (runs / f"m{m}" / "calls.jsonl").read_text().splitlines()]


@pytest.mark.slow  # runs the Table 1 script: eight trainer starts
def test_train_table1_legs_resume_and_threads(tmp_path: Path) -> None:
    """Each model trains in two legs (10 then 20 epochs, the second resuming the first) at the recipe's learning
    rate and the paper's mode selection; the cores are shared out within a group; a rerun resumes every leg."""
    fake = tmp_path / "fake_python"
    fake.write_text(FAKE_TRAIN.format(python=sys.executable))
    fake.chmod(0o755)
    runs = tmp_path / "runs"
    env = {**os.environ, "PYTHON": str(fake), "MODEL_GROUPS": "5;1 2", "PYTHONPATH": str(ROOT)}
    done = subprocess.run(["bash", str(ROOT / "tools" / "train_table1.sh"), "data/x", str(runs)], env=env,
                          capture_output=True, text=True, timeout=120)
    assert done.returncode == 0, done.stderr
    for m, threads in ((5, 2), (1, 1), (2, 1)):
        first, second = _calls(runs, m)
        assert (first["modes"], first["epochs"], first["resume"]) == (m, 10, False)
        assert (second["modes"], second["epochs"], second["resume"]) == (m, 20, True)
        for c in (first, second):
            assert (c["threads"], c["lr"], c["data"], c["budget_min"]) == (threads, 3e-3, "data/x", None)
            assert c["angle"] == 5.0  # Table 1 is the paper's method: best mode within 5° of the true end point
    subprocess.run(["bash", str(ROOT / "tools" / "train_table1.sh"), "data/x", str(runs)], env=env,
                   capture_output=True, text=True, timeout=120, check=True)
    assert all(c["resume"] for c in _calls(runs, 5)[2:]) and len(_calls(runs, 5)) == 4


def _epoch(e: int, ade: float) -> dict[str, Any]:
    return {"event": "epoch", "epoch": e, "lr": 1e-3, "train_loss": 1.0, "val_min_ade": ade, "val_min_fde": 2 * ade,
            "val_miss_rate": 0.1, "samples_per_s": 100.0, "elapsed_s": 60.0 * e}


def _cfg(epochs: int, threads: int) -> dict[str, Any]:
    return {"data": "d/samples/cpu96", "modes": 5, "width_mult": 0.5, "hidden": 512, "batch": 64, "lr": 3e-3,
            "schedule": "cosine", "epochs": epochs, "seed": 0, "threads": threads}


def test_training_report_reads_legs(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    run = tmp_path / "runs" / "m5"
    run.mkdir(parents=True)
    recs = [{"event": "start", "epoch": 0, "train_config": _cfg(2, 1)}, _epoch(1, 0.9), _epoch(2, 0.8),
            {"event": "end", "epochs": 2},
            # a leg that found its epochs spent: not a leg of the recipe
            {"event": "resume", "epoch": 2, "train_config": _cfg(2, 1)},
            {"event": "end", "reason": "nothing to do: budget/epochs already spent", "epoch": 2},
            {"event": "resume", "epoch": 2, "train_config": _cfg(4, 2)}, _epoch(3, 0.85), _epoch(4, 0.7),
            {"event": "end", "epochs": 4}]
    (run / "log.jsonl").write_text("\n".join(json.dumps(r) for r in recs) + "\n")
    mod = _report_module()
    start, epochs = mod.read_log(run / "log.jsonl")
    assert [e["epoch"] for e in epochs] == [1, 2, 3, 4]
    assert [leg["event"] for leg in start["legs"]] == ["start", "resume"]
    recipe = mod._recipe(start)
    assert "epochs 2 (1 thread(s)); resumed at epoch 2 with --epochs 4 (2 thread(s)" in recipe
    assert "selection" not in recipe and "best mode" not in recipe  # logs from before the option: nothing claimed
    assert ", best mode within 5° then by ADE, " in mod._recipe({"train_config": {**_cfg(2, 1), "angle_threshold_deg": 5.0}})
    assert ", best mode by ADE alone, " in mod._recipe({"train_config": {**_cfg(2, 1), "angle_threshold_deg": 180.0}})
    out = tmp_path / "reports"
    monkeypatch.setattr("sys.argv", ["training_report", "--runs", str(tmp_path / "runs"), "--out", str(out)])
    assert mod.main() == 0
    text = (out / "training.md").read_text()
    assert "## m5" in text and "| 4 | 1.00e-03 | 1.000 | 0.700 |" in text
