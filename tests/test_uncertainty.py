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


@pytest.mark.parametrize("case, message", [
    ("only_reg", "skull_sd_fit_mm"), ("wrong_length", "float32 ["), ("negative", "finite SDs >= 0"),
])
def test_bad_sd_arrays_are_refused(tmp_path, case, message):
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


def test_committed_bundle_uncertainty_when_present():
    b = Bundle.default()
    if "skull_sd_reg_mm" not in b.arrays:
        pytest.skip("the committed default bundle predates the uncertainty arrays (the lead's rebuild adds them: "
                    "python -m cranio_export.build_bundle --from-checkpoints)")
    man = b.manifest["skull_uncertainty"]
    assert man["k90"] == pytest.approx(2.5002777108)
    sd = np.sqrt(b.arrays["skull_sd_reg_mm"] ** 2 + b.arrays["skull_sd_fit_mm"] ** 2)
    assert man["sd_rms_mm"] == pytest.approx(float(np.sqrt(np.mean(sd.astype(np.float64) ** 2))), rel=1e-6)
    assert 0.5 < man["sd_rms_mm"] < 5  # mm per axis: a spread of millimetres, not metres or microns
