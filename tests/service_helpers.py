"""Helpers for the service tests: a tiny real ONNX model (built with onnx.helper, no torch) and request bodies.

The fixture model follows the model-file contract of :mod:`service.model` for a 32 px raster:
mode m's trajectory is ``speed · C[m]`` with C[m, k] = (t_k, c_m · t_k · min(1, t_k / 2)),
t_k = (k+1)·step_s, lateral coefficients c = (0, +LATERAL, −LATERAL, …) — straight, drifting
left, drifting right — and fixed logits (the straight mode is the likeliest). The raster enters
the logits with a tiny weight so the input is really used.
"""

from __future__ import annotations

import json
import math
import os
import socket
import subprocess
import sys
import time
from pathlib import Path
from typing import Any

import numpy as np

from service.model import ModelMetadata, attach_metadata
from service.raster import RasterSpec

REPO = Path(__file__).resolve().parents[1]
DEMO_MAP = REPO / "maps" / "demo-pit.geojson"
TEST_SPEC = RasterSpec(name="test32", size_px=32, pixel_size_m=2.0, agent_px=(16.0, 8.0), history_steps=6,
                       history_step_s=0.5, fade_delta=0.1)
LATERAL = 0.15
LOGITS = (1.0, 0.5, 0.0, -0.5, -1.0)


def lateral_coefficients(modes: int) -> list[float]:
    out = [0.0]
    k = 1
    while len(out) < modes:
        out.append(LATERAL * k)
        if len(out) < modes:
            out.append(-LATERAL * k)
        k += 1
    return out[:modes]


def pattern(modes: int, horizon_steps: int, step_s: float) -> np.ndarray:
    """C (M, H, 2): the fixture's trajectory per unit speed, agent frame."""
    t = step_s * np.arange(1, horizon_steps + 1)
    c = np.zeros((modes, horizon_steps, 2), dtype=np.float32)
    for m, lat in enumerate(lateral_coefficients(modes)):
        c[m, :, 0] = t
        c[m, :, 1] = lat * t * np.minimum(1.0, t / 2.0)
    return c


def fixture_probabilities(modes: int) -> np.ndarray:
    lg = np.array(LOGITS[:modes], dtype=np.float64)
    e = np.exp(lg - lg.max())
    return e / e.sum()


def build_model_proto(
    *, spec: RasterSpec = TEST_SPEC, modes: int = 3, horizon_steps: int = 12, step_s: float = 0.5,
    softmax: bool = True, fixed_batch: bool = False, graph_size_px: int | None = None,
    logits: tuple[float, ...] | None = None,
) -> Any:
    """The fixture graph as an ``onnx.ModelProto`` (no metadata attached). ``logits`` replaces ``LOGITS``."""
    import onnx
    from onnx import TensorProto, helper, numpy_helper

    s = graph_size_px or spec.size_px
    b: int | str = 1 if fixed_batch else "batch"
    c = pattern(modes, horizon_steps, step_s)[None]  # (1, M, H, 2)
    inits = [
        numpy_helper.from_array(c, "C"),
        numpy_helper.from_array(np.array([0], dtype=np.int64), "s0"),
        numpy_helper.from_array(np.array([1], dtype=np.int64), "s1"),
        numpy_helper.from_array(np.array([1], dtype=np.int64), "ax1"),
        numpy_helper.from_array(np.array([-1, 1, 1, 1], dtype=np.int64), "shape4"),
        numpy_helper.from_array(np.array([[1e-3 / 255.0]], dtype=np.float32), "eps"),
        numpy_helper.from_array(np.array([(logits or LOGITS)[:modes]], dtype=np.float32), "L"),
    ]
    nodes = [
        helper.make_node("Slice", ["state", "s0", "s1", "ax1"], ["speed"]),
        helper.make_node("Reshape", ["speed", "shape4"], ["speed4"]),
        helper.make_node("Mul", ["speed4", "C"], ["trajectories"]),
        helper.make_node("Cast", ["raster"], ["rasterf"], to=TensorProto.FLOAT),
        helper.make_node("ReduceMean", ["rasterf"], ["rmean"], axes=[1, 2, 3], keepdims=0),
        helper.make_node("Unsqueeze", ["rmean", "ax1"], ["rmean2"]),
        helper.make_node("Mul", ["rmean2", "eps"], ["rscaled"]),
        helper.make_node("Add", ["rscaled", "L"], ["logits"]),
    ]
    if softmax:
        nodes.append(helper.make_node("Softmax", ["logits"], ["probabilities"], axis=1))
    else:
        nodes.append(helper.make_node("Identity", ["logits"], ["probabilities"]))
    graph = helper.make_graph(
        nodes, "mmp_fixture",
        inputs=[helper.make_tensor_value_info("raster", TensorProto.UINT8, [b, s, s, 3]),
                helper.make_tensor_value_info("state", TensorProto.FLOAT, [b, 3])],
        outputs=[helper.make_tensor_value_info("trajectories", TensorProto.FLOAT, [b, modes, horizon_steps, 2]),
                 helper.make_tensor_value_info("probabilities", TensorProto.FLOAT, [b, modes]),
                 helper.make_tensor_value_info("logits", TensorProto.FLOAT, [b, modes])],
        initializer=inits,
    )
    model = helper.make_model(graph, opset_imports=[helper.make_opsetid("", 17)], producer_name="mmp-tests")
    model.ir_version = 8
    onnx.checker.check_model(model)
    return model


def fixture_metadata(*, spec: RasterSpec = TEST_SPEC, modes: int = 3, horizon_steps: int = 12, step_s: float = 0.5,
                     **kw: Any) -> ModelMetadata:
    args: dict[str, Any] = {"training_data": {"dataset_hash": "none", "samples": 0, "sites": []},
                            "evaluation": {"minADE_3": 9.99}, "created_utc": "2026-12-13T00:00:00Z", **kw}
    return ModelMetadata.create(name="fixture-cv", version="0.0.1", raster_spec=spec, modes=modes,
                                horizon_steps=horizon_steps, step_s=step_s, **args)


def write_fixture_model(path: Path, *, metadata: ModelMetadata | None | bool = True, **kw: Any) -> Path:
    """Write the fixture model; ``metadata=False`` leaves it out, a ModelMetadata overrides it."""
    import onnx

    graph_kw = {k: v for k, v in kw.items() if k in ("softmax", "fixed_batch", "graph_size_px", "logits")}
    meta_kw = {k: v for k, v in kw.items() if k in ("spec", "modes", "horizon_steps", "step_s")}
    proto = build_model_proto(**meta_kw, **graph_kw)
    if metadata is True:
        attach_metadata(proto, fixture_metadata(**meta_kw))
    elif isinstance(metadata, ModelMetadata):
        attach_metadata(proto, metadata)
    path.parent.mkdir(parents=True, exist_ok=True)
    onnx.save(proto, str(path))
    return path


# ----------------------------------------------------------------------------- request bodies


def road_y(x: float) -> float:
    """Centreline of the demo pit's main road, site frame."""
    return 12.0 * math.sin(x / 90.0)


def road_heading(x: float) -> float:
    return math.atan2(12.0 / 90.0 * math.cos(x / 90.0), 1.0)


def straight_history(x: float, y: float, heading: float, speed: float = 8.0, n: int = 6, dt: float = 0.5,
                     t0: float = 1765600000.0, extra: bool = True) -> list[dict[str, float]]:
    """States oldest first ending at (x, y, heading) at constant speed."""
    out = []
    for i in range(n):
        back = (n - 1 - i) * dt
        s: dict[str, float] = {"t": t0 + i * dt, "x": x - speed * back * math.cos(heading),
                               "y": y - speed * back * math.sin(heading), "heading": heading, "speed": speed}
        if extra:
            s["accel"] = 0.0
            s["yaw_rate"] = 0.0
        out.append(s)
    return out


def road_agent(agent_id: str, x: float, speed: float = 8.0, **kw: Any) -> dict[str, Any]:
    """An agent on the demo pit's main road centreline heading east, ending at x."""
    return {"agent_id": agent_id, "vehicle_type": "dump_truck",
            "history": straight_history(x, road_y(x), road_heading(x), speed, **kw)}


def body(agents: list[dict[str, Any]], **kw: Any) -> bytes:
    doc: dict[str, Any] = {"site_id": "demo-pit", **kw, "agents": agents}
    return json.dumps(doc).encode()


# ----------------------------------------------------------------------------- a real server


def free_port() -> int:
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


def start_server(model: Path, maps: Path, port: int, log_path: Path, **env: str) -> subprocess.Popen[bytes]:
    """``python -m service`` on 127.0.0.1:port; stderr (JSON logs) to ``log_path``."""
    e = dict(os.environ)
    e.update({"MMP_MODEL_PATH": str(model), "MMP_MAPS_DIR": str(maps), "MMP_HOST": "127.0.0.1", "MMP_PORT": str(port),
              "MMP_LOG_LEVEL": "info", "MMP_ORT_INTRA_OP_THREADS": "1", **env})
    with open(log_path, "wb") as log:  # the child keeps its own copy of the descriptor
        return subprocess.Popen([sys.executable, "-m", "service"], cwd=str(REPO), env=e, stdout=log,
                                stderr=subprocess.STDOUT)


def wait_ready(url: str, proc: subprocess.Popen[bytes], timeout_s: float = 60.0) -> None:
    import httpx

    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        if proc.poll() is not None:
            raise RuntimeError(f"server exited with {proc.returncode}")
        try:
            if httpx.get(url + "/health/ready", timeout=1.0).status_code == 200:
                return
        except httpx.HTTPError:
            pass
        time.sleep(0.1)
    raise TimeoutError("server did not become ready")


# ----------------------------------------------------------------------------- in-process app client


class AppClient:
    """Drive an ASGI app through httpx in-process: its lifespan runs on a private event loop in a thread.

    ``request`` is synchronous; ``gather`` sends several requests concurrently on that loop.
    """

    def __init__(self, app: Any, wait_ready: bool = True) -> None:
        import asyncio
        import threading

        import httpx

        self.app = app
        self.loop = asyncio.new_event_loop()
        self._thread = threading.Thread(target=self.loop.run_forever, daemon=True)
        self._thread.start()
        self._lifespan = app.router.lifespan_context(app)
        self._run(self._lifespan.__aenter__())
        self.client = httpx.AsyncClient(transport=httpx.ASGITransport(app=app), base_url="http://testserver")
        if wait_ready:
            deadline = time.monotonic() + 30
            while self.request("GET", "/health/ready").status_code != 200:
                if time.monotonic() > deadline:
                    raise TimeoutError("app not ready")
                time.sleep(0.02)

    def _run(self, coro: Any) -> Any:
        import asyncio

        return asyncio.run_coroutine_threadsafe(coro, self.loop).result(60)

    def request(self, method: str, url: str, **kw: Any) -> Any:
        return self._run(self.client.request(method, url, **kw))

    def get(self, url: str, **kw: Any) -> Any:
        return self.request("GET", url, **kw)

    def post(self, url: str, content: bytes, content_type: str = "application/json", **kw: Any) -> Any:
        headers = {"content-type": content_type, **kw.pop("headers", {})}
        return self.request("POST", url, content=content, headers=headers, **kw)

    def gather(self, calls: list[tuple[str, str, dict[str, Any]]]) -> list[Any]:
        import asyncio

        async def all_of() -> list[Any]:
            return list(await asyncio.gather(*(self.client.request(m, u, **kw) for m, u, kw in calls)))

        return list(self._run(all_of()))

    def close(self) -> None:
        self._run(self.client.aclose())
        self._run(self._lifespan.__aexit__(None, None, None))
        self.loop.call_soon_threadsafe(self.loop.stop)
        self._thread.join(10)
        self.loop.close()


def demo_maps_dir(folder: Path) -> Path:
    """``folder`` created, holding only the hand-made demo site's map."""
    import shutil

    folder.mkdir(parents=True, exist_ok=True)
    shutil.copy(DEMO_MAP, folder / "demo-pit.geojson")
    return folder


def fixture_app(tmp_path: Path, maps: Path, **settings: Any) -> AppClient:
    """An in-process app on a fresh fixture model, no warm-up, with ``settings`` (``MMP_*`` fields) on top."""
    from service.api import create_app
    from service.settings import Settings

    model = write_fixture_model(tmp_path / "m.onnx")
    return AppClient(create_app(Settings(model_path=model, maps_dir=maps, warmup_runs=0, **settings)))

