"""MediaPipe BlazeFace face detector (short and full range) as torch modules.

`BlazeFace` is the network alone (NHWC float input in [-1, 1], raw regressors and score
logits out), with weights read from the tflite files of the mediapipe==0.10.21 wheel
(short range and the sparse full-range model).
`FaceDetector` is the whole detector graph that is exported to ONNX: uint8 image in,
letterbox + normalisation, network, anchor decoding, MediaPipe's weighted non-maximum
suppression (ONNX NonMaxSuppression + score-weighted blending), results in image pixels,
plus the landmarker ROI affine of each face.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import torch
from torch import nn

from . import roi
from .tflite_graph import TfliteGraphNet
from .tflite_weights import model_path, read_tflite

NMS_IOU = 0.3            # MediaPipe min_suppression_threshold
MAX_DETECTIONS = 100     # fixed cap on faces the graph returns
SCORE_CLIP = 100.0       # MediaPipe score_clipping_thresh
NUM_KEYPOINTS = 6


@dataclass(frozen=True)
class DetectorConfig:
    key: str                # manifest key / model file key
    input_size: int
    strides: tuple[int, ...]
    interpolated_scale_aspect_ratio: float
    description: str


# From mediapipe/modules/face_detection/face_detection_{short,full}_range*.pbtxt.
SHORT_RANGE = DetectorConfig("detector", 128, (8, 16, 16, 16), 1.0,
                             "BlazeFace short range (faces within ~2 m), 128x128 input")
FULL_RANGE = DetectorConfig("detector_full", 192, (4,), 0.0,
                            "BlazeFace full range, sparse (small and distant faces, ~5 m), 192x192 input")
CONFIGS = {c.key: c for c in (SHORT_RANGE, FULL_RANGE)}


def ssd_anchors(cfg: DetectorConfig) -> np.ndarray:
    """Anchor centres [M, 2] (x, y in [0, 1]), MediaPipe SsdAnchorsCalculator with
    fixed_anchor_size (width = height = 1, so only centres matter) and offset 0.5.
    Consecutive layers with equal stride share one feature map."""
    out = []
    i, n = 0, len(cfg.strides)
    while i < n:
        j, per_cell = i, 0
        while j < n and cfg.strides[j] == cfg.strides[i]:
            per_cell += 1 + (1 if cfg.interpolated_scale_aspect_ratio > 0 else 0)
            j += 1
        fm = int(np.ceil(cfg.input_size / cfg.strides[i]))
        for y in range(fm):
            for x in range(fm):
                out.extend([((x + 0.5) / fm, (y + 0.5) / fm)] * per_cell)
        i = j
    return np.asarray(out, dtype=np.float32)


class BlazeFace(nn.Module):
    """The BlazeFace network: x [1, S, S, 3] in [-1, 1] -> (regressors [1, M, 16], logits [1, M])."""

    def __init__(self, cfg: DetectorConfig = SHORT_RANGE, tflite_path=None):
        super().__init__()
        self.cfg = cfg
        graph = read_tflite(tflite_path or model_path(cfg.key))
        shp = graph.tensors[graph.inputs[0]].shape
        if tuple(shp) != (1, cfg.input_size, cfg.input_size, 3):
            raise ValueError(f"{graph.path.name}: input shape {shp}, expected {cfg.input_size}^2 RGB")
        self.net = TfliteGraphNet(graph)
        dims = [graph.tensors[i].shape[-1] for i in graph.outputs]
        self._reg_out = dims.index(4 + 2 * NUM_KEYPOINTS)
        self._cls_out = dims.index(1)

    def forward(self, x: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        outs = self.net(x)
        return outs[self._reg_out], outs[self._cls_out][..., 0]


def _iou_matrix(a: torch.Tensor, b: torch.Tensor) -> torch.Tensor:
    """IoU [K, M] of boxes a [K, 4] and b [M, 4] (xmin, ymin, xmax, ymax); 0 for empty boxes. x and y
    together ([K, 2, M], b transposed: the broadcast runs along M, not along a 2-float innermost axis),
    the same float operations as coordinate by coordinate."""
    bt = b.t()  # [4, M]
    wh = (torch.minimum(a[:, 2:4, None], bt[None, 2:4]) - torch.maximum(a[:, 0:2, None], bt[None, 0:2])).clamp(min=0)
    inter = wh[:, 0] * wh[:, 1]
    da, db = a[:, 2:4] - a[:, 0:2], bt[2:4] - bt[0:2]
    area_a = da[:, 0:1] * da[:, 1:2]  # [K, 1]
    area_b = db[0:1] * db[1:2]  # [1, M]
    union = area_a + area_b - inter
    valid = (area_a > 0) & (area_b > 0) & (union > 0)
    v = valid.to(torch.float32)
    return v * inter / (union * v + (1.0 - v))


class _NonMaxSuppression(torch.autograd.Function):
    """Hard NMS with ONNX NonMaxSuppression semantics (as onnxruntime implements it):
    candidates with score > threshold, visited by descending score, a box is dropped when
    its IoU with an already selected box is > iou. Returns selected indices [K] (int64)."""

    @staticmethod
    def forward(ctx, boxes, scores, max_out, iou, score_threshold):  # boxes [1,M,4], scores [1,1,M]
        b, s = boxes[0], scores[0, 0]
        order = torch.argsort(-s, stable=True)
        order = order[s[order] > score_threshold[0]]
        keep = []
        while order.numel() > 0 and len(keep) < int(max_out[0]):
            i = order[0]
            keep.append(int(i))
            rest = order[1:]
            if rest.numel() == 0:
                break
            ov = _iou_matrix(b[i][None], b[rest])[0]
            order = rest[ov <= iou[0]]
        k = torch.tensor(keep, dtype=torch.int64)
        return torch.stack([torch.zeros_like(k), torch.zeros_like(k), k], dim=1)

    @staticmethod
    def symbolic(g, boxes, scores, max_out, iou, score_threshold):
        return g.op("NonMaxSuppression", boxes, scores, max_out, iou, score_threshold,
                    center_point_box_i=0)


def weighted_nms(boxes: torch.Tensor, coords: torch.Tensor, scores: torch.Tensor,
                 score_threshold: torch.Tensor, iou: float = NMS_IOU,
                 max_detections: int = MAX_DETECTIONS) -> tuple[torch.Tensor, torch.Tensor]:
    """MediaPipe's WeightedNonMaxSuppression, expressed as ONNX NMS + blending.

    Selection equals hard NMS; each kept detection's coordinates become the score-weighted
    mean over the candidates it absorbs (IoU > iou and not absorbed by a higher-scored kept
    detection); its score stays the top candidate's. Returns (blended coords [K, C],
    scores [K]) sorted by descending score. (The blend runs over all anchors, non-candidates
    weighted 0: picking the candidates first would change the matmul's summation order, and so the
    detections' last bits and the landmarks of their ROIs by up to ~5e-4 px.)"""
    sel = _NonMaxSuppression.apply(
        boxes.unsqueeze(0), scores.reshape(1, 1, -1),
        torch.tensor([max_detections], dtype=torch.int64),
        torch.tensor([iou], dtype=torch.float32), score_threshold)[:, 2]
    cand = (scores > score_threshold).to(torch.float32)
    member = (_iou_matrix(boxes.index_select(0, sel), boxes) > iou).to(torch.float32) * cand[None, :]
    # a kept detection always belongs to its own cluster (guards degenerate zero-area boxes,
    # whose IoU is 0, against a 0/0)
    own = (torch.arange(boxes.shape[0])[None, :] == sel[:, None]).to(torch.float32)
    member = torch.maximum(member, own)
    claimed_before = torch.cumsum(member, dim=0) - member
    weights = member * (claimed_before == 0).to(torch.float32) * scores[None, :]
    # sums as matmuls: onnxruntime's ReduceSum mis-shapes empty inputs (N = 0)
    total = weights @ torch.ones(weights.shape[1], 1)
    blended = (weights @ coords) / total
    return blended, scores.index_select(0, sel)


class FaceDetector(nn.Module):
    """Exported detector graph.

    forward(image uint8 [H, W, 3] RGB, score_threshold float32 [1]) ->
      boxes [N, 4] (xmin, ymin, xmax, ymax px), keypoints [N, 6, 2] px (MediaPipe order),
      scores [N] (descending), rois [N, 2, 3] (image px -> 192x192 landmarker crop px)."""

    def __init__(self, cfg: DetectorConfig = SHORT_RANGE, tflite_path=None):
        super().__init__()
        self.cfg = cfg
        self.blazeface = BlazeFace(cfg, tflite_path)
        self.register_buffer("anchors", torch.from_numpy(ssd_anchors(cfg)), persistent=False)
        # [M, 16] anchor centres in crop px under the x, y columns of the centre and the 6 keypoints, 0 under the size
        px = ssd_anchors(cfg) * np.float32(cfg.input_size)
        rows = np.concatenate([px, np.zeros_like(px), np.tile(px, NUM_KEYPOINTS)], axis=1)
        self.register_buffer("anchor_rows", torch.from_numpy(rows), persistent=False)

    def preprocess(self, image: torch.Tensor):
        """Letterboxed network input [1, S, S, 3] in [-1, 1] and the letterbox's inverse [1, 2, 3] (input px -> image px)."""
        h, w = roi.image_hw(image)
        s = self.cfg.input_size
        inv = roi.letterbox_inverse(h, w, s)
        crop = roi.sample_crops(image, inv, s, "zeros", axis_aligned=True)  # the letterbox has no rotation
        return (crop / 127.5 - 1.0).permute(0, 2, 3, 1), inv

    def decode(self, raw: torch.Tensor, inv: torch.Tensor) -> torch.Tensor:
        """Raw regressors [M, 16] -> [M, 16] image px: xmin, ymin, xmax, ymax, 6 x (x, y); inv: the letterbox's
        inverse [1, 2, 3]."""
        inv = inv[0]
        # one [M, 16] sum with the anchors tiled to the centre and keypoint columns (0 under the box size): the
        # same sums as centre = raw[:, :2] + anchor, keypoints = raw[:, 4:] + anchor, and flat rows rather than
        # [M, 6, 2] + [M, 1, 2] (ONNX Runtime broadcasts a 2-float innermost axis row by row, issue #13)
        t = raw + self.anchor_rows
        centre, half = t[:, 0:2], t[:, 2:4] * 0.5
        pts = torch.cat([centre - half, centre + half, t[:, 4:]], dim=1)  # crop px
        return pts * inv[0, 0] + inv[:, 2].repeat(2 + NUM_KEYPOINTS)  # letterbox is scale + translation only

    def forward(self, image: torch.Tensor, score_threshold: torch.Tensor):
        x, inv = self.preprocess(image)
        raw, logits = self.blazeface(x)
        scores = torch.sigmoid(logits[0].clamp(-SCORE_CLIP, SCORE_CLIP))
        coords = self.decode(raw[0], inv)
        det, det_scores = weighted_nms(coords[:, :4], coords, scores, score_threshold)
        boxes = det[:, :4]
        keypoints = det[:, 4:].reshape(-1, NUM_KEYPOINTS, 2)
        return boxes, keypoints, det_scores, roi.face_roi_affine(boxes, keypoints)
