"""face_fit graphs side by side (issue #13): node count, session-open CPU time and per-call CPU time, plus
the max |difference| of every output, on real landmarks.

    python benchmarks/bench_face_fit_graph.py OLD.onnx NEW.onnx [--rounds 7] [--landmarks lm.npy]

Interleaved rounds in one process (open a session, 20 warm-up calls, 100 timed calls; graphs alternate),
ONNX Runtime CPU, one thread, ORT_ENABLE_ALL (the runtimes' settings); CPU time (time.process_time), min
and median over rounds. Landmarks: the fixture photos' (tests/fixtures/photos through the committed
bundle) unless --landmarks gives an [N,468,3] float32 .npy.
"""
from __future__ import annotations

import argparse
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
    return np.stack(lms).astype(np.float32)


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
    a = ap.parse_args(argv)
    x = np.load(a.landmarks).astype(np.float32) if a.landmarks else fixture_landmarks()
    one = x[:1]
    opens = {p: [] for p in a.graphs}
    calls = {p: [] for p in a.graphs}
    outs = {}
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
            outs[p] = dict(zip([o.name for o in s.get_outputs()], s.run(None, {"landmarks": x})))
    print("| graph | nodes (non-Constant) | session open ms CPU min / median | call ms CPU min / median | max abs diff vs first |")
    print("|---|---|---|---|---|")
    first = outs[a.graphs[0]]
    for p in a.graphs:
        nodes = sum(n.op_type != "Constant" for n in onnx.load(str(p)).graph.node)
        diff = max(float(np.abs(first[k].astype(np.float64) - outs[p][k]).max()) for k in first)
        print(f"| {p.name} | {nodes} | {1e3 * min(opens[p]):.1f} / {1e3 * statistics.median(opens[p]):.1f} | "
              f"{1e3 * min(calls[p]):.3f} / {1e3 * statistics.median(calls[p]):.3f} | {diff:.3g} |")
    print(f"\n{len(x)} landmark sets; load average {' '.join(f'{v:.2f}' for v in __import__('os').getloadavg())}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
