"""The model-file contract: metadata validation, loading, refusals, decoding."""

from __future__ import annotations

import hashlib
import json
import math
from pathlib import Path

import numpy as np
import pytest
from pydantic import ValidationError
from service_helpers import TEST_SPEC, fixture_metadata, fixture_probabilities, pattern, write_fixture_model

from service.geometry import agent_to_site_batch, site_to_agent, site_to_agent_batch
from service.model import (
    METADATA_KEY,
    ModelError,
    ModelMetadata,
    TensorInfo,
    attach_metadata,
    future_times,
    load_model,
    write_metadata,
)


@pytest.fixture(scope="module")
def model_path(tmp_path_factory: pytest.TempPathFactory) -> Path:
    return write_fixture_model(tmp_path_factory.mktemp("model") / "fixture.onnx")


def test_metadata_create_roundtrip() -> None:
    md = fixture_metadata(modes=5, horizon_steps=12)
    doc = json.loads(md.model_dump_json())
    assert set(doc) == {"format_version", "name", "version", "created_utc", "raster_spec", "horizon_s", "step_s",
                        "horizon_steps", "modes", "inputs", "outputs", "training_data", "evaluation", "quantization",
                        "network", "drive_side"}
    assert doc["format_version"] == 1 and doc["horizon_s"] == 6.0 and doc["drive_side"] is None
    assert [t["name"] for t in doc["inputs"]] == ["raster", "state"]
    assert doc["inputs"][0]["shape"] == ["batch", 32, 32, 3]
    assert doc["outputs"][0]["shape"] == ["batch", 5, 12, 2]
    assert ModelMetadata.model_validate(doc) == md
    assert RasterSpecEq(doc["raster_spec"])


def test_metadata_drive_side_optional() -> None:
    doc = json.loads(fixture_metadata().model_dump_json())
    del doc["drive_side"]  # files written before the field existed
    assert ModelMetadata.model_validate(doc).drive_side is None
    doc["drive_side"] = "right"
    assert ModelMetadata.model_validate(doc).drive_side == "right"
    assert fixture_metadata(drive_side="left").drive_side == "left"


def RasterSpecEq(d: dict) -> bool:  # noqa: N802 - reads like an assertion
    return TEST_SPEC.model_validate(d) == TEST_SPEC


@pytest.mark.parametrize(
    "change, needle",
    [
        (lambda d: d.update(horizon_s=5.0), "horizon_s"),
        (lambda d: d.update(format_version=2), "format_version"),
        (lambda d: d.update(created_utc="yesterday"), "created_utc"),
        (lambda d: d.update(surprise=1), "surprise"),
        (lambda d: d.update(drive_side="middle"), "drive_side"),
        (lambda d: d.update(drive_side="right") or d["raster_spec"].update(agent_px=[10.0, 8.0]), "size_px / 2"),
        (lambda d: d["inputs"][0].update(shape=["batch", 16, 16, 3]), "axis 1"),
        (lambda d: d["inputs"][0].update(shape=[1, 32, 32, 3]), "batch axis"),
        (lambda d: d["inputs"][1].update(dtype="uint8"), "dtype"),
        (lambda d: d["outputs"].pop(1), "missing tensors"),
        (lambda d: d["outputs"][0].update(shape=["batch", 4, 12, 2]), "axis 1"),
        (lambda d: d["outputs"].append({"name": "extra", "dtype": "float32", "shape": ["batch"]}), "unexpected"),
        (lambda d: d["raster_spec"].update(size_px=8), "size_px"),
    ],
)
def test_metadata_refuses(change, needle: str) -> None:  # type: ignore[no-untyped-def]
    doc = json.loads(fixture_metadata().model_dump_json())
    change(doc)
    with pytest.raises(ValidationError, match=needle):
        ModelMetadata.model_validate(doc)


def test_load_fixture(model_path: Path) -> None:
    m = load_model(model_path)
    assert m.sha256 == hashlib.sha256(model_path.read_bytes()).hexdigest()
    assert m.spec == TEST_SPEC and m.metadata.modes == 3 and m.metadata.horizon_steps == 12
    raster = np.full((4, 32, 32, 3), 255, dtype=np.uint8)
    state = np.array([[2.0, 0, 0]] * 4, dtype=np.float32)
    traj, probs = m.run(raster, state)
    assert traj.shape == (4, 3, 12, 2) and probs.shape == (4, 3)
    np.testing.assert_allclose(traj[0], 2.0 * pattern(3, 12, 0.5), rtol=1e-6)
    np.testing.assert_allclose(probs[0], fixture_probabilities(3), atol=1e-3)
    d = m.describe()
    assert d["sha256"] == m.sha256 and d["evaluation"] == {"minADE_3": 9.99}
    assert d["runtime"]["intra_op_threads"] == 1 and d["runtime"]["inter_op_threads"] == 1
    assert m.warmup(1, (1, 3)) >= 0.0


def _expect_refusal(path: Path, needle: str) -> None:
    with pytest.raises(ModelError) as info:
        load_model(path)
    msg = str(info.value)
    assert str(path) in msg, msg
    assert needle in msg, msg


def test_refuses_missing_empty_truncated_corrupt(tmp_path: Path, model_path: Path) -> None:
    _expect_refusal(tmp_path / "nope.onnx", "does not exist")
    empty = tmp_path / "empty.onnx"
    empty.write_bytes(b"")
    _expect_refusal(empty, "empty")
    data = model_path.read_bytes()
    trunc = tmp_path / "trunc.onnx"
    trunc.write_bytes(data[: len(data) // 2])
    _expect_refusal(trunc, "not a loadable ONNX model")
    junk = tmp_path / "junk.onnx"
    junk.write_bytes(np.random.default_rng(0).bytes(5000))
    _expect_refusal(junk, "not a loadable ONNX model")
    _expect_refusal(tmp_path, "is not a file")


def test_refuses_bad_metadata(tmp_path: Path) -> None:
    _expect_refusal(write_fixture_model(tmp_path / "nometa.onnx", metadata=False), f"no '{METADATA_KEY}'")

    import onnx
    from service_helpers import build_model_proto

    proto = build_model_proto()
    entry = proto.metadata_props.add()
    entry.key, entry.value = METADATA_KEY, "{not json"
    onnx.save(proto, str(tmp_path / "badjson.onnx"))
    _expect_refusal(tmp_path / "badjson.onnx", "not valid JSON")

    proto = build_model_proto()
    entry = proto.metadata_props.add()
    entry.key, entry.value = METADATA_KEY, json.dumps({"format_version": 1, "name": "x"})
    onnx.save(proto, str(tmp_path / "partial.onnx"))
    _expect_refusal(tmp_path / "partial.onnx", "does not validate")


def test_refuses_graph_disagreeing_with_metadata(tmp_path: Path) -> None:
    # Graph built for 16 px rasters, metadata says 32 px.
    _expect_refusal(write_fixture_model(tmp_path / "size.onnx", graph_size_px=16), "axis 1 is 16")
    # Graph has 3 modes, metadata says 4.
    p = write_fixture_model(tmp_path / "modes.onnx", metadata=fixture_metadata(modes=4))
    _expect_refusal(p, "metadata says 4")
    _expect_refusal(write_fixture_model(tmp_path / "fixed.onnx", fixed_batch=True), "fixed batch axis")
    _expect_refusal(write_fixture_model(tmp_path / "nosoftmax.onnx", softmax=False), "softmax")


def test_write_metadata_then_load(tmp_path: Path) -> None:
    p = write_fixture_model(tmp_path / "m.onnx", metadata=False)
    write_metadata(p, fixture_metadata(evaluation={"minFDE_3": 1.5}))
    m = load_model(p)
    assert m.metadata.evaluation == {"minFDE_3": 1.5}
    # attaching again replaces the entry instead of adding a second one
    import onnx

    proto = onnx.load(str(p))
    entry = proto.metadata_props.add()
    entry.key, entry.value = "other", "kept"
    attach_metadata(proto, fixture_metadata(evaluation={"minFDE_3": 2.5}))
    keys = [e.key for e in proto.metadata_props]
    assert keys.count(METADATA_KEY) == 1 and "other" in keys


def test_tensor_info_forbids_typos() -> None:
    with pytest.raises(ValidationError):
        TensorInfo.model_validate({"name": "raster", "dtype": "uint8", "shape": ["batch"], "unit": "m"})


def test_agent_to_site_batch_inverts_site_to_agent() -> None:
    rng = np.random.default_rng(1)
    poses = np.column_stack([rng.uniform(-100, 100, 5), rng.uniform(-100, 100, 5), rng.uniform(-math.pi, math.pi, 5)])
    pts_site = rng.uniform(-200, 200, (5, 3, 4, 2))
    pts_agent = np.stack([site_to_agent(pts_site[i], poses[i, :2], poses[i, 2]) for i in range(5)])
    np.testing.assert_allclose(agent_to_site_batch(pts_agent, poses), pts_site, atol=1e-9)
    np.testing.assert_allclose(site_to_agent_batch(pts_site, poses), pts_agent, atol=1e-9)
    # known answer: heading north, 10 m forward, 2 m left
    out = agent_to_site_batch(np.array([[[10.0, 2.0]]]), np.array([[1.0, 1.0, math.pi / 2]]))
    np.testing.assert_allclose(out, [[[-1.0, 11.0]]], atol=1e-12)
    with pytest.raises(ValueError):
        agent_to_site_batch(np.zeros((2, 3, 2)), np.zeros((3, 3)))


def test_future_times() -> None:
    np.testing.assert_allclose(future_times([10.0, 20.0], 3, 0.5), [[10.5, 11.0, 11.5], [20.5, 21.0, 21.5]])
