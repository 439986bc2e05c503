"""The embedding example in examples/python/ runs as documented."""
import subprocess
import sys
from pathlib import Path

import cv2
import numpy as np
import pytest
import trimesh

import cranio
import bundle_fixtures as bf

REPO = Path(__file__).resolve().parents[1]
EXAMPLE = REPO / "examples" / "python" / "predict_skull.py"


def _run(args):
    return subprocess.run([sys.executable, str(EXAMPLE), *args], capture_output=True, text=True, timeout=180)


def test_example_on_fixture_bundle(tmp_path):
    bundle = bf.build_fixture_bundle(tmp_path / "bundle")
    photo = tmp_path / "p.png"
    cv2.imwrite(str(photo), bf.face_image()[:, :, ::-1])
    r = _run([str(photo), str(tmp_path / "s.ply"), "--bundle", str(bundle)])
    assert r.returncode == 0, r.stderr
    assert "skull vertices" in r.stdout
    assert len(trimesh.load(tmp_path / "s.ply", process=False).faces) == len(bf.skull_template()[1])
    black = tmp_path / "black.png"
    cv2.imwrite(str(black), np.zeros((50, 50, 3), np.uint8))
    r = _run([str(black), str(tmp_path / "x.ply"), "--bundle", str(bundle)])
    assert r.returncode != 0 and "no face" in r.stderr


def test_example_on_default_bundle(tmp_path):
    if not (cranio.Bundle.default_path() / "manifest.json").is_file():
        pytest.skip("REAL DEFAULT BUNDLE ABSENT: example not run on the real models")
    r = _run([str(REPO / "sdk" / "cranio" / "samples" / "astronaut_640x480.jpg"), str(tmp_path / "s.glb")])
    assert r.returncode == 0, r.stderr
    assert (tmp_path / "s.glb").stat().st_size > 1000
