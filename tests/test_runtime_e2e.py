"""End to end on the REAL embedded default bundle (sdk/cranio/models/default): photo -> skull.

Skips, loudly, only if the default bundle has not been built/committed in this checkout.
CRANIO_E2E_BUNDLE=/path/to/bundle runs the same tests on a candidate bundle before it is committed.
"""
import json
import os
import warnings
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path

import cv2
import numpy as np
import pytest

import cranio
from cranio.bench import sample_image_path
from cranio.cli import main
from cranio.face import rotation_matrix
from cranio.result_json import validate_result

REPO = Path(__file__).resolve().parents[1]
SAMPLE = sample_image_path() or REPO / "sdk" / "cranio" / "samples" / "astronaut_640x480.jpg"


E2E_BUNDLE = os.environ.get("CRANIO_E2E_BUNDLE")
BUNDLE_ARGS = ["--bundle", E2E_BUNDLE] if E2E_BUNDLE else []


def _default_or_skip():
    if E2E_BUNDLE:
        return cranio.Bundle.load(E2E_BUNDLE)
    path = cranio.Bundle.default_path()
    if not (path / "manifest.json").is_file():
        msg = (f"REAL DEFAULT BUNDLE ABSENT at {path}: end-to-end tests on the real models are NOT running. "
               "Build it with the bundle builder (see docs) and commit it.")
        warnings.warn(msg)
        pytest.skip(msg)
    return cranio.Bundle.default()


@pytest.fixture(scope="module")
def predictor():
    return cranio.Predictor.from_bundle(_default_or_skip())


@pytest.fixture(scope="module")
def sample_rgb():
    return cranio.load_image(SAMPLE)


def test_default_bundle_validates_and_opens(predictor):
    b = predictor.bundle
    assert b.manifest["num_skull_coeffs"] == 50
    assert b.manifest["landmark_scheme"] in ("mediapipe_face_mesh_468", "mediapipe_attention_mesh_478")
    assert b.licenses, "the default bundle must carry licences and credit lines"


def test_photo_to_skull(predictor, sample_rgb):
    faces = predictor.predict(SAMPLE)
    assert len(faces) == 1
    f = faces[0]
    assert f.score > 0.7 and f.presence > 0.5
    x0, y0, x1, y1 = f.box
    # the astronaut's face in the 640x480 sample lies around x 220-345, y 90-220
    cx, cy = (x0 + x1) / 2, (y0 + y1) / 2
    assert 230 < cx < 340 and 110 < cy < 210 and 80 < x1 - x0 < 200
    lm = f.landmarks
    assert lm.shape == (468, 3) and np.isfinite(lm).all()
    pad = 0.25 * (x1 - x0)
    inside = (lm[:, 0] > x0 - pad) & (lm[:, 0] < x1 + pad) & (lm[:, 1] > y0 - pad) & (lm[:, 1] < y1 + pad)
    assert inside.mean() > 0.95
    for k, v in f.face_params.items():
        assert np.isfinite(v).all(), k
    assert f.pose.scale > 0
    # near-frontal portrait: head->camera rotation within 40 degrees of diag(1, -1, -1)
    r = np.diag([1.0, -1.0, -1.0]).T @ rotation_matrix(f.pose.rotation)
    angle = np.degrees(np.arccos(np.clip((np.trace(r) - 1) / 2, -1, 1)))
    assert angle < 40, angle
    v = f.skull.vertices
    assert np.isfinite(v).all() and len(v) == len(predictor.bundle.arrays["skull_parts"])
    ext = v.max(0) - v.min(0)  # x width, y height, z length (mm)
    assert 100 < ext[0] < 200 and 120 < ext[1] < 260 and 140 < ext[2] < 260, ext
    assert np.isfinite(f.skull_coeffs).all() and np.abs(f.skull_coeffs).max() < 10
    # the projected skull covers the face: its projected centroid is near the landmark centroid
    p = f.skull_in_image()
    assert np.linalg.norm(p[:, :2].mean(0) - lm[:, :2].mean(0)) < 0.6 * (x1 - x0)


def test_no_face_gives_empty_list(predictor):
    assert predictor.predict(np.full((480, 640, 3), 127, np.uint8)) == []
    noise = np.random.default_rng(0).integers(0, 256, (480, 640, 3), dtype=np.uint8)
    assert predictor.predict(noise) == []


def test_many_faces(predictor, sample_rgb):
    crop = sample_rgb[40:300, 150:410]  # 260x260 around the face
    two = np.ascontiguousarray(np.concatenate([crop, crop[:, ::-1]], axis=1))  # two people side by side
    faces = cranio.Predictor.from_bundle(predictor.bundle, max_faces=0).predict(two)
    assert len(faces) == 2
    xs = sorted(float((f.box[0] + f.box[2]) / 2) for f in faces)
    assert xs[0] < 260 < xs[1]
    assert len(predictor.predict(two)) == 1  # default max_faces = 1
    # small faces in a wide frame: the full-range detector finds both
    wide = np.ascontiguousarray(np.concatenate([sample_rgb, sample_rgb[:, ::-1]], axis=1))
    faces = cranio.Predictor.from_bundle(predictor.bundle, max_faces=0, full_range=True).predict(wide)
    assert len(faces) == 2


def test_exif_rotated_photo_same_face(predictor, sample_rgb, tmp_path):
    from PIL import Image
    stored = np.ascontiguousarray(np.rot90(sample_rgb, 1))  # stored rotated 90 deg counter-clockwise
    im = Image.fromarray(stored)
    exif = im.getexif()
    exif[0x0112] = 6  # display: rotate 90 deg clockwise -> upright
    im.save(tmp_path / "rot.jpg", "JPEG", quality=95, exif=exif.tobytes())
    a = predictor.predict(sample_rgb)[0]
    b = predictor.predict(tmp_path / "rot.jpg")[0]
    assert np.abs(a.box - b.box).max() < 6  # JPEG re-encoding moves things by a pixel or two


def test_huge_image_downscaled_and_mapped_back(predictor, sample_rgb):
    big = cv2.resize(sample_rgb, (640 * 4, 480 * 4), interpolation=cv2.INTER_CUBIC)  # 2560 px -> k = 2
    a = predictor.predict(sample_rgb)[0]
    b = predictor.predict(big)[0]
    assert np.abs(b.box / 4 - a.box).max() < 4
    assert np.abs(b.landmarks[:, :2] / 4 - a.landmarks[:, :2]).mean() < 2
    assert abs(b.pose.scale / 4 - a.pose.scale) / a.pose.scale < 0.05


def test_threads_identical_on_real_models(predictor, sample_rgb):
    ref = predictor.predict(sample_rgb)[0]
    flipped = np.ascontiguousarray(sample_rgb[:, ::-1])
    ref_f = predictor.predict(flipped)[0]
    with ThreadPoolExecutor(4) as ex:
        res = list(ex.map(lambda i: predictor.predict(sample_rgb if i % 2 == 0 else flipped)[0], range(12)))
    for i, f in enumerate(res):
        r = ref if i % 2 == 0 else ref_f
        assert np.array_equal(f.landmarks, r.landmarks) and np.array_equal(f.skull.vertices, r.skull.vertices)


def test_cli_on_default_bundle(tmp_path, predictor):
    out = tmp_path / "out"
    rc = main(["predict", str(SAMPLE), "-o", str(out), "--format", "glb", "--overlay", "--parts", "-q", *BUNDLE_ARGS])
    assert rc == 0
    doc = json.loads((out / "astronaut_640x480.json").read_text())
    validate_result(doc)
    assert len(doc["faces"]) == 1 and len(doc["faces"][0]["skull_coeffs"]) == 50
    assert (out / "astronaut_640x480.skull.glb").stat().st_size > 1000
    assert (out / "astronaut_640x480.overlay.png").exists()
    assert main(["info", *BUNDLE_ARGS]) == 0


def test_scan_to_skull_on_real_face_model(predictor, tmp_path):
    """A synthetic scan made from the bundle's own face model (random identity, any placement) gives the
    skull that the true face parameters give, placed in the scan's frame."""
    from cranio import scan_fit
    model = predictor._face_model()
    rng = np.random.default_rng(3)
    k = model["shape_basis"].shape[0]
    shape = rng.normal(0, 1, k)
    verts = scan_fit.decode_face(model, shape, None, 0.05)
    rot, t = rotation_matrix([0.4, 2.0, -0.3]), np.array([-200.0, 35.0, 900.0])
    path = cranio.Mesh(verts @ rot.T + t, model["faces"]).save(tmp_path / "scan.ply")
    f = predictor.predict_scan(path)[0]
    assert f.skull_frame == "scan" and f.scan_fit["residual_mm"] < 1.0
    coeffs = predictor.skull_regressor.run(shape[None].astype(np.float32), 0.5)
    head = predictor.skull_decoder.run(coeffs, np.array([[0.05]], np.float32),
                                       shape[None].astype(np.float32))[0].astype(np.float64)
    truth = head @ rot.T + t
    err = np.linalg.norm(f.skull.vertices - truth, axis=1)
    # measured 1.02 mm on the clean-template bundle (0.12 mm on the first real bundle): the surface fits to
    # 0.1 mm, but the prior (noise_mm=1) shrinks face components the surface barely observes (shape RMS
    # error 0.41-0.54 SD on seeds 3-5), and the regressor carries that into the skull
    assert err.mean() < 1.5, err.mean()
