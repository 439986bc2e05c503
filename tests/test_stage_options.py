"""Stage options (#18 item 7, MediaPipe-style output flags): landmarks only and the face fit without a skull,
through the C ABI (cranio_options_set_output_face_params / _output_skull) against Python's
PredictorOptions(output_face_params=..., output_skull=...): the computed outputs are bitwise the full
predict's in both runtimes, the skipped ones are absent (NULL accessors with an error naming the option),
and the one-table status codes (cranio::ErrorCode == cranio_status)."""
from __future__ import annotations

import ctypes
import sys

import numpy as np
import pytest

from cpp_support import REPO, CImage, c_abi, default_bundle, fixture_bundle

sys.path.insert(0, str(REPO / "sdk"))
import cranio  # noqa: E402
from cranio.image import load_image  # noqa: E402

pytestmark = pytest.mark.cpp

PHOTO = REPO / "tests" / "fixtures" / "photos" / "astronaut.png"
vp = ctypes.c_void_p
f32p = ctypes.POINTER(ctypes.c_float)


def _lib():
    lib = c_abi()
    for fn in ("cranio_options_set_output_face_params", "cranio_options_set_output_skull", "cranio_options_set_sex",
               "cranio_options_set_num_threads"):
        getattr(lib, fn).argtypes = [vp, ctypes.c_int32]
    for fn in ("cranio_result_has_face_params", "cranio_result_has_skull"):
        getattr(lib, fn).argtypes = [vp, ctypes.c_int32]
    for fn in ("cranio_result_landmarks", "cranio_result_face_shape", "cranio_result_skull_coeffs",
               "cranio_result_skull_vertices"):
        getattr(lib, fn).argtypes = [vp, ctypes.c_int32, ctypes.POINTER(ctypes.c_int32)]
        getattr(lib, fn).restype = f32p
    for fn in ("cranio_result_box", "cranio_result_face_rotation"):
        getattr(lib, fn).argtypes = [vp, ctypes.c_int32]
        getattr(lib, fn).restype = f32p
    return lib


def _predict(lib, bundle, rgb, face_params: int, skull: int, sex: int = 0):
    """(status of cranio_predictor_create, error, list of per-face dicts of what the accessors give)."""
    opts = lib.cranio_options_create()
    try:
        assert lib.cranio_options_set_bundle_path(opts, str(bundle).encode()) == 0
        assert lib.cranio_options_set_max_faces(opts, 0) == 0
        assert lib.cranio_options_set_num_threads(opts, 1) == 0
        assert lib.cranio_options_set_output_face_params(opts, face_params) == 0
        assert lib.cranio_options_set_output_skull(opts, skull) == 0
        assert lib.cranio_options_set_sex(opts, sex) == 0
        pred = vp()
        st = lib.cranio_predictor_create(opts, ctypes.byref(pred))
        if st != 0:
            return st, lib.cranio_last_error().decode(), None
    finally:
        lib.cranio_options_destroy(opts)
    res = vp()
    im = CImage(rgb.ctypes.data, rgb.shape[1], rgb.shape[0], 0, 0)
    assert lib.cranio_predict(pred, ctypes.byref(im), ctypes.byref(res)) == 0, lib.cranio_last_error()
    faces = []
    for i in range(lib.cranio_result_num_faces(res)):
        n = ctypes.c_int32(0)
        f = {"has_face_params": lib.cranio_result_has_face_params(res, i),
             "has_skull": lib.cranio_result_has_skull(res, i)}
        for key, fn in (("landmarks", "cranio_result_landmarks"), ("shape", "cranio_result_face_shape"),
                        ("skull_coeffs", "cranio_result_skull_coeffs"), ("skull_vertices", "cranio_result_skull_vertices")):
            p = getattr(lib, fn)(res, i, ctypes.byref(n))
            per = 3 if key == "skull_vertices" else 1
            f[key] = np.ctypeslib.as_array(p, (n.value * per,)).copy() if p else None
            f[key + "_error"] = "" if p else lib.cranio_last_error().decode()
        f["box"] = np.ctypeslib.as_array(lib.cranio_result_box(res, i), (4,)).copy()
        rot = lib.cranio_result_face_rotation(res, i)
        f["rotation"] = np.ctypeslib.as_array(rot, (3,)).copy() if rot else None
        faces.append(f)
    lib.cranio_result_destroy(res)
    lib.cranio_predictor_destroy(pred)
    return 0, "", faces


def _bundles():
    return [pytest.param("fixture", id="fixture-bundle"),
            pytest.param("default", id="default-bundle",
                         marks=pytest.mark.skipif(default_bundle() is None, reason="default bundle not built yet"))]


@pytest.mark.parametrize("which", _bundles())
def test_c_abi_stage_options_match_python(which):
    bundle = fixture_bundle() if which == "fixture" else default_bundle()
    lib = _lib()
    rgb = np.ascontiguousarray(load_image(PHOTO))
    full_py = cranio.Predictor.from_bundle(bundle, max_faces=0, num_threads=1).predict_rgb(rgb)
    assert full_py
    runs = {"lm": (0, 0, dict(output_face_params=False, output_skull=False)),
            "fit": (1, 0, dict(output_skull=False)), "full": (1, 1, {})}
    for name, (fp, sk, py_opts) in runs.items():
        st, err, c = _predict(lib, bundle, rgb, fp, sk)
        assert st == 0, err
        py = cranio.Predictor.from_bundle(bundle, max_faces=0, num_threads=1, **py_opts).predict_rgb(rgb)
        assert len(c) == len(py) == len(full_py), name
        for cf, pf, ff in zip(c, py, full_py):
            # landmarks: bitwise the same in C++ and Python, with and without the later stages
            assert cf["landmarks"].tobytes() == pf.landmarks.tobytes() == ff.landmarks.tobytes(), name
            assert cf["box"].tobytes() == pf.box.tobytes() == ff.box.tobytes(), name
            assert cf["has_face_params"] == fp and cf["has_skull"] == sk, name
            if fp:
                assert cf["shape"].tobytes() == pf.face_params["shape"].tobytes() == ff.face_params["shape"].tobytes()
                assert cf["rotation"].tobytes() == pf.face_params["rotation"].tobytes()
            else:
                assert pf.face_params is None and cf["shape"] is None and cf["rotation"] is None
                assert "output_face_params" in cf["shape_error"], cf["shape_error"]
            if sk:
                assert cf["skull_coeffs"].tobytes() == pf.skull_coeffs.tobytes() == ff.skull_coeffs.tobytes()
                assert cf["skull_vertices"].tobytes() == pf.skull.vertices.tobytes()
            else:
                assert pf.skull is None and cf["skull_coeffs"] is None and cf["skull_vertices"] is None
                assert "output_skull" in cf["skull_coeffs_error"], cf["skull_coeffs_error"]


def test_c_abi_sex_enum_and_stage_combination():
    lib = _lib()
    bundle = fixture_bundle()
    rgb = np.ascontiguousarray(load_image(PHOTO))
    # a skull without the face fit: refused at create, naming the option (cranio::ErrorCode = cranio_status)
    st, err, _ = _predict(lib, bundle, rgb, 0, 1)
    assert st == 1 and "output_skull needs output_face_params" in err, (st, err)
    opts = lib.cranio_options_create()
    assert lib.cranio_options_set_sex(opts, 3) == 1 and b"CRANIO_SEX_MALE" in lib.cranio_last_error()
    lib.cranio_options_destroy(opts)
    # CRANIO_SEX_UNKNOWN / FEMALE / MALE = 0 / 1 / 2 give Python's "unknown" / "female" / "male" coefficients
    for code, sex in ((0, "unknown"), (1, "female"), (2, "male")):
        st, err, c = _predict(lib, bundle, rgb, 1, 1, sex=code)
        assert st == 0, err
        py = cranio.Predictor.from_bundle(bundle, max_faces=0, num_threads=1, sex=sex).predict_rgb(rgb)
        assert [f["skull_coeffs"].tobytes() for f in c] == [f.skull_coeffs.tobytes() for f in py], sex
