"""Run the exported vision graphs with onnxruntime the way the runtimes do (tests, evaluation)."""
from __future__ import annotations

from pathlib import Path

import numpy as np

from .export_vision import ort_session


class OnnxFacePipeline:
    """detector(.onnx | _full.onnx) + landmarker.onnx from one folder, contract settings."""

    def __init__(self, folder, full_range: bool = False, threads: int = 1):
        folder = Path(folder)
        self.detector = ort_session(folder / ("detector_full.onnx" if full_range else "detector.onnx"), threads)
        self.landmarker = ort_session(folder / "landmarker.onnx", threads)

    def detect(self, image: np.ndarray, score_threshold: float = 0.5) -> dict[str, np.ndarray]:
        out = self.detector.run(None, {"image": np.ascontiguousarray(image, np.uint8),
                                       "score_threshold": np.array([score_threshold], np.float32)})
        return dict(zip(("boxes", "keypoints", "scores", "rois"), out))

    def landmarks(self, image: np.ndarray, rois: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        return self.landmarks_all(image, rois)[:2]

    def landmarks_all(self, image: np.ndarray, rois: np.ndarray) -> tuple[np.ndarray, ...]:
        """landmarks, presence, landmark_rois, roll_offset, in_image."""
        if len(rois) == 0:  # runtimes skip the landmarker when there are no faces
            return (np.zeros((0, 468, 3), np.float32), np.zeros((0,), np.float32),
                    np.zeros((0, 2, 3), np.float32), np.zeros((0,), np.float32), np.zeros((0,), np.float32))
        return tuple(self.landmarker.run(None, {"image": np.ascontiguousarray(image, np.uint8),
                                                "rois": np.ascontiguousarray(rois, np.float32)}))

    def __call__(self, image: np.ndarray, score_threshold: float = 0.5) -> dict[str, np.ndarray]:
        d = self.detect(image, score_threshold)
        d["landmarks"], d["presence"] = self.landmarks(image, d["rois"])
        return d
