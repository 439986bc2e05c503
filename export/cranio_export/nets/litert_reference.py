"""The original MediaPipe face pipeline, run through the LiteRT interpreter (reference only).

This is the yardstick for the torch ports and the ONNX graphs. It follows MediaPipe's own
calculators, written independently of the torch code (normalised rects, not affines):
ImageToTensor letterbox, TensorsToDetections decoding, WeightedNonMaxSuppression (the loop
form), DetectionLetterboxRemoval, DetectionsToRects + RectTransformation (ROI), ImageToTensor
on the rotated rect and LandmarkProjection. Crops are sampled with float bilinear
interpolation where MediaPipe's OpenCV path samples (destination pixel index -> source pixel
index through the rect's matrix, roi.warp_crops), so they are the same crops the ONNX graphs
take (MediaPipe's cv::warpAffine also rounds the weights to 1/32 px).

Deviation kept on purpose, to match the ONNX NonMaxSuppression semantics: candidates need
score > threshold (MediaPipe: >=); irrelevant except at exact equality.
"""
from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from .blazeface import CONFIGS, NMS_IOU, SCORE_CLIP, ssd_anchors
from .tflite_weights import model_path

LANDMARK_SIZE = 192
ROI_SCALE = 1.5


class LiteRTModel:
    """A tflite model in the LiteRT interpreter (1 thread); outputs in file order."""

    def __init__(self, key: str, num_threads: int = 1, path=None):
        from ai_edge_litert.interpreter import Interpreter
        self.key = key
        self.interp = Interpreter(model_path=str(path or model_path(key)), num_threads=num_threads)
        self.interp.allocate_tensors()
        self.inp = self.interp.get_input_details()[0]
        self.ins = self.interp.get_input_details()
        self.outs = self.interp.get_output_details()

    def run(self, feeds: dict[str, np.ndarray]) -> dict[str, np.ndarray]:
        """One call with named inputs (batch 1) -> named outputs."""
        for d in self.ins:
            self.interp.set_tensor(d["index"], np.asarray(feeds[d["name"]], np.float32))
        self.interp.invoke()
        return {d["name"]: self.interp.get_tensor(d["index"]).copy() for d in self.outs}

    @property
    def input_size(self) -> int:
        return int(self.inp["shape"][1])

    def __call__(self, x: np.ndarray) -> list[np.ndarray]:
        """x [B, S, S, 3] float32 (one interpreter call per batch item)."""
        x = np.asarray(x, np.float32)
        res = [[] for _ in self.outs]
        for item in x:
            self.interp.set_tensor(self.inp["index"], item[None])
            self.interp.invoke()
            for k, od in enumerate(self.outs):
                res[k].append(self.interp.get_tensor(od["index"]).copy())
        return [np.concatenate(r, 0) for r in res]


# LiteRT cannot run the attention mesh's MediaPipe custom ops; its builtin-op parts run as two
# sub-models cut out of the same file: the backbone (input -> mesh, face flag and the feature map the
# custom ops crop) and the refinement heads (the three cropped feature maps -> lips, eyes, irises).
ATTENTION_SPLITS = {
    "backbone": (["input_1"], ["output_mesh", "conv_faceflag", "p_re_lu_3"]),
    "heads": (["transform_tensor_bilinear_v2", "transform_tensor_bilinear_v2_1", "transform_tensor_bilinear_v2_2"],
              ["conv_lips", "conv_left_eye", "conv_right_eye", "conv_left_iris", "conv_right_iris"]),
}


def tflite_submodel(src, inputs: list[str], outputs: list[str], dst) -> None:
    """Write the part of a tflite model that computes `outputs` from `inputs` (tensor names):
    the operators they need, nothing else changed (weights, tensors and op options as in src)."""
    import flatbuffers
    from ai_edge_litert import schema_py_generated as S
    buf = open(src, "rb").read()
    model = S.ModelT.InitFromPackedBuf(buf, 0)
    g = model.subgraphs[0]
    names = {t.name.decode(): i for i, t in enumerate(g.tensors)}
    producer = {int(o): k for k, op in enumerate(g.operators) for o in op.outputs}
    stop = {names[n] for n in inputs}
    need, seen, stack = set(), set(), [names[n] for n in outputs]
    while stack:
        t = stack.pop()
        if t in seen or t in stop or t not in producer:
            continue
        seen.add(t)
        need.add(producer[t])
        stack.extend(int(i) for i in g.operators[producer[t]].inputs if i >= 0)
    g.operators = [g.operators[k] for k in sorted(need)]
    g.inputs = np.array([names[n] for n in inputs], np.int32)
    g.outputs = np.array([names[n] for n in outputs], np.int32)
    b = flatbuffers.Builder(0)
    b.Finish(model.Pack(b), file_identifier=b"TFL3")
    with open(dst, "wb") as f:
        f.write(b.Output())


def attention_litert_parts(folder) -> dict[str, "LiteRTModel"]:
    """The attention mesh's backbone and heads sub-models (ATTENTION_SPLITS) in LiteRT."""
    from pathlib import Path
    src = model_path("landmarker_attention")
    out = {}
    for name, (ins, outs) in ATTENTION_SPLITS.items():
        dst = Path(folder) / f"attention_{name}.tflite"
        tflite_submodel(src, ins, outs, dst)
        out[name] = LiteRTModel("landmarker_attention", path=dst)
    return out


def bilinear_sample(image: np.ndarray, pts: np.ndarray, border: str) -> np.ndarray:
    """Sample an [H, W, C] image at points [..., 2] (x, y in pixel-corner px), float32 maths.
    border: 'zeros' (outside pixels are 0) or 'replicate' (coordinates clamped to the edge)."""
    img = image.astype(np.float32)
    h, w = img.shape[:2]
    x = pts[..., 0].astype(np.float32) - np.float32(0.5)
    y = pts[..., 1].astype(np.float32) - np.float32(0.5)
    if border == "replicate":
        x = np.clip(x, 0, w - 1)
        y = np.clip(y, 0, h - 1)
    x0 = np.floor(x)
    y0 = np.floor(y)
    fx, fy = x - x0, y - y0
    x0, y0 = x0.astype(np.int64), y0.astype(np.int64)
    out = np.zeros(pts.shape[:-1] + (img.shape[2],), np.float32)
    for dy, wy in ((0, 1 - fy), (1, fy)):
        for dx, wx in ((0, 1 - fx), (1, fx)):
            xi, yi = x0 + dx, y0 + dy
            inside = (xi >= 0) & (xi < w) & (yi >= 0) & (yi < h)
            v = img[np.clip(yi, 0, h - 1), np.clip(xi, 0, w - 1)]
            out += (wy * wx * inside)[..., None] * v
    return out


def _centres(size: int) -> np.ndarray:
    c = np.arange(size, dtype=np.float64) + 0.5
    xx, yy = np.meshgrid(c, c)
    return np.stack([xx, yy], -1)


@dataclass
class Detection:
    box: np.ndarray        # [4] xmin, ymin, xmax, ymax (normalised image coords)
    keypoints: np.ndarray  # [6, 2] normalised image coords
    score: float


@dataclass
class Rect:
    """MediaPipe NormalizedRect."""
    x_center: float
    y_center: float
    width: float
    height: float
    rotation: float


def _iou(a: np.ndarray, b: np.ndarray) -> float:
    ix = max(0.0, min(a[2], b[2]) - max(a[0], b[0]))
    iy = max(0.0, min(a[3], b[3]) - max(a[1], b[1]))
    inter = ix * iy
    union = (a[2] - a[0]) * (a[3] - a[1]) + (b[2] - b[0]) * (b[3] - b[1]) - inter
    return inter / union if union > 0 else 0.0


def weighted_nms(dets: list[Detection], iou: float = NMS_IOU) -> list[Detection]:
    """MediaPipe NonMaxSuppressionCalculator, algorithm WEIGHTED."""
    remaining = sorted(dets, key=lambda d: -d.score)
    out = []
    while remaining:
        top = remaining[0]
        cluster = [d for d in remaining if _iou(d.box, top.box) > iou]
        remaining = [d for d in remaining if not _iou(d.box, top.box) > iou]
        wsum = sum(d.score for d in cluster)
        box = sum(d.score * d.box for d in cluster) / wsum
        kps = sum(d.score * d.keypoints for d in cluster) / wsum
        out.append(Detection(box, kps, top.score))
    return out


class ReferencePipeline:
    """MediaPipe face detection + face mesh through LiteRT, per image."""

    def __init__(self, detector: str = "detector", num_threads: int = 1):
        self.cfg = CONFIGS[detector]
        self.det = LiteRTModel(detector, num_threads)
        self.mesh = LiteRTModel("landmarker", num_threads)
        self.anchors = ssd_anchors(self.cfg).astype(np.float64)

    # ---- detection
    def letterbox_input(self, image: np.ndarray):
        h, w = image.shape[:2]
        s = self.cfg.input_size
        side = max(h, w)
        pts = (_centres(s) - 0.5) / s * side + np.array([(w - side) / 2, (h - side) / 2]) + 0.5
        x = bilinear_sample(image, pts, "zeros") / np.float32(127.5) - np.float32(1.0)
        pad_x = (side - w) / 2 / side  # MediaPipe letterbox padding (normalised, per side)
        pad_y = (side - h) / 2 / side
        return x[None].astype(np.float32), (pad_x, pad_y)

    def detect(self, image: np.ndarray, score_threshold: float = 0.5) -> list[Detection]:
        h, w = image.shape[:2]
        x, (pad_x, pad_y) = self.letterbox_input(image)
        outs = self.det(x)
        reg = next(o for o in outs if o.shape[-1] == 16)[0].astype(np.float64)
        logit = next(o for o in outs if o.shape[-1] == 1)[0, :, 0].astype(np.float64)
        score = 1 / (1 + np.exp(-np.clip(logit, -SCORE_CLIP, SCORE_CLIP)))
        s = self.cfg.input_size
        dets = []
        for i in np.nonzero(score > score_threshold)[0]:
            r, (ax, ay) = reg[i], self.anchors[i]
            cx, cy = r[0] / s + ax, r[1] / s + ay
            bw, bh = r[2] / s, r[3] / s
            box = np.array([cx - bw / 2, cy - bh / 2, cx + bw / 2, cy + bh / 2])
            kps = r[4:].reshape(6, 2) / s + np.array([ax, ay])
            dets.append(Detection(box, kps, float(score[i])))
        dets = weighted_nms(dets)
        # DetectionLetterboxRemoval
        sx, sy = 1 - 2 * pad_x, 1 - 2 * pad_y
        for d in dets:
            d.box = (d.box - np.array([pad_x, pad_y, pad_x, pad_y])) / np.array([sx, sy, sx, sy])
            d.keypoints = (d.keypoints - np.array([pad_x, pad_y])) / np.array([sx, sy])
        return dets

    # ---- ROI and landmarks
    @staticmethod
    def roi(d: Detection, h: int, w: int) -> Rect:
        """DetectionsToRects (rotation from keypoints 0 -> 1) + RectTransformation (1.5, square_long)."""
        x0, y0 = d.keypoints[0, 0] * w, d.keypoints[0, 1] * h
        x1, y1 = d.keypoints[1, 0] * w, d.keypoints[1, 1] * h
        rot = 0.0 - math.atan2(-(y1 - y0), x1 - x0)
        rot = rot - 2 * math.pi * math.floor((rot + math.pi) / (2 * math.pi))
        bw, bh = d.box[2] - d.box[0], d.box[3] - d.box[1]
        long_side = max(bw * w, bh * h)
        return Rect((d.box[0] + d.box[2]) / 2, (d.box[1] + d.box[3]) / 2,
                    long_side / w * ROI_SCALE, long_side / h * ROI_SCALE, rot)

    @staticmethod
    def rect_points(rect: Rect, h: int, w: int, uv: np.ndarray) -> np.ndarray:
        """Crop coordinates uv [..., 2] in [0, 1] -> image px, for a rotated rect."""
        c, s = math.cos(rect.rotation), math.sin(rect.rotation)
        dx = (uv[..., 0] - 0.5) * rect.width * w
        dy = (uv[..., 1] - 0.5) * rect.height * h
        return np.stack([rect.x_center * w + c * dx - s * dy,
                         rect.y_center * h + s * dx + c * dy], -1)

    def landmark_input(self, image: np.ndarray, rect: Rect) -> np.ndarray:
        h, w = image.shape[:2]
        pts = self.rect_points(rect, h, w, (_centres(LANDMARK_SIZE) - 0.5) / LANDMARK_SIZE) + 0.5
        return (bilinear_sample(image, pts, "replicate") / np.float32(255.0))[None].astype(np.float32)

    def landmarks(self, image: np.ndarray, rect: Rect) -> tuple[np.ndarray, float]:
        """[468, 3] image px and presence probability (LandmarkProjection)."""
        h, w = image.shape[:2]
        outs = self.mesh(self.landmark_input(image, rect))
        raw = next(o for o in outs if o.size == 1404).reshape(468, 3).astype(np.float64)
        flag = float(next(o for o in outs if o.size == 1).reshape(()))
        xy = self.rect_points(rect, h, w, raw[:, :2] / LANDMARK_SIZE)
        z = raw[:, 2] / LANDMARK_SIZE * rect.width * w
        return np.concatenate([xy, z[:, None]], 1), 1 / (1 + math.exp(-flag))

    def __call__(self, image: np.ndarray, score_threshold: float = 0.5):
        """List of dicts with box/keypoints (px), score, rect, landmarks (px), presence."""
        h, w = image.shape[:2]
        res = []
        for d in self.detect(image, score_threshold):
            rect = self.roi(d, h, w)
            lm, pres = self.landmarks(image, rect)
            res.append(dict(box=d.box * np.array([w, h, w, h]), keypoints=d.keypoints * np.array([w, h]),
                            score=d.score, rect=rect, landmarks=lm, presence=pres))
        return res


def rect_to_affine(rect: Rect, h: int, w: int) -> np.ndarray:
    """The contract's ROI affine [2, 3] (image px -> 192 crop px) of a MediaPipe rect."""
    c, s = math.cos(rect.rotation), math.sin(rect.rotation)
    side = rect.width * w
    k = LANDMARK_SIZE / side
    lin = k * np.array([[c, s], [-s, c]])
    ctr = np.array([rect.x_center * w, rect.y_center * h])
    return np.concatenate([lin, (LANDMARK_SIZE / 2 - lin @ ctr)[:, None]], 1).astype(np.float32)
