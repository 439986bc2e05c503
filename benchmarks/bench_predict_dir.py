"""`cranio predict DIR` per photo beside `Predictor.predict(path)`: the predict-DIR part of
bench_vs_mediapipe.py on its own (issue #13 follow-ups), CPU time, Python and C++ CLIs, OBJ and GLB.

Per photo = (CPU of a run on 1 + n copies - CPU of a run on 1) / n, children's rusage, so start-up, bundle
load and sessions cancel out. Usage: python benchmarks/bench_predict_dir.py [--n 20] [--repeats 3]
[--cpp PATH] [--formats obj,glb] [--sides python,cpp,api] [--before SDK_DIR]; prints the p50 over the
repeats. --before: also time the Python CLI of another sdk tree (e.g. `git archive REV sdk | tar -x -C D`,
then D/sdk) through PYTHONPATH, interleaved with this tree's run by run (before / after / before ...).

--inprocess: instead, per sdk tree a fresh Python that loads the predictor once and times, on the same
n photos, the CLI's per-input work (cli._predict_one: decode, predict, mesh + JSON text, the safe
write) against Predictor.predict(path), round by round (CPU time, process_time): no start-up, bundle
load or session creation to subtract, so it holds on a loaded machine where the difference of two
whole runs does not (there a 0.3 s start-up swing is 10 ms a photo at n = 30).
"""
from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
from bench_vs_mediapipe import cli_cpu_per_photo  # noqa: E402
from recorded import REPO  # noqa: E402


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--n", type=int, default=20, help="photos in the big run (minus the 1-photo run)")
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--cpp", default=str(REPO / "cpp_runtime/build/cranio-cli"))
    ap.add_argument("--formats", default="obj,glb")
    ap.add_argument("--sides", default="api,python,cpp")
    ap.add_argument("--before", help="an older sdk directory whose Python CLI is timed too (PYTHONPATH)")
    ap.add_argument("--inprocess", action="store_true", help="time cli._predict_one and the API in one process")
    args = ap.parse_args()
    if args.inprocess:
        return inprocess(args)
    photo = REPO / "tests/fixtures/photos/astronaut.png"
    sides = args.sides.split(",")
    res = {}
    with tempfile.TemporaryDirectory() as td:
        tmp = Path(td)
        if "api" in sides:
            import cranio
            pred = cranio.Predictor.from_bundle(None, num_threads=1)
            for _ in range(3):
                pred.predict(photo)
            v = []
            for _ in range(20 * args.repeats):
                t = time.process_time()
                pred.predict(photo)
                v.append(time.process_time() - t)
            res["api_predict_path"] = [float(np.median(v)) * 1e3]
        for _ in range(args.repeats):
            for fmt in args.formats.split(","):
                for side in ("python_before", "python", "cpp"):
                    if side not in sides and not (side == "python_before" and args.before and "python" in sides):
                        continue
                    cmd = ([args.cpp] if side == "cpp" else [sys.executable, "-m", "cranio"]) + ["predict", "--format", fmt]
                    env = os.environ.copy()
                    if side == "python_before":
                        os.environ["PYTHONPATH"] = str(Path(args.before).resolve())
                    try:
                        res.setdefault(f"{side}_cli_{fmt}", []).append(cli_cpu_per_photo(cmd, photo, tmp, args.n))
                    finally:
                        os.environ.clear()
                        os.environ.update(env)
    print(f"load average {os.getloadavg()[0]:.2f}")
    for k, v in res.items():
        print(f"{k}: p50 {np.median(v):.1f} ms  (runs: {', '.join(f'{x:.1f}' for x in v)})")
    return 0


_INPROC = r"""
import json, shutil, sys, tempfile, time
from pathlib import Path
import cranio
from cranio import cli
from cranio.fsio import OutputDir
photo, n, fmt, rounds = Path(sys.argv[1]), int(sys.argv[2]), sys.argv[3], int(sys.argv[4])
td = Path(tempfile.mkdtemp())
(td / "in").mkdir()
files = []
for i in range(n):
    files.append(td / "in" / f"p{i:03d}{photo.suffix}")
    shutil.copy(photo, files[-1])
args = cli._parser().parse_args(["predict", str(td / "in"), "-o", str(td / "out"), "--format", fmt, "-q"])
pred = cranio.Predictor.from_bundle(None, num_threads=1)
keys = {str(f.resolve()) for f in files}
is_input = lambda p: str(p.resolve()) in keys  # as cranio predict's
out = OutputDir(td / "out")
def cli_run():
    claimed, t = {}, time.process_time()
    for f in files:
        cli._predict_one(pred, f, f.stem, out, args, is_input, claimed, None)
    return (time.process_time() - t) / n * 1e3
def api_run():
    t = time.process_time()
    for f in files:
        pred.predict(f)
    return (time.process_time() - t) / n * 1e3
cli_run(), api_run()  # warm: the topology caches, the allocator
res = {"cli": [], "api": []}
for _ in range(rounds):
    res["cli"].append(cli_run())
    res["api"].append(api_run())
shutil.rmtree(td)
print(json.dumps(res))
"""


def inprocess(args) -> int:
    photo = REPO / "tests/fixtures/photos/astronaut.png"
    trees = ([("before", str(Path(args.before).resolve()))] if args.before else []) + [("this", str(REPO / "sdk"))]
    res: dict = {}
    for _ in range(args.repeats):
        for fmt in args.formats.split(","):
            for name, tree in trees:
                env = dict(os.environ, PYTHONPATH=tree)
                r = subprocess.run([sys.executable, "-c", _INPROC, str(photo), str(args.n), fmt, "3"], env=env,
                                   check=True, capture_output=True, text=True)
                got = json.loads(r.stdout.strip().splitlines()[-1])
                res.setdefault(f"{name}_cli_{fmt}", []).append(float(np.median(got["cli"])))
                res.setdefault(f"{name}_api_{fmt}", []).append(float(np.median(got["api"])))
    print(f"load average {os.getloadavg()[0]:.2f}")
    for k, v in res.items():
        print(f"{k}: p50 {np.median(v):.1f} ms  (runs: {', '.join(f'{x:.1f}' for x in v)})")
    for name, _ in trees:
        for fmt in args.formats.split(","):
            ratio = [c / a for c, a in zip(res[f"{name}_cli_{fmt}"], res[f"{name}_api_{fmt}"])]
            print(f"{name} {fmt}: CLI / API p50 {np.median(ratio):.2f} (runs: {', '.join(f'{x:.2f}' for x in ratio)})")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
