"""Registration: rigid ICP and optimal-step NICP onto remeshed, warped, randomly placed meshes."""
import os
from pathlib import Path

import numpy as np
import pytest

trimesh = pytest.importorskip("trimesh")
fast_simplification = pytest.importorskip("fast_simplification")

from cranio.scan_fit import rotation_matrix  # noqa: E402
from cranio_export.anatomy import canonical_face as cf  # noqa: E402
from cranio_export.registration import register, rigid_icp  # noqa: E402
from cranio_export.registration.skull_model import build_skull_model_from_meshes, pca_model  # noqa: E402

REPO = Path(__file__).resolve().parents[1]
SHARED = Path(os.environ.get("CRANIO_SHARED_DATA", REPO.parent / "shared" / "data"))
MANDIBLE = SHARED / "bodyparts3d" / "FMA52748.stl"


def smooth_warp(v, amp, sigma, n=6, seed=0):
    """A smooth space warp x -> x + sum_c g_c(x) d_c (Gaussian RBFs at n template points)."""
    r = np.random.default_rng(seed)
    cen = v[r.choice(len(v), n, replace=False)]
    dirs = r.normal(0, amp, (n, 3))

    def f(x):
        g = np.exp(-((x[:, None] - cen[None]) ** 2).sum(-1) / (2 * sigma ** 2))
        return x + g @ dirs
    return f


def make_target(tv, hv, hf, amp, sigma, seed, reduction=0.5):
    """Warp a high-res copy of the surface, decimate it (new topology), place it at random.
    Ground truth for template vertex i is the warped, placed template vertex."""
    rng = np.random.default_rng(seed)
    warp = smooth_warp(tv, amp, sigma, seed=seed)
    wv, wf = fast_simplification.simplify(warp(hv).astype(np.float32), np.asarray(hf, np.int32),
                                          target_reduction=reduction)
    rot = rotation_matrix(rng.normal(size=3) * 2)
    t = rng.uniform(-200, 200, 3)
    return wv.astype(np.float64) @ rot.T + t, wf, warp(tv) @ rot.T + t, rot, t


def test_rigid_icp_recovers_similarity_of_remeshed_face():
    v, f = cf.load_canonical()
    v = v.astype(np.float64)
    hv, hf = trimesh.remesh.subdivide_to_size(v, f, max_edge=2.0)
    tv, tf = fast_simplification.simplify(hv.astype(np.float32), hf.astype(np.int32), target_reduction=0.6)
    rot = rotation_matrix([2.0, -1.0, 0.5])
    target = 1.3 * tv.astype(np.float64) @ rot.T + [40, -80, 300]
    res = rigid_icp(v, target, tf, source_faces=f, with_scale=True)
    assert abs(res.scale - 1.3) < 0.01
    ang = np.degrees(np.arccos(np.clip((np.trace(res.rotation.T @ rot) - 1) / 2, -1, 1)))
    assert ang < 0.5
    err = np.linalg.norm(res.apply(v) - (1.3 * v @ rot.T + [40, -80, 300]), axis=1)
    assert err.mean() < 0.5 and res.mean_distance < 0.2
    np.testing.assert_allclose(res.inverse_apply(res.apply(v)), v, atol=1e-9)
    with pytest.raises(ValueError, match="target faces"):
        rigid_icp(v, target, tf + len(target))


def test_nicp_face_to_warped_remeshed_face():
    v, f = cf.load_canonical()
    v = v.astype(np.float64)
    hv, hf = trimesh.remesh.subdivide_to_size(v, f, max_edge=1.5)
    target, tfaces, truth, _, _ = make_target(v, hv, hf, amp=4.0, sigma=30.0, seed=1)
    rig, res = register(v, f, target, tfaces)
    before = np.linalg.norm(rig.apply(v) - truth, axis=1)
    err = np.linalg.norm(res.vertices - truth, axis=1)
    inner = res.weight > 0
    assert before.mean() > 2.0                                   # the warp is not rigid
    assert err.mean() < 0.8 * before.mean() and err.mean() < 3.0, (before.mean(), err.mean())
    assert res.distance[inner].mean() < 0.3 and inner.mean() > 0.8


@pytest.mark.skipif(not MANDIBLE.is_file(), reason="shared BodyParts3D data not available")
def test_nicp_mandible_to_warped_remeshed_mandible():
    m = trimesh.load(MANDIBLE)
    tv, tf = fast_simplification.simplify(m.vertices.astype(np.float32), m.faces.astype(np.int32),
                                          target_reduction=0.9)
    tv = tv.astype(np.float64)
    target, tfaces, truth, _, _ = make_target(tv, m.vertices, m.faces, amp=3.0, sigma=25.0, seed=2, reduction=0.6)
    rig, res = register(tv, tf, target, tfaces)
    err = np.linalg.norm(res.vertices - truth, axis=1)
    before = np.linalg.norm(rig.apply(tv) - truth, axis=1)
    assert err.mean() < 0.7 * before.mean() and err.mean() < 2.5, (before.mean(), err.mean())
    assert res.distance.mean() < 0.4 and np.percentile(res.distance, 95) < 1.5


def test_register_cleans_a_soup_target_with_random_winding_and_logs_converged_stages():
    """A CT-like target: STL triangle soup (every corner its own vertex), half the triangles wound the
    other way, some degenerate slivers. register welds and cleans it, the normal test compares lines
    (|cos|) so the random winding rejects nothing, and every stage's log says why it stopped."""
    from cranio_export.registration import clean_target

    m = trimesh.load(MANDIBLE)
    tv, tf = fast_simplification.simplify(m.vertices.astype(np.float32), m.faces.astype(np.int32),
                                          target_reduction=0.9)
    tv = tv.astype(np.float64)
    target, tfaces, truth, _, _ = make_target(tv, m.vertices, m.faces, amp=2.0, sigma=25.0, seed=5, reduction=0.6)
    rng = np.random.default_rng(0)
    flip = rng.random(len(tfaces)) < 0.5
    tfaces = np.where(flip[:, None], tfaces[:, ::-1], tfaces)
    tfaces = np.concatenate([tfaces, tfaces[:20, [0, 0, 1]]])            # degenerate triangles
    soup_v = target[tfaces.reshape(-1)]
    soup_f = np.arange(len(soup_v)).reshape(-1, 3)
    cv, cf_ = clean_target(soup_v, soup_f)
    assert len(cv) == len(np.unique(tfaces)) and len(cf_) == len(tfaces) - 20
    rig, res = register(tv, tf, soup_v, soup_f)
    err = np.linalg.norm(res.vertices - truth, axis=1)
    assert err.mean() < 2.0 and res.distance.mean() < 0.4, (err.mean(), res.distance.mean())
    assert len(res.iterations) == 8 and all({"alpha", "iterations", "converged", "rms_residual", "fill_nnz"}
                                            <= set(s) for s in res.iterations)
    assert sum(s["converged"] for s in res.iterations) >= 6, res.iterations
    # a signed normal test rejects the flipped triangles' pairs and fails this; far pairs and borders cost ~0.2
    assert res.iterations[-1]["kept"] > 0.7


def test_skull_model_from_meshes_round_trip(tmp_path):
    # small: a decimated canonical face stands in for a skull template (same code path)
    v, f = cf.load_canonical()
    v = v.astype(np.float64)
    hv, hf = trimesh.remesh.subdivide_to_size(v, f, max_edge=3.0)
    np.savez(tmp_path / "template.npz", vertices=v.astype(np.float32), faces=f,
             parts=np.zeros(len(v), np.uint8))
    paths = []
    for s in range(3):
        target, tfaces, _, _, _ = make_target(v, hv, hf, amp=3.0, sigma=30.0, seed=10 + s)
        p = tmp_path / f"subject_{s}.stl"
        trimesh.Trimesh(target, tfaces, process=False).export(p)
        paths.append(p)
    model = build_skull_model_from_meshes(paths, tmp_path / "template.npz", tmp_path / "model.npz",
                                          n_components=5, stiffness=(20.0, 5.0, 1.0))
    assert model["basis"].shape == (2, 468, 3)                 # 3 meshes -> 2 components
    assert (model["registration_mm"][:, 0] < 1.5).all()      # short schedule, boundary included
    z = np.load(tmp_path / "model.npz")
    assert z["mean"].shape == (468, 3) and z["faces"].shape == (898, 3)
    # registered subjects are in the template frame (not where the files put them)
    assert np.linalg.norm(z["mean"] - v, axis=1).mean() < 5.0
    with pytest.raises(FileNotFoundError, match="nope.stl"):
        build_skull_model_from_meshes([tmp_path / "nope.stl"], tmp_path / "template.npz")


def test_pca_model_round_trip():
    rng = np.random.default_rng(0)
    x = rng.normal(size=(20, 50, 3))
    m = pca_model(x, 50)
    c = m["basis"].shape[0]
    assert c == 19
    rec = m["mean"] + np.tensordot(m["coeffs"], m["basis"], 1)
    np.testing.assert_allclose(rec, x, atol=1e-9)
    b = m["basis"].reshape(c, -1)
    np.testing.assert_allclose(b @ b.T, np.diag(m["sd"] ** 2), atol=1e-9)
    np.testing.assert_allclose(m["coeffs"].std(0, ddof=1), 1.0, atol=1e-9)


def test_vertex_normals_are_the_runtime_copy_with_the_add_at_sums():
    """One vertex-normal helper (cranio.mesh.vertex_normals) for the runtime's writers and the export
    side: float64 area-weighted sums bitwise those of the per-corner np.add.at the export copies used,
    unit length, and +z for a vertex in no triangle."""
    import cranio.mesh
    from cranio_export.anatomy import surface
    from cranio_export.registration import vertex_normals

    assert vertex_normals is cranio.mesh.vertex_normals is surface.vertex_normals
    s = trimesh.creation.icosphere(3)
    rng = np.random.default_rng(5)
    v = np.concatenate([s.vertices * 40 + rng.normal(0, 0.5, s.vertices.shape), [[0.0, 0.0, 0.0]]])
    f = s.faces.astype(np.int64)
    fn = np.cross(v[f[:, 1]] - v[f[:, 0]], v[f[:, 2]] - v[f[:, 0]])
    ref = np.zeros_like(v)
    for k in range(3):
        np.add.at(ref, f[:, k], fn)
    ref[:-1] /= np.linalg.norm(ref[:-1], axis=1, keepdims=True)
    got = vertex_normals(v, f)
    assert got.dtype == np.float64
    np.testing.assert_array_equal(got[:-1], ref[:-1])
    np.testing.assert_array_equal(got[-1], [0.0, 0.0, 1.0])
    assert ((got[:-1] * v[:-1]).sum(1) > 0).all()                 # outward on the sphere
