"""Skull regressor: face shape coefficients (+ sex) -> 50 skull PCA coefficients.

A residual MLP in the manner of AutoSkull, built *on top of* a linear map: the network output is
``linear(x) + mlp(x)``, the linear head is initialised from the closed-form ridge solution and the
MLP's last layer from zero, so training starts exactly at the best linear baseline and only keeps
what the validation set says is an improvement.

Input normalisation (per-feature mean/SD of the training inputs) and the sex covariate's centring
live inside the module so the exported ONNX graph takes the contract's raw inputs:
``shape`` [N,K] float32 and ``sex`` [N,1] float32 (1 male, 0 female, 0.5 unknown).
"""
from __future__ import annotations

from dataclasses import asdict, dataclass

import torch
from torch import nn

NUM_SKULL_COEFFS = 50


@dataclass(frozen=True)
class RegressorConfig:
    num_shape: int
    num_out: int = NUM_SKULL_COEFFS
    hidden: int = 128
    blocks: int = 3
    dropout: float = 0.1

    def to_dict(self) -> dict:
        return asdict(self)

    @staticmethod
    def from_dict(d: dict) -> "RegressorConfig":
        return RegressorConfig(**{k: (float(v) if k == "dropout" else int(v)) for k, v in d.items()})


class ResidualBlock(nn.Module):
    """Pre-norm residual block: x + W2 act(W1 LN(x))."""

    def __init__(self, width: int, dropout: float):
        super().__init__()
        self.norm = nn.LayerNorm(width)
        self.fc1 = nn.Linear(width, width)
        self.act = nn.SiLU()
        self.drop = nn.Dropout(dropout)
        self.fc2 = nn.Linear(width, width)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return x + self.fc2(self.drop(self.act(self.fc1(self.norm(x)))))


class SkullRegressor(nn.Module):
    def __init__(self, config: RegressorConfig):
        super().__init__()
        self.config = config
        k = config.num_shape
        # Normalisation of the raw inputs; set from training data by set_input_stats().
        self.register_buffer("shape_mean", torch.zeros(k))
        self.register_buffer("shape_std", torch.ones(k))
        self.linear = nn.Linear(k + 1, config.num_out)
        self.stem = nn.Linear(k + 1, config.hidden)
        self.blocks = nn.ModuleList(ResidualBlock(config.hidden, config.dropout) for _ in range(config.blocks))
        self.head_norm = nn.LayerNorm(config.hidden)
        self.head = nn.Linear(config.hidden, config.num_out)
        nn.init.zeros_(self.head.weight)
        nn.init.zeros_(self.head.bias)

    def set_input_stats(self, shape_mean: torch.Tensor, shape_std: torch.Tensor) -> None:
        self.shape_mean.copy_(shape_mean)
        self.shape_std.copy_(torch.clamp(shape_std, min=1e-6))

    def features(self, shape: torch.Tensor, sex: torch.Tensor) -> torch.Tensor:
        # sex 0.5 (unknown) maps to 0, so "unknown" sits between the sexes.
        return torch.cat([(shape - self.shape_mean) / self.shape_std, (sex - 0.5) * 2.0], dim=1)

    def forward(self, shape: torch.Tensor, sex: torch.Tensor) -> torch.Tensor:
        x = self.features(shape, sex)
        h = self.stem(x)
        for block in self.blocks:
            h = block(h)
        return self.linear(x) + self.head(self.head_norm(h))


def check_inputs(shape, sex, num_shape: int) -> None:
    """Clear errors for wrong shapes, used by the numpy-facing helpers."""
    if shape.ndim != 2 or shape.shape[1] != num_shape:
        raise ValueError(f"skull regressor: 'shape' must be [N,{num_shape}], got {tuple(shape.shape)}")
    if sex.ndim != 2 or sex.shape[1] != 1 or sex.shape[0] != shape.shape[0]:
        raise ValueError(f"skull regressor: 'sex' must be [N,1] with N={shape.shape[0]}, got {tuple(sex.shape)}")
