"""Benchmark (not a test): the request path's input preparation per agent, in-process, for 32-agent bodies.

    python bench/bench_prep.py [--requests bench/requests/pit-000-001.json] [--agents 32] [--repeats 300]

Times what the service does to a ``POST /predict`` body before onnxruntime sees it, one stage at a time and all
three together: parsing (``service.intake.parse_request``), the intake's checks, resampling and anchoring
(``service.intake.intake``), and the rasters (``service.raster.rasterize_batch``, the shipped model's preset).
Medians over ``--repeats`` bodies, milliseconds per agent. Without the HTTP server, the event loop and the
model, so two checkouts can be compared on a noisy machine: run it from each and alternate.
"""

from __future__ import annotations

import argparse
import json
import statistics
import sys
import time
from collections.abc import Callable
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))

import numpy as np  # noqa: E402


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--requests", type=Path, default=REPO / "bench" / "requests" / "pit-000-001.json")
    ap.add_argument("--maps", type=Path, default=REPO / "maps")
    ap.add_argument("--preset", default="cpu96v3")
    ap.add_argument("--agents", type=int, default=32)
    ap.add_argument("--repeats", type=int, default=300)
    a = ap.parse_args()
    from service.intake import Intake, intake, parse_request
    from service.maps import load_site_map
    from service.raster import get_preset, prepare_site, rasterize_batch
    from service.schemas import PredictRequest

    doc = json.loads(a.requests.read_text())
    doc.pop("source", None)
    doc["agents"] = doc["agents"][: a.agents]
    n = len(doc["agents"])
    body = json.dumps(doc).encode()
    site = load_site_map(a.maps / f"{doc['site_id']}.geojson")
    spec = get_preset(a.preset)
    prepare_site(site, spec)
    out = np.empty((n, spec.size_px, spec.size_px, 3), dtype=np.uint8)
    req = parse_request(body, PredictRequest)

    def checked(r: PredictRequest) -> Intake:
        return intake(r, site, spec, max_history_states=600, max_gap_s=2.0, bounds_margin_m=50.0)

    def drawn(got: Intake) -> object:
        return rasterize_batch(site, got.histories, got.sizes_m, spec, out=out)

    agents = checked(req)
    stages: dict[str, Callable[[], object]] = {
        "parse": lambda: parse_request(body, PredictRequest),
        "intake": lambda: checked(req),
        "rasterize": lambda: drawn(agents),
        "all": lambda: drawn(checked(parse_request(body, PredictRequest))),
    }
    print(f"workload {a.requests.name}: {n} agents per body, preset {spec.name}; median ms per agent over "
          f"{a.repeats} bodies")
    for name, fn in stages.items():
        for _ in range(10):
            fn()
        ts = []
        for _ in range(a.repeats):
            t0 = time.perf_counter()
            fn()
            ts.append((time.perf_counter() - t0) / n * 1e3)
        print(f"  {name:9s} {statistics.median(ts):.3f}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
