"""Cold start with and without the skipped stages' sessions (#18 item 7, PredictorOptions.output_face_params /
output_skull): Predictor.from_bundle(path) wall time (bundle load + checksums + sessions) and the sessions
alone (Predictor(bundle) on a loaded bundle), median of --runs interleaved runs per configuration, plus one
predict on the sample photo. python benchmarks/stage_options_cold_start.py [--bundle PATH] [--runs 7]"""
from __future__ import annotations

import argparse
import os
import statistics
import sys
import time
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO / "sdk"))
import cranio  # noqa: E402
from cranio.bundle import Bundle  # noqa: E402

CONFIGS = {"full": {}, "no skull (output_skull=False)": {"output_skull": False},
           "landmarks only (both False)": {"output_face_params": False, "output_skull": False}}


def cpp_create_times(lib_path: str, bundle: str, runs: int) -> dict:
    """Seconds of cranio_predictor_create (bundle load + checksums + sessions) per configuration, through
    the C ABI of libcranio.so at lib_path (output_face_params, output_skull as in CONFIGS)."""
    import ctypes
    vp = ctypes.c_void_p
    lib = ctypes.CDLL(lib_path)
    lib.cranio_options_create.restype = vp
    lib.cranio_options_set_bundle_path.argtypes = [vp, ctypes.c_char_p]
    for fn in ("cranio_options_set_output_face_params", "cranio_options_set_output_skull"):
        getattr(lib, fn).argtypes = [vp, ctypes.c_int32]
    lib.cranio_predictor_create.argtypes = [vp, ctypes.POINTER(vp)]
    lib.cranio_predictor_destroy.argtypes = [vp]
    lib.cranio_options_destroy.argtypes = [vp]
    out = {k: [] for k in CONFIGS}
    for _ in range(runs):
        for name, opts in CONFIGS.items():
            o = lib.cranio_options_create()
            lib.cranio_options_set_bundle_path(o, bundle.encode())
            lib.cranio_options_set_output_face_params(o, int(opts.get("output_face_params", True)))
            lib.cranio_options_set_output_skull(o, int(opts.get("output_skull", True)))
            p = vp()
            t = time.perf_counter()
            assert lib.cranio_predictor_create(o, ctypes.byref(p)) == 0
            out[name].append(time.perf_counter() - t)
            lib.cranio_predictor_destroy(p)
            lib.cranio_options_destroy(o)
    return out


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--bundle", default=str(REPO / "sdk" / "cranio" / "models" / "default"))
    ap.add_argument("--runs", type=int, default=7)
    ap.add_argument("--libcranio", help="also time cranio_predictor_create of this libcranio.so (C++ runtime)")
    a = ap.parse_args()
    photo = str(REPO / "sdk" / "cranio" / "samples" / "astronaut_640x480.jpg")
    load, sessions, predict = ({k: [] for k in CONFIGS} for _ in range(3))
    bundle = Bundle.load(a.bundle)
    for _ in range(a.runs):
        for name, opts in CONFIGS.items():
            t = time.perf_counter()
            p = cranio.Predictor.from_bundle(a.bundle, **opts)
            load[name].append(time.perf_counter() - t)
            t = time.perf_counter()
            cranio.Predictor(bundle, cranio.PredictorOptions(**opts))
            sessions[name].append(time.perf_counter() - t)
            p.predict(photo)  # warm-up run
            t = time.perf_counter()
            p.predict(photo)
            predict[name].append(time.perf_counter() - t)
    cpp = cpp_create_times(a.libcranio, a.bundle, a.runs) if a.libcranio else None
    print(f"bundle {a.bundle}, {a.runs} interleaved runs, load average {os.getloadavg()[0]:.1f} (at the end)")
    if cpp:
        print("C++ cranio_predictor_create (ms, median): " + ", ".join(
            f"{k} {statistics.median(v) * 1e3:.0f}" for k, v in cpp.items()))
    print("| configuration | from_bundle (ms, median) | sessions only (ms) | predict, warm (ms) |")
    print("| --- | --- | --- | --- |")
    for name in CONFIGS:
        print(f"| {name} | {statistics.median(load[name]) * 1e3:.0f} | {statistics.median(sessions[name]) * 1e3:.0f} "
              f"| {statistics.median(predict[name]) * 1e3:.1f} |")


if __name__ == "__main__":
    main()
