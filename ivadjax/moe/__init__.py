"""Mixture of experts: the expert protocol, the visual experts, and their fusion.

- ``ExpertOutput(score, eps, pred, conf)``: what every expert returns per frame.
- Experts over episodes: ``fit_visual_knn`` / ``visual_knn_detect`` (seed 001 on task
  frames), ``fit_stage_expert`` / ``stage_expert_detect`` (seed 002 eqs. 9-10); the GMR
  expert is in ``ivadjax.gmm`` (``fit_skill_gmr``).
- Fusion: ``winner_takes_all`` (seed 002 eq. 11) and the learned gate
  (``train_gate``, ``gate_predict``), a causal mixture of calibrated experts, and its
  online form frame by frame (``gate_stream_init``, ``gate_stream_step``).
"""

from ivadjax._types import ExpertOutput
from ivadjax.moe._experts import (StageExpert, VisualKNN, expected_stages, fit_stage_expert,
                                  fit_visual_knn, hold_frames, stage_expert_detect,
                                  stage_output, stage_targets, visual_knn_detect)
from ivadjax.moe._fusion import stack_outputs, winner_takes_all
from ivadjax.moe._gate import (Gate, GateOutput, GateStream, gate_calibration, gate_predict,
                               gate_stream_init, gate_stream_step, onset_weights, train_gate)

__all__ = [
    "ExpertOutput",
    "winner_takes_all", "stack_outputs",
    "Gate", "GateOutput", "train_gate", "gate_predict", "gate_calibration", "onset_weights",
    "GateStream", "gate_stream_init", "gate_stream_step",
    "VisualKNN", "fit_visual_knn", "visual_knn_detect",
    "StageExpert", "fit_stage_expert", "stage_expert_detect", "stage_output",
    "expected_stages", "stage_targets", "hold_frames",
]
