"""What the skin clearance costs: the shipped skull decoder vs the same decoder without it.

    python benchmarks/bench_skull_decoder.py [--runs 300] [--out benchmarks/results/skull_decoder.md]

Both graphs come from the committed checkpoint (export/checkpoints/skull_decoder.safetensors): the
shipped one is the default bundle's skull_decoder.onnx, the other is exported here from the same
weights with the clearance tables left out. They run alternately in one process (same machine load),
ONNX Runtime 1 thread, ORT_ENABLE_ALL, on held-out subjects' regressed coefficients and face shapes
(tests/data/skull_heldout_small.npz), batch 1 and 4.

    python benchmarks/bench_skull_decoder.py --ab [--candidate build/hdec/skull_decoder.onnx] [--rounds 7]

issue #13's A/B instead: the decoder exported by the committed code from the committed checkpoint
(written to --candidate) against the shipped bundle's skull_decoder.onnx, and the same weights without
the skin clearance (the floor the clearance adds to), in one process: CPU time per
call (time.process_time, the two graphs alternating, --rounds rounds of --calls calls, min and median),
session-open CPU time, nodes in the file and executed per call (ORT profiler), file size; and what the
candidate changes: max vertex distance to the shipped graph and how many "pushed" decisions (a vertex
moved > 1e-3 mm by the clearance, against the same weights without it) differ, on the 40 held-out
subjects' true coefficients, 1000 regressed face shapes and 1000 wide samples (N(0, 1.5^2)), jaw 0
and uniform in [0, 0.5] rad. Prints markdown; writes nothing but the candidate.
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
    ap.add_argument("--ab", action="store_true", help="candidate export vs the shipped graph (issue #13)")
    ap.add_argument("--candidate", type=Path, default=None, help="with --ab: where the candidate is written")
    ap.add_argument("--rounds", type=int, default=7)
    ap.add_argument("--calls", type=int, default=200)
    a = ap.parse_args(argv)
    if a.ab:
        return ab(a)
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


def _session(path):
    import onnxruntime as ort

    from cranio.session import session_options

    return ort.InferenceSession(str(path), session_options(1, False), providers=["CPUExecutionProvider"])


def _executed_nodes(path, feeds) -> int:
    import json

    import onnxruntime as ort

    from cranio.session import session_options

    with tempfile.TemporaryDirectory() as tmp:
        so = session_options(1, False)
        so.enable_profiling = True
        so.profile_file_prefix = str(Path(tmp) / "p")
        s = ort.InferenceSession(str(path), so, providers=["CPUExecutionProvider"])
        s.run(None, feeds)
        ev = json.loads(Path(s.end_profiling()).read_text())
    return sum(1 for e in ev if e.get("cat") == "Node" and e["name"].endswith("_kernel_time"))


def ab(a) -> int:
    import onnx

    from cranio.bench import machine_info
    from cranio_export.skull.decoder import SkullDecoder
    from cranio_export.skull.onnx_export import export_decoder
    from cranio_export.skull.train import DECODER_CKPT, decoder_from_arrays, load_decoder_arrays

    shipped = REPO / "sdk" / "cranio" / "models" / "default" / "skull_decoder.onnx"
    d = load_decoder_arrays(REPO / "export" / "checkpoints" / DECODER_CKPT)
    tmp = Path(tempfile.mkdtemp(prefix="cranio_dec_ab_"))
    cand = export_decoder(decoder_from_arrays(d), a.candidate or tmp / "skull_decoder.onnx")
    plain = export_decoder(SkullDecoder(d["mean"], d["basis"], d["parts"], d["jaw_hinge"]), tmp / "plain.onnx")
    graphs = {"shipped": shipped, "candidate": cand}
    timed = {**graphs, "without clearance (same weights)": plain}  # the floor the clearance adds to
    with np.load(REPO / "tests" / "data" / "skull_heldout_small.npz") as z:
        shape, sex, true_c = z["shape"], z["sex"].reshape(-1, 1).astype(np.float32), z["skull_coeffs"].astype(np.float32)
    reg = _session(REPO / "sdk" / "cranio" / "models" / "default" / "skull_regressor.onnx")
    coeffs = reg.run(None, {"shape": shape, "sex": sex})[0]
    opens = {k: [] for k in timed}
    for _ in range(5):
        for k, g in timed.items():
            b = g.read_bytes()
            t = time.process_time()
            _session_bytes(b)
            opens[k].append(time.process_time() - t)
    sess = {k: _session(g) for k, g in timed.items()}
    lines = [f"`python benchmarks/bench_skull_decoder.py --ab` ({time.strftime('%Y-%m-%d %H:%M UTC', time.gmtime())}; "
             f"candidate sha256 {__import__('hashlib').sha256(cand.read_bytes()).hexdigest()[:12]}):", "",
             "| graph | N | CPU ms per call min / median | open CPU ms min / median | nodes file / run | MiB |",
             "|---|---|---|---|---|---|"]
    for n in (1, 4):
        feeds = [{"skull_coeffs": coeffs[i:i + n], "jaw": np.full((n, 1), 0.05 * (i % 5), np.float32),
                  "shape": shape[i:i + n]} for i in range(0, len(shape) - n + 1, n)]
        feeds_of = {k: feeds if k in graphs else [{i: f[i] for i in ("skull_coeffs", "jaw")} for f in feeds]
                    for k in timed}
        for k, s in sess.items():
            for f in feeds_of[k][:10]:
                s.run(None, f)
        times = {k: [] for k in timed}
        for _ in range(a.rounds):
            for k, s in sess.items():
                fk = feeds_of[k]
                t = time.process_time()
                for c in range(a.calls):
                    s.run(None, fk[c % len(fk)])
                times[k].append((time.process_time() - t) / a.calls * 1e3)
        for k, g in timed.items():
            nodes = f"{len(onnx.load(str(g)).graph.node)} / {_executed_nodes(g, feeds_of[k][0])}"
            lines.append(f"| {k} | {n} | {min(times[k]):.3f} / {np.median(times[k]):.3f} | "
                         f"{min(opens[k]) * 1e3:.1f} / {np.median(opens[k]) * 1e3:.1f} | {nodes} | "
                         f"{g.stat().st_size / 2 ** 20:.2f} |")
    load = os.getloadavg()
    m = machine_info()
    lines += ["", f"Machine: {m['cpu']}, {m['logical_cpus']} logical CPUs; ONNX Runtime {m['onnxruntime']}, 1 thread; "
              f"load average at the end {load[0]:.2f} / {load[1]:.2f} / {load[2]:.2f}.", "",
              "| inputs | jaw | max vertex distance candidate - shipped (mm) | pushed vertices (shipped) | decisions differing |",
              "|---|---|---|---|---|"]
    rng = np.random.default_rng(0)
    ks = shape.shape[1]
    wide_s = (1.5 * rng.normal(size=(1000, ks))).astype(np.float32)
    reg_s = rng.normal(size=(1000, ks)).astype(np.float32)
    sets = {"held-out, true coefficients (40)": (true_c, shape),
            "regressed from N(0,1) shapes (1000)": (reg.run(None, {"shape": reg_s, "sex": rng.choice(
                [0.0, 0.5, 1.0], size=(1000, 1)).astype(np.float32)})[0], reg_s),
            "wide N(0,1.5^2) samples (1000)": ((1.5 * rng.normal(size=(1000, 50))).astype(np.float32), wide_s)}
    sp = sess["without clearance (same weights)"]
    worst = 0.0
    for name, (c, s) in sets.items():
        for jn, jw in (("0", np.zeros((len(c), 1), np.float32)),
                       ("U[0, 0.5]", rng.uniform(0, 0.5, (len(c), 1)).astype(np.float32))):
            mx, pushed, diff = 0.0, 0, 0
            for i in range(0, len(c), 50):
                f = {"skull_coeffs": c[i:i + 50], "jaw": jw[i:i + 50], "shape": s[i:i + 50]}
                vo, vn = (sess[k].run(None, f)[0].astype(np.float64) for k in graphs)
                vp = sp.run(None, {"skull_coeffs": f["skull_coeffs"], "jaw": f["jaw"]})[0]
                mx = max(mx, float(np.linalg.norm(vo - vn, axis=-1).max()))
                po, pn = (np.linalg.norm(v - vp, axis=-1) > 1e-3 for v in (vo, vn))
                pushed += int(po.sum())
                diff += int((po != pn).sum())
            worst = max(worst, mx)
            lines.append(f"| {name} | {jn} | {mx:.2e} | {pushed} | {diff} |")
    print("\n".join(lines))
    return 0 if worst < 1e-3 else 1


def _session_bytes(b: bytes):
    import onnxruntime as ort

    from cranio.session import session_options

    return ort.InferenceSession(b, session_options(1, False), providers=["CPUExecutionProvider"])


if __name__ == "__main__":
    raise SystemExit(main())
