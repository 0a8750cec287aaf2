"""The agent frame's anchor (``RasterSpec.anchor``): the dead-reckoned newest position, and that the rasterizer, the
service's intake, the sample builder and the re-cut of a dataset all take the frame from the same function."""

from __future__ import annotations

import json
import math
from pathlib import Path

import numpy as np
import pytest
from service_helpers import REPO
from shapely.geometry import box

from model_export.data.dataset import ExtractConfig, build_samples, extract_samples, render_split, sample_history
from model_export.data.feeds import FeedMix
from model_export.data.recut import recut
from model_export.data.samples import SampleSet
from model_export.world.tracks_io import write_tracks
from service.geometry import site_to_agent_batch
from service.history import ResampledHistory, anchored, dead_reckoned_position, resample
from service.intake import intake, parse_request
from service.maps import load_maps_dir, load_site_map
from service.raster import RasterSpec, get_preset, rasterize
from tests.conftest import map_doc, write_map

V2, V3 = get_preset("cpu96v2"), get_preset("cpu96v3")


def _arc(n: int = 6, v_mps: float = 8.0, yaw_rate: float = 0.0, dt: float = 0.5, noise_m: float = 0.0,
         rng: np.random.Generator | None = None) -> ResampledHistory:
    """A history on a circle (a line for yaw rate 0) at constant speed, positions exact or with white noise."""
    t = dt * np.arange(n, dtype=np.float64)
    heading = 0.3 + yaw_rate * t
    if yaw_rate:
        x = v_mps / yaw_rate * (np.sin(heading) - math.sin(0.3))
        y = -v_mps / yaw_rate * (np.cos(heading) - math.cos(0.3))
    else:
        x, y = v_mps * t * math.cos(0.3), v_mps * t * math.sin(0.3)
    if noise_m:
        assert rng is not None
        x, y = x + rng.normal(0, noise_m, n), y + rng.normal(0, noise_m, n)
    return resample(t, x + 100.0, y - 50.0, heading, np.full(n, v_mps), steps=n, step_s=dt)


def test_clean_histories_keep_their_newest_position() -> None:
    line = _arc()
    assert dead_reckoned_position(line) == pytest.approx(line.newest_pose[:2], abs=1e-9)
    turn = _arc(yaw_rate=0.25)  # a 32 m radius turn at 8 m/s: the trapezoid's error only
    assert math.dist(dead_reckoned_position(turn), turn.newest_pose[:2]) < 0.02
    one = _arc(n=1)
    assert dead_reckoned_position(one) == one.newest_pose[:2]


def test_noisy_newest_position_is_averaged() -> None:
    """White position noise of σ per state: the dead-reckoned anchor's error is about σ/√n, the newest fix's σ."""
    rng = np.random.default_rng(0)
    err_new, err_dr = [], []
    for _ in range(400):
        clean, noisy = _arc(yaw_rate=0.1), _arc(yaw_rate=0.1, noise_m=1.0, rng=rng)
        err_new.append(math.dist(noisy.newest_pose[:2], clean.newest_pose[:2]))
        err_dr.append(math.dist(dead_reckoned_position(noisy), clean.newest_pose[:2]))
    rms_new, rms_dr = math.sqrt(np.mean(np.square(err_new))), math.sqrt(np.mean(np.square(err_dr)))
    assert rms_new == pytest.approx(math.sqrt(2), rel=0.1)
    assert rms_dr == pytest.approx(math.sqrt(2 / 6), rel=0.15)


def test_anchored_moves_only_the_newest_position_once() -> None:
    h = _arc(noise_m=1.0, rng=np.random.default_rng(1))
    a = anchored(h, "dead_reckoned")
    assert a.anchor == "dead_reckoned" and h.anchor == "newest"
    assert (a.x[-1], a.y[-1]) == pytest.approx(dead_reckoned_position(h))
    np.testing.assert_array_equal(a.x[:-1], h.x[:-1])
    np.testing.assert_array_equal(a.heading, h.heading)
    assert anchored(a, "dead_reckoned") is a and anchored(h, "newest") is h
    assert a.reckoned_newest_weight == pytest.approx(1 / 6) and h.reckoned_newest_weight == 1.0  # the newest's share
    with pytest.raises(ValueError, match="re-anchored 'newest'"):
        anchored(a, "newest")
    with pytest.raises(ValueError, match="'centroid' is not one of"):
        anchored(h, "centroid")


def test_spec_anchor_is_validated_and_defaults_to_newest() -> None:
    doc = V2.model_dump(mode="json")
    doc.pop("anchor")
    assert RasterSpec.model_validate(doc).anchor == "newest"  # a model file from before the anchor existed
    with pytest.raises(ValueError, match="anchor"):
        RasterSpec.model_validate({**doc, "anchor": "centroid"})
    assert V3.model_copy(update={"anchor": "newest", "name": "cpu96v2"}) == V2  # v3 draws as v2, elsewhere centred


def test_rasterizer_centres_on_the_anchor() -> None:
    site = load_site_map(Path(REPO) / "maps" / "demo-pit.geojson")
    h = _arc(noise_m=1.0, rng=np.random.default_rng(2))
    h = ResampledHistory(h.t, h.x - 350.0, h.y + 45.0, h.heading, h.speed, h.accel, h.yaw_rate)  # on the demo road
    a = anchored(h, "dead_reckoned")
    v3 = rasterize(site, h, (9.0, 4.0), V3)
    np.testing.assert_array_equal(v3, rasterize(site, a, (9.0, 4.0), V3))  # given anchored or not: the same image
    # the same as drawing, with the reported anchor, a history whose newest position is the dead-reckoned one
    moved = ResampledHistory(a.t, a.x, a.y, a.heading, a.speed, a.accel, a.yaw_rate)
    np.testing.assert_array_equal(v3, rasterize(site, moved, (9.0, 4.0), V2))
    assert not np.array_equal(v3, rasterize(site, h, (9.0, 4.0), V2))


def test_intake_takes_the_frame_from_the_anchor() -> None:
    site = load_site_map(Path(REPO) / "maps" / "demo-pit.geojson")
    rng = np.random.default_rng(3)
    xs, ys = -350.0 + 8.0 * np.arange(6) * 0.5 + rng.normal(0, 1, 6), -5.0 + rng.normal(0, 1, 6)
    hist = [{"t": 0.5 * i, "x": float(xs[i]), "y": float(ys[i]), "heading": 0.0, "speed": 8.0} for i in range(6)]
    req = parse_request(json.dumps({"site_id": "demo-pit", "agents": [{"agent_id": "a", "history": hist}]}).encode())
    kw = dict(max_history_states=100, max_gap_s=2.0, bounds_margin_m=50.0)
    reported, dr = intake(req, site, V2, **kw), intake(req, site, V3, **kw)  # type: ignore[arg-type]
    assert reported.poses[0, :2] == pytest.approx([xs[-1], ys[-1]])
    assert dr.poses[0, :2] == pytest.approx(dead_reckoned_position(reported.histories[0]))
    assert dr.poses[0, 2] == reported.poses[0, 2]


def _noisy_tracks(sites: str, n: int = 200) -> dict[str, np.ndarray]:
    parts = []
    for i, s in enumerate(sites):
        t = np.arange(n) * 0.1
        rng = np.random.default_rng(i)
        parts.append({
            "site_id": np.array([s] * n), "track_id": np.full(n, i), "t": t,
            "x": 8.0 * t - 150.0 + rng.normal(0, 0.05, n), "y": rng.normal(0, 0.05, n), "heading": np.zeros(n),
            "speed": np.full(n, 8.0), "accel": np.zeros(n), "yaw_rate": np.zeros(n), "length": np.full(n, 9.0),
            "width": np.full(n, 4.0), "vehicle_type": np.array(["pickup"] * n)})
    return {k: np.concatenate([p[k] for p in parts]) for k in parts[0]}


def _dataset(root: Path, share: float) -> Path:
    maps = root / "maps"
    maps.mkdir(parents=True)
    for s in "abc":
        write_map(maps, map_doc([box(-200, -15, 200, 15)], site_id=s))
    write_tracks(_noisy_tracks("abc"), root / "tracks.parquet")
    from model_export.world.tracks_io import read_tracks

    cols = read_tracks(root / "tracks.parquet")
    build_samples(cols, maps, root / "samples", preset="cpu96v2", seed=5, progress=False,
                  cfg=ExtractConfig(feeds=FeedMix(share=share), feed_seed=5))
    (root / "manifest.json").write_text(json.dumps({"degraded_share": share, "tracks_file": "tracks.parquet",
                                                    "samples": {"cpu96v2": "samples/cpu96v2"}}))
    return root


def test_samples_and_their_recut_share_the_windows_and_move_the_frame(tmp_path: Path) -> None:
    data = _dataset(tmp_path / "d", share=0.5)
    recut(data, "cpu96v3", progress=False)
    assert json.loads((data / "manifest.json").read_text())["samples"] == {"cpu96v2": "samples/cpu96v2",
                                                                          "cpu96v3": "samples/cpu96v3"}
    moved = 0
    for split in ("train", "val", "test"):
        old, new = SampleSet.load(data / "samples" / "cpu96v2", split), SampleSet.load(data / "samples" / "cpu96v3", split)
        assert new.spec == V3 and len(new) == len(old)
        np.testing.assert_array_equal(new.arrays["history"], old.arrays["history"])  # as reported, for the baselines
        for i in range(len(new)):
            h = sample_history(new.arrays, i)
            assert tuple(new.arrays["pose"][i]) == pytest.approx(anchored(h, "dead_reckoned").newest_pose, abs=1e-3)
        # the future is the same ground truth, expressed in the anchored frame
        np.testing.assert_allclose(site_to_agent_batch(new.arrays["future_site"], new.arrays["pose"]),
                                   new.arrays["future"], atol=1e-3)
        moved += int(np.sum(np.hypot(*(new.arrays["pose"] - old.arrays["pose"])[:, :2].T) > 0.05))
    assert moved > 0  # degraded histories' anchors move by decimetres


def test_recut_refuses_other_settings_and_mismatched_anchors(tmp_path: Path) -> None:
    data = _dataset(tmp_path / "d", share=0.5)
    m = json.loads((data / "manifest.json").read_text())
    (data / "manifest.json").write_text(json.dumps({**m, "degraded_share": 0.0}))
    with pytest.raises(ValueError, match="differs from samples/cpu96v2"):
        recut(data, "cpu96v3", progress=False)
    with pytest.raises(ValueError, match="is the source itself"):
        recut(data, "cpu96v2", progress=False)
    raw = extract_samples(_noisy_tracks("a"), ExtractConfig())
    with pytest.raises(ValueError, match="cut with anchor 'newest' cannot be drawn with preset 'cpu96v3'"):
        render_split(raw, {}, V3, tmp_path / "r.u8", progress=False)


def test_baseline_figures_do_not_depend_on_the_anchor(tmp_path: Path) -> None:
    """The predictability figures (issue 12's calibration) score the physics baselines in each sample's own frame:
    cut for the dead-reckoned anchor, the same windows give the same EKF figures (the filter starts from the reported
    states, whatever the frame); constant velocity starts at the frame's origin, so its figure moves with it."""
    from model_export.world.predictability import figures

    data = _dataset(tmp_path / "d", share=0.5)
    recut(data, "cpu96v3", progress=False)
    old, new = (SampleSet.load(data / "samples" / p, "train").arrays for p in ("cpu96v2", "cpu96v3"))
    assert np.abs(new["pose"][:, :2] - old["pose"][:, :2]).max() > 0.05
    near = np.ones(len(old["t"]), dtype=bool)
    a, b = figures(old, near), figures(new, near)
    for key in ("ekf_ade_m", "ekf_fde_m"):
        assert b[key] == pytest.approx(a[key], abs=1e-4), key
    assert b["cv_ade_m"] != pytest.approx(a["cv_ade_m"], abs=1e-4)


V4 = get_preset("cpu96v4")


def _feed(n_s: float, rate_hz: float, noise_m: float, rng: np.random.Generator, yaw_rate: float = 0.1,
          v_mps: float = 8.0) -> tuple[np.ndarray, ...]:
    """``n_s`` seconds of a constant-speed turn reported at ``rate_hz`` with white position noise: (t, x, y, heading,
    speed) as reported, and the true newest (x, y)."""
    t = np.arange(0.0, n_s + 1e-9, 1.0 / rate_hz)
    heading = 0.3 + yaw_rate * t
    x = v_mps / yaw_rate * (np.sin(heading) - math.sin(0.3))
    y = -v_mps / yaw_rate * (np.cos(heading) - math.cos(0.3))
    truth = np.array([x[-1], y[-1]])
    return t, x + rng.normal(0, noise_m, len(t)), y + rng.normal(0, noise_m, len(t)), heading, np.full(len(t), v_mps), truth


def test_raw_window_anchor_averages_every_reported_state_of_its_window() -> None:
    from service.history import RAW_ANCHOR_WINDOWS_S, dead_reckoned_raw

    assert RAW_ANCHOR_WINDOWS_S["dead_reckoned_8s"] == 8.0 and V4.anchor == "dead_reckoned_8s"
    rng = np.random.default_rng(4)
    t, x, y, hd, sp, truth = _feed(20.0, 10.0, 0.0, rng)
    rx, ry, n = dead_reckoned_raw(t, x, y, hd, sp, 8.0)  # clean 10 Hz: the newest position, 81 states averaged
    assert n == 81 and math.dist((rx, ry), truth) < 0.01
    err_grid, err_raw = [], []
    for _ in range(300):  # a 1 Hz feed with 1 m noise per axis: about 9 fixes in 8 s against about 3 on the grid
        t, x, y, hd, sp, truth = _feed(12.0, 1.0, 1.0, rng)
        h = resample(t, x, y, hd, sp, steps=6, step_s=0.5, anchor="dead_reckoned_8s")
        assert h.reckoned_anchor == "dead_reckoned_8s" and h.reckoned_newest_weight == pytest.approx(1 / 9)
        err_raw.append(math.dist(anchored(h, "dead_reckoned_8s").newest_pose[:2], truth))
        err_grid.append(math.dist(anchored(h, "dead_reckoned").newest_pose[:2], truth))
        # the grid and the rest of the history do not depend on the anchor asked for
        np.testing.assert_array_equal(h.x, resample(t, x, y, hd, sp, steps=6, step_s=0.5).x)
    assert np.mean(err_raw) < 0.75 * np.mean(err_grid)
    assert np.mean(err_raw) == pytest.approx(1.2533 / 3, rel=0.15)  # σ√(π/2)/√9


def test_raw_window_anchor_needs_the_reported_states() -> None:
    t, x, y, hd, sp, _ = _feed(10.0, 2.0, 0.0, np.random.default_rng(5))
    plain = resample(t, x, y, hd, sp)
    with pytest.raises(ValueError, match="resample the history with anchor='dead_reckoned_8s'"):
        anchored(plain, "dead_reckoned_8s")
    with pytest.raises(ValueError, match="'centroid' is not one of"):
        resample(t, x, y, hd, sp, anchor="centroid")
    a = anchored(resample(t, x, y, hd, sp, anchor="dead_reckoned_8s"), "dead_reckoned_8s")
    assert anchored(a, "dead_reckoned_8s") is a
    with pytest.raises(ValueError, match="re-anchored 'dead_reckoned'"):
        anchored(a, "dead_reckoned")


def test_intake_and_samples_take_the_raw_window_anchor(tmp_path: Path) -> None:
    site = load_site_map(Path(REPO) / "maps" / "demo-pit.geojson")
    rng = np.random.default_rng(6)
    n = 10  # 1 Hz over 9 s, 1 m noise, along the demo road
    xs, ys = -380.0 + 8.0 * np.arange(n) + rng.normal(0, 1, n), -5.0 + rng.normal(0, 1, n)
    hist = [{"t": float(i), "x": float(xs[i]), "y": float(ys[i]), "heading": 0.0, "speed": 8.0} for i in range(n)]
    req = parse_request(json.dumps({"site_id": "demo-pit", "agents": [{"agent_id": "a", "history": hist}]}).encode())
    kw = dict(max_history_states=100, max_gap_s=2.0, bounds_margin_m=50.0)
    v3, v4 = intake(req, site, V3, **kw), intake(req, site, V4, **kw)  # type: ignore[arg-type]
    from service.history import dead_reckoned_raw

    want = dead_reckoned_raw(*(np.array([s[k] for s in hist], float) for k in ("t", "x", "y", "heading", "speed")), 8.0)
    assert v4.poses[0, :2] == pytest.approx(want[:2]) and want[2] == 9
    assert abs(v4.poses[0, 0] - v3.poses[0, 0]) > 1e-3  # 9 fixes averaged, not the grid's
    # several agents are reckoned in one pass: the same origins as each alone
    many = [{"agent_id": f"a{k}", "history": [{**s, "x": s["x"] + 20.0 * k} for s in hist[k:]]} for k in range(3)]
    req3 = parse_request(json.dumps({"site_id": "demo-pit", "agents": many}).encode())
    v4many = intake(req3, site, V4, **kw)  # type: ignore[arg-type]
    for k in range(3):
        alone = parse_request(json.dumps({"site_id": "demo-pit", "agents": [many[k]]}).encode())
        assert v4many.poses[k] == pytest.approx(intake(alone, site, V4, **kw).poses[0], abs=1e-9)  # type: ignore[arg-type]
    # the sample builder: clean samples keep their newest position, degraded ones average 8 s of feed
    data = _dataset(tmp_path / "d", share=0.5)
    recut(data, "cpu96v4", progress=False)
    sites = load_maps_dir(data / "maps")
    for split in ("train", "test"):
        new = SampleSet.load(data / "samples" / "cpu96v4", split)
        src = SampleSet.load(data / "samples" / "cpu96v2", split)
        assert new.spec == V4 and len(new) == len(src)
        deg = new.arrays["degraded"].astype(bool)
        assert deg.any() and (~deg).any()
        np.testing.assert_array_equal(new.arrays["history"][~deg], src.arrays["history"][~deg])
        w = new.arrays["anchor_weight"]
        full = new.arrays["t"] >= 8.0  # tracks start at t = 0: 8 s of track before the sample
        np.testing.assert_allclose(w[~deg & full], 1 / 81, rtol=1e-6)  # the 10 Hz states of 8 s
        assert np.all((w > 0) & (w <= 1)) and w[deg & full].mean() > 2 / 81  # a feed has fewer
        np.testing.assert_allclose(site_to_agent_batch(new.arrays["future_site"], new.arrays["pose"]),
                                   new.arrays["future"], atol=1e-3)
        # the rasters are centred on the stored anchor: drawn again from the stored history and pose, the same image
        for i in range(0, len(new), max(1, len(new) // 5)):
            h = sample_history(new.arrays, i, "dead_reckoned_8s")
            site = sites[new.meta["sites"][split][int(new.arrays["site"][i])]]
            np.testing.assert_array_equal(rasterize(site, h, (9.0, 4.0), V4), new.rasters[i])


def test_perturbation_moves_the_raw_window_anchor_by_the_newest_states_share(tmp_path: Path) -> None:
    from model_export.evaluation.stability import perturbed

    data = _dataset(tmp_path / "d", share=0.5)
    recut(data, "cpu96v4", progress=False)
    ds = SampleSet.load(data / "samples" / "cpu96v4", "test")
    sites = load_maps_dir(data / "maps")
    idx = np.arange(min(len(ds), 12), dtype=np.int64)
    dxy = np.tile([0.01, -0.02], (len(idx), 1))
    moved = perturbed(ds, sites, list(ds.meta["sites"]["test"]), idx, dxy, 0.0)
    w = ds.arrays["anchor_weight"][idx].astype(np.float64)[:, None]
    np.testing.assert_allclose(moved.arrays["pose"][:, :2] - ds.arrays["pose"][idx, :2], w * dxy, atol=1e-9)
    unmoved = perturbed(ds, sites, list(ds.meta["sites"]["test"]), idx, np.zeros_like(dxy), 0.0)
    np.testing.assert_array_equal(unmoved.rasters, np.asarray(ds.rasters[idx]))  # drawn again: the same images


def test_many_histories_reckoned_at_once_agree_with_each_alone() -> None:
    """The service reckons a request's agents in one pass (``dead_reckoned_many``); the sample builder one at a time
    (``dead_reckoned_raw``): the same origins, against the plain carried-forward mean written out."""
    from service.history import dead_reckoned_many, dead_reckoned_raw

    rng = np.random.default_rng(7)
    hists = []
    for n in (1, 2, 5, 26, 90, 3):
        t = np.cumsum(rng.uniform(0.05, 1.0, n))
        hists.append((t, rng.normal(0, 50, n), rng.normal(0, 50, n), rng.uniform(-9, 9, n), rng.uniform(0, 12, n)))
    xs, ys, ns = dead_reckoned_many(hists, 8.0)
    for k, (t, x, y, hd, sp) in enumerate(hists):
        first = int(np.searchsorted(t, t[-1] - 8.0 - 1e-9))
        vx, vy = sp * np.cos(hd), sp * np.sin(hd)
        carried = [sum(0.5 * (vx[i] + vx[i + 1]) * (t[i + 1] - t[i]) for i in range(j, len(t) - 1)) for j in range(first, len(t))]
        carried_y = [sum(0.5 * (vy[i] + vy[i + 1]) * (t[i + 1] - t[i]) for i in range(j, len(t) - 1)) for j in range(first, len(t))]
        want = (np.mean(x[first:] + carried), np.mean(y[first:] + carried_y), len(t) - first)
        assert (xs[k], ys[k]) == pytest.approx(want[:2], abs=1e-9) and ns[k] == want[2]
        assert dead_reckoned_raw(t, x, y, hd, sp, 8.0) == pytest.approx(want, abs=1e-9)
    one = dead_reckoned_many(hists[3:4], 8.0)
    assert (one[0][0], one[1][0]) == pytest.approx((xs[3], ys[3]), abs=1e-9)


def test_age_weighted_anchor_agrees_with_the_weighted_mean_written_out() -> None:
    """``dead_reckoned_20s_w5s`` (preset cpu96v6): each reported state of the last 20 s carried forward, weighted
    1 / (1 + (age / 5 s)²); many histories at once as each alone; the newest state's share is 1 / the weights' sum."""
    from service.history import RAW_ANCHOR_TAU_S, RAW_ANCHOR_WINDOWS_S, dead_reckoned_many, dead_reckoned_raw

    assert get_preset("cpu96v6").anchor == "dead_reckoned_20s_w5s"
    assert (RAW_ANCHOR_WINDOWS_S["dead_reckoned_20s_w5s"], RAW_ANCHOR_TAU_S["dead_reckoned_20s_w5s"]) == (20.0, 5.0)
    rng = np.random.default_rng(8)
    hists = []
    for n in (1, 2, 7, 40, 300, 4):
        t = np.cumsum(rng.uniform(0.05, 1.0, n))
        hists.append((t, rng.normal(0, 50, n), rng.normal(0, 50, n), rng.uniform(-9, 9, n), rng.uniform(0, 12, n)))
    xs, ys, ws = dead_reckoned_many(hists, 20.0, 5.0)
    for k, (t, x, y, hd, sp) in enumerate(hists):
        first = int(np.searchsorted(t, t[-1] - 20.0 - 1e-9))
        vx, vy = sp * np.cos(hd), sp * np.sin(hd)
        w = 1.0 / (1.0 + ((t[-1] - t[first:]) / 5.0) ** 2)
        cx = [sum(0.5 * (vx[i] + vx[i + 1]) * (t[i + 1] - t[i]) for i in range(j, len(t) - 1)) for j in range(first, len(t))]
        cy = [sum(0.5 * (vy[i] + vy[i + 1]) * (t[i + 1] - t[i]) for i in range(j, len(t) - 1)) for j in range(first, len(t))]
        want = ((w @ (x[first:] + cx)) / w.sum(), (w @ (y[first:] + cy)) / w.sum(), w.sum())
        assert (xs[k], ys[k], ws[k]) == pytest.approx(want, abs=1e-9)
        assert dead_reckoned_raw(t, x, y, hd, sp, 20.0, 5.0) == pytest.approx(want, abs=1e-9)
    h = resample(*hists[3], anchor="dead_reckoned_20s_w5s")
    assert h.reckoned_newest_weight == pytest.approx(1 / ws[3])
    assert anchored(h, "dead_reckoned_20s_w5s").newest_pose[:2] == pytest.approx((xs[3], ys[3]), abs=1e-9)


def test_age_weighted_anchor_is_closer_than_the_8s_mean_on_a_noisy_1hz_feed() -> None:
    """On a 1 Hz feed with 1 m of noise, a heading error of 0.02 rad and a speed error of 0.2 m/s, 20 s weighted by
    age land nearer the truth than the plain mean of 8 s (more fixes; the old ones' carried error counts less), and
    a clean 10 Hz history still gives its newest position back."""
    from service.history import dead_reckoned_raw

    rng = np.random.default_rng(9)
    t, x, y, hd, sp, truth = _feed(30.0, 10.0, 0.0, rng)
    assert math.dist(dead_reckoned_raw(t, x, y, hd, sp, 20.0, 5.0)[:2], truth) < 0.02
    e8, e20 = [], []
    for _ in range(400):
        t, x, y, hd, sp, truth = _feed(25.0, 1.0, 1.0, rng, yaw_rate=float(rng.uniform(-0.1, 0.1)) or 0.01)
        hd = hd + rng.normal(0, 0.02, len(t))
        sp = sp + rng.normal(0, 0.2, len(t))
        e8.append(math.dist(dead_reckoned_raw(t, x, y, hd, sp, 8.0)[:2], truth))
        e20.append(math.dist(dead_reckoned_raw(t, x, y, hd, sp, 20.0, 5.0)[:2], truth))
    assert np.mean(e20) < 0.96 * np.mean(e8)  # 0.500 against 0.535 m with this seed
