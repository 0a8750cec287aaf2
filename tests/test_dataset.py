import math
from pathlib import Path

import numpy as np
import pytest
from shapely.geometry import box

from model_export.data.dataset import build_samples, classify_manoeuvre, extract_samples, split_sites
from model_export.data.samples import MANOEUVRES, SampleSet
from service.history import resample
from service.maps import load_site_map
from service.raster import get_preset, rasterize
from tests.conftest import map_doc, write_map


def _straight_track(site: str, track: int, n: int, v: float = 8.0, heading: float = 0.0, t0: float = 0.0) -> dict:
    t = t0 + np.arange(n) * 0.1
    d = (t - t0) * v - 150.0
    return {
        "site_id": np.array([site] * n), "track_id": np.full(n, track), "t": t,
        "x": d * math.cos(heading), "y": d * math.sin(heading), "heading": np.full(n, heading),
        "speed": np.full(n, v), "accel": np.zeros(n), "yaw_rate": np.zeros(n),
        "length": np.full(n, 9.0), "width": np.full(n, 4.0), "vehicle_type": np.array(["dump_truck"] * n),
    }


def _concat(parts: list[dict]) -> dict:
    return {k: np.concatenate([p[k] for p in parts]) for k in parts[0]}


def test_extract_straight_track_futures_and_short_histories() -> None:
    cols = _straight_track("a", 1, 200)  # 19.9 s at 10 Hz
    raw = extract_samples(cols)
    # sample times 0, 1, …, 13 s (a full 6 s future must exist)
    np.testing.assert_allclose(raw.arrays["t"], np.arange(14.0), atol=1e-9)
    fut = raw.arrays["future"]
    np.testing.assert_allclose(fut[:, :, 0], np.tile(8.0 * 0.5 * np.arange(1, 13), (14, 1)), atol=1e-4)
    np.testing.assert_allclose(fut[:, :, 1], 0.0, atol=1e-4)
    hl = raw.arrays["history_len"]
    assert list(hl[:4]) == [1, 3, 5, 6]  # a vehicle that just appeared has a short history
    assert np.isnan(raw.arrays["history"][0, :5]).all() and not np.isnan(raw.arrays["history"][0, 5]).any()
    assert all(MANOEUVRES[m] == "straight" for m in raw.arrays["manoeuvre"])


def test_classify_manoeuvres() -> None:
    s = np.linspace(0.5, 6, 12)
    straight = np.stack([s * 8, 0 * s], 1)
    assert classify_manoeuvre(straight, np.full(12, 8.0)) == "straight"
    ang = np.linspace(0, math.pi / 2, 12)
    left = np.stack([20 * np.sin(ang), 20 * (1 - np.cos(ang))], 1)
    assert classify_manoeuvre(left, np.full(12, 5.0)) == "left"
    assert classify_manoeuvre(left * [1, -1], np.full(12, 5.0)) == "right"
    ang2 = np.linspace(0, math.pi, 12)
    u = np.stack([15 * np.sin(ang2), 15 * (1 - np.cos(ang2))], 1)
    assert classify_manoeuvre(u, np.full(12, 4.0)) == "u_turn"
    assert classify_manoeuvre(straight * 0.01, np.full(12, 0.1)) == "stop"


def test_split_is_by_site_and_deterministic() -> None:
    ids = [f"s{i:02d}" for i in range(20)]
    a, b = split_sites(ids, seed=3), split_sites(ids, seed=3)
    assert a == b
    assert (len(a["train"]), len(a["val"]), len(a["test"])) == (14, 3, 3)
    assert not set(a["train"]) & set(a["val"]) and not set(a["train"]) & set(a["test"]) and not set(a["val"]) & set(a["test"])
    assert split_sites(ids, seed=4) != a


def test_build_samples_round_trip(tmp_path: Path) -> None:
    maps = tmp_path / "maps"
    maps.mkdir()
    for s in "abc":
        write_map(maps, map_doc([box(-200, -10, 200, 10)], site_id=s))
    cols = _concat([_straight_track(s, i, 120 + 10 * i) for i, s in enumerate("abc")])
    meta = build_samples(cols, maps, tmp_path / "samples", preset="cpu96", seed=0, progress=False)
    assert sorted(sum(meta["sites"].values(), [])) == ["a", "b", "c"]
    total = 0
    spec = get_preset("cpu96")
    for split in ("train", "val", "test"):
        ss = SampleSet.load(tmp_path / "samples" / "cpu96", split)
        total += len(ss)
        assert ss.rasters.shape == (len(ss), 96, 96, 3)
        assert meta["counts"][split]["samples"] == len(ss)
        if len(ss):
            # the stored raster is exactly what the service's rasterizer draws for that history
            site = load_site_map(maps / f"{meta['sites'][split][int(ss.arrays['site'][0])]}.geojson")
            hl = int(ss.arrays["history_len"][-1])
            h = ss.arrays["history"][-1, -hl:].astype(np.float64)
            rh = resample(h[:, 0], h[:, 1], h[:, 2], h[:, 3], h[:, 4], h[:, 5], h[:, 6], steps=6, step_s=0.5)
            np.testing.assert_array_equal(ss.rasters[-1], rasterize(site, rh, (9.0, 4.0), spec))
    assert total == sum(meta["counts"][s]["samples"] for s in ("train", "val", "test")) > 0


def test_build_refuses_tracks_without_map(tmp_path: Path) -> None:
    maps = tmp_path / "maps"
    maps.mkdir()
    write_map(maps, map_doc([box(-200, -10, 200, 10)], site_id="a"))
    with pytest.raises(ValueError, match=r"sites without a map .*\['zz'\]"):
        build_samples(_straight_track("zz", 1, 100), maps, tmp_path / "s", progress=False)


def test_split_is_stratified_by_drive_side() -> None:
    ids = [f"s{i:02d}" for i in range(30)]
    strata = {sid: ("left" if i % 5 == 0 else "right") for i, sid in enumerate(ids)}  # 6 left, 24 right
    parts = split_sites(ids, seed=0, strata=strata)
    assert sorted(sum(parts.values(), [])) == ids
    for split in ("train", "val", "test"):
        assert any(strata[s] == "left" for s in parts[split]), split  # every split has left-hand sites
    assert split_sites(ids, seed=0, strata=strata) == parts



def _tiny_set(names: list[str], sides: list[str], site_idx: list[int], fill: int, hash_: str) -> SampleSet:
    spec = get_preset("cpu96v2")
    n = len(site_idx)
    arrays = {"state": np.full((n, 3), fill, np.float32), "future": np.zeros((n, 12, 2), np.float32),
              "site": np.array(site_idx, np.int16)}
    rasters = np.full((n, spec.size_px, spec.size_px, 3), fill, np.uint8)
    meta = {"sites": {"train": names}, "drive_side": dict(zip(names, sides)), "dataset_hash": hash_}
    return SampleSet("train", spec, meta, arrays, rasters)


def test_concat_keeps_every_sample_on_its_own_site() -> None:
    a = _tiny_set(["s0", "s1"], ["right", "left"], [0, 1, 1], fill=1, hash_="aaa")
    b = _tiny_set(["t0", "t1", "t2"], ["left", "right", "right"], [2, 0], fill=2, hash_="bbb")
    ab = SampleSet.concat([a, b])
    assert len(ab) == 5 and ab.arrays["site"].dtype == np.int16
    assert ab.meta["sites"]["train"] == ["s0", "s1", "t0", "t1", "t2"]
    # each sample's site (and so its drive side, hence its mirroring) is the one it had in its own part
    assert [ab.meta["sites"]["train"][i] for i in ab.arrays["site"]] == ["s0", "s1", "s1", "t2", "t0"]
    assert list(ab.sample_drive_sides()) == ["right", "left", "left", "right", "left"]
    assert list(ab.mirror_mask("right")) == [False, True, True, False, True]
    np.testing.assert_array_equal(ab.rasters[:, 0, 0, 0], [1, 1, 1, 2, 2])
    np.testing.assert_array_equal(ab.arrays["state"][:, 0], [1, 1, 1, 2, 2])
    assert ab.meta["dataset_hash"] not in ("aaa", "bbb")
    assert ab.meta["dataset_hash"] != SampleSet.concat([b, a]).meta["dataset_hash"]
    assert [p["samples"] for p in ab.meta["parts"]] == [3, 2]
    assert SampleSet.concat([a]) is a


def test_concat_refuses_parts_that_do_not_fit() -> None:
    a = _tiny_set(["s0"], ["right"], [0], fill=1, hash_="a")
    other = _tiny_set(["s0"], ["left"], [0], fill=1, hash_="b")
    with pytest.raises(ValueError, match="'s0' is left-hand"):
        SampleSet.concat([a, other])
    spec = get_preset("paper")
    wrong = SampleSet("train", spec, a.meta, a.arrays, np.zeros((1, spec.size_px, spec.size_px, 3), np.uint8))
    with pytest.raises(ValueError, match="raster spec"):
        SampleSet.concat([a, wrong])
    fewer = SampleSet("train", a.spec, a.meta, {k: v for k, v in a.arrays.items() if k != "future"}, a.rasters)
    with pytest.raises(ValueError, match="arrays"):
        SampleSet.concat([a, fewer])
    with pytest.raises(ValueError, match="at least one"):
        SampleSet.concat([])
