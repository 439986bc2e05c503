"""Skull decoder: PCA math, jaw rotation about the hinge, torch↔ONNX parity, export determinism."""
import numpy as np
import onnxruntime as ort
import pytest
import torch

from cranio_export.skull.decoder import SkullDecoder, decode_numpy, project_numpy
from cranio_export.skull.onnx_export import export_decoder, export_regressor
from cranio_export.skull.regressor import RegressorConfig, SkullRegressor

torch.set_num_threads(1)


def synthetic_pca(v=400, c=50, seed=0):
    """A skull-sized point cloud with orthonormal components; front-bottom quarter is the 'mandible'."""
    rng = np.random.default_rng(seed)
    d = rng.normal(size=(v, 3))
    mean = 90.0 * d / np.linalg.norm(d, axis=1, keepdims=True) + np.array([0.0, 20.0, 10.0])
    q, _ = np.linalg.qr(rng.normal(size=(v * 3, c)))
    comps = q.T.reshape(c, v, 3)
    sd = np.linspace(40, 1, c)
    parts = np.zeros(v, np.uint8)
    parts[(mean[:, 1] < 0) & (mean[:, 2] > 30)] = 1
    parts[(mean[:, 1] < 0) & (mean[:, 2] > 80)] = 3
    parts[(mean[:, 1] > 0) & (mean[:, 1] < 10) & (mean[:, 2] > 80)] = 2
    hinge = np.array([[0.0, -10.0, 5.0], [1.0, 0.0, 0.0]])
    return mean, comps, sd, parts, hinge


def _ort(path):
    so = ort.SessionOptions()
    so.intra_op_num_threads = 1
    so.graph_optimization_level = ort.GraphOptimizationLevel.ORT_ENABLE_ALL
    return ort.InferenceSession(str(path), so, providers=["CPUExecutionProvider"])


def test_zero_coeffs_closed_jaw_is_mean_and_projection_inverts_decoding():
    mean, comps, sd, parts, hinge = synthetic_pca()
    dec = SkullDecoder.from_pca(mean, comps, sd, parts, hinge, basis_dtype=np.float32)
    with torch.no_grad():
        out = dec(torch.zeros(2, 50), torch.zeros(2, 1)).numpy()
    np.testing.assert_allclose(out, np.broadcast_to(mean, out.shape), atol=2e-5)
    c = np.random.default_rng(1).normal(size=(4, 50))
    verts = decode_numpy(mean, comps, sd, parts, hinge, c)
    np.testing.assert_allclose(project_numpy(mean, comps, sd, verts), c, atol=1e-9)


def test_jaw_opens_about_hinge_moving_only_mandible_and_lower_teeth():
    mean, comps, sd, parts, hinge = synthetic_pca()
    dec = SkullDecoder.from_pca(mean, comps, sd, parts, hinge, basis_dtype=np.float32)
    coeffs = torch.tensor(np.random.default_rng(2).normal(size=(1, 50)), dtype=torch.float32)
    with torch.no_grad():
        closed = dec(coeffs, torch.zeros(1, 1)).numpy()[0]
        opened = dec(coeffs, torch.full((1, 1), 0.3)).numpy()[0]
    moving = np.isin(parts, (1, 3))
    assert moving.any() and (~moving).any()
    np.testing.assert_array_equal(opened[~moving], closed[~moving])
    # Rigid rotation about the hinge: distances to the hinge axis are kept, x unchanged.
    r = lambda p: np.linalg.norm((p - hinge[0])[:, 1:], axis=1)  # noqa: E731
    np.testing.assert_allclose(r(opened[moving]), r(closed[moving]), atol=1e-3)
    np.testing.assert_allclose(opened[moving, 0], closed[moving, 0], atol=1e-4)
    # Positive jaw = mouth opens: the chin (most anterior-inferior point) goes down.
    chin = np.argmax(np.where(moving, closed[:, 2] - closed[:, 1], -np.inf))
    assert opened[chin, 1] < closed[chin, 1] - 5
    ref = decode_numpy(mean, comps, sd, parts, hinge, coeffs.numpy(), [0.3])[0]
    np.testing.assert_allclose(opened, ref, atol=1e-4)


def test_bad_pca_inputs_raise_clear_errors():
    mean, comps, sd, parts, hinge = synthetic_pca()
    with pytest.raises(ValueError, match="components must be"):
        SkullDecoder.from_pca(mean, comps[:, :-1], sd, parts, hinge)
    with pytest.raises(ValueError, match="jaw_hinge"):
        SkullDecoder.from_pca(mean, comps, sd, parts, np.array([[0, 0, 0], [2.0, 0, 0]]))
    bad = mean.copy()
    bad[0, 0] = np.nan
    with pytest.raises(ValueError, match="NaN"):
        SkullDecoder.from_pca(bad, comps, sd, parts, hinge)
    with pytest.raises(ValueError, match="basis dtype"):
        SkullDecoder(mean, comps.astype(np.float64), parts, hinge)


def test_float16_basis_changes_vertices_by_hundredths_of_a_mm(tmp_path):
    mean, comps, sd, parts, hinge = synthetic_pca()
    d16 = SkullDecoder.from_pca(mean, comps, sd, parts, hinge)
    assert d16.basis.dtype == torch.float16
    c = np.random.default_rng(5).normal(size=(8, 50))
    with torch.no_grad():
        got = d16(torch.tensor(c, dtype=torch.float32), torch.zeros(8, 1)).numpy()
    ref = decode_numpy(mean, comps, sd, parts, hinge, c)
    assert np.abs(got - ref).max() < 0.02
    # float16 basis in the file: about half the bytes of float32.
    p16 = export_decoder(d16, tmp_path / "d16.onnx")
    p32 = export_decoder(SkullDecoder.from_pca(mean, comps, sd, parts, hinge, basis_dtype=np.float32), tmp_path / "d32.onnx")
    assert p16.stat().st_size < 0.6 * p32.stat().st_size


def test_decoder_onnx_parity_dynamic_batch_and_determinism(tmp_path):
    mean, comps, sd, parts, hinge = synthetic_pca()
    dec = SkullDecoder.from_pca(mean, comps, sd, parts, hinge)  # float16 basis, as shipped
    p1 = export_decoder(dec, tmp_path / "a.onnx")
    p2 = export_decoder(SkullDecoder.from_pca(mean, comps, sd, parts, hinge), tmp_path / "b.onnx")
    assert p1.read_bytes() == p2.read_bytes()
    sess = _ort(p1)
    rng = np.random.default_rng(3)
    for n in (1, 3, 0):
        c = rng.normal(size=(n, 50)).astype(np.float32) * 2
        j = rng.uniform(0, 0.4, size=(n, 1)).astype(np.float32)
        got = sess.run(None, {"skull_coeffs": c, "jaw": j})[0]
        with torch.no_grad():
            ref = dec(torch.from_numpy(c), torch.from_numpy(j)).numpy()
        assert got.shape == (n, len(mean), 3)
        if n:
            # The linear part is float32 (issue #13): torch and ONNX Runtime sum the 50 products in a
            # different order, up to 2 float32 ulps of the largest coordinate (measured 1.5e-5 mm at
            # ~100 mm, one ulp 7.6e-6; the float64 decoder held 1e-5).
            assert np.abs(got - ref).max() <= 2 * np.spacing(np.float32(np.abs(ref).max()))


def test_regressor_onnx_parity_and_determinism(tmp_path):
    torch.manual_seed(0)
    m = SkullRegressor(RegressorConfig(num_shape=10, hidden=32, blocks=2)).eval()
    with torch.no_grad():  # non-trivial weights everywhere, including the zero-initialised head
        for p in m.parameters():
            p.add_(0.1 * torch.randn_like(p))
    p1 = export_regressor(m, tmp_path / "r1.onnx")
    p2 = export_regressor(m, tmp_path / "r2.onnx")
    assert p1.read_bytes() == p2.read_bytes()
    sess = _ort(p1)
    meta = sess.get_modelmeta().custom_metadata_map
    assert meta["name"] == "skull_regressor" and meta["num_shape"] == "10" and "license" in meta
    rng = np.random.default_rng(4)
    for n in (1, 3):
        s = rng.normal(size=(n, 10)).astype(np.float32)
        x = rng.choice([0.0, 0.5, 1.0], size=(n, 1)).astype(np.float32)
        got = sess.run(None, {"shape": s, "sex": x})[0]
        with torch.no_grad():
            ref = m(torch.from_numpy(s), torch.from_numpy(x)).numpy()
        assert got.shape == (n, 50)
        assert np.abs(got - ref).max() <= 1e-5


def _cap_face(radius=97.0, centre=(0.0, 20.0, 10.0), n=18, max_polar_deg=55.0):
    """A spherical-cap 'face' in front of the synthetic skull: grid vertices and triangles."""
    th = np.radians(np.linspace(-max_polar_deg, max_polar_deg, n))
    a, b = np.meshgrid(th, th, indexing="ij")
    d = np.stack([np.sin(a), np.sin(b), np.sqrt(np.clip(1 - np.sin(a) ** 2 - np.sin(b) ** 2, 0, 1))], -1).reshape(-1, 3)
    verts = radius * d + np.asarray(centre)
    i = np.arange(n * n).reshape(n, n)
    q = np.stack([i[:-1, :-1], i[1:, :-1], i[1:, 1:], i[:-1, 1:]], -1).reshape(-1, 4)
    faces = np.concatenate([q[:, [0, 1, 2]], q[:, [0, 2, 3]]])
    return verts, faces


def _clearing_decoder(seed=0):
    """The synthetic PCA skull plus a cap face 7 mm outside it, with clearance tables from 30 random pairs."""
    from cranio_export.skull.clearance import build_tables

    mean, comps, sd, parts, hinge = synthetic_pca()
    fmean, ffaces = _cap_face()
    rng = np.random.default_rng(seed)
    k = 6
    fbasis = np.linalg.qr(rng.normal(size=(fmean.size, k)))[0].T.reshape(k, -1, 3) * 20.0
    c = rng.normal(size=(30, 50))
    skulls = decode_numpy(mean, comps, sd, parts, hinge, c)
    shapes = rng.normal(size=(30, k))
    faces = fmean[None] + np.einsum("nk,kvc->nvc", shapes, fbasis)
    tables = build_tables(mean, skulls, faces, fmean, fbasis, np.zeros(len(fmean)), ffaces)
    dec = SkullDecoder.from_pca(mean, comps, sd, parts, hinge, basis_dtype=np.float32, clearance=tables)
    return dec, tables, (mean, comps, sd, parts, hinge), (fmean, fbasis, ffaces)


def test_skin_clearance_pushes_bone_inside_the_face_and_exports_with_parity(tmp_path):
    from cranio_export.skull.metrics import skin_penetration

    dec, tables, pca, (fmean, fbasis, ffaces) = _clearing_decoder()
    p1 = export_decoder(dec, tmp_path / "a.onnx")
    assert p1.read_bytes() == export_decoder(_clearing_decoder()[0], tmp_path / "b.onnx").read_bytes()
    sess = _ort(p1)
    assert [i.name for i in sess.get_inputs()] == ["skull_coeffs", "jaw", "shape"]
    assert sess.get_modelmeta().custom_metadata_map["skin_clearance_mm"] == "1"
    rng = np.random.default_rng(7)
    for n in (0, 1, 5):
        c = rng.normal(size=(n, 50)).astype(np.float32)
        s = rng.normal(size=(n, fbasis.shape[0])).astype(np.float32)
        j = np.zeros((n, 1), np.float32)
        got = sess.run(None, {"skull_coeffs": c, "jaw": j, "shape": s})[0]
        assert got.shape == (n, len(pca[0]), 3)
        if not n:
            continue
        with torch.no_grad():
            ref = dec(torch.from_numpy(c), torch.from_numpy(j), torch.from_numpy(s)).numpy()
        assert np.abs(got - ref).max() <= 2 * np.spacing(np.float32(np.abs(ref).max()))  # see the test above
        raw = decode_numpy(*pca, c)
        faces = fmean[None] + np.einsum("nk,kvc->nvc", s.astype(np.float64), fbasis.astype(np.float16).astype(np.float64))
        before = [skin_penetration(raw[i], faces[i], ffaces)["penetrating"] for i in range(n)]
        after = [skin_penetration(got[i], faces[i], ffaces)["penetrating"] for i in range(n)]
        assert sum(before) > 0 and after == [0] * n, (before, after)
        # Only the risk vertices move, and only inward by about what they lacked.
        moved = np.linalg.norm(got - raw, axis=-1)
        risk = np.zeros(len(pca[0]), bool)
        risk[tables["clear_risk_ids"].astype(np.int64)] = True
        assert moved[:, ~risk].max() < 1e-3 and moved.max() < 15.0


def test_float32_decoder_agrees_with_float64_to_hundredths_of_a_mm(tmp_path):
    """Issue #13: the float32 linear part moves no vertex by more than 0.01 mm against the all-float64
    decoder, with the jaw open and the skin clearance on (the same ONNX graphs the bundle ships; on
    the committed checkpoint benchmarks/skull_decoder_precision.py measures 1.7e-5 mm over 1000 samples)."""
    _, tables, pca, (fmean, fbasis, ffaces) = _clearing_decoder()
    dec32, dec64 = (SkullDecoder.from_pca(*pca, basis_dtype=np.float32, clearance=tables, precision=p)
                    for p in ("float32", "float64"))
    s32, s64 = _ort(export_decoder(dec32, tmp_path / "f32.onnx")), _ort(export_decoder(dec64, tmp_path / "f64.onnx"))
    rng = np.random.default_rng(11)
    n = 40
    feeds = {"skull_coeffs": (1.5 * rng.normal(size=(n, 50))).astype(np.float32),
             "jaw": rng.uniform(0, 0.5, size=(n, 1)).astype(np.float32),
             "shape": (1.5 * rng.normal(size=(n, fbasis.shape[0]))).astype(np.float32)}
    v32, v64 = s32.run(None, feeds)[0], s64.run(None, feeds)[0]
    dist = np.linalg.norm(v32.astype(np.float64) - v64, axis=-1)
    assert 0 < dist.max() <= 0.01, dist.max()  # > 0: the two graphs really compute differently
    with pytest.raises(ValueError, match="precision"):
        SkullDecoder.from_pca(*pca, precision="float16")


def _clearance_reference(tables, rest, p, face):
    """The skin clearance written plainly in numpy float64, one risk vertex at a time (module docstring
    of cranio_export.skull.clearance), with the SDK's closest-point routine and anatomy.skin.covered:
    what the graph's gathers, one-hot picks and border-flag tables must reproduce."""
    from cranio.scan_fit import closest_point_on_triangles
    from cranio_export.anatomy.skin import COVER_DEPTH_MM, covered
    from cranio_export.skull.clearance import CLEARANCE_MM, SEARCH

    ff = tables["clear_faces"].astype(np.int64)
    border = tables["clear_boundary"].astype(bool)
    a, b, c = face[ff[:, 0]], face[ff[:, 1]], face[ff[:, 2]]
    tn = np.vstack([np.cross(b - a, c - a), np.zeros((1, 3))])  # the padding triangle has no normal
    vn = tn[tables["clear_vertex_tris"].astype(np.int64)].sum(1)
    corners = ff[tables["clear_anchor_tris"].astype(np.int64)]
    w = tables["clear_anchor_bary"].astype(np.float64)[:, :, None]
    dirs = (w * vn[corners]).sum(1)
    dirs /= np.linalg.norm(dirs, axis=1, keepdims=True)
    plane = ((p - (w * face[corners]).sum(1)) * dirs).sum(1)
    need = np.zeros(len(p))
    for s in np.argsort(-plane, kind="stable")[:min(SEARCH, len(p))]:
        cand = tables["clear_candidates"][s].astype(np.int64)
        q, bary = closest_point_on_triangles(p[s][None], a[cand], b[cand], c[cand], barycentric=True)
        k = int(np.argmin(((q - p[s]) ** 2).sum(-1)))
        t = cand[k]
        nrm = (bary[k][:, None] * vn[ff[t]]).sum(0)
        signed = np.sign((p[s] - q[k]) @ nrm) * np.linalg.norm(p[s] - q[k])
        if covered(bary[k][None], np.zeros(1), ff[t][None], border)[0] and abs(signed) <= COVER_DEPTH_MM:
            need[s] = max(signed + CLEARANCE_MM, 0.0)
    x = rest.astype(np.float32).astype(np.float64)[tables["clear_risk_ids"].astype(np.int64)]  # as stored
    nbr = tables["clear_neighbours"].astype(np.int64)
    dist = np.linalg.norm(x[nbr] - x[:, None], axis=-1) / tables["clear_radius"].astype(np.float64)[:, None]
    kernel = np.maximum(1 - dist, 0) ** 4 * (4 * dist + 1)
    return (kernel * need[nbr]).max(1)[:, None] * dirs, need


def _real_decoder_pairs(n=6):
    """The committed decoder checkpoint's tables and n held-out subjects' true skulls and faces at jaw 0,
    moved 1.5 mm outward so that some bone reaches the skin."""
    from pathlib import Path

    from cranio_export.skull.train import DECODER_CKPT, TABLE_KEYS, load_decoder_arrays

    repo = Path(__file__).resolve().parents[1]
    d = load_decoder_arrays(repo / "export" / "checkpoints" / DECODER_CKPT)
    with np.load(repo / "tests" / "data" / "skull_heldout_small.npz") as z:
        coeffs, shape = z["skull_coeffs"][:n].astype(np.float64), z["shape"][:n].astype(np.float64)
    tables = {k: d[k] for k in TABLE_KEYS}
    verts = d["mean"][None].astype(np.float64) + np.einsum("nc,cvk->nvk", coeffs, d["basis"].astype(np.float64))
    faces = d["face_mean"][None].astype(np.float64) + np.einsum("nk,kvc->nvc", shape, d["face_shape_basis"].astype(np.float64))
    p = verts[:, tables["clear_risk_ids"].astype(np.int64)]
    p = p + 1.5 * p / np.linalg.norm(p, axis=-1, keepdims=True)
    return tables, d["mean"], p, faces


@pytest.mark.parametrize("source", ["synthetic", "checkpoint"])
def test_skin_clearance_matches_a_plain_numpy_reference(source):
    """The clearance module (the graph's arithmetic, gathers and one-hot picks, issue #13's lean form)
    against the plain per-vertex reference: same vertices pushed, same pushes to 1e-9 mm."""
    from cranio_export.skull.clearance import SkinClearance

    if source == "synthetic":
        dec, tables, pca, (fmean, fbasis, _) = _clearing_decoder()
        rng = np.random.default_rng(13)
        c, s = rng.normal(size=(4, 50)), rng.normal(size=(4, fbasis.shape[0]))
        p = decode_numpy(*pca, c)[:, tables["clear_risk_ids"].astype(np.int64)]
        faces = fmean[None] + np.einsum("nk,kvc->nvc", s, fbasis)
        rest = pca[0]
    else:
        tables, rest, p, faces = _real_decoder_pairs()
    module = SkinClearance(tables, rest)
    with torch.no_grad():
        got = module(torch.from_numpy(p), torch.from_numpy(faces)).numpy()
    pushed = 0
    for i in range(len(p)):
        ref, need = _clearance_reference(tables, rest, p[i], faces[i])
        np.testing.assert_array_equal(np.linalg.norm(got[i], axis=1) > 0, np.linalg.norm(ref, axis=1) > 0)
        np.testing.assert_allclose(got[i], ref, atol=1e-9, rtol=0)
        pushed += int((need > 0).sum())
    assert pushed > 0  # the inputs reach the skin: the comparison is not between zeros
