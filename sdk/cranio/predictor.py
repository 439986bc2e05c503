"""Predictor: photo -> faces -> skull meshes, on one model bundle.

Thread safety: a Predictor holds one ONNX Runtime session per model and no other mutable state;
ORT sessions are safe to ``run()`` from several threads, so one Predictor can be shared.
"""
from __future__ import annotations

import os
import time
from pathlib import Path
from typing import Any, Dict, List, Optional, Union

import numpy as np

from .bundle import Bundle
from .errors import ScanError
from .face import Face, Pose
from .image import ImageInput, load_image, prepare
from .mesh import Mesh
from .options import PredictorOptions
from .stages import Detector, FaceFit, Landmarker, SkullDecoder, SkullRegressor

STAGES = ("decode", "detector", "landmarker", "face_fit", "skull_regressor", "skull_decoder")


class Predictor:
    """Use :meth:`from_bundle`. ``predict(image)`` returns a list of :class:`Face` (empty if none)."""

    def __init__(self, bundle: Bundle, options: Optional[PredictorOptions] = None):
        self.bundle = bundle
        self.options = (options or PredictorOptions()).validate()
        th = bundle.thresholds
        o = self.options
        self.score_threshold = float(o.score_threshold if o.score_threshold is not None
                                     else th.get("detection_score", 0.5))
        self.presence_threshold = float(o.presence_threshold if o.presence_threshold is not None
                                        else th.get("presence", 0.5))
        n = o.num_threads
        det_key = "detector_full" if o.full_range else "detector"
        if det_key not in bundle.models:
            from .errors import BundleError
            raise BundleError(f"{bundle.source}: full_range needs model 'detector_full', which this bundle lacks")
        self.detector = Detector(bundle, n, key=det_key)
        self.landmarker = Landmarker(bundle, n)
        self.face_fit = FaceFit(bundle, n)
        self.skull_regressor = SkullRegressor(bundle, n)
        self.skull_decoder = SkullDecoder(bundle, n)
        self.skull_faces = bundle.arrays["skull_faces"]
        self.skull_parts = bundle.arrays["skull_parts"]
        self.part_names = tuple(bundle.part_names)

    @classmethod
    def from_bundle(cls, path: Union[None, str, os.PathLike, Bundle] = None,
                    options: Optional[PredictorOptions] = None, **option_kwargs: Any) -> "Predictor":
        """Load a bundle (None = the embedded default) and open its sessions.

        Options come as a :class:`PredictorOptions` or as keyword arguments (``max_faces=3``), not both.
        """
        if options is not None and option_kwargs:
            raise TypeError("give either options=PredictorOptions(...) or keyword options, not both")
        if options is None:
            options = PredictorOptions(**option_kwargs)
        bundle = path if isinstance(path, Bundle) else Bundle.load(path)
        return cls(bundle, options)

    # -- photo -----------------------------------------------------------------------------------
    def predict(self, image: ImageInput, timings: Optional[Dict[str, float]] = None) -> List[Face]:
        """Faces in ``image`` (path, encoded bytes, or HxWx3 uint8 RGB array), best score first.

        ``timings``, if given, is filled with seconds per stage (see ``STAGES``) for benchmarking.
        """
        t = time.perf_counter()
        rgb = load_image(image)
        return self.predict_rgb(rgb, timings, _t0=t)

    def predict_rgb(self, rgb: np.ndarray, timings: Optional[Dict[str, float]] = None,
                    _t0: Optional[float] = None) -> List[Face]:
        """Like :meth:`predict` for an already converted ``uint8 [H, W, 3]`` RGB array."""
        tm: Dict[str, float] = timings if timings is not None else {}
        clock = time.perf_counter
        t = _t0 if _t0 is not None else clock()
        graph_image, k = prepare(rgb)
        t = _lap(tm, "decode", t)

        det = self.detector.run(graph_image, self.score_threshold)
        if self.options.max_faces is not None:
            det = det.first(self.options.max_faces)
        t = _lap(tm, "detector", t)
        if len(det) == 0:
            return []

        landmarks, presence = self.landmarker.run(graph_image, det.rois)
        t = _lap(tm, "landmarker", t)
        keep = np.nonzero(presence >= self.presence_threshold)[0]
        if len(keep) == 0:
            return []
        landmarks = landmarks[keep]

        # face_fit runs on the graph image's pixels; translation and scale are mapped back with k below.
        fit = self.face_fit.run(landmarks)
        t = _lap(tm, "face_fit", t)
        coeffs = self.skull_regressor.run(fit["shape"], self.options.sex_value)
        t = _lap(tm, "skull_regressor", t)
        vertices = self.skull_decoder.run(coeffs, fit["jaw"])
        t = _lap(tm, "skull_decoder", t)

        kf = np.float32(k)
        faces = []
        for j, i in enumerate(keep):
            params = {name: np.asarray(fit[name][j], np.float32).reshape(-1) for name in fit}
            if k != 1:  # contract: image-space outputs scaled by k (float32) into original pixels
                params["translation"] = params["translation"] * kf
                params["scale"] = params["scale"] * kf
            faces.append(Face(
                box=det.boxes[i] * kf if k != 1 else det.boxes[i].copy(),
                score=float(det.scores[i]),
                keypoints=det.keypoints[i] * kf if k != 1 else det.keypoints[i].copy(),
                landmarks=landmarks[j] * kf if k != 1 else landmarks[j].copy(),
                presence=float(presence[i]),
                face_params=params,
                skull_coeffs=np.asarray(coeffs[j], np.float32).copy(),
                skull=Mesh(vertices[j], self.skull_faces, self.skull_parts, self.part_names),
                pose=Pose(params["rotation"].copy(), params["translation"].copy(), float(params["scale"][0])),
            ))
        return faces

    # -- scan ------------------------------------------------------------------------------------
    def predict_scan(self, mesh_or_path: Union[str, os.PathLike, Mesh, Any]) -> List[Face]:
        """Skull for a 3D face scan (OBJ/PLY/STL path or :class:`Mesh`, mm, any placement).

        The skull comes back in the scan's own frame and units so it overlays the scan.
        Needs :mod:`cranio.scan_fit` (the face-model fit to a mesh) and the bundle's face model arrays.
        """
        try:
            from . import scan_fit  # written by the face-fit side; optional until it exists
        except ImportError as e:
            raise ScanError(f"scan input is not available in this build (cranio.scan_fit: {e})") from None
        return scan_fit.predict_scan(self, mesh_or_path)


def _lap(tm: Dict[str, float], name: str, t: float) -> float:
    now = time.perf_counter()
    tm[name] = tm.get(name, 0.0) + (now - t)
    return now
