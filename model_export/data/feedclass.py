"""The same held-out windows fed at each input quality, to measure what a worse feed costs.

A dataset's test split mixes clean and degraded histories at random (:mod:`model_export.data.feeds`). To see what
each kind of feed costs, this module cuts the split's windows again from the tracks, once per class, with every
history fed the same way, and renders them with the model's raster spec. Classes:

* ``clean_2hz`` — the logged 10 Hz states on the 2 Hz grid, accel and yaw rate as logged (the clean path);
* ``1hz`` — 1 Hz updates of the same states, accel and yaw rate as logged;
* ``no_derivatives`` — 2 Hz, no accel or yaw rate (the service derives them);
* ``fleet`` — the fleet feed of issue 13: 1 Hz positions with 1 m GNSS noise, course with 0.02 rad noise,
  speed with 0.2 m/s noise, no accel or yaw rate.

Windows are matched across classes by (site, track, time), so every class is scored on the same futures.
"""

from __future__ import annotations

import tempfile
from pathlib import Path
from typing import Any

import numpy as np
import numpy.typing as npt

from model_export.data.dataset import ExtractConfig, RawSamples, extract_samples, render_split
from model_export.data.feeds import FeedMix
from model_export.data.samples import SampleSet
from service.maps import SiteMap
from service.raster import RasterSpec

_EXACT = dict(share=1.0, jitter_s=0.0, p_drop=0.0, pos_sigma_m=(0.0, 0.0), p_jump=0.0, heading_sigma_rad=0.0,
              course_velocity_sigma_mps=0.0, can_speed_sigma_mps=0.0, gnss_speed_sigma_mps=0.0)
FEED_CLASSES: dict[str, FeedMix | None] = {
    "clean_2hz": None,
    "1hz": FeedMix(**_EXACT, p_1hz=1.0, p_2hz=0.0, p_no_derivatives=0.0),  # type: ignore[arg-type]
    "no_derivatives": FeedMix(**_EXACT, p_1hz=0.0, p_2hz=1.0, p_no_derivatives=1.0),  # type: ignore[arg-type]
    "fleet": FeedMix(**{**_EXACT, "pos_sigma_m": (1.0, 1.0), "heading_sigma_rad": 0.02, "can_speed_sigma_mps": 0.2,  # type: ignore[arg-type]
                        "gnss_speed_sigma_mps": 0.2}, p_1hz=1.0, p_2hz=0.0, p_no_derivatives=1.0),
}


def _keys(raw: RawSamples) -> list[tuple[str, int, int]]:
    a = raw.arrays
    return [(s, int(tr), int(round(t * 1000))) for s, tr, t in zip(raw.site_ids, a["track_id"], a["t"])]


def feed_class_sets(cols: dict[str, npt.NDArray[Any]], sites: dict[str, SiteMap], site_names: list[str],
                    spec: RasterSpec, classes: list[str] | None = None, seed: int = 0, workdir: Path | None = None,
                    max_samples: int | None = None, stride_s: float = 1.0,
                    extra: dict[str, FeedMix] | None = None) -> dict[str, SampleSet]:
    """One :class:`SampleSet` per class of the windows of ``site_names`` in the tracks ``cols``, rendered under
    ``workdir`` (a temporary folder if None: the memmaps live as long as the process). Same windows in each.
    ``extra`` names more classes (a feed mix each, every history degraded by it when its share is 1)."""
    known = {**FEED_CLASSES, **(extra or {})}
    names = classes or list(FEED_CLASSES)
    unknown = sorted(set(names) - set(known))
    if unknown:
        raise ValueError(f"unknown feed classes {unknown}; known: {list(known)}")
    keep = np.isin(np.asarray(cols["site_id"]).astype(str), site_names)
    part = {k: np.asarray(v)[keep] for k, v in cols.items()}
    raws: dict[str, RawSamples] = {}
    for name in names:
        mix = known[name] or FeedMix()
        cfg = ExtractConfig.for_spec(spec, feeds=mix, feed_seed=seed, stride_s=stride_s)
        raws[name] = extract_samples(part, cfg)
    common = set.intersection(*(set(_keys(r)) for r in raws.values()))
    order = sorted(common)
    if max_samples is not None and len(order) > max_samples:
        pick = np.sort(np.random.default_rng(seed).choice(len(order), max_samples, replace=False))
        order = [order[i] for i in pick]
    folder = Path(workdir) if workdir is not None else Path(tempfile.mkdtemp(prefix="mmp-feeds-"))
    folder.mkdir(parents=True, exist_ok=True)
    out: dict[str, SampleSet] = {}
    for name, raw in raws.items():
        index = {k: i for i, k in enumerate(_keys(raw))}
        sub = raw.subset(np.array([index[k] for k in order], dtype=np.int64))
        arrays = dict(sub.arrays)
        arrays["site"] = np.asarray([site_names.index(s) for s in sub.site_ids], dtype=np.int16)
        path = folder / f"{name}_raster.u8"
        render_split(sub, sites, spec, path, progress=False)
        s = spec.size_px
        rasters = (np.memmap(path, dtype=np.uint8, mode="r", shape=(len(sub), s, s, 3)) if len(sub)
                   else np.zeros((0, s, s, 3), np.uint8))
        meta = {"sites": {"test": site_names}, "drive_side": {n: sites[n].drive_side for n in site_names},
                "step_s": spec.history_step_s, "feed_class": name}
        out[name] = SampleSet("test", spec, meta, arrays, rasters, None)
    return out


__all__ = ["FEED_CLASSES", "feed_class_sets"]
