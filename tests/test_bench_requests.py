"""The benchmark's committed workload (bench/requests/*.json) is a valid /predict body for a site in maps/."""

from __future__ import annotations

import json
from pathlib import Path

import pytest

from service.history import resample_states
from service.maps import load_site_map
from service.schemas import PredictRequest

REPO = Path(__file__).resolve().parents[1]
FILES = sorted((REPO / "bench" / "requests").glob("*.json"))


@pytest.mark.parametrize("path", FILES, ids=[p.name for p in FILES])
def test_bench_requests_are_valid(path: Path) -> None:
    doc = json.loads(path.read_text())
    req = PredictRequest.model_validate({k: doc[k] for k in ("site_id", "frame", "agents")})
    site = load_site_map(REPO / "maps" / f"{req.site_id}.geojson")
    assert len(req.agents) >= 32
    for agent in req.agents:
        h = resample_states([s.model_dump() for s in agent.history], steps=6, step_s=0.5)
        assert len(h) == 6  # 2.5 s of history: the full model grid
        x, y, _ = h.newest_pose
        assert site.in_bounds(x, y, 0.0)


def test_there_is_a_workload() -> None:
    assert FILES, "bench/requests/ has no workload: run bench/make_requests.py"
