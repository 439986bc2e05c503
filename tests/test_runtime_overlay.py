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
