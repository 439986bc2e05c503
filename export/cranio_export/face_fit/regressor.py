"""Learned face fit: an MLP from raw image-px landmarks to face parameters and pose.

Normalisation happens inside the graph so the ONNX model takes the landmarker's output as is:
NaN (dropped) landmarks are masked; the landmarks are aligned to the mean face by a robust
similarity Procrustes (two Cauchy-reweighted passes, same solver as the closed form) and mapped
into the head frame, so the network sees the face's deviation from the mean in mm (which is
nearly linear in the shape coefficients, plus perspective and noise effects it learns to undo),
the validity mask and the alignment's rotation. It predicts the face parameters and a pose
correction on top of the alignment: a rotation in the continuous 6D representation (Zhou et al.
2019) composed with the Procrustes rotation, a log-scale and a translation offset.
"""
from __future__ import annotations

from dataclasses import asdict, dataclass

import numpy as np

import torch
from torch import nn

from .closed_form import ClosedFormFit
from .face_model_arrays import NUM_LANDMARKS, FaceModelArrays
from .rotations import matrix_to_axis_angle, six_d_to_matrix


@dataclass(frozen=True)
class RegressorConfig:
    num_shape: int
    num_expression: int
    hidden: int = 512
    layers: int = 3
    align_passes: int = 2
    align_robust_mm: float = 6.0

    def to_dict(self) -> dict:
        return asdict(self)


class FaceFitRegressor(nn.Module):
    def __init__(self, cfg: RegressorConfig, arrays: FaceModelArrays):
        super().__init__()
        self.cfg = cfg
        k, e = cfg.num_shape, cfg.num_expression
        self.num_out = k + e + 1 + 6 + 3 + 1
        layers: list[nn.Module] = []
        nb = k + e
        width = NUM_LANDMARKS * 4 + 9 + nb
        for _ in range(cfg.layers):
            layers += [nn.Linear(width, cfg.hidden), nn.SiLU()]
            width = cfg.hidden
        self.body = nn.Sequential(*layers)
        self.head = nn.Linear(width, self.num_out)
        nn.init.zeros_(self.head.weight)
        with torch.no_grad():  # start at "no correction": identity rotation, zero offsets
            b = torch.zeros(self.num_out)
            b[k + e + 1:k + e + 7] = torch.tensor([1.0, 0, 0, 0, 1.0, 0])
            self.head.bias.copy_(b)
        self.register_buffer("mean", torch.from_numpy(arrays.mean.copy()))
        # ridge projection of the aligned deviation onto the face model's linear basis: the
        # weak-perspective least-squares answer as a ready-made feature the network corrects
        basis = torch.from_numpy(np.concatenate([arrays.shape_basis, arrays.expression_basis], 0)
                                 .reshape(nb, -1).astype(np.float64))
        proj = torch.linalg.solve(basis @ basis.T + torch.eye(nb, dtype=torch.float64), basis)  # [nb, 3V]
        self.register_buffer("projection", proj.T.float().contiguous())

    def align(self, landmarks: torch.Tensor):
        """Robust similarity alignment of the landmarks to the mean face.

        In float64: landmarks are hundreds of px, and float32 summation-order differences between
        torch and ONNX Runtime in the centroid and rotation would otherwise reach the network's
        output at the 1e-5 level (the parity bound)."""
        landmarks = landmarks.double()
        valid = torch.isfinite(landmarks[..., 0] + landmarks[..., 1] + landmarks[..., 2])  # [N,V] (no reduce op: N may be 0)
        mask = valid.to(landmarks.dtype)
        p = torch.where(valid[..., None], landmarks, torch.zeros_like(landmarks))
        x = self.mean.double().expand(p.shape[0], -1, -1)
        w = mask
        for i in range(self.cfg.align_passes):
            s, rot, t = ClosedFormFit.procrustes(p, x, w, 10)
            if i + 1 < self.cfg.align_passes:
                res = (p - (s[:, :, None] * (x @ rot.transpose(1, 2)) + t[:, None, :])) / s[:, :, None]
                w = mask / (1.0 + (res * res).sum(-1) / self.cfg.align_robust_mm ** 2)
        head = ((p - t[:, None, :]) @ rot) / s[:, :, None]                 # R^T (p - t) / s, mm
        dev = (head - self.mean.double()) * mask[..., None]
        return dev.float(), mask.float(), s, rot, t

    def forward(self, landmarks: torch.Tensor) -> dict[str, torch.Tensor]:
        dev, mask, s0, rot0, t0 = self.align(landmarks)
        n = landmarks.shape[0]
        flat = dev.reshape(n, -1)
        feats = torch.cat([flat * 0.2, mask, rot0.float().reshape(n, 9), flat @ self.projection], 1)
        out = self.head(self.body(feats))
        k, e = self.cfg.num_shape, self.cfg.num_expression
        i = 0
        shape = out[:, i:i + k]; i += k                                     # noqa: E702
        expression = out[:, i:i + e]; i += e                                # noqa: E702
        jaw = out[:, i:i + 1]; i += 1                                       # noqa: E702
        rot = rot0 @ six_d_to_matrix(out[:, i:i + 6].double()); i += 6      # noqa: E702
        dt = out[:, i:i + 3].double(); i += 3                               # noqa: E702
        log_s = out[:, i:i + 1].double()
        scale = s0 * torch.exp(0.1 * log_s)
        translation = t0 + s0 * dt * 10.0                                   # head-frame mm offset
        return {"shape": shape, "expression": expression, "jaw": jaw,
                "rotation": matrix_to_axis_angle(rot.float()), "translation": translation.float(),
                "scale": scale.float(), "rotation_matrix": rot.float()}
