"""The one place that registers library functions with gin.

Library code takes plain arguments (``docs/conventions.md``, "configuration stays out
of the algorithms"); gin binds them from outside. The configurables are:

- ``run_experiment``: ``ivadjax.pipeline.run_experiment`` (task, seed, split sizes,
  filter window, holdout, backbone, the gate's candidate settings...);
- one per registered expert, named after it (``gmr``, ``visual_knn``,
  ``stage_classifier``): the keyword arguments of its ``fit`` (for ``gmr``, those of
  ``ivadjax.gmm.fit_skill_gmr``, e.g. ``gmr.num_components = 2``);
- ``train_gate``: ``ivadjax.moe.train_gate`` (hidden size, layers, learning rate,
  batch size, patience, onset weighting...);
- ``run_recording_experiment``: ``ivadjax.pipeline.run_recording_experiment`` (the
  ``'recording'`` kind: experts fitted on a recording's successful runs);
- ``run_patrol_study``: ``ivadjax.pipeline.run_patrol_study`` (the ``'patrol'`` kind:
  seed 001's hazard study on the simulated patrols);
- ``train``: ``train.experiment`` names the kind of experiment a config runs
  (``EXPERIMENTS``; default ``'moe'``).

Configs live in ``experiments/`` (``experiments/moe/base.gin`` and the files that
include it); bindings on the command line: ``--gin-param 'train_gate.hidden = 32'``.
"""

from __future__ import annotations

import inspect
import logging
import os
import tokenize
from typing import Sequence

import gin

from ivadjax._checks import check_file

__all__ = ["parse", "check_config_files", "experiments_dir", "experiment", "run_experiment", "train_gate",
           "run_recording_experiment",
           "expert_fits", "operative_config", "bound_task", "bound_arguments",
           "prepare_experiment", "config_text"]


def experiments_dir() -> str:
    """The ``experiments/`` folder of the source checkout ivadjax runs from."""
    here = os.path.dirname(os.path.abspath(__file__))
    for cand in (os.path.join(os.getcwd(), "experiments"),
                 os.path.join(os.path.dirname(here), "experiments")):
        if os.path.isdir(os.path.join(cand, "moe")):
            return cand
    raise ValueError("the experiments/ folder was not found: run ivadjax from a source "
                     "checkout (pip install -e .), or pass config files by path")


def _register():
    from ivadjax import moe, pipeline

    run = gin.external_configurable(pipeline.run_experiment, name="run_experiment")
    gate = gin.external_configurable(moe.train_gate, name="train_gate")
    fits = {n: gin.external_configurable(pipeline.get_expert(n).fit, name=n)
            for n in pipeline.expert_names()}
    return run, gate, fits


run_experiment, train_gate, expert_fits = _register()


def _accepted(name: str) -> set | None:
    """Keyword arguments an expert's fit passes on (None: anything)."""
    from ivadjax import pipeline

    spec = pipeline.get_expert(name)
    if not spec.accepts:
        return None
    names = set()
    for fn in spec.accepts:
        names |= {p.name for p in inspect.signature(fn).parameters.values()
                  if p.kind in (p.POSITIONAL_OR_KEYWORD, p.KEYWORD_ONLY)}
    return names


def _check_expert_bindings() -> None:
    for name in expert_fits:
        allowed = _accepted(name)
        if allowed is None:
            continue
        try:
            bound = gin.get_bindings(name)
        except (ValueError, KeyError):
            continue
        wrong = sorted(set(bound) - allowed)
        if wrong:
            raise ValueError(f"bad gin configuration: {name} has no parameter(s) {wrong}; "
                             f"it takes {sorted(allowed - {'key', 'context', 'splits'})}")


def check_config_files(files: Sequence[str]) -> None:
    """Each gin config file exists and is a file (a ``ValueError`` naming it if not)."""
    for f in files:
        check_file("gin config file", f)


def parse(files: Sequence[str], bindings: Sequence[str]) -> None:
    """Parses gin files then bindings; errors become ``ValueError`` naming the problem.

    ``include`` lines resolve relative to the including file's folder and to
    ``experiments/``.
    """
    check_config_files(files)
    gin.clear_config()
    for d in {os.path.dirname(os.path.abspath(f)) for f in files}:
        gin.add_config_file_search_path(d)
    try:
        gin.add_config_file_search_path(experiments_dir())
    except ValueError:
        pass
    # gin logs every search-path prefix it tries for an include before the one that
    # exists; only a real failure (raised below) is worth a line.
    logging.disable(logging.ERROR)
    try:
        gin.parse_config_files_and_bindings(list(files), list(bindings))
    except (ValueError, NameError, SyntaxError, TypeError, KeyError, IOError,
            tokenize.TokenError) as err:  # TokenError: an unclosed bracket
        raise ValueError(f"bad gin configuration: {err}") from None
    finally:
        logging.disable(logging.NOTSET)
    _check_expert_bindings()


def bound_task() -> str:
    """The task the parsed config runs (``run_experiment.task``, default its signature's)."""
    try:
        return gin.query_parameter("run_experiment.task")
    except ValueError:
        from ivadjax import pipeline

        return inspect.signature(pipeline.run_experiment).parameters["task"].default


def _run_moe(out_dir: str, *, overwrite: bool = False, **overrides) -> dict:
    # inside the gin scope named after its task (so ``pour/gmr.num_components = 10``
    # applies to the pouring task only)
    with gin.config_scope(bound_task()):
        return run_experiment(out_dir, overwrite=overwrite, fit_fns=expert_fits,
                              train_gate=train_gate, **overrides)


#: Experiment kinds a config can name with ``train.experiment = 'NAME'``: each a
#: function ``(out_dir, *, overwrite, log) -> metrics`` that runs the configured
#: experiment into a run folder.
EXPERIMENTS = {"moe": _run_moe}


def _register_patrol():
    from ivadjax import pipeline

    return gin.external_configurable(pipeline.run_patrol_study, name="run_patrol_study")


run_patrol_study = _register_patrol()


def _run_patrol(out_dir: str, *, overwrite: bool = False, **overrides) -> dict:
    # seed 001's hazard study on the patrol task (experiments/patrol/)
    return run_patrol_study(out_dir, overwrite=overwrite, **overrides)


EXPERIMENTS["patrol"] = _run_patrol


def _register_recording():
    from ivadjax import pipeline

    return gin.external_configurable(pipeline.run_recording_experiment,
                                     name="run_recording_experiment")


run_recording_experiment = _register_recording()


def _run_recording(out_dir: str, *, overwrite: bool = False, **overrides) -> dict:
    # the experts fitted on a recording's successful runs (experiments/recordings/)
    return run_recording_experiment(out_dir, overwrite=overwrite, fit_fns=expert_fits,
                                    **overrides)


EXPERIMENTS["recording"] = _run_recording
#: Kinds that write scored episodes to MCAP (``mcap_episodes``, ``--mcap N``).
MCAP_KINDS = ("moe", "recording")


def _train(experiment: str = "moe") -> str:
    """The experiment kind of the parsed config (bound as ``train.experiment``)."""
    return experiment


_train_settings = gin.external_configurable(_train, name="train")


def experiment(out_dir: str, *, overwrite: bool = False, **overrides) -> dict:
    """Runs the configured experiment (kind ``train.experiment``, default ``'moe'``)."""
    kind = _train_settings()
    if kind not in EXPERIMENTS:
        raise ValueError(f"train.experiment must be one of {sorted(EXPERIMENTS)}, got {kind!r}")
    if overrides.get("devices") not in (None, 1) and kind != "moe":
        raise ValueError(f"--devices applies to the 'moe' experiments; the config runs "
                         f"{kind!r}, which runs on one device")
    if overrides.get("mcap_episodes") and kind not in MCAP_KINDS:
        raise ValueError(f"--mcap applies to the experiment kinds {list(MCAP_KINDS)}; the "
                         f"config runs {kind!r}")
    return EXPERIMENTS[kind](out_dir, overwrite=overwrite, **overrides)


def operative_config() -> str:
    """The operative gin config of what ran (saved beside every run)."""
    return gin.operative_config_str()


# --- sweeps (``ivadjax sweep``, ``ivadjax/sweep.py``) -----------------------


def bound_arguments(name: str) -> dict:
    """The keyword arguments gin binds for the configurable ``name`` in the parsed
    config, inside the scope of its task (as the experiment sees them)."""
    with gin.config_scope(bound_task()):
        try:
            return dict(gin.get_bindings(name))
        except (ValueError, KeyError):
            return {}


def prepare_experiment(*, log=print, devices=None):
    """The configured ``'moe'`` experiment up to its gate, and the gate's arguments.

    Runs ``ivadjax.pipeline.prepare_experiment`` with the bound ``run_experiment``
    arguments and the gin-configured expert fits, inside the task's scope, exactly as
    ``experiment`` would before training its gate.

    Args:
        log: where progress lines go.
        devices: if given, replaces ``run_experiment.devices`` (the mesh the
            preparation runs over and the gates train over).

    Returns:
        ``(prepared, gate_params)``: the ``Prepared`` stage and the keyword arguments
        the experiment would pass to ``train_gate`` (its gin bindings, then
        ``run_experiment.gate_params`` over them).
    """
    from ivadjax import pipeline

    kind = _train_settings()
    if kind != "moe":
        raise ValueError(f"a vmapped sweep of the gate needs train.experiment = 'moe', the "
                         f"config runs {kind!r}")
    run_kw = bound_arguments("run_experiment")
    if devices is not None:
        run_kw["devices"] = devices
    accepted = set(inspect.signature(pipeline.prepare_experiment).parameters) - {"fit_fns", "log"}
    gate_params = {**bound_arguments("train_gate"), **dict(run_kw.get("gate_params") or {})}
    with gin.config_scope(bound_task()):
        prepared = pipeline.prepare_experiment(
            **{k: v for k, v in run_kw.items() if k in accepted}, fit_fns=expert_fits, log=log)
    return prepared, gate_params


def config_text() -> str:
    """The parsed config in full (every binding, used or not)."""
    return gin.config_str()
