"""``rollout``: thousands of labelled episodes from one key.

Pipeline (each step a pure function of arrays, vmapped over jobs at the edge):

1. the anomaly kind of every episode is fixed by ``anomalies`` and the key;
2. per episode, randomisation, skill durations and anomaly parameters are drawn from
   ``fold_in(key, episode index)`` (so an episode does not depend on the batch size,
   up to float32 rounding where the compiled chunk shape changes); the anomaly's
   onset moves onto the episode's own timeline (``_timing``);
3. jobs = the episodes plus one nominal twin per anomalous episode (right after it,
   always in the same chunk, i.e. the same simulator call);
4. a planner integrates the skills' DMPs (seed 002, eqs. 6-8) into open-loop actuator
   targets and injects the anomaly (``Plan``);
5. a physics backend (MJX or native MuJoCo) simulates the plans in fixed-size chunks;
6. features, ground-truth channels, twin labels (see ``_labels``), sensor noise, and
   optionally camera frames rendered by MuJoCo.
"""

from __future__ import annotations

import functools
import time
from typing import Mapping, Optional, Sequence

import jax
import jax.numpy as jnp
import numpy as np

from ivadjax._checks import check_choice, check_key, check_positive_int
from ivadjax._profile import RENDER_EVENT
from ivadjax._types import Episodes
from ivadjax.sim import _labels, _timing
from ivadjax.sim._dmp import fit_dmp
from ivadjax.sim._model import Signals
from ivadjax.sim._spec import Task, episode_names

__all__ = ["rollout", "rollout_batches", "BACKENDS", "fit_skill_dmps", "phase_and_skill", "mjx_chunk_size",
           "resolve_backend"]

BACKENDS = ("auto", "native", "mjx")


@functools.lru_cache(maxsize=None)
def fit_skill_dmps(task: Task) -> tuple:
    """One DMP per skill, fitted to the task's nominal demonstration (cached per task)."""
    return tuple(fit_dmp(jnp.asarray(d), task.control_dt) for d in task.spec.demos(task))


def phase_and_skill(task: Task, skill_frames=None) -> tuple[np.ndarray, np.ndarray]:
    """Per-frame normalised DMP phase and skill index of episodes with given timing.

    The DMP phase ``s`` decays from 1 at the start of a skill to ``exp(-a_s)`` at its
    end (eq. 8). It is reported normalised and increasing:
    ``phase = (1 - s) / (1 - exp(-a_s))``, 0 at the skill's start, 1 at its end. Frames
    after the last skill (an episode shorter than ``task.num_frames``) keep phase 1 and
    the last skill.

    Args:
        task: the :class:`~ivadjax.sim.Task`.
        skill_frames: ``[S]`` or ``[B, S]`` control frames per skill of one or ``B``
            episodes; None for the nominal durations (``task.skill_frames``). An
            episode's own can be read back from ``Episodes.skill`` and ``phase``: each
            skill ends at its first frame with phase 1 (the last one before the hold).

    Returns:
        float32 phase and int32 skill, ``[T]`` or ``[B, T]`` (numpy).

    Raises:
        ValueError: ``skill_frames`` is not ``[S]`` / ``[B, S]`` integers of at least 1
            frame each that fit in ``task.num_frames``.
    """
    S, T = len(task.skill_names), task.num_frames
    frames = np.asarray(task.skill_frames if skill_frames is None else skill_frames)
    if frames.ndim not in (1, 2) or frames.shape[-1] != S or not np.issubdtype(frames.dtype, np.integer):
        raise ValueError(f"skill_frames must be integers of shape [{S}] or [B, {S}], got "
                         f"{frames.dtype} {frames.shape}")
    if frames.size and (frames.min() < 1 or frames.sum(axis=-1).max() > T):
        raise ValueError(f"skill_frames must be at least 1 per skill and sum to at most "
                         f"task.num_frames = {T}, got {frames.tolist()}")
    a_s = [dmp.a_s for dmp in fit_skill_dmps(task)]
    return _timing.phase_and_skill_of(frames, T, a_s)


@functools.lru_cache(maxsize=None)
def _plan_fn(task: Task):
    """Jitted over jobs: ``(ep_key, an_key, kind, active) -> (Plan, (onset, skill_frames))``."""
    spec = task.spec
    dmps = fit_skill_dmps(task)

    def one(ep_key, an_key, kind, active):
        ep = _episode(task, ep_key)
        an = dict(spec.sample_anomaly(task, an_key, kind))
        # Onsets are drawn on the nominal timeline; this episode runs on its own.
        an["onset"] = _timing.to_episode_frame(task, an["onset"], ep["skill_frames"])
        return spec.plan(task, dmps, ep, an, kind, active), (an["onset"], ep["skill_frames"])

    return jax.jit(jax.vmap(one))


def _planned_timing(task: Task, kind: str, n: int, seed: int = 0):
    """Onsets ``[n]`` and skill frames ``[n, S]`` of ``n`` episodes of one anomaly kind,
    from the planner alone (no physics); episode ``i`` draws from ``fold_in(key, i)`` of
    ``PRNGKey(seed)`` (its timing) and ``PRNGKey(seed + 1)`` (its anomaly)."""
    keys = _stack_keys(jax.random.PRNGKey(seed), n)
    an_keys = _stack_keys(jax.random.PRNGKey(seed + 1), n)
    kinds = jnp.full(n, task.anomaly_names.index(kind), jnp.int32)
    _, (onset, frames) = _plan_fn(task)(keys, an_keys, kinds, jnp.ones(n, bool))
    return np.asarray(onset), np.asarray(frames)


def _episode(task: Task, ep_key) -> dict:
    """One episode's randomisation, with its own skill frames (``"skill_frames"`` ``[S]``)."""
    ep = dict(task.spec.sample_episode(task, ep_key))
    ep["skill_frames"] = _timing.sample_skill_frames(task, _timing.timing_key(ep_key))
    return ep


@functools.lru_cache(maxsize=None)
def _observe_fn(task: Task):
    spec = task.spec

    def one(ep_key, sig):
        ep = _episode(task, ep_key)
        return spec.observe(task, ep, sig), spec.truth(task, ep, sig)

    return jax.jit(jax.vmap(one))


@functools.lru_cache(maxsize=None)
def _finish_fn(task: Task):
    """Jitted: observed jobs of a chunk -> noisy features, twin labels, onsets per episode."""
    spec = task.spec
    tol = jnp.asarray(spec.truth_tol, jnp.float32) * task.label_tolerance
    persistent = jnp.asarray(spec.persistent)
    std = task.sensor_noise * jnp.asarray(spec.noise_std, jnp.float32)

    def one(features, truth, onset, twin_truth, kind, noise_key):
        label = _labels.twin_labels(truth, twin_truth, tol, onset, persistent[kind])
        noisy = features + std * jax.random.normal(noise_key, features.shape, features.dtype)
        return noisy, label, onset

    def chunk(observed, job_onset, ep_row, twin_row, kinds, noise_keys):
        features, truth = observed  # [C, T, F], [C, T, channels]: rows are jobs
        return jax.vmap(one)(
            features[ep_row], truth[ep_row], job_onset[ep_row], truth[twin_row], kinds, noise_keys
        )

    return jax.jit(chunk)


def _chunks(job_start: np.ndarray, size: int) -> list:
    """Split episodes into ``(first, end)`` ranges of at most ``size`` jobs each."""
    out, first = [], 0
    B = len(job_start) - 1
    while first < B:
        end = int(np.searchsorted(job_start, job_start[first] + size, side="right")) - 1
        end = max(end, first + 1)
        out.append((first, min(end, B)))
        first = out[-1][1]
    return out


def resolve_backend(backend: str) -> str:
    """The backend ``rollout`` uses for ``backend``: ``"auto"`` is native MuJoCo
    when JAX runs on the CPU and MJX on an accelerator."""
    check_choice("backend", backend, BACKENDS)
    if backend == "auto":
        return "native" if jax.default_backend() == "cpu" else "mjx"
    return backend


def _assign_kinds(task: Task, key, num_episodes: int, anomalies) -> np.ndarray:
    names = task.anomaly_names
    if anomalies is None:
        n_normal = int(round(task.normal_fraction * num_episodes))
        others = list(range(1, len(names)))
        kinds = [0] * n_normal + [others[i % len(others)] for i in range(num_episodes - n_normal)]
    else:
        if isinstance(anomalies, str):
            anomalies = (anomalies,)
        if not hasattr(anomalies, "__iter__"):
            raise ValueError(f"anomalies must be a sequence of names from {list(names)}, got {anomalies!r}")
        anomalies = tuple(anomalies)
        if not anomalies:
            raise ValueError(f"anomalies must name at least one of {list(names)}, got ()")
        for a in anomalies:
            check_choice(f"anomalies (of task {task.name!r})", a, names)
        idx = [names.index(a) for a in anomalies]
        kinds = [idx[i % len(idx)] for i in range(num_episodes)]
    perm = np.asarray(jax.random.permutation(key, num_episodes))
    return np.asarray(kinds, np.int32)[perm]


_NATIVE_CHUNK = 64
_MJX_CPU_CHUNK = 256


def _round_up(n: int, m: int) -> int:
    return -(-n // m) * m


#: On an accelerator, chunk sizes are multiples of ``max_chunk // ACCEL_GRANULES``.
ACCEL_GRANULES = 16


def mjx_chunk_size(task: Task, num_jobs: int, platform: str) -> int:
    """Default MJX jobs per simulator call: one compiled shape per rollout.

    On an accelerator a rollout of ``J`` jobs runs in ``n = ceil(J / (max_chunk - 1))``
    chunks of one size, ``C = ceil(J / n) + 1`` rounded up to a multiple of
    ``max_chunk / 16`` and at most ``max_chunk`` (the ``+ 1`` because an episode and
    its twin share a chunk, so a chunk can end one job short). The last chunk is
    padded to ``C``, not compiled at a size of its own, and a batch below the limit is
    not padded to the limit: where the card is already busy (pouring's contacts:
    67,923 steps/s at 1,024 jobs on an NVIDIA H200, about 77,000 in chunks of 4,096)
    padded jobs cost their full time. A task compiles at most about 16 sizes (16 where
    ``max_chunk`` is a multiple of 16), and an experiment, whose splits go through one
    rollout (:func:`rollout_batches`), one.

    On CPU, where padded jobs always cost their full time, a batch below the limit
    (256) runs at the next power of two of at least 8 jobs, so any batch size compiles
    one of a few sizes (8, 16, ..., 256) and wastes less than half of a chunk.

    Args:
        task: the task (its ``spec.max_chunk``).
        num_jobs: jobs of the batch (episodes plus nominal twins), at least 1.
        platform: ``jax.default_backend()``.

    Returns:
        The chunk size ``C`` (jobs).
    """
    num_jobs = max(1, int(num_jobs))
    if platform != "cpu":
        limit = int(task.spec.max_chunk)
        granule = max(2, limit // ACCEL_GRANULES)
        n = -(-num_jobs // max(1, limit - 1))  # chunks of at most limit - 1 jobs and a spare
        return int(min(_round_up(-(-num_jobs // n) + 1, granule), limit))
    return int(min(_MJX_CPU_CHUNK, max(8, 1 << (num_jobs - 1).bit_length())))


def _pad(idx: np.ndarray, size: int) -> np.ndarray:
    return np.concatenate([idx, np.full(size - len(idx), idx[-1])])


def _pad_rows(a: np.ndarray, size: int) -> np.ndarray:
    if a.shape[0] == size:
        return a
    return np.concatenate([a, np.repeat(a[-1:], size - a.shape[0], axis=0)])


def _stack_keys(key, n: int):
    return jax.vmap(lambda i: jax.random.fold_in(key, i))(jnp.arange(n))


def rollout(
    task: Task,
    key: jax.Array,
    num_episodes: int,
    *,
    anomalies: Optional[Sequence[str]] = None,
    backend: str = "auto",
    render: bool = False,
    segmentation: bool = False,
    chunk_size: Optional[int] = None,
    nthread: Optional[int] = None,
    render_workers: Optional[int] = None,
    progress: bool = False,
    mesh=None,
) -> Episodes:
    """Simulate ``num_episodes`` labelled executions of ``task``.

    Every episode draws its own skill durations (``task.duration_jitter``) and anomaly
    onset; ``T = task.num_frames`` is the longest execution, and ``phase`` and ``skill``
    follow each episode's own timing (a hold at phase 1 after its last skill).

    Args:
        task: from :func:`~ivadjax.sim.make_task`.
        key: a ``jax.random`` key; the same key gives bit-identical episodes (for a
            given backend and machine).
        num_episodes: ``B >= 1``.
        anomalies: None for the default mix (``task.normal_fraction`` normal, the rest
            split evenly over the anomaly kinds), or a sequence of names from
            ``task.anomaly_names`` (``"none"`` allowed) split evenly over the episodes,
            e.g. ``("push_free",)`` makes every episode that kind. Order is shuffled.
        backend: ``"auto"`` (native MuJoCo on CPU, MJX on an accelerator),
            ``"native"`` or ``"mjx"``.
        render: also render camera frames (MuJoCo's renderer; set ``MUJOCO_GL=egl``
            for headless machines) every ``task.frame_every`` control frames.
        segmentation: also render per-pixel segmentation classes
            (``task.segmentation_classes``); implies ``render``.
        chunk_size: jobs per simulator call (episodes plus twins); every call, the
            last one included, is padded to it. Default: a memory bound for the
            native backend; for MJX on an accelerator chunks of one size of at most
            the task's limit, in sixteenths of it, and on CPU the next power of two
            (8 to 256) (:func:`mjx_chunk_size`), so a few compiled simulators serve
            batches of any size. Smaller bounds memory; the result
            depends on it only through float32 rounding.
        nthread: CPU threads of the native backend (default: all cores).
        render_workers: renderer processes for ``render`` (one OpenGL context each,
            episodes split between them); default ``_render.default_workers()``
            (1 where a GPU renders or on machines of up to 2 cores, else up to 8). The frames are the same
            for any number.
        progress: show a progress bar over chunks.
        mesh: MJX only: split every chunk's jobs over this mesh's devices
            (``ivadjax.parallel.make_mesh``; the chunk size is rounded up to a
            multiple of their number). The episodes equal the single-device ones up
            to float32 rounding.

    Returns:
        :class:`~ivadjax._types.Episodes` with ``features [B, T, F]``, ``phase``,
        ``skill``, ``label [B, T]``, ``anomaly [B]``, ``onset [B]`` (the injected
        anomaly's first frame, -1 for normal episodes), and with ``render``,
        ``frames [B, Tf, H, W, 3]`` uint8 at control frames ``frame_index [Tf]``
        (plus ``segmentation [B, Tf, H, W]`` uint8 with ``segmentation``).

    Raises:
        ValueError: unknown anomaly or backend names, or invalid arguments.
    """
    num_episodes = check_positive_int("num_episodes", num_episodes)
    return rollout_batches(task, {"episodes": (key, num_episodes, anomalies)},
                           backend=backend, render=render, segmentation=segmentation,
                           chunk_size=chunk_size, nthread=nthread,
                           render_workers=render_workers, progress=progress,
                           mesh=mesh)["episodes"]


def rollout_batches(
    task: Task,
    batches: Mapping[str, tuple],
    *,
    backend: str = "auto",
    render: bool = False,
    segmentation: bool = False,
    chunk_size: Optional[int] = None,
    nthread: Optional[int] = None,
    render_workers: Optional[int] = None,
    progress: bool = False,
    mesh=None,
) -> dict:
    """Several batches of episodes of one task through one simulation.

    ``rollout_batches(task, {name: (key, n, anomalies)})[name]`` holds the episodes of
    ``rollout(task, key, n, anomalies=anomalies)`` (which is this function with one
    batch): every episode is drawn from its own batch's key exactly as there. The batches share the simulator's chunks, so a small
    batch does not occupy a chunk of its own: six batches of an experiment in
    separate calls cost at least six padded chunks even when all their jobs fit in one
    or two. With the native backend (its chunk size is fixed per task) the episodes
    are bit-identical to separate calls; MJX sizes its chunks by the number of jobs
    (:func:`mjx_chunk_size`), so there they agree with separate calls up to float32
    rounding.

    Args:
        task: from :func:`~ivadjax.sim.make_task`.
        batches: ``{name: (key, num_episodes, anomalies)}``, at least one;
            ``anomalies`` as :func:`rollout`'s (None: the default mix).
        backend, render, segmentation, chunk_size, nthread, render_workers, progress,
            mesh: as :func:`rollout`, for all batches.

    Returns:
        ``{name: Episodes}`` in the order of ``batches``.

    Raises:
        ValueError: an empty or malformed ``batches``, or what :func:`rollout` raises.
    """
    options = _check_options(task, chunk_size, nthread, render_workers)
    backend = resolve_backend(backend)
    if not isinstance(batches, Mapping) or not batches:
        raise ValueError(f"batches must map names to (key, num_episodes, anomalies), got {batches!r}")
    draws, sizes = [], []
    for name, batch in batches.items():
        if not isinstance(batch, (tuple, list)) or len(batch) != 3:
            raise ValueError(f"batches[{name!r}] must be (key, num_episodes, anomalies), got {batch!r}")
        key, n, anomalies = batch
        draws.append(_draws(task, key, check_positive_int(f"batches[{name!r}] num_episodes", n),
                            anomalies))
        sizes.append(len(draws[-1][0]))
    kinds = np.concatenate([d[0] for d in draws])
    try:
        keys = [jnp.concatenate([d[i] for d in draws]) for i in (1, 2, 3)]
    except (TypeError, ValueError) as err:
        raise ValueError("batches' keys must all be of one kind (all jax.random.key or all "
                         f"jax.random.PRNGKey): {err}") from None
    episodes = _simulate(task, kinds, *keys, backend=backend, render=render,
                         segmentation=segmentation, progress=progress, mesh=mesh, **options)
    start = np.concatenate([[0], np.cumsum(sizes)])
    return {name: _on_device(episodes.take(slice(start[i], start[i + 1])))
            for i, name in enumerate(batches)}


def _check_options(task, chunk_size, nthread, render_workers) -> dict:
    if not isinstance(task, Task):
        raise ValueError(f"task must be a Task from make_task, got {type(task).__name__}")
    if chunk_size is not None:
        chunk_size = check_positive_int("chunk_size", chunk_size)
    if nthread is not None:
        nthread = check_positive_int("nthread", nthread)
    if render_workers is not None:
        render_workers = check_positive_int("render_workers", render_workers)
    return dict(chunk_size=chunk_size, nthread=nthread, render_workers=render_workers)


def _draws(task: Task, key, num_episodes: int, anomalies) -> tuple:
    """One batch's anomaly kinds ``[B]`` and per-episode keys (episode, anomaly, noise)."""
    key = jnp.asarray(check_key("key", key))
    k_kind, k_ep, k_an, k_noise = jax.random.split(key, 4)
    kinds = _assign_kinds(task, k_kind, num_episodes, anomalies)
    return (kinds, _stack_keys(k_ep, num_episodes), _stack_keys(k_an, num_episodes),
            _stack_keys(k_noise, num_episodes))


def _simulate(task: Task, kinds: np.ndarray, ep_keys, an_keys, noise_keys, *, backend: str,
              render: bool, segmentation: bool, chunk_size: Optional[int],
              nthread: Optional[int], render_workers: Optional[int], progress: bool,
              mesh) -> Episodes:
    """Episodes of given kinds ``[B]`` and per-episode keys ``[B]``: steps 3-6 above."""
    render = render or segmentation
    spec = task.spec
    B, T = len(kinds), task.num_frames

    # Jobs: episode i, then its twin if anomalous (right after it).
    jobs_per_ep = np.where(kinds > 0, 2, 1)
    job_start = np.concatenate([[0], np.cumsum(jobs_per_ep)])  # [B + 1]
    job_ep = np.repeat(np.arange(B), jobs_per_ep)
    job_active = np.ones(len(job_ep), bool)
    job_active[job_start[:-1][kinds > 0] + 1] = False
    J = len(job_ep)

    if backend == "native":
        from ivadjax.sim import _native_backend as nb

        nthread = nb.default_threads() if nthread is None else nthread
        # One chunk size per task keeps every jitted helper at one compiled shape.
        C = chunk_size or min(_NATIVE_CHUNK, nb.chunk_size(task, nthread))
    else:
        from ivadjax.sim import _mjx_backend as mb

        C = chunk_size or mjx_chunk_size(task, J, jax.default_backend())
    C = max(2, int(C))  # an episode and its twin always share a chunk
    if mesh is not None:
        from ivadjax._mesh import mesh_size

        if backend != "mjx":
            raise ValueError(f"mesh splits MJX rollouts over devices; backend is {backend!r}, "
                             f"pass backend='mjx'")
        n_dev = mesh_size(mesh)
        C = -(-C // n_dev) * n_dev

    frame_index = np.arange(task.frame_every - 1, T, task.frame_every, dtype=np.int32)
    features = np.empty((B, T, len(spec.feature_names)), np.float32)
    label = np.empty((B, T), bool)
    onset = np.empty((B,), np.int32)
    skill_frames = np.empty((B, len(spec.skill_names)), np.int32)
    qpos_frames, mocap_frames = [], []

    plan_fn, observe_fn, finish_fn = _plan_fn(task), _observe_fn(task), _finish_fn(task)
    chunks = _chunks(job_start, C)
    if progress:
        from tqdm.auto import tqdm

        chunks = tqdm(chunks, desc=f"{task.name} ({backend})", unit="chunk")
    for e0, e1 in chunks:
        idx = np.arange(job_start[e0], job_start[e1])  # the chunk's jobs
        n, ne = len(idx), e1 - e0
        pad = _pad(idx, C)  # padded with the last job; results beyond n are dropped
        e = job_ep[pad]
        plans, (job_onset, job_frames) = plan_fn(ep_keys[e], an_keys[e], jnp.asarray(kinds[e]), jnp.asarray(job_active[pad]))
        if backend == "native":
            host = {k: np.asarray(v)[:n] for k, v in plans._asdict().items()}
            sig = nb.simulate(task, host, nthread=nthread)
            sig = Signals(*(jnp.asarray(_pad_rows(a, C)) for a in sig))
        else:
            sig = mb.simulate(task, plans, mesh=mesh)
        # Episode rows of the chunk, and each one's twin row (itself when normal).
        eps = np.arange(e0, e1)
        ep_row = job_start[eps] - job_start[e0]
        twin_row = ep_row + (kinds[eps] > 0)
        ep_pad = _pad(eps, C)
        f, lab, on = finish_fn(
            observe_fn(ep_keys[e], sig), job_onset, jnp.asarray(_pad(ep_row, C)),
            jnp.asarray(_pad(twin_row, C)), jnp.asarray(kinds[ep_pad]), noise_keys[ep_pad],
        )
        features[e0:e1], label[e0:e1], onset[e0:e1] = np.asarray(f)[:ne], np.asarray(lab)[:ne], np.asarray(on)[:ne]
        skill_frames[e0:e1] = np.asarray(job_frames)[ep_row]
        if render:
            qpos_frames.append(np.asarray(sig.qpos)[ep_row][:, frame_index])
            mocap_frames.append(np.asarray(plans.mocap_pos)[ep_row])

    phase, skill = phase_and_skill(task, skill_frames)  # [B, T] each, the episodes' own timing
    out = dict(
        features=features,
        phase=phase,
        skill=skill,
        label=label,
        anomaly=kinds,
        onset=onset,
    )
    if render:
        from ivadjax.sim import _render

        qpos = np.concatenate(qpos_frames, axis=0)
        mocap = np.concatenate(mocap_frames, axis=0)
        t0 = time.perf_counter()
        rgb, seg = _render.render_frames(task, qpos, mocap, segmentation=segmentation,
                                         workers=render_workers)
        jax.monitoring.record_event_duration_secs(RENDER_EVENT, time.perf_counter() - t0)
        images = dict(frames=rgb)
        if segmentation:
            images.update(segmentation=seg)
    else:
        images = {}
    if render:
        out["frame_index"] = frame_index
    return Episodes(**out, **images, **episode_names(task, segmentation=segmentation))


_IMAGES = ("frames", "segmentation")


def _on_device(episodes: Episodes) -> Episodes:
    """``episodes`` with every array but the images as a jax array. Images stay in host
    memory (numpy): they are large, and the feature extractors batch them onto the
    device themselves."""
    fields = [f for f in Episodes._PER_EPISODE if f not in _IMAGES] + ["frame_index"]
    return episodes.replace(**{f: jnp.asarray(getattr(episodes, f)) for f in fields
                               if getattr(episodes, f) is not None})
