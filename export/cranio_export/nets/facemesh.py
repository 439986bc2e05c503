"""MediaPipe Face Mesh (468 3D landmarks, or 478 with the attention mesh; 192x192 input) as torch modules.

`FaceMesh` is the network alone (NHWC float input in [0, 1]; landmarks in crop px and the
face-presence logit out), weights read from the mediapipe==0.10.21 wheel's face_landmark.tflite.
`AttentionFaceMesh` is face_landmark_with_attention.tflite with MediaPipe's LandmarksRefinementCalculator
(tensors_to_face_landmarks_with_attention.pbtxt): 478 points, the first 468 the same topology.
`FaceLandmarker` is the exported graph: it warps each ROI out of the uint8 image (bilinear,
border replicate, as MediaPipe's ImageToTensor), runs the network and maps the landmarks back
to image pixels, z scaled like x and y (MediaPipe's LandmarkProjection).
"""
from __future__ import annotations

import numpy as np
import torch
from torch import nn

from . import roi
from .tflite_graph import TfliteGraphNet
from .tflite_weights import model_path, read_tflite

NUM_LANDMARKS = 468
NUM_REFINED = 478
# MediaPipe's refined order: points 468-472 are the iris (centre, then 4 on the contour) of the eye
# around 33/133 (the subject's right eye), 473-477 that of the eye around 263/362 (subject's left)
IRIS_RANGES = ((468, 473), (473, 478))

# tensors_to_face_landmarks_with_attention.pbtxt: each refinement head's points go to these mesh
# indices (x, y only; z stays the mesh's); the iris points are appended with z = the mean mesh z of
# the eye contour (the first 16 indices of the eye's map)
LIPS_MAP = [61, 146, 91, 181, 84, 17, 314, 405, 321, 375, 291, 185, 40, 39, 37, 0, 267, 269, 270, 409,
            78, 95, 88, 178, 87, 14, 317, 402, 318, 324, 308, 191, 80, 81, 82, 13, 312, 311, 310, 415,
            76, 77, 90, 180, 85, 16, 315, 404, 320, 307, 306, 184, 74, 73, 72, 11, 302, 303, 304, 408,
            62, 96, 89, 179, 86, 15, 316, 403, 319, 325, 292, 183, 42, 41, 38, 12, 268, 271, 272, 407]
LEFT_EYE_MAP = [33, 7, 163, 144, 145, 153, 154, 155, 133, 246, 161, 160, 159, 158, 157, 173,
                130, 25, 110, 24, 23, 22, 26, 112, 243, 247, 30, 29, 27, 28, 56, 190,
                226, 31, 228, 229, 230, 231, 232, 233, 244, 113, 225, 224, 223, 222, 221, 189,
                35, 124, 46, 53, 52, 65, 143, 111, 117, 118, 119, 120, 121, 128, 245,
                156, 70, 63, 105, 66, 107, 55, 193]
RIGHT_EYE_MAP = [263, 249, 390, 373, 374, 380, 381, 382, 362, 466, 388, 387, 386, 385, 384, 398,
                 359, 255, 339, 254, 253, 252, 256, 341, 463, 467, 260, 259, 257, 258, 286, 414,
                 446, 261, 448, 449, 450, 451, 452, 453, 464, 342, 445, 444, 443, 442, 441, 413,
                 265, 353, 276, 283, 282, 295, 372, 340, 346, 347, 348, 349, 350, 357, 465,
                 383, 300, 293, 334, 296, 336, 285, 417]
EYE_CONTOUR = 16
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


class AttentionFaceMesh(nn.Module):
    """x [N, 192, 192, 3] in [0, 1] -> (refined landmarks [N, 478, 3] crop px, presence logits [N]).

    MediaPipe's LandmarksRefinementCalculator in one gather: the network's heads are concatenated
    (mesh, lips, left eye, right eye, left iris, right iris; x, y) and each of the 478 outputs takes
    the last head that writes it, in the calculator's order (mesh, lips, eyes, irises)."""

    HEADS = (("output_mesh_identity", 468, 3), ("output_lips", 80, 2), ("output_left_eye", 71, 2),
             ("output_right_eye", 71, 2), ("output_left_iris", 5, 2), ("output_right_iris", 5, 2))

    def __init__(self, tflite_path=None):
        super().__init__()
        graph = read_tflite(tflite_path or model_path("landmarker_attention"))
        shp = graph.tensors[graph.inputs[0]].shape
        if tuple(shp) != (1, INPUT_SIZE, INPUT_SIZE, 3):
            raise ValueError(f"{graph.path.name}: input shape {shp}, expected 192x192 RGB")
        self.net = TfliteGraphNet(graph)
        names = [graph.tensors[i].name for i in graph.outputs]
        try:
            self._heads = [names.index(h) for h, _, _ in self.HEADS]
            self._flag_out = names.index("conv_faceflag")
        except ValueError:
            raise ValueError(f"{graph.path.name}: outputs {names}, expected the attention mesh's") from None
        for (h, n, d), i in zip(self.HEADS, self._heads):
            if graph.tensors[graph.outputs[i]].shape[-1] != n * d:
                raise ValueError(f"{graph.path.name}: output {h} has shape {graph.tensors[graph.outputs[i]].shape}")
        src = np.arange(NUM_REFINED, dtype=np.int64)  # index into the concatenated (x, y) points
        offset = NUM_LANDMARKS
        for mapping in (LIPS_MAP, LEFT_EYE_MAP, RIGHT_EYE_MAP, list(range(468, 473)), list(range(473, 478))):
            src[mapping] = offset + np.arange(len(mapping))
            offset += len(mapping)
        self.register_buffer("xy_src", torch.from_numpy(src), persistent=False)
        self.register_buffer("left_contour", torch.tensor(LEFT_EYE_MAP[:EYE_CONTOUR]), persistent=False)
        self.register_buffer("right_contour", torch.tensor(RIGHT_EYE_MAP[:EYE_CONTOUR]), persistent=False)

    def forward(self, x: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        outs = self.net(x)
        n = x.shape[0]
        mesh = outs[self._heads[0]].reshape(n, NUM_LANDMARKS, 3)
        xy = torch.cat([mesh[..., :2]] + [outs[i].reshape(n, -1, 2) for i in self._heads[1:]], dim=1)
        xy = xy.index_select(1, self.xy_src)
        z = mesh[..., 2]
        # iris z: mean of the eye contour's mesh z (MediaPipe sums in double; float32 here)
        zl = z.index_select(1, self.left_contour).mean(dim=1, keepdim=True).expand(-1, 5)
        zr = z.index_select(1, self.right_contour).mean(dim=1, keepdim=True).expand(-1, 5)
        z = torch.cat([z, zl, zr], dim=1)
        return torch.cat([xy, z.unsqueeze(-1)], dim=-1), outs[self._flag_out].reshape(-1)


# The landmark geometry below works on [N, 3, P] (x, y, z rows; P = 468 or 478): each operation then
# broadcasts along the P points, not along a 2- or 3-float innermost axis (which ONNX Runtime broadcasts
# row by row), and x and y share one operation each (fewer ONNX nodes, issue #13). The float operations are
# those of the point-by-point formulas.

def _unwarp_rows(rows: torch.Tensor, inv: torch.Tensor) -> torch.Tensor:
    """Crop-px landmark rows [N, 3, P] -> image px rows [N, 3, P] through inv = A^-1 [N, 2, 3]; z is
    divided by the ROI's crop-per-image scale (multiplied by sqrt |det A^-1|), in the pixel scale of x, y."""
    x, y, z = rows.split(1, dim=1)
    c0, c1, c2 = inv.split(1, dim=2)  # [N, 2, 1]: the columns of A^-1
    xy = c0 * x + c1 * y + c2
    p, q, r, s = inv[:, :, 0:2].reshape(-1, 4).split(1, dim=1)
    det = p * s - q * r  # [N, 1]
    return torch.cat([xy, z * torch.sqrt(torch.abs(det)).unsqueeze(-1)], dim=1)


def unwarp_landmarks(lm_crop: torch.Tensor, rois: torch.Tensor) -> torch.Tensor:
    """Crop-px landmarks [N, P, 3] -> image px through the inverse ROI affine; z is divided
    by the ROI's crop-per-image scale so it stays in the same pixel scale as x and y."""
    return _unwarp_rows(lm_crop.transpose(1, 2), roi.invert_affine(rois)).transpose(1, 2)


def _landmark_rois_rows(rows: torch.Tensor) -> torch.Tensor:
    xy = rows[:, 0:2]  # [N, 2, P]
    boxes = torch.cat([torch.amin(xy, dim=2), torch.amax(xy, dim=2)], dim=-1)
    eyes = xy[:, :, [ROI_EYE_START, ROI_EYE_END]].transpose(1, 2)  # [N, 2 points, 2]
    return roi.face_roi_affine(boxes, eyes)


def landmark_rois(lm_image: torch.Tensor) -> torch.Tensor:
    """The next ROI from landmarks in image px [N, P, 3] (468 or the refined 478, as MediaPipe), as MediaPipe tracks a face between video
    frames: bounding box of all landmarks, rotation from the eye corners (roi.face_roi_affine rules)."""
    return _landmark_rois_rows(lm_image.transpose(1, 2))


def _roll_offset_rows(rows: torch.Tensor) -> torch.Tensor:
    d = rows[:, 0:2, ROI_EYE_END] - rows[:, 0:2, ROI_EYE_START]  # [N, 2]
    dd = d * d
    dx, dy = d.split(1, dim=1)
    den = torch.sqrt(dd[:, 0:1] + dd[:, 1:2]) + dx
    den = den + (den <= 0).to(torch.float32) * 1e-12
    return (torch.atan(dy / den) * (360.0 / torch.pi))[:, 0]


def roll_offset_degrees(lm_crop: torch.Tensor) -> torch.Tensor:
    """Signed angle (degrees) of the landmarks' eye line in the crop, i.e. how far the ROI's rotation
    is from the face's roll. Half-angle form 2 atan(dy / (|d| + dx)): exact, no Atan2 in ONNX;
    +-180 only for an eye line pointing straight back, where it degrades to a large finite value."""
    return _roll_offset_rows(lm_crop.transpose(1, 2))


def _in_image_rows(rows: torch.Tensor, h: torch.Tensor, w: torch.Tensor) -> torch.Tensor:
    xy = rows[:, 0:2]
    inside = (xy >= 0) & (xy <= torch.stack([w, h]).reshape(1, 2, 1))
    ix, iy = inside.split(1, dim=1)
    p = int(rows.shape[2])
    # a matmul, not ReduceSum (see blazeface.weighted_nms)
    return (((ix & iy).to(torch.float32) @ torch.ones(p, 1)) / float(p))[:, 0, 0]


def in_image_fraction(lm_image: torch.Tensor, h: torch.Tensor, w: torch.Tensor) -> torch.Tensor:
    """Fraction [N] of the landmarks whose (x, y) lie inside the image [0, W] x [0, H]."""
    return _in_image_rows(lm_image.transpose(1, 2), h, w)


class FaceLandmarker(nn.Module):
    """Exported landmarker graph.

    forward(image uint8 [H, W, 3] RGB, rois float32 [N, 2, 3]) ->
      landmarks [N, 468, 3] (attention=True: [N, 478, 3]) image px, presence [N] (probability), landmark_rois [N, 2, 3] (the ROI
      the landmarks imply, for a re-crop), roll_offset [N] (degrees between the ROI's rotation and
      the landmarks' eye line), in_image [N] (fraction of landmarks inside the image)."""

    def __init__(self, tflite_path=None, attention: bool = False):
        super().__init__()
        self.facemesh = AttentionFaceMesh(tflite_path) if attention else FaceMesh(tflite_path)
        self.num_landmarks = NUM_REFINED if attention else NUM_LANDMARKS

    def crops(self, image: torch.Tensor, rois: torch.Tensor, inv: torch.Tensor | None = None) -> torch.Tensor:
        """Network input [N, 192, 192, 3] in [0, 1]; inv: roi.invert_affine(rois) when the caller has it."""
        inv = roi.invert_affine(rois) if inv is None else inv
        # NCHW -> NHWC here and back to NCHW at the network's input: ONNX Runtime cancels the pair
        return (roi.sample_crops(image, inv, INPUT_SIZE, "border") / 255.0).permute(0, 2, 3, 1)

    def forward(self, image: torch.Tensor, rois: torch.Tensor):
        inv = roi.invert_affine(rois)
        lm, logit = self.facemesh(self.crops(image, rois, inv))
        crop_rows = lm.transpose(1, 2)  # [N, 3, P]
        rows = _unwarp_rows(crop_rows, inv)
        h, w = roi.image_hw(image)
        return (rows.transpose(1, 2), torch.sigmoid(logit), _landmark_rois_rows(rows), _roll_offset_rows(crop_rows),
                _in_image_rows(rows, h, w))
