"""Test-wide settings: CPU only, headless MuJoCo rendering, and the files spread over
the CPU cores (pytest-xdist, one file per worker at a time: ``-n 0`` runs them all in
this process)."""

import os

os.environ.setdefault("JAX_PLATFORMS", "cpu")
os.environ.setdefault("MUJOCO_GL", "egl")

# tests/multidevice/ needs several devices: tests/test_parallel.py runs it in a
# subprocess with 8 host CPU devices (XLA_FLAGS set before jax starts).
if "xla_force_host_platform_device_count" not in os.environ.get("XLA_FLAGS", ""):
    collect_ignore = ["multidevice"]

#: The files that take longest (several minutes of compiled subprocesses and
#: experiments), handed out first so that no worker is left with one at the end.
_LONGEST_FIRST = ("test_parallel.py", "test_cli.py", "test_sweep.py", "test_pipeline.py",
                  "test_sim.py")


def pytest_xdist_auto_num_workers(config):
    """``-n auto``: a worker per core, at most 4 (each worker's XLA uses several threads)."""
    return max(1, min(4, os.cpu_count() or 1))


def pytest_collection_modifyitems(config, items):
    rank = {name: i for i, name in enumerate(_LONGEST_FIRST)}
    items.sort(key=lambda item: rank.get(item.path.name, len(rank)))  # stable: else as collected
