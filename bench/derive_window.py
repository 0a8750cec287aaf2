"""Derived accel / yaw rate: what the derivation (``RasterSpec.derive_window_s`` / ``derive_min_states``) costs per feed.

    python bench/derive_window.py [--data data/default] [--model models/default.pt] [--preset cpu96v5]
                                  [--windows 2.0:2,2.0:3,1.0:3,3.0:3,2.0:3:1.0] [--split test] [--samples 2000]
                                  [--classes clean_2hz,no_derivatives,fleet,mix]

Re-feeds the same windows of a built dataset's split at four input qualities (``clean_2hz``, ``no_derivatives``: 2 Hz
without accel or yaw rate, ``fleet``: 1 Hz with noise and without them; :mod:`model_export.data.feedclass`; and
``mix``: the training mix's degraded feeds, 1-10 Hz with jitter, dropped updates and noise, every one without accel
or yaw rate) once per
derivation (``WINDOW_S:MIN_STATES[:SHORT_S]``: the least-squares window, the fewest reported states it is widened
to, and for the adaptive derivation its shorter window, ``RasterSpec.derive_short_window_s``) and
prints minADE of the model and of the physics baselines for each. The model is the one given, trained with the
derivation of its own raster spec, so its figures for the others are fed inputs it was not trained on, while the
baselines' are not.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from model_export.data.feedclass import feed_class_sets  # noqa: E402
from model_export.data.feeds import FeedMix  # noqa: E402
from model_export.data.samples import SampleSet  # noqa: E402
from model_export.evaluation.evaluate import baselines, predict_model, read_set_tracks  # noqa: E402
from service.maps import load_maps_dir  # noqa: E402
from service.raster import get_preset  # noqa: E402


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--data", type=Path, default=Path("data/default"))
    ap.add_argument("--model", type=Path, default=Path("models/default.pt"))
    ap.add_argument("--preset", default="cpu96v5", help="the test samples' preset (their sites)")
    ap.add_argument("--windows", default="2.0:2,2.0:3,1.0:3,3.0:3",
                    help="comma-separated derivations WINDOW_S[:MIN_STATES[:SHORT_S]] (min states default 2; "
                         "SHORT_S: the adaptive derivation's shorter window)")
    ap.add_argument("--split", default="test")
    ap.add_argument("--classes", default="clean_2hz,no_derivatives,fleet,mix", help="comma-separated feed classes")
    ap.add_argument("--samples", type=int, default=2000)
    args = ap.parse_args()
    sites = load_maps_dir(args.data / "maps")
    names = list(SampleSet.load(args.data / "samples" / args.preset, args.split).meta["sites"][args.split])
    cols = read_set_tracks(args.data, sites)
    if cols is None:
        raise SystemExit(f"{args.data}: no tracks.parquet / tracks.csv to re-feed the windows from")
    base = get_preset(args.preset)
    for item in args.windows.split(","):
        window, _, rest = item.partition(":")
        states, _, short = rest.partition(":")
        window_s, min_states, short_s = float(window), int(states or 2), float(short) if short else None
        spec = base.model_copy(update={"derive_window_s": window_s, "derive_min_states": min_states,
                                       "derive_short_window_s": short_s})
        sets = feed_class_sets(cols, sites, names, spec, classes=args.classes.split(","),
                               extra={"mix": FeedMix(share=1.0, p_no_derivatives=1.0)},
                               max_samples=args.samples)
        row = []
        for name, fs in sets.items():
            gt = fs.arrays["future"].astype(np.float64)
            traj, _ = predict_model(args.model, fs)
            model_ade = float(np.hypot(*(traj - gt[:, None]).transpose(3, 0, 1, 2)).mean(-1).min(1).mean())
            phys = {p.method: float(np.hypot(*(p.traj[:, 0] - gt).transpose(2, 0, 1)).mean()) for p in baselines(fs)}
            row.append(f"{name}: model {model_ade:.3f}, " + ", ".join(f"{k} {v:.3f}" for k, v in phys.items()))
        adaptive = f", adaptive with {short_s:.1f} s" if short_s is not None else ""
        print(f"window {window_s:.1f} s, >= {min_states} states{adaptive} (minADE m, {len(gt)} windows) | "
              + " | ".join(row), flush=True)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
