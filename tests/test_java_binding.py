"""The Java binding (bindings/java: org.cranio over the C ABI through libcranio_jni) predicts the fixture
photos with the Python runtime's numbers, bit for bit (docs/contract.md: photos are bitwise-equal across
runtimes), through every input path (file, encoded bytes, pixel arrays with stride, direct buffers, a
zipped bundle loaded from memory), and reports bad input as CranioException naming the problem.

Maven builds the Java classes (no dependencies); cpp_runtime's CMake builds libcranio_jni.
"""
from __future__ import annotations

import shutil
import subprocess
import sys
import zipfile
from pathlib import Path

import numpy as np
import pytest

from cpp_support import REPO, build, default_bundle, fixture_bundle, write_scan_fixtures
from person_support import write_person_photos

sys.path.insert(0, str(REPO / "sdk"))
import cranio  # noqa: E402
from cranio.image import load_image  # noqa: E402

pytestmark = [pytest.mark.cpp, pytest.mark.slow]

JAVA = REPO / "bindings" / "java"
PHOTOS = REPO / "tests" / "fixtures" / "photos"
JPEG = REPO / "sdk" / "cranio" / "samples" / "astronaut_640x480.jpg"


@pytest.fixture(scope="module")
def java_binding():
    """(command prefix to run the driver, path of libcranio_jni.so)."""
    if shutil.which("mvn") is None or shutil.which("java") is None:
        pytest.fail("Maven and a JDK are needed for bindings/java (scripts/install_cpp_deps.sh installs them)")
    lib = build() / "java" / "libcranio_jni.so"
    assert lib.is_file(), (f"{lib} was not built: cpp_runtime's CMake found no JDK jni.h (install a JDK: "
                           "scripts/install_cpp_deps.sh, or set JAVA_HOME) or CRANIO_BUILD_JNI is OFF")
    r = subprocess.run(["mvn", "-q", "-B", "package"], cwd=JAVA, capture_output=True, text=True, timeout=900)
    assert r.returncode == 0, r.stdout[-3000:] + r.stderr[-3000:]
    cp = f"{JAVA / 'target' / 'classes'}:{JAVA / 'target' / 'test-classes'}"
    return ["java", f"-Dcranio.jni.library={lib}", "-cp", cp, "org.cranio.BindingDriver"]


def _driver(cmd, *args):
    r = subprocess.run([*cmd, *map(str, args)], capture_output=True, text=True, timeout=600)
    assert r.returncode == 0, r.stdout[-3000:] + r.stderr[-3000:]
    return r.stdout


def _two_faces(tmp: Path) -> Path:
    """Both fixture photos side by side in one PNG: a two-face image for max_faces 0 (all)."""
    import cv2
    a, b = (load_image(PHOTOS / n) for n in ("astronaut.png", "camera.png"))
    h = max(a.shape[0], b.shape[0])
    pad = [np.pad(x, ((0, h - x.shape[0]), (0, 0), (0, 0))) for x in (a, b)]
    p = tmp / "two_faces.png"
    cv2.imwrite(str(p), cv2.cvtColor(np.hstack(pad), cv2.COLOR_RGB2BGR))
    return p


def _raw(tmp: Path, img: np.ndarray, fmt: str, pad: int) -> str:
    """img as raw pixels in fmt with `pad` extra bytes per row; returns the driver's spec tail."""
    h, w, _ = img.shape
    px = {"RGB8": img, "RGBA8": np.dstack([img, np.full((h, w, 1), 7, np.uint8)]),
          "BGR8": img[..., ::-1]}[fmt]
    rows = px.reshape(h, -1)
    rows = np.hstack([rows, np.full((h, pad), 0xAB, np.uint8)])
    p = tmp / f"{fmt}_{pad}.raw"
    p.write_bytes(np.ascontiguousarray(rows).tobytes())
    return f"{p}:{w}:{h}:{rows.shape[1] if pad else 0}:{fmt}"


def _check(out: Path, tag: str, faces) -> None:
    d = out / tag
    n, width, height, ntri, nparts = map(int, (d / "info.txt").read_text().split())
    assert n == len(faces), f"{tag}: Java found {n} faces, Python {len(faces)}"
    for i, f in enumerate(faces):
        def got(name):
            return np.fromfile(d / f"{i}_{name}.f32", "<f4")
        fp = f.face_params or {}  # None: the face fit was skipped (output_face_params), as the skull (output_skull)
        want = {"box": f.box, "keypoints": f.keypoints, "landmarks": f.landmarks,
                "face_shape": fp.get("shape"), "face_expression": fp.get("expression"),
                "face_rotation": fp.get("rotation"), "face_translation": fp.get("translation"),
                "skull_coeffs": f.skull_coeffs, "skull_vertices": None if f.skull is None else f.skull.vertices}
        for name, w in want.items():
            if w is None:
                assert not (d / f"{i}_{name}.f32").exists(), f"{tag} face {i} {name}: Java has it, Python not"
                continue
            np.testing.assert_array_equal(got(name), np.asarray(w, np.float32).ravel(), err_msg=f"{tag} face {i} {name}")
        if f.skull_sd is not None:
            np.testing.assert_array_equal(got("skull_sd"), f.skull_sd, err_msg=f"{tag} face {i} skull_sd")
        else:
            assert not (d / f"{i}_skull_sd.f32").exists()
        score, presence, jaw, scale, sd_mm = np.fromfile(d / f"{i}_scalars.f64", "<f8")
        assert np.float32(score) == np.float32(f.score) and np.float32(presence) == np.float32(f.presence)
        if f.face_params is None:
            assert np.isnan(jaw) and np.isnan(scale)
        else:
            assert np.float32(jaw) == np.float32(f.face_params["jaw"][0])
            assert np.float32(scale) == np.float32(f.face_params["scale"][0])
        if f.skull_sd is not None:
            assert sd_mm == pytest.approx(f.skull_sd_summary, rel=1e-12)
        else:
            assert np.isnan(sd_mm)
        if f.skull is None:
            assert not (d / f"{i}_skull.obj").exists()
        else:
            assert (d / f"{i}_skull.obj").read_bytes() == f.skull.to_bytes("obj")
    if faces and faces[0].skull is not None:
        np.testing.assert_array_equal(np.fromfile(d / "skull_triangles.i32", "<i4"),
                                      faces[0].skull.faces.astype(np.int64).ravel())
        np.testing.assert_array_equal(np.fromfile(d / "skull_parts.u8", np.uint8), faces[0].skull.parts)
    for i, f in enumerate(faces):
        if getattr(f, "iris", None) is not None:
            np.testing.assert_array_equal(np.fromfile(d / f"{i}_iris.f32", "<f4"), np.asarray(f.iris, np.float32).ravel())
        else:
            assert not (d / f"{i}_iris.f32").exists()


def _bundles():
    return [pytest.param("fixture", id="fixture-bundle"),
            pytest.param("default", id="default-bundle",
                         marks=pytest.mark.skipif(default_bundle() is None, reason="default bundle not built yet"))]


@pytest.mark.parametrize("which", _bundles())
def test_java_matches_python(which, java_binding, tmp_path):
    bundle = fixture_bundle() if which == "fixture" else default_bundle()
    two = _two_faces(tmp_path)
    astro = load_image(PHOTOS / "astronaut.png")
    specs = {"astronaut_file": f"file:{PHOTOS / 'astronaut.png'}",
             "camera_bytes": f"bytes:{PHOTOS / 'camera.png'}",
             "jpeg_file": f"file:{JPEG}",
             "two_file": f"file:{two}",
             "astronaut_rgb": "pixels:" + _raw(tmp_path, astro, "RGB8", 0),
             "astronaut_rgba_stride": "pixels:" + _raw(tmp_path, astro, "RGBA8", 12),
             "astronaut_bgr_direct": "direct:" + _raw(tmp_path, astro, "BGR8", 5)}
    out = tmp_path / "java"
    printed = _driver(java_binding, "predict", bundle, out, "maxFaces=0", *(f"{k}={v}" for k, v in specs.items()))
    py = cranio.Predictor.from_bundle(bundle, max_faces=0, num_threads=1)
    assert f"bundle {py.bundle.manifest['name']} {py.bundle.manifest['version']} native " in printed
    source = {"astronaut_file": PHOTOS / "astronaut.png", "camera_bytes": PHOTOS / "camera.png",
              "jpeg_file": JPEG, "two_file": two}
    for tag in specs:
        faces = py.predict(str(source.get(tag, PHOTOS / "astronaut.png")))
        _check(out, tag, faces)
    if which == "default":  # the real models find every face of the two-face image
        assert (out / "two_file" / "info.txt").read_text().split()[0] == "2"

    # A zipped bundle from memory (Android assets): the same numbers as the directory.
    zpath = tmp_path / "bundle.zip"
    with zipfile.ZipFile(zpath, "w", zipfile.ZIP_DEFLATED) as z:
        for f in sorted(bundle.rglob("*")):
            if f.is_file():
                z.write(f, Path("bundle") / f.relative_to(bundle))
    out_mem = tmp_path / "java_mem"
    _driver(java_binding, "predict", f"memory:{zpath}", out_mem, "maxFaces=1",
            f"astronaut_file=file:{PHOTOS / 'astronaut.png'}")
    _check(out_mem, "astronaut_file", cranio.Predictor.from_bundle(bundle, num_threads=1).predict(
        str(PHOTOS / "astronaut.png")))


@pytest.mark.parametrize("which", _bundles())
def test_java_stage_options(which, java_binding, tmp_path):
    """outputFaceParams / outputSkull from Java skip the stages as Python's output_face_params / output_skull:
    the landmarks (and, without the skull, the face fit) bitwise Python's, the skipped outputs absent."""
    bundle = fixture_bundle() if which == "fixture" else default_bundle()
    two = _two_faces(tmp_path)
    for name, java_opts, py_opts in (("lm", "maxFaces=0,outputFaceParams=0,outputSkull=0",
                                      {"output_face_params": False, "output_skull": False}),
                                     ("fit", "maxFaces=0,outputSkull=0", {"output_skull": False})):
        out = tmp_path / name
        _driver(java_binding, "predict", bundle, out, java_opts, f"astronaut=file:{PHOTOS / 'astronaut.png'}",
                f"two=file:{two}")
        py = cranio.Predictor.from_bundle(bundle, max_faces=0, num_threads=1, **py_opts)
        for tag, src in (("astronaut", PHOTOS / "astronaut.png"), ("two", two)):
            faces = py.predict(str(src))
            assert faces and all(f.skull is None for f in faces)
            _check(out, tag, faces)


@pytest.mark.skipif(default_bundle() is None, reason="default bundle not built yet")
def test_java_options_reach_the_pipeline(java_binding, tmp_path):
    """fallback / recrop / sex set from Java change the result as the same Python options do (tests/test_detector_flags.py's
    inputs: the 2x2 tiled portrait has four faces only the full-range fallback finds; rotated 35 degrees, the
    portrait needs the re-crop)."""
    import cv2
    img = load_image(PHOTOS / "astronaut.png")
    tiled, rolled = tmp_path / "tiled.png", tmp_path / "rolled.png"
    cv2.imwrite(str(tiled), np.tile(img, (2, 2, 1))[:, :, ::-1])
    m = cv2.getRotationMatrix2D((240, 180), 35, 1.0)
    cv2.imwrite(str(rolled), cv2.warpAffine(img, m, (512, 512))[:, :, ::-1])
    bundle = default_bundle()
    runs = {"default": ("maxFaces=0", {}), "nofb": ("maxFaces=0,fallback=0", {"fallback": False}),
            "norc": ("maxFaces=0,recrop=0,sex=male", {"recrop": False, "sex": "male"})}
    counts = {}
    for name, (java_opts, py_opts) in runs.items():
        out = tmp_path / name
        _driver(java_binding, "predict", bundle, out, java_opts, f"tiled=file:{tiled}", f"rolled=file:{rolled}")
        py = cranio.Predictor.from_bundle(bundle, max_faces=0, num_threads=1, **py_opts)
        for tag, src in (("tiled", tiled), ("rolled", rolled)):
            faces = py.predict(str(src))
            _check(out, tag, faces)
            counts[name, tag] = (len(faces), [f.recropped for f in faces])
    assert counts["default", "tiled"][0] == 4 and counts["nofb", "tiled"][0] == 0
    assert counts["default", "rolled"][1] == [True] and counts["norc", "rolled"][1] == [False]


def test_java_session_cache(java_binding, tmp_path):
    """PredictorOptions.sessionCacheDir: Java writes the entries Python's session_cache_dir reads as hits (the
    same keys), and with the cache (miss, then hit) gives Python's numbers bit for bit."""
    bundle = default_bundle()
    cache = tmp_path / "cache"
    py = cranio.Predictor.from_bundle(bundle, max_faces=0, num_threads=1)
    for run in ("miss", "hit"):
        out = tmp_path / run
        _driver(java_binding, "predict", bundle, out, f"maxFaces=0,sessionCacheDir={cache}",
                f"astronaut=file:{PHOTOS / 'astronaut.png'}", f"camera=file:{PHOTOS / 'camera.png'}")
        for tag in ("astronaut", "camera"):
            _check(out, tag, py.predict(str(PHOTOS / f"{tag}.png")))
    entries = sorted(p.name for p in cache.glob("*.onnx"))
    assert len(entries) == 6  # detector, detector_full, landmarker, face_fit, skull_regressor, skull_decoder
    hit = cranio.Predictor.from_bundle(bundle, max_faces=0, session_cache_dir=cache)
    hit.fallback_detector
    assert set(hit.session_cache.events.values()) == {"hit"}


def test_java_refine_landmarks(java_binding, tmp_path):
    """refineLandmarks from Java runs the attention mesh as Python's refine_landmarks does (478 landmarks, the
    same bits; test_detector_flags.py's refined_bundle: the default bundle or a copy with the model added)."""
    import cv2
    from test_detector_flags import DEFAULT, MOBILE, _has_attention

    if _has_attention(DEFAULT):
        bundle = DEFAULT
    else:  # the committed default bundle predates landmarker_attention: add it to a copy
        pytest.importorskip("torch")
        import json
        import shutil

        from cranio_export.bundle_writer import model_io, sha256_file
        from cranio_export.nets.export_vision import export_landmarker
        bundle = tmp_path / "bundle"
        shutil.copytree(DEFAULT, bundle)
        f = export_landmarker(bundle / "landmarker_attention.onnx", attention=True)
        m = json.loads((bundle / "manifest.json").read_text())
        m["models"]["landmarker_attention"] = {"file": f.name, **model_io(f)}
        m["files"].append({"path": f.name, "sha256": sha256_file(f), "bytes": f.stat().st_size})
        (bundle / "manifest.json").write_text(json.dumps(m, indent=1))
    img = load_image(PHOTOS / "astronaut.png")
    rolled = tmp_path / "rolled.png"
    cv2.imwrite(str(rolled), cv2.warpAffine(img, cv2.getRotationMatrix2D((240, 180), 35, 1.0), (512, 512))[:, :, ::-1])
    out = tmp_path / "refined"
    _driver(java_binding, "predict", bundle, out, "maxFaces=0,refineLandmarks=1", f"rolled=file:{rolled}")
    faces = cranio.Predictor.from_bundle(bundle, max_faces=0, num_threads=1, refine_landmarks=True).predict(str(rolled))
    assert len(faces) == 1 and faces[0].landmarks.shape == (478, 3)
    _check(out, "rolled", faces)
    r = subprocess.run([*java_binding, "predict", MOBILE, tmp_path / "m", "maxFaces=1,refineLandmarks=1",
                        f"rolled=file:{rolled}"], capture_output=True, text=True, timeout=600)
    assert r.returncode != 0 and "landmarker_attention" in r.stdout + r.stderr, r.stdout + r.stderr


@pytest.mark.skipif(default_bundle() is None, reason="default bundle not built yet")
def test_java_scan_matches_python(java_binding, tmp_path):
    """predictScan: the C++ scan fit behind the C ABI, so Python's numbers within docs/contract.md's scan
    tolerances (the fit is float64 algebra: numpy vs Eigen)."""
    from cranio.mesh import read_mesh
    bundle = default_bundle()
    (ply,) = write_scan_fixtures(bundle, tmp_path / "scans", kinds=("ply",))
    mesh = read_mesh(ply)
    np.asarray(mesh.vertices, "<f4").tofile(tmp_path / "v.f32")
    np.asarray(mesh.faces, "<i4").tofile(tmp_path / "t.i32")
    out = tmp_path / "java"
    _driver(java_binding, "scan", bundle, out, tmp_path / "v.f32", tmp_path / "t.i32", "mm")
    (f,) = cranio.Predictor.from_bundle(bundle, num_threads=1).predict_scan(str(ply))
    d = out / "scan"
    assert (d / "info.txt").read_text().split()[:3] == ["1", "0", "0"]
    assert not (d / "0_box.f32").exists() and not (d / "0_landmarks.f32").exists()
    tol = {"face_shape": ("shape", 0.1), "face_expression": ("expression", 0.05), "face_rotation": ("rotation", 3e-3),
           "face_translation": ("translation", 0.1), "skull_coeffs": (None, 0.06), "skull_vertices": (None, 0.2)}
    for name, (key, t) in tol.items():
        want = f.face_params[key] if key else (f.skull_coeffs if name == "skull_coeffs" else f.skull.vertices)
        got = np.fromfile(d / f"0_{name}.f32", "<f4")
        assert np.abs(got - np.asarray(want, np.float32).ravel()).max() <= t, name
    residual, inlier = np.fromfile(d / "0_scan.f64", "<f8")
    assert residual == pytest.approx(f.scan_fit["residual_mm"], abs=2e-3)
    assert inlier == pytest.approx(f.scan_fit["inlier_fraction"], abs=1e-2)


def test_java_errors_name_the_problem(java_binding, tmp_path):
    junk = tmp_path / "junk.png"
    junk.write_bytes(b"nope, not an image")
    shutil.copy(PHOTOS / "astronaut.png", tmp_path / "a.png")
    lines = _driver(java_binding, "errors", fixture_bundle(), tmp_path / "no_bundle", junk,
                    tmp_path / "missing.png").splitlines()
    got = {ln.split("\t")[0]: ln.split("\t")[1:] for ln in lines}
    want = {
        "missing_bundle": ("BUNDLE", "no_bundle: bundle not found"),
        "junk_zip": ("BUNDLE", "bundle.zip (in memory): not a readable zip archive"),
        "junk_zip_direct": ("BUNDLE", "asset.zip: not a readable zip archive"),
        "bad_threads": ("INVALID_ARGUMENT", "num_threads must be an integer in [1, 256], got 0"),
        "bad_stages": ("INVALID_ARGUMENT", "output_skull needs output_face_params"),
        "bad_max_faces": ("INVALID_ARGUMENT", "max_faces must be >= 1, or 0 for all faces"),
        "junk_image_file": ("IMAGE", "junk.png: "),
        "missing_image_file": ("IMAGE", "missing.png: file not found"),
        "junk_image_bytes": ("IMAGE", "image bytes: "),
        "short_pixels": ("IMAGE", "pixel buffer holds 100 bytes; a 10x10 RGB8 image with stride 30 needs 300"),
        "short_stride": ("IMAGE", "stride 20 bytes is shorter than a row of 10 RGB8 pixels (30 bytes)"),
        "zero_size": ("IMAGE", "image size must be positive, got 0x10"),
        "person_no_model": ("BUNDLE", "person_model"),
        "person_bad_file": ("IMAGE", "missing.png: file not found"),
        "person_joint_no_model": ("BUNDLE", "person_model"),
        "person_joint_bad_file": ("IMAGE", "missing.png: file not found"),
        "person_joint_no_images": ("INVALID_ARGUMENT", "cranio_predict_person_joint: needs images"),
        "bad_scan": ("SCAN", "scan"),
        "bad_scan_units": ("SCAN", "furlong"),
        "closed_predictor": ("IllegalStateException", "Predictor is closed"),
    }
    assert got.get("blank_image") == ["OK"], got.get("blank_image")
    for name, (status, text) in want.items():
        assert name in got, f"{name}: no line in {lines}"
        assert got[name][0] == status and text in got[name][1], f"{name}: {got[name]}"


def _person_bundle():
    """A bundle with the multi-view error model: $CRANIO_PERSON_BUNDLE (as tests/test_person_bundle.py), else the
    default bundle once the rebuild has given it one; None before that."""
    import json
    import os
    p = Path(os.environ.get("CRANIO_PERSON_BUNDLE", "")) if os.environ.get("CRANIO_PERSON_BUNDLE") else default_bundle()
    if p is None or not (p / "manifest.json").is_file():
        return None
    return p if "person_model" in json.loads((p / "manifest.json").read_text()) else None


@pytest.mark.skipif(_person_bundle() is None, reason="no bundle with a person_model yet (default bundle before the rebuild)")
def test_java_predict_person_matches_python(java_binding, tmp_path):
    bundle = _person_bundle()
    files = write_person_photos(tmp_path)
    out = tmp_path / "person"
    _driver(java_binding, "person", bundle, out, *files)
    py = cranio.Predictor.from_bundle(bundle, num_threads=1).predict_person([str(f) for f in files])
    lines = (out / "views.txt").read_text().split("\n")
    assert int(lines[0]) == py.num_used and py.num_used < len(files)  # the stretched view is rejected
    for line, v in zip(lines[1:], py.views):
        used, d2 = line.split()
        assert (used == "1") == v.used
        assert (float(d2) != float(d2)) if v.mahalanobis2 is None else float(d2) == pytest.approx(v.mahalanobis2, rel=1e-6)
    # The views' combination is float64 linear algebra (numpy vs Eigen): numerically equal, not bitwise, as in
    # tests/test_person_bundle.py (vertices within 1e-3 mm).
    d_shape = np.abs(np.fromfile(out / "shape.f32", "<f4") - np.asarray(py.shape, np.float32).ravel()).max()
    d_vert = np.abs(np.fromfile(out / "skull_vertices.f32", "<f4") - py.skull.vertices.ravel()).max()
    print(f"person: max |shape diff| {d_shape:.3g}, max |vertex diff| {d_vert:.3g} mm")
    assert d_shape < 1e-4 and d_vert < 1e-3
    if py.skull.sd_mm is not None:
        np.testing.assert_allclose(np.fromfile(out / "skull_sd.f32", "<f4"), py.skull.sd_mm, rtol=1e-5, atol=1e-6)
    import json
    doc = json.loads((out / "person.json").read_text())
    assert doc["num_used"] == py.num_used and doc["num_views"] == len(files)
    # predictPerson(files) is the mean without the joint fit: combination "mean", jointMahalanobis2 empty
    assert py.combination == "mean" and py.joint_mahalanobis2 is None
    assert (out / "combination.txt").read_text().split() == ["mean", "NaN"]
    assert doc["combination"] == "mean" and "joint_mahalanobis2" not in doc


def _wider_person_model(bundle: Path, tmp_path: Path, factor: float = 4.0) -> Path:
    """A scratch copy of ``bundle`` whose multi-view error model's covariances (person_cov_ind, person_cov_sys) are
    ``factor`` times wider and its rejection threshold 1/factor: every Mahalanobis² is 1/factor of the bundle's (the
    same views kept, the same mean), so on the fixture photos the joint fit (d2 ~489 with the shipped model) passes
    the gate of 200 and is kept."""
    import hashlib
    import json
    out = tmp_path / "wider_bundle"
    shutil.copytree(bundle, out)
    man = json.loads((out / "manifest.json").read_text())
    for name in ("person_cov_ind", "person_cov_sys"):
        entry = man["arrays"][name]
        f = out / entry["file"]
        data = (np.fromfile(f, "<f4") * np.float32(factor)).astype("<f4").tobytes()
        f.write_bytes(data)
        for e in man["files"]:
            if e["path"] == entry["file"]:
                e["sha256"], e["bytes"] = hashlib.sha256(data).hexdigest(), len(data)
    man["person_model"]["d2_threshold"] /= factor
    (out / "manifest.json").write_text(json.dumps(man, indent=1))
    return out


@pytest.mark.skipif(_person_bundle() is None, reason="no bundle with a person_model yet (default bundle before the rebuild)")
@pytest.mark.parametrize("model", ["shipped", "wider"])
def test_java_predict_person_joint_matches_python(model, java_binding, tmp_path):
    """predictPerson(true, files) (cranio_predict_person_joint) is Python's predict_person(files, joint=True) on the
    fixture photos: with the shipped error model the joint fit runs on the 3 kept views and is rejected
    (combination "mean", jointMahalanobis2 ~489 > 200); with the covariances 4x wider it is kept ("joint")."""
    import json
    bundle = _person_bundle() if model == "shipped" else _wider_person_model(_person_bundle(), tmp_path)
    files = write_person_photos(tmp_path)
    out = tmp_path / "person"
    _driver(java_binding, "person", bundle, out, "--joint", *files)
    py = cranio.Predictor.from_bundle(bundle, num_threads=1).predict_person([str(f) for f in files], joint=True)
    assert py.combination == ("mean" if model == "shipped" else "joint")
    assert py.joint_mahalanobis2 is not None and (py.joint_mahalanobis2 > 200) == (model == "shipped")
    combination, d2 = (out / "combination.txt").read_text().split()
    assert combination == py.combination
    assert float(d2) == pytest.approx(py.joint_mahalanobis2, rel=1e-6)
    lines = (out / "views.txt").read_text().split("\n")
    assert int(lines[0]) == py.num_used == 3
    for line, v in zip(lines[1:], py.views):
        used, vd2 = line.split()
        assert (used == "1") == v.used
        assert (vd2 == "NaN") if v.mahalanobis2 is None else float(vd2) == pytest.approx(v.mahalanobis2, rel=1e-6)
    d_shape = np.abs(np.fromfile(out / "shape.f32", "<f4") - np.asarray(py.shape, np.float32).ravel()).max()
    d_vert = np.abs(np.fromfile(out / "skull_vertices.f32", "<f4") - py.skull.vertices.ravel()).max()
    print(f"person joint ({model}): combination {combination}, d2 java {d2} python {py.joint_mahalanobis2!r}, "
          f"max |shape diff| {d_shape:.3g}, max |vertex diff| {d_vert:.3g} mm")
    assert d_shape < 1e-4 and d_vert < 1e-3
    if py.skull.sd_mm is not None:
        np.testing.assert_allclose(np.fromfile(out / "skull_sd.f32", "<f4"), py.skull.sd_mm, rtol=1e-5, atol=1e-6)
    doc = json.loads((out / "person.json").read_text())
    assert doc["combination"] == py.combination and doc["joint_max_mahalanobis2"] == 200.0
    assert doc["joint_mahalanobis2"] == pytest.approx(float(d2), rel=1e-12)
