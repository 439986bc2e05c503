"""Skull regressor (face shape + sex -> 50 PCA coefficients) and skull decoder (coefficients + jaw
[+ face shape, whose face the skull is kept inside] -> vertices)."""
from __future__ import annotations

import numpy as np

from ._base import Stage


class SkullRegressor(Stage):
    key = "skull_regressor"
    inputs = ("shape", "sex")
    outputs = ("skull_coeffs",)

    def run(self, shape: np.ndarray, sex: float) -> np.ndarray:
        sex_col = np.full((shape.shape[0], 1), sex, np.float32)
        return self._run({"shape": np.ascontiguousarray(shape, np.float32), "sex": sex_col})["skull_coeffs"]


class SkullDecoder(Stage):
    key = "skull_decoder"
    inputs = ("skull_coeffs", "jaw")
    outputs = ("vertices",)

    def __init__(self, *args, **kwargs):
        super().__init__(*args, **kwargs)
        # Optional input: decoders with skin clearance also take the face identity shape.
        self.takes_shape = any(t.name == "shape" for t in self.spec.inputs)

    def run(self, coeffs: np.ndarray, jaw: np.ndarray, shape: np.ndarray) -> np.ndarray:
        feeds = {"skull_coeffs": np.ascontiguousarray(coeffs, np.float32),
                 "jaw": np.ascontiguousarray(jaw, np.float32).reshape(-1, 1)}
        if self.takes_shape:
            feeds["shape"] = np.ascontiguousarray(shape, np.float32)
        return self._run(feeds)["vertices"]
