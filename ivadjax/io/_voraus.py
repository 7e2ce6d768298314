"""Loader for the voraus-AD parquet layout (robot pick-and-place, 130 signals at 100 Hz).

One row per time step; the meta columns ``time``, ``sample`` (episode id),
``anomaly`` (bool, per sample), ``category`` (anomaly category, 12 = normal
operation), ``setting`` (variant), ``action`` (robot program step) and ``active``;
every other column (bar the pandas ``index``) is one machine-data signal.
"""

from __future__ import annotations

from pathlib import Path
from typing import Optional, Sequence

import numpy as np

from ivadjax._types import Episodes

__all__ = ["load_voraus", "VORAUS_CATEGORIES", "VORAUS_ACTIONS", "VORAUS_META"]

#: Meta columns of the layout (not signals).
VORAUS_META = ("index", "time", "sample", "anomaly", "category", "setting", "action", "active")
#: Anomaly categories by id, as published with the dataset; 12 is normal operation.
VORAUS_CATEGORIES = ("axis_friction", "axis_weight", "collision_foam", "collision_cable",
                     "collision_carton", "miss_can", "lose_can", "can_weight", "entangled",
                     "invalid_position", "motor_commutation", "wobbling_station",
                     "normal_operation")
#: Robot program steps (``action`` column) by id.
VORAUS_ACTIONS = ("void_1", "to_scan_ptp", "void_2", "over_object_ptp", "void_3",
                  "down_pick_lin", "void_4", "up_pick_lin", "void_5", "to_place_ptp", "void_6",
                  "down_place_lin", "void_7", "up_place_lin", "void_8")
_NORMAL = 12


def load_voraus(path, *, signals: Optional[Sequence[str]] = None,
                samples: Optional[Sequence[int]] = None, align: str = "truncate") -> Episodes:
    """Reads a voraus-AD parquet file into :class:`~ivadjax._types.Episodes`.

    Each ``sample`` becomes one episode, rows in file order (the recorder's 100 Hz
    steps, not resampled). voraus-AD labels whole samples, so ``label`` is the
    sample's ``anomaly`` flag on every frame and ``onset`` is 0 for anomalous samples.

    Args:
        path: the ``.parquet`` file.
        signals: signal columns to load (default: every non-meta column, file order).
        samples: sample ids to load (default: all, ascending).
        align: samples of different lengths are ``"truncate"``-d to the shortest or
            ``"pad"``-ded (last row repeated) to the longest.

    Returns:
        ``Episodes`` with ``features [B, T, F]`` float32, ``skill`` = the ``action``
        step (``skill_names``: the steps present, by id), ``phase`` 0 -> 1 within each
        run of one step, ``label``, ``anomaly`` (index into ``("none",
        *VORAUS_CATEGORIES[:12])``), ``onset`` and ``dt = 0.01``.
    """
    import pyarrow.parquet as pq

    from ivadjax._checks import check_choice
    from ivadjax.io._mcap_read import _run_phase

    check_choice("align", align, ("truncate", "pad"))
    p = Path(path)
    if not p.is_file():
        raise FileNotFoundError(f"no such parquet file: {str(p)!r}")
    try:
        schema = pq.read_schema(p)
    except Exception as err:
        raise ValueError(f"{p}: not a readable parquet file: {err}") from None
    cols = list(schema.names)
    missing = [c for c in ("time", "sample", "anomaly", "category", "action") if c not in cols]
    if missing:
        raise ValueError(f"{p}: not the voraus-AD layout, missing column(s) {missing}")
    all_signals = [c for c in cols if c not in VORAUS_META]
    if signals is None:
        signals = all_signals
    bad = [s for s in signals if s not in all_signals]
    if bad:
        raise ValueError(f"signals {bad} are not signal columns of {p}")
    table = pq.read_table(p, columns=["time", "sample", "anomaly", "category", "action",
                                      *signals])
    col = lambda n: table.column(n).to_numpy()  # noqa: E731
    sample, action = col("sample"), col("action").astype(np.int64)
    x = np.stack([col(s).astype(np.float64) for s in signals], axis=1)
    if not np.isfinite(x).all():
        raise ValueError(f"{p}: signal columns hold NaN/inf values")
    ids = np.unique(sample) if samples is None else np.asarray(list(samples))
    absent = sorted(set(ids.tolist()) - set(np.unique(sample).tolist()))
    if absent:
        raise ValueError(f"samples {absent} are not in {p}")
    steps = sorted(set(action[np.isin(sample, ids)].tolist()))
    if any(not 0 <= s < len(VORAUS_ACTIONS) for s in steps):
        raise ValueError(f"{p}: unknown action ids {steps}")
    rows = [np.flatnonzero(sample == i) for i in ids]
    lengths = [len(r) for r in rows]
    T = min(lengths) if align == "truncate" else max(lengths)
    fit = lambda a: a[:T] if len(a) >= T else np.concatenate(  # noqa: E731
        [a, np.repeat(a[-1:], T - len(a), axis=0)])
    feats = np.stack([fit(x[r]) for r in rows]).astype(np.float32)
    skill = np.stack([fit(np.searchsorted(steps, action[r])) for r in rows]).astype(np.int32)
    cat = np.array([int(col("category")[r[0]]) for r in rows])
    is_anom = np.array([bool(col("anomaly")[r[0]]) for r in rows])
    anomaly = np.where(is_anom, np.where(cat == _NORMAL, 0, cat + 1), 0).astype(np.int32)
    label = np.repeat(is_anom[:, None], T, axis=1)
    return Episodes(features=feats, phase=np.stack([_run_phase(s) for s in skill]),
                    skill=skill, label=label, anomaly=anomaly,
                    feature_names=tuple(signals),
                    skill_names=tuple(VORAUS_ACTIONS[s] for s in steps),
                    anomaly_names=("none", *VORAUS_CATEGORIES[:_NORMAL]), dt=0.01,
                    onset=np.where(is_anom, 0, -1).astype(np.int32))
