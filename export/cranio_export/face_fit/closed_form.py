"""Closed-form face fit: weak-perspective Procrustes + regularised least squares on the face model.

Model: p_i = s R V_i(beta, psi, jaw) + t for landmark i (u, v px; z MediaPipe depth px).
Alternates, for a fixed number of rounds:
  1. pose: weighted similarity Procrustes (Umeyama) of the current face to the landmarks; the
     rotation is the polar factor of the cross-covariance (scaled Newton iteration, rotations.py);
  2. face: one Gauss-Newton step on (beta, psi, jaw) with Gaussian priors (MAP / ridge), exact for
     beta and psi because the decoder is linear in them once the jaw is fixed; the normal equations
     are solved by a fixed number of Jacobi-preconditioned conjugate-gradient steps;
  3. robust weights: Cauchy weights on each landmark's 3D residual (mm), so occluded points with
     gross errors lose their pull; NaN landmarks get weight 0.
Everything is tensor algebra with a fixed iteration count, so the module exports to plain ONNX.
"""
from __future__ import annotations

from dataclasses import dataclass

import torch
from torch import nn

from .face_model_arrays import FaceDecoder, FaceModelArrays
from .rotations import _cross, axis_angle_to_matrix, matrix_to_axis_angle, nearest_rotation

OUTPUT_NAMES = ("shape", "expression", "jaw", "rotation", "translation", "scale")


@dataclass(frozen=True)
class ClosedFormConfig:
    rounds: int = 8
    cg_steps: int = 8
    polar_steps: int = 10
    noise_mm: float = 1.0          # expected landmark error in mm (sets prior strength)
    expression_sd: float = 0.5     # prior SD of expression coefficients (actions in 0..1)
    jaw_mean: float = 0.1          # prior mean / SD of the jaw opening, rad
    jaw_sd: float = 0.2
    robust_mm: float = 4.0         # Cauchy scale of the per-landmark 3D residual, mm
    z_weight: float = 0.25         # weight of the z residual relative to x, y in the face solve


class ClosedFormFit(nn.Module):
    def __init__(self, arrays: FaceModelArrays, cfg: ClosedFormConfig = ClosedFormConfig()):
        super().__init__()
        self.cfg = cfg
        self.decoder = FaceDecoder(arrays)
        k, e = arrays.num_shape, arrays.num_expression
        nv = cfg.noise_mm ** 2
        prec = torch.cat([torch.full((k,), nv), torch.full((e,), nv / cfg.expression_sd ** 2),
                          torch.tensor([nv / cfg.jaw_sd ** 2])])
        self.register_buffer("prior_precision", prec)
        self.register_buffer("prior_matrix", torch.diag(prec))
        self.register_buffer("prior_mean", torch.cat([torch.zeros(k + e), torch.tensor([cfg.jaw_mean])]))
        self.register_buffer("axis_weights", torch.tensor([1.0, 1.0, cfg.z_weight]))
        # [468*3, K+E] linear part of the face (before the jaw rotation)
        lin = torch.cat([self.decoder.shape_basis, self.decoder.expression_basis], 0)
        self.register_buffer("linear_basis", lin.permute(1, 2, 0).contiguous())  # [468,3,K+E]
        self.register_buffer("preconditioner", self._typical_inverse())
        # Solved in float64 (cast at the graph boundary): the normal equations and pose updates
        # accumulate over 468 landmarks of hundreds of px, and in float32 the summation-order
        # differences between torch and ONNX Runtime reach ~1e-5 in the coefficients.
        self.double()

    def _typical_inverse(self) -> torch.Tensor:
        """Inverse of the normal matrix for all landmarks at unit weight and the prior-mean jaw,
        with the axis weights averaged over orientations: a constant, pose-free preconditioner that
        makes the fixed-count CG converge in a few steps (computed once, in float64, at build time)."""
        dec = self.decoder
        with torch.no_grad():
            theta = self.prior_mean[None].double()
            d = self.linear_basis.shape[-1]
            rj = axis_angle_to_matrix(theta[:, d:] * dec.axis.double())[0]
            wj = dec.jaw_weights.double()[:, None, None]
            eye = torch.eye(3, dtype=torch.float64)
            m = eye + wj * (rj - eye)
            j_lin = m @ self.linear_basis.double()
            v0 = dec.mean.double()
            rel = v0 - dec.hinge.double()
            rot_rel = rel @ rj.T
            djaw = dec.jaw_weights.double()[:, None] * _cross(dec.axis.double().expand_as(rot_rel), rot_rel)
            jac = torch.cat([j_lin, djaw[..., None]], -1)
            x = dec.pose_jaw(v0[None], theta[:, d:])[0]
            # remove the similarity (pose) directions, as the Schur complement in the solve does
            pose = torch.cat([torch.eye(3, dtype=torch.float64).expand(len(x), 3, 3), x[..., None],
                              torch.stack([_cross(torch.eye(3, dtype=torch.float64)[i].expand_as(x), x)
                                           for i in range(3)], -1)], -1).reshape(-1, 7)
            q, _ = torch.linalg.qr(pose)
            jac = jac.reshape(-1, d + 1)
            jac = jac - q @ (q.T @ jac)
            aw = float(self.axis_weights.double().mean())
            a = aw * jac.T @ jac + torch.diag(self.prior_precision.double())
            return torch.linalg.inv(a)

    # --- steps ---
    @staticmethod
    def procrustes(p: torch.Tensor, x: torch.Tensor, w: torch.Tensor, polar_steps: int):
        """Similarity (s, R, t) minimising sum_i w_i |p_i - (s R x_i + t)|^2; p, x [N,V,3], w [N,V]."""
        wsum = torch.clamp(w.sum(1, keepdim=True), min=1e-12)[..., None]     # [N,1,1]
        wn = w[..., None]
        pc = (wn * p).sum(1, keepdim=True) / wsum
        xc = (wn * x).sum(1, keepdim=True) / wsum
        dp, dx = p - pc, x - xc
        h = (wn * dp).transpose(1, 2) @ dx                                  # [N,3,3] sum w dp dx^T
        r = nearest_rotation(h, polar_steps)
        s = (r * h).sum((1, 2)) / torch.clamp((wn * dx * dx).sum((1, 2)), min=1e-12)
        t = pc[:, 0] - s[:, None] * (r @ xc[:, 0, :, None])[..., 0]
        return s[:, None], r, t

    def _cg(self, a: torch.Tensor, b: torch.Tensor) -> torch.Tensor:
        """Solve a x = b for SPD a [N,D,D] with fixed-count preconditioned CG."""
        minv = self.preconditioner
        x = torch.zeros_like(b)
        r = b
        z = r @ minv
        p = z
        rz = (r * z).sum(1, keepdim=True)
        tiny = 1e-30
        for _ in range(self.cfg.cg_steps):
            ap = (a @ p[..., None])[..., 0]
            alpha = rz / ((p * ap).sum(1, keepdim=True) + tiny)
            x = x + alpha * p
            r = r - alpha * ap
            z = r @ minv
            rz_new = (r * z).sum(1, keepdim=True)
            p = z + (rz_new / (rz + tiny)) * p
            rz = rz_new
        return x

    def _face_jacobian(self, theta: torch.Tensor):
        """Vertices [N,V,3] and their Jacobian [N,V,3,D+1] w.r.t. (shape, expression, jaw)."""
        dec = self.decoder
        d = self.linear_basis.shape[-1]
        coeff, jaw = theta[:, :d], theta[:, d:]
        v0 = dec.mean + torch.einsum("vcd,nd->nvc", self.linear_basis, coeff)
        rj = axis_angle_to_matrix(jaw * dec.axis)                            # [N,3,3]
        wj = dec.jaw_weights[None, :, None, None]                            # [1,V,1,1]
        eye = torch.eye(3, dtype=theta.dtype)
        m = eye + wj * (rj[:, None] - eye)                                    # [N,V,3,3] vertex map
        rot_rel = (v0 - dec.hinge) @ rj.transpose(1, 2)
        verts = v0 + dec.jaw_weights[None, :, None] * (rot_rel + dec.hinge - v0)
        # d vertex / d jaw = w * axis x (Rj (v0 - hinge))
        djaw = dec.jaw_weights[None, :, None] * _cross(dec.axis.expand_as(rot_rel), rot_rel)
        jac = torch.cat([m @ self.linear_basis, djaw[..., None]], -1)
        return verts, jac

    def _gauss_newton(self, p, s, rot, t, theta, w):
        """One joint Gauss-Newton step on pose and face (MAP: Gaussian prior on the face only).

        The 7 pose directions (translation, log-scale, rotation) are eliminated exactly (Schur
        complement) by Gram-Schmidt on their weighted Jacobian columns; the reduced face system is
        solved by preconditioned CG and the pose step recovered by back-substitution.
        """
        n = p.shape[0]
        verts, jac = self._face_jacobian(theta)
        rv = verts @ rot.transpose(1, 2)                                      # [N,V,3] R V
        res = (p - (s[:, :, None] * rv + t[:, None, :])) / s[:, :, None]       # [N,V,3] mm
        sw = torch.sqrt(w[..., None] * self.axis_weights)                     # [N,V,3]
        # pose Jacobian in mm: translation (t = t + s*dtau), log-scale (R V), rotation (-[R V]x)
        ex = torch.eye(3, dtype=p.dtype).expand(n, verts.shape[1], 3, 3)
        rx, ry, rz = rv.unbind(-1)
        o = torch.zeros_like(rx)
        rot_cols = torch.stack([torch.stack([o, -rz, ry], -1), torch.stack([rz, o, -rx], -1),
                                torch.stack([-ry, rx, o], -1)], -1)            # [N,V,3,3] omega x RV
        jp = torch.cat([ex, rv[..., None], rot_cols], -1) * sw[..., None]     # [N,V,3,7]
        jp = jp.reshape(n, -1, 7)
        qs, rtri = [], []
        for c in range(7):                                                    # modified Gram-Schmidt
            v = jp[:, :, c]
            coefs = []
            for q in qs:
                k = (q * v).sum(1, keepdim=True)
                v = v - k * q
                coefs.append(k)
            nrm = torch.sqrt(torch.clamp((v * v).sum(1, keepdim=True), min=1e-20))
            qs.append(v / nrm)
            rtri.append(coefs + [nrm])
        q = torch.stack(qs, -1)                                               # [N,3V,7]
        b = torch.einsum("nab,nvbd->nvad", rot, jac) * sw[..., None]          # R J, weighted
        b = b.reshape(n, -1, jac.shape[-1])                                   # [N,3V,D]
        r = (res * sw).reshape(n, -1)                                         # [N,3V]
        qtb = q.transpose(1, 2) @ b                                           # [N,7,D]
        qtr = (q.transpose(1, 2) @ r[..., None])[..., 0]                      # [N,7]
        b_perp = b - q @ qtb
        r_perp = r - (q @ qtr[..., None])[..., 0]
        a = b_perp.transpose(1, 2) @ b_perp + self.prior_matrix
        g = (b_perp.transpose(1, 2) @ r_perp[..., None])[..., 0] \
            - self.prior_precision * (theta - self.prior_mean)
        dtheta = self._cg(a, g)
        # pose step: R_pp dpose = Q^T (r - B dtheta), back-substitution on the 7x7 triangle
        rhs = qtr - (qtb @ dtheta[..., None])[..., 0]
        dpose = [None] * 7
        for i in range(6, -1, -1):
            acc = rhs[:, i:i + 1]
            for j in range(i + 1, 7):
                acc = acc - rtri[j][i] * dpose[j]
            dpose[i] = acc / rtri[i][i]
        dpose = torch.cat(dpose, 1)                                           # [N,7]
        t = t + s * dpose[:, :3]
        s = s * torch.exp(dpose[:, 3:4])
        rot = axis_angle_to_matrix(dpose[:, 4:7]) @ rot
        theta = theta + dtheta
        d = self.linear_basis.shape[-1]
        theta = torch.cat([theta[:, :d], torch.clamp(theta[:, d:], -0.2, 0.8)], 1)
        return s, rot, t, theta

    def forward(self, landmarks: torch.Tensor) -> dict[str, torch.Tensor]:
        cfg = self.cfg
        landmarks = landmarks.double()
        valid = torch.isfinite(landmarks[..., 0] + landmarks[..., 1] + landmarks[..., 2])  # [N,V] (no reduce op: N may be 0)
        p = torch.where(valid[..., None], landmarks, torch.zeros_like(landmarks))
        mask = valid.to(p.dtype)
        n = p.shape[0]
        d = self.linear_basis.shape[-1]
        theta = self.prior_mean.expand(n, d + 1)
        x = self.decoder.pose_jaw(self.decoder.mean.expand(n, -1, -1), theta[:, d:])
        s, rot, t = self.procrustes(p, x, mask, cfg.polar_steps)
        w = mask
        for _ in range(cfg.rounds):
            s, rot, t, theta = self._gauss_newton(p, s, rot, t, theta, w)
            x = self.decoder(theta[:, :self.decoder.num_shape], theta[:, self.decoder.num_shape:d],
                             theta[:, d:])
            res = (p - (s[:, :, None] * (x @ rot.transpose(1, 2)) + t[:, None, :])) / s[:, :, None]
            r2 = (res * res * self.axis_weights).sum(-1)
            w = mask / (1.0 + r2 / cfg.robust_mm ** 2)
        k = self.decoder.num_shape
        theta, rot = theta.float(), rot.float()
        return {"shape": theta[:, :k], "expression": theta[:, k:d], "jaw": theta[:, d:],
                "rotation": matrix_to_axis_angle(rot), "translation": t.float(), "scale": s.float(),
                "rotation_matrix": rot}

