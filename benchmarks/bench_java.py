"""What the Java binding adds over the C ABI: per predictFile call, the native call (decode + pipeline,
libcranio through JNI) and the copy of its result into Java objects, against the Python runtime's
predict on the same file and bundle (process CPU time, one ORT thread).

Needs the JNI library (scripts/build_cpp.sh) and the jar (cd bindings/java && mvn -q -B package).
Writes benchmarks/results/java_binding.md.

    python benchmarks/bench_java.py [--n 30] [--photo sdk/cranio/samples/astronaut_640x480.jpg]
"""
from __future__ import annotations

import argparse
import datetime
import json
import os
import platform
import subprocess
import sys
import time
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO / "sdk"))
import cranio  # noqa: E402


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--n", type=int, default=30)
    ap.add_argument("--photo", default=str(REPO / "sdk" / "cranio" / "samples" / "astronaut_640x480.jpg"))
    ap.add_argument("--bundle", default=str(REPO / "sdk" / "cranio" / "models" / "default"))
    ap.add_argument("--lib", default=str(REPO / "cpp_runtime" / "build" / "java" / "libcranio_jni.so"))
    ap.add_argument("--out", default=str(REPO / "benchmarks" / "results" / "java_binding.md"))
    a = ap.parse_args()
    java = REPO / "bindings" / "java" / "target"
    cmd = ["java", f"-Dcranio.jni.library={a.lib}", "-cp", f"{java / 'classes'}:{java / 'test-classes'}",
           "org.cranio.BindingDriver", "bench", a.bundle, a.photo, str(a.n)]
    load0 = os.getloadavg()
    r = subprocess.run(cmd, capture_output=True, text=True, check=True)
    j = json.loads(r.stdout.strip().splitlines()[-1])

    p = cranio.Predictor.from_bundle(a.bundle, num_threads=1)
    p.predict(a.photo)  # warm-up
    c0, w0 = time.process_time(), time.perf_counter()
    for _ in range(a.n):
        faces = p.predict(a.photo)
    py_cpu = (time.process_time() - c0) * 1e3 / a.n
    py_wall = (time.perf_counter() - w0) * 1e3 / a.n
    load1 = os.getloadavg()

    cpu = next((ln.split(":", 1)[1].strip() for ln in open("/proc/cpuinfo") if ln.startswith("model name")), "?")
    lines = [
        "# Java binding (bindings/java) vs the Python runtime, per predict call",
        "",
        f"Measured {datetime.datetime.utcnow():%Y-%m-%d %H:%M} UTC by `python benchmarks/bench_java.py --n {a.n}` "
        f"(mean over {a.n} calls after one warm-up; CPU time of the calling thread (Java) / process (Python), and wall time).",
        "",
        f"- bundle: `{os.path.relpath(a.bundle, REPO)}`; photo: `{os.path.relpath(a.photo, REPO)}` "
        f"(Java found {j['faces']} face(s), Python {len(faces)})",
        f"- machine: {cpu}, {os.cpu_count()} logical CPUs, Linux {platform.release()}; load average "
        f"{load0[0]:.1f} before, {load1[0]:.1f} after (shared with other jobs: wall times are noisy, CPU times less so)",
        f"- Java: {subprocess.run(['java', '-version'], capture_output=True, text=True).stderr.splitlines()[0]}; "
        f"Python {platform.python_version()}; ONNX Runtime 1.29.0 with 1 intra-op thread on both sides",
        "",
        "| | CPU ms / call | wall ms / call |",
        "| --- | ---: | ---: |",
        f"| Java: native predictFile (JNI -> C ABI: decode + pipeline) | {j['predict_cpu_ms']:.2f} | {j['predict_wall_ms']:.2f} |",
        f"| Java: copy of the result into Result/Face arrays | {j['copy_cpu_ms']:.3f} | {j['copy_wall_ms']:.3f} |",
        f"| Python: Predictor.predict(path) | {py_cpu:.2f} | {py_wall:.2f} |",
        "",
        "The copy (per face landmarks, face parameters, skull coefficients, vertices and SD, about 0.2 MB with the "
        "default bundle, plus the shared skull triangles and parts, about 1 MB per result) is what the binding adds "
        "on top of the C ABI. Java's CPU column is the calling thread's (ONNX Runtime with one intra-op thread runs "
        "there), so the JVM's GC and JIT threads are not in it; Python's is the whole process.",
        "",
    ]
    Path(a.out).write_text("\n".join(lines))
    print("\n".join(lines))


if __name__ == "__main__":
    main()
