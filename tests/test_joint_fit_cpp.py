"""The C++ runtime's joint multi-view fit (cpp_runtime/src/joint_fit.cc, issue #15 item 3) against the Python
runtime's (cranio/joint_fit.py):

* the fit itself where it is ACCEPTED: synthetic perspective views of a known face-model shape with
  landmarker-like noise and face_fit-like starts, fitted by both (the C++ side through the gtest
  JointFit.FixtureFromPytest on a fixture file written here), compared within the parity tolerance;
* the whole chain on the real fixture photos (tests/test_person_bundle.py's): both CLIs with
  ``--same-person --joint`` run the fit, reject it (its Mahalanobis² is far above 200 on real photos,
  benchmarks/results/multiview.md) and keep the mean, with the same numbers; the C ABI's
  cranio_predict_person_joint says the same.
"""
from __future__ import annotations

import ctypes
import json
import os
import subprocess
from pathlib import Path

import cv2
import numpy as np
import pytest

import cranio
from cranio.face import rotation_matrix
from cranio.joint_fit import JOINT, default_focal_px, joint_distance, joint_fit
from cranio.person import PersonModel
from cranio.scan_fit import rotation_vector
from person_support import assert_close_docs, write_person_photos

REPO = Path(__file__).resolve().parents[1]
DEFAULT = REPO / "sdk" / "cranio" / "models" / "default"
pytestmark = pytest.mark.cpp


def _face_model(bundle: Path):
    a = cranio.Bundle.load(bundle).arrays
    return {"mean": a["face_mean"], "shape_basis": a["face_shape_basis"], "expression_basis": a["face_expression_basis"],
            "jaw_weights": a["face_jaw_weights"], "jaw_hinge": a["jaw_hinge"]}


def _synthetic_views(model, seed=3, noise_px=0.7, shared_start=False):
    """Three photos (yaw -25, 0, +30 degrees) of one known shape through pinhole cameras of the default focal
    length (joint_fit.py's observation model), landmarks with noise, and face_fit-like starts off in every
    parameter (shared_start: their shapes off mostly by one shared error, as face_fit's are, so that the view
    test keeps all three); every number float32 as the runtime's landmarks and face_params are."""
    rng = np.random.default_rng(seed)
    mean, sb, eb = (np.asarray(model[k], np.float64) for k in ("mean", "shape_basis", "expression_basis"))
    jw = np.asarray(model["jaw_weights"], np.float64)
    hinge, axis = np.asarray(model["jaw_hinge"], np.float64)
    k, e = sb.shape[0], eb.shape[0]
    truth = rng.normal(0, 0.8, k)
    shared = rng.normal(0, 0.4, k) if shared_start else None
    front = np.diag([1.0, -1.0, -1.0])  # head -> camera of a frontal face (face.py Pose)
    landmarks, inits, sizes = [], [], []
    for v, (yaw, (w, h)) in enumerate(zip((-25.0, 0.0, 30.0), ((640, 480), (720, 960), (800, 600)))):
        expr, jaw = rng.normal(0, 0.15, e), 0.04 * v
        rot = front @ rotation_matrix(np.radians([4.0 - 3 * v, yaw, 2.0 * v]))
        scale, t = 2.2 + 0.3 * v, np.array([w / 2 + 15.0 * v, h / 2 - 10.0, 0.0])
        v0 = mean + np.tensordot(truth, sb, 1) + np.tensordot(expr, eb, 1)
        rj = rotation_matrix(axis * jaw)
        vert = v0 + jw[:, None] * ((v0 - hinge) @ rj.T + hinge - v0)
        cam = scale * vert @ rot.T + t - np.array([w / 2, h / 2, 0.0])
        den = 1.0 + cam[:, 2] / default_focal_px(w, h)
        lm = np.stack([cam[:, 0] / den + w / 2, cam[:, 1] / den + h / 2, cam[:, 2]], 1) + rng.normal(0, noise_px, cam.shape)
        landmarks.append(lm.astype(np.float32))
        start_rot = rotation_matrix(rng.normal(0, 0.03, 3)) @ rot
        start = truth + shared + rng.normal(0, 0.03, k) if shared_start else truth + rng.normal(0, 0.4, k)
        inits.append({"shape": start.astype(np.float32),
                      "expression": (expr + rng.normal(0, 0.1, e)).astype(np.float32),
                      "jaw": np.array([jaw + 0.02], np.float32),
                      "rotation": rotation_vector(start_rot).astype(np.float32),
                      "translation": (t + np.array([3.0, -2.0, 5.0])).astype(np.float32),
                      "scale": np.array([scale * 1.04], np.float32)})
        sizes.append((w, h))
    return truth, landmarks, inits, sizes


def _cpp_joint_fit(tmp_path: Path, bundle: Path, landmarks, inits, sizes) -> dict:
    """The C++ JointFit of these inputs with the bundle's face model, through the gtest entry point."""
    from cpp_support import build

    # JSON has no NaN: a dropped landmark is null
    views = [{"landmarks": [None if np.isnan(x) else x for x in np.asarray(lm, np.float64).ravel().tolist()],
              "width": float(w), "height": float(h),
              **{k: np.asarray(i[k], np.float64).ravel().tolist() for k in ("shape", "expression", "rotation",
                                                                             "translation")},
              "jaw": float(np.ravel(i["jaw"])[0]), "scale": float(np.ravel(i["scale"])[0])}
             for lm, i, (w, h) in zip(landmarks, inits, sizes)]
    fixture, out = tmp_path / "joint_in.json", tmp_path / "joint_out.json"
    fixture.write_text(json.dumps({"bundle": str(bundle), "views": views}))
    r = subprocess.run([str(build() / "cranio_tests"), "--gtest_filter=JointFit.FixtureFromPytest"], capture_output=True,
                       text=True, timeout=600,
                       env={**os.environ, "CRANIO_JOINT_FIXTURE": str(fixture), "CRANIO_JOINT_OUT": str(out)})
    assert r.returncode == 0 and "[  PASSED  ] 1 test" in r.stdout, r.stdout[-3000:] + r.stderr[-3000:]
    return json.loads(out.read_text())


def _compare_fits(py, cpp) -> dict:
    """Max differences of the two fits; asserts the parity tolerance (shape 1e-4, the rest rel 1e-6 / abs 1e-5)."""
    diffs = {"shape": float(np.abs(np.asarray(cpp["shape"]) - py.shape).max())}
    assert diffs["shape"] <= 1e-4, diffs
    assert cpp["iterations"] == py.iterations
    for key in ("jaw", "scale", "focal_px", "noise_px", "expression", "rotation", "translation"):
        a = np.asarray(getattr(py, key), np.float64).reshape(len(cpp[key]), -1)
        b = np.asarray(cpp[key], np.float64).reshape(a.shape)
        diffs[key] = float(np.abs(a - b).max())
        np.testing.assert_allclose(b, a, rtol=1e-6, atol=1e-5, err_msg=key)
    return diffs


def test_joint_fit_matches_python_where_it_is_accepted(tmp_path):
    """Synthetic views of a known shape: the joint fit recovers it better than the starts' mean, its distance
    from that mean is within the runtime's gate (the accepted path), and C++ gives Python's numbers."""
    model = _face_model(DEFAULT)
    truth, landmarks, inits, sizes = _synthetic_views(model)
    py = joint_fit(model, landmarks, inits, sizes)
    start = np.mean([np.asarray(i["shape"], np.float64) for i in inits], 0)
    assert np.abs(py.shape - truth).max() < 0.5 * np.abs(start - truth).max()  # the fit did something real
    yaws = [abs(float(np.degrees(np.arctan2(*(np.diag([1.0, -1.0, -1.0]) @ rotation_matrix(i["rotation"]))[[0, 2], 2]))))
            for i in inits]
    d2 = joint_distance(PersonModel.for_bundle(cranio.Bundle.load(DEFAULT)), py.shape, start, yaws)
    assert d2 <= JOINT["max_d2"], d2
    cpp = _cpp_joint_fit(tmp_path, DEFAULT, landmarks, inits, sizes)
    diffs = _compare_fits(py, cpp)
    print("joint fit C++ vs Python, max |difference|:", diffs, "iterations", py.iterations, "d2", d2)


def test_joint_fit_drops_nan_landmarks_alike(tmp_path):
    """NaN landmarks (dropped by both) and a missing eye corner (the noise floor's inter-ocular distance falls
    back to 1 px): the same numbers."""
    model = _face_model(DEFAULT)
    _, landmarks, inits, sizes = _synthetic_views(model, seed=11, noise_px=1.5)
    landmarks[0][[5, 77, 300]] = np.nan
    landmarks[1][263, 1] = np.nan
    py = joint_fit(model, landmarks, inits, sizes)
    cpp = _cpp_joint_fit(tmp_path, DEFAULT, landmarks, inits, sizes)
    _compare_fits(py, cpp)


def _bundle_with_joint_ratio(tmp_path: Path, ratio=(1.0, 0.9, 0.62, 0.55, 0.52, 0.5), name="bundle") -> Path:
    """A scratch copy of the default bundle carrying person_joint_fit_sd_ratio = ``ratio`` (by default other
    numbers than person_fit_sd_ratio's, so that which one an accepted joint fit uses shows in skull_sd_mm)."""
    import hashlib
    import shutil

    out = tmp_path / name
    shutil.copytree(DEFAULT, out)
    man = json.loads((out / "manifest.json").read_text())
    man["files"] = [f for f in man["files"] if f["path"] != "person_joint_fit_sd_ratio.f32"]
    data = np.asarray(ratio, "<f4").tobytes()
    (out / "person_joint_fit_sd_ratio.f32").write_bytes(data)
    man["files"].append({"path": "person_joint_fit_sd_ratio.f32", "sha256": hashlib.sha256(data).hexdigest(),
                         "bytes": len(data)})
    man["arrays"]["person_joint_fit_sd_ratio"] = {"file": "person_joint_fit_sd_ratio.f32", "dtype": "float32",
                                                  "shape": list(np.shape(ratio))}
    if "person_joint_fit_sd_ratio" not in man["person_model"]["arrays"]:
        man["person_model"]["arrays"].append("person_joint_fit_sd_ratio")
    (out / "manifest.json").write_text(json.dumps(man, indent=1))
    return out


def _synthetic_faces(model, seed=5):
    """_synthetic_views as the runtime's Face objects (pose = the face_params' weak-perspective pose)."""
    from cranio.face import Face, Pose

    truth, landmarks, inits, sizes = _synthetic_views(model, seed=seed, shared_start=True)
    score = float(np.float32(0.9))
    faces = [Face(box=None, score=score, keypoints=None, landmarks=lm, presence=1.0, face_params=i, skull_coeffs=None,
                  skull=None, pose=Pose(i["rotation"], i["translation"], float(i["scale"][0])))
             for lm, i in zip(landmarks, inits)]
    return truth, faces, sizes


def _cpp_predict_person(tmp_path: Path, bundle: Path, faces, sizes, joint: bool) -> dict:
    """C++ PredictPerson(views, image_sizes, {joint}) on these faces through the gtest entry point: its
    person.json document, or {"error", "code"}."""
    from cpp_support import build

    fixture, out = tmp_path / "person_in.json", tmp_path / "person_out.json"
    out.unlink(missing_ok=True)
    fixture.write_text(json.dumps({"bundle": str(bundle), "joint": joint, "views": [
        {"width": w, "height": h, "score": f.score, "landmarks": np.asarray(f.landmarks, np.float64).ravel().tolist(),
         "face_params": {k: np.asarray(v, np.float64).ravel().tolist() if k in ("shape", "expression", "rotation",
                                                                               "translation")
                         else float(np.ravel(v)[0]) for k, v in f.face_params.items()}}
        for f, (w, h) in zip(faces, sizes)]}))
    r = subprocess.run([str(build() / "cranio_tests"), "--gtest_filter=JointFit.PersonFixtureFromPytest"],
                       capture_output=True, text=True, timeout=600,
                       env={**os.environ, "CRANIO_PERSON_FIXTURE": str(fixture), "CRANIO_PERSON_OUT": str(out)})
    assert r.returncode == 0 and "[  PASSED  ] 1 test" in r.stdout, r.stdout[-3000:] + r.stderr[-3000:]
    return json.loads(out.read_text())


def _per_vertex_ratio() -> np.ndarray:
    """A [6, V] ratio (one per skull vertex, as the default bundle's), varying over the vertices."""
    nv = int(np.fromfile(DEFAULT / "skull_parts.u8", np.uint8).size)
    return 0.55 + 0.3 * np.sin(np.arange(6)[:, None] + 0.01 * np.arange(nv)[None]) ** 2


@pytest.mark.parametrize("per_vertex", [False, True], ids=["ratio_per_view_count", "ratio_per_vertex"])
def test_predict_person_joint_accepted_matches_python(tmp_path, per_vertex):
    """The accepted joint path end to end: PredictPerson on faces (synthetic landmarks and face_fit-like
    params of one known shape) keeps the joint fit, with the joint shape, the mean of its jaws and the bundle's
    joint SD ratio ([N+1], or [N+1, V] per skull vertex); the C++ person document (through the gtest
    JointFit.PersonFixtureFromPytest) is Python's predict_person(..., joint=True) within the tolerance."""
    from cranio.person import predict_person

    bundle = _bundle_with_joint_ratio(tmp_path, _per_vertex_ratio()) if per_vertex else _bundle_with_joint_ratio(tmp_path)
    truth, faces, sizes = _synthetic_faces(_face_model(bundle))
    predictor = cranio.Predictor.from_bundle(bundle)
    py = {j: predict_person(predictor, faces, [""] * 3, sizes, joint=j) for j in (True, False)}
    assert py[True].combination == "joint" and py[True].num_used == 3
    assert py[True].joint_mahalanobis2 <= JOINT["max_d2"]
    assert py[True].skull_sd_summary != py[False].skull_sd_summary  # the joint ratio, not the mean's
    if per_vertex:  # each vertex's own ratio (3 used views: row 3)
        arr = predictor.bundle.arrays
        fit = arr["skull_sd_fit_mm"] * np.float32(_per_vertex_ratio()[3]).astype(np.float32)
        assert np.array_equal(py[True].skull.sd_mm, np.sqrt(arr["skull_sd_reg_mm"] ** 2 + fit * fit))
    assert np.abs(py[True].shape - truth).max() < np.abs(py[False].shape - truth).max()
    docs = {}
    for joint in (True, False):
        doc = _cpp_predict_person(tmp_path, bundle, faces, sizes, joint)
        assert doc["schema"] == "cranio.person" and doc["outputs"] == {"skull": "person.skull.ply"}
        docs[joint] = {k: v for k, v in doc.items() if k not in ("schema", "schema_version", "bundle", "outputs")}
        assert_close_docs(py[joint].to_dict(), docs[joint])
        assert np.abs(np.float32(docs[joint]["shape"]) - py[joint].shape).max() <= 1e-4
    assert docs[True]["combination"] == "joint" and docs[False]["combination"] == "mean"
    assert "joint_mahalanobis2" not in docs[False]
    print("accepted joint path: d2 py", py[True].joint_mahalanobis2, "cpp", docs[True]["joint_mahalanobis2"],
          "max |shape diff|", float(np.abs(np.float32(docs[True]["shape"]) - py[True].shape).max()))


def test_malformed_joint_ratio_is_a_bundle_error_when_kept(tmp_path):
    """A person_joint_fit_sd_ratio that is not positive [N+1]: both runtimes name it when an accepted joint fit
    needs it (Python's joint_sd_ratios: ValueError; C++: kBundle); the mean path does not read it."""
    from cranio.person import predict_person

    bundle = _bundle_with_joint_ratio(tmp_path, ratio=(1.0, 0.9, -0.6, 0.5), name="bad")
    _, faces, sizes = _synthetic_faces(_face_model(bundle))
    predictor = cranio.Predictor.from_bundle(bundle)
    with pytest.raises(ValueError, match="person_joint_fit_sd_ratio must be positive finite numbers"):
        predict_person(predictor, faces, [""] * 3, sizes, joint=True)
    err = _cpp_predict_person(tmp_path, bundle, faces, sizes, True)
    assert err.get("code") == 2, err  # ErrorCode::kBundle
    assert "person_joint_fit_sd_ratio must be positive finite numbers [N+1]" in err["error"] and str(bundle) in err["error"]
    # a per-vertex ratio whose columns are not the skull's vertices: the same error in both
    wrong = _bundle_with_joint_ratio(tmp_path, np.ones((6, 7)), name="cols")
    with pytest.raises(ValueError, match="person_joint_fit_sd_ratio must be positive finite numbers"):
        predict_person(cranio.Predictor.from_bundle(wrong), faces, [""] * 3, sizes, joint=True)
    err = _cpp_predict_person(tmp_path, wrong, faces, sizes, True)
    assert err.get("code") == 2 and "or [N+1, " in err["error"], err
    assert _cpp_predict_person(tmp_path, bundle, faces, sizes, False)["combination"] == "mean"
    # unknown image sizes ({0, 0} in C++, None in Python): no joint fit, the mean
    assert predict_person(predictor, faces, [""] * 3, None, joint=True).combination == "mean"
    doc = _cpp_predict_person(tmp_path, bundle, faces, [(0, 0)] * 3, True)
    assert doc["combination"] == "mean" and "joint_mahalanobis2" not in doc


@pytest.fixture(scope="module")
def photos(tmp_path_factory) -> list:
    """tests/test_person_bundle.py's photos (person_support.write_person_photos)."""
    return write_person_photos(tmp_path_factory.mktemp("joint_photos"))


@pytest.mark.slow
def test_cpp_same_person_joint_matches_python(photos, tmp_path):
    from cpp_support import build, run_cpp, run_py

    build()
    docs = {}
    for who, run in (("py", run_py), ("cpp", run_cpp)):
        out = tmp_path / who
        r = run(["predict", "--same-person", "--joint", *photos, "--bundle", DEFAULT, "--format", "ply", "-o", out],
                cwd=tmp_path)
        assert r.returncode == 0, r.stderr
        docs[who] = json.loads((out / "person.json").read_text())
        # the user is told that --joint fell back to the average, in the same words by both CLIs
        line = [x for x in r.stderr.splitlines() if "--joint: the joint fit was not kept" in x]
        assert len(line) == 1 and line[0].endswith(f"{docs[who]['joint_mahalanobis2']:.1f} > 200.0); the views' "
                                                   "average is used"), r.stderr
    py, cpp = docs["py"], docs["cpp"]
    keys = list(cpp)
    assert keys[keys.index("num_used") + 1:keys.index("num_used") + 4] == [
        "combination", "joint_mahalanobis2", "joint_max_mahalanobis2"]
    # real photos: the joint fit runs on the 3 kept views and is rejected, the mean is kept
    assert cpp["combination"] == py["combination"] == "mean"
    assert cpp["joint_max_mahalanobis2"] == 200.0 and cpp["joint_mahalanobis2"] > 200.0
    assert_close_docs(py, cpp)
    print("joint_mahalanobis2 py", py["joint_mahalanobis2"], "cpp", cpp["joint_mahalanobis2"],
          "rel", abs(py["joint_mahalanobis2"] / cpp["joint_mahalanobis2"] - 1))
    # without --joint: combination "mean" and no joint keys; --joint alone: a usage error, as in Python
    r = run_cpp(["predict", "--same-person", *photos[:2], "--bundle", DEFAULT, "-o", tmp_path / "plain"], cwd=tmp_path)
    assert r.returncode == 0, r.stderr
    plain = json.loads((tmp_path / "plain" / "person.json").read_text())
    assert plain["combination"] == "mean" and "joint_mahalanobis2" not in plain
    r = run_cpp(["predict", "--joint", photos[0], "--bundle", DEFAULT, "-o", tmp_path / "x"], cwd=tmp_path)
    assert r.returncode == 2 and "argument --joint: only with --same-person" in r.stderr, r.stderr
    assert not (tmp_path / "x").exists()


@pytest.mark.slow
def test_c_abi_predict_person_joint(photos):
    from cpp_support import CImage, c_abi

    lib = c_abi()
    vp = ctypes.c_void_p
    lib.cranio_predict_person_joint.argtypes = [vp, ctypes.POINTER(CImage), ctypes.c_int32, ctypes.c_int32,
                                                ctypes.POINTER(vp)]
    lib.cranio_person_result_combination.argtypes = [vp]
    lib.cranio_person_result_joint_mahalanobis2.argtypes = [vp]
    lib.cranio_person_result_joint_mahalanobis2.restype = ctypes.c_double
    lib.cranio_person_result_shape.argtypes = [vp, ctypes.POINTER(ctypes.c_int32)]
    lib.cranio_person_result_shape.restype = ctypes.POINTER(ctypes.c_float)
    lib.cranio_person_result_json.argtypes = [vp, ctypes.c_char_p]
    lib.cranio_person_result_json.restype = ctypes.c_char_p

    rgbs = [np.ascontiguousarray(cv2.imread(str(p))[:, :, ::-1]) for p in photos[:3]]
    expect = cranio.Predictor.from_bundle(DEFAULT).predict_person(rgbs, joint=True)
    opts = lib.cranio_options_create()
    assert lib.cranio_options_set_bundle_path(opts, str(DEFAULT).encode()) == 0
    pred = vp()
    assert lib.cranio_predictor_create(opts, ctypes.byref(pred)) == 0, lib.cranio_last_error()
    ims = (CImage * len(rgbs))(*[CImage(x.ctypes.data, x.shape[1], x.shape[0], 0, 0) for x in rgbs])
    for joint in (1, 0):
        res = vp()
        assert lib.cranio_predict_person_joint(pred, ims, len(rgbs), joint, ctypes.byref(res)) == 0, lib.cranio_last_error()
        n = ctypes.c_int32()
        shape = np.ctypeslib.as_array(lib.cranio_person_result_shape(res, ctypes.byref(n)), (52,))[:n.value]
        assert np.abs(shape - expect.shape).max() <= 1e-4  # the mean either way: the joint fit is rejected here
        assert lib.cranio_person_result_combination(res) == 0
        doc = json.loads(lib.cranio_person_result_json(res, b"x.obj"))
        if joint:
            d2 = lib.cranio_person_result_joint_mahalanobis2(res)
            assert d2 == pytest.approx(expect.joint_mahalanobis2, rel=1e-6) and d2 > 200
            assert doc["combination"] == "mean" and doc["joint_mahalanobis2"] == pytest.approx(d2, rel=1e-12)
        else:
            assert lib.cranio_person_result_joint_mahalanobis2(res) == -1
            assert doc["combination"] == "mean" and "joint_mahalanobis2" not in doc
        lib.cranio_person_result_destroy(res)
    assert lib.cranio_person_result_combination(None) == -1
    assert lib.cranio_person_result_joint_mahalanobis2(None) == -1
    out = vp()
    assert lib.cranio_predict_person_joint(pred, ims, 0, 1, ctypes.byref(out)) == 1  # CRANIO_ERROR_INVALID_ARGUMENT
    assert b"cranio_predict_person_joint: needs images" in lib.cranio_last_error()
    lib.cranio_predictor_destroy(pred)
    lib.cranio_options_destroy(opts)
