"""The float32 skull decoder against the float64 one (issue #13: they must agree to <= 0.01 mm), and
their speed, on the committed decoder checkpoint.

    python benchmarks/skull_decoder_precision.py [--checkpoint export/checkpoints/skull_decoder.safetensors]
        [--samples 2000] [--runs 200]

Both precisions are exported to ONNX from the same checkpoint and run in ONNX Runtime with the
runtime's session settings (one thread). Inputs: skull coefficients ~ N(0, 1.5^2) per component
(beyond the population's spread), jaw uniform in [0, 0.5] rad, face shape ~ N(0, 1.5^2); the max and
99.9th percentile of the per-vertex distance |v32 - v64| are reported, plus the float32 graph's
torch <-> ONNX difference (the parity bound) and the CPU time per call of each graph for N = 1.
"""
from __future__ import annotations

import argparse
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

from recorded import REPO


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--checkpoint", type=Path, default=REPO / "export/checkpoints/skull_decoder.safetensors")
    ap.add_argument("--samples", type=int, default=2000)
    ap.add_argument("--runs", type=int, default=200)
    args = ap.parse_args()

    import torch

    from cranio.session import session_options
    from cranio_export.skull.onnx_export import export_decoder
    from cranio_export.skull.train import load_decoder_arrays
    import onnxruntime as ort
    from cranio_export.skull.decoder import SkullDecoder
    from cranio_export.skull.train import TABLE_KEYS

    torch.set_num_threads(1)
    d = load_decoder_arrays(args.checkpoint)
    tables = {k: d[k] for k in TABLE_KEYS} if all(k in d for k in TABLE_KEYS) else None
    decs = {p: SkullDecoder(d["mean"], d["basis"], d["parts"], d["jaw_hinge"], clearance=tables, precision=p)
            for p in ("float32", "float64")}
    tmp = Path(tempfile.mkdtemp(prefix="cranio_dec_"))
    sess = {p: ort.InferenceSession(str(export_decoder(m, tmp / f"{p}.onnx")), session_options(1, False),
                                    providers=["CPUExecutionProvider"]) for p, m in decs.items()}
    rng = np.random.default_rng(0)
    c = decs["float32"].num_coeffs
    ks = decs["float32"].num_shape if tables is not None else 0
    dist, parity = [], 0.0
    batch = 50
    for i in range(0, args.samples, batch):
        n = min(batch, args.samples - i)
        feeds = {"skull_coeffs": (1.5 * rng.normal(size=(n, c))).astype(np.float32),
                 "jaw": rng.uniform(0, 0.5, size=(n, 1)).astype(np.float32)}
        if ks:
            feeds["shape"] = (1.5 * rng.normal(size=(n, ks))).astype(np.float32)
        v32, v64 = (sess[p].run(None, feeds)[0] for p in ("float32", "float64"))
        dist.append(np.linalg.norm(v32.astype(np.float64) - v64, axis=-1).max(axis=1))
        if i == 0:
            with torch.no_grad():
                ref = decs["float32"](*(torch.from_numpy(feeds[k]) for k in feeds)).numpy()
            parity = float(np.abs(v32 - ref).max())
    dist = np.concatenate(dist)
    one = {k: v[:1] for k, v in feeds.items()}
    times = {}
    for p, s in sess.items():
        for _ in range(10):
            s.run(None, one)
        t = time.process_time()
        for _ in range(args.runs):
            s.run(None, one)
        times[p] = (time.process_time() - t) / args.runs * 1e3
    print(f"checkpoint {args.checkpoint.name}: {len(d['mean'])} vertices, clearance {'yes' if tables else 'no'}, "
          f"{args.samples} samples")
    print(f"float32 vs float64 per-sample max vertex distance: max {dist.max():.2e} mm, "
          f"p99.9 {np.percentile(dist, 99.9):.2e} mm, median {np.median(dist):.2e} mm (limit 1e-2)")
    print(f"float32 graph torch <-> ONNX Runtime: max |diff| {parity:.2e} mm")
    print(f"CPU per call, N=1: float32 {times['float32']:.2f} ms, float64 {times['float64']:.2f} ms")
    return 0 if dist.max() <= 0.01 else 1


if __name__ == "__main__":
    sys.exit(main())
