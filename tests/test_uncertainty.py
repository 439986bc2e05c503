"""Per-vertex skull uncertainty (#15 item 1): the bundle arrays, Face.skull_sd, JSON, PLY/GLB, the model.

The runtime side runs on the fixture bundle with two SD arrays added (tests/bundle_fixtures.py); the
calibration itself is measured by benchmarks/uncertainty_eval.py (benchmarks/results/uncertainty.md).
"""
from __future__ import annotations

import hashlib
import json
import math
import struct
from pathlib import Path

import numpy as np
import pytest

from bundle_fixtures import build_fixture_bundle, face_image, rewrite_manifest

import cranio
from cranio.bundle import Bundle
from cranio.errors import BundleError
from cranio.mesh import read_mesh

REPO = Path(__file__).resolve().parents[1]


def add_sd_arrays(bundle: Path, reg: np.ndarray | None, fit: np.ndarray | None) -> None:
    """Add skull_sd_reg_mm / skull_sd_fit_mm (either may be None: left out) to a bundle directory."""
    def edit(m):
        for key, a in (("skull_sd_reg_mm", reg), ("skull_sd_fit_mm", fit)):
            if a is None:
                continue
            b = np.asarray(a).astype("<f4").tobytes()
            (bundle / f"{key}.f32").write_bytes(b)
            m["files"].append({"path": f"{key}.f32", "sha256": hashlib.sha256(b).hexdigest(), "bytes": len(b)})
            m["arrays"][key] = {"file": f"{key}.f32", "dtype": "float32", "shape": list(np.shape(a))}
    rewrite_manifest(bundle, edit)


def sd_arrays(nv: int):
    rng = np.random.default_rng(3)
    return (rng.uniform(0.3, 2.0, nv).astype(np.float32), rng.uniform(0.2, 1.5, nv).astype(np.float32))


@pytest.fixture(scope="module")
def sd_bundle(tmp_path_factory):
    out = build_fixture_bundle(tmp_path_factory.mktemp("unc") / "b")
    nv = json.loads((out / "manifest.json").read_text())["num_skull_vertices"]
    reg, fit = sd_arrays(nv)
    add_sd_arrays(out, reg, fit)
    return out, reg, fit


def test_face_skull_sd_json_and_meshes(sd_bundle, tmp_path):
    path, reg, fit = sd_bundle
    faces = cranio.Predictor.from_bundle(path).predict(face_image())
    assert faces
    want = np.sqrt(reg * reg + fit * fit)  # float32 element by element
    for f in faces:
        assert f.skull_sd.dtype == np.float32 and f.skull_sd.shape == (len(f.skull.vertices),)
        np.testing.assert_array_equal(f.skull_sd, want)
        rms = math.sqrt(sum(float(x) * float(x) for x in want) / len(want))  # sequential float64
        assert f.skull_sd_summary == rms
        assert f.to_dict()["skull_sd_mm"] == rms
    from cranio.result_json import result_dict, validate_result

    bundle = Bundle.load(path)
    doc = result_dict("x.png", [640, 480], bundle, faces)
    validate_result(doc)
    doc["faces"][0]["skull_sd_mm"] = -1.0
    with pytest.raises(ValueError, match="skull_sd_mm"):
        validate_result(doc)
    f = faces[0]
    # PLY: a float property sd_mm after the part label, read back exactly
    ply = f.skull.to_bytes("ply")
    head, body = ply.split(b"end_header\n", 1)
    assert b"property uchar part\nproperty float sd_mm\nelement face" in head
    nv = len(f.skull.vertices)
    rec = np.frombuffer(body[:nv * 29], dtype=[("xyz", "<f4", 6), ("part", "u1"), ("sd", "<f4")])
    np.testing.assert_array_equal(rec["sd"], want)
    (tmp_path / "s.ply").write_bytes(ply)
    assert len(read_mesh(tmp_path / "s.ply").vertices) == nv  # our own PLY still reads back as a scan
    # GLB: a custom SCALAR float attribute _SD_MM per part primitive, the part's vertices in order
    glb = f.skull.to_bytes("glb")
    jl = struct.unpack_from("<I", glb, 12)[0]
    gltf = json.loads(glb[20:20 + jl])
    binary = glb[20 + jl + 8:]
    for mesh in gltf["meshes"]:
        prim = mesh["primitives"][0]
        acc = gltf["accessors"][prim["attributes"]["_SD_MM"]]
        assert acc["type"] == "SCALAR" and acc["componentType"] == 5126
        view = gltf["bufferViews"][acc["bufferView"]]
        got = np.frombuffer(binary[view["byteOffset"]:view["byteOffset"] + view["byteLength"]], "<f4")
        np.testing.assert_array_equal(got, f.skull.part(mesh["name"]).sd_mm)
        assert gltf["accessors"][prim["indices"]]["componentType"] == 5125


def test_bundle_without_sd_reports_none(tmp_path):
    path = build_fixture_bundle(tmp_path / "b")
    f = cranio.Predictor.from_bundle(path).predict(face_image())[0]
    assert f.skull_sd is None and f.skull_sd_summary is None
    assert "skull_sd_mm" not in f.to_dict()
    assert b"sd_mm" not in f.skull.to_bytes("ply").split(b"end_header")[0]
    assert b"_SD_MM" not in f.skull.to_bytes("glb")


def _bad_sd_bundle(tmp_path, case):
    """The fixture bundle with SD arrays broken as `case` says: only one of the two, a wrong length, a
    negative SD."""
    path = build_fixture_bundle(tmp_path / "b")
    nv = json.loads((path / "manifest.json").read_text())["num_skull_vertices"]
    reg, fit = sd_arrays(nv)
    if case == "only_reg":
        add_sd_arrays(path, reg, None)
    elif case == "wrong_length":
        add_sd_arrays(path, reg, fit[:-1])
    else:
        fit[5] = -1
        add_sd_arrays(path, reg, fit)
    return path


@pytest.mark.parametrize("case, message", [
    ("only_reg", "skull_sd_fit_mm"), ("wrong_length", "float32 ["), ("negative", "finite SDs >= 0"),
])
def test_bad_sd_arrays_are_refused(tmp_path, case, message):
    path = _bad_sd_bundle(tmp_path, case)
    with pytest.raises(BundleError, match=message.replace("[", r"\[")):
        Bundle.load(path)


def test_k90_is_the_chi3_quantile_and_isotropic_coverage():
    from scipy.stats import chi2

    from cranio_export.skull.uncertainty import K90, combine

    assert K90 == pytest.approx(math.sqrt(chi2.ppf(0.9, 3)), abs=1e-9)
    # An isotropic Gaussian per vertex with the combined SD: 90 % of the draws inside K90 * sd.
    rng = np.random.default_rng(0)
    reg, fit = rng.uniform(0.5, 2, 2000).astype(np.float32), rng.uniform(0.1, 1, 2000).astype(np.float32)
    sd = combine(reg, fit)
    np.testing.assert_array_equal(sd, np.sqrt(reg.astype(np.float32) ** 2 + fit.astype(np.float32) ** 2))
    err = rng.normal(size=(200, 2000, 3)) * sd[None, :, None]
    inside = np.linalg.norm(err, axis=-1) <= K90 * sd
    assert abs(inside.mean() - 0.9) < 0.005


def test_reg_variance_matches_the_decoded_errors():
    """B^T Sigma B + truncation (the linear-Gaussian part) equals the mean squared vertex error of the
    same coefficient errors decoded, on a toy orthonormal PCA (no clearance, no jaw)."""
    from types import SimpleNamespace

    from cranio_export.skull.uncertainty import reg_variance

    rng = np.random.default_rng(1)
    nv, nc, s = 40, 5, 300
    q, _ = np.linalg.qr(rng.normal(size=(3 * nv, nc + 3)))
    comps = q.T[:nc].reshape(nc, nv, 3)
    extra = q.T[nc:].reshape(3, nv, 3)  # directions outside the basis: the truncation residual
    sd = np.array([5.0, 4, 3, 2, 1])
    mean = rng.normal(size=(nv, 3))
    coeffs = rng.normal(size=(s, nc))
    true = mean + np.einsum("sc,cvk->svk", coeffs * sd, comps) + np.einsum("st,tvk->svk", rng.normal(size=(s, 3)), extra)
    c_err = rng.normal(size=(s, nc)) @ rng.normal(size=(nc, nc)) * 0.3
    pred = mean + np.einsum("sc,cvk->svk", (coeffs + c_err) * sd, comps)
    data = SimpleNamespace(pca={"mean": mean, "components": comps, "sd": sd}, coeffs=coeffs,
                           template={"parts": np.zeros(nv, np.uint8)}, hinge=np.array([[0, 0, 0], [1.0, 0, 0]]))
    val = {"c_err": c_err, "true": true, "idx": np.arange(s), "err_true": (pred - true).astype(np.float32)}
    var, info = reg_variance(SimpleNamespace(data=data), val)
    direct = np.mean(np.sum((pred - true) ** 2, -1), 0) / 3
    # equal up to the cross term of coefficient error and truncation residual (independent here)
    np.testing.assert_allclose(var, direct, rtol=0.25)
    assert info["model_rms_mm"] == pytest.approx(info["direct_rms_mm"], rel=0.05)


def test_committed_bundle_uncertainty():
    b = Bundle.default()
    assert "skull_sd_reg_mm" in b.arrays, (
        "the committed default bundle lacks the uncertainty arrays: rebuild with python -m "
        "cranio_export.build_bundle --out sdk/cranio/models/default --mobile sdk/cranio/models/mobile --from-checkpoints")
    man = b.manifest["skull_uncertainty"]
    assert man["k90"] == pytest.approx(2.5002777108)
    sd = np.sqrt(b.arrays["skull_sd_reg_mm"] ** 2 + b.arrays["skull_sd_fit_mm"] ** 2)
    assert man["sd_rms_mm"] == pytest.approx(float(np.sqrt(np.mean(sd.astype(np.float64) ** 2))), rel=1e-6)
    assert 0.5 < man["sd_rms_mm"] < 5  # mm per axis: a spread of millimetres, not metres or microns
    f = cranio.Predictor.from_bundle().predict(REPO / "tests" / "fixtures" / "photos" / "astronaut.png")[0]
    assert f.skull_sd.shape == (len(f.skull.vertices),) and f.to_dict()["skull_sd_mm"] == f.skull_sd_summary
    mobile = Bundle.load(REPO / "sdk" / "cranio" / "models" / "mobile")
    for k in ("skull_sd_reg_mm", "skull_sd_fit_mm"):  # the mobile bundle copies every array
        np.testing.assert_array_equal(mobile.arrays[k], b.arrays[k])


# -- C++ runtime: the same SD, JSON values and mesh data (C++ API via cranio-cli, C ABI via ctypes) ------

@pytest.mark.cpp
@pytest.mark.parametrize("fmt", ["ply", "glb"])
def test_cpp_cli_writes_the_same_sd(sd_bundle, fmt, tmp_path):
    from cpp_support import assert_same_json_lines, assert_same_output, files_under, run_cpp, run_py

    path, reg, fit = sd_bundle
    import cv2

    cv2.imwrite(str(tmp_path / "face.png"), face_image()[:, :, ::-1])
    args = ["predict", tmp_path / "face.png", "--bundle", path, "--format", fmt, "--parts", "--all-faces", "--json", "-q"]
    py = run_py([*args, "-o", tmp_path / "py"], cwd=tmp_path)
    cpp = run_cpp([*args, "-o", tmp_path / "cpp"], cwd=tmp_path)
    assert py.returncode == cpp.returncode == 0, (py.stderr, cpp.stderr)
    assert files_under(tmp_path / "py") == files_under(tmp_path / "cpp")
    for rel in files_under(tmp_path / "py"):
        # PLY bytes equal; JSON (and GLB's JSON chunk) by value: the contract (tests/cpp_support.py)
        assert_same_output(rel, (tmp_path / "py" / rel).read_bytes(), (tmp_path / "cpp" / rel).read_bytes())
    docs = [json.loads(line) for line in cpp.stdout.splitlines()]
    want = np.sqrt(reg * reg + fit * fit)
    rms = math.sqrt(sum(float(x) * float(x) for x in want) / len(want))
    assert [f["skull_sd_mm"] for d in docs for f in d["faces"]] == [rms] * sum(len(d["faces"]) for d in docs)
    assert_same_json_lines(py.stdout, cpp.stdout)
    meshes = [r for r in files_under(tmp_path / "cpp") if r.endswith(f".{fmt}")]
    assert any(b"sd_mm" in (tmp_path / "cpp" / r).read_bytes()[:4000] or b"_SD_MM" in (tmp_path / "cpp" / r).read_bytes()
               for r in meshes)


@pytest.mark.cpp
def test_c_abi_skull_sd(sd_bundle, tmp_path):
    import ctypes

    from cpp_support import CImage, c_abi

    path, reg, fit = sd_bundle
    lib, Image = c_abi(), CImage
    lib.cranio_result_skull_sd.argtypes = [ctypes.c_void_p, ctypes.c_int32, ctypes.POINTER(ctypes.c_int32),
                                           ctypes.POINTER(ctypes.c_double)]
    lib.cranio_result_skull_sd.restype = ctypes.POINTER(ctypes.c_float)

    def run(bundle: Path):
        opts = lib.cranio_options_create()
        assert lib.cranio_options_set_bundle_path(opts, str(bundle).encode()) == 0
        assert lib.cranio_options_set_max_faces(opts, 3) == 0
        pred = ctypes.c_void_p()
        assert lib.cranio_predictor_create(opts, ctypes.byref(pred)) == 0, lib.cranio_last_error()
        img = np.ascontiguousarray(face_image())
        im = Image(img.ctypes.data, img.shape[1], img.shape[0], 0, 0)
        res = ctypes.c_void_p()
        assert lib.cranio_predict(pred, ctypes.byref(im), ctypes.byref(res)) == 0, lib.cranio_last_error()
        out = []
        for i in range(lib.cranio_result_num_faces(res)):
            n, rms = ctypes.c_int32(-5), ctypes.c_double(0)
            p = lib.cranio_result_skull_sd(res, i, ctypes.byref(n), ctypes.byref(rms))
            out.append((None if not p else np.ctypeslib.as_array(p, (n.value,)).copy(), n.value, rms.value))
        lib.cranio_result_destroy(res)
        lib.cranio_predictor_destroy(pred)
        lib.cranio_options_destroy(opts)
        return out

    py = cranio.Predictor.from_bundle(path, cranio.PredictorOptions(max_faces=3)).predict(face_image())
    got = run(path)
    assert len(got) == len(py) > 0
    for (sd, n, rms), f in zip(got, py):
        np.testing.assert_array_equal(sd, f.skull_sd)  # bitwise: both sqrt(reg*reg + fit*fit) in float32
        assert n == len(f.skull_sd) and rms == f.skull_sd_summary
    plain = run(build_fixture_bundle(tmp_path / "plain"))  # no SD arrays: NULL, 0, -1 and no error
    assert plain and all(sd is None and n == 0 and rms == -1 for sd, n, rms in plain)


def test_overlay_uncertainty_mode(sd_bundle, tmp_path):
    from cranio.overlay import render_overlay

    path, _, _ = sd_bundle
    img = face_image()
    faces = cranio.Predictor.from_bundle(path).predict(img)
    fill = render_overlay(img, faces, mode="fill")
    unc = render_overlay(img, faces, mode="uncertainty")
    assert (fill != unc).any(axis=2).sum() > 100  # the skull is coloured by its SD, not by part
    plain = cranio.Predictor.from_bundle(build_fixture_bundle(tmp_path / "plain")).predict(img)
    np.testing.assert_array_equal(render_overlay(img, plain, mode="uncertainty"), render_overlay(img, plain))


@pytest.mark.cpp
def test_cpp_overlay_uncertainty_pixels_equal(sd_bundle, tmp_path):
    import cv2

    from cpp_support import run_cpp, run_py

    path, _, _ = sd_bundle
    cv2.imwrite(str(tmp_path / "face.png"), face_image()[:, :, ::-1])
    args = ["predict", tmp_path / "face.png", "--bundle", path, "--overlay", "--overlay-mode", "uncertainty",
            "--all-faces", "-q"]
    py = run_py([*args, "-o", tmp_path / "py"], cwd=tmp_path)
    cpp = run_cpp([*args, "-o", tmp_path / "cpp"], cwd=tmp_path)
    assert py.returncode == cpp.returncode == 0, (py.stderr, cpp.stderr)
    a, c = (cv2.imread(str(tmp_path / d / "face.overlay.png")) for d in ("py", "cpp"))
    assert a is not None and a.shape == c.shape
    assert int((a != c).any(axis=2).sum()) == 0


@pytest.mark.cpp
@pytest.mark.parametrize("case", ["only_reg", "wrong_length", "negative"])
def test_cpp_refuses_bad_sd_arrays_as_python(case, tmp_path):
    from cpp_support import run_cpp, run_py

    path = _bad_sd_bundle(tmp_path, case)
    py = run_py(["info", "--bundle", path], cwd=tmp_path)
    cpp = run_cpp(["info", "--bundle", path], cwd=tmp_path)
    assert py.returncode == cpp.returncode != 0
    assert "skull_sd" in cpp.stderr and "Traceback" not in py.stderr
    assert py.stderr.strip().split("error: ", 1)[-1] == cpp.stderr.strip().split("error: ", 1)[-1]
