"""cranio batch (issue #17): photos per second against workers, and the per-photo cost against the API.

    python benchmarks/bench_batch.py [--photos 60] [--repeats 3] [--ray] [--json benchmarks/results/batch.json]

A folder of ``--photos`` copies of the fixture photos (tests/fixtures/photos, the packaged sample) is
converted by ``cranio batch --jobs 1`` and ``--jobs 2`` (and ``--ray --workers 1/2`` with ``--ray``), one
ONNX Runtime thread per worker, into a fresh folder each time, as a user runs it (a subprocess). Per
run: the wall time of the command (process and worker start, bundle loads, table writing included)
and the steady rate between the first and the last finished input (from the rows' ``finished_at``).
The API side, in this process: ``Predictor.predict`` alone, and predict + writing the outputs
(``cli._predict_one``, what ``cranio predict`` does per photo). Then a rerun with everything done
(the resume check: hashes every output). Medians over ``--repeats``.
"""
from __future__ import annotations

import argparse
import datetime
import json
import os
import platform
import shutil
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
PHOTOS = [ROOT / "tests/fixtures/photos/astronaut.png", ROOT / "tests/fixtures/photos/camera.png",
          ROOT / "sdk/cranio/samples/astronaut_640x480.jpg"]


def machine() -> dict:
    cpu = ""
    try:
        for line in open("/proc/cpuinfo"):
            if line.startswith("model name"):
                cpu = line.split(":", 1)[1].strip()
                break
    except OSError:
        pass
    import onnxruntime
    d = {"cpu": cpu, "cores": len(os.sched_getaffinity(0)), "python": platform.python_version(),
         "onnxruntime": onnxruntime.__version__, "platform": platform.platform()}
    try:
        import ray
        d["ray"] = ray.__version__
    except ImportError:
        pass
    return d


def make_photos(d: Path, n: int) -> list:
    d.mkdir(parents=True)
    out = []
    for i in range(n):
        src = PHOTOS[i % len(PHOTOS)]
        p = d / f"{src.stem}_{i:04d}{src.suffix}"
        shutil.copyfile(src, p)
        out.append(p)
    return out


def api(photos: list, repeats: int) -> dict:
    import cranio
    from cranio import cli
    from cranio.fsio import OutputDir
    pred = cranio.Predictor.from_bundle(num_threads=1)
    for p in photos[:3]:
        pred.predict(p)
    only, full, only_cpu, full_cpu = [], [], [], []
    ns = argparse.Namespace(format="obj", parts=False, overlay=False, overlay_mode="fill", render=None, json=False)
    for _ in range(repeats):
        t, c = time.perf_counter(), time.process_time()
        for p in photos:
            pred.predict(p)
        only.append((time.perf_counter() - t) / len(photos))
        only_cpu.append((time.process_time() - c) / len(photos))
        with tempfile.TemporaryDirectory() as tmp:
            out = OutputDir(tmp)
            claimed: dict = {}
            t, c = time.perf_counter(), time.process_time()
            for p in photos:
                cli._predict_one(pred, p, p.stem, out, ns, lambda _: False, claimed, "mm")
            full.append((time.perf_counter() - t) / len(photos))
            full_cpu.append((time.process_time() - c) / len(photos))
            out.close()
    return {"predict_s": statistics.median(only), "predict_and_write_s": statistics.median(full),
            "predict_cpu_s": statistics.median(only_cpu), "predict_and_write_cpu_s": statistics.median(full_cpu)}


def batch_run(src: Path, out: Path, extra: list) -> dict:
    cmd = [sys.executable, "-m", "cranio", "batch", str(src), "-o", str(out), "-q", "--threads", "1", *extra]
    t = time.perf_counter()
    r = subprocess.run(cmd, capture_output=True, text=True)
    wall = time.perf_counter() - t
    if r.returncode != 0:
        raise SystemExit(f"{' '.join(cmd)} exited {r.returncode}: {r.stderr[-2000:]}")
    rows = [json.loads(l) for l in (out / "results.jsonl").read_text().splitlines()]
    ts = sorted(datetime.datetime.fromisoformat(r["finished_at"]).timestamp() for r in rows)
    steady = (len(ts) - 1) / (ts[-1] - ts[0]) if len(ts) > 1 and ts[-1] > ts[0] else float("nan")
    return {"wall_s": wall, "photos_per_s": len(rows) / wall, "steady_photos_per_s": steady,
            "mean_row_seconds": statistics.mean(r["seconds"] for r in rows),
            "mean_row_cpu_seconds": statistics.mean(r["cpu_seconds"] for r in rows), "rows": len(rows)}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--photos", type=int, default=60)
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--ray", action="store_true", help="also --ray --workers 1 and 2 (a local Ray)")
    ap.add_argument("--json", type=Path, help="write the measurements here")
    a = ap.parse_args()
    res = {"machine": machine(), "photos": a.photos, "repeats": a.repeats,
           "load_before": os.getloadavg(), "runs": {}}
    with tempfile.TemporaryDirectory() as tmp:
        tmp = Path(tmp)
        photos = make_photos(tmp / "photos", a.photos)
        res["api"] = api(photos, a.repeats)
        r = res["api"]
        print(f"API: predict {r['predict_s'] * 1000:.1f} ms/photo ({r['predict_cpu_s'] * 1000:.1f} ms CPU), predict + "
              f"write {r['predict_and_write_s'] * 1000:.1f} ms/photo ({r['predict_and_write_cpu_s'] * 1000:.1f} ms CPU)",
              flush=True)
        configs = [("jobs 1", ["--jobs", "1"]), ("jobs 2", ["--jobs", "2"])]
        if a.ray:
            configs += [("ray 1", ["--ray", "--workers", "1"]), ("ray 2", ["--ray", "--workers", "2"])]
        for label, extra in configs:
            runs = []
            for i in range(a.repeats):
                out = tmp / f"out-{label.replace(' ', '')}-{i}"
                runs.append(batch_run(tmp / "photos", out, extra))
                if i == 0:  # the resume check: every output already complete
                    t = time.perf_counter()
                    subprocess.run([sys.executable, "-m", "cranio", "batch", str(tmp / "photos"), "-o", str(out),
                                    "-q", *extra], check=True, capture_output=True)
                    rerun = time.perf_counter() - t
                shutil.rmtree(out)
            med = {k: statistics.median(r[k] for r in runs) for k in runs[0] if k != "rows"}
            med["rerun_all_done_s"] = rerun
            med["all"] = runs
            res["runs"][label] = med
            print(f"{label}: {med['photos_per_s']:.2f} photos/s end to end ({med['wall_s']:.1f} s), steady "
                  f"{med['steady_photos_per_s']:.2f} photos/s, {med['mean_row_seconds'] * 1000:.0f} ms per photo in "
                  f"the worker ({med['mean_row_cpu_seconds'] * 1000:.0f} ms CPU); rerun with all done {rerun:.1f} s", flush=True)
    for kind in ("jobs", "ray"):
        if f"{kind} 1" in res["runs"]:
            one, two = res["runs"][f"{kind} 1"], res["runs"][f"{kind} 2"]
            res[f"{kind}_speedup_steady"] = two["steady_photos_per_s"] / one["steady_photos_per_s"]
            res[f"{kind}_speedup_end_to_end"] = two["photos_per_s"] / one["photos_per_s"]
            print(f"{kind}: 2 workers / 1 = {res[f'{kind}_speedup_steady']:.2f}x steady, "
                  f"{res[f'{kind}_speedup_end_to_end']:.2f}x end to end")
    res["load_after"] = os.getloadavg()
    print(f"load average before {res['load_before']}, after {res['load_after']}")
    if a.json:
        a.json.write_text(json.dumps(res, indent=1) + "\n")


if __name__ == "__main__":
    main()
