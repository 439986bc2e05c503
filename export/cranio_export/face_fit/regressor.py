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

import warnings
from dataclasses import asdict, dataclass

import numpy as np

import torch
from torch import nn

from .face_model_arrays import NUM_LANDMARKS, FaceModelArrays
from .rotations import matrix_to_axis_angle, nearest_rotation, six_d_to_matrix


@dataclass(frozen=True)
class RegressorConfig:
    num_shape: int
    num_expression: int
    hidden: int = 512
    layers: int = 3
    align_passes: int = 2
    align_robust_mm: float = 6.0
    # Newton steps of each alignment's polar factor (trained with 10; #13: each step is 16 ONNX nodes):
    # the faces' cross-covariances have condition numbers <= 11, where 5 steps give the 10-step rotation
    # to 3.3e-16 (any condition number: within 3.1e-10; 6 steps: 4.4e-16). 5, 6 and 10 steps export
    # bitwise-equal outputs on 2,000 held-out synthetic landmark sets and the fixture photos'.
    polar_steps: int = 5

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
        x = torch.from_numpy(arrays.mean.astype(np.float64))               # align's [mean | 1 | |mean|^2]^T
        self.register_buffer("moments", torch.cat([x, torch.ones_like(x[:, :1]), (x * x).sum(-1, keepdim=True)],
                                                  -1).T.contiguous(), persistent=False)

    def align(self, landmarks: torch.Tensor):
        """Robust similarity alignment of the landmarks to the mean face.

        In float64: landmarks are hundreds of px, and float32 summation-order differences between
        torch and ONNX Runtime in the centroid and rotation would otherwise reach the network's
        output at the 1e-5 level (the parity bound).

        Written for a lean ONNX graph (#13: face_fit's cost is ONNX Runtime's per-node overhead on
        tiny tensors): every weighted sum of a pass comes from one MatMul of the constant
        [mean | 1 | |mean|^2]^T with the weighted [p | mask] (the centred cross-covariance is the raw
        one minus the centroids' outer product), and no op depends on the batch size's value.
        Returns dev [N,V,3] (mm, 0 at dropped points), mask [N,V,1], scale [N,1,1],
        rotation [N,3,3] and translation [N,1,3] (float64)."""
        lm = landmarks.double()
        tot = lm.sum(-1, keepdim=True)
        valid = (tot - tot) == 0                                            # [N,V,1]: x - x is 0 iff finite
        mask = valid.double()
        p = torch.where(valid, lm, 0.0)
        a = torch.cat([p, mask], -1)                                        # [N,V,4]; mask * w = w
        x, moments = self.mean.double(), self.moments
        w = mask
        for i in range(self.cfg.align_passes):
            s, rot, rot_t, t = self._procrustes(moments @ (a if i == 0 else a * w))
            if i + 1 < self.cfg.align_passes:
                res = (p - t) / s - x @ rot_t                               # (p - (s R x + t)) / s, mm
                w = mask / (1.0 + (res * res).sum(-1, keepdim=True) / self.cfg.align_robust_mm ** 2)
        head = ((p - t) @ rot) / s                                          # R^T (p - t) / s, mm
        dev = (head - x) * mask
        return dev, mask, s, rot, t

    def _procrustes(self, m: torch.Tensor):
        """Similarity (s, R, t) minimising sum_i w_i |p_i - (s R x_i + t)|^2 from the weighted moments
        m [N,5,4] = sum_i w_i (x_i, 1, |x_i|^2) (p_i, 1)^T (the same solver as ClosedFormFit.procrustes)."""
        mp, mw = m.split([3, 1], 2)
        sxp, sp, _ = mp.split([3, 1, 1], 1)                                 # sum w x p^T [N,3,3], sum w p [N,1,3]
        sx, wsum, sq = mw.split([3, 1, 1], 1)                               # sum w x [N,3,1], sum w, sum w |x|^2
        wsum = torch.clamp(wsum, min=1e-12)
        pc, xc = sp / wsum, sx / wsum
        h = (sxp - sx * pc).transpose(1, 2)                                 # sum w dp dx^T
        sdx = torch.clamp(sq - (sx * xc).sum(1, keepdim=True), min=1e-12)   # sum w |dx|^2
        rot = nearest_rotation(h, self.cfg.polar_steps)
        rot_t = rot.transpose(1, 2)
        s = (rot * h).sum((1, 2), keepdim=True) / sdx                       # [N,1,1]
        t = pc - s * (rot_t * xc).sum(1, keepdim=True)                      # [N,1,3]: pc - s R xc
        return s, rot, rot_t, t

    def first_layer_weight(self) -> torch.Tensor:
        """body[0]'s weight for the lean feature layout [(dev_i, mask_i) for each landmark i, R0 (9)].

        The trained layout is [0.2 dev (3V), mask (V), R0 (9), projection^T dev (nb)]; the scale and the
        linear projection are folded into the dev columns (in float64, rounded once), so the graph needs
        no projection MatMul and one Concat."""
        wt = self.body[0].weight.double()
        v = NUM_LANDMARKS
        w_dev = 0.2 * wt[:, :3 * v] + wt[:, 4 * v + 9:] @ self.projection.double().T
        w_lm = torch.cat([w_dev.reshape(-1, v, 3), wt[:, 3 * v:4 * v, None]], -1).reshape(-1, 4 * v)
        w = torch.cat([w_lm, wt[:, 4 * v:4 * v + 9]], 1).to(self.body[0].weight.dtype)
        if torch.jit.is_tracing():  # an ONNX export: one constant, not this arithmetic on the initializers
            with warnings.catch_warnings():
                warnings.simplefilter("ignore")
                w = torch.from_numpy(w.detach().numpy().copy())
        return w

    def forward(self, landmarks: torch.Tensor) -> dict[str, torch.Tensor]:
        dev, mask, s0, rot0, t0 = self.align(landmarks)
        feats = torch.cat([torch.cat([dev, mask], -1).reshape(-1, 4 * NUM_LANDMARKS),
                           rot0.reshape(-1, 9)], 1).float()
        hid = nn.functional.linear(feats, self.first_layer_weight(), self.body[0].bias)
        out = self.head(self.body[1:](hid))
        k, e = self.cfg.num_shape, self.cfg.num_expression
        shape, expression, jaw, rest = out.split([k, e, 1, 10], 1)
        r6, dt, log_s = rest.double().split([6, 3, 1], 1)
        rot = rot0 @ six_d_to_matrix(r6)
        s0, t0 = s0.reshape(-1, 1), t0.reshape(-1, 3)
        scale = s0 * torch.exp(0.1 * log_s)
        translation = t0 + s0 * dt * 10.0                                   # head-frame mm offset
        rot = rot.float()
        return {"shape": shape, "expression": expression, "jaw": jaw,
                "rotation": matrix_to_axis_angle(rot), "translation": translation.float(),
                "scale": scale.float(), "rotation_matrix": rot}
