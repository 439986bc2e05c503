"""Bundle loading and validation (docs/contract.md loader rules) on the test-fixture bundle."""
import json
import os
import shutil
import zipfile

import numpy as np
import pytest

import cranio
from cranio.bundle import Bundle
from cranio.errors import BundleError

import bundle_fixtures as bf


@pytest.fixture(scope="module")
def pristine(tmp_path_factory):
    return bf.build_fixture_bundle(tmp_path_factory.mktemp("b") / "bundle")


@pytest.fixture
def bundle_dir(pristine, tmp_path):
    d = tmp_path / "bundle"
    shutil.copytree(pristine, d)
    return d


def test_loads_directory_and_reports_contents(pristine):
    b = Bundle.load(pristine)
    assert b.name == "test-fixture" and b.version == "0.0.1"
    assert set(bf.model_io(1)) <= set(b.models)
    assert b.arrays["skull_faces"].dtype == np.uint32 and b.arrays["skull_faces"].shape[1] == 3
    assert b.arrays["skull_parts"].dtype == np.uint8
    assert b.arrays["face_shape_basis"].shape == (bf.K_SHAPE, 468, 3)
    assert b.part_names == bf.PART_NAMES
    assert b.thresholds["detection_score"] == 0.5


def test_loads_zip_flat_and_with_top_folder(pristine, tmp_path):
    flat = tmp_path / "flat.zip"
    nested = tmp_path / "nested.zip"
    with zipfile.ZipFile(flat, "w") as zf, zipfile.ZipFile(nested, "w") as zn:
        for p in pristine.iterdir():
            zf.write(p, p.name)
            zn.write(p, "mybundle/" + p.name)
    ref = Bundle.load(pristine)
    for z in (flat, nested):
        b = Bundle.load(z)
        assert b.name == ref.name
        assert np.array_equal(b.arrays["skull_faces"], ref.arrays["skull_faces"])
        assert b.model_bytes("detector") == ref.model_bytes("detector")


def _err(path) -> str:
    with pytest.raises(BundleError) as ei:
        Bundle.load(path)
    return str(ei.value)


def test_missing_bundle_and_manifest(tmp_path):
    assert "bundle not found" in _err(tmp_path / "nope")
    (tmp_path / "empty").mkdir()
    assert "manifest.json" in _err(tmp_path / "empty") and "missing" in _err(tmp_path / "empty")
    (tmp_path / "x.txt").write_text("hello")
    assert "not a bundle" in _err(tmp_path / "x.txt")
    (tmp_path / "bad.zip").write_bytes(b"PK\x03\x04garbage")
    assert "zip" in _err(tmp_path / "bad.zip")


def test_checksum_mismatch_names_file(bundle_dir):
    p = bundle_dir / "skull_decoder.onnx"
    data = bytearray(p.read_bytes())
    data[len(data) // 2] ^= 0xFF  # same size, one flipped byte
    p.write_bytes(bytes(data))
    msg = _err(bundle_dir)
    assert "skull_decoder.onnx" in msg and "SHA-256 mismatch" in msg


def test_truncated_file_byte_count(bundle_dir):
    p = bundle_dir / "skull_parts.u8"
    p.write_bytes(p.read_bytes()[:-3])
    msg = _err(bundle_dir)
    assert "skull_parts.u8" in msg and "manifest says" in msg


def test_missing_file(bundle_dir):
    (bundle_dir / "landmarker.onnx").unlink()
    msg = _err(bundle_dir)
    assert "landmarker.onnx" in msg and "missing" in msg


def test_bad_json_and_schema(bundle_dir):
    mp = bundle_dir / "manifest.json"
    good = mp.read_text()
    mp.write_text(good[:-20])
    assert "not valid UTF-8 JSON" in _err(bundle_dir)
    m = json.loads(good)
    m["schema_version"] = 2
    mp.write_text(json.dumps(m))
    assert "schema_version 2 is not supported" in _err(bundle_dir)
    m["schema_version"], m["schema"] = 1, "something.else"
    mp.write_text(json.dumps(m))
    assert "schema is 'something.else'" in _err(bundle_dir)


@pytest.mark.parametrize("bad", ["../evil.onnx", "/etc/passwd", "a/../../b", "C:/x.onnx", "sub\\x.onnx", "./x"])
def test_unsafe_paths_rejected(bundle_dir, bad):
    bf.rewrite_manifest(bundle_dir, lambda m: m["files"][0].update(path=bad))
    assert "unsafe path" in _err(bundle_dir)


def test_model_file_must_be_listed(bundle_dir):
    def edit(m):
        m["files"] = [f for f in m["files"] if f["path"] != "face_fit.onnx"]
    bf.rewrite_manifest(bundle_dir, edit)
    msg = _err(bundle_dir)
    assert "face_fit.onnx" in msg and "not listed" in msg


def test_required_model_missing(bundle_dir):
    bf.rewrite_manifest(bundle_dir, lambda m: m["models"].pop("skull_regressor"))
    assert "skull_regressor" in _err(bundle_dir)


def test_array_shape_vs_bytes(bundle_dir):
    def edit(m):
        m["arrays"]["face_mean"]["shape"] = [468, 2]
    bf.rewrite_manifest(bundle_dir, edit)
    msg = _err(bundle_dir)
    assert "face_mean.f32" in msg and "needs" in msg


def test_array_dtype_not_allowed(bundle_dir):
    bf.rewrite_manifest(bundle_dir, lambda m: m["arrays"]["face_mean"].update(dtype="float64"))
    assert "float64" in _err(bundle_dir)


def test_face_index_out_of_range(bundle_dir):
    p = bundle_dir / "skull_faces.u32"
    f = np.frombuffer(p.read_bytes(), "<u4").copy()
    f[0] = 10 ** 6
    p.write_bytes(f.tobytes())
    bf.refresh_checksum(bundle_dir, "skull_faces.u32")  # past the checksum: the topology check must catch it
    msg = _err(bundle_dir)
    assert "skull_faces" in msg and "out of range" in msg


def test_session_io_mismatch_detected(bundle_dir):
    def edit(m):
        m["models"]["skull_regressor"]["outputs"][0]["shape"] = ["N", 49]
    bf.rewrite_manifest(bundle_dir, edit)
    b = Bundle.load(bundle_dir)  # file-level checks pass
    with pytest.raises(BundleError) as ei:
        cranio.Predictor(b)
    assert "skull_regressor.onnx" in str(ei.value) and "dim 1 is 50" in str(ei.value)


def test_session_io_name_and_dtype_mismatch(bundle_dir):
    bf.rewrite_manifest(bundle_dir, lambda m: m["models"]["landmarker"]["inputs"][1].update(name="roi"))
    with pytest.raises(BundleError) as ei:
        cranio.Predictor.from_bundle(bundle_dir)
    assert "landmarker.onnx" in str(ei.value)


def test_wrong_dtype_vs_session(bundle_dir):
    bf.rewrite_manifest(bundle_dir, lambda m: m["models"]["detector"]["inputs"][0].update(dtype="float32"))
    with pytest.raises(BundleError) as ei:
        cranio.Predictor.from_bundle(bundle_dir)
    assert "detector.onnx" in str(ei.value) and "uint8" in str(ei.value)


def test_model_bytes_not_onnx(bundle_dir):
    (bundle_dir / "face_fit.onnx").write_bytes(b"not an onnx model at all")
    bf.refresh_checksum(bundle_dir, "face_fit.onnx")
    with pytest.raises(BundleError) as ei:
        cranio.Predictor.from_bundle(bundle_dir)
    assert "face_fit.onnx" in str(ei.value) and "cannot load" in str(ei.value)


def test_symlink_out_of_bundle_refused(bundle_dir, tmp_path):
    outside = tmp_path / "outside.u8"
    shutil.copy(bundle_dir / "skull_parts.u8", outside)
    (bundle_dir / "skull_parts.u8").unlink()
    os.symlink(outside, bundle_dir / "skull_parts.u8")
    assert "outside the bundle" in _err(bundle_dir)


def test_zip_member_larger_than_manifest_says(bundle_dir, tmp_path):
    z = tmp_path / "b.zip"
    with zipfile.ZipFile(z, "w", zipfile.ZIP_DEFLATED) as zf:
        for p in bundle_dir.iterdir():
            data = p.read_bytes() + (b"\0" * 1000 if p.name == "skull_parts.u8" else b"")
            zf.writestr(p.name, data)
    msg = _err(z)
    assert "skull_parts.u8" in msg and "more than expected" in msg


def test_default_bundle_path_is_package_data():
    p = Bundle.default_path()
    assert p.parts[-2:] == ("models", "default")


def test_named_embedded_bundles():
    assert isinstance(Bundle.packaged(), list)
    with pytest.raises(BundleError, match="bundle not found"):
        Bundle.load("no-such-embedded-bundle")
