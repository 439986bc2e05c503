"""Accuracy measures of a face fit against synthetic ground truth, and its landmark residual."""
from __future__ import annotations

import numpy as np
import torch

from .face_model_arrays import FaceDecoder
from .rotations import rotation_angle_deg


def reprojection(dec: FaceDecoder, out: dict[str, torch.Tensor]) -> torch.Tensor:
    """Landmarks predicted by the fitted parameters: scale * R V + t, [N,468,3]."""
    v = dec(out["shape"], out["expression"], out["jaw"])
    return out["scale"][:, :, None] * (v @ out["rotation_matrix"].transpose(1, 2)) + out["translation"][:, None]


def residual_px(dec: FaceDecoder, out: dict[str, torch.Tensor], landmarks: torch.Tensor) -> torch.Tensor:
    """Mean image-plane distance, per face, between the landmarks and the fitted model (px)."""
    r = reprojection(dec, out)[..., :2] - landmarks[..., :2]
    d = torch.sqrt((r * r).sum(-1))
    ok = torch.isfinite(d)
    return torch.where(ok, d, torch.zeros_like(d)).sum(1) / ok.sum(1).clamp(min=1)


def errors(dec: FaceDecoder, out: dict[str, torch.Tensor], truth: dict[str, torch.Tensor]) -> dict[str, np.ndarray]:
    """Per-face errors: shape-coefficient RMSE (SD units), face vertex error (mm, pose removed:
    the fitted shape/expression/jaw decoded in the head frame vs the true ones), rotation (deg),
    scale (relative), translation (fraction of IOD), landmark residual (fraction of IOD)."""
    v_fit = dec(out["shape"], out["expression"], out["jaw"])
    v_true = dec(truth["shape"], truth["expression"], truth["jaw"])
    return {
        "shape_rmse": (out["shape"] - truth["shape"]).pow(2).mean(1).sqrt().numpy(),
        "vertex_mm": (v_fit - v_true).norm(dim=-1).mean(1).numpy(),
        "neutral_vertex_mm": (dec(out["shape"], 0 * out["expression"], 0 * out["jaw"])
                              - dec(truth["shape"], 0 * truth["expression"], 0 * truth["jaw"])
                              ).norm(dim=-1).mean(1).numpy(),
        "jaw_deg": torch.rad2deg((out["jaw"] - truth["jaw"]).abs())[:, 0].numpy(),
        "rotation_deg": rotation_angle_deg(out["rotation_matrix"].double(),
                                           truth["rotation_matrix"].double()).float().numpy(),
        "scale_rel": ((out["scale"] / truth["scale"])[:, 0] - 1).abs().numpy(),
        "translation_iod": ((out["translation"] - truth["translation"])[:, :2].norm(dim=-1) / truth["iod_px"]).numpy(),
        "residual_iod": (residual_px(dec, out, truth["landmarks"]) / truth["iod_px"]).numpy(),
    }


def summarise(errs: dict[str, np.ndarray]) -> dict[str, float]:
    return {k: float(np.mean(v)) for k, v in errs.items()}
