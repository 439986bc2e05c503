"""Evaluate the exported face detector + landmarker on real photos.

    python benchmarks/vision_eval.py [--onnx-dir build/vision] [--out benchmarks/results/vision_eval.md]

Photos: only openly licensed ones that ship in registry packages: scikit-image's astronaut
(public domain, NASA) and cameraman (CC0), backgrounds coffee (CC0) and rocket (public domain,
NASA). The multi-face image is *composed* from astronaut face crops pasted at several sizes on a
real background (no openly licensed group photo ships in the installed packages); this is said
in the results.

Measures
1. agreement of the ONNX pipeline with the original MediaPipe pipeline run through LiteRT
   (same crops), as NME = mean landmark distance / inter-ocular distance (outer eye corners
   33-263) and max px;
2. stability under horizontal flip (mesh left/right index map), small rotations, scaling and
   JPEG re-encoding, measured against the unperturbed prediction mapped into the same frame;
3. landmark jitter (noise model for the face fit): per-landmark spread over sub-pixel shifts,
   mild JPEG, +-5 % scale and +-3 degree rotation;
4. detection recall vs face size on the composed multi-face image, both detectors;
5. latency of each graph (onnxruntime, 1 thread).
"""
from __future__ import annotations

import argparse
import json
import sys
import tempfile
import time
from pathlib import Path

import cv2
import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path[:0] = [str(ROOT / "export"), str(ROOT / "sdk")]

from cranio_export.nets import litert_reference as ref  # noqa: E402
from cranio_export.nets.onnx_pipeline import OnnxFacePipeline  # noqa: E402

try:
    from cranio_export.anatomy.canonical_face import flip_map
except ImportError:  # pragma: no cover - the anatomy module is another engineer's; local fallback
    flip_map = None

EYE_R, EYE_L = 33, 263  # outer eye corners (subject's right, left)


def photos() -> dict[str, np.ndarray]:
    from skimage import data
    cam = data.camera()
    return {"astronaut": data.astronaut(), "camera": np.repeat(cam[:, :, None], 3, 2)}


def iod(lm: np.ndarray) -> float:
    return float(np.linalg.norm(lm[EYE_R, :2] - lm[EYE_L, :2]))


def nme(a: np.ndarray, b: np.ndarray, norm: float) -> float:
    return float(np.linalg.norm(a[:, :2] - b[:, :2], axis=1).mean() / norm)


def local_flip_map() -> np.ndarray:
    if flip_map is not None:
        return flip_map()
    import importlib.util

    import torch
    d = Path(list(importlib.util.find_spec("feat").submodule_search_locations)[0]) / "resources"
    v = torch.load(d / "canonical_face_model.pt", weights_only=True).numpy()
    m = v * np.array([-1, 1, 1])
    return np.argmin(np.linalg.norm(m[:, None] - v[None], axis=-1), axis=1)


# ------------------------------------------------------------------ image transforms
# Each returns (image, A) with A the 2x3 map original corner-px -> new corner-px.

def rotate(img, centre, deg):
    m = cv2.getRotationMatrix2D((float(centre[0]) - 0.5, float(centre[1]) - 0.5), deg, 1.0)
    out = cv2.warpAffine(img, m, (img.shape[1], img.shape[0]), flags=cv2.INTER_LINEAR,
                         borderMode=cv2.BORDER_REFLECT)
    a = m.copy()
    a[:, 2] += 0.5 - m[:, :2].sum(1) * 0.5
    return out, a


def scale(img, s):
    h, w = img.shape[:2]
    nw, nh = int(round(w * s)), int(round(h * s))
    out = cv2.resize(img, (nw, nh), interpolation=cv2.INTER_AREA if s < 1 else cv2.INTER_LINEAR)
    return out, np.array([[nw / w, 0, 0], [0, nh / h, 0]])


def shift(img, dx, dy):
    m = np.array([[1, 0, dx], [0, 1, dy]], np.float64)
    out = cv2.warpAffine(img, m, (img.shape[1], img.shape[0]), flags=cv2.INTER_LINEAR,
                         borderMode=cv2.BORDER_REFLECT)
    return out, m


def jpeg(img, q):
    ok, buf = cv2.imencode(".jpg", img[:, :, ::-1], [cv2.IMWRITE_JPEG_QUALITY, q])
    return cv2.imdecode(buf, cv2.IMREAD_COLOR)[:, :, ::-1].copy(), np.array([[1.0, 0, 0], [0, 1, 0]])


def map_back(lm: np.ndarray, a: np.ndarray) -> np.ndarray:
    """Landmarks in the transformed image -> original frame (z rescaled by the scale)."""
    lin = a[:, :2]
    inv = np.linalg.inv(lin)
    xy = (lm[:, :2] - a[:, 2]) @ inv.T
    return np.concatenate([xy, lm[:, 2:3] / np.sqrt(abs(np.linalg.det(lin)))], 1)


def first_face(pipe, img):
    o = pipe(img, 0.5)
    if len(o["scores"]) == 0:
        return None
    return o["landmarks"][0]


# ------------------------------------------------------------------ sections

def section_parity(pipes, refs, imgs) -> list[list]:
    rows = []
    for det, full in (("short range", False), ("full range", True)):
        for name, img in imgs.items():
            o = pipes[full](img, 0.5)
            r = refs[full](img, 0.5)
            n = min(len(r), len(o["scores"]))
            row = [det, name, f"{len(o['scores'])}/{len(r)}"]
            if n == 0:
                rows.append(row + ["-"] * 4)
                continue
            mx = max(np.abs(o["landmarks"][i] - r[i]["landmarks"]).max() for i in range(n))
            nm = max(nme(o["landmarks"][i], r[i]["landmarks"], iod(r[i]["landmarks"])) for i in range(n))
            bx = max(np.abs(o["boxes"][i] - r[i]["box"]).max() for i in range(n))
            pr = max(abs(o["presence"][i] - r[i]["presence"]) for i in range(n))
            rows.append(row + [f"{mx:.2e}", f"{nm:.2e}", f"{bx:.2e}", f"{pr:.1e}"])
    return rows


def section_stability(pipe, img, fmap) -> list[list]:
    base = first_face(pipe, img)
    norm = iod(base)
    centre = base[1, :2]
    cases = [("horizontal flip", None)]
    cases += [(f"rotate {d:+d} deg", lambda im, d=d: rotate(im, centre, d)) for d in (-45, -30, -20, -10, -5, 5, 10, 20, 30, 45)]
    cases += [(f"scale x{s}", lambda im, s=s: scale(im, s)) for s in (0.5, 0.75, 1.5, 2.0)]
    cases += [(f"JPEG q={q}", lambda im, q=q: jpeg(im, q)) for q in (95, 75, 50, 25)]
    cases += [(f"shift ({dx}, {dy}) px", lambda im, dx=dx, dy=dy: shift(im, dx, dy))
              for dx, dy in ((0.5, 0.0), (0.0, 0.5), (0.25, 0.75))]
    rows = []
    w = img.shape[1]
    for name, f in cases:
        if f is None:
            lm = first_face(pipe, np.ascontiguousarray(img[:, ::-1]))
            if lm is None:
                rows.append([name, "no face", "", "", ""])
                continue
            back = lm[fmap].copy()
            back[:, 0] = w - back[:, 0]
        else:
            im, a = f(img)
            lm = first_face(pipe, im)
            if lm is None:
                rows.append([name, "no face", "", "", ""])
                continue
            back = map_back(lm, a)
        d = np.linalg.norm(back[:, :2] - base[:, :2], axis=1)
        dz = np.abs(back[:, 2] - base[:, 2])
        rows.append([name, f"{100 * d.mean() / norm:.2f}", f"{d.mean():.2f}", f"{d.max():.2f}",
                     f"{dz.mean():.2f}"])
    return rows, norm


def section_jitter(pipe, img, seed=0):
    """Per-landmark spread over mild perturbations that should not change the answer."""
    g = np.random.default_rng(seed)
    base = first_face(pipe, img)
    centre = base[1, :2]
    outs = []
    perturb = [shift(img, *g.uniform(0, 1, 2)) for _ in range(8)]
    perturb += [jpeg(img, q) for q in (90, 80)]
    perturb += [scale(img, s) for s in (0.95, 1.05)]
    perturb += [rotate(img, centre, d) for d in (-3, 3)]
    for im, a in perturb:
        lm = first_face(pipe, im)
        if lm is not None:
            outs.append(map_back(lm, a))
    outs = np.stack(outs)  # [P, 468, 3]
    mean = outs.mean(0)
    sd_xy = np.sqrt(((outs[..., :2] - mean[None, :, :2]) ** 2).sum(-1).mean(0) / 2)  # per-coordinate
    sd_z = outs[..., 2].std(0)
    return dict(n=len(outs), iod=iod(base), sd_xy=sd_xy, sd_z=sd_z)


def compose_multiface(astro, bg_img, reference, size_hw, sizes, seed=1):
    """Astronaut face crops at several sizes on a real background; returns image and GT boxes
    (the original photo's detected face box, moved with each pasted crop)."""
    g = np.random.default_rng(seed)
    crop = astro[30:310, 90:370]  # 280x280 head + shoulders
    d = reference.detect(astro, 0.5)[0]
    gt_box = d.box * 512 - np.array([90, 30, 90, 30])  # in crop px
    H, W = size_hw
    canvas = cv2.resize(bg_img, (W, H), interpolation=cv2.INTER_LINEAR)
    placed, boxes = [], []
    for s in sizes:
        for _ in range(5000):
            x, y = int(g.integers(0, W - s)), int(g.integers(0, H - s))
            if all(x + s + 8 < px or px + ps + 8 < x or y + s + 8 < py or py + ps + 8 < y
                   for px, py, ps in placed):
                break
        else:
            raise RuntimeError("could not place face crops without overlap")
        flip = bool(g.integers(0, 2))
        c = crop[:, ::-1] if flip else crop
        canvas[y:y + s, x:x + s] = cv2.resize(c, (s, s), interpolation=cv2.INTER_AREA)
        b = gt_box.copy()
        if flip:
            b = np.array([280 - b[2], b[1], 280 - b[0], b[3]])
        boxes.append(b * s / 280 + np.array([x, y, x, y]))
        placed.append((x, y, s))
    return canvas, np.array(boxes), sizes


def box_iou(a, b):
    ix = max(0, min(a[2], b[2]) - max(a[0], b[0]))
    iy = max(0, min(a[3], b[3]) - max(a[1], b[1]))
    i = ix * iy
    return i / ((a[2] - a[0]) * (a[3] - a[1]) + (b[2] - b[0]) * (b[3] - b[1]) - i)


def section_recall(pipes, canvas, gt, sizes):
    rows, summary = [], {}
    found = {}
    for full in (False, True):
        d = pipes[full].detect(canvas, 0.5)
        hit = [any(box_iou(g, b) >= 0.5 for b in d["boxes"]) for g in gt]
        fp = sum(1 for b in d["boxes"] if all(box_iou(g, b) < 0.5 for g in gt))
        found[full] = hit
        summary[full] = (sum(hit), len(gt), fp)
    for s, g, h0, h1 in zip(sizes, gt, found[False], found[True]):
        rows.append([str(s), f"{g[2] - g[0]:.0f}", "yes" if h0 else "no", "yes" if h1 else "no"])
    return rows, summary


def latency(onnx_dir, img, reps=20):
    from cranio_export.nets.export_vision import ort_session
    res = []
    for f in ("detector.onnx", "detector_full.onnx"):
        s = ort_session(Path(onnx_dir) / f)
        feed = {"image": img, "score_threshold": np.array([0.5], np.float32)}
        s.run(None, feed)
        t = time.perf_counter()
        for _ in range(reps):
            out = s.run(None, feed)
        res.append([f, f"{img.shape[1]}x{img.shape[0]}", f"{1e3 * (time.perf_counter() - t) / reps:.1f}"])
    s = ort_session(Path(onnx_dir) / "landmarker.onnx")
    feed = {"image": img, "rois": out[3][:1]}
    s.run(None, feed)
    t = time.perf_counter()
    for _ in range(reps):
        s.run(None, feed)
    res.append(["landmarker.onnx (1 face)", f"{img.shape[1]}x{img.shape[0]}",
                f"{1e3 * (time.perf_counter() - t) / reps:.1f}"])
    return res


def table(header, rows) -> str:
    out = ["| " + " | ".join(header) + " |", "|" + "---|" * len(header)]
    out += ["| " + " | ".join(str(c) for c in r) + " |" for r in rows]
    return "\n".join(out)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--onnx-dir", help="folder with the three ONNX files (default: export to a temp dir)")
    ap.add_argument("--out", default=str(ROOT / "benchmarks" / "results" / "vision_eval.md"))
    ap.add_argument("--noise-json", default=str(ROOT / "benchmarks" / "results" / "vision_landmark_noise.json"))
    a = ap.parse_args(argv)
    import onnxruntime
    tmp = None
    onnx_dir = a.onnx_dir
    if onnx_dir is None:
        from cranio_export.nets.export_vision import export_all
        tmp = tempfile.TemporaryDirectory()
        export_all(tmp.name)
        onnx_dir = tmp.name
    from skimage import data
    ph = photos()
    astro = ph["astronaut"]
    pipes = {False: OnnxFacePipeline(onnx_dir, False), True: OnnxFacePipeline(onnx_dir, True)}
    refs = {False: ref.ReferencePipeline("detector"), True: ref.ReferencePipeline("detector_full")}
    fmap = local_flip_map()

    base = first_face(pipes[False], astro)
    rolled30, _ = rotate(astro, base[1, :2], 30)
    rolledm45, _ = rotate(astro, base[1, :2], -45)
    wide = np.zeros((400, 720, 3), np.uint8)
    wide[40:360, 360:680] = scale(astro, 0.625)[0]
    group_sizes = [240, 190, 150, 120, 96]
    group, group_gt, _ = compose_multiface(astro, data.coffee(), refs[True], (540, 960), group_sizes, seed=2)
    crowd_sizes = [24, 32, 40, 48, 64, 80, 96, 128, 160, 200, 256, 320]
    multi, gt, sizes = compose_multiface(astro, data.coffee(), refs[True], (960, 1280), crowd_sizes)
    cv2.imwrite(str(Path(a.out).with_name("vision_eval_group.jpg")), group[:, :, ::-1],
                [cv2.IMWRITE_JPEG_QUALITY, 80])
    imgs = {"astronaut 512x512": astro, "astronaut rolled +30": rolled30, "astronaut rolled -45": rolledm45,
            "astronaut letterboxed 720x400": wide, "cameraman (gray→RGB)": ph["camera"],
            "astronaut JPEG q=50": jpeg(astro, 50)[0], "composed group 960x540": group,
            "composed crowd 1280x960": multi}
    lines = ["# Vision evaluation: BlazeFace + Face Mesh ONNX graphs", "",
             f"onnxruntime {onnxruntime.__version__}, CPU, 1 thread, ORT_ENABLE_ALL. "
             "Generated by `python benchmarks/vision_eval.py`.", "",
             "Photos: scikit-image `astronaut` (public domain, NASA), `camera` (CC0), background "
             "`coffee` (CC0). The multi-face image is **composed** (astronaut head crops pasted at 12 "
             "sizes, some mirrored, on the coffee photo), because no openly licensed group photo ships "
             "in the installed packages. There are no human landmark annotations here, so accuracy "
             "is reported as agreement with the original MediaPipe pipeline and as self-consistency.",
             "", "NME = mean 2D landmark distance / inter-ocular distance (outer eye corners 33–263).", ""]

    print("== 1. ONNX pipeline vs MediaPipe pipeline in LiteRT (same crops)")
    rows = section_parity(pipes, refs, imgs)
    t = table(["detector", "image", "faces onnx/litert", "landmarks max |Δ| px", "NME", "boxes max |Δ| px",
               "presence |Δ|"], rows)
    print(t)
    lines += ["## 1. Agreement with the original pipeline (LiteRT)", "",
              "Both sides use the same crops (contract pixel convention, float bilinear); LiteRT runs "
              "the Google tflite files, the ONNX side the torch ports exported with in-graph pre/post-"
              "processing. Landmark columns: worst face in the image.", "", t, ""]

    print("== 2. stability (short range detector)")
    lines += ["## 2. Stability under image changes", "",
              "Landmarks of the changed image mapped back to the original frame (flip: mirrored and "
              "re-indexed with the canonical mesh's left/right map), compared with the unchanged "
              "prediction. Astronaut photo. Rotations are about the nose tip (reflected border); "
              "±30°/±45° check the ROI de-rotation. The ×1.5/×2 rows also check the pixel convention: "
              "a half-pixel slip between image and landmark frames would show as ≥ 0.25 px there.", ""]
    for full in (False, True):
        rows, norm = section_stability(pipes[full], astro, fmap)
        t = table(["change", "NME %", "mean px", "max px", "mean |Δz| px"], rows)
        print("full range" if full else "short range", f"IOD {norm:.1f} px")
        print(t)
        lines += [f"### {'full' if full else 'short'} range detector → landmarker (IOD {norm:.1f} px)", "", t, ""]

    print("== 3. jitter")
    qs = [50, 90, 99]
    rows, noise_per_photo = [], {}
    for pname in ("astronaut", "camera"):
        jit = section_jitter(pipes[False], ph[pname])
        sd, sz, n = jit["sd_xy"], jit["sd_z"], jit["iod"]
        flip_rows, _ = section_stability(pipes[False], ph[pname], fmap)
        rows.append([pname, f"{n:.1f}", "x, y", f"{sd.mean():.3f}", *[f"{np.percentile(sd, q):.3f}" for q in qs],
                     f"{100 * sd.mean() / n:.2f}", flip_rows[0][1]])
        rows.append([pname, f"{n:.1f}", "z", f"{sz.mean():.3f}", *[f"{np.percentile(sz, q):.3f}" for q in qs],
                     f"{100 * sz.mean() / n:.2f}", ""])
        noise_per_photo[pname] = dict(iod_px=n, num_perturbations=jit["n"], flip_nme_percent=float(flip_rows[0][1]),
                                      sigma_xy_over_iod=[round(float(v / n), 6) for v in sd],
                                      sigma_z_over_iod=[round(float(v / n), 6) for v in sz],
                                      mean_sigma_xy_over_iod=float(sd.mean() / n),
                                      mean_sigma_z_over_iod=float(sz.mean() / n))
    t = table(["photo", "IOD px", "coord", "mean σ px", "median", "p90", "p99", "mean σ % IOD",
               "flip NME %"], rows)
    print(t)
    jit_mean = np.mean([v["mean_sigma_xy_over_iod"] for v in noise_per_photo.values()]) * 100
    jit_z = np.mean([v["mean_sigma_z_over_iod"] for v in noise_per_photo.values()]) * 100
    flip_mean = np.mean([v["flip_nme_percent"] for v in noise_per_photo.values()])
    noise = {"description": "Per-landmark standard deviation of Face Mesh landmarks (per image coordinate) "
                            "over mild perturbations (8 random sub-pixel shifts, JPEG q=90/80, scale 0.95/"
                            "1.05, rotation +-3 deg) of each photo, mapped back to the original frame, as a "
                            "fraction of the inter-ocular distance (outer eye corners 33-263); "
                            "flip_nme_percent: NME between the prediction and the mirrored prediction of the "
                            "flipped photo. Short-range detector -> landmarker.",
             "photos": noise_per_photo,
             "mean_sigma_xy_over_iod": float(jit_mean / 100), "mean_sigma_z_over_iod": float(jit_z / 100),
             "flip_nme_percent": float(flip_mean)}
    Path(a.noise_json).write_text(json.dumps(noise, indent=1))
    lines += ["## 3. Landmark noise (for the face-fit noise model)", "",
              "Spread of each landmark over 14 mild perturbations (8 random sub-pixel shifts, JPEG q=90/80, "
              "scale ×0.95/×1.05, rotation ±3°), mapped back to the original frame; short-range detector. "
              "σ is per image coordinate. Flip NME: prediction vs mirrored prediction of the flipped photo.",
              "", t, "",
              f"- **Jitter**: mean σ ≈ **{jit_mean:.2f} % of IOD** per coordinate (z: {jit_z:.2f} % of IOD); "
              "in pixels it scales with the face size (σ px = that fraction × IOD px).",
              f"- **Systematic error**: the horizontal-flip disagreement averages {flip_mean:.2f} % IOD (NME); "
              "half of it is a rough lower bound on the left/right-asymmetric error of one prediction. "
              "No annotated photos are available here, so absolute accuracy against human annotation is "
              "not measured (MediaPipe's model card reports Google's own evaluation).",
              f"- Suggested noise for synthetic training of the face fit: isotropic Gaussian with σ ≈ "
              f"{jit_mean:.1f} % IOD per coordinate (jitter) plus a per-face smooth offset of about "
              f"{flip_mean / 2:.1f} % IOD (systematic); per-landmark σ in "
              "`benchmarks/results/vision_landmark_noise.json`.", ""]

    print("== 4. recall")
    lines += ["## 4. Detection recall on composed multi-face images (threshold 0.5, match IoU ≥ 0.5)", "",
              "GT box = the astronaut's detected face box moved with each pasted crop. The face box "
              "is about 0.37 × the pasted crop side.", ""]
    for title, img_, gt_, sz_ in (("group 960×540, 5 faces", group, group_gt, group_sizes),
                                  ("crowd 1280×960, 12 faces", multi, gt, sizes)):
        rows, summ = section_recall(pipes, img_, gt_, sz_)
        long_side = max(img_.shape[:2])
        rows = [r + [f"{100 * float(r[1]) / long_side:.1f}"] for r in rows]
        t = table(["pasted crop px", "GT face box px", "short range found", "full range found",
                   "face box % of long side"], rows)
        print(title)
        print(t)
        lines += [f"### {title}", "", t, "",
                  f"- short range: recall {summ[False][0]}/{summ[False][1]}, {summ[False][2]} false positives",
                  f"- full range: recall {summ[True][0]}/{summ[True][1]}, {summ[True][2]} false positives", ""]
    lines += ["The whole image is letterboxed into the detector input (128 px short range, 192 px full "
              "range), as MediaPipe does, so the smallest detectable face is a fraction of the image's "
              "long side, not a pixel size: here about 15 % (short range, from the tests) and about 7 % "
              "(full range). Smaller faces in large images would need tiling, which the graphs do not do.", ""]

    print("== 5. latency")
    rows = latency(onnx_dir, astro) + latency(onnx_dir, group)
    t = table(["graph", "image", "ms"], rows)
    print(t)
    lines += ["## 5. Latency (onnxruntime, 1 thread, shared 2-core CI machine; indicative only)", "", t, ""]
    Path(a.out).write_text("\n".join(lines))
    print(f"wrote {a.out} and {a.noise_json}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
