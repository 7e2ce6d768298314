"""Camera frames with MuJoCo's own renderer (OpenGL; ``MUJOCO_GL=egl`` when headless).

Frames are rendered on the host from the simulated joint positions (any backend), with
shadows and reflections switched off (about 20x faster on a software renderer).
Segmentation maps each pixel's geom to the task's ``segmentation_classes``.

Episodes are independent, so they are split between worker processes, each with its
own renderer and OpenGL context (``workers``; a pool kept for the process's lifetime,
started with ``spawn`` so that no GL context or JAX state is inherited). A frame
depends only on its joint and object positions, so the result is the same for any
number of workers.
"""

from __future__ import annotations

import atexit
import concurrent.futures
import functools
import multiprocessing
import os
import warnings

import mujoco
import numpy as np

from ivadjax.sim._model import load_model, model_path

__all__ = ["render_frames", "default_workers", "gl_renderer", "hardware_renderer"]

#: At most this many renderer processes by default.
MAX_DEFAULT_WORKERS = 8
#: Below this many frames one process renders (starting workers costs seconds).
MIN_PARALLEL_FRAMES = 2048


def _cores() -> int:
    return len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else (os.cpu_count() or 1)


#: Substrings of ``GL_RENDERER`` (lower case) that name a software renderer: Mesa's
#: llvmpipe and softpipe, OSMesa's swrast and "Mesa OffScreen", SwiftShader,
#: Windows' "Microsoft Basic Render Driver".
SOFTWARE_RENDERERS = ("llvmpipe", "softpipe", "swrast", "software", "offscreen",
                      "swiftshader", "basic render")


@functools.lru_cache(maxsize=None)
def gl_renderer() -> str:
    """The OpenGL renderer this process's contexts get (``GL_RENDERER``), or ``""``
    when no context can be made; read once from a 16x16 context that is freed again."""
    try:
        ctx = mujoco.GLContext(16, 16)
    except Exception:  # no OpenGL here: the caller renders nothing or fails itself
        return ""
    try:
        ctx.make_current()
        from OpenGL import GL

        name = GL.glGetString(GL.GL_RENDERER)
        return name.decode(errors="replace") if isinstance(name, bytes) else str(name or "")
    except Exception:
        return ""
    finally:
        ctx.free()


def hardware_renderer() -> bool:
    """Whether the frames are drawn by a GPU (``GL_RENDERER`` names no software
    renderer)."""
    name = gl_renderer().lower()
    return bool(name) and not any(s in name for s in SOFTWARE_RENDERERS)


def default_workers() -> int:
    """Renderer processes used by default.

    One where a GPU draws the frames: there, on an NVIDIA H200 with EGL, one process
    rendered 15,136 frames/s of 64x64 and 8 processes 5,331 in all (their contexts
    share the card; ``python benchmarks/sim.py --no-mjx --no-native --no-e2e --render
    --render-workers 1,8,16``). One on machines of up to 2 cores, where a software
    renderer already spreads one frame over the cores. Else, a software renderer on
    more cores, ``min(cores, 8)``.
    """
    cores = _cores()
    if cores <= 2 or hardware_renderer():
        return 1
    return min(cores, MAX_DEFAULT_WORKERS)


@functools.lru_cache(maxsize=None)
def _renderer(xml: str, size: int):
    model = load_model(xml)
    # The offscreen buffer must hold the image; the packaged models ask for 256 px.
    if size > model.vis.global_.offwidth or size > model.vis.global_.offheight:
        model = mujoco.MjModel.from_xml_path(model_path(xml))
        model.vis.global_.offwidth = model.vis.global_.offheight = size
    try:
        renderer = mujoco.Renderer(model, size, size)
    except (mujoco.FatalError, ImportError) as err:  # ImportError: no GL library for MUJOCO_GL
        raise ValueError(f"cannot render camera frames: {err}. Set MUJOCO_GL=egl (headless "
                         "with EGL) or MUJOCO_GL=osmesa before importing mujoco, with that "
                         "library installed") from None
    renderer.scene.flags[mujoco.mjtRndFlag.mjRND_SHADOW] = False
    renderer.scene.flags[mujoco.mjtRndFlag.mjRND_REFLECTION] = False
    # Release the OpenGL context before interpreter teardown unloads the GL bindings.
    atexit.register(renderer.close)
    return model, renderer, mujoco.MjData(model)


def _render_block(xml: str, size: int, camera: str, classes: np.ndarray, qpos: np.ndarray,
                  mocap_pos: np.ndarray, segmentation: bool):
    """Frames of ``qpos`` ``[b, Tf, nq]`` with this process's renderer (serial).

    Returns ``(rgb [b, Tf, H, W, 3] uint8, seg [b, Tf, H, W] uint8 or None)``.
    """
    model, renderer, data = _renderer(xml, size)
    B, Tf, _ = qpos.shape
    rgb = np.empty((B, Tf, size, size, 3), np.uint8)
    seg = np.empty((B, Tf, size, size), np.uint8) if segmentation else None
    ids = np.empty((size, size, 2), np.int32)
    for b in range(B):
        data.mocap_pos[:] = mocap_pos[b]
        for f in range(Tf):
            data.qpos[:] = qpos[b, f]
            mujoco.mj_kinematics(model, data)
            mujoco.mj_camlight(model, data)
            renderer.update_scene(data, camera=camera)
            renderer.render(out=rgb[b, f])
            if segmentation:
                renderer.enable_segmentation_rendering()
                renderer.render(out=ids)  # [H, W, 2]: object id, object type
                renderer.disable_segmentation_rendering()
                geom = np.where(ids[..., 1] == int(mujoco.mjtObj.mjOBJ_GEOM), ids[..., 0], -1)
                seg[b, f] = classes[geom]
    return rgb, seg


_POOLS: dict = {}


def _pool(workers: int) -> concurrent.futures.ProcessPoolExecutor:
    """A process pool of ``workers`` renderers, started once and kept (shut down at exit)."""
    pool = _POOLS.get(workers)
    if pool is None:
        pool = concurrent.futures.ProcessPoolExecutor(workers, mp_context=multiprocessing.get_context("spawn"))
        _POOLS[workers] = pool
        atexit.register(pool.shutdown, wait=False, cancel_futures=True)
    return pool


def _blocks(num: int, parts: int) -> list:
    """``(start, end)`` of ``parts`` contiguous, nearly equal ranges covering ``range(num)``."""
    edges = np.linspace(0, num, parts + 1).round().astype(int)
    return [(int(a), int(b)) for a, b in zip(edges[:-1], edges[1:]) if b > a]


def render_frames(task, qpos: np.ndarray, mocap_pos: np.ndarray, *, segmentation: bool = False,
                  workers: int | None = None):
    """Render ``[B, Tf, nq]`` joint positions into uint8 frames.

    Args:
        task: the :class:`~ivadjax.sim.Task` (camera, image size).
        qpos: ``[B, Tf, nq]`` joint positions at the frame times.
        mocap_pos: ``[B, nmocap, 3]`` object positions of each episode.
        segmentation: also return class ids per pixel.
        workers: renderer processes (default :func:`default_workers`); episodes are
            split between them in contiguous blocks. Fewer than ``MIN_PARALLEL_FRAMES``
            frames, or ``workers=1``, render in this process. If the pool cannot
            start (e.g. an unguarded ``__main__`` under ``spawn``), the frames are
            rendered here, with a warning.

    Returns:
        ``(rgb [B, Tf, H, W, 3] uint8, seg [B, Tf, H, W] uint8 or None)``, the same for
        any ``workers``.

    Raises:
        ValueError: ``qpos`` / ``mocap_pos`` of the wrong rank or batch, or ``workers < 1``.
    """
    qpos = np.asarray(qpos)
    mocap_pos = np.asarray(mocap_pos)
    if qpos.ndim != 3:
        raise ValueError(f"qpos must have shape [B, Tf, nq], got {qpos.shape}")
    if mocap_pos.ndim != 3 or mocap_pos.shape[0] != qpos.shape[0]:
        raise ValueError(f"mocap_pos must have shape [B={qpos.shape[0]}, nmocap, 3], got {mocap_pos.shape}")
    if workers is None:
        workers = default_workers()
    if isinstance(workers, bool) or not isinstance(workers, (int, np.integer)) or workers < 1:
        raise ValueError(f"workers must be a positive integer, got {workers!r}")
    B, Tf, _ = qpos.shape
    xml, size, cam = task.spec.xml, int(task.image_size), task.camera
    classes = np.concatenate([task.spec.geom_classes(load_model(xml)), [0]]).astype(np.uint8)
    workers = int(min(workers, B))
    if workers <= 1 or B * Tf < MIN_PARALLEL_FRAMES:
        return _render_block(xml, size, cam, classes, qpos, mocap_pos, segmentation)
    # A few blocks per worker balance the load; each block is one task for the pool.
    blocks = _blocks(B, min(B, 4 * workers))
    try:
        pool = _pool(workers)
        futures = [pool.submit(_render_block, xml, size, cam, classes, qpos[a:b], mocap_pos[a:b], segmentation)
                   for a, b in blocks]
        parts = [f.result() for f in futures]
    except (concurrent.futures.process.BrokenProcessPool, RuntimeError, OSError) as err:
        _POOLS.pop(workers, None)
        warnings.warn(f"parallel rendering failed ({type(err).__name__}: {err}); rendering in this process")
        return _render_block(xml, size, cam, classes, qpos, mocap_pos, segmentation)
    rgb = np.concatenate([p[0] for p in parts], axis=0)
    seg = np.concatenate([p[1] for p in parts], axis=0) if segmentation else None
    return rgb, seg
