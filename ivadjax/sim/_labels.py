"""Ground-truth labels from nominal twins.

Every anomalous episode is simulated together with its *nominal twin*: the same
randomisation (object pose, friction, masses, gains, DMP goals) without the anomaly.
Up to the anomaly's onset the two are the same simulation, so any difference after it
is caused by the anomaly. The rule, per frame ``t`` of an anomalous episode:

* ``differs[t]``: ``t >= onset`` and some ground-truth channel ``c`` (world-frame
  gripper pose, finger spring, wrist force; for ``pour`` also the liquid counts)
  satisfies ``|x_anomalous[t, c] - x_twin[t, c]| > tol[c]``;
* ``first`` = the first frame with ``differs``; ``last`` = the last such frame for a
  transient anomaly (``push_free``, ``pull_contact``, ``spill_push``), the episode's last
  frame for a persistent one (``missed_box``, ``locked_slide``, ``spill_overshoot``,
  ``empty``); a push that spills liquid stays labelled anyway, since the spilled drops
  keep the liquid counts apart;
* ``label[t] = first <= t <= last``; all False if nothing differs (the anomaly had no
  effect) and for normal episodes.

The tolerances are per task (``TaskSpec.truth_tol`` in the task modules, scaled by
``task.label_tolerance``), a few times the sensor noise: 4 mm, 0.03 rad, 3 mm of spring
travel, 1.5 N of force, 2 liquid spheres.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp

__all__ = ["twin_labels"]


def twin_labels(
    truth: jax.Array, twin: jax.Array, tol: jax.Array, onset: jax.Array, persistent: jax.Array
) -> jax.Array:
    """Label one episode against its nominal twin (the rule in the module docstring).

    Args:
        truth: ``[T, C]`` ground-truth channels of the anomalous episode.
        twin: ``[T, C]`` the same channels of its nominal twin.
        tol: ``[C]`` tolerance per channel.
        onset: scalar int, first frame of the anomaly (negative: no anomaly).
        persistent: scalar bool, whether the label stays on to the end.

    Returns:
        bool ``[T]`` labels.
    """
    T = truth.shape[0]
    t = jnp.arange(T)
    differs = jnp.any(jnp.abs(truth - twin) > tol, axis=-1) & (t >= onset) & (onset >= 0)
    anyd = jnp.any(differs)
    first = jnp.argmax(differs)
    last = jnp.where(persistent, T - 1, T - 1 - jnp.argmax(differs[::-1]))
    return anyd & (t >= first) & (t <= last)
