"""Draw the two rendering examples of ``docs/api.md`` with the shipped model, through the service itself.

    .venv/bin/python tools/render_examples.py   # writes reports/figures/render_agent.png and render_site_window.png

``POST /v1/render`` with the README's request (one haul truck on the demo pit's main road), and ``GET
/v1/sites/demo-pit/render`` after streaming three vehicles into the site's track buffer (``POST
/v1/sites/demo-pit/observations``): a haul truck and a pickup closing on each other, a dump truck behind them.
The app runs in-process (FastAPI's test client, the app's own lifespan: model, maps, warm-up) on
``models/default.onnx`` and a copy of ``maps/demo-pit.geojson``.
"""

from __future__ import annotations

import json
import math
import re
import shutil
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))

from fastapi.testclient import TestClient  # noqa: E402
from make_demo_map import centreline_heading, centreline_y  # noqa: E402  (tools/, the script's own folder)

from service.api.main import create_app  # noqa: E402
from service.settings import Settings  # noqa: E402

FIGURES = REPO / "reports" / "figures"
T0 = 1765600000.0


def road(x_m: float) -> tuple[float, float, float]:
    """(x, y, heading eastwards) on the demo pit's main road centreline (``tools/make_demo_map.py``), site frame."""
    return x_m, float(centreline_y(np.float64(x_m))), float(centreline_heading(np.float64(x_m)))


def fixes(agent_id: str, vehicle_type: str, x_end_m: float, speed_mps: float, westwards: bool = False,
          seconds: int = 12) -> list[dict[str, object]]:
    """1 Hz position updates of a vehicle driving the main road at a steady speed, ending at ``x_end_m``."""
    sign = -1.0 if westwards else 1.0
    out = []
    for k in range(seconds + 1):
        x, y, h = road(x_end_m - sign * speed_mps * (seconds - k))
        out.append({"agent_id": agent_id, "vehicle_type": vehicle_type, "t": T0 + k, "x": round(x, 3),
                    "y": round(y, 3), "heading": round(h + (math.pi if westwards else 0.0), 4), "speed": speed_mps})
    return out


def readme_request() -> bytes:
    readme = (REPO / "README.md").read_text()
    m = re.search(r"curl -s http://127.0.0.1:8000/predict -H 'content-type: application/json' -d '(.*?)'\n```", readme,
                  re.S)
    if m is None:
        raise SystemExit("README.md: the /predict example request was not found")
    return m.group(1).encode()


def main() -> int:
    maps = Path(tempfile.mkdtemp(prefix="mmp-render-"))
    shutil.copy(REPO / "maps" / "demo-pit.geojson", maps / "demo-pit.geojson")
    app = create_app(Settings(model_path=REPO / "models" / "default.onnx", maps_dir=maps, access_log=False,
                              warmup_runs=1))
    with TestClient(app) as client:
        for _ in range(600):
            if client.get("/health/ready").status_code == 200:
                break
            time.sleep(0.05)
        else:
            raise SystemExit("the service did not become ready")
        r = client.post("/v1/render", content=readme_request(), headers={"content-type": "application/json"})
        r.raise_for_status()
        (FIGURES / "render_agent.png").write_bytes(r.content)
        rows = (fixes("haul-17", "haul_truck", -60.0, 8.0) + fixes("pickup-3", "pickup", -25.0, 9.0, westwards=True)
                + fixes("dump-5", "dump_truck", -250.0, 7.0))
        r = client.post("/v1/sites/demo-pit/observations", content=json.dumps({"observations": rows}).encode(),
                        headers={"content-type": "application/json"})
        r.raise_for_status()
        r = client.get("/v1/sites/demo-pit/render?size_px=700")
        r.raise_for_status()
        (FIGURES / "render_site_window.png").write_bytes(r.content)
    shutil.rmtree(maps, ignore_errors=True)
    print(f"wrote {FIGURES / 'render_agent.png'} and {FIGURES / 'render_site_window.png'}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
