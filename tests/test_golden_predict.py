"""A golden answer: the full ``POST /predict`` body for fixed requests, with the shipped model and the demo map.

Any change to validation, projection, resampling, rasterization, inference, decoding, filtering or serialization
that moves an answer shows here. Numbers compare within what serialization rounds (1 mm, 1e-9 in probability);
everything else (keys, order, ids, warnings, flags, model identity) compares exactly.

Regenerate after an intended change: ``MMP_UPDATE_GOLDEN=1 .venv/bin/python -m pytest tests/test_golden_predict.py``,
then review the diff of ``tests/data/golden/``.
"""

from __future__ import annotations

import json
import math
import os
import shutil
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import pytest
from service_helpers import REPO, AppClient, road_heading, road_y, straight_history

from service.api import create_app
from service.settings import Settings

GOLDEN = Path(__file__).parent / "data" / "golden"
DEFAULT_MODEL = REPO / "models" / "default.onnx"
T0 = 1765600000.0


def _readme_agent() -> dict[str, Any]:
    """The README's request: a haul truck on the demo pit's main road, 2.5 s of history."""
    return {"agent_id": "haul-17", "vehicle_type": "haul_truck", "history": [
        {"t": T0 + 0.5 * i, "x": round(-269.847 + 3.9694 * i, 3), "y": round(-1.797 - 0.4946 * i, 3),
         "heading": -0.124, "speed": 8.0} for i in range(6)]}


def _turning_pickup() -> dict[str, Any]:
    """Three states only, no accel or yaw rate (the service derives them), turning left at 6 m/s."""
    states = []
    for i in range(3):
        h = 0.1 * i
        states.append({"t": T0 + 1.5 + 0.5 * i, "x": 40.0 + 3.0 * i, "y": road_y(40.0) + 0.3 * i * i, "heading": h,
                       "speed": 6.0})
    return {"agent_id": "pickup-3", "vehicle_type": "pickup", "length_m": 5.3, "width_m": 2.0, "history": states}


def _into_the_berm() -> dict[str, Any]:
    """A dump truck on the road pointing 40° off it: its widest mode crosses non-drivable ground."""
    x = 120.0
    h = road_heading(x) + math.radians(40)
    return {"agent_id": "dump-9", "vehicle_type": "dump_truck", "history": straight_history(x, road_y(x), h, 5.0)}


def _requests() -> dict[str, dict[str, Any]]:
    agents = [_readme_agent(), _turning_pickup(), _into_the_berm()]
    return {
        "filtered": {"site_id": "demo-pit", "agents": agents},
        "unfiltered": {"site_id": "demo-pit", "filter_non_drivable": False, "agents": agents},
    }


@pytest.fixture(scope="module")
def client(tmp_path_factory: pytest.TempPathFactory) -> Iterator[AppClient]:
    if not DEFAULT_MODEL.exists():
        pytest.fail(f"the shipped model {DEFAULT_MODEL} is missing")
    maps = tmp_path_factory.mktemp("maps")
    shutil.copy(REPO / "maps" / "demo-pit.geojson", maps / "demo-pit.geojson")
    c = AppClient(create_app(Settings(model_path=DEFAULT_MODEL, maps_dir=maps, access_log=False, warmup_runs=1)))
    yield c
    c.close()


def _close(got: Any, want: Any, path: str, tol: float) -> None:
    if isinstance(want, dict):
        assert isinstance(got, dict) and list(got) == list(want), f"{path}: keys {list(got)} != {list(want)}"
        for k in want:
            _close(got[k], want[k], f"{path}.{k}", 1e-9 if "probability" in k else tol)
    elif isinstance(want, list):
        assert isinstance(got, list) and len(got) == len(want), f"{path}: length {len(got)} != {len(want)}"
        for i, (g, w) in enumerate(zip(got, want, strict=True)):
            _close(g, w, f"{path}[{i}]", tol)
    elif isinstance(want, float) and not isinstance(want, bool):
        assert isinstance(got, (int, float)) and math.isclose(got, want, abs_tol=tol, rel_tol=0.0), \
            f"{path}: {got} != {want} (±{tol})"
    else:
        assert got == want, f"{path}: {got!r} != {want!r}"


@pytest.mark.parametrize("name", sorted(_requests()))
def test_golden_answer(client: AppClient, name: str) -> None:
    req = _requests()[name]
    r = client.post("/predict", json.dumps(req).encode())
    assert r.status_code == 200, r.text
    assert r.headers["content-type"] == "application/json"
    doc = r.json()
    path = GOLDEN / f"predict_{name}.json"
    if os.environ.get("MMP_UPDATE_GOLDEN") == "1":
        path.parent.mkdir(parents=True, exist_ok=True)
        path.write_text(json.dumps({"request": req, "response": doc}, indent=1) + "\n")
    want = json.loads(path.read_text())
    assert want["request"] == req, f"{path} was written for another request: regenerate it"
    _close(doc, want["response"], "response", 1.5e-3)


def test_golden_requests_cover_the_filter_and_the_derivation() -> None:
    """The golden answers exercise what they claim: a zeroed mode, a derived yaw rate, a sorted answer."""
    filtered = json.loads((GOLDEN / "predict_filtered.json").read_text())["response"]
    unfiltered = json.loads((GOLDEN / "predict_unfiltered.json").read_text())["response"]
    by_id = {p["agent_id"]: p for p in filtered["predictions"]}
    assert [p["agent_id"] for p in filtered["predictions"]] == ["haul-17", "pickup-3", "dump-9"]
    berm = by_id["dump-9"]["modes"]
    assert any(not m["drivable"] and m["probability"] == 0.0 < m["raw_probability"] for m in berm)
    assert math.isclose(sum(m["probability"] for m in berm), 1.0, abs_tol=1e-9)
    assert by_id["pickup-3"]["warnings"][0]["code"] == "short_history"
    assert all(m["probability"] == m["raw_probability"] for p in unfiltered["predictions"] for m in p["modes"])


def test_readme_request_gives_the_readme_answer(client: AppClient) -> None:
    """The README's copy-pasteable request, sent as it stands, answers what the README shows (probabilities there
    are rounded to 4 decimals)."""
    import re

    text = (REPO / "README.md").read_text(encoding="utf-8")
    body = re.search(r"-d '(\{.*?\})'\n", text, re.S)
    shown = re.search(r"```json\n(.*?)\n```", text, re.S)
    assert body and shown, "README.md lost its request or its answer block"
    r = client.post("/predict", body.group(1).encode())
    assert r.status_code == 200, r.text
    got, want = r.json(), json.loads(shown.group(1))
    for p in got["predictions"]:
        for m in p["modes"]:
            m["probability"], m["raw_probability"] = round(m["probability"], 4), round(m["raw_probability"], 4)
    _close(got, want, "readme", 1.5e-3)
