"""``patrol_rollout``: labelled patrols of the mobile-camera task, as :class:`Episodes`.

The arm tasks' :func:`~ivadjax.sim.rollout` plans DMP skills and simulates physics;
a patrol has neither (its base follows a route kinematically), so it has this rollout
of its own, which returns the same :class:`~ivadjax._types.Episodes`:

1. the hazard class of every patrol is fixed by ``anomalies`` and the key (as in
   :func:`~ivadjax.sim.rollout`: ``task.normal_fraction`` normal, the rest split evenly);
2. per patrol, the scene (``spec.sample_episode``) and the hazard
   (``spec.sample_anomaly``) are drawn from ``fold_in(key, patrol index)``: a patrol
   does not depend on the batch size, and the two conditions (``patrol``,
   ``patrol_shifted``) draw the same routes and hazards from the same key;
3. on the host: the base pose at every control frame (constant speed along the route),
   the hazard's world pose, then MuJoCo renders RGB and segmentation every
   ``task.frame_every`` control frames from the robot's camera.

Fields: ``features [B, T, 3]`` base pose ``(x, y, yaw)`` plus sensor noise; ``phase``
the fraction of the patrol done; ``skill`` zeros (one skill, ``"patrol"``);
``frames [B, Tf, H, W, 3]`` at ``frame_index [Tf]``; ``segmentation [B, Tf, H, W]``
class ids (``segmentation_names``: scene classes then one per hazard); ``label [B, T]``
whether at least ``min_visible_fraction * label_tolerance`` of the image shows the
hazard, held from each camera frame over the control frames up to the next; ``onset``
the first labelled control frame (-1 if none); ``anomaly [B]`` the hazard class.
"""

from __future__ import annotations

import atexit
import functools
import math
import os
from typing import Optional, Sequence

import jax
import jax.numpy as jnp
import mujoco
import numpy as np

from ivadjax._checks import check_choice, check_int, check_key, check_positive_int, check_range
from ivadjax._types import Episodes
from ivadjax.sim import _patrol as P
from ivadjax.sim._model import model_path
from ivadjax.sim._spec import Task, episode_names

__all__ = ["patrol_rollout", "patrol_task", "route_poses", "frame_labels", "render_patrol",
           "MIN_VISIBLE_FRACTION"]

#: Hazard pixels (fraction of the image, times ``task.label_tolerance``) for a frame to
#: count as showing the hazard: 16 px at 128x128, 50 px at 224x224.
MIN_VISIBLE_FRACTION = 0.001


def patrol_task(condition: str = "same", **overrides) -> Task:
    """The patrol task of one condition: ``make_task("patrol" or "patrol_shifted", ...)``.

    Args:
        condition: ``"same"`` (the memory bank's building) or ``"shifted"`` (other
            lighting, furniture moved; see ``ivadjax/sim/_patrol.py``).
        **overrides: :class:`~ivadjax.sim.Task` settings, e.g. ``image_size=128``.
    """
    from ivadjax.sim._registry import make_task

    check_choice("condition", condition, P.CONDITIONS)
    return make_task("patrol" if condition == "same" else "patrol_shifted", **overrides)


# ---- geometry (host, numpy) ---------------------------------------------------------------


def _route_point(route: np.ndarray, s: np.ndarray):
    """Points ``[n, 2]`` and unit tangents ``[n, 2]`` at arc lengths ``s [n]``."""
    seg = np.diff(route, axis=0)
    length = np.linalg.norm(seg, axis=1)
    cum = np.concatenate([[0.0], np.cumsum(length)])
    s = np.clip(s, 0.0, cum[-1])
    i = np.clip(np.searchsorted(cum, s, side="right") - 1, 0, len(seg) - 1)
    u = (s - cum[i]) / length[i]
    tangent = seg[i] / length[i][:, None]
    return route[i] + u[:, None] * seg[i], tangent


def _smooth_yaw(route: np.ndarray, s: np.ndarray, radius: float = 0.5) -> np.ndarray:
    """Heading that turns smoothly through corners: the mean tangent over ``s +- radius``."""
    offs = np.linspace(-radius, radius, 9)
    t = sum(_route_point(route, s + o)[1] for o in offs)
    return np.arctan2(t[:, 1], t[:, 0])


def route_poses(task: Task, ep: dict) -> np.ndarray:
    """Base pose ``[T, 3]`` (x, y, yaw) at every control frame of one patrol.

    The base moves at constant speed from ``ep["start"]`` to ``ep["end"]`` (fractions
    of the route's length), ``ep["lateral"]`` metres left of the route, with a yaw
    wobble ``wobble[0] sin(2 pi (2 t / T) + wobble[1])``.
    """
    return _route_poses(task.num_frames, ep)


def _route_poses(T: int, ep: dict) -> np.ndarray:
    route = P.ROUTES[int(ep["route"])]
    total = float(np.sum(np.linalg.norm(np.diff(route, axis=0), axis=1)))
    frac = (np.arange(T) + 1) / T
    s = total * (float(ep["start"]) + (float(ep["end"]) - float(ep["start"])) * frac)
    xy, tangent = _route_point(route, s)
    normal = np.stack([-tangent[:, 1], tangent[:, 0]], axis=1)
    xy = xy + float(ep["lateral"]) * normal
    amp, phase = (float(v) for v in np.asarray(ep["wobble"]))
    yaw = _smooth_yaw(route, s) + amp * np.sin(2 * np.pi * 2 * frac + phase)
    return np.concatenate([xy, yaw[:, None]], axis=1).astype(np.float32)


def _hazard_anchor(ep: dict, hz: dict):
    """World ``(x, y)``, route tangent and normal where the hazard stands."""
    route = P.ROUTES[int(ep["route"])]
    total = float(np.sum(np.linalg.norm(np.diff(route, axis=0), axis=1)))
    xy, tangent = _route_point(route, np.array([total * float(hz["along"])]))
    normal = np.array([-tangent[0, 1], tangent[0, 0]])
    return xy[0] + float(hz["lateral"]) * normal, tangent[0], normal


def _yaw_quat(yaw: float) -> np.ndarray:
    return np.array([math.cos(yaw / 2), 0.0, 0.0, math.sin(yaw / 2)])


def _quat_mul(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    out = np.empty(4)
    mujoco.mju_mulQuat(out, a, b)
    return out


# ---- the renderer and the scene edits ----------------------------------------------------------


class _Scene:
    """A private copy of the patrol model with its renderer, and what an episode edits."""

    _FIELDS = ("geom_size", "geom_pos", "geom_quat", "body_pos", "body_quat", "mat_rgba",
               "mat_emission", "light_diffuse", "light_dir")

    def __init__(self, xml: str, size: int):
        model = mujoco.MjModel.from_xml_path(model_path(xml))
        model.vis.global_.offwidth = max(size, model.vis.global_.offwidth)
        model.vis.global_.offheight = max(size, model.vis.global_.offheight)
        try:
            self.renderer = mujoco.Renderer(model, size, size)
        except mujoco.FatalError as err:
            raise ValueError(f"cannot render camera frames: {err}. Set MUJOCO_GL=egl (headless "
                             "with EGL) or MUJOCO_GL=osmesa before importing mujoco") from None
        self.renderer.scene.flags[mujoco.mjtRndFlag.mjRND_SHADOW] = False
        self.renderer.scene.flags[mujoco.mjtRndFlag.mjRND_REFLECTION] = False
        atexit.register(self.renderer.close)
        self.model, self.data = model, mujoco.MjData(model)
        self.defaults = {f: np.array(getattr(model, f)) for f in self._FIELDS}
        self.classes = np.concatenate([P.geom_classes(model), [0]]).astype(np.uint8)
        name = lambda kind, n: int(mujoco.mj_name2id(model, kind, n))
        self.body = lambda n: name(mujoco.mjtObj.mjOBJ_BODY, n)
        self.mat = lambda n: name(mujoco.mjtObj.mjOBJ_MATERIAL, n)
        self.geom = lambda n: name(mujoco.mjtObj.mjOBJ_GEOM, n)
        self.qadr = lambda n: int(model.jnt_qposadr[name(mujoco.mjtObj.mjOBJ_JOINT, n)])
        self.mocap = {b: int(model.body_mocapid[self.body(b)]) for b in
                      ["robot"] + [f"hz_{h}" for h in P.HAZARDS]}
        self.hazard_geoms = {h: [g for g in range(model.ngeom)
                                 if model.body(model.body_rootid[model.geom_bodyid[g]]).name == f"hz_{h}"]
                             for h in P.HAZARDS}
        self.inside = mujoco.MjvOption()
        self.inside.geomgroup[3] = 1  # the ceiling (group 3) shows from the robot's camera
        self.overview = mujoco.MjvOption()
        self.overview.geomgroup[3] = 0  # and is hidden in overview renders

    def reset(self):
        for f, v in self.defaults.items():
            getattr(self.model, f)[:] = v
        self.data.qpos[:] = 0.0
        for name, m in self.mocap.items():
            self.data.mocap_pos[m] = self.model.body_pos[self.body(name)]
            self.data.mocap_quat[m] = self.model.body_quat[self.body(name)]


@functools.lru_cache(maxsize=None)
def _scene(xml: str, size: int) -> _Scene:
    return _Scene(xml, size)


def _apply_scene(sc: _Scene, ep: dict) -> None:
    """Lights and furniture of one patrol (condition and randomisation)."""
    m, d = sc.model, sc.defaults
    scale = np.asarray(ep["light_scale"], np.float64)
    tint = np.asarray(ep["tint"], np.float64)
    for i, name in enumerate(P.LIGHTS):
        lid = int(mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_LIGHT, name))
        m.light_diffuse[lid] = np.clip(d["light_diffuse"][lid] * scale[i] * tint, 0.0, 1.0)
        if name == "light_sun":
            v = np.asarray(ep["sun_dir"], np.float64)
            m.light_dir[lid] = v / np.linalg.norm(v)
    furn = np.asarray(ep["furniture"], np.float64)
    for i, name in enumerate(P.FURNITURE):
        b = sc.body(name)
        m.body_pos[b, :2] = d["body_pos"][b, :2] + furn[i, :2]
        m.body_quat[b] = _quat_mul(_yaw_quat(furn[i, 2]), d["body_quat"][b])


def _set_rgb(sc: _Scene, material: str, rgb) -> None:
    i = sc.mat(material)
    sc.model.mat_rgba[i, :3] = np.clip(rgb, 0.0, 1.0)


def _apply_hazard(sc: _Scene, name: str, ep: dict, hz: dict) -> None:
    """Size, colour and static shape of the patrol's hazard (once per patrol)."""
    m, d = sc.model, sc.defaults
    s = float(hz["scale"])
    rgb = np.asarray(hz["rgb"], np.float64)
    geoms = sc.hazard_geoms[name]
    if name in ("trash_bin", "box", "trolley", "fire"):
        m.geom_size[geoms] = d["geom_size"][geoms] * s
        m.geom_pos[geoms] = d["geom_pos"][geoms] * s
    if name == "liquid":
        m.geom_size[geoms, :2] = d["geom_size"][geoms, :2] * s * 1.2
        m.geom_pos[geoms, :2] = d["geom_pos"][geoms, :2] * s * 1.2
    material = {"cables": "cable", "trash_bin": "bin", "box": "cardboard", "trolley": "trolley",
                "liquid": "liquid", "person": "shirt", "shards": "glass", "fire": "flame"}[name]
    _set_rgb(sc, material, rgb)
    if name == "person":
        _set_rgb(sc, "trousers", 0.35 * rgb[::-1] + 0.05)
    if name == "cables":
        for j in range(P.NUM_CABLE_JOINTS):
            sc.data.qpos[sc.qadr(f"hz_cables_j{j}")] = float(np.asarray(hz["joints"])[j])
    if name == "shards":
        pieces = np.asarray(hz["shards"], np.float64)
        for j in range(P.NUM_SHARDS):
            g = sc.geom(f"hz_shards_{j}")
            m.geom_pos[g, :2] = pieces[j, :2] * s
            m.geom_quat[g] = _yaw_quat(pieces[j, 2])
            m.geom_size[g, :2] = d["geom_size"][g, :2] * s * (0.6 + 0.8 * ((j * 7) % 5) / 4)


def _hazard_frame(sc: _Scene, name: str, ep: dict, hz: dict, t: float) -> None:
    """The hazard's pose (and motion) at patrol time fraction ``t`` in [0, 1]."""
    xy, tangent, normal = _hazard_anchor(ep, hz)
    yaw = float(hz["yaw"])
    mid = sc.mocap[f"hz_{name}"]
    if name == "person":
        # Walks back and forth across the route, facing where it goes; legs and arms swing.
        phase, rate, stride = (float(v) for v in np.asarray(hz["joints"])[:3])
        w = 2 * np.pi * (1.5 + rate) * t + 3 * phase
        xy = xy + 0.6 * math.sin(w) * normal
        heading = math.atan2(normal[1], normal[0]) + (0.0 if math.cos(w) >= 0 else np.pi)
        yaw = heading
        g = 2 * np.pi * 12 * t + phase
        swing = (0.45 + 0.2 * stride) * math.sin(g)
        for side, sign in (("l", 1.0), ("r", -1.0)):
            sc.data.qpos[sc.qadr(f"hz_person_{side}hip")] = sign * swing
            sc.data.qpos[sc.qadr(f"hz_person_{side}knee")] = 0.6 * max(0.0, sign * math.sin(g + 1.2))
            sc.data.qpos[sc.qadr(f"hz_person_{side}shoulder")] = -0.8 * sign * swing
    if name == "fire":
        f0, f1 = (float(v) for v in np.asarray(hz["flicker"]))
        d, s = sc.defaults, float(hz["scale"])
        for j, gname in enumerate(("hz_fire_core", "hz_fire_flame0", "hz_fire_flame1", "hz_fire_tip")):
            g = sc.geom(gname)
            k = 1.0 + 0.22 * math.sin(2 * np.pi * (9.0 + 4 * f1) * t + 2 * np.pi * f0 + 1.7 * j)
            sc.model.geom_size[g] = d["geom_size"][g] * s * np.array([1.0, 1.0, k])
            sc.model.geom_pos[g, 2] = d["geom_pos"][g, 2] * s * (0.5 + 0.5 * k)
        glow = 0.8 + 0.2 * math.sin(2 * np.pi * 13.0 * t + 5 * f1)
        sc.model.mat_emission[sc.mat("flame")] = glow
    sc.data.mocap_pos[mid] = [xy[0], xy[1], sc.defaults["body_pos"][sc.body(f"hz_{name}"), 2]]
    sc.data.mocap_quat[mid] = _yaw_quat(yaw)


def render_patrol(task: Task, ep: dict, hz: dict, kind: int, *, camera: str = "robot",
                  segmentation: bool = True, poses: Optional[np.ndarray] = None):
    """Render one patrol's camera frames (RGB and segmentation) on the host.

    Args:
        task: the patrol :class:`~ivadjax.sim.Task` (image size, frame rate).
        ep: the patrol's scene dict (numpy values of ``spec.sample_episode``).
        hz: its hazard dict (``spec.sample_anomaly``).
        kind: index into ``task.anomaly_names`` (0 = no hazard).
        camera: ``"robot"`` (the patrol's camera) or ``"side"`` (a view from above,
            ceiling hidden; for figures).
        segmentation: also render class ids per pixel.
        poses: ``[Tf, 3]`` base poses to render at; default the patrol's
            :func:`route_poses` at its camera frames.

    Returns:
        ``(rgb [Tf, H, W, 3] uint8, seg [Tf, H, W] uint8 or None)``.
    """
    return _render_frames(task.spec.xml, task.image_size, task.num_frames, task.frame_every, ep, hz,
                          kind, camera=camera, segmentation=segmentation, poses=poses)


def _render_frames(xml: str, size: int, num_frames: int, frame_every: int, ep: dict, hz: dict,
                   kind: int, *, camera: str = "robot", segmentation: bool = True,
                   poses: Optional[np.ndarray] = None):
    """:func:`render_patrol` from plain values (what a worker process receives)."""
    sc = _scene(xml, size)
    sc.reset()
    _apply_scene(sc, ep)
    name = P.HAZARDS[kind - 1] if kind > 0 else None
    if name is not None:
        _apply_hazard(sc, name, ep, hz)
    T = num_frames
    frame_index = np.arange(frame_every - 1, T, frame_every)
    if poses is None:
        poses = _route_poses(num_frames, ep)[frame_index]
    H = W = size
    rgb = np.empty((len(poses), H, W, 3), np.uint8)
    seg = np.empty((len(poses), H, W), np.uint8) if segmentation else None
    ids = np.empty((H, W, 2), np.int32)
    robot = sc.mocap["robot"]
    opt = sc.overview if camera == "side" else sc.inside
    for f, (x, y, yaw) in enumerate(poses):
        t = (frame_index[f] + 1) / T if f < len(frame_index) else 1.0
        sc.data.mocap_pos[robot] = [x, y, float(ep["height"])]
        sc.data.mocap_quat[robot] = _yaw_quat(float(yaw))
        if name is not None:
            _hazard_frame(sc, name, ep, hz, t)
        mujoco.mj_kinematics(sc.model, sc.data)
        mujoco.mj_camlight(sc.model, sc.data)  # cameras and lights follow their bodies
        sc.renderer.update_scene(sc.data, camera=camera, scene_option=opt)
        sc.renderer.render(out=rgb[f])
        if segmentation:
            sc.renderer.enable_segmentation_rendering()
            sc.renderer.render(out=ids)  # [H, W, 2]: object id, object type
            sc.renderer.disable_segmentation_rendering()
            geom = np.where(ids[..., 1] == int(mujoco.mjtObj.mjOBJ_GEOM), ids[..., 0], -1)
            seg[f] = sc.classes[geom]
    return rgb, seg


def frame_labels(segmentation: np.ndarray, *, min_fraction: float = MIN_VISIBLE_FRACTION) -> np.ndarray:
    """Whether each frame shows a hazard: ``[..., H, W]`` class ids -> ``[...]`` bool.

    A frame shows the hazard when at least ``min_fraction`` of its pixels (and at least
    one) have a hazard class.
    """
    seg = np.asarray(segmentation)
    hw = seg.shape[-1] * seg.shape[-2]
    count = (seg >= P.HAZARD_CLASS0).sum(axis=(-1, -2))
    return count >= max(1, math.ceil(min_fraction * hw))


# ---- the rollout --------------------------------------------------------------------------


def _assign_kinds(task: Task, key, num_episodes: int, anomalies) -> np.ndarray:
    names = task.anomaly_names
    if anomalies is None:
        n_normal = int(round(task.normal_fraction * num_episodes))
        kinds = [0] * n_normal + [1 + i % (len(names) - 1) for i in range(num_episodes - n_normal)]
    else:
        if isinstance(anomalies, str):
            anomalies = (anomalies,)
        anomalies = tuple(anomalies)
        if not anomalies:
            raise ValueError(f"anomalies must name at least one of {list(names)}, got ()")
        idx = [names.index(check_choice("anomalies", a, names)) for a in anomalies]
        kinds = [idx[i % len(idx)] for i in range(num_episodes)]
    perm = np.asarray(jax.random.permutation(key, num_episodes))
    return np.asarray(kinds, np.int32)[perm]


@functools.lru_cache(maxsize=None)
def _sample_fn(task: Task):
    spec = task.spec

    def one(ep_key, an_key, kind):
        return spec.sample_episode(task, ep_key), spec.sample_anomaly(task, an_key, kind)

    return jax.jit(jax.vmap(one))


#: Patrols drawn per call of the compiled sampler: one compiled shape per task, whatever
#: the number of patrols (each patrol's draw depends on its own keys only).
_SAMPLE_CHUNK = 16


def _sample(task: Task, ep_keys, an_keys, kinds):
    """``_sample_fn(task)`` over ``[B]`` keys in chunks of ``_SAMPLE_CHUNK`` (the last
    padded), as numpy dicts ``[B, ...]``."""
    B = kinds.shape[0]
    fn = _sample_fn(task)
    parts = []
    for i in range(0, B, _SAMPLE_CHUNK):
        idx = jnp.minimum(jnp.arange(i, i + _SAMPLE_CHUNK), B - 1)  # pad with the last patrol
        eps, hzs = fn(ep_keys[idx], an_keys[idx], kinds[idx])
        n = min(_SAMPLE_CHUNK, B - i)
        parts.append(jax.tree_util.tree_map(lambda v: np.asarray(v)[:n], (eps, hzs)))
    return jax.tree_util.tree_map(lambda *vs: np.concatenate(vs), *parts)


def _render_job(job):
    xml, size, T, every, ep, hz, kind, poses = job
    return _render_frames(xml, size, T, every, ep, hz, kind, poses=poses)


#: Worker pools by size, kept for the process's life: a study renders four splits, and
#: a worker keeps its MuJoCo scenes between them.
_POOLS: dict = {}


def _worker_pid(_) -> int:
    return os.getpid()


def _pool(workers: int):
    import concurrent.futures as cf
    import multiprocessing as mp

    if workers not in _POOLS:
        # The workers render with MuJoCo and never need jax's accelerator: keep their jax
        # on the CPU, so that a GPU run does not start one CUDA client (and its memory
        # pool) per worker. Spawned processes copy the environment when they start.
        saved = {k: os.environ.get(k) for k in ("JAX_PLATFORMS", "XLA_PYTHON_CLIENT_PREALLOCATE")}
        os.environ.update(JAX_PLATFORMS="cpu", XLA_PYTHON_CLIENT_PREALLOCATE="false")
        try:
            pool = cf.ProcessPoolExecutor(max_workers=workers, mp_context=mp.get_context("spawn"))
            list(pool.map(_worker_pid, range(workers)))  # start them all now, with this environment
        finally:
            for k, v in saved.items():
                if v is None:
                    os.environ.pop(k, None)
                else:
                    os.environ[k] = v
        _POOLS[workers] = pool
        atexit.register(pool.shutdown)
    return _POOLS[workers]


def _render_all(jobs, workers: int):
    """Rendered ``(rgb, seg)`` per job, in order: here, or in ``workers`` processes
    (spawned: a forked process would share this one's GL and jax threads)."""
    import multiprocessing as mp

    # A worker process of a pool (an ``ivadjax sweep`` point) renders itself: pools nested
    # in pool workers have hung here.
    if workers <= 1 or mp.parent_process() is not None:
        return map(_render_job, jobs)
    return _pool(workers).map(_render_job, jobs, chunksize=max(1, len(jobs) // (4 * workers)))


def _check_patrol(task) -> Task:
    if not isinstance(task, Task):
        raise ValueError(f"task must be a Task from make_task, got {type(task).__name__}")
    if task.spec.sample_anomaly is not P.sample_hazard:
        raise ValueError(f"task must be a patrol task (patrol, patrol_shifted), got {task.name!r}")
    return task


def patrol_rollout(
    task: Task,
    key: jax.Array,
    num_episodes: int,
    *,
    anomalies: Optional[Sequence[str]] = None,
    segmentation: bool = True,
    progress: bool = False,
    workers: int = 1,
) -> Episodes:
    """Render ``num_episodes`` labelled patrols of a patrol task.

    Args:
        task: ``patrol_task(condition)`` or ``make_task("patrol" | "patrol_shifted")``.
        key: a ``jax.random`` key; the same key gives identical patrols (and the two
            conditions the same routes and hazards).
        num_episodes: ``B >= 1``.
        anomalies: None for the default mix (``task.normal_fraction`` normal, the rest
            split evenly over the hazards), or names from ``task.anomaly_names``
            (``"none"`` allowed) split evenly over the patrols; order shuffled.
        segmentation: keep the per-pixel classes (labels need them either way).
        progress: show a progress bar over patrols.
        workers: processes that render patrols in parallel (1: this process; 0: one per
            CPU core). Each worker has its own MuJoCo renderer; the frames are the
            same whatever the number (each patrol is rendered from its own draw).
            Inside a multiprocessing worker (a sweep's point) rendering stays in that
            process.

    Returns:
        :class:`~ivadjax._types.Episodes` (see the module docstring for the fields).

    Raises:
        ValueError: not a patrol task, unknown hazard names, invalid arguments.
    """
    task = _check_patrol(task)
    num_episodes = check_positive_int("num_episodes", num_episodes)
    workers = check_int("workers", workers, minimum=0)
    key = jnp.asarray(check_key("key", key))
    check_range("label_tolerance", task.label_tolerance, low=0.0)
    spec = task.spec
    k_kind, k_ep, k_an, k_noise = jax.random.split(key, 4)
    kinds = _assign_kinds(task, k_kind, num_episodes, anomalies)
    B, T = num_episodes, task.num_frames
    fold = lambda k: jax.vmap(lambda i: jax.random.fold_in(k, i))(jnp.arange(B))
    eps, hzs = _sample(task, fold(k_ep), fold(k_an), jnp.asarray(kinds))
    frame_index = np.arange(task.frame_every - 1, T, task.frame_every, dtype=np.int32)
    H = task.image_size
    frames = np.empty((B, len(frame_index), H, H, 3), np.uint8)
    seg = np.empty((B, len(frame_index), H, H), np.uint8)
    poses = np.empty((B, T, 3), np.float32)
    jobs = []
    for b in range(B):
        ep = {k: v[b] for k, v in eps.items()}
        hz = {k: v[b] for k, v in hzs.items()}
        poses[b] = route_poses(task, ep)
        jobs.append((spec.xml, H, T, task.frame_every, ep, hz, int(kinds[b]), poses[b, frame_index]))
    workers = min(B, workers or os.cpu_count() or 1)
    rendered = _render_all(jobs, workers)
    if progress:
        from tqdm.auto import tqdm

        rendered = tqdm(rendered, total=B, desc=f"{task.name} (render)", unit="patrol")
    for b, (rgb, sg) in enumerate(rendered):
        frames[b], seg[b] = rgb, sg
    visible = frame_labels(seg, min_fraction=MIN_VISIBLE_FRACTION * task.label_tolerance)  # [B, Tf]
    # Hold each camera frame's label over the control frames up to the next camera frame.
    held = np.clip(np.searchsorted(frame_index, np.arange(T), side="right") - 1, 0, None)
    label = visible[:, held] & (kinds[:, None] > 0)
    onset = np.where(label.any(axis=1), label.argmax(axis=1), -1).astype(np.int32)
    std = task.sensor_noise * np.asarray(spec.noise_std, np.float32)
    noise = np.asarray(jax.random.normal(k_noise, poses.shape, jnp.float32)) * std
    phase = np.broadcast_to((np.arange(T, dtype=np.float32) + 1) / T, (B, T))
    return Episodes(
        features=jnp.asarray(poses + noise),
        phase=jnp.asarray(phase),
        skill=jnp.zeros((B, T), jnp.int32),
        label=jnp.asarray(label),
        anomaly=jnp.asarray(kinds),
        onset=jnp.asarray(onset),
        frame_index=jnp.asarray(frame_index),
        # Images stay in host memory (numpy), as in ivadjax.sim.rollout.
        frames=frames,
        segmentation=seg if segmentation else None,
        **episode_names(task, segmentation=segmentation),
    )
