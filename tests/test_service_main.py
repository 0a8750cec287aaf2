"""``python -m service`` refuses to start on bad settings or files, with one clear line."""

from __future__ import annotations

from pathlib import Path

import pytest
from service_helpers import REPO, write_fixture_model

from service.__main__ import main


def _run(monkeypatch: pytest.MonkeyPatch, capsys: pytest.CaptureFixture[str], **env: str) -> tuple[int, str]:
    for k, v in env.items():
        monkeypatch.setenv(k, v)
    rc = main([])
    return rc, capsys.readouterr().err


def test_missing_model(tmp_path: Path, monkeypatch: pytest.MonkeyPatch, capsys: pytest.CaptureFixture[str]) -> None:
    missing = tmp_path / "models" / "absent.onnx"
    rc, err = _run(monkeypatch, capsys, MMP_MODEL_PATH=str(missing), MMP_MAPS_DIR=str(REPO / "maps"))
    assert rc == 2
    lines = err.strip().splitlines()
    assert len(lines) == 1 and str(missing) in lines[0] and "not found" in lines[0]


def test_corrupt_model(tmp_path: Path, monkeypatch: pytest.MonkeyPatch, capsys: pytest.CaptureFixture[str]) -> None:
    bad = tmp_path / "bad.onnx"
    bad.write_bytes(b"\x08\x07garbage" * 100)
    rc, err = _run(monkeypatch, capsys, MMP_MODEL_PATH=str(bad), MMP_MAPS_DIR=str(REPO / "maps"))
    assert rc == 2 and len(err.strip().splitlines()) == 1 and str(bad) in err


def test_bad_maps_and_settings(tmp_path: Path, monkeypatch: pytest.MonkeyPatch, capsys: pytest.CaptureFixture[str]) -> None:
    model = write_fixture_model(tmp_path / "m.onnx")
    rc, err = _run(monkeypatch, capsys, MMP_MODEL_PATH=str(model), MMP_MAPS_DIR=str(tmp_path / "nomaps"))
    assert rc == 2 and "maps folder does not exist" in err and len(err.strip().splitlines()) == 1
    rc, err = _run(monkeypatch, capsys, MMP_PORT="eighty")
    assert rc == 2 and "MMP_PORT" in err
    rc, err = _run(monkeypatch, capsys, MMP_PORT="8000", MMP_MAX_QUEUE_AGENTS="10", MMP_MAX_AGENTS_PER_REQUEST="20")
    assert rc == 2 and "max_queue_agents" in err


def test_gil_switch_interval_is_set_while_serving_and_restored(tmp_path: Path) -> None:
    import sys

    from service_helpers import demo_maps_dir, fixture_app

    before = sys.getswitchinterval()
    c = fixture_app(tmp_path, demo_maps_dir(tmp_path / "maps"), gil_switch_interval_ms=0.25)
    try:
        assert sys.getswitchinterval() == pytest.approx(0.25e-3)
        assert c.request("GET", "/health/ready").status_code == 200
    finally:
        c.close()
    assert sys.getswitchinterval() == pytest.approx(before)


def test_gil_switch_interval_must_be_positive(monkeypatch: pytest.MonkeyPatch,
                                               capsys: pytest.CaptureFixture[str]) -> None:
    rc, err = _run(monkeypatch, capsys, MMP_GIL_SWITCH_INTERVAL_MS="0")
    assert rc == 2 and "MMP_GIL_SWITCH_INTERVAL_MS" in err and "greater than 0" in err
