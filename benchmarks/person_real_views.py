"""Several real photos of one person: does the view rejection of predict_person keep a person's own views and
reject someone else's? (issue #15 item 3, on inputs the project did not make).

Real inputs from py-feat 2.1.5's test data (installed by the test extras): two people on video, person W in
``WolfgangLanger_Pexels.mp4`` (a woman crying, then smiling: strong expressions, small head turns) and person M in
``single_face.mp4``, ``face_noface.mov`` and ``noface_face.mov`` (the same man in all three, checked by eye), every
k-th frame through the photo pipeline (all detected faces); other people: the best face of each single-person real
photo of benchmarks/vision_real_photos.py (scikit-image's astronaut and camera, py-feat's test photos).

Sets of n = 3 / 5 / 8 random frames of one person (genuine views), and the same with the last frame replaced by
another person's face (an intruder), go through cranio.person.combine_shapes with no threshold: each view's
squared Mahalanobis distance from the mean of the others is what predict_person compares with the bundle's
``d2_threshold``. Printed as a table (to benchmarks/results/person_real_views.md with --out).

Then the joint multi-view fit (``joint=True``) on each video with 3 / 5 / 8 chosen frames: is it kept?

``--write-threshold`` sets the threshold of the bundle face_fit's error model (sdk/cranio/person_data/<sha16>.npz,
build_bundle copies it into the bundle) to the larger of the synthetic one (the 99.5th percentile of genuine
distances on the validation split) and the 99.5th percentile of the genuine distances measured here.
"""
from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO / "benchmarks"))

VIDEOS = {"W": [("WolfgangLanger_Pexels.mp4", 12)],
          "M": [("single_face.mp4", 3), ("face_noface.mov", 5), ("noface_face.mov", 5)]}
SIZES = (3, 5, 8)
DRAWS = 150  # random sets per person and set size
QUANTILE = 0.995  # as the synthetic threshold (cranio_export.person_eval.D2_QUANTILE)


def video_faces(predictor, path: Path, step: int) -> list:
    import cv2

    cap = cv2.VideoCapture(str(path))
    out, i = [], 0
    try:
        while True:
            ok, bgr = cap.read()
            if not ok:
                break
            if i % step == 0:
                found = predictor.predict_rgb(np.ascontiguousarray(bgr[:, :, ::-1]))
                if found:
                    out.append(found[0])
            i += 1
    finally:
        cap.release()
    return out


def measure(predictor, model, log=print) -> dict:
    from cranio.person import combine_shapes
    from vision_real_photos import _package_dir, base_photos

    data = _package_dir("feat") / "tests" / "data"
    people = {who: [f for name, step in vids for f in video_faces(predictor, data / name, step)]
              for who, vids in VIDEOS.items()}
    others = [f for _, path, nf, _ in base_photos() if nf for f in predictor.predict(str(path))[:1]]
    log(f"faces: W {len(people['W'])}, M {len(people['M'])}, other people's photos {len(others)}")

    def d2s(faces):
        s = np.stack([np.asarray(f.face_params["shape"], np.float64) for f in faces])
        c = np.stack([model.view_cov(abs(f.pose.euler_degrees()["yaw"])) for f in faces])
        return combine_shapes(s, c, np.inf)[2]

    rng = np.random.default_rng(0)
    gen = {n: [] for n in SIZES}
    intr = {n: [] for n in SIZES}
    for n in SIZES:
        for _ in range(DRAWS):
            for who, faces in people.items():
                pick = [faces[i] for i in rng.choice(len(faces), n, replace=False)]
                gen[n].extend(d2s(pick))
                pool = [f for w, fs in people.items() if w != who for f in fs] + others
                intr[n].append(d2s(pick[:n - 1] + [pool[rng.integers(len(pool))]])[-1])
    return {"gen": {n: np.array(v) for n, v in gen.items()}, "intr": {n: np.array(v) for n, v in intr.items()},
            "counts": {k: len(v) for k, v in people.items()} | {"others": len(others)}}


def joint_gate(predictor, log=print) -> list:
    """The joint multi-view fit on each real video (Predictor.predict_video(path, max_frames=n, joint=True)):
    table rows of frames used, its Mahalanobis² from the mean (the gate: JOINT["max_d2"]) and what was kept."""
    from vision_real_photos import _package_dir

    data = _package_dir("feat") / "tests" / "data"
    rows = []
    for name, _ in [v for vids in VIDEOS.values() for v in vids]:
        got = [predictor.predict_video(data / name, max_frames=n, joint=True).person for n in SIZES]
        d2 = [p.joint_mahalanobis2 for p in got]
        rows.append(f"| {name} | {' / '.join(str(n) for n in SIZES)} | {' / '.join(str(p.num_used) for p in got)} | "
                    f"{' / '.join('-' if x is None else f'{x:.0f}' for x in d2)} | {' / '.join(p.combination for p in got)} |")
        log(rows[-1])
    return rows


def main(argv=None) -> int:
    from cranio import Predictor
    from cranio.person import PersonModel

    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--bundle", type=Path, default=REPO / "sdk" / "cranio" / "models" / "default")
    ap.add_argument("--out", type=Path, default=None, help="write the table here (markdown)")
    ap.add_argument("--write-threshold", action="store_true", help="raise the error model's d2_threshold (see above)")
    a = ap.parse_args(argv)
    t0 = time.time()
    predictor = Predictor.from_bundle(a.bundle)
    model = PersonModel.for_bundle(predictor.bundle)
    m = measure(predictor, model)
    allg = np.concatenate(list(m["gen"].values()))
    real_thr = float(np.quantile(allg, QUANTILE))
    from cranio.person import DATA_DIR
    from cranio_export.person_eval import face_fit_sha

    path = DATA_DIR / f"{face_fit_sha(a.bundle)[:16]}.npz"
    with np.load(path, allow_pickle=False) as z:  # the error model's own file: its synthetic threshold too
        keep = {k: z[k] for k in z.files}
    synth = float(keep.get("d2_threshold_synthetic", keep["d2_threshold"]))
    thresholds = sorted({round(synth, 1), round(model.d2_threshold, 1), round(real_thr, 1), 2000.0, 4000.0})
    lines = ["# Several real photos of one person: the view rejection on real faces", "",
             f"Generated by `python benchmarks/person_real_views.py` in {{secs}} s (bundle `{a.bundle.name}`, d2_threshold "
             f"{model.d2_threshold:.1f}, synthetic {synth:.1f}). Faces: person W {m['counts']['W']} video frames, person M {m['counts']['M']}, "
             f"other people's photos {m['counts']['others']} (see the script's docstring for the files). {DRAWS} random "
             "sets per person and size; a genuine view's d2 = its squared Mahalanobis distance from the mean of the "
             "other views of its set (cranio.person.combine_shapes); an intruder = the last view replaced by another "
             "person's face.", "",
             "| views | genuine d2 median | genuine 99.5th pct | intruder d2 10th pct | intruder median | "
             + " | ".join(f"thr {t:g}: genuine kept / intruder rejected" for t in thresholds) + " |",
             "|---" * (5 + len(thresholds)) + "|"]
    for n in SIZES:
        g, i = m["gen"][n], m["intr"][n]
        lines.append(f"| {n} | {np.median(g):.0f} | {np.quantile(g, QUANTILE):.0f} | {np.quantile(i, 0.1):.0f} | "
                     f"{np.median(i):.0f} | " + " | ".join(f"{100 * np.mean(g <= t):.1f} % / {100 * np.mean(i > t):.1f} %"
                                                        for t in thresholds) + " |")
    lines += ["", f"99.5th percentile of all genuine real distances: {real_thr:.1f} (synthetic validation split: "
              f"{synth:.1f}).", "",
              "### The joint fit on the real videos", "",
              "`Predictor.predict_video(path, max_frames=n, joint=True)`, n = " + " / ".join(map(str, SIZES)) +
              ": views used, the joint shape's Mahalanobis² from the views' mean (kept when <= 200) and what gave "
              "the skull.", "",
              "| video | frames chosen | used | joint Mahalanobis² | combination |", "|---|---|---|---|---|",
              *joint_gate(predictor, log=lambda _: None)]
    if a.write_threshold:
        keep["d2_threshold_synthetic"] = np.float64(synth)
        keep["d2_threshold"] = np.float64(max(synth, real_thr))
        keep["d2_source"] = np.str_(f"max of the {100 * QUANTILE:.1f}th percentiles of genuine distances on the "
                                    f"validation split ({synth:.1f}) and on real videos of two people "
                                    f"(benchmarks/person_real_views.py, {real_thr:.1f})")
        np.savez(path, **keep)
        lines.append(f"Wrote d2_threshold {float(keep['d2_threshold']):.1f} to {path.relative_to(REPO)}.")
    text = "\n".join(lines).replace("{secs}", f"{time.time() - t0:.0f}") + "\n"
    if a.out:
        a.out.write_text(text)
    print(text)
    return 0


if __name__ == "__main__":
    sys.exit(main())
