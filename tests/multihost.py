"""Multi-process checks (``tests/test_parallel.py``, ``tests/test_cli.py``): a launcher
of processes that run together, and the inputs of
``tests/multidevice/multihost_worker.py``, which every process builds alike."""

import socket
import subprocess

import numpy as np

from test_moe import synthetic

X = np.concatenate([np.random.default_rng(0).normal(size=(4000, 3)) + c
                    for c in (0.0, 4.0, 8.0)]).astype(np.float32)  # [12000, 3]
EM_KW = dict(max_iter=30, tol=0.0, init="kmeans++")  # with key=jax.random.key(0)
_rng = np.random.default_rng(5)
KNN_BANK = _rng.normal(size=(1003, 16)).astype(np.float32)  # padded to 1008 rows
KNN_QUERIES = _rng.normal(size=(37, 16)).astype(np.float32)
KNN_K = 5
GATE = synthetic(3, b=40, t=30)
GATE_KW = dict(expert_names=("a", "b"), num_skills=1, epochs=8, batch_size=16, patience=50)
ROLLOUT_KW = dict(anomalies=("none", "push_free"), backend="mjx", chunk_size=8)


def free_port() -> int:
    """A free TCP port on localhost for ``jax.distributed``'s coordinator."""
    with socket.socket() as s:
        s.bind(("localhost", 0))
        return s.getsockname()[1]


def run_together(commands, logs, env=None, timeout: float = 600) -> list:
    """Starts every command at once (they wait for each other), each writing to its
    log file (a file, not a pipe: no process can block on it), and waits for all.

    Returns the logs' texts; fails with their tails unless every process exits 0.
    Kills any that is left (a hung process cannot outlive the test).
    """
    procs = []
    try:
        for cmd, log in zip(commands, logs):
            with open(log, "w") as f:
                procs.append(subprocess.Popen(cmd, stdout=f, stderr=subprocess.STDOUT,
                                              env=env))
        for p in procs:
            p.wait(timeout=timeout)
    finally:
        for p in procs:
            p.kill()
    texts = [open(log).read() for log in logs]
    assert all(p.returncode == 0 for p in procs), "\n".join(t[-3000:] for t in texts)
    return texts
