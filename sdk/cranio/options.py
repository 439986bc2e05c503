"""Predictor options (see docs/contract.md, "Runtime options and session settings")."""
from __future__ import annotations

import dataclasses
import math
import os
from typing import Optional, Union

from .errors import OptionsError

#: The subject's sex, mapped to the skull regressor's covariate (contract: 1 = male, 0 = female, 0.5 =
#: unknown); the C/C++ enums (CRANIO_SEX_* / cranio::Sex) and Java's org.cranio.Sex name the same three.
SEX_VALUES = {"unknown": 0.5, "female": 0.0, "male": 1.0}


@dataclasses.dataclass(frozen=True)
class PredictorOptions:
    """How a :class:`cranio.Predictor` runs.

    score_threshold: minimum detector score; None = the bundle manifest's ``thresholds.detection_score``.
    max_faces: keep at most this many detections (highest scores first); 0 = all faces (the same in
        every API: C++ PredictorOptions, C cranio_options_set_max_faces, Java, web).
    presence_threshold: drop faces whose landmark presence is below it; None = manifest ``thresholds.presence``.
    full_range: use only the full-range detector (small/distant faces) instead of the short-range one.
    fallback: with the short-range detector, also run the full-range one (when the bundle has it) whenever
        the short-range one finds fewer faces than ``max_faces`` (always when ``max_faces`` is 0), and
        add the faces it finds that overlap none found already (each Face says which detector found it).
    recrop: when a face's landmark presence is below the threshold or its landmarks' eye line is more
        than ``RECROP_ROLL_DEGREES`` off the crop's rotation, crop again from the landmarks (as MediaPipe
        does between video frames) and keep the better result (needs a landmarker with the re-crop outputs).
    refine_landmarks: run the bundle's optional 478-point attention mesh (``landmarker_attention``: eyes and
        lips refined, plus the iris, ``Face.iris``) instead of its 468-point landmarker, as MediaPipe's
        ``refine_landmarks=True``. Off by default: it finds fewer hard faces (benchmarks/results/
        vision_attention_mesh.md). A bundle without the model is an error unless its landmarker is 478-point.
    num_threads: ONNX Runtime intra-op threads per session (1 gives the parity-tested, most predictable timing).
    sex: "unknown" (covariate 0.5), "female" (0.0) or "male" (1.0), the skull regressor's covariate.
    output_face_params: run the face fit (``Face.face_params``, ``Face.pose``); False = landmarks only
        (as MediaPipe's output flags: the face_fit, skull_regressor and skull_decoder sessions are not
        even opened), which needs ``output_skull=False`` too.
    output_skull: run the skull regressor and decoder (``Face.skull``, ``Face.skull_coeffs``); False =
        face fit without a skull (their sessions are not opened). Faces of skipped stages have those
        fields None and the JSON omits them (docs/result_schema.md).
    session_cache_dir: a directory (created if missing) where each model's ONNX Runtime-optimised graph
        is kept for this machine, so that later Predictors skip ONNX Runtime's graph optimiser (about
        half of opening the sessions; the outputs are bitwise the same). None = off (the default). As
        OpenVINO's ``cache_dir``: opt-in, per machine, never part of a bundle; a bad cache file is
        rewritten, an unwritable directory gives one warning (docs/session_cache.md). The C++ runtime
        shares the same files.
    """

    score_threshold: Optional[float] = None
    max_faces: Optional[int] = 1
    presence_threshold: Optional[float] = None
    full_range: bool = False
    num_threads: int = 1
    fallback: bool = True
    recrop: bool = True
    refine_landmarks: bool = False
    sex: str = "unknown"
    output_face_params: bool = True
    output_skull: bool = True
    session_cache_dir: Union[None, str, "os.PathLike[str]"] = None

    def __post_init__(self) -> None:
        self.validate()

    def validate(self) -> "PredictorOptions":
        for name in ("score_threshold", "presence_threshold"):
            v = getattr(self, name)
            if v is None:
                continue
            if isinstance(v, bool) or not isinstance(v, (int, float)) or not math.isfinite(v) or not 0.0 <= v <= 1.0:
                raise OptionsError(f"{name} must be a number in [0, 1] or None, got {v!r}")
        if isinstance(self.max_faces, bool) or not isinstance(self.max_faces, int) or self.max_faces < 0:
            raise OptionsError(f"max_faces must be an integer >= 1, or 0 for all faces, got {self.max_faces!r}")
        if isinstance(self.num_threads, bool) or not isinstance(self.num_threads, int) or self.num_threads < 1:
            raise OptionsError(f"num_threads must be an integer >= 1, got {self.num_threads!r}")
        for name in ("full_range", "fallback", "recrop", "refine_landmarks", "output_face_params", "output_skull"):
            if not isinstance(getattr(self, name), bool):
                raise OptionsError(f"{name} must be True or False, got {getattr(self, name)!r}")
        if not isinstance(self.sex, str) or self.sex not in SEX_VALUES:
            raise OptionsError(f"sex must be 'unknown', 'female' or 'male', got {self.sex!r}")
        d = self.session_cache_dir
        if d is not None and (not isinstance(d, (str, os.PathLike)) or not isinstance(os.fspath(d), str)
                              or not os.fspath(d) or "\0" in os.fspath(d)):
            raise OptionsError(f"session_cache_dir must be a directory path (str or os.PathLike) or None, got {d!r}")
        if self.output_skull and not self.output_face_params:
            raise OptionsError("output_skull needs output_face_params (the skull is regressed from the fitted face "
                               "shape): for landmarks only set both False")
        return self

    @property
    def sex_value(self) -> float:
        return SEX_VALUES[self.sex]

    def replace(self, **changes) -> "PredictorOptions":
        return dataclasses.replace(self, **changes)
