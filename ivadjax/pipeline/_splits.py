"""Named data splits of an experiment.

An experiment needs several disjoint sets of episodes, each for one job:

=============== ======================================== ============
split           used for                                 episodes
=============== ======================================== ============
``demos``       GMR training data, the visual memory bank normal only
``calibration`` the visual threshold; conformal thresholds normal only
``stage_train`` training the stage classifier            default mix
``gate_train``  training the learned gate                default mix
``validation``  early stopping and every choice of a     default mix
                hyperparameter (never the test split)
``test``        the reported metrics                     default mix
=============== ======================================== ============

Each split's key is ``fold_in(key, crc32(name))``: adding, removing or resizing a
split changes no other split's episodes.
"""

from __future__ import annotations

import zlib
from typing import Mapping, Optional, Sequence

import jax
import numpy as np

from ivadjax._checks import check_episodes, check_int, check_key
from ivadjax._types import Episodes

__all__ = ["SPLITS", "NORMAL_ONLY", "split_key", "simulate_splits", "take_episodes",
           "without_kind"]

SPLITS = ("demos", "calibration", "stage_train", "gate_train", "validation", "test")
#: Splits made of successful executions only.
NORMAL_ONLY = ("demos", "calibration")


def split_key(key, name: str):
    """The key of split ``name``: independent of the other splits and their order."""
    return jax.random.fold_in(check_key("key", key), zlib.crc32(name.encode()) & 0x7FFFFFFF)


def simulate_splits(task, key, sizes: Mapping[str, int], *,
                    anomalies: Optional[Mapping[str, Sequence[str]]] = None,
                    backend: str = "auto", render: bool = True,
                    progress: bool = True, mesh=None) -> dict:
    """Simulates every named split of an experiment.

    Args:
        task: an ``ivadjax.sim.Task``.
        key: PRNG key of the experiment.
        sizes: ``{split: number of episodes}``; a split of size 0 is left out.
            Names outside :data:`SPLITS` are allowed (e.g. a second test set).
        anomalies: per split, the anomaly kinds to simulate (``ivadjax.sim.rollout``'s
            ``anomalies``); default: normal only for :data:`NORMAL_ONLY` splits and the
            task's default mix for the others.
        backend, render: as ``ivadjax.sim.rollout``.
        progress: a progress bar over the simulator's chunks.
        mesh: devices (``ivadjax.parallel.make_mesh``) that MJX splits every chunk of
            rollouts over; native MuJoCo (``backend`` ``"auto"`` on a CPU) runs on
            threads and does not use it.

    Returns:
        ``{split: Episodes}`` in the order of ``sizes``: split ``s`` holds the episodes
        of ``ivadjax.sim.rollout(task, split_key(key, s), sizes[s], ...)`` (as
        ``ivadjax.sim.rollout_batches`` says: bit-identical with the native backend).
        The splits go through that one simulation, so that they share the simulator's
        chunks instead of padding one chunk each.
    """
    from ivadjax import sim

    check_key("key", key)
    if not isinstance(sizes, Mapping) or not sizes:
        raise ValueError(f"sizes must map split names to episode counts, got {sizes!r}")
    anomalies = dict(anomalies or {})
    unknown = sorted(set(anomalies) - set(sizes))
    if unknown:
        raise ValueError(f"anomalies names splits {unknown} that are not in sizes {list(sizes)}")
    if mesh is not None and sim.resolve_backend(backend) != "mjx":
        mesh = None
    batches = {}
    for name, n in sizes.items():
        n = check_int(f"sizes[{name!r}]", n, minimum=0)
        if n > 0:
            kinds = anomalies.get(name, ("none",) if name in NORMAL_ONLY else None)
            batches[name] = (split_key(key, name), n, kinds)
    if not batches:
        return {}
    if progress:
        counts = ", ".join(f"{n} {name}" for name, (_, n, _) in batches.items())
        print(f"[{task.name}] simulating {counts} episodes", flush=True)
    return sim.rollout_batches(task, batches, backend=backend, render=render,
                               progress=progress, mesh=mesh)


def take_episodes(episodes: Episodes, index) -> Episodes:
    """The episodes at ``index`` (int array or boolean mask over B).

    Backbone descriptors kept for ``episodes``' frames (``ivadjax.moe.frame_globals``)
    are kept for the subset too, so that scoring it does not run the backbone again.
    """
    from ivadjax.moe._frames import carry_globals

    check_episodes(episodes)
    sub = episodes.take(index)
    if sub.frames is not None:
        carry_globals(episodes, sub, index)
    return sub


def without_kind(episodes: Episodes, kind: Optional[str]) -> Episodes:
    """``episodes`` less those of anomaly ``kind`` (unchanged for ``None``)."""
    if kind is None:
        return episodes
    if kind not in episodes.anomaly_names[1:]:
        raise ValueError(f"kind must be one of {list(episodes.anomaly_names[1:])}, got {kind!r}")
    keep = np.asarray(episodes.anomaly) != episodes.anomaly_names.index(kind)
    return take_episodes(episodes, keep)
