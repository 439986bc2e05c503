"""The landmarker one face per graph run vs all faces in one batch (issue #13, each extra face): what the
runtimes do (stages/landmarker.py, landmarker.cc, sdk/web) against the batched run they replaced.

    python benchmarks/bench_landmarker_batch.py [--rounds 7] [--runs 20]

On bench_vs_mediapipe.py's 512x512 tile images (the astronaut's face 4 times, and once beside grey): the
landmarker session alone on the 4 ROIs (one run of [4, 2, 3] vs four of [1, 2, 3]) and the whole
`Predictor.predict_rgb` (max_faces 4, no fallback) with each, interleaved, CPU time (process_time) per call,
min and median over rounds; the extra face = (4 faces - 1 face) / 3. Then every output of the two ways on
the tiles, the fixture photos and py-feat's photos (each image's detections, and the same ROIs scaled by 1.01
and shifted by 3 px, so batches of 3 and more): which outputs differ, and by how much.
"""
from __future__ import annotations

import argparse
import glob
import os
import statistics
import sys
import time
from pathlib import Path

import numpy as np

sys.path[:0] = [str(Path(__file__).resolve().parent)]
from bench_vs_mediapipe import bench_images  # noqa: E402
from recorded import REPO  # noqa: E402

from cranio import Predictor  # noqa: E402
from cranio.image import load_image, prepare  # noqa: E402
from cranio.stages.landmarker import LandmarkResult, Landmarker  # noqa: E402


def batched_run(self: Landmarker, image: np.ndarray, rois: np.ndarray) -> LandmarkResult:
    """Landmarker.run as it was before: every ROI in one graph run."""
    out = self._run({"image": image, "rois": np.ascontiguousarray(rois, np.float32)})
    return LandmarkResult(out["landmarks"], out["presence"].reshape(-1), out["landmark_rois"].reshape(-1, 2, 3),
                          out["roll_offset"].reshape(-1), out["in_image"].reshape(-1))


def cpu_ms(fn, runs: int) -> float:
    for _ in range(3):
        fn()
    t = time.process_time()
    for _ in range(runs):
        fn()
    return (time.process_time() - t) / runs * 1e3


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--rounds", type=int, default=7)
    ap.add_argument("--runs", type=int, default=20)
    a = ap.parse_args()
    ims = bench_images()
    four, one = ims["tiles512_4faces"], ims["tiles512_1face"]
    pred = Predictor.from_bundle(max_faces=4, fallback=False)
    lm = pred.landmarker
    rois = np.ascontiguousarray(pred.detect(four).rois, np.float32)
    sess = lm.session
    per_run = Landmarker.run
    rows = {
        "session, 4 ROIs in one run": lambda: sess.run(None, {"image": four, "rois": rois}),
        "session, 4 runs of one ROI": lambda: [sess.run(None, {"image": four, "rois": rois[i:i + 1]})
                                               for i in range(len(rois))],
    }
    for name, run in (("batched", batched_run), ("one per run", per_run)):
        for label, im in (("4 faces", four), ("1 face", one)):
            rows[f"predict_rgb, {label}, {name}"] = (lambda im=im, run=run: (setattr(Landmarker, "run", run),
                                                                              pred.predict_rgb(im)))
    times = {k: [] for k in rows}
    for _ in range(a.rounds):
        for k, fn in rows.items():
            times[k].append(cpu_ms(fn, a.runs))
    Landmarker.run = per_run
    print(f"load average {os.getloadavg()[0]:.2f}, {len(rois)} ROIs, {a.rounds} rounds x {a.runs} calls, CPU ms min / median")
    for k, v in times.items():
        print(f"  {k:<40} {min(v):7.2f} / {statistics.median(v):7.2f}")
    for name in ("batched", "one per run"):
        f4, f1 = times[f"predict_rgb, 4 faces, {name}"], times[f"predict_rgb, 1 face, {name}"]
        print(f"  each extra face, {name:<24} {(min(f4) - min(f1)) / 3:7.2f} / {(statistics.median(f4) - statistics.median(f1)) / 3:7.2f}")

    photos = [four, one] + [load_image(p) for p in sorted(glob.glob(str(REPO / "tests/fixtures/photos/*.png")))]
    import importlib.util
    spec = importlib.util.find_spec("feat")
    if spec is not None and spec.submodule_search_locations:
        photos += [load_image(p) for p in sorted(glob.glob(str(Path(list(spec.submodule_search_locations)[0])
                                                                 / "tests" / "data" / "*.jpg")))]
    allp = Predictor.from_bundle(max_faces=0)
    names = [o.name for o in allp.landmarker.session.get_outputs()]
    compared, diff = 0, {}
    for img in photos:
        g, _ = prepare(img)
        r = allp.detect(g).rois
        if len(r) == 0:
            continue
        r = np.ascontiguousarray(np.concatenate([r, r * np.float32(1.01), r + np.float32(3)]), np.float32)
        s = allp.landmarker.session
        batch = s.run(None, {"image": g, "rois": r})
        singles = [s.run(None, {"image": g, "rois": r[i:i + 1]}) for i in range(len(r))]
        for j, name in enumerate(names):
            compared += 1
            d = float(np.nanmax(np.abs(batch[j] - np.concatenate([x[j] for x in singles]))))
            if d > 0 or not np.array_equal(np.isnan(batch[j]), np.isnan(np.concatenate([x[j] for x in singles]))):
                diff.setdefault(name, []).append(d)
    print(f"outputs compared (output x image): {compared} on {len(photos)} images; bitwise different: "
          + (", ".join(f"{k} {len(v)}x, max {max(v):.3g}" for k, v in diff.items()) or "none"))
    return 0


if __name__ == "__main__":
    sys.exit(main())
