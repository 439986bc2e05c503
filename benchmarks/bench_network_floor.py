"""Where detection and landmarks spend their time, and the floor under issue #13's speed targets: the
detector's and landmarker's convolution networks alone in ONNX Runtime, beside the same networks in LiteRT (XNNPACK) and MediaPipe's whole face mesh,
in one run, interleaved, CPU time.

    python benchmarks/bench_network_floor.py [--mediapipe-python /work/mpvenv/bin/python] [--rounds 5]
        [--runs 40] [--out benchmarks/results/network_floor.md]

Each shipped vision graph (default bundle) is cut with onnx.utils.Extractor into
  * pre: image (+ rois) -> the network's input tensor (the in-graph letterbox / rotated crop);
  * net: that tensor -> the network's head tensors (the convolution stack, every weight as shipped);
the rest of the graph (anchor decoding, NMS, ROI and landmark geometry) is the difference between the
whole graph and pre + net. The network input is the first Conv's data input; the heads are the Conv
outputs from which no further Conv is reachable. Every session: 1 thread, ORT_ENABLE_ALL (the shipped
settings). LiteRT runs MediaPipe's own tflite file of the same network (mediapipe==0.10.21; its
default XNNPACK delegate, 1 thread) on the same input tensor, transposed to NHWC; their outputs are
checked to agree, so both sides run the same arithmetic. MediaPipe's Face Mesh (detection + 468
landmarks, static_image_mode) runs in its own venv as bench_vs_mediapipe.py's child process.

Images: the 512x512 astronaut (tests/fixtures/photos/astronaut.png), one face. --graphs DIR [DIR ...] instead
splits the graphs of those folders (the export's output, first folder = reference) the same way, interleaved in one
process, and prints each part's CPU ms (p50 and min of the per-round p50s) without LiteRT, MediaPipe or the file. Rounds alternate blocks of
--runs calls of every row; p50 of the per-call CPU time (time.process_time) over all rounds.
"""
from __future__ import annotations

import argparse
import os
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

from recorded import REPO, repo_relative  # benchmarks/recorded.py (the script's own folder)

sys.path[:0] = [str(REPO / "sdk"), str(REPO / "export")]


def network_cut(model):
    """(network input name, head names) of a shipped vision graph."""
    g = model.graph
    consumers: dict[str, list] = {}
    for n in g.node:
        for t in n.input:
            consumers.setdefault(t, []).append(n)
    convs = [n for n in g.node if n.op_type == "Conv"]
    reaches: dict[str, bool] = {}  # tensor -> some Conv consumes it, directly or further down

    def reaches_conv(t: str) -> bool:
        if t not in reaches:
            reaches[t] = False  # the graph is acyclic; this only guards the recursion
            reaches[t] = any(c.op_type == "Conv" or any(reaches_conv(o) for o in c.output)
                             for c in consumers.get(t, []))
        return reaches[t]

    sys.setrecursionlimit(max(sys.getrecursionlimit(), 20000))
    heads = [n.output[0] for n in convs if not reaches_conv(n.output[0])]
    return convs[0].input[0], heads


def sub_models(path: Path):
    import onnx
    from onnx.utils import Extractor
    m = onnx.shape_inference.infer_shapes(onnx.load(str(path)))
    net_in, heads = network_cut(m)
    ex = Extractor(m)
    inputs = [i.name for i in m.graph.input]
    return {"whole": m, "pre": ex.extract_model(inputs, [net_in]), "net": ex.extract_model([net_in], heads)}, heads


def ort_session(model):
    import onnxruntime as ort
    so = ort.SessionOptions()
    so.intra_op_num_threads = so.inter_op_num_threads = 1
    so.graph_optimization_level = ort.GraphOptimizationLevel.ORT_ENABLE_ALL
    return ort.InferenceSession(model.SerializeToString(), so, providers=["CPUExecutionProvider"])


def litert(key: str):
    from ai_edge_litert.interpreter import Interpreter
    from cranio_export.nets.tflite_weights import model_path
    it = Interpreter(model_path=str(model_path(key)), num_threads=1)
    it.allocate_tensors()
    return it


def litert_call(it, x_nhwc: np.ndarray):
    d = it.get_input_details()[0]

    def call():
        it.set_tensor(d["index"], x_nhwc)
        it.invoke()
    return call


def split_graphs(folder: Path, img: np.ndarray, thr: np.ndarray, rois=None):
    """Sessions of the folder's detector and landmarker cut into whole / pre (crop) / net, the ROI (the
    detector's first unless given) and each network's input tensor, and the (key, sessions, net input,
    feeds) pairs the rows are built from."""
    det = {k: ort_session(m) for k, m in sub_models(folder / "detector.onnx")[0].items()}
    lm = {k: ort_session(m) for k, m in sub_models(folder / "landmarker.onnx")[0].items()}
    if rois is None:
        rois = det["whole"].run(None, {"image": img, "score_threshold": thr})[3][:1]
    det_x = det["pre"].run(None, {"image": img, "score_threshold": thr})[0]
    lm_x = lm["pre"].run(None, {"image": img, "rois": rois})[0]
    return rois, (("detector", det, det_x, {"image": img, "score_threshold": thr}),
                  ("landmarker", lm, lm_x, {"image": img, "rois": rois}))


def timed(fn, runs: int) -> list:
    out = []
    for _ in range(runs):
        t = time.process_time()
        fn()
        out.append(time.process_time() - t)
    return out


def main() -> int:
    import cv2
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--mediapipe-python", default="/work/mpvenv/bin/python")
    ap.add_argument("--rounds", type=int, default=5)
    ap.add_argument("--runs", type=int, default=40)
    ap.add_argument("--out", type=Path, default=REPO / "benchmarks/results/network_floor.md")
    ap.add_argument("--graphs", type=Path, nargs="+", help="compare the parts of these folders' graphs instead")
    a = ap.parse_args()
    if a.graphs:
        return compare_folders(a.graphs, a.rounds, a.runs)
    from bench_vs_mediapipe import MediaPipe
    from cranio.bench import cpu_text, machine_info

    bundle = REPO / "sdk/cranio/models/default"
    photo = REPO / "tests/fixtures/photos/astronaut.png"
    img = np.ascontiguousarray(cv2.imread(str(photo))[:, :, ::-1])
    thr = np.array([0.5], np.float32)
    rows: dict[str, callable] = {}
    checks = []
    _, graphs = split_graphs(bundle, img, thr)
    for key, sess, x, feeds in graphs:
        net_in = sess["net"].get_inputs()[0].name
        rows[f"{key}: whole graph (ORT)"] = (lambda s=sess["whole"], f=feeds: s.run(None, f))
        rows[f"{key}: in-graph crop only (ORT)"] = (lambda s=sess["pre"], f=feeds: s.run(None, f))
        rows[f"{key}: network only (ORT)"] = (lambda s=sess["net"], n=net_in, x=x: s.run(None, {n: x}))
        it = litert(key)
        xh = np.ascontiguousarray(x.transpose(0, 2, 3, 1))
        rows[f"{key}: network only (LiteRT + XNNPACK)"] = litert_call(it, xh)
        # same arithmetic on both sides: all head values against all LiteRT output values, sorted (the two
        # files split and order their heads differently: per feature map in NCHW here, concatenated there)
        rows[f"{key}: network only (LiteRT + XNNPACK)"]()
        ort_v = np.sort(np.concatenate([t.ravel() for t in sess["net"].run(None, {net_in: x})]))
        tfl_v = np.sort(np.concatenate([it.get_tensor(d["index"]).ravel() for d in it.get_output_details()]))
        diff = float(np.abs(ort_v - tfl_v).max()) if ort_v.size == tfl_v.size else float("nan")
        checks.append((key, ort_v.size, tfl_v.size, diff))
    rows["empty graph: one Identity (ORT session.run overhead)"] = _identity_call()
    mp = MediaPipe(a.mediapipe_python)
    times = {k: [] for k in rows}
    times["MediaPipe Face Mesh: detection + landmarks"] = []
    with tempfile.TemporaryDirectory() as td:
        npy = Path(td) / "img.npy"
        np.save(npy, img)
        for k, fn in rows.items():  # warm-up
            timed(fn, 5)
        mp.run(npy, 5, 1)
        for _ in range(a.rounds):
            for k, fn in rows.items():
                times[k] += timed(fn, a.runs)
            times["MediaPipe Face Mesh: detection + landmarks"] += mp.run(npy, a.runs, 1)["times"]
    mp.close()
    p50 = {k: float(np.median(v) * 1e3) for k, v in times.items()}
    for k, v in p50.items():
        print(f"{v:8.3f}  {k}")
    m = machine_info()
    load = os.getloadavg()
    mpt = p50["MediaPipe Face Mesh: detection + landmarks"]
    det_net, lm_net = p50["detector: network only (ORT)"], p50["landmarker: network only (ORT)"]
    det_tfl, lm_tfl = (p50["detector: network only (LiteRT + XNNPACK)"],
                       p50["landmarker: network only (LiteRT + XNNPACK)"])
    lines = [
        "# Detection and landmarks: the in-graph crops, the networks and the rest, beside LiteRT and MediaPipe", "",
        f"Recorded {time.strftime('%Y-%m-%d %H:%M UTC', time.gmtime())} by `python {repo_relative(Path(__file__))} "
        f"--rounds {a.rounds} --runs {a.runs}` (CPU ms per call, p50 over {a.rounds} interleaved rounds).", "",
        f"Machine: {cpu_text(m)}, {m['logical_cpus']} logical CPUs, {m['system']}, python {m['python']}, "
        f"onnxruntime {m['onnxruntime']}, mediapipe {mp.version} (its own venv). Load average at the end "
        f"{load[0]:.2f} / {load[1]:.2f} / {load[2]:.2f}. Photo: {repo_relative(photo)}, one face.", "",
        "| row | CPU ms p50 |", "|---|---|"]
    lines += [f"| {k} | {v:.3f} |" for k, v in p50.items()]
    lines += ["", "Same networks on both sides (heads compared value by value, sorted: the two files order their "
              "outputs differently): " + "; ".join(f"{k} {no} / {nt} head values, max |diff| {d:.2e}"
                                                   for k, no, nt, d in checks) + ".", "",
              "## What it bounds", "",
              "| #13 target | needs | floor in ONNX Runtime (networks alone, no crop, no decoding) | LiteRT, same networks |",
              "|---|---|---|---|",
              f"| detector + landmarker <= 0.8x MediaPipe | <= {0.8 * mpt:.2f} ms | {det_net + lm_net:.2f} ms "
              f"({(det_net + lm_net) / mpt:.2f}x) | {det_tfl + lm_tfl:.2f} ms |",
              f"| whole photo -> skull <= 1.0x MediaPipe | <= {mpt:.2f} ms | {det_net + lm_net:.2f} ms before the "
              f"crops, face fit, regressor and decoder | |",
              f"| each extra face <= 3 ms | <= 3 ms | {lm_net:.2f} ms (one more landmarker network) | {lm_tfl:.2f} ms |",
              ""]
    a.out.write_text("\n".join(lines) + "\n")
    print("wrote", repo_relative(a.out))
    return 0


def compare_folders(folders: list, rounds: int, runs: int) -> int:
    """Crop / network / rest of each folder's detector and landmarker, interleaved (issue #13 A/B)."""
    import cv2
    img = np.ascontiguousarray(cv2.imread(str(REPO / "tests/fixtures/photos/astronaut.png"))[:, :, ::-1])
    thr = np.array([0.5], np.float32)
    rois = None
    rows: dict[str, callable] = {}
    names = [f.name for f in folders]  # the label of each folder: its name, its path where names repeat
    labels = [n if names.count(n) == 1 else str(f) for n, f in zip(names, folders)]
    for f, label in zip(folders, labels):
        rois, graphs = split_graphs(f, img, thr, rois)  # the first folder's ROI for every landmarker
        for key, sess, x, feeds in graphs:
            net_in = sess["net"].get_inputs()[0].name
            rows[f"{label} {key} whole"] = (lambda s=sess["whole"], fd=feeds: s.run(None, fd))
            rows[f"{label} {key} crop"] = (lambda s=sess["pre"], fd=feeds: s.run(None, fd))
            rows[f"{label} {key} network"] = (lambda s=sess["net"], n=net_in, x=x: s.run(None, {n: x}))
    for fn in rows.values():
        timed(fn, 5)
    p50s = {k: [] for k in rows}
    for r in range(rounds):
        for k in (list(rows) if r % 2 == 0 else list(reversed(list(rows)))):
            p50s[k].append(float(np.median(timed(rows[k], runs))) * 1e3)
    load = os.getloadavg()
    print(f"CPU ms per call (p50 of {runs} calls per round; median / min over {rounds} rounds), load average "
          f"{load[0]:.2f} / {load[1]:.2f} / {load[2]:.2f}; rest = whole - crop - network")
    for key in ("detector", "landmarker"):
        for label in labels:
            v = {part: (float(np.median(p50s[f"{label} {key} {part}"])), float(np.min(p50s[f"{label} {key} {part}"])))
                 for part in ("whole", "crop", "network")}
            rest = tuple(v["whole"][i] - v["crop"][i] - v["network"][i] for i in range(2))
            print(f"  {key:<11}{label:<14} " + "  ".join(f"{part} {a:.3f} / {b:.3f}" for part, (a, b) in
                                                       list(v.items()) + [("rest", rest)]))
    return 0


def _identity_call():
    from onnx import TensorProto, helper
    g = helper.make_graph([helper.make_node("Identity", ["x"], ["y"])], "id",
                          [helper.make_tensor_value_info("x", TensorProto.FLOAT, [1])],
                          [helper.make_tensor_value_info("y", TensorProto.FLOAT, [1])])
    s = ort_session(helper.make_model(g, opset_imports=[helper.make_opsetid("", 17)]))
    x = np.zeros(1, np.float32)
    return lambda: s.run(None, {"x": x})


if __name__ == "__main__":
    sys.exit(main())
