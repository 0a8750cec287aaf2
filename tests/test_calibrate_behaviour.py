"""The driver-calibration loop: its overrides reach the simulated drivers and the figures follow them."""
from __future__ import annotations

import dataclasses
import json

import numpy as np
import pytest

from model_export.world import driving
from model_export.world.calibrate_behaviour import apply_overrides, calibrate, main


@pytest.fixture
def restore_driving():  # type: ignore[no-untyped-def]
    """The overrides change module state: put it back after each test."""
    classes, moods, class_moods = dict(driving.VEHICLE_CLASSES), driving.MOODS, dict(driving.CLASS_MOODS)
    mix = dict(driving.DEFAULT_CLASS_MIX)
    yield
    driving.DEFAULT_CLASS_MIX.clear()
    driving.DEFAULT_CLASS_MIX.update(mix)
    driving.VEHICLE_CLASSES.clear()
    driving.VEHICLE_CLASSES.update(classes)
    driving.MOODS = moods
    driving.CLASS_MOODS.clear()
    driving.CLASS_MOODS.update(class_moods)


def test_overrides_set_the_driver_model(restore_driving) -> None:  # type: ignore[no-untyped-def]
    apply_overrides({"classes": {"pickup": {"accel_use": [0.3, 0.5]}}, "moods": {"p_stop": 0.0},
                     "class_moods": {"haul_truck": {"p_hesitate": 0.5}}})
    assert driving.VEHICLE_CLASSES["pickup"].accel_use == (0.3, 0.5)
    assert driving.MOODS.p_stop == 0.0 and driving.CLASS_MOODS["haul_truck"].p_hesitate == 0.5
    assert driving.CLASS_MOODS["haul_truck"].p_stop == 0.0  # class moods build on the common ones
    with pytest.raises(ValueError, match="unknown override groups"):
        apply_overrides({"drivers": {}})
    with pytest.raises(ValueError, match="unknown vehicle type"):
        apply_overrides({"classes": {"bulldozer": {"accel_use": [0.5, 0.6]}}})
    with pytest.raises(TypeError):
        apply_overrides({"moods": {"no_such_field": 1.0}})
    apply_overrides({"class_mix": {"pickup": 0.5, "dump_truck": 0.2, "haul_truck": 0.3}})
    assert driving.DEFAULT_CLASS_MIX["pickup"] == 0.5
    with pytest.raises(ValueError, match="summing to 1"):
        apply_overrides({"class_mix": {"pickup": 0.9, "haul_truck": 0.3}})


def test_defaults_draw_nothing_new() -> None:
    """The calibration knobs at their fixed defaults leave the driver draws (and so the default world) unchanged."""
    for cls in driving.VEHICLE_CLASSES.values():
        a = driving._draw_driver(cls, np.random.default_rng(5))
        b = driving._draw_driver(dataclasses.replace(cls, accel_use=(0.5, 0.7), turn_sweep=(1.0, 2.0)),
                                 np.random.default_rng(5))
        assert a.sweep == 1.0 and a.a_use == 0.8
        assert (a.v_des, a.p_stop, a.p_yield) == (b.v_des, b.p_stop, b.p_yield)  # drawn before the knobs
        assert 0.5 <= b.a_use <= 0.7 and 1.0 <= b.sweep <= 2.0


def test_gentler_pickups_accelerate_less(restore_driving, tmp_path) -> None:  # type: ignore[no-untyped-def]
    base = calibrate({}, n_sites=2, workers=1, save_samples=tmp_path / "samples.npz")
    saved = np.load(tmp_path / "samples.npz")  # the samples the figures came from, for a closer look
    assert len(saved["near_junction"]) == len(saved["history"]) >= base["samples"]
    assert saved["future"].shape[0] == saved["history"].shape[0] and saved["near_junction"].any()
    gentle = calibrate({"classes": {"pickup": {"accel_use": [0.3, 0.35]}}}, n_sites=2, workers=1)
    for res in (base, gentle):
        assert res["samples"] > 100 and {"ekf_ade_m", "junction_pickup_ctrv_ade_m"} <= set(res["checks"])
        assert set(res["pickup_kinematics"]) >= {"speed_through", "accel_long", "jerk_p95"}
    hi_base = base["pickup_kinematics"]["accel_long"]["generated"][1]
    hi_gentle = gentle["pickup_kinematics"]["accel_long"]["generated"][1]
    assert hi_gentle < 0.75 * hi_base  # the peak pull-away acceleration follows accel_use


def test_cli_refuses_bad_overrides(capsys: pytest.CaptureFixture[str]) -> None:
    with pytest.raises(SystemExit):
        main(["--set", "{not json"])
    assert "--set" in capsys.readouterr().err
    with pytest.raises(SystemExit):
        main(["--set", json.dumps({"classes": {"bulldozer": {}}})])
    assert "unknown vehicle type" in capsys.readouterr().err
