"""The pipeline stages, one ONNX model each: detector -> landmarker -> face_fit -> skull (regressor, decoder).

Each stage only moves tensors in and out of its graph by the contract's names; all preprocessing that
changes numbers lives inside the graphs, so the Python and C++ runtimes cannot drift apart.
"""
from .detector import Detections, Detector
from .face_fit import FaceFitter
from .landmarker import Landmarker
from .skull import SkullDecoder, SkullRegressor

__all__ = ["Detections", "Detector", "FaceFitter", "Landmarker", "SkullDecoder", "SkullRegressor"]
