"""The agent frame's origin on a noisy feed: how far each dead-reckoned average lands from where the vehicle is.

    python bench/anchor_window.py [--data data/default] [--split val] [--samples 3000] [--lookback-s 21]
                                  [--anchors 8,12,20:3,20:5,20:8,20:12] [--feeds fleet,mix]

Draws ``--samples`` windows at random from the tracks of a built dataset's split (vehicles with at least
``--lookback-s`` seconds of track before the window's time), feeds each one's track as the fleet feed of issue 13
(1 Hz, 1 m of position noise, course with 0.02 rad and speed with 0.2 m/s of noise: :mod:`model_export.data.feedclass`)
or as the training mix's degraded feeds (1-10 Hz, 0.3-2 m, jitter, drops and jumps: :class:`model_export.data.feeds.
FeedMix`), and prints the mean distance of each origin from the logged newest position:

* ``newest``: the newest fix as reported;
* ``W``: the plain mean of every reported state of the last ``W`` seconds, each carried forward to the newest time by
  the reported speeds and headings (:func:`service.history.dead_reckoned_raw`; ``8`` is the anchor
  ``dead_reckoned_8s``);
* ``W:TAU``: the same over ``W`` seconds, a state τ seconds old weighted 1 / (1 + (τ / TAU)²) (``20:5`` is
  ``dead_reckoned_20s_w5s``, preset ``cpu96v6``).

Every window has its whole lookback, so the figures are what a client that sends that much history gets; the
evaluation's windows (``evaluate --feeds``) include vehicles seen for a shorter time.
"""

from __future__ import annotations

import argparse
import math
import sys
from collections.abc import Iterator
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from model_export.data.feedclass import FEED_CLASSES  # noqa: E402
from model_export.data.feeds import FeedMix, degrade  # noqa: E402
from model_export.data.samples import SampleSet  # noqa: E402
from model_export.evaluation.evaluate import read_set_tracks  # noqa: E402
from service.history import dead_reckoned_raw  # noqa: E402
from service.maps import load_maps_dir  # noqa: E402

COLUMNS = ("t", "x", "y", "heading", "speed", "accel", "yaw_rate")


def feed_windows(tracks: dict[str, np.ndarray], mix: FeedMix, samples: int, lookback_s: float, seed: int = 0,
                 min_speed_mps: float | None = None) -> Iterator[tuple[list[np.ndarray], tuple[np.ndarray, ...]]]:
    """``samples`` random windows with ``lookback_s`` of track each, every one as logged (the :data:`COLUMNS`, the
    newest row last) and as ``mix`` feeds it (:func:`model_export.data.feeds.degrade`); with ``min_speed_mps`` only
    windows whose newest logged speed exceeds it."""
    key = np.char.add(np.char.add(tracks["site_id"].astype(str), "/"), tracks["track_id"].astype(str))
    order = np.lexsort((tracks["t"], key))
    cols = {k: np.asarray(tracks[k])[order] for k in COLUMNS}
    key = key[order]
    bounds = np.flatnonzero(np.r_[True, key[1:] != key[:-1], True])
    spans = np.array([cols["t"][b - 1] - cols["t"][a] for a, b in zip(bounds[:-1], bounds[1:])])
    long_enough = np.flatnonzero(spans > lookback_s + 1.0)
    if not len(long_enough):
        raise SystemExit(f"no track is longer than {lookback_s + 1.0} s")
    rng = np.random.default_rng(seed)
    drawn = 0
    while drawn < samples:
        j = int(rng.choice(long_enough))
        a, b = int(bounds[j]), int(bounds[j + 1])
        t = cols["t"][a:b].astype(np.float64)
        i = int(rng.integers(a, b))
        if cols["t"][i] - t[0] < lookback_s or (min_speed_mps is not None and cols["speed"][i] <= min_speed_mps):
            continue
        sl = slice(a + int(np.searchsorted(t, float(cols["t"][i]) - lookback_s)), i + 1)
        raw = [cols[c][sl].astype(np.float64) for c in COLUMNS]
        yield raw, degrade(*raw, np.random.default_rng([seed, drawn]), mix)
        drawn += 1


def origin_errors(tracks: dict[str, np.ndarray], mix: FeedMix, anchors: list[tuple[float, float | None]],
                  samples: int, lookback_s: float, seed: int = 0) -> dict[str, float]:
    """Mean distance (m) of each origin from the logged newest position over ``samples`` random windows."""
    errs: dict[str, list[float]] = {"newest": [], **{_label(a): [] for a in anchors}}
    for raw, (ts, xs, ys, hs, ss, _, _) in feed_windows(tracks, mix, samples, lookback_s, seed):
        truth = (float(raw[1][-1]), float(raw[2][-1]))
        errs["newest"].append(math.dist((float(xs[-1]), float(ys[-1])), truth))
        for window_s, tau_s in anchors:
            rx, ry, _ = dead_reckoned_raw(ts, xs, ys, hs, ss, window_s, tau_s)
            errs[_label((window_s, tau_s))].append(math.dist((rx, ry), truth))
    return {k: float(np.mean(v)) for k, v in errs.items()}


def _label(anchor: tuple[float, float | None]) -> str:
    window_s, tau_s = anchor
    return f"{window_s:g} s" if tau_s is None else f"{window_s:g} s, tau {tau_s:g} s"


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--data", type=Path, default=Path("data/default"))
    ap.add_argument("--preset", default=None, help="the samples whose split names the sites (default: any built)")
    ap.add_argument("--split", default="val")
    ap.add_argument("--samples", type=int, default=3000)
    ap.add_argument("--lookback-s", type=float, default=21.0, help="seconds of track each window has, s")
    ap.add_argument("--anchors", default="8,12,20:3,20:5,20:8,20:12",
                    help="comma-separated WINDOW_S[:TAU_S] (no TAU_S: the plain mean)")
    ap.add_argument("--feeds", default="fleet,mix", help="comma-separated: fleet, mix")
    args = ap.parse_args()
    anchors = []
    for item in args.anchors.split(","):
        window, _, tau = item.partition(":")
        anchors.append((float(window), float(tau) if tau else None))
    preset = args.preset or sorted(p.name for p in (args.data / "samples").iterdir() if p.is_dir())[-1]
    names = list(SampleSet.load(args.data / "samples" / preset, args.split).meta["sites"][args.split])
    sites = load_maps_dir(args.data / "maps")
    cols = read_set_tracks(args.data, sites)
    if cols is None:
        raise SystemExit(f"{args.data}: no tracks.parquet / tracks.csv to feed the windows from")
    keep = np.isin(np.asarray(cols["site_id"]).astype(str), names)
    tracks = {k: np.asarray(v)[keep] for k, v in cols.items()}
    mixes = {"fleet": FEED_CLASSES["fleet"], "mix": FeedMix(share=1.0)}
    print(f"{args.data} {args.split} split ({len(names)} sites), {args.samples} windows with {args.lookback_s:g} s of "
          "track; mean distance of the origin from the logged newest position, m")
    for name in args.feeds.split(","):
        mix = mixes[name]
        assert mix is not None
        res = origin_errors(tracks, mix, anchors, args.samples, args.lookback_s)
        print(f"  {name:5s} " + "  ".join(f"{k}: {v:.3f}" for k, v in res.items()))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
