"""Detection that does not miss and an ROI that survives a bad roll (issue #11), in both runtimes.

- the full-range fallback: when the short-range detector finds fewer faces than asked, the full-range one
  runs and its non-overlapping faces are added; each face says which detector found it;
- the re-crop: a crop whose rotation is off (as a bad detector eye line gives) is redone from the
  landmarks and the better result kept; faces cut by the image border report in_image < 1;
- the C++ runtime makes the same decisions on the same graph outputs (bitwise equal JSON).

The bundle: the default bundle when its landmarker has the re-crop outputs, else a scratch copy of it
with freshly exported vision graphs (cranio_export.nets.export_vision).
"""
from __future__ import annotations

import json
import math
from pathlib import Path

import cv2
import numpy as np
import pytest

import cranio
from cranio.stages.detector import Detections, box_iou, merge_detections

REPO = Path(__file__).resolve().parents[1]
PHOTOS = REPO / "tests" / "fixtures" / "photos"
DEFAULT = REPO / "sdk" / "cranio" / "models" / "default"
MOBILE = REPO / "sdk" / "cranio" / "models" / "mobile"


def _astronaut() -> np.ndarray:
    return np.ascontiguousarray(cv2.imread(str(PHOTOS / "astronaut.png"), cv2.IMREAD_COLOR)[:, :, ::-1])


def _has_recrop(bundle_dir: Path) -> bool:
    m = json.loads((bundle_dir / "manifest.json").read_text())
    return "roll_offset" in {o["name"] for o in m["models"]["landmarker"]["outputs"]}


@pytest.fixture(scope="module")
def bundle_dir(tmp_path_factory) -> Path:
    if _has_recrop(DEFAULT):
        return DEFAULT
    from cranio_export.build_bundle import licenses_for
    from cranio_export.bundle_writer import write_bundle
    from cranio_export.nets.export_vision import export_all

    vision = export_all(tmp_path_factory.mktemp("vision"))
    m = json.loads((DEFAULT / "manifest.json").read_text())
    models = {k: vision.get(k, DEFAULT / v["file"]) for k, v in m["models"].items()}
    models.setdefault("landmarker_attention", vision["landmarker_attention"])  # a contract model since #11
    dt = {"float32": "<f4", "uint32": "<u4", "uint8": "u1"}
    arrays = {k: np.fromfile(DEFAULT / v["file"], dtype=dt[v["dtype"]]).reshape(v["shape"]).astype(v["dtype"])
              for k, v in m["arrays"].items()}
    out = tmp_path_factory.mktemp("bundle") / "default"
    write_bundle(out, models=models, arrays=arrays, name="default", version=m["version"],
                 description=m["description"], licenses=licenses_for(models, arrays), num_shape=m["num_shape"],
                 num_expression=m["num_expression"], num_skull_coeffs=m["num_skull_coeffs"],
                 thresholds=m["thresholds"])
    return out


@pytest.fixture(scope="module")
def bundle(bundle_dir):
    return cranio.Bundle.load(bundle_dir)


def _tiled() -> np.ndarray:
    return np.ascontiguousarray(np.tile(_astronaut(), (2, 2, 1)))  # 4 faces of ~1/11 of the side


def _rolled(deg: float) -> np.ndarray:
    m = cv2.getRotationMatrix2D((240, 180), deg, 1.0)
    return np.ascontiguousarray(cv2.warpAffine(_astronaut(), m, (512, 512)))


def _cut() -> np.ndarray:
    return np.ascontiguousarray(_astronaut()[:, 200:])  # the image border cuts the face's right third


# ---------------------------------------------------------------- merge rules (no models)

def _dets(boxes, scores, key):
    b = np.asarray(boxes, np.float32).reshape(-1, 4)
    n = len(b)
    rois = np.arange(n * 6, dtype=np.float32).reshape(n, 2, 3)
    return Detections(b, np.zeros((n, 6, 2), np.float32), np.asarray(scores, np.float32), rois, (key,) * n)


def test_box_iou():
    assert box_iou(np.array([0, 0, 10, 10]), np.array([0, 0, 10, 10])) == 1.0
    assert box_iou(np.array([0, 0, 10, 10]), np.array([5, 0, 15, 10])) == pytest.approx(1 / 3)
    assert box_iou(np.array([0, 0, 10, 10]), np.array([10, 0, 20, 10])) == 0.0
    assert box_iou(np.array([0, 0, 0, 10]), np.array([0, 0, 0, 10])) == 0.0  # empty boxes


def test_merge_keeps_primary_adds_new_faces_sorted_by_score():
    short = _dets([[0, 0, 10, 10], [50, 50, 60, 60]], [0.9, 0.6], "detector")
    full = _dets([[1, 1, 11, 11], [100, 0, 110, 10], [200, 0, 210, 10]], [0.95, 0.7, 0.6], "detector_full")
    m = merge_detections(short, full)
    # the full-range twin of the first face is dropped; the 0.6 tie keeps the short-range face first
    assert m.sources == ("detector", "detector_full", "detector", "detector_full")
    np.testing.assert_array_equal(m.scores, np.float32([0.9, 0.7, 0.6, 0.6]))
    np.testing.assert_array_equal(m.boxes[1], full.boxes[1])
    np.testing.assert_array_equal(m.rois[1], full.rois[1])
    assert len(merge_detections(_dets([], [], "detector"), full)) == 3
    assert len(merge_detections(short, _dets([], [], "detector_full"))) == 2


# ---------------------------------------------------------------- fallback

def test_tiled_faces_are_found_without_flags(bundle):
    img = _tiled()
    faces = cranio.Predictor.from_bundle(bundle, max_faces=0).predict_rgb(img)
    assert len(faces) == 4 and {f.detector for f in faces} == {"detector_full"}
    centres = sorted((int(f.box[1] // 512), int(f.box[0] // 512)) for f in faces)
    assert centres == [(0, 0), (0, 1), (1, 0), (1, 1)]  # one per tile
    assert cranio.Predictor.from_bundle(bundle, max_faces=0, fallback=False).predict_rgb(img) == []
    # the default max_faces=1: the fallback runs because the short-range detector found 0 < 1
    one = cranio.Predictor.from_bundle(bundle).predict_rgb(img)
    assert len(one) == 1 and one[0].detector == "detector_full"
    assert one[0].to_dict()["detector"] == "detector_full"


def test_fallback_does_not_duplicate_a_face_found_by_short_range(bundle):
    faces = cranio.Predictor.from_bundle(bundle, max_faces=0).predict_rgb(_astronaut())
    assert len(faces) == 1 and faces[0].detector == "detector"
    full = cranio.Predictor.from_bundle(bundle, full_range=True).predict_rgb(_astronaut())
    assert full[0].detector == "detector_full"


def test_fallback_session_opens_on_first_use_once_across_threads(bundle):
    """The full-range session is not opened by from_bundle (cold start) but by the first photo that
    needs it, once even when several threads need it together; the faces are those of above."""
    from concurrent.futures import ThreadPoolExecutor

    p = cranio.Predictor.from_bundle(bundle, max_faces=0)
    assert "detector_full" not in p.load_timings and p._fallback is None
    assert len(p.predict_rgb(_astronaut())) == 1 and p._fallback is not None  # short range found 1 of "all"
    q = cranio.Predictor.from_bundle(bundle, max_faces=0)
    opened = []
    real = q._timed
    q._timed = lambda make, key: opened.append(key) or real(make, key)
    with ThreadPoolExecutor(4) as ex:
        results = list(ex.map(lambda _: q.predict_rgb(_tiled()), range(4)))
    assert opened == ["detector_full"] and all(len(r) == 4 for r in results)
    assert "detector_full" in q.load_timings


def test_mobile_bundle_has_no_fallback():
    p = cranio.Predictor.from_bundle(MOBILE, max_faces=0)
    assert p.fallback_detector is None
    assert p.predict_rgb(_tiled()) == []  # what the fallback would have found; see docs/contract.md


# ---------------------------------------------------------------- re-crop

def _turn_roi(a: np.ndarray, deg: float) -> np.ndarray:
    """The ROI affine turned by deg about the crop centre (a detector eye line off by deg)."""
    t = math.radians(deg)
    r = np.array([[math.cos(t), -math.sin(t)], [math.sin(t), math.cos(t)]])
    c = np.array([96.0, 96.0])
    lin = r @ a[:, :2].astype(np.float64)
    return np.concatenate([lin, (r @ (a[:, 2] - c) + c)[:, None]], 1).astype(np.float32)


def test_crop_with_a_bad_roll_is_recropped_from_the_landmarks(bundle):
    img = _astronaut()
    p = cranio.Predictor.from_bundle(bundle)
    off = cranio.Predictor.from_bundle(bundle, recrop=False)
    roi = p.detect(img).rois[0]
    good = p.landmarks(img, roi[None])
    assert not good.recropped[0]
    iod = float(np.linalg.norm(good.landmarks[0, 33, :2] - good.landmarks[0, 263, :2]))
    bad = _turn_roi(roi, 36.0)[None]  # the press photo: the crop 36 degrees off
    fixed, kept = p.landmarks(img, bad), off.landmarks(img, bad)
    err = lambda r: float(np.linalg.norm(r.landmarks[0, :, :2] - good.landmarks[0, :, :2], axis=1).mean()) / iod
    assert fixed.recropped[0] and not kept.recropped[0]
    assert err(fixed) < 0.03 < 0.06 < err(kept), (err(fixed), err(kept))
    # the end-to-end path on a rolled photo whose detector crop is > 10 degrees off (35: the detector lags)
    faces = p.predict_rgb(_rolled(35))
    assert len(faces) == 1 and faces[0].recropped and faces[0].to_dict()["recropped"] is True


def test_face_cut_by_the_border_is_flagged(bundle):
    p = cranio.Predictor.from_bundle(bundle)
    whole = p.predict_rgb(_astronaut())[0]
    assert whole.in_image == 1.0 and not whole.truncated
    cut = p.predict_rgb(_cut())
    assert len(cut) == 1 and 0.5 < cut[0].in_image < 0.95 and cut[0].truncated
    d = cut[0].to_dict()
    assert d["truncated"] is True and d["in_image"] == cut[0].in_image


# ---------------------------------------------------------------- C++ parity

@pytest.mark.slow
def test_cpp_makes_the_same_fallback_and_recrop_decisions(bundle_dir, tmp_path):
    from cpp_support import build, run_cpp, run_py

    build()
    imgs = tmp_path / "in"
    imgs.mkdir()
    for name, im in (("tiled", _tiled()), ("rolled", _rolled(35)), ("cut", _cut())):
        cv2.imwrite(str(imgs / f"{name}.png"), im[:, :, ::-1])
    docs = {}
    for who, run in (("py", run_py), ("cpp", run_cpp)):
        r = run(["predict", imgs, "--bundle", bundle_dir, "--all-faces", "--json", "-q", "-o", tmp_path / who],
                cwd=tmp_path)
        assert r.returncode == 0, r.stderr
        docs[who] = {d["input"].rsplit("/", 1)[-1]: d for d in map(json.loads, r.stdout.splitlines())}
    assert sorted(docs["py"]) == sorted(docs["cpp"]) == ["cut.png", "rolled.png", "tiled.png"]
    seen = set()
    for name, a in docs["py"].items():
        b = docs["cpp"][name]
        assert len(a["faces"]) == len(b["faces"]), name
        for fa, fb in zip(a["faces"], b["faces"]):
            for key in ("detector", "recropped", "in_image", "truncated", "presence", "box", "landmarks",
                        "skull_coeffs"):
                assert fa[key] == fb[key], (name, key)
            seen |= {fa["detector"], ("recropped", fa["recropped"]), ("truncated", fa["truncated"])}
    # the images exercised every path
    assert {"detector", "detector_full", ("recropped", True), ("truncated", True)} <= seen


# ---------------------------------------------------------------- skull stability

def _perturbed(img: np.ndarray) -> dict:
    h, w = img.shape[:2]
    ok, buf = cv2.imencode(".jpg", img[:, :, ::-1], [cv2.IMWRITE_JPEG_QUALITY, 50])
    m = cv2.getRotationMatrix2D((w / 2, h / 2), 15, 1.0)
    lut = (255.0 * (np.arange(256) / 255.0) ** 0.7).round().astype(np.uint8)
    dy, dx = h // 20, w // 20
    return {"jpeg q=50": cv2.imdecode(buf, cv2.IMREAD_COLOR)[:, :, ::-1],
            "10 % crop": img[dy:h - dy, dx:w - dx],
            "half size": cv2.resize(img, (w // 2, h // 2), interpolation=cv2.INTER_AREA),
            "roll 15": cv2.warpAffine(img, m, (w, h), borderMode=cv2.BORDER_REFLECT),
            "gamma 0.7": lut[img]}


def test_skull_hardly_moves_when_the_photo_hardly_changes(bundle):
    """Issue #11 item 6: JPEG q=50, a 10 % crop, half size, 15 degree roll and gamma 0.7 move the
    predicted skull by a median <= 0.5 mm vertex RMS (head frame), on both fixture photos."""
    p = cranio.Predictor.from_bundle(bundle)
    rms = {}
    for name in ("astronaut.png", "camera.png"):
        img = np.ascontiguousarray(cv2.imread(str(PHOTOS / name), cv2.IMREAD_COLOR)[:, :, ::-1])
        base = p.predict_rgb(img)[0].skull.vertices.astype(np.float64)
        for what, im in _perturbed(img).items():
            faces = p.predict_rgb(np.ascontiguousarray(im))
            assert faces, f"{name} {what}: face lost"
            d = faces[0].skull.vertices.astype(np.float64) - base
            rms[f"{name} {what}"] = float(np.sqrt((d * d).sum(1).mean()))
    assert np.median(list(rms.values())) <= 0.5, rms
    assert max(rms.values()) <= 2.0, rms


# ---------------------------------------------------------------- 478 landmarks and the iris

def test_iris_from_landmarks():
    from cranio.face import iris_from_landmarks
    lm = np.zeros((478, 3), np.float32)
    assert iris_from_landmarks(lm[:468]) is None
    for start, (cx, cy, r) in ((468, (100.0, 50.0, 4.0)), (473, (160.0, 52.0, 5.0))):
        # centre, then the right, top, left, bottom edge (image y points down)
        lm[start:start + 5, :2] = [(cx, cy), (cx + r, cy), (cx, cy - r), (cx - r, cy), (cx, cy + r)]
    np.testing.assert_array_equal(iris_from_landmarks(lm), np.float32([[100, 50, 4], [160, 52, 5]]))


def test_result_json_documents_iris_with_478_landmarks(bundle):
    from cranio.result_json import result_dict, validate_result
    face = cranio.Predictor.from_bundle(bundle).predict(_astronaut())[0]
    assert face.iris is None and "iris" not in face.to_dict()  # a 468-point bundle
    lm = np.concatenate([face.landmarks[:468], np.tile(face.landmarks[33], (10, 1))])
    f478 = cranio.Face(**{**face.__dict__, "landmarks": lm, "iris": cranio.face.iris_from_landmarks(lm)})
    doc = result_dict("x.png", (512, 512), bundle, [f478])
    validate_result(doc)
    assert doc["faces"][0]["iris"] == {"right": [*map(float, lm[468, :2]), 0.0], "left": [*map(float, lm[473, :2]), 0.0]}
    del doc["faces"][0]["iris"]
    with pytest.raises(ValueError, match="iris"):
        validate_result(doc)


@pytest.fixture(scope="module")
def attention_bundle(tmp_path_factory):
    """The committed default bundle with its landmarker replaced by the attention mesh (478 points),
    freshly exported (cranio_export.nets.export_vision, ~40 s)."""
    import hashlib
    import shutil

    pytest.importorskip("torch")
    from cranio_export.nets.export_vision import export_landmarker
    d = tmp_path_factory.mktemp("attention") / "bundle"
    shutil.copytree(DEFAULT, d)
    export_landmarker(d / "landmarker.onnx", attention=True)
    m = json.loads((d / "manifest.json").read_text())
    data = (d / "landmarker.onnx").read_bytes()
    for f in m["files"]:
        if f["path"] == "landmarker.onnx":
            f.update(sha256=hashlib.sha256(data).hexdigest(), bytes=len(data))
    for o in m["models"]["landmarker"]["outputs"]:
        if o["name"] == "landmarks":
            o["shape"] = ["N", 478, 3]
    (d / "manifest.json").write_text(json.dumps(m, indent=1))
    return d


@pytest.mark.slow
def test_attention_bundle_in_python_and_cpp(attention_bundle, tmp_path):
    # 478 landmarks, the first 468 fitted, the iris in Face / JSON / the C ABI, the same numbers in C++
    import ctypes

    from cpp_support import CImage, build, c_abi, run_cpp, run_py
    p = cranio.Predictor.from_bundle(attention_bundle)
    faces = p.predict(_astronaut())
    assert len(faces) == 1 and faces[0].landmarks.shape == (478, 3) and faces[0].iris.shape == (2, 3)
    iod = np.linalg.norm(faces[0].landmarks[33, :2] - faces[0].landmarks[263, :2])
    # centres inside the eyes, radii a plausible iris (~0.06 of the outer-corner distance here)
    for (x, y, r), (a, b) in zip(faces[0].iris, ((33, 133), (362, 263))):
        lo, hi = np.minimum(faces[0].landmarks[a], faces[0].landmarks[b]), np.maximum(faces[0].landmarks[a], faces[0].landmarks[b])
        assert lo[0] < x < hi[0] and 0.03 * iod < r < 0.1 * iod
    old = cranio.Predictor.from_bundle(DEFAULT).predict(_astronaut())[0]
    # same face fit input topology: the 468 of the attention mesh are within ~1 px of the Face Mesh's
    assert np.abs(faces[0].landmarks[:468, :2] - old.landmarks[:, :2]).max() < 0.05 * iod

    build()
    imgs = tmp_path / "in"
    imgs.mkdir()
    cv2.imwrite(str(imgs / "astronaut.png"), _astronaut()[:, :, ::-1])
    cv2.imwrite(str(imgs / "rolled.png"), _rolled(35)[:, :, ::-1])
    docs = {}
    for who, run in (("py", run_py), ("cpp", run_cpp)):
        r = run(["predict", imgs, "--bundle", attention_bundle, "--all-faces", "--json", "-q", "-o", tmp_path / who],
                cwd=tmp_path)
        assert r.returncode == 0, r.stderr
        docs[who] = {d["input"].rsplit("/", 1)[-1]: d for d in map(json.loads, r.stdout.splitlines())}
    for name, a in docs["py"].items():
        b = docs["cpp"][name]
        assert len(a["faces"]) == len(b["faces"]) >= 1, name
        for fa, fb in zip(a["faces"], b["faces"]):
            assert len(fa["landmarks"]) == 478
            for key in ("landmarks", "iris", "skull_coeffs", "recropped", "presence"):
                assert fa[key] == fb[key], (name, key)

    lib, Image = c_abi(), CImage
    lib.cranio_result_iris.argtypes = [ctypes.c_void_p, ctypes.c_int32, ctypes.POINTER(ctypes.c_float)]
    lib.cranio_result_landmarks.argtypes = [ctypes.c_void_p, ctypes.c_int32, ctypes.POINTER(ctypes.c_int32)]
    lib.cranio_result_landmarks.restype = ctypes.POINTER(ctypes.c_float)

    def c_iris(bundle: Path):
        opts = lib.cranio_options_create()
        assert lib.cranio_options_set_bundle_path(opts, str(bundle).encode()) == 0
        pred = ctypes.c_void_p()
        assert lib.cranio_predictor_create(opts, ctypes.byref(pred)) == 0, lib.cranio_last_error()
        img = _astronaut()
        im = Image(img.ctypes.data, img.shape[1], img.shape[0], 0, 0)
        res = ctypes.c_void_p()
        assert lib.cranio_predict(pred, ctypes.byref(im), ctypes.byref(res)) == 0, lib.cranio_last_error()
        out = (ctypes.c_float * 6)(*[-7.0] * 6)
        has = lib.cranio_result_iris(res, 0, out)
        n = ctypes.c_int32(0)
        lib.cranio_result_landmarks(res, 0, ctypes.byref(n))
        for f, o in ((lib.cranio_result_destroy, res), (lib.cranio_predictor_destroy, pred),
                     (lib.cranio_options_destroy, opts)):
            f(o)
        return has, np.array(out[:], np.float32), n.value

    has, iris, n = c_iris(attention_bundle)
    assert has == 1 and n == 478 * 3
    np.testing.assert_array_equal(iris, faces[0].iris.reshape(-1))
    has, iris, n = c_iris(DEFAULT)  # a 468-point bundle: no iris, out untouched
    assert has == 0 and n == 468 * 3 and (iris == -7.0).all()


@pytest.mark.slow
def test_attention_onnx_matches_torch(attention_bundle):
    # the exported graph (ONNX Runtime, ORT_ENABLE_ALL) against the torch port it was traced from, on
    # detector crops and a rotated / rescaled crop of the same face
    import torch

    from cranio_export.nets.blazeface import SHORT_RANGE, FaceDetector
    from cranio_export.nets.export_vision import ort_session
    from cranio_export.nets.facemesh import FaceLandmarker
    img = _astronaut()
    with torch.no_grad():
        rois = FaceDetector(SHORT_RANGE).eval()(torch.from_numpy(img), torch.tensor([0.5]))[3]
        c, s = math.cos(0.4), math.sin(0.4)
        rot = torch.tensor([[c, s, 0.0], [-s, c, 0.0]]) @ torch.cat([rois[0], torch.tensor([[0.0, 0.0, 1.0]])])
        rois = torch.cat([rois, rot[None], rois * 1.2])
        want = FaceLandmarker(attention=True).eval()(torch.from_numpy(img), rois)
    sess = ort_session(attention_bundle / "landmarker.onnx")
    got = sess.run(None, {"image": img, "rois": rois.numpy()})
    names = [o.name for o in sess.get_outputs()]
    tol = {"landmarks": 1e-3, "presence": 1e-5, "landmark_rois": 1e-3, "roll_offset": 1e-3, "in_image": 0.0}
    for n, g, w in zip(names, got, want):
        assert g.shape == tuple(w.shape), n
        assert np.abs(g - w.numpy()).max() <= tol[n], (n, np.abs(g - w.numpy()).max())
