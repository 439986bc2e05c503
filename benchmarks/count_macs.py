"""Multiply-accumulates per model from the real shapes of one real photo, beside ONNX Runtime's measured
time per model and per op type, and each model's MAC bound on this CPU.

    python benchmarks/count_macs.py [--bundle DIR] [--image PHOTO] [--runs 30] [--ghz G] [--lanes L] [--json OUT]

Every model runs through the Python runtime's own stages (contract session settings, one thread) with
ONNX Runtime's profiler on; the profiler records each node's input and output shapes as they were on
this photo (not guessed: the image size, the number of faces and the re-crops decide them). MACs:
Conv = prod(output) * Cin/group * prod(kernel); ConvTranspose = prod(input) * Cout/group * prod(kernel);
MatMul/Gemm = prod(output) * K; FusedConv/FusedGemm/FusedMatMul (ORT's fusions) likewise.

Bound: MACs / (lanes * 2 FMA units * GHz) at half that peak, the same yardstick as issue #13: AVX2 has 8
float32 (4 float64) lanes per FMA and Zen 2/3 and Intel's cores two FMA pipes; Zen 1 (AMD family 23, model
< 0x30) splits every 256-bit FMA into two 128-bit halves, so 4 lanes there. Clock and lanes default to what
/proc/cpuinfo says of this machine. Measured = median over --runs of the stage's CPU
time per photo (process CPU clock, profiler off); op shares are of the profiled node time.
"""
from __future__ import annotations

import argparse
import collections
import glob
import json
import os
import sys
import tempfile
from pathlib import Path

import numpy as np

from recorded import REPO

MAC_OPS = {"Conv", "FusedConv", "ConvTranspose", "MatMul", "FusedMatMul", "Gemm", "FusedGemm", "NhwcFusedConv",
           "QLinearConv", "MatMulInteger"}


def node_macs(op: str, ins: list, outs: list) -> int:
    if op not in MAC_OPS or not outs or not ins:
        return 0
    out = outs[0]
    if op in ("Conv", "FusedConv", "NhwcFusedConv", "QLinearConv"):
        w = ins[3] if op == "QLinearConv" else ins[1]  # weight [Cout, Cin/g, kh, kw]
        return int(np.prod(out)) * int(np.prod(w[1:]))
    if op == "ConvTranspose":
        w = ins[1]  # [Cin, Cout/g, kh, kw]
        return int(np.prod(ins[0])) * int(np.prod(w[1:]))
    # MatMul / Gemm: K is the contracted dim of the first input (Gemm transA is rare in our graphs)
    a = ins[0]
    return int(np.prod(out)) * int(a[-1])


def _shapes(arg_list) -> list:
    return [list(next(iter(d.values()))) for d in arg_list]


def _dtype(arg_list) -> str:
    return next(iter(arg_list[0])) if arg_list else ""


def profile_models(bundle, image, runs: int) -> dict:
    """Shapes and op-type shares from a profiled predictor; stage CPU times from an unprofiled one (the
    profiler's own per-node overhead inflates small nodes severalfold)."""
    import onnxruntime as ort

    import cranio
    import cranio.session as cs
    from cranio.image import load_image

    tmp = tempfile.mkdtemp(prefix="cranio_prof_")
    orig = cs.session_options

    def profiled(num_threads, reuse_buffers=True):
        so = orig(num_threads, reuse_buffers)
        so.enable_profiling = True
        so.profile_file_prefix = os.path.join(tmp, "p")
        return so

    cs.session_options = profiled
    try:
        pred = cranio.Predictor.from_bundle(bundle, num_threads=1)
    finally:
        cs.session_options = orig
    rgb = load_image(image)
    for _ in range(runs):
        faces = pred.predict_rgb(rgb)
    out = {}
    stages = {"detector": pred.detector, "landmarker": pred.landmarker, "face_fit": pred.face_fit,
              "skull_regressor": pred.skull_regressor, "skull_decoder": pred.skull_decoder}
    for key, st in stages.items():
        path = st.session.end_profiling()
        events = json.load(open(path))
        calls = []  # one per model_run
        cur = None
        for e in events:
            if e.get("cat") == "Node" and e["name"].endswith("_kernel_time"):
                if cur is None:
                    cur = []
                a = e["args"]
                cur.append((a["op_name"], e["dur"], _shapes(a.get("input_type_shape", [])),
                            _shapes(a.get("output_type_shape", [])), _dtype(a.get("output_type_shape", []))))
            elif e.get("cat") == "Session" and e["name"] == "model_run" and cur is not None:
                calls.append(cur)
                cur = None
        calls = calls[len(calls) // 3:]  # drop the warm-up third
        per_call_us = [sum(n[1] for n in c) for c in calls]
        last = calls[-1]
        macs = sum(node_macs(op, i, o) for op, _, i, o, _ in last)
        # MACs in float64 run at half the float32 rate (4 lanes per AVX2 FMA instead of 8)
        macs_f32_equiv = sum(node_macs(op, i, o) * (2 if d == "double" else 1) for op, _, i, o, d in last)
        dtypes = collections.Counter(d for op, _, i, o, d in last if op in MAC_OPS)
        by_op = collections.defaultdict(list)
        for c in calls:
            acc = collections.Counter()
            for op, dur, *_ in c:
                acc[op] += dur
            for op, v in acc.items():
                by_op[op].append(v)
        med = float(np.median(per_call_us)) / 1e3
        ops = sorted(((op, float(np.median(v)) / 1e3) for op, v in by_op.items()), key=lambda t: -t[1])
        out[key] = {"macs": macs, "macs_f32_equiv": macs_f32_equiv, "nodes": len(last), "calls_per_photo": len(calls) / max(1, runs - runs // 3),
                    "measured_ms": med, "mac_dtype": dtypes.most_common(1)[0][0] if dtypes else "",
                    "top_ops": [(op, ms, ms / med if med else 0) for op, ms in ops[:6]],
                    "file": st.spec.file}
    for p in glob.glob(os.path.join(tmp, "*")):
        os.remove(p)
    import time

    import cranio.predictor as cp
    plain = cranio.Predictor.from_bundle(pred.bundle, num_threads=1)
    cp.time.perf_counter = time.process_time  # type: ignore[attr-defined]  # stage timers on the CPU clock
    per = collections.defaultdict(list)
    for _ in range(runs):
        tm: dict = {}
        plain.predict_rgb(rgb, tm)
        for s, v in tm.items():
            per[s].append(v)
    for key, m in out.items():
        m["cpu_ms"] = float(np.median(per["detector" if key.startswith("detector") else key])) * 1e3
    return {"faces": len(faces), "models": out}


def machine_cpu() -> dict:
    """Clock (GHz) and float32 lanes per FMA of this machine's CPU, from /proc/cpuinfo (2.45 / 8 if unknown)."""
    sys.path.insert(0, str(REPO / "sdk"))
    from cranio.bench import machine_info
    m = machine_info()
    ghz = float(m.get("cpu_mhz", 2450.0)) / 1e3
    zen1 = m["cpu"].startswith("AMD") and m.get("cpu_family") == "23" and int(m.get("cpu_model", "0")) < 0x30
    return {"ghz": ghz, "lanes": 4 if zen1 else 8}


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--bundle", default=None)
    ap.add_argument("--image", default=str(REPO / "tests/fixtures/photos/astronaut.png"))
    ap.add_argument("--runs", type=int, default=30)
    cpu = machine_cpu()
    ap.add_argument("--ghz", type=float, default=cpu["ghz"], help=f"core clock for the bound (here {cpu['ghz']:.2f})")
    ap.add_argument("--lanes", type=int, default=cpu["lanes"],
                    help=f"float32 lanes per FMA instruction (here {cpu['lanes']})")
    ap.add_argument("--json", default="")
    args = ap.parse_args()
    r = profile_models(args.bundle, args.image, args.runs)
    total_macs = 0
    print(f"{'model':<16}{'MACs M':>9}{'mostly':>8}{'nodes':>7}{'runs':>6}{'ms':>8}{'bound ms':>10}{'x bound':>9}  top ops")
    for k, m in r["models"].items():
        bound = m["macs_f32_equiv"] / (args.lanes * 2 * args.ghz * 1e9 * 0.5) * 1e3 * m["calls_per_photo"]
        m["bound_ms"] = bound
        total_macs += m["macs"] * m["calls_per_photo"]
        top = ", ".join(f"{op} {100 * f:.0f}%" for op, _, f in m["top_ops"][:5])
        print(f"{k:<16}{m['macs'] / 1e6:>9.2f}{m['mac_dtype']:>8}{m['nodes']:>7}{m['calls_per_photo']:>6.1f}"
              f"{m['cpu_ms']:>8.2f}{bound:>10.2f}{m['cpu_ms'] / bound if bound else float('nan'):>9.1f}  {top}")
    print(f"total {total_macs / 1e6:.1f} M MACs per photo ({r['faces']} face(s)); bound "
          f"{total_macs / (args.lanes * args.ghz * 1e9) * 1e3:.2f} ms ({args.lanes} lanes x 2 FMA at half peak, "
          f"{args.ghz:.2f} GHz)")
    if args.json:
        Path(args.json).write_text(json.dumps(r, indent=1))
    return 0


if __name__ == "__main__":
    sys.exit(main())
