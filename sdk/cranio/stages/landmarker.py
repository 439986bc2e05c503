"""Face Mesh landmarker: image + ROIs -> 468 landmarks (478 for the attention mesh: refined eyes and
lips plus 10 iris points, the first 468 the same mesh) in image px and presence per face, plus (bundles
exported since the re-crop, docs/contract.md) the ROI the landmarks imply, the ROI's roll error and
the fraction of landmarks inside the image."""
from __future__ import annotations

from typing import NamedTuple, Optional

import numpy as np

from ..errors import BundleError
from ._base import Stage

#: outputs a landmarker may add to the contract's two; all three or none
RECROP_OUTPUTS = ("landmark_rois", "roll_offset", "in_image")
#: landmark counts a landmarker may output: Face Mesh, or the attention mesh with the iris
LANDMARK_COUNTS = (468, 478)


class LandmarkResult(NamedTuple):
    landmarks: np.ndarray                # [N, 468 or 478, 3] image px
    presence: np.ndarray                 # [N]
    landmark_rois: Optional[np.ndarray]  # [N, 2, 3] or None (older landmarker)
    roll_offset: Optional[np.ndarray]    # [N] degrees or None
    in_image: Optional[np.ndarray]       # [N] fraction or None


class Landmarker(Stage):
    key = "landmarker"
    inputs = ("image", "rois")
    outputs = ("landmarks", "presence")

    def __init__(self, *args, **kwargs):
        super().__init__(*args, **kwargs)
        have = {t.name for t in self.spec.outputs}
        shape = next(t.shape for t in self.spec.outputs if t.name == "landmarks")
        if len(shape) != 3 or shape[1] not in LANDMARK_COUNTS or shape[2] != 3:
            raise BundleError(f"{self.key} ({self.spec.file}): output landmarks has shape {list(shape)}, "
                              f"expected [N, 468, 3] or [N, 478, 3]")
        self.num_landmarks = int(shape[1])
        self.recrop = all(n in have for n in RECROP_OUTPUTS)
        if self.recrop:
            self.outputs = self.outputs + RECROP_OUTPUTS

    def run(self, image: np.ndarray, rois: np.ndarray) -> LandmarkResult:
        n = len(rois)
        if n == 0:  # nothing to do; do not run the graph on an empty batch
            z = np.zeros((0,), np.float32)
            return LandmarkResult(np.zeros((0, self.num_landmarks, 3), np.float32), z,
                                  np.zeros((0, 2, 3), np.float32) if self.recrop else None,
                                  z if self.recrop else None, z if self.recrop else None)
        rois = np.ascontiguousarray(rois, np.float32)
        if n == 1:
            out = self._run({"image": image, "rois": rois})
        else:  # one face per graph run: ONNX Runtime runs 4 crops in one batch ~8 % slower than 4 runs of
            # one (their activations outgrow the cache), and roll_offset's last bits depend on the batch
            # (vectorised loop tails): the C++ runtime (landmarker.cc) splits the same way
            runs = [self._run({"image": image, "rois": rois[i:i + 1]}) for i in range(n)]
            out = {k: np.concatenate([r[k] for r in runs]) for k in self.outputs}
        if not self.recrop:
            return LandmarkResult(out["landmarks"], out["presence"].reshape(-1), None, None, None)
        return LandmarkResult(out["landmarks"], out["presence"].reshape(-1), out["landmark_rois"].reshape(-1, 2, 3),
                              out["roll_offset"].reshape(-1), out["in_image"].reshape(-1))
