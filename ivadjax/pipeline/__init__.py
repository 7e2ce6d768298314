"""Experiment stages shared by the demo and every config under ``experiments/``.

- the minibatch trainer (``fit``, ``init_state``, ``TrainConfig``): optax AdamW in one
  compiled ``lax.scan`` epoch, early stopping on validation, orbax checkpoints that
  resume an interrupted run, and a vmapped form for sweeps.
"""

from ivadjax.pipeline._trainer import TrainConfig, TrainState, fit, init_state, make_optimizer

__all__ = ["TrainConfig", "TrainState", "fit", "init_state", "make_optimizer"]
