"""On-disk format of pre-rendered training samples, and its reader.

Written by ``model_export.data.dataset`` (from tracks + maps), read by training, baselines and
evaluation. One folder per raster preset: ``DATA/samples/<preset>/``, holding for each split
(``train``, ``val``, ``test``):

* ``<split>.npz`` — arrays with N samples:

  ============== ================ ===========================================================
  key            dtype, shape     meaning
  ============== ================ ===========================================================
  state          float32 (N, 3)   newest resampled state: speed m/s, accel m/s², yaw_rate rad/s
  history        float32 (N, k, 7) resampled history, oldest first, site frame:
                                  t_rel_s (0 at newest), x_m, y_m, heading_rad, speed_mps,
                                  accel_mps2, yaw_rate_radps; rows before the first real state
                                  are NaN (short histories are front-padded)
  history_len    int16 (N,)       number of real rows in ``history`` (1..k)
  pose           float64 (N, 3)   the agent frame's origin, site frame: x_m, y_m of the newest
                                  position anchored as the preset says (as reported, or
                                  dead-reckoned: :func:`service.history.anchored`), heading_rad
                                  of the newest state. ``history`` stays as reported
  future         float32 (N, H, 2) ground-truth future positions, **agent frame**, metres
  future_site    float64 (N, H, 2) the same in the site frame
  site           int16 (N,)       index into ``meta.json``'s ``sites``
  track_id       int32 (N,)       track of the sample
  t              float64 (N,)     time of the newest state, seconds
  vehicle        int8 (N,)        index into ``meta.json``'s ``vehicle_types``
  length_m       float32 (N,)     vehicle length
  width_m        float32 (N,)     vehicle width
  manoeuvre      int8 (N,)        index into ``meta.json``'s ``manoeuvres``
  degraded       bool (N,)        whether the history was degraded as a fleet feed sends it
  anchor_weight  float32 (N,)     the newest reported position's weight in ``pose`` (1 as reported,
                                  1 / states averaged when dead-reckoned); absent in older sets
  ============== ================ ===========================================================

* ``<split>_raster.u8`` — a raw ``uint8`` memory-mappable array of shape (N, S, S, 3), RGB,
  the output of :func:`service.raster.rasterize` for each sample.
* ``meta.json`` — the RasterSpec, horizon, step, split sizes, ``sites`` (per split),
  ``drive_side`` (site id → "right"/"left"), ``vehicle_types``, ``manoeuvres`` and the
  dataset's content hash.

Samples are stored as rendered, in the real world. A model trained for one drive side
(``ModelConfig.drive_side``) sees the samples of other-side sites mirrored
(:func:`model_inputs`, :mod:`service.drive_side`), in training, evaluation and export alike.
"""

from __future__ import annotations

import json
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import numpy.typing as npt

from service.drive_side import mirror_rasters, mirror_states, needs_mirror
from service.raster import RasterSpec

SPLITS = ("train", "val", "test")
MANOEUVRES = ("straight", "left", "right", "u_turn", "stop")
VEHICLE_TYPES = ("pickup", "dump_truck", "haul_truck")


@dataclass
class SampleSet:
    """One split of pre-rendered samples. ``rasters`` is a read-only memmap (N, S, S, 3) uint8."""

    split: str
    spec: RasterSpec
    meta: dict[str, Any]
    arrays: dict[str, npt.NDArray[Any]]
    rasters: npt.NDArray[np.uint8]
    folder: Path | None = None
    _site_sides: list[str] | None = field(default=None, repr=False, compare=False)

    def __len__(self) -> int:
        return int(self.arrays["state"].shape[0])

    @property
    def horizon_steps(self) -> int:
        return int(self.arrays["future"].shape[1])

    @classmethod
    def load(cls, folder: str | Path, split: str) -> "SampleSet":
        """Open ``folder/<split>.npz`` and its raster memmap; ``ValueError`` if shapes disagree."""
        folder = Path(folder)
        if split not in SPLITS:
            raise ValueError(f"split {split!r} is not one of {SPLITS}")
        meta_path = folder / "meta.json"
        if not meta_path.is_file():
            raise ValueError(f"{meta_path}: missing; build the samples with python -m model_export.data.dataset")
        meta = json.loads(meta_path.read_text())
        spec = RasterSpec.model_validate(meta["raster_spec"])
        with np.load(folder / f"{split}.npz") as z:
            arrays = {k: z[k] for k in z.files}
        n = int(arrays["state"].shape[0])
        raster_path = folder / f"{split}_raster.u8"
        expected = n * spec.size_px * spec.size_px * 3
        size = raster_path.stat().st_size if raster_path.exists() else -1
        if size != expected:
            raise ValueError(f"{raster_path}: {size} bytes, expected {expected} for {n} samples of {spec.size_px} px")
        rasters: npt.NDArray[np.uint8]
        if n == 0:
            rasters = np.zeros((0, spec.size_px, spec.size_px, 3), dtype=np.uint8)
        else:
            rasters = np.memmap(raster_path, dtype=np.uint8, mode="r", shape=(n, spec.size_px, spec.size_px, 3))
        return cls(split=split, spec=spec, meta=meta, arrays=arrays, rasters=rasters, folder=folder)

    @classmethod
    def load_all(cls, folders: "list[str | Path]", split: str) -> "SampleSet":
        """``split`` of every folder, in order, as one set (:meth:`concat`; one folder: just :meth:`load`)."""
        return cls.concat([cls.load(f, split) for f in folders])

    @classmethod
    def concat(cls, parts: "list[SampleSet]") -> "SampleSet":
        """One split made of several sample sets (a training split and extra training data), in order.

        The parts must share the raster spec, the horizon and the array keys. Arrays and rasters are concatenated
        (the rasters read into memory); each part's ``site`` indices are shifted past the sites of the parts before
        it, so ``meta``'s ``sites`` and ``drive_side`` describe every sample. ``meta``'s ``dataset_hash`` becomes a
        hash of the parts' hashes (in order), so a run trained on the mix records what it was.
        """
        import hashlib

        if not parts:
            raise ValueError("concat needs at least one sample set")
        if len(parts) == 1:
            return parts[0]
        first = parts[0]
        for ds in parts[1:]:
            where = ds.folder or "a sample set"
            if ds.spec != first.spec:
                raise ValueError(f"{where}: raster spec {ds.spec.name} differs from {first.spec.name}")
            if set(ds.arrays) != set(first.arrays):
                raise ValueError(f"{where}: arrays {sorted(ds.arrays)} differ from {sorted(first.arrays)}")
            if ds.horizon_steps != first.horizon_steps:
                raise ValueError(f"{where}: horizon {ds.horizon_steps} steps differs from {first.horizon_steps}")
        names: list[str] = []
        sides: dict[str, str] = {}
        arrays: dict[str, list[npt.NDArray[Any]]] = {k: [] for k in first.arrays}
        for ds in parts:
            part_names = list(ds.meta.get("sites", {}).get(ds.split, []))
            part_sides = ds.site_drive_sides()
            for k, v in ds.arrays.items():
                arrays[k].append(v + len(names) if k == "site" else v)
            for n, side in zip(part_names, part_sides):
                if sides.setdefault(n, side) != side:
                    raise ValueError(f"site {n!r} is {side}-hand in {ds.folder} but {sides[n]}-hand before")
            names += part_names
        if len(names) > np.iinfo(np.int16).max:
            raise ValueError(f"{len(names)} sites do not fit the int16 site index")
        digest = hashlib.sha256("+".join(str(ds.meta.get("dataset_hash")) for ds in parts).encode()).hexdigest()
        meta = {**first.meta, "sites": {**first.meta.get("sites", {}), first.split: names}, "drive_side": sides,
                "dataset_hash": digest, "parts": [{"folder": str(ds.folder), "split": ds.split, "samples": len(ds),
                                                   "dataset_hash": ds.meta.get("dataset_hash")} for ds in parts]}
        out = {k: np.concatenate(v).astype(first.arrays[k].dtype, copy=False) for k, v in arrays.items()}
        rasters = np.concatenate([np.asarray(ds.rasters) for ds in parts])
        return cls(split=first.split, spec=first.spec, meta=meta, arrays=out, rasters=rasters, folder=None)

    def site_drive_sides(self) -> list[str]:
        """Drive side of each site of this split (index = the ``site`` array's value).

        From ``meta.json``'s ``drive_side``; samples built before that key existed fall back to the
        dataset's maps (``<folder>/../../maps/<site>.geojson``, the layout ``model_export.data.dataset`` writes).
        """
        if self._site_sides is not None:
            return self._site_sides
        names = list(self.meta.get("sites", {}).get(self.split, []))
        known: dict[str, str] = dict(self.meta.get("drive_side", {}))
        missing = [n for n in names if n not in known]
        if missing:
            maps = self.folder.parent.parent / "maps" if self.folder is not None else None
            for n in missing:
                path = maps / f"{n}.geojson" if maps is not None else None
                if path is None or not path.is_file():
                    raise ValueError(f"drive side of site {n!r}: not in meta.json and no map at {path}")
                known[n] = str(json.loads(path.read_text()).get("site", {}).get("drive_side", "right"))
        self._site_sides = [known[n] for n in names]  # read once: the fallback parses whole map files
        return self._site_sides

    def sample_drive_sides(self) -> npt.NDArray[np.str_]:
        """Drive side of each sample's site, (N,) strings."""
        return np.array(self.site_drive_sides(), dtype=str)[self.arrays["site"].astype(np.int64)]

    def mirror_mask(self, model_drive_side: str | None) -> npt.NDArray[np.bool_] | None:
        """Per sample: must it be mirrored for a model trained on ``model_drive_side`` traffic? None if nothing is."""
        if model_drive_side is None or len(self) == 0:
            return None
        sides = self.sample_drive_sides()
        mask = np.zeros(len(self), dtype=bool)
        for side in np.unique(sides):
            mask[sides == side] = needs_mirror(str(side), model_drive_side)
        return mask if mask.any() else None


def model_inputs(
    ds: SampleSet, idx: npt.NDArray[np.int64] | slice, mirror: npt.NDArray[np.bool_] | None
) -> tuple[npt.NDArray[np.uint8], npt.NDArray[np.float32], npt.NDArray[np.bool_] | None]:
    """(rasters (B,S,S,3) uint8, states (B,3) float32, the batch's mirror mask or None) as the model sees them.

    ``mirror`` is :meth:`SampleSet.mirror_mask`'s result; mirrored samples get their raster columns
    reversed and their yaw rate negated, and the caller negates y of the targets or the outputs
    for ``mask`` (:func:`service.drive_side.mirror_agent_xy`).
    """
    rasters = np.ascontiguousarray(ds.rasters[idx])
    states = np.ascontiguousarray(ds.arrays["state"][idx], dtype=np.float32)
    mask = None if mirror is None else mirror[idx]
    if mask is not None and mask.any():
        return mirror_rasters(rasters, mask), mirror_states(states, mask).astype(np.float32), mask
    return rasters, states, None
