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

    python benchmarks/bench_session_open.py [--bundle DIR] [--repeats 3] [--bundle-out DIR]
"""
from __future__ import annotations

import argparse
import hashlib
import json
import os
import shutil
import time
from pathlib import Path

import numpy as np
import onnxruntime as ort

from cranio.bundle import Bundle
from cranio.session import _REUSE_BUFFERS, session_options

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


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--bundle", default=None)
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--out", default="build/session_open")
    ap.add_argument("--bundle-out", default="")
    args = ap.parse_args()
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
