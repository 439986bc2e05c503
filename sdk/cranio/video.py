"""One skull from a video of one person (issue #15 item 3): frames decoded with OpenCV, well-spread
frames chosen, then the several-photos estimate of :mod:`cranio.person`.

Choice of frames (deterministic for a given file and decoder):

* candidates: every ``step``-th frame, ``step = ceil(frame_count / MAX_CANDIDATES)`` (every frame of a
  short clip; at most about MAX_CANDIDATES for a long one), each run through the photo pipeline (best face);
* sharpness: variance of the Laplacian of the face box (grey, float64); frames below
  ``BLUR_FRACTION`` x the median of the frames with a face are motion blur and are not chosen;
* spread: greedy farthest-point choice in (yaw, pitch) degrees, starting from the sharpest frame; each
  next frame is the one farthest from all chosen so far (ties: sharper, then earlier), up to
  ``max_frames``. The chosen frames go to :func:`cranio.person.predict_person` in frame order.

The C++ runtime has no video decoder: an app decodes the frames itself and calls
``Predictor::PredictPerson`` with the frames it picks (docs/runtime_cpp.md).
"""
from __future__ import annotations

import dataclasses
import math
import os
from pathlib import Path
from typing import Any, Dict, List, Optional, Union

import numpy as np

from .errors import ImageError
from .person import NoUsableView, PersonResult, predict_person

VIDEO_EXTS = frozenset({".mp4", ".mov", ".avi", ".mkv", ".webm", ".m4v"})
MAX_CANDIDATES = 48
MAX_FRAMES = 8
BLUR_FRACTION = 0.5


@dataclasses.dataclass
class VideoFrame:
    """A decoded candidate frame: its index in the video, time (s), and the best face's sharpness."""
    index: int
    time_s: float
    sharpness: Optional[float]  # None: no face in the frame


@dataclasses.dataclass
class VideoResult:
    """:class:`PersonResult` of the chosen frames (``person.views[i]`` is ``frames[i]``), with the video's facts."""
    person: PersonResult
    frames: List[VideoFrame]
    frame_count: int  # frames decoded
    candidates: int  # frames run through the photo pipeline
    fps: Optional[float]
    image_size: List[int]  # [W, H]

    def to_dict(self) -> Dict[str, Any]:
        d = self.person.to_dict()
        for v, f in zip(d["views"], self.frames):
            v["frame"] = f.index
            v["time_s"] = f.time_s
            v["sharpness"] = f.sharpness
        return {"input_type": "video", "image_size": self.image_size, "fps": self.fps,
                "frames_decoded": self.frame_count, "frames_examined": self.candidates, **d}


def _sharpness(rgb: np.ndarray, box: np.ndarray) -> float:
    import cv2

    h, w = rgb.shape[:2]
    x0, y0 = max(0, int(math.floor(box[0]))), max(0, int(math.floor(box[1])))
    x1, y1 = min(w, int(math.ceil(box[2]))), min(h, int(math.ceil(box[3])))
    if x1 - x0 < 3 or y1 - y0 < 3:
        return 0.0
    grey = cv2.cvtColor(np.ascontiguousarray(rgb[y0:y1, x0:x1]), cv2.COLOR_RGB2GRAY)
    return float(cv2.Laplacian(grey, cv2.CV_64F).var())


def choose_frames(poses: np.ndarray, sharpness: np.ndarray, max_frames: int) -> List[int]:
    """Indices (ascending) of up to max_frames rows of poses [n, 2] (yaw, pitch deg): sharp and spread."""
    n = len(poses)
    if n == 0:
        return []
    ok = np.flatnonzero(sharpness >= BLUR_FRACTION * np.median(sharpness))
    chosen = [int(ok[np.argmax(sharpness[ok])])]  # argmax: the first of equal values
    while len(chosen) < min(max_frames, len(ok)):
        rest = np.array([i for i in ok if i not in chosen])
        dist = np.min(np.linalg.norm(poses[rest][:, None] - poses[chosen][None], axis=2), axis=1)
        order = np.lexsort((rest, -sharpness[rest], -dist))  # farthest, then sharper, then earlier
        chosen.append(int(rest[order[0]]))
    return sorted(chosen)


def predict_video(predictor: Any, path: Union[str, os.PathLike], max_frames: int = MAX_FRAMES,
                  joint: bool = False) -> VideoResult:
    """See the module docstring. Raises ImageError for a file that cannot be opened or decoded as a
    video, :class:`cranio.person.NoUsableView` when no examined frame has a face. ``joint``: as
    :func:`cranio.person.predict_person`'s (every frame has the video's size)."""
    import cv2

    if isinstance(max_frames, bool) or not isinstance(max_frames, int) or max_frames < 1:
        raise ValueError(f"max_frames must be an integer >= 1, got {max_frames!r}")
    p = Path(path)
    if not p.is_file():
        raise ImageError(f"{p}: no such file" if not p.exists() else f"{p}: not a regular file")
    with open(p, "rb"):  # unreadable (permissions): the OS's reason, not OpenCV's silence
        pass
    cap = cv2.VideoCapture(str(p))
    try:
        if not cap.isOpened():
            raise ImageError(f"{p}: cannot be read as a video (not a video, or a codec OpenCV lacks)")
        total = int(cap.get(cv2.CAP_PROP_FRAME_COUNT) or 0)
        fps = float(cap.get(cv2.CAP_PROP_FPS) or 0.0)
        fps = fps if math.isfinite(fps) and fps > 0 else None
        step = max(1, math.ceil(total / MAX_CANDIDATES)) if total > 0 else 1
        faces, frames, size, i = [], [], None, 0
        while True:
            ok, bgr = cap.read()
            if not ok:
                break
            if i % step == 0 and len(frames) < MAX_CANDIDATES * 2:  # the cap: a frame count the container lied about
                rgb = np.ascontiguousarray(bgr[:, :, ::-1])
                size = [int(rgb.shape[1]), int(rgb.shape[0])]
                found = predictor.predict_rgb(rgb)
                t = i / fps if fps else float(cap.get(cv2.CAP_PROP_POS_MSEC) or 0.0) / 1000.0
                f = found[0] if found else None
                faces.append(f)
                frames.append(VideoFrame(i, round(t, 6), None if f is None else _sharpness(rgb, f.box)))
            i += 1
    finally:
        cap.release()
    if i == 0:
        raise ImageError(f"{p}: no frame could be decoded (not a video, or a codec OpenCV lacks)")
    have = [j for j, f in enumerate(faces) if f is not None]
    if not have:
        raise NoUsableView(f"{p}: no face found in any of the {len(frames)} frames examined ({i} decoded)")
    poses = np.array([[faces[j].pose.euler_degrees()[k] for k in ("yaw", "pitch")] for j in have], np.float64)
    sharp = np.array([frames[j].sharpness for j in have], np.float64)
    pick = [have[j] for j in choose_frames(poses, sharp, max_frames)]
    person = predict_person(predictor, [faces[j] for j in pick], [""] * len(pick), [size] * len(pick), joint)
    for k, v in enumerate(person.views):  # view indices count chosen frames; the frame index is in frames
        v.index = k
    return VideoResult(person, [frames[j] for j in pick], i, len(frames), fps, size)


__all__ = ["VIDEO_EXTS", "VideoFrame", "VideoResult", "choose_frames", "predict_video"]
