"""Skull decoder: 50 PCA coefficients (+ jaw opening) -> skull vertices in mm, head frame.

``V0 = mean + Σ_k coeff_k · sd_k · component_k`` (coefficients are in units of each component's
SD, docs/contract.md), then every mandible and lower-teeth vertex is moved to
``Rot(axis, jaw) · (V0 − hinge) + hinge`` (Rodrigues rotation about the condylar hinge, the same
hinge and sign as the face decoder: positive jaw opens the mouth, chin moving down); the cranium and
the upper teeth stay put.
"""
from __future__ import annotations

import numpy as np
import torch
from torch import nn

PART_NAMES = ("cranium", "mandible", "upper_teeth", "lower_teeth")
MOVING_PARTS = (1, 3)  # mandible, lower teeth follow the jaw


def jaw_weights_from_parts(parts: np.ndarray) -> np.ndarray:
    parts = np.asarray(parts)
    return np.isin(parts, MOVING_PARTS).astype(np.float32)


def check_pca(mean, components, sd, parts, hinge) -> None:
    mean = np.asarray(mean)
    components = np.asarray(components)
    if mean.ndim != 2 or mean.shape[1] != 3:
        raise ValueError(f"skull decoder: mean must be [V,3], got {mean.shape}")
    v = mean.shape[0]
    if components.ndim != 3 or components.shape[1:] != (v, 3):
        raise ValueError(f"skull decoder: components must be [C,{v},3], got {components.shape}")
    if np.asarray(sd).shape != (components.shape[0],):
        raise ValueError(f"skull decoder: sd must be [{components.shape[0]}], got {np.asarray(sd).shape}")
    if np.asarray(parts).shape != (v,):
        raise ValueError(f"skull decoder: parts must be [{v}], got {np.asarray(parts).shape}")
    hinge = np.asarray(hinge)
    if hinge.shape != (2, 3) or abs(np.linalg.norm(hinge[1]) - 1.0) > 1e-4:
        raise ValueError(f"skull decoder: jaw_hinge must be [2,3] (point, unit axis), got {hinge!r}")
    for name, a in (("mean", mean), ("components", components), ("sd", sd), ("jaw_hinge", hinge)):
        if not np.all(np.isfinite(a)):
            raise ValueError(f"skull decoder: {name} contains NaN or inf")


class SkullDecoder(nn.Module):
    """``basis`` [C,V,3] is the SD-scaled PCA basis (component_k · sd_k), kept in its given dtype.

    The default bundle stores it as float16 (half the bytes; the rounding moves vertices by ~0.01 mm,
    measured in docs/bundle.md) and the graph casts it to float64, so torch and ONNX use the very same
    numbers and parity is unaffected.
    """

    def __init__(self, mean, basis, parts, hinge):
        super().__init__()
        basis = np.asarray(basis)
        check_pca(mean, basis, np.ones(basis.shape[0]), parts, hinge)
        if basis.dtype not in (np.float16, np.float32):
            raise ValueError(f"skull decoder: basis dtype must be float16 or float32, got {basis.dtype}")
        mean = np.asarray(mean, np.float32)
        v = mean.shape[0]
        self.num_vertices = v
        self.num_coeffs = basis.shape[0]
        self.parts = np.asarray(parts, np.uint8).copy()  # not a buffer: the graph only needs jaw_weight
        self.register_buffer("mean", torch.from_numpy(mean.reshape(1, v * 3).copy()))
        self.register_buffer("basis", torch.from_numpy(np.ascontiguousarray(basis.reshape(self.num_coeffs, v * 3))))
        hinge = np.asarray(hinge, np.float32)
        self.register_buffer("hinge_point", torch.from_numpy(hinge[0].copy()))
        self.register_buffer("hinge_axis", torch.from_numpy(hinge[1].copy()))
        # Rodrigues matrices of the fixed axis, precomputed: R(θ) = I + sinθ K + (1 − cosθ) K².
        a = hinge[1].astype(np.float64)
        k = np.array([[0, -a[2], a[1]], [a[2], 0, -a[0]], [-a[1], a[0], 0]])
        self.register_buffer("rod_k", torch.from_numpy(k.astype(np.float32)))
        self.register_buffer("rod_k2", torch.from_numpy((k @ k).astype(np.float32)))
        self.register_buffer("jaw_weight", torch.from_numpy(jaw_weights_from_parts(parts).reshape(1, v, 1)))

    @classmethod
    def from_pca(cls, mean, components, sd, parts, hinge, basis_dtype=np.float16) -> "SkullDecoder":
        check_pca(mean, components, sd, parts, hinge)
        basis = np.asarray(components, np.float64) * np.asarray(sd, np.float64)[:, None, None]
        return cls(mean, basis.astype(basis_dtype), parts, hinge)

    def basis_numpy(self) -> np.ndarray:
        return self.basis.numpy().reshape(self.num_coeffs, self.num_vertices, 3)

    def forward(self, skull_coeffs: torch.Tensor, jaw: torch.Tensor) -> torch.Tensor:
        # float64 inside, rounded once at the end: vertices reach ~130 mm where one float32 ulp is
        # ~1e-5, so float32 summation-order differences between torch and ONNX Runtime would break
        # the 1e-5 parity bound. Weights stay float32 in the file (Cast in the graph).
        d = torch.float64
        n = skull_coeffs.shape[0]
        v0 = (self.mean.to(d) + skull_coeffs.to(d) @ self.basis.to(d)).reshape(n, self.num_vertices, 3)
        t = jaw.to(d).unsqueeze(-1)  # [N,1,1]
        rot = torch.eye(3, dtype=d) + torch.sin(t) * self.rod_k.to(d) + (1.0 - torch.cos(t)) * self.rod_k2.to(d)
        hinge = self.hinge_point.to(d)
        posed = (v0 - hinge) @ rot.transpose(1, 2) + hinge
        return (v0 + self.jaw_weight.to(d) * (posed - v0)).to(skull_coeffs.dtype)


def decode_numpy(mean, components, sd, parts, hinge, coeffs, jaw=None) -> np.ndarray:
    """float64 reference of SkullDecoder.forward for evaluation and tests."""
    coeffs = np.atleast_2d(np.asarray(coeffs, np.float64))
    comps = np.asarray(components, np.float64)
    v0 = np.asarray(mean, np.float64)[None] + np.einsum("nc,cvk->nvk", coeffs * np.asarray(sd, np.float64), comps)
    if jaw is None:
        return v0
    jaw = np.asarray(jaw, np.float64).reshape(-1)
    h = np.asarray(hinge, np.float64)
    a = h[1] / np.linalg.norm(h[1])
    k = np.array([[0, -a[2], a[1]], [a[2], 0, -a[0]], [-a[1], a[0], 0]])
    out = v0.copy()
    w = jaw_weights_from_parts(parts).astype(bool)
    for i, t in enumerate(jaw):
        r = np.eye(3) + np.sin(t) * k + (1 - np.cos(t)) * (k @ k)
        out[i, w] = (v0[i, w] - h[0]) @ r.T + h[0]
    return out


def project_numpy(mean, components, sd, vertices) -> np.ndarray:
    """Closed-form PCA projection of skull meshes [S,V,3] -> coefficients [S,C] in SD units."""
    x = np.asarray(vertices, np.float64) - np.asarray(mean, np.float64)[None]
    comps = np.asarray(components, np.float64)
    return np.einsum("svk,cvk->sc", x, comps) / np.asarray(sd, np.float64)[None]
