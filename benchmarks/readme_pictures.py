"""The README's pictures of a prediction, drawn by the real CLIs, with the numbers the README quotes.

    python benchmarks/readme_pictures.py [--photo tests/fixtures/photos/astronaut.png] [--pictures docs/renders]
                                         [--out benchmarks/results/readme_pictures.md] [--runs 10]

Runs `cranio predict PHOTO --overlay --render both` (Python) and, when built, `cranio-cli` with the same
arguments (cpp_runtime/build), checks the two CLIs' PNGs decode to the same pixels, copies the Python CLI's
overlay and front/side views to PICTURES (overlay.png, skull_front.png, skull_side.png) and writes
predicted_astronaut.png: the overlay cropped around the skull and enlarged, beside the two views. Records
the skull's vertex/triangle counts and extents, the predict time (median of --runs in-process predictions,
1 thread) and both CLIs' wall time, with the machine, in OUT.
"""
from __future__ import annotations

import argparse
import json
import os
import platform
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import cv2
import numpy as np

from recorded import REPO, repo_relative  # benchmarks/recorded.py (the script's own folder)

CPP_CLI = REPO / "cpp_runtime" / "build" / "cranio-cli"
PANEL = 400  # px, height of each panel of the montage


def run_cli(cmd, out: Path) -> float:
    t = time.perf_counter()
    r = subprocess.run([*cmd, "-o", str(out)], capture_output=True, text=True, timeout=600)
    wall = time.perf_counter() - t
    if r.returncode != 0:
        sys.exit(f"readme_pictures: {' '.join(map(str, cmd))} failed ({r.returncode}): {r.stderr.strip()}")
    return wall


def montage(overlay: np.ndarray, box, front: np.ndarray, side: np.ndarray) -> np.ndarray:
    """The overlay cropped to a square around the skull's box (with a margin), enlarged to PANEL, and the views."""
    h, w = overlay.shape[:2]
    x0, y0, x1, y1 = box
    half = 0.6 * max(x1 - x0, y1 - y0)
    cx, cy = (x0 + x1) / 2, (y0 + y1) / 2
    half = min(half, w / 2, h / 2)
    cx, cy = min(max(cx, half), w - half), min(max(cy, half), h - half)
    crop = overlay[int(round(cy - half)):int(round(cy + half)), int(round(cx - half)):int(round(cx + half))]
    panels = [cv2.resize(crop, (PANEL, PANEL), interpolation=cv2.INTER_CUBIC)]
    panels += [cv2.resize(v, (PANEL, PANEL), interpolation=cv2.INTER_AREA) for v in (front, side)]
    return np.hstack(panels)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--photo", default=str(REPO / "tests" / "fixtures" / "photos" / "astronaut.png"))
    ap.add_argument("--pictures", default=str(REPO / "docs" / "renders"))
    ap.add_argument("--out", default=str(REPO / "benchmarks" / "results" / "readme_pictures.md"))
    ap.add_argument("--runs", type=int, default=10)
    args = ap.parse_args()
    photo, pics = Path(args.photo), Path(args.pictures)
    name = photo.stem
    flags = ["predict", str(photo), "--overlay", "--render", "both", "-q"]
    with tempfile.TemporaryDirectory() as tmp:
        tmp = Path(tmp)
        py_wall = run_cli([sys.executable, "-m", "cranio.cli", *flags], tmp / "py")
        cpp_wall = run_cli([str(CPP_CLI), *flags], tmp / "cpp") if CPP_CLI.is_file() else None
        doc = json.loads((tmp / "py" / f"{name}.json").read_text())
        if not doc["faces"]:
            sys.exit(f"readme_pictures: no face found in {photo}")
        face = doc["faces"][0]
        files = {"overlay.png": doc["outputs"]["overlay"], "skull_front.png": face["outputs"]["render"]["front"],
                 "skull_side.png": face["outputs"]["render"]["side"]}
        img = {k: cv2.imread(str(tmp / "py" / v), cv2.IMREAD_COLOR) for k, v in files.items()}
        differing = {}
        if cpp_wall is not None:
            for k, v in files.items():
                c = cv2.imread(str(tmp / "cpp" / v), cv2.IMREAD_COLOR)
                differing[k] = int((c != img[k]).any(axis=2).sum()) if c.shape == img[k].shape else -1
        pics.mkdir(parents=True, exist_ok=True)
        for k in files:
            (pics / k).write_bytes((tmp / "py" / files[k]).read_bytes())

    import cranio
    from cranio.image import load_image
    predictor = cranio.Predictor.from_bundle()
    rgb = load_image(photo)
    faces = predictor.predict(rgb)
    times = []
    for _ in range(args.runs):
        t = time.perf_counter()
        predictor.predict(rgb)
        times.append((time.perf_counter() - t) * 1e3)
    f0 = faces[0]
    p = f0.skull_in_image()
    box = (float(p[:, 0].min()), float(p[:, 1].min()), float(p[:, 0].max()), float(p[:, 1].max()))
    cv2.imwrite(str(pics / f"predicted_{name}.png"),
                montage(img["overlay.png"], box, img["skull_front.png"], img["skull_side.png"]))
    v = f0.skull.vertices.astype(np.float64)
    ext = v.max(0) - v.min(0)  # head frame: x width, y height, z length (mm)
    parts = {n: int(len(m.faces)) for n, m in f0.skull.split_parts().items()}
    cpu = next((ln.split(":", 1)[1].strip() for ln in open("/proc/cpuinfo") if ln.startswith("model name")),
               platform.processor())
    b = predictor.bundle
    lines = [
        "# README pictures: a prediction on a fixture photo", "",
        f"Recorded {time.strftime('%Y-%m-%d %H:%M UTC', time.gmtime())} by `python benchmarks/readme_pictures.py` on "
        f"{cpu} ({os.cpu_count()} logical CPUs, load average {os.getloadavg()[0]:.1f}: a shared machine), "
        f"Python {platform.python_version()}, onnxruntime {__import__('onnxruntime').__version__}, "
        f"bundle {b.name} {b.version}.", "",
        f"- photo: `{repo_relative(photo)}` ({rgb.shape[1]}x{rgb.shape[0]}), {len(faces)} face, detector score "
        f"{f0.score:.3f}, yaw/pitch/roll {', '.join(f'{x:.1f}' for x in f0.pose.euler_degrees().values())} deg",
        f"- skull: {len(v):,} vertices, {len(f0.skull.faces):,} triangles ("
        + ", ".join(f"{k} {n:,}" for k, n in parts.items()) + f"); extent {ext[0]:.0f} mm wide x {ext[2]:.0f} mm "
        f"long x {ext[1]:.0f} mm high (head frame, mandible included); "
        f"{p[:, 0].max() - p[:, 0].min():.0f} px wide in the photo",
        f"- predict (in process, 1 thread, photo decoded): median {np.median(times):.0f} ms, min {min(times):.0f} ms "
        f"over {args.runs} runs",
        f"- `cranio predict {repo_relative(photo)} -o OUT --overlay --render both` wall time (start-up, model load, "
        f"prediction, three PNGs): Python {py_wall:.2f} s"
        + (f", C++ `cranio-cli` {cpp_wall:.2f} s" if cpp_wall is not None else " (C++ CLI not built)"),
        "- C++ vs Python CLI pictures: " + (", ".join(f"{k} {n} differing pixels" for k, n in differing.items())
                                              if differing else "not compared (C++ CLI not built)"),
        "", f"Pictures: `{repo_relative(pics)}/` overlay.png, skull_front.png, skull_side.png, predicted_{name}.png "
        "(the overlay cropped around the skull and enlarged, beside the two views).",
    ]
    text = "\n".join(lines) + "\n"
    print(text)
    Path(args.out).write_text(text)


if __name__ == "__main__":
    main()
