"""MediaPipe's own face pipeline on a folder of PNGs: the reference side of vision_real_photos.py.

Runs in a separate environment with mediapipe==0.10.21 and its own dependencies (they conflict with the
project's), driven by benchmarks/vision_real_photos.py through a subprocess:

    python3.11 -m venv /work/mpvenv && /work/mpvenv/bin/pip install mediapipe==0.10.21
    /work/mpvenv/bin/python benchmarks/vision_mediapipe_side.py IN_DIR OUT.json [--refine]

For each image: mp.solutions.face_mesh.FaceMesh(static_image_mode=True, max_num_faces=20,
refine_landmarks=False, min_detection_confidence=0.5) -> 468 landmarks per face in image pixels
(MediaPipe's normalised x * W, y * H; z * W, as MediaPipe scales z like x). --refine:
refine_landmarks=True, the attention mesh's 478 landmarks (refined eyes and lips, 10 iris points).
"""
from __future__ import annotations

import json
import sys
from pathlib import Path


def main(argv) -> int:
    import cv2
    import mediapipe as mp

    refine = "--refine" in argv
    argv = [a for a in argv if a != "--refine"]
    src, out = Path(argv[0]), Path(argv[1])
    res = {"mediapipe": mp.__version__, "refine_landmarks": refine, "images": {}}
    with mp.solutions.face_mesh.FaceMesh(static_image_mode=True, max_num_faces=20, refine_landmarks=refine,
                                         min_detection_confidence=0.5) as fm:
        for p in sorted(src.glob("*.png")):
            bgr = cv2.imread(str(p), cv2.IMREAD_COLOR)
            h, w = bgr.shape[:2]
            r = fm.process(cv2.cvtColor(bgr, cv2.COLOR_BGR2RGB))
            faces = []
            for f in r.multi_face_landmarks or []:
                faces.append([[l.x * w, l.y * h, l.z * w] for l in f.landmark])
            res["images"][p.stem] = faces
    out.write_text(json.dumps(res))
    return 0


if __name__ == "__main__":
    raise SystemExit(main(sys.argv[1:]))
