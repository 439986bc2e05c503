"""The fast paths of the mesh writers give the bytes of their slow references (issue #13: `cranio predict
DIR` per photo): the cached per-topology pieces must give the files the uncached writer gives."""
from __future__ import annotations

import numpy as np
import pytest


# -- mesh writers -----------------------------------------------------------------------------------

@pytest.fixture(scope="module")
def predicted():
    """A real output: the default bundle's skull (with per-vertex SD) for a fixture photo."""
    from pathlib import Path

    import cranio
    photo = Path(__file__).resolve().parent / "fixtures" / "photos" / "astronaut.png"
    faces = cranio.Predictor.from_bundle(None, num_threads=1).predict(photo)
    assert faces and faces[0].skull is not None and faces[0].skull.sd_mm is not None
    return faces[0].skull


def _ply_plain(mesh):
    """to_ply as it was written before the face block was cached: structured arrays, then concatenation."""
    from cranio.mesh import vertex_normals
    has_parts, has_sd = mesh.parts is not None, mesh.sd_mm is not None
    head = ["ply", "format binary_little_endian 1.0", "comment cranio skull mesh, millimetres, head frame"]
    if has_parts:
        head.append("comment part labels: " + " ".join(f"{i}={n}" for i, n in enumerate(mesh.part_names)))
    head += [f"element vertex {len(mesh.vertices)}"] + [f"property float {c}" for c in ("x", "y", "z", "nx", "ny", "nz")]
    head += ["property uchar part"] if has_parts else []
    head += ["property float sd_mm"] if has_sd else []
    head += [f"element face {len(mesh.faces)}", "property list uchar uint vertex_indices", "end_header"]
    vdt = [(c, "<f4") for c in ("x", "y", "z", "nx", "ny", "nz")] + ([("part", "u1")] if has_parts else [])
    vdt += [("sd_mm", "<f4")] if has_sd else []
    v = np.empty(len(mesh.vertices), dtype=vdt)
    v["x"], v["y"], v["z"] = mesh.vertices.T
    v["nx"], v["ny"], v["nz"] = vertex_normals(mesh.vertices, mesh.faces).astype(np.float32).T
    if has_parts:
        v["part"] = mesh.parts
    if has_sd:
        v["sd_mm"] = mesh.sd_mm
    f = np.empty(len(mesh.faces), dtype=[("n", "u1"), ("i", "<u4", (3,))])
    f["n"], f["i"] = 3, mesh.faces
    return ("\n".join(head) + "\n").encode("ascii") + v.tobytes() + f.tobytes()


def _variants(skull):
    from cranio.mesh import Mesh
    m = skull
    nan = m.vertices.copy()
    nan[5] = np.nan  # json.dumps writes NaN in the GLB's min/max: the plain writer's text
    yield "predicted", m
    yield "no sd", Mesh(m.vertices, m.faces, m.parts, m.part_names)
    yield "moved", Mesh(m.vertices * np.float32(1.5) - 3, m.faces, m.parts, m.part_names, m.sd_mm)
    yield "nan vertex", Mesh(nan, m.faces, m.parts, m.part_names, m.sd_mm)
    yield "no parts", Mesh(m.vertices, m.faces)
    yield "marker as a part name", Mesh(m.vertices, m.faces, m.parts, ["@M@", "b", "c", "d"], m.sd_mm)
    for name, part in m.split_parts().items():
        yield name, part


def test_glb_and_ply_match_the_plain_writers(predicted):
    from cranio import mesh as cm
    for name, m in _variants(predicted):
        for cold in (True, False):  # the topology's cache built by this call, then reused
            if cold:
                cm._TOPOLOGIES.clear()
            assert cm.to_glb(m) == cm._glb_reference(m), (name, cold)
            assert cm.to_ply(m) == _ply_plain(m), (name, cold)


def test_topology_cache_sees_arrays_changed_in_place(predicted):
    """The cache compares a mesh's faces and parts with its own copies: arrays changed in place after
    a write (same objects) must not get the old topology's pieces."""
    from cranio import mesh as cm
    m = cm.Mesh(predicted.vertices.copy(), predicted.faces.copy(), predicted.parts.copy(), predicted.part_names)
    cm.to_glb(m), cm.to_ply(m)
    m.faces[:100] = m.faces[:100, ::-1]  # flipped triangles
    m.parts[m.faces[:50, 0]] = 3
    want = (cm._glb_reference(m), _ply_plain(m))
    assert (cm.to_glb(m), cm.to_ply(m)) == want
    cm._TOPOLOGIES.clear()
    assert (cm.to_glb(m), cm.to_ply(m)) == want


def test_vertex_normals_zero_and_nan_rows_are_plus_z():
    from cranio.mesh import vertex_normals
    v = np.array([[0, 0, 0], [1, 0, 0], [0, 1, 0], [np.nan, 0, 0], [5, 5, 5], [2, 2, 2]], np.float32)
    f = np.array([[0, 1, 2], [3, 1, 2], [4, 4, 4]])
    n = vertex_normals(v, f)
    assert np.array_equal(n[[3, 4, 5]], [[0, 0, 1]] * 3)  # NaN face, a degenerate one, no face
    assert np.allclose(n[0], [0, 0, 1]) and np.isnan(n[1:3]).sum() == 0
