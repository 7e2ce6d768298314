"""Synthetic data shared by the calibration, export and deployment tests."""

import numpy as np

from ivadjax._types import Episodes

__all__ = ["MODS", "gmr_normal", "two_skill_episodes"]

#: Output modalities of :func:`gmr_normal`'s four output columns.
MODS = {"force": [0, 1, 2], "distance": [3]}
_W = np.array([[1.0, 0.5, 0.0], [0.0, 1.0, -1.0]])


def gmr_normal(rng, n):
    """Normal ``(x_in [n, 2], x_out [n, 4])``: forces linear in the pose, a distance
    quadratic in it, plus noise."""
    x_in = rng.normal(size=(n, 2))
    x_out = np.concatenate([x_in @ _W, x_in[:, :1] ** 2], 1) + 0.1 * rng.normal(size=(n, 4))
    return x_in.astype(np.float32), x_out.astype(np.float32)


def two_skill_episodes(rng, b, t=40, force_noise=0.05):
    """Normal episodes of two skills in which the force follows the pose differently."""
    pose = np.tile(np.linspace(0, 1, t), (b, 1)) + rng.normal(size=(b, t)) * 0.05
    skill = np.tile((np.arange(t) >= t // 2).astype(np.int32), (b, 1))
    force = np.where(skill == 0, 2.0 * pose, 10.0 - 5.0 * pose) \
        + rng.normal(size=(b, t)) * force_noise
    return Episodes(features=np.stack([pose, force], -1).astype(np.float32),
                    phase=np.zeros((b, t), np.float32), skill=skill,
                    label=np.zeros((b, t), bool), anomaly=np.zeros(b, np.int32),
                    feature_names=("pose", "force"), skill_names=("a", "b"), dt=0.1)
