"""``python -m service``: serve the prediction API with uvicorn (settings from ``MMP_*`` environment variables).

Loads the model and the maps before binding the port, so a missing or broken file ends the
process at once with exit status 2 and one line on stderr naming the path and the problem.

SIGTERM (or Ctrl+C): readiness answers 503 ``draining`` for ``MMP_DRAIN_DELAY_S`` while
requests are still served (load balancers take the instance out), then the server stops
accepting, in-flight requests get ``MMP_GRACEFUL_TIMEOUT_S`` to finish, and the process exits 0.
A second signal skips the drain delay.

SIGHUP reloads the maps folder without a restart (as ``POST /admin/reload-maps`` does): all files
or none, a bad file or a dropped site is logged and the maps already loaded keep serving. Then it
reloads ``MMP_MODEL_PATH`` (as ``POST /admin/reload-model`` does): a bad file is logged and the old
model keeps serving, an unchanged one (same sha256) is left alone. It is handled from the first
statement of this module on: one that arrives while the model and maps are still loading is logged
and applied once the server is up.
"""

from __future__ import annotations

import signal
import sys
import time

# Before anything slow is imported: SIGHUP's default action would end the process during start-up.
_EARLY_SIGHUP: list[float] = []  # when SIGHUPs arrived before the server's own handler was installed
if __name__ == "__main__" and hasattr(signal, "SIGHUP"):
    signal.signal(signal.SIGHUP, lambda sig, frame: _EARLY_SIGHUP.append(time.time()))

import argparse  # noqa: E402
import asyncio  # noqa: E402
import logging  # noqa: E402
import resource  # noqa: E402
from collections.abc import Awaitable, Callable, Sequence  # noqa: E402
from types import FrameType  # noqa: E402
from typing import Any  # noqa: E402

import uvicorn  # noqa: E402
from pydantic import ValidationError  # noqa: E402

from service.maps import MapError  # noqa: E402
from service.model import ModelError  # noqa: E402
from service.settings import Settings  # noqa: E402
from service.transport import ACCEPT_BATCH, FD_RESERVE, RefusalLog, TransportLimits, protocol_class  # noqa: E402

log = logging.getLogger("service")


class DrainingServer(uvicorn.Server):
    """uvicorn's server with a drain phase before its graceful shutdown, exiting 0 after a signal."""

    def __init__(self, config: uvicorn.Config, on_drain: Callable[[], None], drain_delay_s: float,
                 on_reload: Callable[[], Awaitable[object]] | None = None) -> None:
        super().__init__(config)
        self._on_drain = on_drain
        self._drain_delay_s = drain_delay_s
        self._drain_requested = False
        self._drain_deadline: float | None = None
        self._on_reload = on_reload
        self._reload_requested = False
        self._tasks: set[asyncio.Task[object]] = set()

    async def startup(self, sockets: Any = None) -> None:
        asyncio.get_running_loop().set_exception_handler(_loop_exception_handler())
        await super().startup(sockets)

    def request_reload(self, sig: int, frame: FrameType | None) -> None:
        """SIGHUP handler: only a flag (``on_tick`` starts the reload on the event loop)."""
        self._reload_requested = True

    async def _reload(self) -> object:
        assert self._on_reload is not None
        try:
            return await self._on_reload()
        except Exception as exc:  # logged by the reload itself; a signal has no one to answer
            log.debug("reload on SIGHUP did not apply", extra={"error": str(exc)})
            return None

    def handle_exit(self, sig: int, frame: FrameType | None) -> None:
        # A signal handler: only set flags here (on_tick, on the event loop, does the rest).
        if not self._drain_requested:
            self._drain_requested = True
            return
        if self.should_exit and sig == signal.SIGINT:
            self.force_exit = True
        self.should_exit = True

    async def on_tick(self, counter: int) -> bool:
        if self._reload_requested and self._on_reload is not None:
            self._reload_requested = False
            task: asyncio.Task[object] = asyncio.create_task(self._reload())
            self._tasks.add(task)
            task.add_done_callback(self._tasks.discard)
        if self._drain_requested and self._drain_deadline is None:
            self._drain_deadline = time.monotonic() + self._drain_delay_s
            self._on_drain()
            log.info("draining", extra={"drain_delay_s": self._drain_delay_s})
        if self._drain_deadline is not None and time.monotonic() >= self._drain_deadline:
            self.should_exit = True
        return await super().on_tick(counter)


def _loop_exception_handler() -> Callable[[asyncio.AbstractEventLoop, dict[str, Any]], None]:
    """The event loop's error reports as JSON lines, at most one per message every 10 s (with a count).

    Should the process still run out of file descriptors, asyncio reports every failed ``accept()`` with a traceback;
    unthrottled that wrote tens of MB of log in seconds.
    """
    last: dict[str, float] = {}
    since: dict[str, int] = {}

    def handler(loop: asyncio.AbstractEventLoop, context: dict[str, Any]) -> None:
        message = str(context.get("message", "event loop error"))
        since[message] = since.get(message, 0) + 1
        now = time.monotonic()
        if now - last.get(message, -1e9) < 10.0:
            return
        last[message] = now
        exc = context.get("exception")
        log.error(message, extra={"error": repr(exc) if exc is not None else None, "count_since_last_line": since[message]})
        since[message] = 0

    return handler


def _connection_cap(wanted: int) -> int:
    """``MMP_MAX_CONNECTIONS``, lowered to what the descriptor limit allows (raising the soft limit to the hard one)."""
    soft, hard = resource.getrlimit(resource.RLIMIT_NOFILE)
    if hard != resource.RLIM_INFINITY and soft != hard:
        try:
            resource.setrlimit(resource.RLIMIT_NOFILE, (hard, hard))
            soft = hard
        except (ValueError, OSError):
            pass
    if soft == resource.RLIM_INFINITY:
        return wanted
    allowed = max(1, int(soft) - FD_RESERVE)
    if allowed < wanted:
        log.warning("MMP_MAX_CONNECTIONS lowered to fit the file-descriptor limit",
                    extra={"max_connections": wanted, "effective_max_connections": allowed, "nofile_limit": int(soft),
                           "fd_reserve": FD_RESERVE})
        return allowed
    return wanted


def _settings_help() -> str:
    lines = ["environment (prefix MMP_):"]
    for name, f in Settings.model_fields.items():
        lines.append(f"  MMP_{name.upper():<26} default {f.default!s:<22} {f.description or ''}")
    return "\n".join(lines)


def main(argv: Sequence[str] | None = None) -> int:
    ap = argparse.ArgumentParser(
        prog="python -m service", description="Serve the mine-motion-prediction API.", epilog=_settings_help(),
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    ap.parse_args(argv)
    try:
        settings = Settings()
    except ValidationError as exc:
        problems = "; ".join(
            (f"MMP_{'.'.join(str(p) for p in e['loc']).upper()}: " if e["loc"] else "") + e["msg"] for e in exc.errors()
        )
        print(f"error: invalid settings: {problems}", file=sys.stderr)
        return 2

    from service.api import create_app
    from service.logs import configure_logging
    from service.predictor import load_resources

    configure_logging(settings.log_level)  # start-up warnings (a repaired map) are JSON lines too
    path = settings.model_path.resolve()
    if not path.is_file():
        print(f"error: model file not found: {path} (set MMP_MODEL_PATH)", file=sys.stderr)
        return 2
    try:
        resources = load_resources(settings)
    except (ModelError, MapError) as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2
    app = create_app(settings, resources)
    state = app.state.mmp
    limits = TransportLimits(
        max_header_bytes=settings.max_header_bytes, header_timeout_s=settings.header_timeout_s,
        body_timeout_s=settings.body_timeout_s, max_connections=_connection_cap(settings.max_connections),
        retry_after_s=settings.retry_after_s,
    )
    config = uvicorn.Config(
        app,
        host=settings.host,
        port=settings.port,
        log_config=None,
        log_level=settings.log_level,
        access_log=False,
        lifespan="on",
        timeout_graceful_shutdown=settings.graceful_timeout_s,
        timeout_keep_alive=settings.keep_alive_s,
        server_header=False,
        http=protocol_class(limits, RefusalLog(lambda reason: state.metrics.transport_refused.inc(reason=reason))),
        ws="none",
        backlog=ACCEPT_BATCH,
    )
    server = DrainingServer(config, on_drain=state.begin_drain, drain_delay_s=settings.drain_delay_s,
                            on_reload=lambda: state.reload_on_signal("SIGHUP"))
    if hasattr(signal, "SIGHUP"):
        signal.signal(signal.SIGHUP, server.request_reload)
        if _EARLY_SIGHUP:
            log.info("SIGHUP received during start-up; the maps and the model are reloaded once the server is up",
                     extra={"signals": len(_EARLY_SIGHUP)})
            server.request_reload(signal.SIGHUP, None)
    server.run()
    return 0 if server.started else 1


if __name__ == "__main__":
    sys.exit(main())
