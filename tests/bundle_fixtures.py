"""TEST FIXTURES ONLY: a small, structurally valid cranio bundle made of tiny ONNX graphs.

These graphs follow docs/contract.md exactly (tensor names, dtypes, shapes, manifest schema v1) but
compute simple closed-form stand-ins, so the loader, validator, tamper checks, predictor plumbing,
mesh writers and CLI can be tested on a clean clone in milliseconds without the real models:

- detector: three fixed boxes at fractions of the image size with scores 0.9/0.8/0.7, multiplied by
  min(1, mean brightness / 16) (a black image has no face), filtered by ``score_threshold`` in-graph;
  ROIs map each box onto the 192x192 crop.
- landmarker: a fixed 468-point template in crop pixels mapped back through the ROI; presence 0.97.
- face_fit: translation = landmark centroid, scale = RMS spread / template RMS, rotation = frontal,
  shape/expression/jaw = fixed linear maps of the normalised landmarks.
- face_decoder, skull_regressor, skull_decoder: linear maps (mean + basis @ coefficients).
- skull mesh: four UV-ellipsoids, one per part (cranium, mandible, upper/lower teeth).

Nothing here is a model of anything; the real models are tested in tests/test_runtime_e2e.py on the
committed default bundle. Needs the ``onnx`` package (dev/export environment).
"""
from __future__ import annotations

import hashlib
import json
import shutil
import zipfile
from pathlib import Path
from typing import Dict, Optional

import numpy as np
import onnx
from onnx import TensorProto, helper, numpy_helper

OPSET = 17
K_SHAPE, K_EXPR, N_COEFFS = 10, 4, 50
PART_NAMES = ["cranium", "mandible", "upper_teeth", "lower_teeth"]
F32, U8 = TensorProto.FLOAT, TensorProto.UINT8


def _const(name: str, arr) -> onnx.TensorProto:
    return numpy_helper.from_array(np.asarray(arr), name)


def _model(name: str, nodes, inputs, outputs, inits, desc: str) -> bytes:
    graph = helper.make_graph(nodes, name, inputs, outputs, inits)
    m = helper.make_model(graph, opset_imports=[helper.make_opsetid("", OPSET)], producer_name="cranio-test-fixture")
    m.ir_version = 8
    helper.set_model_props(m, {"name": name, "version": "0.0.1-fixture", "description": desc,
                               "inputs": "see docs/contract.md", "license": "Apache-2.0",
                               "credit": "cranio test fixture (not a real model)"})
    onnx.checker.check_model(m)
    return m.SerializeToString()


# -- geometry -----------------------------------------------------------------------------------

def ellipsoid(centre, radii, n_lat: int = 6, n_lon: int = 8):
    """UV ellipsoid, outward-facing triangles."""
    verts = [(0.0, 1.0, 0.0)]
    for i in range(1, n_lat):
        th = np.pi * i / n_lat
        for j in range(n_lon):
            ph = 2 * np.pi * j / n_lon
            verts.append((np.sin(th) * np.cos(ph), np.cos(th), np.sin(th) * np.sin(ph)))
    verts.append((0.0, -1.0, 0.0))
    v = np.asarray(verts) * np.asarray(radii) + np.asarray(centre)
    faces = []
    bottom = len(verts) - 1
    for j in range(n_lon):
        faces.append((0, 1 + (j + 1) % n_lon, 1 + j))
    for i in range(n_lat - 2):
        a0, b0 = 1 + i * n_lon, 1 + (i + 1) * n_lon
        for j in range(n_lon):
            j1 = (j + 1) % n_lon
            faces.append((a0 + j, a0 + j1, b0 + j))
            faces.append((a0 + j1, b0 + j1, b0 + j))
    last = 1 + (n_lat - 2) * n_lon
    for j in range(n_lon):
        faces.append((bottom, last + j, last + (j + 1) % n_lon))
    return v.astype(np.float32), np.asarray(faces, np.uint32)


def skull_template():
    specs = [((0, 40, -10), (70, 60, 90)), ((0, -60, 60), (45, 15, 30)),
             ((0, -35, 75), (20, 5, 10)), ((0, -45, 72), (18, 5, 9))]
    vs, fs, ps, off = [], [], [], 0
    for label, (c, r) in enumerate(specs):
        v, f = ellipsoid(c, r)
        vs.append(v); fs.append(f + off); ps.append(np.full(len(v), label, np.uint8)); off += len(v)
    return np.concatenate(vs), np.concatenate(fs).astype(np.uint32), np.concatenate(ps)


def _face_uv():
    rng = np.random.default_rng(0)
    return rng.uniform(-1, 1, 468), rng.uniform(-1, 1, 468)


def face_template() -> np.ndarray:
    """468 points on the front of an ellipsoid, mm, head frame (deterministic)."""
    u, w = _face_uv()
    x, y = 70 * u, 20 + 70 * w
    z = 60 + 40 * np.sqrt(np.clip(1 - u ** 2 * 0.7 - w ** 2 * 0.7, 0, 1))
    return np.stack([x, y, z], 1).astype(np.float32)


def face_faces() -> np.ndarray:
    """Delaunay triangulation of the template's (u, w) parameters: a proper surface for scan tests."""
    from scipy.spatial import Delaunay
    u, w = _face_uv()
    t = Delaunay(np.stack([u, w], 1)).simplices.astype(np.uint32)
    return t


def face_basis(n: int, seed: int) -> np.ndarray:
    """Smooth displacement fields of a few mm, like a real shape basis (no constant/linear terms, which a
    rigid/similarity placement could absorb)."""
    rng = np.random.default_rng(seed)
    u, w = _face_uv()
    feats = np.stack([u * w, u ** 2, w ** 2, u ** 2 * w, u * w ** 2, u ** 3, w ** 3, np.cos(2 * u) * w], 1)
    out = np.empty((n, 468, 3), np.float32)
    for k in range(n):
        out[k] = feats @ rng.normal(0, 1.5, (feats.shape[1], 3))
    return out


# -- graphs -------------------------------------------------------------------------------------

def detector_model() -> bytes:
    box_frac = np.array([[0.30, 0.25, 0.70, 0.75], [0.02, 0.02, 0.22, 0.30], [0.75, 0.60, 0.97, 0.95]], np.float32)
    kp = np.array([[0.35, 0.4], [0.65, 0.4], [0.5, 0.55], [0.5, 0.7], [0.2, 0.45], [0.8, 0.45]], np.float32)
    kp_frac = box_frac[:, None, :2] + kp[None] * (box_frac[:, None, 2:] - box_frac[:, None, :2])
    nodes = [
        helper.make_node("Cast", ["image"], ["img_f"], to=F32),
        helper.make_node("ReduceMean", ["img_f"], ["mean"], keepdims=0),
        helper.make_node("Div", ["mean", "c16"], ["m16"]),
        helper.make_node("Min", ["m16", "one"], ["bright"]),
        helper.make_node("Mul", ["base_scores", "bright"], ["scores_all"]),
        helper.make_node("Shape", ["image"], ["shp"]),
        helper.make_node("Cast", ["shp"], ["shp_f"], to=F32),
        helper.make_node("Gather", ["shp_f", "idx_wh"], ["wh"], axis=0),
        helper.make_node("Concat", ["wh", "wh"], ["whwh"], axis=0),
        helper.make_node("Mul", ["box_frac", "whwh"], ["boxes_all"]),
        helper.make_node("Mul", ["kp_frac", "wh"], ["kp_all"]),
        helper.make_node("Slice", ["boxes_all", "s0", "s1", "ax1"], ["x0"]),
        helper.make_node("Slice", ["boxes_all", "s1", "s2", "ax1"], ["y0"]),
        helper.make_node("Slice", ["boxes_all", "s2", "s3", "ax1"], ["x1"]),
        helper.make_node("Slice", ["boxes_all", "s3", "s4", "ax1"], ["y1"]),
        helper.make_node("Sub", ["x1", "x0"], ["bw"]),
        helper.make_node("Sub", ["y1", "y0"], ["bh"]),
        helper.make_node("Div", ["c192", "bw"], ["ra"]),
        helper.make_node("Div", ["c192", "bh"], ["re"]),
        helper.make_node("Mul", ["x0", "ra"], ["x0a"]), helper.make_node("Neg", ["x0a"], ["rc"]),
        helper.make_node("Mul", ["y0", "re"], ["y0e"]), helper.make_node("Neg", ["y0e"], ["rf"]),
        helper.make_node("Mul", ["ra", "zero"], ["rz"]),
        helper.make_node("Concat", ["ra", "rz", "rc", "rz", "re", "rf"], ["roi6"], axis=1),
        helper.make_node("Reshape", ["roi6", "roi_shape"], ["rois_all"]),
        helper.make_node("GreaterOrEqual", ["scores_all", "score_threshold"], ["keep"]),
        helper.make_node("NonZero", ["keep"], ["nz"]),
        helper.make_node("Reshape", ["nz", "minus1"], ["idx"]),
        helper.make_node("Gather", ["boxes_all", "idx"], ["boxes"], axis=0),
        helper.make_node("Gather", ["kp_all", "idx"], ["keypoints"], axis=0),
        helper.make_node("Gather", ["scores_all", "idx"], ["scores"], axis=0),
        helper.make_node("Gather", ["rois_all", "idx"], ["rois"], axis=0),
    ]
    inits = [_const("c16", np.float32(16)), _const("one", np.float32(1)), _const("zero", np.float32(0)),
             _const("c192", np.float32(192)), _const("base_scores", np.array([0.9, 0.8, 0.7], np.float32)),
             _const("idx_wh", np.array([1, 0], np.int64)), _const("box_frac", box_frac), _const("kp_frac", kp_frac),
             _const("roi_shape", np.array([-1, 2, 3], np.int64)), _const("minus1", np.array([-1], np.int64)),
             _const("ax1", np.array([1], np.int64))] + [_const(f"s{i}", np.array([i], np.int64)) for i in range(5)]
    return _model("detector", nodes,
                  [helper.make_tensor_value_info("image", U8, ["H", "W", 3]),
                   helper.make_tensor_value_info("score_threshold", F32, [1])],
                  [helper.make_tensor_value_info("boxes", F32, ["N", 4]),
                   helper.make_tensor_value_info("keypoints", F32, ["N", 6, 2]),
                   helper.make_tensor_value_info("scores", F32, ["N"]),
                   helper.make_tensor_value_info("rois", F32, ["N", 2, 3])],
                  inits, "TEST FIXTURE detector: fixed boxes scaled by image size and brightness")


def crop_template() -> np.ndarray:
    f = face_template()
    return np.stack([96 + 1.2 * f[:, 0], 96 - 1.2 * (f[:, 1] - 20), -1.2 * f[:, 2]], 1).astype(np.float32)


def landmarker_model() -> bytes:
    t = crop_template()
    nodes = [
        helper.make_node("Reshape", ["rois", "r6"], ["flat"]),
        helper.make_node("Slice", ["flat", "s0", "s1", "ax1"], ["a"]),
        helper.make_node("Slice", ["flat", "s2", "s3", "ax1"], ["c"]),
        helper.make_node("Slice", ["flat", "s4", "s5", "ax1"], ["e"]),
        helper.make_node("Slice", ["flat", "s5", "s6", "ax1"], ["f"]),
        helper.make_node("Sub", ["tu", "c"], ["uc"]), helper.make_node("Div", ["uc", "a"], ["x"]),
        helper.make_node("Sub", ["tv", "f"], ["vf"]), helper.make_node("Div", ["vf", "e"], ["y"]),
        helper.make_node("Div", ["tz", "a"], ["z"]),
        helper.make_node("Unsqueeze", ["x", "ax2"], ["x3"]), helper.make_node("Unsqueeze", ["y", "ax2"], ["y3"]),
        helper.make_node("Unsqueeze", ["z", "ax2"], ["z3"]),
        helper.make_node("Concat", ["x3", "y3", "z3"], ["landmarks"], axis=2),
        helper.make_node("Mul", ["a", "zero"], ["a0"]), helper.make_node("Add", ["a0", "pres"], ["p1"]),
        helper.make_node("Reshape", ["p1", "minus1"], ["presence"]),
    ]
    inits = [_const("r6", np.array([-1, 6], np.int64)), _const("ax1", np.array([1], np.int64)),
             _const("ax2", np.array([2], np.int64)), _const("minus1", np.array([-1], np.int64)),
             _const("tu", t[None, :, 0]), _const("tv", t[None, :, 1]), _const("tz", t[None, :, 2]),
             _const("zero", np.float32(0)), _const("pres", np.float32(0.97))] + \
            [_const(f"s{i}", np.array([i], np.int64)) for i in range(7)]
    return _model("landmarker", nodes,
                  [helper.make_tensor_value_info("image", U8, ["H", "W", 3]),
                   helper.make_tensor_value_info("rois", F32, ["N", 2, 3])],
                  [helper.make_tensor_value_info("landmarks", F32, ["N", 468, 3]),
                   helper.make_tensor_value_info("presence", F32, ["N"])],
                  inits, "TEST FIXTURE landmarker: template mapped through the ROI")


def face_fit_model() -> bytes:
    rng = np.random.default_rng(1)
    f = face_template()
    rms_mm = float(np.sqrt(np.mean((f - f.mean(0)) ** 2)))
    nodes = [
        helper.make_node("ReduceMean", ["landmarks"], ["centre"], axes=[1], keepdims=1),
        helper.make_node("Sub", ["landmarks", "centre"], ["d"]),
        helper.make_node("Mul", ["d", "d"], ["sq"]),
        helper.make_node("ReduceMean", ["sq"], ["msq"], axes=[1, 2], keepdims=1),
        helper.make_node("Sqrt", ["msq"], ["rms"]),
        helper.make_node("Div", ["d", "rms"], ["dn"]),
        helper.make_node("Reshape", ["dn", "flat_shape"], ["flat"]),
        helper.make_node("MatMul", ["flat", "ws"], ["shape"]),
        helper.make_node("MatMul", ["flat", "we"], ["expression"]),
        helper.make_node("MatMul", ["flat", "wj"], ["jaw"]),
        helper.make_node("Reshape", ["rms", "n1"], ["rms1"]),
        helper.make_node("Div", ["rms1", "rms_mm"], ["scale"]),
        helper.make_node("Mul", ["scale", "zero3"], ["z3"]),
        helper.make_node("Add", ["z3", "frontal"], ["rotation"]),
        helper.make_node("Reshape", ["centre", "n3"], ["translation"]),
    ]
    inits = [_const("flat_shape", np.array([-1, 468 * 3], np.int64)), _const("n1", np.array([-1, 1], np.int64)),
             _const("n3", np.array([-1, 3], np.int64)),
             _const("ws", (rng.standard_normal((1404, K_SHAPE)) * 0.02).astype(np.float32)),
             _const("we", (rng.standard_normal((1404, K_EXPR)) * 0.02).astype(np.float32)),
             _const("wj", (rng.standard_normal((1404, 1)) * 0.002).astype(np.float32)),
             _const("rms_mm", np.float32(rms_mm)), _const("zero3", np.zeros((1, 3), np.float32)),
             _const("frontal", np.array([[np.pi, 0, 0]], np.float32))]
    return _model("face_fit", nodes, [helper.make_tensor_value_info("landmarks", F32, ["N", 468, 3])],
                  [helper.make_tensor_value_info("shape", F32, ["N", K_SHAPE]),
                   helper.make_tensor_value_info("expression", F32, ["N", K_EXPR]),
                   helper.make_tensor_value_info("jaw", F32, ["N", 1]),
                   helper.make_tensor_value_info("rotation", F32, ["N", 3]),
                   helper.make_tensor_value_info("translation", F32, ["N", 3]),
                   helper.make_tensor_value_info("scale", F32, ["N", 1])],
                  inits, "TEST FIXTURE face fit: centroid/RMS pose and linear parameter maps")


def _linear_decoder(name: str, in_names, in_dims, out_name: str, nverts: int, mean: np.ndarray,
                    seed: int, desc: str) -> bytes:
    rng = np.random.default_rng(seed)
    nodes, inits, terms = [], [_const("mean", mean.reshape(1, -1).astype(np.float32)),
                               _const("vshape", np.array([-1, nverts, 3], np.int64))], []
    for n, d in zip(in_names, in_dims):
        inits.append(_const(f"B_{n}", (rng.standard_normal((d, nverts * 3)) * 0.5).astype(np.float32)))
        nodes.append(helper.make_node("MatMul", [n, f"B_{n}"], [f"t_{n}"]))
        terms.append(f"t_{n}")
    acc = "mean"
    for i, t in enumerate(terms):
        nodes.append(helper.make_node("Add", [acc, t], [f"acc{i}"]))
        acc = f"acc{i}"
    nodes.append(helper.make_node("Reshape", [acc, "vshape"], [out_name]))
    return _model(name, nodes, [helper.make_tensor_value_info(n, F32, ["N", d]) for n, d in zip(in_names, in_dims)],
                  [helper.make_tensor_value_info(out_name, F32, ["N", nverts, 3])], inits, desc)


def skull_regressor_model() -> bytes:
    rng = np.random.default_rng(2)
    nodes = [helper.make_node("Concat", ["shape", "sex"], ["x"], axis=1),
             helper.make_node("MatMul", ["x", "w"], ["xw"]),
             helper.make_node("Add", ["xw", "b"], ["skull_coeffs"])]
    inits = [_const("w", (rng.standard_normal((K_SHAPE + 1, N_COEFFS)) * 0.3).astype(np.float32)),
             _const("b", (rng.standard_normal((1, N_COEFFS)) * 0.1).astype(np.float32))]
    return _model("skull_regressor", nodes,
                  [helper.make_tensor_value_info("shape", F32, ["N", K_SHAPE]),
                   helper.make_tensor_value_info("sex", F32, ["N", 1])],
                  [helper.make_tensor_value_info("skull_coeffs", F32, ["N", N_COEFFS])],
                  inits, "TEST FIXTURE skull regressor: linear map")


# -- bundle -------------------------------------------------------------------------------------

def _t(name, dtype, shape):
    return {"name": name, "dtype": dtype, "shape": shape}


def model_io(nv: int) -> Dict[str, dict]:
    """Manifest inputs/outputs per model, as the contract fixes them."""
    det = {"inputs": [_t("image", "uint8", ["H", "W", 3]), _t("score_threshold", "float32", [1])],
           "outputs": [_t("boxes", "float32", ["N", 4]), _t("keypoints", "float32", ["N", 6, 2]),
                       _t("scores", "float32", ["N"]), _t("rois", "float32", ["N", 2, 3])]}
    return {
        "detector": det, "detector_full": det,
        "landmarker": {"inputs": [_t("image", "uint8", ["H", "W", 3]), _t("rois", "float32", ["N", 2, 3])],
                       "outputs": [_t("landmarks", "float32", ["N", 468, 3]), _t("presence", "float32", ["N"])]},
        "face_fit": {"inputs": [_t("landmarks", "float32", ["N", 468, 3])],
                     "outputs": [_t("shape", "float32", ["N", K_SHAPE]), _t("expression", "float32", ["N", K_EXPR]),
                                 _t("jaw", "float32", ["N", 1]), _t("rotation", "float32", ["N", 3]),
                                 _t("translation", "float32", ["N", 3]), _t("scale", "float32", ["N", 1])]},
        "face_decoder": {"inputs": [_t("shape", "float32", ["N", K_SHAPE]), _t("expression", "float32", ["N", K_EXPR]),
                                    _t("jaw", "float32", ["N", 1])],
                         "outputs": [_t("vertices", "float32", ["N", 468, 3])]},
        "skull_regressor": {"inputs": [_t("shape", "float32", ["N", K_SHAPE]), _t("sex", "float32", ["N", 1])],
                            "outputs": [_t("skull_coeffs", "float32", ["N", N_COEFFS])]},
        "skull_decoder": {"inputs": [_t("skull_coeffs", "float32", ["N", N_COEFFS]), _t("jaw", "float32", ["N", 1])],
                          "outputs": [_t("vertices", "float32", ["N", nv, 3])]},
    }


def build_fixture_bundle(out_dir, *, as_zip: bool = False, detector_onnx: Optional[Path] = None,
                         landmarker_onnx: Optional[Path] = None, detector_full_onnx: Optional[Path] = None) -> Path:
    """Write the fixture bundle to ``out_dir`` (a directory; or ``out_dir``.zip when ``as_zip``).

    ``detector_onnx`` / ``landmarker_onnx`` / ``detector_full_onnx`` substitute real model files (used
    to run the real vision models through the runtime before the real default bundle exists).
    """
    out = Path(out_dir)
    if out.exists():
        shutil.rmtree(out)
    out.mkdir(parents=True)
    sv, sf, sp = skull_template()
    nv = len(sv)
    fm = face_template()
    det = detector_model()
    blobs = {
        "detector.onnx": Path(detector_onnx).read_bytes() if detector_onnx else det,
        "detector_full.onnx": Path(detector_full_onnx).read_bytes() if detector_full_onnx else det,
        "landmarker.onnx": Path(landmarker_onnx).read_bytes() if landmarker_onnx else landmarker_model(),
        "face_fit.onnx": face_fit_model(),
        "face_decoder.onnx": _linear_decoder("face_decoder", ["shape", "expression", "jaw"], [K_SHAPE, K_EXPR, 1],
                                             "vertices", 468, fm, 4, "TEST FIXTURE face decoder: linear"),
        "skull_regressor.onnx": skull_regressor_model(),
        "skull_decoder.onnx": _linear_decoder("skull_decoder", ["skull_coeffs", "jaw"], [N_COEFFS, 1], "vertices",
                                              nv, sv, 5, "TEST FIXTURE skull decoder: linear"),
    }
    arrays = {
        "skull_faces": ("skull_faces.u32", sf.astype("<u4"), "uint32"),
        "skull_parts": ("skull_parts.u8", sp.astype(np.uint8), "uint8"),
        "face_faces": ("face_faces.u32", face_faces().astype("<u4"), "uint32"),
        "face_flip": ("face_flip.u32", np.arange(468).astype("<u4"), "uint32"),
        "face_mean": ("face_mean.f32", fm.astype("<f4"), "float32"),
        "face_shape_basis": ("face_shape_basis.f32", face_basis(K_SHAPE, 11).astype("<f4"), "float32"),
        "face_expression_basis": ("face_expression_basis.f32", face_basis(K_EXPR, 12).astype("<f4"), "float32"),
        "face_jaw_weights": ("face_jaw_weights.f32", np.clip(-_face_uv()[1], 0, 1).astype("<f4"), "float32"),
        "jaw_hinge": ("jaw_hinge.f32", np.array([[0, -20, -10], [1, 0, 0]], "<f4"), "float32"),
    }
    for key, (fname, arr, _) in arrays.items():
        blobs[fname] = arr.tobytes()
    for fname, b in blobs.items():
        (out / fname).write_bytes(b)
    io = model_io(nv)
    manifest = {
        "schema": "cranio.bundle", "schema_version": 1, "name": "test-fixture", "version": "0.0.1",
        "description": "TEST FIXTURE bundle of tiny closed-form ONNX graphs (tests/bundle_fixtures.py); not a model",
        "units": "mm",
        "head_frame": {"origin": "midpoint of porions", "x": "subject's left", "y": "superior", "z": "anterior",
                       "reference_plane": "Frankfurt horizontal = y=0"},
        "camera_frame": "opencv", "landmark_scheme": "mediapipe_face_mesh_468",
        "num_shape": K_SHAPE, "num_expression": K_EXPR, "num_skull_coeffs": N_COEFFS, "num_skull_vertices": nv,
        "part_names": PART_NAMES,
        "thresholds": {"detection_score": 0.5, "nms_iou": 0.3, "presence": 0.5},
        "files": [{"path": n, "sha256": hashlib.sha256(b).hexdigest(), "bytes": len(b)} for n, b in sorted(blobs.items())],
        "models": {k: {"file": f"{k}.onnx", **io[k]} for k in io},
        "arrays": {k: {"file": f, "dtype": dt, "shape": list(a.shape)} for k, (f, a, dt) in arrays.items()},
        "licenses": [{"component": "test fixture", "files": sorted(blobs), "license": "Apache-2.0",
                      "credit": "cranio tests", "url": "https://example.invalid/cranio"}],
    }
    (out / "manifest.json").write_text(json.dumps(manifest, indent=1))
    if as_zip:
        zpath = out.with_suffix(".zip")
        with zipfile.ZipFile(zpath, "w", zipfile.ZIP_DEFLATED) as zf:
            for p in sorted(out.iterdir()):
                zf.write(p, p.name)
        return zpath
    return out


def rewrite_manifest(bundle_dir: Path, edit) -> None:
    """Apply ``edit(manifest_dict)`` in place (for tamper tests)."""
    mp = Path(bundle_dir) / "manifest.json"
    m = json.loads(mp.read_text())
    edit(m)
    mp.write_text(json.dumps(m, indent=1))


def refresh_checksum(bundle_dir: Path, rel: str) -> None:
    """Update one file's sha256/bytes in the manifest after changing it (to test checks past the checksum)."""
    b = (Path(bundle_dir) / rel).read_bytes()

    def edit(m):
        for f in m["files"]:
            if f["path"] == rel:
                f["sha256"], f["bytes"] = hashlib.sha256(b).hexdigest(), len(b)
    rewrite_manifest(bundle_dir, edit)


def face_image(width: int = 640, height: int = 480) -> np.ndarray:
    """A mid-grey RGB image (bright enough for the fixture detector to 'see' its faces)."""
    rng = np.random.default_rng(7)
    return (100 + rng.integers(0, 50, (height, width, 3))).astype(np.uint8)
