"""Per-step timings of the request path and the baselines that are not timed by the service bench.

``python bench/bench_steps.py`` prints, on the demo map with the shipped model's shapes (M=5, H=12):

* the drivable filter per agent (``service.decode.decode``: agent → site frame, filter, normalisation) for 200 agents;
* the answer's serialization per agent: the fast path (``service.response.answer`` + ``pydantic_core.to_json``)
  against validating the same data through ``service.schemas.PredictResponse`` and dumping it;
* the EKF-CTRA and constant-velocity baselines over 10 000 histories.
"""

from __future__ import annotations

import sys
import time
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))

from model_export.evaluation.baselines import constant_velocity, ekf_ctra  # noqa: E402
from service import response  # noqa: E402
from service.decode import decode  # noqa: E402
from service.maps import load_site_map  # noqa: E402
from service.schemas import PredictResponse  # noqa: E402


def _best(fn, repeats: int = 5) -> float:  # type: ignore[no-untyped-def]
    out = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        fn()
        out.append(time.perf_counter() - t0)
    return min(out)


def main() -> None:
    site = load_site_map(REPO / "maps" / "demo-pit.geojson")
    rng = np.random.default_rng(0)
    n, m, h = 200, 5, 12
    xs = rng.uniform(-300, 240, n)
    poses = np.stack([xs, 12 * np.sin(xs / 90.0), np.zeros(n)], axis=1)
    traj = np.cumsum(rng.normal([3.0, 0.0], [1.0, 0.5], (n, m, h, 2)), axis=2).astype(np.float32)
    probs = np.full((n, m), 0.2, dtype=np.float32)
    lengths = np.full(n, 9.0)
    dec = decode(site, traj, probs, poses, lengths)
    t = _best(lambda: decode(site, traj, probs, poses, lengths))
    print(f"decode + drivable filter: {t / n * 1e3:.3f} ms per agent ({n} agents, M={m}, H={h})")

    ref = {"name": "bench", "version": "0", "sha256": "0" * 64, "modes": m, "horizon_s": 6.0, "step_s": 0.5}
    for k in (1, 32):
        args = (site, "local", ref, [f"a{i}" for i in range(k)], np.full(k, 1765600000.0), [[] for _ in range(k)],
                decode(site, traj[:k], probs[:k], poses[:k], lengths[:k]), h, 0.5)
        tf = _best(lambda a=args: [response.to_bytes(response.answer(*a)) for _ in range(50)]) / 50
        tm = _best(lambda a=args: [PredictResponse.model_validate(response.answer(*a)).model_dump_json().encode()
                                   for _ in range(50)]) / 50
        print(f"serialize {k:>2} agent(s): fast path {tf * 1e3:.3f} ms, through PredictResponse {tm * 1e3:.3f} ms "
              f"(+{(tm - tf) * 1e3:.3f} ms)")
    del dec

    base = np.zeros((6, 7))
    base[:, 0] = np.arange(-2.5, 0.01, 0.5)
    base[:, 1] = 5.0 * base[:, 0]
    base[:, 4] = 5.0
    hist = np.repeat(base[None], 10_000, axis=0)
    hist[:, :, 1:3] += rng.normal(0, 0.3, size=(10_000, 6, 2))
    t = _best(lambda: (ekf_ctra(hist), constant_velocity(hist)), repeats=2)
    print(f"EKF-CTRA + CV baselines: {t:.2f} s for 10 000 histories")


if __name__ == "__main__":
    main()
