"""Export of fitted detectors for robots: ROS 2 parameter files, JSON, npz, ONNX.

``export_detector(detector, path, format=...)`` writes what ``ivadjax.deploy.load``
reads back without jax. The ONNX graph (``scoring_function``, converted by jax2onnx)
takes the thresholds and the confidence slope as inputs.
"""

from ivadjax.deploy._format import FORMAT_VERSION, FORMATS, FormatError
from ivadjax.export._export import detector_payload, export_detector
from ivadjax.export._fused import backbone_onnx_bytes, coreset_images, fused_payload
from ivadjax.export._onnx import export_onnx_bytes, factors, scoring_function

__all__ = ["export_detector", "detector_payload", "fused_payload", "backbone_onnx_bytes",
           "coreset_images", "scoring_function", "export_onnx_bytes",
           "factors", "FORMAT_VERSION", "FORMATS", "FormatError"]
