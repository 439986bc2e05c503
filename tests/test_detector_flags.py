"""--no-fallback / --no-recrop (issue #11 leftover): PredictorOptions.fallback / .recrop on the Python CLI
(predict and batch), the C++ CLI and the C ABI, on real inputs (the 2x2 tiled portrait: four faces the
short-range detector alone misses; the portrait rolled 35 degrees: the detector's crop needs a re-crop)."""
from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import cv2
import numpy as np
import pytest

REPO = Path(__file__).resolve().parents[1]
PHOTO = REPO / "tests" / "fixtures" / "photos" / "astronaut.png"


def _astronaut() -> np.ndarray:
    return np.ascontiguousarray(cv2.imread(str(PHOTO), cv2.IMREAD_COLOR)[:, :, ::-1])


@pytest.fixture(scope="module")
def inputs(tmp_path_factory) -> Path:
    d = tmp_path_factory.mktemp("flags_in")
    img = _astronaut()
    cv2.imwrite(str(d / "tiled.png"), np.tile(img, (2, 2, 1))[:, :, ::-1])
    m = cv2.getRotationMatrix2D((240, 180), 35, 1.0)
    cv2.imwrite(str(d / "rolled.png"), cv2.warpAffine(img, m, (512, 512))[:, :, ::-1])
    return d


def _cranio(args, cwd) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", "cranio.cli", *map(str, args)], cwd=cwd, capture_output=True,
                          text=True, env={**__import__("os").environ, "PYTHONPATH": str(REPO / "sdk")})


def _docs(stdout: str) -> dict:
    return {d["input"].rsplit("/", 1)[-1]: d for d in map(json.loads, stdout.splitlines())}


def test_python_cli_flags_change_detection_and_recrop(inputs, tmp_path):
    runs = {}
    for name, flags in (("default", []), ("nofb", ["--no-fallback"]), ("norc", ["--no-recrop"])):
        r = _cranio(["predict", inputs, "--all-faces", "--json", "-q", "-o", tmp_path / name, *flags], tmp_path)
        assert r.returncode in (0, 3), r.stderr
        runs[name] = _docs(r.stdout)
    tiled = {k: v["tiled.png"]["faces"] for k, v in runs.items()}
    assert len(tiled["default"]) == 4 and {f["detector"] for f in tiled["default"]} == {"detector_full"}
    assert tiled["nofb"] == []  # the short-range detector alone finds none of the four small faces
    rolled = {k: v["rolled.png"]["faces"] for k, v in runs.items()}
    assert rolled["default"][0]["recropped"] is True
    assert rolled["norc"][0]["recropped"] is False and rolled["nofb"][0]["recropped"] is True


def test_batch_takes_the_flags(inputs, tmp_path):
    pytest.importorskip("pyarrow")
    pytest.importorskip("tqdm")
    r = _cranio(["batch", inputs / "tiled.png", "--all-faces", "--no-fallback", "--jobs", "1", "-q",
                 "-o", tmp_path / "b"], tmp_path)
    assert r.returncode == 3, r.stderr  # no face: the fallback would have found four
    rows = [json.loads(x) for x in (tmp_path / "b" / "results.jsonl").read_text().splitlines()]
    assert [row["status"] for row in rows] == ["no-face"], rows


@pytest.mark.parametrize("command", ["predict", "batch"])
def test_full_range_with_no_fallback_is_a_usage_error(inputs, tmp_path, command):
    r = _cranio([command, inputs / "tiled.png", "--full-range", "--no-fallback", "-o", tmp_path / "o"], tmp_path)
    assert r.returncode == 2 and "--no-fallback is for the short-range detector" in r.stderr, r.stderr
    assert "Traceback" not in r.stderr and not (tmp_path / "o").exists()


@pytest.mark.cpp
def test_cpp_cli_agrees_with_python(inputs, tmp_path):
    from cpp_support import build, run_cpp, run_py

    build()
    for flags in (["--no-fallback"], ["--no-recrop"], ["--no-fallback", "--no-recrop"]):
        docs = {}
        for who, run in (("py", run_py), ("cpp", run_cpp)):
            r = run(["predict", inputs, "--all-faces", "--json", "-q", "-o", tmp_path / f"{who}{len(flags)}{flags[0]}",
                     *flags], cwd=tmp_path)
            assert r.returncode in (0, 3), r.stderr
            docs[who] = _docs(r.stdout)
        for name, a in docs["py"].items():
            b = docs["cpp"][name]
            assert len(a["faces"]) == len(b["faces"]), (flags, name)
            for fa, fb in zip(a["faces"], b["faces"]):
                for key in ("detector", "recropped", "presence", "box", "landmarks", "skull_coeffs"):
                    assert fa[key] == fb[key], (flags, name, key)
    r = run_cpp(["predict", inputs / "tiled.png", "--full-range", "--no-fallback", "-o", tmp_path / "x"], cwd=tmp_path)
    assert r.returncode == 2 and "--no-fallback is for the short-range detector" in r.stderr, r.stderr


@pytest.mark.cpp
def test_c_abi_setters(inputs):
    import ctypes

    from cpp_support import CImage, c_abi, default_bundle

    lib, Image = c_abi(), CImage
    assert lib.cranio_options_set_fallback(None, 0) != 0 and b"options" in lib.cranio_last_error()
    assert lib.cranio_options_set_recrop(None, 0) != 0
    img = np.ascontiguousarray(np.tile(_astronaut(), (2, 2, 1)))
    counts = {}
    for fallback in (1, 0):
        opts = lib.cranio_options_create()
        assert lib.cranio_options_set_bundle_path(opts, str(default_bundle()).encode()) == 0
        assert lib.cranio_options_set_max_faces(opts, 0) == 0
        assert lib.cranio_options_set_fallback(opts, fallback) == 0
        assert lib.cranio_options_set_recrop(opts, 1) == 0
        pred = ctypes.c_void_p()
        assert lib.cranio_predictor_create(opts, ctypes.byref(pred)) == 0, lib.cranio_last_error()
        im = Image(img.ctypes.data, img.shape[1], img.shape[0], 0, 0)
        res = ctypes.c_void_p()
        assert lib.cranio_predict(pred, ctypes.byref(im), ctypes.byref(res)) == 0, lib.cranio_last_error()
        counts[fallback] = lib.cranio_result_num_faces(res)
        lib.cranio_result_destroy(res)
        lib.cranio_predictor_destroy(pred)
        lib.cranio_options_destroy(opts)
    assert counts == {1: 4, 0: 0}


# -- refine_landmarks (#11): the optional 478-point attention mesh, as MediaPipe's refine_landmarks ---------

DEFAULT = REPO / "sdk" / "cranio" / "models" / "default"
MOBILE = REPO / "sdk" / "cranio" / "models" / "mobile"


def _has_attention(bundle: Path) -> bool:
    return "landmarker_attention" in json.loads((bundle / "manifest.json").read_text())["models"]


@pytest.fixture(scope="module")
def refined_bundle(tmp_path_factory) -> Path:
    """The default bundle when it ships landmarker_attention (after the rebuild), else a copy of it with
    the attention mesh freshly exported beside its landmarker (cranio_export.nets.export_vision, ~40 s)."""
    if _has_attention(DEFAULT):
        return DEFAULT
    import shutil

    pytest.importorskip("torch")
    from cranio_export.bundle_writer import model_io, sha256_file
    from cranio_export.nets.export_vision import export_landmarker
    d = tmp_path_factory.mktemp("refined") / "bundle"
    shutil.copytree(DEFAULT, d)
    f = export_landmarker(d / "landmarker_attention.onnx", attention=True)
    m = json.loads((d / "manifest.json").read_text())
    m["models"]["landmarker_attention"] = {"file": f.name, **model_io(f)}
    m["files"].append({"path": f.name, "sha256": sha256_file(f), "bytes": f.stat().st_size})
    (d / "manifest.json").write_text(json.dumps(m, indent=1))
    return d


@pytest.mark.slow
def test_refine_landmarks_in_python(refined_bundle):
    import cranio
    from cranio.errors import BundleError, OptionsError
    from cranio.options import PredictorOptions

    plain = cranio.Predictor.from_bundle(refined_bundle).predict(_astronaut())
    refined = cranio.Predictor.from_bundle(refined_bundle, options=PredictorOptions(refine_landmarks=True)
                                           ).predict(_astronaut())
    assert len(plain) == len(refined) == 1
    assert plain[0].landmarks.shape == (468, 3) and plain[0].iris is None
    assert refined[0].landmarks.shape == (478, 3) and refined[0].iris.shape == (2, 3)
    iod = np.linalg.norm(plain[0].landmarks[33, :2] - plain[0].landmarks[263, :2])
    # the same face: the attention mesh's first 468 are within a few px of the Face Mesh's
    assert np.abs(refined[0].landmarks[:468, :2] - plain[0].landmarks[:, :2]).max() < 0.05 * iod
    with pytest.raises(OptionsError, match="refine_landmarks must be True or False"):
        PredictorOptions(refine_landmarks=1)
    assert not _has_attention(MOBILE)  # the mobile bundle omits it (size): a clear error, not the 468 model
    with pytest.raises(BundleError, match="refine_landmarks needs model 'landmarker_attention'"):
        cranio.Predictor.from_bundle(MOBILE, options=PredictorOptions(refine_landmarks=True))


@pytest.mark.parametrize("command", ["predict", "batch"])
def test_refine_landmarks_without_the_model_is_exit_2(inputs, tmp_path, command):
    if command == "batch":
        pytest.importorskip("pyarrow")
        pytest.importorskip("tqdm")
    r = _cranio([command, inputs / "rolled.png", "--refine-landmarks", "--bundle", MOBILE, "-q",
                 "-o", tmp_path / "o"], tmp_path)
    assert r.returncode == 2 and "needs model 'landmarker_attention'" in r.stderr, r.stderr
    assert "Traceback" not in r.stderr


@pytest.mark.skipif(not _has_attention(DEFAULT), reason="the committed default bundle predates landmarker_attention")
def test_default_bundle_ships_the_attention_mesh():
    m = json.loads((DEFAULT / "manifest.json").read_text())
    lm = {k: next(t["shape"] for t in m["models"][k]["outputs"] if t["name"] == "landmarks")
          for k in ("landmarker", "landmarker_attention")}
    assert lm == {"landmarker": ["N", 468, 3], "landmarker_attention": ["N", 478, 3]}
    assert m["landmark_scheme"] == "mediapipe_face_mesh_468"  # the default landmarker stays the 468 one
    mob = json.loads((MOBILE / "manifest.json").read_text())
    assert "landmarker_attention" not in mob["models"] and "size" in mob["omitted"]["landmarker_attention"]


@pytest.mark.cpp
@pytest.mark.slow
def test_refine_landmarks_cpp_agrees_with_python(refined_bundle, inputs, tmp_path):
    import ctypes

    from cpp_support import build, c_abi, run_cpp, run_py

    build()
    docs = {}
    for who, run in (("py", run_py), ("cpp", run_cpp)):
        r = run(["predict", inputs, "--refine-landmarks", "--bundle", refined_bundle, "--all-faces", "--json", "-q",
                 "-o", tmp_path / who], cwd=tmp_path)
        assert r.returncode in (0, 3), r.stderr
        docs[who] = _docs(r.stdout)
    assert docs["py"]["rolled.png"]["faces"], docs["py"]
    for name, a in docs["py"].items():
        b = docs["cpp"][name]
        assert len(a["faces"]) == len(b["faces"]), name
        for fa, fb in zip(a["faces"], b["faces"]):
            assert len(fa["landmarks"]) == 478 and fa["iris"] is not None
            for key in ("detector", "recropped", "presence", "landmarks", "iris", "skull_coeffs"):
                assert fa[key] == fb[key], (name, key)
    r = run_cpp(["predict", inputs / "rolled.png", "--refine-landmarks", "--bundle", MOBILE, "-q",
                 "-o", tmp_path / "x"], cwd=tmp_path)
    assert r.returncode == 2 and "needs model 'landmarker_attention'" in r.stderr, (r.returncode, r.stderr)

    lib = c_abi()
    assert lib.cranio_options_set_refine_landmarks(None, 1) != 0 and b"options" in lib.cranio_last_error()
    opts = lib.cranio_options_create()
    assert lib.cranio_options_set_bundle_path(opts, str(MOBILE).encode()) == 0
    assert lib.cranio_options_set_refine_landmarks(opts, 1) == 0
    pred = ctypes.c_void_p()
    assert lib.cranio_predictor_create(opts, ctypes.byref(pred)) == 2  # CRANIO_ERROR_BUNDLE
    assert b"landmarker_attention" in lib.cranio_last_error()
    lib.cranio_options_destroy(opts)
