"""cranio: a skull mesh from one face photo, on ONNX models (numpy + onnxruntime + OpenCV; no torch).

    import cranio
    predictor = cranio.Predictor.from_bundle()          # embedded default bundle
    for face in predictor.predict("photo.jpg"):
        face.skull.save("skull.glb")

The default bundle is a reference model built from one real skull and published statistics, not a
clinically validated model. See docs/runtime_python.md.
"""
from typing import TYPE_CHECKING

from .errors import BundleError, CranioError, ImageError, NoFaceInScan, OptionsError, ScanError

__version__ = "0.1.0"

# The rest loads on first use (PEP 562): `import cranio` alone does not load numpy, ONNX Runtime or
# OpenCV, so the CLI can choose numpy's BLAS threads before numpy starts them (cli.main).
_LAZY = {"Bundle": "bundle", "Face": "face", "Pose": "face", "load_image": "image", "Mesh": "mesh",
         "read_mesh": "mesh", "PredictorOptions": "options", "Predictor": "predictor"}

if TYPE_CHECKING:
    from .bundle import Bundle
    from .face import Face, Pose
    from .image import load_image
    from .mesh import Mesh, read_mesh
    from .options import PredictorOptions
    from .predictor import Predictor


def __getattr__(name: str):
    import importlib
    if name in _LAZY:
        value = getattr(importlib.import_module(f".{_LAZY[name]}", __name__), name)
        globals()[name] = value  # later lookups skip __getattr__
        return value
    if not name.startswith("_"):  # a submodule, as `cranio.mesh` was when the package imported them all
        try:
            return importlib.import_module(f".{name}", __name__)
        except ModuleNotFoundError as e:
            if e.name != f"{__name__}.{name}":
                raise
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")


def __dir__():
    return sorted(set(globals()) | set(__all__))


__all__ = ["Bundle", "BundleError", "CranioError", "Face", "ImageError", "Mesh", "OptionsError", "Pose",
           "Predictor", "PredictorOptions", "ScanError", "NoFaceInScan", "load_image", "read_mesh", "__version__"]
