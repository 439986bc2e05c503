"""`import cranio` is light (PEP 562 lazy exports), and everything it exported before is still there."""
from __future__ import annotations

import subprocess
import sys

CHILD = r"""
import sys
import cranio
heavy = sorted(m for m in ("numpy", "onnxruntime", "cv2") if m in sys.modules)
assert not heavy, heavy
for name in cranio.__all__:
    getattr(cranio, name)
assert cranio.mesh.read_mesh is cranio.read_mesh and cranio.predictor.Predictor is cranio.Predictor
for bad in ("nope", "_private"):
    try:
        getattr(cranio, bad)
    except AttributeError:
        pass
    else:
        raise SystemExit(f"cranio.{bad} did not raise AttributeError")
print("ok")
"""


def test_import_is_lazy_and_exports_resolve():
    r = subprocess.run([sys.executable, "-c", CHILD], capture_output=True, text=True, timeout=120)
    assert r.returncode == 0 and r.stdout.strip() == "ok", r.stderr[-2000:]


def test_cli_lets_idle_blas_workers_sleep():
    """The CLI sets OPENBLAS_THREAD_TIMEOUT before numpy loads (and leaves a user's own value alone)."""
    code = ("import os, sys\nfrom cranio import cli\nassert 'numpy' not in sys.modules\ncli._idle_blas_threads_sleep()\n"
            "print(os.environ['OPENBLAS_THREAD_TIMEOUT'])")
    env = {k: v for k, v in __import__("os").environ.items() if k != "OPENBLAS_THREAD_TIMEOUT"}
    r = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, env=env, timeout=120)
    assert r.returncode == 0 and r.stdout.strip() == "4", r.stderr[-2000:]
    r = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True,
                       env={**env, "OPENBLAS_THREAD_TIMEOUT": "28"}, timeout=120)
    assert r.returncode == 0 and r.stdout.strip() == "28", r.stderr[-2000:]


def test_blas_results_do_not_depend_on_the_thread_timeout():
    """OPENBLAS_THREAD_TIMEOUT only says how long idle workers spin; the thread count and so the results of a
    BLAS product large enough to be split between threads stay the same."""
    code = ("import hashlib, numpy as np\nr = np.random.default_rng(3)\na, b = r.normal(size=(400, 300)), r.normal(size=(300, 500))\n"
            "print(hashlib.sha256((a @ b).tobytes()).hexdigest())")
    env = {k: v for k, v in __import__("os").environ.items() if k != "OPENBLAS_THREAD_TIMEOUT"}
    out = [subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120,
                          env={**env, "OPENBLAS_THREAD_TIMEOUT": t}).stdout.strip() for t in ("4", "28")]
    assert len(out[0]) == 64 and out[0] == out[1]
