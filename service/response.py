"""Response, the last stage of the request path: decoded modes → the ``POST /predict`` answer bytes.

Modes are sorted by the probability the client gets (ties by the raw probability), trajectory points carry the
request's epoch (newest state's ``t`` + k·``step_s``) and its frame: site-frame x/y rounded to 1 mm, or lon/lat
rounded to 1e-9° (~0.1 mm) through the site's projection. The shape is :class:`service.schemas.PredictResponse`;
the bytes are written by ``pydantic_core.to_json`` from plain lists (every number was checked finite in
:mod:`service.decode`), which ``bench/bench_response.py`` measures against validating through the model.
"""

from __future__ import annotations

from typing import Any

import numpy as np
import numpy.typing as npt
import pydantic_core

from service.decode import Decoded
from service.maps import SiteMap
from service.model import future_times


def _rounded(values: npt.NDArray[np.float64], decimals: int) -> list[Any]:
    return list(np.round(values, decimals).tolist())


def mode_order(dec: Decoded) -> npt.NDArray[np.int64]:
    """(N, M) each agent's modes by the probability the client gets, descending (ties by the raw probability): the
    order of an answer's ``modes``, so rank r is ``modes[r]`` (conflicts name modes by this rank)."""
    return np.lexsort((-dec.raw, -dec.probability), axis=-1)


def answer(site: SiteMap, frame: str, model_ref: dict[str, Any], agent_ids: list[str],
           t_newest: npt.NDArray[np.float64], warnings: list[list[dict[str, str]]], dec: Decoded,
           horizon_steps: int, step_s: float) -> dict[str, Any]:
    """The answer as plain JSON-ready data (the shape of :class:`service.schemas.PredictResponse`)."""
    times = np.round(future_times(t_newest, horizon_steps, step_s), 6).tolist()
    if frame == "wgs84":
        lon, lat = site.projection.to_wgs84(dec.site_paths[..., 0].ravel(), dec.site_paths[..., 1].ravel())
        shape = dec.site_paths.shape[:3]
        a, b = _rounded(lon.reshape(shape), 9), _rounded(lat.reshape(shape), 9)
        ka, kb = "lon", "lat"
    else:
        a, b = _rounded(dec.site_paths[..., 0], 3), _rounded(dec.site_paths[..., 1], 3)
        ka, kb = "x", "y"
    order = mode_order(dec).tolist()
    prob = dec.probability.tolist()
    raw = dec.raw.tolist()
    drv = dec.drivable.tolist()
    predictions = []
    for i, agent_id in enumerate(agent_ids):
        ts = times[i]
        modes = [
            {"probability": prob[i][m], "raw_probability": raw[i][m], "drivable": drv[i][m],
             "trajectory": [{"t": t, ka: u, kb: v} for t, u, v in zip(ts, a[i][m], b[i][m])]}
            for m in order[i]
        ]
        predictions.append({"agent_id": agent_id, "modes": modes, "warnings": warnings[i]})
    return {"site_id": site.site_id, "map_version": site.map_version, "frame": frame, "model": model_ref,
            "predictions": predictions}


def to_bytes(doc: dict[str, Any]) -> bytes:
    """JSON bytes of :func:`answer`'s data."""
    return pydantic_core.to_json(doc)
