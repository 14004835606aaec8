"""Running trained depth nets: loading (``load_model``), the predictor, its inputs and outputs,
the export bundle and the web demo."""

from hybriddepth.inference.bundle import export_bundle, export_onnx, read_bundle
from hybriddepth.inference.inputs import iter_inputs, read_intrinsics, to_tensor
from hybriddepth.inference.loading import LoadedModel, load_model
from hybriddepth.inference.outputs import depth_to_points, read_ply, save_result, write_ply
from hybriddepth.inference.predict import predict_files
from hybriddepth.inference.predictor import DepthPredictor, DepthResult

__all__ = [
    "DepthPredictor",
    "DepthResult",
    "LoadedModel",
    "depth_to_points",
    "export_bundle",
    "export_onnx",
    "iter_inputs",
    "load_model",
    "predict_files",
    "read_bundle",
    "read_intrinsics",
    "read_ply",
    "save_result",
    "to_tensor",
    "write_ply",
]
