"""Face Mesh landmarker: image + ROIs -> 468 landmarks (image px) and presence per face."""
from __future__ import annotations

from typing import Tuple

import numpy as np

from ._base import Stage


class Landmarker(Stage):
    key = "landmarker"
    inputs = ("image", "rois")
    outputs = ("landmarks", "presence")

    def run(self, image: np.ndarray, rois: np.ndarray) -> Tuple[np.ndarray, np.ndarray]:
        if len(rois) == 0:  # nothing to do; do not run the graph on an empty batch
            return np.zeros((0, 468, 3), np.float32), np.zeros((0,), np.float32)
        out = self._run({"image": image, "rois": np.ascontiguousarray(rois, np.float32)})
        return out["landmarks"], out["presence"].reshape(-1)
