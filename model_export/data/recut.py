"""``python -m model_export.data.recut``: cut a built dataset's samples again for another raster preset.

A dataset folder (``model_export.generate`` or ``model_export.data.realgeom``) holds its tracks, its maps and
``samples/<preset>/``. A preset that centres the agent frame elsewhere (``RasterSpec.anchor``) or draws otherwise
needs the samples cut and rendered again, from the same tracks with the same extraction settings and the same
split: this reads them from the existing samples (``meta.json``: seed, stride, sites per split) and the manifest
(the degraded-feed share), writes ``samples/<new preset>/`` beside the old one and adds it to the manifest.

The samples must come out the same apart from their frame: same windows, same degraded feeds, same histories as
reported (for a preset whose anchor reads more track, ``*v4``, the degraded feeds are drawn over that longer track,
so their histories are new and only the clean ones are compared; for a preset that derives omitted accel / yaw rate
otherwise, ``cpu96v5``, the columns before those are compared). That is checked against the source preset, and a mismatch (different settings than the source was cut
with) is an error, not a new dataset.

    python -m model_export.data.recut --data data/default --preset cpu96v3
"""

from __future__ import annotations

import argparse
import json
import time
from collections.abc import Sequence
from dataclasses import replace
from pathlib import Path
from typing import Any

import numpy as np

from model_export.data.dataset import ExtractConfig, extract_samples, lookback_s, write_samples
from model_export.data.feeds import FeedMix
from model_export.data.samples import SPLITS
from service.maps import load_maps_dir
from service.raster import RasterSpec, get_preset

#: Arrays that do not depend on the frame: they must agree with the source preset's exactly.
SAME_ARRAYS = ("track_id", "t", "vehicle", "degraded", "history", "history_len", "state", "future_site")
#: Of those, the ones a degraded feed sets: compared on the clean samples alone when the new preset's anchor reads
#: more track than the source's (:func:`model_export.data.dataset.lookback_s`), so its feeds are drawn anew.
FEED_ARRAYS = ("history", "history_len", "state")
#: Of those, the ones holding derived accel / yaw rate, and their columns before those (compared alone when the new
#: preset derives them otherwise: ``RasterSpec.derive_window_s`` / ``derive_min_states`` / ``derive_short_window_s``).
DERIVED_COLUMNS = {"history": 5, "state": 1}


def recut(data: Path, preset: str, source_preset: str | None = None, progress: bool = True) -> dict[str, Any]:
    """Write ``data/samples/<preset>/`` from the tracks and settings of ``data/samples/<source_preset>/`` (default:
    the manifest's first); returns the new samples' meta. ``ValueError`` if the samples differ beyond their frame."""
    from model_export.generate import DEFAULT_DEGRADED_SHARE
    from model_export.world.tracks_io import read_tracks

    manifest_path = data / "manifest.json"
    manifest = json.loads(manifest_path.read_text())
    src = source_preset or next(iter(manifest.get("samples", {})), None)
    if src is None:
        raise ValueError(f"{manifest_path} names no samples to cut again")
    if src == preset:
        raise ValueError(f"{data}: samples/{preset} is the source itself")
    src_dir = data / "samples" / src
    src_meta = json.loads((src_dir / "meta.json").read_text())
    spec = get_preset(preset)
    src_spec = src_meta["raster_spec"]
    if (spec.history_steps, spec.history_step_s) != (src_spec["history_steps"], src_spec["history_step_s"]):
        raise ValueError(f"preset {preset!r} has another history grid than {src!r}: cut new samples instead")
    share = float(manifest.get("degraded_share", DEFAULT_DEGRADED_SHARE))
    cfg = ExtractConfig.for_spec(spec, horizon_steps=int(src_meta["horizon_steps"]),
                                 stride_s=float(src_meta["stride_s"]), feeds=FeedMix(share=share),
                                 feed_seed=int(src_meta["seed"]))
    sites = load_maps_dir(data / "maps")
    cols = read_tracks(data / manifest.get("tracks_file", "tracks.parquet"),
                       projections={k: v.projection for k, v in sites.items()})
    raw = extract_samples(cols, cfg)
    names: dict[str, list[str]] = {k: list(v) for k, v in src_meta["sites"].items()}
    site_arr = np.asarray(raw.site_ids)
    parts = {split: np.flatnonzero(np.isin(site_arr, names.get(split, []))) if len(site_arr) else np.zeros(0, np.int64)
             for split in SPLITS}
    meta = write_samples(raw, parts, sites, data / "samples", spec, cfg, seed=int(src_meta["seed"]),
                         dataset_hash=src_meta.get("dataset_hash", ""), progress=progress, site_names=names,
                         extra_meta={"cut_again_from": src})
    new_dir = data / "samples" / preset
    src_full = RasterSpec.model_validate(src_spec)
    src_cfg = replace(cfg, anchor=src_full.anchor)
    # an anchor averaging more reported track draws each degraded feed over that longer track: its noise differs
    wider = any(lookback_s(cfg, d) != lookback_s(src_cfg, d) for d in (False, True))
    # another derivation of omitted accel / yaw rate changes those columns wherever a feed omitted them
    derive_keys = ("derive_window_s", "derive_min_states", "derive_short_window_s", "derive_gamma")
    derived = any(getattr(spec, k) != getattr(src_full, k) for k in derive_keys)
    for split in SPLITS:
        with np.load(src_dir / f"{split}.npz") as old, np.load(new_dir / f"{split}.npz") as new:
            clean = ~old["degraded"].astype(bool) if wider and "degraded" in old else None
            for key in SAME_ARRAYS:
                if key not in old:
                    continue
                a, b = old[key], new[key]
                if derived and key in DERIVED_COLUMNS and len(a) == len(b):
                    a, b = a[..., :DERIVED_COLUMNS[key]], b[..., :DERIVED_COLUMNS[key]]
                exact = True
                if clean is not None and key in FEED_ARRAYS and len(a) == len(b):
                    # interpolated from a longer stretch of the same states: equal to rounding (1e-14)
                    a, b, exact = a[clean], b[clean], a.dtype.kind != "f"
                same = (np.array_equal(a, b, equal_nan=a.dtype.kind == "f") if exact
                        else np.allclose(a, b, rtol=0.0, atol=1e-6, equal_nan=True))
                if not same:
                    raise ValueError(f"{split}: {key} differs from samples/{src}: the source was cut with other "
                                     f"settings (degraded share {share}?); {new_dir} is not a re-cut of it")
    manifest.setdefault("samples", {})[preset] = f"samples/{preset}"
    manifest_path.write_text(json.dumps(manifest, indent=2))
    return meta


def main(argv: Sequence[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="python -m model_export.data.recut", description=__doc__.split("\n")[0])
    ap.add_argument("--data", required=True, type=Path, help="dataset folder (manifest.json, tracks, maps/, samples/)")
    ap.add_argument("--preset", required=True, help="raster preset to cut and render the samples for")
    ap.add_argument("--from", dest="source", default=None, help="source samples preset (default: the manifest's first)")
    args = ap.parse_args(argv)
    t0 = time.perf_counter()
    meta = recut(args.data, args.preset, args.source)
    print(json.dumps({k: v["samples"] for k, v in meta["counts"].items()}), f"in {time.perf_counter() - t0:.0f} s")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
