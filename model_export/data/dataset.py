"""Samples from tracks: extraction, the by-site split, pre-rendered rasters, the manifest.

Tracks (docs/design.md §Tracks format) — one row per state: ``site_id, track_id, t, x, y, heading, speed,
accel, yaw_rate, length, width, vehicle_type`` in the site frame — plus the sites' GeoJSON
maps become samples in the format of :mod:`model_export.data.samples`:

* a sample every ``stride_s`` along a track where a full future exists;
* the history is the raw states of the last ``(k−1)·step`` seconds, resampled by
  :func:`service.history.resample` — the function the service runs on a request — so a
  vehicle that just appeared has a shorter history, as in serving;
* the future is ``H`` positions at ``t + step·(1..H)`` (linear interpolation of the logged
  positions), in the agent frame of the newest resampled pose, its position anchored as the preset says
  (:func:`service.history.anchored`: as reported, or dead-reckoned), the service's own anchor; the stored
  history stays as reported;
* rasters are drawn by :func:`service.raster.rasterize` from maps loaded by
  :func:`service.maps.load_site_map`, the service's own loader.

The split is by site (70 / 15 / 15 of the sites, deterministic by seed): validation and test
sites are never seen in training.

CLI (a mine's own logs enter here)::

    python -m model_export.data.dataset --tracks logs.csv --maps maps/ --out data/mine/samples [--preset cpu96]
"""

from __future__ import annotations

import argparse
import hashlib
import json
import math
import zlib
from collections import Counter
from collections.abc import Sequence
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np
import numpy.typing as npt

from model_export.data.feeds import FeedMix, degrade
from model_export.data.samples import MANOEUVRES, SPLITS, VEHICLE_TYPES
from service.geometry import site_to_agent
from service.history import (
    DERIVE_GAMMA,
    DERIVE_MIN_STATES,
    DERIVE_WINDOW_S,
    RAW_ANCHOR_WINDOWS_S,
    HistoryError,
    anchored,
    resample,
)
from service.maps import SiteMap, load_maps_dir
from service.raster import DEFAULT_PRESET, RasterSpec, get_preset, rasterize

if TYPE_CHECKING:
    from service.history import ResampledHistory

HORIZON_STEPS = 12
STEP_S = 0.5
HISTORY_STEPS = 6
STOP_SPEED_MPS = 0.5
#: A degraded (sparse) feed's history is cut from this many seconds more of raw track than a clean one.
FEED_EXTRA_S = 1.0
#: The length of a vehicle-day: times are seconds since the Unix epoch, so a day is a UTC day.
DAY_S = 86400.0


@dataclass
class ExtractConfig:
    """How samples are cut from tracks. Times in seconds."""

    history_steps: int = HISTORY_STEPS
    step_s: float = STEP_S
    horizon_steps: int = HORIZON_STEPS
    stride_s: float = 1.0
    max_gap_s: float = 2.0
    #: Samples whose track is this old or older get a full history; younger ones a short one.
    min_history_states: int = 1
    #: The share of histories degraded as a fleet feed sends them, and how (:mod:`model_export.data.feeds`).
    feeds: FeedMix = field(default_factory=FeedMix)
    feed_seed: int = 0
    #: The agent frame's origin of each sample (``pose``, the frame of ``future``): the raster spec's anchor
    #: (:data:`service.history.ANCHORS`); :func:`build_samples` takes it from the preset.
    anchor: str = "newest"
    #: How omitted accel / yaw rate are derived (``RasterSpec.derive_window_s`` / ``derive_min_states``):
    #: :func:`build_samples` takes them from the preset too.
    derive_window_s: float = DERIVE_WINDOW_S
    derive_min_states: int = DERIVE_MIN_STATES
    derive_short_window_s: float | None = None
    derive_gamma: float = DERIVE_GAMMA

    @classmethod
    def for_spec(cls, spec: RasterSpec, **kwargs: Any) -> "ExtractConfig":
        """A config whose history grid, anchor and derivation are the raster spec's; ``kwargs`` set the rest."""
        return cls(history_steps=spec.history_steps, step_s=spec.history_step_s, **_sample_frame(spec), **kwargs)


def _sample_frame(spec: RasterSpec) -> dict[str, Any]:
    """The spec's settings that decide a sample's frame and inputs beyond its grid: the anchor and the derivation."""
    return {"anchor": spec.anchor, "derive_window_s": spec.derive_window_s, "derive_min_states": spec.derive_min_states,
            "derive_short_window_s": spec.derive_short_window_s, "derive_gamma": spec.derive_gamma}


def lookback_s(cfg: ExtractConfig, degraded: bool) -> float:
    """How much track before a sample's time its history reads, s: the history grid's span, one update period more
    for a degraded feed (a sparse feed's oldest update must precede the grid), or the anchor's window of reported
    states where that is longer (:data:`service.history.RAW_ANCHOR_WINDOWS_S`)."""
    span = (cfg.history_steps - 1) * cfg.step_s + (FEED_EXTRA_S if degraded else 0.0)
    return max(span, RAW_ANCHOR_WINDOWS_S.get(cfg.anchor, 0.0))


@dataclass
class RawSamples:
    """Extracted samples before rendering (arrays as in :mod:`model_export.data.samples`, plus ``site_id``)."""

    arrays: dict[str, npt.NDArray[Any]]
    site_ids: list[str]  # per-sample site id, parallel to the arrays
    skipped: Counter[str] = field(default_factory=Counter)
    anchor: str = "newest"  # ExtractConfig.anchor the samples were cut with: their pose and future frame

    def __len__(self) -> int:
        return int(self.arrays["state"].shape[0])

    def subset(self, idx: npt.NDArray[np.int64]) -> "RawSamples":
        return RawSamples({k: v[idx] for k, v in self.arrays.items()}, [self.site_ids[i] for i in idx], self.skipped,
                          self.anchor)

    @staticmethod
    def concat(parts: Sequence["RawSamples"]) -> "RawSamples":
        """The samples of ``parts`` one after the other (their skip counts added up; one anchor for all)."""
        anchors = sorted({p.anchor for p in parts})
        if len(anchors) > 1:
            raise ValueError(f"samples cut with different anchors {anchors} cannot be concatenated")
        skipped: Counter[str] = Counter()
        for p in parts:
            skipped.update(p.skipped)
        arrays = {k: np.concatenate([p.arrays[k] for p in parts]) for k in parts[0].arrays}
        return RawSamples(arrays, [s for p in parts for s in p.site_ids], skipped, anchors[0] if anchors else "newest")


def classify_manoeuvre(future_agent_m: npt.NDArray[np.float64], speeds_mps: npt.NDArray[np.float64]) -> str:
    """Label a future (H, 2, agent frame) with one of :data:`model_export.data.samples.MANOEUVRES`.

    ``stop``: the vehicle is below 0.5 m/s at some future step or moves < 2 m in total.
    Otherwise the heading change between the start (+x) and the direction of the last two
    future points decides: > 135° ``u_turn``, > 25° ``left`` (+y) / ``right``, else ``straight``.
    """
    dist = float(np.hypot(*future_agent_m[-1]))
    if dist < 2.0 or (speeds_mps.size and float(np.min(speeds_mps)) < STOP_SPEED_MPS):
        return "stop"
    d = future_agent_m[-1] - future_agent_m[-3]
    if float(np.hypot(*d)) < 0.5:
        d = future_agent_m[-1]
    ang = math.degrees(math.atan2(float(d[1]), float(d[0])))
    if abs(ang) > 135.0:
        return "u_turn"
    if ang > 25.0:
        return "left"
    if ang < -25.0:
        return "right"
    return "straight"


def _track_groups(cols: dict[str, npt.NDArray[Any]]) -> list[npt.NDArray[np.int64]]:
    site = np.asarray(cols["site_id"]).astype(str)
    track = np.asarray(cols["track_id"])
    t = np.asarray(cols["t"], dtype=np.float64)
    order = np.lexsort((t, track, site))
    s_sorted, k_sorted = site[order], track[order]
    change = np.ones(order.shape[0], dtype=bool)
    change[1:] = (s_sorted[1:] != s_sorted[:-1]) | (k_sorted[1:] != k_sorted[:-1])
    starts = np.flatnonzero(change)
    ends = np.append(starts[1:], order.shape[0])
    return [order[a:b] for a, b in zip(starts, ends)]


def extract_samples(cols: dict[str, npt.NDArray[Any]], cfg: ExtractConfig | None = None) -> RawSamples:
    """Cut samples from tracks columns (site frame). Rows need not be sorted."""
    cfg = cfg or ExtractConfig()
    k, h_steps, step = cfg.history_steps, cfg.horizon_steps, cfg.step_s
    out: dict[str, list[Any]] = {key: [] for key in (
        "state", "history", "history_len", "pose", "future", "future_site", "track_id", "t", "vehicle",
        "length_m", "width_m", "manoeuvre", "degraded", "anchor_weight")}
    hist_span = (k - 1) * step
    site_ids: list[str] = []
    skipped: Counter[str] = Counter()
    vt_index = {v: i for i, v in enumerate(VEHICLE_TYPES)}
    nan = float("nan")
    for idx in _track_groups(cols):
        t = np.asarray(cols["t"], dtype=np.float64)[idx]
        x = np.asarray(cols["x"], dtype=np.float64)[idx]
        y = np.asarray(cols["y"], dtype=np.float64)[idx]
        hd = np.asarray(cols["heading"], dtype=np.float64)[idx]
        sp = np.asarray(cols["speed"], dtype=np.float64)[idx]
        ac = np.asarray(cols["accel"], dtype=np.float64)[idx] if "accel" in cols else np.full(idx.shape, nan)
        yr = np.asarray(cols["yaw_rate"], dtype=np.float64)[idx] if "yaw_rate" in cols else np.full(idx.shape, nan)
        vtype = str(np.asarray(cols["vehicle_type"])[idx[0]])
        if vtype not in vt_index:
            skipped["unknown_vehicle_type"] += 1
            continue
        length, width = float(cols["length"][idx[0]]), float(cols["width"][idx[0]])
        site_id = str(np.asarray(cols["site_id"])[idx[0]])
        track_id = int(np.asarray(cols["track_id"])[idx[0]])
        feed_key = [cfg.feed_seed, zlib.crc32(site_id.encode()), track_id & 0x7FFFFFFF]
        feed_rng = np.random.default_rng(feed_key)
        t_end = t[-1] - h_steps * step
        # sample times on a stride grid from the track's first state
        n_s = int(math.floor((t_end - t[0]) / cfg.stride_s + 1e-6)) + 1 if t_end >= t[0] else 0
        for j in range(n_s):
            ts = t[0] + j * cfg.stride_s
            i_new = int(np.searchsorted(t, ts + 1e-6)) - 1  # newest logged state at or before ts
            if i_new < 0:
                continue
            ts = t[i_new]
            if ts > t_end + 1e-9:
                break
            i_old = int(np.searchsorted(t, ts - lookback_s(cfg, False) - 1e-6))
            sl = slice(i_old, i_new + 1)
            hist_cols = (t[sl], x[sl], y[sl], hd[sl], sp[sl], ac[sl], yr[sl])
            degraded = cfg.feeds.share > 0 and feed_rng.random() < cfg.feeds.share
            if degraded:  # a sparse feed needs one update period more of raw track to cover the history
                wide = slice(int(np.searchsorted(t, ts - hist_span - FEED_EXTRA_S - 1e-6)), i_new + 1)
                hist_cols = degrade(t[wide], x[wide], y[wide], hd[wide], sp[wide], ac[wide], yr[wide], feed_rng,
                                    cfg.feeds, max_gap_s=cfg.max_gap_s)
                if lookback_s(cfg, True) > hist_span + FEED_EXTRA_S:
                    # an anchor that averages more reported track gets its feed drawn over that track, from a
                    # generator of its own: the draws above stay, so every window is degraded or not as before
                    wide = slice(int(np.searchsorted(t, ts - lookback_s(cfg, True) - 1e-6)), i_new + 1)
                    hist_cols = degrade(t[wide], x[wide], y[wide], hd[wide], sp[wide], ac[wide], yr[wide],
                                        np.random.default_rng([*feed_key, j]), cfg.feeds, max_gap_s=cfg.max_gap_s)
            try:
                rh = resample(*hist_cols, steps=k, step_s=step, max_gap_s=cfg.max_gap_s, anchor=cfg.anchor,
                              derive_window_s=cfg.derive_window_s, derive_min_states=cfg.derive_min_states,
                              derive_short_window_s=cfg.derive_short_window_s, derive_gamma=cfg.derive_gamma)
            except HistoryError:
                skipped["bad_history"] += 1
                continue
            if len(rh) < cfg.min_history_states:
                continue
            ft = ts + step * np.arange(1, h_steps + 1)
            i_fut_end = int(np.searchsorted(t, ft[-1] - 1e-9)) + 1
            if np.max(np.diff(t[i_new:i_fut_end]), initial=0.0) > cfg.max_gap_s:
                skipped["future_gap"] += 1
                continue
            fx, fy = np.interp(ft, t, x), np.interp(ft, t, y)
            fsp = np.interp(ft, t, sp)
            origin = anchored(rh, cfg.anchor)  # the stored history stays as reported (the baselines')
            pose = origin.newest_pose
            fut_site = np.stack([fx, fy], axis=1)
            fut_agent = site_to_agent(fut_site, pose[:2], pose[2])
            hist = np.full((k, 7), np.nan, dtype=np.float32)
            arr = rh.as_array()
            arr[:, 0] -= arr[-1, 0]
            hist[k - len(rh):] = arr
            out["state"].append(rh.state_vector)
            out["history"].append(hist)
            out["history_len"].append(len(rh))
            out["pose"].append(np.array(pose))
            out["future"].append(fut_agent.astype(np.float32))
            out["future_site"].append(fut_site)
            out["track_id"].append(track_id)
            out["t"].append(ts)
            out["vehicle"].append(vt_index[vtype])
            out["length_m"].append(length)
            out["width_m"].append(width)
            out["manoeuvre"].append(MANOEUVRES.index(classify_manoeuvre(fut_agent, fsp)))
            out["degraded"].append(degraded)
            out["anchor_weight"].append(origin.reckoned_newest_weight)  # the stability figures move the origin by it
            site_ids.append(site_id)
    dtypes = {"state": np.float32, "history": np.float32, "history_len": np.int16, "pose": np.float64,
              "future": np.float32, "future_site": np.float64, "track_id": np.int32, "t": np.float64,
              "vehicle": np.int8, "length_m": np.float32, "width_m": np.float32, "manoeuvre": np.int8,
              "degraded": np.bool_, "anchor_weight": np.float32}
    shapes = {"state": (0, 3), "history": (0, k, 7), "pose": (0, 3), "future": (0, h_steps, 2), "future_site": (0, h_steps, 2)}
    arrays: dict[str, npt.NDArray[Any]] = {}
    for key, vals in out.items():
        arrays[key] = np.asarray(vals, dtype=dtypes[key]) if vals else np.zeros(shapes.get(key, (0,)), dtype=dtypes[key])
    return RawSamples(arrays, site_ids, skipped, cfg.anchor)


def split_sites(site_ids: Sequence[str], seed: int, fractions: tuple[float, float, float] = (0.70, 0.15, 0.15),
                strata: dict[str, str] | None = None) -> dict[str, list[str]]:
    """Assign whole sites to train / val / test, deterministic by ``seed``.

    With ≥ 3 sites each split gets at least one; the shares follow ``fractions`` of the site count. With
    ``strata`` (site id → stratum, e.g. drive side and site style), each stratum is split on its own with the
    same fractions, so every split holds every kind of site that has at least three of its kind.
    """
    sites = sorted(set(site_ids))
    if strata:
        groups: dict[str, list[str]] = {}
        for sid in sites:
            groups.setdefault(strata.get(sid, ""), []).append(sid)
        out: dict[str, list[str]] = {k: [] for k in SPLITS}
        for k, name in enumerate(sorted(groups)):
            part = split_sites(groups[name], seed + 7919 * k, fractions)
            for split in SPLITS:
                out[split].extend(part[split])
        return {k: sorted(v) for k, v in out.items()}
    rng = np.random.default_rng(seed)
    order = [sites[i] for i in rng.permutation(len(sites))]
    n = len(order)
    if n < 3:
        return {"train": order, "val": [], "test": []}
    n_val = max(1, int(round(fractions[1] * n)))
    n_test = max(1, int(round(fractions[2] * n)))
    n_train = n - n_val - n_test
    return {"train": sorted(order[:n_train]), "val": sorted(order[n_train:n_train + n_val]), "test": sorted(order[n_train + n_val:])}


def vehicle_days(cols: dict[str, npt.NDArray[Any]]) -> dict[tuple[str, int, int], tuple[float, float]]:
    """(site_id, track_id, UTC day) → (first, last) logged time of every vehicle-day of tracks ``cols``.

    A track is one vehicle's log; ``t`` is seconds since the Unix epoch, so ``floor(t / 86 400)`` is its UTC day
    (relative times all fall in day 0). Track ids must be integers (as :func:`extract_samples` needs them)."""
    t_all = np.asarray(cols["t"], dtype=np.float64)
    out: dict[tuple[str, int, int], tuple[float, float]] = {}
    for idx in _track_groups(cols):
        t = t_all[idx]
        site, track = str(np.asarray(cols["site_id"])[idx[0]]), int(np.asarray(cols["track_id"])[idx[0]])
        day = np.floor(t / DAY_S).astype(np.int64)
        starts = np.flatnonzero(np.r_[True, day[1:] != day[:-1]])
        for a, b in zip(starts, np.r_[starts[1:], len(t)]):
            out[(site, track, int(day[a]))] = (float(t[a]), float(t[b - 1]))
    return out


def split_by_time(raw: RawSamples, cols: dict[str, npt.NDArray[Any]], cfg: ExtractConfig,
                  fractions: Sequence[float] = (0.7, 0.8)) -> tuple[dict[str, npt.NDArray[np.int64]], dict[str, Any]]:
    """Split samples cut from ``cols`` by time within each vehicle-day (:func:`vehicle_days`), never at random.

    Each vehicle-day is cut at ``fractions`` of its time span (first to last logged state): with (0.7, 0.8) its
    first 70 % is ``train``, the next 10 % ``val`` and its last 20 % ``test``. A sample goes to the part that holds
    every logged state its window reads — from the first state of its history span ((k−1)·step seconds, one
    feed period more for a degraded history) to the state that closes its future — and is dropped when the
    window straddles a cut or a midnight, so overlapping windows never leak from one part into another.
    Returns ({split: sample indices}, a summary: the rule, vehicle-days, samples dropped at the cuts)."""
    if len(fractions) != len(SPLITS) - 1 or not all(a < b for a, b in zip((0.0, *fractions), (*fractions, 1.0))):
        raise ValueError(f"fractions must be {len(SPLITS) - 1} increasing values in (0, 1), got {list(fractions)}")
    days = vehicle_days(cols)
    cuts = {k: np.array([t0 + f * (t1 - t0) for f in fractions]) for k, (t0, t1) in days.items()}
    times: dict[tuple[str, int], npt.NDArray[np.float64]] = {}
    t_all = np.asarray(cols["t"], dtype=np.float64)
    for idx in _track_groups(cols):
        times[(str(np.asarray(cols["site_id"])[idx[0]]), int(np.asarray(cols["track_id"])[idx[0]]))] = t_all[idx]
    a = raw.arrays
    n = len(raw)
    degraded = a["degraded"].astype(bool) if "degraded" in a else np.zeros(n, dtype=bool)
    first = a["t"] - np.where(degraded, lookback_s(cfg, True), lookback_s(cfg, False))
    last = a["t"] + cfg.horizon_steps * cfg.step_s
    part = np.full(n, -1, dtype=np.int64)
    for i in range(n):
        tt = times[(raw.site_ids[i], int(a["track_id"][i]))]
        t_first = tt[min(int(np.searchsorted(tt, first[i] - 1e-6)), len(tt) - 1)]  # the oldest state read
        t_last = tt[min(int(np.searchsorted(tt, last[i] - 1e-9)), len(tt) - 1)]  # the state closing the future
        d0, d1 = int(np.floor(t_first / DAY_S)), int(np.floor(t_last / DAY_S))
        if d0 != d1:
            continue
        c = cuts[(raw.site_ids[i], int(a["track_id"][i]), d0)]
        p0, p1 = int(np.searchsorted(c, t_first, side="right")), int(np.searchsorted(c, t_last, side="right"))
        if p0 == p1:
            part[i] = p0
    by_split = {split: np.flatnonzero(part == k) for k, split in enumerate(SPLITS)}
    summary = {"rule": "by time within each vehicle-day (site, track, UTC day): "
                       + ", ".join(f"{split} {lo:.0%}-{hi:.0%}" for split, lo, hi in
                                   zip(SPLITS, (0.0, *fractions), (*fractions, 1.0)))
                       + " of its span; windows straddling a cut or a midnight dropped",
               "fractions": [float(f) for f in fractions], "vehicle_days": len(days),
               "dropped_at_cuts": int((part < 0).sum())}
    return by_split, summary


def content_hash(paths: Sequence[Path], extra: dict[str, Any] | None = None) -> str:
    """sha256 over the bytes of ``paths`` (in the given order) and a JSON ``extra``."""
    h = hashlib.sha256()
    for p in paths:
        h.update(p.name.encode())
        h.update(p.read_bytes())
    if extra:
        h.update(json.dumps(extra, sort_keys=True).encode())
    return h.hexdigest()


def _site_style(sm: SiteMap) -> str:
    """The generator's site style (``site.style`` in the map file: "road" or "pad"); "road" for other maps."""
    try:
        site = json.loads(Path(sm.source).read_text(encoding="utf-8")).get("site", {})
    except (OSError, ValueError):
        return "road"
    return str(site.get("style", "road")) if isinstance(site, dict) else "road"


def sample_history(arrays: dict[str, npt.NDArray[Any]], i: int, anchor: str = "newest") -> "ResampledHistory":
    """Sample ``i``'s history on the model grid (site frame, times relative to the newest state) from the
    samples arrays, as the rasterizer takes it. For a raw-window ``anchor`` (the samples' own,
    :data:`service.history.RAW_ANCHOR_WINDOWS_S`) the anchor computed when the sample was cut (its ``pose``) comes
    with it, since the reported states it was averaged from are not stored."""
    from service.history import ResampledHistory

    hl = int(arrays["history_len"][i])
    rows = arrays["history"][i, -hl:].astype(np.float64)
    t, x, y, heading, speed, accel, yaw_rate = (rows[:, c].copy() for c in range(7))
    if anchor not in RAW_ANCHOR_WINDOWS_S:
        return ResampledHistory(t, x, y, heading, speed, accel, yaw_rate)
    weight = float(arrays["anchor_weight"][i]) if "anchor_weight" in arrays else 1.0 / hl
    return ResampledHistory(t, x, y, heading, speed, accel, yaw_rate, reckoned_anchor=anchor,
                            reckoned_xy=(float(arrays["pose"][i, 0]), float(arrays["pose"][i, 1])),
                            reckoned_newest_weight=weight)


def render_split(
    raw: RawSamples, sites: dict[str, SiteMap], spec: RasterSpec, raster_path: Path, progress: bool = True
) -> None:
    """Rasterize every sample of ``raw`` into a raw uint8 memmap at ``raster_path`` (N, S, S, 3). ``ValueError`` if the
    samples were cut for another anchor than ``spec``'s (their poses would not be the rasters' centres)."""
    if raw.anchor != spec.anchor:
        raise ValueError(f"samples cut with anchor {raw.anchor!r} cannot be drawn with preset {spec.name!r} "
                         f"(anchor {spec.anchor!r}): cut them with ExtractConfig(anchor={spec.anchor!r})")
    n = len(raw)
    s = spec.size_px
    if n == 0:
        raster_path.write_bytes(b"")
        return
    mm = np.memmap(raster_path, dtype=np.uint8, mode="w+", shape=(n, s, s, 3))
    it: Any = range(n)
    if progress:
        from tqdm import tqdm

        it = tqdm(it, desc=f"rasterize {raster_path.stem}", unit="sample", mininterval=1.0)
    a = raw.arrays
    for i in it:
        rh = sample_history(a, i, raw.anchor)
        rasterize(sites[raw.site_ids[i]], rh, (float(a["length_m"][i]), float(a["width_m"][i])), spec, out=mm[i])
    mm.flush()
    del mm


def build_samples(
    cols: dict[str, npt.NDArray[Any]],
    maps_dir: Path,
    out_dir: Path,
    *,
    preset: str = DEFAULT_PRESET,
    seed: int = 0,
    cfg: ExtractConfig | None = None,
    dataset_hash: str = "",
    progress: bool = True,
    all_in: str | None = None,
    stratify: bool = True,
) -> dict[str, Any]:
    """Extract, split by site, pre-render, and write ``out_dir/<preset>/``. Returns the meta dict.

    ``all_in`` (a split name) puts every site in that split instead: a held-out evaluation set. ``stratify``
    splits each (drive side, site style) on its own (:func:`split_sites`), so validation and test hold
    left-hand and pad-dominated sites too.
    """
    spec = get_preset(preset)
    cfg = replace(cfg, **_sample_frame(spec)) if cfg is not None else ExtractConfig.for_spec(spec)
    sites = load_maps_dir(maps_dir)
    raw = extract_samples(cols, cfg)
    unknown = sorted(set(raw.site_ids) - set(sites))
    if unknown:
        raise ValueError(f"tracks name sites without a map in {maps_dir}: {unknown}")
    if all_in is not None and all_in not in SPLITS:
        raise ValueError(f"all_in {all_in!r} is not one of {SPLITS}")
    if all_in:
        splits = {k: (sorted(sites) if k == all_in else []) for k in SPLITS}
    else:
        strata: dict[str, str] | None = {sid: f"{sm.drive_side}/{_site_style(sm)}" for sid, sm in sites.items()} \
            if stratify else None
        splits = split_sites(list(sites), seed, strata=strata)
    site_arr = np.asarray(raw.site_ids)
    parts = {split: np.flatnonzero(np.isin(site_arr, splits[split])) if len(site_arr) else np.zeros(0, dtype=np.int64)
             for split in SPLITS}
    return write_samples(raw, parts, sites, out_dir, spec, cfg, seed=seed, dataset_hash=dataset_hash, progress=progress,
                         site_names=splits)


def write_samples(
    raw: RawSamples,
    parts: dict[str, npt.NDArray[np.int64]],
    sites: dict[str, SiteMap],
    out_dir: Path,
    spec: RasterSpec,
    cfg: ExtractConfig,
    *,
    seed: int = 0,
    dataset_hash: str = "",
    progress: bool = True,
    site_names: dict[str, list[str]] | None = None,
    extra_meta: dict[str, Any] | None = None,
) -> dict[str, Any]:
    """Write the samples ``parts[split]`` (indices into ``raw``) of every split to ``out_dir/<preset>/``: arrays,
    pre-rendered rasters and ``meta.json`` (plus ``extra_meta``). Returns the meta dict.

    ``site_names[split]`` lists the split's sites (the ``site`` array indexes it); default: the sites its
    samples come from."""
    folder = out_dir / spec.name
    folder.mkdir(parents=True, exist_ok=True)
    counts: dict[str, Any] = {}
    names_by_split: dict[str, list[str]] = {}
    for split in SPLITS:
        part = raw.subset(parts.get(split, np.zeros(0, dtype=np.int64)))
        names = list(site_names[split]) if site_names is not None else sorted(set(part.site_ids))
        names_by_split[split] = names
        arrays = dict(part.arrays)
        arrays["site"] = np.asarray([names.index(s) for s in part.site_ids], dtype=np.int16)
        np.savez(str(folder / f"{split}.npz"), **arrays)  # type: ignore[arg-type]
        render_split(part, sites, spec, folder / f"{split}_raster.u8", progress=progress)
        counts[split] = summarise_counts(part)
    meta = {
        "format_version": 1,
        "raster_spec": spec.model_dump(mode="json"),
        "horizon_steps": cfg.horizon_steps,
        "step_s": cfg.step_s,
        "horizon_s": cfg.horizon_steps * cfg.step_s,
        "stride_s": cfg.stride_s,
        "seed": seed,
        "sites": names_by_split,
        "drive_side": {name: sites[name].drive_side for part in names_by_split.values() for name in part},
        "vehicle_types": list(VEHICLE_TYPES),
        "manoeuvres": list(MANOEUVRES),
        "counts": counts,
        "skipped": dict(raw.skipped),
        "dataset_hash": dataset_hash,
        **(extra_meta or {}),
    }
    (folder / "meta.json").write_text(json.dumps(meta, indent=2))
    return meta


def summarise_counts(raw: RawSamples) -> dict[str, Any]:
    """Sample counts: total, per vehicle class, per manoeuvre, short histories."""
    a = raw.arrays
    return {
        "samples": len(raw),
        "per_vehicle": {v: int(np.sum(a["vehicle"] == i)) for i, v in enumerate(VEHICLE_TYPES)},
        "per_manoeuvre": {m: int(np.sum(a["manoeuvre"] == i)) for i, m in enumerate(MANOEUVRES)},
        "short_history": int(np.sum(a["history_len"] < a["history"].shape[1])) if len(raw) else 0,
        "degraded_feed": int(np.sum(a["degraded"])) if "degraded" in a and len(raw) else 0,
        "sites": len(set(raw.site_ids)),
    }


def main(argv: Sequence[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="python -m model_export.data.dataset", description="Tracks + maps → pre-rendered samples.")
    ap.add_argument("--tracks", required=True, help="tracks file (.csv or .parquet), site frame or lon/lat")
    ap.add_argument("--maps", required=True, help="folder of site .geojson maps")
    ap.add_argument("--out", required=True, help="output folder; samples go to OUT/<preset>/")
    ap.add_argument("--preset", default=DEFAULT_PRESET)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--stride-s", type=float, default=1.0, help="seconds between samples of a track")
    ap.add_argument("--degraded-share", type=float, default=0.0,
                    help="share of histories degraded as a fleet feed sends them (model_export/data/feeds.py); 0 = clean")
    args = ap.parse_args(argv)
    from model_export.world.tracks_io import read_tracks

    maps_dir = Path(args.maps)
    sites = load_maps_dir(maps_dir)
    cols = read_tracks(Path(args.tracks), projections={k: v.projection for k, v in sites.items()})
    h = content_hash([Path(args.tracks), *sorted(maps_dir.glob("*.geojson"))])
    meta = build_samples(cols, maps_dir, Path(args.out), preset=args.preset, seed=args.seed,
                         cfg=ExtractConfig(stride_s=args.stride_s, feeds=FeedMix(share=args.degraded_share),
                                           feed_seed=args.seed), dataset_hash=h)
    print(json.dumps(meta["counts"], indent=2))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
