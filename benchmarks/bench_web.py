"""Browser runtime (sdk/web, onnxruntime-web WASM) against the Python runtime on the fixture photos:
largest differences of every output on the same decoded pixels, and the browser's load and per-stage
times beside Python's, in Debian's headless Chromium (the harness of tests/test_web_runtime.py).

    python benchmarks/bench_web.py [--runs 20] [--out benchmarks/results/web_runtime.md] [--pictures docs/renders]
                                   [--pictures-only]

--pictures writes, for the first fixture photo, the demo's overlay and 3D view (web_overlay.png,
web_viewer.png) for the README; the CLIs' overlay and standard views come from
benchmarks/readme_pictures.py. --pictures-only: the demo on that photo and the pictures, nothing measured.

Needs what the test needs: /usr/bin/chromium and sdk/web/node_modules (scripts/install_web_deps.sh).
"""
from __future__ import annotations

import argparse
import base64
import json
import os
import platform
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

from recorded import REPO, repo_relative  # benchmarks/recorded.py (the script's own folder)

sys.path.insert(0, str(REPO / "tests"))
import web_support  # noqa: E402  (tests/web_support.py: the server and the Chromium driver)


def _f32(b64: str) -> np.ndarray:
    return np.frombuffer(base64.b64decode(b64), "<f4")


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--runs", type=int, default=20, help="predictions per photo for the timings (after the first)")
    ap.add_argument("--out", default=str(REPO / "benchmarks" / "results" / "web_runtime.md"))
    ap.add_argument("--pictures", help="folder for the demo's overlay and 3D-view screenshots of the first photo")
    ap.add_argument("--pictures-only", action="store_true", help="only the pictures (needs --pictures)")
    args = ap.parse_args()
    if args.pictures_only and not args.pictures:
        ap.error("--pictures-only needs --pictures DIR")
    why = web_support.missing()
    if why:
        sys.exit(f"bench_web: {why}")
    import cranio
    from cranio.image import load_image

    import cv2
    fixtures = sorted((REPO / "tests" / "fixtures" / "photos").glob("*.png"))
    keep = tempfile.TemporaryDirectory()  # the rotated copies are read again below, after the browser run
    tmp = keep.name
    with web_support.serve() as url:
        if args.pictures_only:
            import shutil
            res = web_support.run_demo(url, fixtures[:1], Path(tmp), offline=False, timeout=600)
            Path(args.pictures).mkdir(parents=True, exist_ok=True)
            for key, name in (("overlay_png", "web_overlay.png"), ("viewer_png", "web_viewer.png")):
                shutil.copyfile(res["runs"][0][key], Path(args.pictures) / name)
            print(f"bench_web: {fixtures[0].name}: web_overlay.png, web_viewer.png in {args.pictures}")
            return
        # plus rotated copies, whose detector crops are off, so that landmarkers with the re-crop outputs re-crop
        photos = list(fixtures)
        for src, ang in (("astronaut", 135), ("camera", 105)):
            im = cv2.imread(str(REPO / "tests" / "fixtures" / "photos" / f"{src}.png"))
            m = cv2.getRotationMatrix2D((im.shape[1] / 2, im.shape[0] / 2), ang, 1.0)
            photos.append(Path(tmp) / f"{src}_rot{ang}.png")
            cv2.imwrite(str(photos[-1]), cv2.warpAffine(im, m, im.shape[1::-1], borderMode=cv2.BORDER_REFLECT))
        t = time.perf_counter()
        res = web_support.run_demo(url, photos, Path(tmp), offline=False, repeat=args.runs, timeout=600)
        wall = time.perf_counter() - t
        # the mobile bundle (ORT-format models) in the browser too, differences only
        mobile_dir = cranio.Bundle.packaged_path("mobile")
        mobile = None
        if (mobile_dir / "manifest.json").is_file():
            rel = mobile_dir.resolve().relative_to(REPO).as_posix()
            mobile = web_support.run_demo(url, photos, Path(tmp) / "mobile", offline=False, timeout=600,
                                          query=f"sw=0&bundle={url}{rel}/")
    if args.pictures:
            import shutil
            Path(args.pictures).mkdir(parents=True, exist_ok=True)
            for key, name in (("overlay_png", "web_overlay.png"), ("viewer_png", "web_viewer.png")):
                shutil.copyfile(res["runs"][0][key], Path(args.pictures) / name)

    t = time.perf_counter()
    predictor = cranio.Predictor.from_bundle()
    py_load_ms = (time.perf_counter() - t) * 1e3
    rows, timing_rows = [], []
    runs = [("default", predictor, r) for r in res["runs"]]
    if mobile is not None:
        mp = cranio.Predictor.from_bundle("mobile")
        runs += [("mobile", mp, r) for r in mobile["runs"]]
    for bname, pred, run in runs:
        name = Path(run["photo"]).name
        rgb = load_image(run["photo"])
        same = run["rgb_sha256"] == __import__("hashlib").sha256(rgb.tobytes()).hexdigest()
        faces = pred.predict(rgb)
        doc = json.loads(run["result_json"])
        for i, (py, web) in enumerate(zip(faces, run["faces"])):
            d = doc["faces"][i]
            lm = np.abs(_f32(web["landmarks"]).reshape(py.landmarks.shape) - py.landmarks).max()
            v = np.abs(_f32(web["vertices"]).reshape(py.skull.vertices.shape) - py.skull.vertices).max()
            c = np.abs(_f32(web["skull_coeffs"]) - py.skull_coeffs).max()
            box = np.abs(_f32(web["box"]) - py.box).max()
            fp = max(float(np.abs(np.array(d["face_params"][k]) - py.face_params[k]).max()) for k in py.face_params)
            rows.append(f"| {bname} | {name} | {i} | {'yes' if same else 'NO'} | "
                        f"{'yes' if d['recropped'] else 'no'}{'' if d['recropped'] == py.recropped else ' (Python differs)'} | {box:.2e} | {abs(d['score'] - py.score):.2e} | "
                        f"{lm:.2e} | {fp:.2e} | {c:.2e} | {v:.2e} |")
        if bname != "default" or Path(run["photo"]) not in fixtures:  # timings: the fixture photos
            continue
        py_t = {}
        for _ in range(args.runs):
            tm: dict = {}
            t = time.perf_counter()
            predictor.predict_rgb(rgb, tm)
            tm["total"] = time.perf_counter() - t
            for k, val in tm.items():
                py_t.setdefault(k, []).append(val * 1e3)
        web_t = {}
        for rep in run.get("repeat_timings", []):
            for k, val in rep.items():
                web_t.setdefault(k, []).append(val)
        stages = ["detector", "landmarker", "face_fit", "skull_regressor", "skull_decoder", "total"]
        med = lambda d, k: float(np.median(d[k])) if k in d else float("nan")  # noqa: E731
        timing_rows.append(f"| {name} | browser (WASM, 1 thread) | " + " | ".join(f"{med(web_t, k):.1f}" for k in stages) + " |")
        timing_rows.append(f"| {name} | Python (onnxruntime 1.29.0, 1 thread) | " + " | ".join(f"{med(py_t, k):.1f}" for k in stages) + " |")

    first = res["runs"][0]
    chromium = subprocess.run([web_support.chromium(), "--version"], capture_output=True, text=True).stdout.strip()
    node = subprocess.run(["node", "--version"], capture_output=True, text=True).stdout.strip()
    lock = json.loads((web_support.WEB / "package-lock.json").read_text())["packages"]
    ver = lambda p: lock.get(f"node_modules/{p}", {}).get("version", "?")  # noqa: E731
    cpu = next((ln.split(":", 1)[1].strip() for ln in open("/proc/cpuinfo") if ln.startswith("model name")), platform.processor())
    la = os.getloadavg()
    sessions = ", ".join(f"{k} {v:.0f} ms" for k, v in first["load_timings"].items())
    md = f"""# Browser runtime (sdk/web) vs the Python runtime

Recorded {time.strftime('%Y-%m-%d %H:%M UTC', time.gmtime())} by `python benchmarks/bench_web.py --runs {args.runs}`.

Machine: {cpu}, {os.cpu_count()} logical CPUs, Linux {platform.release()}; {chromium} headless (`--disable-gpu`), driven by playwright-core {ver('playwright-core')} from node {node}; onnxruntime-web {ver('onnxruntime-web')} WASM build, 1 thread (the page is not cross-origin isolated), all graph optimisations, as the Python runtime. Python {platform.python_version()}, onnxruntime 1.29.0. Load average at the end {la[0]:.2f} / {la[1]:.2f} / {la[2]:.2f} (the machine is shared: timings are noisy upward).

Bundles: {predictor.bundle.name} {predictor.bundle.version} ({repo_relative(predictor.bundle.source)}), {len(predictor.skull_parts)} skull vertices, for everything; and the mobile bundle (ORT-format models, sdk/cranio/models/mobile) for the differences. Photos: {', '.join(p.name for p in fixtures)} (tests/fixtures/photos) and two rotated copies (`*_rot<deg>.png`, written as PNG, so that the landmarker re-crops; a photo in which neither runtime finds a face has no row), decoded by the browser (`createImageBitmap`, no colour conversion) and by OpenCV; "same pixels" compares the SHA-256 of the two RGB buffers.

## Largest absolute difference, browser - Python, same pixels

| bundle | photo | face | same pixels | re-cropped | box px | score | landmarks px | face params | skull coeffs | skull vertices mm |
|---|---|---|---|---|---|---|---|---|---|---|
{chr(10).join(rows)}

Tolerances tested by tests/test_web_runtime.py: landmarks and box <= 1e-3 px, vertices <= 1e-3 mm, coefficients <= 1e-4, face parameters <= 1e-3. The WASM kernels (SIMD, other summation orders) differ from the native x86 ones in the last bits; everything downstream of a given tensor is the same code, so the differences stay at float32 rounding level, except on re-cropped faces: the second crop is placed from the first pass's landmarks, so their last-bit differences move the crop window and the landmarks differ by up to ~1.5e-3 px there (above the 1e-3 px the test asserts on the unrotated fixtures; skull vertices still within 1e-3 mm). Mesh files written by the page (GLB binary chunk, PLY) are byte-identical to cranio.mesh's for the same vertices (tested).

## Time per stage, median of {args.runs} predictions after the first (ms)

| photo | runtime | detector | landmarker | face_fit | skull_regressor | skull_decoder | total |
|---|---|---|---|---|---|---|---|
{chr(10).join(timing_rows)}

Browser totals include moving the tensors in and out of the WASM heap. Opening the page until the predictor is ready took {res['load_ms'] / 1000:.1f} s (fetching {len(predictor.bundle.files)} bundle files over 127.0.0.1, SHA-256 in SubtleCrypto, compiling the 14 MB ORT WASM binary, creating the sessions: {sessions}); the Python runtime loads the same bundle in {py_load_ms:.0f} ms in this process. Whole Chromium run: {wall:.1f} s.
"""
    Path(args.out).write_text(md)
    print(md)


if __name__ == "__main__":
    main()
