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
    full_range: use only the full-range detector (small/distant faces) instead of the short-range one.
    fallback: with the short-range detector, also run the full-range one (when the bundle has it) whenever
        the short-range one finds fewer faces than ``max_faces`` (always when ``max_faces`` is None), and
        add the faces it finds that overlap none found already (each Face says which detector found it).
    recrop: when a face's landmark presence is below the threshold or its landmarks' eye line is more
        than ``RECROP_ROLL_DEGREES`` off the crop's rotation, crop again from the landmarks (as MediaPipe
        does between video frames) and keep the better result (needs a landmarker with the re-crop outputs).
    refine_landmarks: run the bundle's optional 478-point attention mesh (``landmarker_attention``: eyes and
        lips refined, plus the iris, ``Face.iris``) instead of its 468-point landmarker, as MediaPipe's
        ``refine_landmarks=True``. Off by default: it finds fewer hard faces (benchmarks/results/
        vision_attention_mesh.md). A bundle without the model is an error unless its landmarker is 478-point.
    num_threads: ONNX Runtime intra-op threads per session (1 gives the parity-tested, most predictable timing).
    sex: None / "unknown" (0.5), "male" (1.0) or "female" (0.0), the skull regressor's covariate.
    """

    score_threshold: Optional[float] = None
    max_faces: Optional[int] = 1
    presence_threshold: Optional[float] = None
    full_range: bool = False
    num_threads: int = 1
    fallback: bool = True
    recrop: bool = True
    refine_landmarks: bool = False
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
        for name in ("full_range", "fallback", "recrop", "refine_landmarks"):
            if not isinstance(getattr(self, name), bool):
                raise OptionsError(f"{name} must be True or False, got {getattr(self, name)!r}")
        if self.sex not in SEX_VALUES:
            raise OptionsError(f"sex must be None, 'unknown', 'male' or 'female', got {self.sex!r}")
        return self

    @property
    def sex_value(self) -> float:
        return SEX_VALUES[self.sex]

    def replace(self, **changes) -> "PredictorOptions":
        return dataclasses.replace(self, **changes)
