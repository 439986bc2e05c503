"""Bundle writer: manifest schema v1, checksums, raw arrays, and clear errors on tampering."""
import json

import numpy as np
import pytest
import torch

from cranio_export.bundle_writer import BundleError, read_array, smoke_run, validate_bundle, write_bundle
from cranio_export.skull.decoder import SkullDecoder
from cranio_export.skull.onnx_export import export_decoder, export_regressor
from cranio_export.skull.regressor import RegressorConfig, SkullRegressor

torch.set_num_threads(1)
LIC = [{"component": "test", "files": ["skull_decoder.onnx"], "license": "CC-BY-SA-2.1-JP", "credit": "test", "url": ""}]


@pytest.fixture(scope="module")
def models(tmp_path_factory):
    d = tmp_path_factory.mktemp("src")
    rng = np.random.default_rng(0)
    v = 60
    mean = rng.normal(size=(v, 3)) * 50
    q, _ = np.linalg.qr(rng.normal(size=(v * 3, 50)))
    parts = (np.arange(v) % 4).astype(np.uint8)
    dec = SkullDecoder.from_pca(mean, q.T.reshape(50, v, 3), np.linspace(5, 1, 50), parts, [[0, -10, 5], [1, 0, 0]])
    reg = SkullRegressor(RegressorConfig(num_shape=6, hidden=8, blocks=1))
    faces = np.array([[i, (i + 1) % v, (i + 2) % v] for i in range(v)], np.uint32)
    return {"skull_decoder": export_decoder(dec, d / "dec.onnx"),
            "skull_regressor": export_regressor(reg, d / "reg.onnx")}, {"skull_faces": faces, "skull_parts": parts}


def _write(tmp_path, models, arrays, **kw):
    return write_bundle(tmp_path / "b", models=models, arrays=arrays, name="t", version="0.0.1", description="test",
                        licenses=LIC, num_shape=6, num_expression=0, complete=False, **kw)


def test_writes_contract_manifest_and_raw_arrays(tmp_path, models):
    mpath = _write(tmp_path, *models)
    m = json.loads(mpath.read_text())
    assert m["schema"] == "cranio.bundle" and m["schema_version"] == 1 and m["units"] == "mm"
    assert m["num_skull_vertices"] == 60 and m["complete"] is False
    assert m["models"]["skull_decoder"]["inputs"] == [
        {"name": "skull_coeffs", "dtype": "float32", "shape": ["N", 50]},
        {"name": "jaw", "dtype": "float32", "shape": ["N", 1]}]
    assert m["models"]["skull_decoder"]["outputs"][0]["shape"] == ["N", 60, 3]
    assert m["arrays"]["skull_faces"] == {"file": "skull_faces.u32", "dtype": "uint32", "shape": [60, 3]}
    raw = (tmp_path / "b" / "skull_faces.u32").read_bytes()
    np.testing.assert_array_equal(np.frombuffer(raw, "<u4").reshape(60, 3), models[1]["skull_faces"])
    np.testing.assert_array_equal(read_array(tmp_path / "b", m, "skull_parts"), models[1]["skull_parts"])
    assert {f["path"] for f in m["files"]} == {"skull_decoder.onnx", "skull_regressor.onnx", "skull_faces.u32",
                                               "skull_parts.u8", "NOTICE.txt"}
    assert "CC-BY-SA-2.1-JP" in (tmp_path / "b" / "NOTICE.txt").read_text()
    shapes = smoke_run(tmp_path / "b")
    assert shapes[("skull_decoder", 3)] == [(3, 60, 3)] and shapes[("skull_regressor", 1)] == [(1, 50)]


def test_rewriting_gives_identical_bytes(tmp_path, models):
    a = _write(tmp_path, *models).read_bytes()
    b = _write(tmp_path, *models).read_bytes()
    assert a == b


def test_validation_names_file_and_problem(tmp_path, models):
    _write(tmp_path, *models)
    root = tmp_path / "b"
    p = root / "skull_parts.u8"
    p.write_bytes(p.read_bytes()[:-1])
    with pytest.raises(BundleError, match=r"skull_parts.u8: size 59 != manifest 60"):
        validate_bundle(root)
    _write(tmp_path, *models)
    onnx_p = root / "skull_regressor.onnx"
    b = bytearray(onnx_p.read_bytes())
    b[-5] ^= 0xFF
    onnx_p.write_bytes(bytes(b))
    with pytest.raises(BundleError, match=r"skull_regressor.onnx: SHA-256 mismatch"):
        validate_bundle(root)
    _write(tmp_path, *models)
    m = json.loads((root / "manifest.json").read_text())
    m["models"]["skull_decoder"]["inputs"][0]["name"] = "coeffs"
    (root / "manifest.json").write_text(json.dumps(m))
    with pytest.raises(BundleError, match=r"skull_decoder.onnx: inputs names"):
        validate_bundle(root)
    m["models"]["skull_decoder"]["inputs"][0]["name"] = "skull_coeffs"
    m["files"][0]["path"] = "../x"
    (root / "manifest.json").write_text(json.dumps(m))
    with pytest.raises(BundleError, match="bad file path"):
        validate_bundle(root)


def test_writer_rejects_bad_arrays_and_incomplete_complete_bundles(tmp_path, models):
    mods, arrs = models
    with pytest.raises(BundleError, match="dtype int64 not allowed"):
        _write(tmp_path, mods, {**arrs, "x": np.zeros(3, np.int64)})
    with pytest.raises(BundleError, match="contract dtype is uint32"):
        _write(tmp_path, mods, {**arrs, "skull_faces": arrs["skull_faces"].astype(np.float32)})
    with pytest.raises(BundleError, match="NaN"):
        _write(tmp_path, mods, {**arrs, "face_mean": np.full((2, 3), np.nan, np.float32)})
    with pytest.raises(BundleError, match="complete bundle needs"):
        write_bundle(tmp_path / "c", models=mods, arrays=arrs, name="t", version="0", description="", licenses=LIC,
                     num_shape=6, num_expression=0)
