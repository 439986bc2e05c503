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
