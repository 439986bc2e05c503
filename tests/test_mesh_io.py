"""Mesh writers read back by an independent reader (trimesh), per-part export, and the scan readers."""
import json
import struct

import numpy as np
import pytest
import trimesh

from cranio.errors import ScanError
from cranio.mesh import Mesh, read_mesh

import bundle_fixtures as bf


@pytest.fixture(scope="module")
def skull():
    v, f, p = bf.skull_template()
    v = v + np.random.default_rng(0).normal(0, 0.01, v.shape).astype(np.float32)  # non-round coordinates
    return Mesh(v, f, p, bf.PART_NAMES)


def _same_mesh(tm: trimesh.Trimesh, ref: Mesh, atol=0.0):
    """Same triangles (as vertex coordinate triples), irrespective of vertex order or merging."""
    got = np.asarray(tm.vertices)[np.asarray(tm.faces)]
    want = ref.vertices.astype(np.float64)[ref.faces.astype(np.int64)]
    assert got.shape == want.shape
    key = lambda t: np.lexsort(t.reshape(len(t), -1).T[::-1])
    assert np.allclose(got[key(got)], want[key(want)], atol=atol, rtol=0)


@pytest.mark.parametrize("fmt", ["obj", "ply", "stl"])
def test_roundtrip_via_trimesh(skull, tmp_path, fmt):
    path = skull.save(tmp_path / f"s.{fmt}")
    tm = trimesh.load(path, force="mesh", process=False)
    if fmt == "stl":
        tm.merge_vertices()
    _same_mesh(tm, skull, atol=0.0 if fmt != "obj" else 1e-6)
    if fmt != "stl":
        assert len(tm.vertices) == len(skull.vertices)
        assert np.array_equal(np.asarray(tm.faces), skull.faces.astype(np.int64))


def test_ply_is_binary_with_part_labels(skull, tmp_path):
    path = skull.save(tmp_path / "s.ply")
    data = path.read_bytes()
    assert b"format binary_little_endian 1.0" in data[:200] and b"property uchar part" in data[:400]
    tm = trimesh.load(path, process=False)
    parts = tm.metadata["_ply_raw"]["vertex"]["data"]["part"]
    assert np.array_equal(np.asarray(parts).reshape(-1), skull.parts)


def test_stl_is_binary_with_unit_normals(skull, tmp_path):
    data = (skull.save(tmp_path / "s.stl")).read_bytes()
    n = struct.unpack_from("<I", data, 80)[0]
    assert n == len(skull.faces) and len(data) == 84 + 50 * n
    tm = trimesh.load(tmp_path / "s.stl", process=False)
    assert np.allclose(np.linalg.norm(tm.face_normals, axis=1), 1, atol=1e-5)


def test_glb_parts_and_metre_scale(skull, tmp_path):
    path = skull.save(tmp_path / "s.glb")
    scene = trimesh.load(path)
    assert isinstance(scene, trimesh.Scene)
    geoms = {name: g for name, g in scene.geometry.items()}
    assert set(geoms) == set(bf.PART_NAMES)
    for i, name in enumerate(bf.PART_NAMES):
        _same_mesh(geoms[name], skull.part(name))  # buffer data stays in mm, exact
    dumped = scene.to_geometry()  # node transform applied: metres
    assert np.allclose(np.sort(dumped.vertices[:, 1]), np.sort(skull.vertices[:, 1].astype(np.float64)) / 1000,
                       atol=1e-9)
    # glTF JSON chunk is valid and declares the mandatory accessor min/max
    js_len = struct.unpack_from("<I", path.read_bytes(), 12)[0]
    gltf = json.loads(path.read_bytes()[20:20 + js_len])
    assert gltf["asset"]["version"] == "2.0"
    positions = [gltf["accessors"][m["primitives"][0]["attributes"]["POSITION"]] for m in gltf["meshes"]]
    assert all("min" in a and "max" in a for a in positions)


def test_split_parts_partition_the_mesh(skull, tmp_path):
    parts = skull.split_parts()
    assert list(parts) == bf.PART_NAMES
    assert sum(len(m.faces) for m in parts.values()) == len(skull.faces)
    assert sum(len(m.vertices) for m in parts.values()) == len(skull.vertices)
    for i, (name, m) in enumerate(parts.items()):
        assert np.all(m.parts == i)
    written = skull.save_parts(tmp_path / "s.skull", "ply")
    assert set(written) == set(bf.PART_NAMES)
    for name, p in written.items():
        assert p.name == f"s.skull.{name}.ply"
        _same_mesh(trimesh.load(p, process=False), parts[name])
    with pytest.raises(ValueError):
        skull.part("ribcage")


def test_unknown_format_and_bad_meshes(skull, tmp_path):
    with pytest.raises(ValueError, match="unknown mesh format"):
        skull.save(tmp_path / "s.fbx")
    with pytest.raises(ValueError, match="out of range"):
        Mesh(np.zeros((3, 3)), np.array([[0, 1, 5]]))


@pytest.mark.parametrize("fmt", ["obj", "ply", "stl"])
def test_scan_reader_on_trimesh_written_files(tmp_path, fmt):
    tm = trimesh.creation.icosphere(subdivisions=2, radius=80.0)
    path = tmp_path / f"scan.{fmt}"
    tm.export(path)
    m = read_mesh(path)
    _same_mesh(trimesh.Trimesh(m.vertices, m.faces, process=False), Mesh(tm.vertices, tm.faces), atol=1e-4)
    if fmt == "ply":  # ascii PLY too
        tm.export(tmp_path / "a.ply", encoding="ascii")
        m2 = read_mesh(tmp_path / "a.ply")
        assert np.allclose(m2.vertices, m.vertices, atol=1e-4) and np.array_equal(m2.faces, m.faces)
    if fmt == "stl":
        (tmp_path / "a.stl").write_bytes(trimesh.exchange.stl.export_stl_ascii(tm).encode())
        m2 = read_mesh(tmp_path / "a.stl")
        assert len(m2.faces) == len(tm.faces) and len(m2.vertices) == len(tm.vertices)


def test_scan_reader_quads_and_errors(tmp_path):
    (tmp_path / "q.obj").write_text("v 0 0 0\nv 1 0 0\nv 1 1 0\nv 0 1 0\nf 1/1 2/2 3/3 4/4\n")
    m = read_mesh(tmp_path / "q.obj")
    assert m.faces.tolist() == [[0, 1, 2], [0, 2, 3]]
    with pytest.raises(ScanError, match="file not found"):
        read_mesh(tmp_path / "none.ply")
    (tmp_path / "e.stl").write_bytes(b"")
    with pytest.raises(ScanError, match="empty"):
        read_mesh(tmp_path / "e.stl")
    (tmp_path / "junk.ply").write_bytes(b"hello world")
    with pytest.raises(ScanError, match="junk.ply"):
        read_mesh(tmp_path / "junk.ply")
    (tmp_path / "nan.obj").write_text("v 0 0 nan\nv 1 0 0\nv 0 1 0\nf 1 2 3\n")
    with pytest.raises(ScanError, match="NaN"):
        read_mesh(tmp_path / "nan.obj")
    (tmp_path / "idx.obj").write_text("v 0 0 0\nv 1 0 0\nv 0 1 0\nf 1 2 9\n")
    with pytest.raises(ScanError, match="out of range"):
        read_mesh(tmp_path / "idx.obj")
    (tmp_path / "x.off").write_text("OFF\n")
    with pytest.raises(ScanError, match="unsupported"):
        read_mesh(tmp_path / "x.off")


def test_scan_reader_number_rule(tmp_path):
    """One number rule with the C++ reader (std::from_chars): Python's float()/int() less underscores
    ("1_0" is 10 to Python, an error to from_chars); underscores elsewhere (names, comments) are fine."""
    (tmp_path / "ok.obj").write_text("o left_eye\nv +1e1 0 0\nv 1 0 -1e-999\nv 0 1 0 # a_note\nf 1 2 +3\n")
    m = read_mesh(tmp_path / "ok.obj")
    assert m.vertices.tolist() == [[10, 0, 0], [1, 0, 0], [0, 1, 0]] and m.faces.tolist() == [[0, 1, 2]]
    cases = {"u.obj": "v 0 0 0\nv 1_0 0 0\nv 0 1 0\n", "f.obj": "v 0 0 0\nv 1 0 0\nv 0 1 0\nf 1 2 3_0\n",
             "u.stl": "solid s\nfacet normal 0 0 1\nouter loop\nvertex 0 0 0\nvertex 1_0 0 0\nvertex 0 1 0\n"
                      "endloop\nendfacet\nendsolid s\n",
             "u.ply": "ply\nformat ascii 1.0\nelement vertex 3\nproperty float x\nproperty float y\n"
                      "property float z\nend_header\n0 0 0\n1_0 0 0\n0 1 0\n",
             "h.ply": "ply\nformat ascii 1.0\nelement vertex 1_0\nproperty float x\nend_header\n"}
    for name, text in cases.items():
        (tmp_path / name).write_text(text)
        with pytest.raises(ScanError, match=rf"{name}: malformed (OBJ|PLY|STL) file \((could not convert string to float"
                                            rf"|invalid literal for int\(\) with base 10): b?'[13]_0'\)"):
            read_mesh(tmp_path / name)


def test_scan_reader_refuses_malformed_ply_headers_quickly(tmp_path):
    head = b"ply\nformat ascii 1.0\n"
    xyz = b"element vertex 3\nproperty float x\nproperty float y\nproperty float z\n"
    body = b"end_header\n0 0 0\n1 0 0\n0 1 0\n"
    # an element without properties takes no bytes, however large its count (this used to spin forever)
    (tmp_path / "empty_element.ply").write_bytes(head + b"element junk 999999999999\n" + xyz + body)
    m = read_mesh(tmp_path / "empty_element.ply")
    assert m.vertices.shape == (3, 3) and len(m.faces) == 0
    for name, header, match in [
        ("type.ply", b"element vertex 3\nproperty float128 x\n", "unsupported PLY property 'float128 x'"),
        ("noxyz.ply", b"element vertex 3\nproperty float x\nproperty float y\n", "lacks an x, y or z"),
        ("nolist.ply", xyz + b"element face 1\nproperty int a\n", "no list property"),
    ]:
        (tmp_path / name).write_bytes(head + header + body)
        with pytest.raises(ScanError, match=match):
            read_mesh(tmp_path / name)


def test_obj_block_formatting_and_normals_match_the_per_line_writer(skull):
    """to_obj formats whole blocks at once and caches the topology's face block; _vertex_normals sums
    with bincount: the bytes and the float64 sums must stay those of the per-line writer with np.add.at
    (which the C++ writer's parity tests were written against), also for a second mesh on the same
    topology (cache hit) and one whose vertex 0 is in no triangle."""
    from cranio.mesh import _vertex_normals, to_obj

    def normals_ref(v, f):
        tri = v[f.astype(np.int64)].astype(np.float64)
        fn = np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0])
        vn = np.zeros((len(v), 3))
        for k in range(3):
            np.add.at(vn, f[:, k].astype(np.int64), fn)
        ln = np.linalg.norm(vn, axis=1, keepdims=True)
        return np.where(ln > 0, vn / np.where(ln > 0, ln, 1), [0.0, 0.0, 1.0]).astype(np.float32)

    def obj_ref(m):
        lines = ["# cranio skull mesh, millimetres, head frame (+x subject's left, +y up, +z anterior)"]
        lines.append("\n".join("v %.9g %.9g %.9g" % tuple(v) for v in m.vertices.tolist()))
        lines.append("\n".join("vn %.9g %.9g %.9g" % tuple(n) for n in normals_ref(m.vertices, m.faces).tolist()))
        f1 = m.faces.astype(np.int64) + 1
        labels = m.face_parts()
        for i, name in enumerate(m.part_names):
            sel = np.nonzero(labels == i)[0]
            if len(sel):
                lines.append(f"o {name}")
                lines.append("\n".join("f %d//%d %d//%d %d//%d" % (a, a, b, b, c, c) for a, b, c in f1[sel].tolist()))
        return ("\n".join(x for x in lines if x) + "\n").encode("ascii")

    rng = np.random.default_rng(3)
    moved = Mesh(skull.vertices * np.float32(1.01) + rng.normal(0, 1, skull.vertices.shape).astype(np.float32),
                 skull.faces, skull.parts, skull.part_names)
    for m in (skull, moved):
        assert np.array_equal(_vertex_normals(m.vertices, m.faces), normals_ref(m.vertices, m.faces))
        assert to_obj(m) == obj_ref(m)
    lone = Mesh(rng.normal(0, 50, (6, 3)), np.array([[1, 2, 3], [3, 2, 4], [5, 4, 2]]), np.zeros(6), ["cranium"])
    assert to_obj(lone) == obj_ref(lone) and b"vn 0 0 1\n" in to_obj(lone)


def test_writer_topology_cache_keys_on_faces_labels_and_size(skull):
    """The OBJ/GLB writers cache what depends on the topology alone (_TOPOLOGIES): a mesh that differs
    only in its part labels, or in its vertex count, must get its own entry and the bytes a cold cache
    gives; a mesh on the same topology (other vertices) reuses it and still writes its own vertices."""
    from cranio import mesh as cm

    parts = skull.parts.copy()
    parts[skull.faces[:5, 0]] = 1 - parts[skull.faces[:5, 0]]  # five triangles change part
    relabeled = Mesh(skull.vertices, skull.faces, parts, skull.part_names)
    bigger = Mesh(np.concatenate([skull.vertices, skull.vertices[:1] + 1]), skull.faces,
                  np.concatenate([skull.parts, skull.parts[:1]]), skull.part_names)
    moved = Mesh(skull.vertices + np.float32(2.5), skull.faces, skull.parts, skull.part_names)
    cold = {}
    for name, m in (("skull", skull), ("relabeled", relabeled), ("bigger", bigger), ("moved", moved)):
        cm._TOPOLOGIES.clear()
        cold[name] = (cm.to_obj(m), cm.to_glb(m))
    cm._TOPOLOGIES.clear()
    for name, m in (("skull", skull), ("relabeled", relabeled), ("bigger", bigger), ("moved", moved)):
        assert (cm.to_obj(m), cm.to_glb(m)) == cold[name], name
    assert len(cm._TOPOLOGIES) == 3
    assert cold["relabeled"][0] != cold["skull"][0] and cold["moved"][1] != cold["skull"][1]


def test_obj_number_formatter_is_percent_9g():
    """_fmt_rows (the OBJ writer's vectorised '%.9g' for float32 rows) against Python's %-format, byte
    for byte: random bit patterns (every exponent, subnormals, inf, nan), the fast path's range
    densely, unit normals, exact decimal ties (powers of two like 2^-13 = 0.0001220703125, which
    %.9g rounds half to even), values next to powers of ten (where the rounding carries into a new
    digit), zeros and signs, and one-column / empty blocks. A mismatch names the first differing line."""
    from cranio.mesh import _fmt_rows

    def ref(a, prefix):
        line = prefix.decode() + " ".join(["%.9g"] * a.shape[1]) + "\n"
        return (line * len(a) % tuple(a.ravel().tolist())).encode()

    def check(a, prefix=b"v "):
        a = np.asarray(a, np.float32)
        got, want = _fmt_rows(a, prefix), ref(a, prefix)
        if got != want:
            bad = next((g, w) for g, w in zip(got.split(b"\n") + [b""], want.split(b"\n")) if g != w)
            pytest.fail(f"first differing line: {bad[0]!r} (Python: {bad[1]!r})")

    rng = np.random.default_rng(11)
    check(rng.integers(0, 2 ** 32, size=(200_000, 3), dtype=np.uint64).astype(np.uint32).view(np.float32))
    bits = ((rng.integers(0, 2, (200_000, 3)).astype(np.uint32) << 31)
            | (rng.integers(127 - 15, 127 + 28, (200_000, 3)).astype(np.uint32) << 23)
            | rng.integers(0, 2 ** 23, (200_000, 3)).astype(np.uint32))
    check(bits.view(np.float32))  # |x| in [2^-15, 2^28]: the fast path and both its edges
    n = rng.standard_normal((50_000, 3))
    check(n / np.linalg.norm(n, axis=1, keepdims=True), b"vn ")
    p2 = [s * 2.0 ** i for i in range(-40, 40) for s in (1, -1)]
    assert b"0.000122070312\n" in _fmt_rows(np.float32([[2.0 ** -13]]), b"")  # tie, to even
    check(np.reshape(p2, (-1, 2)))
    dec = np.float32([10.0 ** i * f for i in range(-6, 10) for f in (1, 0.99999999, 1.00000001, 0.5, 9.9999999)])
    dec = np.concatenate([dec, np.nextafter(dec, np.float32(np.inf)), np.nextafter(dec, np.float32(0)), -dec])
    check(dec[: len(dec) // 4 * 4].reshape(-1, 4))
    check(np.arange(-3000, 3000, dtype=np.float32).reshape(-1, 3))
    check(np.float32([0.0, -0.0, np.inf, -np.inf, np.nan, 1e-45, 3e38, 1e-4, 99999999.0, 1e8, 123.0]).reshape(-1, 1))
    check(np.zeros((0, 3), np.float32))


def test_stl_face_normals_match_np_cross(skull):
    """_normals (the STL writer's) computes np.cross's float32 products per coordinate: the same bits as
    np.cross on the gathered triangles, also for a zero-area triangle (normal 0) and float64 input."""
    from cranio.mesh import _normals

    def ref(v, f):
        tri = v[f.astype(np.int64)]
        n = np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0])
        ln = np.linalg.norm(n, axis=1, keepdims=True)
        return np.where(ln > 0, n / np.where(ln > 0, ln, 1), 0).astype(np.float32)

    rng = np.random.default_rng(5)
    v64 = rng.normal(0, 40, (300, 3))
    f = rng.integers(0, 300, (1000, 3))
    f[0] = [7, 7, 9]  # degenerate
    for v, faces in ((skull.vertices, skull.faces), (v64, f), (v64.astype(np.float32), f)):
        assert _normals(v, faces).tobytes() == ref(v, faces).tobytes()
    assert not _normals(v64, f)[0].any()


def test_stl_weld_is_numpy_unique():
    """The STL weld (a stable lexsort) gives numpy.unique(axis=0)'s vertices and inverse on a soup where most
    corners repeat, and keeps NaN corners apart (as numpy.unique and tools/mesh_read.cc do)."""
    from cranio.mesh import _weld
    rng = np.random.default_rng(7)
    pts = np.round(rng.normal(0, 20, (3000, 3)), 0)  # few distinct values per column: ties in x and in (x, y)
    corners = pts[rng.integers(0, len(pts), 30000)]
    v, f = _weld(corners)
    uv, inv = np.unique(corners, axis=0, return_inverse=True)
    assert np.array_equal(v, uv) and np.array_equal(f.ravel(), inv.ravel())
    nan = np.array([[np.nan, 0, 0], [1, 2, 3], [np.nan, 0, 0], [1, 2, 3], [0, 0, 1], [0, 0, 1]], float)
    v, f = _weld(nan)
    assert len(v) == 4 and f.ravel().tolist() == [2, 1, 3, 1, 0, 0] and np.isnan(v[2:, 0]).all()
