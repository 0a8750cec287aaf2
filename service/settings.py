"""Service settings: one pydantic-settings class read from the environment (prefix ``MMP_``).

Every field below is an environment variable ``MMP_<FIELD NAME IN CAPITALS>``, e.g.
``MMP_MODEL_PATH=/models/m5.onnx MMP_PORT=8080 python -m service``. Relative paths are
taken from the working directory (the README's serve command runs from the repository
root). `docs/operations.md` §Settings is generated from this class (`tools/gen_operations_doc.py`).
"""

from __future__ import annotations

from pathlib import Path
from typing import Literal

from pydantic import Field, SecretStr, field_validator, model_validator
from pydantic_settings import BaseSettings, SettingsConfigDict

LogLevel = Literal["debug", "info", "warning", "error"]


class Settings(BaseSettings):
    """All knobs of the running service. Units are in the names (``_ms``, ``_s``, ``_bytes``, ``_m``)."""

    model_config = SettingsConfigDict(env_prefix="MMP_", case_sensitive=False, extra="ignore", frozen=True)

    # ---- what to serve
    model_path: Path = Field(default=Path("models/default.onnx"), description="The ONNX model file (with its mmp_metadata).")
    maps_dir: Path = Field(default=Path("maps"), description="Folder of <site_id>.geojson site maps; every file is loaded.")

    # ---- HTTP
    host: str = Field(default="127.0.0.1", description="Address to bind; 0.0.0.0 inside a container.")
    port: int = Field(default=8000, ge=1, le=65535, description="TCP port.")
    log_level: LogLevel = Field(default="info", description="Log level of the JSON log lines.")
    access_log: bool = Field(default=True, description="One JSON log line per request.")

    # ---- onnxruntime and threads
    ort_intra_op_threads: int = Field(
        default=1, ge=1, le=64,
        description="onnxruntime intra-op threads (it ignores container CPU limits: set it explicitly).",
    )
    prepare_threads: int = Field(
        default=2, ge=1, le=64,
        description="Worker threads that parse, validate, rasterize, filter and serialize requests.",
    )
    inline_max_agents: int = Field(
        default=2, ge=0, le=64,
        description="Requests with at most this many agents (and a body up to 16 KiB) are prepared and serialized on "
        "the event loop (well under a millisecond), saving two thread hops; 0 sends every request to the worker threads.",
    )
    inline_infer_max_agents: int = Field(
        default=2, ge=0, le=64,
        description="A request with at most this many agents that finds nothing else queued, running or being prepared "
        "runs its onnxruntime call on the event loop instead of the batcher's thread, saving two thread hops (queue "
        "wait and wake-ups, 0.3-0.5 ms on a 2-core machine); with anything else in flight it is batched as usual. 0: "
        "every call on the batcher's thread.",
    )
    gil_switch_interval_ms: float = Field(
        default=0.5, gt=0.0, le=100.0,
        description="The interpreter's thread switch interval while serving (sys.setswitchinterval; Python's own "
        "default is 5 ms), milliseconds. When the event loop comes back from onnxruntime while a background thread "
        "(live accuracy, the shadow model, a worker thread) holds the interpreter lock, it waits up to this long for "
        "it. On a 2-core machine 0.5 ms lowered the 1-agent p50 by 0.15-0.3 ms in two of three side-by-side runs (none in "
        "the third) and never lowered throughput (docs/model.md, Benchmarks).",
    )

    # ---- micro-batching and load shedding
    max_batch_agents: int = Field(
        default=16, ge=1, le=4096,
        description="Most agents in one onnxruntime call; larger requests are split over several calls, and the "
        "small requests queued beside them ride along whole in the next one. 16 costs the default model the same per agent as 32 or 64 on a "
        "CPU and keeps a 1-agent request's wait behind large ones to about one such call.",
    )
    max_wait_ms: float = Field(
        default=2.0, ge=0.0, le=100.0,
        description="Longest a queued batch waits for more agents; it waits only while other admitted requests "
        "are still being prepared.",
    )
    max_queue_agents: int = Field(
        default=1024, ge=1, le=1_000_000,
        description="Agents admitted (being prepared or queued for inference) before new requests are shed with 503.",
    )
    retry_after_s: int = Field(default=1, ge=0, le=3600, description="Retry-After header value on 503 responses, seconds.")

    # ---- request limits
    max_body_bytes: int = Field(default=1 << 20, ge=1024, le=1 << 30, description="Largest request body (413 above), bytes.")
    max_agents_per_request: int = Field(default=256, ge=1, le=100_000, description="Most agents in one request (413 above).")
    max_history_states: int = Field(default=1000, ge=1, le=100_000, description="Most states in one agent's history (422 above).")
    max_history_gap_s: float = Field(
        default=2.0, gt=0.0, le=3600.0, description="Widest allowed gap between history states, s (422 above)."
    )
    bounds_margin_m: float = Field(
        default=0.0, ge=0.0, le=10_000.0,
        description="An agent farther than this outside the bounding box of the site's drivable area gets an "
        "'outside_site_bounds' warning, m.",
    )

    # ---- transport: limits on what a client controls before its request reaches the app (service/transport.py)
    max_header_bytes: int = Field(
        default=16 * 1024, ge=1024, le=1 << 20,
        description="Largest request line + header block, bytes (431 and the connection closed above).",
    )
    header_timeout_s: float = Field(
        default=10.0, gt=0.0, le=600.0,
        description="A request's headers must arrive within this many seconds of its first byte (of the connection "
        "opening, for the first request) (408 and the connection closed otherwise), s.",
    )
    body_timeout_s: float = Field(
        default=20.0, gt=0.0, le=3600.0,
        description="Total deadline for a request body from the end of its headers, however slowly it arrives (408 "
        "and the connection closed otherwise), s.",
    )
    max_connections: int = Field(
        default=512, ge=8, le=1_000_000,
        description="Open client connections per process. At the cap a new connection evicts the longest-waiting one "
        "without a request in progress, or gets 503 when every one has a request in progress. Lowered at start-up "
        "to the file-descriptor limit minus a reserve of 320 (logged).",
    )
    max_inflight_body_bytes: int = Field(
        default=64 << 20, ge=1024, le=1 << 34,
        description="Request body bytes being received or held by requests in progress, all connections together; "
        "a request that would pass it gets 503 + Retry-After before its body is read, bytes.",
    )

    # ---- access
    api_token: SecretStr | None = Field(
        default=None,
        description="Bearer token required on /predict, /v1/render and /admin/* (401 when missing or wrong, compared "
        "in constant time); unset or empty = open, and admin calls disabled. Probes and /metrics stay open.",
    )

    reload_allow_removal: bool = Field(
        default=False,
        description="Let a map reload drop a loaded site whose file left MMP_MAPS_DIR (otherwise such a reload is "
        "refused with 409 and the loaded maps keep serving).",
    )

    # ---- streamed positions (service/streams.py)
    stream_keep_s: float = Field(
        default=22.0, gt=0.0, le=600.0,
        description="Seconds of states the track buffer keeps per vehicle (the longest the model reads: 20 s for an "
        "anchor that averages 20 s of reported states, raster preset *v6; 8 s for presets *v4 and *v5; 2.5 s of "
        "history otherwise; plus a margin), s.",
    )
    stream_max_points: int = Field(default=256, ge=2, le=10_000,
                                   description="Most states kept per streamed vehicle (22 s at 10 Hz fit).")
    stream_ttl_s: float = Field(
        default=10.0, gt=0.0, le=86_400.0,
        description="A streamed vehicle without an update for this long (wall clock) is no longer live and is dropped, s.",
    )
    stream_max_vehicles_per_site: int = Field(
        default=256, ge=1, le=100_000,
        description="Most streamed vehicles per site (the least recently updated one makes room); capped at "
        "MMP_MAX_AGENTS_PER_REQUEST, since one GET predicts them all.",
    )
    stream_max_observations: int = Field(
        default=10_000, ge=1, le=1_000_000, description="Most updates in one POST .../observations (413 above).",
    )

    # ---- conflicts (service/conflicts.py)
    conflict_safety_distance_m: float = Field(
        default=5.0, gt=0.0, le=200.0,
        description="Two vehicle footprints closer than this conflict (POST /v1/conflicts without safety_distance_m), m.",
    )
    conflict_safety_by_type_m: dict[Literal["pickup", "dump_truck", "haul_truck", "unknown"], float] = Field(
        default_factory=dict,
        description='Per vehicle type safety distances, m, as JSON, e.g. {"haul_truck": 10}; a pair uses the larger '
        "of its two vehicles' distances. Types not named use MMP_CONFLICT_SAFETY_DISTANCE_M.",
    )

    # ---- live accuracy (service/accuracy.py; docs/operations.md §Live accuracy)
    accuracy_enabled: bool = Field(
        default=True,
        description="Score every answered prediction against where the vehicle went next (later requests for the "
        "same agent_id), off the response path; GET /v1/accuracy and the mmp_live_* metrics report it.",
    )
    accuracy_max_agents: int = Field(
        default=5000, ge=1, le=1_000_000,
        description="Most agents (site, agent_id) the live-accuracy buffer holds; the least recently seen is "
        "dropped first.",
    )
    accuracy_per_agent: int = Field(
        default=4, ge=1, le=64, description="Most predictions kept per agent and model while they wait to be scored.",
    )
    accuracy_min_interval_s: float = Field(
        default=2.0, ge=0.0, le=600.0,
        description="A new prediction of an agent is kept for scoring only this long (in the vehicle's own time, "
        "newest state to newest state) after the last one kept, s. With the default 4 per agent, 2 s spacing covers "
        "a 6 s horizon at any request rate.",
    )
    accuracy_ttl_s: float = Field(
        default=60.0, gt=0.0, le=86_400.0,
        description="An agent not seen in a request for this long (wall clock) is dropped from the buffer, s.",
    )
    accuracy_window: int = Field(
        default=1000, ge=1, le=1_000_000,
        description="Scored predictions per site and model in the rolling live figures and the drift ratio.",
    )
    accuracy_max_gap_s: float = Field(
        default=2.0, gt=0.0, le=60.0,
        description="A predicted time is scored only between two observed states at most this far apart, s.",
    )

    # ---- shadow model (docs/your-mine.md)
    shadow_model_path: Path | None = Field(
        default=None,
        description="A candidate ONNX model run on the same prepared inputs as the serving one, off the response path, "
        "and scored live beside it (GET /v1/accuracy 'shadow'). Its raster spec and drive side must equal the serving "
        "model's. Unset: no shadow.",
    )
    shadow_sample_rate: float = Field(
        default=0.25, ge=0.0, le=1.0,
        description="Share of /predict requests the shadow model also predicts (drawn at random per request).",
    )
    shadow_max_queue_agents: int = Field(
        default=256, ge=1, le=100_000,
        description="Agents waiting for the shadow model; a sampled request beyond this is skipped (counted).",
    )

    # ---- tracing (service/tracing.py; needs the [tracing] extra)
    tracing_enabled: bool = Field(
        default=False,
        description="OpenTelemetry tracing: a SERVER span per request continuing the caller's W3C traceparent, and a "
        "child span per prediction stage, exported over OTLP/HTTP. Needs pip install '.[tracing]'.",
    )
    tracing_otlp_endpoint: str = Field(
        default="http://localhost:4318/v1/traces", description="OTLP/HTTP traces endpoint of the collector.",
    )
    tracing_service_name: str = Field(default="mine-motion-prediction", description="The spans' service.name.")

    # ---- lifecycle
    warmup_runs: int = Field(
        default=3, ge=0, le=1000, description="Warm-up inferences (at batch 1 and at the max batch) before readiness."
    )
    drain_delay_s: float = Field(
        default=2.0, ge=0.0, le=300.0,
        description="After SIGTERM: readiness answers 503 'draining' for this long while requests are still served, "
        "then the server stops accepting.",
    )
    graceful_timeout_s: int = Field(
        default=5, ge=0, le=3600,
        description="Then: how long in-flight requests may take to finish before they are cancelled, s.",
    )
    keep_alive_s: int = Field(
        default=75, ge=1, le=3600,
        description="How long an idle keep-alive connection stays open, s. Longer than any load balancer's or "
                    "client pool's idle timeout (60 s is common), so the server never closes a connection a "
                    "client is about to reuse (that race surfaces as a transport error under load).",
    )

    @field_validator("api_token", mode="after")
    @classmethod
    def _empty_token_is_none(cls, v: SecretStr | None) -> SecretStr | None:
        return v if v is not None and v.get_secret_value() else None

    @model_validator(mode="after")
    def _consistent(self) -> "Settings":
        if self.max_queue_agents < self.max_agents_per_request:
            raise ValueError(
                f"max_queue_agents ({self.max_queue_agents}) must be >= max_agents_per_request ({self.max_agents_per_request}), "
                "or a full-size request could never be admitted"
            )
        if self.max_inflight_body_bytes < self.max_body_bytes:
            raise ValueError(
                f"max_inflight_body_bytes ({self.max_inflight_body_bytes}) must be >= max_body_bytes "
                f"({self.max_body_bytes}), or a full-size body could never be read"
            )
        return self

    @property
    def max_wait_s(self) -> float:
        return self.max_wait_ms / 1000.0
