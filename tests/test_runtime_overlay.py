"""Overlay rendering: the skull projected through the pose lands where the projection says."""
import cv2
import numpy as np
import pytest

import cranio
from cranio.overlay import render_overlay, save_overlay

import bundle_fixtures as bf


@pytest.fixture(scope="module")
def scene(tmp_path_factory):
    pred = cranio.Predictor.from_bundle(bf.build_fixture_bundle(tmp_path_factory.mktemp("b") / "bundle"))
    img = bf.face_image()
    return img, pred.predict(img)


def test_fill_paints_inside_projection_only(scene):
    img, faces = scene
    out = render_overlay(img, faces, draw_landmarks=False, draw_boxes=False)
    assert out.shape == img.shape and out.dtype == np.uint8
    p = faces[0].skull_in_image()
    mask = np.zeros(img.shape[:2], np.uint8)
    for t in faces[0].skull.faces:
        cv2.fillConvexPoly(mask, np.round(p[t, :2]).astype(np.int32), 1)
    changed = np.abs(out.astype(int) - img).sum(2) > 0
    inside = mask.astype(bool)
    assert changed[inside].mean() > 0.9  # painted where the skull projects
    grown = cv2.dilate(mask, np.ones((5, 5), np.uint8)).astype(bool)
    assert changed[~grown].mean() == 0  # untouched elsewhere


def test_wireframe_landmarks_and_errors(scene, tmp_path):
    img, faces = scene
    wire = render_overlay(img, faces, mode="wireframe", draw_landmarks=False, draw_boxes=False)
    fill = render_overlay(img, faces, draw_landmarks=False, draw_boxes=False)
    assert 0 < (np.abs(wire.astype(int) - img).sum(2) > 0).sum() < (np.abs(fill.astype(int) - img).sum(2) > 0).sum()
    with_lm = render_overlay(img, faces, mode="wireframe", draw_boxes=False)
    x, y = np.round(faces[0].landmarks[0, :2]).astype(int)
    assert with_lm[y, x, 1] > with_lm[y, x, 0]  # green landmark dot
    assert np.array_equal(render_overlay(img, []), img)
    with pytest.raises(ValueError):
        render_overlay(img, faces, mode="solid")
    with pytest.raises(ValueError):
        render_overlay(img, faces, alpha=2)
    p = save_overlay(tmp_path / "o.png", img, faces)
    assert cv2.imread(str(p)).shape == img.shape


def _zbuffer_reference(points, tri, h, w):
    """The sequential z-buffer overlay.cc runs (strict <, triangles in index order), one pixel at a time."""
    p = np.asarray(points, np.float32).astype(np.float64)
    ids = np.full((h, w), -1, np.int32)
    zb = np.full((h, w), np.inf)
    for f, (i, j, k) in enumerate(np.asarray(tri, np.int64)):
        (ax, ay, az), (bx, by, bz), (cx, cy, cz) = p[i], p[j], p[k]
        area = (bx - ax) * (cy - ay) - (by - ay) * (cx - ax)
        if area == 0.0:
            continue
        for y in range(h):
            for x in range(w):
                px, py = x + 0.5, y + 0.5
                w0 = ((cx - bx) * (py - by) - (cy - by) * (px - bx)) / area
                w1 = ((ax - cx) * (py - cy) - (ay - cy) * (px - cx)) / area
                w2 = ((bx - ax) * (py - ay) - (by - ay) * (px - ax)) / area
                if w0 >= 0 and w1 >= 0 and w2 >= 0:
                    z = w0 * az + w1 * bz + w2 * cz
                    if z < zb[y, x]:
                        zb[y, x], ids[y, x] = z, f
    return ids


def test_rasterize_is_the_sequential_zbuffer():
    """The vectorised rasteriser gives exactly the per-pixel sequential z-buffer of the C++ port, on random
    overlapping triangles of all sizes, partly outside the image, both windings, degenerate ones and ties."""
    from cranio.overlay import rasterize
    rng = np.random.default_rng(7)
    h, w = 23, 31
    pts = np.concatenate([rng.uniform([-8, -8, -5], [w + 8, h + 8, 5], (40, 3)),
                          [[5, 5, 1], [20, 5, 1], [5, 18, 1], [5, 5, 1]]]).astype(np.float32)  # a tie pair below
    tri = np.concatenate([rng.integers(0, 40, (60, 3)), [[40, 41, 42], [42, 41, 40], [40, 40, 41]]])
    ids = rasterize(pts, tri, h, w)
    assert np.array_equal(ids, _zbuffer_reference(pts, tri, h, w))
    assert (ids >= 0).mean() > 0.5
    # the coincident pair: the lower index wins where nothing is nearer
    both = (ids == 60) | (ids == 61)
    assert both.any() and not (ids == 61).any()


def test_nearer_surface_hides_the_farther_one_and_faces_the_light_brighter():
    from cranio.mesh import Mesh
    from cranio.overlay import rasterize, render_view
    # two squares, the near one (z = 0) drawn first, the far one (z = 10) after it, overlapping
    near = [[2, 2, 0], [12, 2, 0], [12, 12, 0], [2, 12, 0]]
    far = [[6, 6, 10], [18, 6, 10], [18, 18, 10], [6, 18, 10]]
    pts = np.array(near + far, np.float32)
    tri = np.array([[0, 1, 2], [0, 2, 3], [4, 5, 6], [4, 6, 7]])
    ids = rasterize(pts, tri, 20, 20)
    assert set(np.unique(ids[8:11, 8:11])) <= {0, 1}  # the overlap shows the near square
    assert set(np.unique(ids[14:17, 14:17])) <= {2, 3}
    # a tilted face is darker than one facing the viewer (Lambert), whatever its winding
    flat = Mesh(np.array([[0, 0, 0], [10, 0, 0], [0, 10, 0], [20, 0, 0], [30, 0, 8], [20, 10, 0]], np.float32),
                np.array([[0, 1, 2], [5, 4, 3]], np.uint32), np.zeros(6, np.uint8), ["cranium"])
    img = render_view(flat, "front", 64)
    lum = img.astype(int).sum(2)
    left, right = lum[:, :20], lum[:, 34:]
    assert left[left < 765].size and right[right < 765].size
    assert np.median(left[left < 700]) > np.median(right[right < 700])


def test_render_view_front_and_side(scene):
    from cranio.overlay import render_view
    _, faces = scene
    skull = faces[0].skull
    for view in ("front", "side"):
        img = render_view(skull, view, 128)
        assert img.shape == (128, 128, 3) and img.dtype == np.uint8
        drawn = (img != 255).any(axis=2)
        ys, xs = np.nonzero(drawn)
        # the larger extent spans 90 % of the image, centred
        assert max(np.ptp(xs), np.ptp(ys)) + 1 in range(113, 118), view
        assert abs((xs.min() + xs.max()) / 2 - 63.5) <= 1.5 and abs((ys.min() + ys.max()) / 2 - 63.5) <= 1.5
    with pytest.raises(ValueError):
        render_view(skull, "top")
    with pytest.raises(ValueError):
        render_view(skull, "front", size=4)


def test_skull_in_head_frame_undoes_a_scan_placement(scene):
    """A scan's skull lies in the scan's frame; skull_in_head_frame takes it back to the head frame (what the
    standard views need), so a skull placed upside down and turned in a scan renders as the photo's does."""
    import dataclasses
    from cranio.face import rotation_matrix
    from cranio.mesh import Mesh
    from cranio.overlay import render_view, skull_in_head_frame
    _, faces = scene
    face = faces[0]
    assert skull_in_head_frame(face) is face.skull  # photos: already in the head frame
    rv = np.array([2.1, -0.7, 0.4], np.float32)
    t, s = np.array([120.0, -35.5, 410.0], np.float32), np.float32(0.1)  # a scan in cm
    placed = (s * face.skull.vertices.astype(np.float64) @ rotation_matrix(rv).T + t).astype(np.float32)
    scan_face = dataclasses.replace(face, skull=Mesh(placed, face.skull.faces, face.skull.parts, face.skull.part_names),
                                    skull_frame="scan", pose=None,
                                    face_params={**face.face_params, "rotation": rv, "translation": t,
                                                 "scale": np.array([s], np.float32)})
    head = skull_in_head_frame(scan_face)
    assert head.vertices.dtype == np.float32 and np.array_equal(head.faces, face.skull.faces)
    assert np.abs(head.vertices - face.skull.vertices).max() < 1e-3  # mm
    for view in ("front", "side"):
        a, b = render_view(face.skull, view, 128), render_view(head, view, 128)
        assert (a != b).any(axis=2).mean() < 0.01, view
        assert (render_view(scan_face.skull, view, 128) != a).any(axis=2).mean() > 0.05  # the raw scan frame is not


def test_cli_render_writes_views_per_face(tmp_path, capsys):
    """`cranio predict --render`: the standard views per face (face index suffixes with several faces), named in
    the face's JSON outputs, never taken back as inputs from a folder, never over an input; a bad view is a
    usage error."""
    import json
    from cranio.cli import main
    from cranio.result_json import validate_result
    b = str(bf.build_fixture_bundle(tmp_path / "bundle"))
    d = tmp_path / "in"
    d.mkdir()
    cv2.imwrite(str(d / "alice.png"), bf.face_image()[:, :, ::-1])
    out = tmp_path / "out"
    assert main(["predict", str(d / "alice.png"), "-o", str(out), "--bundle", b, "--render", "both", "-q"]) == 0
    doc = json.loads((out / "alice.json").read_text())
    validate_result(doc)
    assert doc["faces"][0]["outputs"]["render"] == {"front": "alice.skull_front.png", "side": "alice.skull_side.png"}
    for view in ("front", "side"):
        img = cv2.imread(str(out / f"alice.skull_{view}.png"))
        assert img.shape == (512, 512, 3) and (img != 255).any(axis=2).mean() > 0.2
    assert main(["predict", str(d / "alice.png"), "-o", str(out), "--bundle", b, "--render", "side", "--all-faces",
                 "-q"]) == 0
    doc = json.loads((out / "alice.json").read_text())
    assert len(doc["faces"]) == 3
    assert [f["outputs"]["render"] for f in doc["faces"]] == [{"side": f"alice.face{i}.skull_side.png"} for i in range(3)]
    assert all((out / f"alice.face{i}.skull_side.png").is_file() for i in range(3))
    assert not (out / "alice.face0.skull_front.png").exists()
    # written next to the inputs, then the folder again: our views are not inputs
    assert main(["predict", str(d), "-o", str(d), "--bundle", b, "--render", "both", "-q"]) == 0
    capsys.readouterr()
    assert main(["predict", str(d), "-o", str(d), "--bundle", b, "--render", "both", "--json", "-q"]) == 0
    assert [json.loads(x)["input"] for x in capsys.readouterr().out.splitlines()] == [str(d / "alice.png")]
    # an input named like a view that would be written: refused before anything is written
    view_input = d / "alice.skull_front.png"
    before = view_input.read_bytes()
    assert main(["predict", str(d / "alice.png"), str(view_input), "-o", str(d), "--bundle", b, "--render", "front",
                 "-q"]) == 2
    assert "would overwrite an input" in capsys.readouterr().err
    assert view_input.read_bytes() == before
    with pytest.raises(SystemExit) as e:
        main(["predict", str(d / "alice.png"), "-o", str(out), "--bundle", b, "--render", "top"])
    assert e.value.code == 2 and "invalid choice: 'top'" in capsys.readouterr().err
