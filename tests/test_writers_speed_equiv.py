"""The fast paths of the output writers give the bytes of their slow references (issue #13: `cranio predict
DIR` per photo). result_json's vectorised float text must be float.__repr__ exactly (the shortest text
that reads back, ties to the even digit), so results keep json.dumps' text; the mesh writers' cached
per-topology pieces must give the files the uncached writer gives."""
from __future__ import annotations

import json
import math

import numpy as np
import pytest

from cranio import result_json as rj


def _edge_values():
    v = [5e-324, 2.2250738585072014e-308, 1.7976931348623157e308, 1e-4, 9.999999999999999e-05, 1e16,
         9999999999999998.0, 1e16 - 2, 0.5, 2.0, 1024.0, 3.0, 1e-3, 0.1, 0.2, 0.3, 1 / 3, 2 / 3, 123456789.123, 1e15,
         1e15 + 0.125, 4503599627370497.0, 9007199254740993.0, 1.00000001, 0.99999999, 104.25, 300.0,
         633.6079711914062, 152.46859741210938, 1.0433883666992188]  # the last three: 17-digit ties
    v += [math.nextafter(x, math.inf) for x in v] + [math.nextafter(x, -math.inf) for x in v]
    for e in range(-6, 18):  # around powers of ten, where log10 and the [1e16, 1e17) scaling are off by one
        v += [10.0 ** e * (1 + i * 1e-17) for i in range(-20, 21)] + [10.0 ** e * (1 + i * 1e-9) for i in range(-5, 6)]
    v += [0.0] + [-x for x in v]
    return v


def _random_values(n=150_000):
    rng = np.random.default_rng(13)
    yield "float32, landmark-like", (rng.standard_normal(n) * 300).astype(np.float32)
    yield "float32, 1e-5..1e17", (rng.standard_normal(n) * 10.0 ** rng.integers(-5, 17, n)).astype(np.float32)
    yield "float64, 1e-5..1e17", rng.standard_normal(n) * 10.0 ** rng.integers(-5, 17, n)
    yield "float32 bit patterns", rng.integers(0, 2 ** 32, n, dtype=np.uint64).astype(np.uint32).view(np.float32)
    yield "float64 bit patterns", rng.integers(0, 2 ** 64, n, dtype=np.uint64).view(np.float64)
    yield "powers of two and neighbours", np.ldexp(1.0, rng.integers(-30, 60, n // 10)) * (1 + rng.integers(-8, 8, n // 10) * 2.0 ** -52)
    yield "short decimals", np.array([round(x, int(k)) for x, k in zip(rng.standard_normal(n // 10) * 1000, rng.integers(0, 12, n // 10))])
    yield "integers", rng.integers(-10 ** 6, 10 ** 6, n // 10).astype(np.float64)


@pytest.mark.parametrize("name,values", [("edge cases", np.array(_edge_values())), *_random_values()],
                         ids=lambda x: x if isinstance(x, str) else "")
def test_float_text_is_float_repr(name, values):
    vals = [float(x) for x in values if math.isfinite(x)]
    got = rj._float_text(vals, len(vals), "|", "").split("|")
    want = list(map(float.__repr__, vals))
    bad = [(v, g, w) for v, g, w in zip(vals, got, want) if g != w]
    assert len(got) == len(want) and not bad, f"{name}: {len(bad)} differ, e.g. {bad[:3]}"


def test_float_text_rows_separators_and_non_finite():
    rows = (np.random.default_rng(1).standard_normal((478, 3)) * 200).astype(np.float32).tolist()
    rows[7][1] = 1e-7  # Python formats this one (exponent)
    rows[9][0] = -0.0
    doc = {"landmarks": rows, "v": [x for r in rows for x in r][:600], "small": rows[:20], "ragged": rows[:300] + [[1.0]]}
    for indent in (1, 2, 0):
        assert rj.dumps(doc, indent) == json.dumps(doc, indent=indent)
    for bad in (float("nan"), float("inf"), -float("inf")):
        with pytest.raises(ValueError, match="Out of range float"):
            rj.dumps({"landmarks": rows[:300] + [[bad, 0.5, 1.5]]}, 1)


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


def test_vertex_normals_add_at_and_bincount_sums_agree(predicted, monkeypatch):
    """numpy >= 1.25 sums the corners with np.add.at, older numpy with bincount: the same order, the same bits."""
    from cranio import mesh as cm
    rng = np.random.default_rng(5)
    v = rng.normal(0, 10, (500, 3)).astype(np.float32)
    f = rng.integers(0, 520, (1200, 3)) % 500  # repeated and missing vertices
    for verts, faces in ((predicted.vertices, predicted.faces), (v, f)):
        got = {}
        for fast in (True, False):
            monkeypatch.setattr(cm, "_FAST_UFUNC_AT", fast)
            got[fast] = cm.vertex_normals(verts, faces)
        assert np.array_equal(got[True], got[False])
