"""What the skin clearance costs: the shipped skull decoder vs the same decoder without it.

    python benchmarks/bench_skull_decoder.py [--runs 300] [--out benchmarks/results/skull_decoder.md]

Both graphs come from the committed checkpoint (export/checkpoints/skull_decoder.safetensors): the
shipped one is the default bundle's skull_decoder.onnx, the other is exported here from the same
weights with the clearance tables left out. They run alternately in one process (same machine load),
ONNX Runtime 1 thread, ORT_ENABLE_ALL, on held-out subjects' regressed coefficients and face shapes
(tests/data/skull_heldout_small.npz), batch 1 and 4.
"""
from __future__ import annotations

import argparse
import os
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parents[1]
sys.path[:0] = [str(REPO / "sdk"), str(REPO / "export")]


def main(argv=None) -> int:
    import onnxruntime as ort

    from cranio.bench import machine_info
    from cranio_export.skull.decoder import SkullDecoder
    from cranio_export.skull.onnx_export import export_decoder
    from cranio_export.skull.train import DECODER_CKPT, load_decoder_arrays

    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--runs", type=int, default=300)
    ap.add_argument("--out", type=Path, default=REPO / "benchmarks" / "results" / "skull_decoder.md")
    a = ap.parse_args(argv)
    bundle = REPO / "sdk" / "cranio" / "models" / "default"
    d = load_decoder_arrays(REPO / "export" / "checkpoints" / DECODER_CKPT)
    with tempfile.TemporaryDirectory() as tmp:
        plain = export_decoder(SkullDecoder(d["mean"], d["basis"], d["parts"], d["jaw_hinge"]), Path(tmp) / "plain.onnx")
        so = ort.SessionOptions()
        so.intra_op_num_threads = so.inter_op_num_threads = 1
        so.graph_optimization_level = ort.GraphOptimizationLevel.ORT_ENABLE_ALL
        sess = {"with skin clearance (shipped)": ort.InferenceSession(str(bundle / "skull_decoder.onnx"), so,
                                                                      providers=["CPUExecutionProvider"]),
                "without (same weights)": ort.InferenceSession(str(plain), so, providers=["CPUExecutionProvider"])}
    reg = ort.InferenceSession(str(bundle / "skull_regressor.onnx"), so, providers=["CPUExecutionProvider"])
    with np.load(REPO / "tests" / "data" / "skull_heldout_small.npz") as z:
        shape, sex = z["shape"], z["sex"].reshape(-1, 1)
    coeffs = reg.run(None, {"shape": shape, "sex": sex})[0]
    rows = []
    for n in (1, 4):
        feeds = []
        for i in range(0, len(shape) - n + 1, n):
            f = {"skull_coeffs": coeffs[i:i + n], "jaw": np.zeros((n, 1), np.float32), "shape": shape[i:i + n]}
            feeds.append(f)
        times = {k: [] for k in sess}
        for s in sess.values():  # warm-up
            for f in feeds[:5]:
                s.run(None, {k: v for k, v in f.items() if k in {i.name for i in s.get_inputs()}})
        for r in range(a.runs):
            f = feeds[r % len(feeds)]
            for k, s in sess.items():
                ff = {name: v for name, v in f.items() if name in {i.name for i in s.get_inputs()}}
                t = time.perf_counter()
                s.run(None, ff)
                times[k].append(time.perf_counter() - t)
        p50 = {k: float(np.percentile(v, 50) * 1e3) for k, v in times.items()}
        p90 = {k: float(np.percentile(v, 90) * 1e3) for k, v in times.items()}
        rows.append((n, p50, p90))
        print(n, p50)
    m = machine_info()
    load = os.getloadavg()
    names = list(sess)
    lines = ["# Skull decoder: cost of the skin clearance", "",
             f"Recorded {time.strftime('%Y-%m-%d %H:%M UTC', time.gmtime())} by `python benchmarks/bench_skull_decoder.py "
             f"--runs {a.runs}`.", "",
             f"Machine: {m['cpu']}, {m['logical_cpus']} logical CPUs, {m['system']}, onnxruntime {m['onnxruntime']}. "
             f"Load average at the end {load[0]:.2f} / {load[1]:.2f} / {load[2]:.2f} (shared machine: the two graphs "
             "alternate run by run, so they see the same load; absolute numbers drift between recordings).", "",
             "| batch | " + " | ".join(f"{k} p50 / p90 ms" for k in names) + " | clearance adds (p50) |",
             "|---|" + "---|" * (len(names) + 1)]
    for n, p50, p90 in rows:
        add = p50[names[0]] - p50[names[1]]
        lines.append(f"| {n} | " + " | ".join(f"{p50[k]:.2f} / {p90[k]:.2f}" for k in names)
                     + f" | {add:+.2f} ms ({100 * add / p50[names[1]]:+.0f} %) |")
    lines += ["", f"Sizes: shipped {os.path.getsize(bundle / 'skull_decoder.onnx') / 2 ** 20:.2f} MiB. What the "
              "clearance does and how often it acts: docs/bundle.md and benchmarks/results/skull_eval.md.", ""]
    a.out.write_text("\n".join(lines))
    print(f"wrote {a.out}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
