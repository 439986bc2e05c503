"""`cranio predict DIR` per photo beside `Predictor.predict(path)`: the predict-DIR part of
bench_vs_mediapipe.py on its own (issue #13 follow-ups), CPU time, Python and C++ CLIs, OBJ and GLB.

Per photo = (CPU of a run on 1 + n copies - CPU of a run on 1) / n, children's rusage, so start-up, bundle
load and sessions cancel out. Usage: python benchmarks/bench_predict_dir.py [--n 20] [--repeats 3]
[--cpp PATH] [--formats obj,glb] [--sides python,cpp,api] [--before SDK_DIR]; prints the p50 over the
repeats. --before: also time the Python CLI of another sdk tree (e.g. `git archive REV sdk | tar -x -C D`,
then D/sdk) through PYTHONPATH, interleaved with this tree's run by run (before / after / before ...).
"""
from __future__ import annotations

import argparse
import os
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
    args = ap.parse_args()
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


if __name__ == "__main__":
    raise SystemExit(main())
