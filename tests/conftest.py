"""Suite-wide ordering for the parallel run (scripts/test.sh: pytest-xdist, one worker per core, whole files).

xdist hands each worker whole test files in collection order. The files that hold a long chain (a C++ build,
then tests that need it; the anatomy template) go first, so they overlap the many short files instead of
ending the run alone on one core. The order inside each file, and of every other file, is unchanged.
"""
from __future__ import annotations

import os

# `cranio predict` and `cranio-cli predict` keep a session cache in the user's cache directory unless
# CRANIO_SESSION_CACHE says otherwise: the suite writes nothing there ("" = off); tests/test_session_cache.py
# runs the default itself, under a temporary HOME.
os.environ["CRANIO_SESSION_CACHE"] = ""

LONG_FIRST = (
    "test_cpp_sanitizers.py",       # the ASan/UBSan + libFuzzer build, its ctest and the fuzz smoke run
    "test_cpp_runtime.py",          # the release build every other C++ test reuses
    "test_anatomy_population.py",   # the anatomy template
    "test_skull_heldout.py",
    "test_face_fit_learned.py",
    "test_batch.py",
)  # the slowest files of benchmarks/results/test_suite.md's runs


def pytest_collection_modifyitems(config, items):
    rank = {name: i for i, name in enumerate(LONG_FIRST)}
    items.sort(key=lambda item: rank.get(item.path.name, len(rank)))   # stable: the rest keep their order
