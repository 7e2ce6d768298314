"""Exact cosine k-NN and patch-bank scoring: ivadjax against faiss, numpy, a naive JAX search and PyTorch.

Run from the repository root:

    python benchmarks/knn.py                 # CPU table: faiss, the bare numpy GEMM, naive jnp
    python benchmarks/knn.py --gpu-sweep     # per-image latency for banks of 10k .. 1M patches
    python benchmarks/knn.py --torch-sweep   # exact search and two-stage scoring vs PyTorch,
                                             # banks of 10k .. 10M patches, on the default device
    python benchmarks/knn.py --breakdown     # where the two-stage time per image goes
    python benchmarks/knn.py --search-breakdown   # where the exact search's time goes
    python benchmarks/knn.py --memory --queries 16384 --bank 1000000
                                             # the compiled search's temporaries (not run)

Peers that are not importable (faiss on the GPU image, torch on a CPU machine) are
skipped with a printed note. ``--json PATH`` writes the rows of the torch sweep.

Every competitor runs in this one process on the same arrays; repeats are
interleaved (a, b, c, a, b, c, ...) so that load from other processes hits all of
them alike, and the table reports the best and the median time and the ratios
of the best times.
"""

from __future__ import annotations

import argparse
import functools
import os
import platform
import statistics
import sys
import time

import numpy as np

sys.path.insert(0, os.path.join(os.path.dirname(os.path.abspath(__file__)), ".."))

import jax  # noqa: E402
import jax.numpy as jnp  # noqa: E402

from ivadjax import knn as K  # noqa: E402
from ivadjax.knn._search import l2_normalize as _l2n  # noqa: E402

try:  # faiss is a benchmark peer only; the GPU image does not have it.
    import faiss  # noqa: E402
except ImportError:  # pragma: no cover
    faiss = None

try:  # PyTorch is a peer on the device machine only.
    import torch  # noqa: E402
except ImportError:  # pragma: no cover
    torch = None


def _unit(x):
    return x / np.linalg.norm(x, axis=-1, keepdims=True)


CPU_TIMES: dict = {}  # name -> [process CPU seconds, ...] of the last interleaved() run


def interleaved(fns: dict, repeats: int) -> dict:
    """{name: [wall seconds, ...]} timing each fn ``repeats`` times, interleaved, after one warm-up.

    The process CPU time of each call (all threads) goes to ``CPU_TIMES``: on a shared
    machine it is less sensitive than wall time to other processes' load.
    """
    for f in fns.values():
        f()
    times = {name: [] for name in fns}
    CPU_TIMES.clear()
    CPU_TIMES.update({name: [] for name in fns})
    for _ in range(repeats):
        for name, f in fns.items():
            c0, t0 = time.process_time(), time.perf_counter()
            f()
            times[name].append(time.perf_counter() - t0)
            CPU_TIMES[name].append(time.process_time() - c0)
    return times


def print_table(title: str, times: dict, unit_div: float = 1.0, unit: str = "ms", ref_names=("faiss", "naive")):
    print(f"\n{title}")
    best = {n: min(t) for n, t in times.items()}
    refs = [r for r in ref_names if r in best]
    head = f"{'method':34s} {'best ' + unit:>10s} {'median ' + unit:>10s}" + "".join(f" {'/ ' + r:>9s}" for r in refs)
    head += f" {'cpu ' + unit:>10s}"
    print(head)
    print("-" * len(head))
    for n, t in times.items():
        row = f"{n:34s} {best[n] * 1e3 / unit_div:10.2f} {statistics.median(t) * 1e3 / unit_div:10.2f}"
        row += "".join(f" {best[n] / best[r]:9.2f}" for r in refs)
        cpu = CPU_TIMES.get(n)
        row += f" {min(cpu) * 1e3 / unit_div:10.2f}" if cpu else ""
        print(row)
    print("(ratios are of the best wall times; cpu = least process CPU time of one call, all threads)")


def bench_search(m: int, q: int, c: int, k: int, repeats: int):
    rng = np.random.default_rng(0)
    bank = _unit(rng.standard_normal((m, c))).astype(np.float32)
    queries = _unit(rng.standard_normal((q, c))).astype(np.float32)
    bank_j, queries_j = jnp.asarray(bank), jnp.asarray(queries)

    # Full float32 products like ivadjax's search (the default would be TF32 on GPUs).
    naive = jax.jit(lambda a, b: jax.lax.top_k(
        jnp.dot(a, b.T, precision=jax.lax.Precision.HIGHEST), k))
    fns = {}
    if faiss is not None:
        index = faiss.IndexFlatIP(c)
        index.add(bank)
        fns["faiss IndexFlatIP"] = lambda: index.search(queries, k)
    else:
        print("note: faiss is not installed; the faiss column is skipped")
    # The floor: the similarity GEMM alone (OpenBLAS through numpy), no top-k at all.
    fns["numpy q @ bank.T (GEMM only)"] = lambda: queries @ bank.T
    fns["naive jnp (matmul + lax.top_k)"] = lambda: jax.block_until_ready(naive(queries_j, bank_j))
    fns["ivadjax.knn.knn"] = lambda: jax.block_until_ready(K.knn(queries_j, bank_j, k))

    # Exactness: ivadjax against faiss (or the naive search) on these arrays.
    sims, idx = K.knn(queries_j, bank_j, k)
    if faiss is not None:
        d_ref, i_ref = index.search(queries, k)
        peer = "faiss"
    else:
        d_ref, i_ref = (np.asarray(a) for a in naive(queries_j, bank_j))
        peer = "naive"
    agree = float(np.mean(np.asarray(idx) == i_ref))
    err = float(np.abs(np.asarray(sims) - d_ref).max())

    times = interleaved(fns, repeats)
    short = {n: n.split(" ")[0] if n.startswith(("faiss", "naive", "numpy")) else n for n in times}
    times = {short[n]: t for n, t in times.items()}
    cpu = {short[n]: t for n, t in CPU_TIMES.items()}
    CPU_TIMES.clear()
    CPU_TIMES.update(cpu)
    qc, mc = K.default_chunks(q, m, c)
    print_table(
        f"exact cosine k-NN: bank {m:,} x {c}, {q:,} queries, k={k}  "
        f"(ivadjax tile {qc} x {mc}; index agreement with {peer} {agree:.4f}, max |sim diff| {err:.1e})",
        times,
        ref_names=("faiss", "numpy", "naive"),
    )
    best = {n: min(t) for n, t in times.items()}
    if "numpy" in best:
        r = best["ivadjax.knn.knn"] / best["numpy"]
        print(f"ivadjax / bare numpy GEMM: {r:.2f}x (target <= 1.3x)"
              + (f"; ivadjax / faiss: {best['ivadjax.knn.knn'] / best['faiss']:.2f}x (target <= 1)"
                 if "faiss" in best else ""))


def bench_scoring(n_images: int, p: int, c: int, g: int, batch: int, k: int, top_images: int, repeats: int, key):
    """Cost per query image: two-stage (seed 001) against PatchCore over the whole bank / a coreset."""
    rng = np.random.default_rng(1)
    grid = (int(np.sqrt(p)), int(np.sqrt(p)))
    bank_p = rng.standard_normal((n_images, p, c)).astype(np.float32)
    bank_g = rng.standard_normal((n_images, g)).astype(np.float32)
    q_p = jnp.asarray(rng.standard_normal((batch, p, c)), jnp.float32)
    q_g = jnp.asarray(rng.standard_normal((batch, g)), jnp.float32)
    t0 = time.perf_counter()
    bank = K.build_bank(bank_p, bank_g, coreset_ratio=0.1, key=key)
    jax.block_until_ready(bank.coreset_patches)
    t_core = time.perf_counter() - t0
    full = K.Bank(bank.patches, bank.global_features, grid=bank.grid)

    def run(b, **kw):
        return lambda: jax.block_until_ready(K.score(b, q_p, q_g, k=k, grid=grid, **kw))

    fns = {
        f"two-stage (top_images={top_images})": run(full, top_images=top_images),
        "PatchCore, whole bank": run(full, mode="patchcore"),
        "PatchCore, 10% coreset": run(bank, mode="patchcore"),
    }
    times = interleaved(fns, repeats)
    print_table(
        f"scoring cost per image: bank {n_images} images x {p} patches x {c} ({n_images * p:,} patches), "
        f"batch {batch}, k={k}  (10% coreset built in {t_core:.1f} s)",
        times,
        unit_div=batch,
        unit="ms/img",
        ref_names=(f"two-stage (top_images={top_images})",),
    )


def gpu_sweep(c: int, g: int, p: int, k: int, top_images: int, repeats: int, sizes):
    """Latency of one frame (stream scorer, jit once) for growing banks."""
    print(f"\nper-image latency, one frame at a time ({jax.devices()[0].device_kind}); P={p}, C={c}, k={k}")
    head = (
        f"{'bank patches':>12s} {'images':>7s} {'two-stage ms':>13s} {'PatchCore ms':>13s} {'knn 1 img ms':>13s}"
        f" {'two-stage B=32 ms/img':>22s}"
    )
    print(head)
    print("-" * len(head))
    rng = np.random.default_rng(2)
    for m in sizes:
        n = max(top_images, m // p)
        bank = K.build_bank(
            jnp.asarray(rng.standard_normal((n, p, c), dtype=np.float32)),
            jnp.asarray(rng.standard_normal((n, g), dtype=np.float32)),
        )
        q = jnp.asarray(rng.standard_normal((p, c), dtype=np.float32))
        qg = jnp.asarray(rng.standard_normal((g,), dtype=np.float32))
        qb = jnp.asarray(rng.standard_normal((32, p, c), dtype=np.float32))
        qbg = jnp.asarray(rng.standard_normal((32, g), dtype=np.float32))
        two = K.make_stream_scorer(bank, k=k, top_images=top_images)
        pc = K.make_stream_scorer(bank, k=k, mode="patchcore")
        keys = bank.patches.reshape(-1, c)
        fns = {
            "two": lambda: jax.block_until_ready(two(q, qg)),
            "pc": lambda: jax.block_until_ready(pc(q, qg)),
            "knn": lambda: jax.block_until_ready(K.knn(q, keys, k)),
            "batch": lambda: jax.block_until_ready(K.score(bank, qb, qbg, k=k, top_images=top_images)),
        }
        t = interleaved(fns, repeats)
        print(
            f"{n * p:12,d} {n:7d} {min(t['two']) * 1e3:13.3f} {min(t['pc']) * 1e3:13.3f} {min(t['knn']) * 1e3:13.3f}"
            f" {min(t['batch']) * 1e3 / 32:22.3f}",
            flush=True,
        )
        del bank, keys, two, pc


def _torch_device():
    return torch.device("cuda" if torch.cuda.is_available() else "cpu")


def _torch_sync(dev):
    if dev.type == "cuda":
        torch.cuda.synchronize()


def torch_knn(q, keys, k: int, chunk: int, normalize: bool = False):
    """PyTorch peer: exact cosine top-k with the bank in chunks and a running top-k merge.

    ``q`` ``[Q, C]`` and ``keys`` ``[M, C]``; one ``[Q, chunk]`` tile at a time, so no size
    runs out of memory (a dense ``[Q, M]`` would need ``4 Q M`` bytes). With ``normalize``
    the inputs may have any norm and the work is that of ``ivadjax.knn.knn``: the queries
    are normalised, and each tile's columns are scaled by the inverse key norms (taken
    once over the bank), the keys themselves left as they are; without it both are taken
    as unit-norm already (the work of ``knn_core(..., normalized=True)``).
    """
    inv = None
    if normalize:
        q = torch.nn.functional.normalize(q, dim=1)
        inv = 1.0 / keys.norm(dim=1).clamp_min(1e-12)  # [M]
    best_v = best_i = None
    for start in range(0, keys.shape[0], chunk):
        s = q @ keys[start:start + chunk].T  # [Q, chunk]
        if inv is not None:
            s = s * inv[start:start + chunk][None, :]
        v, i = torch.topk(s, min(k, s.shape[1]), dim=1)
        i = i + start
        if best_v is None:
            best_v, best_i = v, i
        else:
            v = torch.cat([best_v, v], 1)
            i = torch.cat([best_i, i], 1)
            best_v, p = torch.topk(v, k, dim=1)
            best_i = torch.gather(i, 1, p)
    return best_v, best_i


def torch_two_stage(bank_p, bank_g, q, g, k: int, top_images: int, refine: int, grid):
    """PyTorch peer of the two-stage score of one image (same math as ``ivadjax.knn.score``).

    ``bank_p`` ``[N, P, C]`` and ``bank_g`` ``[N, G]`` unit-norm, ``q`` ``[P, C]``, ``g`` ``[G]``.
    Returns ``(map [h, w], image score)``.
    """
    tnf = torch.nn.functional
    gs = bank_g @ tnf.normalize(g, dim=0)  # [N]
    img = torch.topk(gs, top_images).indices  # [T]
    cand = bank_p[img].reshape(-1, bank_p.shape[-1])  # [T * P, C]
    s = tnf.normalize(q, dim=1) @ cand.T  # [P, T * P]
    sims = torch.topk(s, k, dim=1).values
    m = (1.0 - sims.mean(dim=1)).reshape(1, 1, *grid)
    if refine > 1:
        before = refine // 2  # OpenCV's anchor, as ivadjax's box filter
        after = refine - 1 - before
        m = tnf.avg_pool2d(tnf.pad(m, (before, after, before, after), mode="reflect"), refine, stride=1)
    m = m[0, 0]
    return m, m.max()


#: Seconds of timed calls per cell at least (``--min-time``): a few calls of a
#: sub-millisecond function span too short a time to be typical of the card.
MIN_TIME = 0.25


def _time_calls(fn, sync, repeats: int) -> float:
    """Best of at least ``repeats`` synchronised calls spanning at least ``MIN_TIME``
    seconds, after one warm-up (which compiles)."""
    sync(fn())
    best, n, start = float("inf"), 0, time.perf_counter()
    while n < repeats or time.perf_counter() - start < MIN_TIME:
        t0 = time.perf_counter()
        sync(fn())
        best = min(best, time.perf_counter() - t0)
        n += 1
    return best


def torch_sweep(c: int, p: int, k: int, top_images: int, queries: int, repeats: int, sizes, json_path=None,
                selects=()):
    """Exact search and two-stage scoring per image against PyTorch, banks of ``sizes`` patches.

    Both sides read the same device arrays (shared through DLPack where it works).
    TF32 is off on both sides: the search is exact in float32. ``selects`` names
    top-k selections (``SELECT_METHODS`` of ``ivadjax/knn/_search.py``) to time
    besides the default one, each on a line of its own under its bank size.
    """
    from ivadjax.knn._score import _finish, _two_stage_single
    from ivadjax.knn._search import _knn_jit, default_select, knn_core

    dev_name = jax.devices()[0].device_kind
    if torch is None:
        print("note: torch is not installed; the torch sweep runs ivadjax alone")
        tdev = None
    else:
        tdev = _torch_device()
        torch.backends.cuda.matmul.allow_tf32 = False
        print(f"torch {torch.__version__} on "
              f"{torch.cuda.get_device_name(tdev) if tdev.type == 'cuda' else 'cpu'}")
    print(f"\nexact cosine k-NN, {queries} queries x C={c}, k={k}; two-stage per image: P={p} patches, "
          f"top_images={top_images}, refine=3 (jax device: {dev_name}; default top-k selection "
          f"{default_select()!r})")
    head = (f"{'bank patches':>12s} {'ivadjax ms':>11s} {'torch ms':>9s} {'ivadjax/torch':>14s} {'agree':>6s}"
            f" | {'2-stage ivadjax ms':>19s} {'2-stage torch ms':>17s} {'ratio':>6s} {'map diff':>9s}")
    print(head)
    print("-" * len(head))
    rows = []

    def to_torch(a):
        try:
            return torch.from_dlpack(a)
        except Exception:  # no DLPack path between these versions: one copy through the host
            return torch.from_numpy(np.asarray(a)).to(tdev)

    key = jax.random.key(3)
    for m in sizes:
        n = max(top_images, m // p)
        m = n * p
        k1, k2, k3, k4 = jax.random.split(jax.random.fold_in(key, m), 4)
        # Drawn on the device in blocks of images (a 10M-patch bank is 15 GB of float32).
        bank_p = jax.block_until_ready(jax.jit(lambda kk: jax.lax.map(
            lambda i: _l2n(jax.random.normal(jax.random.fold_in(kk, i), (p, c), jnp.float32)),
            jnp.arange(n), batch_size=1024))(k1))  # [N, P, C]
        bank_g = _l2n(jax.random.normal(k2, (n, c), jnp.float32))
        keys = bank_p.reshape(m, c)
        q = _l2n(jax.random.normal(k3, (queries, c), jnp.float32))
        qi = jax.random.normal(k4, (p, c), jnp.float32)
        qg = bank_g[0] + 0.1
        row = {"bank": m, "images": n, "queries": queries}
        row["ivadjax_knn_s"] = _time_calls(lambda: K.knn(q, keys, k), jax.block_until_ready, repeats)
        row["ivadjax_knn_nocheck_s"] = _time_calls(lambda: K.knn(q, keys, k, check_finite=False),
                                                   jax.block_until_ready, repeats)
        bank = K.Bank(bank_p, bank_g, grid=(int(np.sqrt(p)), int(np.sqrt(p))))
        scorer = K.make_stream_scorer(bank, k=k, top_images=top_images)
        row["ivadjax_two_stage_s"] = _time_calls(lambda: scorer(qi, qg), jax.block_until_ready, repeats)
        qc, mc = K.default_chunks(queries, m, c)
        core = jax.jit(lambda a, b: knn_core(a, b, k, chunk_size=mc, query_chunk=qc, normalized=True))
        row["ivadjax_core_unit_s"] = _time_calls(lambda: core(q, keys), jax.block_until_ready, repeats)
        for sel in selects:
            search = functools.partial(_knn_jit, k=k, chunk_size=mc, query_chunk=qc, select=sel)
            step = jax.jit(lambda bp, bg, a, b, sel=sel: _finish(_two_stage_single(
                bp, bg, a, b, k=k, top_images=top_images, select=sel)[None], bank.grid, 3, None))
            row[f"select_{sel}_knn_s"] = _time_calls(lambda: search(q, keys), jax.block_until_ready,
                                                     repeats)
            row[f"select_{sel}_two_stage_s"] = _time_calls(lambda: step(bank_p, bank_g, qi, qg),
                                                           jax.block_until_ready, repeats)
        line = f"{m:12,d} {row['ivadjax_knn_s'] * 1e3:11.2f}"
        if tdev is not None:
            tq, tkeys = to_torch(q), to_torch(keys)
            tbp, tbg, tqi, tqg = to_torch(bank_p), to_torch(bank_g), to_torch(qi), to_torch(qg)
            chunk = max(1, min(m, 256 * 2**20 // queries))  # 1 GB tiles, as ivadjax's default
            sync = lambda _out: _torch_sync(tdev)  # noqa: E731
            with torch.inference_mode():
                # The public call normalises; so does this peer (same work).
                row["torch_knn_s"] = _time_calls(lambda: torch_knn(tq, tkeys, k, chunk, normalize=True),
                                                 sync, repeats)
                row["torch_knn_unit_s"] = _time_calls(lambda: torch_knn(tq, tkeys, k, chunk), sync, repeats)
                _, ti = torch_knn(tq, tkeys, k, chunk, normalize=True)
                row["torch_two_stage_s"] = _time_calls(
                    lambda: torch_two_stage(tbp, tbg, tqi, tqg, k, top_images, 3, bank.grid), sync, repeats)
                tmap, _ = torch_two_stage(tbp, tbg, tqi, tqg, k, top_images, 3, bank.grid)
            jmap, _ = scorer(qi, qg)
            row["two_stage_max_map_diff"] = float(np.abs(np.asarray(jmap) - tmap.cpu().numpy()).max())
            _, ji = K.knn(q, keys, k)
            row["index_agreement"] = float(np.mean(np.asarray(ji) == ti.cpu().numpy()))
            row["knn_ratio"] = row["ivadjax_knn_s"] / row["torch_knn_s"]
            row["two_stage_ratio"] = row["ivadjax_two_stage_s"] / row["torch_two_stage_s"]
            line += (f" {row['torch_knn_s'] * 1e3:9.2f} {row['knn_ratio']:13.2f}x {row['index_agreement']:6.3f}"
                     f" | {row['ivadjax_two_stage_s'] * 1e3:19.3f} {row['torch_two_stage_s'] * 1e3:17.3f}"
                     f" {row['two_stage_ratio']:5.2f}x {row['two_stage_max_map_diff']:9.1e}")
            del tq, tkeys, tbp, tbg, tqi, tqg
        else:
            line += f" {'-':>9s} {'-':>14s} {'-':>6s} | {row['ivadjax_two_stage_s'] * 1e3:19.3f}"
        print(line, flush=True)
        tk = row.get("torch_knn_s")
        print(f"{'no check':>12s} {row['ivadjax_knn_nocheck_s'] * 1e3:11.2f}"
              + (f" {'':9s} {row['ivadjax_knn_nocheck_s'] / tk:13.2f}x" if tk else ""), flush=True)
        tu = row.get("torch_knn_unit_s")
        print(f"{'unit-norm':>12s} {row['ivadjax_core_unit_s'] * 1e3:11.2f}"
              + (f" {tu * 1e3:9.2f} {row['ivadjax_core_unit_s'] / tu:13.2f}x" if tu else ""), flush=True)
        for sel in selects:
            tk, tt = row.get("torch_knn_s"), row.get("torch_two_stage_s")
            print(f"{'select=' + sel:>12s} {row[f'select_{sel}_knn_s'] * 1e3:11.2f}"
                  + (f" {'':9s} {row[f'select_{sel}_knn_s'] / tk:13.2f}x {'':6s}" if tk else "")
                  + f" | {row[f'select_{sel}_two_stage_s'] * 1e3:19.3f}"
                  + (f" {'':17s} {row[f'select_{sel}_two_stage_s'] / tt:5.2f}x" if tt else ""),
                  flush=True)
        rows.append(row)
        del bank_p, bank_g, keys, bank, scorer
    print("(times: best of the repeats; ratio = ivadjax time / torch time, below 1 ivadjax is faster; "
          "agree = fraction of equal neighbour indices; first line: knn() against a peer that "
          "normalises as it does; no check: knn(..., check_finite=False); unit-norm: "
          "knn_core(normalized=True) against the peer on unit-norm inputs; select=: the compiled "
          "search with that top-k selection, against the normalising peer)")
    if json_path:
        import json

        with open(json_path, "w") as f:
            json.dump({"device": dev_name, "torch": None if torch is None else torch.__version__,
                       "rows": rows}, f, indent=1)
        print(f"wrote {json_path}")


def two_stage_breakdown(c: int, p: int, k: int, top_images: int, repeats: int, images):
    """Milliseconds of each part of the two-stage score of one image, banks of ``images``.

    Each part is its own compiled function (the library's own stages, so a change to
    them shows here), and each includes one dispatch from the host; the empty
    compiled call is that floor.
    """
    from jax import lax

    from ivadjax.knn._score import (_candidate_similarities, _nearest_images, _two_stage_single,
                                    box_filter)
    from ivadjax.knn._search import tile_top_k

    side = int(np.sqrt(p))
    print(f"\ntwo-stage score of one image, parts timed alone (best of {repeats}; P={p}, C={c}, "
          f"k={k}, top_images={top_images}; {jax.devices()[0].device_kind})")
    names = ("stream scorer call", "its compiled step", "two-stage patch scores",
             "stage 1 (global similarity + top-k)", "stage 1 + gather + similarity GEMM",
             "patch top-k, block maxima (tile_top_k)", "patch top-k, lax.top_k",
             "box filter", "empty compiled call",
             "two-stage patch scores, select='plain'", "stage 1, select='plain'",
             "torch: two-stage map (torch_two_stage)")
    print(f"{'part':<40s}" + "".join(f"{f'{n:,} images':>16s}" for n in images))
    cols = []
    for n in images:
        kk = jax.random.split(jax.random.fold_in(jax.random.key(0), n), 4)
        bp = _l2n(jax.random.normal(kk[0], (n, p, c), jnp.float32))
        bg = _l2n(jax.random.normal(kk[1], (n, c), jnp.float32))
        q = jax.random.normal(kk[2], (p, c), jnp.float32)
        g = bg[0] + 0.1
        s = jax.random.normal(kk[3], (p, top_images * p), jnp.float32)
        m = s[:1, :p].reshape(1, side, side)
        bank = K.Bank(bp, bg, grid=(side, side))
        scorer = K.make_stream_scorer(bank, k=k, top_images=top_images)
        scores = jax.jit(lambda bp, bg, q, g: _two_stage_single(bp, bg, q, g, k=k, top_images=top_images))
        stage1 = jax.jit(lambda bg, g: _nearest_images(bg, g, top_images))
        gathered = jax.jit(lambda bp, bg, q, g: _candidate_similarities(bp, _nearest_images(bg, g, top_images), q))
        blocks = jax.jit(lambda s: tile_top_k(s, k))
        plain = jax.jit(lambda s: lax.top_k(s, k))
        box = jax.jit(lambda m: box_filter(m, 3))
        empty = jax.jit(lambda x: x + 1)
        stage1_plain = jax.jit(lambda bg, g: _nearest_images(bg, g, top_images, "plain"))
        scores_plain = jax.jit(lambda bp, bg, q, g: _two_stage_single(bp, bg, q, g, k=k, top_images=top_images,
                                                                      select="plain"))
        sync = jax.block_until_ready
        calls = (lambda: scorer(q, g), lambda: scorer.step(bank, q, g), lambda: scores(bp, bg, q, g),
                 lambda: stage1(bg, g), lambda: gathered(bp, bg, q, g), lambda: blocks(s),
                 lambda: plain(s), lambda: box(m), lambda: empty(g),
                 lambda: scores_plain(bp, bg, q, g), lambda: stage1_plain(bg, g))
        col = [_time_calls(f, sync, repeats) * 1e3 for f in calls]
        if torch is not None:
            tdev = _torch_device()
            with torch.inference_mode():
                tbp, tbg, tq, tg = (torch.from_dlpack(a) for a in (bp, bg, q, g))
                col.append(_time_calls(lambda: torch_two_stage(tbp, tbg, tq, tg, k, top_images, 3,
                                                               (side, side)),
                                       lambda _o: _torch_sync(tdev), repeats) * 1e3)
        else:
            col.append(float("nan"))
        cols.append(col)
    for i, name in enumerate(names):
        print(f"{name:<40s}" + "".join(f"{col[i]:16.3f}" for col in cols))


def search_breakdown(c: int, k: int, queries: int, repeats: int, sizes) -> None:
    """Milliseconds of each part of the exact search of ``queries`` rows, banks of ``sizes``.

    Each part is its own compiled function on arrays already on the device, best of
    ``repeats`` synchronised calls; the same parts in PyTorch where it is importable.
    """
    from jax import lax

    from ivadjax.knn import _search

    if torch is not None:
        tdev = _torch_device()
        torch.backends.cuda.matmul.allow_tf32 = False
        tsync = lambda _out: _torch_sync(tdev)  # noqa: E731
    print(f"\nexact search, parts timed alone ({queries} queries x C={c}, k={k}; "
          f"{jax.devices()[0].device_kind}; best of {repeats}, ms)")
    gemm = jax.jit(lambda a, b: lax.dot_general(a, b, (((1,), (1,)), ((), ())),
                                                precision=_search.EXACT))
    gemm_topk = jax.jit(lambda a, b: lax.top_k(lax.dot_general(
        a, b, (((1,), (1,)), ((), ())), precision=_search.EXACT), k))
    plain = jax.jit(lambda s: lax.top_k(s, k))
    blocks = jax.jit(lambda s: _search.tile_top_k(s, k))
    empty = jax.jit(lambda x: x + 1)

    def one_size(m: int) -> dict:
        kk = jax.random.split(jax.random.fold_in(jax.random.key(5), m), 2)
        keys = _l2n(jax.random.normal(kk[0], (m, c), jnp.float32))
        q = _l2n(jax.random.normal(kk[1], (queries, c), jnp.float32))
        qc, mc = K.default_chunks(queries, m, c)
        core = jax.jit(lambda a, b, norm: _search.knn_core(a, b, k, chunk_size=mc, query_chunk=qc,
                                                           normalized=norm), static_argnums=2)
        s = jax.block_until_ready(gemm(q, keys))
        sync = jax.block_until_ready
        parts = {
            "public knn (checks, finite flag)": lambda: K.knn(q, keys, k),
            "public knn, check_finite=False": lambda: K.knn(q, keys, k, check_finite=False),
            "finite flag to the host, alone": lambda: bool(_search._finite_flag(q, keys)),
            "compiled search (_knn_jit)": lambda: _search._knn_jit(q, keys, k=k, chunk_size=mc,
                                                                   query_chunk=qc),
            "knn_core, normalising": lambda: core(q, keys, False),
            "knn_core, inputs unit-norm": lambda: core(q, keys, True),
            "similarity GEMM alone": lambda: gemm(q, keys),
            "GEMM + lax.top_k (one program)": lambda: gemm_topk(q, keys),
            "tile_top_k of the similarities": lambda: blocks(s),
            "lax.top_k of the similarities": lambda: plain(s),
            "empty compiled call": lambda: empty(q),
        }
        col = {n: _time_calls(f, sync, repeats) * 1e3 for n, f in parts.items()}
        for preset in ("TF32_TF32_F32_X3", "BF16_BF16_F32_X6"):
            # Near-float32 products on tensor cores, where the backend has them.
            alg = getattr(lax.DotAlgorithmPreset, preset, None)
            try:
                f = jax.jit(lambda a, b, alg=alg: lax.dot_general(
                    a, b, (((1,), (1,)), ((), ())), precision=alg))
                err = float(jnp.max(jnp.abs(f(q, keys) - s)))
                col[f"GEMM {preset} (max |diff| {err:.0e})"] = _time_calls(
                    lambda: f(q, keys), sync, repeats) * 1e3
            except Exception as e:  # noqa: BLE001 - not supported on this backend
                print(f"note: {preset} not available here ({type(e).__name__})")
        if torch is not None:
            with torch.inference_mode():
                tq, tk = torch.from_dlpack(q), torch.from_dlpack(keys)
                ts = tq @ tk.T
                chunk = max(1, min(m, 256 * 2**20 // queries))
                col["torch: GEMM alone"] = _time_calls(lambda: tq @ tk.T, tsync, repeats) * 1e3
                col["torch: topk of the similarities"] = _time_calls(
                    lambda: torch.topk(ts, k, dim=1), tsync, repeats) * 1e3
                col["torch: the search (torch_knn)"] = _time_calls(
                    lambda: torch_knn(tq, tk, k, chunk), tsync, repeats) * 1e3
                col["torch: the search, normalising"] = _time_calls(
                    lambda: torch_knn(tq, tk, k, chunk, normalize=True), tsync, repeats) * 1e3
        return col

    rows = {m: one_size(m) for m in sizes}  # each size's arrays are freed on return
    names = list(dict.fromkeys(n.split(" (max")[0] for col in rows.values() for n in col))
    rows = {m: {n.split(" (max")[0]: v for n, v in col.items()} for m, col in rows.items()}
    print(f"{'part':<40s}" + "".join(f"{f'{m:,} keys':>16s}" for m in rows))
    for n in names:
        print(f"{n:<40s}" + "".join(f"{rows[m].get(n, float('nan')):16.3f}" for m in rows))


def compiled_memory(queries: int, bank: int, dim: int, k: int) -> None:
    """Temporaries of the exact search's compiled program (lowered, never run), against
    the size of the dense ``[Q, M]`` similarity matrix it never builds."""
    from ivadjax.knn import _search

    q = jax.ShapeDtypeStruct((queries, dim), jnp.float32)
    x = jax.ShapeDtypeStruct((bank, dim), jnp.float32)
    qc, mc = K.default_chunks(queries, bank, dim, platform=jax.default_backend())
    stats = _search._knn_jit.lower(q, x, k=k, chunk_size=mc, query_chunk=qc).compile().memory_analysis()
    if stats is None:
        print("no memory analysis on this backend")
        return
    print(f"exact search {queries:,} x {bank:,} (C={dim}, k={k}, query_chunk {qc}, chunk_size {mc}): "
          f"temporaries {stats.temp_size_in_bytes / 1e6:,.0f} MB; the dense matrix would be "
          f"{4 * queries * bank / 1e9:,.1f} GB")


def main(argv=None):
    global MIN_TIME
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--bank", type=int, default=39_200, help="bank rows for the search table")
    ap.add_argument("--queries", type=int, default=1_568)
    ap.add_argument("--dim", type=int, default=384)
    ap.add_argument("--k", type=int, default=10)
    ap.add_argument("--repeats", type=int, default=7)
    ap.add_argument("--min-time", type=float, default=MIN_TIME,
                    help="seconds of timed calls per cell at least (best of them is reported)")
    ap.add_argument("--threads", type=int, default=None, help="faiss OpenMP threads (default: all cores)")
    ap.add_argument("--skip-search", action="store_true")
    ap.add_argument("--skip-scoring", action="store_true")
    ap.add_argument("--score-images", type=int, default=200, help="bank images for the scoring table")
    ap.add_argument("--score-batch", type=int, default=8)
    ap.add_argument("--top-images", type=int, default=10)
    ap.add_argument("--gpu-sweep", action="store_true", help="per-image latency for banks of 10k .. 1M patches")
    ap.add_argument(
        "--sweep-sizes", type=str, default="10000,30000,100000,300000,1000000", help="bank sizes for --gpu-sweep"
    )
    ap.add_argument("--torch-sweep", action="store_true",
                    help="exact search and two-stage scoring against PyTorch on the default device")
    ap.add_argument("--torch-sizes", type=str, default="10000,100000,1000000,10000000",
                    help="bank sizes (patches) for --torch-sweep")
    ap.add_argument("--torch-queries", type=int, default=1568, help="queries of the --torch-sweep search")
    ap.add_argument("--json", default=None, help="write the --torch-sweep rows to this JSON file")
    ap.add_argument("--selects", type=str, default="",
                    help="top-k selections to time besides the default in --torch-sweep (blocks,plain)")
    ap.add_argument("--breakdown", action="store_true",
                    help="time the parts of the two-stage score of one image")
    ap.add_argument("--breakdown-images", type=str, default="1000,20000",
                    help="bank images for --breakdown")
    ap.add_argument("--search-breakdown", action="store_true",
                    help="time the parts of the exact search of --torch-queries rows, banks of --search-sizes")
    ap.add_argument("--search-sizes", type=str, default="10000,100000,1000000",
                    help="bank sizes for --search-breakdown")
    ap.add_argument("--memory", action="store_true",
                    help="print the compiled exact search's temporaries for --queries x --bank")
    args = ap.parse_args(argv)
    MIN_TIME = args.min_time

    cores = os.cpu_count()
    if faiss is not None:
        faiss.omp_set_num_threads(args.threads or cores)
    print(
        f"jax {jax.__version__} on {jax.default_backend()} ({jax.devices()[0].device_kind}), "
        f"python {platform.python_version()}, {cores} cores, "
        f"faiss {faiss.__version__ + f' ({faiss.omp_get_max_threads()} threads)' if faiss is not None else 'not installed'}"
    )
    if args.memory:
        compiled_memory(args.queries, args.bank, args.dim, args.k)
        return
    if args.search_breakdown:
        sizes = [int(v) for v in args.search_sizes.split(",")]
        search_breakdown(args.dim, args.k, args.torch_queries, max(args.repeats, 20), sizes)
        return
    if args.breakdown:
        images = [int(s) for s in args.breakdown_images.split(",")]
        two_stage_breakdown(args.dim, 196, args.k, args.top_images, max(args.repeats, 20), images)
        return
    if args.torch_sweep:
        sizes = [int(s) for s in args.torch_sizes.split(",")]
        selects = [v for v in args.selects.split(",") if v]
        torch_sweep(args.dim, 196, args.k, args.top_images, args.torch_queries, args.repeats, sizes, args.json,
                    selects)
        return
    if args.gpu_sweep:
        sizes = [int(s) for s in args.sweep_sizes.split(",")]
        gpu_sweep(args.dim, args.dim, 196, args.k, args.top_images, args.repeats, sizes)
        bench_search(args.bank, args.queries, args.dim, args.k, args.repeats)
        return
    if not args.skip_search:
        bench_search(args.bank, args.queries, args.dim, args.k, args.repeats)
    if not args.skip_scoring:
        bench_scoring(
            args.score_images, 196, args.dim, args.dim, args.score_batch, args.k, args.top_images,
            max(3, args.repeats // 2), jax.random.key(0),
        )


if __name__ == "__main__":
    main()
