"""Derived accel / yaw rate against the logged truth: the 2-s slope, the 1-s slope and the adaptive choice per feed.

    python bench/derive_error.py [--data data/default] [--split val] [--samples 3000] [--lookback-s 20]
                                 [--feeds exact2,exact10,fleet,mix,mix2plus]

Draws ``--samples`` windows of moving vehicles (newest logged speed above 0.5 m/s, ``--lookback-s`` of track each)
from a built dataset's split (``bench/anchor_window.py``'s draw), feeds each as a feed without accel or yaw rate
(``exact2`` / ``exact10``: exact states at 2 / 10 Hz; ``fleet``: the fleet feed of issue 13; ``mix``: the training
mix's degraded feeds, 1-10 Hz; ``mix2plus``: the same at 2-10 Hz only), derives both at the newest state the three
ways (:func:`service.history._derive` over 2 s and over 1 s, at least 3 states; :func:`service.history.
_derive_adaptive`, preset ``cpu96v7``) and prints each one's mean absolute error from the logged value.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from anchor_window import feed_windows  # noqa: E402

from model_export.data.feedclass import _EXACT, FEED_CLASSES  # noqa: E402
from model_export.data.feeds import FeedMix  # noqa: E402
from model_export.data.samples import SampleSet  # noqa: E402
from model_export.evaluation.evaluate import read_set_tracks  # noqa: E402
from service.history import _derive, _derive_adaptive  # noqa: E402
from service.maps import load_maps_dir  # noqa: E402
from service.raster import get_preset  # noqa: E402

FEEDS: dict[str, FeedMix] = {
    "exact2": FeedMix(**_EXACT, p_1hz=0.0, p_2hz=1.0, p_no_derivatives=1.0),  # type: ignore[arg-type]
    "exact10": FeedMix(**_EXACT, p_1hz=0.0, p_2hz=0.0, p_no_derivatives=1.0),  # type: ignore[arg-type]
    "mix": FeedMix(share=1.0, p_no_derivatives=1.0),
    "mix2plus": FeedMix(share=1.0, p_no_derivatives=1.0, p_1hz=0.0, p_2hz=0.5),
}


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--data", type=Path, default=Path("data/default"))
    ap.add_argument("--split", default="val")
    ap.add_argument("--samples", type=int, default=3000)
    ap.add_argument("--lookback-s", type=float, default=20.0, help="seconds of track each window has, s")
    ap.add_argument("--feeds", default="exact2,exact10,fleet,mix,mix2plus")
    args = ap.parse_args()
    spec = get_preset("cpu96v7")
    long_s, short_s = spec.derive_window_s, spec.derive_short_window_s
    assert short_s is not None
    k, gamma = spec.derive_min_states, spec.derive_gamma
    preset = sorted(p.name for p in (args.data / "samples").iterdir() if p.is_dir())[-1]
    names = list(SampleSet.load(args.data / "samples" / preset, args.split).meta["sites"][args.split])
    cols = read_set_tracks(args.data, load_maps_dir(args.data / "maps"))
    if cols is None:
        raise SystemExit(f"{args.data}: no tracks.parquet / tracks.csv to feed the windows from")
    keep = np.isin(np.asarray(cols["site_id"]).astype(str), names)
    tracks = {c: np.asarray(v)[keep] for c, v in cols.items()}
    print(f"{args.data} {args.split} split ({len(names)} sites), {args.samples} windows of moving vehicles with "
          f"{args.lookback_s:g} s of track; mean |derived - logged| at the newest state: yaw rate rad/s | accel m/s²")
    for name in args.feeds.split(","):
        mix = FEED_CLASSES["fleet"] if name == "fleet" else FEEDS[name]
        assert mix is not None
        errs: dict[str, list[float]] = {}
        for raw, (ts, _, _, hs, ss, _, _) in feed_windows(tracks, mix, args.samples, args.lookback_s, min_speed_mps=0.5):
            for col, values, truth in (("yaw", np.unwrap(hs), raw[6][-1]), ("accel", ss, raw[5][-1])):
                for how, got in ((f"{long_s:g} s", _derive(values, ts, long_s, k)[-1]),
                                 (f"{short_s:g} s", _derive(values, ts, short_s, k)[-1]),
                                 ("adaptive", _derive_adaptive(values, ts, long_s, short_s, k, gamma)[-1])):
                    errs.setdefault(f"{col} {how}", []).append(abs(float(got) - float(truth)))
        print(f"  {name:8s} " + "  ".join(f"{key}: {np.mean(v):.4f}" for key, v in errs.items()), flush=True)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
