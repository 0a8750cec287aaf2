"""The committed JSON Schema files match the pydantic models; the map-file model accepts real maps; examples validate."""

from __future__ import annotations

import json
from pathlib import Path

import pytest
from conftest import map_doc
from pydantic import ValidationError
from service_helpers import DEMO_MAP, REPO
from shapely.geometry import box

from service.schemas import EXAMPLES, PredictRequest, SiteMapFile, main, schema_documents


def test_committed_schema_files_have_not_drifted() -> None:
    for fname, text in schema_documents().items():
        path = REPO / "schemas" / fname
        assert path.is_file(), f"{path} missing: run python -m service.schemas --out schemas/"
        assert path.read_text(encoding="utf-8") == text, f"{path} drifted: run python -m service.schemas --out schemas/"


def test_check_command(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    assert main(["--out", str(tmp_path), "--check"]) == 1
    assert "out of date" in capsys.readouterr().err
    assert main(["--out", str(tmp_path)]) == 0
    assert main(["--out", str(tmp_path), "--check"]) == 0
    assert {p.name for p in tmp_path.iterdir()} == set(schema_documents())
    doc = json.loads((tmp_path / "site_map.schema.json").read_text())
    assert doc["$schema"].endswith("2020-12/schema") and "site" in doc["properties"]


def test_examples_are_valid_requests() -> None:
    for ex in EXAMPLES.values():
        PredictRequest.model_validate_json(json.dumps(ex))
    schema = json.loads((REPO / "schemas" / "predict_request.schema.json").read_text())
    assert schema["examples"] == [EXAMPLES["local"], EXAMPLES["wgs84"]]


def test_site_map_model() -> None:
    SiteMapFile.model_validate(json.loads(DEMO_MAP.read_text()))
    doc = map_doc([box(0, 0, 10, 10)], [box(2, 2, 4, 4)])
    SiteMapFile.model_validate(doc)
    bad = json.loads(json.dumps(doc))
    bad["features"][0]["properties"]["class"] = "road"
    with pytest.raises(ValidationError):
        SiteMapFile.model_validate(bad)
    bad = json.loads(json.dumps(doc))
    del bad["site"]["origin"]
    with pytest.raises(ValidationError):
        SiteMapFile.model_validate(bad)
    bad = json.loads(json.dumps(doc))
    bad["features"][0]["geometry"] = {"type": "Point", "coordinates": [1, 2]}
    with pytest.raises(ValidationError):
        SiteMapFile.model_validate(bad)
