"""One skull from several photos of one person (sdk/cranio/person.py, Predictor.predict_person, --same-person).

Synthetic views of held-out subjects (tests/data/skull_heldout_small.npz true shapes, faces from the default
bundle's face model, photos from cranio_export.skull.views) go through the bundle's own face_fit."""
from __future__ import annotations

import json
from pathlib import Path

import cv2
import numpy as np
import pytest

from cranio import Predictor
from cranio.cli import EXIT_NO_FACE, EXIT_OK, main
from cranio.face import Face, Pose
from cranio.mesh import Mesh
from cranio.person import NoUsableView, PersonModel, combine_shapes, predict_person
from cranio.joint_fit import JOINT, joint_fit

DATA = Path(__file__).parent / "data" / "skull_heldout_small.npz"
SAMPLE = Path(__file__).resolve().parents[1] / "sdk" / "cranio" / "samples" / "astronaut_640x480.jpg"
NV = 5


@pytest.fixture(scope="module")
def predictor():
    return Predictor.from_bundle(None)


@pytest.fixture(scope="module")
def views(predictor):
    """face_fit outputs [S, NV] for NV synthetic photos of each held-out subject, plus the true shapes."""
    from cranio_export.skull.views import synthetic_landmarks

    with np.load(DATA) as z:
        shape = z["shape"].astype(np.float64)[:12]
    a = predictor.bundle.arrays
    faces = a["face_mean"][None] + np.einsum("sk,kvd->svd", shape, a["face_shape_basis"])
    rng = np.random.default_rng(7)
    fits = [predictor.face_fit.run(synthetic_landmarks(faces, rng)) for _ in range(NV)]
    return shape, {k: np.stack([f[k] for f in fits], 1) for k in fits[0]}


def _face(fit, i, v, landmarks=None):
    params = {k: np.asarray(fit[k][i, v], np.float32).reshape(-1) for k in fit if k != "landmarks"}
    pose = Pose(params["rotation"], params["translation"], float(params["scale"][0]))
    return Face(None, 0.9, None, landmarks, None, params, np.zeros(50, np.float32),
                Mesh(np.zeros((3, 3), np.float32), np.zeros((1, 3), np.uint32)), pose)


@pytest.fixture(scope="module")
def photo_views(predictor):
    """Like ``views`` with a random expression per photo (as benchmarks/multiview_eval.py), keeping each
    photo's landmarks and true focal length: [S, NV] face_fit outputs, landmarks [S, NV, 468, 3], focal [S, NV]."""
    from cranio_export.skull.views import synthetic_views

    with np.load(DATA) as z:
        shape = z["shape"].astype(np.float64)[:8]
    a = predictor.bundle.arrays
    eb = a["face_expression_basis"].astype(np.float64)
    faces = a["face_mean"][None] + np.einsum("sk,kvd->svd", shape, a["face_shape_basis"].astype(np.float64))
    fits, lms, foc = [], [], []
    for v in range(NV):
        rng = np.random.default_rng([21, v])
        e = np.where(rng.uniform(size=(len(shape), len(eb))) < 0.35, rng.uniform(size=(len(shape), len(eb))), 0.0)
        out = list(synthetic_views(faces + np.einsum("se,evd->svd", e, eb), rng))
        lm = np.stack([o[0] for o in out]).astype(np.float32)
        fits.append(predictor.face_fit.run(lm))
        lms.append(lm)
        foc.append([o[2] for o in out])
    fit = {k: np.stack([f[k] for f in fits], 1) for k in fits[0]}
    return shape, fit, np.stack(lms, 1), np.array(foc).T


SIZE = (1000, 1333)  # skull.views.synthetic_views' frame


def test_joint_fit_beats_the_mean_of_views(predictor, photo_views):
    """On photos with independent landmark noise (multiview_eval's camera) the perspective joint fit recovers
    the identity far better than averaging face_fit's shapes (whose error is a per-subject bias), improves
    with views, and finds each photo's focal length without EXIF."""
    shape, fit, lms, foc = photo_views
    sex = 0.5
    ref = predictor.skull_regressor.run(shape.astype(np.float32), sex)
    err = {"mean": [], 2: [], 3: []}
    focal_err = []
    for i in range(len(shape)):
        faces3 = [_face(fit, i, v, lms[i, v]) for v in range(3)]
        mean = predict_person(predictor, faces3, [""] * 3)  # the runtime: the weighted mean
        err["mean"].append(np.sum((mean.skull_coeffs - ref[i]) ** 2))
        for n in (2, 3):
            res = predict_person(predictor, faces3[:n], [""] * n, [SIZE] * n, joint=True)
            assert res.combination == "joint" and res.num_used == n and res.joint_mahalanobis2 <= JOINT["max_d2"]
            err[n].append(np.sum((res.skull_coeffs - ref[i]) ** 2))
        # one view: face_fit's own shape (the joint fit needs JOINT["min_views"] = 2)
        one = predict_person(predictor, faces3[:1], [""], [SIZE], joint=True)
        assert one.combination == "mean" and one.joint_mahalanobis2 is None
        j = joint_fit(predictor._face_model(), list(lms[i, :3]), [_face(fit, i, v).face_params for v in range(3)],
                      [SIZE] * 3)
        focal_err.append(np.log(j.focal_px / foc[i, :3]))
        assert j.shape.shape == (shape.shape[1],) and j.expression.shape == (3, fit["expression"].shape[2])
    m, two, three = (float(np.mean(err[k])) for k in ("mean", 2, 3))
    assert three < two < m and three < 0.3 * m, (m, two, three)  # measured 23.4 / 3.1 / 2.2 (8 subjects)
    assert np.sqrt(np.mean(np.square(focal_err))) < 0.15  # default 35 mm-equivalent prior; truth 24-70 mm


def test_joint_fit_robust_to_missing_and_wrong_landmarks(predictor, photo_views):
    """NaN landmarks are dropped; a few grossly wrong ones (an occluder) move the shape little (Huber)."""
    shape, fit, lms, _ = photo_views
    fm = predictor._face_model()
    inits = [_face(fit, 0, v).face_params for v in range(3)]
    clean = joint_fit(fm, list(lms[0, :3]), inits, [SIZE] * 3)
    bad = lms[0, :3].copy()
    rng = np.random.default_rng(0)
    bad[0, rng.choice(468, 40, replace=False)] = np.nan
    bad[1, rng.choice(468, 20, replace=False), :2] += 60.0  # ~ an inter-ocular distance off
    dirty = joint_fit(fm, list(bad), inits, [SIZE] * 3)
    assert np.all(np.isfinite(dirty.shape))
    e_clean = np.sqrt(np.mean((clean.shape - shape[0]) ** 2))
    e_dirty = np.sqrt(np.mean((dirty.shape - shape[0]) ** 2))
    assert e_dirty < e_clean + 0.1 and e_dirty < 0.5, (e_clean, e_dirty)


def test_joint_fit_not_trusted_on_real_photos(predictor):
    """Real photos (the sample, mirrored and rotated: one person): the joint fit's shape lands far outside
    face_fit's error model (Mahalanobis² 420-560 measured, synthetic photos <= 130), so predict_person(joint=True)
    keeps the mean: its skull is the runtime's predict_person's, bit for bit."""
    rgb = cv2.imread(str(SAMPLE))[:, :, ::-1]
    h, w = rgb.shape[:2]
    rot = cv2.warpAffine(rgb, cv2.getRotationMatrix2D((w / 2, h / 2), 12, 1.0), (w, h))
    imgs = [np.ascontiguousarray(rgb), np.ascontiguousarray(rgb[:, ::-1]), rot]
    faces = [predictor.predict_rgb(im)[0] for im in imgs]
    sizes = [(im.shape[1], im.shape[0]) for im in imgs]
    mean = predict_person(predictor, faces, [""] * 3)
    res = predict_person(predictor, faces, [""] * 3, sizes, joint=True)
    assert res.joint_mahalanobis2 is not None and res.joint_mahalanobis2 > JOINT["max_d2"] and res.combination == "mean"
    assert np.array_equal(res.skull.vertices, mean.skull.vertices)
    d = res.to_dict()
    assert d["combination"] == "mean" and d["joint_mahalanobis2"] == res.joint_mahalanobis2
    assert d["joint_max_mahalanobis2"] == JOINT["max_d2"] and "joint_mahalanobis2" not in mean.to_dict()


def test_predict_person_checks_image_sizes(predictor, views):
    _, fit = views
    faces = [_face(fit, 0, v) for v in range(2)]
    with pytest.raises(ValueError, match="predict_person: image_sizes has 1 entries for 2 views"):
        predict_person(predictor, faces, [""] * 2, [SIZE], joint=True)
    # faces without landmarks (e.g. from a scan): the weighted mean, as without joint
    res = predict_person(predictor, faces, [""] * 2, [SIZE] * 2, joint=True)
    assert res.combination == "mean" and res.joint_mahalanobis2 is None
    assert np.array_equal(res.skull.vertices, predict_person(predictor, faces, [""] * 2).skull.vertices)


def test_joint_shape_beats_single_views(predictor, views):
    """The combined identity's skull coefficients are closer to those from the true shape than a single
    view's, on average over subjects (the shared part of the error stays, so the gain is small)."""
    shape, fit = views
    sex = 0.5
    ref = predictor.skull_regressor.run(shape.astype(np.float32), sex)
    single, joint = [], []
    for i in range(len(shape)):
        res = predict_person(predictor, [_face(fit, i, v) for v in range(NV)], [""] * NV)
        assert res.num_used >= NV - 1
        joint.append(np.sum((res.skull_coeffs - ref[i]) ** 2))
        c1 = predictor.skull_regressor.run(fit["shape"][i], sex)
        single.append(np.mean(np.sum((c1 - ref[i]) ** 2, 1)))
    assert np.mean(joint) < np.mean(single)
    # the face-fit part of the SD shrinks with views, the regressor part stays
    one = predict_person(predictor, [_face(fit, 0, 0)], [""])
    assert res.skull.sd_mm is not None and np.all(res.skull.sd_mm <= one.skull.sd_mm)
    assert np.all(res.skull.sd_mm >= predictor.bundle.arrays["skull_sd_reg_mm"] - 1e-6)
    assert res.skull_sd_summary < one.skull_sd_summary


def test_rejects_another_persons_view(predictor, views):
    """The bundle's threshold keeps a real person's own views (benchmarks/results/person_real_views.md: on real
    faces another person's view is about as far as one's own, so it is set from real videos) and rejects a gross
    mismatch; at the synthetic validation threshold (kept in the person_data npz) the error model still tells
    synthetic subjects apart (92 % of such sets on the 300 test subjects, benchmarks/results/multiview.md)."""
    from cranio.person import DATA_DIR

    shape, fit = views
    model = PersonModel.for_bundle(predictor.bundle)
    sha = predictor.bundle.files[predictor.bundle.manifest["models"]["face_fit"]["file"]].sha256
    with np.load(DATA_DIR / f"{sha[:16]}.npz") as z:
        synthetic = float(z["d2_threshold_synthetic"])
    assert synthetic < model.d2_threshold
    caught = 0
    for i in range(6):
        other = (i + 6) % len(shape)
        faces = [_face(fit, i, v) for v in range(3)] + [_face(fit, other, 3)]
        res = predict_person(predictor, faces, [""] * 4)
        assert all(v.used for v in res.views[:3])
        s = np.stack([np.asarray(f.face_params["shape"], np.float64) for f in faces])
        covs = np.stack([model.view_cov(abs(f.pose.euler_degrees()["yaw"])) for f in faces])
        caught += not combine_shapes(s, covs, synthetic)[1][3]
        gross = _face(fit, other, 3)
        gross.face_params = {**gross.face_params, "shape": (gross.face_params["shape"] * 4.0).astype(np.float32)}
        res = predict_person(predictor, faces[:3] + [gross], [""] * 4)
        assert not res.views[3].used and "does not match" in res.views[3].reason
        assert res.views[3].mahalanobis2 > res.d2_threshold
    assert caught >= 5


def test_combine_shapes_rules():
    k = 4
    cov = np.stack([np.eye(k) * 0.01] * 3)
    s = np.array([[0.0] * k, [0.05] * k, [3.0] * k])
    shape, used, d2 = combine_shapes(s, cov, 20.0)
    assert used.tolist() == [True, True, False] and d2[2] > 20 and np.allclose(shape, 0.025)
    # two disagreeing views: the first is kept
    _, used, _ = combine_shapes(s[[2, 0]], cov[:2], 20.0)
    assert used.tolist() == [True, False]


def test_predict_person_photos_and_no_face(predictor, tmp_path):
    gray = np.full((200, 200, 3), 128, np.uint8)
    res = predictor.predict_person([str(SAMPLE), gray])
    assert [v.used for v in res.views] == [True, False] and res.views[1].reason == "no face found"
    assert res.skull.vertices.shape[0] == predictor.skull_faces.max() + 1
    with pytest.raises(NoUsableView, match="no face found in any of the 2 images"):
        predictor.predict_person([gray, gray])
    with pytest.raises(TypeError):
        predictor.predict_person(str(SAMPLE))


def test_cli_same_person(tmp_path, capsys):
    img = cv2.imread(str(SAMPLE))
    cv2.imwrite(str(tmp_path / "flip.jpg"), img[:, ::-1])
    cv2.imwrite(str(tmp_path / "gray.png"), np.full((200, 200, 3), 128, np.uint8))
    out = tmp_path / "out"
    rc = main(["predict", "--same-person", str(SAMPLE), str(tmp_path / "flip.jpg"), str(tmp_path / "gray.png"),
               "-o", str(out), "--format", "ply"])
    assert rc == EXIT_OK
    doc = json.loads((out / "person.json").read_text())
    assert doc["schema"] == "cranio.person" and doc["num_views"] == 3 and doc["num_used"] == 2
    assert [v["used"] for v in doc["views"]] == [True, True, False]
    assert doc["views"][2]["reason"] == "no face found" and "pose" not in doc["views"][2]
    assert set(doc["views"][0]["pose"]) >= {"rotation", "translation", "scale", "yaw", "pitch", "roll"}
    assert doc["views"][1]["input"].endswith("flip.jpg") and (out / doc["outputs"]["skull"]).stat().st_size > 0
    assert "gray.png: not used: no face found" in capsys.readouterr().err
    assert doc["combination"] == "mean" and "joint_mahalanobis2" not in doc
    # --joint: the joint fit runs on the two used views; on this real photo and its mirror the gate keeps the mean
    rc = main(["predict", "--same-person", "--joint", str(SAMPLE), str(tmp_path / "flip.jpg"), "-o", str(tmp_path / "j"),
               "--format", "ply"])
    assert rc == EXIT_OK
    jdoc = json.loads((tmp_path / "j" / "person.json").read_text())
    assert jdoc["combination"] == "mean" and jdoc["joint_mahalanobis2"] > jdoc["joint_max_mahalanobis2"] == 200.0
    assert jdoc["shape"] == doc["shape"] and (tmp_path / "j" / "person.skull.ply").read_bytes() == (
        out / "person.skull.ply").read_bytes()
    capsys.readouterr()
    rc = main(["predict", "--joint", str(SAMPLE), "-o", str(tmp_path / "o5")])
    assert rc == 2 and "--joint: only with --same-person or a video" in capsys.readouterr().err
    rc = main(["predict", "--same-person", str(tmp_path / "gray.png"), str(tmp_path / "gray.png"), "-o",
               str(tmp_path / "o2")])
    assert rc == EXIT_NO_FACE
    assert "no face found in any" in capsys.readouterr().err and not (tmp_path / "o2" / "person.json").exists()
    rc = main(["predict", "--same-person", str(SAMPLE), "--overlay", "-o", str(tmp_path / "o3")])
    assert rc == 2 and "--overlay not supported" in capsys.readouterr().err
    (tmp_path / "bad.jpg").write_bytes(b"not an image")
    rc = main(["predict", "--same-person", str(SAMPLE), str(tmp_path / "bad.jpg"), "-o", str(tmp_path / "o4")])
    assert rc == 4 and "bad.jpg" in capsys.readouterr().err and not (tmp_path / "o4" / "person.json").exists()


def test_missing_error_model_is_a_clear_error(predictor, monkeypatch, tmp_path):
    """A bundle from before the person_* arrays, whose face_fit has no runtime-shipped model either."""
    import copy
    older = copy.copy(predictor.bundle)
    older.manifest = {k: v for k, v in predictor.bundle.manifest.items() if k != "person_model"}
    monkeypatch.setattr("cranio.person.DATA_DIR", tmp_path)
    with pytest.raises(Exception, match="no multi-view error model"):
        PersonModel.for_bundle(older)
