"""How much of a command's time goes into tracing and compiling.

Runs one ``ivadjax`` command in this process and prints its wall time from the
import of ivadjax, the seconds JAX spent tracing, lowering and compiling (its own
compile events, ``jax.monitoring``), the number of programs XLA compiled and the
number loaded from the persistent compilation cache instead. Only JAX's public
monitoring API is used, so the script times any checkout of ivadjax (copy it into
an older one to compare). The peer is the same command without ``--compile-cache``,
or another checkout; results of a cached run equal an uncached one's.

    python benchmarks/compile.py demo --quick --seed 0 --tasks box_grasp --out runs/c0
    python benchmarks/compile.py demo --quick --seed 0 --tasks box_grasp --out runs/c1 \\
        --compile-cache runs/xla      # run twice: the second loads what the first compiled
"""

from __future__ import annotations

import sys
import time

import jax

_COMPILE = "/jax/core/compile/backend_compile_duration"  # also times a cache load
_TRACE = ("/jax/core/compile/jaxpr_trace_duration",
          "/jax/core/compile/jaxpr_to_mlir_module_duration")
_LOAD = "/jax/compilation_cache/cache_retrieval_time_sec"


def main(argv) -> int:
    if not argv:
        print(__doc__)
        return 2
    total = {"seconds": 0.0, "programs": 0, "loaded": 0}

    def on_duration(event, duration, **_):
        if event == _COMPILE:
            total["seconds"] += duration
            total["programs"] += 1
        elif event in _TRACE:
            total["seconds"] += duration
        elif event == _LOAD:
            total["loaded"] += 1

    jax.monitoring.register_event_duration_secs_listener(on_duration)
    t0 = time.perf_counter()
    from ivadjax.cli import main as cli

    rc = cli(list(argv))
    wall = time.perf_counter() - t0
    print(f"ivadjax {' '.join(argv)}\n"
          f"| wall s | tracing and compiling s | programs compiled | loaded from the cache |\n"
          f"|---|---|---|---|\n"
          f"| {wall:.1f} | {total['seconds']:.1f} | {total['programs'] - total['loaded']} "
          f"| {total['loaded']} |")
    return rc


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
