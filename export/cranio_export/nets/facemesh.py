"""MediaPipe Face Mesh (468 3D landmarks, 192x192 input) as torch modules.

`FaceMesh` is the network alone (NHWC float input in [0, 1]; landmarks in crop px and the
face-presence logit out), weights read from the mediapipe==0.10.21 wheel's face_landmark.tflite.
`FaceLandmarker` is the exported graph: it warps each ROI out of the uint8 image (bilinear,
border replicate, as MediaPipe's ImageToTensor), runs the network and maps the landmarks back
to image pixels, z scaled like x and y (MediaPipe's LandmarkProjection).
"""
from __future__ import annotations

import torch
from torch import nn

from . import roi
from .tflite_graph import TfliteGraphNet
from .tflite_weights import model_path, read_tflite

NUM_LANDMARKS = 468
INPUT_SIZE = roi.LANDMARK_INPUT
# MediaPipe face_landmark_landmarks_to_roi: eye outer corners 33 (subject's right) -> 263 (left)
# give the rotation, the landmarks' bounding box the centre and size (x1.5, square on the long side).
ROI_EYE_START, ROI_EYE_END = 33, 263


class FaceMesh(nn.Module):
    """x [N, 192, 192, 3] in [0, 1] -> (landmarks [N, 468, 3] crop px, presence logits [N])."""

    def __init__(self, tflite_path=None):
        super().__init__()
        graph = read_tflite(tflite_path or model_path("landmarker"))
        shp = graph.tensors[graph.inputs[0]].shape
        if tuple(shp) != (1, INPUT_SIZE, INPUT_SIZE, 3):
            raise ValueError(f"{graph.path.name}: input shape {shp}, expected 192x192 RGB")
        self.net = TfliteGraphNet(graph)
        dims = [graph.tensors[i].shape[-1] for i in graph.outputs]
        self._lm_out = dims.index(NUM_LANDMARKS * 3)
        self._flag_out = dims.index(1)

    def forward(self, x: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        outs = self.net(x)
        return (outs[self._lm_out].reshape(-1, NUM_LANDMARKS, 3),
                outs[self._flag_out].reshape(-1))


def unwarp_landmarks(lm_crop: torch.Tensor, rois: torch.Tensor) -> torch.Tensor:
    """Crop-px landmarks [N, 468, 3] -> image px through the inverse ROI affine; z is divided
    by the ROI's crop-per-image scale so it stays in the same pixel scale as x and y."""
    inv = roi.invert_affine(rois)
    xy = roi.apply_affine(inv, lm_crop[..., :2])
    det = inv[:, 0, 0] * inv[:, 1, 1] - inv[:, 0, 1] * inv[:, 1, 0]
    z = lm_crop[..., 2] * torch.sqrt(torch.abs(det))[:, None]
    return torch.cat([xy, z.unsqueeze(-1)], dim=-1)


def landmark_rois(lm_image: torch.Tensor) -> torch.Tensor:
    """The next ROI from landmarks in image px [N, 468, 3], as MediaPipe tracks a face between video
    frames: bounding box of all landmarks, rotation from the eye corners (roi.face_roi_affine rules)."""
    xy = lm_image[..., :2]
    lo = torch.amin(xy, dim=1)
    hi = torch.amax(xy, dim=1)
    boxes = torch.cat([lo, hi], dim=-1)
    eyes = torch.stack([xy[:, ROI_EYE_START], xy[:, ROI_EYE_END]], dim=1)
    return roi.face_roi_affine(boxes, eyes)


def roll_offset_degrees(lm_crop: torch.Tensor) -> torch.Tensor:
    """Signed angle (degrees) of the landmarks' eye line in the crop, i.e. how far the ROI's rotation
    is from the face's roll. Half-angle form 2 atan(dy / (|d| + dx)): exact, no Atan2 in ONNX;
    +-180 only for an eye line pointing straight back, where it degrades to a large finite value."""
    d = lm_crop[:, ROI_EYE_END, :2] - lm_crop[:, ROI_EYE_START, :2]
    norm = torch.sqrt(d[:, 0] * d[:, 0] + d[:, 1] * d[:, 1])
    den = norm + d[:, 0]
    den = den + (den <= 0).to(torch.float32) * 1e-12
    return torch.atan(d[:, 1] / den) * (360.0 / torch.pi)


def in_image_fraction(lm_image: torch.Tensor, h: torch.Tensor, w: torch.Tensor) -> torch.Tensor:
    """Fraction [N] of the landmarks whose (x, y) lie inside the image [0, W] x [0, H]."""
    x, y = lm_image[..., 0], lm_image[..., 1]
    inside = ((x >= 0) & (x <= w) & (y >= 0) & (y <= h)).to(torch.float32)
    # a matmul, not ReduceSum (see blazeface.weighted_nms)
    return (inside @ torch.ones(NUM_LANDMARKS, 1))[:, 0] / float(NUM_LANDMARKS)


class FaceLandmarker(nn.Module):
    """Exported landmarker graph.

    forward(image uint8 [H, W, 3] RGB, rois float32 [N, 2, 3]) ->
      landmarks [N, 468, 3] image px, presence [N] (probability), landmark_rois [N, 2, 3] (the ROI
      the landmarks imply, for a re-crop), roll_offset [N] (degrees between the ROI's rotation and
      the landmarks' eye line), in_image [N] (fraction of landmarks inside the image)."""

    def __init__(self, tflite_path=None):
        super().__init__()
        self.facemesh = FaceMesh(tflite_path)

    def crops(self, image: torch.Tensor, rois: torch.Tensor) -> torch.Tensor:
        """Network input [N, 192, 192, 3] in [0, 1]."""
        # NCHW -> NHWC here and back to NCHW at the network's input: ONNX Runtime cancels the pair
        return (roi.sample_crops(image, roi.invert_affine(rois), INPUT_SIZE, "border") / 255.0).permute(0, 2, 3, 1)

    def forward(self, image: torch.Tensor, rois: torch.Tensor):
        lm, logit = self.facemesh(self.crops(image, rois))
        lm_image = unwarp_landmarks(lm, rois)
        h, w = roi.image_hw(image)
        return (lm_image, torch.sigmoid(logit), landmark_rois(lm_image), roll_offset_degrees(lm),
                in_image_fraction(lm_image, h, w))
