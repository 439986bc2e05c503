"""Face-model fit to 3D scans (runtime, numpy + OpenCV): remeshed, rigidly placed, noisy scans."""
import numpy as np
import pytest

from cranio.scan_fit import (NearestNeighbours, ScanSurface, closest_point_on_triangles, decode_face,
                             fit_face_to_scan, rotation_matrix, scan_units_to_mm, rotation_vector, similarity_procrustes)

trimesh = pytest.importorskip("trimesh")
fast_simplification = pytest.importorskip("fast_simplification")


@pytest.fixture(scope="module")
def model():
    from cranio_export.anatomy.face_model_build import build_face_model_arrays
    from test_face_model_build import HINGE, smooth_faces
    faces = smooth_faces(300) + np.array([0, -20.0, 60.0])
    split = np.r_[np.zeros(240), np.ones(30), 2 * np.ones(30)].astype(int)
    return build_face_model_arrays(faces, split, HINGE)


def make_scan(model, seed, noise=0.2, reduction=0.7):
    """Ground-truth face -> subdivided and decimated (another topology) -> random rigid placement."""
    rng = np.random.default_rng(seed)
    k, e = int(model["K"]), int(model["E"])
    shape = rng.normal(size=k)
    expr = np.zeros(e)
    expr[rng.choice(e, 2, replace=False)] = rng.uniform(0.2, 0.8, 2)
    jaw = rng.uniform(0.0, 0.3)
    v = decode_face(model, shape, expr, jaw)
    v2, f2 = trimesh.remesh.subdivide_to_size(v, model["faces"], max_edge=2.0)
    v3, f3 = fast_simplification.simplify(v2.astype(np.float32), f2.astype(np.int32),
                                          target_reduction=reduction)
    rot = rotation_matrix(rng.normal(size=3) * 2.0)
    t = rng.uniform(-300, 300, 3)
    scan = v3.astype(np.float64) @ rot.T + t + rng.normal(0, noise, v3.shape)
    return dict(scan=scan, faces=f3, shape=shape, expr=expr, jaw=jaw, rot=rot, t=t, truth=v @ rot.T + t)


def _rot_err_deg(a, b):
    return np.degrees(np.arccos(np.clip((np.trace(a.T @ b) - 1) / 2, -1, 1)))


def test_fit_recovers_parameters_from_remeshed_scan(model):
    for seed in (11, 12):
        s = make_scan(model, seed)
        assert len(s["scan"]) > 2000 and len(s["faces"]) != 898        # truly another topology
        r = fit_face_to_scan(s["scan"], s["faces"], model)
        err = np.linalg.norm(r["vertices"] - s["truth"], axis=1)
        assert err.mean() < 0.5 and np.percentile(err, 95) < 1.0, (err.mean(), np.percentile(err, 95))
        assert _rot_err_deg(r["rotation"], s["rot"]) < 0.5
        assert abs(r["jaw"][0] - s["jaw"]) < 0.03
        assert np.abs(r["shape"] - s["shape"]).max() < 0.2
        assert r["residual_mm"] < 0.4 and r["inlier_fraction"] > 0.9
        assert r["scale"] == 1.0


def test_fit_scan_with_more_than_the_face_and_point_cloud_in_metres(model):
    s = make_scan(model, 21, noise=0.3)
    # superset scan (as a CT skin surface is): the face plus the back of a head, as one mesh
    cap = trimesh.creation.icosphere(3, radius=95.0)
    cv, cf_ = cap.vertices, cap.faces
    back = cv[:, 2] < -45                       # well behind the face oval
    cf_ = cf_[back[cf_].all(1)]
    head = (cv + [0, 10.0, 0]) @ s["rot"].T + s["t"]
    verts = np.concatenate([s["scan"], head])
    faces = np.concatenate([s["faces"], cf_ + len(s["scan"])])
    # no placement hint: the global search adds normal-aligned anchor starts for big scans
    r = fit_face_to_scan(verts, faces, model)
    err = np.linalg.norm(r["vertices"] - s["truth"], axis=1)
    assert np.median(err) < 0.3 and np.percentile(err, 95) < 1.0, (np.median(err), np.percentile(err, 95))
    assert abs(r["jaw"][0] - s["jaw"]) < 0.03
    # a rough hint (12 degrees and 15 mm off) skips the search and lands on the same fit
    hint_r = rotation_matrix([0.12, -0.15, 0.1]) @ s["rot"]
    r2 = fit_face_to_scan(verts, faces, model, init=(hint_r, s["t"] + [15.0, -10.0, 5.0]))
    err2 = np.linalg.norm(r2["vertices"] - s["truth"], axis=1)
    assert np.median(err2) < 0.3 and np.percentile(err2, 95) < 1.0
    # whole face as a point cloud (no faces) in metres, units detected
    r = fit_face_to_scan(s["scan"] / 1000.0, None, model, units="auto")
    assert r["scale"] == pytest.approx(1e-3)
    err = np.linalg.norm(r["vertices"] * 1000.0 - s["truth"], axis=1)
    assert np.median(err) < 0.5 and np.percentile(err, 95) < 1.5, (np.median(err), np.percentile(err, 95))
    assert _rot_err_deg(r["rotation"], s["rot"]) < 1.0
    assert abs(r["jaw"][0] - s["jaw"]) < 0.05


def test_units():
    v = np.random.default_rng(0).normal(size=(100, 3)) * 60          # ~250 mm across
    assert scan_units_to_mm(v, "auto") == 1.0
    assert scan_units_to_mm(v / 10, "auto") == 10.0
    assert scan_units_to_mm(v / 1000, "auto") == 1000.0
    assert scan_units_to_mm(v, 25.4) == 25.4
    with pytest.raises(ValueError, match="units"):
        scan_units_to_mm(v, "furlong")


def test_bad_scans_are_rejected(model):
    s = make_scan(model, 31)
    with pytest.raises(ValueError, match="millimetres"):
        fit_face_to_scan(s["scan"] / 1000.0, s["faces"], model)     # metres
    bad = s["scan"].copy()
    bad[3, 1] = np.nan
    with pytest.raises(ValueError, match="NaN"):
        fit_face_to_scan(bad, s["faces"], model)
    with pytest.raises(ValueError, match=r"\[M,3\]"):
        fit_face_to_scan(s["scan"][:, :2], None, model)
    with pytest.raises(ValueError, match="indices"):
        fit_face_to_scan(s["scan"], s["faces"] + len(s["scan"]), model)
    with pytest.raises(ValueError, match="missing"):
        fit_face_to_scan(s["scan"], s["faces"], {"mean": model["mean"]})


def test_geometry_helpers():
    rng = np.random.default_rng(0)
    pts = rng.normal(size=(3000, 3)) * 40
    q = rng.normal(size=(200, 3)) * 40
    idx, d2 = NearestNeighbours(pts).query(q, 3)
    brute = ((q[:, None] - pts[None]) ** 2).sum(-1)
    np.testing.assert_array_equal(idx, np.argsort(brute, 1)[:, :3])
    np.testing.assert_allclose(d2, np.sort(brute, 1)[:, :3])
    # closest point on triangle vs dense barycentric sampling
    tri = rng.normal(size=(50, 3, 3)) * 10
    p = rng.normal(size=(50, 3)) * 15
    got = closest_point_on_triangles(p, tri[:, 0], tri[:, 1], tri[:, 2])
    u, v = np.meshgrid(np.linspace(0, 1, 201), np.linspace(0, 1, 201))
    m = (u + v) <= 1
    bary = np.stack([1 - u[m] - v[m], u[m], v[m]], 1)
    for i in range(50):
        samples = bary @ tri[i]
        best = np.sqrt(((samples - p[i]) ** 2).sum(1).min())
        assert np.linalg.norm(got[i] - p[i]) <= best + 1e-9
        assert np.linalg.norm(got[i] - p[i]) >= best - 0.1      # sampling spacing bound
    for r in (np.zeros(3), np.array([1e-9, 0, 0]), rng.normal(size=3), np.array([0, np.pi - 1e-6, 0])):
        np.testing.assert_allclose(rotation_matrix(rotation_vector(rotation_matrix(r))), rotation_matrix(r),
                                   atol=1e-6)
    src = rng.normal(size=(100, 3))
    rot = rotation_matrix([0.3, -1.0, 2.0])
    s, r, t = similarity_procrustes(src, 1.7 * src @ rot.T + [1, 2, 3])
    assert abs(s - 1.7) < 1e-9 and np.allclose(r, rot) and np.allclose(t, [1, 2, 3])
    sphere = trimesh.creation.icosphere(3, radius=50.0)
    surf = ScanSurface(sphere.vertices, sphere.faces)
    c, d, on_b, n = surf.closest(np.array([[0, 0, 80.0], [0, 10, 0.0]]))
    assert abs(d[0] - 30) < 0.3 and abs(d[1] - 40) < 0.5 and not on_b.any()
    np.testing.assert_allclose(np.abs(n[0]), [0, 0, 1], atol=0.1)
