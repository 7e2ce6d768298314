"""ivadjax.knn against brute force (float64 numpy), faiss and a slow reference of eq. 1."""

import math

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from ivadjax import knn as K
from ivadjax.knn import _search

cv2 = pytest.importorskip("cv2")


def _unit(x):
    return x / np.linalg.norm(x, axis=-1, keepdims=True)


def _check_topk(q, x, sims, idx, k, tol=2e-5):
    """The returned set is an exact top-k up to float32 rounding of the similarities."""
    ref_s, ref_i = _search.knn_numpy(q, x, k)
    sims, idx = np.asarray(sims), np.asarray(idx)
    assert sims.shape == idx.shape == (q.shape[0], k)
    assert idx.dtype == np.int32
    np.testing.assert_allclose(sims, ref_s, atol=tol, rtol=0)
    # The similarities of the returned indices, recomputed in float64, are the top-k values.
    got = np.take_along_axis(_unit(q.astype(np.float64)) @ _unit(x.astype(np.float64)).T, idx.astype(np.int64), 1)
    np.testing.assert_allclose(got, ref_s, atol=tol, rtol=0)
    assert all(len(set(row)) == k for row in idx.tolist())
    # Away from near-ties the indices are the reference's.
    assert np.mean(idx == ref_i) > 0.98
    assert np.all(np.diff(sims, axis=1) <= 1e-6)


# (Q, M, C, k, chunk_size, query_chunk): one tile, several chunks with a tail,
# query blocks with padding, the two-level block path and the plain path.
SHAPES = [
    (7, 50, 8, 1, None, None),
    (33, 1000, 16, 10, 128, 8),
    (64, 5000, 32, 10, None, None),
    (10, 3001, 24, 17, 1000, 4),
    (5, 12, 3, 12, 5, 2),
]


@pytest.mark.parametrize("q_n,m,c,k,chunk,qchunk", SHAPES)
def test_knn_matches_brute_force_float64(q_n, m, c, k, chunk, qchunk):
    rng = np.random.default_rng(q_n * 1000 + m)
    q = rng.standard_normal((q_n, c)).astype(np.float32) * rng.uniform(0.5, 3, (q_n, 1)).astype(np.float32)
    x = rng.standard_normal((m, c)).astype(np.float32) * rng.uniform(0.5, 3, (m, 1)).astype(np.float32)
    sims, idx = K.knn(jnp.asarray(q), jnp.asarray(x), k, chunk_size=chunk, query_chunk=qchunk)
    _check_topk(q, x, sims, idx, k)


def test_knn_matches_faiss():
    faiss = pytest.importorskip("faiss")
    rng = np.random.default_rng(1)
    q = _unit(rng.standard_normal((200, 64))).astype(np.float32)
    x = _unit(rng.standard_normal((20000, 64))).astype(np.float32)
    index = faiss.IndexFlatIP(64)
    index.add(x)
    d_ref, i_ref = index.search(q, 10)
    sims, idx = K.knn(jnp.asarray(q), jnp.asarray(x), 10)
    np.testing.assert_allclose(np.asarray(sims), d_ref, atol=1e-5)
    assert np.mean(np.asarray(idx) == i_ref) > 0.99


def test_knn_chunking_invariant_and_jit():
    rng = np.random.default_rng(2)
    q = jnp.asarray(rng.standard_normal((40, 16)), jnp.float32)
    x = jnp.asarray(rng.standard_normal((2000, 16)), jnp.float32)
    ref = K.knn(q, x, 8)
    for chunk, qchunk in [(1, 40), (333, 7), (2000, 1), (1999, 39)]:
        s, i = K.knn(q, x, 8, chunk_size=chunk, query_chunk=qchunk)
        np.testing.assert_allclose(np.asarray(s), np.asarray(ref[0]), atol=1e-6)
        np.testing.assert_array_equal(np.asarray(i), np.asarray(ref[1]))
    jitted = jax.jit(lambda a, b: K.knn(a, b, 8))
    s, i = jitted(q, x)
    np.testing.assert_array_equal(np.asarray(i), np.asarray(ref[1]))


def test_knn_traces_once():
    rng = np.random.default_rng(3)
    x = jnp.asarray(rng.standard_normal((300, 8)), jnp.float32)
    before = _search._knn_jit._cache_size()
    for seed in range(3):
        q = jnp.asarray(np.random.default_rng(seed).standard_normal((11, 8)), jnp.float32)
        K.knn(q, x, 4, chunk_size=100)
    assert _search._knn_jit._cache_size() == before + 1


@pytest.mark.parametrize("chunk,sub_chunk", [(3000, 0), (3000, 500), (1200, 300), (1000, 128)])
def test_knn_core_column_slices(chunk, sub_chunk):
    # The sliced GEMM path (CPU default) and the one-GEMM path give the same exact top-k.
    rng = np.random.default_rng(10)
    q = rng.standard_normal((21, 12)).astype(np.float32)
    x = rng.standard_normal((3000, 12)).astype(np.float32)
    run = jax.jit(
        lambda a, b: _search.knn_core(a, b, 7, chunk_size=chunk, query_chunk=8, sub_chunk=sub_chunk)
    )
    sims, idx = run(jnp.asarray(q), jnp.asarray(x))
    _check_topk(q, x, sims, idx, 7)


@pytest.mark.parametrize("select", _search.SELECT_METHODS)
def test_knn_core_each_top_k_selection_is_exact(select):
    rng = np.random.default_rng(12)
    q = rng.standard_normal((19, 12)).astype(np.float32)
    x = rng.standard_normal((2500, 12)).astype(np.float32)
    run = jax.jit(lambda a, b: _search.knn_core(a, b, 7, chunk_size=1000, query_chunk=8,
                                                select=select))
    sims, idx = run(jnp.asarray(q), jnp.asarray(x))
    _check_topk(q, x, sims, idx, 7)
    with pytest.raises(ValueError, match="select"):
        _search.tile_top_k(jnp.zeros((2, 50)), 3, select="sort")


def test_two_stage_scores_agree_across_top_k_selections():
    from ivadjax.knn._score import _two_stage_single

    # Sizes at which "blocks" takes the block maxima in both stages (2,000 image
    # similarities for 5 images; 320 candidate patches for 3 neighbours).
    rng = np.random.default_rng(13)
    bp = np.asarray(_search.l2_normalize(jnp.asarray(rng.standard_normal((2000, 64, 8)), jnp.float32)))
    bg = np.asarray(_search.l2_normalize(jnp.asarray(rng.standard_normal((2000, 6)), jnp.float32)))
    q = rng.standard_normal((64, 8)).astype(np.float32)
    g = rng.standard_normal(6).astype(np.float32)
    for width, kk in ((2000, 5), (320, 3)):
        bs = _search._block_size(width, kk)
        assert width // bs >= 2 * kk and width > 4 * kk * bs
    got = {sel: np.asarray(jax.jit(lambda *a, sel=sel: _two_stage_single(
        *a, k=3, top_images=5, select=sel))(bp, bg, q, g)) for sel in _search.SELECT_METHODS}
    # float64 reference: the 5 most similar images, then eq. 1 over their patches
    gs = bg.astype(np.float64) @ (g / np.linalg.norm(g))
    cand = bp[np.argsort(-gs)[:5]].reshape(-1, 8).astype(np.float64)
    s = (q / np.linalg.norm(q, axis=1, keepdims=True)) @ cand.T
    ref = 1.0 - np.mean(-np.sort(-s, axis=1)[:, :3], axis=1)
    for sel, v in got.items():
        np.testing.assert_allclose(v, ref, atol=1e-5, err_msg=sel)


def test_sliced_tile_with_ties_is_exact():
    rng = np.random.default_rng(11)
    keys = rng.integers(-3, 4, (4000, 4)).astype(np.float32)
    q = rng.integers(-3, 4, (9, 4)).astype(np.float32)
    plan = _search._sub_chunk_plan(4000, 10, 800)
    assert plan is not None
    v, c = jax.jit(lambda a, b: _search._tile_search_sliced(a, b, None, 0, 4000, 10, *plan))(
        jnp.asarray(q), jnp.asarray(keys)
    )
    s = q @ keys.T
    np.testing.assert_array_equal(np.asarray(v), -np.sort(-s, axis=1)[:, :10])
    np.testing.assert_array_equal(np.take_along_axis(s, np.asarray(c), 1), np.asarray(v))


def test_tile_top_k_with_ties_is_exact():
    # Small integer values: many ties, the block-max path must still return the top values.
    rng = np.random.default_rng(4)
    s = rng.integers(0, 20, (16, 5000)).astype(np.float32)
    v, c = jax.jit(lambda a: _search.tile_top_k(a, 10))(jnp.asarray(s))
    np.testing.assert_array_equal(np.asarray(v), -np.sort(-s, axis=1)[:, :10])
    np.testing.assert_array_equal(np.take_along_axis(s, np.asarray(c), 1), np.asarray(v))


def test_zero_and_duplicate_keys():
    x = jnp.asarray([[0.0, 0.0], [1.0, 0.0], [2.0, 0.0], [0.0, 1.0]])
    s, i = K.knn(jnp.asarray([[3.0, 0.0]]), x, 3)
    np.testing.assert_allclose(np.asarray(s)[0], [1.0, 1.0, 0.0], atol=1e-6)
    assert set(np.asarray(i)[0, :2].tolist()) == {1, 2}


@pytest.mark.parametrize(
    "q,x,k,match",
    [
        (np.ones((2, 3)), np.ones((5, 4)), 1, "channels"),
        (np.ones((2, 3)), np.ones((5, 3)), 6, "k must be"),
        (np.ones((2, 3)), np.ones((5, 3)), 0, "k must be"),
        (np.ones((2, 3)), np.ones((0, 3)), 1, "empty"),
        (np.ones((2, 3)), np.full((5, 3), np.nan), 1, "NaN"),
        (np.full((2, 3), np.inf), np.ones((5, 3)), 1, "NaN"),
        (np.ones(3), np.ones((5, 3)), 1, "2-D"),
    ],
)
def test_knn_bad_input(q, x, k, match):
    with pytest.raises(ValueError, match=match):
        K.knn(jnp.asarray(q, jnp.float32), jnp.asarray(x, jnp.float32), k)


def test_knn_without_the_finite_check():
    rng = np.random.default_rng(3)
    q = rng.normal(size=(7, 5)).astype(np.float32)
    x = rng.normal(size=(40, 5)).astype(np.float32)
    s, i = K.knn(q, x, 4, check_finite=False)
    ref_s, ref_i = _search.knn_numpy(q, x, 4)
    np.testing.assert_array_equal(np.asarray(i), ref_i)
    np.testing.assert_allclose(np.asarray(s), ref_s, atol=1e-6)
    # Unchecked, a NaN bank returns (unspecified values) instead of raising.
    s, i = K.knn(q, np.full_like(x, np.nan), 4, check_finite=False)
    assert s.shape == (7, 4) and i.shape == (7, 4)
    with pytest.raises(ValueError, match="NaN"):
        K.knn(q, np.full_like(x, np.nan), 4)
    with pytest.raises(ValueError, match="check_finite must be True or False"):
        K.knn(q, x, 4, check_finite="no")


# ----------------------------------------------------------------------------- bank / score


def _reference_scores(bank_p, bank_g, q, g, k, top_images, refine, grid, mode="two_stage", keys=None):
    """Slow float64 reference of eq. 1, one patch at a time."""
    bp = _unit(bank_p.astype(np.float64))
    bg = _unit(bank_g.astype(np.float64))
    maps, img_scores = [], []
    for b in range(q.shape[0]):
        if mode == "two_stage":
            gs = bg @ _unit(g[b].astype(np.float64))
            near = np.argsort(-gs, kind="stable")[:top_images]
            cand = bp[near].reshape(-1, bp.shape[-1])
        else:
            cand = _unit(keys.astype(np.float64)) if keys is not None else bp.reshape(-1, bp.shape[-1])
        s = np.empty(q.shape[1])
        for i in range(q.shape[1]):
            cos = cand @ _unit(q[b, i].astype(np.float64))
            s[i] = 1.0 - np.mean(np.sort(cos)[::-1][:k])
        m = s.reshape(grid)
        if refine > 1:
            m = cv2.blur(m, (refine, refine))
        maps.append(m)
        img_scores.append(m.max())
    return np.stack(maps), np.array(img_scores)


@pytest.fixture(scope="module")
def small_bank_data():
    rng = np.random.default_rng(5)
    n, h, w, c, g = 12, 5, 6, 16, 8
    base = rng.standard_normal((3, g))  # three "scenes", so that stage 1 has a structure to find
    scene = rng.integers(0, 3, n)
    bank_g = (base[scene] + 0.3 * rng.standard_normal((n, g))).astype(np.float32)
    bank_p = rng.standard_normal((n, h * w, c)).astype(np.float32)
    q_g = (base[[0, 1, 2, 1]] + 0.3 * rng.standard_normal((4, g))).astype(np.float32)
    q_p = rng.standard_normal((4, h * w, c)).astype(np.float32)
    return bank_p, bank_g, q_p, q_g, (h, w)


@pytest.mark.parametrize("k,top_images,refine", [(1, 1, 0), (5, 3, 3), (10, 4, 2)])
def test_two_stage_matches_slow_reference(small_bank_data, k, top_images, refine):
    bank_p, bank_g, q_p, q_g, grid = small_bank_data
    bank = K.build_bank(jnp.asarray(bank_p), jnp.asarray(bank_g))
    maps, scores = K.score(bank, jnp.asarray(q_p), jnp.asarray(q_g), k=k, top_images=top_images, refine=refine, grid=grid)
    ref_m, ref_s = _reference_scores(bank_p, bank_g, q_p, q_g, k, top_images, refine, grid)
    np.testing.assert_allclose(np.asarray(maps), ref_m, atol=2e-5)
    np.testing.assert_allclose(np.asarray(scores), ref_s, atol=2e-5)


def test_two_stage_small_batches_equal(small_bank_data):
    bank_p, bank_g, q_p, q_g, grid = small_bank_data
    bank = K.build_bank(jnp.asarray(bank_p.reshape(12, *grid, -1)), jnp.asarray(bank_g))
    assert bank.grid == grid
    m1, s1 = K.score(bank, q_p, q_g, k=5, top_images=3)
    m2, s2 = K.score(bank, q_p, q_g, k=5, top_images=3, batch_size=3)
    np.testing.assert_allclose(np.asarray(m1), np.asarray(m2), atol=1e-6)
    np.testing.assert_allclose(np.asarray(s1), np.asarray(s2), atol=1e-6)


def test_patchcore_mode_and_all_images_agree(small_bank_data):
    bank_p, bank_g, q_p, q_g, grid = small_bank_data
    bank = K.build_bank(bank_p, bank_g)
    m_pc, s_pc = K.score(bank, q_p, q_g, k=4, refine=3, grid=grid, mode="patchcore")
    ref_m, ref_s = _reference_scores(bank_p, bank_g, q_p, q_g, 4, 0, 3, grid, mode="patchcore")
    np.testing.assert_allclose(np.asarray(m_pc), ref_m, atol=2e-5)
    # Stage 1 keeping every image searches the whole bank: the same as PatchCore mode.
    m_all, s_all = K.score(bank, q_p, q_g, k=4, top_images=12, refine=3, grid=grid)
    np.testing.assert_allclose(np.asarray(m_all), np.asarray(m_pc), atol=1e-5)
    up, _ = K.score(bank, q_p, q_g, k=4, grid=grid, mode="patchcore", image_size=(20, 24))
    assert up.shape == (4, 20, 24)


def test_patchcore_with_coreset(small_bank_data):
    bank_p, bank_g, q_p, q_g, grid = small_bank_data
    bank = K.build_bank(bank_p, bank_g, coreset_ratio=0.25, key=jax.random.key(0))
    m = bank.coreset_index.shape[0]
    assert m == math.ceil(0.25 * 12 * 30)
    np.testing.assert_allclose(
        np.asarray(bank.coreset_patches), np.asarray(bank.patches).reshape(-1, 16)[np.asarray(bank.coreset_index)]
    )
    maps, _ = K.score(bank, q_p, q_g, k=3, refine=0, grid=grid, mode="patchcore")
    ref_m, _ = _reference_scores(bank_p, bank_g, q_p, q_g, 3, 0, 0, grid, mode="patchcore", keys=np.asarray(bank.coreset_patches))
    np.testing.assert_allclose(np.asarray(maps), ref_m, atol=2e-5)
    # A coreset only removes neighbours: each patch score can only grow.
    full, _ = K.score(K.build_bank(bank_p, bank_g), q_p, q_g, k=3, refine=0, grid=grid, mode="patchcore")
    assert np.all(np.asarray(maps) >= np.asarray(full) - 1e-6)


def test_stream_scorer_matches_batch_and_compiles_once(small_bank_data):
    bank_p, bank_g, q_p, q_g, grid = small_bank_data
    bank = K.build_bank(bank_p, bank_g)
    maps, scores = K.score(bank, q_p, q_g, k=5, top_images=3, grid=grid)
    scorer = K.make_stream_scorer(bank, k=5, top_images=3, grid=grid)
    for b in range(4):
        m, s = scorer(q_p[b], q_g[b])
        np.testing.assert_allclose(np.asarray(m), np.asarray(maps[b]), atol=1e-6)
        np.testing.assert_allclose(float(s), float(scores[b]), atol=1e-6)
    # Host arrays in float64 are converted inside the step: same result, same executable.
    m, _ = scorer(np.asarray(q_p[0], np.float64), np.asarray(q_g[0], np.float64))
    np.testing.assert_allclose(np.asarray(m), np.asarray(maps[0]), atol=1e-6)
    assert scorer.step._cache_size() == 1
    with pytest.raises(ValueError, match="patches"):
        scorer(q_p[0][:5], q_g[0])
    with pytest.raises(ValueError, match="global_feature"):
        scorer(q_p[0], q_g[0][:3])


def test_box_filter_matches_opencv():
    rng = np.random.default_rng(6)
    x = rng.random((2, 9, 11)).astype(np.float32)
    for size in (2, 3, 5):
        got = np.asarray(K.box_filter(jnp.asarray(x), size))
        for b in range(2):
            np.testing.assert_allclose(got[b], cv2.blur(x[b], (size, size)), atol=1e-6)
    np.testing.assert_array_equal(np.asarray(K.box_filter(jnp.asarray(x), 0)), x)


def test_score_bad_input(small_bank_data):
    bank_p, bank_g, q_p, q_g, grid = small_bank_data
    bank = K.build_bank(bank_p, bank_g)
    with pytest.raises(ValueError, match="channels"):
        K.score(bank, q_p[..., :8], q_g, grid=grid)
    with pytest.raises(ValueError, match="G="):
        K.score(bank, q_p, q_g[:, :4], grid=grid)
    with pytest.raises(ValueError, match="k must be"):
        K.score(bank, q_p, q_g, k=31, top_images=1, grid=grid)
    with pytest.raises(ValueError, match="k must be"):
        K.score(bank, q_p, q_g, k=12 * 30 + 1, grid=grid, mode="patchcore")
    with pytest.raises(ValueError, match="top_images"):
        K.score(bank, q_p, q_g, top_images=13, grid=grid)
    with pytest.raises(ValueError, match="grid"):
        K.score(bank, q_p, q_g, grid=(4, 4))
    with pytest.raises(ValueError, match="NaN"):
        K.score(bank, np.where(q_p > 2.5, np.nan, q_p), q_g, grid=grid)
    with pytest.raises(ValueError, match="mode"):
        K.score(bank, q_p, q_g, grid=grid, mode="hnsw")
    with pytest.raises(ValueError, match="empty"):
        K.build_bank(np.zeros((0, 30, 16), np.float32), np.zeros((0, 8), np.float32))
    with pytest.raises(ValueError, match="NaN"):
        K.build_bank(np.full((2, 30, 16), np.nan, np.float32), np.ones((2, 8), np.float32))
    with pytest.raises(ValueError, match="global_features"):
        K.build_bank(bank_p, bank_g[:5])
    with pytest.raises(ValueError, match="key"):
        K.build_bank(bank_p, bank_g, coreset_ratio=0.1)


# ----------------------------------------------------------------------------- coreset


def _greedy_reference(x, start, n):
    sel = [start]
    d = np.sum((x - x[start]) ** 2, axis=1)
    d[start] = -1
    for _ in range(n - 1):
        j = int(np.argmax(d))
        sel.append(j)
        d = np.minimum(d, np.sum((x - x[j]) ** 2, axis=1))
        d[sel] = -1
    return np.array(sel)


def test_coreset_properties():
    rng = np.random.default_rng(7)
    x = rng.standard_normal((600, 12)).astype(np.float32)
    key = jax.random.key(3)
    sel = np.asarray(K.greedy_coreset(jnp.asarray(x), 60, key=key, projection_dim=None))
    assert sel.shape == (60,) and len(set(sel.tolist())) == 60
    np.testing.assert_array_equal(sel, np.asarray(K.greedy_coreset(jnp.asarray(x), 60, key=key, projection_dim=None)))
    np.testing.assert_array_equal(sel, _greedy_reference(x.astype(np.float64), int(sel[0]), 60))
    d = np.sqrt(((x[:, None, :] - x[None, sel, :]) ** 2).sum(-1))  # [600, 60]
    radius = d.min(axis=1).max()
    pair = d[sel]
    np.fill_diagonal(pair, np.inf)
    # Greedy k-center: chosen points are pairwise farther apart than the final covering radius...
    assert pair.min() >= radius - 1e-4
    # ...and the cover is tighter than a random subset's of the same size.
    rand = rng.choice(600, 60, replace=False)
    rand_radius = np.sqrt(((x[:, None, :] - x[None, rand, :]) ** 2).sum(-1)).min(axis=1).max()
    assert radius < rand_radius


def test_coreset_projection_and_duplicates():
    rng = np.random.default_rng(8)
    x = rng.standard_normal((400, 256)).astype(np.float32)
    sel = np.asarray(K.greedy_coreset(jnp.asarray(x), 40, key=jax.random.key(0), projection_dim=32))
    assert len(set(sel.tolist())) == 40
    other = np.asarray(K.greedy_coreset(jnp.asarray(x), 40, key=jax.random.key(1), projection_dim=32))
    assert not np.array_equal(sel, other)
    # Only 3 distinct points but 5 requested: indices stay distinct.
    dup = jnp.asarray(np.repeat(np.eye(3, dtype=np.float32), 4, axis=0))
    sel = np.asarray(K.greedy_coreset(dup, 5, key=jax.random.key(0), projection_dim=None))
    assert len(set(sel.tolist())) == 5
    assert len({int(i) // 4 for i in sel[:3]}) == 3
    with pytest.raises(ValueError, match="num_select"):
        K.greedy_coreset(dup, 13, key=jax.random.key(0))


def test_knn_memory_is_bounded_for_a_1m_bank():
    # Compiled, not run: 16k queries against 1M keys would need 61 GB as one dense matrix.
    q = jax.ShapeDtypeStruct((16384, 384), jnp.float32)
    x = jax.ShapeDtypeStruct((1_000_000, 384), jnp.float32)
    qc, mc = K.default_chunks(16384, 1_000_000, 384, platform="cpu")
    compiled = _search._knn_jit.lower(q, x, k=10, chunk_size=mc, query_chunk=qc).compile()
    stats = compiled.memory_analysis()
    if stats is None:
        pytest.skip("no memory analysis on this backend")
    assert stats.temp_size_in_bytes < 1 * 2**30


@pytest.mark.slow
def test_knn_benchmark_shape_matches_faiss():
    faiss = pytest.importorskip("faiss")
    rng = np.random.default_rng(9)
    q = _unit(rng.standard_normal((1568, 384))).astype(np.float32)
    x = _unit(rng.standard_normal((39200, 384))).astype(np.float32)
    index = faiss.IndexFlatIP(384)
    index.add(x)
    d_ref, i_ref = index.search(q, 10)
    sims, idx = K.knn(jnp.asarray(q), jnp.asarray(x), 10)
    np.testing.assert_allclose(np.asarray(sims), d_ref, atol=1e-5)
    assert np.mean(np.asarray(idx) == i_ref) > 0.999


# ----------------------------------------------------------------------------- argument checks

_Q = np.random.default_rng(1).standard_normal((3, 8)).astype(np.float32)
_X = np.random.default_rng(2).standard_normal((6, 8)).astype(np.float32)
_BP = np.random.default_rng(3).standard_normal((4, 4, 8)).astype(np.float32)  # 4 images, 2x2 grid
_BG = np.random.default_rng(4).standard_normal((4, 5)).astype(np.float32)


@pytest.fixture(scope="module")
def tiny_bank():
    return K.build_bank(_BP, _BG)


@pytest.mark.parametrize("argname,call", [
    ("queries", lambda b: K.knn(_Q.astype(np.int32), _X, 1)),
    ("keys", lambda b: K.knn(_Q, _X[0], 1)),
    ("k", lambda b: K.knn(_Q, _X, 1.5)),
    ("k", lambda b: K.knn(_Q, _X, True)),
    ("chunk_size", lambda b: K.knn(_Q, _X, 1, chunk_size=0)),
    ("query_chunk", lambda b: K.knn(_Q, _X, 1, query_chunk=2.0)),
    ("patches", lambda b: K.build_bank(_BP.astype(np.int32), _BG)),
    ("global_features", lambda b: K.build_bank(_BP, _BG[0])),
    ("coreset_ratio", lambda b: K.build_bank(_BP, _BG, coreset_ratio=1.5, key=jax.random.key(0))),
    ("key", lambda b: K.build_bank(_BP, _BG, coreset_ratio=0.5, key=3)),
    ("projection_dim", lambda b: K.build_bank(_BP, _BG, projection_dim=0)),
    ("features", lambda b: K.greedy_coreset(jnp.asarray(_X[0]), 2, key=jax.random.key(0))),
    ("num_select", lambda b: K.greedy_coreset(jnp.asarray(_X), 2.0, key=jax.random.key(0))),
    ("key", lambda b: K.greedy_coreset(jnp.asarray(_X), 2, key=None)),
    ("dim_in", lambda b: K.random_projection(jax.random.key(0), 0, 4)),
    ("k", lambda b: K.score(b, _BP, _BG, k=2.5, top_images=2, grid=(2, 2))),
    ("top_images", lambda b: K.score(b, _BP, _BG, k=1, top_images=True, grid=(2, 2))),
    ("refine", lambda b: K.score(b, _BP, _BG, k=1, top_images=2, refine=-1, grid=(2, 2))),
    ("batch_size", lambda b: K.score(b, _BP, _BG, k=1, top_images=2, batch_size=0, grid=(2, 2))),
    ("mode", lambda b: K.score(b, _BP, _BG, k=1, top_images=2, mode="hnsw", grid=(2, 2))),
    ("patches", lambda b: K.score(b, _BP.astype(np.int32), _BG, k=1, top_images=2, grid=(2, 2))),
    ("global_features", lambda b: K.score(b, _BP, _BG[:, None], k=1, top_images=2, grid=(2, 2))),
])
def test_bad_arguments_name_the_argument(tiny_bank, argname, call):
    with pytest.raises(ValueError, match=rf"^{argname}(?!\w)"):
        call(tiny_bank)


def test_numpy_integers_are_accepted():
    s, i = K.knn(_Q, _X, np.int64(2), chunk_size=np.int32(4))
    ref_s, _ = _search.knn_numpy(_Q, _X, 2)
    np.testing.assert_allclose(np.asarray(s), ref_s, atol=2e-5)
    sel = K.greedy_coreset(jnp.asarray(_X), np.int64(3), key=jax.random.key(0))
    assert sel.shape == (3,) and len(set(np.asarray(sel).tolist())) == 3


def test_float16_features_of_ordinary_size_search_like_float32():
    # 768 values of about 10: the sum of squares (about 77k) overflows float16, which
    # made every finite row "NaN or inf" (and, traced, a zero vector).
    from ivadjax.knn import knn
    from ivadjax.knn._search import knn_numpy

    rng = np.random.default_rng(0)
    q = (rng.normal(size=(4, 768)) * 10).astype(np.float16)
    k = (rng.normal(size=(16, 768)) * 10).astype(np.float16)
    sims, idx = knn(q, k, 3)
    ref_s, ref_i = knn_numpy(q, k, 3)
    np.testing.assert_allclose(np.asarray(sims, np.float32), ref_s, atol=2e-3)
    assert (np.asarray(idx) == ref_i).mean() > 0.9  # float16 may swap near-ties
    with pytest.raises(ValueError, match="NaN or inf"):
        knn(np.where(np.arange(768) == 5, np.float16(np.inf), q), k, 3)


def test_huge_finite_features_keep_their_direction():
    # Rows of values near 1e20 are finite, but their squares overflow float32: summed
    # as they are, their norm is inf and they became zero vectors (similarity 0).
    from ivadjax.knn import knn
    from ivadjax.knn._search import knn_numpy, l2_normalize

    rng = np.random.default_rng(1)
    q = rng.normal(size=(5, 48)).astype(np.float32)
    x = rng.normal(size=(20, 48)).astype(np.float32)
    sims, idx = knn(q * 1e20, x * 3e19, 4)
    ref_s, ref_i = knn_numpy(q.astype(np.float64), x.astype(np.float64), 4)
    np.testing.assert_allclose(np.asarray(sims), ref_s, atol=1e-5)
    np.testing.assert_array_equal(np.asarray(idx), ref_i)
    unit = np.asarray(l2_normalize(jnp.asarray(x * 1e20)))
    np.testing.assert_allclose(np.linalg.norm(unit, axis=1), 1.0, rtol=1e-6)
