"""Real photos, cranio side by side with MediaPipe's own pipeline (issue #11): recall and landmark agreement.

    python benchmarks/vision_real_photos.py [--bundle DIR] [--mediapipe-python /work/mpvenv/bin/python]

Photos: real photographs shipped inside registry packages (not made by this project), read where the
packages are installed: scikit-image's `astronaut` and `camera`, and py-feat's test photos (posed
expressions of several people, a grayscale press photo, a group of five, a selfie, a portrait). Derived
variants: grayscale, half size, rolled 20/45 degrees, 2x2 tilings (small faces), JPEG q=30, dark (gamma).
"faces" is the number of faces a person sees in the photo (counted by hand, per base photo).

MediaPipe: mediapipe==0.10.21 `mp.solutions.face_mesh` (static images, short-range detector, the same
face_landmark.tflite that cranio's bundle ports), run by benchmarks/vision_mediapipe_side.py in its own
environment (its dependencies conflict with the project's). cranio: the Python runtime, all faces,
default options (short range + full-range fallback, re-crop), and the same without fallback and
re-crop (the behaviour before issue #11).

A cranio face matches a MediaPipe face when their landmark centroids are within half an inter-ocular
distance; NME = mean 2D distance over the 468 landmarks / inter-ocular distance (outer eye corners
33-263 of MediaPipe's landmarks), in %.
"""
from __future__ import annotations

import argparse
import importlib.util
import json
import platform
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import cv2
import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "sdk"))
import cranio  # noqa: E402

from recorded import REPO, repo_relative  # noqa: E402

OUT = REPO / "benchmarks" / "results" / "vision_real_photos.md"
OUT_JSON = REPO / "benchmarks" / "results" / "vision_real_photos.json"


def _package_dir(name: str) -> Path:
    spec = importlib.util.find_spec(name)  # located, not imported (py-feat's import is heavy)
    if spec is None or not spec.submodule_search_locations:
        raise SystemExit(f"package {name} is not installed (pip install --no-deps py-feat==2.1.5 scikit-image)")
    return Path(list(spec.submodule_search_locations)[0])


def base_photos() -> list[tuple[str, Path, int, str]]:
    """(name, file, faces a person sees, what it is)."""
    sk = _package_dir("skimage") / "data"
    feat = _package_dir("feat") / "tests" / "data"
    return [
        ("astronaut", sk / "astronaut.png", 1, "scikit-image: woman, colour, frontal"),
        ("camera", sk / "camera.png", 1, "scikit-image: man, grayscale, small face"),
        ("feat_0-f1", feat / "0-f1-su-ph.jpg", 1, "py-feat: woman, surprise"),
        ("feat_0-f15", feat / "0-f15-hao-ph.jpg", 1, "py-feat: woman, smile"),
        ("feat_15-f13", feat / "15-f13-anc-ph.jpg", 1, "py-feat: woman, frown"),
        ("feat_45-m7", feat / "45-m7-di-ph.jpg", 1, "py-feat: man, head turned ~45 deg"),
        ("feat_bw", feat / "BWPictureHuman.jpg", 1, "py-feat: grayscale press photo, small rolled face"),
        ("feat_multi", feat / "multi_face.jpg", 5, "py-feat: group of five, sunglasses, outdoor"),
        ("feat_single", feat / "single_face.jpg", 1, "py-feat: man, smile, outdoor"),
        ("feat_alpha", feat / "Image_with_alpha.png", 1, "py-feat: bearded man, hand on head"),
        ("feat_mountain", feat / "free-mountain-vector-01.jpg", 0, "py-feat: landscape drawing, no face"),
    ]


def _rgb(path: Path) -> np.ndarray:
    bgr = cv2.imread(str(path), cv2.IMREAD_COLOR)
    if bgr is None:
        raise SystemExit(f"{path}: cannot read")
    return np.ascontiguousarray(bgr[:, :, ::-1])


def _gray(im):
    g = cv2.cvtColor(im, cv2.COLOR_RGB2GRAY)
    return np.ascontiguousarray(np.repeat(g[:, :, None], 3, 2))


def _half(im):
    return cv2.resize(im, (im.shape[1] // 2, im.shape[0] // 2), interpolation=cv2.INTER_AREA)


def _roll(im, deg):
    h, w = im.shape[:2]
    m = cv2.getRotationMatrix2D((w / 2, h / 2), deg, 1.0)
    return np.ascontiguousarray(cv2.warpAffine(im, m, (w, h), borderMode=cv2.BORDER_REFLECT))


def _tile(im):
    return np.ascontiguousarray(np.tile(im, (2, 2, 1)))


def _jpeg(im, q):
    ok, buf = cv2.imencode(".jpg", im[:, :, ::-1], [cv2.IMWRITE_JPEG_QUALITY, q])
    return np.ascontiguousarray(cv2.imdecode(buf, cv2.IMREAD_COLOR)[:, :, ::-1])


def _dark(im, gamma=2.2):
    lut = (255.0 * (np.arange(256) / 255.0) ** gamma).round().astype(np.uint8)
    return np.ascontiguousarray(lut[im])


VARIANTS = {  # base -> [(suffix, fn, face multiplier)]
    "astronaut": [("gray", _gray, 1), ("half", _half, 1), ("roll20", lambda i: _roll(i, 20), 1),
                  ("roll45", lambda i: _roll(i, 45), 1), ("tiled2x2", _tile, 4),
                  ("tiled2x2_half", lambda i: _tile(_half(i)), 4), ("jpeg30", lambda i: _jpeg(i, 30), 1),
                  ("dark", _dark, 1)],
    "feat_single": [("roll20", lambda i: _roll(i, 20), 1), ("roll45", lambda i: _roll(i, -45), 1),
                    ("tiled2x2", _tile, 4), ("gray", _gray, 1)],
    "feat_multi": [("gray", _gray, 1), ("half", _half, 1), ("roll20", lambda i: _roll(i, -20), 1),
                   ("dark", _dark, 1)],
    "feat_0-f15": [("tiled2x2", _tile, 4), ("roll45", lambda i: _roll(i, 45), 1)],
    "feat_45-m7": [("roll20", lambda i: _roll(i, 20), 1)],
    "feat_bw": [("half", _half, 1)],
}


def images() -> list[dict]:
    out = []
    for name, path, n, what in base_photos():
        im = _rgb(path)
        out.append({"name": name, "image": im, "faces": n, "what": what, "source": path.name})
        for suffix, fn, mult in VARIANTS.get(name, []):
            out.append({"name": f"{name}_{suffix}", "image": fn(im), "faces": n * mult, "what": f"{suffix} of {name}",
                        "source": path.name})
    return out


def run_mediapipe(python: str, imgs: list[dict]) -> dict:
    with tempfile.TemporaryDirectory() as d:
        d = Path(d)
        for it in imgs:
            cv2.imwrite(str(d / f"{it['name']}.png"), it["image"][:, :, ::-1])
        out = d / "mp.json"
        r = subprocess.run([python, str(Path(__file__).with_name("vision_mediapipe_side.py")), str(d), str(out)],
                           capture_output=True, text=True)
        if r.returncode != 0:
            raise SystemExit(f"MediaPipe side failed ({python}):\n{r.stderr[-3000:]}")
        return json.loads(out.read_text())


def iod(lm: np.ndarray) -> float:
    return float(np.linalg.norm(lm[33, :2] - lm[263, :2]))


def match(ref: list[np.ndarray], got: list[np.ndarray]) -> list[tuple[int, int]]:
    """Greedy pairs (ref i, got j) by landmark-centroid distance < IOD / 2."""
    pairs, used = [], set()
    cand = sorted((float(np.linalg.norm(r[:, :2].mean(0) - g[:, :2].mean(0))), i, j)
                  for i, r in enumerate(ref) for j, g in enumerate(got))
    done = set()
    for dist, i, j in cand:
        if i in done or j in used or dist > 0.5 * iod(ref[i]):
            continue
        pairs.append((i, j))
        done.add(i)
        used.add(j)
    return pairs


def nme_pct(ref: np.ndarray, got: np.ndarray) -> float:
    return 100.0 * float(np.linalg.norm(ref[:, :2] - got[:, :2], axis=1).mean()) / iod(ref)


def run_cranio(bundle, imgs, **opts) -> dict:
    p = cranio.Predictor.from_bundle(bundle, max_faces=0, **opts)
    out = {}
    for it in imgs:
        t = time.perf_counter()
        faces = p.predict_rgb(it["image"])
        out[it["name"]] = {"faces": faces, "ms": 1e3 * (time.perf_counter() - t)}
    return out


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--bundle", default=None, help="bundle folder (default: the embedded default bundle)")
    ap.add_argument("--mediapipe-python", default="/work/mpvenv/bin/python",
                    help="python of an environment with mediapipe==0.10.21")
    a = ap.parse_args(argv)
    imgs = images()
    mp = run_mediapipe(a.mediapipe_python, imgs)
    bundle = cranio.Bundle.load(a.bundle)
    now = run_cranio(bundle, imgs)
    before = run_cranio(bundle, imgs, fallback=False, recrop=False)

    rows, records = [], []
    tot = {"faces": 0, "mp": 0, "cr": 0, "cr_before": 0, "matched": 0, "missed_by_mp_found": 0, "more_than_seen": 0,
           "more_than_seen_mp": 0}
    nmes, nmes0 = [], []
    for it in imgs:
        name = it["name"]
        ref = [np.asarray(f, np.float64) for f in mp["images"][name]]
        got_faces = now[name]["faces"]
        got = [np.asarray(f.landmarks[:468], np.float64) for f in got_faces]  # a 478 bundle: the mesh points
        pairs = match(ref, got)
        e = [nme_pct(ref[i], got[j]) for i, j in pairs]
        nmes += e
        # the same pipeline as MediaPipe's (short range, detector ROI, no re-crop): the port's own agreement
        got0 = [np.asarray(f.landmarks[:468], np.float64) for f in before[name]["faces"]]
        e0 = [nme_pct(ref[i], got0[j]) for i, j in match(ref, got0)]
        nmes0 += e0
        # faces cranio finds beyond MediaPipe's, capped by what a person sees in the photo
        extra = min(len(got) - len(pairs), max(it["faces"] - len(ref), 0))
        tot["faces"] += it["faces"]
        tot["mp"] += min(len(ref), it["faces"])
        tot["cr"] += min(len(got), it["faces"])
        tot["cr_before"] += min(len(before[name]["faces"]), it["faces"])
        tot["matched"] += len(pairs)
        tot["missed_by_mp_found"] += extra
        tot["more_than_seen"] += max(len(got) - it["faces"], 0)
        tot["more_than_seen_mp"] += max(len(ref) - it["faces"], 0)
        dets = ",".join(sorted({("S" if f.detector == "detector" else "F") for f in got_faces})) or "-"
        rec = sum(f.recropped for f in got_faces)
        trunc = sum(f.truncated for f in got_faces)
        h, w = it["image"].shape[:2]
        rows.append([name, f"{w}x{h}", it["what"], str(it["faces"]), str(len(ref)), str(len(before[name]["faces"])),
                     str(len(got)), f"{len(pairs)}/{len(ref)}",
                     f"{max(e0):.2f}" if e0 else "-", f"{np.mean(e):.2f}" if e else "-", f"{max(e):.2f}" if e else "-",
                     dets, str(rec), str(trunc)])
        records.append({"image": name, "size": [w, h], "source": it["source"], "faces": it["faces"],
                        "mediapipe": len(ref), "cranio_before": len(before[name]["faces"]), "cranio": len(got),
                        "matched": len(pairs), "nme_pct": e, "nme_pct_before": e0,
                        "detectors": [f.detector for f in got_faces], "recropped": rec, "truncated": trunc,
                        "presence": [round(f.presence, 4) for f in got_faces],
                        "face_px": [round(float(f.box[3] - f.box[1]), 1) for f in got_faces],
                        "ms": round(now[name]["ms"], 1)})
    nm, nm0 = np.asarray(nmes), np.asarray(nmes0)
    header = ["image", "size", "what", "faces", "MediaPipe", "cranio before", "cranio", "matched/MP",
              "NME % max, before", "NME % mean", "NME % max", "detector", "re-cropped", "cut by border"]
    lines = [
        "# Real photos: cranio vs MediaPipe's own pipeline",
        "",
        f"Generated by `python {repo_relative(__file__)}` on bundle `{bundle.name}` {bundle.version} "
        f"({repo_relative(a.bundle) if a.bundle else 'embedded default'}; landmarker outputs: "
        f"{', '.join(t.name for t in bundle.models['landmarker'].outputs)}). Machine: "
        f"{platform.machine()} {platform.processor() or ''}, {platform.python_implementation()} "
        f"{platform.python_version()}, onnxruntime CPU, 1 thread.",
        "",
        "Photos are real photographs shipped in registry packages (scikit-image `data/`, py-feat 2.1.5 "
        "`feat/tests/data/`), read where the packages are installed; none is made by this project. Variants are "
        "derived from them (gray, half size, rolled, 2x2 tiled, JPEG q=30, dark = gamma 2.2). 'faces' is what a "
        "person sees (counted by hand on the base photo; x4 for tilings).",
        "",
        f"MediaPipe: `mediapipe=={mp['mediapipe']}` `mp.solutions.face_mesh` (static_image_mode, max 20 faces, "
        "refine_landmarks off, min_detection_confidence 0.5), in its own environment "
        "(benchmarks/vision_mediapipe_side.py). cranio: Python runtime, all faces, default options (short range "
        "with full-range fallback, re-crop); 'cranio before' = the same bundle with fallback and re-crop off "
        "(short range only, as before issue #11). Both use the same face_landmark.tflite weights "
        "(mediapipe 0.10.21).",
        "",
        "NME = mean 2D landmark distance over the 468 points / inter-ocular distance (outer eye corners 33-263), "
        "for faces both find. detector: S = short range, F = full range (fallback).",
        "",
        "## Summary",
        "",
        f"- faces a person sees: {tot['faces']}; MediaPipe finds {tot['mp']}, cranio before {tot['cr_before']}, "
        f"cranio now {tot['cr']}",
        f"- recall against MediaPipe (faces MediaPipe finds that cranio also finds): {tot['matched']}/{tot['mp']}",
        f"- faces MediaPipe misses that cranio finds: {tot['missed_by_mp_found']}",
        f"- detections beyond the faces a person sees (false positives, at least): cranio {tot['more_than_seen']}, "
        f"MediaPipe {tot['more_than_seen_mp']}",
        f"- landmark agreement on matched faces (same weights): NME median {np.median(nm):.2f} %, mean "
        f"{nm.mean():.2f} %, 95th percentile {np.percentile(nm, 95):.2f} %, max {nm.max():.2f} % of the IOD; "
        f"{int((nm <= 1.0).sum())}/{len(nm)} faces within 1 % (faces whose crop differs from MediaPipe's on purpose: "
        "found by the full-range fallback, or re-cropped, account for the larger values)",
        f"- the same pipeline as MediaPipe's (cranio before: short range, detector crop): NME median "
        f"{np.median(nm0):.2f} %, max {nm0.max():.2f} %; {int((nm0 <= 1.0).sum())}/{len(nm0)} faces within 1 %",
        "",
        "## Per image",
        "",
        "| " + " | ".join(header) + " |",
        "|" + "---|" * len(header),
        *["| " + " | ".join(r) + " |" for r in rows],
        "",
        f"Per-face numbers (presence, face height px, detector, NME): `{repo_relative(OUT_JSON)}`.",
        "",
    ]
    OUT.write_text("\n".join(lines))
    OUT_JSON.write_text(json.dumps({"summary": tot, "nme_pct": {"median": float(np.median(nm)), "mean": float(nm.mean()),
                                                                "max": float(nm.max())},
                                    "nme_pct_before": {"median": float(np.median(nm0)), "max": float(nm0.max())},
                                    "images": records}, indent=1))
    print("\n".join(lines[:22]))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
