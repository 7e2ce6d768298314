"""``ivadjax.parallel`` on one device here; its sharded paths on 8 host devices in a
subprocess (``tests/multidevice/``), since the device count is fixed when jax starts."""

import os
import re
import subprocess
import sys
from pathlib import Path

import jax
import numpy as np
import pytest

from ivadjax import parallel as par


def test_make_mesh_checks_the_device_count():
    mesh = par.make_mesh()
    assert par.mesh_size(mesh) == len(jax.devices())
    for bad in (0, -1, 1.5, True, len(jax.devices()) + 1):
        with pytest.raises(ValueError, match="devices"):
            par.make_mesh(bad)


def test_pad_rows_and_shard_rows():
    x, pad = par.pad_rows(np.ones((5, 2), np.float32), 4)
    assert pad == 3 and x.shape == (8, 2) and float(x[5:].sum()) == 0.0
    mesh = par.make_mesh(1)
    assert par.shard_rows(x, mesh).shape == (8, 2)
    with pytest.raises(ValueError, match="mesh"):
        par.mesh_size("mesh")


def test_sharded_paths_on_eight_host_devices():
    here = Path(__file__).resolve().parent
    env = dict(os.environ, XLA_FLAGS="--xla_force_host_platform_device_count=8",
               JAX_PLATFORMS="cpu")
    res = subprocess.run([sys.executable, "-m", "pytest", "-o", "addopts=", "-q", "-p",
                          "no:cacheprovider", str(here / "multidevice")], cwd=here.parent,
                         env=env, capture_output=True, text=True, timeout=900)
    assert res.returncode == 0, res.stdout[-6000:] + res.stderr[-3000:]
    passed = re.search(r"(\d+) passed", res.stdout)
    assert passed and int(passed.group(1)) >= 13 and "failed" not in res.stdout, res.stdout[-2000:]


def test_rollout_mesh_needs_the_mjx_backend():
    from ivadjax import sim

    with pytest.raises(ValueError, match="backend='mjx'"):
        sim.rollout(sim.make_task("box_grasp"), jax.random.key(0), 1, backend="native",
                    mesh=par.make_mesh(1))
