"""A/B the detector and landmarker graphs of several folders in one process: CPU ms per call and
output differences against the first folder.

    python benchmarks/bench_vision_graphs.py BASE_DIR OTHER_DIR... [--rounds 7] [--calls 20] [--profile]

Each folder holds detector.onnx and landmarker.onnx (the default bundle's sdk/cranio/models/default, or
the export's output of `python -m cranio_export.nets.export_vision --out DIR`). Sessions use the
runtime's own contract options (cranio.session.session_options: ORT_ENABLE_ALL, one thread). The
folders' sessions are timed interleaved, round by round (a block of --calls calls per folder and image
per round), so the load of a shared machine falls on all of them alike; the reported number is the
median (and the minimum: the least disturbed round) over rounds of the per-call CPU time
(time.process_time), each with its ratio to the first folder.
Images: the fixture photos (astronaut 512x512, camera 512x512) and the astronaut upscaled to 1440x1440 (--large: also
resized to 2000x1500, and to 4000x3000 then downscaled to 2048x1536 as the runtimes do);
the landmarker gets the base folder's detector ROIs (one face each). --profile adds ONNX Runtime's
per-op-type profile (ms per call, profiler overhead included) of each graph on the astronaut. --options times
the last folder's graphs under ONNX Runtime's own options instead (optimisation levels, prepacking off, no CPU
memory arena, the ORT-format file of the ORT_ENABLE_ALL-optimised graph), each as a ratio to the contract's
settings and checked bitwise against them. --photos compares the folders' outputs only (no timing) on real
photos (benchmarks/vision_real_photos.py's registry photos and variants) and on the astronaut resized to 2000x1500 and
to 4000x3000 then downscaled to 2048x1536 as the runtimes do: the whole pipeline (detector, short and full range, then
the landmarker on that folder's own ROIs), and the landmarker on the base folder's ROIs.
"""
from __future__ import annotations

import argparse
import collections
import json
import os
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

from recorded import REPO

sys.path.insert(0, str(REPO / "sdk"))


def _images(large: bool = False) -> dict[str, np.ndarray]:
    import cv2
    photos = REPO / "tests" / "fixtures" / "photos"
    out = {}
    for name in ("astronaut", "camera"):
        img = cv2.imread(str(photos / f"{name}.png"), cv2.IMREAD_COLOR)
        if img.ndim == 2 or img.shape[2] == 1:
            img = cv2.cvtColor(img, cv2.COLOR_GRAY2BGR)
        out[name] = np.ascontiguousarray(img[:, :, ::-1])
    out["astronaut_1440"] = cv2.resize(out["astronaut"], (1440, 1440), interpolation=cv2.INTER_LINEAR)
    if large:  # the crops' cost must not grow with the image: a 2000x1500 photo, a 4000x3000 one as the runtimes hand it over
        out["astronaut_2000x1500"] = cv2.resize(out["astronaut"], (2000, 1500), interpolation=cv2.INTER_LINEAR)
        big = cv2.resize(out["astronaut"], (4000, 3000), interpolation=cv2.INTER_LINEAR)
        out["astronaut_4000x3000_to_2048"] = cv2.resize(big, (2048, 1536), interpolation=cv2.INTER_AREA)
    return out


def _session(path: Path, profile_prefix: str | None = None):
    import onnxruntime as ort
    from cranio.session import session_options
    so = session_options(1, True)
    if profile_prefix:
        so.enable_profiling = True
        so.profile_file_prefix = profile_prefix
    return ort.InferenceSession(str(path), so, providers=["CPUExecutionProvider"])


def _profile(path: Path, feeds: dict, runs: int = 40) -> dict[str, float]:
    tmp = tempfile.mkdtemp(prefix="vision_prof_")
    s = _session(path, os.path.join(tmp, "p"))
    for _ in range(runs):
        s.run(None, feeds)
    events = json.load(open(s.end_profiling()))
    calls, cur = [], collections.Counter()
    for e in events:
        if e.get("cat") == "Node" and e["name"].endswith("_kernel_time"):
            cur[e["args"]["op_name"]] += e["dur"]
        elif e.get("cat") == "Session" and e["name"] == "model_run":
            calls.append(cur)
            cur = collections.Counter()
    calls = calls[runs // 3:]
    ops = {op for c in calls for op in c}
    return {op: float(np.median([c.get(op, 0) for c in calls])) / 1e3 for op in ops}


def _option_sessions(path: Path, tmp: str) -> dict:
    import onnxruntime as ort
    from cranio.session import session_options

    out = {"contract (ALL)": session_options(1, True)}
    for name, level in (("EXTENDED", ort.GraphOptimizationLevel.ORT_ENABLE_EXTENDED),
                        ("BASIC", ort.GraphOptimizationLevel.ORT_ENABLE_BASIC)):
        out[name] = session_options(1, True)
        out[name].graph_optimization_level = level
    out["prepacking off"] = session_options(1, True)
    out["prepacking off"].add_session_config_entry("session.disable_prepacking", "1")
    out["no CPU arena"] = session_options(1, True)
    out["no CPU arena"].enable_cpu_mem_arena = False
    sess = {k: ort.InferenceSession(str(path), so, providers=["CPUExecutionProvider"]) for k, so in out.items()}
    so = session_options(1, True)
    so.optimized_model_filepath = os.path.join(tmp, path.stem + ".ort")
    so.add_session_config_entry("session.save_model_format", "ORT")
    ort.InferenceSession(str(path), so, providers=["CPUExecutionProvider"])
    sess["ORT format (ALL-optimised)"] = ort.InferenceSession(so.optimized_model_filepath, session_options(1, True),
                                                              providers=["CPUExecutionProvider"])
    return sess


def _options(a) -> int:
    images = _images()
    img = images["astronaut"]
    thr = np.array([0.5], np.float32)
    folder = a.folders[-1]
    rois = _session(folder / "detector.onnx").run(None, {"image": img, "score_threshold": thr})[3][:1]
    feeds = {"detector": {"image": img, "score_threshold": thr}, "landmarker": {"image": img, "rois": rois}}
    tmp = tempfile.mkdtemp(prefix="vision_opts_")
    sess = {(m, k): s for m in a.models.split(",") for k, s in _option_sessions(folder / f"{m}.onnx", tmp).items()}
    ref = {key: s.run(None, feeds[key[0]]) for key, s in sess.items()}
    times = collections.defaultdict(list)
    for _ in range(a.rounds):
        for key, s in sess.items():
            t0 = time.process_time()
            for _ in range(a.calls):
                s.run(None, feeds[key[0]])
            times[key].append((time.process_time() - t0) / a.calls * 1e3)
    print(f"{folder}, astronaut, CPU ms per call, median of {a.rounds} rounds x {a.calls} calls; load average "
          f"{' '.join(f'{x:.2f}' for x in os.getloadavg())}")
    for (m, k), v in times.items():
        base = float(np.median(times[(m, "contract (ALL)")]))
        same = all(np.array_equal(x, y) for x, y in zip(ref[(m, k)], ref[(m, "contract (ALL)")]))
        print(f"  {m:<11}{k:<28}{np.median(v):6.2f} ({np.median(v) / base:4.2f}x)  "
              f"{'bitwise = contract' if same else 'differs from the contract settings'}")
    return 0


def _photos(a) -> int:
    import cv2
    from vision_real_photos import images as real_photos
    imgs = [(d["name"], d["image"]) for d in real_photos()]
    ast = _images()["astronaut"]
    imgs.append(("astronaut_2000x1500", cv2.resize(ast, (2000, 1500), interpolation=cv2.INTER_LINEAR)))
    big = cv2.resize(ast, (4000, 3000), interpolation=cv2.INTER_LINEAR)
    imgs.append(("astronaut_4000x3000_to_2048", cv2.resize(big, (2048, 1536), interpolation=cv2.INTER_AREA)))
    thr = np.array([0.5], np.float32)
    base, others = a.folders[0], a.folders[1:]
    sess = {(f, m): _session(f / f"{m}.onnx") for f in a.folders for m in ("detector", "detector_full", "landmarker")}
    worst = {f: collections.defaultdict(float) for f in others}
    faces = 0
    for name, img in imgs:
        for det in ("detector", "detector_full"):
            ref = sess[(base, det)].run(None, {"image": img, "score_threshold": thr})
            faces += len(ref[0])
            ref_lm = sess[(base, "landmarker")].run(None, {"image": img, "rois": ref[3]}) if len(ref[3]) else None
            for f in others:
                got = sess[(f, det)].run(None, {"image": img, "score_threshold": thr})
                w = worst[f]
                if [g.shape for g in got] != [r.shape for r in ref]:
                    w[f"{det} faces differ"] += 1
                    continue
                for k, r, g in zip(("boxes", "keypoints", "scores", "rois"), ref, got):
                    if r.size:
                        w[f"{det} {k}"] = max(w[f"{det} {k}"], float(np.abs(r.astype(np.float64) - g).max()))
                if ref_lm is None:
                    continue
                for tag, rois in (("own ROIs", got[3]), ("base ROIs", ref[3])):
                    lm = sess[(f, "landmarker")].run(None, {"image": img, "rois": rois})
                    for k, r, g in zip(("landmarks", "presence"), ref_lm, lm):
                        key = f"landmarker ({tag}, {det}) {k}"
                        w[key] = max(w[key], float(np.abs(r.astype(np.float64) - g).max()))
    print(f"{len(imgs)} images, {faces} detections by the base graphs (short + full range); max |difference| against {base}:")
    for f in others:
        print(f"  {f}")
        for k, v in worst[f].items():
            print(f"    {k:<48} {v:.2e}")
    return 0


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("folders", nargs="+", type=Path)
    ap.add_argument("--rounds", type=int, default=7)
    ap.add_argument("--calls", type=int, default=20)
    ap.add_argument("--models", default="detector,landmarker")
    ap.add_argument("--profile", action="store_true")
    ap.add_argument("--options", action="store_true", help="ONNX Runtime's own options on the last folder's graphs")
    ap.add_argument("--photos", action="store_true", help="output differences on real photos and large images, no timing")
    ap.add_argument("--large", action="store_true", help="time 2000x1500 and 2048x1536 images too")
    a = ap.parse_args()
    if a.options:
        return _options(a)
    if a.photos:
        return _photos(a)
    images = _images(a.large)
    models = a.models.split(",")
    sess = {(f, m): _session(f / f"{m}.onnx") for f in a.folders for m in models}
    thr = np.array([0.5], np.float32)
    det0 = _session(a.folders[0] / "detector.onnx")
    rois = {k: det0.run(None, {"image": img, "score_threshold": thr})[3][:1] for k, img in images.items()}
    missing = [k for k, r in rois.items() if not len(r)]
    if missing:
        raise SystemExit(f"the base detector finds no face on {missing}")
    feeds = {}
    for k, img in images.items():
        feeds[("detector", k)] = {"image": img, "score_threshold": thr}
        feeds[("landmarker", k)] = {"image": img, "rois": rois[k]}
    # outputs against the first folder
    print("max |difference| against", a.folders[0])
    for m in models:
        for f in a.folders[1:]:
            worst = collections.defaultdict(float)
            for k in images:
                ref = sess[(a.folders[0], m)].run(None, feeds[(m, k)])
                got = sess[(f, m)].run(None, feeds[(m, k)])
                names = [o.name for o in sess[(f, m)].get_outputs()]
                for n, r, g in zip(names, ref, got):
                    if r.shape != g.shape:
                        worst[n] = float("inf")
                    elif r.size:
                        worst[n] = max(worst[n], float(np.abs(r.astype(np.float64) - g).max()))
            print(f"  {m:<11}{str(f):<40}" + "  ".join(f"{n} {v:.2e}" for n, v in worst.items()))
    times = collections.defaultdict(list)
    for (f, m), s in sess.items():  # warm-up
        for k in images:
            for _ in range(3):
                s.run(None, feeds[(m, k)])
    for r in range(a.rounds):
        order = list(a.folders) if r % 2 == 0 else list(reversed(a.folders))
        for m in models:
            for k in images:
                for f in order:
                    s, fd = sess[(f, m)], feeds[(m, k)]
                    t0 = time.process_time()
                    for _ in range(a.calls):
                        s.run(None, fd)
                    times[(f, m, k)].append((time.process_time() - t0) / a.calls * 1e3)
    print(f"\nCPU ms per call, median and min of {a.rounds} rounds x {a.calls} calls (ratio to {a.folders[0]}); "
          f"load average {' '.join(f'{x:.2f}' for x in os.getloadavg())}")
    for m in models:
        for k in images:
            base = float(np.median(times[(a.folders[0], m, k)]))
            bmin = float(np.min(times[(a.folders[0], m, k)]))
            row = [f"{m:<11}{k:<17}"]
            for f in a.folders:
                v = float(np.median(times[(f, m, k)]))
                lo = float(np.min(times[(f, m, k)]))
                row.append(f"{f.name}: {v:6.2f} ({v / base:4.2f}) min {lo:5.2f} ({lo / bmin:4.2f})")
            print("  ".join(row))
    if a.profile:
        for m in models:
            for f in a.folders:
                p = _profile(f / f"{m}.onnx", feeds[(m, "astronaut")])
                top = sorted(p.items(), key=lambda t: -t[1])
                print(f"profile {m} {f}: total {sum(p.values()):.2f} ms: " +
                      ", ".join(f"{op} {ms:.2f}" for op, ms in top[:12]))
    return 0


if __name__ == "__main__":
    sys.exit(main())
