"""Python runtime benchmark: end-to-end latency per 640x480 one-face image on one CPU thread, cold start,
peak RSS, and MediaPipe's own Python Face Mesh (mediapipe==0.10.21) on the same images as the anchor for
the landmark stage (speed, and landmark agreement in pixels / fraction of inter-ocular distance).

    python benchmarks/bench_python.py [--bundle PATH] [--runs 100] [--mediapipe-python /tmp/mpvenv/bin/python]
        [--out benchmarks/results/python_runtime.md]

MediaPipe is run in its own interpreter (a throwaway venv: `python3 -m venv /tmp/mpvenv &&
/tmp/mpvenv/bin/pip install mediapipe==0.10.21`) so its numpy/protobuf pins never touch the main
environment. File decode is excluded from every latency (images are decoded once up front).
"""
from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

from recorded import REPO, repo_relative  # benchmarks/recorded.py (the script's own folder)


def bench_images() -> dict:
    """640x480 one-face test images: the packaged astronaut sample and the cameraman photo (public domain)."""
    import cv2
    out = {"astronaut_640x480": cv2.imread(str(REPO / "sdk/cranio/samples/astronaut_640x480.jpg"))[:, :, ::-1]}
    cam = cv2.imread(str(REPO / "tests/fixtures/photos/camera.png"), cv2.IMREAD_GRAYSCALE)
    if cam is not None:
        cam = cv2.resize(cam, (640, 640), interpolation=cv2.INTER_AREA)[:480]
        out["cameraman_640x480"] = np.repeat(cam[:, :, None], 3, axis=2)
    return {k: np.ascontiguousarray(v) for k, v in out.items()}


COLD_CHILD = r"""
import json, sys, time, resource
t0 = time.perf_counter()
import cranio
t1 = time.perf_counter()
import numpy as np
img = np.load(sys.argv[2])
b = cranio.Bundle.load(sys.argv[1] or None)
tb = time.perf_counter()
p = cranio.Predictor.from_bundle(b)
t2 = time.perf_counter()
faces = p.predict(img)
t3 = time.perf_counter()
print(json.dumps({"import_ms": (t1 - t0) * 1e3, "load_ms": (t2 - t1) * 1e3, "first_predict_ms": (t3 - t2) * 1e3,
                  "faces": len(faces), "bundle_ms": (tb - t1) * 1e3,
                  "sessions_ms": {k: v * 1e3 for k, v in p.load_timings.items()}, "peak_rss_mb": resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024}))
"""

MP_CHILD = r"""
import json, os, sys, time, resource
if os.environ.get("CRANIO_BENCH_PIN"):  # one CPU core, for a like-for-like comparison with our 1 thread
    os.sched_setaffinity(0, {sorted(os.sched_getaffinity(0))[0]})
import numpy as np
t0 = time.perf_counter()
import mediapipe as mp
t1 = time.perf_counter()
runs = int(sys.argv[1]); out = {"version": mp.__version__, "import_ms": (t1 - t0) * 1e3, "images": {}}
for path in sys.argv[2:]:
    img = np.load(path)
    with mp.solutions.face_mesh.FaceMesh(static_image_mode=True, max_num_faces=1, refine_landmarks=False,
                                         min_detection_confidence=0.5) as fm:
        t = time.perf_counter(); r = fm.process(img); first = time.perf_counter() - t
        times = []
        for _ in range(runs):
            t = time.perf_counter(); r = fm.process(img); times.append(time.perf_counter() - t)
    lm = None
    if r.multi_face_landmarks:
        h, w = img.shape[:2]
        lm = [[p.x * w, p.y * h, p.z * w] for p in r.multi_face_landmarks[0].landmark]
    out["images"][path] = {"p50_ms": float(np.percentile(times, 50) * 1e3), "p90_ms": float(np.percentile(times, 90) * 1e3),
                           "first_ms": first * 1e3, "landmarks": lm}
out["peak_rss_mb"] = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024
print(json.dumps(out))
"""


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--bundle", default="", help="bundle dir/zip (default: the embedded default bundle)")
    ap.add_argument("--runs", type=int, default=100)
    ap.add_argument("--cold-repeats", type=int, default=3)
    ap.add_argument("--mediapipe-python", default="/tmp/mpvenv/bin/python")
    ap.add_argument("--out", default=str(REPO / "benchmarks/results/python_runtime.md"))
    args = ap.parse_args()

    import cranio
    from cranio.bench import machine_info, peak_rss_mb

    images = bench_images()
    tmp = Path(tempfile.mkdtemp(prefix="cranio_bench_"))
    npy = {}
    for k, v in images.items():
        npy[k] = tmp / f"{k}.npy"
        np.save(npy[k], v)

    # Cold start in fresh interpreters (median of a few): import, bundle load + sessions, first prediction.
    colds = []
    for _ in range(args.cold_repeats):
        r = subprocess.run([sys.executable, "-c", COLD_CHILD, args.bundle, str(npy["astronaut_640x480"])],
                           capture_output=True, text=True, check=True)
        colds.append(json.loads(r.stdout))
    cold = {k: float(np.median([c[k] for c in colds]))
            for k in ("import_ms", "load_ms", "first_predict_ms", "peak_rss_mb", "bundle_ms")}
    sessions = {k: float(np.median([c["sessions_ms"][k] for c in colds])) for k in colds[0]["sessions_ms"]}

    pred = cranio.Predictor.from_bundle(args.bundle or None, num_threads=1)
    rows, ours_lm = {}, {}
    for name, img in images.items():
        faces = pred.predict_rgb(img)
        for _ in range(5):
            pred.predict_rgb(img)
        per = {s: [] for s in cranio.predictor.STAGES}
        tot = []
        for _ in range(args.runs):
            tm = {}
            t = time.perf_counter()
            pred.predict_rgb(img, tm)
            tot.append(time.perf_counter() - t)
            for s, v in tm.items():
                per[s].append(v)
        rows[name] = {"faces": len(faces), "total_p50": np.percentile(tot, 50) * 1e3, "total_p90": np.percentile(tot, 90) * 1e3,
                      "stages": {s: (np.percentile(v, 50) * 1e3, np.percentile(v, 90) * 1e3) for s, v in per.items() if v}}
        ours_lm[name] = faces[0].landmarks if faces else None
    rss = peak_rss_mb()
    jpeg = REPO / "sdk/cranio/samples/astronaut_640x480.jpg"
    dec = []
    for _ in range(args.runs):
        t = time.perf_counter()
        cranio.load_image(jpeg)
        dec.append(time.perf_counter() - t)
    decode_p50 = float(np.percentile(dec, 50) * 1e3)

    mp_res, mp_err = {}, None
    if Path(args.mediapipe_python).exists():
        for label, pin in (("1 core", "1"), ("all cores", "")):
            env = {**os.environ, "GLOG_minloglevel": "2", "CRANIO_BENCH_PIN": pin}
            r = subprocess.run([args.mediapipe_python, "-c", MP_CHILD, str(args.runs), *[str(npy[k]) for k in images]],
                               capture_output=True, text=True, env=env)
            if r.returncode == 0:
                mp_res[label] = json.loads(r.stdout.strip().splitlines()[-1])
            else:
                mp_err = r.stderr.strip().splitlines()[-1] if r.stderr.strip() else f"exit {r.returncode}"
    else:
        mp_err = f"{args.mediapipe_python} not found (MediaPipe venv not installed)"

    # ours with as many threads as the machine has, to set beside MediaPipe on all cores
    ncpu = len(os.sched_getaffinity(0))
    pred_n = cranio.Predictor.from_bundle(pred.bundle, num_threads=ncpu)
    ours_n = {}
    for name, img in images.items():
        for _ in range(5):
            pred_n.predict_rgb(img)
        tot = []
        for _ in range(args.runs):
            t = time.perf_counter()
            pred_n.predict_rgb(img)
            tot.append(time.perf_counter() - t)
        ours_n[name] = float(np.percentile(tot, 50) * 1e3)

    load = os.getloadavg()
    m = machine_info()
    lines = ["# Python runtime benchmark", "",
             f"Recorded {time.strftime('%Y-%m-%d %H:%M UTC', time.gmtime())} by `python benchmarks/bench_python.py"
             f"{' --bundle ' + args.bundle if args.bundle else ''} --runs {args.runs}`.", "",
             f"Machine: {m['cpu']}, {m['logical_cpus']} logical CPUs, {m['system']}, Python {m['python']}, "
             f"onnxruntime {m['onnxruntime']}, OpenCV {m['opencv']}, numpy {m['numpy']}. Load average at the end "
             f"{load[0]:.2f} / {load[1]:.2f} / {load[2]:.2f} (the machine is shared: timings are noisy upward).", "",
             f"Bundle: {pred.bundle.name} {pred.bundle.version} ({repo_relative(pred.bundle.source)}). One ONNX Runtime thread per "
             "model (`num_threads=1`, inter-op 1). Latency excludes file decode (images decoded once up front); "
             "\"prepare\" is the contract's huge-image downscale, a no-op at 640x480.", "",
             "## End to end, 640x480 one-face images, 1 thread", "",
             "| image | faces | total p50 ms | total p90 ms | " + " | ".join(f"{s} p50" for s in cranio.predictor.STAGES[1:]) + " |",
             "|---|---|---|---|" + "---|" * len(cranio.predictor.STAGES[1:])]
    for name, r in rows.items():
        st = " | ".join(f"{r['stages'][s][0]:.2f}" if s in r["stages"] else "-" for s in cranio.predictor.STAGES[1:])
        lines.append(f"| {name} | {r['faces']} | {r['total_p50']:.2f} | {r['total_p90']:.2f} | {st} |")
    lines += ["", f"Target: <= 30 ms p50 end to end. For reference, decoding the 640x480 JPEG sample "
              f"(`cranio.load_image`, not included above) takes {decode_p50:.2f} ms p50.", "",
              "## Cold start and memory", "",
              f"Fresh interpreter, median of {args.cold_repeats}: import cranio {cold['import_ms']:.0f} ms; bundle load "
              f"+ validation (SHA-256 of every file) + session creation {cold['load_ms']:.0f} ms; first prediction "
              f"{cold['first_predict_ms']:.0f} ms; **cold start (load + first prediction) "
              f"{cold['load_ms'] + cold['first_predict_ms']:.0f} ms** (target <= 300 ms; with import "
              f"{cold['import_ms'] + cold['load_ms'] + cold['first_predict_ms']:.0f} ms). Of the load: bundle "
              f"read + SHA-256 + array checks {cold['bundle_ms']:.0f} ms; session creation per model: "
              + ", ".join(f"{k} {v:.0f} ms" for k, v in sessions.items()) + ".", "",
              f"Peak RSS (ru_maxrss): {cold['peak_rss_mb']:.0f} MB after one prediction in a fresh process; "
              f"{rss:.0f} MB in the benchmark process after {args.runs} runs per image.", "",
              "## MediaPipe Python Face Mesh on the same images (anchor for the landmark stage)", ""]
    if mp_res:
        v = next(iter(mp_res.values()))
        lines += [f"mediapipe {v['version']}, `solutions.face_mesh.FaceMesh(static_image_mode=True, max_num_faces=1, "
                  "refine_landmarks=False)` (detection + landmarks on every call, like ours), run in its own venv. "
                  "Its thread count is not settable in this API, so it is measured pinned to one CPU core "
                  "(`sched_setaffinity`, like-for-like with our 1 thread) and on all cores (beside ours with "
                  f"`num_threads={ncpu}`).", "",
                  "| image | MediaPipe 1 core p50 / p90 ms | ours 1 thread: detector+landmarker p50 / end-to-end p50 ms | "
                  f"MediaPipe all cores p50 ms | ours {ncpu} threads end-to-end p50 ms | landmark mean diff px | "
                  "diff / inter-ocular |", "|---|---|---|---|---|---|---|"]
        for name in images:
            r1 = mp_res.get("1 core", {}).get("images", {}).get(str(npy[name]))
            ra = mp_res.get("all cores", {}).get("images", {}).get(str(npy[name]))
            ours = rows[name]
            dl = ours["stages"].get("detector", (0, 0))[0] + ours["stages"].get("landmarker", (0, 0))[0]
            diff, rel = "-", "-"
            ref = r1 or ra
            if ref and ref["landmarks"] is not None and ours_lm[name] is not None:
                a, b = np.asarray(ref["landmarks"])[:468, :2], ours_lm[name][:, :2]
                d = np.linalg.norm(a - b, axis=1).mean()
                iod = np.linalg.norm(b[33] - b[263])
                diff, rel = f"{d:.2f}", f"{d / iod:.4f}"
            c1 = f"{r1['p50_ms']:.2f} / {r1['p90_ms']:.2f}" if r1 else "-"
            ca = f"{ra['p50_ms']:.2f}" if ra else "-"
            lines.append(f"| {name} | {c1} | {dl:.2f} / {ours['total_p50']:.2f} | {ca} | {ours_n[name]:.2f} | "
                         f"{diff} | {rel} |")
        lines += ["", f"MediaPipe peak RSS {v['peak_rss_mb']:.0f} MB; import {v['import_ms']:.0f} ms. Landmark "
                  "differences are over the 468 points' image x, y against MediaPipe's own pipeline (its detector "
                  "and ROI), so they mix detector/ROI and network differences."]
    if mp_err:
        lines.append(f"MediaPipe not measured{' (in part)' if mp_res else ''}: {mp_err}.")
    text = "\n".join(lines) + "\n"
    Path(args.out).parent.mkdir(parents=True, exist_ok=True)
    Path(args.out).write_text(text)
    print(text)
    return 0


if __name__ == "__main__":
    sys.exit(main())
