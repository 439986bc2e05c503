"""cranio (Python, one ONNX Runtime thread) beside MediaPipe's Python Face Mesh, in one run, interleaved,
CPU time per call (the machine is shared: wall time measures the neighbours too).

    python benchmarks/bench_vs_mediapipe.py [--mediapipe-python /work/mpvenv/bin/python] [--rounds 5]
        [--runs 20] [--bundle DIR] [--out benchmarks/results/speed_run.json] [--label TEXT]

MediaPipe (mediapipe==0.10.21, `solutions.face_mesh.FaceMesh(static_image_mode=True)`: detection and
landmarks on every call) runs in its own venv as a child process that stays alive and takes commands on
stdin, so the parent alternates blocks of cranio calls and MediaPipe calls on the same decoded images
(round r: cranio block, MediaPipe block, for every image). Times are CPU seconds of the whole process
(`time.process_time`: every thread, so MediaPipe's own worker threads count) per call; p50 over all
calls of all rounds. Images are decoded once up front (decode excluded on both sides).

Per-stage CPU for cranio comes from the predictor's own stage timers, with its clock switched to the
process CPU clock for this benchmark. The C++ runtime (cranio-cli bench, --cpp) is measured by its CPU
time per photo (children's rusage, see cpp_cpu_per_photo), once per round after round 0. `cranio predict DIR` (Python and C++, OBJ and GLB) per photo beside
`Predictor.predict(path)` on the same PNG: see cli_cpu_per_photo. Cold start: fresh interpreters, CPU time of `import cranio` +
`Predictor.from_bundle()` and of the first photo, beside `import mediapipe` + `FaceMesh()` and its first
photo (median of --cold-repeats).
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

from recorded import REPO, bytecode_env, repo_relative  # benchmarks/recorded.py (the script's own folder)

MP_SERVER = r"""
import json, sys, time
import numpy as np
import mediapipe as mp
meshes = {}
def mesh(n):
    if n not in meshes:
        meshes[n] = mp.solutions.face_mesh.FaceMesh(static_image_mode=True, max_num_faces=n,
                                                     refine_landmarks=False, min_detection_confidence=0.5)
    return meshes[n]
imgs = {}
print(json.dumps({"version": mp.__version__}), flush=True)
for line in sys.stdin:
    cmd = json.loads(line)
    if cmd.get("quit"):
        break
    p = cmd["image"]
    if p not in imgs:
        imgs[p] = np.load(p)
    img, fm = imgs[p], mesh(cmd["max_faces"])
    times, faces = [], 0
    for _ in range(cmd["runs"]):
        t = time.process_time(); r = fm.process(img); times.append(time.process_time() - t)
        faces = len(r.multi_face_landmarks or [])
    print(json.dumps({"times": times, "faces": faces}), flush=True)
"""

MP_COLD = r"""
import json, sys, time
t0 = time.process_time(); w0 = time.perf_counter()
import numpy as np
import mediapipe as mp
t1 = time.process_time()
fm = mp.solutions.face_mesh.FaceMesh(static_image_mode=True, max_num_faces=1, refine_landmarks=False)
t2 = time.process_time(); w2 = time.perf_counter()
img = np.load(sys.argv[1])
t3 = time.process_time()
r = fm.process(img)
t4 = time.process_time()
print(json.dumps({"import_s": t1 - t0, "ready_s": t2 - t0, "ready_wall_s": w2 - w0, "first_s": t4 - t3,
                  "faces": len(r.multi_face_landmarks or [])}))
"""

CRANIO_COLD = r"""
import json, sys, time
t0 = time.process_time(); w0 = time.perf_counter()
import cranio
t1 = time.process_time()
p = cranio.Predictor.from_bundle(sys.argv[1] or None, num_threads=1)
t2 = time.process_time(); w2 = time.perf_counter()
import numpy as np
img = np.load(sys.argv[2])
t3 = time.process_time()
faces = p.predict(img)
t4 = time.process_time()
faces = p.predict(img)
t5 = time.process_time()
print(json.dumps({"import_s": t1 - t0, "ready_s": t2 - t0, "ready_wall_s": w2 - w0, "first_s": t4 - t3,
                  "second_s": t5 - t4, "faces": len(faces)}))
"""


def bench_images() -> dict:
    """Decoded RGB test images: the 512x512 astronaut (the issue's photo), the packaged 640x480 sample,
    the same face at 1920x1080 and 4000x3000 (upscaled: what matters is the pixel count), and 1 vs 4 faces
    on one 512x512 canvas (the per-extra-face cost)."""
    import cv2
    ast = cv2.imread(str(REPO / "tests/fixtures/photos/astronaut.png"))[:, :, ::-1]
    s640 = cv2.imread(str(REPO / "sdk/cranio/samples/astronaut_640x480.jpg"))[:, :, ::-1]
    out = {"astronaut_512": ast, "astronaut_640x480": s640}
    for w, h in ((1920, 1080), (4000, 3000)):
        canvas = np.full((h, w, 3), 128, np.uint8)
        side = h  # the face photo scaled to the canvas height, centred
        big = cv2.resize(ast, (side, side), interpolation=cv2.INTER_LINEAR)
        x0 = (w - side) // 2
        canvas[:, x0:x0 + side] = big
        out[f"astronaut_{w}x{h}"] = canvas
    # 1 vs 4 faces on one 512x512 canvas: 256 px tiles around the astronaut's face (box from 512 px),
    # faces large enough for both short-range detectors (tiling the whole photo makes them too small)
    face = cv2.resize(ast[82:82 + 152, 149:149 + 152], (256, 256), interpolation=cv2.INTER_AREA)
    grey = np.full_like(face, 128)
    out["tiles512_1face"] = np.concatenate([np.concatenate([face, grey], 1), np.concatenate([grey, grey], 1)], 0)
    out["tiles512_4faces"] = np.concatenate([np.concatenate([face, face[:, ::-1]], 1),
                                             np.concatenate([face[:, ::-1], face], 1)], 0)
    return {k: np.ascontiguousarray(v) for k, v in out.items()}


#: image -> max_faces for both sides (MediaPipe needs a number; cranio would take 0 = all)
MAX_FACES = {"tiles512_1face": 4, "tiles512_4faces": 4}


class MediaPipe:
    def __init__(self, python: str):
        env = {**os.environ, "GLOG_minloglevel": "2", "TF_CPP_MIN_LOG_LEVEL": "3"}
        self.p = subprocess.Popen([python, "-c", MP_SERVER], stdin=subprocess.PIPE, stdout=subprocess.PIPE,
                                  stderr=subprocess.DEVNULL, text=True, env=env)
        self.version = json.loads(self._line())["version"]

    def _line(self) -> str:
        while True:
            line = self.p.stdout.readline()
            if not line:
                raise SystemExit("MediaPipe child exited")
            if line.startswith("{"):
                return line

    def run(self, path: Path, runs: int, max_faces: int) -> dict:
        self.p.stdin.write(json.dumps({"image": str(path), "runs": runs, "max_faces": max_faces}) + "\n")
        self.p.stdin.flush()
        return json.loads(self._line())

    def close(self) -> None:
        self.p.stdin.write('{"quit": true}\n')
        self.p.stdin.flush()
        self.p.wait(timeout=30)


def cpp_cpu_per_photo(cli: str, bundle: str, png: Path, runs: int) -> float:
    """CPU ms per photo of the C++ runtime: `cranio-cli bench` with 5 and 5 + runs timed runs, the
    difference of the children's CPU time over runs (bundle load, decode and warm-up cancel out; the
    CLI's own stage timers are wall clock, which a loaded machine inflates)."""
    import resource

    def cpu(n: int) -> float:
        before = resource.getrusage(resource.RUSAGE_CHILDREN)
        subprocess.run([cli, "bench", "--image", str(png), "--runs", str(n), "--threads", "1", "--json"]
                       + (["--bundle", bundle] if bundle else []), check=True, capture_output=True)
        after = resource.getrusage(resource.RUSAGE_CHILDREN)
        return (after.ru_utime - before.ru_utime) + (after.ru_stime - before.ru_stime)

    return (cpu(5 + runs) - cpu(5)) / runs * 1e3


def cli_cpu_per_photo(cmd: list, photo: Path, tmp: Path, n: int = 20) -> float:
    """CPU ms per photo of `cmd DIR -o OUT` (a predict CLI): runs on 1 and on 1 + n copies of the photo,
    the difference of the children's CPU time over n (start-up, bundle load and sessions cancel out)."""
    import resource
    import shutil

    def cpu(k: int) -> float:
        d = tmp / f"cli_in_{k}_{len(cmd)}"
        d.mkdir(exist_ok=True)
        for i in range(k):
            shutil.copy(photo, d / f"p{i:03d}{photo.suffix}")
        out = tmp / f"cli_out_{k}_{len(cmd)}_{Path(cmd[0]).name}"
        before = resource.getrusage(resource.RUSAGE_CHILDREN)
        subprocess.run(cmd + [str(d), "-o", str(out), "-q"], check=True, capture_output=True)
        after = resource.getrusage(resource.RUSAGE_CHILDREN)
        shutil.rmtree(out)
        return (after.ru_utime - before.ru_utime) + (after.ru_stime - before.ru_stime)

    return (cpu(1 + n) - cpu(1)) / n * 1e3


def p50(v) -> float:
    return float(np.percentile(np.asarray(v) * 1e3, 50)) if len(v) else float("nan")


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--bundle", default="", help="bundle dir/zip (default: the embedded default bundle)")
    ap.add_argument("--mediapipe-python", default="/work/mpvenv/bin/python")
    ap.add_argument("--rounds", type=int, default=5)
    ap.add_argument("--runs", type=int, default=20, help="calls per block")
    ap.add_argument("--cold-repeats", type=int, default=5)
    ap.add_argument("--images", default="", help="comma-separated subset of the image names")
    ap.add_argument("--cpp", default=str(REPO / "cpp_runtime/build/cranio-cli"),
                    help="cranio-cli of the C++ runtime (skipped when missing)")
    ap.add_argument("--cpp-images", default="astronaut_512,astronaut_4000x3000")
    ap.add_argument("--label", default="", help="what this run measures (recorded with it)")
    ap.add_argument("--out", default="", help="append the run's JSON here")
    args = ap.parse_args()

    import cranio
    import cranio.predictor as cp

    images = bench_images()
    if args.images:
        images = {k: images[k] for k in args.images.split(",")}
    tmp = Path(tempfile.mkdtemp(prefix="cranio_vs_mp_"))
    npy = {}
    for k, v in images.items():
        npy[k] = tmp / f"{k}.npy"
        np.save(npy[k], v)

    cp.time.perf_counter = time.process_time  # type: ignore[attr-defined]  # stage timers on the CPU clock
    preds = {}
    mp = MediaPipe(args.mediapipe_python) if Path(args.mediapipe_python).exists() else None
    ours = {k: {"total": [], "stages": {}} for k in images}
    cpp_pngs = {}
    if Path(args.cpp).is_file():
        import cv2
        for k in args.cpp_images.split(","):
            if k in images:
                cpp_pngs[k] = tmp / f"{k}.png"
                cv2.imwrite(str(cpp_pngs[k]), images[k][:, :, ::-1])
    cpp = {k: [] for k in cpp_pngs}
    theirs = {k: [] for k in images}
    faces = {}
    for r in range(args.rounds):
        for name, img in images.items():
            mf = MAX_FACES.get(name, 1)
            if mf not in preds:
                # max_faces > 1 (the tiles): without the full-range fallback, which would run on the 1-face
                # canvas only (1 < 4) and hide the per-face cost; MediaPipe has no fallback either
                preds[mf] = cranio.Predictor.from_bundle(args.bundle or None, num_threads=1, max_faces=mf,
                                                         fallback=mf == 1)
            pred = preds[mf]
            if r == 0:
                for _ in range(3):
                    pred.predict_rgb(img)
            for _ in range(args.runs):
                tm: dict = {}
                t = time.process_time()
                f = pred.predict_rgb(img, tm)
                ours[name]["total"].append(time.process_time() - t)
                for s, v in tm.items():
                    ours[name]["stages"].setdefault(s, []).append(v)
            faces.setdefault(name, {})["cranio"] = len(f)
            if mp is not None:
                if r == 0:
                    mp.run(npy[name], 3, mf)
                res = mp.run(npy[name], args.runs, mf)
                theirs[name] += res["times"]
                faces[name]["mediapipe"] = res["faces"]
            if r == 0 or name not in cpp_pngs:
                continue
            # many runs per call: the difference must dwarf the variance of the CLI's bundle load
            cpp[name].append(cpp_cpu_per_photo(args.cpp, args.bundle, cpp_pngs[name], max(100, 5 * args.runs)))
    mp_version = mp.version if mp else None
    if mp:
        mp.close()

    cold = {"cranio": [], "mediapipe": []}
    cold_env = bytecode_env()  # the first, untimed run writes the bytecode
    for i in range(-1, args.cold_repeats):
        r = subprocess.run([sys.executable, "-c", CRANIO_COLD, args.bundle, str(npy[next(iter(images))])],
                           capture_output=True, text=True, check=True, env=cold_env)
        if i < 0:
            continue
        cold["cranio"].append(json.loads(r.stdout.strip().splitlines()[-1]))
        if Path(args.mediapipe_python).exists():
            r = subprocess.run([args.mediapipe_python, "-c", MP_COLD, str(npy[next(iter(images))])],
                               capture_output=True, text=True, env={**cold_env, "GLOG_minloglevel": "2"})
            if r.returncode == 0:
                cold["mediapipe"].append(json.loads(r.stdout.strip().splitlines()[-1]))
    cold_med = {side: {k: float(np.median([c[k] for c in v])) * 1e3 for k in v[0] if k != "faces"}
                for side, v in cold.items() if v}

    # `predict DIR` per photo beside the API on the same PNG file (decode included on both sides)
    photo = REPO / "tests/fixtures/photos/astronaut.png"
    api_pred = cranio.Predictor.from_bundle(args.bundle or None, num_threads=1)
    for _ in range(3):
        api_pred.predict(photo)
    api = []
    for _ in range(args.runs):
        t = time.process_time()
        api_pred.predict(photo)
        api.append(time.process_time() - t)
    cli = {"api_predict_path_ms": p50(api)}
    bundle_arg = ["--bundle", args.bundle] if args.bundle else []
    for fmt in ("obj", "glb"):
        cli[f"python_cli_{fmt}_ms"] = cli_cpu_per_photo(
            [sys.executable, "-m", "cranio", "predict", "--format", fmt] + bundle_arg, photo, tmp)
        if Path(args.cpp).is_file():
            cli[f"cpp_cli_{fmt}_ms"] = cli_cpu_per_photo([args.cpp, "predict", "--format", fmt] + bundle_arg, photo, tmp)

    import onnxruntime as ort
    res = {"cli_ms": cli, "label": args.label, "time": time.strftime("%Y-%m-%d %H:%M UTC", time.gmtime()),
           "loadavg": os.getloadavg(), "rounds": args.rounds, "runs": args.runs,
           "bundle": repo_relative(preds[1].bundle.source) if 1 in preds else args.bundle,
           "onnxruntime": ort.__version__, "mediapipe": mp_version, "images": {}, "cold_ms": cold_med}
    for name in images:
        st = {s: p50(v) for s, v in ours[name]["stages"].items()}
        res["images"][name] = {"size": list(images[name].shape[1::-1]), "faces": faces[name],
                               "cranio_ms": p50(ours[name]["total"]), "mediapipe_ms": p50(theirs[name]),
                               "stages_ms": st}
        if cpp.get(name):
            res["images"][name]["cpp_ms"] = float(np.median(cpp[name]))
    print(format_run(res))
    if args.out:
        with open(args.out, "a") as f:
            f.write(json.dumps(res) + "\n")
    return 0


def format_run(res: dict) -> str:
    lines = [f"{res['label']} ({res['time']}, load {res['loadavg'][0]:.2f}, {res['rounds']}x{res['runs']} calls)",
             f"{'image':<22}{'faces c/mp':>11}{'cranio':>9}{'mp':>8}{'ratio':>7}  det+lm   stages (CPU ms p50)"]
    for name, r in res["images"].items():
        st = r["stages_ms"]
        dl = st.get("detector", 0) + st.get("landmarker", 0)
        fc = f"{r['faces'].get('cranio')}/{r['faces'].get('mediapipe', '-')}"
        ratio = r["cranio_ms"] / r["mediapipe_ms"] if r["mediapipe_ms"] == r["mediapipe_ms"] else float("nan")
        lines.append(f"{name:<22}{fc:>11}{r['cranio_ms']:>9.2f}{r['mediapipe_ms']:>8.2f}{ratio:>7.2f}{dl:>7.2f}   "
                     + " ".join(f"{s}={v:.2f}" for s, v in st.items())
                     + (f"  C++={r['cpp_ms']:.2f}" if "cpp_ms" in r else ""))
    lines.append("predict DIR per photo (CPU ms): " + ", ".join(f"{k[:-3]}={v:.1f}" for k, v in res["cli_ms"].items()))
    for side, c in res["cold_ms"].items():
        lines.append(f"cold {side}: " + ", ".join(f"{k}={v:.0f}" for k, v in c.items()) + " (CPU ms, median)")
    return "\n".join(lines)


if __name__ == "__main__":
    sys.exit(main())
