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
  pose           float64 (N, 3)   newest x_m, y_m, heading_rad in the site frame
  future         float32 (N, H, 2) ground-truth future positions, **agent frame**, metres
  future_site    float64 (N, H, 2) the same in the site frame
  site           int16 (N,)       index into ``meta.json``'s ``sites``
  track_id       int32 (N,)       track of the sample
  t              float64 (N,)     time of the newest state, seconds
  vehicle        int8 (N,)        index into ``meta.json``'s ``vehicle_types``
  length_m       float32 (N,)     vehicle length
  width_m        float32 (N,)     vehicle width
  manoeuvre      int8 (N,)        index into ``meta.json``'s ``manoeuvres``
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
