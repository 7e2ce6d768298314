"""The voraus-AD loader on the shared 4-sample extract, and the GMR expert run on it.

Reference: the parquet columns read directly with pyarrow.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

pq = pytest.importorskip("pyarrow.parquet")

from ivadjax import io  # noqa: E402

PARQUET = Path(__file__).resolve().parents[2] / "shared" / "data" / "voraus" / "test.parquet"
META = ("index", "time", "sample", "anomaly", "category", "setting", "action", "active")


@pytest.fixture(scope="module")
def table():
    if not PARQUET.is_file():
        pytest.skip("shared voraus-AD extract not found beside the repository")
    return pq.read_table(PARQUET)


@pytest.fixture(scope="module")
def episodes(table):
    return io.load_voraus(PARQUET)


def test_shapes_names_and_values(table, episodes):
    ep = episodes
    signals = [c for c in table.schema.names if c not in META]
    assert len(signals) == 130 and ep.feature_names == tuple(signals)
    sample = table.column("sample").to_numpy()
    ids, counts = np.unique(sample, return_counts=True)
    assert ep.num_episodes == len(ids) == 4
    assert ep.num_steps == counts.min() == 99  # truncated to the shortest sample
    assert ep.dt == 0.01
    np.testing.assert_allclose(np.diff(table.column("time").to_numpy()[sample == ids[0]]),
                               0.01, atol=2e-4)  # the recorder's 100 Hz
    for b, i in enumerate(ids):
        rows = np.flatnonzero(sample == i)[:99]
        for name in ("motor_iq_1", "joint_position_6", "robot_voltage"):
            ref = table.column(name).to_numpy()[rows]
            np.testing.assert_allclose(np.asarray(ep.features[b, :, ep.feature_index(name)]),
                                       ref, rtol=1e-6)
        act = table.column("action").to_numpy()[rows]
        assert [ep.skill_names[s] for s in np.asarray(ep.skill[b])] == \
            [("void_1", "to_scan_ptp")[a] for a in act]
    anom = [bool(table.column("anomaly").to_numpy()[sample == i][0]) for i in ids]
    np.testing.assert_array_equal(np.asarray(ep.label).all(axis=1), anom)
    np.testing.assert_array_equal(np.asarray(ep.label).any(axis=1), anom)
    assert [ep.anomaly_names[a] for a in np.asarray(ep.anomaly)] == \
        ["axis_friction" if a else "none" for a in anom]
    phase = np.asarray(ep.phase)
    assert phase.min() == 0.0 and phase.max() == 1.0


def test_loader_options_and_errors(episodes):
    ep = io.load_voraus(PARQUET, signals=["motor_iq_1"], samples=[755], align="pad")
    assert ep.features.shape == (1, 100, 1)
    with pytest.raises(ValueError, match="not signal columns"):
        io.load_voraus(PARQUET, signals=["sample"])
    with pytest.raises(ValueError, match="not in"):
        io.load_voraus(PARQUET, samples=[99999])
    with pytest.raises(FileNotFoundError):
        io.load_voraus(PARQUET.with_name("missing.parquet"))


def test_gmr_expert_on_voraus(episodes):
    """Fit on the two normal samples of the training variant (PRE_A: samples 755, 1702),
    score the held-out normal one (PRE_B: 1703) and the axis-friction sample (12)."""
    import jax

    from ivadjax import gmm as G

    ep = episodes
    pick = lambda idx: ep.replace(**{f: getattr(ep, f)[idx] for f in  # noqa: E731
                                     ("features", "phase", "skill", "label", "anomaly",
                                      "onset")})
    train, test = pick(np.array([1, 2])), pick(np.array([3, 0]))
    model = G.fit_skill_gmr(train, inputs=[f"target_position_{i}" for i in (1, 2, 3)],
                            modalities={"current": [f"motor_iq_{i}" for i in (1, 2, 3)]},
                            num_components=1, key=jax.random.key(0), reg_covar=1e-3)
    pred = np.asarray(G.skill_gmr_detect(model, test).pred)
    normal, friction = pred.mean(axis=1)
    assert normal < 0.05 and friction > 0.3
