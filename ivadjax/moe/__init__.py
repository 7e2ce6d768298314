"""Mixture of experts: the expert protocol, the visual experts, and their fusion.

- ``ExpertOutput(score, eps, pred, conf)``: what every expert returns per frame.
- Experts over episodes: ``fit_visual_knn`` / ``visual_knn_detect`` (seed 001 on task
  frames), ``fit_stage_expert`` / ``stage_expert_detect`` (seed 002 eqs. 9-10); the GMR
  expert is in ``ivadjax.gmm`` (``fit_skill_gmr``). Camera frames: ``hold_frames``,
  ``has_frame``, ``abstain_before_first_frame``, and ``frame_globals`` (a backbone's
  global descriptors of every frame, shared by the two visual experts).
- The stage classifier network that ``fit_stage_expert`` trains: ``STAGES``,
  ``ENCODERS``, ``StageClassifier`` (a CNN over frames), ``StageHead`` (over a frozen
  backbone's global descriptors), ``StageModel``, ``stage_classifier_init``,
  ``stage_head_init``, ``stage_classifier_apply``, ``stage_preprocess``.
- Fusion: ``winner_takes_all`` (seed 002 eq. 11) and the learned gate
  (``train_gate``, ``gate_predict``; network ``CausalGateNet``), a causal mixture of
  calibrated experts, and its online form frame by frame (``gate_stream_init``,
  ``gate_stream_step``).

Modules: ``_frames`` (camera frames of episodes), ``_visual_knn``, ``_stage`` (the
network), ``_stage_expert``, ``_fusion``, ``_gate_net`` (the network), ``_gate``.
Experts import neither the fusion nor the gate modules.
"""

from ivadjax._types import ExpertOutput
from ivadjax.moe._frames import abstain_before_first_frame, frame_globals, has_frame, hold_frames
from ivadjax.moe._fusion import stack_outputs, winner_index, winner_takes_all
from ivadjax.moe._gate import (SWEEPABLE, Gate, GateOutput, GateStream, flicker,
                               gate_calibration, gate_predict, gate_stream_init,
                               gate_stream_step, onset_weights, train_gate, train_gate_sweep)
from ivadjax.moe._gate_net import CausalGateNet
from ivadjax.moe._stage import (ENCODERS, STAGES, StageClassifier, StageHead, StageModel,
                                stage_classifier_apply, stage_classifier_init, stage_head_init,
                                stage_preprocess)
from ivadjax.moe._stage_expert import (StageExpert, expected_stages, fit_stage_expert,
                                       stage_expert_detect, stage_output, stage_targets)
from ivadjax.moe._visual_knn import VisualKNN, fit_visual_knn, visual_knn_detect

__all__ = [
    "ExpertOutput",
    "winner_takes_all", "winner_index", "stack_outputs",
    "Gate", "GateOutput", "train_gate", "train_gate_sweep", "SWEEPABLE", "gate_predict",
    "gate_calibration", "onset_weights", "flicker",
    "GateStream", "gate_stream_init", "gate_stream_step", "CausalGateNet",
    "VisualKNN", "fit_visual_knn", "visual_knn_detect",
    "StageExpert", "fit_stage_expert", "stage_expert_detect", "stage_output",
    "expected_stages", "stage_targets", "hold_frames", "has_frame", "abstain_before_first_frame",
    "frame_globals", "STAGES", "ENCODERS", "StageClassifier", "StageHead", "StageModel",
    "stage_classifier_init", "stage_head_init", "stage_classifier_apply", "stage_preprocess",
]
