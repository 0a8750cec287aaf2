"""Map versions: every site has one (its file's sha256, plus the file's optional site.version); every answer and
GET /v1/sites carry it; a request naming another version gets 409."""

from __future__ import annotations

import hashlib
import json
from pathlib import Path

import pytest
from conftest import map_doc, write_map
from service_helpers import body, fixture_app, road_agent
from shapely.geometry import box

from service.maps import load_maps_dir, load_maps_dir_isolated


def _maps(tmp_path: Path, version: str | None) -> tuple[Path, str]:
    folder = tmp_path / "maps"
    folder.mkdir(exist_ok=True)
    doc = map_doc([box(-400, -60, 400, 60)], site_id="demo-pit")
    if version is not None:
        doc["site"]["version"] = version
    path = write_map(folder, doc)
    return folder, hashlib.sha256(path.read_bytes()).hexdigest()


def test_site_version_is_the_file_hash_and_its_own_version(tmp_path: Path) -> None:
    folder, sha = _maps(tmp_path, "2026-12-17a")
    site = load_maps_dir(folder)["demo-pit"]
    assert site.map_version == {"sha256": sha, "version": "2026-12-17a"}
    assert load_maps_dir_isolated(folder)["demo-pit"].map_version == site.map_version  # the reload path keeps it
    assert site.matches_version(sha) and site.matches_version(sha.upper()) and site.matches_version("2026-12-17a")
    assert not site.matches_version("2026-12-16")


def test_answers_and_sites_carry_the_map_version_and_a_mismatch_is_409(tmp_path: Path) -> None:
    folder, sha = _maps(tmp_path, "survey-42")
    client = fixture_app(tmp_path, folder)
    try:
        listed = client.get("/v1/sites").json()["sites"][0]
        assert listed["map_version"] == {"sha256": sha, "version": "survey-42"}
        r = client.post("/predict", body([road_agent("t1", 0.0)]))
        assert r.status_code == 200 and r.json()["map_version"] == {"sha256": sha, "version": "survey-42"}
        for wanted in (sha, "survey-42"):
            assert client.post("/predict", body([road_agent("t1", 0.0)], map_version=wanted)).status_code == 200
        r = client.post("/predict", body([road_agent("t1", 0.0)], map_version="survey-41"))
        assert r.status_code == 409
        doc = r.json()
        assert "'survey-41'" in doc["detail"] and sha in doc["detail"] and "'demo-pit'" in doc["detail"]
        assert doc["map_version"] == {"sha256": sha, "version": "survey-42"}
        r = client.post("/v1/render", body([road_agent("t1", 0.0)], map_version="0" * 64))
        assert r.status_code == 409
    finally:
        client.close()


@pytest.mark.parametrize("bad", ["", "x" * 101])
def test_bad_map_version_values_are_422(tmp_path: Path, bad: str) -> None:
    folder, _ = _maps(tmp_path, None)
    client = fixture_app(tmp_path, folder)
    try:
        r = client.post("/predict", body([road_agent("t1", 0.0)], map_version=bad))
        assert r.status_code == 422 and r.json()["detail"][0]["loc"] == ["body", "map_version"]
    finally:
        client.close()


def test_a_map_without_version_answers_null_and_a_bad_version_property_is_refused(tmp_path: Path) -> None:
    folder, sha = _maps(tmp_path, None)
    assert load_maps_dir(folder)["demo-pit"].map_version == {"sha256": sha, "version": None}
    doc = json.loads((folder / "demo-pit.geojson").read_text())
    doc["site"]["version"] = 7
    (folder / "demo-pit.geojson").write_text(json.dumps(doc))
    from service.maps import MapError

    with pytest.raises(MapError, match=r"site\.version"):
        load_maps_dir(folder)
