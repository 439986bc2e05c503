"""The session cache (PredictorOptions.session_cache_dir, C++ PredictorOptions::session_cache_dir, both CLIs'
--session-cache; docs/session_cache.md): ONNX Runtime's optimised graphs kept per machine.

On the real default bundle and the fixture photos: a miss and then a hit give bitwise the landmarks, boxes,
face parameters, skull coefficients and vertices of a predictor without the cache; truncated, corrupted,
tampered and symlinked entries are detected, ignored and rewritten (nothing outside the directory is read or
written); a directory that cannot be written gives one warning and the same results; the C++ runtime writes
the same file names (the same keys) and its CLI with the cache gives Python's outputs. No timings here
(benchmarks/bench_session_open.py --cold measures them).
"""
from __future__ import annotations

import hashlib
import os
import shutil
import warnings
from pathlib import Path

import numpy as np
import pytest

import cranio
from cranio.errors import OptionsError
from cranio.session import SessionCache, cache_key_text, cpu_signature
from cpp_support import feat_photos

REPO = Path(__file__).resolve().parents[1]
PHOTOS = [REPO / "tests" / "fixtures" / "photos" / "astronaut.png", REPO / "tests" / "fixtures" / "photos" / "camera.png",
          REPO / "sdk" / "cranio" / "samples" / "astronaut_640x480.jpg"]


MODELS = {"detector", "detector_full", "landmarker", "face_fit", "skull_regressor", "skull_decoder"}

pytestmark = pytest.mark.skipif(cpu_signature() is None, reason="no /proc/cpuinfo flags: the cache is off here")


@pytest.fixture(scope="module")
def bundle():
    path = cranio.Bundle.default_path()
    if not (path / "manifest.json").is_file():
        pytest.skip(f"REAL DEFAULT BUNDLE ABSENT at {path}")
    return cranio.Bundle.load(path)


def _predict_all(pred, more: bool = False):
    """Every number a photo gives, per photo and face (max_faces=0 also opens the lazy detector_full)."""
    out = []
    for photo in PHOTOS + (feat_photos() if more else []):
        faces = pred.predict(photo)
        assert faces, photo
        for f in faces:
            out.append({"box": f.box, "landmarks": f.landmarks, **{f"face_params.{k}": v for k, v in f.face_params.items()},
                        "coeffs": f.skull_coeffs, "skull": f.skull.vertices})
    return out


def _assert_bitwise(a, b):
    assert len(a) == len(b)
    for fa, fb in zip(a, b):
        for k in fa:
            np.testing.assert_array_equal(np.asarray(fa[k]), np.asarray(fb[k]), err_msg=k)
            assert np.asarray(fa[k]).dtype == np.asarray(fb[k]).dtype


@pytest.fixture(scope="module")
def reference(bundle):
    return _predict_all(cranio.Predictor.from_bundle(bundle, max_faces=0))


def _entries(d: Path):
    return sorted(p.name for p in d.iterdir() if p.suffix == ".onnx")


def _check_sidecars(d: Path):
    for name in _entries(d):
        side = (d / (name + ".sha256")).read_text()
        assert side == f"{hashlib.sha256((d / name).read_bytes()).hexdigest()}  {name}\n"


def test_miss_then_hit_bitwise(bundle, reference, tmp_path):
    d = tmp_path / "cache" / "sub"  # created when missing
    miss = cranio.Predictor.from_bundle(bundle, max_faces=0, session_cache_dir=d)
    got_miss = _predict_all(miss, more=True)
    assert miss.session_cache.events == {k: "miss" for k in MODELS}
    assert len(_entries(d)) == len(MODELS) and not [p for p in d.iterdir() if p.name.startswith(".")]
    _check_sidecars(d)
    for name in _entries(d):
        assert (d / name).stat().st_size > 1000
    hit = cranio.Predictor.from_bundle(bundle, max_faces=0, session_cache_dir=str(d))
    got_hit = _predict_all(hit, more=True)
    assert hit.session_cache.events == {k: "hit" for k in MODELS}
    want = reference + _predict_all(cranio.Predictor.from_bundle(bundle, max_faces=0), more=True)[len(reference):]
    assert len(want) >= len(reference) + (7 if feat_photos() else 0)
    _assert_bitwise(want, got_miss)
    _assert_bitwise(want, got_hit)


def test_concurrent_writers(bundle, tmp_path):
    """Three processes start on one empty directory at once: all run, the entries they leave are whole
    (checksums hold) and the next predictor only hits; no temporary file is left."""
    import subprocess
    import sys

    code = ("import sys, cranio; p = cranio.Predictor.from_bundle(session_cache_dir=sys.argv[1]); "
            "print(len(p.predict(sys.argv[2])))")
    env = dict(os.environ, PYTHONPATH=os.pathsep.join([str(REPO / "sdk"), os.environ.get("PYTHONPATH", "")]))
    d = tmp_path / "shared"
    procs = [subprocess.Popen([sys.executable, "-c", code, str(d), str(PHOTOS[0])], env=env, stdout=subprocess.PIPE,
                              stderr=subprocess.PIPE, text=True) for _ in range(3)]
    for pr in procs:
        out, err = pr.communicate(timeout=300)
        assert pr.returncode == 0 and out.strip() == "1", err
        assert "session_cache_dir" not in err, err
    _check_sidecars(d)
    assert not [p.name for p in d.iterdir() if p.name.startswith(".")]
    pred = cranio.Predictor.from_bundle(bundle, session_cache_dir=d)
    assert set(pred.session_cache.events.values()) == {"hit"}


def test_file_names_follow_the_key(bundle, tmp_path):
    cranio.Predictor.from_bundle(bundle, session_cache_dir=tmp_path, output_face_params=False, output_skull=False)
    spec = bundle.models["detector"]
    import onnxruntime as ort
    text = cache_key_text(bundle.files[spec.file].sha256, ort.__version__, 1, cpu_signature())
    assert text.startswith("cranio-session-cache 1\nmodel_sha256 ") and text.endswith("\n")
    assert f"detector-{hashlib.sha256(text.encode()).hexdigest()[:16]}.onnx" in _entries(tmp_path)
    # another thread count is another entry (the key holds it)
    cranio.Predictor.from_bundle(bundle, session_cache_dir=tmp_path, output_face_params=False, output_skull=False,
                                 num_threads=2)
    assert len([n for n in _entries(tmp_path) if n.startswith("detector-")]) == 2


def test_bad_entries_are_rewritten(bundle, reference, tmp_path):
    d = tmp_path / "cache"
    cranio.Predictor.from_bundle(bundle, max_faces=0, session_cache_dir=d).fallback_detector  # opens detector_full
    by_model = {n.rsplit("-", 1)[0]: d / n for n in _entries(d)}
    outside = tmp_path / "outside.onnx"
    outside.write_bytes(by_model["skull_regressor"].read_bytes())
    outside_bytes = outside.read_bytes()
    # truncated graph, one flipped byte (sidecar not updated), a wrong sidecar, a missing sidecar, a symlink
    # to a valid graph outside the directory (never followed), and a graph ONNX Runtime refuses with a
    # matching sidecar (as a tampered pair would be)
    p = by_model["detector"]
    p.write_bytes(p.read_bytes()[: p.stat().st_size // 2])
    p = by_model["landmarker"]
    b = bytearray(p.read_bytes())
    b[len(b) // 2] ^= 0x55
    p.write_bytes(bytes(b))
    Path(str(by_model["face_fit"]) + ".sha256").write_text("0" * 64 + "  x\n")
    os.unlink(str(by_model["skull_decoder"]) + ".sha256")
    os.unlink(by_model["skull_regressor"])
    os.symlink(outside, by_model["skull_regressor"])
    junk = b"not an onnx model"
    by_model["detector_full"].write_bytes(junk)
    Path(str(by_model["detector_full"]) + ".sha256").write_text(hashlib.sha256(junk).hexdigest() + "  x\n")

    pred = cranio.Predictor.from_bundle(bundle, max_faces=0, session_cache_dir=d)
    got = _predict_all(pred)
    assert pred.session_cache.events == {k: "rewritten" for k in MODELS}
    _assert_bitwise(reference, got)
    assert not by_model["skull_regressor"].is_symlink() and outside.read_bytes() == outside_bytes
    _check_sidecars(d)
    again = cranio.Predictor.from_bundle(bundle, max_faces=0, session_cache_dir=d)
    _assert_bitwise(reference, _predict_all(again))
    assert again.session_cache.events == {k: "hit" for k in MODELS}


def test_unwritable_directory_warns_once_and_runs_uncached(bundle, reference, tmp_path):
    blocker = tmp_path / "a_file"
    blocker.write_text("x")
    with pytest.warns(RuntimeWarning, match="session_cache_dir .*cannot write there") as rec:
        pred = cranio.Predictor.from_bundle(bundle, max_faces=0, session_cache_dir=blocker / "cache")
        got = _predict_all(pred)
    assert len([w for w in rec if "session_cache_dir" in str(w.message)]) == 1
    assert set(pred.session_cache.events.values()) == {"off"}
    _assert_bitwise(reference, got)
    assert blocker.read_text() == "x"


@pytest.mark.skipif(os.geteuid() == 0, reason="root writes into a read-only directory")
def test_read_only_directory(bundle, reference, tmp_path):
    d = tmp_path / "ro"
    d.mkdir()
    d.chmod(0o555)
    try:
        with pytest.warns(RuntimeWarning, match="cannot write there"):
            pred = cranio.Predictor.from_bundle(bundle, max_faces=0, session_cache_dir=d)
        _assert_bitwise(reference, _predict_all(pred))
        assert list(d.iterdir()) == []
        # a warm cache in a read-only directory is used without a warning
        d.chmod(0o755)
        cranio.Predictor.from_bundle(bundle, max_faces=0, session_cache_dir=d).fallback_detector
        d.chmod(0o555)
        with warnings.catch_warnings():
            warnings.simplefilter("error")
            warm = cranio.Predictor.from_bundle(bundle, max_faces=0, session_cache_dir=d)
            _assert_bitwise(reference, _predict_all(warm))
        assert set(warm.session_cache.events.values()) == {"hit"}
    finally:
        d.chmod(0o755)


def test_write_refused_after_a_warm_cache(bundle, reference, tmp_path, monkeypatch):
    """What a read-only directory does where root can write anyway (os.geteuid() == 0 here): mkstemp
    refused with EACCES. Cold: one warning, nothing written, the same results; warm: hits, no warning."""
    import tempfile

    def refuse(*a, **k):
        raise PermissionError(13, "Permission denied")

    d = tmp_path / "c"
    d.mkdir()
    with monkeypatch.context() as m:
        m.setattr(tempfile, "mkstemp", refuse)
        with pytest.warns(RuntimeWarning, match="cannot write there .Permission denied") as rec:
            pred = cranio.Predictor.from_bundle(bundle, max_faces=0, session_cache_dir=d)
            _assert_bitwise(reference, _predict_all(pred))
        assert len([w for w in rec if "session_cache_dir" in str(w.message)]) == 1
        assert list(d.iterdir()) == []
    cranio.Predictor.from_bundle(bundle, max_faces=0, session_cache_dir=d).fallback_detector
    with monkeypatch.context() as m:
        m.setattr(tempfile, "mkstemp", refuse)
        with warnings.catch_warnings():
            warnings.simplefilter("error")
            warm = cranio.Predictor.from_bundle(bundle, max_faces=0, session_cache_dir=d)
            _assert_bitwise(reference, _predict_all(warm))
    assert set(warm.session_cache.events.values()) == {"hit"}


def test_ort_format_models_are_not_cached(tmp_path):
    mobile = REPO / "sdk" / "cranio" / "models" / "mobile"
    if not (mobile / "manifest.json").is_file():
        pytest.skip("no mobile bundle")
    b = cranio.Bundle.load(mobile)
    ort_keys = {k for k in b.models if b.models[k].file.endswith(".ort")}
    assert ort_keys
    pred = cranio.Predictor.from_bundle(b, session_cache_dir=tmp_path)
    for k in ort_keys & set(pred.session_cache.events):
        assert pred.session_cache.events[k] == "off"
    assert not any(n.startswith(tuple(ort_keys)) for n in _entries(tmp_path))
    assert pred.predict(PHOTOS[0])


def test_cpu_signature(tmp_path):
    x86 = tmp_path / "x86"
    x86.write_text("processor\t: 0\nflags\t\t: fpu sse2 avx2 avx fma hypervisor avx512f\n\nprocessor\t: 1\nflags\t: fpu\n")
    import platform
    assert cpu_signature(str(x86)) == platform.machine() + ":avx,avx2,avx512f,fma"
    arm = tmp_path / "arm"
    arm.write_text("processor\t: 0\nFeatures\t: fp asimd evtstrm aes asimddp sve\n")
    assert cpu_signature(str(arm)) == platform.machine() + ":asimd,asimddp,fp,sve"
    assert cpu_signature(str(tmp_path / "missing")) is None
    (tmp_path / "noflags").write_text("processor : 0\n")
    assert cpu_signature(str(tmp_path / "noflags")) is None
    assert cpu_signature() == cpu_signature()  # the real one parses


def test_option_validation():
    for bad in ("", 3, b"/tmp/x", "a\0b"):
        with pytest.raises(OptionsError, match="session_cache_dir"):
            cranio.PredictorOptions(session_cache_dir=bad)
    assert cranio.PredictorOptions(session_cache_dir=Path("/tmp/x")).session_cache_dir == Path("/tmp/x")
    assert SessionCache("/nonexistent/never/created").events == {}  # nothing happens before a session opens


# -- C++ -------------------------------------------------------------------------------------------
@pytest.mark.cpp
def test_cpp_shares_the_cache_and_matches_python(bundle, tmp_path):
    from cpp_support import assert_same_output, build, files_under, run_cpp, run_py

    build()
    photos = tmp_path / "photos"
    photos.mkdir()
    for p in PHOTOS:
        shutil.copy(p, photos / p.name)
    args = ["predict", photos, "--bundle", cranio.Bundle.default_path(), "--all-faces", "--json", "-q"]
    ref = run_py([*args, "-o", tmp_path / "ref"], cwd=tmp_path)
    assert ref.returncode == 0, ref.stderr

    # C++ writes the cache: the same file names as Python's (the same keys)
    cpp_dir, py_dir = tmp_path / "cpp_cache", tmp_path / "py_cache"
    cpp = run_cpp([*args, "-o", tmp_path / "cpp_miss", "--session-cache", cpp_dir], cwd=tmp_path)
    assert cpp.returncode == 0, cpp.stderr
    py = run_py([*args, "-o", tmp_path / "py_miss", "--session-cache", py_dir], cwd=tmp_path)
    assert py.returncode == 0, py.stderr
    assert _entries(cpp_dir) == _entries(py_dir) and len(_entries(cpp_dir)) == len(MODELS)
    _check_sidecars(cpp_dir)
    # Python on the C++-written cache (hits), C++ on the Python-written one (hits) and on its own
    pred = cranio.Predictor.from_bundle(bundle, max_faces=0, session_cache_dir=cpp_dir)
    pred.fallback_detector
    assert set(pred.session_cache.events.values()) == {"hit"}
    runs = {"cpp_miss": cpp, "py_miss": py}
    for name, cache, runner in (("cpp_hit_py", py_dir, run_cpp), ("cpp_hit_cpp", cpp_dir, run_cpp),
                                ("py_hit_cpp", cpp_dir, run_py)):
        before = {n: (cache / n).read_bytes() for n in _entries(cache)}
        runs[name] = runner([*args, "-o", tmp_path / name, "--session-cache", cache], cwd=tmp_path)
        assert runs[name].returncode == 0, runs[name].stderr
        assert {n: (cache / n).read_bytes() for n in _entries(cache)} == before  # hits: nothing rewritten
    for name, r in runs.items():
        assert files_under(tmp_path / name) == files_under(tmp_path / "ref"), name
        for rel in files_under(tmp_path / "ref"):
            assert_same_output(rel, (tmp_path / "ref" / rel).read_bytes(), (tmp_path / name / rel).read_bytes())
        assert "session_cache_dir" not in r.stderr, (name, r.stderr)


@pytest.mark.cpp
def test_c_abi_option(bundle, tmp_path):
    """cranio_options_set_session_cache_dir: the C ABI's predictor writes the entries Python reads as hits."""
    import ctypes

    from cpp_support import c_abi

    lib = c_abi()
    vp = ctypes.c_void_p
    lib.cranio_options_set_session_cache_dir.argtypes = [vp, ctypes.c_char_p]
    d = tmp_path / "c_abi"
    opts = lib.cranio_options_create()
    try:
        assert lib.cranio_options_set_bundle_path(opts, str(cranio.Bundle.default_path()).encode()) == 0
        assert lib.cranio_options_set_session_cache_dir(opts, None) == 0  # NULL = off
        assert lib.cranio_options_set_session_cache_dir(opts, str(d).encode()) == 0
        pred = vp()
        assert lib.cranio_predictor_create(opts, ctypes.byref(pred)) == 0, lib.cranio_last_error()
        lib.cranio_predictor_destroy(pred)
    finally:
        lib.cranio_options_destroy(opts)
    assert len(_entries(d)) == len(MODELS)  # C++ opens the fallback detector with the predictor
    _check_sidecars(d)
    py = cranio.Predictor.from_bundle(bundle, max_faces=0, session_cache_dir=d)
    py.fallback_detector
    assert set(py.session_cache.events.values()) == {"hit"}


@pytest.mark.cpp
def test_cpp_unwritable_directory_warns_and_runs(bundle, tmp_path):
    from cpp_support import assert_same_output, build, files_under, run_cpp

    build()
    blocker = tmp_path / "a_file"
    blocker.write_text("x")
    args = ["predict", PHOTOS[0], "--bundle", cranio.Bundle.default_path(), "-q"]
    ref = run_cpp([*args, "-o", tmp_path / "ref"], cwd=tmp_path)
    r = run_cpp([*args, "-o", tmp_path / "out", "--session-cache", blocker / "cache"], cwd=tmp_path)
    assert ref.returncode == 0 and r.returncode == 0, r.stderr
    assert r.stderr.count("cranio: warning: session_cache_dir") == 1, r.stderr
    assert files_under(tmp_path / "out") == files_under(tmp_path / "ref")
    for rel in files_under(tmp_path / "ref"):
        assert_same_output(rel, (tmp_path / "ref" / rel).read_bytes(), (tmp_path / "out" / rel).read_bytes())
    usage = run_cpp([*args, "-o", tmp_path / "u", "--session-cache", ""], cwd=tmp_path)
    assert usage.returncode == 2 and "--session-cache" in usage.stderr


def test_default_cache_dir_rule(tmp_path):
    """cranio.session.default_cache_dir: $CRANIO_SESSION_CACHE ("" = off), else an absolute $XDG_CACHE_HOME,
    else ~/.cache, plus cranio/sessions, created 0700; None (off, no warning) where it cannot be made."""
    from cranio.session import default_cache_dir

    home = tmp_path / "home"
    home.mkdir()
    assert default_cache_dir({"CRANIO_SESSION_CACHE": "", "HOME": str(home)}) is None
    assert default_cache_dir({"CRANIO_SESSION_CACHE": "rel/dir"}) == Path("rel/dir")  # explicit: taken as given
    d = default_cache_dir({"HOME": str(home), "XDG_CACHE_HOME": "relative/ignored"})
    assert d == home / ".cache" / "cranio" / "sessions" and d.is_dir() and (d.stat().st_mode & 0o777) == 0o700
    assert default_cache_dir({"HOME": str(home), "XDG_CACHE_HOME": str(tmp_path / "xdg")}) == \
        tmp_path / "xdg" / "cranio" / "sessions"
    blocker = tmp_path / "a_file"
    blocker.write_text("x")
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        assert default_cache_dir({"HOME": str(blocker)}) is None  # cannot be created: off, silently
        assert default_cache_dir({"HOME": "relative"}) is None and default_cache_dir({}) is None
    assert blocker.read_text() == "x"


@pytest.mark.cpp
def test_clis_default_to_the_user_cache(tmp_path):
    """`cranio predict` and `cranio-cli predict` without --session-cache use the per-user cache (the same
    entries, written by one and hit by the other, outputs bitwise the same as without it); --no-session-cache
    and CRANIO_SESSION_CACHE="" leave it alone; a home where it cannot be made runs without it, silently."""
    from cpp_support import _env, assert_same_output, build, files_under, run_cpp, run_py

    build()
    args = ["predict", PHOTOS[0], "--bundle", cranio.Bundle.default_path(), "--json", "-q"]
    home = tmp_path / "home"
    home.mkdir()
    env = {k: v for k, v in _env().items() if k not in ("CRANIO_SESSION_CACHE", "XDG_CACHE_HOME")}
    env["HOME"] = str(home)
    d = home / ".cache" / "cranio" / "sessions"
    off = run_py([*args, "-o", tmp_path / "off", "--no-session-cache"], cwd=tmp_path, env=env)
    assert off.returncode == 0 and not d.exists(), off.stderr
    runs = {"py_miss": run_py([*args, "-o", tmp_path / "py_miss"], cwd=tmp_path, env=env)}
    written = _entries(d)
    assert len(written) == len(MODELS) - 1, written  # Python opens detector_full only when it is needed
    _check_sidecars(d)
    before = {n: (d / n).read_bytes() for n in written}
    runs["cpp_hit"] = run_cpp([*args, "-o", tmp_path / "cpp_hit"], cwd=tmp_path, env=env)
    written = _entries(d)
    assert len(written) == len(MODELS)  # C++ hits Python's five and adds detector_full
    runs["py_hit"] = run_py([*args, "-o", tmp_path / "py_hit"], cwd=tmp_path, env=env)
    assert {n: (d / n).read_bytes() for n in before} == before and _entries(d) == written
    _check_sidecars(d)
    runs["cpp_off"] = run_cpp([*args, "-o", tmp_path / "cpp_off"], cwd=tmp_path, env=dict(env, CRANIO_SESSION_CACHE=""))
    blocker = tmp_path / "a_file"
    blocker.write_text("x")
    runs["cpp_no_home"] = run_cpp([*args, "-o", tmp_path / "cpp_no_home"], cwd=tmp_path, env=dict(env, HOME=str(blocker)))
    runs["py_no_home"] = run_py([*args, "-o", tmp_path / "py_no_home"], cwd=tmp_path, env=dict(env, HOME=str(blocker)))
    for name, r in runs.items():
        assert r.returncode == 0 and "session_cache_dir" not in r.stderr, (name, r.stderr)
        assert files_under(tmp_path / name) == files_under(tmp_path / "off"), name
        for rel in files_under(tmp_path / "off"):
            assert_same_output(rel, (tmp_path / "off" / rel).read_bytes(), (tmp_path / name / rel).read_bytes())
    assert _entries(d) == written and blocker.read_text() == "x"
    for runner in (run_py, run_cpp):
        r = runner([*args, "-o", tmp_path / "u", "--no-session-cache", "--session-cache", tmp_path / "c"], cwd=tmp_path,
                   env=env)
        assert r.returncode == 2 and "contradict" in r.stderr, r.stderr
