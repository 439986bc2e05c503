"""Torch ports of MediaPipe BlazeFace / Face Mesh vs the LiteRT interpreter, and the pieces of
the detector graph (anchors, weighted NMS, ROI affine) vs MediaPipe-style references."""
from __future__ import annotations

import json
import math
from pathlib import Path

import numpy as np
import pytest
import torch

from cranio_export.nets import litert_reference as ref
from cranio_export.nets.blazeface import (FULL_RANGE, SHORT_RANGE, BlazeFace, FaceDetector, ssd_anchors,
                                          weighted_nms)
from cranio_export.nets.facemesh import FaceLandmarker, FaceMesh
from cranio_export.nets.roi import face_roi_affine
from cranio_export.nets.tflite_weights import MODEL_FILES, model_path, read_tflite

torch.set_num_threads(1)
PHOTOS = Path(__file__).parent / "fixtures" / "photos"
TOL = 2e-4


def _photo(name: str) -> np.ndarray:
    import cv2
    img = cv2.imread(str(PHOTOS / name), cv2.IMREAD_COLOR)
    assert img is not None, name
    return np.ascontiguousarray(img[:, :, ::-1])


@pytest.fixture(scope="module")
def astronaut():
    return _photo("astronaut.png")


@pytest.fixture(scope="module")
def nets():
    return {"detector": BlazeFace(SHORT_RANGE).eval(), "detector_full": BlazeFace(FULL_RANGE).eval(),
            "landmarker": FaceMesh().eval()}


@pytest.fixture(scope="module")
def litert():
    return {k: ref.LiteRTModel(k) for k in ("detector", "detector_full", "landmarker")}


def _torch_outputs(net, x):
    with torch.no_grad():
        a, b = net(torch.from_numpy(x))
    return a.numpy().reshape(len(x), -1), b.numpy().reshape(len(x), -1)


def _litert_outputs(model, x):
    outs = model(x)
    big = max(outs, key=lambda o: o[0].size)
    small = min(outs, key=lambda o: o[0].size)
    return big.reshape(len(x), -1), small.reshape(len(x), -1)


def _assert_parity(net, model, x, rel=0.0):
    """max |torch - LiteRT| <= TOL, or <= rel * max|output| where that is larger (float32
    rounding on out-of-distribution inputs whose raw outputs reach 1e4)."""
    t = _torch_outputs(net, x)
    r = _litert_outputs(model, x)
    for a, b in zip(t, r):
        assert a.shape == b.shape
        err = np.abs(a - b).max()
        tol = max(TOL, rel * np.abs(b).max())
        assert err <= tol, f"max abs diff {err:.2e} > {tol:.2e}"


def test_reader_parses_all_models():
    for key in MODEL_FILES:
        g = read_tflite(model_path(key))
        assert g.operators and all(op.op not in ("DEQUANTIZE", "DENSIFY") for op in g.operators)
        for op in g.operators:
            if op.op in ("CONV_2D", "DEPTHWISE_CONV_2D"):
                w = g.const(op.inputs[1])
                assert w.dtype == np.float32 and np.isfinite(w).all()


def test_sparse_full_range_weights_are_densified():
    # the sparse model stores its 1x1 convolutions as CSR constants behind DENSIFY; after the
    # reader folds them they are dense float32 with the zeros back in place (values checked
    # end to end by the LiteRT parity tests)
    g = read_tflite(model_path("detector_full"))
    ws = [g.const(op.inputs[1]) for op in g.operators if op.op == "CONV_2D"]
    assert any((w == 0).mean() > 0.3 for w in ws)
    assert any(op.op == "DEPTH_TO_SPACE" for op in g.operators)


def test_weights_are_checked_against_their_sha256(tmp_path, monkeypatch):
    import zipfile
    from cranio_export.nets import tflite_weights as tw
    monkeypatch.setenv(tw.WHEEL_DIR_ENV, str(tmp_path))
    with pytest.raises(FileNotFoundError, match="wheel with the tflite weights is missing"):
        tw.model_path("detector")
    with zipfile.ZipFile(tmp_path / tw.MEDIAPIPE_WHEEL, "w") as z:
        z.writestr(tw.MODEL_FILES["detector"], b"TFL3 not the pinned weights")
    with pytest.raises(ValueError, match="SHA-256"):
        tw.model_path("detector")


def test_reader_rejects_non_tflite(tmp_path):
    bad = tmp_path / "x.tflite"
    bad.write_bytes(b"\x00" * 64)
    with pytest.raises(ValueError, match="not a TFLite"):
        read_tflite(bad)
    with pytest.raises(KeyError, match="unknown MediaPipe model"):
        model_path("iris")


@pytest.mark.parametrize("key,lo", [("detector", -1.0), ("detector_full", -1.0), ("landmarker", 0.0)])
def test_port_matches_litert_on_random_input(nets, litert, key, lo):
    s = litert[key].input_size
    x = np.random.default_rng(1).uniform(lo, 1.0, (2, s, s, 3)).astype(np.float32)
    _assert_parity(nets[key], litert[key], x)


@pytest.mark.parametrize("key", ["detector", "detector_full"])
def test_detector_port_matches_litert_on_photos(nets, litert, astronaut, key):
    p = ref.ReferencePipeline.__new__(ref.ReferencePipeline)
    p.cfg = (SHORT_RANGE if key == "detector" else FULL_RANGE)
    camera = _photo("camera.png")
    x = np.concatenate([p.letterbox_input(im)[0] for im in (astronaut, camera, astronaut[::-1, ::-1])])
    # raw short-range outputs reach ~3e3 here: one float32 ulp of accumulation order is 2.4e-4
    _assert_parity(nets[key], litert[key], x, rel=3e-6)


@pytest.mark.parametrize("key", ["detector", "detector_full"])
def test_detector_port_matches_litert_on_letterboxed_photo(nets, litert, astronaut, key):
    # a small face in a wide frame: the [-1] padding drives short-range raw outputs to ~8e3,
    # where float32 accumulation order alone gives ~1e-6 relative differences
    p = ref.ReferencePipeline.__new__(ref.ReferencePipeline)
    p.cfg = (SHORT_RANGE if key == "detector" else FULL_RANGE)
    wide = np.zeros((300, 700, 3), np.uint8)
    wide[20:276, 400:656] = astronaut[::2, ::2]
    _assert_parity(nets[key], litert[key], p.letterbox_input(wide)[0], rel=3e-6)


def test_landmark_port_matches_litert_on_face_crops(nets, litert, astronaut):
    pipe = ref.ReferencePipeline("detector")
    d = pipe.detect(astronaut)[0]
    rect = pipe.roi(d, 512, 512)
    crops = []
    for rot, scale in ((0.0, 1.0), (0.6, 1.0), (-0.8, 1.3), (0.2, 0.7)):
        r = ref.Rect(rect.x_center, rect.y_center, rect.width * scale, rect.height * scale, rect.rotation + rot)
        crops.append(pipe.landmark_input(astronaut, r))
    _assert_parity(nets["landmarker"], litert["landmarker"], np.concatenate(crops))


def test_anchor_layout():
    a = ssd_anchors(SHORT_RANGE)
    assert a.shape == (896, 2)
    # 16x16 map with 2 anchors per cell, then 8x8 with 6 per cell
    np.testing.assert_allclose(a[0], [0.5 / 16, 0.5 / 16])
    np.testing.assert_allclose(a[1], a[0])
    np.testing.assert_allclose(a[512], [0.5 / 8, 0.5 / 8])
    np.testing.assert_allclose(a[-1], [7.5 / 8, 7.5 / 8])
    f = ssd_anchors(FULL_RANGE)
    assert f.shape == (2304, 2)
    np.testing.assert_allclose(f[1], [1.5 / 48, 0.5 / 48])


def test_weighted_nms_equals_mediapipe_loop():
    g = np.random.default_rng(3)
    # clusters of jittered boxes plus isolated ones, overlapping clusters included
    centres = g.uniform(0, 300, (6, 2))
    centres[1] = centres[0] + 18
    boxes, kps = [], []
    for c in centres:
        for _ in range(g.integers(1, 8)):
            cc = c + g.normal(0, 4, 2)
            s = 40 + g.normal(0, 3)
            boxes.append([cc[0] - s / 2, cc[1] - s / 2, cc[0] + s / 2, cc[1] + s / 2])
            kps.append(cc + g.normal(0, 5, (6, 2)))
    boxes, kps = np.array(boxes), np.array(kps)
    scores = g.uniform(0.2, 1.0, len(boxes))
    thr = 0.4
    dets = [ref.Detection(b, k, s) for b, k, s in zip(boxes, kps, scores) if s > thr]
    expect = ref.weighted_nms(dets)
    coords = torch.from_numpy(np.concatenate([boxes, kps.reshape(-1, 12)], 1).astype(np.float32))
    got, got_s = weighted_nms(coords[:, :4], coords, torch.from_numpy(scores.astype(np.float32)),
                              torch.tensor([thr]))
    assert len(got) == len(expect) > 2
    for d, row, s in zip(expect, got.numpy(), got_s.numpy()):
        np.testing.assert_allclose(row[:4], d.box, atol=1e-3)
        np.testing.assert_allclose(row[4:].reshape(6, 2), d.keypoints, atol=1e-3)
        assert abs(s - d.score) < 1e-6
    assert np.all(np.diff(got_s.numpy()) <= 0)


def test_roi_affine_equals_mediapipe_rect_rules():
    g = np.random.default_rng(4)
    h, w = 480, 640
    for _ in range(20):
        c = g.uniform(100, 400, 2)
        bw, bh = g.uniform(40, 200, 2)
        ang = g.uniform(-math.pi, math.pi)
        box = np.array([c[0] - bw / 2, c[1] - bh / 2, c[0] + bw / 2, c[1] + bh / 2])
        kps = c + g.normal(0, 10, (6, 2))
        kps[1] = kps[0] + 30 * np.array([math.cos(ang), math.sin(ang)])
        d = ref.Detection(box / [w, h, w, h], kps / [w, h], 0.9)
        expect = ref.rect_to_affine(ref.ReferencePipeline.roi(d, h, w), h, w)
        got = face_roi_affine(torch.tensor(box[None], dtype=torch.float32),
                              torch.tensor(kps[None], dtype=torch.float32))[0].numpy()
        # compare where it matters: crop positions of image points (float32 translation rounding)
        pts = np.concatenate([kps, box.reshape(2, 2)], 0)
        np.testing.assert_allclose(pts @ got[:, :2].T + got[:, 2], pts @ expect[:, :2].T + expect[:, 2],
                                   atol=1e-3)
        np.testing.assert_allclose(got[:, :2], expect[:, :2], atol=1e-5)


def test_torch_pipeline_matches_litert_pipeline(astronaut):
    det = FaceDetector(SHORT_RANGE).eval()
    lmk = FaceLandmarker().eval()
    with torch.no_grad():
        boxes, kps, scores, rois = det(torch.from_numpy(astronaut), torch.tensor([0.5]))
        lm, pres = lmk(torch.from_numpy(astronaut), rois)[:2]
    r = ref.ReferencePipeline("detector")(astronaut)
    assert len(r) == len(boxes) == 1
    np.testing.assert_allclose(boxes[0].numpy(), r[0]["box"], atol=1e-3)
    np.testing.assert_allclose(kps[0].numpy(), r[0]["keypoints"], atol=1e-3)
    np.testing.assert_allclose(lm[0].numpy(), r[0]["landmarks"], atol=1e-3)
    assert pres[0] > 0.9


def test_weighted_nms_degenerate_box_stays_finite():
    coords = torch.tensor([[10.0, 10.0, 10.0, 30.0] + [0.0] * 12,   # zero width, best score
                           [0.0, 0.0, 20.0, 20.0] + [1.0] * 12])
    got, s = weighted_nms(coords[:, :4], coords, torch.tensor([0.9, 0.8]), torch.tensor([0.5]))
    assert torch.isfinite(got).all() and len(got) == 2
    torch.testing.assert_close(got[0], coords[0])


# --- the attention mesh (478 points) ---------------------------------------------------------------

REFINED_REF = Path(__file__).parent / "fixtures" / "mediapipe_refined_478.json"


def _refined_variants(img_bgr: np.ndarray) -> dict[str, np.ndarray]:
    """The photos of tests/fixtures/mediapipe_refined_478.json (its "images" recipe), BGR."""
    import cv2
    h, w = img_bgr.shape[:2]
    m = cv2.getRotationMatrix2D((w / 2, h / 2), 20.0, 1.0)
    return {"astronaut": img_bgr,
            "astronaut_roll20": cv2.warpAffine(img_bgr, m, (w, h), flags=cv2.INTER_LINEAR,
                                               borderMode=cv2.BORDER_REPLICATE),
            "astronaut_half": cv2.resize(img_bgr, (w // 2, h // 2), interpolation=cv2.INTER_AREA)}


@pytest.fixture(scope="module")
def attention():
    from cranio_export.nets.facemesh import AttentionFaceMesh
    return AttentionFaceMesh().eval()


def test_attention_builtin_parts_match_litert(attention, astronaut, tmp_path):
    # LiteRT cannot run the MediaPipe custom ops; the backbone and the refinement heads (every
    # builtin op of the file) run there as sub-models, fed the same tensors as the torch graph
    from cranio_export.nets.tflite_weights import read_tflite as rt
    pipe = ref.ReferencePipeline("detector")
    rect = pipe.roi(pipe.detect(astronaut)[0], 512, 512)
    x = np.concatenate([pipe.landmark_input(astronaut, ref.Rect(rect.x_center, rect.y_center, rect.width * s,
                                                                rect.height * s, rect.rotation + r))
                        for r, s in ((0.0, 1.0), (0.6, 1.0), (-0.8, 1.3))])
    index = {t.name: t.index for t in rt(model_path("landmarker_attention")).tensors}
    parts = ref.attention_litert_parts(tmp_path)
    with torch.no_grad():
        env = attention.net.tensors(torch.from_numpy(x))

    def nhwc(name, b):
        v = env[index[name]][b:b + 1]
        return (v.permute(0, 2, 3, 1) if v.ndim == 4 else v).numpy()

    for b in range(len(x)):
        got = parts["backbone"].run({"input_1": x[b:b + 1]})
        heads_in = {k: nhwc(k, b) for k in ref.ATTENTION_SPLITS["heads"][0]}
        got.update(parts["heads"].run(heads_in))
        assert set(got) == {n for _, outs in ref.ATTENTION_SPLITS.values() for n in outs}
        for name, v in got.items():
            err = np.abs(nhwc(name, b) - v).max()
            assert err <= TOL, f"crop {b} {name}: max abs diff {err:.2e}"


def test_attention_mesh_matches_mediapipe_refined_landmarks():
    # MediaPipe's own 478 points (custom ops, refinement calculator, z handling) recorded in
    # tests/fixtures; measured 0.01 px mean / 0.03 px max on these photos (the 468-point model gives
    # ~1 px, so a wrong index map or custom op fails by far)
    import cv2
    from cranio_export.nets.facemesh import IRIS_RANGES, NUM_REFINED
    ref478 = json.loads(REFINED_REF.read_text())["landmarks"]
    det = FaceDetector(SHORT_RANGE).eval()
    lmk = FaceLandmarker(attention=True).eval()
    imgs = _refined_variants(cv2.imread(str(PHOTOS / "astronaut.png"), cv2.IMREAD_COLOR))
    assert set(imgs) == set(ref478)
    for name, bgr in imgs.items():
        rgb = torch.from_numpy(np.ascontiguousarray(bgr[:, :, ::-1]))
        with torch.no_grad():
            rois = det(rgb, torch.tensor([0.5]))[3]
            lm = lmk(rgb, rois)[0].numpy()
        want = np.asarray(ref478[name], np.float64)
        assert lm.shape == want.shape == (1, NUM_REFINED, 3), name
        e = np.linalg.norm(lm[0, :, :2] - want[0, :, :2], axis=1)
        iris = e[IRIS_RANGES[0][0]:IRIS_RANGES[1][1]]
        assert e.max() <= 0.1 and e.mean() <= 0.03, f"{name}: {e.mean():.3f} px mean, {e.max():.3f} max"
        assert iris.max() <= 0.1, name
        # z: MediaPipe's relative depth in px, the iris z the eye contour's mean
        assert np.abs(lm[0, :, 2] - want[0, :, 2]).max() <= 0.2, name


def test_letterbox_inverse_is_the_inverted_letterbox():
    """roi.letterbox_inverse (the detector graph's, from the image size) has the values of invert_affine(letterbox_affine)
    to the bit on the translation and the scale, for square, wide, tall and one-pixel images."""
    from cranio_export.nets import roi
    for h, w in ((512, 512), (480, 640), (1500, 2000), (2048, 1536), (1, 1), (1, 7), (333, 1)):
        ht, wt = torch.tensor(float(h)), torch.tensor(float(w))
        for size in (128, 192):
            got = roi.letterbox_inverse(ht, wt, size)
            ref = roi.invert_affine(roi.letterbox_affine(ht, wt, size))
            assert torch.equal(got[0, 0, 0], ref[0, 0, 0]) and torch.equal(got[0, 1, 1], ref[0, 1, 1])
            assert torch.equal(got[0, :, 2], ref[0, :, 2]), (h, w, size)
            assert got[0, 0, 1] == 0 and got[0, 1, 0] == 0
