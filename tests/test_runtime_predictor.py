"""Predictor plumbing on the test-fixture bundle: options, zero/many faces, huge images, threads, results."""
import json
from concurrent.futures import ThreadPoolExecutor

import numpy as np
import pytest

import cranio
from cranio.errors import OptionsError
from cranio.result_json import dumps, result_dict, validate_result

import bundle_fixtures as bf


@pytest.fixture(scope="module")
def bundle_dir(tmp_path_factory):
    return bf.build_fixture_bundle(tmp_path_factory.mktemp("b") / "bundle")


@pytest.fixture(scope="module")
def predictor(bundle_dir):
    return cranio.Predictor.from_bundle(bundle_dir)


def test_one_face_by_default_with_all_fields(predictor):
    faces = predictor.predict(bf.face_image())
    assert len(faces) == 1
    f = faces[0]
    assert f.box.shape == (4,) and f.box.dtype == np.float32
    assert f.box[0] < f.box[2] and f.box[1] < f.box[3]
    assert f.keypoints.shape == (6, 2) and f.landmarks.shape == (468, 3)
    assert 0 < f.score <= 1 and 0 <= f.presence <= 1
    assert set(f.face_params) == {"shape", "expression", "jaw", "rotation", "translation", "scale"}
    assert f.face_params["shape"].shape == (bf.K_SHAPE,) and f.face_params["scale"].shape == (1,)
    assert f.skull_coeffs.shape == (50,) and f.skull_coeffs.dtype == np.float32
    sv, sf, sp = bf.skull_template()
    assert f.skull.vertices.shape == sv.shape and np.array_equal(f.skull.faces, sf) and np.array_equal(f.skull.parts, sp)
    assert f.skull.part_names == tuple(bf.PART_NAMES)
    # Pose is the face_fit output and projects by the contract's weak-perspective formula.
    assert np.array_equal(f.pose.rotation, f.face_params["rotation"])
    p = f.skull_in_image()
    R = cranio.face.rotation_matrix(f.pose.rotation)
    ref = f.pose.scale * f.skull.vertices.astype(np.float64) @ R.T + f.pose.translation
    assert np.allclose(p, ref, atol=1e-3)


def test_max_faces_and_all_faces(bundle_dir):
    img = bf.face_image()
    all_faces = cranio.Predictor.from_bundle(bundle_dir, max_faces=0).predict(img)
    assert [round(f.score, 3) for f in all_faces] == [0.9, 0.8, 0.7]  # sorted by score
    two = cranio.Predictor.from_bundle(bundle_dir, max_faces=2).predict(img)
    assert len(two) == 2 and np.array_equal(two[1].box, all_faces[1].box)


def test_zero_faces_is_empty_list_not_exception(predictor, bundle_dir):
    assert predictor.predict(np.zeros((120, 160, 3), np.uint8)) == []
    strict = cranio.Predictor.from_bundle(bundle_dir, score_threshold=0.95)
    assert strict.predict(bf.face_image()) == []


def test_presence_threshold_drops_faces(bundle_dir):
    assert cranio.Predictor.from_bundle(bundle_dir, presence_threshold=0.98).predict(bf.face_image()) == []
    assert len(cranio.Predictor.from_bundle(bundle_dir, presence_threshold=0.96).predict(bf.face_image())) == 1


def test_sex_option_changes_coefficients(bundle_dir):
    img = bf.face_image()
    c = {s: cranio.Predictor.from_bundle(bundle_dir, sex=s).predict(img)[0].skull_coeffs for s in ("unknown", "male", "female")}
    assert not np.array_equal(c["male"], c["female"])
    assert np.allclose(c["unknown"], (c["male"] + c["female"]) / 2, atol=1e-4)  # fixture regressor is linear in sex
    assert np.array_equal(cranio.Predictor.from_bundle(bundle_dir).predict(img)[0].skull_coeffs, c["unknown"])


def test_full_range_option_uses_detector_full(bundle_dir):
    p = cranio.Predictor.from_bundle(bundle_dir, full_range=True)
    assert p.detector.key == "detector_full" and len(p.predict(bf.face_image())) == 1


def test_options_validated():
    for bad in (dict(max_faces=-1), dict(max_faces=None), dict(max_faces=1.5), dict(score_threshold=1.5),
                dict(score_threshold=float("nan")), dict(presence_threshold=-0.1), dict(num_threads=0), dict(sex="x"),
                dict(sex=None), dict(sex=0.5), dict(full_range="yes"), dict(output_skull=1),
                dict(output_face_params=False)):  # a skull needs the face fit
        with pytest.raises(OptionsError):
            cranio.PredictorOptions(**bad)
    with pytest.raises(TypeError):
        cranio.Predictor.from_bundle(None, options=cranio.PredictorOptions(), max_faces=2)


def test_huge_image_outputs_mapped_back_by_k(predictor):
    small = bf.face_image(2000, 1500)
    big = np.repeat(np.repeat(small, 3, axis=0), 3, axis=1)  # 6000x4500: k = 3, downscales back exactly to small
    f_small, f_big = predictor.predict(small)[0], predictor.predict(big)[0]
    k = np.float32(3)
    assert np.array_equal(f_big.box, f_small.box * k)
    assert np.array_equal(f_big.landmarks, f_small.landmarks * k)
    assert np.array_equal(f_big.keypoints, f_small.keypoints * k)
    assert np.array_equal(f_big.face_params["translation"], f_small.face_params["translation"] * k)
    assert np.array_equal(f_big.face_params["scale"], f_small.face_params["scale"] * k)
    assert np.array_equal(f_big.skull_coeffs, f_small.skull_coeffs)  # scale-free quantities unchanged


def test_threads_share_one_predictor_identically(predictor):
    rng = np.random.default_rng(0)
    images = [bf.face_image(320 + 32 * i, 240 + 16 * i) for i in range(4)] + \
             [(rng.integers(60, 200, (300, 400, 3))).astype(np.uint8)]
    ref = [predictor.predict(im) for im in images]

    def job(i):
        return i % len(images), predictor.predict(images[i % len(images)])

    with ThreadPoolExecutor(max_workers=8) as ex:
        results = list(ex.map(job, range(40)))
    for i, faces in results:
        assert len(faces) == len(ref[i])
        for a, b in zip(faces, ref[i]):
            assert np.array_equal(a.landmarks, b.landmarks) and np.array_equal(a.skull.vertices, b.skull.vertices)
            assert np.array_equal(a.skull_coeffs, b.skull_coeffs)


def test_result_json_roundtrip_and_schema(predictor, bundle_dir):
    faces = predictor.predict(bf.face_image())
    d = result_dict("photo.jpg", (640, 480), predictor.bundle, faces, [{"skull": "photo.skull.obj"}])
    validate_result(d)
    back = json.loads(dumps(d))
    assert back["schema"] == "cranio.result" and back["schema_version"] == 1
    assert back["image_size"] == [640, 480]
    assert back["bundle"] == {"name": "test-fixture", "version": "0.0.1"}
    f = back["faces"][0]
    assert np.array_equal(np.asarray(f["landmarks"], np.float32), faces[0].landmarks)  # exact float32 values
    assert f["outputs"] == {"skull": "photo.skull.obj"}
    with pytest.raises(ValueError):
        validate_result({**back, "schema_version": 2})


def test_predict_accepts_path_and_bytes(predictor, tmp_path):
    import cv2
    img = bf.face_image()
    ok, buf = cv2.imencode(".png", img[:, :, ::-1])
    (tmp_path / "p.png").write_bytes(buf.tobytes())
    a = predictor.predict(img)[0]
    for src in (tmp_path / "p.png", buf.tobytes()):
        b = predictor.predict(src)[0]
        assert np.array_equal(a.landmarks, b.landmarks)


def test_bad_inputs_raise_clear_errors(predictor, tmp_path):
    with pytest.raises(cranio.ImageError, match="file not found"):
        predictor.predict(tmp_path / "nope.jpg")
    with pytest.raises(cranio.ImageError, match="float"):
        predictor.predict(np.full((10, 10, 3), np.nan, np.float32))


def test_zip_bundle_predicts_the_same(bundle_dir, tmp_path):
    z = bf.build_fixture_bundle(tmp_path / "zipped", as_zip=True)
    a = cranio.Predictor.from_bundle(z).predict(bf.face_image())[0]
    b = cranio.Predictor.from_bundle(bundle_dir).predict(bf.face_image())[0]
    assert np.array_equal(a.skull.vertices, b.skull.vertices)


def _bitwise(a, b):
    return a.dtype == b.dtype and a.shape == b.shape and a.tobytes() == b.tobytes()


@pytest.mark.parametrize("bundle_name", ["fixture", "default"])
def test_stage_options_skip_stages_and_keep_landmarks_bitwise(bundle_name, bundle_dir):
    """Landmarks only (no face fit, no skull) and face fit without skull: the skipped stages open no
    session, their Face fields are None and the JSON omits them; everything computed is bitwise the full
    predict's (the fixture bundle and the real default one on a real photo)."""
    from pathlib import Path
    if bundle_name == "fixture":
        bundle, img = bundle_dir, bf.face_image()
    else:
        bundle = Path(cranio.__file__).parent / "models" / "default"
        img = str(Path(cranio.__file__).parent / "samples" / "astronaut_640x480.jpg")
    full = cranio.Predictor.from_bundle(bundle)
    lm_only = cranio.Predictor.from_bundle(bundle, output_face_params=False, output_skull=False)
    no_skull = cranio.Predictor.from_bundle(bundle, output_skull=False)
    assert lm_only.face_fit is None and lm_only.skull_regressor is None and lm_only.skull_decoder is None
    assert {"face_fit", "skull_regressor", "skull_decoder"}.isdisjoint(lm_only.load_timings)
    assert no_skull.face_fit is not None and no_skull.skull_regressor is None and "skull_decoder" not in no_skull.load_timings
    (f,), (a,), (b,) = full.predict(img), lm_only.predict(img), no_skull.predict(img)
    for g in (a, b):
        for name in ("box", "keypoints", "landmarks"):
            assert _bitwise(getattr(g, name), getattr(f, name)), name
        assert g.score == f.score and g.presence == f.presence and g.skull is None and g.skull_coeffs is None
    assert a.face_params is None and a.pose is None
    assert set(b.face_params) == set(f.face_params) and all(_bitwise(b.face_params[k], f.face_params[k]) for k in f.face_params)
    da, db = result_dict("x.png", (10, 10), full.bundle, [a]), result_dict("x.png", (10, 10), full.bundle, [b])
    validate_result(da), validate_result(db)
    assert "face_params" not in da["faces"][0] and "skull_coeffs" not in da["faces"][0]
    assert "face_params" in db["faces"][0] and "skull_coeffs" not in db["faces"][0] and "skull_sd_mm" not in db["faces"][0]
    with pytest.raises(OptionsError, match="output_skull"):
        no_skull.predict_person([img])
    with pytest.raises(ValueError, match="no skull"):
        b.skull_in_image()


def test_cli_landmarks_only_and_no_skull(bundle_dir, tmp_path):
    """cranio predict --landmarks-only / --no-skull: the JSON has what was computed (the landmarks the full
    run's, bit for bit as JSON doubles), no mesh is written, and flags that need a skull are usage errors."""
    import cv2
    from cranio.cli import main

    photo = tmp_path / "face.png"
    cv2.imwrite(str(photo), bf.face_image()[:, :, ::-1])
    docs = {}
    for flag in ("", "--landmarks-only", "--no-skull"):
        out = tmp_path / (flag.strip("-") or "full")
        assert main(["predict", str(photo), "-o", str(out), "--bundle", str(bundle_dir), "-q", *([flag] if flag else [])]) == 0
        docs[flag] = json.loads((out / "face.json").read_text())
        validate_result(docs[flag])
        assert (out / "face.skull.obj").exists() == (flag == "")
    full, lm, fit = (docs[k]["faces"][0] for k in ("", "--landmarks-only", "--no-skull"))
    assert lm["landmarks"] == full["landmarks"] == fit["landmarks"] and lm["box"] == full["box"]
    assert "face_params" not in lm and "skull_coeffs" not in lm and lm["outputs"] == {}
    assert fit["face_params"] == full["face_params"] and "skull_coeffs" not in fit
    base = ["predict", str(photo), "-o", str(tmp_path / "x"), "--bundle", str(bundle_dir), "--no-skull"]
    for extra in (["--parts"], ["--overlay"]):
        assert main(base + extra) == 2
    with pytest.raises(SystemExit) as e:  # argparse: the two flags exclude each other
        main(base + ["--landmarks-only"])
    assert e.value.code == 2
