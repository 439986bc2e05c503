"""C++ vs Python runtime latency, per stage, in the same run on the same machine, bundle and photo.

Runs ``cranio bench --json`` (Python) and ``cranio-cli bench --json`` (C++) alternately for a few rounds
(so both see the same machine load), takes the median over rounds of each stage's p50/p90, and writes
benchmarks/results/cpp_vs_python.md (+ .json with every raw measurement).

Stage "prepare" is the contract's image preparation on an already decoded image (file decoding is
excluded on both sides). Both use ONNX Runtime 1.29.0, ORT_ENABLE_ALL, 1 intra-op thread by default.

Usage: python benchmarks/bench_cpp.py [--bundle DIR] [--image PNG/JPG] [--runs 50] [--rounds 3] [--threads 1]
"""
from __future__ import annotations

import argparse
import json
import os
import statistics
import subprocess
import sys
import time
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO / "tests"))
from cpp_support import build, default_bundle  # noqa: E402

STAGES = ("prepare", "detector", "landmarker", "face_fit", "skull_regressor", "skull_decoder")


def _run(cmd, env=None):
    r = subprocess.run(cmd, capture_output=True, text=True, env=env)
    if r.returncode != 0:
        raise SystemExit(f"{' '.join(map(str, cmd))} failed:\n{r.stderr}")
    return json.loads(r.stdout)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--bundle", type=Path, default=default_bundle())
    ap.add_argument("--image", type=Path, default=REPO / "sdk" / "cranio" / "samples" / "astronaut_640x480.jpg")
    ap.add_argument("--runs", type=int, default=50)
    ap.add_argument("--warmup", type=int, default=3)
    ap.add_argument("--rounds", type=int, default=3)
    ap.add_argument("--threads", type=int, default=1)
    ap.add_argument("--out", type=Path, default=REPO / "benchmarks" / "results" / "cpp_vs_python.md")
    a = ap.parse_args()
    if a.bundle is None:
        raise SystemExit("no bundle: build sdk/cranio/models/default or pass --bundle")
    cli = build() / "cranio-cli"
    common = ["bench", "--bundle", str(a.bundle), "--image", str(a.image), "--runs", str(a.runs),
              "--warmup", str(a.warmup), "--threads", str(a.threads), "--json"]
    env = dict(os.environ, PYTHONPATH=str(REPO / "sdk"))
    rounds = {"python": [], "cpp": []}
    for _ in range(a.rounds):
        rounds["python"].append(_run([sys.executable, "-m", "cranio.cli", *common], env))
        rounds["cpp"].append(_run([str(cli), *common]))

    def med(side, get):
        vals = [get(r) for r in rounds[side]]
        vals = [v for v in vals if v is not None]
        return statistics.median(vals) if vals else float("nan")

    rows = []
    for s in STAGES + ("total",):
        g = (lambda q: (lambda r: r["total_ms"][q])) if s == "total" else \
            (lambda q, s=s: (lambda r: r["stages_ms"].get(s, {}).get(q)))
        rows.append((s, med("python", g("p50")), med("cpp", g("p50")), med("python", g("p90")), med("cpp", g("p90"))))
    other = [(k, med("python", lambda r, k=k: r[k]), med("cpp", lambda r, k=k: r[k]))
             for k in ("load_ms", "first_predict_ms", "cold_start_ms", "peak_rss_mb")]
    py0, cpp0 = rounds["python"][0], rounds["cpp"][0]
    m = py0["machine"]
    lines = [
        "# C++ vs Python runtime, per stage",
        "",
        f"Measured {time.strftime('%Y-%m-%d %H:%M UTC', time.gmtime())} by `python benchmarks/bench_cpp.py` "
        f"(median over {a.rounds} alternating rounds of {a.runs} runs each, {a.warmup} warm-up).",
        "",
        f"- bundle: {py0['bundle']['name']} {py0['bundle']['version']} (`{os.path.relpath(a.bundle, REPO)}`)",
        f"- photo: `{os.path.relpath(a.image, REPO)}` {py0['image']['size'][0]}x{py0['image']['size'][1]}, "
        f"{py0['image']['faces']} face(s) (C++ found {cpp0['image']['faces']})",
        f"- machine: {m['cpu']}, {m['logical_cpus']} logical CPUs, {m['system']}; shared with other jobs while measured",
        f"- Python {m['python']}, onnxruntime {m['onnxruntime']} (pip), numpy {m['numpy']}, opencv {m['opencv']}; "
        f"C++: {cpp0['machine'].get('compiler', '?')} -O3 (CMake Release), onnxruntime {cpp0['machine']['onnxruntime']} "
        "(the same wheel's libonnxruntime.so)",
        f"- ONNX Runtime intra-op threads: {a.threads}, inter-op 1, ORT_ENABLE_ALL, CPU provider",
        "",
        "| stage | Python p50 ms | C++ p50 ms | C++ / Python | Python p90 ms | C++ p90 ms |",
        "| --- | ---: | ---: | ---: | ---: | ---: |",
    ]
    for s, pp50, cp50, pp90, cp90 in rows:
        ratio = cp50 / pp50 if pp50 > 0 else float("nan")
        lines.append(f"| {s} | {pp50:.3f} | {cp50:.3f} | {ratio:.2f} | {pp90:.3f} | {cp90:.3f} |")
    lines += ["", "| | Python | C++ |", "| --- | ---: | ---: |"]
    for k, pv, cv in other:
        lines.append(f"| {k.replace('_', ' ')} | {pv:.1f} | {cv:.1f} |")
    slower = [s for s, pp50, cp50, *_ in rows if cp50 > pp50 * 1.05 and cp50 - pp50 > 0.02]
    lines += ["", "C++ slower than Python (by > 5 % and > 0.02 ms) at: " + (", ".join(slower) if slower else "no stage") + ".",
              "", "Notes: \"prepare\" is the contract's image preparation of an already decoded RGB image (a no-op "
              "view for images up to 2048 px on both sides); cold start = bundle load and SHA-256 validation + "
              "session creation + first prediction (C++ load also creates the ONNX Runtime environment, ~20 ms here, which "
              "Python does inside `import onnxruntime`, outside its load ms); peak RSS is the whole process (the Python interpreter, numpy "
              "and OpenCV included on the Python side)."]
    a.out.parent.mkdir(parents=True, exist_ok=True)
    a.out.write_text("\n".join(lines) + "\n")
    a.out.with_suffix(".json").write_text(json.dumps({"args": {k: str(v) for k, v in vars(a).items()},
                                                      "rounds": rounds}, indent=1) + "\n")
    print("\n".join(lines))


if __name__ == "__main__":
    main()
