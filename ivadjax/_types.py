"""Types shared by every expert.

This is a leaf module: it imports nothing from ivadjax, so that each expert can
return an ``ExpertOutput`` without importing the fusion package (``ivadjax.moe``
re-exports it), and no import cycle can form.
"""

from typing import Any, NamedTuple

__all__ = ["ExpertOutput"]


class ExpertOutput(NamedTuple):
    """Per-frame output of one anomaly expert.

    Every field has the same shape: ``[N]`` for a flat batch of frames or
    ``[B, T]`` for episodes.

    Attributes:
        score: the expert's raw anomaly score (larger = more anomalous), e.g. the
            Mahalanobis distance for GMR or the image score for k-NN.
        eps: the score relative to its calibrated threshold; ``eps > 1`` is an anomaly.
        pred: boolean anomaly prediction.
        conf: confidence in ``pred``, in [0.5, 1] for sigmoid confidences.
    """

    score: Any
    eps: Any
    pred: Any
    conf: Any


# Episodes lives here too: the simulator (ivadjax.sim) and the log readers
# (ivadjax.io) both produce it, and every expert consumes it.
from typing import Optional, Tuple  # noqa: E402

import flax.struct  # noqa: E402
import jax  # noqa: E402,F401 - the annotations name jax.Array

__all__.append("Episodes")


@flax.struct.dataclass
class Episodes:
    """A batch of task executions, one pytree with arrays ``[B, T, ...]``.

    Attributes:
        features: float32 ``[B, T, F]`` proprioceptive features per frame.
        phase: float32 ``[B, T]`` DMP phase per frame, normalised to [0, 1]
            within each skill (0 at the skill's start, 1 at its end).
        skill: int32 ``[B, T]`` index into ``skill_names`` per frame.
        label: bool ``[B, T]`` ground-truth anomaly per frame.
        anomaly: int32 ``[B]`` index into ``anomaly_names`` (0 = ``"none"``).
        frames: optional uint8 ``[B, Tf, H, W, 3]`` camera frames.
        frame_index: optional int32 ``[Tf]``: the physics frame (index into T)
            at which each camera frame was taken.
        feature_names: static names of the ``F`` feature columns.
        skill_names: static names of the skills.
        anomaly_names: static names of the anomaly kinds, ``"none"`` first.
        dt: static time between frames in seconds.
        onset: optional int32 ``[B]``: frame at which the anomaly was injected
            (-1 for normal episodes); labels start at or after it.
        segmentation: optional uint8 ``[B, Tf, H, W]`` class per pixel of ``frames``,
            an index into ``segmentation_names``.
        anomaly_taxonomy: static taxonomy class per ``anomaly_names`` entry
            (structural / logical / semantic / temporal_kinematic; ``"none"``).
        segmentation_names: static names of the segmentation classes.
    """

    features: "jax.Array"  # [B, T, F]
    phase: "jax.Array"  # [B, T]
    skill: "jax.Array"  # [B, T]
    label: "jax.Array"  # [B, T]
    anomaly: "jax.Array"  # [B]
    frames: Optional["jax.Array"] = None  # [B, Tf, H, W, 3] uint8
    frame_index: Optional["jax.Array"] = None  # [Tf]
    feature_names: Tuple[str, ...] = flax.struct.field(pytree_node=False, default=())
    skill_names: Tuple[str, ...] = flax.struct.field(pytree_node=False, default=())
    anomaly_names: Tuple[str, ...] = flax.struct.field(pytree_node=False, default=("none",))
    dt: float = flax.struct.field(pytree_node=False, default=0.01)
    # Optional extras (ivadjax.sim fills them; readers may leave the defaults).
    onset: Optional["jax.Array"] = None  # [B] int32 first anomalous frame injected, -1 if none
    segmentation: Optional["jax.Array"] = None  # [B, Tf, H, W] uint8 class per pixel
    anomaly_taxonomy: Tuple[str, ...] = flax.struct.field(pytree_node=False, default=())
    segmentation_names: Tuple[str, ...] = flax.struct.field(pytree_node=False, default=())

    _PER_EPISODE = ("features", "phase", "skill", "label", "anomaly", "frames", "onset",
                    "segmentation")  # the fields with a leading B axis

    @property
    def num_episodes(self) -> int:
        return int(self.features.shape[0])

    @property
    def num_steps(self) -> int:
        return int(self.features.shape[1])

    def take(self, index) -> "Episodes":
        """The episodes at ``index``: an int array, a boolean mask over ``B``, or a
        ``slice`` (of numpy fields, such as the camera frames, a slice takes views, not
        copies)."""
        import numpy as np

        if not isinstance(index, slice):
            index = self._checked_index(np.asarray(index))
        return self.replace(**{f: np.asarray(getattr(self, f))[index]
                               for f in self._PER_EPISODE if getattr(self, f) is not None})

    def _checked_index(self, index):
        """A boolean mask over ``B`` as indices; ``ValueError`` unless 1-D integers."""
        import numpy as np

        if index.dtype == bool:
            if index.shape != (self.num_episodes,):
                raise ValueError(f"index mask must have shape [B] = ({self.num_episodes},), "
                                 f"got {index.shape}")
            index = np.flatnonzero(index)
        if index.ndim != 1 or not np.issubdtype(index.dtype, np.integer):
            raise ValueError(f"index must be a 1-D integer array or boolean mask, got "
                             f"{index.dtype}{index.shape}")
        return index

    def feature_index(self, name: str) -> int:
        """Column of feature ``name``; ``ValueError`` listing the names if unknown."""
        if name not in self.feature_names:
            raise ValueError(f"feature {name!r} is not one of {list(self.feature_names)}")
        return self.feature_names.index(name)
