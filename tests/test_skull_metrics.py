"""Skull metrics on analytic shapes: Chamfer, point-to-surface, regions, skin penetration."""
import numpy as np
import pytest
import trimesh

from cranio_export.anatomy.surface import SurfaceQuery
from cranio_export.skull.metrics import REGION_NAMES, SkullMetrics, chamfer, region_labels, skin_penetration


def _point_to_surface(vertices, faces, points):
    """The skull metrics' query (SkullMetrics: k = 4 nearest vertices + 8 nearest centroids)."""
    return SurfaceQuery(vertices, faces, k=4, centroid_k=8).closest(points, signed=False)[1]


def test_chamfer_of_concentric_spheres_is_the_radius_gap():
    s = trimesh.creation.icosphere(subdivisions=4, radius=50.0)
    big = s.vertices * (53.0 / 50.0)
    assert chamfer(s.vertices, big) == pytest.approx(3.0, abs=1e-9)
    assert chamfer(s.vertices, s.vertices) == 0.0
    with pytest.raises(ValueError, match="empty"):
        chamfer(np.zeros((0, 3)), big)


def test_point_to_surface_of_a_cube_is_exact_and_matches_trimesh():
    cube = trimesh.creation.box(extents=(20, 20, 20)).subdivide().subdivide()
    rng = np.random.default_rng(0)
    # Points straight out from face centres: distance is exactly the offset.
    pts = np.array([[0, 0, 13.0], [0, -14.5, 0], [16.0, 2.0, -3.0]])
    np.testing.assert_allclose(_point_to_surface(cube.vertices, cube.faces, pts), [3.0, 4.5, 6.0], atol=1e-9)
    q = rng.uniform(-14, 14, size=(300, 3))
    ref = np.abs(trimesh.proximity.signed_distance(cube, q))
    np.testing.assert_allclose(_point_to_surface(cube.vertices, cube.faces, q), ref, atol=1e-6)


def test_point_to_surface_on_a_sphere_matches_trimesh_exhaustive_search():
    s = trimesh.creation.icosphere(subdivisions=3, radius=40.0)
    q = np.random.default_rng(1).normal(size=(400, 3)) * 30
    got = _point_to_surface(s.vertices, s.faces, q)
    _, ref, _ = trimesh.proximity.closest_point(s, q)
    np.testing.assert_allclose(got, ref, atol=1e-6)


def _toy_skull():
    s = trimesh.creation.icosphere(subdivisions=3, radius=80.0)
    v = s.vertices
    parts = np.zeros(len(v), np.uint8)
    parts[(v[:, 1] < -40) & (v[:, 2] > 0)] = 1
    parts[(v[:, 1] < -40) & (v[:, 2] > 60)] = 3
    parts[(v[:, 1] > -40) & (v[:, 1] < -30) & (v[:, 2] > 60)] = 2
    names = ["nasion", "porion_l", "porion_r"]
    ids = [int(np.argmin(np.linalg.norm(v - p, axis=1))) for p in ([0, 20, 78], [78, 0, 0], [-78, 0, 0])]
    return s, parts, names, ids


def test_regions_and_per_region_metrics():
    s, parts, names, ids = _toy_skull()
    reg = region_labels(s.vertices, parts, names, ids)
    for i, _ in enumerate(REGION_NAMES):
        assert (reg == i).any()
    assert np.all(reg[parts == 1] == 2) and np.all(reg[np.isin(parts, (2, 3))] == 3)
    face = reg == 1
    assert np.all(s.vertices[face, 2] > 0)  # face region lies anterior to the porions
    m = SkullMetrics(s.faces, reg)
    shifted = s.vertices.copy()
    shifted[reg == 2] += [0, 0, 2.0]  # move only the mandible
    res = m.evaluate(shifted, s.vertices)
    assert res["cranial_vault"]["chamfer"] == 0 and res["face"]["p2s"] == 0
    assert 0 < res["mandible"]["p2s"] <= 2.0 + 1e-9 and res["mandible"]["chamfer"] > 0.5
    assert 0 < res["overall"]["chamfer"] < res["mandible"]["chamfer"]
    with pytest.raises(ValueError, match="must be"):
        m.evaluate(shifted[:-1], s.vertices)
    with pytest.raises(ValueError, match="no landmark"):
        region_labels(s.vertices, parts, ["glabella"], [0])


def test_skin_penetration_counts_bone_outside_an_open_face_surface():
    # Skin: a 160x160 mm open patch at z=0 facing +z (anterior); bone points behind and in front.
    g = np.linspace(-80, 80, 17)
    xx, yy = np.meshgrid(g, g)
    fv = np.c_[xx.ravel(), yy.ravel(), np.zeros(xx.size)]
    idx = np.arange(xx.size).reshape(17, 17)
    f = np.r_[np.c_[idx[:-1, :-1].ravel(), idx[:-1, 1:].ravel(), idx[1:, 1:].ravel()],
              np.c_[idx[:-1, :-1].ravel(), idx[1:, 1:].ravel(), idx[1:, :-1].ravel()]]
    bone = np.array([[0, 0, -5.0], [10, 10, -6.0], [5, -5, 2.0], [0, 0, -100.0], [200, 0, 1.0]])
    r = skin_penetration(bone, fv, f)
    assert r["penetrating"] == 1 and r["judged"] == 3 and r["max_depth"] == pytest.approx(2.0)
    assert skin_penetration(bone[:2], fv, f)["penetrating"] == 0


def test_point_to_surface_on_an_irregular_mesh_with_long_triangles_is_near_exact():
    # A coarse, unevenly decimated sphere (long thin triangles like the template's flat areas).
    import fast_simplification

    s = trimesh.creation.icosphere(subdivisions=4, radius=60.0)
    v, f = fast_simplification.simplify(s.vertices, s.faces, target_reduction=0.9)
    m = trimesh.Trimesh(v, f, process=False)
    q = v + np.random.default_rng(2).normal(0, 1.0, v.shape)
    got = _point_to_surface(v, f, q)
    _, ref, _ = trimesh.proximity.closest_point(m, q)
    assert np.all(got >= ref - 1e-9)  # never below the exact distance (it is a real surface point)
    assert abs(got.mean() - ref.mean()) < 0.01 * ref.mean()
    assert np.mean(np.abs(got - ref) < 1e-6) > 0.97


def test_surface_inside_is_exact_for_overlapping_closed_shells():
    # two overlapping spheres (a tooth in its socket): the overlap is inside, as is each sphere alone;
    # the interpolated-normal sign of closest() is not used for this
    pytest.importorskip("gpytoolbox")

    a = trimesh.creation.icosphere(subdivisions=3, radius=20.0)
    b = trimesh.creation.icosphere(subdivisions=3, radius=20.0)
    b.apply_translation([25.0, 0, 0])
    v = np.concatenate([a.vertices, b.vertices])
    f = np.concatenate([a.faces, b.faces + len(a.vertices)])
    q = SurfaceQuery(v, f)
    pts = np.array([[12.5, 0, 0], [0, 0, 0], [40.0, 0, 0], [12.5, 0, 25.0], [-25.0, 0, 0]])
    np.testing.assert_array_equal(q.inside(pts), [True, True, True, False, False])
    sd = q.signed_distance(pts)
    assert (sd[:3] < 0).all() and (sd[3:] > 0).all()
