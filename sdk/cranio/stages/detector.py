"""Face detector (BlazeFace short or full range): image -> boxes, keypoints, scores, landmarker ROIs."""
from __future__ import annotations

import dataclasses

import numpy as np

from ._base import Stage


@dataclasses.dataclass
class Detections:
    boxes: np.ndarray      # [N, 4] xmin, ymin, xmax, ymax px
    keypoints: np.ndarray  # [N, 6, 2] px
    scores: np.ndarray     # [N], sorted descending
    rois: np.ndarray       # [N, 2, 3] affine image px -> 192x192 landmarker crop px

    def __len__(self) -> int:
        return int(self.scores.shape[0])

    def first(self, n: int) -> "Detections":
        return Detections(self.boxes[:n], self.keypoints[:n], self.scores[:n], self.rois[:n])


class Detector(Stage):
    key = "detector"
    inputs = ("image", "score_threshold")
    outputs = ("boxes", "keypoints", "scores", "rois")

    def run(self, image: np.ndarray, score_threshold: float) -> Detections:
        out = self._run({"image": image, "score_threshold": np.array([score_threshold], np.float32)})
        return Detections(out["boxes"].reshape(-1, 4), out["keypoints"].reshape(-1, 6, 2),
                          out["scores"].reshape(-1), out["rois"].reshape(-1, 2, 3))
