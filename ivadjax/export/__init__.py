"""Export of fitted detectors for robots: ROS 2 parameter files, JSON, npz, ONNX.

``export_detector(detector, path, format=...)`` writes what ``ivadjax.deploy.load``
reads back without jax. The ONNX graph (``scoring_function``, converted by jax2onnx)
takes the thresholds and the confidence slope as inputs. ``make_frame_step`` is a run's
fused scoring of one frame as one pure jax function (GMR of the skill, the visual k-NN
search given backbone features, the stage classifier, the gate over its causal window,
the majority filter); ``frame_onnx_bytes`` is its ONNX graph (``step.onnx`` in a fused
ONNX export), the operator parameters among its inputs.
"""

from ivadjax.deploy._format import FORMAT_VERSION, FORMATS, FormatError
from ivadjax.export._export import detector_payload, export_detector
from ivadjax.export._frame import (FRAME_GRAPH, MAX_WINDOW, FrameInput, FrameOutput, FrameParams,
                                   FrameState, FrameStep, frame_onnx_bytes, frame_params,
                                   make_frame_step)
from ivadjax.export._fused import backbone_onnx_bytes, coreset_images, fused_payload
from ivadjax.export._onnx import export_onnx_bytes, factors, scoring_function

__all__ = ["export_detector", "detector_payload", "fused_payload", "backbone_onnx_bytes",
           "coreset_images", "scoring_function", "export_onnx_bytes",
           "factors", "FORMAT_VERSION", "FORMATS", "FormatError",
           "make_frame_step", "frame_params", "frame_onnx_bytes", "FrameState", "FrameParams",
           "FrameInput", "FrameOutput", "FrameStep", "FRAME_GRAPH", "MAX_WINDOW"]
