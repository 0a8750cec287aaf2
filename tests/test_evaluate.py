"""Evaluation end to end on a small real map: a T junction, three drivers (through, right turn, left turn)."""
from __future__ import annotations

import json
import math
from pathlib import Path

import numpy as np
import pytest
from shapely.geometry import box

from model_export.data.dataset import ExtractConfig, build_samples
from model_export.data.feedclass import FEED_CLASSES, feed_class_sets
from model_export.data.feeds import FeedMix
from model_export.data.samples import SampleSet
from model_export.evaluation.evaluate import evaluate
from model_export.evaluation.places import PLACES, classify_places, junction_coverage, site_nodes
from model_export.training.network import ModelConfig, build_model, save_checkpoint
from model_export.world.tracks_io import read_tracks, write_tracks
from service.maps import load_maps_dir
from service.raster import get_preset
from tests.conftest import map_doc, write_map

SPEED = 6.0
pytestmark = pytest.mark.slow  # builds a small world and runs the whole evaluation


def _path_track(points: np.ndarray, speed: float = SPEED, dt: float = 0.1) -> dict[str, np.ndarray]:
    """Constant-speed drive along a polyline, 10 Hz: t, x, y, heading, speed, accel, yaw rate."""
    seg = np.hypot(*np.diff(points, axis=0).T)
    s = np.concatenate([[0.0], np.cumsum(seg)])
    t = np.arange(0.0, s[-1] / speed, dt)
    x, y = np.interp(t * speed, s, points[:, 0]), np.interp(t * speed, s, points[:, 1])
    hd = np.unwrap(np.arctan2(np.gradient(y), np.gradient(x)))
    return {"t": t, "x": x, "y": y, "heading": (hd + math.pi) % (2 * math.pi) - math.pi, "speed": np.full(len(t), speed),
            "accel": np.zeros(len(t)), "yaw_rate": np.gradient(hd, t)}


def _turn(a: tuple[float, float], corner: tuple[float, float], b: tuple[float, float], r: float = 10.0) -> np.ndarray:
    """Polyline a → corner → b with the corner rounded by a quarter circle of radius r."""
    a_, c_, b_ = (np.array(p, dtype=float) for p in (a, corner, b))
    u = (c_ - a_) / np.linalg.norm(c_ - a_)
    v = (b_ - c_) / np.linalg.norm(b_ - c_)
    p0, p1 = c_ - r * u, c_ + r * v
    k = np.linspace(0, 1, 20)[:, None]
    arc = (1 - k) ** 2 * p0 + 2 * (1 - k) * k * c_ + k**2 * p1  # quadratic Bézier ≈ the rounded corner
    return np.concatenate([a_[None], arc, b_[None]])


@pytest.fixture(scope="module")
def tdata(tmp_path_factory: pytest.TempPathFactory) -> Path:
    root = tmp_path_factory.mktemp("tjunction")
    maps = root / "maps"
    maps.mkdir()
    # a 12 m road along x, with a 12 m stem going south from its middle
    write_map(maps, map_doc([box(-160, -6, 160, 6), box(-6, -160, 6, 0)], site_id="tee"))
    paths = [np.array([[-150.0, -2.5], [150.0, -2.5]]),  # through, eastbound, right-hand lane
             _turn((-150.0, -2.5), (2.5, -2.5), (2.5, -150.0)),  # eastbound, turns right into the stem
             _turn((-2.5, -150.0), (-2.5, 2.5), (150.0, 2.5)),  # northbound up the stem... then right again
             _turn((150.0, 2.5), (-2.5, 2.5), (-2.5, -150.0))]  # westbound, turns left into the stem
    cols: dict[str, list[np.ndarray]] = {}
    for i, p in enumerate(paths):
        tr = _path_track(p)
        n = len(tr["t"])
        tr.update(site_id=np.full(n, "tee"), track_id=np.full(n, i), length=np.full(n, 5.0), width=np.full(n, 2.0),
                  vehicle_type=np.full(n, "pickup"))
        for k, v in tr.items():
            cols.setdefault(k, []).append(np.asarray(v))
    write_tracks({k: np.concatenate(v) for k, v in cols.items()}, root / "tracks.csv")
    sites = load_maps_dir(maps)
    read = read_tracks(root / "tracks.csv", projections={k: v.projection for k, v in sites.items()})
    build_samples(read, maps, root / "samples", preset="cpu96v2", seed=0, progress=False, all_in="test",
                  cfg=ExtractConfig(feeds=FeedMix(share=0.3)))
    cfg = ModelConfig(modes=3, width_mult=0.25, hidden=16, raster_preset="cpu96v2", raster_size_px=96,
                      state_mean=(5.0, 0.0, 0.0), state_std=(2.0, 0.3, 0.1), target_scale_m=10.0, drive_side="right")
    save_checkpoint(root / "tiny.pt", build_model(cfg))
    return root


def test_places_find_the_junction_and_coverage_needs_the_branch(tdata: Path) -> None:
    site = load_maps_dir(tdata / "maps")["tee"]
    nodes = site_nodes(site)
    assert len(nodes.junction_xy) >= 1 and np.hypot(*nodes.junction_xy[0]) < 12.0
    ds = SampleSet.load(tdata / "samples" / "cpu96v2", "test")
    a = ds.arrays
    place, junction = classify_places(nodes, a["pose"], a["future_site"], a["future"].astype(float))
    assert (place == PLACES.index("junction")).sum() > 10 and (place == PLACES.index("road")).sum() > 10
    # the truth itself always takes its own branch; a single straight-on mode takes it only where the vehicle goes
    # straight through, so it misses the turning vehicles' branches
    gt = a["future_site"][:, None]
    has, hit = junction_coverage(nodes, junction, a["pose"], a["future_site"], gt)
    assert has.sum() > 3 and hit[has].all()
    t = 0.5 * np.arange(1, 13)
    ahead = a["pose"][:, None, :2] + SPEED * t[None, :, None] * np.stack([np.cos(a["pose"][:, 2]), np.sin(a["pose"][:, 2])], 1)[:, None]
    _, hit_straight = junction_coverage(nodes, junction, a["pose"], a["future_site"], ahead[:, None])
    assert hit_straight[has].any() and not hit_straight[has].all()


def test_feed_classes_share_windows_and_degrade(tdata: Path) -> None:
    sites = load_maps_dir(tdata / "maps")
    cols = read_tracks(tdata / "tracks.csv", projections={k: v.projection for k, v in sites.items()})
    sets = feed_class_sets(cols, sites, ["tee"], get_preset("cpu96v2"), workdir=tdata / "feeds")
    assert list(sets) == list(FEED_CLASSES)
    keys = {k: list(zip(s.arrays["track_id"].tolist(), s.arrays["t"].round(3).tolist())) for k, s in sets.items()}
    assert all(v == keys["clean_2hz"] for v in keys.values()) and len(keys["clean_2hz"]) > 20
    # no noise on clean, 1 Hz and no-derivative classes: the newest position is the logged one; the fleet feed's is off
    for k in ("clean_2hz", "1hz", "no_derivatives"):
        np.testing.assert_allclose(sets[k].arrays["pose"][:, :2], sets["clean_2hz"].arrays["pose"][:, :2], atol=1e-6)
    off = np.hypot(*(sets["fleet"].arrays["pose"][:, :2] - sets["clean_2hz"].arrays["pose"][:, :2]).T)
    assert 0.5 < np.median(off) < 2.0
    # the dead-reckoned anchor (cpu96v3) averages the fleet feed's fixes: its origin lies closer to the truth
    v3 = feed_class_sets(cols, sites, ["tee"], get_preset("cpu96v3"), classes=["clean_2hz", "fleet"],
                         workdir=tdata / "feeds3")
    truth = v3["clean_2hz"].arrays["history"][:, -1, 1:3]
    off3 = np.hypot(*(v3["fleet"].arrays["pose"][:, :2] - truth).T)
    assert np.median(off3) < 0.8 * np.median(off)
    # cpu96v4 averages every fix of the last 8 s instead of the 2.5-s grid's: closer still
    v4 = feed_class_sets(cols, sites, ["tee"], get_preset("cpu96v4"), classes=["clean_2hz", "fleet"],
                         workdir=tdata / "feeds4")
    assert len(v4["fleet"]) == len(v3["fleet"])
    off4 = np.hypot(*(v4["fleet"].arrays["pose"][:, :2] - v4["clean_2hz"].arrays["history"][:, -1, 1:3]).T)
    assert np.mean(off4) < 0.9 * np.mean(off3)
    # a class of the caller's own: every history degraded by its mix, on the same windows
    mixed = feed_class_sets(cols, sites, ["tee"], get_preset("cpu96v4"), classes=["clean_2hz", "mix"],
                            workdir=tdata / "feedsx", extra={"mix": FeedMix(share=1.0, p_no_derivatives=1.0)})
    assert mixed["mix"].arrays["degraded"].all() and len(mixed["mix"]) == len(v4["fleet"])
    with pytest.raises(ValueError, match="unknown feed classes \\['mix'\\]"):
        feed_class_sets(cols, sites, ["tee"], get_preset("cpu96v4"), classes=["mix"], workdir=tdata / "feedsy")


def test_evaluate_writes_every_section(tdata: Path, tmp_path: Path) -> None:
    res = evaluate(tdata, "cpu96v2", {"mtp_m5": tdata / "tiny.pt"}, tmp_path, real=tdata, feeds=True, stability=True,
                   max_feed_samples=80)
    rows = {r["method"]: r for r in res["test"]["rows"]}
    assert list(rows) == ["ekf", "constant_velocity", "ctrv", "mtp_m5"]
    # constant speed on straight roads: the physics baselines are nearly exact away from the turns
    road = res["test"]["breakdowns"]["ctrv"]["place"]["road"]
    assert road["minADE"] < 1.5
    for r in rows.values():
        assert 0.0 <= r["waymo_miss_rate_3s"] <= r["waymo_miss_rate_6s"] + 1e-9 or r["waymo_miss_rate_6s"] >= 0.0
        assert 0.0 <= r["soft_mAP_6s"] <= 1.0 and r["junction_samples"] > 0
    assert rows["mtp_m5"]["ece"] is not None and rows["ekf"]["ece"] is None
    motion = rows["mtp_m5"]["ece_by_motion"]
    assert rows["ekf"]["ece_by_motion"] is None and set(motion) == {"moving", "stationary"}
    assert motion["moving"]["samples"] + motion["stationary"]["samples"] == rows["mtp_m5"]["samples"]
    assert motion["moving"]["samples"] > 0 and 0.0 <= motion["moving"]["ece"] <= 1.0
    fc = res["feeds_test"]["methods"]["ekf"]
    assert fc["clean_2hz"]["over_clean"] == pytest.approx(1.0) and fc["fleet"]["minADE"] > fc["clean_2hz"]["minADE"]
    # the anchor error: none on the noiseless classes; the fleet feed's 1 m noise is ~1.25 m as reported (σ√(π/2)),
    # and the EKF's filtering over the history takes some of it off
    anchor = res["feeds_test"]["anchor"]
    assert anchor["clean_2hz"]["reported_m"] == pytest.approx(0.0, abs=1e-6)
    assert anchor["1hz"]["reported_m"] == pytest.approx(0.0, abs=1e-6)
    assert 0.6 < anchor["fleet"]["reported_m"] < 2.0
    assert anchor["fleet"]["filtered_m"] < anchor["fleet"]["reported_m"]
    assert anchor["fleet"]["anchor_m"] == pytest.approx(anchor["fleet"]["reported_m"], abs=1e-3)  # cpu96v2: as reported
    floor = res["feeds_test"]["fleet_floor_over_clean"]["mtp_m5"]
    best = min(anchor["fleet"]["filtered_m"], anchor["fleet"]["anchor_m"])  # the better origin at hand
    assert floor == pytest.approx(best / res["feeds_test"]["methods"]["mtp_m5"]["clean_2hz"]["minADE"])
    assert res["checks"]["test: fleet feed position floor / clean 2 Hz"]["value"] == floor
    assert "newest position off the truth" in (tmp_path / "evaluation.md").read_text()
    st = res["stability"]["perturbation"]
    assert st["translate_1cm"]["endpoint_shift_median_m"] < 0.2 and 0.0 <= st["rotate_1mrad"]["top_mode_flips"] <= 1.0
    assert res["stability"]["consecutive"]["pairs"] > 10
    assert {"test: minADE / EKF", "real: miss rate", "perturbation rotate_1mrad: top-mode flips",
            "test: fleet feed position floor / clean 2 Hz"} <= set(res["checks"])
    md = (tmp_path / "evaluation.md").read_text()
    for section in ("## Targets", "### Per place", "### Per input-quality class", "## Calibration", "## Stability",
                    "## Real-geometry set"):
        assert section in md
    measured_line = md.splitlines()[2]  # when, on what, by which command: every figure below carries it
    assert measured_line.startswith("Measured 20") and "CPU cores" in measured_line and "evaluate" in measured_line
    assert (tmp_path / "reliability.png").stat().st_size > 1000 and (tmp_path / "evaluation_table.png").is_file()
    assert json.loads((tmp_path / "evaluation.json").read_text())["checks"] == res["checks"]


def test_evaluate_a_val_split_scores_the_same_samples(tdata: Path, tmp_path: Path) -> None:
    """``--split val``: the same samples cut into a val split score as they do in test, and the report says which."""
    import shutil

    root = tmp_path / "as-val"
    shutil.copytree(tdata / "maps", root / "maps")
    sites = load_maps_dir(root / "maps")
    read = read_tracks(tdata / "tracks.csv", projections={k: v.projection for k, v in sites.items()})
    build_samples(read, root / "maps", root / "samples", preset="cpu96v2", seed=0, progress=False, all_in="val",
                  cfg=ExtractConfig(feeds=FeedMix(share=0.3)))
    models = {"mtp_m5": tdata / "tiny.pt"}
    as_test = evaluate(tdata, "cpu96v2", models, tmp_path / "t")
    as_val = evaluate(root, "cpu96v2", models, tmp_path / "v", split="val")
    assert as_val["split"] == "val" and as_test["split"] == "test"
    assert [r["minADE"] for r in as_val["test"]["rows"]] == pytest.approx([r["minADE"] for r in as_test["test"]["rows"]])
    md = (tmp_path / "v" / "evaluation.md").read_text()
    assert "## Val split of as-val" in md and "## Generated test sites" not in md
    with pytest.raises(ValueError):
        evaluate(tdata, "cpu96v2", models, tmp_path / "none", split="val")  # tdata has no val split
