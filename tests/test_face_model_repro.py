"""The anatomy build reproduces the committed bundle's face model.

The population's faces come from the skin clearing (anatomy.skin.SkinModel.clear_smoothly), which pushes
the three corners of the skin triangle closest to each watched bone vertex. Which of two triangles sharing
an edge wins a tie there is decided by the last bits of the closest-point arithmetic, so a change of that
arithmetic by ~1e-15 mm moved the faces by up to 1.1 mm and the face model's mean by 1.14 mm (71d28f3
replaced anatomy.surface's closest points, formed from their barycentrics, by the scan fit's
a + ab*v + ac*w). These tests pin the export side's arithmetic and check real subjects against the bundle.
"""
from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from cranio_export.anatomy.surface import SurfaceQuery

REPO = Path(__file__).resolve().parents[1]
ANATOMY = REPO / "build" / "anatomy"
FACE_MODEL_CKPT = REPO / "export" / "checkpoints" / "face_fit_face_model.safetensors"


def _bumpy_grid(n=14, seed=0):
    """A wavy open grid mesh (many queries land on shared edges and vertices)."""
    rng = np.random.default_rng(seed)
    x, y = np.meshgrid(np.arange(n, dtype=np.float64), np.arange(n, dtype=np.float64))
    z = np.sin(x * 0.7) * np.cos(y * 0.5) + 0.05 * rng.standard_normal(x.shape)
    v = np.stack([x.ravel() * 3.1, y.ravel() * 2.9, z.ravel() * 4.0], 1)
    i = np.arange(n * n).reshape(n, n)
    a, b, c, d = i[:-1, :-1].ravel(), i[:-1, 1:].ravel(), i[1:, :-1].ravel(), i[1:, 1:].ravel()
    f = np.concatenate([np.stack([a, b, d], 1), np.stack([a, d, c], 1)])
    return v, f


def test_surface_query_points_are_their_barycentric_combination():
    """The closest points are b0*a + b1*b + b2*c of their barycentrics and the distance is np.linalg.norm,
    bit for bit: the arithmetic the population (and so the committed face model) was built with. The scan
    fit's direct formulas give the same points to ~1e-15 mm only, which flips ties (see module doc)."""
    v, f = _bumpy_grid()
    rng = np.random.default_rng(1)
    p = rng.uniform([0, 0, -8], [40, 37, 8], (3000, 3))
    q, dist, tri, bary, signed = SurfaceQuery(v, f, k=6).closest(p)
    a, b, c = v[f[tri, 0]], v[f[tri, 1]], v[f[tri, 2]]
    assert np.array_equal(q, bary[:, :1] * a + bary[:, 1:2] * b + bary[:, 2:] * c)
    assert np.array_equal(dist, np.linalg.norm(q - p, axis=1))
    assert np.array_equal(np.abs(signed), dist)
    # the search itself: the nearest candidate (brute force over all triangles, to rounding)
    from cranio.scan_fit import closest_point_on_triangles

    qa = closest_point_on_triangles(p[:, None], v[f[:, 0]][None], v[f[:, 1]][None], v[f[:, 2]][None])
    brute = np.linalg.norm(qa - p[:, None], axis=-1).min(1)
    assert np.mean(np.abs(dist - brute) < 1e-9) > 0.97


def test_surface_query_tie_goes_to_the_earlier_candidate():
    """A query over the shared edge of two mirror-image triangles is equally close to both: the earlier
    candidate (lower triangle id, the order vertex_triangles lists them) wins."""
    v = np.array([[0.0, 0, 0], [2, 0, 0], [1, 1, 0], [1, -1, 0]])
    f = np.array([[0, 1, 2], [1, 0, 3]])
    p = np.array([[0.9, 0.0, 0.5], [0.5, 0.0, -0.25]])     # vertex 0 nearest: triangle 0 listed first
    _, dist, tri, bary, _ = SurfaceQuery(v, f, k=3).closest(p)
    np.testing.assert_array_equal(tri, [0, 0])
    np.testing.assert_allclose(dist, [0.5, 0.25])
    np.testing.assert_allclose(bary[:, 2], 0.0)


def _chunk_stream(fat: np.ndarray, seed: int, chunk: int) -> np.random.Generator:
    """The population chunk's random stream (seed, chunk) as skin.place received it: advanced past the
    sampler's standard normals, found where the stored fat factors (skin.draw_thickness's first draws) start."""
    x = np.random.default_rng([seed, chunk]).standard_normal(100_000).astype(np.float32)
    start = [j for j in np.flatnonzero(x == fat[0]) if np.array_equal(x[j:j + len(fat)], fat)]
    assert len(start) == 1, start
    rng = np.random.default_rng([seed, chunk])
    rng.standard_normal(start[0])
    return rng


def _replaced_test_faces(n: int = 3) -> tuple[np.ndarray, np.ndarray]:
    """(faces [n,468,3] float32, indices) of the first n test-split subjects (3, 10, 13: chunk 0) placed again
    on their stored skulls (the skull population is reproducible bit for bit) with the build's own draws."""
    from cranio_export.anatomy.skin import SkinModel
    from cranio_export.anatomy.template import load_template

    with np.load(ANATOMY / "population.npz") as z:
        split, fat_all, thick_all = z["split"], z["fat_factor"], z["thickness_drawn"]
        seed = int(z["seed"])
        chunk = 250                                  # population.generate_population's default
        sub = np.flatnonzero(split == 2)[:n]
        assert (sub < chunk).all()
        skulls = z["skull_vertices"][:chunk][sub].astype(np.float64)
    skin = SkinModel(load_template(ANATOMY / "template.npz"))
    rng = _chunk_stream(fat_all[:chunk], seed, 0)
    fat, thick = skin.draw_thickness(rng, chunk)
    own = rng.standard_normal((chunk, 7))
    assert np.array_equal(fat.astype(np.float32), fat_all[:chunk])
    assert np.array_equal(thick.astype(np.float32), thick_all[:chunk])
    return np.stack([skin.place_one(s, thick[i], own[i]) for s, i in zip(skulls, sub)]).astype(np.float32), sub


@pytest.mark.slow
@pytest.mark.skipif(not (ANATOMY / "population.npz").is_file() or not (ANATOMY / "template.npz").is_file(),
                    reason="needs the anatomy build (build/anatomy/population.npz, template.npz)")
def test_skin_placement_reproduces_the_bundles_face_model(tmp_path):
    """Three test-split subjects' faces placed again and projected on the committed face model give the
    shape coefficients the face fit was trained with (its checkpoint's test_identities) to float32
    rounding; with 71d28f3's arithmetic every one of the 300 test subjects was off by 0.009-0.75 SD.

    In a child process with 2 OpenBLAS threads, the bundle build's (its 2-core machine's default): the
    placement's small matrix products round differently with 1 thread, and the clearing's ties carry that
    to the faces (up to 0.9 mm on 2 of these 3 subjects), so the population is reproducible only at the
    thread count (and presumably the CPU kernels) it was built with."""
    safetensors = pytest.importorskip("safetensors.numpy")
    out = tmp_path / "faces.npy"
    code = ("import sys; import numpy as np; sys.path.insert(0, sys.argv[1]); import test_face_model_repro as t; "
            "np.save(sys.argv[2], t._replaced_test_faces()[0])")
    env = {**os.environ, "OPENBLAS_NUM_THREADS": "2", "OMP_NUM_THREADS": "2"}
    subprocess.run([sys.executable, "-c", code, str(Path(__file__).parent), str(out)], env=env, check=True,
                   timeout=600)
    faces = np.load(out)
    ck = safetensors.load_file(str(FACE_MODEL_CKPT))
    basis = ck["shape_basis"].reshape(len(ck["shape_basis"]), -1).astype(np.float64)
    coeffs = ((faces.reshape(len(faces), -1).astype(np.float64) - ck["mean"].reshape(-1)) @ basis.T
              / (basis ** 2).sum(1))
    np.testing.assert_allclose(coeffs, ck["test_identities"][:len(faces)], atol=2e-4)
