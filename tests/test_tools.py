"""The Table 1 rebuild script and the training report: legs, resume flags, threads, the report's recipe line."""

from __future__ import annotations

import importlib.util
import json
import os
import subprocess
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


FAKE_TRAIN = """#!/usr/bin/env bash
# stands in for python: records its arguments in OUT/calls and creates OUT/last.pt
out=""; prev=""
for a in "$@"; do [ "$prev" = "--out" ] && out="$a"; prev="$a"; done
mkdir -p "$out"; echo "$*" >> "$out/calls"; touch "$out/last.pt"
"""


def test_train_table1_legs_resume_and_threads(tmp_path: Path) -> None:
    fake = tmp_path / "fake_python"
    fake.write_text(FAKE_TRAIN)
    fake.chmod(0o755)
    runs = tmp_path / "runs"
    env = {**os.environ, "PYTHON": str(fake), "MODEL_GROUPS": "5;1 2"}
    done = subprocess.run(["bash", str(ROOT / "tools" / "train_table1.sh"), "data/x", str(runs)], env=env,
                          capture_output=True, text=True, timeout=60, check=True)
    assert "done:" in done.stdout
    for m, threads in ((5, 2), (1, 1), (2, 1)):
        calls = (runs / f"m{m}" / "calls").read_text().splitlines()
        assert len(calls) == 2, calls
        first, second = calls
        assert f"--modes {m} --epochs 10 " in first and "--resume" not in first
        assert f"--modes {m} --epochs 20 " in second and second.endswith("--resume")
        assert all(f"--threads {threads} " in c and "--lr 3e-3" in c and "--data data/x" in c for c in calls)
    # a rerun resumes every leg (the trainer itself turns a finished leg into a no-op)
    subprocess.run(["bash", str(ROOT / "tools" / "train_table1.sh"), "data/x", str(runs)], env=env,
                   capture_output=True, text=True, timeout=60, check=True)
    assert all(c.endswith("--resume") for c in (runs / "m5" / "calls").read_text().splitlines()[2:])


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
    out = tmp_path / "reports"
    monkeypatch.setattr("sys.argv", ["training_report", "--runs", str(tmp_path / "runs"), "--out", str(out)])
    assert mod.main() == 0
    text = (out / "training.md").read_text()
    assert "## m5" in text and "| 4 | 1.00e-03 | 1.000 | 0.700 |" in text
