"""Reference anatomy: template landmarks, population sampler, skin placement and skull PCA.

Builds a coarse template (edge_scale 1.6) from ../shared/data/bodyparts3d once per session and a
handful of subjects; never reads build/.
"""
from __future__ import annotations

import numpy as np
import pytest

torch = pytest.importorskip("torch")
pytest.importorskip("gpytoolbox")
pytest.importorskip("manifold3d")

from cranio_export.anatomy import population as popmod  # noqa: E402
from cranio_export.anatomy.craniometrics import measurement_set, template_distances  # noqa: E402
from cranio_export.anatomy.skull_pca import fit_skull_pca, reconstruction_table  # noqa: E402
from cranio_export.anatomy.sources import shared_data_dir  # noqa: E402
from cranio.scan_fit import closest_point_on_triangles  # noqa: E402
from cranio_export.anatomy.surface import SurfaceQuery  # noqa: E402
from cranio_export.anatomy.template import PART_ID, build_template  # noqa: E402
from cranio_export.anatomy.validate import penetration_report, self_intersecting_pairs  # noqa: E402

torch.set_num_threads(1)

try:
    shared_data_dir()
    HAVE_DATA = True
except FileNotFoundError:
    HAVE_DATA = False
pytestmark = [pytest.mark.skipif(not HAVE_DATA, reason="../shared/data not available"),
              pytest.mark.slow]   # builds the template from the BodyParts3D bones (~1.5 min)


@pytest.fixture(scope="module")
def template():
    return build_template(edge_scale=1.6)


@pytest.fixture(scope="module")
def population(template):
    return popmod.generate_population(template, 8, seed=3, chunk=4)


def test_template_frame_and_parts(template):
    v = template.vertices
    lm = template.lm_index()
    assert set(np.unique(template.parts)) == {0, 1, 2, 3}
    po_l, po_r, or_l = v[lm["porion_L"]], v[lm["porion_R"]], v[lm["orbitale_L"]]
    np.testing.assert_allclose(0.5 * (po_l + po_r), 0, atol=1e-3)          # origin
    np.testing.assert_allclose([po_l[1], po_l[2], po_r[1], po_r[2], or_l[1]], 0, atol=1e-3)
    assert po_l[0] > 40 and or_l[2] > 50                                      # +x left, +z anterior
    assert v[lm["vertex"], 1] > 90 and v[lm["menton"], 1] < -50               # +y superior
    for name, part in (("pogonion", "mandible"), ("nasion", "cranium"), ("condylion_L", "mandible")):
        assert template.parts[lm[name]] == PART_ID[part]


def test_template_landmarks_symmetric_and_plausible(template):
    v = template.vertices
    lm = template.lm_index()
    for name in lm:
        if name.endswith("_L"):
            left, right = v[lm[name]], v[lm[name[:-2] + "_R"]]
            assert left[0] > 0 > right[0], name
            mirrored = right * np.array([-1, 1, 1])
            assert np.linalg.norm(left - mirrored) < 5.0, name
        elif not name.endswith("_R"):
            assert abs(v[lm[name], 0]) < 4.0, name                            # midline points
    d = lambda a, b: float(np.linalg.norm(v[lm[a]] - v[lm[b]]))  # noqa: E731
    assert 165 < d("glabella", "opisthocranion") < 200      # GOL
    assert 130 < d("euryon_L", "euryon_R") < 155            # XCB
    assert 110 < d("zygion_L", "zygion_R") < 145            # ZYB
    assert 120 < d("basion", "bregma") < 150                # BBH
    assert 55 < d("nasion", "prosthion") < 80               # NPH
    assert 30 < d("basion", "opisthion") < 45               # FOL
    assert 85 < d("condylion_lateral_L", "condylion_lateral_R") < 130


def test_template_parts_are_clean_closed_manifolds(template):
    """Every part of the (coarse) template: no degenerate faces, closed, consistently and outward
    wound, no edge beyond MAX_EDGE_RATIO x its target, one shell for cranium and mandible and one
    per tooth (the build itself raises on the first four; this keeps the shell counts honest)."""
    from cranio_export.anatomy.template import EDGE_LENGTH, MAX_EDGE_RATIO, PART_NAMES, mesh_report

    f = template.faces.astype(np.int64)
    for i, name in enumerate(PART_NAMES):
        sel = f[template.parts[f[:, 0]] == i]
        r = mesh_report(template.vertices, sel)
        assert r["degenerate"] == 0 and r["boundary_edges"] == 0 and r["nonmanifold_edges"] == 0, (name, r)
        assert r["winding_consistent"] and r["volume_mm3"] > 0, (name, r)
        assert r["edge_max_mm"] <= MAX_EDGE_RATIO * 1.6 * EDGE_LENGTH[name], (name, r)
        assert r["components"] == {"cranium": 1, "mandible": 1}.get(name, 14), (name, r)
        assert (template.parts[np.unique(sel)] == i).all()


def test_sampler_deterministic(template, tmp_path):
    a = popmod.generate_population(template, 3, seed=11, chunk=2, chunk_cache=tmp_path, cache_key="t")
    assert len(list(tmp_path.glob("population_t_*.npz"))) == 2
    (tmp_path / "population_t_0000.npz").unlink()          # an interrupted build: one chunk kept
    b = popmod.generate_population(template, 3, seed=11, chunk=2, chunk_cache=tmp_path, cache_key="t")
    c = popmod.generate_population(template, 3, seed=12, chunk=3)
    np.testing.assert_array_equal(a.skull_vertices, b.skull_vertices)
    np.testing.assert_array_equal(a.face_vertices, b.face_vertices)
    np.testing.assert_array_equal(a.measurements_drawn, b.measurements_drawn)
    assert not np.allclose(a.skull_vertices, c.skull_vertices)


def test_measurements_match_targets(template, population):
    ms = measurement_set()
    lm = template.lm_index()
    d = template_distances(population.skull_vertices.astype(np.float64), lm, ms.pairs)
    target = population.measurements_drawn[:, ms.target_index]
    err = np.abs(d - target)
    assert err.max() <= popmod.MEASUREMENT_TOL_MM, err.max()
    # and the drawn targets really vary between subjects (not the template copied)
    assert population.measurements_drawn.std(0).min() > 0.3


def test_head_frame_holds_on_every_skull(template, population):
    lm = template.lm_index()
    sk = population.skull_vertices
    np.testing.assert_allclose(sk[:, lm["porion_L"], 1:], 0, atol=1e-3)
    np.testing.assert_allclose(sk[:, lm["porion_R"], 1:], 0, atol=1e-3)
    np.testing.assert_allclose(sk[:, lm["orbitale_L"], 1], 0, atol=1e-3)


def test_no_skin_skull_penetration(template, population):
    rep = penetration_report(template, population.skull_vertices, population.face_vertices)
    assert rep["subjects_with_penetration"] == 0, rep
    assert rep["min_clearance_mm"] > 0.5, rep


def test_faces_never_fold(template, population):
    # every placement step is a smooth field, so the skin never self-intersects (it did at the mouth
    # and eyelids with per-vertex pushes); the canonical mesh itself has no intersecting pair
    from cranio_export.anatomy import canonical_face as cf

    v0, f = cf.load_canonical()
    f = f.astype(np.int64)
    assert self_intersecting_pairs(v0.astype(np.float64), f) == 0
    counts = [self_intersecting_pairs(face.astype(np.float64), f) for face in population.face_vertices]
    assert counts == [0] * len(counts), counts


def test_table_thickness_is_met(template, population):
    # bone landmark -> soft vertex distance: the drawn value, thicker only where clearance from bone
    # forced the skin out (thin lips over the incisors); a push along the smoothed skin normal can
    # slide a table vertex sideways, so it may end a little thinner (seen: 1.3 mm on this coarse template)
    from cranio_export.anatomy.skin import SkinModel

    skin = SkinModel(template)
    d = np.stack([np.linalg.norm(population.face_vertices[:, skin.soft[k]] - population.skull_vertices[:, r[2]], axis=1)
                  for k, r in enumerate(skin.rows)], 1)
    err = d - population.thickness_drawn
    assert np.median(np.abs(err)) < 0.2, np.median(np.abs(err))
    assert err.min() > -2.0, err.min()
    assert np.mean(np.abs(err) < 1.0) > 0.8


def test_faces_follow_their_skull(template, population):
    # a wider skull gives a wider face: face bizygomatic width correlates with skull ZYB
    from cranio_export.anatomy.skin import SkinModel

    skin = SkinModel(template)
    ix = [k for k, n in enumerate(skin.table_names) if n.startswith("zy-zy'")]
    w_face = np.linalg.norm(population.face_vertices[:, skin.soft[ix[0]]]
                            - population.face_vertices[:, skin.soft[ix[1]]], axis=1)
    names = list(population.measurement_names)
    zyb = population.measurements_achieved[:, names.index("ZYB")]
    assert np.corrcoef(w_face, zyb)[0, 1] > 0.5


def test_closest_point_matches_brute_force(template):
    rng = np.random.default_rng(0)
    v, f = template.vertices.astype(np.float64), template.faces.astype(np.int64)
    p = v[rng.choice(len(v), 50)] + rng.normal(0, 6, (50, 3))
    q = SurfaceQuery(v, f, k=8)
    _, d, _, _, _ = q.closest(p)
    qb = closest_point_on_triangles(p[:, None], v[f[:, 0]][None], v[f[:, 1]][None], v[f[:, 2]][None])
    brute = np.linalg.norm(qb - p[:, None], axis=-1).min(1)
    # candidates come from the k nearest vertices: never closer than the truth, and exact unless
    # the closest triangle touches none of them (long triangles of this coarse test mesh)
    assert (d >= brute - 1e-6).all()
    assert np.mean(np.abs(d - brute) < 1e-6) >= 0.9
    assert np.abs(d - brute).max() < 1.0


def test_pca_orthonormal_and_round_trip(template):
    rng = np.random.default_rng(1)
    V = len(template.vertices)
    # a synthetic low-rank set around the template: 60 skulls in a 6-dim subspace
    basis = rng.normal(size=(6, V * 3))
    coef = rng.normal(size=(60, 6)) * np.array([9, 5, 3, 2, 1, 0.5])
    X = template.vertices.reshape(1, -1) + coef @ basis / np.sqrt(V)
    X = X.reshape(60, V, 3)
    pca = fit_skull_pca(X, n_components=10)
    C = pca.components.reshape(10, -1).astype(np.float64)
    np.testing.assert_allclose(C @ C.T, np.eye(10), atol=1e-4)
    a = pca.project(X)
    np.testing.assert_allclose(a[:, :6].std(0, ddof=1), 1.0, rtol=1e-3)
    rec = pca.reconstruct(a[:, :6])
    assert np.abs(rec - X).max() < 1e-3
    rows = reconstruction_table(pca, X, ks=(2, 6))
    assert rows[1][2] < 1e-3 < rows[0][2]
    assert abs(rows[1][1] - 1.0) < 1e-4
