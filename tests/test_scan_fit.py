"""Face-model fit to 3D scans (runtime, numpy + OpenCV): whole heads and face-only scans built from the
default bundle's face model (benchmarks/scan_fit_scans.py), remeshed, holed, rigidly placed; non-faces."""
import sys
from pathlib import Path

import numpy as np
import pytest

from cranio.scan_fit import (NearestNeighbours, NoFaceFound, ScanSurface, TrackedClosest, closest_point_on_triangles,
                             decode_face, rigid_icp, rigid_icp_batch, PoseModel,
                             fit_face_to_scan, rotation_matrix, scan_units_to_mm, rotation_vector, shape_plausibility,
                             similarity_procrustes)

trimesh = pytest.importorskip("trimesh")
fast_simplification = pytest.importorskip("fast_simplification")


REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO / "benchmarks"))


@pytest.fixture(scope="module")
def model():
    """The default bundle's face model (468 vertices, 53 shape + 8 expression components)."""
    import cranio
    bundle = REPO / "sdk" / "cranio" / "models" / "default"
    if not (bundle / "manifest.json").exists():
        pytest.skip("default bundle not built in this checkout")
    return cranio.Predictor.from_bundle(str(bundle))._face_model()


@pytest.fixture(scope="module")
def scans():
    import scan_fit_scans
    return scan_fit_scans


def _rot_err_deg(a, b):
    return np.degrees(np.arccos(np.clip((np.trace(a.T @ b) - 1) / 2, -1, 1)))


def test_whole_head_low_poly_any_placement(model, scans):
    """A full head (scalp, neck cut, holes), 2k vertices, random rigid placement: the pose search finds
    the face (not the face-down pose of issue #12), the MAP fit stays in the prior."""
    s = scans.make_scan(model, 1, "head", 2000)
    r = fit_face_to_scan(s["scan"], s["faces"], model)
    err = np.linalg.norm(r["vertices"] - s["truth"], axis=1)
    assert _rot_err_deg(r["rotation"], s["rot"]) < 4.0
    # p95 measured 4.18 mm on the clean-template face model (K = 52; < 3.0 on the previous one): the
    # 2k-vertex surface leaves some components weakly observed and the MAP prior shrinks them
    # (benchmarks/results/scan_fit.md); the worst vertices are interior, not the mask's border
    assert np.median(err) < 1.5 and np.percentile(err, 95) < 5.0, (np.median(err), np.percentile(err, 95))
    assert r["plausible"] and r["mahalanobis"] < r["mahalanobis_limit"]
    assert (np.abs(r["shape"]) < 3.9).all()                       # nothing on the +-4 SD bounds
    assert r["residual_mm"] < 1.0 and r["inlier_fraction"] > 0.9
    # deterministic: the same scan gives the same fit
    r2 = fit_face_to_scan(s["scan"], s["faces"], model)
    assert np.array_equal(r2["shape"], r["shape"]) and np.array_equal(r2["rotation"], r["rotation"])
    # a rough hint (12 degrees and 15 mm off) skips the search and lands on the same fit
    r3 = fit_face_to_scan(s["scan"], s["faces"], model,
                          init=(rotation_matrix([0.12, -0.15, 0.1]) @ s["rot"], s["t"] + [15.0, -10.0, 5.0]))
    assert np.median(np.linalg.norm(r3["vertices"] - s["truth"], axis=1)) < 1.5


def test_face_only_point_cloud_in_metres(model, scans):
    s = scans.make_scan(model, 3, "face", 8000, units="m")
    r = fit_face_to_scan(s["scan"], None, model, units="auto")
    assert r["scale"] == pytest.approx(1e-3)
    err = np.linalg.norm(r["vertices"] - s["truth"], axis=1) * 1000.0
    assert np.median(err) < 1.0 and np.percentile(err, 95) < 2.5, (np.median(err), np.percentile(err, 95))
    assert _rot_err_deg(r["rotation"], s["rot"]) < 3.0


def test_non_faces_are_refused(model, scans):
    for name, (v, f) in scans.non_faces().items():
        with pytest.raises(NoFaceFound, match="no face found in scan: ") as e:
            fit_face_to_scan(v, f, model)
        assert e.value.reason, name


def test_box_refused_with_margin(model, scans, monkeypatch):
    """The box's rigid residual (3.58 mm) sits just over the hard 3.5 mm limit; were it under, the second rule
    still refuses it: a placement over 2.8 mm that the fit closes only with an implausible shape."""
    import cranio.scan_fit as sf
    monkeypatch.setattr(sf, "NO_FACE_POSE_MM", 1e9)
    v, f = scans.non_faces()["box"]
    with pytest.raises(NoFaceFound, match="implausible shape"):
        fit_face_to_scan(v, f, model)


def test_implausible_shape_is_flagged():
    d, lim = shape_plausibility(np.zeros(53))
    assert d == 0 and 9.0 < lim < 10.0                             # chi(53) 99.9 %: about 9.5
    d, lim = shape_plausibility(np.full(53, 2.0))
    assert d == pytest.approx(2 * np.sqrt(53)) and d > lim


def test_units():
    v = np.random.default_rng(0).normal(size=(100, 3)) * 60          # ~250 mm across
    assert scan_units_to_mm(v, "auto") == 1.0
    assert scan_units_to_mm(v / 10, "auto") == 10.0
    assert scan_units_to_mm(v / 1000, "auto") == 1000.0
    assert scan_units_to_mm(v, 25.4) == 25.4
    with pytest.raises(ValueError, match="units"):
        scan_units_to_mm(v, "furlong")


def test_bad_scans_are_rejected(model, scans):
    s = scans.make_scan(model, 31, "face", 3000)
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
    # barycentric mode (the export side's): the same points bitwise, coordinates that rebuild them
    got_b, w = closest_point_on_triangles(p, tri[:, 0], tri[:, 1], tri[:, 2], barycentric=True)
    np.testing.assert_array_equal(got_b, got)
    assert (w >= -1e-12).all() and np.allclose(w.sum(1), 1)
    np.testing.assert_allclose(np.einsum("pk,pkc->pc", w, tri), got, atol=1e-9)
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


def test_face_far_outside_the_prior_is_flagged_implausible(model):
    """A face whose shape sits 2.5 SD out on every component (Mahalanobis 18, limit 9.5) is still fitted, but
    the result says it is implausible."""
    k = model["shape_basis"].shape[0]
    shape = 2.5 * np.where(np.arange(k) % 2, 1.0, -1.0)
    v = decode_face(model, shape, None, 0.05)
    rot = rotation_matrix([0.4, 2.0, -0.3])
    r = fit_face_to_scan(v @ rot.T + [50.0, -20.0, 300.0], model["faces"], model)
    assert not r["plausible"] and r["mahalanobis"] > r["mahalanobis_limit"], r["mahalanobis"]
    assert _rot_err_deg(r["rotation"], rot) < 5.0


def test_tracked_closest_equals_a_fresh_search(model, scans):
    """The MAP fit's cached closest points (TrackedClosest) are ScanSurface.closest's, bit for bit, along a path
    of small and large moves over a holed whole-head scan (ties included: a sample sitting on a vertex), while
    most samples are not searched afresh on the small moves."""
    s = scans.make_scan(model, 2, "head", 20000)
    surf = ScanSurface(s["scan"], s["faces"])
    tr = TrackedClosest(surf)
    rng = np.random.default_rng(5)
    p = s["scan"][rng.choice(len(s["scan"]), 1500, replace=False)] + rng.normal(0, 1.0, (1500, 3))
    p[:20] = s["scan"][s["faces"][:20, 0]]                   # exactly on scan vertices (equal-distance ties)
    p[20:40] = s["scan"][s["faces"][:20]].mean(1)           # on triangle centroids
    for step in range(12):
        want, got = surf.closest(p), tr.closest(p)
        for w, g in zip(want, got):
            assert np.array_equal(w, g), step
        p = p + rng.normal(0, 0.02 if step % 4 else 2.0, p.shape)
        p[:40] = want[0][:40] if step % 2 else p[:40]
    assert tr.refreshed < 0.75 * 12 * len(p), tr.refreshed
    with pytest.raises(ValueError, match="needs a mesh"):
        TrackedClosest(ScanSurface(s["scan"]))


def test_batched_rigid_icp_is_each_starts_own(model, scans):
    """rigid_icp_batch runs each start's ICP on its own (the result of one start does not depend on the others)."""
    s = scans.make_scan(model, 1, "face", 4000)
    nn = NearestNeighbours(s["scan"])
    pm = PoseModel(model)
    rots = np.stack([rotation_matrix(a) for a in ([0.1, 0.2, 0.0], [2.5, 0.0, 0.3], [0.0, -0.4, 1.0])]) @ s["rot"]
    ts = s["t"] * s["mm"] + np.array([[3.0, -2.0, 1.0], [0, 0, 0], [40.0, 10.0, 0.0]])
    rb, tb = rigid_icp_batch(pm, nn, rots, ts, 8)
    for i in range(3):
        rot, t = rots[i], ts[i]                              # the one-start ICP, written out
        for _ in range(8):
            idx, d2 = nn.query(pm.points @ rot.T + t)
            d = np.sqrt(d2[:, 0])
            w = pm.weights * (d <= max(2.5 * np.median(d), 3.0))
            _, rot, t = similarity_procrustes(pm.points, nn.points[idx[:, 0]], w, with_scale=False)
        np.testing.assert_allclose(rb[i], rot, atol=1e-9)
        np.testing.assert_allclose(tb[i], t, atol=1e-6)
        r1, t1 = rigid_icp(pm, nn, rots[i], ts[i], 8)
        np.testing.assert_allclose(r1, rb[i], atol=1e-12)


def _fsaverage_head():
    """MNE-Python's fsaverage scalp surface (mne/data/fsaverage/fsaverage-head.fif, shipped in the mne wheel): a real
    MRI head surface the project did not make (2,033 vertices, metres, MRI RAS frame: +y anterior, +z superior),
    and its nasion fiducial (mm)."""
    import mne  # declared in [dev]: this real scan must run wherever the suite runs
    d = Path(mne.__file__).parent / "data" / "fsaverage"
    surf = mne.read_bem_surfaces(str(d / "fsaverage-head.fif"), verbose=False)[0]
    fid = mne.io.read_fiducials(str(d / "fsaverage-fiducials.fif"), verbose=False)[0]
    nasion = [p["r"] for p in fid if p["ident"] == 2][0] * 1000.0
    return surf["rr"], surf["tris"], nasion


def test_real_mri_head_surface_fsaverage(model):
    """The fit on a real head (MNE's fsaverage scalp, metres, read with units='auto'): the face found facing
    anterior with the head upright (the issue #12 failure was face-down), its nose bridge on the MRI's nasion
    fiducial, the surface fitted closely. fsaverage is a 40-subject average (a very smooth face), and its shape
    comes out outside the prior (Mahalanobis 13.0 against 9.45): the result flags that rather than hiding it."""
    v, f, nasion = _fsaverage_head()
    r = fit_face_to_scan(v, f, model, units="auto")
    ang = lambda a, b: np.degrees(np.arccos(np.clip(np.dot(a, b), -1, 1)))  # noqa: E731
    assert ang(r["rotation"][:, 2], [0, 1, 0]) < 20, r["rotation"]     # head +z (forward) -> anterior
    assert ang(r["rotation"][:, 1], [0, 0, 1]) < 20, r["rotation"]     # head +y (up) -> superior
    face_mm = r["vertices"] * 1000.0
    assert np.linalg.norm(face_mm[168] - nasion) < 8.0                  # MediaPipe 168: between the eyes
    assert r["residual_mm"] < 1.0 and r["inlier_fraction"] > 0.9, r
    assert r["plausible"] == (r["mahalanobis"] <= r["mahalanobis_limit"])


def test_near_points_keeps_every_query_within_the_radius():
    """The pose search's prefilter: every query with a point within the radius is kept (so the capped coarse
    scores are those of querying all), and far queries are dropped."""
    from cranio.scan_fit import near_points
    rng = np.random.default_rng(3)
    pts = rng.normal(0, 40, (3000, 3)) * [1, 1, 0.3]
    q = rng.uniform(-200, 200, (5000, 3))
    d = np.sqrt(((q[:, None, :] - pts[None]) ** 2).sum(-1)).min(1)
    keep = np.zeros(len(q), bool)
    keep[near_points(pts, q, 10.0)] = True
    assert keep[d <= 10.0].all() and (d <= 10.0).any()
    assert not keep[d > 20.0 * np.sqrt(3)].any() and (~keep).sum() > 1000
    assert len(near_points(pts, q, 10.0, max_cells=10)) == len(q)          # grid too large: keep every query
