"""Face detector (BlazeFace short or full range): image -> boxes, keypoints, scores, landmarker ROIs."""
from __future__ import annotations

import dataclasses

import numpy as np

from ._base import Stage

#: a full-range detection overlapping a short-range one by more than this IoU is the same face
#: (MediaPipe's own NMS threshold for these detectors)
MERGE_IOU = 0.3


@dataclasses.dataclass
class Detections:
    boxes: np.ndarray      # [N, 4] xmin, ymin, xmax, ymax px
    keypoints: np.ndarray  # [N, 6, 2] px
    scores: np.ndarray     # [N], sorted descending
    rois: np.ndarray       # [N, 2, 3] affine image px -> 192x192 landmarker crop px
    sources: tuple = ()    # [N] model key of the detector that found each face

    def __len__(self) -> int:
        return int(self.scores.shape[0])

    def first(self, n: int) -> "Detections":
        return Detections(self.boxes[:n], self.keypoints[:n], self.scores[:n], self.rois[:n], self.sources[:n])

    def take(self, idx) -> "Detections":
        idx = np.asarray(idx, np.int64)
        return Detections(self.boxes[idx], self.keypoints[idx], self.scores[idx], self.rois[idx],
                          tuple(self.sources[i] for i in idx))


def box_iou(a: np.ndarray, b: np.ndarray) -> float:
    """IoU of two float32 boxes (xmin, ymin, xmax, ymax), in double; 0 for empty boxes. The C++ runtime
    (detector.cc BoxIoU) computes the same expression in the same order."""
    a = [float(v) for v in a]
    b = [float(v) for v in b]
    iw = min(a[2], b[2]) - max(a[0], b[0])
    ih = min(a[3], b[3]) - max(a[1], b[1])
    if iw <= 0.0 or ih <= 0.0:
        return 0.0
    inter = iw * ih
    union = (a[2] - a[0]) * (a[3] - a[1]) + (b[2] - b[0]) * (b[3] - b[1]) - inter
    return inter / union if union > 0.0 else 0.0


def merge_detections(primary: Detections, extra: Detections, iou: float = MERGE_IOU) -> Detections:
    """All of ``primary`` plus the faces of ``extra`` that overlap none of them (IoU <= iou), in
    descending score order (stable: on equal scores primary first, then each list's own order)."""
    add = [j for j in range(len(extra))
           if all(box_iou(extra.boxes[j], primary.boxes[i]) <= iou for i in range(len(primary)))]
    boxes = np.concatenate([primary.boxes, extra.boxes[add]])
    merged = Detections(boxes, np.concatenate([primary.keypoints, extra.keypoints[add]]),
                        np.concatenate([primary.scores, extra.scores[add]]),
                        np.concatenate([primary.rois, extra.rois[add]]),
                        tuple(primary.sources) + tuple(extra.sources[j] for j in add))
    order = sorted(range(len(merged)), key=lambda i: -float(merged.scores[i]))  # sorted() is stable
    return merged.take(order)


class Detector(Stage):
    key = "detector"
    inputs = ("image", "score_threshold")
    outputs = ("boxes", "keypoints", "scores", "rois")

    def run(self, image: np.ndarray, score_threshold: float) -> Detections:
        out = self._run({"image": image, "score_threshold": np.array([score_threshold], np.float32)})
        n = out["scores"].reshape(-1).shape[0]
        return Detections(out["boxes"].reshape(-1, 4), out["keypoints"].reshape(-1, 6, 2),
                          out["scores"].reshape(-1), out["rois"].reshape(-1, 2, 3), (self.key,) * n)
