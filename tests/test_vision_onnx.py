"""ONNX exports of the detector / landmarker: contract I/O and metadata, torch vs ONNX parity,
ONNX pipeline vs the original MediaPipe pipeline in LiteRT, roll robustness, bad input.
The ONNX files are built here into a temporary folder (about 10 s)."""
from __future__ import annotations

import json
from pathlib import Path

import cv2
import math

import numpy as np
import onnx
import onnxruntime as ort
import pytest
import torch

from cranio_export.nets import litert_reference as ref
from cranio_export.nets.blazeface import FULL_RANGE, SHORT_RANGE, FaceDetector
from cranio_export.nets.export_vision import export_all
from cranio_export.nets.facemesh import FaceLandmarker
from cranio_export.nets.onnx_pipeline import OnnxFacePipeline

torch.set_num_threads(1)
PHOTOS = Path(__file__).parent / "fixtures" / "photos"
LM_TOL = 1e-3  # px


def _photo(name: str) -> np.ndarray:
    img = cv2.imread(str(PHOTOS / name), cv2.IMREAD_COLOR)
    assert img is not None, name
    return np.ascontiguousarray(img[:, :, ::-1])


@pytest.fixture(scope="module")
def onnx_dir(tmp_path_factory):
    out = tmp_path_factory.mktemp("vision")
    paths = export_all(out)
    assert set(paths) == {"detector", "detector_full", "landmarker", "landmarker_attention"}
    import onnxruntime as ort
    for key, n in (("landmarker", 468), ("landmarker_attention", 478)):  # the bundle's default and its optional
        out_shapes = {o.name: o.shape for o in ort.InferenceSession(str(paths[key])).get_outputs()}
        assert out_shapes["landmarks"][1:] == [n, 3], (key, out_shapes)
    return out


@pytest.fixture(scope="module")
def astronaut():
    return _photo("astronaut.png")


@pytest.fixture(scope="module")
def pipes(onnx_dir):
    return {False: OnnxFacePipeline(onnx_dir, False), True: OnnxFacePipeline(onnx_dir, True)}


def _rotate(img, centre, deg):
    """Rotate about centre (corner-convention px); returns image and the 2x3 map of corner px."""
    m = cv2.getRotationMatrix2D((float(centre[0]) - 0.5, float(centre[1]) - 0.5), deg, 1.0)
    out = cv2.warpAffine(img, m, (img.shape[1], img.shape[0]), flags=cv2.INTER_LINEAR)
    corner = m.copy()
    corner[:, 2] += 0.5 - m[:, :2].sum(1) * 0.5
    return out, corner


def _iod(lm):
    return float(np.linalg.norm(lm[33, :2] - lm[263, :2]))


# ---------------------------------------------------------------- contract

def _io(sig):
    def dims(v):
        return [d.dim_param or d.dim_value for d in v.type.tensor_type.shape.dim]
    return {v.name: (onnx.TensorProto.DataType.Name(v.type.tensor_type.elem_type), dims(v)) for v in sig}


def test_contract_inputs_outputs_and_metadata(onnx_dir):
    det_io = ({"image": ("UINT8", ["H", "W", 3]), "score_threshold": ("FLOAT", [1])},
              {"boxes": ("FLOAT", ["N", 4]), "keypoints": ("FLOAT", ["N", 6, 2]),
               "scores": ("FLOAT", ["N"]), "rois": ("FLOAT", ["N", 2, 3])})
    expect = {"detector.onnx": det_io, "detector_full.onnx": det_io,
              "landmarker.onnx": ({"image": ("UINT8", ["H", "W", 3]), "rois": ("FLOAT", ["N", 2, 3])},
                                  {"landmarks": ("FLOAT", ["N", 468, 3]), "presence": ("FLOAT", ["N"]),
                                   "landmark_rois": ("FLOAT", ["N", 2, 3]), "roll_offset": ("FLOAT", ["N"]),
                                   "in_image": ("FLOAT", ["N"])})}
    for fname, (ins, outs) in expect.items():
        m = onnx.load(str(onnx_dir / fname))
        assert _io(m.graph.input) == ins, fname
        assert _io(m.graph.output) == outs, fname
        meta = {p.key: p.value for p in m.metadata_props}
        for k in ("name", "version", "description", "inputs", "license", "credit", "model_card"):
            assert meta.get(k), (fname, k)
        assert meta["license"] == "Apache-2.0"
        assert meta["name"] == fname[:-5]
        assert "mediapipe" in json.loads(meta["model_cards"])["detector"]
        ops = {n.op_type for n in m.graph.node}
        # crops sampled inside the graph from the uint8 image by roi.sample_crops (GatherElements of the
        # taps; no GridSample, no whole-image Cast), PRelu written as depthwise 1x1 Convs (issue #13)
        assert "GatherElements" in ops and not {"GridSample", "PRelu"} & ops
        # SAME padding lives in the Convs (export_vision.fold_pads_into_convs): no Pad feeds only a Conv
        readers = {}
        for n in m.graph.node:
            for i in n.input:
                readers.setdefault(i, []).append(n.op_type)
        assert not any(n.op_type == "Pad" and readers[n.output[0]] == ["Conv"] for n in m.graph.node)
        if fname.startswith("detector"):
            assert "NonMaxSuppression" in ops
        if fname != "detector_full.onnx":  # its upsampling path (Gather-based resize, Concat) leaves NCHWc
            _assert_convs_stay_nchwc(onnx_dir / fname)


def _assert_convs_stay_nchwc(path):
    """export_vision.optimize_layout's purpose: ONNX Runtime (ORT_ENABLE_ALL) runs every Conv in its NCHWc
    layout with no reorder between the first and the last Conv of the network body. Checked where the
    NCHWc layout is active with the block the graphs are aligned to (x86 AVX2: 8 floats)."""
    import tempfile

    from cranio_export.nets.export_vision import NCHWC_BLOCK

    with tempfile.TemporaryDirectory() as tmp:
        opts = ort.SessionOptions()
        opts.graph_optimization_level = ort.GraphOptimizationLevel.ORT_ENABLE_ALL
        opts.log_severity_level = 3
        opts.optimized_model_filepath = str(Path(tmp) / "opt.onnx")
        ort.InferenceSession(str(path), opts, providers=["CPUExecutionProvider"])
        opt = onnx.load(opts.optimized_model_filepath)
    nchwc = [n for n in opt.graph.node if n.domain == "com.microsoft.nchwc" and n.op_type == "Conv"]
    inits = {i.name: list(i.dims) for i in opt.graph.initializer}
    # NCHWc pads each Conv's filters to the block: the heads' 1- and 2-filter Convs show its size
    block = min((inits[n.input[1]][0] for n in nchwc if n.input[1] in inits), default=0)
    if block != NCHWC_BLOCK:
        pytest.skip(f"ONNX Runtime's NCHWc block here is {block or 'off'}, the graphs are aligned to {NCHWC_BLOCK}")
    ops = [n.op_type for n in opt.graph.node]
    convs = [i for i, n in enumerate(opt.graph.node) if n.op_type in ("Conv", "FusedConv")]
    body = opt.graph.node[convs[0]:convs[-1] + 1]
    plain_convs = [n.name for n in body if n.op_type in ("Conv", "FusedConv") and n.domain != "com.microsoft.nchwc"]
    assert not plain_convs, f"{path.name}: Convs outside NCHWc: {plain_convs}"
    # the landmarker's two heads leave NCHWc in the middle of the body (its landmark head is read while the
    # presence head still runs); the detector's four heads likewise: at most one ReorderOutput per head
    reorders = [n for n in body if n.op_type == "ReorderInput"]
    assert not reorders, f"{path.name}: {len(reorders)} ReorderInput between Convs ({ops.count('ReorderOutput')} ReorderOutput)"


# ---------------------------------------------------------------- torch vs ONNX

@pytest.mark.parametrize("full", [False, True])
def test_detector_torch_vs_onnx(pipes, astronaut, full):
    det = FaceDetector(FULL_RANGE if full else SHORT_RANGE).eval()
    canvas = np.zeros((400, 520, 3), np.uint8)
    canvas[10:394, 120:504] = cv2.resize(astronaut, (384, 384), interpolation=cv2.INTER_AREA)
    for img in (astronaut, canvas):
        with torch.no_grad():
            t = [x.numpy() for x in det(torch.from_numpy(img), torch.tensor([0.5]))]
        o = pipes[full].detect(img, 0.5)
        assert len(o["scores"]) == len(t[2]) >= 1
        for a, k in zip(t, ("boxes", "keypoints", "scores", "rois")):
            # rois: translations reach ~1e3, so allow float32 relative rounding too
            np.testing.assert_allclose(o[k], a, atol=1e-3, rtol=1e-5 if k == "rois" else 0, err_msg=k)


def test_landmarker_torch_vs_onnx(pipes, astronaut):
    lmk = FaceLandmarker().eval()
    rois = pipes[False].detect(astronaut)["rois"]
    rot = ref.rect_to_affine(ref.Rect(0.45, 0.3, 0.4, 0.4, 0.7), 512, 512)[None]
    rois = np.concatenate([rois, rot])
    with torch.no_grad():
        lm, pres, lroi, roll, inside = lmk(torch.from_numpy(astronaut), torch.from_numpy(rois))
    olm, opres, olroi, oroll, oinside = pipes[False].landmarks_all(astronaut, rois)
    assert np.abs(olm - lm.numpy()).max() <= LM_TOL
    assert np.abs(opres - pres.numpy()).max() <= 1e-5
    np.testing.assert_allclose(olroi, lroi.numpy(), atol=1e-3, rtol=1e-5)
    np.testing.assert_allclose(oroll, roll.numpy(), atol=1e-3)
    np.testing.assert_array_equal(oinside, inside.numpy())


def test_landmark_roi_outputs_follow_mediapipe_rules(pipes, astronaut):
    """landmark_rois is MediaPipe's landmarks-to-ROI (box of all landmarks x1.5, square, eye corners
    33 -> 263 for the rotation); roll_offset is the eye line's angle in the given crop; in_image the
    fraction of landmarks inside the image."""
    d = pipes[False].detect(astronaut)
    lm, pres, lroi, roll, inside = pipes[False].landmarks_all(astronaut, d["rois"])
    xy = lm[0, :, :2].astype(np.float64)
    lo, hi = xy.min(0), xy.max(0)
    c, side = (lo + hi) / 2, 1.5 * (hi - lo).max()
    eye = xy[263] - xy[33]
    ang = math.atan2(eye[1], eye[0])
    rect = ref.Rect(c[0] / 512, c[1] / 512, side / 512, side / 512, ang)
    np.testing.assert_allclose(lroi[0], ref.rect_to_affine(rect, 512, 512), atol=2e-3, rtol=1e-4)
    a = d["rois"][0]
    crop_eye = eye @ a[:, :2].T.astype(np.float64)
    assert abs(roll[0] - math.degrees(math.atan2(crop_eye[1], crop_eye[0]))) < 1e-3
    assert inside[0] == 1.0
    # the same face shifted half out of the frame: in_image drops, roll is unchanged by a shift
    half = np.ascontiguousarray(astronaut[:, 200:])
    shifted = d["rois"].copy()
    shifted[:, :, 2] += d["rois"][:, :, :2] @ np.array([200.0, 0.0], np.float32)
    _, _, _, roll2, inside2 = pipes[False].landmarks_all(half, shifted)
    assert 0.3 < inside2[0] < 1.0
    assert abs(roll2[0] - roll[0]) < 1.0  # the replicated border changes the crop a little


# ---------------------------------------------------------------- ONNX vs original pipeline

def _compare_with_litert(onnx_res, ref_res):
    assert len(onnx_res["scores"]) == len(ref_res)
    for i, r in enumerate(ref_res):
        assert abs(onnx_res["scores"][i] - r["score"]) < 1e-4
        assert np.abs(onnx_res["boxes"][i] - r["box"]).max() <= LM_TOL
        assert np.abs(onnx_res["keypoints"][i] - r["keypoints"]).max() <= LM_TOL
        # ROI: same crop positions of the face (crop px), within float32 rounding
        a, b = onnx_res["rois"][i], ref.rect_to_affine(r["rect"], *onnx_res["hw"])
        pts = r["landmarks"][:, :2]
        assert np.abs((pts @ a[:, :2].T + a[:, 2]) - (pts @ b[:, :2].T + b[:, 2])).max() < 2e-3
        err = np.abs(onnx_res["landmarks"][i] - r["landmarks"]).max()
        assert err <= LM_TOL, f"face {i}: landmarks differ by {err:.2e} px"
        assert abs(onnx_res["presence"][i] - r["presence"]) < 1e-4


@pytest.mark.parametrize("full", [False, True])
def test_onnx_pipeline_matches_litert_pipeline(pipes, astronaut, full):
    reference = ref.ReferencePipeline("detector_full" if full else "detector")
    rolled, _ = _rotate(astronaut, (225, 130), 30)
    small = cv2.resize(astronaut, (300, 300), interpolation=cv2.INTER_AREA)
    wide = np.zeros((360, 640, 3), np.uint8)
    wide[40:340, 300:600] = small
    for img in (astronaut, rolled, wide):
        o = pipes[full](img, 0.5)
        o["hw"] = img.shape[:2]
        _compare_with_litert(o, reference(img, 0.5))


# ---------------------------------------------------------------- behaviour

@pytest.mark.parametrize("deg", [-45, -30, 30, 45])
def test_rolled_face_gets_correct_landmarks(pipes, astronaut, deg):
    base = pipes[False](astronaut)["landmarks"][0]
    rolled, m = _rotate(astronaut, base[1, :2], deg)
    o = pipes[False](rolled)
    assert len(o["scores"]) >= 1, f"no face found at roll {deg}"
    expect = base[:, :2] @ m[:, :2].T + m[:, 2]
    nme = np.linalg.norm(o["landmarks"][0][:, :2] - expect, axis=1).mean() / _iod(base)
    assert nme < 0.06, f"roll {deg}: NME {nme:.3f}"
    # the ROI is de-rotated: its angle follows the roll (BlazeFace's eye keypoints lag by up to
    # ~13 degrees at -45; Face Mesh absorbs the residual rotation)
    ang = np.degrees(np.arctan2(-o["rois"][0][1, 0], o["rois"][0][0, 0]))
    base_ang = np.degrees(np.arctan2(-pipes[False].detect(astronaut)["rois"][0][1, 0],
                                     pipes[False].detect(astronaut)["rois"][0][0, 0]))
    assert abs((ang - base_ang) - (-deg)) < 16


def test_detections_follow_the_face(pipes, astronaut):
    base = pipes[False].detect(astronaut)["boxes"][0]
    canvas = np.zeros((512, 640, 3), np.uint8)
    canvas[:, 100:612] = astronaut
    moved = pipes[False].detect(canvas)["boxes"]
    assert len(moved) == 1
    # 8 %: the 4x / 5x decimation to 128 px (bilinear, no antialiasing, as MediaPipe's ImageToTensor)
    # is not shift-invariant, so the box moves by a few px with the letterbox scale
    np.testing.assert_allclose(moved[0], base + [100, 0, 100, 0], atol=0.08 * (base[2] - base[0]))


@pytest.mark.parametrize("full,width", [(False, 560), (True, 900)])
def test_multiple_faces_sorted(pipes, astronaut, full, width):
    # short range needs faces of roughly >= 1/3 of the long image side; full range finds smaller
    face = astronaut[40:300, 100:360]
    canvas = np.zeros((300, width, 3), np.uint8)
    canvas[20:280, 10:270] = face
    canvas[20:280, width - 270:width - 10] = face[:, ::-1]
    if full:
        canvas[20:280, 320:580] = face
    d = pipes[full].detect(canvas)
    assert len(d["scores"]) == (3 if full else 2)
    assert np.all(np.diff(d["scores"]) <= 0)
    xs = sorted(((b[0] + b[2]) / 2) for b in d["boxes"])
    assert xs[0] < 270 and xs[-1] > width - 270


@pytest.mark.parametrize("shape", [(1, 1, 3), (8, 5, 3), (480, 640, 3), (2048, 1536, 3)])
def test_black_and_tiny_images_give_zero_faces(pipes, shape):
    img = np.zeros(shape, np.uint8)
    for full in (False, True):
        d = pipes[full].detect(img)
        assert d["boxes"].shape == (0, 4) and d["keypoints"].shape == (0, 6, 2)
        assert d["scores"].shape == (0,) and d["rois"].shape == (0, 2, 3)


def test_landmarker_runs_on_zero_rois(pipes):
    """N = 0 ROIs give empty outputs, not an error (the runtimes skip the call, a direct user of the graph
    may not): ONNX Runtime's NCHWc Reshape of a zero batch fails in some layouts (a channel Pad inside
    the NCHWc body did, issue #13's rewrites)."""
    out = pipes[False].landmarker.run(None, {"image": np.zeros((90, 120, 3), np.uint8), "rois": np.zeros((0, 2, 3), np.float32)})
    assert [o.shape for o in out] == [(0, 468, 3), (0,), (0, 2, 3), (0,), (0,)]


def test_grayscale_replicated_by_caller_runs(pipes):
    gray = _photo("camera.png")[:, :, 0]
    img = np.repeat(gray[:, :, None], 3, axis=2)
    d = pipes[False](img)
    assert d["landmarks"].shape == (len(d["scores"]), 468, 3)
    assert np.isfinite(d["landmarks"]).all()


def test_wrong_input_rank_is_rejected(pipes):
    import onnxruntime as ort
    with pytest.raises((ort.capi.onnxruntime_pybind11_state.InvalidArgument, ValueError)):
        pipes[False].detector.run(None, {"image": np.zeros((10, 10), np.uint8),
                                         "score_threshold": np.array([0.5], np.float32)})


def test_landmarker_batch_equals_single_calls(pipes, astronaut):
    rois = np.stack([ref.rect_to_affine(ref.Rect(0.45, 0.3, w, w, r), 512, 512)
                     for w, r in ((0.4, 0.0), (0.5, 0.5), (0.3, -0.9))])
    lm, pres = pipes[False].landmarks(astronaut, rois)
    assert lm.shape == (3, 468, 3) and pres.shape == (3,)
    for i in range(3):
        one, p1 = pipes[False].landmarks(astronaut, rois[i:i + 1])
        np.testing.assert_allclose(lm[i], one[0], atol=1e-4)
        np.testing.assert_allclose(pres[i], p1[0], atol=1e-6)


# (affines image px -> crop px, crop size): the landmarker's rotated "border" crops and the detector's
# axis-aligned "zeros" letterbox crops, partly outside the image and past every edge
_CROP_CASES = {
    "border": ([[[0.9, 0.3, -150], [-0.3, 0.9, -40]], [[0.2, 0, 10], [0, 0.2, 5]],
                [[1.2, 0.1, 80], [-0.1, 1.2, 90]], [[0.37, -0.05, 0], [0.05, 0.37, 0]]], 192),
    "zeros": ([[[0.2, 0, 10], [0, 0.2, 5]], [[1.3, 0, -40], [0, 0.9, 30]], [[0.3, 0, -20], [0, 0.3, -20]],
               [[0.25, 0, 0], [0, 0.25, 0]]], 128),
}


@pytest.mark.parametrize("mode", ["border", "zeros"])
@pytest.mark.parametrize("shape", [None, (1, 1), (1, 37), (29, 1), (2, 3)])
def test_sample_crops_match_grid_sample(astronaut, mode, shape):
    """roi.sample_crops (the graphs' crop: gathers of the 4 taps, no whole-image cast) gives
    warp_crops' GridSample crops up to float rounding, for rotated and scaled ROIs partly outside
    the image (border replicate / zeros outside, the latter axis-aligned as the detector's letterbox),
    crops reaching past every edge, and images one or two pixels wide or high (where the border crop's
    upper tap cannot step one pixel on)."""
    from cranio_export.nets import roi

    img = astronaut if shape is None else cv2.resize(astronaut, shape[::-1], interpolation=cv2.INTER_AREA).reshape(*shape, 3)
    t = torch.from_numpy(np.ascontiguousarray(img))
    h, w = roi.image_hw(t)
    affines, size = _CROP_CASES[mode]
    a = torch.tensor(affines, dtype=torch.float32)
    ref = roi.warp_crops(roi.to_nchw_float(t), roi.invert_affine(a), size, h, w, mode)
    got = roi.sample_crops(t, roi.invert_affine(a), size, mode, axis_aligned=mode == "zeros")
    assert got.shape == ref.shape == (4, 3, size, size)
    assert (got - ref).abs().max().item() < 0.01  # of 0..255
    if mode == "zeros" and shape is None:
        assert (got[0] == 0).float().mean() > 0.3  # a third of that crop lies outside the image


def test_sample_crops_rejects_modes_the_graphs_do_not_use(astronaut):
    from cranio_export.nets import roi

    t = torch.from_numpy(np.ascontiguousarray(astronaut))
    inv = roi.invert_affine(torch.tensor([[[0.9, 0.3, -150], [-0.3, 0.9, -40]]]))
    for mode, aligned in (("zeros", False), ("reflection", False), ("reflection", True)):
        with pytest.raises(ValueError, match="padding_mode"):
            roi.sample_crops(t, inv, 64, mode, axis_aligned=aligned)


def test_prelu_rewrite_is_bitwise_prelu():
    """export_vision.prelu_as_relu_min: the same float32 values as ONNX Runtime's PRelu, for slopes
    below 0, in [0, 1] and above 1 (the landmarker has all three) and inputs of both signs and zero."""
    from onnx import TensorProto, helper, numpy_helper

    from cranio_export.nets.export_vision import prelu_as_relu_min

    slope = np.array([-1.6, -0.25, 0.0, 0.3, 1.0, 1.37], np.float32).reshape(6, 1, 1)
    g = helper.make_graph([helper.make_node("PRelu", ["x", "s"], ["y"])], "p",
                          [helper.make_tensor_value_info("x", TensorProto.FLOAT, [1, 6, 7, 9])],
                          [helper.make_tensor_value_info("y", TensorProto.FLOAT, [1, 6, 7, 9])],
                          [numpy_helper.from_array(slope, "s")])
    m = helper.make_model(g, opset_imports=[helper.make_opsetid("", 17)])
    x = (np.random.default_rng(0).normal(size=(1, 6, 7, 9)) * 100).astype(np.float32)
    x[0, :, 0, :3] = 0.0
    opts = ort.SessionOptions()
    opts.graph_optimization_level = ort.GraphOptimizationLevel.ORT_ENABLE_ALL
    ref = ort.InferenceSession(m.SerializeToString(), opts, providers=["CPUExecutionProvider"]).run(None, {"x": x})[0]
    m2 = prelu_as_relu_min(m)
    assert "PRelu" not in {n.op_type for n in m2.graph.node}
    got = ort.InferenceSession(m2.SerializeToString(), opts, providers=["CPUExecutionProvider"]).run(None, {"x": x})[0]
    assert np.array_equal(got, ref)


def test_pad_folding_is_bitwise_the_padded_conv():
    """export_vision.fold_pads_into_convs: an asymmetric zero Pad (TFLite SAME, stride 2) with a
    computed pads tensor folded into the Conv gives ONNX Runtime's outputs bit for bit; a Pad with a
    second consumer stays."""
    from onnx import TensorProto, helper, numpy_helper

    from cranio_export.nets.export_vision import fold_pads_into_convs

    rng = np.random.default_rng(1)
    w = numpy_helper.from_array(rng.normal(size=(8, 3, 3, 3)).astype(np.float32), "w")
    nodes = [helper.make_node("Constant", [], ["p0"], value=numpy_helper.from_array(np.array([0, 0, 0, 0, 0, 0, 1, 1], np.int64))),
             helper.make_node("Identity", ["p0"], ["pads"]),  # computed, as the torch export's Slice/Concat chain
             helper.make_node("Pad", ["x", "pads"], ["xp"], name="pad", mode="constant"),
             helper.make_node("Conv", ["xp", "w"], ["y"], name="conv", strides=[2, 2]),
             helper.make_node("Pad", ["x", "pads"], ["xq"], name="pad2", mode="constant"),
             helper.make_node("Conv", ["xq", "w"], ["z"], name="conv2", strides=[2, 2]),
             helper.make_node("Relu", ["xq"], ["r"], name="relu")]
    g = helper.make_graph(nodes, "p", [helper.make_tensor_value_info("image", TensorProto.FLOAT, [1, 3, 9, 11])],
                          [helper.make_tensor_value_info(o, TensorProto.FLOAT, None) for o in ("y", "z", "r")], [w])
    g.node[2].input[0] = g.node[4].input[0] = "image"
    m = helper.make_model(g, opset_imports=[helper.make_opsetid("", 17)])
    x = rng.normal(size=(1, 3, 9, 11)).astype(np.float32)
    opts = ort.SessionOptions()
    opts.graph_optimization_level = ort.GraphOptimizationLevel.ORT_ENABLE_ALL
    run = lambda mm: ort.InferenceSession(mm.SerializeToString(), opts, providers=["CPUExecutionProvider"]).run(None, {"image": x})  # noqa: E731
    ref = run(m)
    m2 = fold_pads_into_convs(m)
    assert [n.name for n in m2.graph.node if n.op_type == "Pad"] == ["pad2"]
    conv = next(n for n in m2.graph.node if n.name == "conv")
    assert conv.input[0] == "image" and list(next(a for a in conv.attribute if a.name == "pads").ints) == [0, 0, 1, 1]
    assert all(np.array_equal(a, b) for a, b in zip(run(m2), ref))


def test_prelu_as_depthwise_is_bitwise_prelu():
    """export_vision.prelu_as_depthwise: ONNX Runtime's outputs are PRelu's bit for bit (slopes below 0, in
    [0, 1] and above 1; inputs of both signs and zero), with the NCHWc layout active (a Conv before and
    after, 16 channels) and on a bare PRelu; a PRelu whose channels are not a multiple of the block stays."""
    from onnx import TensorProto, helper, numpy_helper

    from cranio_export.nets.export_vision import prelu_as_depthwise

    rng = np.random.default_rng(2)
    slope = np.concatenate([np.array([-1.6, -0.25, 0.0, 0.3, 1.0, 1.37], np.float32),
                            rng.normal(size=10).astype(np.float32)]).reshape(16, 1, 1)
    opts = ort.SessionOptions()
    opts.graph_optimization_level = ort.GraphOptimizationLevel.ORT_ENABLE_ALL
    run = lambda m, x: ort.InferenceSession(m.SerializeToString(), opts, providers=["CPUExecutionProvider"]).run(None, {"x": x})  # noqa: E731
    w1 = numpy_helper.from_array(rng.normal(size=(16, 16, 1, 1)).astype(np.float32), "w1")
    w2 = numpy_helper.from_array(rng.normal(size=(16, 1, 3, 3)).astype(np.float32), "w2")
    graphs = {
        "conv-prelu-conv": [helper.make_node("Conv", ["x", "w1"], ["c"]), helper.make_node("PRelu", ["c", "s"], ["p"]),
                            helper.make_node("Conv", ["p", "w2"], ["y"], group=16, pads=[1, 1, 1, 1]),
                            helper.make_node("Identity", ["p"], ["p_out"])],
        "prelu": [helper.make_node("PRelu", ["x", "s"], ["p_out"]), helper.make_node("Identity", ["p_out"], ["y"])],
    }
    x = (rng.normal(size=(1, 16, 9, 11)) * 100).astype(np.float32)
    x[0, :, 0, :3] = 0.0
    for name, nodes in graphs.items():
        g = helper.make_graph(nodes, name, [helper.make_tensor_value_info("x", TensorProto.FLOAT, [1, 16, 9, 11])],
                              [helper.make_tensor_value_info(o, TensorProto.FLOAT, None) for o in ("p_out", "y")],
                              [numpy_helper.from_array(slope, "s"), w1, w2])
        m = helper.make_model(g, opset_imports=[helper.make_opsetid("", 17)])
        ref = run(m, x)
        m2 = prelu_as_depthwise(m)
        assert "PRelu" not in {n.op_type for n in m2.graph.node}, name
        got = run(m2, x)
        prelu_out = ref[0] if name == "prelu" else None
        assert np.array_equal(got[0], ref[0]), f"{name}: PRelu output differs"
        if prelu_out is None:  # the Conv after it sums in NCHWc now, in a different order
            np.testing.assert_allclose(got[1], ref[1], rtol=1e-5, atol=1e-3)
    odd = helper.make_model(helper.make_graph(
        [helper.make_node("PRelu", ["x", "s"], ["y"])], "odd", [helper.make_tensor_value_info("x", TensorProto.FLOAT, [1, 6, 4, 4])],
        [helper.make_tensor_value_info("y", TensorProto.FLOAT, None)], [numpy_helper.from_array(slope[:6], "s")]),
        opset_imports=[helper.make_opsetid("", 17)])
    assert [n.op_type for n in prelu_as_depthwise(odd).graph.node] == ["PRelu"]


def _residual_chain(rng, channels=(24, 28, 32, 36)):
    """A BlazeFace-like ONNX graph: stem Conv + Relu, then blocks y = Relu(pw(dw(x)) + Pad_channels(x)) with
    the channel growths of `channels` (pads as a computed tensor, as the torch export writes them), an
    unaligned depthwise, a MaxPool residual, and a 2-filter head Conv read by a Transpose."""
    from onnx import TensorProto, helper, numpy_helper

    inits, nodes = [], []

    def const(name, arr):
        inits.append(numpy_helper.from_array(np.asarray(arr), name))
        return name

    c0 = channels[0]
    nodes += [helper.make_node("Conv", ["x", const("w0", rng.normal(size=(c0, 3, 3, 3)).astype(np.float32)),
                                        const("b0", rng.normal(size=c0).astype(np.float32))], ["s"], pads=[1, 1, 1, 1]),
              helper.make_node("Relu", ["s"], ["t0"])]
    t = "t0"
    for k, (cin, cout) in enumerate(zip(channels[:-1], channels[1:])):
        dw = const(f"dw{k}", (rng.normal(size=(cin, 1, 3, 3)) * 0.3).astype(np.float32))
        pw = const(f"pw{k}", (rng.normal(size=(cout, cin, 1, 1)) * 0.3).astype(np.float32))
        pb = const(f"pb{k}", rng.normal(size=cout).astype(np.float32))
        res = t
        if k == 1:  # a stride-2 block: MaxPool residual
            nodes.append(helper.make_node("MaxPool", [t], [f"mp{k}"], kernel_shape=[2, 2], strides=[2, 2]))
            res = f"mp{k}"
        nodes += [helper.make_node("Conv", [t, dw], [f"d{k}"], group=cin, pads=[1, 1, 1, 1] if k != 1 else [0, 0, 1, 1],
                                   strides=[2, 2] if k == 1 else [1, 1]),
                  helper.make_node("Conv", [f"d{k}", pw, pb], [f"c{k}"]),
                  helper.make_node("Constant", [], [f"pc{k}"], value=numpy_helper.from_array(
                      np.array([0, 0, 0, 0, 0, cout - cin, 0, 0], np.int64))),
                  helper.make_node("Identity", [f"pc{k}"], [f"pads{k}"]),
                  helper.make_node("Pad", [res, f"pads{k}"], [f"r{k}"], mode="constant"),
                  helper.make_node("Add", [f"r{k}", f"c{k}"], [f"a{k}"]),
                  helper.make_node("Relu", [f"a{k}"], [f"t{k + 1}"])]
        t = f"t{k + 1}"
    nodes += [helper.make_node("Conv", [t, const("wh", rng.normal(size=(2, channels[-1], 1, 1)).astype(np.float32))], ["h"]),
              helper.make_node("Transpose", ["h"], ["y"], perm=[0, 2, 3, 1])]
    g = helper.make_graph(nodes, "chain", [helper.make_tensor_value_info("x", TensorProto.FLOAT, [1, 3, 16, 16])],
                          [helper.make_tensor_value_info("y", TensorProto.FLOAT, None)], inits)
    return helper.make_model(g, opset_imports=[helper.make_opsetid("", 17)])


@pytest.mark.parametrize("channels", [(24, 28, 32, 36), (16, 32, 64, 72), (24, 28, 40, 42)])
def test_channel_alignment_and_concat_keep_the_values(channels):
    """export_vision.align_channels + channel_pads_as_concat on BlazeFace-like residual blocks (unaligned
    widths, channel-padded and MaxPool residuals, a narrow head): the same outputs as the original graph
    up to float summation order, no Pad left, and every Conv in ONNX Runtime's NCHWc layout."""
    import tempfile

    from cranio_export.nets.export_vision import NCHWC_BLOCK, align_channels, channel_pads_as_concat

    rng = np.random.default_rng(3)
    m = _residual_chain(rng, channels)
    x = rng.normal(size=(1, 3, 16, 16)).astype(np.float32)
    opts = ort.SessionOptions()
    opts.graph_optimization_level = ort.GraphOptimizationLevel.ORT_ENABLE_ALL
    opts.log_severity_level = 3
    ref = ort.InferenceSession(m.SerializeToString(), opts, providers=["CPUExecutionProvider"]).run(None, {"x": x})[0]
    m2 = channel_pads_as_concat(align_channels(m))
    assert "Pad" not in {n.op_type for n in m2.graph.node}
    with tempfile.TemporaryDirectory() as tmp:
        opts.optimized_model_filepath = str(Path(tmp) / "opt.onnx")
        got = ort.InferenceSession(m2.SerializeToString(), opts, providers=["CPUExecutionProvider"]).run(None, {"x": x})[0]
        opt = onnx.load(opts.optimized_model_filepath)
    assert got.shape == ref.shape
    np.testing.assert_allclose(got, ref, rtol=1e-5, atol=1e-4 * np.abs(ref).max())
    inits = {i.name: list(i.dims) for i in opt.graph.initializer}
    nchwc = [n for n in opt.graph.node if n.domain == "com.microsoft.nchwc" and n.op_type == "Conv"]
    if min((inits[n.input[1]][0] for n in nchwc if n.input[1] in inits), default=0) == NCHWC_BLOCK:
        assert all(n.domain == "com.microsoft.nchwc" for n in opt.graph.node if n.op_type in ("Conv", "FusedConv"))
        assert "ReorderInput" not in {n.op_type for n in opt.graph.node}
