"""Test-wide settings: CPU only, headless MuJoCo rendering."""

import os

os.environ.setdefault("JAX_PLATFORMS", "cpu")
os.environ.setdefault("MUJOCO_GL", "egl")

# tests/multidevice/ needs several devices: tests/test_parallel.py runs it in a
# subprocess with 8 host CPU devices (XLA_FLAGS set before jax starts).
if "xla_force_host_platform_device_count" not in os.environ.get("XLA_FLAGS", ""):
    collect_ignore = ["multidevice"]
