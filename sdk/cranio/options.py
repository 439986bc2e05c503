"""Predictor options (see docs/contract.md, "Runtime options and session settings")."""
from __future__ import annotations

import dataclasses
import math
from typing import Optional

from .errors import OptionsError

#: Sex covariate values of the skull regressor (contract: 1 = male, 0 = female, 0.5 = unknown).
SEX_VALUES = {None: 0.5, "unknown": 0.5, "male": 1.0, "female": 0.0}


@dataclasses.dataclass(frozen=True)
class PredictorOptions:
    """How a :class:`cranio.Predictor` runs.

    score_threshold: minimum detector score; None = the bundle manifest's ``thresholds.detection_score``.
    max_faces: keep at most this many detections (highest scores first); None = all detections.
    presence_threshold: drop faces whose landmark presence is below it; None = manifest ``thresholds.presence``.
    full_range: use the full-range detector (small/distant faces) instead of the short-range one.
    num_threads: ONNX Runtime intra-op threads per session (1 gives the parity-tested, most predictable timing).
    sex: None / "unknown" (0.5), "male" (1.0) or "female" (0.0), the skull regressor's covariate.
    """

    score_threshold: Optional[float] = None
    max_faces: Optional[int] = 1
    presence_threshold: Optional[float] = None
    full_range: bool = False
    num_threads: int = 1
    sex: Optional[str] = None

    def __post_init__(self) -> None:
        self.validate()

    def validate(self) -> "PredictorOptions":
        for name in ("score_threshold", "presence_threshold"):
            v = getattr(self, name)
            if v is None:
                continue
            if isinstance(v, bool) or not isinstance(v, (int, float)) or not math.isfinite(v) or not 0.0 <= v <= 1.0:
                raise OptionsError(f"{name} must be a number in [0, 1] or None, got {v!r}")
        if self.max_faces is not None and (
            isinstance(self.max_faces, bool) or not isinstance(self.max_faces, int) or self.max_faces < 1
        ):
            raise OptionsError(f"max_faces must be an integer >= 1 or None (all faces), got {self.max_faces!r}")
        if isinstance(self.num_threads, bool) or not isinstance(self.num_threads, int) or self.num_threads < 1:
            raise OptionsError(f"num_threads must be an integer >= 1, got {self.num_threads!r}")
        if not isinstance(self.full_range, bool):
            raise OptionsError(f"full_range must be True or False, got {self.full_range!r}")
        if self.sex not in SEX_VALUES:
            raise OptionsError(f"sex must be None, 'unknown', 'male' or 'female', got {self.sex!r}")
        return self

    @property
    def sex_value(self) -> float:
        return SEX_VALUES[self.sex]

    def replace(self, **changes) -> "PredictorOptions":
        return dataclasses.replace(self, **changes)
