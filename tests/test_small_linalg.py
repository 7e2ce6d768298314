"""The unrolled small-matrix algebra of the GMR expert (float32) against numpy and scipy
references in float64, and the GMR scoring programs free of batched LAPACK calls over
the frames."""

import re

import jax
import jax.numpy as jnp
import numpy as np
import pytest
import scipy.linalg
from scipy.spatial.distance import mahalanobis

from ivadjax import gmm as G
from ivadjax.gmm import _detector, _skills, mahalanobis_small
from ivadjax.gmm._small_linalg import _factor, solve_lower_small


def spd(rng, shape, m):
    a = rng.normal(size=shape + (m, m))
    return a @ np.swapaxes(a, -1, -2) / m + 0.2 * np.eye(m)


def factor_matrix(a):
    """The unrolled factor's entries assembled as ``[..., m, m]`` (zeros above)."""
    m = a.shape[-1]
    low = _factor(a, m)
    return np.stack([np.stack([np.asarray(low[i][j]) if j <= i else np.zeros(a.shape[:-2])
                               for j in range(m)], -1) for i in range(m)], -2)


@pytest.mark.parametrize("m", [1, 2, 3, 6])
def test_cholesky_matches_numpy(m):
    a = spd(np.random.default_rng(m), (4, 5), m)
    got = factor_matrix(jnp.asarray(a, jnp.float32)).astype(np.float64)
    np.testing.assert_allclose(got, np.linalg.cholesky(a), rtol=2e-5, atol=2e-5)


@pytest.mark.parametrize("m", [1, 3, 5])
def test_forward_substitution_matches_scipy_and_broadcasts(m):
    rng = np.random.default_rng(10 + m)
    l = np.linalg.cholesky(spd(rng, (3,), m))  # [K, m, m]
    b = rng.normal(size=(7, 3, m))  # [N, K, m]: the factors broadcast over N
    got = np.asarray(solve_lower_small(jnp.asarray(l, jnp.float32)[None],
                                       jnp.asarray(b, jnp.float32)), np.float64)
    want = np.stack([[scipy.linalg.solve_triangular(l[k], b[n, k], lower=True)
                      for k in range(3)] for n in range(7)])
    np.testing.assert_allclose(got, want, rtol=1e-4, atol=1e-4)


def test_mahalanobis_matches_scipy():
    rng = np.random.default_rng(3)
    cov = spd(rng, (50,), 3)
    r = rng.normal(size=(50, 3))
    got = np.asarray(mahalanobis_small(jnp.asarray(cov, jnp.float32), jnp.asarray(r, jnp.float32)))
    want = [mahalanobis(r[i], np.zeros(3), np.linalg.inv(cov[i])) for i in range(50)]
    np.testing.assert_allclose(got, want, rtol=1e-4)


def test_not_positive_definite_gives_nan():
    a = jnp.asarray([[[1.0, 2.0], [2.0, 1.0]]])  # eigenvalues 3 and -1
    assert np.isnan(factor_matrix(a)[0, 1, 1])
    assert np.isnan(np.asarray(mahalanobis_small(a, jnp.ones((1, 2))))).all()
    assert np.isfinite(np.asarray(mahalanobis_small(a + 2.0 * jnp.eye(2), jnp.ones((1, 2))))).all()


def test_bad_shapes_name_the_argument():
    with pytest.raises(ValueError, match="cov must be"):
        mahalanobis_small(jnp.zeros((3, 2)), jnp.zeros((3,)))
    with pytest.raises(ValueError, match="b must end in the matrices' side 3"):
        solve_lower_small(jnp.eye(3), jnp.zeros((2,)))
    with pytest.raises(ValueError, match="resid must end"):
        mahalanobis_small(jnp.eye(2)[None], jnp.zeros((1, 3)))


def _lapack_calls_over(text: str, n: int) -> list[str]:
    """The LAPACK custom calls of a lowered program with an axis of ``n`` or a multiple."""
    calls = [ln for ln in text.splitlines() if "custom_call @lapack" in ln]

    def dims(t):  # "997x3x3xf32" -> [997, 3, 3]
        return [int(d) for d in t.split("x")[:-1] if d.isdigit()]
    # A multiple of n also counts: the frames may come flattened with another axis.
    return [ln for ln in calls
            if any(d % n == 0 for t in re.findall(r"tensor<([^>]*)>", ln) for d in dims(t))]


N_FRAMES = 997  # a size no other axis of these programs has


def test_gmr_scoring_has_no_lapack_call_over_the_frames():
    # Batched LAPACK calls over the frames, two side by side (one per modality, or the
    # conditioning's two solves), deadlocked XLA's CPU thread pool on 2 cores in the
    # full experiment; the per-frame algebra is element-wise now (_small_linalg).
    rng = np.random.default_rng(0)
    x_in = rng.normal(size=(300, 4)).astype(np.float32)
    x_out = (x_in @ rng.normal(size=(4, 5)) * 0.3
             + 0.1 * rng.normal(size=(300, 5))).astype(np.float32)
    det = G.fit_gmr_detector(x_in, x_out, modalities={"pose": [0, 1, 2], "force": [3, 4]},
                             num_components=3, key=jax.random.key(0))
    xi, xo = jnp.zeros((N_FRAMES, 4)), jnp.zeros((N_FRAMES, 5))
    text = _detector._detect_modalities.lower(det, xi, xo).as_text()
    assert "custom_call @lapack" in text  # the components' own factors stay (batch K)
    assert _lapack_calls_over(text, N_FRAMES) == []
    # Per skill (two stacked copies), as the experiment scores: every frame by every
    # skill's detector, and the active components of skill_gmr_detect_all.
    model = _skills.SkillGMR(detectors=jax.tree.map(lambda a: jnp.stack([a, a]), det))
    skill = jnp.zeros((N_FRAMES,), jnp.int32)
    for program in (_skills._skill_detect_modalities.lower(model, xi, xo, skill),
                    _skills._skill_components.lower(model, xi, skill, 1, N_FRAMES)):
        assert _lapack_calls_over(program.as_text(), N_FRAMES) == []


def test_lapack_hang_tool_runs_the_unrolled_form_and_rejects_bad_arguments():
    """``tools/lapack_hang.py`` (named in docs/gmm.md): the element-wise form finishes
    in its child process; bad arguments exit 2 with one line. The stalling LAPACK form
    is not run here (on a 2-core machine it would use up its time limit)."""
    import subprocess
    import sys
    from pathlib import Path

    tool = Path(__file__).resolve().parents[1] / "tools" / "lapack_hang.py"
    out = subprocess.run([sys.executable, str(tool), "--variants", "two_unrolled", "--n", "500",
                          "--calls", "1", "--timeout", "120"],
                         capture_output=True, text=True, timeout=180)
    assert out.returncode == 0, out.stderr
    assert re.search(r"two_unrolled: finished in [0-9.]+ s", out.stdout), out.stdout
    bad = subprocess.run([sys.executable, str(tool), "--n", "0"], capture_output=True,
                         text=True, timeout=60)
    assert bad.returncode == 2 and bad.stderr.strip() == "--n must be at least 1, got 0"
