"""Face model: canonical mesh loader, decoder math vs an independent reference, ONNX parity."""
import numpy as np
import pytest
import torch
from scipy.spatial.transform import Rotation

from cranio_export.anatomy import canonical_face as cf
from cranio_export.anatomy.face_model import FaceModel, axis_angle_to_matrix, export_face_decoder

torch.set_num_threads(1)


def test_canonical_mesh_units_topology_and_flip():
    v, f = cf.load_canonical()
    assert v.shape == (468, 3) and v.dtype == np.float32
    assert f.shape == (898, 3) and f.dtype == np.int32
    width = v[:, 0].max() - v[:, 0].min()
    assert 140 < width < 170, width                # mm: an adult face is ~15 cm wide
    assert v[33, 0] < 0 < v[263, 0]                # subject's right eye at -x
    assert v[10, 1] > v[152, 1] and np.argmax(v[:, 2]) == cf.PRONASALE
    # triangles face out of the face (+z)
    n = np.cross(v[f[:, 1]] - v[f[:, 0]], v[f[:, 2]] - v[f[:, 0]])
    assert (n[:, 2] > 0).mean() > 0.95
    fl = cf.flip_map()
    assert np.array_equal(fl[fl], np.arange(468))
    np.testing.assert_allclose(v[fl] * [-1, 1, 1], v, atol=1e-3)
    assert set(fl[cf.RIGHT_EYE]) == set(cf.LEFT_EYE)
    assert set(fl[cf.RIGHT_EYEBROW]) == set(cf.LEFT_EYEBROW)
    assert set(fl[cf.JAWLINE]) == set(cf.JAWLINE)
    assert v[cf.LOWER_LIP, 1].max() < v[cf.UPPER_LIP, 1].mean()


def _random_model(k=6, e=3, seed=0):
    rng = np.random.default_rng(seed)
    mean, _ = cf.load_canonical()
    sb = rng.normal(0, 1.0, (k, 468, 3)).astype(np.float32)
    eb = rng.normal(0, 0.5, (e, 468, 3)).astype(np.float32)
    w = rng.uniform(0, 1, 468).astype(np.float32)
    hinge = np.array([[0, 5.0, -80.0], [1, 0, 0]], np.float32)
    return FaceModel(mean, sb, eb, w, hinge)


def test_rodrigues_matches_scipy_and_small_angles():
    rng = np.random.default_rng(1)
    r = np.concatenate([rng.normal(0, 1, (20, 3)), rng.normal(0, 1e-6, (5, 3)), np.zeros((1, 3))])
    got = axis_angle_to_matrix(torch.tensor(r, dtype=torch.float64)).numpy()
    np.testing.assert_allclose(got, Rotation.from_rotvec(r).as_matrix(), atol=1e-12)


def test_decoder_matches_contract_math():
    m = _random_model()
    rng = np.random.default_rng(2)
    n = 4
    s, e = rng.normal(size=(n, 6)), rng.normal(size=(n, 3))
    jaw = rng.uniform(-0.1, 0.4, (n, 1))
    out = m(*(torch.tensor(a, dtype=torch.float32) for a in (s, e, jaw))).numpy()
    mean, sb, eb = m.mean.numpy(), m.shape_basis.numpy(), m.expression_basis.numpy()
    w, (h, ax) = m.jaw_weights.numpy(), m.jaw_hinge.numpy()
    for i in range(n):
        v0 = mean + np.tensordot(s[i], sb, 1) + np.tensordot(e[i], eb, 1)
        rot = Rotation.from_rotvec(ax * jaw[i, 0]).as_matrix()
        opened = (v0 - h) @ rot.T + h
        ref = (1 - w[:, None]) * v0 + w[:, None] * opened
        np.testing.assert_allclose(out[i], ref, atol=2e-4)


def test_jaw_opening_moves_chin_down():
    mean, _ = cf.load_canonical()
    w = np.zeros(468, np.float32)
    w[cf.CHIN] = 1
    hinge = np.array([[0, mean[cf.CHIN, 1] + 90, mean[cf.CHIN, 2] - 90], [1, 0, 0]], np.float32)
    m = FaceModel(mean, np.zeros((1, 468, 3)), np.zeros((1, 468, 3)), w, hinge)
    out = m(torch.zeros(1, 1), torch.zeros(1, 1), torch.full((1, 1), 0.3))[0].numpy()
    assert out[cf.CHIN, 1] < mean[cf.CHIN, 1] - 5          # chin moves down
    np.testing.assert_array_equal(out[cf.NOSE_TIP], mean[cf.NOSE_TIP])   # weight 0: untouched


def test_pose_is_weak_perspective():
    x = torch.randn(2, 468, 3)
    rot = torch.tensor([[np.pi, 0, 0], [0.1, -0.2, 0.3]], dtype=torch.float32)
    t, s = torch.tensor([[100., 200, 0], [5, 6, 7]]), torch.tensor([[2.0], [0.5]])
    p = FaceModel.pose(x, rot, t, s)
    np.testing.assert_allclose(p[0].numpy(), (2 * x[0].numpy() * [1, -1, -1]) + [100, 200, 0], atol=1e-4)


def test_bad_inputs_are_named():
    mean, _ = cf.load_canonical()
    with pytest.raises(ValueError, match="shape_basis"):
        FaceModel(mean, np.zeros((3, 400, 3)), np.zeros((1, 468, 3)), np.zeros(468), np.eye(3)[:2])
    with pytest.raises(ValueError, match="unit"):
        FaceModel(mean, np.zeros((3, 468, 3)), np.zeros((1, 468, 3)), np.zeros(468), np.ones((2, 3)))


def test_onnx_export_parity_dynamic_batch(tmp_path):
    import onnx
    import onnxruntime as ort
    m = _random_model()
    path = export_face_decoder(m, tmp_path / "face_decoder.onnx")
    meta = {p.key: p.value for p in onnx.load(str(path)).metadata_props}
    assert meta["name"] == "face_decoder" and meta["num_shape"] == "6" and meta["num_expression"] == "3"
    assert meta["num_vertices"] == "468" and {"version", "description", "inputs", "license", "credit"} <= set(meta)
    so = ort.SessionOptions()
    so.intra_op_num_threads = 1
    so.inter_op_num_threads = 1
    so.graph_optimization_level = ort.GraphOptimizationLevel.ORT_ENABLE_ALL
    sess = ort.InferenceSession(str(path), so, providers=["CPUExecutionProvider"])
    assert [i.name for i in sess.get_inputs()] == ["shape", "expression", "jaw"]
    assert [o.name for o in sess.get_outputs()] == ["vertices"]
    rng = np.random.default_rng(3)
    for n in (1, 5, 0):
        s = rng.normal(size=(n, 6)).astype(np.float32)
        e = rng.normal(size=(n, 3)).astype(np.float32)
        j = rng.uniform(-0.1, 0.5, (n, 1)).astype(np.float32)
        got = sess.run(None, {"shape": s, "expression": e, "jaw": j})[0]
        ref = m(torch.from_numpy(s), torch.from_numpy(e), torch.from_numpy(j)).detach().numpy()
        assert got.shape == (n, 468, 3)
        if n:
            assert np.abs(got - ref).max() <= 1e-5           # contract: decoder parity
