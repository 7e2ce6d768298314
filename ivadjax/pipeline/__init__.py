"""Experiment stages shared by the demo and every config under ``experiments/``.

Each stage is a plain function over typed results, testable on tiny episodes:

- splits (``_splits``): ``simulate_splits`` makes the named splits (demos,
  calibration, stage/gate training, validation, test), each keyed by its name;
  ``take_episodes``, ``without_kind``.
- experts (``_experts``): the one ordered registry (``register_expert``,
  ``expert_names``, ``ExpertSpec``); its order fixes the gate's inputs, the
  winner-takes-all vote, the tables and the plots.
- fusion (``_fuse``): ``fit_experts``, ``score_experts``, ``fit_fusion`` (the learned
  gate), ``fuse`` (gate, winner-takes-all, single experts).
- evaluation (``_evaluate``): ``evaluate`` with the causal filter, per anomaly kind;
  ``tradeoff_curve`` (event delay against false alarms).
- runs (``_runs``): ``save_run`` / ``load_run`` / ``score_run``; nothing is write-only.
- the trainer (``ivadjax/_trainer.py``, re-exported): ``fit``, ``init_state``, ``TrainConfig``: optax AdamW in one
  compiled ``lax.scan`` epoch, early stopping on validation, orbax checkpoints that
  resume an interrupted run, and a vmapped form for sweeps.
- ``run_experiment`` (``_experiment``): all of it for one task, into a run folder;
  ``prepare_experiment`` its first stage (splits, expert fits, scores: ``Prepared``);
  ``select_gate`` and ``select_windows``, the choices made on the validation split.
- ``run_recording_experiment`` (``_recording``): the experts fitted on a recording's
  successful runs (MCAP or voraus-AD) and evaluated on the rest; ``write_episode_mcaps``
  and ``method_outputs`` write scored episodes to MCAP (``--mcap N``).

Sweeps over gin bindings drive these stages from above the config module:
``ivadjax/sweep.py`` (``ivadjax sweep``, and from Python).
"""

from ivadjax.pipeline._calibrate_run import calibrate_run, load_calibrated
from ivadjax.pipeline._evaluate import METRIC_NAMES, evaluate, tradeoff_curve
from ivadjax.pipeline._experiment import (DEFAULT_SIZES, Prepared, prepare_experiment,
                                         run_experiment, select_gate, select_windows)
from ivadjax.pipeline._experts import (DEFAULT_FEATURES, Context, ExpertScores, ExpertSpec,
                                       expert_names, get_expert, register_expert)
from ivadjax.pipeline._fuse import fit_experts, fit_fusion, fuse, gate_inputs, score_experts
from ivadjax.pipeline._patrol import run_patrol_study
from ivadjax.pipeline._recording import (load_recording, mcap_selection, method_outputs,
                                        recording_splits, run_recording_experiment,
                                        write_episode_mcaps, write_sim_recording)
from ivadjax.pipeline._report import table_markdown
from ivadjax.pipeline._runs import Run, load_expert_outputs, load_run, save_run, score_run
from ivadjax.pipeline._splits import (SPLITS, simulate_splits, split_key, take_episodes,
                                      without_kind)
from ivadjax._trainer import TrainConfig, TrainState, fit, init_state, make_optimizer

__all__ = [
    "SPLITS", "simulate_splits", "split_key", "take_episodes", "without_kind",
    "Context", "ExpertScores", "ExpertSpec", "register_expert", "expert_names", "get_expert",
    "DEFAULT_FEATURES",
    "fit_experts", "score_experts", "fit_fusion", "fuse", "gate_inputs",
    "METRIC_NAMES", "evaluate", "tradeoff_curve", "table_markdown",
    "Run", "save_run", "load_run", "score_run", "load_expert_outputs",
    "TrainConfig", "TrainState", "fit", "init_state", "make_optimizer",
    "DEFAULT_SIZES", "run_experiment", "select_gate", "select_windows", "prepare_experiment", "Prepared",
    "calibrate_run", "load_calibrated", "run_patrol_study",
    "run_recording_experiment", "load_recording", "recording_splits", "write_sim_recording",
    "method_outputs", "mcap_selection", "write_episode_mcaps",
]
