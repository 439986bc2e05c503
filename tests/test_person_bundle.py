"""The multi-view error model in the bundle (issue #15 item 3 parity): build_bundle writes it (person_*
arrays + manifest person_model), Python reads it, and the C++ runtime's PredictPerson (C++ API via
cranio-cli --same-person, C ABI via ctypes) gives the Python numbers and the same view decisions.

The bundle under test is a scratch one built from the committed default bundle with --base (about 3 min
here), so these tests are slow; point CRANIO_PERSON_BUNDLE at a built one to reuse it. After the lead's
rebuild the committed default bundle carries the model itself and is used directly.
"""
from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import cv2
import numpy as np
import pytest

import cranio
from cranio.person import PersonModel
from person_support import assert_close_docs, write_person_photos

REPO = Path(__file__).resolve().parents[1]
DEFAULT = REPO / "sdk" / "cranio" / "models" / "default"
pytestmark = pytest.mark.slow


def _has_model(d: Path) -> bool:
    return "person_model" in json.loads((d / "manifest.json").read_text())


@pytest.fixture(scope="module")
def bundle_dir(tmp_path_factory) -> Path:
    env = os.environ.get("CRANIO_PERSON_BUNDLE")
    if env:
        return Path(env).resolve()
    if _has_model(DEFAULT):
        return DEFAULT
    out = tmp_path_factory.mktemp("person_bundle") / "default"
    r = subprocess.run([sys.executable, "-m", "cranio_export.build_bundle", "--base", str(DEFAULT), "--out", str(out),
                        "--build", str(REPO / "build")], cwd=REPO, capture_output=True, text=True,
                       env={**os.environ, "PYTHONPATH": os.pathsep.join([str(REPO / "sdk"), str(REPO / "export")])})
    assert r.returncode == 0, r.stdout[-2000:] + r.stderr[-2000:]
    return out


@pytest.fixture(scope="module")
def photos(tmp_path_factory) -> list:
    return write_person_photos(tmp_path_factory.mktemp("person_photos"))


def test_bundle_carries_the_npz_model(bundle_dir):
    b = cranio.Bundle.load(bundle_dir)
    m = b.manifest["person_model"]
    sha = b.files[b.manifest["models"]["face_fit"]["file"]].sha256
    assert m["face_fit_sha256"] == sha and m["version"] == 1
    with np.load(REPO / "sdk" / "cranio" / "person_data" / f"{sha[:16]}.npz") as z:
        for key, npz_key in (("person_cov_ind", "cov_ind"), ("person_yaw_edges", "yaw_edges"),
                             ("person_cov_sys", "cov_sys"), ("person_fit_sd_ratio", "fit_sd_ratio")):
            assert np.array_equal(b.arrays[key], z[npz_key].astype(np.float32)), key
        assert m["d2_threshold"] == float(z["d2_threshold"])
        model = PersonModel.for_bundle(b)  # read from the bundle's arrays, widened as from the npz
        assert np.array_equal(model.cov_ind, z["cov_ind"].astype(np.float64))
        assert np.array_equal(model.fit_sd_ratio, z["fit_sd_ratio"].astype(np.float64))
        assert model.d2_threshold == float(z["d2_threshold"])
        # the joint fit's per-vertex SD ratio and the threshold's source travel with it
        assert np.array_equal(b.arrays["person_joint_fit_sd_ratio"], z["joint_fit_sd_ratio"].astype(np.float32))
        assert b.arrays["person_joint_fit_sd_ratio"].shape == (len(z["fit_sd_ratio"]), len(b.arrays["skull_parts"]))
        assert m["d2_threshold_source"] == str(z["d2_source"]) and "real videos" in m["d2_threshold_source"]
    lic = [x for x in b.manifest["licenses"] if x["component"].startswith("multi-view")]
    assert len(lic) == 1 and sorted(lic[0]["files"]) == sorted(f"{k}.f32" for k in m["arrays"])


def test_malformed_model_is_a_bundle_error(bundle_dir, tmp_path):
    import shutil

    bad = tmp_path / "bad"
    shutil.copytree(bundle_dir, bad)
    m = json.loads((bad / "manifest.json").read_text())
    m["person_model"]["version"] = 2
    (bad / "manifest.json").write_text(json.dumps(m))
    with pytest.raises(cranio.CranioError, match="person_model: version 2"):
        PersonModel.for_bundle(cranio.Bundle.load(bad))


@pytest.mark.cpp
def test_cpp_same_person_matches_python(bundle_dir, photos, tmp_path):
    from cpp_support import build, run_cpp, run_py

    build()
    docs = {}
    for who, run in (("py", run_py), ("cpp", run_cpp)):
        out = tmp_path / who
        r = run(["predict", "--same-person", *photos, "--bundle", bundle_dir, "--format", "ply", "-o", out], cwd=tmp_path)
        assert r.returncode == 0, r.stderr
        assert "stretched.png: not used: face does not match the other views" in r.stderr
        docs[who] = json.loads((out / "person.json").read_text())
    py, cpp = docs["py"], docs["cpp"]
    assert [v["used"] for v in py["views"]] == [v["used"] for v in cpp["views"]] == [True, True, True, False]
    assert_close_docs(py, cpp)
    # the per-view faces are the photo pipeline's (bitwise); the combination differs by rounding only
    for a, b in zip(py["views"], cpp["views"]):
        assert a["pose"]["rotation"] == b["pose"]["rotation"] and a["face_params"] == b["face_params"]
    assert np.abs(np.float32(py["shape"]) - np.float32(cpp["shape"])).max() <= 1e-4
    # no face anywhere: exit 3 in both
    grays = [tmp_path / "gray1.png", tmp_path / "gray2.png"]
    for g in grays:
        cv2.imwrite(str(g), np.full((120, 120, 3), 128, np.uint8))
    for run in (run_py, run_cpp):
        r = run(["predict", "--same-person", *grays, "--bundle", bundle_dir, "-o", tmp_path / "none"], cwd=tmp_path)
        assert r.returncode == 3 and "no face found in any of the 2 images" in r.stderr, r.stderr
    # a bundle without the model: a clear bundle error in C++ (Python falls back to person_data)
    r = run_cpp(["predict", "--same-person", photos[0], "--bundle", DEFAULT, "-o", tmp_path / "old"], cwd=tmp_path)
    if not _has_model(DEFAULT):
        assert r.returncode != 0 and "no multi-view error model" in r.stderr, r.stderr


@pytest.mark.cpp
def test_c_abi_predict_person(bundle_dir, photos):
    import ctypes

    from cpp_support import CImage, c_abi

    lib, Image = c_abi(), CImage
    lib.cranio_predict_person.argtypes = [ctypes.c_void_p, ctypes.POINTER(Image), ctypes.c_int32,
                                          ctypes.POINTER(ctypes.c_void_p)]
    for fn in ("cranio_person_result_num_views", "cranio_person_result_num_used"):
        getattr(lib, fn).argtypes = [ctypes.c_void_p]
    lib.cranio_person_result_view_used.argtypes = [ctypes.c_void_p, ctypes.c_int32]
    lib.cranio_person_result_view_mahalanobis2.argtypes = [ctypes.c_void_p, ctypes.c_int32]
    lib.cranio_person_result_view_mahalanobis2.restype = ctypes.c_double
    lib.cranio_person_result_skull_vertices.argtypes = [ctypes.c_void_p, ctypes.POINTER(ctypes.c_int32)]
    lib.cranio_person_result_skull_vertices.restype = ctypes.POINTER(ctypes.c_float)
    lib.cranio_person_result_json.argtypes = [ctypes.c_void_p, ctypes.c_char_p]
    lib.cranio_person_result_json.restype = ctypes.c_char_p

    rgbs = [np.ascontiguousarray(cv2.imread(str(p))[:, :, ::-1]) for p in photos]
    expect = cranio.Predictor.from_bundle(bundle_dir).predict_person(rgbs)
    opts = lib.cranio_options_create()
    assert lib.cranio_options_set_bundle_path(opts, str(bundle_dir).encode()) == 0
    pred = ctypes.c_void_p()
    assert lib.cranio_predictor_create(opts, ctypes.byref(pred)) == 0, lib.cranio_last_error()
    ims = (Image * len(rgbs))(*[Image(x.ctypes.data, x.shape[1], x.shape[0], 0, 0) for x in rgbs])
    res = ctypes.c_void_p()
    assert lib.cranio_predict_person(pred, ims, len(rgbs), ctypes.byref(res)) == 0, lib.cranio_last_error()
    assert lib.cranio_person_result_num_views(res) == 4 and lib.cranio_person_result_num_used(res) == expect.num_used
    assert [lib.cranio_person_result_view_used(res, i) for i in range(4)] == [int(v.used) for v in expect.views]
    assert lib.cranio_person_result_view_used(res, 9) == -1
    for i, v in enumerate(expect.views):
        assert lib.cranio_person_result_view_mahalanobis2(res, i) == pytest.approx(v.mahalanobis2, rel=1e-6)
    n = ctypes.c_int32()
    p = lib.cranio_person_result_skull_vertices(res, ctypes.byref(n))
    verts = np.ctypeslib.as_array(p, (n.value * 3,)).reshape(-1, 3)
    assert np.abs(verts - expect.skull.vertices).max() < 1e-3
    doc = json.loads(lib.cranio_person_result_json(res, b"x.obj"))
    assert doc["schema"] == "cranio.person" and doc["outputs"] == {"skull": "x.obj"} and "input" not in doc["views"][0]
    gray = np.full((64, 64, 3), 128, np.uint8)
    none = (Image * 1)(Image(gray.ctypes.data, 64, 64, 0, 0))
    res2 = ctypes.c_void_p()
    assert lib.cranio_predict_person(pred, none, 1, ctypes.byref(res2)) == 7  # CRANIO_ERROR_NO_FACE
    assert b"no face found in any of the 1 images" in lib.cranio_last_error()
    assert lib.cranio_predict_person(pred, none, 0, ctypes.byref(res2)) == 1
    lib.cranio_person_result_destroy(res)
    lib.cranio_predictor_destroy(pred)
    lib.cranio_options_destroy(opts)
