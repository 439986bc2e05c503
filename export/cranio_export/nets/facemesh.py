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


class FaceLandmarker(nn.Module):
    """Exported landmarker graph.

    forward(image uint8 [H, W, 3] RGB, rois float32 [N, 2, 3]) ->
      landmarks [N, 468, 3] image px, presence [N] (probability)."""

    def __init__(self, tflite_path=None):
        super().__init__()
        self.facemesh = FaceMesh(tflite_path)

    def crops(self, image: torch.Tensor, rois: torch.Tensor) -> torch.Tensor:
        """Network input [N, 192, 192, 3] in [0, 1]."""
        h, w = roi.image_hw(image)
        c = roi.warp_crops(roi.to_nchw_float(image), roi.invert_affine(rois), INPUT_SIZE, h, w, "border")
        return (c / 255.0).permute(0, 2, 3, 1)

    def forward(self, image: torch.Tensor, rois: torch.Tensor):
        lm, logit = self.facemesh(self.crops(image, rois))
        return unwarp_landmarks(lm, rois), torch.sigmoid(logit)
