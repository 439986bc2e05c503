"""face_fit graphs side by side (issue #13): node count, session-open CPU time and per-call CPU time, plus
the max |difference| of every output, on real landmarks.

    python benchmarks/bench_face_fit_graph.py OLD.onnx NEW.onnx [--rounds 7] [--landmarks lm.npy]
        [--synthetic 2000] [--skull]

Interleaved rounds in one process (open a session, 20 warm-up calls, 100 timed calls; graphs alternate),
ONNX Runtime CPU, one thread, ORT_ENABLE_ALL (the runtimes' settings); CPU time (time.process_time), min
and median over rounds; node executions per call from ONNX Runtime's profiler (Loop bodies counted per
iteration). Landmarks: the fixture photos' (tests/fixtures/photos through the committed bundle, also
rotated by 90 and 270 degrees in the image plane) unless --landmarks gives an [N,468,3] float32 .npy.
Output deltas (max |graph - first graph| per output) on those landmarks and, with --synthetic N, on N
held-out synthetic landmark sets (test-split identities of the committed checkpoint, the training
noise mix, seed 7; needs cranio_export). --skull also runs each graph's shape and jaw through the
committed bundle's skull_regressor and skull_decoder (sex unknown) and reports the max skull vertex
change in mm.
"""
from __future__ import annotations

import argparse
import os
import statistics
import sys
import time
from pathlib import Path

import numpy as np
import onnx
import onnxruntime as ort

from recorded import REPO

sys.path[:0] = [str(REPO / "sdk")]


def fixture_landmarks() -> np.ndarray:
    from cranio import Predictor

    p = Predictor.from_bundle(REPO / "sdk" / "cranio" / "models" / "default")
    lms = [f.landmarks[:468] for photo in sorted((REPO / "tests" / "fixtures" / "photos").glob("*.png"))
           for f in p.predict(str(photo))]
    x = np.stack(lms).astype(np.float32)
    rot90 = x[:, :, [1, 0, 2]] * [1, -1, 1] + [0, 1000, 0]
    rot270 = x[:, :, [1, 0, 2]] * [-1, 1, 1] + [1000, 0, 0]
    return np.concatenate([x, rot90, rot270]).astype(np.float32)


def synthetic_landmarks(n: int) -> np.ndarray:
    import torch

    from cranio_export.face_fit import checkpoint
    from cranio_export.face_fit.face_model_arrays import FaceDecoder
    from cranio_export.face_fit.train import fixed_set

    torch.set_num_threads(1)
    ck = checkpoint.load()
    return fixed_set(FaceDecoder(ck.arrays), ck.normals, ck.test_identities, n, seed=7)["landmarks"].numpy()


def node_executions(path: Path, one: np.ndarray, calls: int = 20) -> float:
    import json

    so = options()
    so.enable_profiling = True
    s = ort.InferenceSession(str(path), so, providers=["CPUExecutionProvider"])
    for _ in range(calls):
        s.run(None, {"landmarks": one})
    prof = Path(s.end_profiling())
    events = json.loads(prof.read_text())
    prof.unlink()
    return sum(e.get("cat") == "Node" and e["name"].endswith("_kernel_time") for e in events) / calls


def run_all(path: Path, x: np.ndarray) -> dict[str, np.ndarray]:
    s = ort.InferenceSession(str(path), options(), providers=["CPUExecutionProvider"])
    return dict(zip([o.name for o in s.get_outputs()], s.run(None, {"landmarks": x})))


def skull_vertices(fit: dict[str, np.ndarray]) -> np.ndarray:
    bundle = REPO / "sdk" / "cranio" / "models" / "default"
    reg = ort.InferenceSession(str(bundle / "skull_regressor.onnx"), options(), providers=["CPUExecutionProvider"])
    dec = ort.InferenceSession(str(bundle / "skull_decoder.onnx"), options(), providers=["CPUExecutionProvider"])
    sex = np.full((len(fit["shape"]), 1), 0.5, np.float32)
    coeffs = reg.run(None, {"shape": fit["shape"], "sex": sex})[0]
    return dec.run(None, {"skull_coeffs": coeffs, "jaw": fit["jaw"], "shape": fit["shape"]})[0]


def deltas(graphs, x: np.ndarray, skull: bool) -> list[str]:
    outs = {p: run_all(p, x) for p in graphs}
    first = outs[graphs[0]]
    names = list(first)
    rows = ["| graph | " + " | ".join(names) + (" | skull vertex mm |" if skull else " |"),
            "|---|" + "---|" * (len(names) + skull)]
    ref_skull = skull_vertices(first) if skull else None
    for p in graphs:
        cells = [f"{np.abs(first[k].astype(np.float64) - outs[p][k]).max():.3g}" for k in names]
        if skull:
            cells.append(f"{np.abs(ref_skull.astype(np.float64) - skull_vertices(outs[p])).max():.3g}")
        rows.append(f"| {p.name} | " + " | ".join(cells) + " |")
    return rows


def options() -> ort.SessionOptions:
    so = ort.SessionOptions()
    so.intra_op_num_threads = 1
    so.inter_op_num_threads = 1
    so.graph_optimization_level = ort.GraphOptimizationLevel.ORT_ENABLE_ALL
    return so


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("graphs", type=Path, nargs="+")
    ap.add_argument("--rounds", type=int, default=7)
    ap.add_argument("--landmarks", type=Path, default=None)
    ap.add_argument("--synthetic", type=int, default=0, help="also compare outputs on N held-out synthetic sets")
    ap.add_argument("--skull", action="store_true", help="also compare the downstream skull vertices (mm)")
    a = ap.parse_args(argv)
    x = np.load(a.landmarks).astype(np.float32) if a.landmarks else fixture_landmarks()
    one = x[:1]
    opens = {p: [] for p in a.graphs}
    calls = {p: [] for p in a.graphs}
    for _ in range(a.rounds):
        for p in a.graphs:
            t = time.process_time()
            s = ort.InferenceSession(str(p), options(), providers=["CPUExecutionProvider"])
            opens[p].append(time.process_time() - t)
            for _ in range(20):
                s.run(None, {"landmarks": one})
            t = time.process_time()
            for _ in range(100):
                s.run(None, {"landmarks": one})
            calls[p].append((time.process_time() - t) / 100)
    load = " ".join(f"{v:.2f}" for v in os.getloadavg())
    print("| graph | nodes (non-Constant) | node executions per call | session open ms CPU min / median | "
          "call ms CPU min / median |")
    print("|---|---|---|---|---|")
    for p in a.graphs:
        nodes = sum(n.op_type != "Constant" for n in onnx.load(str(p)).graph.node)
        print(f"| {p.name} | {nodes} | {node_executions(p, one):.0f} | {1e3 * min(opens[p]):.1f} / "
              f"{1e3 * statistics.median(opens[p]):.1f} | {1e3 * min(calls[p]):.3f} / "
              f"{1e3 * statistics.median(calls[p]):.3f} |")
    print(f"\nload average during the timing: {load}\n")
    print(f"max |output - first graph's| on {len(x)} landmark sets ({a.landmarks or 'fixture photos'}):\n")
    print("\n".join(deltas(a.graphs, x, a.skull)))
    if a.synthetic:
        print(f"\non {a.synthetic} held-out synthetic landmark sets (seed 7):\n")
        print("\n".join(deltas(a.graphs, synthetic_landmarks(a.synthetic), a.skull)))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
