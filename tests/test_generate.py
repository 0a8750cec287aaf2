"""The generator end to end on a small dataset: determinism, format round trip, split, ground truth on drivable ground."""

import json
from pathlib import Path

import numpy as np
import pytest
import shapely

from model_export.data.samples import SPLITS, SampleSet
from model_export.generate import generate
from model_export.world.tracks_io import read_tracks
from service.maps import load_maps_dir
from service.raster import DEFAULT_PRESET

pytestmark = pytest.mark.slow  # generates small worlds end to end


@pytest.fixture(scope="module")
def small(tmp_path_factory: pytest.TempPathFactory) -> tuple[Path, dict]:
    out = tmp_path_factory.mktemp("ds")
    m = generate(out, n_sites=3, seed=7, duration_s=40.0, n_vehicles=3, site_size_m=(900.0, 750.0), progress=False)
    return out, m


def test_layout_and_manifest(small: tuple[Path, dict]) -> None:
    out, m = small
    assert len(list((out / "maps").glob("*.geojson"))) == 3
    assert len(list((out / "sites").glob("*.png"))) == 3
    assert (out / m["tracks_file"]).exists()
    assert json.loads((out / "manifest.json").read_text())["content_hash"] == m["content_hash"]
    assert (out / "report" / "report.md").read_text().count("| pickup |") >= 1
    split_sites = [set(m["splits"][s]) for s in SPLITS]
    assert all(not (a & b) for i, a in enumerate(split_sites) for b in split_sites[i + 1 :]), "no site in two splits"
    assert sum(m["counts"][s]["samples"] for s in SPLITS) > 0


def test_deterministic_by_seed(small: tuple[Path, dict], tmp_path: Path) -> None:
    _, m = small
    again = generate(tmp_path / "b", n_sites=3, seed=7, duration_s=40.0, n_vehicles=3, site_size_m=(900.0, 750.0),
                     progress=False, report=False, workers=2)  # per-site work in two processes: the same content
    assert again["content_hash"] == m["content_hash"]
    assert again["counts"] == m["counts"] and again["splits"] == m["splits"]
    other = generate(tmp_path / "c", n_sites=3, seed=8, duration_s=40.0, n_vehicles=3, site_size_m=(900.0, 750.0),
                     progress=False, report=False)
    assert other["content_hash"] != m["content_hash"]


def test_tracks_round_trip_and_futures_on_drivable_ground(small: tuple[Path, dict]) -> None:
    out, m = small
    sites = load_maps_dir(out / "maps")
    cols = read_tracks(out / m["tracks_file"], projections={k: v.projection for k, v in sites.items()})
    assert set(np.unique(cols["site_id"])) <= set(sites)
    # noise-free positions lie on drivable ground (the generator's ground truth)
    for sid, sm in sites.items():
        sel = cols["site_id"] == sid
        assert sm.contains_xy(cols["x_true"][sel], cols["y_true"][sel]).all()
    for split in SPLITS:
        ds = SampleSet.load(out / "samples" / DEFAULT_PRESET, split)
        for i in range(len(ds)):
            sm = sites[ds.meta["sites"][split][int(ds.arrays["site"][i])]]
            fut = ds.arrays["future_site"][i]
            # logged futures carry GNSS noise of a few decimetres: on drivable ground within 1 m
            assert shapely.intersects_xy(sm.drivable.buffer(1.0), fut[:, 0], fut[:, 1]).all()
