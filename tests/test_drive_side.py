"""Drive-side canonicalisation (service.drive_side): the mirror is exact, and the service applies it per site."""

from __future__ import annotations

import json
import math
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import cv2
import numpy as np
import pytest
from conftest import map_doc, write_map
from service_helpers import REPO, AppClient, body, fixture_metadata, road_agent, write_fixture_model
from shapely.affinity import scale
from shapely.geometry import Polygon, box

from service.api import create_app
from service.drive_side import (
    check_mirrorable,
    mirror_agent_xy,
    mirror_rasters,
    mirror_rasters_inplace,
    mirror_states,
    needs_mirror,
)
from service.history import resample
from service.maps import load_site_map
from service.raster import PRESETS, RasterSpec, rasterize
from service.settings import Settings


def test_needs_mirror() -> None:
    assert not needs_mirror("left", None) and not needs_mirror("right", None)
    assert needs_mirror("left", "right") and needs_mirror("right", "left")
    assert not needs_mirror("left", "left") and not needs_mirror("right", "right")
    with pytest.raises(ValueError, match="'middle'"):
        needs_mirror("middle", "right")


def test_mirror_functions_are_involutions() -> None:
    rng = np.random.default_rng(0)
    r = rng.integers(0, 256, size=(3, 8, 8, 3), dtype=np.uint8)
    m = mirror_rasters(r)
    assert (m[:, :, 0] == r[:, :, 7]).all() and (mirror_rasters(m) == r).all()
    where = np.array([True, False, True])
    mw = mirror_rasters(r, where)
    assert (mw[1] == r[1]).all() and (mw[0] == m[0]).all() and (mw[2] == m[2]).all()
    buf = r.copy()
    mirror_rasters_inplace(buf)
    assert (buf == m).all()
    s = np.array([[5.0, 0.3, 0.1], [2.0, -0.2, -0.05]], dtype=np.float32)
    assert mirror_states(s).tolist() == [[5.0, 0.30000001192092896, -0.10000000149011612], [2.0, -0.20000000298023224,
                                                                                          0.05000000074505806]]
    assert mirror_states(s, np.array([False, True]))[0, 2] == s[0, 2]
    t = rng.normal(size=(2, 3, 4, 2))
    mt = mirror_agent_xy(t)
    assert (mt[..., 0] == t[..., 0]).all() and (mt[..., 1] == -t[..., 1]).all()
    assert (mirror_agent_xy(t, np.array([False, True]))[0] == t[0]).all()


def test_check_mirrorable() -> None:
    for spec in PRESETS.values():
        check_mirrorable(spec)
    off = RasterSpec(name="off", size_px=32, pixel_size_m=1.0, agent_px=(10.0, 8.0), history_steps=6,
                     history_step_s=0.5, fade_delta=0.1)
    with pytest.raises(ValueError, match="size_px / 2"):
        check_mirrorable(off)


def _world(tmp_path: Path, sign: float) -> tuple[Any, Any]:
    """An asymmetric site (a road along +x, a pad and a side road on its left, a berm on its right) and a curving
    history ending at the origin heading +x; ``sign`` = −1 mirrors both across the x axis (y → −y)."""
    # edges off the pixel grid (no sampling ties): the mirror is then exact up to rounding on the edges
    road = box(-80.3, -6.27, 80.3, 5.81)
    pad = box(-10.33, 5.5, 30.21, 40.37)
    side = Polygon([(40.13, 5.5), (52.29, 5.5), (70.37, 70.21), (58.19, 70.21)])
    berm = box(-30.37, -5.21, 10.29, -2.73)
    drivable, non = [road, pad, side], [berm]
    if sign < 0:
        drivable = [scale(p, 1.0, -1.0, origin=(0, 0)) for p in drivable]
        non = [scale(p, 1.0, -1.0, origin=(0, 0)) for p in non]
    site = load_site_map(write_map(tmp_path, map_doc(drivable, non, site_id=f"w{int(sign)}".replace("-", "m"))))
    t = np.arange(6) * 0.5
    heading = 0.3 * (1 - t / 2.5)  # turning right towards the origin
    x = -20 + 8 * t
    y = sign * 0.6 * (2.5 - t) ** 2
    x[-1], y[-1] = 0.0, 0.0
    hist = resample(t, x, y, sign * heading, np.full(6, 8.0), np.zeros(6), sign * np.full(6, -0.12))
    return site, hist


@pytest.mark.parametrize("preset", ["cpu96", "cpu128", "paper", "cpu96v2"])
def test_column_flip_is_the_mirrored_world(tmp_path: Path, preset: str) -> None:
    spec = PRESETS[preset]
    site, hist = _world(tmp_path, 1.0)
    site_m, hist_m = _world(tmp_path, -1.0)
    a = rasterize(site, hist, (12.0, 6.0), spec)
    b = rasterize(site_m, hist_m, (12.0, 6.0), spec)
    assert (a != mirror_rasters(a[None])[0]).any(), "the scene must be asymmetric for the test to mean anything"
    flipped = mirror_rasters(a[None])[0]
    # v2 edge pixels hold fractions: the mirrored world's 0.5 m site bitmap sits on another grid, so allow small levels
    tol = 0 if spec.version == 1 else 8
    diff = (np.abs(flipped.astype(int) - b.astype(int)) > tol).any(axis=-1)
    assert diff.mean() < 0.01, f"{diff.mean():.2%} of pixels differ between the flipped raster and the mirrored world"
    # and only where rounding can tell them apart: on an edge (ground/berm or a history box) of the mirrored world
    k3 = np.ones((3, 3), np.uint8)
    edges = (cv2.dilate(b, k3) != cv2.erode(b, k3)).any(axis=-1).astype(np.uint8)  # a pixel next to a different one
    near_edge = cv2.dilate(edges, k3) > 0
    assert not (diff & ~near_edge).any(), f"{int((diff & ~near_edge).sum())} differing pixels away from any edge"
    red = (a[..., 0] > 0) & (a[..., 1] == 0)
    assert red.sum() > 10  # the history boxes are drawn


# ----------------------------------------------------------------------------- the service


@pytest.fixture(scope="module")
def right_model(tmp_path_factory: pytest.TempPathFactory) -> Path:
    d = tmp_path_factory.mktemp("ds")
    return write_fixture_model(d / "right.onnx", metadata=fixture_metadata(drive_side="right"))


def _maps(tmp: Path, side: str) -> Path:
    doc = json.loads((REPO / "maps" / "demo-pit.geojson").read_text())
    doc["site"]["drive_side"] = side
    d = tmp / side
    d.mkdir()
    (d / "demo-pit.geojson").write_text(json.dumps(doc))
    return d


@pytest.fixture(scope="module")
def clients(right_model: Path, tmp_path_factory: pytest.TempPathFactory) -> Iterator[dict[str, AppClient]]:
    tmp = tmp_path_factory.mktemp("dsmaps")
    out = {side: AppClient(create_app(Settings(model_path=right_model, maps_dir=_maps(tmp, side), access_log=False,
                                               warmup_runs=1)))
           for side in ("right", "left")}
    yield out
    for c in out.values():
        c.close()


def _lateral(pred: dict[str, Any], agent: dict[str, Any]) -> list[float]:
    """Each mode's final lateral offset (m, + left of the newest heading), modes in response order."""
    newest = agent["history"][-1]
    h = newest["heading"]
    out = []
    for m in pred["modes"]:
        end = m["trajectory"][-1]
        dx, dy = end["x"] - newest["x"], end["y"] - newest["y"]
        out.append(-math.sin(h) * dx + math.cos(h) * dy)
    return out


def test_service_mirrors_for_the_other_drive_side(clients: dict[str, AppClient]) -> None:
    agent = road_agent("haul-1", 0.0)
    lat = {}
    for side, c in clients.items():
        r = c.post("/predict", body([agent], filter_non_drivable=False))
        assert r.status_code == 200, r.text
        lat[side] = _lateral(r.json()["predictions"][0], agent)
    # the fixture model's mode 1 drifts left and mode 2 right (agent frame); probabilities keep that order
    assert lat["right"][1] > 1.0 and lat["right"][2] < -1.0
    # on a left-hand site the model saw the mirrored world, so its left drift is a right drift in the real one
    assert lat["left"][1] == pytest.approx(-lat["right"][1], abs=0.01)
    assert lat["left"][2] == pytest.approx(-lat["right"][2], abs=0.01)
    assert lat["left"][0] == pytest.approx(lat["right"][0], abs=0.01)
    doc = clients["left"].get("/v1/model").json()
    assert doc["drive_side"] == "right"


def test_render_shows_the_real_world(clients: dict[str, AppClient]) -> None:
    imgs = {}
    for side, c in clients.items():
        r = c.post("/v1/render", body([road_agent("haul-1", -225.0)]))
        assert r.status_code == 200
        imgs[side] = cv2.imdecode(np.frombuffer(r.content, np.uint8), cv2.IMREAD_COLOR)
    a, b = imgs["right"].astype(int), imgs["left"].astype(int)
    # the same background (ground and history) on both; only the drawn modes differ, and they do
    same = (np.abs(a - b).max(axis=-1) == 0).mean()
    assert same > 0.9, f"only {same:.1%} of the render agrees: the left-hand render is mirrored"
    assert same < 1.0


# ----------------------------------------------------------------------------- training and evaluation


def _two_side_samples(tmp_path: Path, with_meta: bool = True) -> Path:
    """Fake samples (test_train's) with two sites per split: index 0 right-hand, index 1 left-hand."""
    from test_train import write_fake_samples

    folder = write_fake_samples(tmp_path / "data" / "samples" / "test32", {"train": 48, "val": 16, "test": 8})
    meta = json.loads((folder / "meta.json").read_text())
    meta["sites"] = {split: [f"{split}-r", f"{split}-l"] for split in ("train", "val", "test")}
    if with_meta:
        meta["drive_side"] = {f"{split}-{c}": ("right" if c == "r" else "left") for split in ("train", "val", "test")
                              for c in "rl"}
    (folder / "meta.json").write_text(json.dumps(meta))
    for split in ("train", "val", "test"):
        with np.load(folder / f"{split}.npz") as z:
            arrays = {k: z[k] for k in z.files}
        arrays["site"] = (np.arange(len(arrays["state"])) % 2).astype(np.int16)
        np.savez(folder / f"{split}.npz", **arrays)  # type: ignore[arg-type]
    return folder


def test_sample_set_drive_sides(tmp_path: Path) -> None:
    from model_export.data.samples import SampleSet, model_inputs

    folder = _two_side_samples(tmp_path)
    ds = SampleSet.load(folder, "train")
    assert ds.site_drive_sides() == ["right", "left"]
    assert ds.mirror_mask(None) is None
    mask = ds.mirror_mask("right")
    assert mask is not None and mask.tolist() == [i % 2 == 1 for i in range(48)]
    left = ds.mirror_mask("left")
    assert left is not None and (left == ~mask).all()
    idx = np.arange(4)
    r, s, m = model_inputs(ds, idx, mask)
    assert m is not None and m.tolist() == [False, True, False, True]
    assert (r[0] == ds.rasters[0]).all() and (r[1] == ds.rasters[1][:, ::-1]).all()
    assert s[1, 2] == -ds.arrays["state"][1, 2] and s[0, 2] == ds.arrays["state"][0, 2] and s.dtype == np.float32
    # samples built before meta.json named drive sides: the dataset's maps say
    folder2 = _two_side_samples(tmp_path / "old", with_meta=False)
    ds2 = SampleSet.load(folder2, "val")
    with pytest.raises(ValueError, match="drive side of site 'val-r'"):
        ds2.site_drive_sides()
    maps = folder2.parent.parent / "maps"
    maps.mkdir()
    for name, side in (("val-r", "right"), ("val-l", "left")):
        (maps / f"{name}.geojson").write_text(json.dumps({"type": "FeatureCollection", "site": {"drive_side": side}}))
    assert ds2.site_drive_sides() == ["right", "left"]


@pytest.mark.slow  # trains and exports a model
def test_training_for_one_drive_side(tmp_path: Path) -> None:
    import torch

    from model_export.data.samples import SampleSet
    from model_export.evaluation.evaluate import predict
    from model_export.training.network import load_checkpoint
    from model_export.training.train import TrainConfig, get_batch, train

    folder = _two_side_samples(tmp_path)
    ds = SampleSet.load(folder, "train")
    mask = ds.mirror_mask("right")
    _, st, fut = get_batch(ds, np.arange(4), mask)
    assert torch.equal(fut[1, :, 1], -torch.from_numpy(ds.arrays["future"][1, :, 1]))
    assert torch.equal(fut[0], torch.from_numpy(ds.arrays["future"][0]))
    assert st[1, 2].item() == -float(ds.arrays["state"][1, 2])

    out = tmp_path / "run"
    cfg = TrainConfig(data=str(folder), out=str(out), modes=2, width_mult=0.25, hidden=32, batch=16, epochs=1,
                      budget_min=None, threads=1, progress=False, drive_side="right")
    train(cfg)
    model, mcfg, extra = load_checkpoint(out / "last.pt")
    assert mcfg.drive_side == "right" and extra["train_config"]["drive_side"] == "right"
    # the state normalisation is taken on the canonical (mirrored) states
    st_all = ds.arrays["state"].astype(np.float64).copy()
    st_all[mask, 2] *= -1
    assert mcfg.state_mean[2] == pytest.approx(st_all[:, 2].mean())
    # predict feeds left-hand samples mirrored and mirrors the outputs back
    test = SampleSet.load(folder, "test")
    t_model, _ = predict(model, test)
    t_raw, _ = predict(model, test, drive_side=None)
    assert np.allclose(t_model[0::2], t_raw[0::2])
    assert not np.allclose(t_model[1::2], t_raw[1::2])
    mirrored_in = SampleSet(test.split, test.spec, test.meta, {**test.arrays, "state": test.arrays["state"] * [1, 1, -1]},
                            np.ascontiguousarray(test.rasters[:, :, ::-1]), test.folder)
    t_flip, _ = predict(model, mirrored_in, drive_side=None)
    assert np.allclose(t_model[1::2, ..., 0], t_flip[1::2, ..., 0], atol=1e-5)
    assert np.allclose(t_model[1::2, ..., 1], -t_flip[1::2, ..., 1], atol=1e-5)
    with pytest.raises(ValueError, match="drive_side"):
        train(TrainConfig(**{**cfg.__dict__, "drive_side": None}), resume=True)

    # export: the metadata carries the drive side, and the report's minADE is the service's (canonicalised) one
    from model_export import export
    from model_export.evaluation import metrics
    from service.model import load_model

    onnx_path, report = tmp_path / "m.onnx", tmp_path / "export.json"
    assert export.main(["--checkpoint", str(out / "last.pt"), "--data", str(folder), "--out", str(onnx_path),
                        "--report", str(report), "--parity-samples", "8"]) == 0
    lm = load_model(onnx_path)
    assert lm.metadata.drive_side == "right" and lm.metadata.network["drive_side"] == "right"
    rep = json.loads(report.read_text())
    gt = test.arrays["future"].astype(np.float64)
    assert rep["fp32"]["min_ade_test"] == pytest.approx(float(metrics.min_ade(t_model.astype(np.float64), gt).mean()), abs=1e-4)
    # the base checkpoint beside the file: the exported weights, tied to the file by its hash, no optimizer
    from model_export.training.network import load_checkpoint as load_ckpt

    base, base_cfg, base_extra = load_ckpt(export.base_checkpoint_path(onnx_path))
    assert base_extra["onnx_sha256"] == lm.sha256 and "optimizer" not in base_extra
    assert base_extra["served_drive_side"] == "right" and rep["base_checkpoint"]["path"] == str(onnx_path.with_suffix(".pt"))
    with pytest.raises(SystemExit, match="trained for right"):
        export.main(["--checkpoint", str(out / "last.pt"), "--data", str(folder), "--out", str(tmp_path / "x.onnx"),
                     "--report", str(report), "--drive-side", "left"])
