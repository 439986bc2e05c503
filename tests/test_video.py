"""A video of one person -> one skull (issue #15 item 3; sdk/cranio/video.py, `cranio predict clip.mp4`).

No registry package found here ships a video of a face, so the test clip is made from a real photo
(tests/fixtures/photos/astronaut.png, scikit-image's): 36 frames at 12 fps in which the head rolls,
scales, turns (a perspective squeeze of one side), the mirror image for the second half (the face
turned the other way), and every 7th frame blurred (a Gaussian, standing in for motion blur), written
with OpenCV's MPEG-4 encoder. The bad inputs are a text file named .mp4, a truncated clip and a clip
without a face.
"""
from __future__ import annotations

import json
from pathlib import Path

import cv2
import numpy as np
import pytest

import cranio
from cranio.cli import main
from cranio.errors import ImageError
from cranio.person import NoUsableView
from cranio.video import choose_frames

PHOTO = Path(__file__).resolve().parent / "fixtures" / "photos" / "astronaut.png"
N, BLURRED = 36, {i for i in range(36) if i % 7 == 3}


def _write(path: Path, frames) -> Path:
    h, w = frames[0].shape[:2]
    vw = cv2.VideoWriter(str(path), cv2.VideoWriter_fourcc(*"mp4v"), 12.0, (w, h))
    assert vw.isOpened(), "OpenCV has no MPEG-4 encoder"
    for f in frames:
        vw.write(f)
    vw.release()
    return path


@pytest.fixture(scope="module")
def clip(tmp_path_factory) -> Path:
    img = cv2.imread(str(PHOTO))
    h, w = img.shape[:2]
    frames = []
    for i in range(N):
        t = i / (N - 1)
        src = img[:, ::-1] if i >= N // 2 else img
        sq = 0.18 * np.sin(2 * np.pi * t)
        pts = np.float32([[0, 0], [w, 0], [w, h], [0, h]])
        dst = np.float32([[0, h * max(sq, 0)], [w, h * max(-sq, 0)], [w, h - h * max(-sq, 0)], [0, h - h * max(sq, 0)]])
        fr = cv2.warpPerspective(src, cv2.getPerspectiveTransform(pts, dst), (w, h), borderMode=cv2.BORDER_REPLICATE)
        r = cv2.getRotationMatrix2D((w / 2, h / 2), 12 * np.sin(4 * np.pi * t), 1.0 + 0.08 * np.cos(2 * np.pi * t))
        fr = cv2.warpAffine(fr, r, (w, h), borderMode=cv2.BORDER_REPLICATE)
        frames.append(cv2.GaussianBlur(fr, (0, 0), 4) if i in BLURRED else fr)
    return _write(tmp_path_factory.mktemp("video") / "selfie.mp4", frames)


@pytest.fixture(scope="module")
def predictor():
    return cranio.Predictor.from_bundle(None)


def test_predict_video_chooses_sharp_spread_frames(predictor, clip):
    res = predictor.predict_video(clip)
    assert res.frame_count == N and res.candidates == N and res.fps == 12.0 and res.image_size == [512, 512]
    idx = [f.index for f in res.frames]
    assert len(idx) == 8 and idx == sorted(idx) and not set(idx) & BLURRED, idx
    assert all(f.time_s == pytest.approx(f.index / 12.0) for f in res.frames)
    assert res.person.num_used == 8 and res.person.skull.vertices.shape[0] == predictor.skull_parts.shape[0]
    # both halves (the face and its mirror image) are among the chosen frames: the choice spreads the pose
    assert min(idx) < N // 2 <= max(idx)
    again = predictor.predict_video(clip)  # deterministic
    assert [f.index for f in again.frames] == idx and np.array_equal(again.person.shape, res.person.shape)
    assert len(predictor.predict_video(clip, max_frames=3).frames) == 3
    # joint=True fits the chosen frames' landmarks (each with the video's size); a real face: the gate decides
    joint = predictor.predict_video(clip, joint=True)
    assert [f.index for f in joint.frames] == idx and joint.person.joint_mahalanobis2 is not None
    assert joint.person.combination == ("joint" if joint.person.joint_mahalanobis2 <= 200.0 else "mean")
    with pytest.raises(ValueError):
        predictor.predict_video(clip, max_frames=0)


def test_choose_frames_rules():
    poses = np.array([[0, 0], [1, 0], [20, 0], [-20, 0], [0, 15], [0.5, 0.5]], float)
    sharp = np.array([10, 50, 40, 40, 1, 45], float)  # frame 4 is blurred (below half the median)
    assert choose_frames(poses, sharp, 3) == [1, 2, 3]  # sharpest first, then the farthest poses
    assert 4 not in choose_frames(poses, sharp, 6)
    assert choose_frames(np.zeros((0, 2)), np.zeros(0), 3) == []


def test_cli_video(clip, tmp_path, capsys):
    out = tmp_path / "out"
    assert main(["predict", str(clip), "-o", str(out), "--format", "ply", "--json", "-q"]) == 0
    doc = json.loads((out / "selfie.json").read_text())
    assert doc["schema"] == "cranio.person" and doc["input_type"] == "video" and doc["input"] == str(clip)
    assert doc["frames_decoded"] == N and doc["num_used"] == len(doc["views"]) == 8
    v = doc["views"][0]
    assert {"frame", "time_s", "sharpness", "pose", "used"} <= set(v) and set(v["pose"]) >= {"yaw", "pitch", "roll"}
    assert (out / doc["outputs"]["skull"]).stat().st_size > 0 and doc["outputs"]["skull"] == "selfie.skull.ply"
    assert json.loads(capsys.readouterr().out) == doc
    assert main(["predict", str(clip), "--overlay", "-o", str(tmp_path / "o2")]) == 2
    assert "is a video: --overlay not supported" in capsys.readouterr().err
    assert main(["predict", "--same-person", str(clip), str(PHOTO), "-o", str(tmp_path / "o3")]) == 2
    assert "--same-person takes photos" in capsys.readouterr().err
    # --joint on a video: the JSON says how the frames were combined; a joint fit not kept is also said on stderr
    assert main(["predict", str(clip), "--joint", "-o", str(tmp_path / "o4")]) == 0
    jdoc = json.loads((tmp_path / "o4" / "selfie.json").read_text())
    assert jdoc["combination"] in ("mean", "joint") and jdoc["joint_max_mahalanobis2"] == 200.0
    err = capsys.readouterr().err
    assert ("--joint: the joint fit was not kept" in err) == (jdoc["combination"] == "mean"), err


def test_bad_videos(predictor, clip, tmp_path, capsys):
    text = tmp_path / "notes.mp4"
    text.write_text("not a video at all\n" * 50)
    cut = tmp_path / "cut.mp4"
    cut.write_bytes(clip.read_bytes()[:2000])  # the header and no complete frame
    blank = _write(tmp_path / "wall.mp4", [np.full((240, 320, 3), 90 + i, np.uint8) for i in range(6)])
    for bad in (text, cut, tmp_path / "missing.mp4"):
        with pytest.raises(ImageError):
            predictor.predict_video(bad)
    with pytest.raises(NoUsableView, match="no face found in any of the 6 frames"):
        predictor.predict_video(blank)
    for bad, code, words in ((text, 4, "notes.mp4"), (cut, 4, "cut.mp4"), (blank, 3, "no face found")):
        out = tmp_path / f"o_{bad.stem}"
        assert main(["predict", str(bad), "-o", str(out)]) == code, bad
        err = capsys.readouterr().err
        assert words in err and "Traceback" not in err
        assert not (out / f"{bad.stem}.json").exists()


@pytest.mark.cpp
def test_cpp_cli_names_the_missing_video_decoder(clip, tmp_path):
    from cpp_support import build, run_cpp

    build()
    r = run_cpp(["predict", clip, "-o", tmp_path / "o"], cwd=tmp_path)
    assert r.returncode == 4 and "the C++ runtime has no video decoder" in r.stderr, r.stderr
