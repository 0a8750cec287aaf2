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


# ----------------------------------------------------------------------------- GeoJSON (Accept: application/geo+json)

GEOJSON_MEDIA_TYPE = "application/geo+json"


def wants_geojson(accept: str) -> bool:
    """Whether an ``Accept`` header asks for GeoJSON (``application/geo+json``) rather than the JSON answer."""
    return any(part.split(";", 1)[0].strip().lower() == GEOJSON_MEDIA_TYPE for part in accept.split(","))


def _lonlat(site: SiteMap, xy: npt.NDArray[np.float64]) -> npt.NDArray[np.float64]:
    """Site-frame points (..., 2) → [lon, lat] (..., 2), rounded to 1e-9° (~0.1 mm)."""
    lon, lat = site.projection.to_wgs84(xy[..., 0].ravel(), xy[..., 1].ravel())
    return np.round(np.stack([lon, lat], axis=-1).reshape(xy.shape), 9)


def answer_geojson(site: SiteMap, model_ref: dict[str, Any], agent_ids: list[str], t_newest: npt.NDArray[np.float64],
                   poses: npt.NDArray[np.float64], warnings: list[list[dict[str, str]]], dec: Decoded,
                   horizon_steps: int, step_s: float) -> dict[str, Any]:
    """The answer as an RFC 7946 FeatureCollection, WGS84: one LineString per mode, from the vehicle's newest position
    through its predicted points; properties ``agent_id``, ``rank`` (0 = likeliest, as ``modes`` of the JSON answer),
    ``probability``, ``raw_probability``, ``drivable``, ``t`` (one time per vertex, s) and the agent's ``warnings``.
    Foreign members ``site_id``, ``map_version`` and ``model`` say what answered."""
    n, m, h, _ = dec.site_paths.shape
    start = np.broadcast_to(poses[:, None, None, :2], (n, m, 1, 2))
    coords = _lonlat(site, np.concatenate([start, dec.site_paths], axis=2)).tolist()
    times = np.round(np.concatenate([t_newest[:, None], future_times(t_newest, horizon_steps, step_s)], axis=1),
                     6).tolist()
    order = mode_order(dec).tolist()
    prob, raw, drv = dec.probability.tolist(), dec.raw.tolist(), dec.drivable.tolist()
    features = [
        {"type": "Feature", "geometry": {"type": "LineString", "coordinates": coords[i][mode]},
         "properties": {"agent_id": agent_id, "rank": rank, "probability": prob[i][mode],
                        "raw_probability": raw[i][mode], "drivable": drv[i][mode], "t": times[i],
                        "warnings": warnings[i]}}
        for i, agent_id in enumerate(agent_ids) for rank, mode in enumerate(order[i])
    ]
    return {"type": "FeatureCollection", "site_id": site.site_id, "map_version": site.map_version,
            "model": model_ref, "features": features}


def conflicts_geojson(site: SiteMap, doc: dict[str, Any], where: list[tuple[tuple[float, float], tuple[float, float]]]
                      ) -> dict[str, Any]:
    """``POST /v1/conflicts``' answer as a FeatureCollection, WGS84: per conflict a Point midway between the two
    vehicles on their likeliest conflicting mode pair at its first conflicting time, with the conflict's members as
    properties, and a LineString between the two vehicles there (``kind``: ``conflict`` / ``gap``)."""
    features: list[dict[str, Any]] = []
    for c, (a_xy, b_xy) in zip(doc["conflicts"], where):
        ends = _lonlat(site, np.array([a_xy, b_xy], dtype=np.float64))
        mid = _lonlat(site, np.array([(a_xy[0] + b_xy[0]) / 2, (a_xy[1] + b_xy[1]) / 2], dtype=np.float64))
        props = dict(c)
        features.append({"type": "Feature", "geometry": {"type": "Point", "coordinates": mid.tolist()},
                         "properties": {"kind": "conflict", **props}})
        features.append({"type": "Feature", "geometry": {"type": "LineString", "coordinates": ends.tolist()},
                         "properties": {"kind": "gap", "agent_ids": c["agent_ids"], "probability": c["probability"]}})
    return {"type": "FeatureCollection", "site_id": doc["site_id"], "map_version": doc["map_version"],
            "model": doc["model"], "safety_distance_m": doc["safety_distance_m"], "features": features}
