"""Face fit: landmarks (image px) -> FLAME-style face parameters and weak-perspective pose."""
from __future__ import annotations

from typing import Dict

import numpy as np

from ._base import Stage


class FaceFitter(Stage):
    key = "face_fit"
    inputs = ("landmarks",)
    outputs = ("shape", "expression", "jaw", "rotation", "translation", "scale")

    def run(self, landmarks: np.ndarray) -> Dict[str, np.ndarray]:
        return self._run({"landmarks": np.ascontiguousarray(landmarks, np.float32)})
