"""The face model's arrays (contract: face_mean, face_shape_basis, ...) and its decoder in torch.

The decoder follows docs/contract.md exactly:
V0 = mean + sum_k shape_k B_k + sum_e expr_e E_e; vertex i -> lerp(V0_i, Rot(axis, jaw)(V0_i - hinge)
+ hinge, jaw_weights_i). The face fit only needs these arrays, so it reads them from the anatomy
build (build/anatomy/face_model.npz) or from the committed copy next to its checkpoint.
"""
from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch
from torch import nn

from .rotations import axis_angle_to_matrix

NUM_LANDMARKS = 468
REQUIRED_KEYS = ("mean", "shape_basis", "expression_basis", "jaw_weights", "jaw_hinge")
# MediaPipe indices of the outer eye corners (subject's right, left): inter-ocular distance.
RIGHT_EYE_OUTER, LEFT_EYE_OUTER = 33, 263


@dataclass(frozen=True)
class FaceModelArrays:
    mean: np.ndarray              # [468,3] mm, head frame
    shape_basis: np.ndarray       # [K,468,3], coefficients ~N(0,1)
    expression_basis: np.ndarray  # [E,468,3]
    jaw_weights: np.ndarray       # [468] in [0,1]
    jaw_hinge: np.ndarray         # [2,3]: hinge point (mm), unit axis

    @property
    def num_shape(self) -> int:
        return int(self.shape_basis.shape[0])

    @property
    def num_expression(self) -> int:
        return int(self.expression_basis.shape[0])

    def __post_init__(self) -> None:
        v = NUM_LANDMARKS
        checks = {"mean": (v, 3), "jaw_weights": (v,), "jaw_hinge": (2, 3)}
        for k, shp in checks.items():
            if getattr(self, k).shape != shp:
                raise ValueError(f"face model array {k!r}: expected shape {shp}, got {getattr(self, k).shape}")
        for k in ("shape_basis", "expression_basis"):
            a = getattr(self, k)
            if a.ndim != 3 or a.shape[1:] != (v, 3):
                raise ValueError(f"face model array {k!r}: expected [*,468,3], got {a.shape}")
        for k in REQUIRED_KEYS:
            if not np.isfinite(getattr(self, k)).all():
                raise ValueError(f"face model array {k!r} contains non-finite values")
        axis = self.jaw_hinge[1]
        if abs(float(np.linalg.norm(axis)) - 1.0) > 1e-3:
            raise ValueError(f"face model jaw_hinge[1] must be a unit axis, got norm {np.linalg.norm(axis):.4f}")

    @classmethod
    def from_mapping(cls, d, source: str = "face model") -> "FaceModelArrays":
        missing = [k for k in REQUIRED_KEYS if k not in d]
        if missing:
            raise KeyError(f"{source}: missing arrays {missing} (need {list(REQUIRED_KEYS)})")
        return cls(**{k: np.asarray(d[k], dtype=np.float32) for k in REQUIRED_KEYS})

    @classmethod
    def load(cls, path: str | Path) -> "FaceModelArrays":
        """From the anatomy build's face_model.npz or a .safetensors with the same keys."""
        path = Path(path)
        if not path.is_file():
            raise FileNotFoundError(f"{path}: face model file not found")
        if path.suffix == ".safetensors":
            from safetensors.numpy import load_file
            return cls.from_mapping(load_file(str(path)), str(path))
        with np.load(path, allow_pickle=False) as z:
            return cls.from_mapping({k: z[k] for k in z.files}, str(path))

    def as_dict(self) -> dict[str, np.ndarray]:
        return {k: np.ascontiguousarray(getattr(self, k), dtype=np.float32) for k in REQUIRED_KEYS}


class FaceDecoder(nn.Module):
    """(shape [N,K], expression [N,E], jaw [N,1]) -> vertices [N,468,3] mm, head frame."""

    def __init__(self, arrays: FaceModelArrays):
        super().__init__()
        self.register_buffer("mean", torch.from_numpy(arrays.mean.copy()))
        self.register_buffer("shape_basis", torch.from_numpy(arrays.shape_basis.copy()))
        self.register_buffer("expression_basis", torch.from_numpy(arrays.expression_basis.copy()))
        self.register_buffer("jaw_weights", torch.from_numpy(arrays.jaw_weights.copy()))
        self.register_buffer("hinge", torch.from_numpy(arrays.jaw_hinge[0].copy()))
        self.register_buffer("axis", torch.from_numpy(arrays.jaw_hinge[1].copy()))

    @property
    def num_shape(self) -> int:
        return self.shape_basis.shape[0]

    @property
    def num_expression(self) -> int:
        return self.expression_basis.shape[0]

    def neutral(self, shape: torch.Tensor, expression: torch.Tensor) -> torch.Tensor:
        return (self.mean + torch.einsum("nk,kvc->nvc", shape, self.shape_basis)
                + torch.einsum("ne,evc->nvc", expression, self.expression_basis))

    def jaw_rotation(self, jaw: torch.Tensor) -> torch.Tensor:
        return axis_angle_to_matrix(jaw * self.axis)  # [N,3,3]

    def pose_jaw(self, v0: torch.Tensor, jaw: torch.Tensor) -> torch.Tensor:
        rj = self.jaw_rotation(jaw)
        d = v0 - self.hinge
        rotated = d @ rj.transpose(-1, -2) + self.hinge
        w = self.jaw_weights[:, None]
        return v0 + w * (rotated - v0)

    def forward(self, shape: torch.Tensor, expression: torch.Tensor, jaw: torch.Tensor) -> torch.Tensor:
        return self.pose_jaw(self.neutral(shape, expression), jaw)


def inter_ocular_px(landmarks: torch.Tensor) -> torch.Tensor:
    """Image-plane distance between the outer eye corners, [N] px (the error normaliser we report)."""
    d = landmarks[:, RIGHT_EYE_OUTER, :2] - landmarks[:, LEFT_EYE_OUTER, :2]
    return torch.sqrt((d * d).sum(-1))
