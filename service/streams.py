"""Streamed positions: a bounded per-site buffer of each vehicle's recent states, fed one update at a time.

A mine's fleet management system sends position updates (about 1 Hz per vehicle, GNSS measurement time, sometimes
a 1σ accuracy) rather than a history per vehicle. ``POST /v1/sites/{site_id}/observations`` puts them here;
``GET /v1/sites/{site_id}/predictions`` (and ``/conflicts``) predict every live vehicle of the site from its
buffered history through the same path as ``/predict`` (same model, validation, warnings and answer).

The buffer, per (site, agent_id), site frame (lon/lat updates are projected on arrival, headings turned by the grid
convergence, exactly as ``/predict`` does):

* **order**: updates may arrive in any order; each track is kept sorted by time. An update at a time the track
  already holds is a duplicate and dropped (the first one received stands). One more than ``keep_s`` older than
  the track's newest state is too old and dropped.
* **window**: a track keeps the states of its last ``keep_s`` seconds (the model's history span plus a margin), at
  most ``max_points``.
* **staleness**: a vehicle not updated for ``ttl_s`` seconds (wall clock) is no longer live and is dropped.
* **bounds**: at most ``max_vehicles`` vehicles per site (the least recently updated one makes room);
  :meth:`StreamBuffer.nbytes` reports the memory held.

Heading and speed may be absent from an update: a missing heading is the course from the previous buffered
position at least :data:`MIN_COURSE_M` away (the vehicle's last known heading while it stands still; east when it
never moved and never sent one), a missing speed is the distance over the time to the previous position. The
history given to the model is the newest run of states without a gap wider than ``max_gap_s``.

After a restart the buffer is empty and rebuilds as updates arrive: within one ``keep_s`` every live vehicle has its
full history again. Readiness reports ``streams: rebuilding`` until then.
"""

from __future__ import annotations

import math
import threading
import time
from dataclasses import dataclass
from typing import Any

import numpy as np
import numpy.typing as npt

from service.errors import RequestInvalid
from service.intake import MAX_ERRORS, entry
from service.maps import SiteMap
from service.schemas import Agent, ObservationsRequest, State

MIN_COURSE_M = 1.0  # positions closer than this give no course (GNSS noise at a standstill)


@dataclass(frozen=True)
class StreamConfig:
    keep_s: float = 22.0
    max_points: int = 256
    ttl_s: float = 10.0
    max_vehicles: int = 256


class Track:
    """One vehicle's buffered states, sorted by time; heading/speed/accuracy NaN where the update had none."""

    __slots__ = ("t", "x", "y", "heading", "speed", "accuracy", "vehicle_type", "length_m", "width_m", "seen")

    def __init__(self) -> None:
        empty = np.zeros(0)
        self.t = self.x = self.y = self.heading = self.speed = self.accuracy = empty
        self.vehicle_type: str | None = None
        self.length_m: float | None = None
        self.width_m: float | None = None
        self.seen = 0.0

    @property
    def nbytes(self) -> int:
        return 400 + 6 * 8 * len(self.t)

    def history(self, max_gap_s: float) -> list[State]:
        """The newest gap-free run of states, heading and speed filled in (module docstring), as /predict states."""
        t = self.t
        start = 0
        gaps = np.flatnonzero(np.diff(t) > max_gap_s)
        if len(gaps):
            start = int(gaps[-1]) + 1
        t, x, y = t[start:], self.x[start:], self.y[start:]
        heading = _fill_heading(x, y, self.heading[start:])
        speed = _fill_speed(t, x, y, self.speed[start:])
        return [State.model_construct(t=float(a), x=float(b), y=float(c), heading=float(d), speed=float(e),
                                      lon=None, lat=None, accel=None, yaw_rate=None)
                for a, b, c, d, e in zip(t, x, y, heading, speed)]


def _fill_heading(x: npt.NDArray[np.float64], y: npt.NDArray[np.float64],
                  given: npt.NDArray[np.float64]) -> npt.NDArray[np.float64]:
    out = given.copy()
    last = math.nan
    px, py = x[0], y[0]
    for i in range(len(out)):
        if math.isfinite(out[i]):
            last = out[i]
            px, py = x[i], y[i]
            continue
        if math.hypot(x[i] - px, y[i] - py) >= MIN_COURSE_M:
            last = math.atan2(y[i] - py, x[i] - px)
            px, py = x[i], y[i]
        out[i] = last
    finite = np.isfinite(out)
    if not finite.any():
        return np.zeros_like(out)
    first = int(np.argmax(finite))
    out[:first] = out[first]  # before the first known course: the first one
    return out


def _fill_speed(t: npt.NDArray[np.float64], x: npt.NDArray[np.float64], y: npt.NDArray[np.float64],
                given: npt.NDArray[np.float64]) -> npt.NDArray[np.float64]:
    out = given.copy()
    if len(t) < 2:
        return np.where(np.isfinite(out), out, 0.0)
    step = np.hypot(np.diff(x), np.diff(y)) / np.diff(t)
    derived = np.concatenate([step[:1], step])
    return np.clip(np.where(np.isfinite(out), out, derived), 0.0, 60.0)


def observation_columns(req: ObservationsRequest, site: SiteMap) -> dict[str, Any]:
    """The batch as arrays, site frame (projected when lon/lat); 422 entries for what the schema cannot check."""
    wgs = req.frame == "wgs84"
    need, other = (("lon", "lat"), ("x", "y")) if wgs else (("x", "y"), ("lon", "lat"))
    errors: list[dict[str, Any]] = []
    for i, o in enumerate(req.observations):
        for f in need:
            if getattr(o, f) is None:
                errors.append(entry(["body", "observations", i, f], f"Field required: frame {req.frame!r} needs "
                                    f"{need[0]} and {need[1]}", "missing"))
        for f in other:
            if getattr(o, f) is not None:
                errors.append(entry(["body", "observations", i, f], f"must be absent with frame {req.frame!r} "
                                    f"(give {need[0]}/{need[1]})", "extra_forbidden", getattr(o, f)))
        if len(errors) >= MAX_ERRORS:
            break
    if errors:
        raise RequestInvalid(errors[:MAX_ERRORS])
    nan = math.nan
    obs = req.observations
    a = np.array([(o.t, o.lon if wgs else o.x, o.lat if wgs else o.y,
                   nan if o.heading is None else o.heading, nan if o.speed is None else o.speed,
                   nan if o.accuracy_m is None else o.accuracy_m) for o in obs], dtype=np.float64).T.copy()
    t, x, y, heading, speed, accuracy = a
    if wgs:
        lon, lat = x, y
        x, y, conv = site.projection.to_site_with_convergence(lon, lat)
        bad = ~(np.isfinite(x) & np.isfinite(y))
        if bad.any():
            i = int(np.argmax(bad))
            raise RequestInvalid([entry(["body", "observations", i, "lon"], f"lon/lat ({lon[i]!r}, {lat[i]!r}) cannot "
                                        f"be projected to the site frame of {site.site_id!r}", "projection", lon[i])])
        heading = heading + conv
    return {"agent_id": [o.agent_id for o in obs], "t": t, "x": x, "y": y, "heading": heading, "speed": speed,
            "accuracy": accuracy, "vehicle_type": [o.vehicle_type for o in obs],
            "length_m": [o.length_m for o in obs], "width_m": [o.width_m for o in obs]}


class StreamBuffer:
    """Every site's tracks (module docstring). Thread-safe: one lock around each change and read."""

    def __init__(self, config: StreamConfig, clock: Any = time.monotonic) -> None:
        self.config = config
        self._clock = clock
        self._sites: dict[str, dict[str, Track]] = {}  # site → agent_id → track, least recently updated first
        self._lock = threading.Lock()
        self.first_update_at: float | None = None

    def add(self, site_id: str, cols: dict[str, Any]) -> dict[str, int]:
        """Merge a batch (:func:`observation_columns`) into the site's tracks; counts by outcome."""
        cfg = self.config
        now = self._clock()
        counts = {"accepted": 0, "duplicates": 0, "out_of_order": 0, "too_old": 0}
        groups: dict[str, list[int]] = {}
        for i, agent_id in enumerate(cols["agent_id"]):
            groups.setdefault(agent_id, []).append(i)
        with self._lock:
            if self.first_update_at is None:
                self.first_update_at = now
            tracks = self._sites.setdefault(site_id, {})
            for agent_id, idx in groups.items():
                tr = tracks.pop(agent_id, None) or Track()
                tracks[agent_id] = tr  # now the most recently updated
                tr.seen = now
                ix = np.asarray(idx)
                for key in ("vehicle_type", "length_m", "width_m"):
                    given = [cols[key][i] for i in idx if cols[key][i] is not None]
                    if given:
                        setattr(tr, key, given[-1])
                t_new = cols["t"][ix]
                n_old = len(tr.t)
                t_all = np.concatenate([tr.t, t_new])
                order = np.argsort(t_all, kind="stable")  # the buffered state first among equal times
                dup = np.concatenate([[False], np.diff(t_all[order]) == 0])  # always a new update (old ones differ)
                keep = order[~dup]
                t_kept = t_all[keep]
                window = t_kept >= t_kept[-1] - cfg.keep_s
                inside = np.flatnonzero(window)
                if len(inside) > cfg.max_points:
                    window[inside[: len(inside) - cfg.max_points]] = False
                accepted = np.isin(n_old + np.arange(len(ix)), keep[window])  # per new update, in batch order
                newest_before = np.maximum.accumulate(np.concatenate([[tr.t[-1] if n_old else -math.inf], t_new]))[:-1]
                counts["accepted"] += int(accepted.sum())
                counts["duplicates"] += int(dup.sum())
                counts["too_old"] += len(ix) - int(accepted.sum()) - int(dup.sum())
                counts["out_of_order"] += int(np.sum(accepted & (t_new < newest_before)))
                merged = {k: np.concatenate([getattr(tr, k), cols[k][ix]])[keep][window]
                          for k in ("x", "y", "heading", "speed", "accuracy")}
                tr.t = t_kept[window]
                for k, v in merged.items():
                    setattr(tr, k, v)
            while len(tracks) > cfg.max_vehicles:
                del tracks[next(iter(tracks))]
        return counts

    def positions(self, site_id: str, agent_ids: list[str]) -> tuple[
            list[str], list[tuple[Any, Any, Any]], list[str]]:
        """Of ``agent_ids``, those buffered, their (t, x, y) in time order and vehicle types ('unspecified' when none
        was given): what live accuracy scores earlier predictions against. The arrays are the track's own (a merge
        replaces them, never changes them in place)."""
        with self._lock:
            tracks = self._sites.get(site_id, {})
            got = [(a, tracks[a]) for a in agent_ids if a in tracks]
        return ([a for a, _ in got], [(tr.t, tr.x, tr.y) for _, tr in got],
                [tr.vehicle_type or "unspecified" for _, tr in got])

    def live(self, site_id: str) -> list[tuple[str, Track]]:
        """The site's live vehicles (stale ones dropped first), least recently updated first."""
        now = self._clock()
        with self._lock:
            tracks = self._sites.get(site_id, {})
            for agent_id in [a for a, tr in tracks.items() if now - tr.seen > self.config.ttl_s]:
                del tracks[agent_id]
            return list(tracks.items())

    def agents(self, site_id: str, max_gap_s: float) -> list[Agent]:
        """The site's live vehicles as /predict agents (histories from the buffer, site frame), sorted by id."""
        out = []
        for agent_id, tr in sorted(self.live(site_id)):
            out.append(Agent.model_construct(agent_id=agent_id, vehicle_type=tr.vehicle_type, length_m=tr.length_m,
                                             width_m=tr.width_m, history=tr.history(max_gap_s)))
        return out

    def state(self) -> str:
        """'rebuilding' until ``keep_s`` after the first update since start-up, then 'ready'."""
        if self.first_update_at is None or self._clock() - self.first_update_at < self.config.keep_s:
            return "rebuilding"
        return "ready"

    @property
    def vehicles(self) -> int:
        with self._lock:
            return sum(len(v) for v in self._sites.values())

    @property
    def nbytes(self) -> int:
        with self._lock:
            return sum(tr.nbytes for v in self._sites.values() for tr in v.values())
