"""Latency and memory measurement shared by ``cranio bench`` and benchmarks/bench_python.py.

cold start = bundle load and validation + session creation + the first prediction (imports excluded;
benchmarks/bench_python.py also measures a fresh interpreter's import time). Per-stage latencies come
from the predictor's own stage timers; "prepare" is the contract's huge-image downscale (a no-op at
640x480); file decoding is excluded because the image is decoded once before timing.
"""
from __future__ import annotations

import os
import platform
import resource
import sys
import time
from pathlib import Path
from typing import Any, Dict, List, Optional, Union

import numpy as np

from .image import load_image
from .options import PredictorOptions
from .predictor import STAGES, Predictor


def sample_image_path() -> Optional[Path]:
    """The small public-domain sample photo shipped with the package (NASA astronaut portrait)."""
    import importlib.resources
    p = Path(str(importlib.resources.files("cranio") / "samples" / "astronaut_640x480.jpg"))
    return p if p.is_file() else None


def peak_rss_mb() -> float:
    r = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss
    return r / (1024 * 1024) if sys.platform == "darwin" else r / 1024  # macOS: bytes, Linux: KiB


def percentile_ms(values: List[float], q: float) -> float:
    return float(np.percentile(np.asarray(values) * 1000.0, q)) if values else float("nan")


def machine_info() -> Dict[str, Any]:
    """The machine a measurement ran on. Beside the model name, the CPU family / model and clock from
    /proc/cpuinfo: a cloud VM's "AMD EPYC" can be a Zen 1 at 2.0 GHz one day and a Zen 3 at 2.45 GHz the
    next, and timings are comparable only on the same one."""
    import onnxruntime as ort
    import cv2

    from .session import cpuinfo_fields
    info = cpuinfo_fields() or {}
    out = {"cpu": info.get("model name") or platform.processor() or "", "logical_cpus": os.cpu_count(),
           "machine": platform.machine(), "system": f"{platform.system()} {platform.release()}",
           "python": platform.python_version(), "onnxruntime": ort.__version__, "opencv": cv2.__version__,
           "numpy": np.__version__}
    for key, name in (("cpu family", "cpu_family"), ("model", "cpu_model"), ("cpu MHz", "cpu_mhz")):
        if key in info:
            out[name] = info[key]
    return out


def cpu_text(m: Dict[str, Any]) -> str:
    """'AMD EPYC, family 23 model 1, 1996 MHz' from machine_info() (the parts /proc/cpuinfo gave)."""
    parts = [m["cpu"]]
    if "cpu_family" in m and "cpu_model" in m:
        parts.append(f"family {m['cpu_family']} model {m['cpu_model']}")
    if "cpu_mhz" in m:
        parts.append(f"{float(m['cpu_mhz']):.0f} MHz")
    return ", ".join(parts)


def run_bench(bundle: Union[None, str, os.PathLike] = None, image: Union[None, str, os.PathLike, np.ndarray] = None,
              runs: int = 50, warmup: int = 3, threads: int = 1, full_range: bool = False,
              session_cache_dir: Union[None, str, os.PathLike] = None) -> Dict[str, Any]:
    if image is None:
        image = sample_image_path()
        if image is None:
            raise FileNotFoundError("no sample photo shipped with this install; pass an image")
    rgb = load_image(image)
    opts = PredictorOptions(num_threads=threads, full_range=full_range, session_cache_dir=session_cache_dir)
    t0 = time.perf_counter()
    pred = Predictor.from_bundle(bundle, options=opts)
    t_load = time.perf_counter() - t0
    t1 = time.perf_counter()
    faces = pred.predict_rgb(rgb)
    t_first = time.perf_counter() - t1
    for _ in range(warmup):
        pred.predict_rgb(rgb)
    per_stage: Dict[str, List[float]] = {s: [] for s in STAGES}
    totals: List[float] = []
    for _ in range(runs):
        tm: Dict[str, float] = {}
        t = time.perf_counter()
        pred.predict_rgb(rgb, tm)
        totals.append(time.perf_counter() - t)
        for s in STAGES:
            if s in tm:
                per_stage[s].append(tm[s])
    return {
        "bundle": {"name": pred.bundle.name, "version": pred.bundle.version, "source": pred.bundle.source},
        "image": {"source": str(image) if not isinstance(image, np.ndarray) else "array",
                  "size": [int(rgb.shape[1]), int(rgb.shape[0])], "faces": len(faces)},
        "threads": threads, "runs": runs,
        "session_cache": None if session_cache_dir is None else os.fspath(session_cache_dir),
        "cold_start_ms": (t_load + t_first) * 1000.0, "load_ms": t_load * 1000.0, "first_predict_ms": t_first * 1000.0,
        "stages_ms": {s: {"p50": percentile_ms(v, 50), "p90": percentile_ms(v, 90)} for s, v in per_stage.items() if v},
        "total_ms": {"p50": percentile_ms(totals, 50), "p90": percentile_ms(totals, 90)},
        "peak_rss_mb": peak_rss_mb(),
        "machine": machine_info(),
    }


def format_bench(r: Dict[str, Any]) -> str:
    lines = [f"bundle {r['bundle']['name']} {r['bundle']['version']}  image {r['image']['size'][0]}x"
             f"{r['image']['size'][1]} ({r['image']['faces']} face(s))  threads {r['threads']}  runs {r['runs']}",
             f"{'stage':<16}{'p50 ms':>10}{'p90 ms':>10}"]
    for s, v in r["stages_ms"].items():
        lines.append(f"{s:<16}{v['p50']:>10.3f}{v['p90']:>10.3f}")
    lines.append(f"{'total':<16}{r['total_ms']['p50']:>10.3f}{r['total_ms']['p90']:>10.3f}")
    cache = f", session cache {r['session_cache']}" if r.get("session_cache") else ""
    lines.append(f"cold start {r['cold_start_ms']:.1f} ms (load {r['load_ms']:.1f} + first predict "
                 f"{r['first_predict_ms']:.1f}{cache})   peak RSS {r['peak_rss_mb']:.1f} MB")
    m = r["machine"]
    lines.append(f"machine: {cpu_text(m)} ({m['logical_cpus']} logical CPUs), {m['system']}, python {m['python']}, "
                 f"onnxruntime {m['onnxruntime']}, opencv {m['opencv']}")
    return "\n".join(lines)
