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


def test_sharded_paths_across_two_processes(tmp_path):
    """Two processes of 4 host CPU devices each, joined by ``jax.distributed`` as the
    hosts of a cluster would be: EM, k-NN and data-parallel gate training over the
    8-device mesh that spans both equal the single-device results in each process,
    and so do MJX rollouts split over it (against one device's rollout)."""
    from multihost import (EM_KW, GATE, GATE_KW, KNN_BANK, KNN_K, KNN_QUERIES, X, free_port,
                           run_together)

    from ivadjax import moe
    from ivadjax.gmm import fit_gmm

    worker = Path(__file__).resolve().parent / "multidevice" / "multihost_worker.py"
    port = free_port()
    run_together([[sys.executable, str(worker), str(i), "2", str(port), str(tmp_path)]
                  for i in range(2)], [tmp_path / f"process_{i}.log" for i in range(2)])

    one = fit_gmm(X, 3, key=jax.random.key(0), **EM_KW)
    brute = KNN_QUERIES.astype(np.float64) / np.linalg.norm(KNN_QUERIES, axis=1, keepdims=True)
    bank = KNN_BANK.astype(np.float64) / np.linalg.norm(KNN_BANK, axis=1, keepdims=True)
    sims64 = brute @ bank.T
    top = np.argsort(-sims64, axis=1)[:, :KNN_K]
    gate, hist = moe.train_gate(*GATE, key=jax.random.key(1), **GATE_KW)
    params = [np.asarray(x) for x in jax.tree.leaves(gate.params)]
    got = [dict(np.load(tmp_path / f"process_{i}.npz")) for i in range(2)]
    for g in got:
        assert int(g["devices"]) == 8 and int(g["processes"]) == 2
        assert int(g["em_n_iter"]) == int(one.n_iter)
        for name in ("means", "covariances", "weights"):
            np.testing.assert_allclose(g[f"em_{name}"], np.asarray(getattr(one, name)),
                                       atol=1e-4)
        np.testing.assert_allclose(float(g["em_log_likelihood"]), float(one.log_likelihood),
                                   rtol=1e-6)
        np.testing.assert_array_equal(g["knn_idx"], top)
        np.testing.assert_allclose(g["knn_sims"], np.take_along_axis(sims64, top, 1), atol=1e-5)
        np.testing.assert_allclose(g["gate_val_loss"], hist["val_loss"], rtol=1e-5)
        assert int(g["gate_best_epoch"]) == hist["best_epoch"]
        assert len(params) == len([k for k in g if k.startswith("gate_param_")])
        for i, ref in enumerate(params):
            np.testing.assert_allclose(g[f"gate_param_{i}"], ref, atol=1e-4)
        # MJX rollouts split over both processes' devices against one device's (made
        # by the first process): float32 rounding through contacts, well under the
        # label tolerances
        ref = got[0]
        np.testing.assert_array_equal(g["rollout_label"], ref["rollout_one_device_label"])
        np.testing.assert_array_equal(g["rollout_anomaly"], ref["rollout_one_device_anomaly"])
        np.testing.assert_allclose(g["rollout_features"], ref["rollout_one_device_features"],
                                   atol=0.05)
    for key in got[1]:  # both processes hold the same replicated results
        np.testing.assert_allclose(got[0][key], got[1][key], rtol=0, atol=1e-6)


def test_rollout_mesh_needs_the_mjx_backend():
    from ivadjax import sim

    with pytest.raises(ValueError, match="backend='mjx'"):
        sim.rollout(sim.make_task("box_grasp"), jax.random.key(0), 1, backend="native",
                    mesh=par.make_mesh(1))


def _rendezvous_all(port, specs, timeout=20.0):
    """``rendezvous`` of every ``(num_processes, process_id)`` in ``specs`` at once, each
    in a thread; returns what each ended with (None, or its error's message)."""
    import threading

    from ivadjax.parallel._join import rendezvous

    out = {}

    def one(i, n, pid):
        try:
            out[i] = rendezvous(f"localhost:{port}", n, pid, timeout=timeout)
        except ValueError as err:
            out[i] = str(err)

    threads = [threading.Thread(target=one, args=(i, *s)) for i, s in enumerate(specs)]
    for t in threads:
        t.start()
    for t in threads:
        t.join(timeout + 10)
    assert not any(t.is_alive() for t in threads)
    return [out[i] for i in range(len(specs))]


def test_processes_check_in_before_jax_joins_them():
    import socket

    from multihost import free_port

    port = free_port()
    # three processes, started in any order: process 0 last
    assert _rendezvous_all(port, [(3, 2), (3, 1), (3, 0)]) == [None, None, None]
    # the same port is free again afterwards, for JAX's coordinator to listen on
    with socket.create_server(("", port)):
        pass
    assert _rendezvous_all(port, [(2, 0), (2, 1)]) == [None, None]


def test_rendezvous_errors_are_one_line():
    import socket

    from multihost import free_port

    from ivadjax.parallel._join import rendezvous

    port = free_port()
    alone = _rendezvous_all(port, [(2, 1)], timeout=1.0)[0]
    assert f"coordinator localhost:{port}: no process 0 answered" in alone
    assert _rendezvous_all(port, [(3, 0), (3, 2)], timeout=1.5)[0] == (
        f"coordinator localhost:{port}: process(es) 1 of 3 did not check in within the "
        "join timeout")
    # a count that differs, and a number given twice: every process that checked in hears it
    counts = _rendezvous_all(free_port(), [(2, 0), (3, 1)])
    assert all("process 1 counts 3 processes, process 0 counts 2" in m for m in counts)
    twice = _rendezvous_all(free_port(), [(3, 0), (3, 1), (3, 1)], timeout=3.0)
    assert "two processes have the process id 1" in twice[0]
    assert all("two processes have the process id 1" in m for m in twice[1:])
    with socket.create_server(("", port)):  # the port is taken
        assert "process 0 cannot listen on port" in _rendezvous_all(port, [(2, 0)])[0]
    for bad, msg in [(dict(coordinator="localhost"), "HOST:PORT"),
                     (dict(coordinator="localhost:0"), "port in 1-65535"),
                     (dict(coordinator="localhost:x"), "port in 1-65535"),
                     (dict(num_processes=0), "num_processes"),
                     (dict(process_id=2), r"process_id must be in \[0, 1\]"),
                     (dict(timeout=0), "timeout")]:
        kw = dict(coordinator=f"localhost:{port}", num_processes=2, process_id=1, timeout=1.0)
        with pytest.raises(ValueError, match=msg):
            rendezvous(**{**kw, **bad})
