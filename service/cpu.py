"""CPU pinning of the service's threads (``MMP_PIN_THREADS``); Linux only, a no-op elsewhere.

The request path (event loop, preparation threads) and the inference worker run one after the
other for each request. Left to the scheduler, the event loop thread often wakes on the core the
inference just ran on, whose caches now hold the model's weights and activations, and runs the
request's Python cold there. Pinning the event loop to the first allowed CPU and the inference
worker to the others keeps each working set on its own core: on the 2-core development machine a
1-agent request's p50 drops by about 0.5 ms (``bench/bench_service.py --pin-threads on|off``).

Pinning is only safe when the CPUs are the service's own: two replicas pinned to the same two
cores of a 64-core node would share them while the rest idle. ``auto`` therefore pins only when
the process's affinity is a strict subset of the machine's CPUs — someone gave it a dedicated CPU
set (Kubernetes' static CPU manager policy, ``docker run --cpuset-cpus``, ``taskset``).
"""

from __future__ import annotations

import logging
import os

log = logging.getLogger(__name__)


def allowed_cpus() -> list[int]:
    """The CPUs this process may run on (sorted), or [] where the platform cannot say."""
    getaffinity = getattr(os, "sched_getaffinity", None)
    if getaffinity is None:
        return []
    return sorted(getaffinity(0))


def plan_pinning(mode: str, allowed: list[int] | None = None, machine_cpus: int | None = None) -> tuple[
    set[int] | None, set[int] | None
]:
    """(event loop CPUs, inference worker CPUs), or (None, None) for no pinning.

    ``mode`` is ``MMP_PIN_THREADS`` (auto/on/off). Needs at least two allowed CPUs and
    ``os.sched_setaffinity``; ``allowed`` and ``machine_cpus`` default to this process's.
    """
    if mode not in ("auto", "on", "off"):
        raise ValueError(f"pin mode must be auto, on or off, got {mode!r}")
    cpus = allowed_cpus() if allowed is None else sorted(allowed)
    total = (os.cpu_count() or 0) if machine_cpus is None else machine_cpus
    if mode == "off" or len(cpus) < 2 or not hasattr(os, "sched_setaffinity"):
        return None, None
    if mode == "auto" and len(cpus) >= total:
        return None, None
    return {cpus[0]}, set(cpus[1:])


def pin_current_thread(cpus: set[int]) -> bool:
    """Restrict the calling thread (Linux: affinity is per thread) to ``cpus``; False (logged) when refused."""
    try:
        os.sched_setaffinity(0, cpus)
    except (AttributeError, OSError) as exc:
        log.warning("could not pin thread", extra={"cpus": sorted(cpus), "error": str(exc)})
        return False
    return True
