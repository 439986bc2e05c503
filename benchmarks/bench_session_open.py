"""What opening the bundle's ONNX Runtime sessions costs, and what pre-optimised graphs would save (#13 cold start).

For each model the photo pipeline opens (detector, landmarker, face_fit, skull_regressor, skull_decoder), CPU ms
of `InferenceSession(...)` with the runtime's session options (cranio.session.session_options):

- `all`: the model as shipped, ORT_ENABLE_ALL (what the runtimes do);
- `disable_all`: the same bytes without graph optimisation (how much of the open is the optimiser);
- `basic_preopt`: the graph ORT_ENABLE_BASIC writes (`optimized_model_filepath`: constant folding and
  redundant-node elimination, portable), opened again with ORT_ENABLE_ALL -- what a bundle built with a
  basic-optimised graph would cost, with the contract's settings unchanged;
- `all_cached`: the graph ORT_ENABLE_ALL writes, opened with ORT_DISABLE_ALL -- what a per-machine cache of
  optimised graphs would cost (such graphs hold layout transforms for this CPU and are not portable).

Every variant's outputs are compared with the shipped model's on random inputs (bitwise). Pre-optimised
graphs go to --out (default build/session_open); `--bundle-out DIR` also writes a copy of the bundle whose
models are the basic-optimised graphs (manifest checksums updated) for an end-to-end check.

`--cold N`: instead, the session cache (PredictorOptions.session_cache_dir) end to end in fresh processes,
N rounds interleaved: CPU ms of `import cranio`, of `Predictor.from_bundle()` to ready and of the first
photo, with no cache, with an empty cache (the run that writes it) and with a warm one; with `--cpp CLI`
also the C++ CLI's whole `predict PHOTO` (children's CPU time) without and with a warm cache; with
`--mediapipe-python PY` also MediaPipe's import + FaceMesh() and its first photo (bench_vs_mediapipe.py's
MP_COLD), on the same photo.

    python benchmarks/bench_session_open.py [--bundle DIR] [--repeats 3] [--bundle-out DIR]
    python benchmarks/bench_session_open.py --cold 7 [--cpp build/cpp/cranio-cli] [--mediapipe-python /work/mpvenv/bin/python]
"""
from __future__ import annotations

import argparse
import hashlib
import json
import os
import resource
import shutil
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np
import onnxruntime as ort

from cranio.bundle import Bundle
from cranio.session import _REUSE_BUFFERS, session_options

sys.path.insert(0, str(Path(__file__).resolve().parent))
from recorded import bytecode_env  # noqa: E402  (benchmarks/recorded.py)

KEYS = ("detector", "landmarker", "face_fit", "skull_regressor", "skull_decoder")
L = ort.GraphOptimizationLevel


def _open(data: bytes, key: str, level=None, save: str = ""):
    so = session_options(1, key in _REUSE_BUFFERS)
    if level is not None:
        so.graph_optimization_level = level
    if save:
        so.optimized_model_filepath = save
    t = time.process_time()
    s = ort.InferenceSession(data, sess_options=so, providers=["CPUExecutionProvider"])
    return (time.process_time() - t) * 1e3, s


def _feeds(sess, rng):
    out = {}
    for i in sess.get_inputs():
        shape = [d if isinstance(d, int) else (128 if i.name == "image" else 2) for d in i.shape]
        if "uint8" in i.type:
            out[i.name] = rng.integers(0, 256, shape).astype(np.uint8)
        elif "double" in i.type:
            out[i.name] = rng.standard_normal(shape)
        elif i.name == "score_threshold":
            out[i.name] = np.full(shape, 0.5, np.float32)
        elif i.name == "rois":  # [N, 2, 3] affine crops inside a 128 px image
            out[i.name] = np.tile(np.float32([[0.4, 0, 20], [0, 0.4, 20]]), (shape[0], 1, 1))
        else:
            out[i.name] = rng.standard_normal(shape).astype(np.float32)
    return out


COLD = r"""
import json, sys, time
t0 = time.process_time()
import cranio
t1 = time.process_time()
p = cranio.Predictor.from_bundle(sys.argv[1] or None, num_threads=1, session_cache_dir=sys.argv[2] or None)
t2 = time.process_time()
import numpy as np
img = np.load(sys.argv[3])
t3 = time.process_time()
faces = p.predict(img)
t4 = time.process_time()
ev = sorted(set(p.session_cache.events.values())) if p.session_cache else []
print(json.dumps({"import": t1 - t0, "from_bundle": t2 - t1, "ready": t2 - t0, "first_photo": t4 - t3,
                  "faces": len(faces), "cache": ev}))
"""


# Children that may write bytecode (recorded.bytecode_env); CRANIO_SESSION_CACHE="" keeps cranio-cli's own
# default cache out of its "no cache" row.
CHILD_ENV = {**bytecode_env(), "CRANIO_SESSION_CACHE": ""}


def _children_cpu(cmd) -> float:
    before = resource.getrusage(resource.RUSAGE_CHILDREN)
    subprocess.run(cmd, check=True, capture_output=True, env=CHILD_ENV)
    after = resource.getrusage(resource.RUSAGE_CHILDREN)
    return (after.ru_utime - before.ru_utime) + (after.ru_stime - before.ru_stime)


def cold(args) -> int:
    from bench_vs_mediapipe import MP_COLD

    import cv2

    photo = Path(__file__).resolve().parents[1] / "tests/fixtures/photos/astronaut.png"
    work = Path(tempfile.mkdtemp(prefix="cranio_cold_"))
    npy = work / "photo.npy"
    np.save(npy, cv2.cvtColor(cv2.imread(str(photo)), cv2.COLOR_BGR2RGB))
    warm = work / "warm"
    bundle = args.bundle or ""

    def py(cache: str) -> dict:
        r = subprocess.run([sys.executable, "-c", COLD, bundle, cache, str(npy)], capture_output=True, text=True,
                           check=True, env=CHILD_ENV)
        return json.loads(r.stdout.strip().splitlines()[-1])

    py(str(warm))  # writes the warm cache (and the bytecode)
    rows: dict = {}
    for i in range(args.cold):
        for name in ("no cache", "empty cache (writes it)", "warm cache"):
            cache = {"no cache": "", "warm cache": str(warm)}.get(name, str(work / f"empty{i}"))
            d = py(cache)
            want = {"no cache": [], "warm cache": ["hit"]}.get(name, ["miss"])
            assert d["cache"] == want and d["faces"] == 1, (name, d)
            rows.setdefault(name, []).append(d)
        if args.cpp:
            cmd = [args.cpp, "predict", str(photo), "-o", str(work / "cpp_out"), "-q"] + (
                ["--bundle", bundle] if bundle else [])
            if i == 0:
                _children_cpu(cmd + ["--session-cache", str(work / "cpp_warm")])
            rows.setdefault("C++ predict, no cache", []).append({"process": _children_cpu(cmd)})
            rows.setdefault("C++ predict, warm cache", []).append(
                {"process": _children_cpu(cmd + ["--session-cache", str(work / "cpp_warm")])})
        if args.mediapipe_python and Path(args.mediapipe_python).exists():
            r = subprocess.run([args.mediapipe_python, "-c", MP_COLD, str(npy)], capture_output=True, text=True,
                               env={**CHILD_ENV, "GLOG_minloglevel": "2"})
            if r.returncode == 0:
                d = json.loads(r.stdout.strip().splitlines()[-1])
                rows.setdefault("MediaPipe", []).append({"import": d["import_s"], "from_bundle": d["ready_s"] - d["import_s"],
                                                         "ready": d["ready_s"], "first_photo": d["first_s"]})
    shutil.rmtree(work, ignore_errors=True)
    print(f"load average {' / '.join(f'{x:.2f}' for x in os.getloadavg())} at the end, onnxruntime {ort.__version__}, "
          f"{args.cold} fresh processes each, interleaved; CPU ms, median (min)")
    cols = ("import", "from_bundle", "ready", "first_photo", "process")
    print(f"{'':28s}" + "".join(f"{c:>20s}" for c in cols))
    for name, ds in rows.items():
        cells = "".join(f"{np.median([d[c] for d in ds]) * 1e3:>12.1f} ({min(d[c] for d in ds) * 1e3:>5.1f})"
                        if c in ds[0] else f"{'':>20s}" for c in cols)
        print(f"{name:28s}{cells}")
    return 0


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--bundle", default=None)
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--out", default="build/session_open")
    ap.add_argument("--bundle-out", default="")
    ap.add_argument("--cold", type=int, default=0, metavar="N", help="the session cache in N rounds of fresh processes")
    ap.add_argument("--cpp", default="", metavar="CLI", help="with --cold: also the C++ cranio-cli")
    ap.add_argument("--mediapipe-python", default="", metavar="PY", help="with --cold: also MediaPipe (its venv's python)")
    args = ap.parse_args()
    if args.cold:
        return cold(args)
    b = Bundle.load(args.bundle)
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    data = {}
    for k in KEYS:
        _open(b.model_bytes(k), k, L.ORT_ENABLE_BASIC, str(out / f"{k}.basic.onnx"))
        _open(b.model_bytes(k), k, None, str(out / f"{k}.all.onnx"))
        data[k] = {"all": (b.model_bytes(k), None), "disable_all": (b.model_bytes(k), L.ORT_DISABLE_ALL),
                   "basic_preopt": ((out / f"{k}.basic.onnx").read_bytes(), None),
                   "all_cached": ((out / f"{k}.all.onnx").read_bytes(), L.ORT_DISABLE_ALL)}
    times: dict = {}
    for _ in range(args.repeats):  # interleaved: every model and variant once per repeat
        for k in KEYS:
            for v, (blob, level) in data[k].items():
                times.setdefault(v, {}).setdefault(k, []).append(_open(blob, k, level)[0])
    rng = np.random.default_rng(0)
    same = {}
    for k in KEYS:
        ref = _open(*data[k]["all"][:1], k)[1]
        feeds = _feeds(ref, rng)
        want = ref.run(None, feeds)
        for v, (blob, level) in data[k].items():
            got = _open(blob, k, level)[1].run(None, feeds)
            same[(k, v)] = all(np.array_equal(a, c, equal_nan=True) for a, c in zip(want, got))
    print(f"load average {os.getloadavg()[0]:.2f}, onnxruntime {ort.__version__}, {args.repeats} repeats, CPU ms (min / median)")
    print(f"{'variant':14s}" + "".join(f"{k:>22s}" for k in KEYS) + f"{'sum of mins':>14s}")
    for v, d in times.items():
        cells = "".join(f"{min(d[k]):>11.1f} / {np.median(d[k]):>6.1f}{'' if same[(k, v)] else '!'}" for k in KEYS)
        print(f"{v:14s}{cells}{sum(min(d[k]) for k in KEYS):>14.1f}")
    print("bitwise equal outputs (random inputs):", all(same.values()), "" if all(same.values()) else
          [kv for kv, ok in same.items() if not ok])
    sizes = {k: (len(b.model_bytes(k)), (out / f"{k}.basic.onnx").stat().st_size) for k in KEYS}
    print("bytes shipped -> basic-optimised:", ", ".join(f"{k} {a:,} -> {c:,}" for k, (a, c) in sizes.items()))
    if args.bundle_out:
        dst = Path(args.bundle_out)
        if dst.exists():
            shutil.rmtree(dst)
        shutil.copytree(Path(b.source), dst)
        m = json.loads((dst / "manifest.json").read_text())
        for k in KEYS:
            shutil.copy(out / f"{k}.basic.onnx", dst / m["models"][k]["file"])
        for e in m["files"]:
            blob = (dst / e["path"]).read_bytes()
            e["sha256"], e["bytes"] = hashlib.sha256(blob).hexdigest(), len(blob)
        (dst / "manifest.json").write_text(json.dumps(m, indent=1))
        print("wrote", dst)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
