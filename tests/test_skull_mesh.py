"""The skull mesh users get: every part a closed, outward-wound 2-manifold, on the template topology of
both committed bundles, on skulls they predict from a photo (Python runtime), and in the files the
writers produce (STL that trimesh and manifold3d accept as closed solids, vertex normals in PLY / OBJ /
GLB, ``--parts`` meshes each closed on its own).

Reads only committed files (the default and mobile bundles, a sample photo); the expected Euler
characteristics and self-intersection counts are those of the template that
cranio_export.anatomy.template builds (docs/anatomy.md). The writer tests also run on a small
labelled mesh of closed shells, so they hold whatever bundle is committed. Both bundles are built on
the clean template (issue #19); one with other vertex counts per part fails at once, naming the rebuild.
"""
from __future__ import annotations

import json
import struct
from pathlib import Path

import numpy as np
import pytest

import cranio
from cranio.bench import sample_image_path
from cranio.mesh import Mesh

from cranio_export.anatomy.template import mesh_report
from cranio_export.anatomy.validate import self_intersecting_pairs

REPO = Path(__file__).resolve().parents[1]
BUNDLES = {"default": REPO / "sdk" / "cranio" / "models" / "default",
           "mobile": REPO / "sdk" / "cranio" / "models" / "mobile"}
SAMPLE = sample_image_path() or REPO / "sdk" / "cranio" / "samples" / "astronaut_640x480.jpg"

# Euler characteristic of each part of the committed template (V - E + F of a closed surface:
# 2 per shell minus 2 per handle). Cranium: one shell with the openings of a real skull (foramina,
# zygomatic arches, orbits into the nasal cavity, ...) that survive the 1.2 mm morphological closing;
# mandible: one sphere-like shell; teeth: 14 closed shells per arch.
EXPECTED = {"cranium": {"euler": -154, "components": 1}, "mandible": {"euler": 2, "components": 1},
            "upper_teeth": {"euler": 28, "components": 14}, "lower_teeth": {"euler": 28, "components": 14}}
# Intersecting pairs of triangles (sharing no vertex) within each part of the default bundle's mean
# skull, as measured (thin plates of the orbits, ethmoid and palate are thinner than the 4.7 mm
# cranium edge, so their two sides' triangles cross; neighbouring teeth touch). A predicted skull may
# have a few more: the limit is this count plus SELF_INTERSECTION_MARGIN.
SELF_INTERSECTIONS = {"cranium": 142, "mandible": 0, "upper_teeth": 25, "lower_teeth": 28}
SELF_INTERSECTION_MARGIN = 40
# Vertices per part (cranium, mandible, upper teeth, lower teeth) of the clean template: a bundle with
# other counts was built on another template, whose topology these checks do not describe.
TEMPLATE_VERTICES = [9438, 1618, 1098, 904]


def _bundle(name):
    path = BUNDLES[name]
    if not (path / "manifest.json").is_file():
        pytest.skip(f"{path}: bundle not committed in this checkout")
    b = cranio.Bundle.load(path)
    counts = np.bincount(b.arrays["skull_parts"], minlength=len(EXPECTED)).tolist()
    assert counts == TEMPLATE_VERTICES, (
        f"{path}: built on another template (part vertex counts {counts}, the clean template has "
        f"{TEMPLATE_VERTICES}); rebuild with python -m cranio_export.build_bundle --out sdk/cranio/models/default "
        "--mobile sdk/cranio/models/mobile")
    return b


def _shells():
    """A labelled mesh of closed shells standing in for a skull: a torus 'cranium' (genus 1), a sphere
    'mandible', and small spheres as teeth; parts share no vertices, as in the bundle."""
    trimesh = pytest.importorskip("trimesh")
    pieces = [(0, trimesh.creation.torus(60.0, 20.0, major_sections=48, minor_sections=24)),
              (1, trimesh.creation.icosphere(3, 30.0).apply_translation([0, -70, 20])),
              (2, trimesh.creation.icosphere(2, 4.0).apply_translation([-6, -40, 50])),
              (2, trimesh.creation.icosphere(2, 4.0).apply_translation([6, -40, 50])),
              (3, trimesh.creation.icosphere(2, 4.0).apply_translation([0, -50, 50]))]
    v, f, p, off = [], [], [], 0
    for label, tm in pieces:
        v.append(tm.vertices)
        f.append(tm.faces + off)
        p.append(np.full(len(tm.vertices), label, np.uint8))
        off += len(tm.vertices)
    return Mesh(np.concatenate(v), np.concatenate(f), np.concatenate(p), tuple(EXPECTED))


_PREDICTED: dict = {}


def _predict(name):
    """The first skull the bundle predicts from the sample photo (Python runtime), once per session."""
    b = _bundle(name)
    if name not in _PREDICTED:
        faces = cranio.Predictor.from_bundle(b).predict(str(SAMPLE))
        assert faces, "the sample photo should give a face"
        _PREDICTED[name] = faces[0].skull
    return _PREDICTED[name]


@pytest.fixture(params=sorted(BUNDLES))
def predicted(request):
    """(bundle name, its predicted skull)."""
    return request.param, _predict(request.param)


def _check_parts(mesh: Mesh, limit_margin: int):
    for name, part in mesh.split_parts().items():
        r = mesh_report(part.vertices, part.faces)
        want = EXPECTED[name]
        assert r["degenerate"] == 0, (name, r)
        assert r["boundary_edges"] == 0 and r["nonmanifold_edges"] == 0, (name, r)
        assert r["winding_consistent"] and r["volume_mm3"] > 0, (name, r)   # outward
        assert r["components"] == want["components"] and r["euler"] == want["euler"], (name, r)
        n = self_intersecting_pairs(part.vertices, part.faces.astype(np.int64))
        assert n <= SELF_INTERSECTIONS[name] + limit_margin, (name, n)
    assert set(mesh.split_parts()) == set(EXPECTED)


def test_bundle_topology_is_clean_at_the_mean_skull():
    """The shipped faces on the decoder's mean skull: degenerate-free, closed, outward, expected
    Euler characteristic per part, and no more self-intersections than recorded; no edge longer than
    3x its part's target (the template build checks the same, template.MAX_EDGE_RATIO)."""
    from cranio_export.anatomy.template import EDGE_LENGTH, MAX_EDGE_RATIO
    import onnxruntime as ort

    b = _bundle("default")
    a = b.arrays
    sess = ort.InferenceSession(b.model_bytes("skull_decoder"), providers=["CPUExecutionProvider"])
    feeds = {"skull_coeffs": np.zeros((1, b.manifest["num_skull_coeffs"]), np.float32),
             "jaw": np.zeros((1, 1), np.float32), "shape": np.zeros((1, b.manifest["num_shape"]), np.float32)}
    feeds = {i.name: feeds[i.name] for i in sess.get_inputs()}
    v = sess.run(None, feeds)[0][0]
    mesh = Mesh(v, a["skull_faces"], a["skull_parts"], b.part_names)
    _check_parts(mesh, 0)
    for name, part in mesh.split_parts().items():
        r = mesh_report(part.vertices, part.faces)
        assert r["edge_max_mm"] <= MAX_EDGE_RATIO * EDGE_LENGTH[name] * 1.2, (name, r)  # shape varies a little


def test_predicted_skull_parts_are_closed_manifolds(predicted):
    _, skull = predicted
    _check_parts(skull, SELF_INTERSECTION_MARGIN)


@pytest.fixture(params=["shells", *sorted(BUNDLES)])
def written(request):
    """(what, skull mesh, expected shell count per part) for the writer tests."""
    if request.param == "shells":
        return "shells", _shells(), {"cranium": 1, "mandible": 1, "upper_teeth": 2, "lower_teeth": 1}
    return request.param, _predict(request.param), {k: v["components"] for k, v in EXPECTED.items()}


def test_stl_and_parts_are_closed_solids_for_trimesh_and_manifold3d(written, tmp_path):
    trimesh = pytest.importorskip("trimesh")
    m3 = pytest.importorskip("manifold3d")
    name, skull, shells = written
    whole = trimesh.load(skull.save(tmp_path / "skull.stl"), force="mesh")   # STL is a soup: trimesh welds it
    assert whole.is_watertight and whole.is_winding_consistent and whole.volume > 0
    written = skull.save_parts(tmp_path / "skull", "stl")
    assert set(written) == set(EXPECTED)
    for part, path in written.items():
        tm = trimesh.load(path, force="mesh")
        assert tm.is_watertight and tm.is_winding_consistent and tm.is_volume, (name, part)
        assert len(tm.split(only_watertight=False)) == shells[part]
        mf = m3.Manifold(m3.Mesh(vert_properties=np.asarray(tm.vertices, np.float32),
                                 tri_verts=np.asarray(tm.faces, np.uint32)))
        assert mf.status() == m3.Error.NoError, (part, mf.status())
        assert mf.volume() > 0


def _outward_fraction(v, f, n):
    """Share of vertices whose written normal agrees with the face winding (area-weighted normal)."""
    tri = v[f]
    fn = np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0])
    ref = np.zeros_like(v)
    for k in range(3):
        np.add.at(ref, f[:, k], fn)
    return float(((ref * n).sum(1) > 0).mean())


def test_ply_obj_glb_carry_outward_vertex_normals(written, tmp_path):
    trimesh = pytest.importorskip("trimesh")
    _, skull, _ = written
    v = skull.vertices.astype(np.float64)
    f = skull.faces.astype(np.int64)
    # PLY: nx ny nz per vertex, unit length, agreeing with the outward winding
    tm = trimesh.load(skull.save(tmp_path / "s.ply"), process=False)
    raw = tm.metadata["_ply_raw"]["vertex"]["data"]
    n = np.stack([raw["nx"], raw["ny"], raw["nz"]], 1).astype(np.float64)
    np.testing.assert_allclose(np.linalg.norm(n, axis=1), 1.0, atol=1e-5)
    assert _outward_fraction(v, f, n) == 1.0
    # and out of the bone: a step along the normal leaves the closed cranium (trimesh's inside test)
    cr = skull.part("cranium")
    cn = n[skull.parts == 0]
    probe = trimesh.Trimesh(cr.vertices, cr.faces, process=False)
    sel = np.arange(0, len(cr.vertices), 50)
    assert probe.contains(cr.vertices[sel] - 0.3 * cn[sel]).mean() > 0.9
    assert probe.contains(cr.vertices[sel] + 0.3 * cn[sel]).mean() < 0.1
    # OBJ: one vn per vertex, faces reference them
    text = skull.save(tmp_path / "s.obj").read_text()
    vn = np.array([[float(x) for x in line.split()[1:]] for line in text.splitlines() if line.startswith("vn ")])
    assert vn.shape == v.shape
    np.testing.assert_array_equal(vn.astype(np.float32), n.astype(np.float32))
    first_face = next(line for line in text.splitlines() if line.startswith("f "))
    a, b2, c = (int(t.split("//")[0]) for t in first_face.split()[1:])
    assert [int(t.split("//")[1]) for t in first_face.split()[1:]] == [a, b2, c]
    # GLB: a viewer (trimesh) opens it; every part has NORMAL and is closed on its own
    data = skull.save(tmp_path / "s.glb").read_bytes()
    js = json.loads(data[20:20 + struct.unpack_from("<I", data, 12)[0]])
    assert all("NORMAL" in m["primitives"][0]["attributes"] for m in js["meshes"])
    scene = trimesh.load(tmp_path / "s.glb")
    assert len(scene.geometry) == len(EXPECTED)
    for g in scene.geometry.values():
        g.merge_vertices()
        assert g.is_watertight and g.is_winding_consistent


@pytest.mark.parametrize("name", sorted(BUNDLES))
def test_shipped_faces_are_stored_in_row_order(name):
    """Regression (issue #19): the template's faces came out of the remesher Fortran-ordered and
    safetensors wrote that memory as it lay, so every shipped triangle took its indices from three
    different rows (10,293 repeated indices, 177 mm slivers). Checked on what users get, whatever the
    template: no triangle repeats a vertex, no edge of the predicted skull spans the head, and the
    skull decoder checkpoint holds the same faces as the bundle."""
    from safetensors.numpy import load_file

    f = cranio.Bundle.load(BUNDLES[name]).arrays["skull_faces"].astype(np.int64)
    assert not ((f[:, 0] == f[:, 1]) | (f[:, 1] == f[:, 2]) | (f[:, 0] == f[:, 2])).any()
    v = cranio.Predictor.from_bundle(BUNDLES[name]).predict(str(SAMPLE))[0].skull.vertices.astype(np.float64)
    edges = np.linalg.norm(v[f] - v[np.roll(f, 1, axis=1)], axis=2)
    assert edges.max() < 20.0, edges.max()
    ckpt = load_file(str(REPO / "export" / "checkpoints" / "skull_decoder.safetensors"))["faces"]
    np.testing.assert_array_equal(ckpt.astype(np.int64), f)


def test_decoder_checkpoint_keeps_fortran_ordered_faces(tmp_path):
    from cranio_export.skull.train import load_decoder_arrays, save_decoder
    from cranio_export.skull.decoder import SkullDecoder

    rng = np.random.default_rng(0)
    n = 12
    parts = np.zeros(n, np.uint8)
    dec = SkullDecoder(rng.normal(size=(n, 3)).astype(np.float32), rng.normal(size=(2, n, 3)).astype(np.float32),
                       parts, np.array([[0.0, 0.0, 0.0], [1.0, 0.0, 0.0]], np.float32))
    faces = np.asfortranarray(np.arange(3 * 5).reshape(5, 3) % n)
    assert not faces.flags["C_CONTIGUOUS"]
    path = save_decoder(tmp_path / "d.safetensors", dec, faces)
    np.testing.assert_array_equal(load_decoder_arrays(path)["faces"], faces)
