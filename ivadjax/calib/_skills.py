"""Conformal thresholds for the per-skill GMR expert (``ivadjax.gmm.SkillGMR``).

Frame level: every skill's detector is calibrated on that skill's frames, one threshold per
(skill, mixture component) as in ``calibrate_gmr`` (Mondrian over skill and component):
a fresh normal frame alarms with probability <= a given its skill and component.
Episode level: an episode's score is the largest fused eps over its frames (each scored by
its skill's detector), one factor for every skill and component: a fresh normal episode has
any alarm with probability <= a.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np

from ivadjax._checks import check_choice, check_episodes, check_range
from ivadjax.calib._conformal import conformal_threshold
from ivadjax.calib._gmr import _scales
from ivadjax.gmm import SkillGMR, condition, skill_gmr_detect

__all__ = ["calibrate_skill_gmr"]


def calibrate_skill_gmr(model: SkillGMR, episodes, false_alarm_rate: float, *,
                        level: str = "frame", per_component: bool = True):
    """Sets a ``SkillGMR``'s thresholds from normal calibration episodes.

    Args:
        model: fitted per-skill detectors.
        episodes: ``[B, T]`` normal episodes that no fit used (``anomaly == 0``
            everywhere; anomalous ones raise).
        false_alarm_rate: a in (0, 1), per frame or per episode.
        level: ``"frame"`` (per skill and component) or ``"episode"``.
        per_component: frame level: per component within each skill (else per skill).

    Returns:
        ``(model, stats)``: the ``SkillGMR`` with calibrated ``d_max`` ``[S, M, K]`` and a
        dict with ``scale`` ``[S, K]`` and the frame counts per skill.

    Raises:
        ValueError: anomalous episodes, or too few scores for the rate (the message says
            how many are needed).
    """
    level = check_choice("level", level, ("frame", "episode"))
    a = check_range("false_alarm_rate", false_alarm_rate, low=0.0, high=1.0,
                    low_open=True, high_open=True)
    check_episodes(episodes)
    if (np.asarray(episodes.anomaly) != 0).any():
        raise ValueError("episodes must all be normal (anomaly == 0) for calibration")
    eps = np.asarray(skill_gmr_detect(model, episodes).eps, np.float64)  # [B, T]
    dets = model.detectors
    d_max = np.asarray(dets.d_max, np.float64)  # [S, M, K]
    num_s, _, k = d_max.shape
    if level == "episode":
        t = float(conformal_threshold(eps.max(axis=1), a))
        scale = np.full((num_s, k), t)
        counts = [int(eps.shape[0])]
    else:
        feats = np.asarray(episodes.features).reshape(-1, len(model.feature_names))
        skill = np.asarray(episodes.skill).reshape(-1)
        flat = eps.reshape(-1)
        x_in = feats[:, list(model.input_index)]
        i = len(model.input_index)
        scale, counts = np.empty((num_s, k)), []
        for s in range(num_s):
            sel = skill == s
            counts.append(int(sel.sum()))
            if not sel.any():
                raise ValueError(f"episodes have no frames of skill {model.skill_names[s]!r}")
            g = jax.tree.map(lambda x: x[s], dets.gmm)
            w = condition(g, x_in[sel], tuple(range(i)),
                          tuple(range(i, i + len(model.output_index)))).weights
            comp = np.asarray(jnp.argmax(w, axis=1))
            scale[s] = _scales(flat[sel], comp, k, a, "frame", None, per_component)[0]
    new = dets.replace(d_max=jnp.asarray(d_max * scale[:, None, :], dets.d_max.dtype))
    return model.replace(detectors=new), {"scale": scale.tolist(), "frames_per_skill": counts,
                                          "level": level, "false_alarm_rate": a}
