"""The inputs of the multi-process check (``tests/test_parallel.py`` and
``tests/multidevice/multihost_worker.py``): every process builds the same arrays."""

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
