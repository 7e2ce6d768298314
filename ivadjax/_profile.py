"""Seconds per stage of a run, with the share spent compiling and rendering.

:class:`Clock` listens to ``jax.monitoring`` duration events: JAX's own events for
tracing, lowering and compiling a program (and loading one from the persistent
compilation cache), and :data:`RENDER_EVENT`, which ``ivadjax.sim.rollout`` records
around its renderer call. The module imports only JAX, so the simulator can import
the event's name without the pipeline and the pipeline without MuJoCo.
"""

from __future__ import annotations

import time

import jax

__all__ = ["Clock", "RENDER_EVENT"]

#: jax.monitoring events that time compilation: tracing to a jaxpr, lowering it to
#: MLIR, and XLA's compilation of the program, which also times a program loaded from
#: the persistent compilation cache (``--compile-cache``; such a load also records the
#: retrieval event).
_TRACE_EVENTS = ("/jax/core/compile/jaxpr_trace_duration",
                 "/jax/core/compile/jaxpr_to_mlir_module_duration")
_COMPILE_EVENT = "/jax/core/compile/backend_compile_duration"
_LOAD_EVENT = "/jax/compilation_cache/cache_retrieval_time_sec"
#: Recorded by ``ivadjax.sim.rollout`` around its renderer call (seconds).
RENDER_EVENT = "/ivadjax/sim/render_frames_duration"

_totals = {"compile_seconds": 0.0, "programs": 0, "loaded": 0, "render_seconds": 0.0}


def _on_duration(event: str, duration: float, **_) -> None:
    if event == _COMPILE_EVENT:
        _totals["programs"] += 1
        _totals["compile_seconds"] += duration
    elif event in _TRACE_EVENTS:
        _totals["compile_seconds"] += duration
    elif event == _LOAD_EVENT:
        _totals["loaded"] += 1
    elif event == RENDER_EVENT:
        _totals["render_seconds"] += duration


class Clock:
    """Seconds per stage of a run, and within each stage:

    - ``compile_seconds``: tracing and compiling programs, or loading them from the
      compilation cache;
    - ``compilations``: programs XLA compiled; ``cache_loads``: programs loaded from
      the cache instead;
    - ``render_seconds``: rendering camera frames.

    ``lap(stage, log)`` closes a stage (a stage named again adds to its figures).
    """

    _listening = False

    def __init__(self):
        if not Clock._listening:  # one process-wide listener, registered once
            jax.monitoring.register_event_duration_secs_listener(_on_duration)
            Clock._listening = True
        self.seconds: dict = {}
        self.compile_seconds: dict = {}
        self.compilations: dict = {}
        self.cache_loads: dict = {}
        self.render_seconds: dict = {}
        self._t = time.perf_counter()
        self._c = dict(_totals)

    def lap(self, stage: str, log) -> None:
        now, c = time.perf_counter(), dict(_totals)
        d = {k: c[k] - self._c[k] for k in c}
        for table, v in ((self.seconds, now - self._t),
                         (self.compile_seconds, d["compile_seconds"]),
                         (self.compilations, d["programs"] - d["loaded"]),
                         (self.cache_loads, d["loaded"]),
                         (self.render_seconds, d["render_seconds"])):
            table[stage] = table.get(stage, 0) + v
        self._t, self._c = now, c
        log(f"{stage}: {self.seconds[stage]:.1f} s ({self._within(stage)})")

    def _within(self, stage: str) -> str:
        parts = [f"compiling {self.compile_seconds[stage]:.1f} s, "
                 f"{self.compilations[stage]} programs"]
        if self.cache_loads[stage]:
            parts.append(f"{self.cache_loads[stage]} loaded from the cache")
        if self.render_seconds[stage]:
            parts.append(f"rendering {self.render_seconds[stage]:.1f} s")
        return ", ".join(parts)

    def summary(self) -> str:
        """One line: seconds per stage, with what each spent compiling and rendering."""
        return "seconds per stage: " + ", ".join(
            f"{k} {v:.1f} ({self._within(k)})" for k, v in self.seconds.items())

    def metrics(self) -> dict:
        """The ``profile_*`` entries of a run's ``metrics.json``."""
        return {"profile_seconds": dict(self.seconds),
                "profile_compile_seconds": dict(self.compile_seconds),
                "profile_compilations": dict(self.compilations),
                "profile_cache_loads": dict(self.cache_loads),
                "profile_render_seconds": dict(self.render_seconds)}
