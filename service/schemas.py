"""The API's pydantic models (request, response, errors, probes) and the map-file contract, plus the
command that writes their JSON Schema files::

    python -m service.schemas --out schemas/          # write
    python -m service.schemas --out schemas/ --check  # exit 1 when the committed files drifted

Frames and units (docs/design.md §Frames): site frame metres (+x east, +y north from the site origin),
WGS84 lon/lat degrees, headings radians counter-clockwise from east, seconds, m/s, m/s², rad/s.
"""

from __future__ import annotations

import argparse
import json
import sys
from collections.abc import Sequence
from pathlib import Path
from typing import Annotated, Any, Literal

from pydantic import BaseModel, ConfigDict, Field, PrivateAttr

from service.history import MAX_SPEED_MPS
from service.mapfile import SiteMapFile
from service.model import ModelMetadata
from service.raster import DEFAULT_VEHICLE_SIZE_M

Frame = Literal["local", "wgs84"]
VehicleType = Literal["pickup", "dump_truck", "haul_truck", "unknown"]

#: Vehicle box (length, width) in metres used when a request gives no ``length_m``/``width_m``.
VEHICLE_SIZES_M: dict[str, tuple[float, float]] = {
    "pickup": (5.2, 2.0),
    "dump_truck": DEFAULT_VEHICLE_SIZE_M,
    "haul_truck": (13.4, 6.7),
    "unknown": DEFAULT_VEHICLE_SIZE_M,
}
MAX_VEHICLE_LENGTH_M = 30.0
MAX_VEHICLE_WIDTH_M = 15.0

#: Accepted ranges (422 outside). Derived accel / yaw rate are clipped to the same ranges before the model sees them.
MAX_ABS_T_S = 1e11
MAX_ABS_XY_M = 1e6
MAX_ABS_HEADING_RAD = 1e6
MAX_ABS_ACCEL_MPS2 = 100.0
MAX_ABS_YAW_RATE_RADPS = 10.0

WarningCode = Literal["outside_site_bounds", "all_modes_non_drivable", "short_history"]

_T0 = 1765600000.0
_EXAMPLE_LOCAL: dict[str, Any] = {
    "site_id": "demo-pit",
    "frame": "local",
    "filter_non_drivable": True,
    "agents": [
        {
            "agent_id": "haul-17",
            "vehicle_type": "haul_truck",
            "length_m": 13.4,
            "width_m": 6.7,
            "history": [
                {"t": _T0 + 0.5 * i, "x": x, "y": y, "heading": h, "speed": 8.0, "accel": 0.0, "yaw_rate": 0.0}
                for i, (x, y, h) in enumerate(
                    [(-270.0, -1.69, -0.131), (-266.0, -2.22, -0.13), (-262.0, -2.74, -0.129),
                     (-258.0, -3.26, -0.128), (-254.0, -3.77, -0.126), (-250.0, -4.27, -0.124)]
                )
            ],
        }
    ],
}
_EXAMPLE_WGS84: dict[str, Any] = {
    "site_id": "demo-pit",
    "frame": "wgs84",
    "agents": [
        {
            "agent_id": "pickup-3",
            "vehicle_type": "pickup",
            "history": [
                {"t": _T0 + 0.5 * i, "lon": lon, "lat": lat, "heading": -0.124, "speed": 8.0}
                for i, (lon, lat) in enumerate(
                    [(117.7022289, 29.00498469), (117.70226995, 29.00497995), (117.70231101, 29.00497524),
                     (117.70235206, 29.00497058), (117.70239311, 29.00496598), (117.70243417, 29.00496145)]
                )
            ],
        }
    ],
}
EXAMPLES: dict[str, dict[str, Any]] = {"local": _EXAMPLE_LOCAL, "wgs84": _EXAMPLE_WGS84}

_STRICT = ConfigDict(extra="forbid", strict=True, allow_inf_nan=False)


# ----------------------------------------------------------------------------- request

# A position in either frame (a /predict history state, a streamed update): exactly one pair, by the request's frame.
SiteX = Annotated[float | None, Field(ge=-MAX_ABS_XY_M, le=MAX_ABS_XY_M, description="Site frame, metres east of the site origin. Required with frame 'local', absent with 'wgs84'.")]
SiteY = Annotated[float | None, Field(ge=-MAX_ABS_XY_M, le=MAX_ABS_XY_M, description="Site frame, metres north of the site origin. Required with frame 'local', absent with 'wgs84'.")]
Lon = Annotated[float | None, Field(ge=-180.0, le=180.0, description="WGS84 longitude, degrees. Required with frame 'wgs84', absent with 'local'.")]
Lat = Annotated[float | None, Field(ge=-90.0, le=90.0, description="WGS84 latitude, degrees. Required with frame 'wgs84', absent with 'local'.")]


class State(BaseModel):
    """One observed state of a vehicle. Exactly one position pair: ``x``/``y`` (frame 'local') or ``lon``/``lat`` ('wgs84')."""

    model_config = _STRICT

    t: float = Field(ge=-MAX_ABS_T_S, le=MAX_ABS_T_S,
                     description="Time of the state, seconds (any epoch, e.g. Unix time). Strictly increasing along the history.")
    x: SiteX = None
    y: SiteY = None
    lon: Lon = None
    lat: Lat = None
    heading: float = Field(ge=-MAX_ABS_HEADING_RAD, le=MAX_ABS_HEADING_RAD, description="Heading, radians counter-clockwise from east (site +x for 'local', true east for 'wgs84').")
    speed: float = Field(ge=0.0, le=MAX_SPEED_MPS, description=f"Speed over ground, m/s (0 to {MAX_SPEED_MPS:g}).")
    accel: float | None = Field(default=None, ge=-MAX_ABS_ACCEL_MPS2, le=MAX_ABS_ACCEL_MPS2,
                                description="Longitudinal acceleration, m/s². Derived from speeds when absent.")
    yaw_rate: float | None = Field(default=None, ge=-MAX_ABS_YAW_RATE_RADPS, le=MAX_ABS_YAW_RATE_RADPS,
                                   description="Yaw rate, rad/s counter-clockwise. Derived from headings when absent.")


class Agent(BaseModel):
    """One human-driven vehicle to predict."""

    model_config = _STRICT

    agent_id: str = Field(min_length=1, max_length=128, description="Client's id of the vehicle; unique within the request.")
    vehicle_type: VehicleType | None = Field(default=None,
        description="Sets the default box: pickup 5.2 x 2.0 m, dump_truck 9.0 x 4.0 m, haul_truck 13.4 x 6.7 m; "
        "'unknown' or absent: 9.0 x 4.0 m (dump truck). Any other string is refused (422).",
    )
    length_m: float | None = Field(default=None, gt=0.0, le=MAX_VEHICLE_LENGTH_M, description="Vehicle length, metres (overrides the type's default).")
    width_m: float | None = Field(default=None, gt=0.0, le=MAX_VEHICLE_WIDTH_M, description="Vehicle width, metres (overrides the type's default).")
    history: list[State] = Field(
        min_length=1,
        description="Recent states, oldest first, at any rate (resampled to the model's grid); times strictly increasing, "
        "gaps at most MMP_MAX_HISTORY_GAP_S (default 2 s), at most MMP_MAX_HISTORY_STATES states (default 1000), else 422. "
        "A model whose raster anchor averages the last 8 s of states (GET /v1/model: raster_spec.anchor "
        "'dead_reckoned_8s', the shipped one) starts its modes closer to the truth from 8 s of a noisy feed than from less.",
    )


class PredictRequest(BaseModel):
    """Body of ``POST /predict`` and ``POST /v1/render``."""

    model_config = ConfigDict(extra="forbid", strict=True, allow_inf_nan=False,
                              json_schema_extra={"examples": [_EXAMPLE_LOCAL, _EXAMPLE_WGS84]})

    site_id: str | None = Field(default=None, max_length=64, description="Site of the agents; may be omitted when exactly one site is loaded (GET /v1/sites).")
    frame: Frame = Field(default="local", description="'local': positions are site-frame x/y metres; 'wgs84': lon/lat degrees. Answers use the same frame.")
    filter_non_drivable: bool = Field(default=True, description="Zero the probability of modes whose path crosses non-drivable ground and renormalise the rest."
    )
    map_version: str | None = Field(
        default=None, min_length=1, max_length=100,
        description="Optional: the map the client works with, as GET /v1/sites lists it: the file's sha256 (hex) or "
        "the file's own site.version. 409 when the service holds another version of the site's map.")
    agents: list[Agent] = Field(
        min_length=1, description="Vehicles to predict, at most MMP_MAX_AGENTS_PER_REQUEST (default 256; 413 above). /v1/render takes exactly one."
    )
    #: Set by the streaming path only (histories from the track buffer are site frame; the answer's frame may not be).
    _answer_frame: str | None = PrivateAttr(default=None)

    @property
    def answer_frame(self) -> str:
        """The frame of the answer's points: the request's, or what GET /v1/sites/{site_id}/predictions asked for."""
        return self._answer_frame or self.frame


class Observation(BaseModel):
    """One position update of a vehicle (``POST /v1/sites/{site_id}/observations``). Field rules and units as a
    ``/predict`` history state; heading and speed may be absent (then derived from the vehicle's buffered positions)."""

    model_config = _STRICT

    agent_id: str = Field(min_length=1, max_length=128, description="Client's id of the vehicle.")
    t: float = Field(ge=-MAX_ABS_T_S, le=MAX_ABS_T_S, description="GNSS measurement time, seconds (any epoch, the same "
                     "for every vehicle of the site, e.g. Unix time).")
    x: SiteX = None
    y: SiteY = None
    lon: Lon = None
    lat: Lat = None
    heading: float | None = Field(default=None, ge=-MAX_ABS_HEADING_RAD, le=MAX_ABS_HEADING_RAD, description="Heading, radians counter-clockwise from east (site +x for 'local', true east for 'wgs84'). Absent: the course between this vehicle's buffered positions.")
    speed: float | None = Field(default=None, ge=0.0, le=MAX_SPEED_MPS, description=f"Speed over ground, m/s (0 to {MAX_SPEED_MPS:g}). Absent: distance over time between buffered positions.")
    accuracy_m: float | None = Field(default=None, gt=0.0, le=1000.0, description="1-sigma horizontal accuracy of the position, metres (kept with the state; informational).")
    vehicle_type: VehicleType | None = Field(default=None, description="As in /predict; the latest given is kept.")
    length_m: float | None = Field(default=None, gt=0.0, le=MAX_VEHICLE_LENGTH_M, description="Vehicle length, metres.")
    width_m: float | None = Field(default=None, gt=0.0, le=MAX_VEHICLE_WIDTH_M, description="Vehicle width, metres.")


class ObservationsRequest(BaseModel):
    """Body of ``POST /v1/sites/{site_id}/observations``: a batch of position updates, any vehicles, any order."""

    model_config = _STRICT

    frame: Frame = Field(default="local", description="'local': x/y site-frame metres; 'wgs84': lon/lat degrees.")
    observations: list[Observation] = Field(min_length=1, description="Position updates, at most "
                                            "MMP_STREAM_MAX_OBSERVATIONS per request (413 above).")


class ObservationsResponse(BaseModel):
    site_id: str
    accepted: int = Field(description="Updates added to the track buffer.")
    duplicates: int = Field(description="Updates dropped: the vehicle already has a state at that time.")
    out_of_order: int = Field(description="Accepted updates older than the vehicle's newest state (put in order).")
    too_old: int = Field(description="Updates dropped: older than the buffer's window (MMP_STREAM_KEEP_S) behind "
                         "the vehicle's newest state.")
    vehicles: int = Field(description="Live vehicles of the site after this batch.")


class ConflictsRequest(PredictRequest):
    """Body of ``POST /v1/conflicts``: a ``/predict`` body, plus the safety distance."""

    safety_distance_m: float | None = Field(
        default=None, gt=0.0, le=200.0,
        description="Two footprints closer than this conflict, metres. Default: MMP_CONFLICT_SAFETY_DISTANCE_M (5 m), "
        "or per vehicle type MMP_CONFLICT_SAFETY_BY_TYPE_M (a pair uses the larger of its two).")


# ----------------------------------------------------------------------------- response


class ModelRef(BaseModel):
    """The model that answered."""

    name: str = Field(description="Model name from its metadata.")
    version: str = Field(description="Model version from its metadata.")
    sha256: str = Field(description="SHA-256 of the model file, hex.")
    modes: int = Field(description="Futures predicted per agent.")
    horizon_s: float = Field(description="How far ahead the futures reach, seconds.")
    step_s: float = Field(description="Spacing of trajectory points, seconds.")


class LocalPoint(BaseModel):
    """A predicted position in the site frame (answers to frame 'local')."""

    t: float = Field(description="Time, seconds, same epoch as the request: newest state's t + k·step_s, k = 1..H.")
    x: float = Field(description="Site frame, metres east of the origin.")
    y: float = Field(description="Site frame, metres north of the origin.")


class Wgs84Point(BaseModel):
    """A predicted position in WGS84 (answers to frame 'wgs84')."""

    t: float = Field(description="Time, seconds, same epoch as the request: newest state's t + k·step_s, k = 1..H.")
    lon: float = Field(description="Longitude, degrees.")
    lat: float = Field(description="Latitude, degrees.")


class Mode(BaseModel):
    """One predicted future."""

    probability: float = Field(description="Probability after the drivable filter (equals raw_probability when the filter is off or every mode failed).")
    raw_probability: float = Field(description="The model's probability before the filter.")
    drivable: bool = Field(description="Whether the path stays on drivable ground (always checked; only zeroes the probability when filter_non_drivable).")
    trajectory: list[LocalPoint] | list[Wgs84Point] = Field(description="One point per model step after the newest state, in the request's frame.")


class PredictionWarning(BaseModel):
    """Something the client should know about one agent's prediction."""

    code: WarningCode = Field(description="'outside_site_bounds': the newest position lies outside the site's drivable bounding box; "
                              "'all_modes_non_drivable': every mode failed the filter, raw probabilities kept; "
                              "'short_history': fewer states than the model's history grid.")
    message: str = Field(description="Human-readable detail.")


class AgentPrediction(BaseModel):
    """The futures of one agent."""

    agent_id: str = Field(description="As in the request.")
    modes: list[Mode] = Field(description="Sorted by probability, descending; probabilities sum to 1.")
    warnings: list[PredictionWarning] = Field(description="Empty when all is well.")


class MapVersion(BaseModel):
    """Which map of a site an answer was computed on."""

    sha256: str = Field(description="SHA-256 of the site's map file as loaded, hex.")
    version: str | None = Field(description="The file's own site.version, when it has one.")


class PredictResponse(BaseModel):
    """Answer of ``POST /predict``: predictions in request order."""

    site_id: str = Field(description="The site used.")
    map_version: MapVersion = Field(description="The map the answer was computed on (mine roads change daily).")
    frame: Frame = Field(description="Frame of the trajectory points (the request's).")
    model: ModelRef
    predictions: list[AgentPrediction]


class ConflictItem(BaseModel):
    """Two vehicles that may come within the safety distance of each other within the horizon."""

    agent_ids: list[str] = Field(min_length=2, max_length=2, description="The pair, in request order.")
    probability: float = Field(description="Σ p_a[i]·p_b[j] over the mode pairs whose footprints come within the "
                               "safety distance, the two vehicles' modes taken as independent.")
    earliest_t: float = Field(description="First time a conflicting mode pair comes within the safety distance, s "
                              "(the request's epoch).")
    min_distance_m: float = Field(description="Smallest footprint-to-footprint distance over the conflicting mode "
                                  "pairs, metres (0: the boxes overlap).")
    modes: list[int] = Field(min_length=2, max_length=2, description="The likeliest conflicting mode pair, as ranks "
                             "in each agent's /predict answer (0 = its likeliest mode).")
    safety_distance_m: float = Field(description="The safety distance used for this pair, metres.")


class ConflictsResponse(BaseModel):
    """Answer of ``POST /v1/conflicts``: pairs with a conflict probability above 0, most likely first."""

    site_id: str
    map_version: MapVersion
    model: ModelRef
    safety_distance_m: float | None = Field(description="The request's safety distance, or null when the "
                                            "defaults (by vehicle type) applied.")
    conflicts: list[ConflictItem]


# ----------------------------------------------------------------------------- errors and probes


class ErrorDetail(BaseModel):
    """One validation problem (FastAPI's format)."""

    type: str = Field(description="Machine-readable kind, e.g. 'missing', 'finite_number', 'history'.")
    loc: list[str | int] = Field(description="Path to the bad value, e.g. ['body', 'agents', 0, 'history', 3, 't'].")
    msg: str = Field(description="What is wrong, echoing the bad value.")
    input: Any = Field(default=None, description="The offending value when it is a scalar.")


class ValidationErrorResponse(BaseModel):
    """422: the body breaks the schema or its meaning."""

    detail: list[ErrorDetail]


class ErrorResponse(BaseModel):
    """Any other error (404, 413, 415, 500, 503)."""

    detail: str = Field(description="What went wrong.")
    reason: str | None = Field(default=None, description="503 only: 'not_ready', 'queue_full' or 'stopping'.")
    loaded_sites: list[str] | None = Field(default=None, description="404 only: the site ids that are loaded.")
    map_version: MapVersion | None = Field(default=None, description="409 map version mismatch only: the map the "
                                           "service holds for the site.")
    request_id: str | None = Field(default=None, description="The request's X-Request-ID.")


class LiveResponse(BaseModel):
    status: Literal["alive"] = "alive"


class ReadyResponse(BaseModel):
    status: Literal["ready", "not_ready"]
    reason: str | None = Field(default=None, description="Why not ready: 'starting', 'warming_up', 'draining' or a load failure.")
    streams: Literal["rebuilding", "ready"] | None = Field(
        default=None, description="The streamed-position buffer: 'rebuilding' until MMP_STREAM_KEEP_S after the "
        "first observation since start-up (the predictions of streamed vehicles may rest on short histories until "
        "then), then 'ready'. /predict does not depend on it.")


class Origin(BaseModel):
    lon: float = Field(description="Site origin longitude, degrees.")
    lat: float = Field(description="Site origin latitude, degrees.")


class SiteRepair(BaseModel):
    """A map feature whose geometry was invalid and was repaired on load."""

    feature: int = Field(description="Index of the feature in the map file's 'features'.")
    reason: str = Field(description="Why the geometry was invalid (GEOS explain_validity), e.g. 'Self-intersection[x y]' (site frame metres).")
    area_before_m2: float = Field(description="Area of the invalid geometry as read (buffer(0)), square metres.")
    area_after_m2: float = Field(description="Area of the repaired geometry (make_valid, polygonal parts), square metres.")


class SiteSummary(BaseModel):
    """One loaded site."""

    id: str
    map_version: MapVersion
    name: str
    origin: Origin
    drive_side: Literal["right", "left"]
    bounds_m: list[float] = Field(description="Bounding box of the drivable area, site frame metres: [min_x, min_y, max_x, max_y].")
    drivable_area_m2: float = Field(description="Drivable area, square metres.")
    repaired: bool = Field(description="Whether any feature had an invalid geometry (e.g. a self-intersecting ring) that was repaired on load; see 'repairs'.")
    repairs: list[SiteRepair] = Field(description="The repaired features (empty when none); areas in square metres.")


class SitesResponse(BaseModel):
    sites: list[SiteSummary]


class RuntimeInfo(BaseModel):
    onnxruntime: str
    providers: list[str]
    intra_op_threads: int
    inter_op_threads: int


class ModelDescription(ModelMetadata):
    """``GET /v1/model``: the file's identity, its whole metadata (incl. evaluation figures) and runtime settings."""

    file: str = Field(description="File name of the model.")
    sha256: str = Field(description="SHA-256 of the file, hex.")
    size_bytes: int = Field(description="File size, bytes.")
    runtime: RuntimeInfo
    shadow: "ShadowDescription | None" = Field(
        default=None, description="The shadow model (MMP_SHADOW_MODEL_PATH), when one is configured.")


class ShadowDescription(BaseModel):
    """The candidate run beside the serving model, off the response path (docs/your-mine.md)."""

    status: Literal["running", "not_run", "failed"] = Field(
        description="'running'; 'not_run': it loaded but cannot take the serving model's inputs; 'failed': it did not "
        "load.")
    reason: str | None = Field(default=None, description="Why it is not running.")
    file: str | None = Field(default=None, description="File name.")
    sha256: str | None = Field(default=None, description="SHA-256 of the file, hex.")
    name: str | None = None
    version: str | None = None
    sample_rate: float | None = Field(default=None, description="Share of /predict requests it also predicts.")
    predicted_agents: int | None = Field(default=None, description="Agents it has predicted since start-up.")


class AccuracyFigures(BaseModel):
    """Accuracy figures of one model at one site; null where nothing has been measured."""

    minADE_m: float | None = Field(description="Mean over predictions of the best mode's ADE over the observed "
                                   "steps, metres.")
    minFDE_m: float | None = Field(description="Mean best-mode error at the final predicted time, metres.")
    miss_rate: float | None = Field(description="Share of predictions whose best mode ends more than 2 m off.")
    top1_ADE_m: float | None = Field(description="Mean ADE of the most probable mode, metres.")


class SiteAccuracy(BaseModel):
    site_id: str
    model_sha256: str | None = Field(description="The file these figures are for.")
    scored_predictions: int = Field(description="Predictions scored since start-up (or since the file began serving).")
    window_predictions: int = Field(description="Scored predictions in the rolling window the live figures cover.")
    live: AccuracyFigures = Field(description="Rolling figures over the last MMP_ACCURACY_WINDOW scored predictions.")
    offline: AccuracyFigures = Field(description="The model's own figures from its metadata: the mine's held-out "
                                     "set when it was adapted (model_export.adapt), else the generated test split.")
    drift_ratio: float | None = Field(description="live minADE / offline minADE (set once 20 predictions are scored).")
    shadow: "SiteAccuracy | None" = Field(default=None, description="The same for the shadow model, when one runs.")


class AccuracyBuffer(BaseModel):
    agents: int = Field(description="Agents (site, agent_id) held.")
    max_agents: int = Field(description="MMP_ACCURACY_MAX_AGENTS.")
    bytes: int = Field(description="Estimated memory held, bytes.")
    per_agent: int = Field(description="MMP_ACCURACY_PER_AGENT.")
    min_interval_s: float = Field(description="MMP_ACCURACY_MIN_INTERVAL_S, s.")
    ttl_s: float = Field(description="MMP_ACCURACY_TTL_S, s.")


class AccuracyResponse(BaseModel):
    """``GET /v1/accuracy``: how good the answers have been, measured against where each vehicle went next."""

    enabled: bool = Field(description="MMP_ACCURACY_ENABLED.")
    sites: list[SiteAccuracy]
    window: int | None = Field(default=None, description="MMP_ACCURACY_WINDOW.")
    buffer: AccuracyBuffer | None = None


# ----------------------------------------------------------------------------- map file: service/mapfile.py


# ----------------------------------------------------------------------------- schema files

SCHEMA_FILES: dict[str, tuple[type[BaseModel], Literal["validation", "serialization"]]] = {
    "predict_request.schema.json": (PredictRequest, "validation"),
    "predict_response.schema.json": (PredictResponse, "serialization"),
    "site_map.schema.json": (SiteMapFile, "validation"),
}


def schema_documents() -> dict[str, str]:
    """File name → JSON text of each schema, as committed in ``schemas/``."""
    out: dict[str, str] = {}
    for fname, (model, mode) in SCHEMA_FILES.items():
        doc = model.model_json_schema(mode=mode, by_alias=True)
        doc = {"$schema": "https://json-schema.org/draft/2020-12/schema", "$id": fname, **doc}
        out[fname] = json.dumps(doc, indent=2, sort_keys=True, ensure_ascii=False) + "\n"
    return out


def main(argv: Sequence[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="python -m service.schemas", description="Write the JSON Schema files of the API and map format.")
    ap.add_argument("--out", default="schemas", help="folder to write (default %(default)s)")
    ap.add_argument("--check", action="store_true", help="do not write; exit 1 when a file differs")
    args = ap.parse_args(argv)
    out = Path(args.out)
    drift = []
    for fname, text in schema_documents().items():
        path = out / fname
        if args.check:
            if not path.is_file() or path.read_text(encoding="utf-8") != text:
                drift.append(str(path))
            continue
        out.mkdir(parents=True, exist_ok=True)
        path.write_text(text, encoding="utf-8")
        print(f"wrote {path}")
    if drift:
        print(f"schema files out of date: {', '.join(drift)}; run python -m service.schemas --out {out}", file=sys.stderr)
        return 1
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
