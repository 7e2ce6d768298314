"""The patrol study without OpenCV (numpy resizes), its cache of rendered patrols and
features, and ``ivadjax sweep`` over a patrol config."""

import csv
import json
import os
import subprocess
import sys

import numpy as np
import pytest

from ivadjax import sweep as S
from ivadjax.pipeline import _patrol as P

REPO = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))

# A patrol study small enough for a CPU: one random backbone, 64 px (a 4x4 patch grid),
# 5 frames a patrol.
TINY_PATROL_GIN = """include 'patrol/base.gin'
run_patrol_study.sizes = {'bank': 2, 'validation': 9, 'test': 9}
run_patrol_study.backbones = {'resnet18': None}
run_patrol_study.ks = [2]
run_patrol_study.refine = [0, 3]
run_patrol_study.image_size = 64
run_patrol_study.frame_every = 160
run_patrol_study.timing_images = 4
run_patrol_study.figures = 1
"""


# ---- numpy resizes against OpenCV --------------------------------------------------------


@pytest.mark.parametrize("shape, size", [((64, 64), 16), ((128, 96), (32, 24)), ((224, 224), 56),
                                         ((3, 40, 20), (10, 5)), ((8, 8), 8)])
def test_resize_area_equals_opencv_on_integer_factors(shape, size):
    cv2 = pytest.importorskip("cv2")
    rng = np.random.default_rng(0)
    h, w = (size, size) if np.ndim(size) == 0 else size
    masks = rng.random(shape) < 0.3
    got = P.resize_area(masks.astype(np.float32), size)
    flat = masks.reshape(-1, *shape[-2:]).astype(np.float32)
    want = np.stack([cv2.resize(m, (w, h), interpolation=cv2.INTER_AREA) for m in flat])
    assert got.shape == shape[:-2] + (h, w) and got.dtype == np.float32
    np.testing.assert_array_equal(got.reshape(want.shape), want)  # 0/1 block means: exact
    x = rng.random(shape, dtype=np.float32)
    want = np.stack([cv2.resize(m, (w, h), interpolation=cv2.INTER_AREA)
                     for m in x.reshape(-1, *shape[-2:])])
    np.testing.assert_allclose(P.resize_area(x, size).reshape(want.shape), want, rtol=1e-6,
                               atol=1e-7)


@pytest.mark.parametrize("shape, size", [((8, 8), 32), ((8, 6), (32, 24)), ((16, 16), 64),
                                         ((2, 4, 4), (12, 8)), ((32, 32), 8), ((30, 12), (10, 4))])
def test_resize_nearest_equals_opencv_on_integer_factors(shape, size):
    cv2 = pytest.importorskip("cv2")
    rng = np.random.default_rng(1)
    h, w = (size, size) if np.ndim(size) == 0 else size
    x = rng.random(shape) < 0.5
    got = P.resize_nearest(x, size)
    want = np.stack([cv2.resize(m.astype(np.uint8), (w, h), interpolation=cv2.INTER_NEAREST)
                     for m in x.reshape(-1, *shape[-2:])])
    assert got.dtype == bool and got.shape == shape[:-2] + (h, w)
    np.testing.assert_array_equal(got.reshape(want.shape), want.astype(bool))


def test_resize_non_integer_factors_fall_back_to_opencv(monkeypatch):
    cv2 = pytest.importorskip("cv2")
    x = np.random.default_rng(2).random((10, 10), dtype=np.float32)
    np.testing.assert_array_equal(P.resize_area(x, 4), cv2.resize(x, (4, 4), interpolation=cv2.INTER_AREA))
    m = x > 0.5
    np.testing.assert_array_equal(P.resize_nearest(m, 15), cv2.resize(
        m.astype(np.uint8), (15, 15), interpolation=cv2.INTER_NEAREST).astype(bool))
    monkeypatch.setitem(sys.modules, "cv2", None)  # OpenCV not installed
    with pytest.raises(ValueError, match="not by an integer factor, which needs OpenCV"):
        P.resize_area(x, 4)
    assert P.resize_area(x, 5).shape == (5, 5)  # integer factors need no OpenCV


def test_resize_errors_name_the_argument():
    with pytest.raises(ValueError, match="x must have at least 2 dimensions"):
        P.resize_area(np.zeros(4), 2)
    with pytest.raises(ValueError, match="size must be positive"):
        P.resize_nearest(np.zeros((4, 4)), 0)
    with pytest.raises(ValueError, match="size must be an int or"):
        P.resize_area(np.zeros((4, 4)), "big")


# ---- the cache --------------------------------------------------------------------------


def test_cache_computes_once_per_key_and_loads_what_it_stored(tmp_path):
    calls = []

    def compute(v):
        calls.append(v)
        return {"bank": {"images": np.full((2, 3), v, np.uint8), "label": np.array([True, False])},
                "same": {"images": np.zeros((0, 3), np.uint8)}}

    cache = str(tmp_path / "cache")
    a, loaded_a = P._cached(cache, "patrols", {"seed": 0}, lambda: compute(1), log=lambda s: None)
    b, loaded_b = P._cached(cache, "patrols", {"seed": 0}, lambda: compute(2), log=lambda s: None)
    c, loaded_c = P._cached(cache, "patrols", {"seed": 1}, lambda: compute(3), log=lambda s: None)
    assert calls == [1, 3] and (loaded_a, loaded_b, loaded_c) == (False, True, False)
    for split in a:
        for field in a[split]:
            np.testing.assert_array_equal(a[split][field], b[split][field])
            assert a[split][field].dtype == b[split][field].dtype
    assert int(c["bank"]["images"][0, 0]) == 3
    names = sorted(os.listdir(cache))
    assert sum(n.endswith(".npz") for n in names) == 2 and not any(".tmp" in n for n in names)
    assert P._cached(None, "patrols", {}, lambda: compute(4))[1] is False and calls[-1] == 4


def test_backbone_keys_follow_the_name_not_the_position():
    import jax

    key = jax.random.key(0)
    a, b = P._name_key(key, 100, "resnet18"), P._name_key(key, 100, "mobilenet_v2")
    assert np.array_equal(jax.random.key_data(a), jax.random.key_data(P._name_key(key, 100, "resnet18")))
    assert not np.array_equal(jax.random.key_data(a), jax.random.key_data(b))


# ---- sweep rows and tables ---------------------------------------------------------------


def _setting(backbone, weights, mode, k, refine, val, same, shifted=0.5):
    m = lambda roc: {"all": {"roc_auc": roc, "pr_auc": roc / 2}}  # noqa: E731
    return {"method": backbone if mode == "two_stage" else "PatchCore", "backbone": backbone,
            "weights": weights, "mode": mode, "k": k, "refine": refine,
            "validation": m(val), "same": m(same), "shifted": m(shifted)}


def _metrics():
    settings = [_setting("mobilenet_v2", "ImageNet", "two_stage", 10, 0, 0.7, 0.8),
                _setting("mobilenet_v2", "ImageNet", "patchcore", 1, 0, 0.95, 0.9),
                _setting("resnet18", "random", "two_stage", 10, 3, 0.75, 0.6, 0.4),
                _setting("resnet18", "random", "patchcore", 1, 0, 0.5, 0.55)]
    stats = lambda fa, det: {"frame_false_alarm_rate": 0.1, "frame_recall": 0.5,  # noqa: E731
                             "patrols_with_false_alarm": fa, "hazards_detected": det}
    temporal = {"resnet18 (random init)": {"k": 10, "refine": 3, "window": 5,
                                           "same": {"1": stats(0.6, 1.0), "5": stats(0.2, 0.8)},
                                           "shifted": {"1": stats(1.0, 1.0), "5": stats(1.0, 1.0)}}}
    search = {"resnet18 (random init)": {"exact_whole_bank": 12.0, "two_stage": 2.0}}
    return {"settings": settings, "temporal": temporal, "search_ms_per_image": search}


def test_sweep_row_reports_the_validation_choice():
    row = P.sweep_row(_metrics())
    assert set(row) == set(P.SWEEP_COLUMNS)
    # resnet18 wins on validation (0.75 > 0.7) although mobilenet_v2 is better on test
    assert row["selected"] == "resnet18 k=10 MR=3"
    assert row["val_roc_auc"] == 0.75 and row["same_roc_auc"] == 0.6 and row["shifted_pr_auc"] == 0.2
    assert row["patchcore_same_roc_auc"] == 0.9  # the PatchCore row best on validation
    assert (row["same_fa_patrols_single"], row["same_fa_patrols_mean"]) == (0.6, 0.2)
    assert (row["same_detected_single"], row["same_detected_mean"]) == (1.0, 0.8)
    assert (row["exact_ms"], row["two_stage_ms"]) == (12.0, 2.0)
    no_pc = dict(_metrics(), settings=[s for s in _metrics()["settings"] if s["mode"] == "two_stage"])
    assert P.sweep_row(no_pc)["patchcore_same_roc_auc"] is None
    with pytest.raises(ValueError, match="metrics must be a patrol study"):
        P.sweep_row({"gate": {}})


def test_patrol_sweep_table_and_plots(tmp_path):
    grid = {"run_patrol_study.ks": [[10], [20]]}
    points = S.sweep_points(grid)
    rows = [S._row(i, pt, {"row": P.sweep_row(_metrics())}, None, P.SWEEP_COLUMNS)
            for i, pt in enumerate(points)]
    rows[1]["same_roc_auc"] = 0.7
    res = S.SweepResult(out_dir=str(tmp_path), path="process", points=points, rows=rows,
                        columns=P.SWEEP_COLUMNS)
    S.write_results(str(tmp_path), grid, res)
    with open(tmp_path / "results.csv") as f:
        table = list(csv.DictReader(f))
    assert list(table[0]) == ["point", "run_patrol_study.ks", *P.SWEEP_COLUMNS, "error"]
    assert [r["run_patrol_study.ks"] for r in table] == ["[10]", "[20]"]
    assert [float(r["same_roc_auc"]) for r in table] == [0.6, 0.7]
    md = (tmp_path / "results.md").read_text()
    assert md.count("| point_") == 2 and "resnet18 k=10 MR=3" in md
    assert (tmp_path / "plots" / "run_patrol_study.ks.png").stat().st_size > 1000
    assert json.loads((tmp_path / "sweep.json").read_text())["columns"] == list(P.SWEEP_COLUMNS)


def test_patrol_sweep_refuses_gate_parameters(tmp_path):
    cfg = tmp_path / "tiny.gin"
    cfg.write_text(TINY_PATROL_GIN)
    with pytest.raises(ValueError, match="runs the patrol study .* trains no gate"):
        S.run_sweep([str(cfg)], {"train_gate.learning_rate": [0.01]}, str(tmp_path / "out"),
                    log=lambda s: None)
    assert not (tmp_path / "out").exists()


# ---- end to end, without OpenCV ----------------------------------------------------------


def _no_opencv_env(tmp_path):
    """Environment whose Python cannot import cv2 (a ``sitecustomize`` that blocks it)."""
    block = tmp_path / "no_cv2"
    block.mkdir()
    (block / "sitecustomize.py").write_text("import sys\nsys.modules['cv2'] = None\n")
    return dict(os.environ, JAX_PLATFORMS="cpu", MUJOCO_GL=os.environ.get("MUJOCO_GL", "egl"),
                PYTHONPATH=os.pathsep.join([str(block), REPO]))


@pytest.mark.slow
def test_patrol_sweep_shares_patrols_and_features_without_opencv(tmp_path):
    cfg = tmp_path / "tiny.gin"
    cfg.write_text(TINY_PATROL_GIN)
    env = _no_opencv_env(tmp_path)
    probe = subprocess.run([sys.executable, "-c", "import cv2"], env=env, capture_output=True,
                           text=True)
    assert probe.returncode != 0  # the blocker works
    out = tmp_path / "sweep"
    r = subprocess.run([sys.executable, "-m", "ivadjax.cli", "sweep", str(cfg),
                        "--grid", "run_patrol_study.ks=[[2], [3]]", "--workers", "1",
                        "--out", str(out)], env=env, capture_output=True, text=True, cwd=REPO)
    assert r.returncode == 0, r.stderr[-3000:]
    with open(out / "results.csv") as f:
        rows = list(csv.DictReader(f))
    assert [r_["run_patrol_study.ks"] for r_ in rows] == ["[2]", "[3]"]
    for row in rows:
        assert not row["error"] and 0.0 <= float(row["same_roc_auc"]) <= 1.0
        m = json.loads((out / row["point"] / "metrics.json").read_text())
        assert P.sweep_row(m)["same_roc_auc"] == pytest.approx(float(row["same_roc_auc"]))
        assert (out / row["point"] / "table_settings.md").is_file()
        assert m["ks"] == json.loads(row["run_patrol_study.ks"])
    assert (out / "plots" / "run_patrol_study.ks.png").is_file()
    # rendered once and one backbone's features once, for both points
    cached = sorted(n for n in os.listdir(out / "cache") if n.endswith(".npz"))
    assert len(cached) == 2 and cached[0].startswith("features_resnet18_") and cached[1].startswith("patrols_")
    logs = [(out / p / "log.txt").read_text() for p in ("point_000", "point_001")]
    assert "patrols rendered" in logs[0] and "patrols loaded from the cache" in logs[1]
    assert "features of 145 frames loaded from the cache" in logs[1]


@pytest.mark.slow  # spawns two processes that import jax and mujoco
def test_parallel_rendering_gives_the_same_patrols():
    import jax

    from ivadjax import sim

    task = sim.patrol_task("shifted", image_size=32, frame_every=160)
    a = sim.patrol_rollout(task, jax.random.key(4), 3)
    b = sim.patrol_rollout(task, jax.random.key(4), 3, workers=2)
    np.testing.assert_array_equal(a.frames, b.frames)
    np.testing.assert_array_equal(a.segmentation, b.segmentation)
    np.testing.assert_array_equal(np.asarray(a.label), np.asarray(b.label))
    with pytest.raises(ValueError, match="workers must be >= 0"):
        sim.patrol_rollout(task, jax.random.key(4), 1, workers=-1)


def test_class_metrics_equal_the_eval_metrics_per_class():
    from ivadjax.eval import pr_auc, roc_auc

    rng = np.random.default_rng(5)
    n, size = 40, 6
    kind = np.repeat([0, 1, 2, 3], 10)
    label = (kind > 0) & (rng.random(n) < 0.7)
    masks = (rng.random((n, size, size)) < 0.2) & label[:, None, None]
    masks[kind == 3] = False  # a class seen in frames but without a mask pixel
    maps = np.round(rng.random((n, size, size)), 2).astype(np.float32)  # ties
    scores = maps.reshape(n, -1).max(axis=1)
    frames = {"label": label, "kind": kind, "masks": masks}
    got = P.class_metrics(scores, maps, frames, ("none", "a", "b", "c"))
    assert set(got) == {"all", "a", "b", "c"}
    for name, members in (("all", np.ones(n, bool)), ("a", kind == 1), ("b", kind == 2)):
        sel = ~label | (label & members)
        assert got[name]["roc_auc"] == pytest.approx(roc_auc(scores[sel], label[sel]), abs=1e-12)
        assert got[name]["pr_auc"] == pytest.approx(pr_auc(maps[sel], masks[sel]), abs=1e-12)
    assert got["c"]["pr_auc"] is None and got["c"]["roc_auc"] is not None
