"""The attention mesh (478 points, iris) side by side with MediaPipe's refine_landmarks=True (issue #11).

    python benchmarks/vision_attention_mesh.py --bundle DIR478 [--bundle468 sdk/cranio/models/default]
        [--mediapipe-python /work/mpvenv/bin/python]

DIR478: a bundle whose landmarker is the attention mesh (cranio_export.nets.export_vision --landmarks 478,
then cranio_export.build_bundle --base ...). Photos: those of benchmarks/vision_real_photos.py (real photos
from registry packages and their variants). MediaPipe: mediapipe==0.10.21 mp.solutions.face_mesh
(static_image_mode, refine_landmarks=True) in its own environment (vision_mediapipe_side.py --refine).
cranio: the Python runtime with the detector crop only (fallback and re-crop off, i.e. MediaPipe's own
pipeline), so both sides crop alike; faces matched as in vision_real_photos.py.

Per region, for the faces both find: mean 2D distance in px and in % of the inter-ocular distance (outer
eye corners 33-263): the 468 mesh points, the refined lips (80) and eyes (2 x 71), the 10 iris points;
the iris centre and radius (Face.iris) against the same quantities of MediaPipe's points. Also the
landmarker's CPU time per face (one thread, process_time p50) for the 468 and the 478 bundle.
Writes benchmarks/results/vision_attention_mesh.md.
"""
from __future__ import annotations

import argparse
import json
import os
import platform
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import cv2
import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
import vision_real_photos as vrp  # noqa: E402  (also puts sdk/ on the path)

import cranio  # noqa: E402
from cranio.face import iris_from_landmarks  # noqa: E402

OUT = vrp.REPO / "benchmarks" / "results" / "vision_attention_mesh.md"
# tensors_to_face_landmarks_with_attention.pbtxt index maps (as export/cranio_export/nets/facemesh.py)
sys.path.insert(0, str(vrp.REPO / "export"))
from cranio_export.nets.facemesh import LEFT_EYE_MAP, LIPS_MAP, RIGHT_EYE_MAP  # noqa: E402

REGIONS = {"mesh 468": list(range(468)), "lips 80": LIPS_MAP, "eyes 142": LEFT_EYE_MAP + RIGHT_EYE_MAP,
           "iris 10": list(range(468, 478))}


def run_mediapipe_refined(python: str, imgs: list[dict]) -> dict:
    with tempfile.TemporaryDirectory() as d:
        d = Path(d)
        for it in imgs:
            cv2.imwrite(str(d / f"{it['name']}.png"), it["image"][:, :, ::-1])
        out = d / "mp.json"
        r = subprocess.run([python, str(Path(__file__).with_name("vision_mediapipe_side.py")), str(d), str(out),
                            "--refine"], capture_output=True, text=True)
        if r.returncode != 0:
            raise SystemExit(f"MediaPipe side failed ({python}):\n{r.stderr[-3000:]}")
        return json.loads(out.read_text())


def landmarker_ms(bundle_dir, imgs: list[dict], reps: int = 30) -> float:
    """CPU ms (process_time) per face of the landmarker stage alone, p50, one thread."""
    p = cranio.Predictor.from_bundle(bundle_dir, max_faces=1, fallback=False, recrop=False, num_threads=1)
    times = []
    for it in imgs:
        det = p.detect(it["image"])
        if len(det) == 0:
            continue
        rois = det.rois[:1]
        p.landmarker.run(it["image"], rois)
        for _ in range(reps):
            t = time.process_time()
            p.landmarker.run(it["image"], rois)
            times.append(time.process_time() - t)
    return 1e3 * float(np.median(times))


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--bundle", required=True, help="bundle with the 478-point attention-mesh landmarker")
    ap.add_argument("--bundle468", default=str(vrp.REPO / "sdk" / "cranio" / "models" / "default"),
                    help="a 468-point bundle for the speed comparison")
    ap.add_argument("--mediapipe-python", default="/work/mpvenv/bin/python")
    a = ap.parse_args(argv)
    imgs = vrp.images()
    mp = run_mediapipe_refined(a.mediapipe_python, imgs)
    if not mp.get("refine_landmarks"):
        raise SystemExit("the MediaPipe side did not run with refine_landmarks=True")
    pred = cranio.Predictor.from_bundle(a.bundle, max_faces=0, fallback=False, recrop=False)
    errs = {k: [] for k in REGIONS}
    iris_c, iris_r, rows = [], [], []
    n_mp = n_match = 0
    for it in imgs:
        ref = [np.asarray(f, np.float64) for f in mp["images"][it["name"]]]
        faces = pred.predict_rgb(it["image"])
        got = [np.asarray(f.landmarks, np.float64) for f in faces]
        if got and got[0].shape[0] != 478:
            raise SystemExit(f"{a.bundle}: landmarker gives {got[0].shape[0]} points, not 478")
        pairs = vrp.match(ref, got)
        n_mp += len(ref)
        n_match += len(pairs)
        worst = {}
        for i, j in pairs:
            r, g, io = ref[i], got[j], vrp.iod(ref[i])
            d = np.linalg.norm(r[:, :2] - g[:, :2], axis=1)
            for k, idx in REGIONS.items():
                errs[k].append((float(d[idx].mean()), 100.0 * float(d[idx].mean()) / io))
                worst[k] = max(worst.get(k, 0.0), 100.0 * float(d[idx].mean()) / io)
            ri, gi = iris_from_landmarks(r.astype(np.float32)), faces[j].iris
            iris_c += list(np.linalg.norm(ri[:, :2] - gi[:, :2], axis=1))
            iris_r += list(np.abs(ri[:, 2] - gi[:, 2]))
        rows.append((it["name"], len(ref), len(got), len(pairs), worst))
    ms468 = landmarker_ms(a.bundle468, imgs[:6])
    ms478 = landmarker_ms(a.bundle, imgs[:6])

    lines = ["# The attention mesh (478 points) vs MediaPipe's refine_landmarks=True", "",
             f"Generated by `python benchmarks/vision_attention_mesh.py --bundle {vrp.repo_relative(Path(a.bundle))}`. "
             f"Machine: {platform.machine()} {platform.processor()}, CPython {platform.python_version()}, "
             f"onnxruntime CPU; load average {os.getloadavg()[0]:.1f} (2 cores shared with other jobs).", "",
             "MediaPipe: `mediapipe==0.10.21` `mp.solutions.face_mesh` (static_image_mode, refine_landmarks=True, "
             "max 20 faces, min_detection_confidence 0.5) in its own environment. cranio: the Python runtime on a "
             "bundle whose landmarker is `face_landmark_with_attention.tflite` ported with its MediaPipe custom ops "
             "(export/cranio_export/nets/mediapipe_ops.py) and MediaPipe's refinement index maps; detector crop only "
             "(fallback and re-crop off), as MediaPipe crops. Photos: those of vision_real_photos.py.", "",
             "## Summary", "",
             f"- faces MediaPipe finds: {n_mp}; matched by cranio: {n_match}", ""]
    lines += ["| points | mean px, median over faces | max px | mean % IOD, median | mean % IOD, max |",
              "|---|---|---|---|---|"]
    for k, v in errs.items():
        px, pct = np.asarray(v).T if v else (np.zeros(1), np.zeros(1))
        lines.append(f"| {k} | {np.median(px):.3f} | {px.max():.3f} | {np.median(pct):.3f} | {pct.max():.3f} |")
    ic, ir = np.asarray(iris_c), np.asarray(iris_r)
    lines += ["", f"- iris centre (Face.iris x, y): median {np.median(ic):.3f} px, max {ic.max():.3f} px; iris radius: "
              f"median {np.median(ir):.4f} px, max {ir.max():.4f} px (against the same formula on MediaPipe's points)",
              f"- landmarker CPU time per face (one thread, p50 of process_time over {6} photos x 30 runs): "
              f"468-point {ms468:.2f} ms, 478-point attention mesh {ms478:.2f} ms ({ms478 / ms468:.2f}x)", "",
              "## Per image (worst matched face, mean % IOD)", "",
              "| image | MediaPipe | cranio | matched | mesh 468 | lips | eyes | iris |", "|---|---|---|---|---|---|---|---|"]
    for name, nr, ng, nm, w in rows:
        cell = [f"{w[k]:.2f}" if k in w else "-" for k in REGIONS]
        lines.append(f"| {name} | {nr} | {ng} | {nm} | " + " | ".join(cell) + " |")
    OUT.write_text("\n".join(lines) + "\n")
    print("\n".join(lines[:24]))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
