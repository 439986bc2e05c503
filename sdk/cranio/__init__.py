"""cranio: a skull mesh from one face photo, on ONNX models (numpy + onnxruntime + OpenCV; no torch).

    import cranio
    predictor = cranio.Predictor.from_bundle()          # embedded default bundle
    for face in predictor.predict("photo.jpg"):
        face.skull.save("skull.glb")

The default bundle is a reference model built from one real skull and published statistics, not a
clinically validated model. See docs/runtime_python.md.
"""
from .bundle import Bundle
from .errors import BundleError, CranioError, ImageError, NoFaceInScan, OptionsError, ScanError
from .face import Face, Pose
from .image import load_image
from .mesh import Mesh, read_mesh
from .options import PredictorOptions
from .predictor import Predictor

__version__ = "0.1.0"

__all__ = ["Bundle", "BundleError", "CranioError", "Face", "ImageError", "Mesh", "OptionsError", "Pose",
           "Predictor", "PredictorOptions", "ScanError", "NoFaceInScan", "load_image", "read_mesh", "__version__"]
