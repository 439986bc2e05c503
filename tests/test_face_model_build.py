"""Face model builder: PCA basis, K choice, closed-form coefficients, jaw field, expressions."""
import numpy as np
import pytest
import torch

from cranio_export.anatomy import canonical_face as cf
from cranio_export.anatomy import expressions as ex
from cranio_export.anatomy.face_model import FaceModel
from cranio_export.anatomy.face_model_build import build_face_model, build_face_model_arrays

torch.set_num_threads(1)


def smooth_faces(n, rank=8, seed=0, noise=0.05):
    """Canonical face + `rank` smooth RBF deformation fields with N(0,1) weights (a low-rank
    population with known structure, used only where the real population is not built)."""
    rng = np.random.default_rng(seed)
    v, _ = cf.load_canonical()
    centres = v[rng.choice(468, rank, replace=False)]
    g = np.exp(-np.linalg.norm(v[None] - centres[:, None], axis=-1) ** 2 / (2 * 30.0 ** 2))  # [r,468]
    dirs = rng.normal(0, 1, (rank, 3))
    fields = g[:, :, None] * dirs[:, None, :] * np.linspace(4, 1, rank)[:, None, None]
    w = rng.normal(size=(n, rank))
    return v + np.einsum("nr,rvc->nvc", w, fields) + rng.normal(0, noise, (n, 468, 3))


HINGE = np.array([[0, 0, 5.0], [1, 0, 0]], np.float32)


@pytest.fixture(scope="module")
def model():
    faces = smooth_faces(300) + np.array([0, -20.0, 60.0])   # roughly head-frame placement
    split = np.r_[np.zeros(240), np.ones(30), 2 * np.ones(30)].astype(int)
    return faces, split, build_face_model_arrays(faces, split, HINGE, variance=0.98)


def test_pca_basis_is_scaled_orthogonal_and_round_trips(model):
    faces, split, m = model
    k = int(m["K"])
    assert 4 <= k <= 8                                   # 8-rank population + small noise
    b = m["shape_basis"].reshape(k, -1).astype(np.float64)
    g = b @ b.T
    np.testing.assert_allclose(g, np.diag(m["shape_sd"].astype(np.float64) ** 2), rtol=1e-4, atol=1e-3)
    ev = m["explained_variance"]
    assert ev[:k].sum() / ev.sum() >= 0.98 > ev[:k - 1].sum() / ev.sum()
    s = m["subject_shape"]
    assert abs(s[split == 0].std(0) - 1).max() < 0.01     # coefficients ~N(0,1) on train
    assert abs(s[split == 0].mean(0)).max() < 1e-3
    # closed-form round trip: decoding the coefficients reconstructs the held-out faces
    fm = FaceModel(m["mean"], m["shape_basis"], m["expression_basis"], m["jaw_weights"], m["jaw_hinge"])
    n = len(faces)
    rec = fm(torch.tensor(s), torch.zeros(n, int(m["E"])), torch.zeros(n, 1)).numpy()
    err = np.linalg.norm(rec - faces, axis=-1)[split == 2]
    assert err.mean() < 0.5, err.mean()


def test_expressions_orthogonal_to_identity_and_localised(model):
    _, _, m = model
    k = int(m["K"])
    b = m["shape_basis"].reshape(k, -1).astype(np.float64)
    e = m["expression_basis"].reshape(int(m["E"]), -1).astype(np.float64)
    cos = (e @ b.T) / np.linalg.norm(e, axis=1)[:, None] / np.linalg.norm(b, axis=1)[None]
    assert np.abs(cos).max() < 1e-4
    names = list(m["expression_names"])
    mag = np.linalg.norm(m["expression_basis"], axis=-1)
    eye = mag[names.index("eye_close_right")]
    assert eye[cf.RIGHT_EYE].max() > 3 and eye[cf.LEFT_EYE].max() < 0.5
    smile = mag[names.index("smile")]
    assert smile[cf.MOUTH_CORNERS].min() > 3 and smile[cf.FOREHEAD] < 0.5


def test_designed_expressions_on_canonical_face():
    v, f = cf.load_canonical()
    fl = cf.flip_map()
    names, d = ex.expression_displacements(v, f, fl)
    assert 6 <= len(names) <= 10
    sym = {n: np.abs(x[fl] * [-1, 1, 1] - x).max() for n, x in zip(names, d)}
    for n in names:
        if "right" not in n and "left" not in n:
            assert sym[n] < 1e-9, n
    closed = v + d[names.index("eye_close_right")]
    for up, lo in zip(cf.RIGHT_UPPER_LID, cf.RIGHT_LOWER_LID):
        assert np.linalg.norm(closed[up] - closed[lo]) < 1e-6
    smile = d[names.index("smile")]
    assert smile[61, 1] > 3 and smile[291, 1] > 3 and smile[61, 0] < 0 < smile[291, 0]


def test_jaw_weights_field():
    v, f = cf.load_canonical()
    w = ex.jaw_weights(v, f)
    assert w.min() >= 0 and w.max() <= 1
    assert (w[cf.LOWER_LIP_MID], w[cf.CHIN], w[cf.STOMION_LOWER]) == (1, 1, 1)
    assert (w[cf.UPPER_LIP_MID], w[cf.NOSE_TIP], w[cf.STOMION_UPPER], w[cf.FOREHEAD]) == (0, 0, 0, 0)
    assert 0.2 < w[61] < 0.8 and abs(w[61] - w[291]) < 1e-6
    # smooth: apart from the mouth slit (upper lip 0 / lower lip 1 by design) no edge jumps
    e = cf.edges(f)
    slit = np.isin(e, cf.UPPER_LIP).any(1) & np.isin(e, cf.LOWER_LIP).any(1)
    jump = np.abs(w[e[:, 0]] - w[e[:, 1]])
    assert jump[slit].max() == 1 and jump[~slit].max() < 0.7, jump[~slit].max()


def test_cli_builds_from_anatomy_dir(tmp_path):
    faces = smooth_faces(60, seed=1) + np.array([0, -20.0, 60.0])
    split = np.r_[np.zeros(40), np.ones(10), 2 * np.ones(10)].astype(np.int8)
    tv = np.random.default_rng(0).normal(0, 50, (100, 3)).astype(np.float32)
    tv[7], tv[9] = [50, -5, -10], [-50, -5, -10]
    np.savez(tmp_path / "template.npz", vertices=tv, faces=np.zeros((1, 3), np.int32),
             landmark_names=np.array(["condylion_L", "condylion_R"]), landmark_ids=np.array([7, 9]))
    sk = np.repeat(tv[None], 60, 0) + np.random.default_rng(1).normal(0, 1, (60, 100, 3))
    np.savez(tmp_path / "population.npz", face_vertices=faces.astype(np.float32), split=split,
             skull_vertices=sk.astype(np.float32), sex=np.zeros(60, np.float32))
    from cranio_export.anatomy.face_model_build import main
    assert main(["--anatomy", str(tmp_path), "--out", str(tmp_path / "fm.npz")]) == 0
    z = np.load(tmp_path / "fm.npz", allow_pickle=False)
    assert z["subject_shape"].shape == (60, int(z["K"])) and z["faces"].shape == (898, 3)
    h = z["jaw_hinge"]
    np.testing.assert_allclose(h[1], [1, 0, 0])
    np.testing.assert_allclose(h[0], (sk[split == 0][:, 7].mean(0) + sk[split == 0][:, 9].mean(0)) / 2, atol=1e-4)
    with pytest.raises(FileNotFoundError, match="population.npz"):
        build_face_model(tmp_path / "nope", tmp_path / "x.npz")
