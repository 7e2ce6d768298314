"""Camera frames with MuJoCo's own renderer (OpenGL; ``MUJOCO_GL=egl`` when headless).

Frames are rendered on the host from the simulated joint positions (any backend), with
shadows and reflections switched off (about 20x faster on a software renderer).
Segmentation maps each pixel's geom to the task's ``segmentation_classes``.
"""

from __future__ import annotations

import atexit
import functools

import mujoco
import numpy as np

from ivadjax.sim._model import load_model, model_path

__all__ = ["render_frames"]


@functools.lru_cache(maxsize=None)
def _renderer(xml: str, size: int):
    model = load_model(xml)
    # The offscreen buffer must hold the image; the packaged models ask for 256 px.
    if size > model.vis.global_.offwidth or size > model.vis.global_.offheight:
        model = mujoco.MjModel.from_xml_path(model_path(xml))
        model.vis.global_.offwidth = model.vis.global_.offheight = size
    try:
        renderer = mujoco.Renderer(model, size, size)
    except mujoco.FatalError as err:
        raise ValueError(f"cannot render camera frames: {err}. Set MUJOCO_GL=egl (headless "
                         "with EGL) or MUJOCO_GL=osmesa before importing mujoco") from None
    renderer.scene.flags[mujoco.mjtRndFlag.mjRND_SHADOW] = False
    renderer.scene.flags[mujoco.mjtRndFlag.mjRND_REFLECTION] = False
    # Release the OpenGL context before interpreter teardown unloads the GL bindings.
    atexit.register(renderer.close)
    return model, renderer, mujoco.MjData(model)


def render_frames(task, qpos: np.ndarray, mocap_pos: np.ndarray, *, segmentation: bool = False):
    """Render ``[B, Tf, nq]`` joint positions into uint8 frames.

    Args:
        task: the :class:`~ivadjax.sim.Task` (camera, image size).
        qpos: ``[B, Tf, nq]`` joint positions at the frame times.
        mocap_pos: ``[B, nmocap, 3]`` object positions of each episode.
        segmentation: also return class ids per pixel.

    Returns:
        ``(rgb [B, Tf, H, W, 3] uint8, seg [B, Tf, H, W] uint8 or None)``.
    """
    model, renderer, data = _renderer(task.spec.xml, task.image_size)
    B, Tf, _ = qpos.shape
    H = W = task.image_size
    rgb = np.empty((B, Tf, H, W, 3), np.uint8)
    seg = np.empty((B, Tf, H, W), np.uint8) if segmentation else None
    classes = np.concatenate([task.spec.geom_classes(model), [0]]).astype(np.uint8)
    ids = np.empty((H, W, 2), np.int32)
    cam = task.camera
    for b in range(B):
        data.mocap_pos[:] = mocap_pos[b]
        for f in range(Tf):
            data.qpos[:] = qpos[b, f]
            mujoco.mj_kinematics(model, data)
            mujoco.mj_camlight(model, data)
            renderer.update_scene(data, camera=cam)
            renderer.render(out=rgb[b, f])
            if segmentation:
                renderer.enable_segmentation_rendering()
                renderer.render(out=ids)  # [H, W, 2]: object id, object type
                renderer.disable_segmentation_rendering()
                geom = np.where(ids[..., 1] == int(mujoco.mjtObj.mjOBJ_GEOM), ids[..., 0], -1)
                seg[b, f] = classes[geom]
    return rgb, seg
