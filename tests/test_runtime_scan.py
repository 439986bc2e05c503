"""Scan input (Predictor.predict_scan, `cranio predict scan.ply`) plumbing on the test-fixture bundle.

The face-model fit itself is cranio.scan_fit's (tested by its owner); here: the skull comes back in the
scan's frame consistently with the fitted parameters, JSON/mesh outputs, and bad scans.
"""
import json

import numpy as np
import pytest

import cranio
from cranio import scan_fit
from cranio.cli import main
from cranio.face import rotation_matrix
from cranio.result_json import validate_result

import bundle_fixtures as bf

R_TRUE = rotation_matrix([0.3, -1.2, 0.5])
T_TRUE = np.array([100.0, -40.0, 500.0])


@pytest.fixture(scope="module")
def setup(tmp_path_factory):
    d = tmp_path_factory.mktemp("scan")
    bundle = bf.build_fixture_bundle(d / "bundle")
    pred = cranio.Predictor.from_bundle(bundle)
    model = pred._face_model()
    rng = np.random.default_rng(5)
    v = scan_fit.decode_face(model, rng.normal(0, 1, bf.K_SHAPE), rng.normal(0, 0.5, bf.K_EXPR), 0.1)
    scan = cranio.Mesh(v @ R_TRUE.T + T_TRUE, pred.bundle.arrays["face_faces"])
    path = scan.save(d / "face_scan.ply")
    faces = pred.predict_scan(path)
    return bundle, pred, path, scan, faces


def test_scan_gives_skull_in_scan_frame(setup):
    _, pred, _, scan, faces = setup
    assert len(faces) == 1
    f = faces[0]
    assert f.skull_frame == "scan" and f.pose is None and f.box is None
    assert f.scan_fit["residual_mm"] < 2.0 and f.scan_fit["inlier_fraction"] > 0.5
    # consistency: skull = placement(decoder(regressor(shape), jaw)) with the reported parameters
    p = f.face_params
    coeffs = pred.skull_regressor.run(p["shape"][None], 0.5)
    assert np.array_equal(coeffs[0], f.skull_coeffs)
    head = pred.skull_decoder.run(coeffs, p["jaw"][None], p["shape"][None])[0].astype(np.float64)
    placed = p["scale"][0] * head @ rotation_matrix(p["rotation"]).T + p["translation"]
    assert np.abs(placed - f.skull.vertices).max() < 1e-2
    # the fitted placement is near the one the scan was made with: the fixture's face is a smooth
    # ellipsoid cap, so only its forward axis and its apex are determined (roll about the forward
    # axis is not; the default model's fits are tested to a few degrees in test_scan_fit.py)
    r_fit = rotation_matrix(p["rotation"])
    assert np.degrees(np.arccos(np.clip(r_fit[:, 2] @ R_TRUE[:, 2], -1, 1))) < 15
    apex = np.array([0.0, 20.0, 100.0])
    assert np.linalg.norm((r_fit @ apex + p["translation"]) - (R_TRUE @ apex + T_TRUE)) < 25
    d = f.to_dict()
    assert d["skull_frame"] == "scan" and "landmarks" not in d and len(d["skull_coeffs"]) == 50


def test_scan_mesh_object_input(setup):
    _, pred, _, scan, faces = setup
    f = pred.predict_scan(scan)[0]  # a Mesh object instead of a path: same fit
    assert np.allclose(f.skull.vertices, faces[0].skull.vertices, atol=1e-3)


def test_cli_scan_input(setup, tmp_path):
    bundle, _, path, _, faces = setup
    out = tmp_path / "out"
    assert main(["predict", str(path), "-o", str(out), "--bundle", str(bundle), "--format", "stl", "-q"]) == 0
    doc = json.loads((out / "face_scan.json").read_text())
    validate_result(doc)
    assert doc["input_type"] == "scan" and "image_size" not in doc
    assert doc["faces"][0]["outputs"]["skull"] == "face_scan.skull.stl"
    assert np.allclose(doc["faces"][0]["skull_coeffs"], faces[0].skull_coeffs, atol=1e-5)


def test_bad_scans(setup, tmp_path):
    bundle, pred, _, _, _ = setup
    (tmp_path / "empty.stl").write_bytes(b"")
    with pytest.raises(cranio.ScanError, match="empty"):
        pred.predict_scan(tmp_path / "empty.stl")
    (tmp_path / "tiny.obj").write_text("v 0 0 0\nv 1 0 0\nv 0 1 0\nv 0 0 1\nf 1 2 3\nf 1 3 4\n")
    with pytest.raises(cranio.ScanError, match="tiny.obj"):
        pred.predict_scan(tmp_path / "tiny.obj")
    with pytest.raises(cranio.ScanError, match="no vertices"):
        pred.predict_scan(object())
    rc = main(["predict", str(tmp_path / "empty.stl"), "-o", str(tmp_path / "o"), "--bundle", str(bundle), "-q"])
    assert rc == 4


def test_cli_refuses_scan_without_face(setup, tmp_path, capsys):
    """A scan with no face in it (a sphere, random points) is exit 3 with the reason, and no skull. On the
    default bundle: the fixture bundle's face is itself a smooth ellipsoid cap, which a sphere fits."""
    from pathlib import Path
    bundle = Path(cranio.__file__).parent / "models" / "default"
    if not (bundle / "manifest.json").exists():
        pytest.skip("default bundle not built in this checkout")
    trimesh = pytest.importorskip("trimesh")
    s = trimesh.creation.icosphere(3, radius=95.0)
    path = cranio.Mesh(np.asarray(s.vertices), np.asarray(s.faces)).save(tmp_path / "ball.ply")
    rng = np.random.default_rng(0)
    cloud = tmp_path / "cloud.ply"
    cloud.write_text("ply\nformat ascii 1.0\nelement vertex 3000\nproperty float x\nproperty float y\n"
                     "property float z\nend_header\n" + "\n".join(" ".join(f"{x:.3f}" for x in p)
                                                            for p in rng.uniform(-150, 150, (3000, 3))) + "\n")
    for p in (path, cloud):
        out = tmp_path / ("out_" + p.stem)
        capsys.readouterr()
        assert main(["predict", str(p), "-o", str(out), "--bundle", str(bundle), "-q"]) == 3
        err = capsys.readouterr().err
        assert "no face found in scan: " in err, err
        assert not list(out.glob("*.skull.*"))
    with pytest.raises(cranio.NoFaceInScan, match="no face found in scan"):
        cranio.Predictor.from_bundle(str(bundle)).predict_scan(path)
